//! The seam between the scan service and the work it schedules: a [`Pipeline`] captures a
//! session on the rig and fits it. The server only ever calls these functions, so the capture
//! and the fit can change without touching the queue, the workers or the HTTP layer.
//! [`RigPipeline`] (the default) runs the real capture (`capture::run::capture`) and the real
//! fit (`fit::run::fit_session`).

use std::path::PathBuf;
use std::sync::Arc;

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
    /// Raised when the scan is cancelled or the server shuts down: the fit stops at its next
    /// check (within about one evaluation pass) and writes the report of its last iterate.
    pub cancel: crate::fit::Cancel,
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
/// simulated rig over a pseudo-terminal when `rig.port = "sim"`) and the reflectance fit.
pub fn default_pipeline() -> Arc<dyn Pipeline> {
    Arc::new(RigPipeline)
}

/// The real capture (`capture::run::capture`). Its cancel path stops motion and switches the
/// lamps off before returning, so cancel, emergency stop and shutdown all leave the rig safe.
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
        run_fit(&job)
    }

    fn check_fit_options(&self, options: &Value) -> Result<(), String> {
        fit_options(options).map(|_| ())
    }

    fn emergency_stop(&self) -> BoxFuture<'_, Result<(), String>> {
        // The rig port belongs to the running capture; its cancel (raised right after this)
        // stops motion and lamps. A real rig's hardware E-stop stays the primary safety.
        Box::pin(async { Ok(()) })
    }

    fn describe(&self) -> Value {
        json!({"capture": "capture::run (rig or simulated rig)", "fit": "fit::run::fit_session"})
    }
}

/// The scan's fit options: the JSON object, strictly (unknown fields refused), every value in
/// range; errors start with `fit.<field>` so that the 422 names it.
fn fit_options(options: &Value) -> Result<crate::fit::run::FitOptions, String> {
    let value = if options.is_null() {
        json!({})
    } else {
        options.clone()
    };
    let parsed: crate::fit::run::FitOptions = serde_path_to_error::deserialize(value)
        .map_err(|e| format!("fit.{}: {}", e.path(), e.inner()))?;
    parsed.validate().map_err(|e| match e {
        crate::fit::FitError::Options { field, why } => format!("fit.{field}: {why}"),
        other => format!("fit: {other}"),
    })?;
    Ok(parsed)
}

/// The real fit (`fit::run::fit_session`): report.json, weights and images in `out_dir`.
fn run_fit(job: &FitJob) -> Result<Value, PipelineError> {
    use crate::fit::run::{fit_session, FitProgress};
    let options = fit_options(&job.options).map_err(PipelineError::Failed)?;
    let sink = job.progress.clone();
    let max = options.max_iterations as u64;
    let progress = move |p: &FitProgress| {
        sink(Progress {
            stage: "fit".into(),
            done: p.iteration as u64,
            total: max,
            rms: Some(p.rms),
            message: Some(format!("iteration {}, rms {:.3}", p.iteration, p.rms)),
            ..Progress::default()
        })
    };
    let report = fit_session(
        &job.session_dir,
        &job.out_dir,
        &options,
        &progress,
        &job.cancel,
    )
    .map_err(|e| PipelineError::Failed(format!("fit: {e}")))?;
    if job.cancel.is_cancelled() {
        return Err(PipelineError::Cancelled);
    }
    (job.progress)(Progress {
        stage: "fit".into(),
        done: report.iterations as u64,
        total: report.iterations as u64,
        rms: Some(report.rms),
        message: Some(format!(
            "done: rms {:.3} -> {:.3}",
            report.rms_initial, report.rms
        )),
        ..Progress::default()
    });
    serde_json::to_value(&report).map_err(|e| PipelineError::Failed(format!("fit report: {e}")))
}
