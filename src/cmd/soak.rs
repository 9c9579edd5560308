//! `btfrig soak --minutes N`: the scan service under random faults, then an audit (see
//! `btfrig::soak`). Prints a summary, writes `soak.json` in `--out`, fails if a check failed.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;

use crate::{runtime, write_stdout};

#[derive(Debug, Args)]
pub struct SoakArgs {
    /// Minutes of faults (then up to 4 minutes for the scans in flight to finish).
    #[arg(long, default_value_t = 2.0)]
    minutes: f64,
    /// Working directory: config, daemon logs, state, `soak.json`.
    #[arg(long, value_name = "DIR", default_value = "btfrig-soak")]
    out: PathBuf,
    /// Seed of the soak's kills and disk fills (each scan's simulator draws its own).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Size of the tmpfs for the state directory (mounted when run as root), MB.
    #[arg(long, default_value_t = 48)]
    tmpfs_mb: u64,
}

pub fn soak(args: SoakArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.minutes > 0.0 && args.minutes.is_finite(),
        "--minutes must be > 0"
    );
    let options = btfrig::soak::SoakOptions {
        minutes: args.minutes,
        dir: args.out.clone(),
        seed: args.seed,
        exe: std::env::current_exe().context("locating the btfrig binary")?,
        tmpfs_mb: args.tmpfs_mb,
    };
    let report = runtime()?.block_on(btfrig::soak::run(&options))?;
    let json = serde_json::to_string_pretty(&report)?;
    let path = args.out.join("soak.json");
    std::fs::write(&path, format!("{json}\n"))
        .with_context(|| format!("writing {}", path.display()))?;
    write_stdout(&format!(
        "soak {:.1} min: {} scans submitted, {} done ({} frames checked, {} mismatches), {} failed \
         with a reason {:?}, {} unfinished, {} lost; {} kill -9, {} disk fills{}, {} unplugs \
         recovered, {} HTTP 5xx, {} daemon crashes -> {}\n(details: {})\n",
        report.minutes,
        report.submitted,
        report.done,
        report.frames_checked,
        report.frame_mismatches.len(),
        report.failed.len(),
        report.failed_by_reason,
        report.unfinished.len(),
        report.lost.len(),
        report.kills,
        report.disk_fills,
        report
            .disk_fill_skipped
            .as_ref()
            .map(|w| format!(" (skipped: {w})"))
            .unwrap_or_default(),
        report.link_reconnects,
        report.http_5xx,
        report.daemon_crashes,
        if report.ok { "OK" } else { "FAILED" },
        path.display()
    ))?;
    anyhow::ensure!(report.ok, "the soak found problems: see {}", path.display());
    Ok(())
}
