//! `btfrig capture`: runs or resumes a capture with a progress display. Ctrl-C or SIGTERM stops
//! with the rig safe (lamps off, the current motion finished) and the session resumable; a
//! second Ctrl-C, or SIGUSR1 (what `btfrig rig stop --port` sends to the port's holder), is an
//! emergency stop: STOP at once, latched until an operator resets the rig.

use std::path::Path;

use anyhow::Context as _;
use tokio::sync::watch;

use btfrig::capture::run::{capture_with_estop, CaptureSummary};
use btfrig::config::Config;

use super::progress::Progress;

/// Runs the capture of `config` into `dir` (continuing it with `resume`) until done or a signal.
pub async fn run(config: &Config, dir: &Path, resume: bool) -> anyhow::Result<CaptureSummary> {
    let (cancel_tx, cancel_rx) = watch::channel(false);
    let (estop_tx, estop_rx) = watch::channel(false);
    // Installed before the port is opened: a SIGUSR1 must never find the default action (exit).
    let signals = spawn_signal_watch(cancel_tx, estop_tx)?;
    let bar = Progress::new("capture", 0);
    let result = capture_with_estop(
        config,
        dir,
        resume,
        &|p| bar.update(p.done as u64, p.total as u64, &p.message, p.eta_s),
        cancel_rx,
        Some(estop_rx),
    )
    .await;
    bar.finish();
    signals.abort();
    result.with_context(|| format!("capturing into {}", dir.display()))
}

#[cfg(unix)]
fn spawn_signal_watch(
    cancel: watch::Sender<bool>,
    estop: watch::Sender<bool>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("watching SIGTERM")?;
    let mut int = signal(SignalKind::interrupt()).context("watching SIGINT")?;
    let mut usr1 = signal(SignalKind::user_defined1()).context("watching SIGUSR1")?;
    Ok(tokio::spawn(async move {
        loop {
            tokio::select! {
                _ = usr1.recv() => {
                    tracing::warn!("SIGUSR1: emergency stop");
                    let _ = estop.send(true);
                }
                _ = int.recv() => {
                    if *cancel.borrow() {
                        tracing::warn!("second Ctrl-C: emergency stop");
                        let _ = estop.send(true);
                    } else {
                        tracing::warn!("Ctrl-C: making the rig safe and stopping (Ctrl-C again for an emergency stop)");
                        let _ = cancel.send(true);
                    }
                }
                _ = term.recv() => {
                    tracing::warn!("SIGTERM: making the rig safe and stopping");
                    let _ = cancel.send(true);
                }
            }
        }
    }))
}

#[cfg(not(unix))]
fn spawn_signal_watch(
    cancel: watch::Sender<bool>,
    _estop: watch::Sender<bool>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    Ok(tokio::spawn(async move {
        let _ = tokio::signal::ctrl_c().await;
        let _ = cancel.send(true);
    }))
}
