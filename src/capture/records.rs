//! Driver values as journal records: the one translation between `rig::driver` and
//! `session::journal`, used by the capture that writes the journal and by the replay that runs
//! its commands again and compares what comes back.

use firmware_protocol::{Capabilities, EventKind, Millideg, Motion, Side, Status};

use crate::rig::driver::{Rig, RigError, RigEvent};
use crate::session::journal::{
    CapabilitiesRecord, ErrorRecord, EventRecord, OkValue, RigCommand, RigReply, StatusRecord,
};

/// A successful driver result as the journal keeps it.
pub(crate) trait Outcome {
    fn ok_value(&self) -> OkValue;
}

impl Outcome for () {
    fn ok_value(&self) -> OkValue {
        OkValue::default()
    }
}

impl Outcome for Millideg {
    fn ok_value(&self) -> OkValue {
        OkValue {
            angle_mdeg: Some(self.0),
            ..OkValue::default()
        }
    }
}

impl Outcome for u32 {
    fn ok_value(&self) -> OkValue {
        OkValue {
            count: Some(*self),
            ..OkValue::default()
        }
    }
}

impl Outcome for Status {
    fn ok_value(&self) -> OkValue {
        OkValue {
            status: Some(status(self)),
            ..OkValue::default()
        }
    }
}

impl Outcome for OkValue {
    fn ok_value(&self) -> OkValue {
        self.clone()
    }
}

pub(crate) fn status(s: &Status) -> StatusRecord {
    StatusRecord {
        angle_mdeg: s.angle.0,
        homed: s.homed,
        moving: s.moving,
        lamp: s.lamp,
        ready: s.ready,
        estop: s.estop,
        fault: s.fault.map(|f| f.code()),
        trig: s.trig,
    }
}

/// The reply record of `cmd`'s `result`, `ms` its round trip.
pub(crate) fn reply<T: Outcome>(
    cmd: &RigCommand,
    result: &Result<T, RigError>,
    ms: f64,
) -> RigReply {
    let (ok, error) = match result {
        Ok(v) => (Some(v.ok_value()), None),
        Err(e) => (None, Some(error(e))),
    };
    RigReply {
        cmd: cmd.verb().to_string(),
        ok,
        error,
        ms,
    }
}

/// A driver error as kind, code and name (what replay compares) and its message.
pub(crate) fn error(e: &RigError) -> ErrorRecord {
    let (kind, code, name) = match e {
        RigError::Timeout { .. } => ("timeout", None, None),
        RigError::Device { code, name, .. } => ("device", Some(*code), Some(name.to_string())),
        RigError::Version { device, .. } => ("version", None, Some(device.to_string())),
        RigError::Disconnected { .. } => ("disconnected", None, None),
        RigError::Fault { code, name, .. } => ("fault", Some(*code), Some(name.to_string())),
        RigError::Limit { side, .. } => ("limit", None, Some(side.to_string())),
        RigError::LampFailed { height } => ("lamp_failed", None, Some(height.to_string())),
        RigError::NotCompleted { what, .. } => ("not_completed", None, Some(what.to_string())),
        RigError::Stopped { what } => ("stopped", None, Some(what.to_string())),
        RigError::Open(_) => ("open", None, None),
        RigError::Argument { field, .. } => ("argument", None, Some(field.to_string())),
        RigError::Protocol { cmd, .. } => ("protocol", None, Some(cmd.to_string())),
        RigError::Sim(_) => ("sim", None, None),
        RigError::Closed => ("closed", None, None),
    };
    ErrorRecord {
        kind: kind.into(),
        code,
        name,
        message: e.to_string(),
    }
}

/// A driver event as the journal keeps it.
pub(crate) fn event(e: &RigEvent) -> EventRecord {
    match e {
        RigEvent::Device(ev) => {
            let seq = ev.seq;
            match ev.kind {
                EventKind::Done { motion, angle } => EventRecord::Done {
                    seq,
                    motion: match motion {
                        Motion::Home => "HOME",
                        Motion::Move => "MOVE",
                    }
                    .into(),
                    angle_mdeg: angle.0,
                },
                EventKind::Limit { side, angle } => EventRecord::Limit {
                    seq,
                    side: match side {
                        Side::Min => "min",
                        Side::Max => "max",
                    }
                    .into(),
                    angle_mdeg: angle.0,
                },
                EventKind::Fault { fault } => EventRecord::Fault {
                    seq,
                    code: fault.code(),
                    name: fault.name().into(),
                },
                EventKind::LampFail { height } => EventRecord::LampFail { seq, height },
                EventKind::LampReady { height } => EventRecord::LampReady { seq, height },
            }
        }
        RigEvent::EventLost => EventRecord::EventLost,
        RigEvent::Disconnected(reason) => EventRecord::Disconnected {
            reason: reason.clone(),
        },
        RigEvent::Reconnected { homed } => EventRecord::Reconnected { homed: *homed },
        RigEvent::Stopped => EventRecord::Stopped,
    }
}

pub(crate) fn capabilities(c: &Capabilities) -> CapabilitiesRecord {
    CapabilitiesRecord {
        firmware: format!("{}/{}", c.firmware, c.version),
        proto: c.proto,
        speed_mdeg_s: c.speed,
        accel_mdeg_s2: c.accel,
        settle_ms: c.settle_ms,
        warmup_ms: c.warmup_ms,
    }
}

/// Runs one journalled command on the rig (what `btfrig replay` does with each). A recorded
/// RESET (old captures sent them) is never sent again: only an operator clears a stop or a
/// fault, so it shows up as a difference instead.
pub(crate) async fn send(rig: &Rig, cmd: &RigCommand) -> Result<OkValue, RigError> {
    Ok(match *cmd {
        RigCommand::Move { angle_deg } => rig.move_to(angle_deg).await?.ok_value(),
        RigCommand::Lamp { height, on } => rig.lamp(height, on).await?.ok_value(),
        RigCommand::Trig { ms } => rig.trigger(ms).await?.ok_value(),
        RigCommand::Stat => rig.status().await?.ok_value(),
        RigCommand::Home => rig.home().await?.ok_value(),
        RigCommand::Reset => {
            return Err(RigError::Argument {
                field: "cmd",
                problem:
                    "RESET is not replayed: only an operator resets a rig (`btfrig rig reset`)"
                        .into(),
            })
        }
        RigCommand::Stop => rig.stop().await?.ok_value(),
    })
}
