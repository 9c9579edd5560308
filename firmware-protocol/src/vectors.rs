//! Parser for the golden vector files in `vectors/`, so the daemon's driver tests and the
//! simulated firmware's tests replay the same exchanges and malformed inputs.
//!
//! `exchanges.txt`: `# comment`, `== title` starts an exchange, then steps in wire order:
//! `> LINE` host sends, `< LINE` device reply, `! LINE` device event, and `~ LINE` followed by
//! `= LINE`: a device line the host must accept (not canonical) and its canonical form.
//!
//! `malformed.txt`: records starting with `== title`, then `dir: request|device`,
//! `raw: BYTES` (escapes `\\`, `\r`, `\n`, `\t`, `\xNN`; everything after `raw: ` counts),
//! `error: KIND [FIELD]` ([`crate::DecodeError::kind_name`]), `seq: N|-` (the seq hint) and
//! `reply: LINE|-` (what a device answers; `-` for none or for device lines).

use std::fmt;
use std::format;
use std::string::{String, ToString};
use std::vec::Vec;

/// The golden exchanges of protocol 1 (CRC-8), as shipped.
pub const EXCHANGES: &str = include_str!("../vectors/exchanges.txt");
/// The golden exchanges of protocol 2 (CRC-16, negotiated at HELLO), as shipped.
pub const EXCHANGES_V2: &str = include_str!("../vectors/exchanges-v2.txt");
/// The malformed inputs, as shipped.
pub const MALFORMED: &str = include_str!("../vectors/malformed.txt");

/// One step of an exchange, a line as it appears on the wire (no LF).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    /// `>`: the host sends this request line.
    Send(String),
    /// `<`: the device answers with this reply line.
    Reply(String),
    /// `!`: the device sends this event line.
    Event(String),
    /// `~` then `=`: a device line the host must accept, and the canonical line it equals.
    Tolerate {
        /// As received.
        line: String,
        /// What it must decode equal to.
        canonical: String,
    },
}

/// A titled sequence of steps.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Exchange {
    /// The `== title`.
    pub title: String,
    /// 1-based line of the title in the file.
    pub line: usize,
    /// The steps, in wire order.
    pub steps: Vec<Step>,
}

/// Which side decodes the raw bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// The device decodes it with `Request::decode`.
    Request,
    /// The host decodes it with `DeviceLine::decode`.
    Device,
}

/// One malformed input.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Malformed {
    /// The `== title`.
    pub title: String,
    /// 1-based line of the title in the file.
    pub line: usize,
    /// Who decodes it.
    pub direction: Direction,
    /// The line's bytes (without LF).
    pub raw: Vec<u8>,
    /// Expected `DecodeError::kind_name()`.
    pub error: String,
    /// Expected `DecodeError::field()`.
    pub field: Option<String>,
    /// Expected `DecodeError::seq()`.
    pub seq: Option<u16>,
    /// The reply line a device sends (`None`: silence, or a device line).
    pub reply: Option<String>,
}

/// A vector file that does not follow its format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VectorError {
    /// 1-based line number.
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for VectorError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "vector line {}: {}", self.line, self.message)
    }
}

impl std::error::Error for VectorError {}

fn err(line: usize, message: impl Into<String>) -> VectorError {
    VectorError {
        line,
        message: message.into(),
    }
}

/// Lines that are neither blank nor comments, numbered from 1.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
        .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'))
}

/// Parses `exchanges.txt`.
pub fn parse_exchanges(text: &str) -> Result<Vec<Exchange>, VectorError> {
    let mut out: Vec<Exchange> = Vec::new();
    let mut pending_tolerate: Option<(usize, String)> = None;
    for (n, l) in content_lines(text) {
        if let Some(title) = l.strip_prefix("== ") {
            if let Some((tn, _)) = pending_tolerate.take() {
                return Err(err(tn, "'~' line without its '=' line"));
            }
            out.push(Exchange {
                title: title.to_string(),
                line: n,
                steps: Vec::new(),
            });
            continue;
        }
        let ex = out
            .last_mut()
            .ok_or_else(|| err(n, "step before the first '== title'"))?;
        let (tag, line) = l
            .split_once(' ')
            .ok_or_else(|| err(n, "expected '<tag> <line>'"))?;
        if let Some((tn, tolerated)) = pending_tolerate.take() {
            if tag != "=" {
                return Err(err(tn, "'~' line must be followed by '=' line"));
            }
            ex.steps.push(Step::Tolerate {
                line: tolerated,
                canonical: line.to_string(),
            });
            continue;
        }
        let step = match tag {
            ">" => Step::Send(line.to_string()),
            "<" => Step::Reply(line.to_string()),
            "!" => Step::Event(line.to_string()),
            "~" => {
                pending_tolerate = Some((n, line.to_string()));
                continue;
            }
            other => return Err(err(n, format!("unknown tag '{other}'"))),
        };
        ex.steps.push(step);
    }
    if let Some((tn, _)) = pending_tolerate {
        return Err(err(tn, "'~' line without its '=' line"));
    }
    Ok(out)
}

/// Turns `\\`, `\r`, `\n`, `\t`, `\xNN` into bytes; other text is taken as is.
pub fn unescape(s: &str) -> Result<Vec<u8>, String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] != b'\\' {
            out.push(b[i]);
            i += 1;
            continue;
        }
        match b.get(i + 1) {
            Some(b'\\') => out.push(b'\\'),
            Some(b'r') => out.push(b'\r'),
            Some(b'n') => out.push(b'\n'),
            Some(b't') => out.push(b'\t'),
            Some(b'x') => {
                let hex = s
                    .get(i + 2..i + 4)
                    .ok_or_else(|| "truncated \\x escape".to_string())?;
                let v =
                    u8::from_str_radix(hex, 16).map_err(|_| format!("bad \\x escape '{hex}'"))?;
                out.push(v);
                i += 4;
                continue;
            }
            _ => return Err("unknown escape".to_string()),
        }
        i += 2;
    }
    Ok(out)
}

#[derive(Default)]
struct Partial {
    direction: Option<Direction>,
    raw: Option<Vec<u8>>,
    error: Option<(String, Option<String>)>,
    seq: Option<Option<u16>>,
    reply: Option<Option<String>>,
}

fn finish(title: String, line: usize, p: Partial) -> Result<Malformed, VectorError> {
    let missing = |what: &str| err(line, format!("record '{title}' has no '{what}:'"));
    let (error, field) = p.error.ok_or_else(|| missing("error"))?;
    Ok(Malformed {
        direction: p.direction.ok_or_else(|| missing("dir"))?,
        raw: p.raw.ok_or_else(|| missing("raw"))?,
        error,
        field,
        seq: p.seq.ok_or_else(|| missing("seq"))?,
        reply: p.reply.ok_or_else(|| missing("reply"))?,
        title,
        line,
    })
}

/// Parses `malformed.txt`.
pub fn parse_malformed(text: &str) -> Result<Vec<Malformed>, VectorError> {
    let mut out = Vec::new();
    let mut current: Option<(String, usize, Partial)> = None;
    for (n, l) in content_lines(text) {
        if let Some(title) = l.strip_prefix("== ") {
            if let Some((t, tl, p)) = current.take() {
                out.push(finish(t, tl, p)?);
            }
            current = Some((title.to_string(), n, Partial::default()));
            continue;
        }
        let (_, _, p) = current
            .as_mut()
            .ok_or_else(|| err(n, "field before the first '== title'"))?;
        let (key, value) = l
            .split_once(": ")
            .ok_or_else(|| err(n, "expected 'key: value'"))?;
        match key {
            "dir" => {
                p.direction = Some(match value {
                    "request" => Direction::Request,
                    "device" => Direction::Device,
                    _ => return Err(err(n, "dir must be request or device")),
                })
            }
            "raw" => p.raw = Some(unescape(value).map_err(|m| err(n, m))?),
            "error" => {
                let mut parts = value.split(' ');
                let kind = parts.next().unwrap_or("").to_string();
                let field = parts.next().map(str::to_string);
                p.error = Some((kind, field));
            }
            "seq" => {
                p.seq = Some(match value {
                    "-" => None,
                    v => Some(
                        v.parse()
                            .map_err(|_| err(n, "seq must be 0..=65535 or -"))?,
                    ),
                })
            }
            "reply" => {
                p.reply = Some(match value {
                    "-" => None,
                    v => Some(v.to_string()),
                })
            }
            other => return Err(err(n, format!("unknown key '{other}'"))),
        }
    }
    if let Some((t, tl, p)) = current.take() {
        out.push(finish(t, tl, p)?);
    }
    Ok(out)
}
