//! The crate's one error type.
//!
//! Owns [`KernelError`]: every way packing weights, running a product or measuring a ceiling can be
//! refused. Messages name the operand (`a`, `w`, `out`), the limit and the value given, so the runtime
//! can pass them on unchanged with the Linear's tensor key prepended. Nothing here panics; the checks run before any allocation.

use crate::KernelKind;

/// Why a weight could not be packed or a product could not run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum KernelError {
    /// The weight slice does not hold `n × k` elements.
    #[error("weight `w` has {actual} elements, expected n×k = {n}×{k} = {expected}")]
    WeightLength {
        /// Output features (rows of the PyTorch weight).
        n: usize,
        /// Input features (columns of the PyTorch weight).
        k: usize,
        /// `n × k`.
        expected: usize,
        /// Length of the slice given.
        actual: usize,
    },
    /// A bias does not hold one value per output feature.
    #[error("bias has {actual} elements, expected one per output feature: {n}")]
    BiasLength {
        /// Output features of the packed weight.
        n: usize,
        /// Length of the slice given.
        actual: usize,
    },
    /// The activation slice does not hold `m × k` elements.
    #[error("activation `a` has {actual} elements, expected m×k = {m}×{k} = {expected}")]
    ActivationLength {
        /// Rows of the activation.
        m: usize,
        /// Input features of the packed weight.
        k: usize,
        /// `m × k`.
        expected: usize,
        /// Length of the slice given.
        actual: usize,
    },
    /// The output slice does not hold `m × n` elements.
    #[error("output `out` has {actual} elements, expected m×n = {m}×{n} = {expected}")]
    OutputLength {
        /// Rows of the activation.
        m: usize,
        /// Output features of the packed weight.
        n: usize,
        /// `m × n`.
        expected: usize,
        /// Length of the slice given.
        actual: usize,
    },
    /// A dimension is zero or larger than the kernels' index arithmetic allows.
    #[error("dimension `{name}` is {value}, must be between {min} and {max}")]
    Dimension {
        /// Which dimension (`n`, `k` or `m`).
        name: &'static str,
        /// The value given.
        value: usize,
        /// Smallest value accepted.
        min: usize,
        /// Largest value accepted.
        max: usize,
    },
    /// The requested kernel cannot run on this machine.
    #[error("kernel `{kind}` is not available on this machine: {reason}")]
    Unavailable {
        /// The kernel asked for.
        kind: KernelKind,
        /// What detection found missing (CPU flag, OS permission, architecture).
        reason: String,
    },
    /// No ceiling could be measured ([`crate::measure_ceiling`], [`crate::measure_read_bandwidth`]):
    /// the unit has no instruction to time (the portable kernel), the buffer could not be
    /// allocated, or the threads could not be started.
    #[error("no arithmetic ceiling measured for {unit}: {reason}")]
    NoCeiling {
        /// The unit asked for.
        unit: String,
        /// Why.
        reason: String,
    },
    /// The f32 kernel was called on a machine without AVX-512F.
    #[error("the f32 kernel needs AVX-512F, which this machine lacks")]
    F32Unavailable,
}
