//! What `--resume` may do: a complete session is left exactly as it is (no rig, no write), and a
//! resume runs with the session's own `capture.toml`, overriding at most the port and the
//! simulator's speed-up; any other difference is refused with the keys named.

use std::path::Path;
use std::time::Instant;

use super::error::CaptureError;
use super::run::{CaptureSummary, CONFIG_FILE};
use crate::config::Config;
use crate::session::inspect::exposures_of;
use crate::session::store::verify_file;
use crate::session::Manifest;

/// Keys a resume may change from the recorded config: where the rig is now, and how fast the
/// simulated one runs. `server` holds nothing a capture uses (and its secrets are not recorded).
const OVERRIDABLE: [&str; 3] = ["rig.port", "rig.sim.speedup", "server"];

/// The config saved in a session directory by a capture, if any.
pub fn saved_config(dir: &Path) -> Result<Option<Config>, CaptureError> {
    let path = dir.join(CONFIG_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Config::load(&path)
        .map(Some)
        .map_err(|e| CaptureError::Setup(format!("{}: {e}", path.display())))
}

/// The config to resume `dir` with: the session's own (`fallback` for a session that has none),
/// with the port and the speed-up overridden when given.
pub fn resume_config(
    dir: &Path,
    port: Option<String>,
    speedup: Option<f64>,
    fallback: Config,
) -> Result<Config, CaptureError> {
    let mut config = saved_config(dir)?.unwrap_or(fallback);
    if let Some(port) = port {
        config.rig.port = port;
    }
    if let Some(k) = speedup {
        config.rig.sim.speedup = k;
    }
    Ok(config)
}

/// Refuses a resume of `dir` with a `config` that differs from the recorded one in anything but
/// the port (`rig.port`), the speed-up (`rig.sim.speedup`) and `[server]`. A session without a
/// recorded config (written by hand) accepts any.
pub fn check_resume_config(dir: &Path, config: &Config) -> Result<(), CaptureError> {
    let Some(saved) = saved_config(dir)? else {
        return Ok(());
    };
    let keys: Vec<String> = saved
        .differing_keys(config)
        .into_iter()
        .filter(|k| {
            !OVERRIDABLE
                .iter()
                .any(|o| k == o || k.starts_with(&format!("{o}.")))
        })
        .collect();
    if keys.is_empty() {
        Ok(())
    } else {
        Err(CaptureError::ConfigMismatch {
            dir: dir.to_path_buf(),
            keys,
        })
    }
}

/// The summary of a session that is already complete (every planned frame listed and intact),
/// found without writing anything; `None` when there is work to do.
pub fn already_complete(dir: &Path, started: Instant) -> Option<CaptureSummary> {
    let m = Manifest::load(dir).ok()?;
    let listed: std::collections::HashSet<usize> = m.frames.iter().map(|f| f.index).collect();
    let all_planned = m.plan.iter().all(|p| listed.contains(&p.index));
    // Every exposure of every frame: a bracket missing one is retaken whole.
    let damaged = m
        .frames
        .iter()
        .any(|f| f.exposures().any(|e| verify_file(dir, e).is_err()));
    if !m.complete || !all_planned || damaged {
        return None;
    }
    Some(CaptureSummary {
        dir: dir.to_path_buf(),
        captured: 0,
        frames: m.frames.len(),
        total: m.plan.len(),
        kept: m.frames.len(),
        rejected: Vec::new(),
        flagged: m.frames.iter().filter(|f| !f.flags.is_empty()).count(),
        retried_positions: 0,
        complete: true,
        already_complete: true,
        wall_seconds: started.elapsed().as_secs_f64(),
        commit_ms_mean: 0.0,
        exposures_s: exposures_of(&m),
    })
}
