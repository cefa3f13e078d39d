//! The machine's ceilings: every arithmetic unit this CPU has gives a rate, every other says why
//! not; memory reads give a rate.
//!
//! Rates are only checked to be finite and positive: how fast a core is belongs to the benchmarks
//! (`vla-mesh bench`, `examples/avx512_probe.rs`), not to a test on a shared machine.

use vla_kernels::{
    available_kernels, f32_kernel_available, measure_ceiling, measure_read_bandwidth, KernelError,
    KernelKind, Unit, MIN_BANDWIDTH_BYTES,
};

#[test]
fn every_bf16_unit_here_has_a_rate_and_every_other_says_why() {
    let available = available_kernels();
    let mut measured = Vec::new();
    for kind in KernelKind::ALL {
        let unit = Unit::Bf16(kind);
        for threads in [1, 2] {
            match measure_ceiling(unit, threads) {
                Ok(c) => {
                    assert!(
                        available.contains(&kind),
                        "{kind} measured but not available"
                    );
                    assert_ne!(kind, KernelKind::Portable);
                    assert_eq!((c.unit, c.threads), (unit, threads));
                    assert!(c.gflops.is_finite() && c.gflops > 0.0, "{c:?}");
                    assert_eq!(c.gflops_per_thread(), c.gflops / threads as f64);
                    measured.push(format!("{unit} × {threads}: {:.0} GFLOP/s", c.gflops));
                }
                Err(KernelError::NoCeiling {
                    unit: named,
                    reason,
                }) => {
                    assert_eq!(kind, KernelKind::Portable);
                    assert!(named.contains("portable"), "{named}");
                    assert!(!reason.is_empty());
                }
                Err(KernelError::Unavailable { kind: named, .. }) => {
                    assert_eq!(named, kind);
                    assert!(
                        !available.contains(&kind),
                        "{kind} is available: {available:?}"
                    );
                }
                Err(other) => panic!("{unit}: {other}"),
            }
        }
    }
    println!("measured: {measured:?}");
}

#[test]
fn the_f32_fma_has_a_rate_exactly_where_the_f32_kernel_runs() {
    match measure_ceiling(Unit::F32Fma, 1) {
        Ok(c) => {
            assert!(f32_kernel_available());
            assert!(c.gflops.is_finite() && c.gflops > 0.0, "{c:?}");
        }
        Err(e) => {
            assert_eq!(e, KernelError::F32Unavailable);
            assert!(!f32_kernel_available());
        }
    }
}

#[test]
fn thread_counts_outside_one_to_1024_are_typed_errors() {
    for threads in [0, 1025, usize::MAX] {
        match measure_ceiling(Unit::F32Fma, threads) {
            Err(KernelError::Dimension {
                name,
                value,
                min,
                max,
            }) => assert_eq!((name, value, min, max), ("threads", threads, 1, 1024)),
            other => panic!("{threads} threads: {other:?}"),
        }
    }
}

#[test]
fn memory_reads_have_a_rate_and_bad_sizes_are_typed_errors() {
    let b = measure_read_bandwidth(MIN_BANDWIDTH_BYTES, 2).expect("bandwidth");
    assert_eq!((b.threads, b.bytes), (2, MIN_BANDWIDTH_BYTES));
    assert!(b.gb_per_s.is_finite() && b.gb_per_s > 0.0, "{b:?}");
    println!("read bandwidth: {:.1} GB/s", b.gb_per_s);
    for (bytes, threads, name) in [
        (MIN_BANDWIDTH_BYTES - 8, 1, "bytes"),
        (usize::MAX, 1, "bytes"),
        (MIN_BANDWIDTH_BYTES, 0, "threads"),
    ] {
        match measure_read_bandwidth(bytes, threads) {
            Err(KernelError::Dimension {
                name: got, value, ..
            }) => {
                assert_eq!(got, name);
                assert_eq!(value, if name == "bytes" { bytes } else { threads });
            }
            other => panic!("{bytes} bytes on {threads} threads: {other:?}"),
        }
    }
}
