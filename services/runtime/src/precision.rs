//! Compute precision: f32 throughout, or bf16 products over f32 everything-else.
//!
//! Owns [`Precision`] and the choice of bf16 kernel. In: a precision name (`"f32"`, `"bf16"`),
//! the CPU (through `vla_kernels`' detection) and the optional `VLA_BF16_KERNEL` environment
//! variable. Out: the precision a [`Weights`](crate::weights::Weights) view carries to every
//! loader, and the [`KernelKind`] that bf16 Linear layers are packed for.
//!
//! `Bf16` implements spec foundry-vla.md §"Precision" ("amp_bf16": autocast bf16 at inference):
//! the operations torch's CPU autocast runs in bf16 — Linear and the patch convolution — multiply
//! bf16-rounded activations by bf16 weights with f32 accumulation. Everything autocast leaves in
//! f32 stays f32 here: LayerNorm, softmax, activation functions, the residual streams, the
//! sampler state, embedding lookups and the time table. Attention's two products over long
//! sequences are bf16 ones, as under autocast: plain bf16 products on the stage's kernel in
//! Foundry-VLA, and on AMX split-bf16 products of about 16 significand bits in the VAT, whose
//! golden drift plain ones doubled ([`Products`](crate::layers::attention::Products)); short
//! sequences' attention is f32. Linear outputs and biases stay f32 (torch rounds them to bf16),
//! so this path sits closer to the fp32 reference than torch's own autocast does. Both precisions compute the activations (GELU,
//! SiLU), the softmax and LayerNorm the same way, in f32 with the vectorised forms of
//! [`layers::fastmath`](crate::layers::fastmath). `F32` is the default everywhere.
//!
//! The kernel is detected once per process: the best available one (AMX, then AVX-512 BF16, then
//! portable), or the one `VLA_BF16_KERNEL` names (`amx`, `avx512_bf16`, `portable`). A test that
//! wants a particular kernel for one model asks its weight view for it
//! ([`Weights::with_kernel`](crate::weights::Weights::with_kernel)), which touches no global state.

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

pub use vla_kernels::{Ceiling, KernelKind, Unit};

/// What the f32 path's Linear products run on here: `"avx512f"` (the packed kernel of
/// [`vla_kernels::matmul_f32`]) or `"faer"` on CPUs without AVX-512F.
pub fn f32_kernel() -> &'static str {
    if vla_kernels::f32_kernel_available() {
        "avx512f"
    } else {
        "faer"
    }
}

use crate::{Result, RuntimeError};

/// Environment variable that overrides the detected bf16 kernel (`amx`, `avx512_bf16`,
/// `portable`); read once, on the first bf16 load.
pub const KERNEL_ENV: &str = "VLA_BF16_KERNEL";

/// The arithmetic a loaded model runs its products in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Precision {
    /// Exact f32 everywhere (faer products); the golden fixtures' chain.
    #[default]
    F32,
    /// bf16 Linear and patch-embedding products with f32 accumulation; the rest in f32.
    Bf16,
}

impl Precision {
    /// The stable name: `"f32"` or `"bf16"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Precision {
    type Err = RuntimeError;

    /// `"f32"` or `"bf16"` (ASCII case ignored).
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "f32" => Ok(Precision::F32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(RuntimeError::config(
                "precision",
                format!("`{s}` is not a precision; expected `f32` or `bf16`"),
            )),
        }
    }
}

/// The kernel bf16 layers are packed for unless a view asks for another: `VLA_BF16_KERNEL` when
/// set, else the best one this machine runs. Detected once; an unknown or unavailable name in the
/// variable is an error on every bf16 load (never a silent fallback).
pub fn bf16_kernel() -> Result<KernelKind> {
    static CHOICE: OnceLock<std::result::Result<KernelKind, String>> = OnceLock::new();
    CHOICE
        .get_or_init(|| match std::env::var(KERNEL_ENV) {
            Ok(name) if !name.trim().is_empty() => parse_kernel(name.trim()),
            _ => Ok(vla_kernels::best_kernel()),
        })
        .clone()
        .map_err(|message| RuntimeError::config(KERNEL_ENV, message))
}

/// Parses a kernel name and checks that it runs here.
fn parse_kernel(name: &str) -> std::result::Result<KernelKind, String> {
    let kind = KernelKind::ALL
        .into_iter()
        .find(|k| k.as_str().eq_ignore_ascii_case(name))
        .ok_or_else(|| {
            let names: Vec<&str> = KernelKind::ALL.iter().map(|k| k.as_str()).collect();
            format!(
                "unknown kernel `{name}`; expected one of {}",
                names.join(", ")
            )
        })?;
    if vla_kernels::available_kernels().contains(&kind) {
        Ok(kind)
    } else {
        Err(format!(
            "kernel `{kind}` cannot run on this machine ({})",
            one_line(&vla_kernels::detection_report())
        ))
    }
}

/// The arithmetic ceiling of `precision`'s products on this CPU, measured now on `threads` threads
/// at once ([`vla_kernels::measure_ceiling`]): the AVX-512 FMA for f32, and for bf16 the best
/// bf16 unit here, whichever kernel a model was told to use, since that is what the CPU allows.
/// The error says why there is none: no AVX-512F, or no bf16 unit beyond the portable kernel.
pub fn arithmetic_ceiling(
    precision: Precision,
    threads: usize,
) -> std::result::Result<Ceiling, vla_kernels::KernelError> {
    let unit = match precision {
        Precision::F32 => Unit::F32Fma,
        Precision::Bf16 => Unit::Bf16(vla_kernels::best_kernel()),
    };
    vla_kernels::measure_ceiling(unit, threads)
}

/// The threads the runtime's products are split over (the default rayon pool's, sized by
/// `RAYON_NUM_THREADS`), which is what [`arithmetic_ceiling`] should be measured on to bound them.
pub fn compute_threads() -> usize {
    rayon::current_num_threads()
}

/// Every kernel this machine can run, best first (always ends with the portable one).
pub fn available_kernels() -> Vec<KernelKind> {
    vla_kernels::available_kernels()
}

/// One line for logs and metrics: the kernel bf16 loads use (or why none can be chosen), and what
/// detection found for every kernel, e.g.
/// `bf16 kernel amx (detected); amx: available; avx512_bf16: available; portable: available (AVX2 build)`.
pub fn kernel_report() -> String {
    let chosen = match bf16_kernel() {
        Ok(kind) => {
            let how = match std::env::var(KERNEL_ENV) {
                Ok(v) if !v.trim().is_empty() => format!("from {KERNEL_ENV}"),
                _ => "detected".to_owned(),
            };
            format!("bf16 kernel {kind} ({how})")
        }
        Err(e) => format!("bf16 kernel unusable: {e}"),
    };
    let report = vla_kernels::detection_report();
    let detection: Vec<&str> = report.lines().filter(|l| !l.starts_with("best:")).collect();
    format!("{chosen}; {}", detection.join("; "))
}

fn one_line(report: &str) -> String {
    report.lines().collect::<Vec<_>>().join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_config_errors() {
        for p in [Precision::F32, Precision::Bf16] {
            assert_eq!(p.to_string().parse::<Precision>().unwrap(), p);
        }
        assert_eq!("BF16".parse::<Precision>().unwrap(), Precision::Bf16);
        assert_eq!(Precision::default(), Precision::F32);
        match "fp8".parse::<Precision>() {
            Err(RuntimeError::Config { field, message }) => {
                assert_eq!(field, "precision");
                assert!(message.contains("fp8"), "{message}");
            }
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn kernel_names_parse_and_unknown_ones_are_refused() {
        assert_eq!(parse_kernel("portable"), Ok(KernelKind::Portable));
        assert_eq!(parse_kernel("PORTABLE"), Ok(KernelKind::Portable));
        let err = parse_kernel("tpu").unwrap_err();
        assert!(err.contains("tpu") && err.contains("avx512_bf16"), "{err}");
    }

    #[test]
    fn the_report_names_the_chosen_kernel_and_every_kernel() {
        let report = kernel_report();
        assert!(!report.contains('\n'), "{report}");
        for kind in KernelKind::ALL {
            assert!(report.contains(kind.as_str()), "{report}");
        }
        assert!(report.starts_with("bf16 kernel"), "{report}");
    }
}
