//! `btfrig capture`: runs or resumes a capture with a progress display; Ctrl-C and SIGTERM
//! make the rig safe and leave the session resumable.

use std::path::Path;

use anyhow::Context as _;
use tokio::sync::watch;

use btfrig::capture::run::{capture, CaptureSummary};
use btfrig::config::Config;

use super::progress::Progress;
use super::signals::wait_for_signal;

/// Runs the capture of `config` into `dir` (continuing it with `resume`) until done or a signal.
pub async fn run(config: &Config, dir: &Path, resume: bool) -> anyhow::Result<CaptureSummary> {
    let (cancel_tx, cancel_rx) = watch::channel(false);
    let signals = tokio::spawn(async move {
        wait_for_signal().await;
        tracing::warn!("signal received: making the rig safe and stopping");
        let _ = cancel_tx.send(true);
    });
    let bar = Progress::new("capture", 0);
    let result = capture(
        config,
        dir,
        resume,
        &|p| bar.update(p.done as u64, p.total as u64, &p.message, p.eta_s),
        cancel_rx,
    )
    .await;
    bar.finish();
    signals.abort();
    result.with_context(|| format!("capturing into {}", dir.display()))
}
