//! `btfrig serve`: the HTTP scan service. A persistent queue of scans (SQLite in the state
//! directory), a capture worker that runs one scan at a time on the rig, a fit worker beside it,
//! progress as server-sent events, results to download, and a dashboard page.
//!
//! Layout: `model` (records and DTOs), `store` (SQLite), `pipeline` (the capture/fit seam),
//! `worker` (scheduling, crash recovery), `api` (routes), `events` (SSE), `auth`, `access` (the
//! access log), `json` (strict bodies), `files` (safe paths), `tar` (session archives),
//! `client` (the `btfrig scan` HTTP client).
//!
//! Architecture Invariant: only `server` knows HTTP and JSON DTOs; it runs captures and fits only
//! through [`pipeline::Pipeline`], never the rig or the estimator directly.

pub mod acceptance;
pub mod access;
pub mod api;
pub mod auth;
pub mod calibration;
pub mod client;
pub mod error;
pub mod events;
pub mod files;
pub mod json;
pub mod model;
pub mod pipeline;
pub mod plausibility;
pub mod store;
pub mod tar;
pub mod worker;

use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;
use tokio::net::TcpListener;
use tokio::sync::{broadcast, mpsc, watch, Notify};

use crate::config::{CalibrationConfig, Config};
use auth::TokenCheck;
use events::Event;
use pipeline::Pipeline;
use store::{Store, StoreError};

/// Why the service could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The state directory could not be made.
    #[error("state directory {}: {source}", path.display())]
    StateDir {
        /// The directory.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The queue database failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Serving failed.
    #[error("http server: {0}")]
    Serve(std::io::Error),
}

/// What [`serve`] needs besides its listener.
pub struct ServeOptions {
    /// The daemon's configuration (each scan's plan overrides `[plan]`).
    pub config: Config,
    /// Where the queue database, sessions and results live.
    pub state_dir: PathBuf,
    /// The API token (resolve it with [`auth::resolve_token`]).
    pub token: String,
    /// What runs captures and fits.
    pub pipeline: Arc<dyn Pipeline>,
}

/// Why a running capture is being stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    /// A client cancelled the scan.
    Cancel,
    /// The emergency stop.
    EmergencyStop,
    /// The daemon is shutting down (the scan resumes on the next start).
    Shutdown,
}

impl StopReason {
    /// The name in logs.
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Cancel => "cancel",
            StopReason::EmergencyStop => "emergency stop",
            StopReason::Shutdown => "shutdown",
        }
    }
}

/// The capture on the rig right now.
pub struct Running {
    /// Its scan.
    pub id: String,
    /// Raising it stops the capture.
    pub cancel: watch::Sender<bool>,
    /// Why it was raised.
    pub reason: Option<StopReason>,
}

/// The rig as the service sees it (`GET /api/rig`, rig events).
#[derive(Debug, Clone, Default, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RigStatus {
    /// `idle`, `capturing` or `stopped` (emergency stop latched).
    pub state: String,
    /// What the capture has the rig doing: `idle` (no capture: no lamp lit, the arm still, as
    /// the last capture left it), `opening`, `homing`, `moving`, `lit` or `still`.
    pub doing: String,
    /// The lamp lit now, if any (as commanded).
    pub lamp_lit: Option<usize>,
    /// Whether the arm is moving now (as commanded).
    pub moving: bool,
    /// Emergency stop latched: no capture starts until `POST /api/rig/reset`.
    pub estop: bool,
    /// The scan on the rig.
    pub scan: Option<String>,
    /// The scan the rig captured for last (its frames are the latest).
    pub last_scan: Option<String>,
    /// Last frame captured (plan index).
    pub frame: Option<usize>,
    /// Lamp height of the last position captured.
    pub height: Option<usize>,
    /// Where the arm stands or is moving to (the last position's angle when idle).
    pub angle_deg: Option<f64>,
    /// When this changed.
    pub updated: String,
    /// Which capture and fit are wired.
    #[schema(value_type = Object)]
    pub pipeline: serde_json::Value,
}

/// Shared state of the handlers and workers.
pub struct Ctx {
    /// The daemon's configuration.
    pub config: Config,
    /// The state directory.
    pub state_dir: PathBuf,
    /// The queue.
    pub store: Store,
    /// Capture and fit.
    pub pipeline: Arc<dyn Pipeline>,
    /// Live events for SSE clients.
    pub events: broadcast::Sender<Event>,
    /// The token's digest.
    pub token: TokenCheck,
    /// Reads need no token (`[server] public_read`, by default only on loopback).
    pub public_read: bool,
    /// Wakes the capture worker (new scan, reset).
    pub wake: Notify,
    /// The capture in progress.
    pub running: Mutex<Option<Running>>,
    /// The fit in progress: its scan and its cancel handle.
    pub fitting: Mutex<Option<(String, crate::fit::Cancel)>>,
    /// The rig's state.
    pub rig: Mutex<RigStatus>,
    /// Becomes `true` on shutdown.
    pub shutdown: watch::Receiver<bool>,
    /// Scans whose capture is done, for the fit worker.
    pub fit_tx: mpsc::UnboundedSender<String>,
}

/// Meta key of the persisted emergency-stop latch.
pub const ESTOP_KEY: &str = "estop";

impl Ctx {
    /// `<state>/scans/<id>` (the id is validated by the caller).
    pub fn scan_dir(&self, id: &str) -> PathBuf {
        self.state_dir.join("scans").join(id)
    }

    /// The scan's session directory.
    pub fn session_dir(&self, id: &str) -> PathBuf {
        self.scan_dir(id).join("session")
    }

    /// The scan's fit output directory.
    pub fn fit_dir(&self, id: &str) -> PathBuf {
        self.scan_dir(id).join("fit")
    }

    /// The fit's images (`fit::images` writes them into `images/` of the fit directory).
    pub fn images_dir(&self, id: &str) -> PathBuf {
        self.fit_dir(id).join("images")
    }

    /// The held-out comparisons (`fit --holdout`: `holdout/frame-NNN.png` of the fit directory).
    pub fn holdout_dir(&self, id: &str) -> PathBuf {
        self.fit_dir(id).join("holdout")
    }

    /// The directories whose images `GET /api/scans/{id}/images` lists and serves, in the
    /// order a name is looked up.
    pub fn image_dirs(&self, id: &str) -> [PathBuf; 2] {
        [self.images_dir(id), self.holdout_dir(id)]
    }

    /// Send an event to SSE clients (none listening is fine).
    pub fn publish(&self, event: Event) {
        let _ = self.events.send(event);
    }

    /// Change the rig status and publish it.
    pub fn update_rig(&self, f: impl FnOnce(&mut RigStatus)) -> RigStatus {
        let status = {
            let mut rig = self.rig.lock().unwrap_or_else(|p| p.into_inner());
            f(&mut rig);
            rig.updated = model::now_rfc3339();
            rig.clone()
        };
        self.publish(Event::Rig(Box::new(status.clone())));
        status
    }

    /// The calibration in force: the latest of the history ([`calibration`]), else the
    /// config's; with the session that produced it.
    pub fn calibration_in_force(
        &self,
    ) -> Result<(CalibrationConfig, Option<String>), calibration::CalibrationLoopError> {
        let (cal, row) = calibration::in_force(&self.store, &self.config.calibration)?;
        Ok((cal, row.map(|r| r.session)))
    }
}

/// Run the service on `listener` until `shutdown` resolves; then stop the capture (the rig is
/// made safe by the capture's cancel path), leave the queue consistent and return.
pub async fn serve(
    listener: TcpListener,
    options: ServeOptions,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let state_dir = options.state_dir.clone();
    for dir in [state_dir.clone(), state_dir.join("scans")] {
        std::fs::create_dir_all(&dir).map_err(|source| ServerError::StateDir {
            path: dir.clone(),
            source,
        })?;
    }
    let local = listener.local_addr().map_err(ServerError::Serve)?;
    let public_read = options.config.server.reads_are_public(local.ip());
    if !public_read {
        tracing::info!("reads need the API token (server.public_read is off)");
    }
    let store = Store::open(&state_dir.join("queue.sqlite3"))?;
    let estop = store.meta(ESTOP_KEY)?.as_deref() == Some("1");
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (fit_tx, fit_rx) = mpsc::unbounded_channel();
    let (events, _) = broadcast::channel(1024);
    let rig = RigStatus {
        state: if estop { "stopped" } else { "idle" }.into(),
        doing: "idle".into(),
        estop,
        updated: model::now_rfc3339(),
        pipeline: options.pipeline.describe(),
        ..RigStatus::default()
    };
    let ctx = Arc::new(Ctx {
        config: options.config,
        state_dir,
        store,
        pipeline: options.pipeline,
        events,
        token: TokenCheck::new(&options.token),
        public_read,
        wake: Notify::new(),
        running: Mutex::new(None),
        fitting: Mutex::new(None),
        rig: Mutex::new(rig),
        shutdown: shutdown_rx,
        fit_tx,
    });
    worker::recover(&ctx)?;
    let capture = tokio::spawn(worker::capture_loop(ctx.clone()));
    let fit = tokio::spawn(worker::fit_loop(ctx.clone(), fit_rx));
    let app = api::app(ctx.clone());
    // The client's address reaches the handlers: every emergency stop is logged with it.
    let app = app.into_make_service_with_connect_info::<std::net::SocketAddr>();
    let result = axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown.await;
            tracing::info!("shutting down: stopping the capture, closing event streams");
            let _ = shutdown_tx.send(true);
        })
        .await
        .map_err(ServerError::Serve);
    tracing::debug!("http server closed");
    // The capture worker stops its capture and records the scan as queued (resumable).
    if tokio::time::timeout(Duration::from_secs(15), capture)
        .await
        .is_err()
    {
        tracing::warn!("capture worker did not stop within 15 s");
    }
    // A fit in progress cannot be interrupted; its scan stays `fitting` and is refitted on the
    // next start.
    let _ = tokio::time::timeout(Duration::from_secs(1), fit).await;
    tracing::info!("scan service stopped; queue consistent");
    result
}

/// Listen backlog: bursts of new connections (hundreds of pollers) must queue, not be dropped
/// into the client's 1 s SYN retransmit.
pub const LISTEN_BACKLOG: u32 = 4096;

/// Bind a listener with [`LISTEN_BACKLOG`] (the kernel caps it at `net.core.somaxconn`).
pub fn bind(addr: std::net::SocketAddr) -> std::io::Result<TcpListener> {
    let socket = if addr.is_ipv4() {
        tokio::net::TcpSocket::new_v4()?
    } else {
        tokio::net::TcpSocket::new_v6()?
    };
    socket.set_reuseaddr(true)?;
    socket.bind(addr)?;
    socket.listen(LISTEN_BACKLOG)
}

/// Whether `path` is inside `root` after resolving symlinks.
pub fn is_within(root: &Path, path: &Path) -> bool {
    match (root.canonicalize(), path.canonicalize()) {
        (Ok(root), Ok(path)) => path.starts_with(root),
        _ => false,
    }
}
