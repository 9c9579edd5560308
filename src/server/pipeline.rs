//! The seam between the scan service and the work it schedules: a [`Pipeline`] captures a
//! session on the rig and fits it. The server only ever calls these functions, so the capture
//! and the fit can change without touching the queue, the workers or the HTTP layer.
//! [`RigPipeline`] (the default) keeps the rig open for the daemon's life (the service is the
//! port's one owner, so its emergency stop and reset reach the rig whether or not a capture
//! runs), runs the real capture on it (`capture::run::capture_on`) and the real fit
//! (`fit::run::fit_session`).

use std::path::PathBuf;
use std::sync::Arc;

use futures_util::future::BoxFuture;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use tokio::sync::watch;

use crate::config::{Config, RigConfig};
use crate::rig::driver::{Rig, RigError};

/// Where a scan is in its current stage.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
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
    /// What the capture has the rig doing now; it goes to the rig's status (`GET /api/rig`),
    /// not into the scan's record.
    #[serde(skip)]
    #[schema(ignore)]
    pub rig: Option<RigNow>,
}

/// What the rig is doing, as the capture commanded it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RigNow {
    /// `opening`, `homing`, `moving`, `lit` or `still`.
    pub doing: &'static str,
    /// The lamp lit, if any.
    pub lamp_lit: Option<usize>,
    /// Whether the arm is moving.
    pub moving: bool,
    /// The angle the arm stands at or moves to.
    pub angle_deg: Option<f64>,
}

impl From<crate::capture::run::RigActivity> for RigNow {
    fn from(a: crate::capture::run::RigActivity) -> RigNow {
        use crate::capture::run::RigActivity as A;
        let (doing, angle_deg) = match a {
            A::Opening => ("opening", None),
            A::Homing => ("homing", None),
            A::Moving { angle_deg } => ("moving", Some(angle_deg)),
            A::Lit { angle_deg, .. } => ("lit", Some(angle_deg)),
            A::Still => ("still", None),
        };
        RigNow {
            doing,
            lamp_lit: a.lamp_lit(),
            moving: a.moving(),
            angle_deg,
        }
    }
}

/// Receives progress from a running stage; called from the capture task or the fit thread.
pub type ProgressSink = Arc<dyn Fn(Progress) + Send + Sync>;

/// Why a stage stopped without a result.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PipelineError {
    /// The cancel flag was raised and the stage stopped with the rig safe.
    #[error("cancelled")]
    Cancelled,
    /// The rig is in emergency stop or has a latched fault: no capture runs until an operator
    /// resets it (the service latches its own stop too).
    #[error("{0}")]
    Halted(String),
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
    /// Emergency STOP on the rig `rig` configures, now (motion halted, lamps off, latched on
    /// the rig), beside cancelling the capture. Called without any token check: never refuse.
    fn emergency_stop<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>>;
    /// RESET on the rig: an operator's decision (the HTTP layer checked the token and journals
    /// it); never called by the pipeline itself.
    fn reset<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>>;
    /// A short description for `GET /api/rig` (which capture and fit are wired).
    fn describe(&self) -> Value;
}

/// The pipeline `btfrig serve` and the server tests use: the real capture on the rig (or the
/// simulated rig over a pseudo-terminal when `rig.port = "sim"`) and the reflectance fit.
pub fn default_pipeline() -> Arc<dyn Pipeline> {
    Arc::new(RigPipeline::default())
}

/// The real capture (`capture::run::capture_on`) on the rig this pipeline keeps open. A
/// capture's cancel path switches the lamps off and lets the current motion finish; the
/// emergency stop sends STOP straight to the rig.
#[derive(Debug, Default)]
pub struct RigPipeline {
    /// The open rig (opened on first use; reopened when its link was given up).
    rig: tokio::sync::Mutex<Option<Rig>>,
}

impl RigPipeline {
    /// The open rig, opening it on first use or when the last one stopped answering.
    async fn rig(&self, config: &RigConfig) -> Result<Rig, String> {
        let mut slot = self.rig.lock().await;
        if let Some(rig) = slot.as_ref() {
            let alive = tokio::time::timeout(std::time::Duration::from_secs(2), rig.status()).await;
            if matches!(alive, Ok(Ok(_))) {
                return Ok(rig.clone());
            }
            let why = match &alive {
                Ok(Err(e)) => e.to_string(),
                _ => "no answer to STAT within 2 s".into(),
            };
            tracing::warn!(
                error = why.as_str(),
                "the rig stopped answering; opening it again"
            );
            *slot = None;
        }
        let rig = crate::rig::open(config)
            .await
            .map_err(|e| format!("opening the rig on {}: {e}", config.port))?;
        *slot = Some(rig.clone());
        Ok(rig)
    }
}

impl Pipeline for RigPipeline {
    fn capture(&self, job: CaptureJob) -> BoxFuture<'_, Result<(), PipelineError>> {
        Box::pin(async move {
            use crate::capture::run::{capture_on, CaptureError, CaptureProgress};
            let rig = self
                .rig(&job.config.rig)
                .await
                .map_err(PipelineError::Failed)?;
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
                    rig: Some(p.activity.into()),
                    ..Progress::default()
                });
            };
            match capture_on(
                &rig,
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
                Err(e) if e.halted() => Err(PipelineError::Halted(e.to_string())),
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

    fn emergency_stop<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>> {
        Box::pin(async move {
            // The open rig at once (STOP jumps its queue, also mid-command); only when there is
            // none, or it is dead, the port is opened for the STOP.
            let open = self.rig.lock().await.clone();
            if let Some(rig) = open {
                match rig.stop().await {
                    Ok(()) => return Ok(()),
                    Err(e @ (RigError::Closed | RigError::Disconnected { .. })) => {
                        tracing::warn!(error = %e, "emergency stop: the rig link is down; reopening");
                    }
                    Err(e) => return Err(e.to_string()),
                }
            }
            self.rig(rig).await?.stop().await.map_err(|e| e.to_string())
        })
    }

    fn reset<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>> {
        Box::pin(async move {
            self.rig(rig)
                .await?
                .reset()
                .await
                .map_err(|e| e.to_string())
        })
    }

    fn describe(&self) -> Value {
        json!({"capture": "capture::run (rig or simulated rig)", "fit": "fit::run::fit_session"})
    }
}

/// Most outer iterations a scan's fit may ask for.
pub const MAX_FIT_ITERATIONS: usize = 10_000;

/// Most frames a scan's fit may ask to render as images.
pub const MAX_FIT_IMAGES: usize = 64;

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
    // A request's counts are bounded here: one scan must not hold the fit worker for days.
    if parsed.max_iterations > MAX_FIT_ITERATIONS {
        return Err(format!(
            "fit.max_iterations: {} is more than a scan may ask for ({MAX_FIT_ITERATIONS})",
            parsed.max_iterations
        ));
    }
    if parsed.holdout > crate::session::format::MAX_FRAMES {
        return Err(format!(
            "fit.holdout: {} is more frames than a session holds",
            parsed.holdout
        ));
    }
    if parsed.frames.len() > MAX_FIT_IMAGES {
        return Err(format!(
            "fit.frames: {} frames listed, at most {MAX_FIT_IMAGES} are rendered",
            parsed.frames.len()
        ));
    }
    if let Some(&i) = parsed
        .frames
        .iter()
        .find(|&&i| i >= crate::session::format::MAX_FRAMES)
    {
        return Err(format!(
            "fit.frames: {i} is not a plan index (at most {})",
            crate::session::format::MAX_FRAMES - 1
        ));
    }
    Ok(parsed)
}

/// The real fit (`fit::run::fit_session`, with its held-out comparisons when `holdout` asks for
/// them): report.json, weights and images in `out_dir`.
fn run_fit(job: &FitJob) -> Result<Value, PipelineError> {
    use crate::fit::run::FitProgress;
    use crate::relight::holdout::fit_with_holdout;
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
    let report = fit_with_holdout(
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
            "fitted: rms {:.3} -> {:.3} in {:.1} s",
            report.rms_initial, report.rms, report.wall_seconds
        )),
        ..Progress::default()
    });
    serde_json::to_value(&report).map_err(|e| PipelineError::Failed(format!("fit report: {e}")))
}
