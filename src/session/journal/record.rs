//! The typed records of `log.jsonl` (journal version 2): one serde enum shared by the capture
//! that writes them and the replay and inspection that read them. Plain data: the capture turns
//! driver values into these, so this module knows no rig types.

use serde::{Deserialize, Serialize};

use crate::session::lock::LockHolder;
use crate::session::FrameRecord;

/// The journal version this build writes; lines without `v` are version 1 (see `v1`).
pub const JOURNAL_VERSION: u32 = 2;

/// One journal line: when, who, and what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Journal version of this line (1 for lines written before versions existed).
    #[serde(default = "v1")]
    pub v: u32,
    /// Milliseconds since the writing process opened the journal (monotonic).
    pub mono_ms: f64,
    /// Wall clock, RFC 3339 with milliseconds.
    pub wall: String,
    /// Process id of the writer, so that the runs of a resumed session can be told apart.
    pub pid: u32,
    /// The record, tagged by `kind`.
    #[serde(flatten)]
    pub record: Record,
}

fn v1() -> u32 {
    1
}

/// What a line records, tagged by `kind`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Record {
    /// The session's lifecycle.
    Session(Lifecycle),
    /// A rig command as the capture issued it.
    Command(RigCommand),
    /// The outcome of the command just before it.
    Reply(RigReply),
    /// What the driver reported asynchronously.
    Event(EventRecord),
    /// A committed frame (the same record as in `session.json`'s `frames`).
    Capture(FrameRecord),
    /// Retries, safe-state actions, the rig in use.
    Note(Note),
}

impl Record {
    /// The `kind` tag.
    pub fn kind(&self) -> &'static str {
        match self {
            Record::Session(_) => "session",
            Record::Command(_) => "command",
            Record::Reply(_) => "reply",
            Record::Event(_) => "event",
            Record::Capture(_) => "capture",
            Record::Note(_) => "note",
        }
    }
}

/// The session's lifecycle, tagged by `what`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "what", rename_all = "lowercase")]
pub enum Lifecycle {
    /// The session directory was created.
    Created {
        /// The manifest's name.
        name: String,
    },
    /// A capture continued the session; what it found on disk.
    Resumed {
        /// Frames verified and kept.
        kept: usize,
        /// Frames that failed verification (file, why), set aside to be captured again.
        rejected: Vec<(String, String)>,
        /// Half-written files removed.
        tmp_removed: Vec<String>,
        /// Frame files the manifest did not list, set aside.
        orphans: Vec<String>,
        /// The holder a killed capture left named in `capture.lock`, when there was one.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        stale_lock_taken_over: Option<LockHolder>,
    },
    /// Cancelled (Ctrl-C, SIGTERM, the service) with the rig made safe.
    Interrupted {
        /// What stopped it.
        why: String,
        /// Frames on disk then.
        frames: usize,
    },
    /// Stopped by an error.
    Failed {
        /// The error.
        error: String,
    },
    /// Every planned position has a frame.
    Completed {
        /// Frames on disk.
        frames: usize,
    },
    /// The run ended with positions still pending.
    Incomplete {
        /// Frames on disk.
        frames: usize,
    },
}

impl Lifecycle {
    /// The `what` tag.
    pub fn what(&self) -> &'static str {
        match self {
            Lifecycle::Created { .. } => "created",
            Lifecycle::Resumed { .. } => "resumed",
            Lifecycle::Interrupted { .. } => "interrupted",
            Lifecycle::Failed { .. } => "failed",
            Lifecycle::Completed { .. } => "completed",
            Lifecycle::Incomplete { .. } => "incomplete",
        }
    }
}

/// A rig command as the capture issued it (what `btfrig replay` sends again), tagged by `cmd`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "cmd", rename_all = "UPPERCASE")]
pub enum RigCommand {
    /// Move to an angle and wait for the motion's end.
    Move {
        /// Target, degrees.
        angle_deg: f64,
    },
    /// Switch a lamp (ON waits for its warm-up).
    Lamp {
        /// Lamp height index.
        height: u8,
        /// On or off.
        on: bool,
    },
    /// A trigger pulse.
    Trig {
        /// Pulse length.
        ms: u16,
    },
    /// Ask the rig's state.
    Stat,
    /// Home and wait for it.
    Home,
    /// Clear an emergency stop or fault (an operator's decision).
    Reset,
    /// Emergency stop.
    Stop,
}

impl RigCommand {
    /// The wire verb.
    pub fn verb(&self) -> &'static str {
        match self {
            RigCommand::Move { .. } => "MOVE",
            RigCommand::Lamp { .. } => "LAMP",
            RigCommand::Trig { .. } => "TRIG",
            RigCommand::Stat => "STAT",
            RigCommand::Home => "HOME",
            RigCommand::Reset => "RESET",
            RigCommand::Stop => "STOP",
        }
    }
}

/// The outcome of a command: `ok` or `error`, and its round trip (motion included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RigReply {
    /// The verb of the command answered.
    pub cmd: String,
    /// What the command returned, when it succeeded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ok: Option<OkValue>,
    /// Why it failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ErrorRecord>,
    /// Round trip in ms, waiting for the motion or warm-up included.
    pub ms: f64,
}

/// What a successful command returned (empty for HOME, LAMP, RESET, STOP).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct OkValue {
    /// MOVE: where the rig ended, millidegrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_mdeg: Option<i32>,
    /// TRIG: pulses since the rig's power-on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<u32>,
    /// STAT: the rig's state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub status: Option<StatusRecord>,
}

/// The rig state of a STAT reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct StatusRecord {
    /// Millidegrees (meaningless while not homed).
    pub angle_mdeg: i32,
    pub homed: bool,
    pub moving: bool,
    /// The lit lamp.
    pub lamp: Option<u8>,
    /// The lit lamp is warm.
    pub ready: bool,
    pub estop: bool,
    /// Latched fault code.
    pub fault: Option<u8>,
    /// Trigger pulses since power-on.
    pub trig: u32,
}

/// Why a command failed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorRecord {
    /// The kind of failure (`timeout`, `device`, `version`, `disconnected`, `fault`, `limit`,
    /// `lamp_failed`, `not_completed`, `stopped`, `open`, `argument`, `protocol`, `sim`,
    /// `closed`), or `v1` for a version-1 line that kept only the message.
    pub kind: String,
    /// The device's error code (`device`) or fault code (`fault`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<u8>,
    /// The error or fault name, the limit side, or the lamp.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The message, for people.
    pub message: String,
}

impl ErrorRecord {
    /// The kind written for version-1 lines (message only).
    pub const V1: &'static str = "v1";

    /// Whether two failures are the same failure: same kind, code and name (messages carry
    /// timings and reasons that differ from run to run); by message when either is from v1.
    pub fn same_as(&self, other: &ErrorRecord) -> bool {
        if self.kind == Self::V1 || other.kind == Self::V1 {
            return self.message == other.message;
        }
        (&self.kind, self.code, &self.name) == (&other.kind, other.code, &other.name)
    }
}

/// What the driver reported asynchronously, tagged by `event`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum EventRecord {
    /// `DONE HOME|MOVE`.
    Done {
        /// The device's event seq.
        seq: u16,
        /// `HOME` or `MOVE`.
        motion: String,
        angle_mdeg: i32,
    },
    /// An end switch stopped the motion.
    Limit {
        seq: u16,
        /// `min` or `max`.
        side: String,
        angle_mdeg: i32,
    },
    /// A motor fault latched.
    Fault { seq: u16, code: u8, name: String },
    /// A lamp failed.
    LampFail { seq: u16, height: u8 },
    /// A lamp is warm.
    LampReady { seq: u16, height: u8 },
    /// An event line was lost.
    EventLost,
    /// The link went away.
    Disconnected { reason: String },
    /// Reconnected and (if `homed`) homed again.
    Reconnected { homed: bool },
    /// An emergency stop was acknowledged.
    Stopped,
    /// A version-1 event the reader could not type: its text as written.
    Text { text: String },
}

/// Notes, tagged by `what`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "what", rename_all = "snake_case")]
pub enum Note {
    /// The rig the run uses, as its HELLO described it (replay scales timings by it).
    Rig {
        /// The configured port (`sim` or a device path).
        port: String,
        /// The simulator's speed-up when `port` is `sim`.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        speedup: Option<f64>,
        /// HELLO's capabilities.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        capabilities: Option<CapabilitiesRecord>,
    },
    /// A position is captured again after a link loss or a refused command.
    PositionRetried { index: usize, error: String },
    /// A safe-state action on the way out (`lamp H off`, `wait for motion`, or `status` when
    /// the rig did not answer) and its result. Never a STOP: a cancel is not an emergency.
    SafeState { action: String, result: String },
    /// The operator's emergency stop reached the capture, which sent STOP.
    EmergencyStop {
        /// Who asked (`operator`).
        by: String,
        /// What STOP returned.
        result: String,
    },
    /// The rig was not ready before the first position (a link lost during the first HOME,
    /// say); tried again once the link was back.
    RigNotReady { error: String },
    /// Driver events were missed (the channel lagged).
    EventsLost { count: u64 },
    /// A version-1 note the reader could not type, as written.
    Text { text: String },
}

/// What HELLO reported: the rig seen in real time.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CapabilitiesRecord {
    /// `name/version`.
    pub firmware: String,
    /// Protocol agreed.
    pub proto: u16,
    /// Cruise speed, millidegrees per second.
    pub speed_mdeg_s: u32,
    /// Acceleration, millidegrees per second².
    pub accel_mdeg_s2: u32,
    pub settle_ms: u32,
    pub warmup_ms: u32,
}
