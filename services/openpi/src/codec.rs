//! msgpack-numpy bytes ↔ [`Value`]: the framing of every openpi WebSocket message.
//!
//! What it owns: [`decode`] (one whole frame → one value, numpy maps turned into typed
//! [`NdArray`]s) and [`encode`] (a value → bytes the openpi client's `msgpack_numpy.unpackb`
//! turns back into numpy arrays). It knows nothing of observation keys (`mapping`) or sockets
//! (`server`).
//!
//! Decoding is written by hand over the byte slice rather than through a generic msgpack reader
//! because every length in a frame is attacker-controlled: before anything is allocated, a
//! declared string or binary length is checked against the bytes left in the frame, and an array
//! or map length against both the bytes left (each element takes at least one) and the remaining
//! value budget ([`DecodeLimits::max_values`]), so a 20-byte frame cannot ask for gigabytes.
//! Nesting is bounded by [`DecodeLimits::max_depth`], so recursion cannot exhaust the stack.
//!
//! Wire facts (openpi-client 0.1.2 `msgpack_numpy.py`, msgpack with `use_bin_type=True`):
//! - Python `str` is msgpack str, `bytes` is bin; the numpy marker keys are **bin** (`b"data"`).
//! - An array: `{b"__ndarray__": True, b"data": <bin>, b"dtype": "<f4", b"shape": [..]}`, bytes in
//!   C order. Decoding recognises it by the presence of the marker key, as the client does.
//! - A scalar: `{b"__npgeneric__": True, b"data": <item>, b"dtype": "<f4"}`; it becomes a 0-d
//!   array holding the item converted to that dtype.
//! - Integers use the smallest msgpack encoding; floats are float64 (float32 is accepted too).

use rmp::encode as enc;

use crate::error::{OpenpiError, Result};
use crate::value::{DType, NdArray, Value};

/// Bounds on one decoded frame (its byte size is bounded by the server before decoding).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Deepest nesting of arrays and maps (the top level is depth 1).
    pub max_depth: usize,
    /// Most values (of any kind, containers included) in one frame.
    pub max_values: usize,
    /// Most dimensions of one numpy array.
    pub max_ndim: usize,
}

impl Default for DecodeLimits {
    /// Far above any real observation (a dozen keys, a few arrays) and far below what would hurt.
    fn default() -> Self {
        Self {
            max_depth: 32,
            max_values: 100_000,
            max_ndim: 16,
        }
    }
}

const NDARRAY: &str = "__ndarray__";
const NPGENERIC: &str = "__npgeneric__";

/// Decodes one whole frame into a value; trailing bytes are an error.
pub fn decode(bytes: &[u8], limits: &DecodeLimits) -> Result<Value> {
    let mut r = Reader {
        bytes,
        pos: 0,
        values: 0,
        limits,
    };
    r.reserve(1, 1)?;
    let v = r.value(1, "")?;
    if r.pos != bytes.len() {
        return Err(OpenpiError::TrailingBytes {
            offset: r.pos,
            remaining: bytes.len() - r.pos,
        });
    }
    Ok(v)
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    values: usize,
    limits: &'a DecodeLimits,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let remaining = self.bytes.len() - self.pos;
        if n > remaining {
            return Err(OpenpiError::Truncated {
                offset: self.pos,
                needed: n,
                remaining,
            });
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn len_u8(&mut self) -> Result<usize> {
        Ok(usize::from(self.be::<1>()?[0]))
    }

    fn len_u16(&mut self) -> Result<usize> {
        Ok(usize::from(u16::from_be_bytes(self.be()?)))
    }

    fn len_u32(&mut self) -> Result<usize> {
        // A u32 always fits the usize of the 64-bit targets we build for; saturate elsewhere so
        // the length check below still refuses it.
        Ok(usize::try_from(u32::from_be_bytes(self.be()?)).unwrap_or(usize::MAX))
    }

    /// Reserves `count` values against the budget (consuming it, so the capacities of all
    /// containers together never exceed the budget), and `count * min_bytes` against the frame.
    fn reserve(&mut self, count: usize, min_bytes_each: usize) -> Result<()> {
        let remaining = self.bytes.len() - self.pos;
        let needed = count.saturating_mul(min_bytes_each);
        if needed > remaining {
            return Err(OpenpiError::Truncated {
                offset: self.pos,
                needed,
                remaining,
            });
        }
        let total = self.values.saturating_add(count);
        if total > self.limits.max_values {
            return Err(OpenpiError::TooManyValues {
                limit: self.limits.max_values,
            });
        }
        self.values = total;
        Ok(())
    }

    fn text(&mut self, len: usize, what: &str) -> Result<Value> {
        let start = self.pos;
        let raw = self.take(len)?;
        let s = std::str::from_utf8(raw).map_err(|e| OpenpiError::InvalidText {
            what: if what.is_empty() {
                format!("msgpack str at byte {start}")
            } else {
                format!("msgpack str under `{what}`")
            },
            reason: e.to_string(),
        })?;
        Ok(Value::Str(s.to_owned()))
    }

    /// One value. `depth` counts this value's nesting; `path` names it in numpy errors.
    /// Its slot in the value budget was reserved by the caller.
    fn value(&mut self, depth: usize, path: &str) -> Result<Value> {
        let at = self.pos;
        let marker = self.be::<1>()?[0];
        let v = match marker {
            0x00..=0x7f => Value::Int(i64::from(marker)),
            0x80..=0x8f => return self.map(usize::from(marker & 0x0f), depth, path),
            0x90..=0x9f => return self.array(usize::from(marker & 0x0f), depth, path),
            0xa0..=0xbf => return self.text(usize::from(marker & 0x1f), path),
            0xc0 => Value::Nil,
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4..=0xc6 => {
                let len = match marker {
                    0xc4 => self.len_u8()?,
                    0xc5 => self.len_u16()?,
                    _ => self.len_u32()?,
                };
                Value::Bin(self.take(len)?.to_vec())
            }
            0xca => Value::Float(f64::from(f32::from_be_bytes(self.be()?))),
            0xcb => Value::Float(f64::from_be_bytes(self.be()?)),
            0xcc => Value::Int(i64::from(self.be::<1>()?[0])),
            0xcd => Value::Int(i64::from(u16::from_be_bytes(self.be()?))),
            0xce => Value::Int(i64::from(u32::from_be_bytes(self.be()?))),
            0xcf => {
                let u = u64::from_be_bytes(self.be()?);
                i64::try_from(u).map_or(Value::UInt(u), Value::Int)
            }
            0xd0 => Value::Int(i64::from(i8::from_be_bytes(self.be()?))),
            0xd1 => Value::Int(i64::from(i16::from_be_bytes(self.be()?))),
            0xd2 => Value::Int(i64::from(i32::from_be_bytes(self.be()?))),
            0xd3 => Value::Int(i64::from_be_bytes(self.be()?)),
            0xd9 => {
                let len = self.len_u8()?;
                return self.text(len, path);
            }
            0xda => {
                let len = self.len_u16()?;
                return self.text(len, path);
            }
            0xdb => {
                let len = self.len_u32()?;
                return self.text(len, path);
            }
            0xdc => {
                let len = self.len_u16()?;
                return self.array(len, depth, path);
            }
            0xdd => {
                let len = self.len_u32()?;
                return self.array(len, depth, path);
            }
            0xde => {
                let len = self.len_u16()?;
                return self.map(len, depth, path);
            }
            0xdf => {
                let len = self.len_u32()?;
                return self.map(len, depth, path);
            }
            0xe0..=0xff => Value::Int(i64::from(marker as i8)),
            0xc1 => {
                return Err(OpenpiError::UnsupportedMarker {
                    marker,
                    offset: at,
                    reason: "reserved by msgpack",
                })
            }
            // 0xc7..=0xc9 and 0xd4..=0xd8: extension types.
            _ => {
                return Err(OpenpiError::UnsupportedMarker {
                    marker,
                    offset: at,
                    reason: "msgpack extension types are not part of openpi's framing",
                })
            }
        };
        Ok(v)
    }

    fn enter(&self, depth: usize) -> Result<()> {
        if depth > self.limits.max_depth {
            return Err(OpenpiError::TooDeep {
                limit: self.limits.max_depth,
            });
        }
        Ok(())
    }

    fn array(&mut self, len: usize, depth: usize, path: &str) -> Result<Value> {
        self.enter(depth)?;
        self.reserve(len, 1)?;
        let mut items = Vec::with_capacity(len);
        for _ in 0..len {
            items.push(self.value(depth + 1, path)?);
        }
        Ok(Value::Array(items))
    }

    fn map(&mut self, len: usize, depth: usize, path: &str) -> Result<Value> {
        self.enter(depth)?;
        self.reserve(len.saturating_mul(2), 1)?;
        let mut entries = Vec::with_capacity(len);
        for _ in 0..len {
            let k = self.value(depth + 1, path)?;
            let child = match k.key_text() {
                Some(t) if path.is_empty() => t.to_owned(),
                Some(t) => format!("{path}/{t}"),
                None => path.to_owned(),
            };
            let v = self.value(depth + 1, &child)?;
            entries.push((k, v));
        }
        let map = Value::Map(entries);
        if map.get(NDARRAY).is_some() {
            return ndarray_from_map(map, path, self.limits).map(Value::NdArray);
        }
        if map.get(NPGENERIC).is_some() {
            return npgeneric_from_map(map, path).map(Value::NdArray);
        }
        Ok(map)
    }
}

fn label(path: &str) -> String {
    if path.is_empty() {
        "<top level>".into()
    } else {
        path.into()
    }
}

/// Takes the entry under a text key out of a map.
fn take_field(entries: &mut Vec<(Value, Value)>, key: &str) -> Option<Value> {
    let i = entries
        .iter()
        .position(|(k, _)| k.key_text() == Some(key))?;
    Some(entries.swap_remove(i).1)
}

fn dtype_field(entries: &mut Vec<(Value, Value)>, what: &str) -> Result<DType> {
    let field_err = |reason: String| OpenpiError::NumpyField {
        what: what.into(),
        field: "dtype",
        reason,
    };
    match take_field(entries, "dtype") {
        Some(Value::Str(s)) => DType::parse(what, &s),
        Some(Value::Bin(b)) => {
            let s = std::str::from_utf8(&b).map_err(|e| field_err(format!("is not text: {e}")))?;
            DType::parse(what, s)
        }
        Some(other) => Err(field_err(format!(
            "must be a dtype string, got {}",
            other.type_name()
        ))),
        None => Err(field_err("is missing".into())),
    }
}

fn ndarray_from_map(map: Value, path: &str, limits: &DecodeLimits) -> Result<NdArray> {
    let what = label(path);
    let Value::Map(mut entries) = map else {
        return Err(OpenpiError::NotADict {
            found: map.type_name(),
        });
    };
    let field_err = |field, reason: String| OpenpiError::NumpyField {
        what: what.clone(),
        field,
        reason,
    };
    let dtype = dtype_field(&mut entries, &what)?;
    let shape = match take_field(&mut entries, "shape") {
        Some(Value::Array(dims)) => {
            if dims.len() > limits.max_ndim {
                return Err(field_err(
                    "shape",
                    format!(
                        "has {} dimensions, above the limit of {}",
                        dims.len(),
                        limits.max_ndim
                    ),
                ));
            }
            dims.iter()
                .map(|d| match d {
                    Value::Int(i) => usize::try_from(*i)
                        .map_err(|_| field_err("shape", format!("has a negative dimension {i}"))),
                    Value::UInt(u) => usize::try_from(*u)
                        .map_err(|_| field_err("shape", format!("dimension {u} is too large"))),
                    other => Err(field_err(
                        "shape",
                        format!("must hold ints, got {}", other.type_name()),
                    )),
                })
                .collect::<Result<Vec<_>>>()?
        }
        Some(other) => {
            return Err(field_err(
                "shape",
                format!("must be a list of ints, got {}", other.type_name()),
            ))
        }
        None => return Err(field_err("shape", "is missing".into())),
    };
    let data = match take_field(&mut entries, "data") {
        Some(Value::Bin(b)) => b,
        Some(other) => {
            return Err(field_err(
                "data",
                format!("must be bytes, got {}", other.type_name()),
            ))
        }
        None => return Err(field_err("data", "is missing".into())),
    };
    NdArray::new(&what, dtype, shape, data)
}

fn npgeneric_from_map(map: Value, path: &str) -> Result<NdArray> {
    let what = label(path);
    let Value::Map(mut entries) = map else {
        return Err(OpenpiError::NotADict {
            found: map.type_name(),
        });
    };
    let dtype = dtype_field(&mut entries, &what)?;
    let item = take_field(&mut entries, "data").ok_or_else(|| OpenpiError::NumpyField {
        what: what.clone(),
        field: "data",
        reason: "is missing".into(),
    })?;
    let bad = |reason: String| OpenpiError::NumpyField {
        what: what.clone(),
        field: "data",
        reason,
    };
    let mismatch = || {
        bad(format!(
            "{} does not fit dtype {}",
            item.type_name(),
            dtype.numpy_str()
        ))
    };
    let int = || -> Result<i128> {
        match &item {
            Value::Int(i) => Ok(i128::from(*i)),
            Value::UInt(u) => Ok(i128::from(*u)),
            Value::Bool(b) => Ok(i128::from(u8::from(*b))),
            _ => Err(mismatch()),
        }
    };
    let float = || -> Result<f64> {
        match &item {
            Value::Float(f) => Ok(*f),
            Value::Int(i) => Ok(*i as f64),
            Value::UInt(u) => Ok(*u as f64),
            _ => Err(mismatch()),
        }
    };
    fn fit<T: TryFrom<i128>>(v: i128, err: impl FnOnce() -> OpenpiError) -> Result<T> {
        T::try_from(v).map_err(|_| err())
    }
    let data: Vec<u8> = match dtype {
        DType::Bool => match &item {
            Value::Bool(b) => vec![u8::from(*b)],
            _ => return Err(mismatch()),
        },
        DType::U8 => fit::<u8>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::I8 => fit::<i8>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::U16 => fit::<u16>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::I16 => fit::<i16>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::U32 => fit::<u32>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::I32 => fit::<i32>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::U64 => fit::<u64>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::I64 => fit::<i64>(int()?, mismatch)?.to_le_bytes().to_vec(),
        DType::F16 => half::f16::from_f64(float()?).to_le_bytes().to_vec(),
        DType::F32 => (float()? as f32).to_le_bytes().to_vec(),
        DType::F64 => float()?.to_le_bytes().to_vec(),
        DType::Unicode(n) => match &item {
            Value::Str(s) if s.chars().count() <= n => {
                let mut out: Vec<u8> = s.chars().flat_map(|c| (c as u32).to_le_bytes()).collect();
                out.resize(n * 4, 0);
                out
            }
            _ => return Err(mismatch()),
        },
        DType::Bytes(n) => match &item {
            Value::Bin(b) if b.len() <= n => {
                let mut out = b.clone();
                out.resize(n, 0);
                out
            }
            _ => return Err(mismatch()),
        },
    };
    NdArray::new(&what, dtype, Vec::new(), data)
}

fn encode_err<E: std::fmt::Display>(e: E) -> OpenpiError {
    OpenpiError::Encode {
        reason: e.to_string(),
    }
}

fn len_u32(what: &str, len: usize) -> Result<u32> {
    u32::try_from(len).map_err(|_| OpenpiError::Encode {
        reason: format!("{what} of length {len} exceeds msgpack's 2^32 - 1"),
    })
}

/// Encodes a value as msgpack-numpy (arrays as `__ndarray__` maps with bin marker keys).
pub fn encode(value: &Value) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    write(&mut out, value)?;
    Ok(out)
}

fn write(out: &mut Vec<u8>, value: &Value) -> Result<()> {
    match value {
        Value::Nil => enc::write_nil(out).map_err(encode_err)?,
        Value::Bool(b) => enc::write_bool(out, *b).map_err(encode_err)?,
        Value::Int(i) => {
            enc::write_sint(out, *i).map_err(encode_err)?;
        }
        Value::UInt(u) => {
            enc::write_uint(out, *u).map_err(encode_err)?;
        }
        Value::Float(f) => enc::write_f64(out, *f).map_err(encode_err)?,
        Value::Str(s) => {
            len_u32("str", s.len())?;
            enc::write_str(out, s).map_err(encode_err)?
        }
        Value::Bin(b) => {
            len_u32("bin", b.len())?;
            enc::write_bin(out, b).map_err(encode_err)?
        }
        Value::Array(items) => {
            enc::write_array_len(out, len_u32("array", items.len())?).map_err(encode_err)?;
            for item in items {
                write(out, item)?;
            }
        }
        Value::Map(entries) => {
            enc::write_map_len(out, len_u32("map", entries.len())?).map_err(encode_err)?;
            for (k, v) in entries {
                write(out, k)?;
                write(out, v)?;
            }
        }
        Value::NdArray(a) => {
            enc::write_map_len(out, 4).map_err(encode_err)?;
            enc::write_bin(out, NDARRAY.as_bytes()).map_err(encode_err)?;
            enc::write_bool(out, true).map_err(encode_err)?;
            enc::write_bin(out, b"data").map_err(encode_err)?;
            len_u32("array data", a.data().len())?;
            enc::write_bin(out, a.data()).map_err(encode_err)?;
            enc::write_bin(out, b"dtype").map_err(encode_err)?;
            enc::write_str(out, &a.dtype().numpy_str()).map_err(encode_err)?;
            enc::write_bin(out, b"shape").map_err(encode_err)?;
            enc::write_array_len(out, len_u32("shape", a.shape().len())?).map_err(encode_err)?;
            for &d in a.shape() {
                enc::write_uint(out, d as u64).map_err(encode_err)?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
#[path = "codec_tests.rs"]
mod tests;
