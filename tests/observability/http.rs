//! A minimal HTTP/1.1 client for loopback only, and the few Prometheus HTTP API calls the
//! observability test makes with it.
//!
//! In: a port on 127.0.0.1 (no other host can be named, so nothing here can reach beyond this
//! machine) and a path. Out: the status and body of one `GET`, and the decoded answers of
//! `/api/v1/query`, `/api/v1/targets` and `/api/v1/label/<name>/values`. Responses are capped
//! in size before they are buffered, and chunked bodies are decoded.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{Ipv4Addr, SocketAddr, TcpStream};
use std::time::Duration;

/// Larger answers are refused (a whole /metrics page is a few hundred KiB).
const MAX_RESPONSE_BYTES: u64 = 32 << 20;

/// One HTTP answer.
pub struct Answer {
    pub status: u16,
    pub body: String,
}

/// `GET path` from `127.0.0.1:port`, with `Connection: close`.
pub fn get(port: u16, path: &str) -> Result<Answer, String> {
    let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
    let timeout = Duration::from_secs(10);
    let mut stream =
        TcpStream::connect_timeout(&addr, timeout).map_err(|e| format!("connect {addr}: {e}"))?;
    stream.set_read_timeout(Some(timeout)).ok();
    stream.set_write_timeout(Some(timeout)).ok();
    let request = format!(
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: */*\r\nConnection: close\r\n\r\n"
    );
    stream
        .write_all(request.as_bytes())
        .map_err(|e| format!("send to {addr}: {e}"))?;
    let mut raw = Vec::new();
    stream
        .take(MAX_RESPONSE_BYTES + 1)
        .read_to_end(&mut raw)
        .map_err(|e| format!("read from {addr}: {e}"))?;
    if raw.len() as u64 > MAX_RESPONSE_BYTES {
        return Err(format!(
            "answer from {addr} over {MAX_RESPONSE_BYTES} bytes"
        ));
    }
    parse_response(&raw).map_err(|e| format!("answer from {addr}{path}: {e}"))
}

/// The status and body of one raw answer (headers, then a plain or chunked body).
pub fn parse_response(raw: &[u8]) -> Result<Answer, String> {
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or("no end of headers")?;
    let head = std::str::from_utf8(&raw[..split]).map_err(|e| format!("headers: {e}"))?;
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or_default();
    let status = status_line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse::<u16>().ok())
        .ok_or_else(|| format!("bad status line `{status_line}`"))?;
    let mut chunked = false;
    let mut length = None;
    for line in lines {
        let Some((name, value)) = line.split_once(':') else {
            continue;
        };
        let value = value.trim();
        if name.eq_ignore_ascii_case("transfer-encoding") && value.contains("chunked") {
            chunked = true;
        } else if name.eq_ignore_ascii_case("content-length") {
            length = value.parse::<usize>().ok();
        }
    }
    let mut body = raw[split + 4..].to_vec();
    if chunked {
        body = dechunk(&body)?;
    } else if let Some(n) = length {
        body.truncate(n);
    }
    let body = String::from_utf8(body).map_err(|e| format!("body is not UTF-8: {e}"))?;
    Ok(Answer { status, body })
}

fn dechunk(mut data: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    loop {
        let end = data
            .windows(2)
            .position(|w| w == b"\r\n")
            .ok_or("chunk size line unterminated")?;
        let size_text = std::str::from_utf8(&data[..end]).map_err(|e| e.to_string())?;
        let size_text = size_text.split(';').next().unwrap_or_default().trim();
        let size = usize::from_str_radix(size_text, 16)
            .map_err(|e| format!("chunk size `{size_text}`: {e}"))?;
        data = &data[end + 2..];
        if size == 0 {
            return Ok(out);
        }
        if data.len() < size + 2 {
            return Err(format!("chunk of {size} bytes truncated"));
        }
        out.extend_from_slice(&data[..size]);
        data = &data[size + 2..];
    }
}

/// Percent-encodes a query-string value (everything but RFC 3986's unreserved characters).
pub fn encode(value: &str) -> String {
    let mut out = String::with_capacity(value.len() * 3);
    for byte in value.bytes() {
        if byte.is_ascii_alphanumeric() || b"-_.~".contains(&byte) {
            out.push(byte as char);
        } else {
            out.push_str(&format!("%{byte:02X}"));
        }
    }
    out
}

fn api(port: u16, path: &str) -> Result<serde_json::Value, String> {
    let answer = get(port, path)?;
    let json: serde_json::Value = serde_json::from_str(&answer.body)
        .map_err(|e| format!("HTTP {} not JSON ({e}): {}", answer.status, answer.body))?;
    if json["status"] != "success" {
        return Err(format!(
            "HTTP {} status {}: {} {}",
            answer.status, json["status"], json["errorType"], json["error"]
        ));
    }
    Ok(json["data"].clone())
}

/// One series of an instant query: its labels and its value as Prometheus prints it.
#[derive(Debug)]
pub struct Series {
    pub labels: BTreeMap<String, String>,
    pub value: String,
}

impl Series {
    /// The value as a number (`NaN`, `+Inf` included).
    pub fn number(&self) -> f64 {
        match self.value.as_str() {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v.parse().unwrap_or(f64::NAN),
        }
    }
}

/// Evaluates `expr` now through `/api/v1/query`: an error unless status is success.
pub fn query(port: u16, expr: &str) -> Result<Vec<Series>, String> {
    let data = api(port, &format!("/api/v1/query?query={}", encode(expr)))?;
    let value_of = |v: &serde_json::Value| v[1].as_str().unwrap_or_default().to_owned();
    match data["resultType"].as_str() {
        Some("vector") => Ok(data["result"]
            .as_array()
            .map(Vec::as_slice)
            .unwrap_or_default()
            .iter()
            .map(|s| Series {
                labels: s["metric"]
                    .as_object()
                    .map(|m| {
                        m.iter()
                            .map(|(k, v)| (k.clone(), v.as_str().unwrap_or_default().to_owned()))
                            .collect()
                    })
                    .unwrap_or_default(),
                value: value_of(&s["value"]),
            })
            .collect()),
        Some("scalar") => Ok(vec![Series {
            labels: BTreeMap::new(),
            value: value_of(&data["result"]),
        }]),
        other => Err(format!("result type {other:?} for `{expr}`")),
    }
}

/// One scrape target as Prometheus reports it.
#[derive(Debug)]
pub struct Target {
    pub job: String,
    pub url: String,
    pub health: String,
    pub last_error: String,
}

/// The active targets of `/api/v1/targets`.
pub fn targets(port: u16) -> Result<Vec<Target>, String> {
    let data = api(port, "/api/v1/targets?state=active")?;
    let text = |v: &serde_json::Value| v.as_str().unwrap_or_default().to_owned();
    Ok(data["activeTargets"]
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or_default()
        .iter()
        .map(|t| Target {
            job: text(&t["labels"]["job"]),
            url: text(&t["scrapeUrl"]),
            health: text(&t["health"]),
            last_error: text(&t["lastError"]),
        })
        .collect())
}

/// The values of `label` over the series `selector` matches (Grafana's `label_values`).
pub fn label_values(port: u16, label: &str, selector: &str) -> Result<Vec<String>, String> {
    let data = api(
        port,
        &format!(
            "/api/v1/label/{}/values?match[]={}",
            encode(label),
            encode(selector)
        ),
    )?;
    Ok(data
        .as_array()
        .map(Vec::as_slice)
        .unwrap_or_default()
        .iter()
        .filter_map(|v| v.as_str().map(str::to_owned))
        .collect())
}
