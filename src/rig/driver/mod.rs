//! The daemon's rig driver: a cloneable async [`Rig`] handle over a [`transport`] link (any
//! [`Connect`]: a serial port, or the in-memory cable to the simulator), speaking protocol 2
//! (CRC-16) or 1 as agreed at HELLO, as PROTOCOL.md prescribes for a host.
//!
//! One actor task owns the port. It keeps at most one command in flight (stop-and-wait), resends
//! the same line on a reply timeout, an unverifiable reply or `0 ERR 1 CHECKSUM` (at most
//! `max_resends` times, then the link counts as lost), lets [`Rig::stop`] jump the queue (sent at
//! once, also while a command waits for its reply or a motion runs), broadcasts device events,
//! and after a lost link reopens the port with back-off, says HELLO, switches a lit lamp off,
//! waits for motion to end, homes again and broadcasts [`RigEvent::Reconnected`] so a capture can
//! redo its current position. Motion completion is awaited by the caller's task with a timeout
//! computed from the HELLO capabilities.
//!
//! [`transport`]: crate::rig::transport

mod actor;
mod error;
mod port;

use std::any::Any;
use std::sync::Arc;
use std::time::Duration;

use firmware_protocol::{Capabilities, Command, Event, Millideg, OkBody, Status};
use tokio::sync::{broadcast, oneshot};

use crate::config::RigConfig;
use crate::rig::transport::Connect;

pub use error::RigError;
use port::Port;

/// What the driver broadcasts.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RigEvent {
    /// A verified device event.
    Device(Event),
    /// An event line was lost (unverifiable line or a gap in event seqs): ask STAT.
    EventLost,
    /// The link went away; reconnecting.
    Disconnected(String),
    /// Reconnected, handshaken and (when the rig allowed it) homed again.
    Reconnected {
        /// Whether the HOME after reconnecting completed.
        homed: bool,
    },
    /// An emergency stop was acknowledged.
    Stopped,
}

/// Link statistics since open.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RigStats {
    /// Lines written (resends included).
    pub lines_sent: u64,
    /// Device lines received (any verdict).
    pub lines_received: u64,
    /// Lines resent (timeouts, unverifiable replies, device CHECKSUM errors).
    pub resends: u64,
    /// Reply timeouts.
    pub timeouts: u64,
    /// Unverifiable device lines plus `0 ERR 1 CHECKSUM` answers.
    pub checksum_errors: u64,
    /// Replies for no command in flight (late duplicates after resends).
    pub stale_replies: u64,
    /// Verified events.
    pub events: u64,
    /// Events detected as lost.
    pub events_lost: u64,
    /// Completed reconnects.
    pub reconnects: u64,
}

/// Driver timing and retry policy.
#[derive(Debug, Clone, PartialEq)]
pub struct RigOptions {
    /// Serial baud.
    pub baud: u32,
    /// Reply timeout before a resend (TRIG adds its pulse length).
    pub reply_timeout: Duration,
    /// Resends of one line before the link counts as lost.
    pub max_resends: u32,
    /// First reconnect back-off (doubles per attempt).
    pub backoff_min: Duration,
    /// Largest reconnect back-off.
    pub backoff_max: Duration,
    /// Give up reconnecting after this long; the driver then fails every command.
    pub reconnect_for: Duration,
    /// The newest protocol version to ask for at HELLO (falls back to what the device speaks,
    /// down to protocol 1).
    pub protocol: u16,
}

impl Default for RigOptions {
    fn default() -> Self {
        RigOptions {
            baud: 115_200,
            reply_timeout: Duration::from_millis(u64::from(
                firmware_protocol::HOST_REPLY_TIMEOUT_MS,
            )),
            max_resends: firmware_protocol::HOST_MAX_RESENDS,
            backoff_min: Duration::from_millis(20),
            backoff_max: Duration::from_millis(1000),
            reconnect_for: Duration::from_secs(30),
            protocol: firmware_protocol::PROTO_VERSION,
        }
    }
}

impl RigOptions {
    /// From `[rig]`.
    pub fn from_config(c: &RigConfig) -> Self {
        RigOptions {
            baud: c.baud,
            reply_timeout: Duration::from_millis(c.reply_timeout_ms),
            max_resends: c.retries,
            reconnect_for: Duration::from_secs_f64(c.reconnect_s),
            ..Self::default()
        }
    }
}

/// Closes the actor when the last handle goes.
struct Guard {
    _shutdown: oneshot::Sender<()>,
    /// Whatever must live as long as the rig (an in-process simulator); see [`Rig::attached`].
    attached: Option<Box<dyn Any + Send + Sync>>,
}

/// A cloneable async handle to the rig.
#[derive(Clone)]
pub struct Rig {
    port: Port,
    guard: Arc<Guard>,
}

impl std::fmt::Debug for Rig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rig").finish_non_exhaustive()
    }
}

impl Rig {
    /// Opens a link with `connector`, starts the driver and says HELLO (negotiating the
    /// protocol; refusing a device that speaks none of ours).
    pub async fn open(connector: impl Connect, options: RigOptions) -> Result<Rig, RigError> {
        Self::open_with(Arc::new(connector), options, None).await
    }

    /// [`Rig::open`], keeping `attached` alive as long as the rig (see [`Rig::attached`]).
    pub async fn open_with(
        connector: Arc<dyn Connect>,
        options: RigOptions,
        attached: Option<Box<dyn Any + Send + Sync>>,
    ) -> Result<Rig, RigError> {
        let link = connector
            .open()
            .await
            .map_err(|e| RigError::Open(e.to_string()))?;
        let (shutdown_tx, shutdown_rx) = oneshot::channel();
        let port = actor::spawn(connector, options.clone(), link, shutdown_rx);
        let rig = Rig {
            port,
            guard: Arc::new(Guard {
                _shutdown: shutdown_tx,
                attached,
            }),
        };
        rig.port.negotiate(options.protocol).await?;
        Ok(rig)
    }

    /// What was attached at open, if it is a `T` (the simulator behind `rig::open_sim`).
    pub fn attached<T: Any>(&self) -> Option<&T> {
        self.guard.attached.as_ref()?.downcast_ref::<T>()
    }

    /// Device events and link news. Subscribe before sending the command you wait on.
    pub fn subscribe(&self) -> broadcast::Receiver<RigEvent> {
        self.port.events.subscribe()
    }

    /// Link statistics so far.
    pub fn stats(&self) -> RigStats {
        self.port.lock().stats
    }

    /// The capabilities of the last HELLO.
    pub fn capabilities(&self) -> Option<Capabilities> {
        self.port.lock().caps
    }

    /// HELLO again with the protocol agreed at open; refuses a device that changed version.
    pub async fn hello(&self) -> Result<Capabilities, RigError> {
        self.port.hello().await
    }

    /// HOME and wait for `DONE HOME`.
    pub async fn home(&self) -> Result<(), RigError> {
        self.port.home().await
    }

    /// MOVE to `deg` and wait for `DONE MOVE`; returns where the rig ended.
    pub async fn move_to(&self, deg: f64) -> Result<Millideg, RigError> {
        self.port.move_to(deg).await
    }

    /// LAMP h ON|OFF; ON waits for `LAMP_READY` (warm-up).
    pub async fn lamp(&self, height: u8, on: bool) -> Result<(), RigError> {
        self.port.lamp(height, on).await
    }

    /// TRIG for `ms`; returns the pulse count since power-on.
    pub async fn trigger(&self, ms: u16) -> Result<u32, RigError> {
        self.port.trigger(ms).await
    }

    /// STAT.
    pub async fn status(&self) -> Result<Status, RigError> {
        self.port.status().await
    }

    /// Emergency STOP: sent at once, ahead of any queued command and while one is in flight.
    pub async fn stop(&self) -> Result<(), RigError> {
        self.port.stop().await
    }

    /// RESET: clears estop, faults and failed lamps; the rig must be homed again.
    pub async fn reset(&self) -> Result<(), RigError> {
        self.port.request(Command::Reset).await.map(|_| ())
    }

    /// One command, its reply (for tools like `rig bench`).
    pub async fn request(&self, command: Command) -> Result<OkBody, RigError> {
        self.port.request(command).await
    }
}
