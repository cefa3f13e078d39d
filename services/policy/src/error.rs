//! The crate's one error type.
//!
//! Every fallible function in `vla-policy` returns [`PolicyError`]. Variants are grouped by the
//! stage that raises them (config files, normalizer, poses, images, prompt, adapter) and each
//! message names the file, field or tensor involved, the limit and the value seen, so that a
//! robot operator can fix a checkpoint folder from the message alone.
//!
//! The model call made by the adapter is the one place where a foreign error enters; it is kept
//! generic in [`StepError`] instead of being boxed, so the mesh client keeps its own error codes.

use std::path::PathBuf;

/// Everything that can go wrong between a robot observation and the model tensors.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// A config or stats file could not be read from disk.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file that failed.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is larger than this crate accepts for its kind.
    #[error("{path} is {size} bytes, over the {limit}-byte limit for this file")]
    FileTooLarge {
        /// The file that was refused.
        path: PathBuf,
        /// Its size.
        size: u64,
        /// The limit for this kind of file.
        limit: u64,
    },
    /// A YAML or JSON document did not parse into the expected structure. `message` carries the
    /// parser's path to the offending key (e.g. `field_configs.x.method: unknown variant`).
    #[error("{file}: {message}")]
    Config {
        /// Which config file (or section) was being parsed.
        file: String,
        /// The parser's message, including the key path.
        message: String,
    },
    /// A required key is absent from a config file.
    #[error("{file}: missing required field `{field}`")]
    MissingConfigField {
        /// Which config file.
        file: String,
        /// The dotted key that is missing.
        field: String,
    },
    /// A config value is outside what the reference code accepts.
    #[error("{file}: field `{field}` has invalid value {value}: {reason}")]
    InvalidConfigValue {
        /// Which config file.
        file: String,
        /// The dotted key.
        field: String,
        /// The value given, rendered for humans.
        value: String,
        /// What was expected.
        reason: String,
    },

    /// A field that must be normalized, or whose width is needed, has no entry in stats.json.
    #[error("stats.json has no entry for field `{field}`")]
    MissingStatsField {
        /// The field name.
        field: String,
    },
    /// A field's stats entry lacks a key its normalization method needs.
    #[error("stats.json entry `{field}` lacks `{key}`, needed by method {method}")]
    MissingStatsKey {
        /// The field name.
        field: String,
        /// The missing statistic, e.g. `percentile_99_per_timestep`.
        key: String,
        /// The normalization method that needs it.
        method: String,
    },
    /// A field's statistics have inconsistent shapes.
    #[error("stats.json entry `{field}`.`{key}`: {reason}")]
    BadStatsShape {
        /// The field name.
        field: String,
        /// The statistic.
        key: String,
        /// What is inconsistent.
        reason: String,
    },
    /// A field name is neither configured for normalization nor present in stats.json.
    #[error("unknown field `{field}`: not in include_fields and not in stats.json")]
    UnknownField {
        /// The name asked for.
        field: String,
    },
    /// A tensor's time window cannot be aligned with the per-timestep statistics.
    #[error(
        "field `{field}`: a {timesteps}-step window with anchor {anchor:?} needs stats rows \
         [{start}, {end}) around stats anchor {stats_anchor:?}, but the stats have {stats_timesteps} rows"
    )]
    WindowOutOfRange {
        /// The field name.
        field: String,
        /// Timesteps in the tensor.
        timesteps: usize,
        /// Anchor index inside the tensor, if one was given.
        anchor: Option<usize>,
        /// Anchor index inside the stats (lowdim_past_timesteps), if configured.
        stats_anchor: Option<usize>,
        /// First stats row needed (may be negative).
        start: i64,
        /// One past the last stats row needed.
        end: i64,
        /// Rows the stats have.
        stats_timesteps: usize,
    },
    /// A tensor handed to this crate has the wrong number of elements.
    #[error("{what}: expected {expected} values, got {actual}")]
    ShapeMismatch {
        /// Which tensor or field.
        what: String,
        /// Expected element count.
        expected: usize,
        /// Actual element count.
        actual: usize,
    },

    /// A 4×4 pose matrix could not be inverted.
    #[error("reference pose matrix is singular (zero pivot in column {column})")]
    SingularMatrix {
        /// Column where elimination found no usable pivot.
        column: usize,
    },

    /// An encoded image could not be decoded.
    #[error("image `{what}`: cannot decode: {message}")]
    ImageDecode {
        /// Camera or slot name.
        what: String,
        /// The decoder's message.
        message: String,
    },
    /// An image's format is not one this crate accepts.
    #[error("image `{what}`: unsupported format: {reason}")]
    ImageFormat {
        /// Camera or slot name.
        what: String,
        /// What is unsupported.
        reason: String,
    },
    /// A raw image buffer does not match its declared size.
    #[error("image `{what}`: {width}x{height}x{channels} needs {expected} bytes, got {actual}")]
    ImageSize {
        /// Camera or slot name.
        what: String,
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// Declared channels.
        channels: u32,
        /// Bytes the declaration implies.
        expected: u64,
        /// Bytes received.
        actual: u64,
    },
    /// An image has a channel count other than the accepted ones.
    #[error("image `{what}`: {channels} channels, expected {expected}")]
    ImageChannels {
        /// Camera or slot name.
        what: String,
        /// Channels seen.
        channels: u32,
        /// Channels accepted.
        expected: String,
    },
    /// An image dimension is zero or above the configured limit.
    #[error("image `{what}`: size {width}x{height} outside 1..={limit} per side")]
    ImageDimensions {
        /// Camera or slot name.
        what: String,
        /// Width.
        width: u64,
        /// Height.
        height: u64,
        /// Largest side accepted.
        limit: u64,
    },
    /// An image resizing or processor option the reference supports but this crate does not.
    #[error("unsupported image option {option}: {reason}")]
    UnsupportedImageOption {
        /// The option, e.g. `image_resizing_method=resize_fit`.
        option: String,
        /// Why it is refused.
        reason: String,
    },

    /// A processor file is missing from the processor folder.
    #[error("processor folder {dir}: missing {file}")]
    MissingProcessorFile {
        /// The folder searched.
        dir: PathBuf,
        /// The file that was expected.
        file: String,
    },
    /// The tokenizer failed to load or encode.
    #[error("tokenizer: {message}")]
    Tokenizer {
        /// The tokenizer library's message.
        message: String,
    },
    /// The chat template failed to compile or render.
    #[error("chat template: {message}")]
    ChatTemplate {
        /// The template engine's message.
        message: String,
    },
    /// The rendered prompt's `<image>` placeholders do not match the images given.
    #[error("prompt has {placeholders} `{token}` placeholders but {images} images were given")]
    ImagePlaceholderMismatch {
        /// The placeholder token.
        token: String,
        /// Placeholders found in the rendered text.
        placeholders: usize,
        /// Images supplied.
        images: usize,
    },
    /// A special token the processor needs is not in the tokenizer's vocabulary.
    #[error("tokenizer has no id for special token `{token}`")]
    MissingSpecialToken {
        /// The token text.
        token: String,
    },

    /// An observation lacks a pose, gripper or camera a configured field reads.
    #[error("observation has no {kind} `{name}` (needed by field `{field}`)")]
    MissingObservation {
        /// `pose`, `gripper` or `joint_position`.
        kind: &'static str,
        /// The robot or gripper name looked up.
        name: String,
        /// The field that needs it.
        field: String,
    },
    /// A field name does not follow the `robot__<type>__<kind>__...` layout the mapping needs.
    #[error("field `{field}` cannot be mapped to the robot interface: {reason}")]
    UnmappableField {
        /// The field name.
        field: String,
        /// Why it does not map.
        reason: String,
    },
    /// The model returned a chunk of the wrong shape.
    #[error("model returned {actual} values; expected a multiple of action_dim {action_dim} with at most {max_timesteps} timesteps")]
    BadModelOutput {
        /// Values returned.
        actual: usize,
        /// Action dimension.
        action_dim: usize,
        /// Timesteps the buffer holds.
        max_timesteps: usize,
    },
    /// `step` was called on a session that has never seen an observation to reset from.
    #[error("policy session used before reset")]
    NotReset,
    /// An action was asked for while the replan this step started was never applied.
    #[error("this step replans: apply the decoded chunk before executing an action")]
    ReplanPending,
}

/// The error of one adapter step: either this crate's own, or the model call's.
#[derive(Debug, thiserror::Error)]
pub enum StepError<E> {
    /// Observation handling, pre- or post-processing failed.
    #[error(transparent)]
    Policy(#[from] PolicyError),
    /// The model call itself failed. The observation has been absorbed, but the action buffer
    /// and the open-loop counter are unchanged, so the next step replans again.
    #[error("model call failed: {0}")]
    Model(E),
}

/// Shorthand for results in this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
