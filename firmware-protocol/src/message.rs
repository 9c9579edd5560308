//! The typed messages of protocols 1 and 2 (the same messages; 2 seals lines with CRC-16):
//! requests, replies, events, error and fault codes.
//!
//! Pure data: no encoding here (see `encode`) and no parsing (see `decode`).

use crate::number::Millideg;
use crate::text::Token;

/// The newest protocol version this crate speaks (what a host asks for in `HELLO` first).
pub const PROTO_VERSION: u16 = 2;
/// The oldest protocol version this crate still speaks (a host falls back to it on `VERSION`).
pub const PROTO_OLDEST: u16 = 1;
/// Longest host-to-device line in bytes, checksum included, CR/LF excluded (the device's buffer).
pub const MAX_REQUEST_LINE: usize = 96;
/// Longest device-to-host line in bytes, checksum included, CR/LF excluded (`OK HELLO` is long).
pub const MAX_DEVICE_LINE: usize = 192;
/// Lamps (and heights) on a protocol-1 or -2 rig; lamp/height indices are `0..LAMPS`.
pub const LAMPS: u8 = 6;
/// Longest camera trigger pulse, in ms (`TRIG 1..=1000`).
pub const TRIGGER_MS_MAX: u16 = 1000;
/// How many (seq, line checksum, reply) triples the device remembers for resends.
pub const REPLAY_DEPTH: usize = 8;
/// The device answers within this many ms of receiving a line's LF (`TRIG`: after the pulse).
pub const DEVICE_REPLY_MS: u32 = 20;
/// The host resends a line when no verified reply came within this many ms.
pub const HOST_REPLY_TIMEOUT_MS: u32 = 250;
/// Resends of one line before the host declares the link lost.
pub const HOST_MAX_RESENDS: u32 = 3;
/// Default settle time after `DONE` before triggering, in ms (the device advertises its own).
pub const DEFAULT_SETTLE_MS: u32 = 200;
/// Default lamp warm-up before `LAMP_READY`, in ms (the device advertises its own).
pub const DEFAULT_WARMUP_MS: u32 = 300;

/// Firmware name or version text in `HELLO` (`fw=<name>/<version>`).
pub type FwText = Token<16>;
/// The optional detail token of an `ERR` reply (`proto=1`, a field name, …).
pub type Detail = Token<24>;

/// A command the host sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// `HELLO <proto>`: handshake; must be the first command after power-on or reset.
    Hello {
        /// The protocol version the host speaks (1..=65535).
        proto: u16,
    },
    /// `HOME`: seek the home switch; completes with event `DONE HOME`.
    Home,
    /// `MOVE <deg>`: move to an absolute angle; completes with event `DONE MOVE`.
    Move {
        /// Target angle.
        angle: Millideg,
    },
    /// `LAMP <h> ON|OFF`: one lamp lit at a time; `ON` completes with event `LAMP_READY`.
    Lamp {
        /// Lamp index, `0..LAMPS`.
        height: u8,
        /// `ON` or `OFF`.
        on: bool,
    },
    /// `TRIG <ms>`: camera trigger pulse; the reply comes after the pulse ends.
    Trigger {
        /// Pulse length, `1..=TRIGGER_MS_MAX`.
        ms: u16,
    },
    /// `STAT`: report the device state.
    Status,
    /// `STOP`: emergency stop; halts motion, all lamps off, latches estop.
    Stop,
    /// `RESET`: clears estop and faults, un-homes.
    Reset,
}

impl Command {
    /// The wire verb (`HELLO`, `HOME`, `MOVE`, `LAMP`, `TRIG`, `STAT`, `STOP`, `RESET`).
    pub fn verb(&self) -> &'static str {
        match self {
            Command::Hello { .. } => "HELLO",
            Command::Home => "HOME",
            Command::Move { .. } => "MOVE",
            Command::Lamp { .. } => "LAMP",
            Command::Trigger { .. } => "TRIG",
            Command::Status => "STAT",
            Command::Stop => "STOP",
            Command::Reset => "RESET",
        }
    }
}

/// One host line: a sequence number and a command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Request {
    /// 1..=65535, incremented per new command, wrapping 65535 -> 1; a resend keeps it.
    pub seq: u16,
    /// What to do.
    pub command: Command,
}

/// The next sequence number after `seq` (65535 wraps to 1; 0 is never produced).
pub fn next_seq(seq: u16) -> u16 {
    seq.checked_add(1).unwrap_or(1)
}

/// What the device reports in `OK HELLO`: who it is and how it moves, so the host can time it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Capabilities {
    /// Firmware name (`fw=<name>/…`); may not contain `/`.
    pub firmware: FwText,
    /// Firmware version (`fw=…/<version>`).
    pub version: FwText,
    /// Protocol version the device will speak in this session (equals the host's).
    pub proto: u16,
    /// Number of lamp heights (6 in protocol 1).
    pub heights: u8,
    /// Number of lamps (6 in protocol 1).
    pub lamps: u8,
    /// Positioning resolution in millidegrees (`res=<mdeg>`, an integer).
    pub res_mdeg: u32,
    /// Lowest reachable angle (travel limit).
    pub min: Millideg,
    /// Highest reachable angle (travel limit).
    pub max: Millideg,
    /// Cruise speed in millidegrees per second (wire: degrees/s with 3 decimals).
    pub speed: u32,
    /// Acceleration (and deceleration) in millidegrees per second² (wire: degrees/s²).
    pub accel: u32,
    /// Time the arm needs to stop vibrating after `DONE`, before a trigger, in ms.
    pub settle_ms: u32,
    /// Lamp warm-up from `LAMP h ON` to `LAMP_READY`, in ms.
    pub warmup_ms: u32,
}

/// A motor fault, latched until `RESET` (`FAULT code=<n> name=<NAME>`, `fault=<n>` in `STAT`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultCode {
    /// 1: the motor stalled (blocked arm, lost steps).
    Stall = 1,
    /// 2: the motor driver reported over-current or over-temperature.
    Driver = 2,
    /// 3: the position feedback disagrees with the commanded position.
    Encoder = 3,
}

impl FaultCode {
    /// Every fault code, in code order.
    pub const ALL: [FaultCode; 3] = [FaultCode::Stall, FaultCode::Driver, FaultCode::Encoder];

    /// The wire number.
    pub fn code(self) -> u8 {
        self as u8
    }
    /// The wire name (`STALL`, `DRIVER`, `ENCODER`).
    pub fn name(self) -> &'static str {
        match self {
            FaultCode::Stall => "STALL",
            FaultCode::Driver => "DRIVER",
            FaultCode::Encoder => "ENCODER",
        }
    }
    /// The fault with this wire number.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.code() == code)
    }
}

/// The device state reported by `STAT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status {
    /// Current angle (meaningless while `homed` is false).
    pub angle: Millideg,
    /// Whether a `HOME` completed since power-on or the last `RESET`, `LIMIT` or fault.
    pub homed: bool,
    /// Whether a `HOME` or `MOVE` is in progress.
    pub moving: bool,
    /// The lit lamp, if any (`lamp=<h>` or `lamp=-`).
    pub lamp: Option<u8>,
    /// Whether the lit lamp finished warming up (false when no lamp is lit).
    pub ready: bool,
    /// Whether an emergency stop is latched.
    pub estop: bool,
    /// The latched motor fault, if any (`fault=0` for none).
    pub fault: Option<FaultCode>,
    /// Trigger pulses fired since power-on.
    pub trig: u32,
}

/// The body of an `OK` reply, one variant per command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OkBody {
    /// `OK HELLO fw=… proto=… …`.
    Hello(Capabilities),
    /// `OK HOME`: accepted; completion is the `DONE HOME` event.
    Home,
    /// `OK MOVE`: accepted; completion is the `DONE MOVE` event.
    Move,
    /// `OK LAMP`: done (OFF) or warming up (ON; then `LAMP_READY`).
    Lamp,
    /// `OK TRIG n=<count>`: the pulse ended.
    Trigger {
        /// Trigger pulses fired since power-on, this one included.
        count: u32,
    },
    /// `OK STAT …`.
    Status(Status),
    /// `OK STOP`.
    Stop,
    /// `OK RESET`.
    Reset,
}

impl OkBody {
    /// The verb echoed after `OK`.
    pub fn verb(&self) -> &'static str {
        match self {
            OkBody::Hello(_) => "HELLO",
            OkBody::Home => "HOME",
            OkBody::Move => "MOVE",
            OkBody::Lamp => "LAMP",
            OkBody::Trigger { .. } => "TRIG",
            OkBody::Status(_) => "STAT",
            OkBody::Stop => "STOP",
            OkBody::Reset => "RESET",
        }
    }

    /// Whether this body is the kind of answer `command` gets.
    pub fn answers(&self, command: &Command) -> bool {
        self.verb() == command.verb()
    }
}

/// The numbered errors of an `ERR` reply. Host reactions are spelled out in PROTOCOL.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorCode {
    /// 1: the line could not be verified (bad/missing checksum, overlong, not ASCII). Seq 0.
    Checksum = 1,
    /// 2: verified but malformed (spacing, argument count, bad seq).
    Syntax = 2,
    /// 3: unknown verb.
    Unknown = 3,
    /// 4: a bad or out-of-range argument; the detail names it.
    Argument = 4,
    /// 5: motion requested before a completed `HOME`.
    NotHomed = 5,
    /// 6: a motion is in progress.
    Busy = 6,
    /// 7: an emergency stop is latched; `RESET` clears it.
    Estop = 7,
    /// 8: the device does not speak the requested protocol; detail `proto=<its version>`.
    Version = 8,
    /// 9: another lamp is lit.
    LampBusy = 9,
    /// 10: the lamp failed and stays off until `RESET`.
    LampFailed = 10,
    /// 11: no `HELLO` since power-on.
    NoHello = 11,
    /// 12: a remembered seq came back with different content.
    SeqReused = 12,
    /// 13: a motor fault is latched; `RESET` clears it.
    Fault = 13,
    /// 14: the target is outside the travel limits.
    Limit = 14,
}

impl ErrorCode {
    /// Every error code, in code order.
    pub const ALL: [ErrorCode; 14] = [
        ErrorCode::Checksum,
        ErrorCode::Syntax,
        ErrorCode::Unknown,
        ErrorCode::Argument,
        ErrorCode::NotHomed,
        ErrorCode::Busy,
        ErrorCode::Estop,
        ErrorCode::Version,
        ErrorCode::LampBusy,
        ErrorCode::LampFailed,
        ErrorCode::NoHello,
        ErrorCode::SeqReused,
        ErrorCode::Fault,
        ErrorCode::Limit,
    ];

    /// The wire number.
    pub fn code(self) -> u8 {
        self as u8
    }

    /// The wire name.
    pub fn name(self) -> &'static str {
        match self {
            ErrorCode::Checksum => "CHECKSUM",
            ErrorCode::Syntax => "SYNTAX",
            ErrorCode::Unknown => "UNKNOWN",
            ErrorCode::Argument => "ARGUMENT",
            ErrorCode::NotHomed => "NOT_HOMED",
            ErrorCode::Busy => "BUSY",
            ErrorCode::Estop => "ESTOP",
            ErrorCode::Version => "VERSION",
            ErrorCode::LampBusy => "LAMP_BUSY",
            ErrorCode::LampFailed => "LAMP_FAILED",
            ErrorCode::NoHello => "NO_HELLO",
            ErrorCode::SeqReused => "SEQ_REUSED",
            ErrorCode::Fault => "FAULT",
            ErrorCode::Limit => "LIMIT",
        }
    }

    /// The error with this wire number.
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.code() == code)
    }
}

/// The body of an `ERR` reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ErrorReply {
    /// What went wrong.
    pub code: ErrorCode,
    /// One optional extra token: `proto=<n>` for `VERSION`, the field name for `ARGUMENT`/`SYNTAX`.
    pub detail: Option<Detail>,
}

impl ErrorReply {
    /// An error without detail.
    pub fn new(code: ErrorCode) -> Self {
        ErrorReply { code, detail: None }
    }

    /// An error whose detail is `detail` if it is a valid token (else without detail).
    pub fn with_detail(code: ErrorCode, detail: &str) -> Self {
        ErrorReply {
            code,
            detail: Detail::from_str(detail).ok(),
        }
    }

    /// `ERR 8 VERSION proto=<device_proto>`.
    pub fn version(device_proto: u16) -> Self {
        let text = crate::number::uint(u64::from(device_proto));
        let mut buf = [0u8; 12];
        buf[..6].copy_from_slice(b"proto=");
        let digits = text.as_bytes();
        buf[6..6 + digits.len()].copy_from_slice(digits);
        ErrorReply {
            code: ErrorCode::Version,
            detail: Detail::from_bytes(&buf[..6 + digits.len()]).ok(),
        }
    }

    /// For `VERSION`: the protocol version the device speaks, from the `proto=<n>` detail.
    pub fn device_proto(&self) -> Option<u16> {
        let detail = self.detail.as_ref()?.as_bytes().strip_prefix(b"proto=")?;
        let v = crate::number::parse_uint(detail)?;
        u16::try_from(v).ok()
    }
}

/// One device reply line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply {
    /// The seq of the command answered; 0 only for `ERR` to a line whose seq is unknown.
    pub seq: u16,
    /// `OK …` or `ERR …`.
    pub result: Result<OkBody, ErrorReply>,
}

/// Which motion a `DONE` event completes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Motion {
    /// `DONE HOME`.
    Home,
    /// `DONE MOVE`.
    Move,
}

/// Which end-of-travel switch a `LIMIT` event reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// `side=min`.
    Min,
    /// `side=max`.
    Max,
}

/// What an asynchronous device event reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    /// `DONE HOME|MOVE angle=<deg>`: a motion completed at `angle`.
    Done {
        /// Which motion.
        motion: Motion,
        /// Where it ended.
        angle: Millideg,
    },
    /// `LIMIT side=min|max angle=<deg>`: an end switch was hit; motion stopped, un-homed.
    Limit {
        /// Which switch.
        side: Side,
        /// Where the arm stopped.
        angle: Millideg,
    },
    /// `FAULT code=<n> name=<NAME>`: a motor fault latched; motion stopped.
    Fault {
        /// Which fault.
        fault: FaultCode,
    },
    /// `LAMP_FAIL h=<h>`: a lamp failed (and is off).
    LampFail {
        /// Lamp index.
        height: u8,
    },
    /// `LAMP_READY h=<h>`: a lamp finished warming up.
    LampReady {
        /// Lamp index.
        height: u8,
    },
}

impl EventKind {
    /// The wire event name.
    pub fn name(&self) -> &'static str {
        match self {
            EventKind::Done { .. } => "DONE",
            EventKind::Limit { .. } => "LIMIT",
            EventKind::Fault { .. } => "FAULT",
            EventKind::LampFail { .. } => "LAMP_FAIL",
            EventKind::LampReady { .. } => "LAMP_READY",
        }
    }
}

/// One asynchronous device line (`!<evseq> …`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Event {
    /// The device's own event counter, 1..=65535, wrapping 65535 -> 1.
    pub seq: u16,
    /// What happened.
    pub kind: EventKind,
}

/// Anything the device sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceLine {
    /// An answer to a command.
    Reply(Reply),
    /// An asynchronous event.
    Event(Event),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_numbered_as_specified() {
        let expected = [
            (1, "CHECKSUM"),
            (2, "SYNTAX"),
            (3, "UNKNOWN"),
            (4, "ARGUMENT"),
            (5, "NOT_HOMED"),
            (6, "BUSY"),
            (7, "ESTOP"),
            (8, "VERSION"),
            (9, "LAMP_BUSY"),
            (10, "LAMP_FAILED"),
            (11, "NO_HELLO"),
            (12, "SEQ_REUSED"),
            (13, "FAULT"),
            (14, "LIMIT"),
        ];
        for (code, name) in expected {
            let e = ErrorCode::from_code(code).unwrap();
            assert_eq!((e.code(), e.name()), (code, name));
        }
        assert_eq!(ErrorCode::from_code(0), None);
        assert_eq!(ErrorCode::from_code(15), None);
        assert_eq!(FaultCode::from_code(1), Some(FaultCode::Stall));
        assert_eq!(FaultCode::from_code(0), None);
    }

    #[test]
    fn seq_wraps_past_zero() {
        assert_eq!(next_seq(1), 2);
        assert_eq!(next_seq(65534), 65535);
        assert_eq!(next_seq(65535), 1);
    }

    #[test]
    fn version_detail_round_trips() {
        let e = ErrorReply::version(1);
        assert_eq!(e.detail.unwrap().as_str(), "proto=1");
        assert_eq!(e.device_proto(), Some(1));
        assert_eq!(ErrorReply::version(65535).device_proto(), Some(65535));
        assert_eq!(ErrorReply::new(ErrorCode::Version).device_proto(), None);
    }
}
