//! Reading version-1 journal lines (written before the typed records): the same kinds, but
//! replies and events kept as Rust Debug text and lifecycle details nested under `detail`. Each
//! line is turned into the typed [`Record`] it meant; text that cannot be typed is kept as text.

use serde_json::Value;

use super::record::{
    CapabilitiesRecord, Entry, ErrorRecord, EventRecord, Lifecycle, Note, OkValue, Record,
    RigCommand, RigReply, StatusRecord,
};

/// The typed entry a version-1 line stands for; `None` if it is not a journal line at all.
pub(super) fn upgrade(line: &Value) -> Option<Entry> {
    let obj = line.as_object()?;
    let text = |k: &str| obj.get(k).and_then(Value::as_str).map(str::to_string);
    let record = match obj.get("kind")?.as_str()? {
        "session" => Record::Session(lifecycle(line)?),
        "command" => Record::Command(serde_json::from_value::<RigCommand>(line.clone()).ok()?),
        "reply" => Record::Reply(reply(line)?),
        "event" => Record::Event(text("event").map_or(
            EventRecord::Text {
                text: line.to_string(),
            },
            |t| event(&t),
        )),
        "capture" => {
            let mut frame = obj.clone();
            for k in ["kind", "mono_ms", "wall", "pid"] {
                frame.remove(k);
            }
            Record::Capture(serde_json::from_value(Value::Object(frame)).ok()?)
        }
        "note" => Record::Note(note(line)),
        _ => return None,
    };
    Some(Entry {
        v: 1,
        mono_ms: obj.get("mono_ms")?.as_f64()?,
        wall: text("wall").unwrap_or_default(),
        pid: u32::try_from(obj.get("pid")?.as_u64()?).ok()?,
        record,
    })
}

fn lifecycle(line: &Value) -> Option<Lifecycle> {
    // Version 1 nested the details of interrupted/failed/completed under `detail`.
    let d = line.get("detail").unwrap_or(line);
    let num = |v: &Value, k: &str| v.get(k).and_then(Value::as_u64).unwrap_or(0) as usize;
    let text = |v: &Value, k: &str| v.get(k).and_then(Value::as_str).unwrap_or("").to_string();
    let strings = |k: &str| -> Vec<String> {
        line.get(k)
            .and_then(|v| serde_json::from_value(v.clone()).ok())
            .unwrap_or_default()
    };
    Some(match line.get("what")?.as_str()? {
        "created" => Lifecycle::Created {
            name: text(line, "name"),
        },
        "resumed" => Lifecycle::Resumed {
            kept: num(line, "kept"),
            rejected: line
                .get("rejected")
                .and_then(|v| serde_json::from_value(v.clone()).ok())
                .unwrap_or_default(),
            tmp_removed: strings("tmp_removed"),
            orphans: strings("orphans"),
            stale_lock_taken_over: None,
        },
        "interrupted" => Lifecycle::Interrupted {
            why: text(d, "why"),
            frames: num(d, "frames"),
        },
        "failed" => Lifecycle::Failed {
            error: text(d, "error"),
        },
        "completed" => Lifecycle::Completed {
            frames: num(d, "frames"),
        },
        "incomplete" => Lifecycle::Incomplete {
            frames: num(d, "frames"),
        },
        _ => return None,
    })
}

fn reply(line: &Value) -> Option<RigReply> {
    let cmd = line.get("cmd")?.as_str()?.to_string();
    let ms = line.get("ms").and_then(Value::as_f64).unwrap_or(0.0);
    let (ok, error) = match (line.get("ok"), line.get("error")) {
        (Some(ok), _) => (Some(ok_value(&cmd, ok.as_str().unwrap_or(""))), None),
        (None, Some(e)) => (
            None,
            Some(ErrorRecord {
                kind: ErrorRecord::V1.into(),
                code: None,
                name: None,
                message: e.as_str().unwrap_or("").to_string(),
            }),
        ),
        (None, None) => return None,
    };
    Some(RigReply { cmd, ok, error, ms })
}

/// The value of `name: VALUE` in Debug text (up to the next `,` or `}` at depth 0).
fn field<'a>(text: &'a str, name: &str) -> Option<&'a str> {
    let key = format!("{name}: ");
    let start = text.find(&key)? + key.len();
    let rest = &text[start..];
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '{' | '[' => depth += 1,
            ')' | ']' if depth > 0 => depth -= 1,
            '}' if depth > 0 => depth -= 1,
            ',' | '}' | ')' if depth == 0 => return Some(rest[..i].trim()),
            _ => {}
        }
    }
    Some(rest.trim())
}

/// `Millideg(N)` -> N.
fn millideg(text: &str) -> Option<i32> {
    text.trim()
        .strip_prefix("Millideg(")?
        .strip_suffix(')')?
        .parse()
        .ok()
}

/// `Some(x)` -> x; `None` -> None.
fn some(text: &str) -> Option<&str> {
    text.trim().strip_prefix("Some(")?.strip_suffix(')')
}

fn fault_code(name: &str) -> Option<u8> {
    match name {
        "Stall" | "STALL" => Some(1),
        "Driver" | "DRIVER" => Some(2),
        "Encoder" | "ENCODER" => Some(3),
        _ => None,
    }
}

fn ok_value(cmd: &str, text: &str) -> OkValue {
    match cmd {
        "MOVE" => OkValue {
            angle_mdeg: millideg(text),
            ..OkValue::default()
        },
        "TRIG" => OkValue {
            count: text.trim().parse().ok(),
            ..OkValue::default()
        },
        "STAT" => OkValue {
            status: status(text),
            ..OkValue::default()
        },
        _ => OkValue::default(),
    }
}

fn status(text: &str) -> Option<StatusRecord> {
    let bit = |k: &str| field(text, k).map(|v| v == "true");
    Some(StatusRecord {
        angle_mdeg: millideg(field(text, "angle")?)?,
        homed: bit("homed")?,
        moving: bit("moving")?,
        lamp: some(field(text, "lamp")?).and_then(|h| h.parse().ok()),
        ready: bit("ready")?,
        estop: bit("estop")?,
        fault: some(field(text, "fault")?).and_then(fault_code),
        trig: field(text, "trig")?.parse().ok()?,
    })
}

fn event(text: &str) -> EventRecord {
    typed_event(text).unwrap_or_else(|| EventRecord::Text {
        text: text.to_string(),
    })
}

fn typed_event(text: &str) -> Option<EventRecord> {
    let t = text.trim();
    if t == "EventLost" {
        return Some(EventRecord::EventLost);
    }
    if t == "Stopped" {
        return Some(EventRecord::Stopped);
    }
    if let Some(r) = t.strip_prefix("Disconnected(") {
        let reason = r.strip_suffix(')')?.trim_matches('"').to_string();
        return Some(EventRecord::Disconnected { reason });
    }
    if t.starts_with("Reconnected") {
        return Some(EventRecord::Reconnected {
            homed: field(t, "homed")? == "true",
        });
    }
    let seq: u16 = field(t, "seq")?.parse().ok()?;
    let kind = t.split("kind: ").nth(1)?;
    let num = |k: &str| field(kind, k).and_then(|v| v.parse().ok());
    Some(if kind.starts_with("Done") {
        EventRecord::Done {
            seq,
            motion: field(kind, "motion")?.to_uppercase(),
            angle_mdeg: millideg(field(kind, "angle")?)?,
        }
    } else if kind.starts_with("Limit") {
        EventRecord::Limit {
            seq,
            side: field(kind, "side")?.to_lowercase(),
            angle_mdeg: millideg(field(kind, "angle")?)?,
        }
    } else if kind.starts_with("Fault") {
        let name = field(kind, "fault")?;
        EventRecord::Fault {
            seq,
            code: fault_code(name)?,
            name: name.to_uppercase(),
        }
    } else if kind.starts_with("LampFail") {
        EventRecord::LampFail {
            seq,
            height: num("height")?,
        }
    } else if kind.starts_with("LampReady") {
        EventRecord::LampReady {
            seq,
            height: num("height")?,
        }
    } else {
        return None;
    })
}

fn note(line: &Value) -> Note {
    let text = |k: &str| line.get(k).and_then(Value::as_str).map(str::to_string);
    let typed = match line.get("what").and_then(Value::as_str) {
        Some("rig") => Some(Note::Rig {
            port: text("port").unwrap_or_default(),
            speedup: None,
            capabilities: text("capabilities").and_then(|c| capabilities(&c)),
        }),
        Some("position retried") => Some(Note::PositionRetried {
            index: line.get("index").and_then(Value::as_u64).unwrap_or(0) as usize,
            error: text("error").unwrap_or_default(),
        }),
        Some("events lost") => Some(Note::EventsLost {
            count: line.get("count").and_then(Value::as_u64).unwrap_or(0),
        }),
        Some("safe state") => Some(match line.get("lamp_off") {
            Some(h) => Note::SafeState {
                action: format!("lamp {h} off"),
                result: text("result").unwrap_or_default(),
            },
            None => Note::SafeState {
                action: "stop".into(),
                result: text("stop").unwrap_or_default(),
            },
        }),
        _ => None,
    };
    typed.unwrap_or_else(|| Note::Text {
        text: line.to_string(),
    })
}

/// `Some(Capabilities { firmware: "btfrig-sim", version: "0.1.0", proto: 1, … })`.
fn capabilities(text: &str) -> Option<CapabilitiesRecord> {
    let inner = some(text)?;
    let num = |k: &str| field(inner, k).and_then(|v| v.parse::<u32>().ok());
    let name = field(inner, "firmware")?.trim_matches('"');
    let version = field(inner, "version")?.trim_matches('"');
    Some(CapabilitiesRecord {
        firmware: format!("{name}/{version}"),
        proto: u16::try_from(num("proto")?).ok()?,
        speed_mdeg_s: num("speed")?,
        accel_mdeg_s2: num("accel")?,
        settle_ms: num("settle_ms")?,
        warmup_ms: num("warmup_ms")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lines exactly as the version-1 capture wrote them.
    const V1: &str = r#"{"mono_ms":0.1,"wall":"2026-01-01T00:00:00.000Z","pid":7,"kind":"session","what":"created","name":"capture-x"}
{"mono_ms":0.5,"wall":"w","pid":7,"kind":"note","what":"rig","port":"sim","capabilities":"Some(Capabilities { firmware: \"btfrig-sim\", version: \"0.1.0\", proto: 1, heights: 6, lamps: 6, res_mdeg: 10, min: Millideg(-185000), max: Millideg(185000), speed: 6000000, accel: 2400000000, settle_ms: 1, warmup_ms: 2 })"}
{"mono_ms":1.0,"wall":"w","pid":7,"kind":"command","cmd":"MOVE","angle_deg":-90.0}
{"mono_ms":9.0,"wall":"w","pid":7,"kind":"reply","cmd":"MOVE","ok":"Millideg(-90000)","ms":8.0}
{"mono_ms":9.5,"wall":"w","pid":7,"kind":"event","event":"Device(Event { seq: 2, kind: Done { motion: Move, angle: Millideg(-90000) } })"}
{"mono_ms":10.0,"wall":"w","pid":7,"kind":"command","cmd":"STAT"}
{"mono_ms":10.5,"wall":"w","pid":7,"kind":"reply","cmd":"STAT","ok":"Status { angle: Millideg(-90000), homed: true, moving: false, lamp: Some(2), ready: true, estop: false, fault: None, trig: 3 }","ms":0.4}
{"mono_ms":11.0,"wall":"w","pid":7,"kind":"command","cmd":"TRIG","ms":20}
{"mono_ms":12.0,"wall":"w","pid":7,"kind":"reply","cmd":"TRIG","error":"rig link lost: device unplugged","ms":1.0}
{"mono_ms":12.5,"wall":"w","pid":7,"kind":"event","event":"Disconnected(\"device unplugged\")"}
{"mono_ms":13.0,"wall":"w","pid":7,"kind":"event","event":"Reconnected { homed: true }"}
{"mono_ms":13.5,"wall":"w","pid":7,"kind":"note","what":"position retried","index":4,"error":"rig: rig link lost"}
{"mono_ms":14.0,"wall":"w","pid":7,"kind":"capture","index":4,"file":"frames/0004.png","height":2,"angle_deg":-90.0,"sha256":"ab","flags":[]}
{"mono_ms":15.0,"wall":"w","pid":7,"kind":"session","what":"interrupted","detail":{"why":"cancelled","frames":5}}"#;

    #[test]
    fn every_version_1_line_reads_as_the_typed_record_it_meant() {
        let entries: Vec<Entry> = V1
            .lines()
            .map(|l| upgrade(&serde_json::from_str(l).expect("json")).expect(l))
            .collect();
        assert!(entries.iter().all(|e| e.v == 1 && e.pid == 7));
        let r: Vec<&Record> = entries.iter().map(|e| &e.record).collect();
        assert_eq!(
            *r[0],
            Record::Session(Lifecycle::Created {
                name: "capture-x".into()
            })
        );
        match r[1] {
            Record::Note(Note::Rig {
                capabilities: Some(c),
                ..
            }) => assert_eq!((c.speed_mdeg_s, c.proto, c.warmup_ms), (6_000_000, 1, 2)),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            *r[2],
            Record::Command(RigCommand::Move { angle_deg: -90.0 })
        );
        match r[3] {
            Record::Reply(rep) => assert_eq!(rep.ok.as_ref().unwrap().angle_mdeg, Some(-90_000)),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            *r[4],
            Record::Event(EventRecord::Done {
                seq: 2,
                motion: "MOVE".into(),
                angle_mdeg: -90_000
            })
        );
        match r[6] {
            Record::Reply(rep) => {
                let s = rep.ok.as_ref().unwrap().status.unwrap();
                assert_eq!(
                    (s.angle_mdeg, s.lamp, s.ready, s.trig),
                    (-90_000, Some(2), true, 3)
                );
            }
            other => panic!("{other:?}"),
        }
        match r[8] {
            Record::Reply(rep) => {
                let e = rep.error.as_ref().unwrap();
                assert_eq!(
                    (e.kind.as_str(), e.message.as_str()),
                    ("v1", "rig link lost: device unplugged")
                );
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            *r[9],
            Record::Event(EventRecord::Disconnected {
                reason: "device unplugged".into()
            })
        );
        assert_eq!(
            *r[10],
            Record::Event(EventRecord::Reconnected { homed: true })
        );
        assert!(matches!(r[12], Record::Capture(f) if f.index == 4));
        assert_eq!(
            *r[13],
            Record::Session(Lifecycle::Interrupted {
                why: "cancelled".into(),
                frames: 5
            })
        );
    }

    #[test]
    fn version_1_debug_text_that_does_not_parse_is_kept_as_text() {
        let line = serde_json::json!({"mono_ms": 1.0, "wall": "w", "pid": 1, "kind": "event", "event": "Something(new)"});
        let e = upgrade(&line).expect("a journal line");
        assert_eq!(
            e.record,
            Record::Event(EventRecord::Text {
                text: "Something(new)".into()
            })
        );
        assert!(upgrade(&serde_json::json!({"kind": "nonsense"})).is_none());
    }
}
