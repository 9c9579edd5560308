//! The capture loop: for each pending plan position move, lamp on, settle, trigger, take the
//! frame, lamp off, commit. Every rig exchange and event goes to the session journal; a frame is
//! on disk (fsynced, checksummed, listed) before the next position starts, so a crash at any
//! point leaves a session that `--resume` continues.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use tokio::sync::{broadcast, watch};

use super::records::{self, Outcome};
use super::source::{Shot, Source};
use crate::camera::CameraError;
use crate::config::{CameraBackend, Config};
use crate::rig::driver::{Rig, RigError, RigEvent};
use crate::rig::plan::Plan;
use crate::session::format::{planned, CameraRecord, PlannedPosition, Response, RigRecord};
use crate::session::journal::{Lifecycle, Note, Record, RigCommand};
use crate::session::store::{now, ResumeReport, SessionStore, StoreError};
use crate::session::{FrameRecord, Manifest, FORMAT_VERSION};
use crate::synth::session::{plan_stats, session_manifest, write_truth};
use crate::synth::SynthError;

/// The config a session was captured with, saved beside its manifest.
pub const CONFIG_FILE: &str = "capture.toml";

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
    pub wall_seconds: f64,
    /// Mean time to commit one frame (write, fsync, journal fsync, manifest), ms.
    pub commit_ms_mean: f64,
}

impl std::fmt::Display for CaptureSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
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
        )
    }
}

/// Why a capture stopped early.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Synth(#[from] SynthError),
    /// Not `#[from]`: that would make the error its own source and print it twice.
    #[error("rig: {0}")]
    Rig(RigError),
    #[error("camera, plan position {index}: {error}")]
    Camera { index: usize, error: CameraError },
    #[error(
        "capture interrupted with {done} of {total} frames on disk; the rig is safe; \
         continue with `btfrig capture --resume {}`", dir.display()
    )]
    Interrupted {
        done: usize,
        total: usize,
        dir: PathBuf,
    },
}

impl CaptureError {
    /// A failure that leaves a session worth resuming (everything but setup problems).
    pub fn resumable(&self) -> bool {
        !matches!(self, CaptureError::Setup(_))
    }
}

fn validate(config: &Config) -> Result<(), CaptureError> {
    config
        .validate()
        .map_err(|e| CaptureError::Setup(e.to_string()))
}

/// The config saved in a session directory by [`capture`], if any.
pub fn saved_config(dir: &Path) -> Result<Option<Config>, CaptureError> {
    let path = dir.join(CONFIG_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Config::load(&path)
        .map(Some)
        .map_err(|e| CaptureError::Setup(format!("{}: {e}", path.display())))
}

/// Runs (or with `resume`, continues) the capture of `config`'s plan into `dir` on the rig
/// `config.rig.port` names. `cancel` turning true stops at once with the rig made safe; the
/// session stays resumable.
pub async fn capture(
    config: &Config,
    dir: &Path,
    resume: bool,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    mut cancel: watch::Receiver<bool>,
) -> Result<CaptureSummary, CaptureError> {
    validate(config)?;
    progress(&CaptureProgress {
        done: 0,
        total: 0,
        index: None,
        height: None,
        angle_deg: None,
        elapsed_s: 0.0,
        eta_s: None,
        message: format!("opening the rig on {}", config.rig.port),
    });
    let rig = tokio::select! {
        rig = open_rig(config) => rig?,
        _ = cancelled(&mut cancel) => {
            return Err(CaptureError::Setup("cancelled while opening the rig".into()));
        }
    };
    capture_on(&rig, config, dir, resume, progress, cancel).await
}

/// [`capture`] on a rig that is already open (the HTTP service keeps one; tests reach its
/// simulator to inject faults mid-capture).
pub async fn capture_on(
    rig: &Rig,
    config: &Config,
    dir: &Path,
    resume: bool,
    progress: &(dyn Fn(&CaptureProgress) + Sync),
    mut cancel: watch::Receiver<bool>,
) -> Result<CaptureSummary, CaptureError> {
    let started = Instant::now();
    validate(config)?;
    // The command camera's files land outside the session, in a directory of this process.
    let scratch = std::env::temp_dir().join(format!("btfrig-camera-{}", std::process::id()));
    std::fs::create_dir_all(&scratch)
        .map_err(|e| CaptureError::Setup(format!("{}: {e}", scratch.display())))?;
    let mut source = Source::from_config(config, &scratch)?;
    let (mut store, report) = if resume {
        // `resume` journals what it found (kept, rejected, removed).
        SessionStore::resume(dir)?
    } else {
        (
            create_session(config, dir, &source)?,
            ResumeReport::default(),
        )
    };
    let total = store.manifest().plan.len();
    if let Some(sim) = rig.sim() {
        source.follow_pulses(sim.subscribe_triggers());
    }
    let mut events = rig.subscribe();
    let mut run = Run {
        rig,
        store: &mut store,
        source: &mut source,
        events: &mut events,
        settle: Duration::ZERO,
        reconnected: false,
        occlusion: None,
    };
    let outcome = tokio::select! {
        r = run.session(config, started, total, progress) => Some(r),
        _ = cancelled(&mut cancel) => None,
    };
    drop(run);
    match outcome {
        Some(Ok(stats)) => {
            make_safe(rig, &mut store, false).await;
            let complete = store.finish()?;
            Ok(CaptureSummary {
                dir: dir.to_path_buf(),
                captured: stats.captured,
                frames: store.manifest().frames.len(),
                total,
                kept: report.kept,
                rejected: report.rejected,
                flagged: stats.flagged,
                retried_positions: stats.retried,
                complete,
                wall_seconds: started.elapsed().as_secs_f64(),
                commit_ms_mean: stats.commit_ms / stats.captured.max(1) as f64,
            })
        }
        None => {
            // Cancelled: stop motion and lamps before anything else.
            make_safe(rig, &mut store, true).await;
            Err(interrupted(&mut store, "cancelled"))
        }
        Some(Err(e)) => {
            make_safe(rig, &mut store, false).await;
            let _ = store.note_session(Lifecycle::Failed {
                error: e.to_string(),
            });
            Err(e)
        }
    }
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

/// Lamps off and (when `stop`) motion halted by an emergency stop, best effort: called on the
/// way out, when the link may be gone.
async fn make_safe(rig: &Rig, store: &mut SessionStore, stop: bool) {
    let timeout = Duration::from_secs(3);
    if stop {
        let r = tokio::time::timeout(timeout, rig.stop()).await;
        let _ = store.journal().record(Record::Note(Note::SafeState {
            action: "stop".into(),
            result: format!("{r:?}"),
        }));
    }
    if let Ok(Ok(status)) = tokio::time::timeout(timeout, rig.status()).await {
        if let Some(h) = status.lamp {
            let r = tokio::time::timeout(timeout, rig.lamp(h, false)).await;
            let _ = store.journal().record(Record::Note(Note::SafeState {
                action: format!("lamp {h} off"),
                result: format!("{r:?}"),
            }));
        }
    }
    let _ = store.journal().sync();
}

async fn open_rig(config: &Config) -> Result<Rig, CaptureError> {
    Ok(crate::rig::open(&config.rig).await?)
}

/// Creates the session: manifest, saved config, mask and range data (and ground truth for the
/// synthetic camera).
fn create_session(
    config: &Config,
    dir: &Path,
    source: &Source,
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
    let store = SessionStore::create(dir, manifest)?;
    let text = toml::to_string_pretty(config)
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
            exposure_s: Some(c.exposure_s),
        },
        rig: Some(RigRecord::from_geometry(&config.rig.geometry)),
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
}

impl Run<'_> {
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
        let status = self.exchange(RigCommand::Stat, self.rig.status()).await?;
        if status.estop || status.fault.is_some() {
            self.exchange(RigCommand::Reset, self.rig.reset()).await?;
        }
        if !status.homed || status.estop || status.fault.is_some() {
            self.exchange(RigCommand::Home, self.rig.home()).await?;
        }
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
                        self.settle_rig().await?;
                    }
                    Err(e) => return Err(e),
                }
                if attempt >= POSITION_ATTEMPTS {
                    return Err(CaptureError::Setup(format!(
                        "plan position {} failed {POSITION_ATTEMPTS} times (the rig kept reconnecting)",
                        position.index
                    )));
                }
                stats.retried += 1;
                tracing::warn!(
                    index = position.index,
                    "rig reconnected mid-position; capturing it again"
                );
            };
            let (record, frame) = record;
            let commit = Instant::now();
            let committed = self
                .store
                .commit_frame(&frame.bytes, frame.extension, record)?;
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
            });
        }
        Ok(stats)
    }

    /// After a reconnect or a refused command: wait for the arm to stop, home it if it lost
    /// its position, so that the position can be taken again from a known state.
    async fn settle_rig(&mut self) -> Result<(), CaptureError> {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let s = self.exchange(RigCommand::Stat, self.rig.status()).await?;
            if s.estop || s.fault.is_some() {
                self.exchange(RigCommand::Reset, self.rig.reset()).await?;
                continue;
            }
            if !s.moving {
                if !s.homed {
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

    /// One position: move, lamp on, settle, trigger, frame, lamp off.
    async fn position(
        &mut self,
        p: &PlannedPosition,
        config: &Config,
    ) -> Result<(FrameRecord, crate::camera::Frame), CaptureError> {
        let started = now();
        self.exchange(
            RigCommand::Move {
                angle_deg: p.angle_deg,
            },
            self.rig.move_to(p.angle_deg),
        )
        .await?;
        let h = p.height as u8;
        self.exchange(
            RigCommand::Lamp {
                height: h,
                on: true,
            },
            self.rig.lamp(h, true),
        )
        .await?;
        tokio::time::sleep(self.settle).await;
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
        };
        let frame = self.source.frame(shot).await;
        // Lamp off even when the camera failed.
        let off = self
            .exchange(
                RigCommand::Lamp {
                    height: h,
                    on: false,
                },
                self.rig.lamp(h, false),
            )
            .await;
        let frame = frame.map_err(|error| CaptureError::Camera {
            index: p.index,
            error,
        })?;
        off?;
        self.drain_events()?;
        let flags = self
            .occlusion
            .as_ref()
            .map(|o| o.flags(&frame.bytes, p.light_object, config))
            .unwrap_or_default();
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
                exposure_s: Some(config.camera.exposure_s),
                sha256: None,
                flags,
            },
            frame,
        ))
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

impl From<RigError> for CaptureError {
    fn from(e: RigError) -> Self {
        CaptureError::Rig(e)
    }
}

impl From<std::io::Error> for CaptureError {
    fn from(e: std::io::Error) -> Self {
        CaptureError::Store(StoreError::Io {
            path: PathBuf::from(crate::session::journal::JOURNAL),
            source: e,
        })
    }
}

/// Errors after which capturing the same position again may work.
fn retryable(e: &CaptureError) -> bool {
    match e {
        CaptureError::Rig(RigError::Disconnected { .. } | RigError::Timeout { .. }) => true,
        // A command that raced a recovery's homing.
        CaptureError::Rig(RigError::Device { name, .. }) => {
            matches!(*name, "BUSY" | "NOT_HOMED")
        }
        _ => false,
    }
}

/// Whether the config's camera renders synthetic frames.
pub fn is_synthetic(config: &Config) -> bool {
    config.camera.backend == CameraBackend::Synthetic
}
