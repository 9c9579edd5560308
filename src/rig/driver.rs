//! The daemon's rig driver: a cloneable async [`Rig`] handle over the serial [`transport`],
//! speaking protocol 1 as PROTOCOL.md prescribes for a host.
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

use std::sync::{Arc, Mutex};
use std::time::Duration;

use firmware_protocol::{
    Capabilities, Command, DecodeError, DeviceLine, ErrorCode, Event, EventKind, FaultCode, Frame,
    LineAccumulator, Millideg, Motion, OkBody, Reply, Request, Side, Status, MAX_DEVICE_LINE,
    PROTO_VERSION,
};
use thiserror::Error;
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio::time::Instant;

use crate::config::RigConfig;
use crate::rig::sim::{SimError, SimHandle, SimOptions, Simulator};
use crate::rig::transport::{Connector, Link, LinkEvent};

/// Everything that can go wrong talking to the rig.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RigError {
    /// No verified reply after the first send and all resends; the link was then declared lost.
    #[error("no reply to {cmd} (seq {seq}) after {attempts} attempts; rig link lost")]
    Timeout {
        /// The verb.
        cmd: &'static str,
        /// Its seq.
        seq: u16,
        /// Sends including resends.
        attempts: u32,
    },
    /// The firmware refused the command.
    #[error("rig refused {cmd}: error {code} {name}{}", detail.as_ref().map(|d| format!(" ({d})")).unwrap_or_default())]
    Device {
        /// The verb.
        cmd: &'static str,
        /// Protocol error code.
        code: u8,
        /// Its name.
        name: &'static str,
        /// The detail token (a field name, `proto=N`).
        detail: Option<String>,
    },
    /// The firmware speaks another protocol version.
    #[error("rig firmware speaks protocol {device}, this btfrig speaks protocol {host}; update the firmware or btfrig")]
    Version {
        /// Ours.
        host: u16,
        /// The device's.
        device: u16,
    },
    /// The link went away (the command may or may not have been acted on).
    #[error("rig link lost: {reason}")]
    Disconnected {
        /// What happened.
        reason: String,
    },
    /// A motor fault stopped the motion (`FAULT` event or `fault=` in STAT).
    #[error("rig motor fault {name} (code {code}) during {what}")]
    Fault {
        /// Fault code.
        code: u8,
        /// Fault name.
        name: &'static str,
        /// The motion.
        what: &'static str,
    },
    /// An end-of-travel switch stopped the motion; the rig must be homed again.
    #[error("rig hit its {side} end switch at {angle} deg during {what}; home again")]
    Limit {
        /// `min` or `max`.
        side: &'static str,
        /// Where it stopped.
        angle: Millideg,
        /// The motion.
        what: &'static str,
    },
    /// A lamp failed (`LAMP_FAIL`).
    #[error("rig lamp {height} failed")]
    LampFailed {
        /// Lamp index.
        height: u8,
    },
    /// A motion or warm-up did not complete in time (a motion is then stopped with STOP).
    #[error("{what} did not complete within {ms} ms ({state})")]
    NotCompleted {
        /// What was awaited.
        what: &'static str,
        /// The timeout.
        ms: u32,
        /// What STAT said then.
        state: String,
    },
    /// An emergency stop ended the wait.
    #[error("emergency stop during {what}")]
    Stopped {
        /// What was interrupted.
        what: &'static str,
    },
    /// The port could not be opened.
    #[error("{0}")]
    Open(String),
    /// A caller's value cannot be sent (NaN angle, lamp 6, TRIG 0).
    #[error("bad {field} for the rig: {problem}")]
    Argument {
        /// The field.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The device sent a verified line that makes no sense here.
    #[error("rig protocol violation on {cmd}: {detail}")]
    Protocol {
        /// The verb in flight.
        cmd: &'static str,
        /// The line and what is wrong with it.
        detail: String,
    },
    /// The simulator could not start.
    #[error("simulated rig: {0}")]
    Sim(String),
    /// The driver has shut down (all handles dropped, or it gave up reconnecting).
    #[error("rig driver has shut down")]
    Closed,
}

impl From<SimError> for RigError {
    fn from(e: SimError) -> Self {
        RigError::Sim(e.to_string())
    }
}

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
            ..Self::default()
        }
    }
}

/// A queued command.
struct Job {
    command: Command,
    done: oneshot::Sender<Result<OkBody, RigError>>,
}

/// State shared by handles and the actor.
#[derive(Default)]
struct Shared {
    stats: RigStats,
    caps: Option<Capabilities>,
    /// Last known reported angle (for motion timeouts).
    angle: Option<Millideg>,
}

/// Closes the actor when the last handle goes.
struct Guard {
    _shutdown: oneshot::Sender<()>,
    /// Keeps an in-process simulator alive as long as the rig.
    sim: Option<Simulator>,
}

/// The internal command path (user or recovery) plus what waiting needs.
#[derive(Clone)]
struct Port {
    jobs: mpsc::Sender<Job>,
    stops: mpsc::Sender<oneshot::Sender<Result<(), RigError>>>,
    events: broadcast::Sender<RigEvent>,
    shared: Arc<Mutex<Shared>>,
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
    /// Opens the port, starts the driver and says HELLO (refusing another protocol version).
    pub async fn open(connector: Connector, options: RigOptions) -> Result<Rig, RigError> {
        Self::open_inner(connector, options, None).await
    }

    /// Starts the simulated firmware in-process on a real pty and connects to it through the
    /// serial port, exactly like a real rig (`--port sim`).
    pub async fn open_sim(sim: SimOptions, options: RigOptions) -> Result<Rig, RigError> {
        let sim = tokio::task::spawn_blocking(move || Simulator::start(sim))
            .await
            .map_err(|e| RigError::Sim(e.to_string()))??;
        let connector = Connector::new(sim.path(), options.baud);
        Self::open_inner(connector, options, Some(sim)).await
    }

    async fn open_inner(
        connector: Connector,
        options: RigOptions,
        sim: Option<Simulator>,
    ) -> Result<Rig, RigError> {
        let c = connector.clone();
        let link = tokio::task::spawn_blocking(move || c.open())
            .await
            .map_err(|e| RigError::Open(e.to_string()))?
            .map_err(|e| RigError::Open(e.to_string()))?;
        let (jobs_tx, jobs_rx) = mpsc::channel(16);
        let (internal_tx, internal_rx) = mpsc::channel(16);
        let (stops_tx, stops_rx) = mpsc::channel(16);
        let (recovered_tx, recovered_rx) = mpsc::channel(4);
        let (shutdown_tx, shutdown_rx) = oneshot::channel();
        let (events, _) = broadcast::channel(256);
        let shared = Arc::new(Mutex::new(Shared::default()));
        let internal = Port {
            jobs: internal_tx,
            stops: stops_tx.clone(),
            events: events.clone(),
            shared: shared.clone(),
        };
        let actor = Actor {
            connector,
            options,
            link: Some(link),
            acc: LineAccumulator::new(),
            seq: 0,
            inflight: None,
            stops: Vec::new(),
            jobs: jobs_rx,
            internal: internal_rx,
            stop_rx: stops_rx,
            recovered_tx,
            recovered_rx,
            internal_port: internal,
            events: events.clone(),
            shared: shared.clone(),
            ready: true,
            last_evseq: None,
            down: None,
            dead: None,
            recovery: None,
        };
        tokio::spawn(actor.run(shutdown_rx));
        let rig = Rig {
            port: Port {
                jobs: jobs_tx,
                stops: stops_tx,
                events,
                shared,
            },
            guard: Arc::new(Guard {
                _shutdown: shutdown_tx,
                sim,
            }),
        };
        rig.hello().await?;
        Ok(rig)
    }

    /// The in-process simulator behind `--port sim`, if any.
    pub fn sim(&self) -> Option<SimHandle> {
        self.guard.sim.as_ref().map(Simulator::handle)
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

    /// HELLO: handshake; refuses a device of another protocol version.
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

fn device_error(cmd: &'static str, e: &firmware_protocol::ErrorReply) -> RigError {
    if e.code == ErrorCode::Version {
        return RigError::Version {
            host: PROTO_VERSION,
            device: e.device_proto().unwrap_or(0),
        };
    }
    RigError::Device {
        cmd,
        code: e.code.code(),
        name: e.code.name(),
        detail: e.detail.as_ref().map(|d| d.as_str().to_string()),
    }
}

fn fault_error(fault: FaultCode, what: &'static str) -> RigError {
    RigError::Fault {
        code: fault.code(),
        name: fault.name(),
        what,
    }
}

fn side_name(side: Side) -> &'static str {
    match side {
        Side::Min => "min",
        Side::Max => "max",
    }
}

fn describe(s: &Status) -> String {
    format!(
        "angle={} homed={} moving={} lamp={} ready={} estop={} fault={}",
        s.angle,
        u8::from(s.homed),
        u8::from(s.moving),
        s.lamp.map_or("-".to_string(), |h| h.to_string()),
        u8::from(s.ready),
        u8::from(s.estop),
        s.fault.map_or(0, FaultCode::code)
    )
}

impl Port {
    fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    async fn request(&self, command: Command) -> Result<OkBody, RigError> {
        let (done, rx) = oneshot::channel();
        self.jobs
            .send(Job { command, done })
            .await
            .map_err(|_| RigError::Closed)?;
        rx.await.map_err(|_| RigError::Closed)?
    }

    async fn hello(&self) -> Result<Capabilities, RigError> {
        match self
            .request(Command::Hello {
                proto: PROTO_VERSION,
            })
            .await?
        {
            OkBody::Hello(caps) if caps.proto == PROTO_VERSION => {
                self.lock().caps = Some(caps);
                Ok(caps)
            }
            OkBody::Hello(caps) => Err(RigError::Version {
                host: PROTO_VERSION,
                device: caps.proto,
            }),
            other => Err(RigError::Protocol {
                cmd: "HELLO",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    async fn status(&self) -> Result<Status, RigError> {
        match self.request(Command::Status).await? {
            OkBody::Status(s) => {
                if s.homed {
                    self.lock().angle = Some(s.angle);
                }
                Ok(s)
            }
            other => Err(RigError::Protocol {
                cmd: "STAT",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    async fn stop(&self) -> Result<(), RigError> {
        let (done, rx) = oneshot::channel();
        self.stops.send(done).await.map_err(|_| RigError::Closed)?;
        rx.await.map_err(|_| RigError::Closed)?
    }

    async fn trigger(&self, ms: u16) -> Result<u32, RigError> {
        if ms == 0 || ms > firmware_protocol::TRIGGER_MS_MAX {
            return Err(RigError::Argument {
                field: "ms",
                problem: format!("{ms} is not in 1..=1000"),
            });
        }
        match self.request(Command::Trigger { ms }).await? {
            OkBody::Trigger { count } => Ok(count),
            other => Err(RigError::Protocol {
                cmd: "TRIG",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    fn caps(&self) -> Option<Capabilities> {
        self.lock().caps
    }

    async fn home(&self) -> Result<(), RigError> {
        let rx = self.events.subscribe();
        self.request(Command::Home).await?;
        let ms = self.caps().map_or(60_000, |c| c.home_timeout_ms());
        self.wait_motion(rx, Motion::Home, Millideg::ZERO, ms)
            .await
            .map(|_| ())
    }

    async fn move_to(&self, deg: f64) -> Result<Millideg, RigError> {
        let angle = Millideg::from_degrees_f64(deg).ok_or_else(|| RigError::Argument {
            field: "angle",
            problem: format!("{deg} is not a finite angle in range"),
        })?;
        let from = self.lock().angle;
        let ms = match (self.caps(), from) {
            (Some(c), Some(from)) => c.move_timeout_ms(from, angle),
            (Some(c), None) => c.home_timeout_ms(),
            (None, _) => 60_000,
        };
        let rx = self.events.subscribe();
        self.request(Command::Move { angle }).await?;
        self.wait_motion(rx, Motion::Move, angle, ms).await
    }

    /// Waits for the motion's DONE; on a lost event, a lag or the timeout it asks STAT.
    async fn wait_motion(
        &self,
        mut rx: broadcast::Receiver<RigEvent>,
        motion: Motion,
        target: Millideg,
        ms: u32,
    ) -> Result<Millideg, RigError> {
        let what = match motion {
            Motion::Home => "HOME",
            Motion::Move => "MOVE",
        };
        let res = self.caps().map_or(10, |c| c.res_mdeg.max(1));
        let deadline = Instant::now() + Duration::from_millis(u64::from(ms));
        loop {
            let check = match tokio::time::timeout_at(deadline, rx.recv()).await {
                Err(_) => {
                    let s = self.status().await?;
                    if let Some(r) = self.settled(&s, target, res, what) {
                        return r;
                    }
                    tracing::warn!(what, ms, "motion did not complete in time; stopping the rig");
                    let _ = self.stop().await;
                    return Err(RigError::NotCompleted {
                        what,
                        ms,
                        state: describe(&s),
                    });
                }
                Ok(Ok(RigEvent::Device(ev))) => match ev.kind {
                    EventKind::Done { motion: m, angle } if m == motion => {
                        self.lock().angle = Some(angle);
                        return Ok(angle);
                    }
                    EventKind::Limit { side, angle } => {
                        return Err(RigError::Limit {
                            side: side_name(side),
                            angle,
                            what,
                        })
                    }
                    EventKind::Fault { fault } => return Err(fault_error(fault, what)),
                    _ => false,
                },
                Ok(Ok(RigEvent::Stopped)) => return Err(RigError::Stopped { what }),
                Ok(Ok(RigEvent::Disconnected(reason))) => {
                    return Err(RigError::Disconnected { reason })
                }
                Ok(Ok(RigEvent::EventLost)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => {
                    true
                }
                Ok(Ok(RigEvent::Reconnected { .. })) => false,
                Ok(Err(broadcast::error::RecvError::Closed)) => return Err(RigError::Closed),
            };
            if check {
                let s = self.status().await?;
                if let Some(r) = self.settled(&s, target, res, what) {
                    return r;
                }
            }
        }
    }

    /// The outcome a STAT implies for a motion, or `None` while it still runs.
    fn settled(
        &self,
        s: &Status,
        target: Millideg,
        res: u32,
        what: &'static str,
    ) -> Option<Result<Millideg, RigError>> {
        if s.moving {
            return None;
        }
        if let Some(f) = s.fault {
            return Some(Err(fault_error(f, what)));
        }
        if s.estop {
            return Some(Err(RigError::Stopped { what }));
        }
        let close = (i64::from(s.angle.0) - i64::from(target.0)).unsigned_abs() <= u64::from(res);
        if s.homed && close {
            self.lock().angle = Some(s.angle);
            return Some(Ok(s.angle));
        }
        Some(Err(RigError::NotCompleted {
            what,
            ms: 0,
            state: format!("stopped short: {}", describe(s)),
        }))
    }

    async fn lamp(&self, height: u8, on: bool) -> Result<(), RigError> {
        if height >= firmware_protocol::LAMPS {
            return Err(RigError::Argument {
                field: "height",
                problem: format!("{height} is not in 0..=5"),
            });
        }
        let mut rx = self.events.subscribe();
        self.request(Command::Lamp { height, on }).await?;
        if !on {
            return Ok(());
        }
        let ms = self
            .caps()
            .map_or(firmware_protocol::DEFAULT_WARMUP_MS, |c| c.warmup_ms)
            .saturating_add(1000);
        let deadline = Instant::now() + Duration::from_millis(u64::from(ms));
        loop {
            let check = match tokio::time::timeout_at(deadline, rx.recv()).await {
                Err(_) => {
                    let s = self.status().await?;
                    if s.lamp == Some(height) && s.ready {
                        return Ok(());
                    }
                    return Err(RigError::NotCompleted {
                        what: "LAMP warm-up",
                        ms,
                        state: describe(&s),
                    });
                }
                Ok(Ok(RigEvent::Device(ev))) => match ev.kind {
                    EventKind::LampReady { height: h } if h == height => return Ok(()),
                    EventKind::LampFail { height: h } if h == height => {
                        return Err(RigError::LampFailed { height })
                    }
                    _ => false,
                },
                Ok(Ok(RigEvent::Stopped)) => return Err(RigError::Stopped { what: "LAMP" }),
                Ok(Ok(RigEvent::Disconnected(reason))) => {
                    return Err(RigError::Disconnected { reason })
                }
                Ok(Ok(RigEvent::EventLost)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => {
                    true
                }
                Ok(Ok(RigEvent::Reconnected { .. })) => false,
                Ok(Err(broadcast::error::RecvError::Closed)) => return Err(RigError::Closed),
            };
            if check {
                let s = self.status().await?;
                if s.lamp == Some(height) && s.ready {
                    return Ok(());
                }
                if s.lamp != Some(height) {
                    return Err(RigError::LampFailed { height });
                }
            }
        }
    }

    /// After a lost link: HELLO, lamps off, wait for motion to end, HOME.
    async fn recover(&self) -> Result<bool, RigError> {
        self.lock().angle = None;
        let caps = self.hello().await?;
        let s = self.status().await?;
        if let Some(h) = s.lamp {
            self.request(Command::Lamp {
                height: h,
                on: false,
            })
            .await?;
        }
        if s.moving {
            let until = Instant::now() + Duration::from_millis(u64::from(caps.home_timeout_ms()));
            loop {
                tokio::time::sleep(Duration::from_millis(20)).await;
                if !self.status().await?.moving {
                    break;
                }
                if Instant::now() > until {
                    return Err(RigError::NotCompleted {
                        what: "motion after reconnect",
                        ms: caps.home_timeout_ms(),
                        state: "moving=1".into(),
                    });
                }
            }
        }
        if s.estop || s.fault.is_some() {
            tracing::warn!(state = %describe(&s), "rig reconnected in estop/fault; not homing");
            return Ok(false);
        }
        self.home().await?;
        Ok(true)
    }
}

/// A line awaiting its reply.
struct InFlight {
    seq: u16,
    command: Command,
    /// The exact bytes sent (LF included): resends repeat them.
    bytes: Vec<u8>,
    deadline: Instant,
    /// Sends so far, the first included.
    attempts: u32,
    done: Waiter,
}

/// Who gets the reply.
enum Waiter {
    Job(oneshot::Sender<Result<OkBody, RigError>>),
    Stop(oneshot::Sender<Result<(), RigError>>),
}

impl Waiter {
    fn fail(self, e: RigError) {
        match self {
            Waiter::Job(tx) => {
                let _ = tx.send(Err(e));
            }
            Waiter::Stop(tx) => {
                let _ = tx.send(Err(e));
            }
        }
    }
}

/// The link is down: when to try again.
struct Down {
    since: Instant,
    next: Instant,
    backoff: Duration,
    reason: String,
}

struct Actor {
    connector: Connector,
    options: RigOptions,
    link: Option<Link>,
    acc: LineAccumulator<MAX_DEVICE_LINE>,
    /// Last seq used.
    seq: u16,
    /// The one command in flight (not STOP).
    inflight: Option<InFlight>,
    /// STOPs in flight.
    stops: Vec<InFlight>,
    jobs: mpsc::Receiver<Job>,
    internal: mpsc::Receiver<Job>,
    stop_rx: mpsc::Receiver<oneshot::Sender<Result<(), RigError>>>,
    recovered_tx: mpsc::Sender<Result<bool, RigError>>,
    recovered_rx: mpsc::Receiver<Result<bool, RigError>>,
    internal_port: Port,
    events: broadcast::Sender<RigEvent>,
    shared: Arc<Mutex<Shared>>,
    /// User commands may go out (false while recovering).
    ready: bool,
    last_evseq: Option<u16>,
    down: Option<Down>,
    /// Gave up: every command fails with this.
    dead: Option<RigError>,
    recovery: Option<tokio::task::JoinHandle<()>>,
}

impl Actor {
    fn stats(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    async fn run(mut self, mut shutdown: oneshot::Receiver<()>) {
        loop {
            let deadline = self
                .stops
                .iter()
                .chain(self.inflight.iter())
                .map(|f| f.deadline)
                .min();
            let can_send = self.inflight.is_none() && self.link.is_some();
            let retry_at = self.down.as_ref().map(|d| d.next);
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                Some(done) = self.stop_rx.recv() => self.send_stop(done),
                ev = recv_link(&mut self.link) => self.on_link(ev),
                Some(r) = self.recovered_rx.recv() => self.on_recovered(r),
                Some(job) = self.internal.recv(), if can_send => self.send_job(job),
                job = self.jobs.recv(), if (can_send && self.ready) || self.dead.is_some() => {
                    match job {
                        Some(job) => self.send_job(job),
                        None => break,
                    }
                }
                _ = sleep_until_opt(deadline), if deadline.is_some() => self.on_timeout(),
                _ = sleep_until_opt(retry_at), if retry_at.is_some() => self.try_reconnect().await,
            }
        }
        if let Some(r) = self.recovery.take() {
            r.abort();
        }
    }

    fn next_seq(&mut self) -> u16 {
        self.seq = firmware_protocol::next_seq(self.seq);
        self.seq
    }

    fn write(&mut self, bytes: &[u8], resend: bool) -> bool {
        let Some(link) = &self.link else {
            return false;
        };
        tracing::debug!(
            line = %String::from_utf8_lossy(bytes).trim_end(),
            resend,
            "rig >"
        );
        let ok = link.send(bytes.to_vec());
        let mut s = self.stats();
        s.stats.lines_sent += 1;
        if resend {
            s.stats.resends += 1;
        }
        ok
    }

    fn encode(&mut self, command: Command) -> Result<(u16, Vec<u8>), RigError> {
        let seq = self.next_seq();
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        let n = Request { seq, command }
            .encode(&mut buf)
            .map_err(|e| RigError::Argument {
                field: command.verb(),
                problem: e.to_string(),
            })?;
        Ok((seq, buf[..n].to_vec()))
    }

    fn reply_timeout(&self, command: &Command) -> Duration {
        match command {
            Command::Trigger { ms } => {
                self.options.reply_timeout + Duration::from_millis(u64::from(*ms))
            }
            _ => self.options.reply_timeout,
        }
    }

    fn send_job(&mut self, job: Job) {
        if let Some(e) = &self.dead {
            let _ = job.done.send(Err(e.clone()));
            return;
        }
        let (seq, bytes) = match self.encode(job.command) {
            Ok(x) => x,
            Err(e) => {
                let _ = job.done.send(Err(e));
                return;
            }
        };
        let deadline = Instant::now() + self.reply_timeout(&job.command);
        self.write(&bytes, false);
        self.inflight = Some(InFlight {
            seq,
            command: job.command,
            bytes,
            deadline,
            attempts: 1,
            done: Waiter::Job(job.done),
        });
    }

    fn send_stop(&mut self, done: oneshot::Sender<Result<(), RigError>>) {
        if let Some(e) = &self.dead {
            let _ = done.send(Err(e.clone()));
            return;
        }
        if self.link.is_none() {
            let reason = self
                .down
                .as_ref()
                .map_or("not connected".to_string(), |d| d.reason.clone());
            let _ = done.send(Err(RigError::Disconnected { reason }));
            return;
        }
        let (seq, bytes) = match self.encode(Command::Stop) {
            Ok(x) => x,
            Err(e) => {
                let _ = done.send(Err(e));
                return;
            }
        };
        self.write(&bytes, false);
        self.stops.push(InFlight {
            seq,
            command: Command::Stop,
            bytes,
            deadline: Instant::now() + self.options.reply_timeout,
            attempts: 1,
            done: Waiter::Stop(done),
        });
    }

    fn on_link(&mut self, ev: Option<LinkEvent>) {
        match ev {
            Some(LinkEvent::Data(bytes)) => {
                let mut input = &bytes[..];
                loop {
                    let line = match self.acc.next_frame(&mut input) {
                        Frame::Incomplete => break,
                        Frame::Line(l) => l.to_vec(),
                        Frame::Overlong => b"<overlong>".to_vec(),
                    };
                    if !line.is_empty() {
                        self.on_line(&line);
                    }
                }
            }
            Some(LinkEvent::Closed(reason)) => self.lose_link(reason),
            None => self.lose_link("serial threads ended".into()),
        }
    }

    fn on_line(&mut self, line: &[u8]) {
        tracing::debug!(line = %String::from_utf8_lossy(line), "rig <");
        self.stats().stats.lines_received += 1;
        match DeviceLine::decode(line) {
            Ok(DeviceLine::Reply(r)) => self.on_reply(r, line),
            Ok(DeviceLine::Event(e)) => self.on_event(e),
            Err(e) => self.on_bad_line(e, line),
        }
    }

    fn on_reply(&mut self, r: Reply, line: &[u8]) {
        if r.seq == 0 {
            match r.result {
                Err(e) if e.code == ErrorCode::Checksum => {
                    self.stats().stats.checksum_errors += 1;
                    tracing::debug!("device could not verify our line; resending");
                    self.resend_all();
                }
                _ => {
                    let detail = format!("seq-0 reply {}", String::from_utf8_lossy(line));
                    if let Some(f) = self.inflight.take() {
                        let cmd = f.command.verb();
                        f.done.fail(RigError::Protocol { cmd, detail });
                    }
                }
            }
            return;
        }
        if let Some(i) = self.stops.iter().position(|f| f.seq == r.seq) {
            let f = self.stops.swap_remove(i);
            if let Waiter::Stop(tx) = f.done {
                let result = match r.result {
                    Ok(OkBody::Stop) => Ok(()),
                    Ok(other) => Err(RigError::Protocol {
                        cmd: "STOP",
                        detail: format!("answered with OK {}", other.verb()),
                    }),
                    Err(e) => Err(device_error("STOP", &e)),
                };
                if result.is_ok() {
                    let _ = self.events.send(RigEvent::Stopped);
                }
                let _ = tx.send(result);
            }
            return;
        }
        let Some(f) = self.inflight.take_if(|f| f.seq == r.seq) else {
            self.stats().stats.stale_replies += 1;
            tracing::debug!(seq = r.seq, "reply for no command in flight (late duplicate)");
            return;
        };
        let cmd = f.command.verb();
        let result = match r.result {
            Ok(body) if body.answers(&f.command) => Ok(body),
            Ok(body) => Err(RigError::Protocol {
                cmd,
                detail: format!("answered with OK {}", body.verb()),
            }),
            Err(e) => Err(device_error(cmd, &e)),
        };
        let rebooted = matches!(
            &result,
            Err(RigError::Device { code, .. }) if *code == ErrorCode::NoHello.code()
        );
        if let Waiter::Job(tx) = f.done {
            let _ = tx.send(result);
        }
        if rebooted && !matches!(f.command, Command::Hello { .. }) && self.recovery.is_none() {
            tracing::warn!("rig answered NO_HELLO: it rebooted; handshaking again");
            let _ = self
                .events
                .send(RigEvent::Disconnected("rig rebooted (NO_HELLO)".into()));
            self.start_recovery();
        }
    }

    fn on_event(&mut self, e: Event) {
        if let Some(last) = self.last_evseq {
            if e.seq != firmware_protocol::next_seq(last) {
                tracing::debug!(last, got = e.seq, "gap in event seqs");
                self.stats().stats.events_lost += 1;
                let _ = self.events.send(RigEvent::EventLost);
            }
        }
        self.last_evseq = Some(e.seq);
        {
            let mut s = self.stats();
            s.stats.events += 1;
            match e.kind {
                EventKind::Done { angle, .. } => s.angle = Some(angle),
                EventKind::Limit { .. } | EventKind::Fault { .. } => s.angle = None,
                _ => {}
            }
        }
        let _ = self.events.send(RigEvent::Device(e));
    }

    fn on_bad_line(&mut self, e: DecodeError, line: &[u8]) {
        let unverifiable = e.seq().is_none() && !matches!(e, DecodeError::BadSeq);
        tracing::debug!(error = %e, line = %String::from_utf8_lossy(line), "bad device line");
        if unverifiable {
            self.stats().stats.checksum_errors += 1;
            if line.first() == Some(&b'!') || (self.inflight.is_none() && self.stops.is_empty()) {
                self.stats().stats.events_lost += 1;
                let _ = self.events.send(RigEvent::EventLost);
            } else {
                self.resend_all();
            }
            return;
        }
        // Verified but malformed: a firmware bug. Fail the command it answers.
        if let Some(seq) = e.seq() {
            if let Some(f) = self.inflight.take_if(|f| f.seq == seq) {
                let cmd = f.command.verb();
                f.done.fail(RigError::Protocol {
                    cmd,
                    detail: format!("{e}: {}", String::from_utf8_lossy(line)),
                });
            }
        }
    }

    /// Resends every line in flight (same seq, same bytes).
    fn resend_all(&mut self) {
        let mut lost = None;
        let timeout = self.options.reply_timeout;
        let max = self.options.max_resends;
        let mut lines = Vec::new();
        for f in self.stops.iter_mut().chain(self.inflight.iter_mut()) {
            if f.attempts > max {
                lost = Some((f.command.verb(), f.seq, f.attempts));
                continue;
            }
            f.attempts += 1;
            f.deadline = Instant::now()
                + match f.command {
                    Command::Trigger { ms } => timeout + Duration::from_millis(u64::from(ms)),
                    _ => timeout,
                };
            lines.push(f.bytes.clone());
        }
        for l in lines {
            self.write(&l, true);
        }
        if let Some((cmd, seq, attempts)) = lost {
            self.fail_timeout(cmd, seq, attempts);
        }
    }

    fn on_timeout(&mut self) {
        let now = Instant::now();
        let due = self
            .stops
            .iter()
            .chain(self.inflight.iter())
            .any(|f| f.deadline <= now);
        if !due {
            return;
        }
        self.stats().stats.timeouts += 1;
        let expired: Vec<(&'static str, u16, u32)> = self
            .stops
            .iter()
            .chain(self.inflight.iter())
            .filter(|f| f.deadline <= now && f.attempts > self.options.max_resends)
            .map(|f| (f.command.verb(), f.seq, f.attempts))
            .collect();
        if let Some(&(cmd, seq, attempts)) = expired.first() {
            return self.fail_timeout(cmd, seq, attempts);
        }
        let timeout = self.options.reply_timeout;
        let mut lines = Vec::new();
        for f in self.stops.iter_mut().chain(self.inflight.iter_mut()) {
            if f.deadline <= now {
                f.attempts += 1;
                f.deadline = now
                    + match f.command {
                        Command::Trigger { ms } => timeout + Duration::from_millis(u64::from(ms)),
                        _ => timeout,
                    };
                tracing::debug!(seq = f.seq, attempt = f.attempts, "reply timeout; resending");
                lines.push(f.bytes.clone());
            }
        }
        for l in lines {
            self.write(&l, true);
        }
    }

    /// A line exhausted its resends: fail it with `Timeout` and treat the link as lost.
    fn fail_timeout(&mut self, cmd: &'static str, seq: u16, attempts: u32) {
        let err = RigError::Timeout { cmd, seq, attempts };
        tracing::warn!(%err, "rig link lost");
        if let Some(f) = self.inflight.take_if(|f| f.seq == seq) {
            f.done.fail(err.clone());
        }
        if let Some(i) = self.stops.iter().position(|f| f.seq == seq) {
            self.stops.swap_remove(i).done.fail(err.clone());
        }
        self.lose_link(err.to_string());
    }

    fn lose_link(&mut self, reason: String) {
        if self.link.is_none() && self.down.is_some() {
            return;
        }
        tracing::warn!(%reason, "rig link lost; reconnecting");
        self.link = None;
        self.acc.clear();
        self.last_evseq = None;
        self.ready = false;
        if let Some(r) = self.recovery.take() {
            r.abort();
        }
        let err = RigError::Disconnected {
            reason: reason.clone(),
        };
        if let Some(f) = self.inflight.take() {
            f.done.fail(err.clone());
        }
        for f in self.stops.drain(..) {
            f.done.fail(err.clone());
        }
        let now = Instant::now();
        let prev = self.down.take();
        self.down = Some(Down {
            since: prev.as_ref().map_or(now, |d| d.since),
            next: now + self.options.backoff_min,
            backoff: self.options.backoff_min,
            reason: reason.clone(),
        });
        let _ = self.events.send(RigEvent::Disconnected(reason));
    }

    async fn try_reconnect(&mut self) {
        let Some(down) = self.down.as_mut() else {
            return;
        };
        let c = self.connector.clone();
        let opened = tokio::task::spawn_blocking(move || c.open()).await;
        match opened {
            Ok(Ok(link)) => {
                tracing::info!(path = %self.connector.path.display(), "rig port reopened");
                self.link = Some(link);
                self.start_recovery();
            }
            other => {
                let why = match other {
                    Ok(Err(e)) => e.to_string(),
                    Err(e) => e.to_string(),
                    Ok(Ok(_)) => String::new(),
                };
                let now = Instant::now();
                if now.duration_since(down.since) > self.options.reconnect_for {
                    let reason = format!(
                        "gave up reconnecting after {:?}: {why}",
                        self.options.reconnect_for
                    );
                    tracing::error!(%reason);
                    self.dead = Some(RigError::Disconnected { reason });
                    self.down = None;
                    return;
                }
                tracing::debug!(%why, "reopen failed; backing off");
                down.backoff = (down.backoff * 2).min(self.options.backoff_max);
                down.next = now + down.backoff;
            }
        }
    }

    fn start_recovery(&mut self) {
        self.ready = false;
        let port = self.internal_port.clone();
        let tx = self.recovered_tx.clone();
        self.recovery = Some(tokio::spawn(async move {
            let r = port.recover().await;
            let _ = tx.send(r).await;
        }));
    }

    fn on_recovered(&mut self, r: Result<bool, RigError>) {
        self.recovery = None;
        match r {
            Ok(homed) => {
                self.down = None;
                self.ready = true;
                self.stats().stats.reconnects += 1;
                tracing::info!(homed, "rig reconnected");
                let _ = self.events.send(RigEvent::Reconnected { homed });
            }
            Err(e @ RigError::Version { .. }) => {
                tracing::error!(%e, "rig changed protocol version; giving up");
                self.link = None;
                self.down = None;
                self.dead = Some(e);
            }
            Err(RigError::Disconnected { .. }) | Err(RigError::Timeout { .. }) => {
                // The link went down again; lose_link already scheduled the next attempt.
            }
            Err(e) => {
                // Connected, but homing failed (a fault, a limit): let commands through and
                // report; the caller decides.
                tracing::warn!(%e, "rig reconnected but recovery failed");
                self.down = None;
                self.ready = true;
                self.stats().stats.reconnects += 1;
                let _ = self.events.send(RigEvent::Reconnected { homed: false });
            }
        }
    }
}

async fn recv_link(link: &mut Option<Link>) -> Option<LinkEvent> {
    match link {
        Some(l) => l.rx.recv().await,
        None => std::future::pending().await,
    }
}

async fn sleep_until_opt(at: Option<Instant>) {
    match at {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}
