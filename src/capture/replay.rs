//! Replaying a session's journal against a rig: the recorded command sequence is sent again
//! (to the simulated rig by default) and every reply and timing is compared with the recording,
//! as typed values. Each recorded process (a resumed capture is several) starts on a freshly
//! opened rig, as the recording did. Timings are normalised by the two rigs' speeds (HELLO's
//! `speed`: K times faster for a simulator at speed-up K), so a session recorded at another
//! speed-up replays without false timing differences: a recorded time is part fixed (round trip,
//! real-time reply timeouts) and part mechanical (motion, warm-up, pulse, which scale), so the
//! replayed time is expected between the recorded one and the recorded one scaled.

use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::records;
use super::run::CaptureError;
use crate::config::Config;
use crate::rig::driver::{Rig, RigError};
use crate::session::journal::{
    self, Entry, ErrorRecord, Note, OkValue, Record, RigCommand, RigReply,
};

/// A timing counts as different when it is off the expected range by more than this many ms
/// plus [`TIMING_RELATIVE`] of the range's bound.
pub const TIMING_SLACK_MS: f64 = 100.0;
/// See [`TIMING_SLACK_MS`].
pub const TIMING_RELATIVE: f64 = 0.5;

/// One way the replay differed from the recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// Line number (1-based) of the command in log.jsonl.
    pub line: usize,
    pub cmd: String,
    /// `reply` or `timing`.
    pub what: &'static str,
    pub recorded: String,
    pub replayed: String,
}

/// What a replay found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ReplayReport {
    /// Commands replayed.
    pub commands: usize,
    /// Recorded processes (rig sessions) replayed.
    pub runs: usize,
    pub differences: Vec<Difference>,
    /// Total command time recorded (scaled to the replaying rig's speed, as if all mechanical)
    /// and replayed, ms.
    pub recorded_ms: f64,
    pub replayed_ms: f64,
    /// Recorded times were multiplied by this (recorded rig's speed / replaying rig's speed;
    /// 1 when either is unknown), for the last run.
    pub time_scale: f64,
    /// Timing differences there would have been without scaling by the rigs' speeds.
    pub unscaled_timing_differences: usize,
    /// Journal lines that could not be read (a torn last line after a crash).
    pub torn_lines: usize,
}

impl std::fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "replayed {} commands in {} run(s): {} difference(s); command time {:.0} ms recorded \
             (x{:.3} for the rigs' speeds), {:.0} ms replayed",
            self.commands,
            self.runs,
            self.differences.len(),
            self.recorded_ms,
            self.time_scale,
            self.replayed_ms
        )?;
        for d in &self.differences {
            writeln!(
                f,
                "  log.jsonl:{} {} {}: recorded {} / replayed {}",
                d.line, d.cmd, d.what, d.recorded, d.replayed
            )?;
        }
        Ok(())
    }
}

/// A recorded command and what came back.
struct Recorded {
    line: usize,
    pid: u32,
    command: RigCommand,
    reply: Option<RigReply>,
}

fn pair_commands(entries: &[Entry]) -> Vec<Recorded> {
    let mut out: Vec<Recorded> = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        match &e.record {
            Record::Command(command) => out.push(Recorded {
                line: i + 1,
                pid: e.pid,
                command: *command,
                reply: None,
            }),
            Record::Reply(reply) => {
                if let Some(last) = out
                    .last_mut()
                    .filter(|r| r.reply.is_none() && r.pid == e.pid)
                {
                    last.reply = Some(reply.clone());
                }
            }
            _ => {}
        }
    }
    out
}

/// Each recorded process's rig speed (HELLO's `speed`, mdeg/s), from its `rig` note.
fn recorded_speeds(entries: &[Entry]) -> HashMap<u32, u32> {
    entries
        .iter()
        .filter_map(|e| match &e.record {
            Record::Note(Note::Rig {
                capabilities: Some(c),
                ..
            }) => Some((e.pid, c.speed_mdeg_s)),
            _ => None,
        })
        .collect()
}

async fn open(config: &Config, port: &str) -> Result<Rig, RigError> {
    let mut rig = config.rig.clone();
    rig.port = port.to_string();
    crate::rig::open(&rig).await
}

fn describe_ok(v: &OkValue) -> String {
    let mut s = "OK".to_string();
    if let Some(a) = v.angle_mdeg {
        s.push_str(&format!(" angle={}", firmware_protocol::Millideg(a)));
    }
    if let Some(n) = v.count {
        s.push_str(&format!(" count={n}"));
    }
    if let Some(st) = &v.status {
        s.push_str(&format!(" {st:?}"));
    }
    s
}

fn describe_error(e: &ErrorRecord) -> String {
    let mut s = format!("ERR {}", e.kind);
    if let Some(c) = e.code {
        s.push_str(&format!(" {c}"));
    }
    if let Some(n) = &e.name {
        s.push_str(&format!(" {n}"));
    }
    format!("{s} ({})", e.message)
}

fn describe(r: &RigReply) -> String {
    match (&r.ok, &r.error) {
        (Some(ok), _) => describe_ok(ok),
        (None, Some(e)) => describe_error(e),
        (None, None) => "no outcome".into(),
    }
}

/// Whether two outcomes are the same: equal values, or the same kind of failure.
fn same_outcome(a: &RigReply, b: &RigReply) -> bool {
    match ((&a.ok, &a.error), (&b.ok, &b.error)) {
        ((Some(x), _), (Some(y), _)) => x == y,
        ((None, Some(x)), (None, Some(y))) => x.same_as(y),
        _ => false,
    }
}

/// Whether `replayed` ms is off what `recorded` ms predicts on a rig `scale` times slower: between
/// `recorded` (all of it fixed overhead) and `recorded * scale` (all of it mechanical), with
/// [`TIMING_SLACK_MS`] + [`TIMING_RELATIVE`] of slack on each side.
fn timing_differs(recorded: f64, scale: f64, replayed: f64) -> bool {
    let (lo, hi) = if scale < 1.0 {
        (recorded * scale, recorded)
    } else {
        (recorded, recorded * scale)
    };
    replayed < lo - TIMING_SLACK_MS - TIMING_RELATIVE * lo
        || replayed > hi + TIMING_SLACK_MS + TIMING_RELATIVE * hi
}

/// Replays the journal of the session in `dir` against `port` (`sim`: the simulated rig of
/// `config`, normally the session's saved config).
pub async fn replay_journal(
    dir: &Path,
    config: &Config,
    port: &str,
) -> Result<ReplayReport, CaptureError> {
    let (entries, torn_lines) = journal::read(dir).map_err(|e| {
        CaptureError::Setup(format!("{}: {e}", dir.join(journal::JOURNAL).display()))
    })?;
    let recorded = pair_commands(&entries);
    let speeds = recorded_speeds(&entries);
    let mut report = ReplayReport {
        torn_lines,
        time_scale: 1.0,
        ..ReplayReport::default()
    };
    let mut rig: Option<(u32, Rig)> = None;
    for r in &recorded {
        if rig.as_ref().is_none_or(|(pid, _)| *pid != r.pid) {
            drop(rig.take());
            let opened = open(config, port).await?;
            let now = opened.capabilities().map(|c| c.speed);
            report.time_scale = match (speeds.get(&r.pid), now) {
                (Some(&rec), Some(now)) if rec > 0 && now > 0 => f64::from(rec) / f64::from(now),
                _ => 1.0,
            };
            rig = Some((r.pid, opened));
            report.runs += 1;
        }
        let Some((_, current)) = &rig else { continue };
        let started = Instant::now();
        let result = records::send(current, &r.command).await;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        let replayed = records::reply(&r.command, &result, ms);
        report.commands += 1;
        report.replayed_ms += ms;
        let cmd = r.command.verb().to_string();
        let Some(rec) = &r.reply else {
            report.differences.push(Difference {
                line: r.line,
                cmd,
                what: "reply",
                recorded: "no reply recorded".into(),
                replayed: describe(&replayed),
            });
            continue;
        };
        if !same_outcome(rec, &replayed) {
            report.differences.push(Difference {
                line: r.line,
                cmd: cmd.clone(),
                what: "reply",
                recorded: describe(rec),
                replayed: describe(&replayed),
            });
        }
        let scale = report.time_scale;
        if timing_differs(rec.ms, 1.0, ms) {
            report.unscaled_timing_differences += 1;
        }
        report.recorded_ms += rec.ms * scale;
        if timing_differs(rec.ms, scale, ms) {
            report.differences.push(Difference {
                line: r.line,
                cmd,
                what: "timing",
                recorded: format!(
                    "{:.1} ms ({:.1} ms at this rig's speed)",
                    rec.ms,
                    rec.ms * scale
                ),
                replayed: format!("{ms:.1} ms"),
            });
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::timing_differs;

    #[test]
    fn timings_are_expected_between_fixed_and_fully_scaled() {
        // Same speed: the old rule, 100 ms + 50 %.
        assert!(!timing_differs(200.0, 1.0, 390.0));
        assert!(timing_differs(200.0, 1.0, 410.0));
        assert!(timing_differs(400.0, 1.0, 90.0));
        // A rig ten times slower: anything from the fixed part to ten times the recording.
        assert!(
            !timing_differs(30.0, 10.0, 0.1),
            "a round trip does not scale"
        );
        assert!(!timing_differs(300.0, 10.0, 3000.0), "a motion does");
        assert!(timing_differs(300.0, 10.0, 4700.0));
        // Ten times faster.
        assert!(!timing_differs(3000.0, 0.1, 300.0));
        assert!(timing_differs(3000.0, 0.1, 4700.0));
    }
}
