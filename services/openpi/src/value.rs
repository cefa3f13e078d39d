//! The dynamic value tree that openpi's msgpack-numpy messages decode into, and that replies and
//! metadata are built from.
//!
//! What it owns: [`Value`] (msgpack's types plus typed numpy arrays), [`NdArray`] (dtype, shape,
//! little-endian C-order bytes, validated on construction so an array that exists is consistent)
//! and [`DType`] (the numpy dtype strings openpi clients send, such as `|u1`, `<f4`, `<U7`). It
//! does not read or write bytes: that is `codec`.
//!
//! Facts from openpi-client 0.1.2 (`msgpack_numpy.py`) this mirrors: an `np.ndarray` travels as a
//! map `{b"__ndarray__": True, b"data": bytes, b"dtype": dtype.str, b"shape": shape}`, and a numpy
//! scalar as `{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}`. Both become
//! [`Value::NdArray`] here (a scalar is a 0-d array), because the mapping treats them alike.

use crate::error::OpenpiError;

/// A numpy dtype openpi clients can send. Only little-endian (`<`) and byte-order-free (`|`)
/// forms are accepted: numpy on every robot platform we know is little-endian, and the bytes are
/// used without swapping.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    /// `|b1`: one byte, 0 or 1.
    Bool,
    /// `|u1`.
    U8,
    /// `|i1`.
    I8,
    /// `<u2`.
    U16,
    /// `<i2`.
    I16,
    /// `<u4`.
    U32,
    /// `<i4`.
    I32,
    /// `<u8`.
    U64,
    /// `<i8`.
    I64,
    /// `<f2`: IEEE half.
    F16,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// `<Un`: fixed-width UTF-32 text of `n` code points per element (NUL padded).
    Unicode(usize),
    /// `|Sn`: fixed-width bytes of length `n` per element (NUL padded).
    Bytes(usize),
}

impl DType {
    /// Parses a numpy `dtype.str`. `what` names the array in errors.
    pub fn parse(what: &str, s: &str) -> Result<Self, OpenpiError> {
        let bad = |reason: &str| OpenpiError::UnsupportedDtype {
            what: what.into(),
            dtype: s.into(),
            reason: reason.into(),
        };
        let mut chars = s.chars();
        let order = chars.next().ok_or_else(|| bad("empty dtype string"))?;
        let rest = chars.as_str();
        match order {
            '<' | '|' | '=' => {}
            '>' => {
                return Err(bad(
                    "big-endian arrays are not accepted; send little-endian",
                ))
            }
            _ => return Err(bad("expected a byte-order prefix `<` or `|`")),
        }
        let (kind, width) = rest.split_at(rest.len().min(1));
        let width: usize = width
            .parse()
            .map_err(|_| bad("expected a kind letter followed by a byte width"))?;
        Ok(match (kind, width) {
            ("b", 1) => Self::Bool,
            ("u", 1) => Self::U8,
            ("i", 1) => Self::I8,
            ("u", 2) => Self::U16,
            ("i", 2) => Self::I16,
            ("u", 4) => Self::U32,
            ("i", 4) => Self::I32,
            ("u", 8) => Self::U64,
            ("i", 8) => Self::I64,
            ("f", 2) => Self::F16,
            ("f", 4) => Self::F32,
            ("f", 8) => Self::F64,
            ("U", n) if n > 0 => Self::Unicode(n),
            ("S", n) if n > 0 => Self::Bytes(n),
            _ => return Err(bad("unsupported kind or width")),
        })
    }

    /// The `dtype.str` numpy gives for this dtype (what replies carry).
    pub fn numpy_str(&self) -> String {
        match self {
            Self::Bool => "|b1".into(),
            Self::U8 => "|u1".into(),
            Self::I8 => "|i1".into(),
            Self::U16 => "<u2".into(),
            Self::I16 => "<i2".into(),
            Self::U32 => "<u4".into(),
            Self::I32 => "<i4".into(),
            Self::U64 => "<u8".into(),
            Self::I64 => "<i8".into(),
            Self::F16 => "<f2".into(),
            Self::F32 => "<f4".into(),
            Self::F64 => "<f8".into(),
            Self::Unicode(n) => format!("<U{n}"),
            Self::Bytes(n) => format!("|S{n}"),
        }
    }

    /// Bytes per element.
    pub fn item_size(&self) -> usize {
        match self {
            Self::Bool | Self::U8 | Self::I8 => 1,
            Self::U16 | Self::I16 | Self::F16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
            Self::Unicode(n) => n * 4,
            Self::Bytes(n) => *n,
        }
    }

    /// Whether elements are numbers (bool counts as 0/1).
    pub fn is_numeric(&self) -> bool {
        !matches!(self, Self::Unicode(_) | Self::Bytes(_))
    }
}

/// A numpy array: dtype, shape and its little-endian, C-order element bytes.
///
/// Invariant (checked by [`NdArray::new`]): `data.len() == product(shape) * dtype.item_size()`.
#[derive(Clone, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl std::fmt::Debug for NdArray {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "NdArray({}, {:?})", self.dtype.numpy_str(), self.shape)
    }
}

impl NdArray {
    /// Wraps element bytes, refusing a shape whose size overflows or does not match the bytes.
    pub fn new(
        what: &str,
        dtype: DType,
        shape: Vec<usize>,
        data: Vec<u8>,
    ) -> Result<Self, OpenpiError> {
        let expected = expected_bytes(what, dtype, &shape)?;
        if expected != data.len() {
            return Err(OpenpiError::ArrayBytes {
                what: what.into(),
                dtype: dtype.numpy_str(),
                shape,
                expected,
                actual: data.len(),
            });
        }
        Ok(Self { dtype, shape, data })
    }

    /// A float64 array from row-major values (infallible sizes are still checked).
    pub fn from_f64(what: &str, shape: Vec<usize>, values: &[f64]) -> Result<Self, OpenpiError> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::new(what, DType::F64, shape, data)
    }

    /// A float32 array from row-major values.
    pub fn from_f32(what: &str, shape: Vec<usize>, values: &[f32]) -> Result<Self, OpenpiError> {
        let data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        Self::new(what, DType::F32, shape, data)
    }

    /// A uint8 array.
    pub fn from_u8(what: &str, shape: Vec<usize>, values: Vec<u8>) -> Result<Self, OpenpiError> {
        Self::new(what, DType::U8, shape, values)
    }

    /// The dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The shape (empty for a 0-d array or numpy scalar).
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The raw little-endian element bytes in C order.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// Consumes the array, returning its bytes.
    pub fn into_data(self) -> Vec<u8> {
        self.data
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every element as f64 in C order; text dtypes are a typed error naming `what`.
    pub fn to_f64_vec(&self, what: &str) -> Result<Vec<f64>, OpenpiError> {
        let d = &self.data;
        fn chunks<const N: usize>(d: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
            d.chunks_exact(N).map(|c| {
                let mut a = [0u8; N];
                a.copy_from_slice(c);
                a
            })
        }
        Ok(match self.dtype {
            DType::Bool => d.iter().map(|&b| f64::from(u8::from(b != 0))).collect(),
            DType::U8 => d.iter().map(|&b| f64::from(b)).collect(),
            DType::I8 => d.iter().map(|&b| f64::from(b as i8)).collect(),
            DType::U16 => chunks(d)
                .map(|c| f64::from(u16::from_le_bytes(c)))
                .collect(),
            DType::I16 => chunks(d)
                .map(|c| f64::from(i16::from_le_bytes(c)))
                .collect(),
            DType::U32 => chunks(d)
                .map(|c| f64::from(u32::from_le_bytes(c)))
                .collect(),
            DType::I32 => chunks(d)
                .map(|c| f64::from(i32::from_le_bytes(c)))
                .collect(),
            DType::U64 => chunks(d).map(|c| u64::from_le_bytes(c) as f64).collect(),
            DType::I64 => chunks(d).map(|c| i64::from_le_bytes(c) as f64).collect(),
            DType::F16 => chunks(d)
                .map(|c| f64::from(half::f16::from_le_bytes(c)))
                .collect(),
            DType::F32 => chunks(d)
                .map(|c| f64::from(f32::from_le_bytes(c)))
                .collect(),
            DType::F64 => chunks(d).map(f64::from_le_bytes).collect(),
            DType::Unicode(_) | DType::Bytes(_) => {
                return Err(OpenpiError::WrongType {
                    key: what.into(),
                    expected: "a numeric array".into(),
                    found: format!("an array of dtype {}", self.dtype.numpy_str()),
                })
            }
        })
    }

    /// The text of a single-element `<U`/`|S` array (NUL padding stripped, as numpy does).
    pub fn to_text(&self, what: &str) -> Result<String, OpenpiError> {
        let wrong = |found: String| OpenpiError::WrongType {
            key: what.into(),
            expected: "a string (str, bytes or a one-element numpy text array)".into(),
            found,
        };
        if self.len() != 1 {
            return Err(wrong(format!(
                "a {} array of shape {:?}",
                self.dtype.numpy_str(),
                self.shape
            )));
        }
        let text = match self.dtype {
            DType::Unicode(_) => {
                let mut s = String::new();
                for c in self.data.chunks_exact(4) {
                    let code = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    if code == 0 {
                        break;
                    }
                    s.push(
                        char::from_u32(code).ok_or_else(|| OpenpiError::InvalidText {
                            what: what.into(),
                            reason: format!("code point {code:#x} is not a Unicode scalar"),
                        })?,
                    );
                }
                s
            }
            DType::Bytes(_) => {
                let end = self
                    .data
                    .iter()
                    .position(|&b| b == 0)
                    .unwrap_or(self.data.len());
                String::from_utf8(self.data[..end].to_vec()).map_err(|e| {
                    OpenpiError::InvalidText {
                        what: what.into(),
                        reason: e.to_string(),
                    }
                })?
            }
            other => return Err(wrong(format!("an array of dtype {}", other.numpy_str()))),
        };
        Ok(text)
    }
}

/// `product(shape) * item_size` with overflow checked, so a hostile shape cannot wrap around.
pub(crate) fn expected_bytes(
    what: &str,
    dtype: DType,
    shape: &[usize],
) -> Result<usize, OpenpiError> {
    shape
        .iter()
        .try_fold(dtype.item_size(), |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| OpenpiError::ShapeOverflow {
            what: what.into(),
            shape: shape.to_vec(),
        })
}

/// One decoded msgpack-numpy value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// msgpack nil (Python `None`).
    Nil,
    /// A boolean.
    Bool(bool),
    /// A signed integer (msgpack negative or positive ints that fit i64).
    Int(i64),
    /// An unsigned integer above `i64::MAX`.
    UInt(u64),
    /// A float (msgpack float32 values are widened).
    Float(f64),
    /// UTF-8 text (msgpack str).
    Str(String),
    /// Raw bytes (msgpack bin; Python `bytes`).
    Bin(Vec<u8>),
    /// A list or tuple.
    Array(Vec<Value>),
    /// A dict, in wire order; keys are usually [`Value::Str`] (or [`Value::Bin`] for numpy's
    /// markers).
    Map(Vec<(Value, Value)>),
    /// A numpy array or scalar (a scalar has an empty shape).
    NdArray(NdArray),
}

impl Value {
    /// A map with text keys, the usual shape of metadata and replies.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Self {
        Self::Map(
            entries
                .into_iter()
                .map(|(k, v)| (Value::Str(k.into()), v))
                .collect(),
        )
    }

    /// The entry under a text key (a str or bin key with those bytes), the first if repeated.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Self::Map(entries) => entries
                .iter()
                .find(|(k, _)| k.key_text() == Some(key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The key text of a str key, or of a bin key that is valid UTF-8.
    pub fn key_text(&self) -> Option<&str> {
        match self {
            Self::Str(s) => Some(s),
            Self::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }

    /// A short description of the value's type, for error messages.
    pub fn type_name(&self) -> String {
        match self {
            Self::Nil => "None".into(),
            Self::Bool(_) => "a bool".into(),
            Self::Int(_) | Self::UInt(_) => "an int".into(),
            Self::Float(_) => "a float".into(),
            Self::Str(_) => "a str".into(),
            Self::Bin(_) => "bytes".into(),
            Self::Array(a) => format!("a list of {}", a.len()),
            Self::Map(m) => format!("a dict of {} keys", m.len()),
            Self::NdArray(a) => format!(
                "an array of dtype {} and shape {:?}",
                a.dtype().numpy_str(),
                a.shape()
            ),
        }
    }
}

impl From<bool> for Value {
    fn from(v: bool) -> Self {
        Self::Bool(v)
    }
}

impl From<i64> for Value {
    fn from(v: i64) -> Self {
        Self::Int(v)
    }
}

impl From<usize> for Value {
    fn from(v: usize) -> Self {
        match i64::try_from(v) {
            Ok(i) => Self::Int(i),
            Err(_) => Self::UInt(v as u64),
        }
    }
}

impl From<f64> for Value {
    fn from(v: f64) -> Self {
        Self::Float(v)
    }
}

impl From<&str> for Value {
    fn from(v: &str) -> Self {
        Self::Str(v.into())
    }
}

impl From<String> for Value {
    fn from(v: String) -> Self {
        Self::Str(v)
    }
}

impl From<NdArray> for Value {
    fn from(v: NdArray) -> Self {
        Self::NdArray(v)
    }
}

impl<T: Into<Value>> From<Vec<T>> for Value {
    fn from(v: Vec<T>) -> Self {
        Self::Array(v.into_iter().map(Into::into).collect())
    }
}

impl From<serde_json::Value> for Value {
    /// JSON numbers become ints when they are integers, else floats; objects keep their order.
    fn from(v: serde_json::Value) -> Self {
        use serde_json::Value as J;
        match v {
            J::Null => Self::Nil,
            J::Bool(b) => Self::Bool(b),
            J::Number(n) => match (n.as_i64(), n.as_u64()) {
                (Some(i), _) => Self::Int(i),
                (None, Some(u)) => Self::UInt(u),
                _ => Self::Float(n.as_f64().unwrap_or(f64::NAN)),
            },
            J::String(s) => Self::Str(s),
            J::Array(a) => Self::Array(a.into_iter().map(Into::into).collect()),
            J::Object(o) => Self::map(o.into_iter().map(|(k, v)| (k, v.into()))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_dtype_strings_parse_and_print_back() {
        for s in [
            "|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8",
            "<U7", "|S3",
        ] {
            let d = DType::parse("x", s).unwrap();
            assert_eq!(d.numpy_str(), s);
        }
        assert_eq!(DType::parse("x", "<U7").unwrap().item_size(), 28);
    }

    #[test]
    fn big_endian_complex_and_object_dtypes_are_refused_by_name() {
        for s in [">f4", "<c8", "|O", "|V8", "", "<f", "<f3", "<U0", "f4"] {
            let err = DType::parse("observation/state", s).unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains("observation/state"), "{msg}");
            assert!(msg.contains(&format!("`{s}`")), "{msg}");
        }
    }

    #[test]
    fn array_bytes_must_match_the_shape() {
        let err = NdArray::new("img", DType::U8, vec![2, 2, 3], vec![0; 11]).unwrap_err();
        assert!(matches!(
            err,
            OpenpiError::ArrayBytes {
                expected: 12,
                actual: 11,
                ..
            }
        ));
        let overflow = NdArray::new("img", DType::F64, vec![usize::MAX, 2], vec![]);
        assert!(matches!(overflow, Err(OpenpiError::ShapeOverflow { .. })));
    }

    #[test]
    fn numeric_arrays_widen_to_f64() {
        let a = NdArray::new(
            "s",
            DType::I16,
            vec![3],
            [-2i16, 0, 7].iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
        .unwrap();
        assert_eq!(a.to_f64_vec("s").unwrap(), vec![-2.0, 0.0, 7.0]);
        let h = NdArray::new(
            "h",
            DType::F16,
            vec![2],
            [half::f16::from_f32(0.5), half::f16::from_f32(-3.0)]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        )
        .unwrap();
        assert_eq!(h.to_f64_vec("h").unwrap(), vec![0.5, -3.0]);
    }

    #[test]
    fn text_arrays_decode_and_strip_padding() {
        let data: Vec<u8> = "héllo\0\0"
            .chars()
            .flat_map(|c| (c as u32).to_le_bytes())
            .collect();
        let a = NdArray::new("p", DType::Unicode(7), vec![], data).unwrap();
        assert_eq!(a.to_text("p").unwrap(), "héllo");
        let bad = NdArray::new(
            "p",
            DType::Unicode(1),
            vec![],
            0xD800u32.to_le_bytes().to_vec(),
        )
        .unwrap();
        assert!(matches!(
            bad.to_text("p"),
            Err(OpenpiError::InvalidText { .. })
        ));
        let nums = NdArray::from_f64("p", vec![1], &[1.0]).unwrap();
        assert!(matches!(
            nums.to_text("p"),
            Err(OpenpiError::WrongType { .. })
        ));
    }

    #[test]
    fn map_lookup_accepts_str_and_bin_keys() {
        let m = Value::Map(vec![
            (Value::Bin(b"__ndarray__".to_vec()), Value::Bool(true)),
            (Value::Str("prompt".into()), Value::Str("go".into())),
        ]);
        assert_eq!(m.get("__ndarray__"), Some(&Value::Bool(true)));
        assert_eq!(m.get("prompt"), Some(&Value::Str("go".into())));
        assert_eq!(m.get("absent"), None);
    }
}
