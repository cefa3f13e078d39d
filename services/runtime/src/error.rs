//! The runtime's one error type.
//!
//! Every failure a caller can cause (a bad file, a bad tensor, a bad request) is a variant that
//! names what was wrong: the file, the tensor key or config field, what was expected and what was
//! found. Nothing in the runtime panics on outside input; these errors are how it says no.

use std::path::PathBuf;

/// Everything that can go wrong when loading a model or running it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RuntimeError {
    /// A file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be written.
    #[error("cannot write {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A safetensors file is malformed.
    #[error("{path}: not a valid safetensors file: {message}")]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// The parser's reason.
        message: String,
    },
    /// A weight the model needs is absent from the checkpoint.
    #[error("missing tensor `{key}` in the checkpoint")]
    MissingTensor {
        /// Full key, as vla_foundry names it.
        key: String,
    },
    /// A weight has the wrong shape for the configured architecture.
    #[error("tensor `{key}` has shape {actual:?}, but the config implies {expected:?}")]
    ShapeMismatch {
        /// Full key.
        key: String,
        /// Shape the config implies.
        expected: Vec<usize>,
        /// Shape found in the file.
        actual: Vec<usize>,
    },
    /// A weight is stored in a dtype the runtime does not read.
    #[error("tensor `{key}` has dtype {dtype}; supported are f32, bf16 and f16")]
    UnsupportedDtype {
        /// Full key.
        key: String,
        /// The dtype found.
        dtype: String,
    },
    /// A bf16 kernel refused a weight (a dimension past its limits) or cannot run on this
    /// machine.
    #[error("tensor `{key}`: {source}")]
    Kernel {
        /// Full key of the weight being packed, or the layer being run.
        key: String,
        /// The kernel crate's reason.
        #[source]
        source: vla_kernels::KernelError,
    },
    /// A config file could not be parsed at all.
    #[error("{path}: {message}")]
    ConfigParse {
        /// The file.
        path: PathBuf,
        /// The YAML parser's reason.
        message: String,
    },
    /// A config value is unknown, out of range or inconsistent with another.
    #[error("config `{field}`: {message}")]
    Config {
        /// Dotted path of the field, as in config.yaml.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A request's input tensor is missing, misshapen or out of range.
    #[error("input `{name}`: {message}")]
    InvalidInput {
        /// The tensor's name, as in the golden inputs.safetensors.
        name: String,
        /// What is wrong with it.
        message: String,
    },
}

impl RuntimeError {
    pub(crate) fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        RuntimeError::Config {
            field: field.into(),
            message: message.into(),
        }
    }

    pub(crate) fn input(name: impl Into<String>, message: impl Into<String>) -> Self {
        RuntimeError::InvalidInput {
            name: name.into(),
            message: message.into(),
        }
    }
}
