//! Every kernel available on the host against an f64 reference product of the bf16-rounded operands.
//!
//! Kernels the host cannot run are reported (printed with the detection reason), never counted as
//! passes: each test iterates over `available_kernels()`, prints which kernels ran, and
//! `detection_agrees_with_the_cpu` fails if detection hides a kernel the CPU flags promise. Set
//! `VLA_REQUIRE_KERNELS=amx,avx512_bf16` to make a missing kernel a failure (e.g. on an AMX CI runner).

use half::bf16;
use vla_kernels::{
    available_kernels, best_kernel, detection_report, matmul_bf16,
    matmul_split_columns_on_this_thread, matmul_split_on_this_thread,
    matmul_split_strided_on_this_thread, KernelError, KernelKind, PackedWeight, Rounding,
    SplitWeight,
};

/// The bit patterns of `x`, so that equal NaNs and signed zeros compare as what they are.
fn bits(x: &[f32]) -> Vec<u32> {
    x.iter().map(|v| v.to_bits()).collect()
}

/// Small deterministic generator (SplitMix64), so failures reproduce.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [-1, 1), scaled by a per-element power of two in [2^-3, 2^3] so magnitudes vary.
    fn value(&mut self) -> f32 {
        let u = (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let scale = [0.125f32, 0.5, 1.0, 2.0, 8.0][(self.next_u64() % 5) as usize];
        (2.0 * u - 1.0) * scale
    }

    fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.value()).collect()
    }
}

/// `(Σ a·w, Σ |a|·|w|)` per output element, in f64, of the bf16-rounded operands.
fn reference(a: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> (Vec<f64>, Vec<f64>) {
    let round = |v: &[f32]| {
        v.iter()
            .map(|x| f64::from(bf16::from_f32(*x).to_f32()))
            .collect::<Vec<_>>()
    };
    let (a, w) = (round(a), round(w));
    let mut out = vec![0.0; m * n];
    let mut bound = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let (mut s, mut b) = (0.0, 0.0);
            for kk in 0..k {
                s += a[i * k + kk] * w[j * k + kk];
                b += (a[i * k + kk] * w[j * k + kk]).abs();
            }
            out[i * n + j] = s;
            bound[i * n + j] = b;
        }
    }
    (out, bound)
}

/// Relative tolerance against the Σ|a||w| bound of each element.
const REL_TOL: f64 = 1e-5;

fn assert_close(
    kind: KernelKind,
    shape: (usize, usize, usize),
    got: &[f32],
    want: &[f64],
    bound: &[f64],
) {
    let mut worst = 0.0f64;
    for (idx, ((g, w), b)) in got.iter().zip(want).zip(bound).enumerate() {
        let err = (f64::from(*g) - w).abs();
        let allowed = REL_TOL * b + 1e-30;
        assert!(
            err <= allowed,
            "{kind} {shape:?}: element {idx} (row {}, col {}) = {g}, reference {w}, |err| {err:e} > {allowed:e}",
            idx / shape.2,
            idx % shape.2
        );
        if *b > 0.0 {
            worst = worst.max(err / b);
        }
    }
    println!("  {kind} {shape:?}: worst |err| / Σ|a||w| = {worst:.2e}");
}

const SHAPES: [(usize, usize, usize); 13] = [
    (1, 1, 1),
    (3, 17, 5),
    (17, 33, 31),
    (16, 32, 16),
    (65, 130, 47),
    (33, 600, 200),
    (200, 2048, 96),
    (300, 70, 50),
    (1, 2048, 6144),
    (7, 5632, 40),
    (520, 96, 100),
    // Enough row pairs for the AMX kernel to prefetch ahead, across k blocks and column blocks.
    (130, 300, 700),
    // The flow head's batch-1 rows, where the AVX-512 kernel prefetches the next slice of W: over
    // four k blocks and two column blocks.
    (15, 1024, 1000),
];

fn ran(kinds: &[KernelKind]) -> String {
    kinds
        .iter()
        .map(|k| k.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

#[test]
fn every_available_kernel_matches_the_f64_reference_on_odd_shapes() {
    println!("{}", detection_report());
    let kinds = available_kernels();
    let mut rng = Rng(7);
    for &(m, k, n) in &SHAPES {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        let (want, bound) = reference(&a, &w, m, n, k);
        for &kind in &kinds {
            let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let mut out = vec![f32::NAN; m * n];
            matmul_bf16(&a, m, &packed, &mut out, false).unwrap();
            assert_close(kind, (m, k, n), &out, &want, &bound);
        }
    }
    println!("kernels run: {}", ran(&kinds));
    assert!(!kinds.is_empty());
}

/// The reference and its error bound for `out = base + product`.
fn plus_base(prod: &[f64], bound: &[f64], base: &[f32]) -> (Vec<f64>, Vec<f64>) {
    let want = prod
        .iter()
        .zip(base)
        .map(|(p, c)| p + f64::from(*c))
        .collect();
    let bound = bound
        .iter()
        .zip(base)
        .map(|(b, c)| b + f64::from(c.abs()))
        .collect();
    (want, bound)
}

#[test]
fn accumulate_adds_the_product_to_out() {
    let kinds = available_kernels();
    let mut rng = Rng(11);
    for &(m, k, n) in &[
        (1usize, 1usize, 1usize),
        (5, 40, 33),
        (40, 700, 70),
        (300, 64, 20),
    ] {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        let base = rng.vec(m * n);
        let (prod, bound) = reference(&a, &w, m, n, k);
        let (want, bound) = plus_base(&prod, &bound, &base);
        for &kind in &kinds {
            let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let mut out = base.clone();
            matmul_bf16(&a, m, &packed, &mut out, true).unwrap();
            assert_close(kind, (m, k, n), &out, &want, &bound);
        }
    }
    println!("kernels run: {}", ran(&kinds));
}

/// `len` values of `buf` starting at a 64-byte boundary plus `skew_floats`.
fn placed(buf: &mut [f32], len: usize, skew_floats: usize) -> &mut [f32] {
    let at = buf.as_ptr().align_offset(64) + skew_floats;
    &mut buf[at..at + len]
}

#[test]
fn results_do_not_depend_on_where_the_output_lies() {
    // Whole row tiles of an output on a cache line let the AMX kernel load C tiles straight
    // from it and store them straight back; a skewed output, and the rows past the last whole
    // row pair, go through its accumulator. Both, and every other kernel, must give
    // bit-identical products, with and without accumulation, over several column blocks and k
    // blocks (k = 600 is not a multiple of the 256-deep blocks).
    let kinds = available_kernels();
    let mut rng = Rng(29);
    for &(m, k, n) in &[
        (32usize, 600usize, 2048usize),
        (48, 600, 2080),
        (16, 600, 1024),
        (72, 600, 128),
    ] {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        let base = rng.vec(m * n);
        let (prod, bound) = reference(&a, &w, m, n, k);
        for &kind in &kinds {
            let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            for accumulate in [false, true] {
                let mut results = Vec::new();
                for skew in [0, 1, 4] {
                    let mut buf = vec![0.0f32; m * n + 32];
                    let out = placed(&mut buf, m * n, skew);
                    out.copy_from_slice(&base);
                    matmul_bf16(&a, m, &packed, out, accumulate).unwrap();
                    results.push(out.to_vec());
                }
                assert_eq!(
                    results[0], results[1],
                    "{kind} m={m} n={n} acc={accumulate}"
                );
                assert_eq!(
                    results[0], results[2],
                    "{kind} m={m} n={n} acc={accumulate}"
                );
                let (want, bound) = if accumulate {
                    plus_base(&prod, &bound, &base)
                } else {
                    (prod.clone(), bound.clone())
                };
                assert_close(kind, (m, k, n), &results[0], &want, &bound);
            }
        }
    }
    println!("kernels run: {}", ran(&kinds));
}

#[test]
fn kernels_agree_with_each_other_on_a_model_shape() {
    let kinds = available_kernels();
    let (m, k, n) = (45, 768, 2304);
    let mut rng = Rng(3);
    let a = rng.vec(m * k);
    let w = rng.vec(n * k);
    let (_, bound) = reference(&a, &w, m, n, k);
    let results: Vec<Vec<f32>> = kinds
        .iter()
        .map(|&kind| {
            let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let mut out = vec![0.0; m * n];
            matmul_bf16(&a, m, &packed, &mut out, false).unwrap();
            out
        })
        .collect();
    for (kind, out) in kinds.iter().zip(&results).skip(1) {
        for (idx, (x, y)) in out.iter().zip(&results[0]).enumerate() {
            let diff = f64::from((x - y).abs());
            assert!(
                diff <= 2.0 * REL_TOL * bound[idx],
                "{kind} vs {}: element {idx}: {x} vs {y}",
                kinds[0]
            );
        }
    }
    // Re-tagging a packed weight for another kernel gives exactly what packing for it gives.
    for (&kind, fresh) in kinds.iter().zip(&results) {
        let retagged = PackedWeight::from_f32(&w, n, k, KernelKind::Portable)
            .unwrap()
            .with_kind(kind)
            .unwrap();
        assert_eq!(retagged.kind(), kind);
        let mut out = vec![0.0; m * n];
        matmul_bf16(&a, m, &retagged, &mut out, false).unwrap();
        assert_eq!(
            &out, fresh,
            "{kind}: re-tagged weight differs from one packed for it"
        );
    }
    println!("kernels compared: {}", ran(&kinds));
}

#[test]
fn nan_in_one_row_stays_in_that_row_and_subnormals_count_as_zero() {
    let kinds = available_kernels();
    let (m, k, n) = (19, 70, 37);
    let mut rng = Rng(5);
    let mut a = rng.vec(m * k);
    a[3 * k + 10] = f32::NAN;
    let mut w = rng.vec(n * k);
    // A subnormal bf16 weight must not change anything, in any kernel.
    w[5 * k + 1] = 1e-39;
    let mut w_flushed = w.clone();
    w_flushed[5 * k + 1] = 0.0;
    for &kind in &kinds {
        let mut out = vec![0.0; m * n];
        matmul_bf16(
            &a,
            m,
            &PackedWeight::from_f32(&w, n, k, kind).unwrap(),
            &mut out,
            false,
        )
        .unwrap();
        let mut flushed = vec![0.0; m * n];
        matmul_bf16(
            &a,
            m,
            &PackedWeight::from_f32(&w_flushed, n, k, kind).unwrap(),
            &mut flushed,
            false,
        )
        .unwrap();
        for i in 0..m {
            for j in 0..n {
                let v = out[i * n + j];
                assert_eq!(v.is_nan(), i == 3, "{kind}: row {i} col {j} = {v}");
                if i != 3 {
                    assert_eq!(
                        v,
                        flushed[i * n + j],
                        "{kind}: subnormal weight changed row {i} col {j}"
                    );
                }
            }
        }
    }
    println!("kernels run: {}", ran(&kinds));
}

/// `Σ a·w` and `Σ |a|·|w|` in f64 of the unrounded operands.
fn exact(a: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut out, mut bound) = (vec![0.0; m * n], vec![0.0; m * n]);
    for i in 0..m {
        for j in 0..n {
            for kk in 0..k {
                let p = f64::from(a[i * k + kk]) * f64::from(w[j * k + kk]);
                out[i * n + j] += p;
                bound[i * n + j] += p.abs();
            }
        }
    }
    (out, bound)
}

#[test]
fn a_weight_with_a_bias_starts_every_sum_from_it_on_every_kernel() {
    let kinds = available_kernels();
    let mut rng = Rng(33);
    // Row tiles alone and in pairs, strips in whole 2 × 2 blocks that hand over to the next
    // (n ≥ 64) and partial ones, depths within one k block and over several.
    for (m, n, k) in [(1, 20, 33), (37, 130, 45), (70, 64, 300), (33, 100, 64)] {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        let bias = rng.vec(n);
        let rows_of_bias: Vec<f32> = (0..m).flat_map(|_| bias.iter().copied()).collect();
        let (want, bound) = reference(&a, &w, m, n, k);
        for &kind in &kinds {
            let plain = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let biased = PackedWeight::from_f32(&w, n, k, kind)
                .unwrap()
                .with_bias(&bias)
                .unwrap();
            assert!(biased.bytes() > plain.bytes());
            let mut got = vec![f32::NAN; m * n];
            matmul_bf16(&a, m, &biased, &mut got, false).unwrap();
            let (with_bias, bias_bound) = plus_base(&want, &bound, &rows_of_bias);
            assert_close(kind, (m, k, n), &got, &with_bias, &bias_bound);
            // Accumulating adds the bias and the product to what `out` holds.
            let base = rng.vec(m * n);
            let mut summed = base.clone();
            matmul_bf16(&a, m, &biased, &mut summed, true).unwrap();
            let (all, all_bound) = plus_base(&with_bias, &bias_bound, &base);
            assert_close(kind, (m, k, n), &summed, &all, &all_bound);
        }
    }
    let packed = PackedWeight::from_f32(&[1.0; 6], 3, 2, best_kernel()).unwrap();
    assert_eq!(
        packed.with_bias(&[0.5; 2]).unwrap_err(),
        KernelError::BiasLength { n: 3, actual: 2 }
    );
    println!("kernels run: {}", ran(&kinds));
}

#[test]
fn split_products_keep_sixteen_bits_and_bf16_rounded_ones_equal_the_plain_product_on_every_kernel()
{
    let kinds = available_kernels();
    let mut rng = Rng(21);
    // Depths that are and are not whole tiles (each of the three parts is padded to 32), one
    // and several row tiles, whole and partial strips.
    for (m, n, k) in [
        (1, 1, 1),
        (7, 20, 45),
        (37, 64, 192),
        (70, 130, 48),
        (33, 17, 100),
    ] {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
        let (want, bound) = exact(&a, &w, m, n, k);
        let worst = |got: &[f32]| {
            got.iter()
                .zip(&want)
                .zip(&bound)
                .map(|((g, w), b)| (f64::from(*g) - w).abs() / b.max(1e-30))
                .fold(0.0f64, f64::max)
        };
        for (&kind, rounding) in kinds
            .iter()
            .flat_map(|k| [(k, Rounding::Split), (k, Rounding::Bf16)])
        {
            let split = SplitWeight::from_rows(&w, k, n, k, rounding, kind).unwrap();
            assert_eq!(
                (split.n(), split.k(), split.kind(), split.rounding()),
                (n, k, kind, rounding)
            );
            let mut out = vec![0.0; m * n];
            matmul_split_on_this_thread(&a, m, &split, &mut out, false).unwrap();
            let plain = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let mut rough = vec![0.0; m * n];
            matmul_bf16(&a, m, &plain, &mut rough, false).unwrap();
            let err = worst(&out);
            match rounding {
                Rounding::Split => {
                    // The dropped lo·lo term and the rounding of the lo parts: 2^-16 each,
                    // relative.
                    assert!(err < 2f64.powi(-14), "{kind} ({m}, {n}, {k}): {err:e}");
                    // Plain bf16 products are ~2^-9 off on these operands: the test tells
                    // them apart.
                    if k >= 45 {
                        assert!(worst(&rough) > 16.0 * err, "{kind} ({m}, {n}, {k})");
                    }
                }
                // One part is the plain bf16 product of the same operands, bit for bit.
                Rounding::Bf16 => assert_eq!(
                    bits(&out),
                    bits(&rough),
                    "{kind} ({m}, {n}, {k}): bf16-rounded product"
                ),
            }
            println!("  {kind} ({m}, {n}, {k}): {rounding:?} {err:.1e}");
            // The same weight given transposed, or as columns of a wider matrix, packs to the
            // same operand.
            let split_t = SplitWeight::from_k_major_rows(&wt, n, n, k, rounding, kind).unwrap();
            let wide: Vec<f32> = w.chunks(k).flat_map(|r| [r, &[7.0; 3]].concat()).collect();
            let split_w = SplitWeight::from_rows(&wide, k + 3, n, k, rounding, kind).unwrap();
            let mut out_w = vec![0.0; m * n];
            matmul_split_on_this_thread(&a, m, &split_w, &mut out_w, false).unwrap();
            assert_eq!(
                out_w, out,
                "{kind} ({m}, {n}, {k}): strided packing differs"
            );
            let mut out_t = vec![0.0; m * n];
            matmul_split_on_this_thread(&a, m, &split_t, &mut out_t, false).unwrap();
            assert_eq!(
                out_t, out,
                "{kind} ({m}, {n}, {k}): k-major packing differs"
            );
            // A row does not depend on the rows it is multiplied with.
            let mut last = vec![0.0; n];
            matmul_split_on_this_thread(&a[(m - 1) * k..], 1, &split, &mut last, false).unwrap();
            assert_eq!(
                last,
                out[(m - 1) * n..],
                "{kind} ({m}, {n}, {k}): last row alone"
            );
            // A prefix of the columns: exactly those of the whole product (rounded up to whole
            // strips of 16), the rest untouched.
            for columns in [1, n.div_ceil(2), n] {
                let mut prefix = vec![-3.0; m * n];
                matmul_split_columns_on_this_thread(&a, m, &split, columns, &mut prefix).unwrap();
                let written = columns.next_multiple_of(16).min(n);
                for (r, (got, whole)) in prefix.chunks(n).zip(out.chunks(n)).enumerate() {
                    assert_eq!(
                        got[..written],
                        whole[..written],
                        "{kind}: row {r} of {columns}"
                    );
                    assert!(
                        got[written..].iter().all(|&x| x == -3.0),
                        "{kind}: past {columns}"
                    );
                }
            }
            // Accumulating adds the product to what is there.
            let base = rng.vec(m * n);
            let mut sum = base.clone();
            matmul_split_on_this_thread(&a, m, &split, &mut sum, true).unwrap();
            for (((s, b), o), bound) in sum.iter().zip(&base).zip(&out).zip(&bound) {
                let allowed = 1e-5 * (f64::from(b.abs()) + bound) + 1e-30;
                assert!(
                    f64::from((s - (b + o)).abs()) <= allowed,
                    "{kind}: {s} vs {b} + {o}"
                );
            }
        }
    }
    let mut out = vec![0.0; 3];
    let w = SplitWeight::from_rows(&[1.0; 6], 2, 3, 2, Rounding::Split, best_kernel()).unwrap();
    assert!(matches!(
        matmul_split_on_this_thread(&[1.0; 3], 1, &w, &mut out, false),
        Err(KernelError::ActivationLength { .. })
    ));
    for columns in [0, 4] {
        assert!(matches!(
            matmul_split_columns_on_this_thread(&[1.0; 2], 1, &w, columns, &mut out),
            Err(KernelError::Dimension {
                name: "columns",
                ..
            })
        ));
    }
    // Rows that overlap, or a view that ends before its last row, are typed errors.
    assert!(matches!(
        SplitWeight::from_rows(&[1.0; 6], 1, 3, 2, Rounding::Split, best_kernel()),
        Err(KernelError::Dimension {
            name: "row stride",
            ..
        })
    ));
    assert!(matches!(
        SplitWeight::from_k_major_rows(&[1.0; 6], 4, 3, 2, Rounding::Split, best_kernel()),
        Err(KernelError::WeightLength {
            expected: 7,
            actual: 6,
            ..
        })
    ));
    println!("kernels run: {}", ran(&kinds));
}

#[test]
fn strided_split_products_read_columns_of_a_wider_matrix_in_place() {
    let mut rng = Rng(17);
    // (m, k, n, wide, first): a chunk of 64 keys out of 200, an odd chunk, one row.
    for (m, k, n, wide, first) in [
        (40, 64, 48, 200, 64),
        (21, 37, 19, 90, 50),
        (1, 45, 16, 45, 0),
    ] {
        let a = rng.vec(m * wide);
        let w = rng.vec(n * k);
        let base = rng.vec(m * n);
        let gathered: Vec<f32> = a
            .chunks_exact(wide)
            .flat_map(|row| row[first..first + k].iter().copied())
            .collect();
        let kinds = available_kernels();
        for (&kind, rounding) in kinds
            .iter()
            .flat_map(|k| [(k, Rounding::Split), (k, Rounding::Bf16)])
        {
            let split = SplitWeight::from_rows(&w, k, n, k, rounding, kind).unwrap();
            for accumulate in [false, true] {
                let mut want = base.clone();
                matmul_split_on_this_thread(&gathered, m, &split, &mut want, accumulate).unwrap();
                let mut got = base.clone();
                let view = &a[first..first + (m - 1) * wide + k];
                matmul_split_strided_on_this_thread(view, wide, m, &split, &mut got, accumulate)
                    .unwrap();
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "{kind} {rounding:?} m={m} k={k} n={n} stride {wide} from column {first}, accumulate={accumulate}"
                );
            }
        }
    }
    let w = SplitWeight::from_rows(&[1.0; 6], 2, 3, 2, Rounding::Split, best_kernel()).unwrap();
    let mut out = vec![5.0; 2 * 3];
    assert_eq!(
        matmul_split_strided_on_this_thread(&[1.0; 5], 4, 2, &w, &mut out, false).unwrap_err(),
        KernelError::ActivationLength {
            m: 2,
            k: 2,
            expected: 6,
            actual: 5
        }
    );
    assert!(matches!(
        matmul_split_strided_on_this_thread(&[1.0; 6], 1, 2, &w, &mut out, false),
        Err(KernelError::Dimension {
            name: "a_stride",
            ..
        })
    ));
    assert!(matches!(
        matmul_split_strided_on_this_thread(&[1.0; 6], 4, 2, &w, &mut out[..5], false),
        Err(KernelError::OutputLength { .. })
    ));
    assert!(
        out.iter().all(|v| *v == 5.0),
        "out must be untouched on error"
    );
    // (m − 1)·stride + k values are enough: the last row needs no padding after it.
    matmul_split_strided_on_this_thread(&[1.0; 6], 4, 2, &w, &mut out, false).unwrap();
    assert_eq!(out, [2.0; 6]);
}

#[test]
fn uneven_thread_pools_give_the_same_result() {
    let mut rng = Rng(9);
    // 1100 rows: several row blocks per thread, split over rows; 100 rows: split over columns.
    for (m, k, n) in [(1100, 300, 90), (100, 300, 90)] {
        let a = rng.vec(m * k);
        let w = rng.vec(n * k);
        for &kind in &available_kernels() {
            let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let mut out = vec![0.0; m * n];
                pool.install(|| matmul_bf16(&a, m, &packed, &mut out, false))
                    .unwrap();
                out
            };
            let one = run(1);
            for threads in [2, 3] {
                // Each output element is summed in the same order whatever the split, so results are equal.
                assert_eq!(
                    run(threads),
                    one,
                    "{kind} m={m}: {threads} threads differ from 1"
                );
            }
        }
    }
}

#[test]
fn packing_rounds_like_half_and_from_bf16_matches() {
    let (n, k) = (21, 45);
    let mut rng = Rng(13);
    let mut w = rng.vec(n * k);
    // Ties and near-ties of the rounding, both signs, and values that round up into the exponent.
    w[0] = f32::from_bits(0x3F80_8000);
    w[1] = f32::from_bits(0x3F81_8000);
    w[2] = f32::from_bits(0xBF80_8001);
    w[3] = f32::from_bits(0x3FFF_FFFF);
    w[4] = f32::MAX;
    w[5] = 1e-40;
    for kind in available_kernels() {
        let packed = PackedWeight::from_f32(&w, n, k, kind).unwrap();
        let got = packed.to_bf16();
        let want: Vec<bf16> = w.iter().map(|x| bf16::from_f32(*x)).collect();
        assert_eq!(
            got.iter().map(|b| b.to_bits()).collect::<Vec<_>>(),
            want.iter().map(|b| b.to_bits()).collect::<Vec<_>>()
        );
        let again = PackedWeight::from_bf16(&want, n, k, kind).unwrap();
        assert_eq!(again.to_bf16(), got);
        assert_eq!((packed.n(), packed.k(), packed.kind()), (n, k, kind));
        // Padded to 32 columns × 64 k: 2 bytes per padded weight, nothing more.
        assert_eq!(packed.bytes(), 32 * 64 * 2);
    }
}

#[test]
fn model_shapes_pack_to_two_bytes_per_weight() {
    for (k, n) in [(2048usize, 6144usize), (768, 2304), (1024, 3072)] {
        let packed =
            PackedWeight::from_bf16(&vec![bf16::ONE; n * k], n, k, KernelKind::Portable).unwrap();
        assert_eq!(packed.bytes(), n * k * 2, "k={k} n={n}");
    }
}

#[test]
fn wrong_lengths_and_dimensions_are_typed_errors() {
    let kind = best_kernel();
    let w = vec![0.5f32; 6 * 4];
    assert_eq!(
        PackedWeight::from_f32(&w, 6, 5, kind).unwrap_err(),
        KernelError::WeightLength {
            n: 6,
            k: 5,
            expected: 30,
            actual: 24
        }
    );
    assert!(matches!(
        PackedWeight::from_f32(&[], 0, 4, kind),
        Err(KernelError::Dimension {
            name: "n",
            value: 0,
            ..
        })
    ));
    assert!(matches!(
        PackedWeight::from_f32(&[], 4, 0, kind),
        Err(KernelError::Dimension {
            name: "k",
            value: 0,
            ..
        })
    ));
    let packed = PackedWeight::from_f32(&w, 6, 4, kind).unwrap();
    let mut out = vec![7.0f32; 2 * 6];
    assert_eq!(
        matmul_bf16(&[1.0; 7], 2, &packed, &mut out, false).unwrap_err(),
        KernelError::ActivationLength {
            m: 2,
            k: 4,
            expected: 8,
            actual: 7
        }
    );
    assert_eq!(
        matmul_bf16(&[1.0; 8], 2, &packed, &mut out[..11], false).unwrap_err(),
        KernelError::OutputLength {
            m: 2,
            n: 6,
            expected: 12,
            actual: 11
        }
    );
    assert!(matches!(
        matmul_bf16(&[], usize::MAX, &packed, &mut out, false),
        Err(KernelError::Dimension { name: "m", .. })
    ));
    assert!(
        out.iter().all(|v| *v == 7.0),
        "out must be untouched on error"
    );
    matmul_bf16(&[], 0, &packed, &mut [], false).unwrap();
    let message = KernelError::ActivationLength {
        m: 2,
        k: 4,
        expected: 8,
        actual: 7,
    }
    .to_string();
    assert!(
        message.contains("`a`") && message.contains('8') && message.contains('7'),
        "{message}"
    );
}

#[test]
fn detection_agrees_with_the_cpu() {
    let kinds = available_kernels();
    let report = detection_report();
    println!("{report}");
    assert_eq!(kinds.last(), Some(&KernelKind::Portable));
    assert_eq!(kinds.first(), Some(&best_kernel()));
    for kind in KernelKind::ALL {
        let line = report
            .lines()
            .find(|l| l.starts_with(&format!("{kind}:")))
            .unwrap();
        assert_eq!(
            line.starts_with(&format!("{kind}: available")),
            kinds.contains(&kind),
            "{line}"
        );
    }
    #[cfg(target_arch = "x86_64")]
    {
        let cpu_has = std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16");
        assert_eq!(kinds.contains(&KernelKind::Avx512Bf16), cpu_has, "{report}");
    }
    if let Ok(required) = std::env::var("VLA_REQUIRE_KERNELS") {
        for name in required.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            assert!(
                kinds.iter().any(|k| k.as_str() == name),
                "VLA_REQUIRE_KERNELS names {name}, unavailable:\n{report}"
            );
        }
    }
    let unavailable: Vec<_> = KernelKind::ALL
        .into_iter()
        .filter(|k| !kinds.contains(k))
        .collect();
    println!(
        "kernels available: {}; not available here: {}",
        ran(&kinds),
        ran(&unavailable)
    );
    assert_eq!(KernelKind::Amx.to_string(), "amx");
    assert_eq!(KernelKind::Avx512Bf16.to_string(), "avx512_bf16");
    assert_eq!(KernelKind::Portable.to_string(), "portable");
}
