//! Helpers shared by the kernel examples (not an example itself: Cargo only builds
//! `examples/*.rs` and `examples/*/main.rs`).

/// A seeded xorshift stream of values uniform in [-1, 1): each call returns the next `len`.
/// Benchmark data only; the values need no statistical quality, just no structure a kernel
/// could exploit and the same sequence every run.
pub fn uniform_values(seed: u64) -> impl FnMut(usize) -> Vec<f32> {
    let mut state = if seed == 0 { 1 } else { seed };
    move |len| {
        (0..len)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }
}
