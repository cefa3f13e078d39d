//! Framing: one message body plus its tensors as one byte string, and back.
//!
//! Implements DESIGN.md §3, "tensors cross stages as raw little-endian bytes behind a small
//! versioned header". A frame is
//!
//! ```text
//! offset  size  field
//! 0       4     magic b"VLAM"
//! 4       2     wire version, u16 little-endian (crate::WIRE_VERSION)
//! 6       4     header length H, u32 little-endian
//! 10      H     header: MessagePack map {kind, body, tensors}
//! 10 + H  ...   payload: the tensors' bytes, back to back
//! ```
//!
//! The header is `{"kind": <MessageKind string>, "body": <message map>, "tensors": [{"name",
//! "dtype", "shape", "offset", "nbytes"}, ...]}`, with offsets relative to the payload start.
//! `protocol/README.md` spells out every field for clients in other languages.
//!
//! [`decode`] treats its input as hostile. It checks, in this order and before allocating anything
//! of a declared size: the frame length against [`Limits::max_frame_bytes`]; the fixed prefix;
//! the header length against [`Limits::max_header_bytes`] and against the bytes present; the
//! message kind; while parsing the header, the tensor count and each shape's rank (so a declared
//! million-entry list is refused before it is collected); then for each tensor its element count,
//! that `nbytes` equals shape × dtype size (overflow-checked), and that its byte range lies inside
//! the payload after the previous tensor's. Only then are tensor bytes copied out. MessagePack
//! nesting is capped at a small depth, so a deeply nested header cannot exhaust the stack.
//! Between tensors, gaps are allowed (an encoder may align); bytes after the last tensor are not.

use std::cell::RefCell;
use std::collections::HashSet;
use std::fmt;
use std::io::Cursor;
use std::marker::PhantomData;

use serde::de::{
    self, DeserializeOwned, DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor,
};
use serde::Serialize;

use crate::error::ProtocolError;
use crate::messages::{Message, MessageKind};
use crate::msgpack::Scanner;
use crate::tensor::{checked_elements, checked_nbytes, DType, WireTensor};
use crate::WIRE_VERSION;

/// The four bytes every frame starts with.
pub const MAGIC: [u8; 4] = *b"VLAM";

/// Length of the fixed prefix: magic (4), version (2), header length (4).
pub const PREFIX_LEN: usize = 10;

/// Deepest MessagePack nesting accepted in a header. The schema needs about six levels; the cap
/// keeps a hostile header from recursing the decoder off the stack.
pub const MAX_HEADER_DEPTH: usize = 32;

/// Size limits a decoder enforces; the defaults suit a robot request of a few camera images.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// Largest whole frame, in bytes (default 64 MiB).
    pub max_frame_bytes: usize,
    /// Largest header, in bytes (default 1 MiB).
    pub max_header_bytes: usize,
    /// Most tensors in one frame (default 256).
    pub max_tensors: usize,
    /// Highest rank of one tensor (default 8).
    pub max_rank: usize,
    /// Most elements in one tensor (default 2^26).
    pub max_tensor_elements: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_frame_bytes: 64 << 20,
            max_header_bytes: 1 << 20,
            max_tensors: 256,
            max_rank: 8,
            max_tensor_elements: 1 << 26,
        }
    }
}

#[derive(Serialize)]
struct HeaderOut<'a, M> {
    kind: MessageKind,
    body: &'a M,
    tensors: Vec<EntryOut<'a>>,
}

#[derive(Serialize)]
struct EntryOut<'a> {
    name: &'a str,
    dtype: DType,
    shape: &'a [usize],
    offset: u64,
    nbytes: u64,
}

/// Encodes `msg` and `tensors` into one frame, tensors back to back in the given order.
///
/// Fails when a tensor's bytes do not match its shape and dtype, when two tensors share a name
/// (a decoder would reject the frame), or when the header does not fit the `u32` length field.
pub fn encode<M: Message>(msg: &M, tensors: &[WireTensor]) -> Result<Vec<u8>, ProtocolError> {
    let mut names = HashSet::with_capacity(tensors.len());
    let mut entries = Vec::with_capacity(tensors.len());
    let mut offset = 0u64;
    for tensor in tensors {
        tensor.validate()?;
        if !names.insert(tensor.name.as_str()) {
            return Err(ProtocolError::DuplicateTensor {
                name: tensor.name.clone(),
            });
        }
        let nbytes = tensor.data.len() as u64;
        entries.push(EntryOut {
            name: &tensor.name,
            dtype: tensor.dtype,
            shape: &tensor.shape,
            offset,
            nbytes,
        });
        offset += nbytes;
    }
    let header = rmp_serde::to_vec_named(&HeaderOut {
        kind: M::KIND,
        body: msg,
        tensors: entries,
    })
    .map_err(|err| ProtocolError::Encode(err.to_string()))?;
    let header_len = u32::try_from(header.len()).map_err(|_| ProtocolError::HeaderTooLarge {
        size: header.len(),
        limit: u32::MAX as usize,
    })?;
    let payload_len: usize = tensors.iter().map(|t| t.data.len()).sum();
    let mut frame = Vec::with_capacity(PREFIX_LEN + header.len() + payload_len);
    frame.extend_from_slice(&MAGIC);
    frame.extend_from_slice(&WIRE_VERSION.to_le_bytes());
    frame.extend_from_slice(&header_len.to_le_bytes());
    frame.extend_from_slice(&header);
    for tensor in tensors {
        frame.extend_from_slice(&tensor.data);
    }
    Ok(frame)
}

/// Decodes a frame holding an `M`, returning the body and the tensors in header order.
///
/// Every failure is a typed [`ProtocolError`]; no input makes it panic, and no allocation is
/// sized by a declared length before that length has been checked against `limits` and the bytes
/// actually present.
pub fn decode<M: Message>(
    bytes: &[u8],
    limits: &Limits,
) -> Result<(M, Vec<WireTensor>), ProtocolError> {
    let (header, payload) = split_frame(bytes, Some(limits))?;
    let got = read_kind(header)?;
    if got != M::KIND {
        return Err(ProtocolError::WrongKind {
            expected: M::KIND,
            got,
        });
    }
    let parsed: HeaderIn<M> = parse_header(header, limits)?;
    let layout = check_tensors(&parsed.tensors, payload.len() as u64, limits)?;
    let mut tensors = Vec::with_capacity(layout.len());
    for (entry, placed) in parsed.tensors.into_iter().zip(layout) {
        tensors.push(WireTensor {
            name: entry.name,
            dtype: placed.dtype,
            shape: placed.shape,
            data: payload[placed.start..placed.end].to_vec(),
        });
    }
    Ok((parsed.body, tensors))
}

/// The message kind of a frame, without decoding its body or tensors.
///
/// Checks the prefix (magic, version, header length within the frame) but no size limits: it
/// reads no more than the header bytes already received.
pub fn peek_kind(bytes: &[u8]) -> Result<MessageKind, ProtocolError> {
    let (header, _) = split_frame(bytes, None)?;
    read_kind(header)
}

/// Splits a frame into header and payload after checking the prefix.
fn split_frame<'b>(
    bytes: &'b [u8],
    limits: Option<&Limits>,
) -> Result<(&'b [u8], &'b [u8]), ProtocolError> {
    if let Some(limits) = limits {
        if bytes.len() > limits.max_frame_bytes {
            return Err(ProtocolError::FrameTooLarge {
                size: bytes.len(),
                limit: limits.max_frame_bytes,
            });
        }
    }
    let (Some(magic), Some(version), Some(header_len)) =
        (bytes.get(0..4), bytes.get(4..6), bytes.get(6..10))
    else {
        return Err(ProtocolError::Truncated {
            needed: PREFIX_LEN,
            available: bytes.len(),
        });
    };
    if magic != MAGIC {
        let mut found = [0u8; 4];
        found.copy_from_slice(magic);
        return Err(ProtocolError::BadMagic { found });
    }
    let version = u16::from_le_bytes([version[0], version[1]]);
    if version != WIRE_VERSION {
        return Err(ProtocolError::UnsupportedVersion {
            got: version,
            supported: WIRE_VERSION,
        });
    }
    let declared = u32::from_le_bytes([header_len[0], header_len[1], header_len[2], header_len[3]]);
    // u32 always fits usize on the 64-bit targets the mesh runs on; saturate elsewhere.
    let declared = usize::try_from(declared).unwrap_or(usize::MAX);
    if let Some(limits) = limits {
        if declared > limits.max_header_bytes {
            return Err(ProtocolError::HeaderTooLarge {
                size: declared,
                limit: limits.max_header_bytes,
            });
        }
    }
    let rest = &bytes[PREFIX_LEN..];
    if declared > rest.len() {
        return Err(ProtocolError::HeaderBeyondFrame {
            declared,
            available: rest.len(),
        });
    }
    Ok(rest.split_at(declared))
}

fn malformed(err: rmp_serde::decode::Error) -> ProtocolError {
    ProtocolError::MalformedHeader(err.to_string())
}

/// Reads the header's `kind` with the raw scanner, stopping as soon as it is found: encoders write
/// it first, so the probe never walks the body or the tensor list (which may be hostile and is
/// checked later, under the limits).
fn read_kind(header: &[u8]) -> Result<MessageKind, ProtocolError> {
    let mut scan = Scanner::new(header);
    let entries = scan.map_len()?;
    for _ in 0..entries {
        if scan.str_or_skip()? == Some("kind") {
            return match scan.str_or_skip()? {
                Some(kind) => {
                    MessageKind::from_name(kind).ok_or(ProtocolError::UnknownKind(kind.to_owned()))
                }
                None => Err(ProtocolError::MalformedHeader(
                    "header field kind is not a string".into(),
                )),
            };
        }
        scan.skip_value()?;
    }
    Err(ProtocolError::MalformedHeader(
        "header has no kind field".into(),
    ))
}

struct HeaderIn<M> {
    body: M,
    tensors: Vec<EntryIn>,
}

struct EntryIn {
    name: String,
    dtype: String,
    shape: Vec<u64>,
    offset: u64,
    nbytes: u64,
}

/// A limit violation found inside the serde visitors, kept here so it reaches the caller typed
/// (serde errors only carry text).
type Stash = RefCell<Option<ProtocolError>>;

fn stash_error<E: de::Error>(stash: &Stash, err: ProtocolError) -> E {
    let text = err.to_string();
    let mut slot = stash.borrow_mut();
    if slot.is_none() {
        *slot = Some(err);
    }
    E::custom(text)
}

fn parse_header<M: DeserializeOwned>(
    header: &[u8],
    limits: &Limits,
) -> Result<HeaderIn<M>, ProtocolError> {
    let stash = Stash::default();
    let mut de = rmp_serde::Deserializer::new(Cursor::new(header));
    de.set_max_depth(MAX_HEADER_DEPTH);
    let parsed = HeaderSeed {
        limits,
        stash: &stash,
        body: PhantomData,
    }
    .deserialize(&mut de);
    let parsed = match (parsed, stash.take()) {
        (_, Some(err)) => return Err(err),
        (Err(err), None) => return Err(malformed(err)),
        (Ok(parsed), None) => parsed,
    };
    let used = de.position();
    let trailing = (header.len() as u64).saturating_sub(used);
    if trailing > 0 {
        return Err(ProtocolError::TrailingHeaderBytes {
            trailing: usize::try_from(trailing).unwrap_or(usize::MAX),
        });
    }
    Ok(parsed)
}

struct HeaderSeed<'l, M> {
    limits: &'l Limits,
    stash: &'l Stash,
    body: PhantomData<fn() -> M>,
}

impl<'de, M: DeserializeOwned> DeserializeSeed<'de> for HeaderSeed<'_, M> {
    type Value = HeaderIn<M>;

    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de, M: DeserializeOwned> Visitor<'de> for HeaderSeed<'_, M> {
    type Value = HeaderIn<M>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a header map with kind, body and tensors")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut kind: Option<String> = None;
        let mut body: Option<M> = None;
        let mut tensors: Option<Vec<EntryIn>> = None;
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "kind" => set_once(&mut kind, "kind", map.next_value()?)?,
                "body" => set_once(&mut body, "body", map.next_value()?)?,
                "tensors" => {
                    let seed = TensorsSeed {
                        limits: self.limits,
                        stash: self.stash,
                    };
                    set_once(&mut tensors, "tensors", map.next_value_seed(seed)?)?
                }
                // Unknown fields are ignored so a field can be added within a wire version.
                _ => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
        }
        // `kind` was checked by `read_kind` already; it only has to be present here.
        kind.ok_or_else(|| de::Error::missing_field("kind"))?;
        Ok(HeaderIn {
            body: body.ok_or_else(|| de::Error::missing_field("body"))?,
            tensors: tensors.ok_or_else(|| de::Error::missing_field("tensors"))?,
        })
    }
}

fn set_once<T, E: de::Error>(slot: &mut Option<T>, field: &'static str, value: T) -> Result<(), E> {
    if slot.is_some() {
        return Err(E::duplicate_field(field));
    }
    *slot = Some(value);
    Ok(())
}

struct TensorsSeed<'l> {
    limits: &'l Limits,
    stash: &'l Stash,
}

impl<'de> DeserializeSeed<'de> for TensorsSeed<'_> {
    type Value = Vec<EntryIn>;

    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for TensorsSeed<'_> {
    type Value = Vec<EntryIn>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of tensor entries")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let limit = self.limits.max_tensors;
        let too_many = |count| ProtocolError::TooManyTensors { count, limit };
        let declared = seq.size_hint().unwrap_or(0);
        if declared > limit {
            return Err(stash_error(self.stash, too_many(declared)));
        }
        let mut entries = Vec::with_capacity(declared);
        loop {
            let seed = EntrySeed {
                max_rank: self.limits.max_rank,
                stash: self.stash,
            };
            let Some(entry) = seq.next_element_seed(seed)? else {
                break;
            };
            if entries.len() == limit {
                return Err(stash_error(self.stash, too_many(limit + 1)));
            }
            entries.push(entry);
        }
        Ok(entries)
    }
}

struct EntrySeed<'l> {
    max_rank: usize,
    stash: &'l Stash,
}

impl<'de> DeserializeSeed<'de> for EntrySeed<'_> {
    type Value = EntryIn;

    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_map(self)
    }
}

impl<'de> Visitor<'de> for EntrySeed<'_> {
    type Value = EntryIn;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a tensor entry map with name, dtype, shape, offset and nbytes")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        let mut name: Option<String> = None;
        let mut dtype: Option<String> = None;
        let mut shape: Option<Vec<u64>> = None;
        let mut offset: Option<u64> = None;
        let mut nbytes: Option<u64> = None;
        while let Some(key) = map.next_key::<String>()? {
            match key.as_str() {
                "name" => set_once(&mut name, "name", map.next_value()?)?,
                "dtype" => set_once(&mut dtype, "dtype", map.next_value()?)?,
                "shape" => {
                    let seed = ShapeSeed {
                        max_rank: self.max_rank,
                        name: name.as_deref().unwrap_or(""),
                        stash: self.stash,
                    };
                    set_once(&mut shape, "shape", map.next_value_seed(seed)?)?
                }
                "offset" => set_once(&mut offset, "offset", map.next_value()?)?,
                "nbytes" => set_once(&mut nbytes, "nbytes", map.next_value()?)?,
                _ => {
                    map.next_value::<IgnoredAny>()?;
                }
            }
        }
        Ok(EntryIn {
            name: name.ok_or_else(|| de::Error::missing_field("name"))?,
            dtype: dtype.ok_or_else(|| de::Error::missing_field("dtype"))?,
            shape: shape.ok_or_else(|| de::Error::missing_field("shape"))?,
            offset: offset.ok_or_else(|| de::Error::missing_field("offset"))?,
            nbytes: nbytes.ok_or_else(|| de::Error::missing_field("nbytes"))?,
        })
    }
}

struct ShapeSeed<'l> {
    max_rank: usize,
    name: &'l str,
    stash: &'l Stash,
}

impl<'de> DeserializeSeed<'de> for ShapeSeed<'_> {
    type Value = Vec<u64>;

    fn deserialize<D: de::Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_seq(self)
    }
}

impl<'de> Visitor<'de> for ShapeSeed<'_> {
    type Value = Vec<u64>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an array of dimensions")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        let too_deep = |rank| ProtocolError::RankTooLarge {
            name: self.name.to_owned(),
            rank,
            limit: self.max_rank,
        };
        let declared = seq.size_hint().unwrap_or(0);
        if declared > self.max_rank {
            return Err(stash_error(self.stash, too_deep(declared)));
        }
        let mut dims = Vec::with_capacity(declared);
        while let Some(dim) = seq.next_element::<u64>()? {
            if dims.len() == self.max_rank {
                return Err(stash_error(self.stash, too_deep(self.max_rank + 1)));
            }
            dims.push(dim);
        }
        Ok(dims)
    }
}

/// A tensor entry that passed every check: where its bytes are in the payload.
struct Placed {
    dtype: DType,
    shape: Vec<usize>,
    start: usize,
    end: usize,
}

/// Checks every tensor entry against the limits and the payload.
fn check_tensors(
    entries: &[EntryIn],
    payload_len: u64,
    limits: &Limits,
) -> Result<Vec<Placed>, ProtocolError> {
    let mut names = HashSet::with_capacity(entries.len());
    let mut layout = Vec::with_capacity(entries.len());
    let mut previous_end = 0u64;
    for entry in entries {
        let name = &entry.name;
        if !names.insert(name.as_str()) {
            return Err(ProtocolError::DuplicateTensor { name: name.clone() });
        }
        let dtype = DType::from_name(&entry.dtype).ok_or_else(|| ProtocolError::UnknownDType {
            name: name.clone(),
            dtype: entry.dtype.clone(),
        })?;
        let overflow = || ProtocolError::ShapeOverflow {
            name: name.clone(),
            shape: entry.shape.clone(),
            dtype,
        };
        let elements = checked_elements(&entry.shape).ok_or_else(overflow)?;
        if elements > limits.max_tensor_elements {
            return Err(ProtocolError::TooManyElements {
                name: name.clone(),
                shape: entry.shape.clone(),
                elements,
                limit: limits.max_tensor_elements,
            });
        }
        let expected = checked_nbytes(dtype, &entry.shape).ok_or_else(overflow)?;
        if expected != entry.nbytes {
            return Err(ProtocolError::TensorByteLength {
                name: name.clone(),
                expected,
                actual: entry.nbytes,
            });
        }
        if entry.offset < previous_end {
            return Err(ProtocolError::TensorOverlap {
                name: name.clone(),
                offset: entry.offset,
                previous_end,
            });
        }
        let end = entry
            .offset
            .checked_add(entry.nbytes)
            .filter(|&end| end <= payload_len)
            .ok_or_else(|| ProtocolError::TensorOutOfRange {
                name: name.clone(),
                offset: entry.offset,
                nbytes: entry.nbytes,
                payload: payload_len,
            })?;
        // Both bounds are at most payload_len, which is a slice length, so they fit usize, and
        // each dimension is at most the element count, itself bounded by the payload.
        let to_usize = |v: u64| usize::try_from(v).map_err(|_| overflow());
        let shape = entry
            .shape
            .iter()
            .map(|&d| to_usize(d))
            .collect::<Result<Vec<usize>, _>>()?;
        layout.push(Placed {
            dtype,
            shape,
            start: to_usize(entry.offset)?,
            end: to_usize(end)?,
        });
        previous_end = end;
    }
    if previous_end < payload_len {
        return Err(ProtocolError::TrailingPayload {
            trailing: payload_len - previous_end,
        });
    }
    Ok(layout)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::{InferRequest, WorkerInfo};
    use crate::Stage;

    fn request() -> InferRequest {
        InferRequest {
            model: "m".into(),
            robot_id: "r".into(),
            request_id: 9,
            timeout_ms: 100,
            noise_seed: None,
            task_id: None,
            instruction: None,
        }
    }

    #[test]
    fn prefix_is_magic_version_and_header_length() {
        let frame = encode(&request(), &[]).unwrap();
        assert_eq!(&frame[0..4], b"VLAM");
        assert_eq!(u16::from_le_bytes([frame[4], frame[5]]), WIRE_VERSION);
        let h = u32::from_le_bytes([frame[6], frame[7], frame[8], frame[9]]) as usize;
        assert_eq!(frame.len(), PREFIX_LEN + h);
        assert_eq!(peek_kind(&frame).unwrap(), MessageKind::InferRequest);
    }

    #[test]
    fn tensors_are_laid_out_back_to_back_after_the_header() {
        let a = WireTensor::from_f32("a", vec![2], &[1.0, 2.0]).unwrap();
        let b = WireTensor::from_i64("b", vec![1], &[-1]).unwrap();
        let frame = encode(&request(), &[a.clone(), b.clone()]).unwrap();
        let h = u32::from_le_bytes([frame[6], frame[7], frame[8], frame[9]]) as usize;
        let payload = &frame[PREFIX_LEN + h..];
        assert_eq!(payload.len(), 16);
        assert_eq!(&payload[..8], &a.data[..]);
        assert_eq!(&payload[8..], &b.data[..]);
        let (body, tensors) = decode::<InferRequest>(&frame, &Limits::default()).unwrap();
        assert_eq!(body, request());
        assert_eq!(tensors, [a, b]);
    }

    #[test]
    fn encode_rejects_inconsistent_or_duplicate_tensors() {
        let mut bad = WireTensor::from_f32("x", vec![2], &[1.0, 2.0]).unwrap();
        bad.shape = vec![3];
        assert!(matches!(
            encode(&request(), &[bad]),
            Err(ProtocolError::TensorByteLength {
                expected: 12,
                actual: 8,
                ..
            })
        ));
        let t = WireTensor::from_f32("x", vec![1], &[1.0]).unwrap();
        assert_eq!(
            encode(&request(), &[t.clone(), t]),
            Err(ProtocolError::DuplicateTensor { name: "x".into() })
        );
    }

    #[test]
    fn wrong_kind_is_reported_with_both_kinds() {
        let info = WorkerInfo {
            worker_id: "w".into(),
            stage: Stage::Vat,
            model: "m".into(),
            capacity: 2,
            model_fingerprint: "abc".into(),
            kernel: "portable".into(),
        };
        let frame = encode(&info, &[]).unwrap();
        assert_eq!(
            decode::<InferRequest>(&frame, &Limits::default()).map(|_| ()),
            Err(ProtocolError::WrongKind {
                expected: MessageKind::InferRequest,
                got: MessageKind::WorkerInfo
            })
        );
        assert_eq!(
            decode::<WorkerInfo>(&frame, &Limits::default()).unwrap().0,
            info
        );
    }

    #[test]
    fn limits_default_to_the_documented_values() {
        let l = Limits::default();
        assert_eq!(l.max_frame_bytes, 64 * 1024 * 1024);
        assert_eq!(l.max_header_bytes, 1024 * 1024);
        assert_eq!(l.max_tensors, 256);
        assert_eq!(l.max_rank, 8);
        assert_eq!(l.max_tensor_elements, 1 << 26);
    }
}
