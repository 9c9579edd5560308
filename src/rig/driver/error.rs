//! [`RigError`], everything that can go wrong talking to the rig, and the helpers that build its
//! messages from device replies, faults and STAT.

use firmware_protocol::{ErrorCode, FaultCode, Millideg, Side, Status, PROTO_VERSION};
use thiserror::Error;

/// Everything that can go wrong talking to the rig.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RigError {
    /// No verified reply after the first send and all resends; the link was then declared lost.
    #[error("no reply to {cmd} (seq {seq}) after {attempts} attempts; rig link lost")]
    Timeout {
        /// The verb.
        cmd: &'static str,
        /// Its seq.
        seq: u16,
        /// Sends including resends.
        attempts: u32,
    },
    /// The firmware refused the command.
    #[error("rig refused {cmd}: error {code} {name}{}", detail.as_ref().map(|d| format!(" ({d})")).unwrap_or_default())]
    Device {
        /// The verb.
        cmd: &'static str,
        /// Protocol error code.
        code: u8,
        /// Its name.
        name: &'static str,
        /// The detail token (a field name, `proto=N`).
        detail: Option<String>,
    },
    /// The firmware speaks another protocol version.
    #[error("rig firmware speaks protocol {device}, this btfrig speaks protocol {host}; update the firmware or btfrig")]
    Version {
        /// Ours.
        host: u16,
        /// The device's.
        device: u16,
    },
    /// The link went away (the command may or may not have been acted on).
    #[error("rig link lost: {reason}")]
    Disconnected {
        /// What happened.
        reason: String,
    },
    /// A motor fault stopped the motion (`FAULT` event or `fault=` in STAT).
    #[error("rig motor fault {name} (code {code}) during {what}")]
    Fault {
        /// Fault code.
        code: u8,
        /// Fault name.
        name: &'static str,
        /// The motion.
        what: &'static str,
    },
    /// An end-of-travel switch stopped the motion; the rig must be homed again.
    #[error("rig hit its {side} end switch at {angle} deg during {what}; home again")]
    Limit {
        /// `min` or `max`.
        side: &'static str,
        /// Where it stopped.
        angle: Millideg,
        /// The motion.
        what: &'static str,
    },
    /// A lamp failed (`LAMP_FAIL`).
    #[error("rig lamp {height} failed")]
    LampFailed {
        /// Lamp index.
        height: u8,
    },
    /// A motion or warm-up did not complete in time (a motion is then stopped with STOP).
    #[error("{what} did not complete within {ms} ms ({state})")]
    NotCompleted {
        /// What was awaited.
        what: &'static str,
        /// The timeout.
        ms: u32,
        /// What STAT said then.
        state: String,
    },
    /// An emergency stop ended the wait.
    #[error("emergency stop during {what}")]
    Stopped {
        /// What was interrupted.
        what: &'static str,
    },
    /// The port could not be opened.
    #[error("{0}")]
    Open(String),
    /// A caller's value cannot be sent (NaN angle, lamp 6, TRIG 0).
    #[error("bad {field} for the rig: {problem}")]
    Argument {
        /// The field.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The device sent a verified line that makes no sense here.
    #[error("rig protocol violation on {cmd}: {detail}")]
    Protocol {
        /// The verb in flight.
        cmd: &'static str,
        /// The line and what is wrong with it.
        detail: String,
    },
    /// The simulator could not start.
    #[error("simulated rig: {0}")]
    Sim(String),
    /// The driver has shut down (all handles dropped, or it gave up reconnecting).
    #[error("rig driver has shut down")]
    Closed,
}

pub(super) fn device_error(cmd: &'static str, e: &firmware_protocol::ErrorReply) -> RigError {
    if e.code == ErrorCode::Version {
        return RigError::Version {
            host: PROTO_VERSION,
            device: e.device_proto().unwrap_or(0),
        };
    }
    RigError::Device {
        cmd,
        code: e.code.code(),
        name: e.code.name(),
        detail: e.detail.as_ref().map(|d| d.as_str().to_string()),
    }
}

pub(super) fn fault_error(fault: FaultCode, what: &'static str) -> RigError {
    RigError::Fault {
        code: fault.code(),
        name: fault.name(),
        what,
    }
}

pub(super) fn side_name(side: Side) -> &'static str {
    match side {
        Side::Min => "min",
        Side::Max => "max",
    }
}

pub(super) fn describe(s: &Status) -> String {
    format!(
        "angle={} homed={} moving={} lamp={} ready={} estop={} fault={}",
        s.angle,
        u8::from(s.homed),
        u8::from(s.moving),
        s.lamp.map_or("-".to_string(), |h| h.to_string()),
        u8::from(s.ready),
        u8::from(s.estop),
        s.fault.map_or(0, FaultCode::code)
    )
}
