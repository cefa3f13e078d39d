//! The client side of the metrics endpoint: one HTTP GET, and a parser of the text format.
//!
//! For tests and tools that read a vla-mesh process the way Prometheus does, over a real socket.
//! In: an address and a path; out: the status and body ([`get`]), then the samples of a
//! `/metrics` page ([`Scraped::parse`]) to look values up by name and labels.
//!
//! The page comes from the network, so nothing here trusts it: the response is capped at
//! [`MAX_RESPONSE_BYTES`] before it is buffered, and malformed lines are errors, not panics.
//! Only what the text format 0.0.4 uses is understood: `# ...` lines are skipped, a sample is
//! `name{label="value",...} value [timestamp]` with `\\`, `\"` and `\n` escapes.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::TelemetryError;

/// The largest response [`get`] reads.
pub const MAX_RESPONSE_BYTES: usize = 16 << 20;

/// An HTTP answer: status code and body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HttpAnswer {
    /// The status code.
    pub status: u16,
    /// The body, as text.
    pub body: String,
}

/// `GET path` on `addr` over HTTP/1.1 (`Connection: close`), bounded by `timeout`.
pub async fn get(
    addr: SocketAddr,
    path: &str,
    timeout: Duration,
) -> Result<HttpAnswer, TelemetryError> {
    let target = format!("{addr}{path}");
    let fail = |message: String| TelemetryError::Scrape {
        target: target.clone(),
        message,
    };
    let exchange = async {
        let mut stream = tokio::net::TcpStream::connect(addr)
            .await
            .map_err(|e| fail(format!("connect: {e}")))?;
        let request = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
        stream
            .write_all(request.as_bytes())
            .await
            .map_err(|e| fail(format!("write: {e}")))?;
        let mut raw = Vec::new();
        (&mut stream)
            .take(MAX_RESPONSE_BYTES as u64 + 1)
            .read_to_end(&mut raw)
            .await
            .map_err(|e| fail(format!("read: {e}")))?;
        if raw.len() > MAX_RESPONSE_BYTES {
            return Err(fail(format!("response over {MAX_RESPONSE_BYTES} bytes")));
        }
        parse_response(&raw).map_err(fail)
    };
    match tokio::time::timeout(timeout, exchange).await {
        Ok(answer) => answer,
        Err(_) => Err(fail(format!("no complete answer within {timeout:?}"))),
    }
}

fn parse_response(raw: &[u8]) -> Result<HttpAnswer, String> {
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or("no end of headers")?;
    let head = std::str::from_utf8(&raw[..split]).map_err(|_| "headers are not UTF-8")?;
    let body = &raw[split + 4..];
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or_default();
    let status = status_line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse::<u16>().ok())
        .ok_or_else(|| format!("bad status line {status_line:?}"))?;
    let chunked = lines.any(|l| {
        let l = l.to_ascii_lowercase();
        l.starts_with("transfer-encoding:") && l.contains("chunked")
    });
    let body = if chunked {
        dechunk(body)?
    } else {
        body.to_vec()
    };
    let body = String::from_utf8(body).map_err(|_| "body is not UTF-8")?;
    Ok(HttpAnswer { status, body })
}

fn dechunk(mut body: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    loop {
        let end = body
            .windows(2)
            .position(|w| w == b"\r\n")
            .ok_or("truncated chunk size")?;
        let size_text = std::str::from_utf8(&body[..end]).map_err(|_| "bad chunk size")?;
        let size_text = size_text.split(';').next().unwrap_or_default().trim();
        let size = usize::from_str_radix(size_text, 16)
            .map_err(|_| format!("bad chunk size {size_text:?}"))?;
        body = &body[end + 2..];
        if size == 0 {
            return Ok(out);
        }
        if body.len() < size {
            return Err(format!("chunk of {size} bytes with {} left", body.len()));
        }
        out.extend_from_slice(&body[..size]);
        body = body.get(size + 2..).ok_or("truncated chunk")?;
    }
}

/// One sample of a `/metrics` page.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The sample's name (a histogram's are `<name>_bucket`, `_sum`, `_count`).
    pub name: String,
    /// Its labels.
    pub labels: BTreeMap<String, String>,
    /// Its value.
    pub value: f64,
}

/// Every sample of a `/metrics` page.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scraped {
    /// The samples, in page order.
    pub samples: Vec<Sample>,
}

impl Scraped {
    /// Parses a text-format page; the error names the line.
    pub fn parse(text: &str) -> Result<Scraped, TelemetryError> {
        let mut samples = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let sample = parse_sample(line).map_err(|message| TelemetryError::Scrape {
                target: format!("line {}", n + 1),
                message: format!("{message}: {line:?}"),
            })?;
            samples.push(sample);
        }
        Ok(Scraped { samples })
    }

    /// The value of the one sample `name` whose labels are exactly `labels`.
    pub fn value(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
        self.samples
            .iter()
            .find(|s| {
                s.name == name
                    && s.labels.len() == labels.len()
                    && labels
                        .iter()
                        .all(|(k, v)| s.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|s| s.value)
    }

    /// The sum over samples `name` whose labels include every pair of `labels` (0 when none).
    pub fn sum(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.matching(name, labels).map(|s| s.value).sum()
    }

    /// The samples `name` whose labels include every pair of `labels`.
    pub fn matching<'a>(
        &'a self,
        name: &'a str,
        labels: &'a [(&'a str, &'a str)],
    ) -> impl Iterator<Item = &'a Sample> + 'a {
        self.samples.iter().filter(move |s| {
            s.name == name
                && labels
                    .iter()
                    .all(|(k, v)| s.labels.get(*k).map(String::as_str) == Some(*v))
        })
    }
}

fn parse_sample(line: &str) -> Result<Sample, String> {
    let name_end = line
        .find(|c: char| c == '{' || c.is_whitespace())
        .ok_or("no value")?;
    let name = &line[..name_end];
    if name.is_empty() {
        return Err("empty name".into());
    }
    let mut rest = &line[name_end..];
    let mut labels = BTreeMap::new();
    if let Some(after) = rest.strip_prefix('{') {
        rest = parse_labels(after, &mut labels)?;
    }
    let value_text = rest.split_whitespace().next().ok_or("no value")?;
    let value = match value_text {
        "+Inf" | "Inf" => f64::INFINITY,
        "-Inf" => f64::NEG_INFINITY,
        "NaN" => f64::NAN,
        v => v.parse::<f64>().map_err(|_| format!("bad value {v:?}"))?,
    };
    Ok(Sample {
        name: name.to_owned(),
        labels,
        value,
    })
}

/// Parses `k="v",...}` and returns what follows the closing brace.
fn parse_labels<'a>(
    mut s: &'a str,
    labels: &mut BTreeMap<String, String>,
) -> Result<&'a str, String> {
    loop {
        s = s.trim_start_matches([' ', ',']);
        if let Some(after) = s.strip_prefix('}') {
            return Ok(after);
        }
        let eq = s.find('=').ok_or("label without '='")?;
        let key = s[..eq].trim().to_owned();
        s = s[eq + 1..]
            .strip_prefix('"')
            .ok_or("label value without quotes")?;
        let mut value = String::new();
        let mut chars = s.char_indices();
        let end = loop {
            match chars.next() {
                Some((i, '"')) => break i,
                Some((_, '\\')) => match chars.next() {
                    Some((_, 'n')) => value.push('\n'),
                    Some((_, c)) => value.push(c),
                    None => return Err("unterminated escape".into()),
                },
                Some((_, c)) => value.push(c),
                None => return Err("unterminated label value".into()),
            }
        };
        labels.insert(key, value);
        s = &s[end + 1..];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_found_by_name_and_exact_labels() {
        let page = "# HELP x y\n# TYPE vla_r_total counter\n\
            vla_r_total{model=\"m\",outcome=\"ok\"} 3\n\
            vla_r_total{model=\"m\",outcome=\"overloaded\"} 1\n\
            vla_h_bucket{le=\"+Inf\",model=\"a\\\"b\"} 7\n\
            vla_ready 1 1700000000\n";
        let s = Scraped::parse(page).unwrap();
        assert_eq!(
            s.value("vla_r_total", &[("model", "m"), ("outcome", "ok")]),
            Some(3.0)
        );
        assert_eq!(s.value("vla_r_total", &[("model", "m")]), None);
        assert_eq!(s.sum("vla_r_total", &[("model", "m")]), 4.0);
        assert_eq!(
            s.value("vla_h_bucket", &[("le", "+Inf"), ("model", "a\"b")]),
            Some(7.0)
        );
        assert_eq!(s.value("vla_ready", &[]), Some(1.0));
    }

    #[test]
    fn malformed_lines_are_errors_naming_the_line() {
        for bad in [
            "x{a=\"1\" 2",
            "x{a=1} 2",
            "x 1x",
            "x{a=\"1\\",
            "{a=\"b\"} 1",
        ] {
            let err = Scraped::parse(bad).unwrap_err();
            assert!(err.to_string().contains("line 1"), "{bad}: {err}");
        }
    }

    #[test]
    fn responses_parse_with_and_without_chunking() {
        let plain = b"HTTP/1.1 503 Service Unavailable\r\ncontent-length: 4\r\n\r\nnope";
        assert_eq!(
            parse_response(plain).unwrap(),
            HttpAnswer {
                status: 503,
                body: "nope".into()
            }
        );
        let chunked = b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n3\r\nabc\r\n2\r\nde\r\n0\r\n\r\n";
        assert_eq!(parse_response(chunked).unwrap().body, "abcde");
        assert!(
            parse_response(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nff\r\nab")
                .is_err()
        );
        assert!(parse_response(b"garbage").is_err());
    }
}
