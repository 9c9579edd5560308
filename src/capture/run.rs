//! The capture loop: for each pending plan position move, lamp on, settle, trigger and take the
//! frame of each exposure of `camera.exposures_s` (one settle for the bracket), lamp off, commit
//! the position whole. Every rig exchange and event goes to the session journal; a frame is
//! on disk (fsynced, checksummed, listed) before the next position starts, so a crash at any
//! point leaves a session that `--resume` continues.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, watch};

use super::error::retryable;
pub use super::error::CaptureError;
use super::records::{self, Outcome};
use super::resume::{already_complete, check_resume_config};
pub use super::resume::{resume_config, saved_config};
use super::source::{Shot, Source};
use crate::config::{CameraBackend, Config};
use crate::rig::driver::{Rig, RigError, RigEvent};
use crate::rig::plan::Plan;
use crate::session::format::{
    planned, recorded_bracket, BracketRecord, CameraRecord, PlannedPosition, Response, RigRecord,
};
use crate::session::inspect::{exposures_line, exposures_of};
use crate::session::journal::{Lifecycle, Note, Record, RigCommand};
use crate::session::lock::SessionLock;
use crate::session::store::{now, Image, ResumeReport, SessionStore};
use crate::session::{FrameRecord, Manifest, FORMAT_VERSION};
use crate::synth::render::Exposure;
use crate::synth::session::{plan_stats, session_manifest, write_truth};

/// The config a session was captured with, saved beside its manifest.
pub const CONFIG_FILE: &str = "capture.toml";

/// The [`Note::SafeState`] action that tells whether the motion in progress ended on the way
/// out (`none`, `finished` or `still moving`).
pub const SAFE_STATE_MOTION: &str = "wait for motion";

/// Attempts at one position when the link drops or the rig reconnects mid-way.
const POSITION_ATTEMPTS: u32 = 3;

/// Trigger pulse length (ms).
const TRIGGER_MS: u16 = 20;

/// Live progress of a capture.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CaptureProgress {
    /// Frames on disk.
    pub done: usize,
    /// Frames in the plan.
    pub total: usize,
    /// The position just captured (plan index), if any.
    pub index: Option<usize>,
    pub height: Option<usize>,
    pub angle_deg: Option<f64>,
    /// Seconds since this run started.
    pub elapsed_s: f64,
    /// Estimated seconds left, from this run's pace.
    pub eta_s: Option<f64>,
    /// What is happening, for humans.
    pub message: String,
    /// What the capture has the rig doing now (as commanded: the rig is not asked).
    pub activity: RigActivity,
}

/// What the capture has the rig doing, for the dashboard's rig panel and the progress line:
/// what is lit and what is moving, as commanded (the capture waits for each command's reply
/// before the next, so this is what the rig acknowledged).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "doing", rename_all = "snake_case")]
pub enum RigActivity {
    /// Opening the link and handshaking; nothing commanded yet.
    Opening,
    /// Seeking the home switch; no lamp lit.
    Homing,
    /// Rotating to `angle_deg`; no lamp lit.
    Moving {
        /// The commanded angle.
        angle_deg: f64,
    },
    /// Lamp `height` lit at `angle_deg` (warming up, settling, exposing); the arm still.
    Lit {
        /// The lamp's height index.
        height: usize,
        /// Where the arm stands.
        angle_deg: f64,
    },
    /// The arm still and no lamp lit (between positions, after the capture).
    Still,
}

impl RigActivity {
    /// The lamp lit, if any.
    pub fn lamp_lit(self) -> Option<usize> {
        match self {
            RigActivity::Lit { height, .. } => Some(height),
            _ => None,
        }
    }

    /// Whether the arm is moving.
    pub fn moving(self) -> bool {
        matches!(self, RigActivity::Homing | RigActivity::Moving { .. })
    }
}

impl std::fmt::Display for RigActivity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RigActivity::Opening => write!(f, "opening the rig"),
            RigActivity::Homing => write!(f, "homing the arm, no lamp lit"),
            RigActivity::Moving { angle_deg } => {
                write!(f, "arm moving to {angle_deg:+.1} deg, no lamp lit")
            }
            RigActivity::Lit { height, angle_deg } => {
                write!(f, "lamp {height} lit at {angle_deg:+.1} deg, arm still")
            }
            RigActivity::Still => write!(f, "arm still, no lamp lit"),
        }
    }
}

/// What a capture run did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CaptureSummary {
    pub dir: PathBuf,
    /// Frames captured by this run.
    pub captured: usize,
    /// Frames on disk now.
    pub frames: usize,
    /// Frames in the plan.
    pub total: usize,
    /// Frames found intact on disk when resuming.
    pub kept: usize,
    /// Frames found damaged when resuming (file, why): captured again.
    pub rejected: Vec<(String, String)>,
    /// Frames flagged by the occlusion check.
    pub flagged: usize,
    /// Positions captured again after a link loss.
    pub retried_positions: usize,
    pub complete: bool,
    /// `--resume` found the session complete and did nothing (no rig, no write).
    pub already_complete: bool,
    pub wall_seconds: f64,
    /// Mean time to commit one frame (write, fsync, journal fsync, manifest), ms.
    pub commit_ms_mean: f64,
    /// The exposures of every position (s), the reference first (`camera.exposures_s`).
    pub exposures_s: Vec<f64>,
}

impl std::fmt::Display for CaptureSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.already_complete {
            return write!(
                f,
                "{}: already complete ({} of {} frames, every checksum verified); nothing to do",
                self.dir.display(),
                self.frames,
                self.total
            );
        }
        write!(
            f,
            "{}: {} of {} frames on disk ({} captured now{}), {} flagged, {:.1} s, \
             {:.1} ms per frame commit{}",
            self.dir.display(),
            self.frames,
            self.total,
            self.captured,
            if self.kept > 0 || !self.rejected.is_empty() {
                format!(
                    ", {} kept from before, {} retaken",
                    self.kept,
                    self.rejected.len()
                )
            } else {
                String::new()
            },
            self.flagged,
            self.wall_seconds,
            self.commit_ms_mean,
            if self.complete { "" } else { " — INCOMPLETE" }
        )?;
        if self.exposures_s.len() > 1 {
            write!(f, "\n{}", exposures_line(&self.exposures_s))?;
        }
        Ok(())
    }
}

fn validate(config: &Config) -> Result<(), CaptureError> {
    config
        .validate()
        .map_err(|e| CaptureError::Setup(e.to_string()))
}

/// Runs (or with `resume`, continues) the capture of `config`'s plan into `dir` on the rig
/// `config.rig.port` names. `cancel` turning true stops after making the rig safe (lamps off,
/// the current motion finished); the session stays resumable.
pub async fn capture(
    config: &Config,
    dir: &Path,
    resume: bool,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    cancel: watch::Receiver<bool>,
) -> Result<CaptureSummary, CaptureError> {
    capture_with_estop(config, dir, resume, progress, cancel, None).await
}

/// [`capture`], plus `estop`: turning true sends the rig an emergency STOP at once (it jumps
/// the driver's queue) and ends the capture; the stop stays latched until an operator resets.
pub async fn capture_with_estop(
    config: &Config,
    dir: &Path,
    resume: bool,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    mut cancel: watch::Receiver<bool>,
    estop: Option<watch::Receiver<bool>>,
) -> Result<CaptureSummary, CaptureError> {
    let started = Instant::now();
    let lock = match begin(config, dir, resume, started)? {
        Begin::Done(summary) => return Ok(summary),
        Begin::Locked(lock) => lock,
    };
    let (mut source, _scratch) = open_source(config)?;
    // A resumed session is opened (and its frames verified) before the rig: with nothing left to
    // take, the rig is not touched at all.
    let prepared = match prepare(dir, resume, lock, started)? {
        Prepared::Finished(summary) => return Ok(summary),
        prepared => prepared,
    };
    progress(&CaptureProgress {
        done: 0,
        total: 0,
        index: None,
        height: None,
        angle_deg: None,
        elapsed_s: 0.0,
        eta_s: None,
        message: format!("opening the rig on {}", config.rig.port),
        activity: RigActivity::Opening,
    });
    let rig = tokio::select! {
        rig = open_rig(config, dir, resume) => rig,
        _ = cancelled(&mut cancel) => Err(CaptureError::Setup("cancelled while opening the rig".into())),
    };
    let rig = match (rig, &prepared) {
        (Ok(rig), _) => rig,
        (Err(e), Prepared::Resumed(resumed)) => {
            return Err(ended_in(&resumed.0, e, &config.rig.port))
        }
        (Err(e), _) => return Err(e),
    };
    let (store, report) = prepared.into_store(config, dir, &source)?;
    run_on(
        &rig,
        store,
        report,
        &mut source,
        config,
        progress,
        cancel,
        estop,
        started,
    )
    .await
}

/// A session ready for the rig.
enum Prepared {
    /// Resumed: frames verified, what is missing pending.
    Resumed(Box<(SessionStore, ResumeReport)>),
    /// New: created once the rig is open (a rig that cannot be opened leaves no session).
    New(SessionLock),
    /// Resumed, and nothing was missing: marked complete without the rig.
    Finished(CaptureSummary),
}

fn prepare(
    dir: &Path,
    resume: bool,
    lock: SessionLock,
    started: Instant,
) -> Result<Prepared, CaptureError> {
    if !resume {
        return Ok(Prepared::New(lock));
    }
    let (store, report) = SessionStore::resume(dir, lock)?;
    if store.pending().is_empty() {
        return finish_offline(store, report, started).map(Prepared::Finished);
    }
    Ok(Prepared::Resumed(Box::new((store, report))))
}

impl Prepared {
    fn into_store(
        self,
        config: &Config,
        dir: &Path,
        source: &Source,
    ) -> Result<(SessionStore, ResumeReport), CaptureError> {
        match self {
            Prepared::Resumed(resumed) => Ok(*resumed),
            Prepared::New(lock) => Ok((
                create_session(config, dir, source, lock)?,
                ResumeReport::default(),
            )),
            Prepared::Finished(_) => Err(CaptureError::Setup(
                "the session is complete: nothing to capture".into(),
            )),
        }
    }
}

/// [`capture`] on a rig that is already open (the HTTP service keeps one; tests reach its
/// simulator to inject faults mid-capture).
pub async fn capture_on(
    rig: &Rig,
    config: &Config,
    dir: &Path,
    resume: bool,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    cancel: watch::Receiver<bool>,
) -> Result<CaptureSummary, CaptureError> {
    let started = Instant::now();
    let lock = match begin(config, dir, resume, started)? {
        Begin::Done(summary) => return Ok(summary),
        Begin::Locked(lock) => lock,
    };
    let (mut source, _scratch) = open_source(config)?;
    let (store, report) = match prepare(dir, resume, lock, started)? {
        Prepared::Finished(summary) => return Ok(summary),
        prepared => prepared.into_store(config, dir, &source)?,
    };
    run_on(
        rig,
        store,
        report,
        &mut source,
        config,
        progress,
        cancel,
        None,
        started,
    )
    .await
}

/// How a capture starts.
enum Begin {
    /// `--resume` of a complete session: nothing to do, nothing written.
    Done(CaptureSummary),
    /// The session directory is ours.
    Locked(SessionLock),
}

/// The checks before anything is written, then the session's lock.
fn begin(
    config: &Config,
    dir: &Path,
    resume: bool,
    started: Instant,
) -> Result<Begin, CaptureError> {
    validate(config)?;
    if resume {
        if let Some(summary) = already_complete(dir, started) {
            return Ok(Begin::Done(summary));
        }
        check_resume_config(dir, config)?;
    } else {
        SessionStore::check_new(dir)?;
    }
    Ok(Begin::Locked(SessionLock::acquire(dir)?))
}

/// The camera backend, with a scratch directory of this process for a command camera's files.
fn open_source(config: &Config) -> Result<(Source, PathBuf), CaptureError> {
    let scratch = std::env::temp_dir().join(format!("btfrig-camera-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)
        .map_err(|e| CaptureError::Setup(format!("{}: {e}", scratch.display())))?;
    Ok((Source::from_config(config, &scratch)?, scratch))
}

/// A resumed session with every frame already on disk: marked complete without the rig.
fn finish_offline(
    mut store: SessionStore,
    report: ResumeReport,
    started: Instant,
) -> Result<CaptureSummary, CaptureError> {
    let complete = store.finish()?;
    let m = store.manifest();
    Ok(CaptureSummary {
        dir: store.dir().to_path_buf(),
        captured: 0,
        frames: m.frames.len(),
        total: m.plan.len(),
        kept: report.kept,
        rejected: report.rejected,
        flagged: m.frames.iter().filter(|f| !f.flags.is_empty()).count(),
        retried_positions: 0,
        complete,
        already_complete: false,
        wall_seconds: started.elapsed().as_secs_f64(),
        commit_ms_mean: 0.0,
        exposures_s: exposures_of(m),
    })
}

/// `e`, ended in `store`'s session: with what is on disk and how to continue.
fn ended_in(store: &SessionStore, e: CaptureError, port: &str) -> CaptureError {
    e.ended(
        store.manifest().frames.len(),
        store.manifest().plan.len(),
        store.dir().to_path_buf(),
        port,
    )
}

#[allow(clippy::too_many_arguments)]
async fn run_on(
    rig: &Rig,
    mut store: SessionStore,
    report: ResumeReport,
    source: &mut Source,
    config: &Config,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    mut cancel: watch::Receiver<bool>,
    mut estop: Option<watch::Receiver<bool>>,
    started: Instant,
) -> Result<CaptureSummary, CaptureError> {
    let total = store.manifest().plan.len();
    if let Some(sim) = rig.sim() {
        source.follow_pulses(sim.subscribe_triggers());
    }
    let mut events = rig.subscribe();
    let mut run = Run {
        rig,
        store: &mut store,
        source,
        events: &mut events,
        settle: Duration::ZERO,
        reconnected: false,
        occlusion: None,
        progress,
        started,
    };
    let outcome = tokio::select! {
        r = run.session(config, started, total, progress) => LoopEnd::Ran(r),
        _ = cancelled(&mut cancel) => LoopEnd::Cancelled,
        _ = raised(&mut estop) => LoopEnd::EmergencyStop,
    };
    drop(run);
    let port = config.rig.port.as_str();
    match outcome {
        LoopEnd::Ran(Ok(stats)) => {
            make_safe(rig, &mut store).await;
            let complete = store.finish()?;
            Ok(CaptureSummary {
                dir: store.dir().to_path_buf(),
                captured: stats.captured,
                frames: store.manifest().frames.len(),
                total,
                kept: report.kept,
                rejected: report.rejected,
                flagged: stats.flagged,
                retried_positions: stats.retried,
                complete,
                already_complete: false,
                wall_seconds: started.elapsed().as_secs_f64(),
                commit_ms_mean: stats.commit_ms / stats.captured.max(1) as f64,
                exposures_s: exposures_of(store.manifest()),
            })
        }
        LoopEnd::Cancelled => {
            make_safe(rig, &mut store).await;
            Err(interrupted(&mut store, "cancelled"))
        }
        LoopEnd::EmergencyStop => {
            // STOP first: it halts motion and switches every lamp off on the rig itself.
            let limit = Duration::from_secs(3);
            let result = outcome_text(&tokio::time::timeout(limit, rig.stop()).await, limit);
            tracing::warn!(result = result.as_str(), "emergency stop sent to the rig");
            let _ = store.journal().record(Record::Note(Note::EmergencyStop {
                by: "operator".into(),
                result,
            }));
            let e = CaptureError::RigHalted {
                state: "was stopped by the operator's emergency stop (estop latched)".into(),
                port: port.to_string(),
            };
            let _ = store.note_session(Lifecycle::Failed {
                error: e.to_string(),
            });
            Err(ended_in(&store, e, port))
        }
        LoopEnd::Ran(Err(e)) => {
            if !e.halted() {
                make_safe(rig, &mut store).await;
            }
            let _ = store.note_session(Lifecycle::Failed {
                error: e.to_string(),
            });
            Err(ended_in(&store, e, port))
        }
    }
}

/// How the loop ended.
enum LoopEnd {
    Ran(Result<LoopStats, CaptureError>),
    Cancelled,
    EmergencyStop,
}

async fn cancelled(cancel: &mut watch::Receiver<bool>) {
    loop {
        if *cancel.borrow_and_update() {
            return;
        }
        if cancel.changed().await.is_err() {
            // The sender is gone: nobody can cancel any more.
            std::future::pending::<()>().await;
        }
    }
}

/// Resolves when the (optional) flag turns true; never without one.
async fn raised(flag: &mut Option<watch::Receiver<bool>>) {
    match flag {
        Some(rx) => cancelled(rx).await,
        None => std::future::pending().await,
    }
}

fn interrupted(store: &mut SessionStore, why: &str) -> CaptureError {
    let done = store.manifest().frames.len();
    let total = store.manifest().plan.len();
    let _ = store.note_session(Lifecycle::Interrupted {
        why: why.to_string(),
        frames: done,
    });
    CaptureError::Interrupted {
        done,
        total,
        dir: store.dir().to_path_buf(),
    }
}

/// A best-effort command's outcome as the journal and the log say it (as the operator log
/// does): `ok`, the error's message, or that the rig did not answer in time.
fn outcome_text<T, E: std::fmt::Display>(
    r: &Result<Result<T, E>, tokio::time::error::Elapsed>,
    limit: Duration,
) -> String {
    match r {
        Ok(Ok(_)) => "ok".into(),
        Ok(Err(e)) => e.to_string(),
        Err(_) => format!("no answer within {} s", limit.as_secs_f64()),
    }
}

/// On the way out, best effort (the link may be gone): lamps off and the current motion
/// finished. No STOP: a cancel is not an emergency, and a STOP would latch an estop that only
/// an operator may clear. (The emergency stop is [`capture_with_estop`]'s `estop`, the service's
/// `POST /api/rig/stop`, or the rig's own button.)
async fn make_safe(rig: &Rig, store: &mut SessionStore) {
    let timeout = Duration::from_secs(3);
    let safe_state = |action: &str, result: String| {
        Record::Note(Note::SafeState {
            action: action.to_string(),
            result,
        })
    };
    let Ok(Ok(status)) = tokio::time::timeout(timeout, rig.status()).await else {
        let _ = store
            .journal()
            .record(safe_state("status", "rig not reachable".into()));
        let _ = store.journal().sync();
        return;
    };
    if let Some(h) = status.lamp {
        let r = tokio::time::timeout(timeout, rig.lamp(h, false)).await;
        let _ = store.journal().record(safe_state(
            &format!("lamp {h} off"),
            outcome_text(&r, timeout),
        ));
    }
    let mut motion = "none";
    if status.moving {
        // A move takes seconds at most; the HELLO capabilities bound it.
        let limit = rig.capabilities().map_or(60_000, |c| c.home_timeout_ms());
        let until = Instant::now() + Duration::from_millis(u64::from(limit));
        motion = "still moving";
        while Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(50)).await;
            if matches!(tokio::time::timeout(timeout, rig.status()).await, Ok(Ok(s)) if !s.moving) {
                motion = "finished";
                break;
            }
        }
    }
    let _ = store
        .journal()
        .record(safe_state(SAFE_STATE_MOTION, motion.into()));
    let _ = store.journal().sync();
}

/// Opens the rig `config.rig.port` names (through [`crate::rig::open`], the one place that
/// picks the simulator or a port). A resumed session whose recorded device is gone gets
/// [`CaptureError::PortGone`] (and the `--port NEW` to give).
async fn open_rig(config: &Config, dir: &Path, resume: bool) -> Result<Rig, CaptureError> {
    let port = &config.rig.port;
    if resume && !config.rig.is_simulated() && !Path::new(port).exists() {
        return Err(CaptureError::PortGone {
            port: port.clone(),
            dir: dir.to_path_buf(),
        });
    }
    Ok(crate::rig::open(&config.rig).await?)
}

/// Creates the session: manifest, saved config, mask and range data (and ground truth for the
/// synthetic camera).
fn create_session(
    config: &Config,
    dir: &Path,
    source: &Source,
    lock: SessionLock,
) -> Result<SessionStore, CaptureError> {
    let plan = Plan::from_config(config).map_err(|e| CaptureError::Setup(e.to_string()))?;
    let manifest = match source.synthetic() {
        Some(cam) => {
            let mut m = session_manifest(cam, config, &plan)?;
            m.source = Some("capture".into());
            m.name = format!("capture-{}", m.name);
            m.created = Some(now());
            m
        }
        None => lab_manifest(config, &plan)?,
    };
    let store = SessionStore::create(dir, manifest, lock)?;
    // The session keeps its config, without secrets (it is downloaded, archived, shared).
    let text = toml::to_string_pretty(&config.without_secrets())
        .map_err(|e| CaptureError::Setup(format!("saving the config: {e}")))?;
    store.write_file(CONFIG_FILE, text.as_bytes())?;
    match source.synthetic() {
        Some(cam) => {
            let stats = plan_stats(cam, &plan)?;
            write_truth(cam, &plan, &stats, dir)?;
        }
        None => write_object_files(config, &store)?,
    }
    Ok(store)
}

/// The manifest of a capture with a real camera.
fn lab_manifest(config: &Config, plan: &Plan) -> Result<Manifest, CaptureError> {
    let c = &config.camera;
    let p = c.projection_matrix();
    Ok(Manifest {
        format_version: FORMAT_VERSION,
        name: dir_name(config),
        created: Some(now()),
        source: Some("capture".into()),
        camera: CameraRecord {
            width: c.width,
            height: c.height,
            projection: std::array::from_fn(|r| std::array::from_fn(|k| p[(r, k)])),
            bit_depth: Some(c.bit_depth),
            response: match c.response {
                crate::config::Response::Linear => Response::Linear,
                crate::config::Response::Srgb => Response::Srgb,
            },
            saturation: Some(c.saturation_level),
            exposure_s: Some(c.reference_exposure()),
            exposures_s: recorded_bracket(&c.exposures_s),
            read_noise: Some(c.read_noise),
            shot_noise: Some(c.shot_noise),
        },
        rig: Some(RigRecord::from_geometry(&config.rig.geometry)),
        object: Some(crate::session::format::ObjectRecord::from_config(
            &config.object,
        )),
        calibration: config.calibration(),
        plan: planned(plan),
        mask: "mask.png".into(),
        range: config.object.range.as_ref().map(|_| "range.npy".into()),
        truth: None,
        frames: Vec::new(),
        complete: false,
    })
}

fn dir_name(config: &Config) -> String {
    format!(
        "capture-{}",
        config.rig.port.rsplit('/').next().unwrap_or("rig")
    )
}

/// Copies `[object] mask` and `range` into the session (a whole-image mask when none is given).
fn write_object_files(config: &Config, store: &SessionStore) -> Result<(), CaptureError> {
    let (w, h) = (config.camera.width, config.camera.height);
    let mask = match &config.object.mask {
        Some(path) => {
            let bytes = std::fs::read(path)
                .map_err(|e| CaptureError::Setup(format!("object.mask {}: {e}", path.display())))?;
            let img = image::load_from_memory(&bytes).map_err(|e| {
                CaptureError::Setup(format!(
                    "object.mask {}: does not decode: {e}",
                    path.display()
                ))
            })?;
            if (img.width(), img.height()) != (w, h) {
                return Err(CaptureError::Setup(format!(
                    "object.mask {} is {}x{}, the camera is {w}x{h}",
                    path.display(),
                    img.width(),
                    img.height()
                )));
            }
            bytes
        }
        None => {
            tracing::warn!("no [object] mask configured: the whole image counts as the object");
            let img = image::GrayImage::from_pixel(w, h, image::Luma([255]));
            let mut bytes = Vec::new();
            img.write_to(
                &mut std::io::Cursor::new(&mut bytes),
                image::ImageFormat::Png,
            )
            .map_err(|e| CaptureError::Setup(format!("encoding the mask: {e}")))?;
            bytes
        }
    };
    store.write_file("mask.png", &mask)?;
    if let Some(path) = &config.object.range {
        let array = crate::session::npy::Array::read(path)
            .map_err(|e| CaptureError::Setup(format!("object.range: {e}")))?;
        if array.shape != [h as usize, w as usize] {
            return Err(CaptureError::Setup(format!(
                "object.range {} has shape {:?}, the camera needs [{h}, {w}]",
                path.display(),
                array.shape
            )));
        }
        store.write_file("range.npy", &array.to_bytes())?;
    }
    Ok(())
}

/// Counts of one run's loop.
#[derive(Debug, Default)]
struct LoopStats {
    captured: usize,
    flagged: usize,
    retried: usize,
    commit_ms: f64,
}

/// The state of one capture run.
struct Run<'a> {
    rig: &'a Rig,
    store: &'a mut SessionStore,
    source: &'a mut Source,
    events: &'a mut broadcast::Receiver<RigEvent>,
    /// Wait after a move's DONE before the trigger (HELLO's `settle`).
    settle: Duration,
    /// Set when the driver reconnected since the position started.
    reconnected: bool,
    occlusion: Option<super::occlusion_data::OcclusionData>,
    progress: &'a (dyn Fn(&CaptureProgress) + Sync),
    started: Instant,
}

impl Run<'_> {
    /// Report what the rig is being made to do (frames on disk unchanged).
    fn doing(&self, activity: RigActivity) {
        let m = self.store.manifest();
        (self.progress)(&CaptureProgress {
            done: m.frames.len(),
            total: m.plan.len(),
            index: None,
            height: None,
            angle_deg: None,
            elapsed_s: self.started.elapsed().as_secs_f64(),
            eta_s: None,
            message: activity.to_string(),
            activity,
        });
    }

    async fn session(
        &mut self,
        config: &Config,
        started: Instant,
        total: usize,
        progress: &(dyn Fn(&CaptureProgress) + Sync),
    ) -> Result<LoopStats, CaptureError> {
        let caps = self.rig.capabilities();
        self.settle = Duration::from_millis(caps.map_or(200, |c| u64::from(c.settle_ms)));
        self.store.journal().record(Record::Note(Note::Rig {
            port: config.rig.port.clone(),
            speedup: config.rig.is_simulated().then_some(config.rig.sim.speedup),
            capabilities: caps.as_ref().map(records::capabilities),
        }))?;
        self.ready_rig(&config.rig.port).await?;
        self.occlusion = super::occlusion_data::OcclusionData::load(self.store, config);
        let pending = self.store.pending();
        let mut stats = LoopStats::default();
        let loop_start = Instant::now();
        for (k, position) in pending.iter().enumerate() {
            let mut attempt = 0;
            let record = loop {
                attempt += 1;
                self.reconnected = false;
                match self.position(position, config).await {
                    Ok(record) if !self.reconnected => break record,
                    Ok(_) => {}
                    Err(e) if attempt < POSITION_ATTEMPTS && retryable(&e) => {
                        self.store
                            .journal()
                            .record(Record::Note(Note::PositionRetried {
                                index: position.index,
                                error: e.to_string(),
                            }))?;
                        self.settle_rig(&config.rig.port).await?;
                    }
                    Err(e) => return Err(e),
                }
                if attempt >= POSITION_ATTEMPTS {
                    return Err(CaptureError::Rig(RigError::Disconnected {
                        reason: format!(
                            "plan position {} failed {POSITION_ATTEMPTS} times (the rig kept reconnecting)",
                            position.index
                        ),
                    }));
                }
                stats.retried += 1;
                tracing::warn!(
                    index = position.index,
                    "rig reconnected mid-position; capturing it again"
                );
            };
            let (record, frames) = record;
            let commit = Instant::now();
            let images: Vec<Image<'_>> = frames
                .iter()
                .map(|f| Image {
                    bytes: &f.bytes,
                    extension: f.extension,
                })
                .collect();
            let committed = self.store.commit_bracket(&images, record)?;
            stats.commit_ms += commit.elapsed().as_secs_f64() * 1e3;
            stats.captured += 1;
            if !committed.flags.is_empty() {
                stats.flagged += 1;
            }
            let pace = loop_start.elapsed().as_secs_f64() / (k + 1) as f64;
            progress(&CaptureProgress {
                done: self.store.manifest().frames.len(),
                total,
                index: Some(position.index),
                height: Some(position.height),
                angle_deg: Some(position.angle_deg),
                elapsed_s: started.elapsed().as_secs_f64(),
                eta_s: Some(pace * (pending.len() - k - 1) as f64),
                message: format!(
                    "frame {:04} (height {}, {:+.1} deg)",
                    position.index, position.height, position.angle_deg
                ),
                activity: RigActivity::Still,
            });
        }
        Ok(stats)
    }

    /// Before the first position: the rig answers, is neither stopped nor faulted, and is
    /// homed. A link lost on the way (during the first HOME, say) goes through the driver's
    /// reconnect: the next command waits for it, and the recovery homes the rig.
    async fn ready_rig(&mut self, port: &str) -> Result<(), CaptureError> {
        let mut attempt = 0;
        loop {
            attempt += 1;
            let ready = async {
                let s = self.exchange(RigCommand::Stat, self.rig.status()).await?;
                halted(&s, port)?;
                if !s.homed {
                    self.doing(RigActivity::Homing);
                    self.exchange(RigCommand::Home, self.rig.home()).await?;
                }
                Ok(())
            }
            .await;
            match ready {
                Err(e) if attempt < POSITION_ATTEMPTS && retryable(&e) => {
                    tracing::warn!(error = %e, "the rig is not ready yet; trying again once the link is back");
                    self.store
                        .journal()
                        .record(Record::Note(Note::RigNotReady {
                            error: e.to_string(),
                        }))?;
                }
                other => return other,
            }
        }
    }

    /// After a reconnect or a refused command: wait for the arm to stop, home it if it lost
    /// its position, so that the position can be taken again from a known state. A latched
    /// estop or fault ends the capture: clearing it is an operator's decision.
    async fn settle_rig(&mut self, port: &str) -> Result<(), CaptureError> {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let s = self.exchange(RigCommand::Stat, self.rig.status()).await?;
            halted(&s, port)?;
            if !s.moving {
                if !s.homed {
                    self.doing(RigActivity::Homing);
                    self.exchange(RigCommand::Home, self.rig.home()).await?;
                }
                return Ok(());
            }
            if Instant::now() > deadline {
                return Err(CaptureError::Setup(
                    "the arm did not stop within 60 s".into(),
                ));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// One position: move, lamp on, settle, trigger and frame for each exposure, lamp off.
    async fn position(
        &mut self,
        p: &PlannedPosition,
        config: &Config,
    ) -> Result<(FrameRecord, Vec<crate::camera::Frame>), CaptureError> {
        let started = now();
        self.doing(RigActivity::Moving {
            angle_deg: p.angle_deg,
        });
        self.exchange(
            RigCommand::Move {
                angle_deg: p.angle_deg,
            },
            self.rig.move_to(p.angle_deg),
        )
        .await?;
        let h = p.height as u8;
        // Lit from the moment the command goes out: the rig may light it before it replies.
        self.doing(RigActivity::Lit {
            height: p.height,
            angle_deg: p.angle_deg,
        });
        self.exchange(
            RigCommand::Lamp {
                height: h,
                on: true,
            },
            self.rig.lamp(h, true),
        )
        .await?;
        tokio::time::sleep(self.settle).await;
        // Every exposure in this one settle, lamp lit; the lamp goes off even when one failed.
        let frames = self.bracket(p, &config.camera.exposures_s).await;
        let off = self
            .exchange(
                RigCommand::Lamp {
                    height: h,
                    on: false,
                },
                self.rig.lamp(h, false),
            )
            .await;
        let frames = frames?;
        off?;
        self.drain_events()?;
        let flags = self
            .occlusion
            .as_ref()
            .map(|o| o.flags(&frames[0].bytes, p.light_object, config))
            .unwrap_or_default();
        let exposures = &config.camera.exposures_s;
        Ok((
            FrameRecord {
                index: p.index,
                file: String::new(),
                height: p.height,
                angle_deg: Some(p.angle_deg),
                light_rig: Some(p.light_rig),
                light_object: Some(p.light_object),
                started: Some(started),
                captured: Some(now()),
                exposure_s: Some(config.camera.reference_exposure()),
                sha256: None,
                flags,
                bracket: exposures
                    .iter()
                    .skip(1)
                    .map(|&exposure_s| BracketRecord {
                        exposure_s,
                        file: String::new(),
                        sha256: None,
                    })
                    .collect(),
            },
            frames,
        ))
    }

    /// The frames of every exposure of `exposures` at position `p` (the lamp lit, the arm
    /// settled): one trigger each, or one for a camera that brackets by itself.
    async fn bracket(
        &mut self,
        p: &PlannedPosition,
        exposures: &[f64],
    ) -> Result<Vec<crate::camera::Frame>, CaptureError> {
        let camera_err = |error| CaptureError::Camera {
            index: p.index,
            error,
        };
        let triggers = if self.source.brackets_itself() {
            1
        } else {
            exposures.len()
        };
        let mut frames = Vec::with_capacity(exposures.len());
        for (slot, &seconds) in exposures.iter().enumerate().take(triggers) {
            let count = self
                .exchange(
                    RigCommand::Trig { ms: TRIGGER_MS },
                    self.rig.trigger(TRIGGER_MS),
                )
                .await?;
            let shot = Shot {
                index: p.index,
                height: p.height,
                angle_deg: p.angle_deg,
                trigger_count: count,
                exposure: Exposure { seconds, slot },
            };
            if triggers == 1 {
                frames = self
                    .source
                    .bracket(shot, exposures.len())
                    .await
                    .map_err(camera_err)?;
            } else {
                frames.push(self.source.frame(shot).await.map_err(camera_err)?);
            }
        }
        Ok(frames)
    }

    /// Journals a command, awaits it, journals the reply (or error) and the rig's events.
    async fn exchange<T: Outcome>(
        &mut self,
        command: RigCommand,
        call: impl std::future::Future<Output = Result<T, RigError>>,
    ) -> Result<T, CaptureError> {
        self.store.journal().record(Record::Command(command))?;
        let t = Instant::now();
        let result = call.await;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        self.store
            .journal()
            .record(Record::Reply(records::reply(&command, &result, ms)))?;
        self.drain_events()?;
        Ok(result?)
    }

    fn drain_events(&mut self) -> Result<(), CaptureError> {
        loop {
            match self.events.try_recv() {
                Ok(event) => {
                    if matches!(event, RigEvent::Reconnected { .. }) {
                        self.reconnected = true;
                    }
                    self.store
                        .journal()
                        .record(Record::Event(records::event(&event)))?;
                }
                Err(broadcast::error::TryRecvError::Lagged(n)) => {
                    self.reconnected = true;
                    self.store
                        .journal()
                        .record(Record::Note(Note::EventsLost { count: n }))?;
                }
                Err(_) => return Ok(()),
            }
        }
    }
}

/// [`CaptureError::RigHalted`] when STAT shows a latched estop or fault.
fn halted(s: &firmware_protocol::Status, port: &str) -> Result<(), CaptureError> {
    let state = match (s.estop, s.fault) {
        (true, _) => "is in emergency stop (estop=1)".to_string(),
        (false, Some(f)) => format!("has a latched motor fault {} (code {})", f.name(), f.code()),
        (false, None) => return Ok(()),
    };
    Err(CaptureError::RigHalted {
        state,
        port: port.to_string(),
    })
}

/// Whether the config's camera renders synthetic frames.
pub fn is_synthetic(config: &Config) -> bool {
    config.camera.backend == CameraBackend::Synthetic
}
