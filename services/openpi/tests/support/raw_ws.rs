//! A deliberately raw, blocking WebSocket client (RFC 6455, client side) for sending frames a
//! well-behaved client never would.
//!
//! Shared by vla-openpi's tests and the root `tests/openpi_client.rs` (included by path, so it
//! needs nothing but std). It does the upgrade handshake, sends single unfragmented masked
//! frames of any opcode and payload, and reads the server's unfragmented frames; ping frames
//! from the server are skipped.

#![allow(dead_code)]

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

/// Opcode of a text frame.
pub const TEXT: u8 = 0x1;
/// Opcode of a binary frame.
pub const BINARY: u8 = 0x2;
/// Opcode of a close frame.
pub const CLOSE: u8 = 0x8;

/// What the server sent.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Reply {
    /// A binary frame (msgpack).
    Binary(Vec<u8>),
    /// A text frame (an error, in openpi's protocol).
    Text(String),
    /// A close frame with its status code, if any.
    Close(Option<u16>),
}

/// One raw connection.
pub struct RawWs {
    stream: TcpStream,
}

impl RawWs {
    /// Connects and upgrades; the server's first frame (metadata) is left unread.
    pub fn connect(addr: SocketAddr) -> io::Result<Self> {
        let mut stream = TcpStream::connect(addr)?;
        stream.set_read_timeout(Some(Duration::from_secs(30)))?;
        stream.set_nodelay(true)?;
        write!(
            stream,
            "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )?;
        // Read the response head byte by byte so no frame byte after it is consumed.
        let mut head = Vec::new();
        let mut byte = [0u8; 1];
        while !head.ends_with(b"\r\n\r\n") {
            stream.read_exact(&mut byte)?;
            head.push(byte[0]);
            if head.len() > 16 << 10 {
                return Err(io::Error::other("handshake response too long"));
            }
        }
        let head = String::from_utf8_lossy(&head);
        if !head.starts_with("HTTP/1.1 101") {
            return Err(io::Error::other(format!("upgrade refused: {head}")));
        }
        Ok(Self { stream })
    }

    /// Sends one final frame with `opcode` and `payload`, masked as a client must.
    pub fn send(&mut self, opcode: u8, payload: &[u8]) -> io::Result<()> {
        let mask = [0x37u8, 0xfa, 0x21, 0x3d];
        let mut frame = vec![0x80 | (opcode & 0x0f)];
        match payload.len() {
            n if n < 126 => frame.push(0x80 | n as u8),
            n if n <= usize::from(u16::MAX) => {
                frame.push(0x80 | 126);
                frame.extend((n as u16).to_be_bytes());
            }
            n => {
                frame.push(0x80 | 127);
                frame.extend((n as u64).to_be_bytes());
            }
        }
        frame.extend(mask);
        frame.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.stream.write_all(&frame)
    }

    /// Sends a text frame.
    pub fn send_text(&mut self, text: &str) -> io::Result<()> {
        self.send(TEXT, text.as_bytes())
    }

    /// Sends a binary frame.
    pub fn send_binary(&mut self, payload: &[u8]) -> io::Result<()> {
        self.send(BINARY, payload)
    }

    /// Reads the next data or close frame (pings and pongs skipped).
    pub fn recv(&mut self) -> io::Result<Reply> {
        loop {
            let mut h = [0u8; 2];
            self.stream.read_exact(&mut h)?;
            let opcode = h[0] & 0x0f;
            let len = match h[1] & 0x7f {
                126 => {
                    let mut b = [0u8; 2];
                    self.stream.read_exact(&mut b)?;
                    u64::from(u16::from_be_bytes(b))
                }
                127 => {
                    let mut b = [0u8; 8];
                    self.stream.read_exact(&mut b)?;
                    u64::from_be_bytes(b)
                }
                n => u64::from(n),
            };
            if len > 256 << 20 {
                return Err(io::Error::other(format!("server frame of {len} bytes")));
            }
            let mut payload = vec![0u8; len as usize];
            self.stream.read_exact(&mut payload)?;
            return Ok(match opcode {
                BINARY => Reply::Binary(payload),
                TEXT => Reply::Text(String::from_utf8_lossy(&payload).into_owned()),
                CLOSE => Reply::Close(
                    (payload.len() >= 2).then(|| u16::from_be_bytes([payload[0], payload[1]])),
                ),
                // Ping (0x9), pong (0xa): nothing to report.
                _ => continue,
            });
        }
    }
}

/// Just enough msgpack to hand-build observation frames (std only, for the root test, which
/// does not link this crate's codec). Each function returns one encoded value or header.
pub mod msgpack {
    /// A map header for `n` entries.
    pub fn map(n: usize) -> Vec<u8> {
        match n {
            0..=15 => vec![0x80 | n as u8],
            _ => [vec![0xde], (n as u16).to_be_bytes().to_vec()].concat(),
        }
    }

    /// An array header for `n` items.
    pub fn array(n: usize) -> Vec<u8> {
        match n {
            0..=15 => vec![0x90 | n as u8],
            _ => [vec![0xdc], (n as u16).to_be_bytes().to_vec()].concat(),
        }
    }

    /// A str.
    pub fn str(s: &str) -> Vec<u8> {
        let n = s.len();
        let head = match n {
            0..=31 => vec![0xa0 | n as u8],
            32..=255 => vec![0xd9, n as u8],
            _ => [vec![0xda], (n as u16).to_be_bytes().to_vec()].concat(),
        };
        [head, s.as_bytes().to_vec()].concat()
    }

    /// A bin (bytes), with a 32-bit length.
    pub fn bin(b: &[u8]) -> Vec<u8> {
        [
            vec![0xc6],
            (b.len() as u32).to_be_bytes().to_vec(),
            b.to_vec(),
        ]
        .concat()
    }

    /// A non-negative integer (uint 32).
    pub fn uint(u: u32) -> Vec<u8> {
        [vec![0xce], u.to_be_bytes().to_vec()].concat()
    }

    /// A numpy array the way `msgpack_numpy` packs it (bin marker keys).
    pub fn ndarray(dtype: &str, shape: &[u32], data: &[u8]) -> Vec<u8> {
        let mut out = map(4);
        out.extend(bin(b"__ndarray__"));
        out.push(0xc3);
        out.extend(bin(b"data"));
        out.extend(bin(data));
        out.extend(bin(b"dtype"));
        out.extend(str(dtype));
        out.extend(bin(b"shape"));
        out.extend(array(shape.len()));
        for &d in shape {
            out.extend(uint(d));
        }
        out
    }

    /// A dict of str keys to already-encoded values.
    pub fn dict(entries: &[(&str, Vec<u8>)]) -> Vec<u8> {
        let mut out = map(entries.len());
        for (k, v) in entries {
            out.extend(str(k));
            out.extend_from_slice(v);
        }
        out
    }
}
