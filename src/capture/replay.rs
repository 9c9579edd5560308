//! Replaying a session's journal against a rig: the recorded command sequence is sent again
//! (to the simulated rig by default) and every reply and timing is compared with the recording.
//! Each recorded process (a resumed capture is several) starts on a freshly opened rig, as the
//! recording did.

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::run::CaptureError;
use crate::config::Config;
use crate::rig::driver::{Rig, RigError};
use crate::session::journal::{self, Entry, Kind};

/// A timing counts as different when it is off by more than this many ms plus
/// [`TIMING_RELATIVE`] of the recorded time.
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
    /// Total command time recorded and replayed, ms.
    pub recorded_ms: f64,
    pub replayed_ms: f64,
    /// Journal lines that could not be read (a torn last line after a crash).
    pub torn_lines: usize,
}

impl std::fmt::Display for ReplayReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "replayed {} commands in {} run(s): {} difference(s); command time {:.0} ms recorded, \
             {:.0} ms replayed",
            self.commands,
            self.runs,
            self.differences.len(),
            self.recorded_ms,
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
    command: serde_json::Value,
    reply: Option<serde_json::Value>,
}

fn pair_commands(entries: &[Entry]) -> Vec<Recorded> {
    let mut out: Vec<Recorded> = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        match e.kind {
            Kind::Command => out.push(Recorded {
                line: i + 1,
                pid: e.pid,
                command: serde_json::Value::Object(e.data.clone()),
                reply: None,
            }),
            Kind::Reply => {
                if let Some(last) = out
                    .last_mut()
                    .filter(|r| r.reply.is_none() && r.pid == e.pid)
                {
                    last.reply = Some(serde_json::Value::Object(e.data.clone()));
                }
            }
            _ => {}
        }
    }
    out
}

async fn open(config: &Config, port: &str) -> Result<Rig, RigError> {
    let mut rig = config.rig.clone();
    rig.port = port.to_string();
    crate::rig::open(&rig).await
}

/// Sends one recorded command; its reply as the capture loop journals it.
async fn send(rig: &Rig, c: &serde_json::Value) -> Result<serde_json::Value, String> {
    let bad = || format!("unreadable command {c}");
    let result: Result<String, RigError> = match c["cmd"].as_str().ok_or_else(bad)? {
        "MOVE" => {
            let a = c["angle_deg"].as_f64().ok_or_else(bad)?;
            rig.move_to(a).await.map(|v| format!("{v:?}"))
        }
        "LAMP" => {
            let h = c["height"]
                .as_u64()
                .and_then(|h| u8::try_from(h).ok())
                .ok_or_else(bad)?;
            let on = c["on"].as_bool().ok_or_else(bad)?;
            rig.lamp(h, on).await.map(|v| format!("{v:?}"))
        }
        "TRIG" => {
            let ms = c["ms"]
                .as_u64()
                .and_then(|m| u16::try_from(m).ok())
                .ok_or_else(bad)?;
            rig.trigger(ms).await.map(|v| format!("{v:?}"))
        }
        "STAT" => rig.status().await.map(|v| format!("{v:?}")),
        "HOME" => rig.home().await.map(|v| format!("{v:?}")),
        "RESET" => rig.reset().await.map(|v| format!("{v:?}")),
        other => return Err(format!("unknown command {other}")),
    };
    Ok(match result {
        Ok(v) => serde_json::json!({"ok": v}),
        Err(e) => serde_json::json!({"error": e.to_string()}),
    })
}

fn outcome(reply: &serde_json::Value) -> String {
    match (reply.get("ok"), reply.get("error")) {
        (Some(ok), _) => format!("OK {}", ok.as_str().unwrap_or_default()),
        (None, Some(e)) => format!("ERR {}", e.as_str().unwrap_or_default()),
        _ => "no reply recorded".into(),
    }
}

/// Replays the journal of the session in `dir` against `port` (`sim`: the simulated rig of
/// `config`, which should be the session's saved config so that timings compare).
pub async fn replay_journal(
    dir: &Path,
    config: &Config,
    port: &str,
) -> Result<ReplayReport, CaptureError> {
    let (entries, torn_lines) = journal::read(dir).map_err(|e| {
        CaptureError::Setup(format!("{}: {e}", dir.join(journal::JOURNAL).display()))
    })?;
    let recorded = pair_commands(&entries);
    let mut report = ReplayReport {
        torn_lines,
        ..ReplayReport::default()
    };
    let mut rig: Option<(u32, Rig)> = None;
    for r in &recorded {
        if rig.as_ref().is_none_or(|(pid, _)| *pid != r.pid) {
            drop(rig.take());
            rig = Some((r.pid, open(config, port).await?));
            report.runs += 1;
        }
        let Some((_, current)) = &rig else { continue };
        let started = Instant::now();
        let replayed = send(current, &r.command)
            .await
            .map_err(|why| CaptureError::Setup(format!("log.jsonl:{}: {why}", r.line)))?;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        report.commands += 1;
        report.replayed_ms += ms;
        let cmd = r.command["cmd"].as_str().unwrap_or("?").to_string();
        let recorded_reply = r.reply.clone().unwrap_or_default();
        let (was, now) = (outcome(&recorded_reply), outcome(&replayed));
        if was != now {
            report.differences.push(Difference {
                line: r.line,
                cmd: cmd.clone(),
                what: "reply",
                recorded: was,
                replayed: now,
            });
        }
        if let Some(rec_ms) = recorded_reply.get("ms").and_then(|v| v.as_f64()) {
            report.recorded_ms += rec_ms;
            if (ms - rec_ms).abs() > TIMING_SLACK_MS + TIMING_RELATIVE * rec_ms {
                report.differences.push(Difference {
                    line: r.line,
                    cmd,
                    what: "timing",
                    recorded: format!("{rec_ms:.1} ms"),
                    replayed: format!("{ms:.1} ms"),
                });
            }
        }
    }
    Ok(report)
}
