//! The seam between the scan service and the work it schedules: a [`Pipeline`] captures a
//! session on the rig and fits it. The server only ever calls these functions, so the capture
//! and the fit can change without touching the queue, the workers or the HTTP layer.
//! [`RigPipeline`] (the default) runs the real capture (`capture::run::capture`); its fit is a
//! TEMPORARY placeholder until `fit::run::fit_session` exists. [`SynthPipeline`] is the
//! TEMPORARY stand-in written before the capture existed (no rig, no pty).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use futures_util::future::BoxFuture;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::watch;

use crate::config::Config;

/// Where a scan is in its current stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// `capture` or `fit`.
    pub stage: String,
    /// Units of work done (frames captured, fit iterations).
    pub done: u64,
    /// Units expected in all (0 when unknown).
    pub total: u64,
    /// Plan index of the frame just captured (the dashboard shows it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<usize>,
    /// Lamp height index of the rig's current position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<usize>,
    /// Commanded rotation of the rig's current position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f64>,
    /// Current RMS of a fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms: Option<f64>,
    /// Free text for people.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
}

/// Receives progress from a running stage; called from the capture task or the fit thread.
pub type ProgressSink = Arc<dyn Fn(Progress) + Send + Sync>;

/// Why a stage stopped without a result.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PipelineError {
    /// The cancel flag was raised and the stage stopped with the rig safe.
    #[error("cancelled")]
    Cancelled,
    /// Anything else; the message becomes the scan's failure reason.
    #[error("{0}")]
    Failed(String),
}

/// One capture to run.
pub struct CaptureJob {
    /// The configuration of this scan: the daemon's, with the scan's plan and the calibration in
    /// force at capture start.
    pub config: Config,
    /// The session directory to write (created by the capture).
    pub session_dir: PathBuf,
    /// Continue the session already in `session_dir` (its journal says what is done).
    pub resume: bool,
    /// Progress reports.
    pub progress: ProgressSink,
    /// Becomes `true` when the capture must stop (cancel, emergency stop, shutdown).
    pub cancel: watch::Receiver<bool>,
}

/// One fit to run (blocking; the server calls it on `spawn_blocking`).
pub struct FitJob {
    /// The recorded session.
    pub session_dir: PathBuf,
    /// Where report.json and the images go.
    pub out_dir: PathBuf,
    /// The scan's fit options (a JSON object, already accepted by `check_fit_options`).
    pub options: Value,
    /// Progress reports.
    pub progress: ProgressSink,
}

/// What the server schedules: capture on the one rig, then fit.
pub trait Pipeline: Send + Sync + 'static {
    /// Capture a session; resolves when it is complete, cancelled or failed.
    fn capture(&self, job: CaptureJob) -> BoxFuture<'_, Result<(), PipelineError>>;
    /// Fit a recorded session and return its report.json (blocking).
    fn fit(&self, job: FitJob) -> Result<Value, PipelineError>;
    /// Validate a scan's fit options at submission; the error names the bad field.
    fn check_fit_options(&self, options: &Value) -> Result<(), String>;
    /// Make the rig safe now (lamps off, motion stopped), beside cancelling the capture.
    fn emergency_stop(&self) -> BoxFuture<'_, Result<(), String>>;
    /// A short description for `GET /api/rig` (which capture and fit are wired).
    fn describe(&self) -> Value;
}

/// The pipeline `btfrig serve` and the server tests use: the real capture on the rig (or the
/// simulated rig over a pseudo-terminal when `rig.port = "sim"`), with the fit still TEMPORARY.
pub fn default_pipeline() -> Arc<dyn Pipeline> {
    Arc::new(RigPipeline)
}

/// The real capture (`capture::run::capture`). Its cancel path stops motion and switches the
/// lamps off before returning, so cancel, emergency stop and shutdown all leave the rig safe.
/// The fit is TEMPORARY ([`placeholder_fit`]) until `fit::run::fit_session` exists.
#[derive(Debug, Default, Clone, Copy)]
pub struct RigPipeline;

impl Pipeline for RigPipeline {
    fn capture(&self, job: CaptureJob) -> BoxFuture<'_, Result<(), PipelineError>> {
        Box::pin(async move {
            use crate::capture::run::{capture, CaptureError, CaptureProgress};
            let sink = job.progress.clone();
            let progress = move |p: &CaptureProgress| {
                sink(Progress {
                    stage: "capture".into(),
                    done: p.done as u64,
                    total: p.total as u64,
                    frame: p.index,
                    height: p.height,
                    angle_deg: p.angle_deg,
                    message: Some(p.message.clone()).filter(|m| !m.is_empty()),
                    ..Progress::default()
                });
            };
            match capture(
                &job.config,
                &job.session_dir,
                job.resume,
                &progress,
                job.cancel,
            )
            .await
            {
                Ok(summary) if summary.complete => Ok(()),
                Ok(summary) => Err(PipelineError::Failed(format!("incomplete: {summary}"))),
                Err(CaptureError::Interrupted { .. }) => Err(PipelineError::Cancelled),
                Err(e) => Err(PipelineError::Failed(e.to_string())),
            }
        })
    }

    fn fit(&self, job: FitJob) -> Result<Value, PipelineError> {
        placeholder_fit(&job)
    }

    fn check_fit_options(&self, options: &Value) -> Result<(), String> {
        no_fit_options(options)
    }

    fn emergency_stop(&self) -> BoxFuture<'_, Result<(), String>> {
        // The rig port belongs to the running capture; its cancel (raised right after this)
        // stops motion and lamps. A real rig's hardware E-stop stays the primary safety.
        Box::pin(async { Ok(()) })
    }

    fn describe(&self) -> Value {
        json!({"capture": "capture::run (rig or simulated rig)", "fit": "none (TEMPORARY)"})
    }
}

/// TEMPORARY fit: writes no model, reports that, and copies the first frame as `observed.png`.
pub fn placeholder_fit(job: &FitJob) -> Result<Value, PipelineError> {
    let manifest = read_manifest(&job.session_dir)?;
    let frames = manifest_frames(&manifest);
    (job.progress)(Progress {
        stage: "fit".into(),
        done: 1,
        total: 1,
        message: Some("fit not wired".into()),
        ..Progress::default()
    });
    std::fs::create_dir_all(&job.out_dir).map_err(|e| io_failed(&job.out_dir, &e))?;
    if let Some(file) = manifest["frames"][0]["file"].as_str() {
        let from = job.session_dir.join(file);
        let to = job.out_dir.join("observed.png");
        std::fs::copy(&from, &to).map_err(|e| io_failed(&from, &e))?;
    }
    Ok(json!({
        "solver": "none",
        "note": "fit not wired (TEMPORARY placeholder); observed.png is the first frame",
        "frames": frames.len(),
    }))
}

/// TEMPORARY: with no fit wired, every fit option is unknown.
fn no_fit_options(options: &Value) -> Result<(), String> {
    match options.as_object().and_then(|o| o.keys().next()) {
        Some(key) => Err(format!("fit.{key}: unknown fit option (no fit is wired)")),
        None => Ok(()),
    }
}

// ---------------------------------------------------------------------------------------------
// TEMPORARY: `SynthPipeline` stands in for the real capture and fit until they are merged. The
// lead replaces it with a pipeline calling `capture::run::capture` and `fit::run::fit_session`;
// nothing outside this file depends on it except `main.rs` choosing it.
// ---------------------------------------------------------------------------------------------

/// TEMPORARY stand-in: the capture renders the config's synthetic scene with
/// `synth::write_session`, then reports the frames one by one at the simulated rig's pace
/// (`(settle_ms + warmup_ms) / speedup` per position), honouring cancel between frames. The fit
/// does not fit: it writes a report saying so and copies the first frame as `observed.png`.
#[derive(Debug, Default, Clone, Copy)]
pub struct SynthPipeline;

impl Pipeline for SynthPipeline {
    fn capture(&self, job: CaptureJob) -> BoxFuture<'_, Result<(), PipelineError>> {
        Box::pin(synth_capture(job))
    }

    fn fit(&self, job: FitJob) -> Result<Value, PipelineError> {
        placeholder_fit(&job)
    }

    fn check_fit_options(&self, options: &Value) -> Result<(), String> {
        no_fit_options(options)
    }

    fn emergency_stop(&self) -> BoxFuture<'_, Result<(), String>> {
        // The synthetic capture stops at its next cancel check; there is no port to talk to.
        Box::pin(async { Ok(()) })
    }

    fn describe(&self) -> Value {
        json!({"capture": "synthetic (TEMPORARY)", "fit": "none (TEMPORARY)"})
    }
}

async fn synth_capture(mut job: CaptureJob) -> Result<(), PipelineError> {
    let dir = job.session_dir.clone();
    let complete = read_manifest(&dir)
        .map(|m| m["complete"].as_bool() == Some(true))
        .unwrap_or(false);
    if !complete {
        // Rendering is one blocking call; a partial render from a crash is set aside, not reused.
        if dir.exists() {
            set_aside(&dir)?;
        }
        let config = job.config.clone();
        let target = dir.clone();
        tokio::task::spawn_blocking(move || {
            let scene = crate::synth::Scene::from_config(&config);
            crate::synth::write_session(&scene, &config, &target).map(|_| ())
        })
        .await
        .map_err(|e| PipelineError::Failed(format!("synthetic capture panicked: {e}")))?
        .map_err(|e| PipelineError::Failed(format!("synthetic capture: {e}")))?;
    }
    let manifest = read_manifest(&dir)?;
    let frames = manifest_frames(&manifest);
    let sim = &job.config.rig.sim;
    let per_frame = Duration::from_secs_f64(
        (sim.settle_ms + sim.warmup_ms) as f64 / 1000.0 / sim.speedup.max(1e-3),
    );
    let total = frames.len() as u64;
    for (done, (index, height, angle)) in frames.into_iter().enumerate() {
        if *job.cancel.borrow() {
            return Err(PipelineError::Cancelled);
        }
        tokio::select! {
            () = tokio::time::sleep(per_frame) => {}
            _ = job.cancel.changed() => return Err(PipelineError::Cancelled),
        }
        (job.progress)(Progress {
            stage: "capture".into(),
            done: done as u64 + 1,
            total,
            frame: Some(index),
            height: Some(height),
            angle_deg: Some(angle),
            message: job.resume.then(|| "resumed".to_string()),
            ..Progress::default()
        });
    }
    Ok(())
}

/// `(index, height, angle_deg)` of every frame in a manifest.
fn manifest_frames(manifest: &Value) -> Vec<(usize, usize, f64)> {
    manifest["frames"]
        .as_array()
        .map(|frames| {
            frames
                .iter()
                .filter_map(|f| {
                    Some((
                        usize::try_from(f["index"].as_u64()?).ok()?,
                        usize::try_from(f["height"].as_u64()?).ok()?,
                        f["angle_deg"].as_f64()?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default()
}

fn read_manifest(dir: &Path) -> Result<Value, PipelineError> {
    let path = dir.join("session.json");
    let text = std::fs::read_to_string(&path).map_err(|e| io_failed(&path, &e))?;
    serde_json::from_str(&text)
        .map_err(|e| PipelineError::Failed(format!("{}: {e}", path.display())))
}

/// Rename a partial session to `<dir>.aside-N` (nothing recorded is deleted).
fn set_aside(dir: &Path) -> Result<(), PipelineError> {
    for n in 1..1000 {
        let aside = PathBuf::from(format!("{}.aside-{n}", dir.display()));
        if !aside.exists() {
            return std::fs::rename(dir, &aside).map_err(|e| io_failed(dir, &e));
        }
    }
    Err(PipelineError::Failed(format!(
        "{}: too many partial sessions set aside",
        dir.display()
    )))
}

fn io_failed(path: &Path, e: &std::io::Error) -> PipelineError {
    PipelineError::Failed(format!("{}: {e}", path.display()))
}
