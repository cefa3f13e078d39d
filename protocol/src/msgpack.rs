//! A raw MessagePack scanner: finds one field of a header map without decoding the rest.
//!
//! [`crate::frame`] must know a frame's message kind before it decodes the body (so a wrong kind
//! is reported as such, not as a body that failed to parse), and must not walk a hostile tensor
//! list to get there. serde cannot stop halfway through a map (rmp-serde insists every entry is
//! consumed), so this module reads markers directly: it skips values iteratively, with a counter
//! of pending values instead of recursion, allocates nothing, and consumes at least one byte per
//! step, so its work is bounded by the header length whatever the header declares. It implements
//! only the part of the MessagePack spec needed to skip any value and read a string.

use crate::error::ProtocolError;

/// A cursor over MessagePack bytes.
pub(crate) struct Scanner<'b> {
    buf: &'b [u8],
    pos: usize,
}

impl<'b> Scanner<'b> {
    pub(crate) fn new(buf: &'b [u8]) -> Self {
        Scanner { buf, pos: 0 }
    }

    fn malformed(&self, what: &str) -> ProtocolError {
        ProtocolError::MalformedHeader(format!("{what} at header byte {}", self.pos))
    }

    fn take(&mut self, n: u64) -> Result<&'b [u8], ProtocolError> {
        let left = (self.buf.len() - self.pos) as u64;
        if n > left {
            return Err(self.malformed(&format!("value needs {n} bytes but {left} remain")));
        }
        let start = self.pos;
        // n <= left, which is a slice length, so it fits usize.
        self.pos += n as usize;
        Ok(&self.buf[start..self.pos])
    }

    fn byte(&mut self) -> Result<u8, ProtocolError> {
        Ok(self.take(1)?[0])
    }

    fn uint_be(&mut self, width: u64) -> Result<u64, ProtocolError> {
        Ok(self
            .take(width)?
            .iter()
            .fold(0u64, |acc, &b| (acc << 8) | u64::from(b)))
    }

    /// Reads a map marker and returns its entry count.
    pub(crate) fn map_len(&mut self) -> Result<u64, ProtocolError> {
        match self.byte()? {
            m @ 0x80..=0x8f => Ok(u64::from(m & 0x0f)),
            0xde => self.uint_be(2),
            0xdf => self.uint_be(4),
            _ => Err(self.malformed("expected a map")),
        }
    }

    /// If the next value is a string, reads and returns it; otherwise skips the value.
    pub(crate) fn str_or_skip(&mut self) -> Result<Option<&'b str>, ProtocolError> {
        let len = match self.buf.get(self.pos) {
            Some(&m @ 0xa0..=0xbf) => {
                self.pos += 1;
                u64::from(m & 0x1f)
            }
            Some(0xd9) => {
                self.pos += 1;
                self.uint_be(1)?
            }
            Some(0xda) => {
                self.pos += 1;
                self.uint_be(2)?
            }
            Some(0xdb) => {
                self.pos += 1;
                self.uint_be(4)?
            }
            _ => {
                self.skip_value()?;
                return Ok(None);
            }
        };
        let bytes = self.take(len)?;
        std::str::from_utf8(bytes)
            .map(Some)
            .map_err(|_| self.malformed("string is not UTF-8"))
    }

    /// Skips exactly one value, including everything nested in it.
    pub(crate) fn skip_value(&mut self) -> Result<(), ProtocolError> {
        let mut pending: u64 = 1;
        while pending > 0 {
            pending -= 1;
            let marker = self.byte()?;
            let (skip, children) = match marker {
                0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
                0x80..=0x8f => (0, 2 * u64::from(marker & 0x0f)),
                0x90..=0x9f => (0, u64::from(marker & 0x0f)),
                0xa0..=0xbf => (u64::from(marker & 0x1f), 0),
                0xc4 | 0xd9 => (self.uint_be(1)?, 0),
                0xc5 | 0xda => (self.uint_be(2)?, 0),
                0xc6 | 0xdb => (self.uint_be(4)?, 0),
                0xc7 => (self.uint_be(1)? + 1, 0),
                0xc8 => (self.uint_be(2)? + 1, 0),
                0xc9 => (self.uint_be(4)? + 1, 0),
                0xca | 0xce | 0xd2 => (4, 0),
                0xcb | 0xcf | 0xd3 => (8, 0),
                0xcc | 0xd0 => (1, 0),
                0xcd | 0xd1 => (2, 0),
                0xd4 => (2, 0),
                0xd5 => (3, 0),
                0xd6 => (5, 0),
                0xd7 => (9, 0),
                0xd8 => (17, 0),
                0xdc => (0, self.uint_be(2)?),
                0xdd => (0, self.uint_be(4)?),
                0xde => (0, 2 * self.uint_be(2)?),
                0xdf => (0, 2 * self.uint_be(4)?),
                0xc1 => return Err(self.malformed("reserved marker 0xc1")),
            };
            self.take(skip)?;
            // At most 2^33 per step; saturating keeps a hostile count from wrapping, and every
            // pending value still needs a byte, so EOF ends the loop.
            pending = pending.saturating_add(children);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Serialize;

    #[derive(Serialize)]
    struct Everything {
        a: u8,
        b: u64,
        c: i64,
        d: f32,
        e: f64,
        f: String,
        g: Vec<u16>,
        h: Option<bool>,
        i: (i8, i32),
        #[serde(with = "serde_bytes_shim")]
        j: Vec<u8>,
    }

    mod serde_bytes_shim {
        pub fn serialize<S: serde::Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
            s.serialize_bytes(v)
        }
    }

    #[test]
    fn skips_exactly_one_value_of_every_common_type() {
        let value = Everything {
            a: 200,
            b: u64::MAX,
            c: -70000,
            d: 1.5,
            e: -2.25,
            f: "x".repeat(300),
            g: (0..20).collect(),
            h: None,
            i: (-3, 1 << 20),
            j: vec![7; 70],
        };
        let mut bytes = rmp_serde::to_vec_named(&value).unwrap();
        let len = bytes.len();
        bytes.push(0xc0);
        let mut s = Scanner::new(&bytes);
        s.skip_value().unwrap();
        assert_eq!(s.pos, len);
    }

    #[test]
    fn finds_strings_and_rejects_truncation() {
        let bytes = rmp_serde::to_vec_named(&("kind", 5u8, "y".repeat(40))).unwrap();
        let mut s = Scanner::new(&bytes);
        // A tuple is an array; skip its marker by hand to reach the elements.
        assert_eq!(s.byte().unwrap(), 0x93);
        assert_eq!(s.str_or_skip().unwrap(), Some("kind"));
        assert_eq!(s.str_or_skip().unwrap(), None);
        assert_eq!(s.str_or_skip().unwrap().map(str::len), Some(40));
        for cut in 0..bytes.len() {
            assert!(
                Scanner::new(&bytes[..cut]).skip_value().is_err(),
                "cut {cut}"
            );
        }
        // An array32 declaring 2^32 - 1 elements ends at EOF, not after 2^32 steps.
        let hostile = [0xdd, 0xff, 0xff, 0xff, 0xff, 0x01];
        assert!(Scanner::new(&hostile).skip_value().is_err());
        assert!(Scanner::new(&[0xc1]).skip_value().is_err());
        assert!(Scanner::new(&[0xa2, 0xff, 0xfe]).str_or_skip().is_err());
    }
}
