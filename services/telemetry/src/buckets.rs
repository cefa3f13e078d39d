//! The bucket sets every vla-mesh histogram uses (notes/metrics-contract.md): one set for time,
//! one for batch sizes, so dashboards can compare any two histograms bucket by bucket.

/// Buckets of every `_seconds` histogram: 1 ms to 10 s, about three per decade. The robots' control
/// loops live between 10 ms and 1 s, where the set is densest.
pub const TIME_BUCKETS: [f64; 13] = [
    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

/// Buckets of every batch-size histogram: powers of two up to 64, the sizes batch limits are set
/// to in practice.
pub const BATCH_BUCKETS: [f64; 7] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];
