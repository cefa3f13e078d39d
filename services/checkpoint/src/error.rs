//! The crate's one error type, [`CheckpointError`].
//!
//! Every failure of reading a `.pt` file (the zip container, the pickle program inside it, the
//! tensors it describes) and of writing safetensors maps to one variant here. Messages name the
//! file, zip entry, tensor or pickle offset involved, and, for limits, the limit and the value
//! found, so a user can tell a corrupt download from an unsupported checkpoint without a debugger.
//! Nothing in this crate panics on untrusted input; it returns one of these instead.

use std::path::PathBuf;

/// Everything that can go wrong while reading a torch checkpoint or writing safetensors.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// The operating system refused a file operation.
    #[error("{op} {path}: {source}")]
    Io {
        /// What was being done (`open`, `read`, `rename`, ...).
        op: &'static str,
        /// The file involved.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },

    /// The file is not a zip archive, so not the torch.save zip format.
    #[error("{path} is not a zip archive (torch.save zip format expected): {source}")]
    NotAZip {
        /// The file involved.
        path: PathBuf,
        /// What the zip reader reported.
        source: zip::result::ZipError,
    },

    /// The file starts like the pre-1.6 torch.save format (a bare pickle stream), which this
    /// crate does not read.
    #[error("{path} uses the legacy (pre-zip) torch.save format; re-save it with torch >= 1.6")]
    LegacyFormat {
        /// The file involved.
        path: PathBuf,
    },

    /// The zip reader failed on one entry (bad header, checksum, unsupported compression).
    #[error("zip entry {entry:?}: {source}")]
    Zip {
        /// The entry name.
        entry: String,
        /// What the zip reader reported.
        source: zip::result::ZipError,
    },

    /// Reading an entry's bytes failed (includes CRC mismatches and truncated data).
    #[error("reading zip entry {entry:?}: {source}")]
    EntryRead {
        /// The entry name.
        entry: String,
        /// The underlying error.
        source: std::io::Error,
    },

    /// No `<root>/data.pkl` entry: the archive is not a torch checkpoint.
    #[error("no <root>/data.pkl entry among the archive's {entries} entries")]
    MissingDataPkl {
        /// How many entries the archive has.
        entries: usize,
    },

    /// Several top-level folders hold a `data.pkl`, so the checkpoint root is ambiguous.
    #[error("several folders hold a data.pkl: {roots:?}")]
    AmbiguousRoot {
        /// The candidate root folders.
        roots: Vec<String>,
    },

    /// The `byteorder` entry says the storages are not little-endian.
    #[error("storages are stored {found:?}-endian; only little-endian checkpoints are supported")]
    UnsupportedByteOrder {
        /// The content of the `byteorder` entry.
        found: String,
    },

    /// An entry declares more bytes than the configured limit.
    #[error("zip entry {entry:?} is {size} bytes, over the limit of {limit} bytes")]
    EntryTooLarge {
        /// The entry name.
        entry: String,
        /// Its declared uncompressed size.
        size: u64,
        /// The limit in force.
        limit: u64,
    },

    /// An entry yielded a different number of bytes than its header declares (a zip bomb or a
    /// truncated/corrupt archive).
    #[error("zip entry {entry:?} declares {declared} bytes but holds {}", describe_actual(.actual))]
    EntrySizeMismatch {
        /// The entry name.
        entry: String,
        /// The size in the zip header.
        declared: u64,
        /// The size actually read, `None` when it inflated past the declared size.
        actual: Option<u64>,
    },

    /// The pickle program ended in the middle of an opcode's argument.
    #[error("pickle truncated at offset {offset}: opcode {opcode:#04x} needs {needed} more bytes, {remaining} left")]
    PickleTruncated {
        /// Offset of the opcode.
        offset: usize,
        /// The opcode byte.
        opcode: u8,
        /// Bytes the argument needs.
        needed: u64,
        /// Bytes left in the input.
        remaining: usize,
    },

    /// The pickle program ended without a STOP opcode.
    #[error("pickle ended at offset {offset} without STOP")]
    PickleNoStop {
        /// Length of the input.
        offset: usize,
    },

    /// An opcode this reader does not implement (or not a pickle opcode at all).
    #[error("unknown or unsupported pickle opcode {opcode:#04x} at offset {offset}")]
    UnknownOpcode {
        /// Offset of the opcode.
        offset: usize,
        /// The opcode byte.
        opcode: u8,
    },

    /// An opcode needed more stack items (or a MARK) than there were.
    #[error("pickle opcode {opcode} at offset {offset}: {problem}")]
    PickleStack {
        /// Offset of the opcode.
        offset: usize,
        /// The opcode's name.
        opcode: &'static str,
        /// What was missing or wrong.
        problem: String,
    },

    /// A BINGET referred to a memo slot that was never filled.
    #[error("pickle offset {offset}: memo slot {index} is empty")]
    MemoMissing {
        /// Offset of the opcode.
        offset: usize,
        /// The memo index.
        index: u64,
    },

    /// A size or count limit of the pickle reader was exceeded.
    #[error("pickle offset {offset}: {what} exceeds the limit of {limit} (found {found})")]
    PickleLimit {
        /// Offset of the opcode (or of the input end for resolution limits).
        offset: usize,
        /// Which limit (`stack depth`, `memo entries`, `nesting depth`, ...).
        what: &'static str,
        /// The limit in force.
        limit: u64,
        /// The value that exceeded it.
        found: u64,
    },

    /// An opcode argument is malformed (bad UTF-8, a GLOBAL line without a newline, ...).
    #[error("pickle opcode {opcode} at offset {offset}: {problem}")]
    PickleArgument {
        /// Offset of the opcode.
        offset: usize,
        /// The opcode's name.
        opcode: &'static str,
        /// What is wrong with it.
        problem: String,
    },

    /// The checkpoint's top-level object is not what the requested key selection needs.
    #[error("top-level object is {found}, expected a dict")]
    TopLevelNotDict {
        /// A short description of what was found.
        found: String,
    },

    /// The requested top-level key is not in the checkpoint dict.
    #[error("top-level key {key:?} not found; the checkpoint has {available:?}")]
    TopLevelKeyMissing {
        /// The key asked for.
        key: String,
        /// The keys present.
        available: Vec<String>,
    },

    /// Automatic selection could not decide which top-level entry is the state dict.
    #[error("cannot pick a state dict automatically: {reason}; top-level keys are {available:?}")]
    StateDictNotFound {
        /// Why (both `state_dict` and `ema_state_dict`, or neither and not a dict of tensors).
        reason: String,
        /// The keys present.
        available: Vec<String>,
    },

    /// A state-dict key is not a string.
    #[error("state dict entry #{index} has a non-string key ({found})")]
    NonStringKey {
        /// Position in the dict.
        index: usize,
        /// A description of the key.
        found: String,
    },

    /// A state-dict value is not a tensor, or is a tensor built in a way this crate does not read.
    #[error("tensor {tensor:?}: {problem}")]
    NotATensor {
        /// The state-dict key.
        tensor: String,
        /// What was found instead, or what is malformed.
        problem: String,
    },

    /// A tensor's storage type is not one of the supported `torch.*Storage` classes.
    #[error("tensor {tensor:?}: unsupported storage type {storage_type}")]
    UnsupportedStorage {
        /// The state-dict key.
        tensor: String,
        /// `module.name` of the storage class.
        storage_type: String,
    },

    /// Two tensors view the same storage but disagree on its dtype.
    #[error("storage {key:?} is used as both {first} and {second}")]
    StorageDtypeConflict {
        /// The storage key.
        key: String,
        /// The dtype of the first use.
        first: String,
        /// The dtype of the conflicting use.
        second: String,
    },

    /// The zip has no entry for a storage a tensor refers to.
    #[error("tensor {tensor:?}: storage entry {entry:?} is not in the archive")]
    MissingStorage {
        /// The first tensor that uses the storage.
        tensor: String,
        /// The zip entry name looked for.
        entry: String,
    },

    /// The storage entry's size disagrees with the element count the pickle declares.
    #[error("storage entry {entry:?} is {actual} bytes but the pickle declares {declared} bytes")]
    StorageSizeMismatch {
        /// The zip entry.
        entry: String,
        /// `numel * element size` from the persistent id.
        declared: u64,
        /// The entry's size.
        actual: u64,
    },

    /// A tensor's view (offset, shape, strides) reaches past the end of its storage.
    #[error(
        "tensor {tensor:?}: view needs {needed} elements of its storage but it holds {available}"
    )]
    StorageTooSmall {
        /// The state-dict key.
        tensor: String,
        /// Elements the view addresses (`offset + extent`).
        needed: u64,
        /// Elements in the storage.
        available: u64,
    },

    /// A tensor would materialise to more bytes than allowed (or its size overflows).
    #[error("tensor {tensor:?} would need {bytes} bytes, over the limit of {limit} bytes")]
    TensorTooLarge {
        /// The state-dict key.
        tensor: String,
        /// The bytes needed (saturated at u64::MAX on overflow).
        bytes: u64,
        /// The limit in force.
        limit: u64,
    },

    /// The allocator refused a buffer of the given size.
    #[error("cannot allocate {bytes} bytes for {what}")]
    OutOfMemory {
        /// What the buffer was for.
        what: String,
        /// Its size.
        bytes: u64,
    },

    /// The same tensor name appears twice (after prefix stripping, or across merged dicts).
    #[error("duplicate tensor name {name:?}")]
    DuplicateTensor {
        /// The name.
        name: String,
    },

    /// A tensor's byte length does not match its dtype and shape.
    #[error("tensor {tensor:?}: {dtype} {shape:?} needs {expected} bytes, has {actual}")]
    TensorDataLength {
        /// The tensor name.
        tensor: String,
        /// Its dtype.
        dtype: String,
        /// Its shape.
        shape: Vec<usize>,
        /// Bytes implied by dtype and shape.
        expected: u64,
        /// Bytes present.
        actual: u64,
    },

    /// A conversion was asked of a dtype that does not support it.
    #[error("tensor dtype {dtype} cannot be converted to {target}")]
    UnsupportedConversion {
        /// The tensor's dtype.
        dtype: String,
        /// The requested target.
        target: &'static str,
    },

    /// A published model folder cannot be used at all.
    #[error("model folder {dir}: {problem}")]
    PublishedFolder {
        /// The folder.
        dir: PathBuf,
        /// What is wrong with it.
        problem: String,
    },

    /// Files a published model folder must hold are absent.
    #[error("model folder {dir} lacks {}", .missing.join(", "))]
    MissingPublishedFiles {
        /// The folder.
        dir: PathBuf,
        /// Every missing file, relative to the folder.
        missing: Vec<String>,
    },

    /// A published folder's config.yaml could not be read for its `ema` section.
    #[error("{path}: {message}")]
    PublishedConfig {
        /// The file.
        path: PathBuf,
        /// The parser's message, or the size limit broken.
        message: String,
    },

    /// The safetensors crate rejected the data or failed writing it.
    #[error("safetensors {path}: {source}")]
    Safetensors {
        /// The output file.
        path: PathBuf,
        /// What the safetensors crate reported.
        source: safetensors::SafeTensorError,
    },
}

fn describe_actual(actual: &Option<u64>) -> String {
    match actual {
        Some(n) => format!("{n}"),
        None => "more (it inflates past the declared size)".to_string(),
    }
}
