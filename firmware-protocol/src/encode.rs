//! Encoding typed messages into canonical wire lines (`… *CC\n` in protocol 1, `… *CCCC\n` in
//! protocol 2) in a caller's buffer. `encode` seals with CRC-8 (protocol 1), `encode_as` with
//! the [`Checksum`] of the session.

use crate::crc::Checksum;
use crate::error::EncodeError;
use crate::message::{
    Capabilities, Command, DeviceLine, ErrorReply, Event, EventKind, Motion, OkBody, Reply,
    Request, Side, Status, LAMPS, MAX_DEVICE_LINE, MAX_REQUEST_LINE, TRIGGER_MS_MAX,
};
use crate::number::{dec3, uint, Millideg};

/// Appends to a byte buffer, remembering overflow instead of panicking.
struct Writer<'a> {
    buf: &'a mut [u8],
    len: usize,
    overflow: bool,
}

impl<'a> Writer<'a> {
    fn new(buf: &'a mut [u8]) -> Self {
        Writer {
            buf,
            len: 0,
            overflow: false,
        }
    }

    fn bytes(&mut self, b: &[u8]) -> &mut Self {
        match self.buf.get_mut(self.len..self.len + b.len()) {
            Some(dst) => dst.copy_from_slice(b),
            None => self.overflow = true,
        }
        self.len += b.len();
        self
    }

    fn str(&mut self, s: &str) -> &mut Self {
        self.bytes(s.as_bytes())
    }

    fn uint(&mut self, v: u64) -> &mut Self {
        self.bytes(uint(v).as_bytes())
    }

    fn angle(&mut self, a: Millideg) -> &mut Self {
        self.bytes(dec3(i64::from(a.0)).as_bytes())
    }

    fn dec3u(&mut self, v: u32) -> &mut Self {
        self.bytes(dec3(i64::from(v)).as_bytes())
    }

    /// ` key=`
    fn key(&mut self, k: &str) -> &mut Self {
        self.bytes(b" ").str(k).bytes(b"=")
    }

    /// Appends ` *CC\n` (or ` *CCCC\n`) over everything written so far; returns the total length.
    fn seal(&mut self, max: usize, checksum: Checksum) -> Result<usize, EncodeError> {
        let content_len = self.len;
        let cc = if self.overflow {
            [b'0'; 4]
        } else {
            checksum.hex(checksum.compute(&self.buf[..content_len]))
        };
        self.bytes(b" *")
            .bytes(&cc[..checksum.digits()])
            .bytes(b"\n");
        let line_len = self.len - 1;
        if line_len > max {
            return Err(EncodeError::TooLong { len: line_len });
        }
        if self.overflow {
            return Err(EncodeError::BufferTooSmall);
        }
        Ok(self.len)
    }
}

/// Writes `content`, then ` *CC` and LF, into `buf`; returns the length. This is what
/// `btfrig rig crc "LINE"` prints (without the LF). No checks on `content`.
pub fn seal(content: &[u8], buf: &mut [u8]) -> Result<usize, EncodeError> {
    seal_as(content, buf, Checksum::Crc8)
}

/// [`seal`] with the given checksum.
pub fn seal_as(content: &[u8], buf: &mut [u8], checksum: Checksum) -> Result<usize, EncodeError> {
    let mut w = Writer::new(buf);
    w.bytes(content);
    w.seal(usize::MAX, checksum)
}

/// `content` followed by ` *CC` (no LF): a line a person can paste into a terminal.
#[cfg(any(feature = "alloc", test))]
pub fn seal_line(content: &str) -> alloc::string::String {
    seal_line_as(content, Checksum::Crc8)
}

/// `content` followed by ` *CC` or ` *CCCC` (no LF).
#[cfg(any(feature = "alloc", test))]
pub fn seal_line_as(content: &str, checksum: Checksum) -> alloc::string::String {
    let cc = checksum.hex(checksum.compute(content.as_bytes()));
    let mut s = alloc::string::String::with_capacity(content.len() + 6);
    s.push_str(content);
    s.push_str(" *");
    for &d in &cc[..checksum.digits()] {
        s.push(char::from(d));
    }
    s
}

fn check_seq(seq: u16) -> Result<(), EncodeError> {
    if seq == 0 {
        Err(EncodeError::InvalidField { field: "seq" })
    } else {
        Ok(())
    }
}

fn check_height(h: u8) -> Result<(), EncodeError> {
    if h < LAMPS {
        Ok(())
    } else {
        Err(EncodeError::InvalidField { field: "height" })
    }
}

fn bit(b: bool) -> u64 {
    u64::from(b)
}

impl Request {
    /// Writes the canonical protocol-1 line (CRC-8) with LF into `buf`; returns its length.
    pub fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        self.encode_as(buf, Checksum::Crc8)
    }

    /// Writes the canonical line sealed with `checksum`, and LF, into `buf`; returns its length.
    /// A host seals `HELLO` with CRC-8 whatever the session (PROTOCOL.md §2).
    pub fn encode_as(&self, buf: &mut [u8], checksum: Checksum) -> Result<usize, EncodeError> {
        check_seq(self.seq)?;
        let mut w = Writer::new(buf);
        w.uint(u64::from(self.seq))
            .bytes(b" ")
            .str(self.command.verb());
        match self.command {
            Command::Hello { proto } => {
                if proto == 0 {
                    return Err(EncodeError::InvalidField { field: "proto" });
                }
                w.bytes(b" ").uint(u64::from(proto));
            }
            Command::Move { angle } => {
                w.bytes(b" ").angle(angle);
            }
            Command::Lamp { height, on } => {
                check_height(height)?;
                w.bytes(b" ")
                    .uint(u64::from(height))
                    .str(if on { " ON" } else { " OFF" });
            }
            Command::Trigger { ms } => {
                if ms == 0 || ms > TRIGGER_MS_MAX {
                    return Err(EncodeError::InvalidField { field: "ms" });
                }
                w.bytes(b" ").uint(u64::from(ms));
            }
            Command::Home | Command::Status | Command::Stop | Command::Reset => {}
        }
        w.seal(MAX_REQUEST_LINE, checksum)
    }
}

fn capabilities(w: &mut Writer<'_>, c: &Capabilities) -> Result<(), EncodeError> {
    if c.firmware.as_bytes().contains(&b'/') {
        return Err(EncodeError::InvalidField { field: "fw" });
    }
    w.key("fw")
        .bytes(c.firmware.as_bytes())
        .bytes(b"/")
        .bytes(c.version.as_bytes());
    w.key("proto").uint(u64::from(c.proto));
    w.key("heights").uint(u64::from(c.heights));
    w.key("lamps").uint(u64::from(c.lamps));
    w.key("res").uint(u64::from(c.res_mdeg));
    w.key("min").angle(c.min);
    w.key("max").angle(c.max);
    w.key("speed").dec3u(c.speed);
    w.key("accel").dec3u(c.accel);
    w.key("settle").uint(u64::from(c.settle_ms));
    w.key("warmup").uint(u64::from(c.warmup_ms));
    Ok(())
}

fn status(w: &mut Writer<'_>, s: &Status) -> Result<(), EncodeError> {
    w.key("angle").angle(s.angle);
    w.key("homed").uint(bit(s.homed));
    w.key("moving").uint(bit(s.moving));
    w.key("lamp");
    match s.lamp {
        Some(h) => {
            check_height(h)?;
            w.uint(u64::from(h));
        }
        None => {
            w.bytes(b"-");
        }
    }
    w.key("ready").uint(bit(s.ready));
    w.key("estop").uint(bit(s.estop));
    w.key("fault")
        .uint(s.fault.map_or(0, |f| u64::from(f.code())));
    w.key("trig").uint(u64::from(s.trig));
    Ok(())
}

fn error_reply(w: &mut Writer<'_>, e: &ErrorReply) {
    w.bytes(b" ERR ")
        .uint(u64::from(e.code.code()))
        .bytes(b" ")
        .str(e.code.name());
    if let Some(d) = &e.detail {
        w.bytes(b" ").bytes(d.as_bytes());
    }
}

impl Reply {
    /// Writes the canonical protocol-1 line (CRC-8) with LF into `buf`; returns its length.
    pub fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        self.encode_as(buf, Checksum::Crc8)
    }

    /// Writes the canonical line sealed with `checksum`, and LF, into `buf`; returns its length.
    pub fn encode_as(&self, buf: &mut [u8], checksum: Checksum) -> Result<usize, EncodeError> {
        let mut w = Writer::new(buf);
        w.uint(u64::from(self.seq));
        match &self.result {
            Ok(body) => {
                check_seq(self.seq)?;
                w.bytes(b" OK ").str(body.verb());
                match body {
                    OkBody::Hello(c) => capabilities(&mut w, c)?,
                    OkBody::Trigger { count } => {
                        w.key("n").uint(u64::from(*count));
                    }
                    OkBody::Status(s) => status(&mut w, s)?,
                    OkBody::Home | OkBody::Move | OkBody::Lamp | OkBody::Stop | OkBody::Reset => {}
                }
            }
            Err(e) => error_reply(&mut w, e),
        }
        w.seal(MAX_DEVICE_LINE, checksum)
    }
}

impl Event {
    /// Writes the canonical protocol-1 line (CRC-8) with LF into `buf`; returns its length.
    pub fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        self.encode_as(buf, Checksum::Crc8)
    }

    /// Writes the canonical line sealed with `checksum`, and LF, into `buf`; returns its length.
    pub fn encode_as(&self, buf: &mut [u8], checksum: Checksum) -> Result<usize, EncodeError> {
        check_seq(self.seq)?;
        let mut w = Writer::new(buf);
        w.bytes(b"!")
            .uint(u64::from(self.seq))
            .bytes(b" ")
            .str(self.kind.name());
        match self.kind {
            EventKind::Done { motion, angle } => {
                w.str(match motion {
                    Motion::Home => " HOME",
                    Motion::Move => " MOVE",
                });
                w.key("angle").angle(angle);
            }
            EventKind::Limit { side, angle } => {
                w.key("side").str(match side {
                    Side::Min => "min",
                    Side::Max => "max",
                });
                w.key("angle").angle(angle);
            }
            EventKind::Fault { fault } => {
                w.key("code").uint(u64::from(fault.code()));
                w.key("name").str(fault.name());
            }
            EventKind::LampFail { height } | EventKind::LampReady { height } => {
                check_height(height)?;
                w.key("h").uint(u64::from(height));
            }
        }
        w.seal(MAX_DEVICE_LINE, checksum)
    }
}

impl DeviceLine {
    /// Writes the canonical protocol-1 line (CRC-8) with LF into `buf`; returns its length.
    pub fn encode(&self, buf: &mut [u8]) -> Result<usize, EncodeError> {
        self.encode_as(buf, Checksum::Crc8)
    }

    /// Writes the canonical line sealed with `checksum`, and LF, into `buf`; returns its length.
    pub fn encode_as(&self, buf: &mut [u8], checksum: Checksum) -> Result<usize, EncodeError> {
        match self {
            DeviceLine::Reply(r) => r.encode_as(buf, checksum),
            DeviceLine::Event(e) => e.encode_as(buf, checksum),
        }
    }
}

/// `to_line()`: the encoded line as text, checksum included, LF excluded.
#[cfg(any(feature = "alloc", test))]
mod text {
    use super::*;
    use alloc::string::String;

    fn line(
        encode: impl FnOnce(&mut [u8]) -> Result<usize, EncodeError>,
    ) -> Result<String, EncodeError> {
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        let n = encode(&mut buf)?;
        // Encoders write printable ASCII and a final LF only.
        let text = core::str::from_utf8(&buf[..n - 1])
            .map_err(|_| EncodeError::InvalidField { field: "line" })?;
        Ok(String::from(text))
    }

    impl Request {
        /// The encoded protocol-1 line (checksum included, LF excluded).
        pub fn to_line(&self) -> Result<String, EncodeError> {
            line(|b| self.encode(b))
        }
        /// The encoded line sealed with `checksum` (checksum included, LF excluded).
        pub fn to_line_as(&self, checksum: Checksum) -> Result<String, EncodeError> {
            line(|b| self.encode_as(b, checksum))
        }
    }
    impl Reply {
        /// The encoded protocol-1 line (checksum included, LF excluded).
        pub fn to_line(&self) -> Result<String, EncodeError> {
            line(|b| self.encode(b))
        }
        /// The encoded line sealed with `checksum` (checksum included, LF excluded).
        pub fn to_line_as(&self, checksum: Checksum) -> Result<String, EncodeError> {
            line(|b| self.encode_as(b, checksum))
        }
    }
    impl Event {
        /// The encoded protocol-1 line (checksum included, LF excluded).
        pub fn to_line(&self) -> Result<String, EncodeError> {
            line(|b| self.encode(b))
        }
        /// The encoded line sealed with `checksum` (checksum included, LF excluded).
        pub fn to_line_as(&self, checksum: Checksum) -> Result<String, EncodeError> {
            line(|b| self.encode_as(b, checksum))
        }
    }
    impl DeviceLine {
        /// The encoded protocol-1 line (checksum included, LF excluded).
        pub fn to_line(&self) -> Result<String, EncodeError> {
            line(|b| self.encode(b))
        }
        /// The encoded line sealed with `checksum` (checksum included, LF excluded).
        pub fn to_line_as(&self, checksum: Checksum) -> Result<String, EncodeError> {
            line(|b| self.encode_as(b, checksum))
        }
    }
}
