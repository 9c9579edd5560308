//! Decoding wire lines (without their LF) into typed messages; strict, canonical, panic-free.
//!
//! Order of checks: length, printable ASCII, checksum form, checksum value; only then the seq
//! and the tokens. Errors before the checksum held carry no seq (the device answers seq 0).
//! `decode` reads protocol-1 lines (CRC-8); `decode_as` takes the session's [`Checksum`];
//! [`Request::decode_in_session`] adds the rule that a `HELLO` may come in CRC-8 in any session.

use crate::crc::Checksum;
use crate::error::DecodeError;
use crate::message::{
    Capabilities, Command, Detail, DeviceLine, ErrorCode, ErrorReply, Event, EventKind, FaultCode,
    FwText, Motion, OkBody, Reply, Request, Side, Status, LAMPS, MAX_DEVICE_LINE, MAX_REQUEST_LINE,
    TRIGGER_MS_MAX,
};
use crate::number::{parse_dec3, parse_uint, Millideg};

/// Checks length, bytes and checksum; returns the content (everything before ` *CC`).
fn verify(line: &[u8], max: usize, checksum: Checksum) -> Result<&[u8], DecodeError> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.is_empty() {
        return Err(DecodeError::Empty);
    }
    if line.len() > max {
        return Err(DecodeError::TooLong { len: line.len() });
    }
    if let Some(at) = line.iter().position(|&b| !(0x20..=0x7E).contains(&b)) {
        return Err(DecodeError::NotAscii { at });
    }
    let n = line.len();
    let digits = checksum.digits();
    if n < digits + 2 || &line[n - digits - 2..n - digits] != b" *" {
        return Err(if line.contains(&b'*') {
            DecodeError::MalformedChecksum
        } else {
            DecodeError::MissingChecksum
        });
    }
    let found = checksum
        .parse_hex(&line[n - digits..])
        .ok_or(DecodeError::MalformedChecksum)?;
    let content = &line[..n - digits - 2];
    let expected = checksum.compute(content);
    if expected != found {
        return Err(DecodeError::BadChecksum { expected, found });
    }
    Ok(content)
}

/// The tokens after the seq, each separated by exactly one space.
struct Tokens<'a> {
    rest: core::slice::Split<'a, u8, fn(&u8) -> bool>,
    seq: u16,
}

fn is_space(b: &u8) -> bool {
    *b == b' '
}

impl<'a> Tokens<'a> {
    /// `rest` is what follows the seq's space (`None`: nothing followed the seq).
    fn new(rest: Option<&'a [u8]>, seq: u16) -> Result<Self, DecodeError> {
        let rest = rest.ok_or(DecodeError::Syntax { seq })?;
        if rest.is_empty() || rest.split(is_space).any(<[u8]>::is_empty) {
            return Err(DecodeError::Syntax { seq });
        }
        Ok(Tokens {
            rest: rest.split(is_space as fn(&u8) -> bool),
            seq,
        })
    }

    /// The next token, or `Syntax` if there is none.
    fn arg(&mut self) -> Result<&'a [u8], DecodeError> {
        self.rest
            .next()
            .ok_or(DecodeError::Syntax { seq: self.seq })
    }

    /// `Syntax` unless every token was consumed.
    fn end(mut self) -> Result<(), DecodeError> {
        match self.rest.next() {
            None => Ok(()),
            Some(_) => Err(DecodeError::Syntax { seq: self.seq }),
        }
    }

    fn bad(&self, field: &'static str) -> DecodeError {
        DecodeError::BadArgument {
            seq: self.seq,
            field,
        }
    }

    /// Collects the `key=value` tokens left: each of `keys` exactly once, unknown keys ignored.
    fn fields<const K: usize>(self, keys: [&'static str; K]) -> Result<Fields<'a, K>, DecodeError> {
        let seq = self.seq;
        let mut values: [Option<&'a [u8]>; K] = [None; K];
        for tok in self.rest {
            let eq = tok
                .iter()
                .position(|&b| b == b'=')
                .filter(|&i| i > 0)
                .ok_or(DecodeError::Syntax { seq })?;
            let (key, value) = (&tok[..eq], &tok[eq + 1..]);
            if let Some(i) = keys.iter().position(|k| k.as_bytes() == key) {
                if values[i].is_some() {
                    return Err(DecodeError::MissingField {
                        seq,
                        field: keys[i],
                    });
                }
                values[i] = Some(value);
            }
        }
        let mut out: [&'a [u8]; K] = [&[]; K];
        for i in 0..K {
            out[i] = values[i].ok_or(DecodeError::MissingField {
                seq,
                field: keys[i],
            })?;
        }
        Ok(Fields {
            keys,
            values: out,
            seq,
        })
    }
}

/// Values of known keys, by position in `keys`.
struct Fields<'a, const K: usize> {
    keys: [&'static str; K],
    values: [&'a [u8]; K],
    seq: u16,
}

impl<'a, const K: usize> Fields<'a, K> {
    fn bad(&self, i: usize) -> DecodeError {
        DecodeError::BadArgument {
            seq: self.seq,
            field: self.keys[i],
        }
    }
    fn raw(&self, i: usize) -> &'a [u8] {
        self.values[i]
    }
    fn uint<T: TryFrom<u64>>(&self, i: usize) -> Result<T, DecodeError> {
        parse_uint(self.values[i])
            .and_then(|v| T::try_from(v).ok())
            .ok_or(self.bad(i))
    }
    fn angle(&self, i: usize) -> Result<Millideg, DecodeError> {
        Millideg::parse(self.values[i]).ok_or(self.bad(i))
    }
    fn dec3u(&self, i: usize) -> Result<u32, DecodeError> {
        parse_dec3(self.values[i])
            .and_then(|v| u32::try_from(v).ok())
            .ok_or(self.bad(i))
    }
    fn bit(&self, i: usize) -> Result<bool, DecodeError> {
        match self.values[i] {
            b"0" => Ok(false),
            b"1" => Ok(true),
            _ => Err(self.bad(i)),
        }
    }
    fn height(&self, i: usize) -> Result<u8, DecodeError> {
        parse_height(self.values[i]).ok_or(self.bad(i))
    }
}

fn parse_height(tok: &[u8]) -> Option<u8> {
    parse_uint(tok)
        .and_then(|v| u8::try_from(v).ok())
        .filter(|&h| h < LAMPS)
}

/// Splits off the first token (before the first space).
fn split_first(content: &[u8]) -> (&[u8], Option<&[u8]>) {
    match content.iter().position(|&b| b == b' ') {
        Some(i) => (&content[..i], Some(&content[i + 1..])),
        None => (content, None),
    }
}

/// A canonical seq 0..=65535 (callers reject 0 where it is not allowed).
fn parse_seq(tok: &[u8]) -> Result<u16, DecodeError> {
    parse_uint(tok)
        .and_then(|v| u16::try_from(v).ok())
        .ok_or(DecodeError::BadSeq)
}

impl Request {
    /// Decodes one protocol-1 host line (CRC-8; without LF; a trailing CR is ignored).
    pub fn decode(line: &[u8]) -> Result<Request, DecodeError> {
        Self::decode_as(line, Checksum::Crc8)
    }

    /// Decodes one device-side line in a session that agreed on `session` (CRC-8 before any
    /// `HELLO` and in protocol 1). A `HELLO` sealed with CRC-8 is accepted in every session, so
    /// that a host can always handshake; any other CRC-8 line in a CRC-16 session is refused as
    /// `MalformedChecksum` (it may be a damaged CRC-16 line).
    pub fn decode_in_session(line: &[u8], session: Checksum) -> Result<Request, DecodeError> {
        if session == Checksum::Crc16 && Checksum::of_line(line) == Some(Checksum::Crc8) {
            return match Self::decode_as(line, Checksum::Crc8) {
                Ok(r) if matches!(r.command, Command::Hello { .. }) => Ok(r),
                Ok(_) => Err(DecodeError::MalformedChecksum),
                Err(e) => Err(e),
            };
        }
        Self::decode_as(line, session)
    }

    /// Decodes one host line sealed with `checksum` (without LF; a trailing CR is ignored).
    pub fn decode_as(line: &[u8], checksum: Checksum) -> Result<Request, DecodeError> {
        let content = verify(line, MAX_REQUEST_LINE, checksum)?;
        let (seq_tok, rest) = split_first(content);
        let seq = parse_seq(seq_tok)?;
        if seq == 0 {
            return Err(DecodeError::BadSeq);
        }
        let mut t = Tokens::new(rest, seq)?;
        let command = match t.arg()? {
            b"HELLO" => {
                let proto = parse_uint(t.arg()?)
                    .and_then(|v| u16::try_from(v).ok())
                    .filter(|&p| p > 0)
                    .ok_or(t.bad("proto"))?;
                Command::Hello { proto }
            }
            b"HOME" => Command::Home,
            b"MOVE" => {
                let angle = Millideg::parse(t.arg()?).ok_or(t.bad("angle"))?;
                Command::Move { angle }
            }
            b"LAMP" => {
                let height = parse_height(t.arg()?).ok_or(t.bad("height"))?;
                let on = match t.arg()? {
                    b"ON" => true,
                    b"OFF" => false,
                    _ => return Err(t.bad("state")),
                };
                Command::Lamp { height, on }
            }
            b"TRIG" => {
                let ms = parse_uint(t.arg()?)
                    .and_then(|v| u16::try_from(v).ok())
                    .filter(|&ms| (1..=TRIGGER_MS_MAX).contains(&ms))
                    .ok_or(t.bad("ms"))?;
                Command::Trigger { ms }
            }
            b"STAT" => Command::Status,
            b"STOP" => Command::Stop,
            b"RESET" => Command::Reset,
            _ => return Err(DecodeError::UnknownVerb { seq }),
        };
        t.end()?;
        Ok(Request { seq, command })
    }
}

fn decode_capabilities(t: Tokens<'_>) -> Result<Capabilities, DecodeError> {
    let f = t.fields([
        "fw", "proto", "heights", "lamps", "res", "min", "max", "speed", "accel", "settle",
        "warmup",
    ])?;
    let fw = f.raw(0);
    let slash = fw.iter().position(|&b| b == b'/').ok_or(f.bad(0))?;
    let firmware = FwText::from_bytes(&fw[..slash]).map_err(|_| f.bad(0))?;
    let version = FwText::from_bytes(&fw[slash + 1..]).map_err(|_| f.bad(0))?;
    Ok(Capabilities {
        firmware,
        version,
        proto: f.uint(1)?,
        heights: f.uint(2)?,
        lamps: f.uint(3)?,
        res_mdeg: f.uint(4)?,
        min: f.angle(5)?,
        max: f.angle(6)?,
        speed: f.dec3u(7)?,
        accel: f.dec3u(8)?,
        settle_ms: f.uint(9)?,
        warmup_ms: f.uint(10)?,
    })
}

fn decode_status(t: Tokens<'_>) -> Result<Status, DecodeError> {
    let f = t.fields([
        "angle", "homed", "moving", "lamp", "ready", "estop", "fault", "trig",
    ])?;
    let lamp = match f.raw(3) {
        b"-" => None,
        _ => Some(f.height(3)?),
    };
    let fault = match f.uint::<u8>(6)? {
        0 => None,
        code => Some(FaultCode::from_code(code).ok_or(f.bad(6))?),
    };
    Ok(Status {
        angle: f.angle(0)?,
        homed: f.bit(1)?,
        moving: f.bit(2)?,
        lamp,
        ready: f.bit(4)?,
        estop: f.bit(5)?,
        fault,
        trig: f.uint(7)?,
    })
}

fn decode_ok(mut t: Tokens<'_>) -> Result<OkBody, DecodeError> {
    let seq = t.seq;
    let verb = t.arg()?;
    Ok(match verb {
        b"HELLO" => OkBody::Hello(decode_capabilities(t)?),
        b"TRIG" => OkBody::Trigger {
            count: t.fields(["n"])?.uint(0)?,
        },
        b"STAT" => OkBody::Status(decode_status(t)?),
        other => {
            let body = match other {
                b"HOME" => OkBody::Home,
                b"MOVE" => OkBody::Move,
                b"LAMP" => OkBody::Lamp,
                b"STOP" => OkBody::Stop,
                b"RESET" => OkBody::Reset,
                _ => return Err(DecodeError::UnknownVerb { seq }),
            };
            // No keys defined, but later versions may add some: check their form only.
            t.fields([])?;
            body
        }
    })
}

fn decode_err(mut t: Tokens<'_>) -> Result<ErrorReply, DecodeError> {
    let code = parse_uint(t.arg()?)
        .and_then(|v| u8::try_from(v).ok())
        .and_then(ErrorCode::from_code)
        .ok_or(t.bad("code"))?;
    if t.arg()? != code.name().as_bytes() {
        return Err(t.bad("name"));
    }
    let detail = match t.rest.next() {
        None => None,
        Some(d) => Some(Detail::from_bytes(d).map_err(|_| t.bad("detail"))?),
    };
    t.end()?;
    Ok(ErrorReply { code, detail })
}

fn decode_event(seq: u16, mut t: Tokens<'_>) -> Result<EventKind, DecodeError> {
    Ok(match t.arg()? {
        b"DONE" => {
            let motion = match t.arg()? {
                b"HOME" => Motion::Home,
                b"MOVE" => Motion::Move,
                _ => return Err(t.bad("motion")),
            };
            EventKind::Done {
                motion,
                angle: t.fields(["angle"])?.angle(0)?,
            }
        }
        b"LIMIT" => {
            let f = t.fields(["side", "angle"])?;
            let side = match f.raw(0) {
                b"min" => Side::Min,
                b"max" => Side::Max,
                _ => return Err(f.bad(0)),
            };
            EventKind::Limit {
                side,
                angle: f.angle(1)?,
            }
        }
        b"FAULT" => {
            let f = t.fields(["code", "name"])?;
            let fault = FaultCode::from_code(f.uint(0)?).ok_or(f.bad(0))?;
            if f.raw(1) != fault.name().as_bytes() {
                return Err(f.bad(1));
            }
            EventKind::Fault { fault }
        }
        b"LAMP_FAIL" => EventKind::LampFail {
            height: t.fields(["h"])?.height(0)?,
        },
        b"LAMP_READY" => EventKind::LampReady {
            height: t.fields(["h"])?.height(0)?,
        },
        _ => return Err(DecodeError::UnknownVerb { seq }),
    })
}

impl DeviceLine {
    /// Decodes one protocol-1 device line (CRC-8; without LF; a trailing CR is ignored).
    /// Unknown keys are ignored; known keys may come in any order (the encoder writes the
    /// canonical order).
    pub fn decode(line: &[u8]) -> Result<DeviceLine, DecodeError> {
        Self::decode_as(line, Checksum::Crc8)
    }

    /// Decodes a device line with whichever checksum its ending claims: what a host reads while
    /// its `HELLO` is in flight (a v2 device answers in CRC-16, a v1 device in CRC-8). Never
    /// use it once a session is agreed: a damaged line could then pass the weaker check.
    pub fn decode_any(line: &[u8]) -> Result<DeviceLine, DecodeError> {
        Self::decode_as(line, Checksum::of_line(line).unwrap_or(Checksum::Crc8))
    }

    /// Decodes one device line sealed with `checksum`.
    pub fn decode_as(line: &[u8], checksum: Checksum) -> Result<DeviceLine, DecodeError> {
        let content = verify(line, MAX_DEVICE_LINE, checksum)?;
        let (first, rest) = split_first(content);
        if let Some(evseq) = first.strip_prefix(b"!") {
            let seq = parse_seq(evseq)?;
            if seq == 0 {
                return Err(DecodeError::BadSeq);
            }
            let t = Tokens::new(rest, seq)?;
            let kind = decode_event(seq, t)?;
            return Ok(DeviceLine::Event(Event { seq, kind }));
        }
        let seq = parse_seq(first)?;
        let mut t = Tokens::new(rest, seq)?;
        let result = match t.arg()? {
            b"OK" => {
                if seq == 0 {
                    return Err(DecodeError::BadSeq);
                }
                Ok(decode_ok(t)?)
            }
            b"ERR" => Err(decode_err(t)?),
            _ => return Err(DecodeError::UnknownVerb { seq }),
        };
        Ok(DeviceLine::Reply(Reply { seq, result }))
    }
}
