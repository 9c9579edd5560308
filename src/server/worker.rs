//! Scheduling: one capture at a time on the one rig, and a fit worker beside it.
//!
//! Why a fit may run beside the next capture: a capture is bound by the rig's mechanics (moves,
//! settling, lamp warm-up) and barely uses the CPU, while a fit is CPU-bound and needs no rig.
//! Overlapping them keeps the rig busy instead of idle for the length of every fit. Fits run one
//! at a time (in submission order) so two fits do not fight over the cores, and a capture's
//! deadlines (the protocol's reply timeouts) never wait behind a fit: the fit is on a blocking
//! thread, the capture on the async runtime.
//!
//! Crash recovery ([`recover`]): a scan found `capturing` was interrupted. It is queued again and
//! its capture resumes from the session journal (`resume = true`) when `session.json` exists,
//! or starts afresh (a partial directory is renamed aside) when it does not; after
//! [`MAX_ATTEMPTS`] interrupted attempts it fails with that reason. A scan found `fitting` is
//! fitted again from its complete session.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, SystemTime};

use tokio::sync::{mpsc, watch};

use super::events::Event;
use super::model::{now_rfc3339, parse_time, Scan, ScanState};
use super::pipeline::{CaptureJob, FitJob, PipelineError, Progress, ProgressSink};
use super::store::StoreError;
use super::{Ctx, Running, StopReason, ESTOP_KEY};
use crate::config::Config;

/// Resolves once shutdown is requested (the watch guard is not held across awaits).
async fn stopped(shutdown: &mut watch::Receiver<bool>) {
    let _ = shutdown.wait_for(|s| *s).await;
}

/// Capture attempts before an again-and-again interrupted scan is failed.
pub const MAX_ATTEMPTS: u32 = 3;

/// How long a capture gets to stop (rig safe) after shutdown is requested.
const STOP_GRACE: Duration = Duration::from_secs(10);

/// Put scans interrupted by a crash back into the pipeline.
pub fn recover(ctx: &Arc<Ctx>) -> Result<(), StoreError> {
    for scan in ctx.store.list() {
        match scan.state {
            ScanState::Capturing => {
                let note = format!(
                    "capture interrupted (daemon stopped at attempt {}); requeued to resume from its session journal",
                    scan.attempts
                );
                tracing::warn!(scan = %scan.id, "{note}");
                ctx.store.update(&scan.id, |s| {
                    s.state = ScanState::Queued;
                    s.note = Some(note);
                })?;
            }
            ScanState::Fitting => {
                tracing::warn!(scan = %scan.id, "fit interrupted; fitting again");
                let _ = ctx.fit_tx.send(scan.id.clone());
            }
            _ => {}
        }
    }
    Ok(())
}

/// The scan's effective configuration: the daemon's, with the scan's plan and the calibration
/// in force now.
pub fn scan_config(ctx: &Ctx, scan: &Scan) -> Result<Config, String> {
    let mut config = ctx.config.clone();
    if let Some(overrides) = &scan.request.plan {
        config.plan = super::model::merged_plan(&ctx.config.plan, overrides)
            .map_err(|(field, message)| format!("{field}: {message}"))?;
    }
    super::calibration::apply_in_force(&mut config, &ctx.store).map_err(|e| e.to_string())?;
    config.validate().map_err(|e| e.to_string())?;
    Ok(config)
}

fn log_store(result: Result<Option<Scan>, StoreError>, ctx: &Ctx) {
    match result {
        Ok(Some(scan)) => ctx.publish(Event::Scan(Box::new(scan))),
        Ok(None) => {}
        Err(e) => tracing::error!(error = %e, "cannot record a scan's state"),
    }
}

/// How often a state change the scan database refused (a full disk) is tried again.
const RECORD_RETRY: Duration = Duration::from_secs(1);

/// Record a change of scan `id` (if its state is one of `from`), retrying while the database
/// refuses it (a full disk): an end that is not recorded would leave the scan `capturing` or
/// `fitting` until the next start. Gives up only at shutdown; the next start recovers the
/// scan from the state it has on disk.
async fn record(ctx: &Ctx, id: &str, from: &[ScanState], change: impl Fn(&mut Scan)) {
    let mut shutdown = ctx.shutdown.clone();
    let mut failures = 0u32;
    loop {
        match ctx.store.transition(id, from, &change) {
            Ok(Some(scan)) => {
                if failures > 0 {
                    tracing::info!(scan = %id, failures, "scan state recorded after retrying");
                }
                ctx.publish(Event::Scan(Box::new(scan)));
                return;
            }
            Ok(None) => return,
            Err(e) => {
                // Once, then every half minute.
                if failures.is_multiple_of(30) {
                    tracing::error!(scan = %id, error = %e, "cannot record a scan's state; retrying");
                }
                failures += 1;
            }
        }
        tokio::select! {
            () = tokio::time::sleep(RECORD_RETRY) => {}
            () = stopped(&mut shutdown) => return,
        }
    }
}

/// Move a scan to a terminal state, unless it already left the non-terminal states (a cancel won).
async fn finish(ctx: &Ctx, id: &str, state: ScanState, error: Option<String>) {
    let live = [ScanState::Queued, ScanState::Capturing, ScanState::Fitting];
    let finished = now_rfc3339();
    record(ctx, id, &live, |s| {
        s.state = state;
        s.error.clone_from(&error);
        s.finished = Some(finished.clone());
    })
    .await;
}

/// The next runnable scan: queued, its not-before time passed, lowest submission order. Also the
/// time to wait for a scan whose not-before time is still ahead.
fn next_runnable(ctx: &Ctx) -> (Option<Scan>, Option<Duration>) {
    let now = SystemTime::now();
    let mut wait: Option<Duration> = None;
    for scan in ctx.store.list() {
        if scan.state != ScanState::Queued {
            continue;
        }
        match scan.request.not_before.as_deref().and_then(parse_time) {
            Some(t) if t > now => {
                let d = t.duration_since(now).unwrap_or_default();
                wait = Some(wait.map_or(d, |w| w.min(d)));
            }
            _ => return (Some(scan), None),
        }
    }
    (None, wait)
}

fn estop_latched(ctx: &Ctx) -> bool {
    ctx.rig.lock().unwrap_or_else(|p| p.into_inner()).estop
}

/// The capture worker: runs until shutdown.
pub async fn capture_loop(ctx: Arc<Ctx>) {
    let mut shutdown = ctx.shutdown.clone();
    loop {
        if *shutdown.borrow() {
            break;
        }
        let (next, wait) = if estop_latched(&ctx) {
            (None, None)
        } else {
            next_runnable(&ctx)
        };
        if let Some(scan) = next {
            run_capture(&ctx, scan).await;
            continue;
        }
        let wait = wait
            .unwrap_or(Duration::from_secs(5))
            .min(Duration::from_secs(5));
        tokio::select! {
            () = ctx.wake.notified() => {}
            () = tokio::time::sleep(wait) => {}
            _ = shutdown.changed() => {}
        }
    }
}

/// Where a stage's progress goes: the scan's record (the last frame is kept across the rig
/// activity updates between frames), the rig's status, and the log at info level (each frame
/// captured, each fit iteration).
fn progress_sink(ctx: &Arc<Ctx>, id: &str) -> ProgressSink {
    let ctx = ctx.clone();
    let id = id.to_string();
    Arc::new(move |mut p: Progress| {
        let rig = p.rig.take();
        if p.stage == "capture" {
            ctx.update_rig(|r| {
                r.frame = p.frame.or(r.frame);
                r.height = p.height.or(r.height);
                r.angle_deg = p.angle_deg.or(r.angle_deg);
                if let Some(now) = &rig {
                    r.doing = now.doing.into();
                    r.lamp_lit = now.lamp_lit;
                    r.moving = now.moving;
                    r.angle_deg = now.angle_deg.or(r.angle_deg);
                }
            });
            if let Some(frame) = p.frame {
                tracing::info!(
                    scan = %id,
                    frame,
                    done = p.done,
                    total = p.total,
                    height = p.height,
                    angle_deg = p.angle_deg,
                    "frame captured"
                );
            }
            if p.frame.is_none() {
                if let Some(last) = ctx.store.get(&id).and_then(|s| s.progress) {
                    if last.stage == "capture" {
                        p.frame = last.frame;
                        p.height = last.height;
                        p.angle_deg = last.angle_deg;
                    }
                }
            }
        } else if p.stage == "fit" {
            tracing::info!(
                scan = %id,
                iteration = p.done,
                max_iterations = p.total,
                rms = p.rms,
                "fit progress"
            );
        }
        log_store(ctx.store.progress(&id, p), &ctx);
    })
}

async fn run_capture(ctx: &Arc<Ctx>, scan: Scan) {
    let id = scan.id.clone();
    if scan.attempts >= MAX_ATTEMPTS {
        let reason = format!("capture interrupted {} times; giving up", scan.attempts);
        finish(ctx, &id, ScanState::Failed, Some(reason)).await;
        return;
    }
    let config = match scan_config(ctx, &scan) {
        Ok(c) => c,
        Err(e) => {
            finish(
                ctx,
                &id,
                ScanState::Failed,
                Some(format!("configuration: {e}")),
            )
            .await;
            return;
        }
    };
    let session_dir = ctx.session_dir(&id);
    let resume = session_dir.join("session.json").is_file();
    // A resume runs with the session's own config (the calibration in force may have moved on
    // since), on the daemon's rig.
    let config = if resume {
        let rig = &ctx.config.rig;
        match crate::capture::run::resume_config(
            &session_dir,
            Some(rig.port.clone()),
            Some(rig.sim.speedup),
            config,
        ) {
            Ok(c) => c,
            Err(e) => {
                finish(
                    ctx,
                    &id,
                    ScanState::Failed,
                    Some(format!("configuration: {e}")),
                )
                .await;
                return;
            }
        }
    } else {
        config
    };
    if !resume && session_dir.exists() {
        if let Err(e) = set_aside(&session_dir) {
            finish(ctx, &id, ScanState::Failed, Some(e)).await;
            return;
        }
    }
    if let Err(e) = std::fs::create_dir_all(ctx.scan_dir(&id)) {
        finish(
            ctx,
            &id,
            ScanState::Failed,
            Some(format!("scan directory: {e}")),
        )
        .await;
        return;
    }
    let (cancel_tx, cancel_rx) = watch::channel(false);
    *ctx.running.lock().unwrap_or_else(|p| p.into_inner()) = Some(Running {
        id: id.clone(),
        cancel: cancel_tx,
        reason: None,
    });
    let started = ctx.store.transition(&id, &[ScanState::Queued], |s| {
        s.state = ScanState::Capturing;
        s.attempts += 1;
        s.started.get_or_insert_with(now_rfc3339);
        s.progress = Some(Progress {
            stage: "capture".into(),
            message: resume.then(|| "resuming".to_string()),
            ..Progress::default()
        });
    });
    match started {
        Ok(Some(scan)) => ctx.publish(Event::Scan(Box::new(scan))),
        Ok(None) => {
            // Cancelled between being picked and starting.
            ctx.running.lock().unwrap_or_else(|p| p.into_inner()).take();
            return;
        }
        Err(e) => {
            tracing::error!(error = %e, "cannot record a scan's state");
            ctx.running.lock().unwrap_or_else(|p| p.into_inner()).take();
            return;
        }
    }
    ctx.update_rig(|r| {
        r.state = "capturing".into();
        r.scan = Some(id.clone());
        r.last_scan = Some(id.clone());
        r.frame = None;
    });
    tracing::info!(scan = %id, resume, "capture starting");
    let job = CaptureJob {
        config,
        session_dir,
        resume,
        progress: progress_sink(ctx, &id),
        cancel: cancel_rx,
    };
    let capture = ctx.pipeline.capture(job);
    tokio::pin!(capture);
    let mut shutdown = ctx.shutdown.clone();
    let result = tokio::select! {
        r = &mut capture => r,
        () = stopped(&mut shutdown) => {
            request_stop(ctx, StopReason::Shutdown, None);
            match tokio::time::timeout(STOP_GRACE, &mut capture).await {
                Ok(r) => r,
                Err(_) => Err(PipelineError::Failed("capture did not stop within 10 s of shutdown".into())),
            }
        }
    };
    let reason = ctx
        .running
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .take()
        .and_then(|r| r.reason);
    match (&result, reason) {
        (Ok(()), None) => tracing::info!(scan = %id, outcome = "complete", "capture ended"),
        (_, Some(reason)) => {
            tracing::info!(scan = %id, outcome = "stopped", reason = reason.as_str(), "capture ended")
        }
        (Err(e), None) => {
            tracing::warn!(scan = %id, outcome = "failed", error = %e, "capture ended")
        }
    }
    match (result, reason) {
        (_, Some(StopReason::Cancel)) => finish(ctx, &id, ScanState::Cancelled, None).await,
        (_, Some(StopReason::Shutdown)) => {
            record(ctx, &id, &[ScanState::Capturing], |s| {
                s.state = ScanState::Queued;
                s.note = Some(
                    "capture interrupted by daemon shutdown; resumes on the next start".into(),
                );
            })
            .await
        }
        (Ok(()), _) => {
            record(ctx, &id, &[ScanState::Capturing], |s| {
                s.state = ScanState::Fitting;
                s.progress = Some(Progress {
                    stage: "fit".into(),
                    message: Some("waiting for the fit worker".into()),
                    ..Progress::default()
                });
            })
            .await;
            let _ = ctx.fit_tx.send(id.clone());
        }
        (Err(_), Some(StopReason::EmergencyStop)) => {
            finish(
                ctx,
                &id,
                ScanState::Failed,
                Some("emergency stop during capture".into()),
            )
            .await
        }
        (Err(PipelineError::Cancelled), None) => {
            finish(
                ctx,
                &id,
                ScanState::Failed,
                Some("capture stopped without a request".into()),
            )
            .await
        }
        (Err(PipelineError::Failed(m)), None) => {
            finish(ctx, &id, ScanState::Failed, Some(format!("capture: {m}"))).await
        }
        (Err(PipelineError::Halted(m)), None) => {
            // Found stopped or faulted: latch the service's stop too, so that the queue waits
            // for an operator's POST /api/rig/reset instead of failing scan after scan.
            if let Err(e) = set_estop(ctx, true) {
                tracing::error!(error = %e, "cannot latch the emergency stop");
            }
            finish(ctx, &id, ScanState::Failed, Some(format!("capture: {m}"))).await
        }
    }
    // The capture's end (complete, cancelled, stopped or failed) made the rig safe: lamps off,
    // motion stopped.
    ctx.update_rig(|r| {
        r.state = if r.estop { "stopped" } else { "idle" }.into();
        r.scan = None;
        r.doing = "idle".into();
        r.lamp_lit = None;
        r.moving = false;
    });
}

/// Raise the running capture's cancel flag (only if it is scan `only`, when given), remembering
/// why. Returns the scan stopped.
pub fn request_stop(ctx: &Ctx, reason: StopReason, only: Option<&str>) -> Option<String> {
    let mut running = ctx.running.lock().unwrap_or_else(|p| p.into_inner());
    let r = running
        .as_mut()
        .filter(|r| only.is_none_or(|id| r.id == id))?;
    // The strongest reason wins: an emergency stop is not downgraded to a cancel.
    if r.reason != Some(StopReason::EmergencyStop) {
        r.reason = Some(reason);
    }
    let _ = r.cancel.send(true);
    Some(r.id.clone())
}

/// Raise the cancel flag of the running fit if it is scan `id`; whether it was.
pub fn cancel_fit(ctx: &Ctx, id: &str) -> bool {
    let fitting = ctx.fitting.lock().unwrap_or_else(|p| p.into_inner());
    match fitting.as_ref() {
        Some((running, cancel)) if running == id => {
            cancel.cancel();
            true
        }
        _ => false,
    }
}

/// Latch or clear the emergency stop (persisted: it survives a restart).
pub fn set_estop(ctx: &Ctx, on: bool) -> Result<(), StoreError> {
    ctx.store.set_meta(ESTOP_KEY, if on { "1" } else { "0" })?;
    ctx.update_rig(|r| {
        r.estop = on;
        r.state = if on {
            "stopped"
        } else if r.scan.is_some() {
            "capturing"
        } else {
            "idle"
        }
        .into();
    });
    if !on {
        ctx.wake.notify_one();
    }
    Ok(())
}

/// The fit worker: fits scans in the order their captures finished, one at a time.
pub async fn fit_loop(ctx: Arc<Ctx>, mut rx: mpsc::UnboundedReceiver<String>) {
    let mut shutdown = ctx.shutdown.clone();
    loop {
        let id = tokio::select! {
            id = rx.recv() => match id { Some(id) => id, None => break },
            () = stopped(&mut shutdown) => break,
        };
        if ctx.store.get(&id).map(|s| s.state) != Some(ScanState::Fitting) {
            continue; // cancelled while waiting
        }
        let requested = ctx.store.get(&id).and_then(|s| s.request.fit);
        let options = with_default_holdout(
            requested.unwrap_or_default(),
            ctx.config.calibration_acceptance.holdout_every,
        );
        let cancel = crate::fit::Cancel::new();
        let job = FitJob {
            session_dir: ctx.session_dir(&id),
            out_dir: ctx.fit_dir(&id),
            options,
            progress: progress_sink(&ctx, &id),
            cancel: cancel.clone(),
        };
        *ctx.fitting.lock().unwrap_or_else(|p| p.into_inner()) = Some((id.clone(), cancel.clone()));
        // A cancel that raced the pick-up.
        if ctx.store.get(&id).map(|s| s.state) != Some(ScanState::Fitting) {
            cancel.cancel();
        }
        let pipeline = ctx.pipeline.clone();
        tracing::info!(scan = %id, "fit starting");
        let mut handle = tokio::task::spawn_blocking(move || pipeline.fit(job));
        let joined = tokio::select! {
            r = &mut handle => r,
            () = stopped(&mut shutdown) => {
                // Stop the fit and wait for its thread, so nothing is left half-written; the
                // scan stays `fitting` and is refitted on the next start.
                cancel.cancel();
                if tokio::time::timeout(STOP_GRACE, handle).await.is_err() {
                    tracing::warn!(scan = %id, "fit did not stop within the grace period");
                }
                ctx.fitting.lock().unwrap_or_else(|p| p.into_inner()).take();
                break;
            }
        };
        ctx.fitting.lock().unwrap_or_else(|p| p.into_inner()).take();
        if ctx.store.get(&id).map(|s| s.state) != Some(ScanState::Fitting) {
            continue; // cancelled during the fit: the result is discarded
        }
        match joined {
            Ok(Ok(report)) => match store_report(&ctx, &id, &report) {
                Ok(()) => finish(&ctx, &id, ScanState::Done, None).await,
                Err(e) => finish(&ctx, &id, ScanState::Failed, Some(e)).await,
            },
            Ok(Err(e)) => finish(&ctx, &id, ScanState::Failed, Some(format!("fit: {e}"))).await,
            Err(e) => {
                finish(
                    &ctx,
                    &id,
                    ScanState::Failed,
                    Some(format!("fit panicked: {e}")),
                )
                .await
            }
        }
        match ctx.store.get(&id) {
            Some(s) if s.state == ScanState::Done => tracing::info!(
                scan = %id,
                outcome = "done",
                rms = s.progress.and_then(|p| p.rms),
                "fit ended"
            ),
            Some(s) => tracing::warn!(
                scan = %id,
                outcome = s.state.as_str(),
                error = s.error.as_deref().unwrap_or(""),
                "fit ended"
            ),
            None => {}
        }
    }
}

/// Write report.json (unless the fit wrote it) and keep its refined calibration.
fn store_report(ctx: &Ctx, id: &str, report: &serde_json::Value) -> Result<(), String> {
    let dir = ctx.fit_dir(id);
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let path = dir.join("report.json");
    if !path.is_file() {
        let text = serde_json::to_vec_pretty(report).map_err(|e| e.to_string())?;
        crate::session::atomic::write_atomic(&path, &text)
            .map_err(|e| format!("{}: {e}", path.display()))?;
    }
    // Only a fit that estimated the rig calibration changes the one in force, and only when
    // the loop accepts it; a rejected one is kept in the history with its reasons.
    let bounds = (&ctx.config.calibration_acceptance).into();
    match super::calibration::record_fit(&ctx.store, id, report, &bounds) {
        Ok(Some(r)) if r.accepted() => {
            tracing::info!(scan = %id, entry = r.seq, "refined calibration in force")
        }
        Ok(Some(r)) => tracing::warn!(
            scan = %id,
            entry = r.seq,
            "refined calibration rejected: {}",
            r.reasons.join("; ")
        ),
        Ok(None) => {}
        Err(e) => tracing::warn!(scan = %id, "report.json calibration not kept: {e}"),
    }
    Ok(())
}

/// A scan's fit options with the calibration loop's hold-out: a fit that estimates the rig
/// calibration (`estimate` absent = `auto`, `full`, `calibration`) and asks for no hold-out of
/// its own holds out every `every`-th frame, so that the loop can judge its calibration on
/// frames it never saw.
pub fn with_default_holdout(
    mut fit: serde_json::Map<String, serde_json::Value>,
    every: usize,
) -> serde_json::Value {
    let estimates = !matches!(
        fit.get("estimate").and_then(|e| e.as_str()),
        Some("reflectance")
    );
    if estimates && !fit.contains_key("holdout") && !fit.contains_key("holdout_every") {
        fit.insert("holdout_every".into(), every.into());
    }
    serde_json::Value::Object(fit)
}

/// Rename a partial session directory aside (`session.aside-N`); nothing recorded is deleted.
fn set_aside(dir: &Path) -> Result<(), String> {
    for n in 1..1000 {
        let aside = dir.with_extension(format!("aside-{n}"));
        if !aside.exists() {
            return std::fs::rename(dir, &aside).map_err(|e| format!("{}: {e}", dir.display()));
        }
    }
    Err(format!(
        "{}: too many partial sessions set aside",
        dir.display()
    ))
}
