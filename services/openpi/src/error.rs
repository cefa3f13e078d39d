//! The crate's error type: why a frame, an observation, a key-map file or the server failed.
//!
//! What it owns: [`OpenpiError`] and its mapping to the wire [`ErrorCode`] ([`OpenpiError::code`]),
//! done once here so the reply edge in `server` and any metrics agree. Every variant caused by a
//! client's bytes maps to `invalid_request`; a backend's own [`BackendError`] keeps its code; bad
//! configuration and I/O are `internal`. Messages name the key or field, the limit and the value,
//! because the client shows them verbatim (`RuntimeError: Error in inference server: ...`).

use std::path::PathBuf;

use vla_mesh_protocol::ErrorCode;

use crate::backend::BackendError;

/// Everything that can go wrong in this crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OpenpiError {
    /// The msgpack bytes end inside a value.
    #[error(
        "msgpack frame truncated at byte {offset}: {needed} more bytes needed, {remaining} left"
    )]
    Truncated {
        /// Where the value being read starts or continues.
        offset: usize,
        /// Bytes the value declares.
        needed: usize,
        /// Bytes left in the frame.
        remaining: usize,
    },
    /// A marker byte msgpack reserves (0xc1) or an extension type, which openpi never sends.
    #[error("msgpack frame: unsupported marker {marker:#04x} at byte {offset} ({reason})")]
    UnsupportedMarker {
        /// The marker byte.
        marker: u8,
        /// Its position.
        offset: usize,
        /// What it is.
        reason: &'static str,
    },
    /// Nesting deeper than the decoder allows.
    #[error("msgpack frame nests deeper than the limit of {limit} levels")]
    TooDeep {
        /// The configured depth limit.
        limit: usize,
    },
    /// More values than the decoder allows in one frame.
    #[error("msgpack frame holds more than the limit of {limit} values")]
    TooManyValues {
        /// The configured value limit.
        limit: usize,
    },
    /// Bytes after the top-level value.
    #[error(
        "msgpack frame has {remaining} trailing bytes after its value (ends at byte {offset})"
    )]
    TrailingBytes {
        /// End of the value.
        offset: usize,
        /// Bytes after it.
        remaining: usize,
    },
    /// Text that is not valid UTF-8 / Unicode.
    #[error("{what}: invalid text: {reason}")]
    InvalidText {
        /// Which string.
        what: String,
        /// Why.
        reason: String,
    },
    /// A `__ndarray__` / `__npgeneric__` map with a missing or mistyped field.
    #[error("numpy value `{what}`: field `{field}` {reason}")]
    NumpyField {
        /// The key the array sits under.
        what: String,
        /// `data`, `dtype` or `shape`.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// A dtype string this endpoint does not accept.
    #[error("array `{what}`: dtype `{dtype}` is not accepted: {reason}")]
    UnsupportedDtype {
        /// Which array.
        what: String,
        /// The dtype string sent.
        dtype: String,
        /// Why.
        reason: String,
    },
    /// An array whose byte count does not match dtype × shape.
    #[error("array `{what}` ({dtype}, shape {shape:?}) needs {expected} bytes, got {actual}")]
    ArrayBytes {
        /// Which array.
        what: String,
        /// Its dtype string.
        dtype: String,
        /// Its shape.
        shape: Vec<usize>,
        /// product(shape) × item size.
        expected: usize,
        /// Bytes sent.
        actual: usize,
    },
    /// A shape whose element count overflows.
    #[error("array `{what}`: shape {shape:?} overflows the address space")]
    ShapeOverflow {
        /// Which array.
        what: String,
        /// The shape sent.
        shape: Vec<usize>,
    },
    /// The frame's top level is not a dict.
    #[error("observation must be a dict, got {found}")]
    NotADict {
        /// What it was.
        found: String,
    },
    /// A key the mapping needs is absent.
    #[error("observation key `{key}` is missing (needed for {needed_for}); the observation has {available:?}")]
    MissingKey {
        /// The key path, `/`-joined when nested.
        key: String,
        /// The model camera, field or prompt it maps to.
        needed_for: String,
        /// The keys present at that level.
        available: Vec<String>,
    },
    /// Keys the mapping neither uses nor ignores (with `extra_keys: reject`).
    #[error("observation keys {keys:?} are not in the key map (map or ignore them, or set extra_keys: ignore)")]
    UnknownKeys {
        /// Their paths.
        keys: Vec<String>,
    },
    /// A value of the wrong kind under a key.
    #[error("observation key `{key}`: expected {expected}, got {found}")]
    WrongType {
        /// The key path.
        key: String,
        /// What the mapping needs.
        expected: String,
        /// What was sent.
        found: String,
    },
    /// An image array with an unusable shape.
    #[error("image `{key}`: shape {shape:?} {reason}")]
    ImageShape {
        /// The key path.
        key: String,
        /// The shape sent.
        shape: Vec<usize>,
        /// What is wrong.
        reason: String,
    },
    /// A state slice past the end of the vector.
    #[error("state `{key}` has {len} values, but field `{field}` takes [{start}, {end})")]
    SliceOutOfRange {
        /// The key path.
        key: String,
        /// The model field.
        field: String,
        /// Slice start.
        start: usize,
        /// Slice end (exclusive).
        end: usize,
        /// Vector length.
        len: usize,
    },
    /// A NaN or infinite state value.
    #[error("state `{key}`: value {value} at index {index} is not finite")]
    NonFinite {
        /// The key path.
        key: String,
        /// Index in the flattened vector.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The key-map file could not be read.
    #[error("key map {path}: {source}")]
    ConfigRead {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The key-map YAML does not parse into the schema.
    #[error("key map {path}: {source}")]
    ConfigParse {
        /// The file (or `<inline>`).
        path: PathBuf,
        /// The YAML error, with its line and column.
        source: serde_yaml::Error,
    },
    /// A key-map value that parses but makes no sense.
    #[error("key map: `{field}` = {value}: {reason}")]
    ConfigInvalid {
        /// The setting.
        field: String,
        /// Its value.
        value: String,
        /// Why it is refused.
        reason: String,
    },
    /// An action chunk whose values do not fill its shape.
    #[error("action chunk [{horizon}, {action_dim}] cannot hold {values} values")]
    ChunkShape {
        /// Timesteps.
        horizon: usize,
        /// Values per step.
        action_dim: usize,
        /// Values (or a row's length) given.
        values: usize,
    },
    /// The backend failed.
    #[error(transparent)]
    Backend(#[from] BackendError),
    /// A reply could not be encoded.
    #[error("encoding the reply: {reason}")]
    Encode {
        /// Why.
        reason: String,
    },
    /// Socket I/O outside one connection (binding, accepting).
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The I/O error.
        source: std::io::Error,
    },
}

impl OpenpiError {
    /// The wire error class.
    pub fn code(&self) -> ErrorCode {
        match self {
            Self::Backend(e) => e.code,
            Self::ConfigRead { .. }
            | Self::ConfigParse { .. }
            | Self::ConfigInvalid { .. }
            | Self::ChunkShape { .. }
            | Self::Encode { .. }
            | Self::Io { .. } => ErrorCode::Internal,
            _ => ErrorCode::InvalidRequest,
        }
    }
}

/// This crate's result type.
pub type Result<T, E = OpenpiError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_faults_are_invalid_request_and_backend_codes_pass_through() {
        let e = OpenpiError::MissingKey {
            key: "observation/image".into(),
            needed_for: "camera scene_right_0".into(),
            available: vec!["prompt".into()],
        };
        assert_eq!(e.code(), ErrorCode::InvalidRequest);
        assert!(e.to_string().contains("observation/image"));
        let b: OpenpiError = BackendError::new(ErrorCode::Unavailable, "no llm worker").into();
        assert_eq!(b.code(), ErrorCode::Unavailable);
        let c = OpenpiError::ConfigInvalid {
            field: "cameras".into(),
            value: "[]".into(),
            reason: "x".into(),
        };
        assert_eq!(c.code(), ErrorCode::Internal);
    }
}
