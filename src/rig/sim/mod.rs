//! The simulated rig firmware, served on a real pseudo-terminal: [`mechanics`] (the pure,
//! clock-driven model), [`firmware`] (the protocol state machine) and [`faults`] (injection),
//! run by a thread that owns the pty master and a scaled (or manual) clock.
//!
//! Clients open [`SimHandle::path`], a symlink that is re-pointed at a fresh pty after a
//! simulated unplug. With `speedup` K the simulated clock runs K times faster than real time, and
//! `HELLO` reports speed·K, accel·K², settle/K and warmup/K, so a host's timeouts computed from
//! HELLO stay right in real time.

pub mod faults;
pub mod firmware;
pub mod mechanics;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use firmware_protocol::{
    Capabilities, Frame, FwText, LineAccumulator, Millideg, Status, LAMPS, MAX_REQUEST_LINE,
};
use serialport::SerialPort as _;
use thiserror::Error;
use tokio::sync::broadcast;

use crate::config::SimConfig;
use crate::rig::pty::{self, Pty, PtyError, StableLink};
use faults::{Fault, LinkFaults, Rng, TxAction};
use firmware::{ActionCounts, Firmware};
use mechanics::{MechParams, Mechanics};

/// The firmware name the simulator reports in HELLO.
pub const SIM_FIRMWARE: &str = "btfrig-sim";
/// The simulator's firmware version (the vectors assume 0.1.0).
pub const SIM_VERSION: &str = "0.1.0";

/// Why the simulator could not start.
#[derive(Debug, Error)]
pub enum SimError {
    /// No pseudo-terminal.
    #[error(transparent)]
    Pty(#[from] PtyError),
    /// An option is out of range.
    #[error("simulator option {field} {problem}")]
    Option {
        /// The option.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// The runtime thread could not be spawned.
    #[error("cannot start the simulator thread: {0}")]
    Thread(#[source] std::io::Error),
}

/// How the simulator's clock runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClockMode {
    /// Real time times `speedup`.
    Scaled,
    /// Stands still until [`SimHandle::advance`] moves it (deterministic tests).
    Manual,
}

/// Everything the simulated firmware is configured with.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// Time compression: K simulated seconds per real second.
    pub speedup: f64,
    /// Cruise speed in simulated time (deg/s).
    pub speed_deg_s: f64,
    /// Acceleration in simulated time (deg/s²).
    pub accel_deg_s2: f64,
    /// Settle time to advertise, simulated ms.
    pub settle_ms: u64,
    /// Lamp warm-up, simulated ms.
    pub warmup_ms: u64,
    /// Soft travel limits (deg).
    pub travel_limits_deg: [f64; 2],
    /// Positioning resolution (mdeg).
    pub res_mdeg: u32,
    /// True arm angle at power-on; `None`: drawn from the seed in [-90, 90].
    pub start_angle_deg: Option<f64>,
    /// Faults armed at start.
    pub faults: Vec<Fault>,
    /// Seed of the fault RNG and of the start angle.
    pub seed: u64,
    /// Scaled real time or a manual clock.
    pub clock: ClockMode,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self::from_config(&SimConfig::default())
    }
}

impl SimOptions {
    /// Options from the `[rig.sim]` config section.
    pub fn from_config(c: &SimConfig) -> Self {
        SimOptions {
            speedup: c.speedup,
            speed_deg_s: c.rotation_speed_deg_s,
            accel_deg_s2: c.accel_deg_s2,
            settle_ms: c.settle_ms,
            warmup_ms: c.warmup_ms,
            travel_limits_deg: c.travel_limits_deg,
            res_mdeg: 10,
            start_angle_deg: None,
            faults: Vec::new(),
            seed: 1,
            clock: ClockMode::Scaled,
        }
    }

    /// The device the golden vectors assume (±180°, 30 deg/s, 60 deg/s², settle 200, warm-up
    /// 300), on a manual clock.
    pub fn as_vectors_assume() -> Self {
        SimOptions {
            travel_limits_deg: [-180.0, 180.0],
            speedup: 1.0,
            clock: ClockMode::Manual,
            ..Self::default()
        }
    }

    fn check(&self) -> Result<(), SimError> {
        let bad = |field: &'static str, problem: &str| {
            Err(SimError::Option {
                field,
                problem: problem.to_string(),
            })
        };
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.speedup) {
            return bad("speedup", "must be finite and > 0");
        }
        if !pos(self.speed_deg_s) || !pos(self.accel_deg_s2) {
            return bad("speed/accel", "must be finite and > 0");
        }
        let [lo, hi] = self.travel_limits_deg;
        if !(lo.is_finite() && hi.is_finite() && lo < hi && lo.abs() < 2e6 && hi.abs() < 2e6) {
            return bad("travel_limits_deg", "must be finite with min < max");
        }
        if self.res_mdeg == 0 {
            return bad("res_mdeg", "must be > 0");
        }
        Ok(())
    }

    /// What HELLO reports: the simulated rig seen in real time (speed·K, accel·K², settle/K,
    /// warmup/K).
    pub fn capabilities(&self) -> Result<Capabilities, SimError> {
        self.check()?;
        let k = self.speedup;
        let mdeg = |field: &'static str, v: f64| {
            let m = (v * 1000.0).round();
            if m >= 1.0 && m <= f64::from(u32::MAX) {
                Ok(m as u32)
            } else {
                Err(SimError::Option {
                    field,
                    problem: format!("gives {v} deg/s(²) in real time, which the wire cannot carry"),
                })
            }
        };
        let ms = |v: u64| (v as f64 / k).ceil().min(f64::from(u32::MAX)) as u32;
        let [lo, hi] = self.travel_limits_deg;
        let text = |s: &str| {
            FwText::from_str(s).map_err(|e| SimError::Option {
                field: "firmware",
                problem: format!("name {s:?} is not a wire token: {e}"),
            })
        };
        Ok(Capabilities {
            firmware: text(SIM_FIRMWARE)?,
            version: text(SIM_VERSION)?,
            proto: firmware_protocol::PROTO_VERSION,
            heights: LAMPS,
            lamps: LAMPS,
            res_mdeg: self.res_mdeg,
            min: Millideg((lo * 1000.0).round() as i32),
            max: Millideg((hi * 1000.0).round() as i32),
            speed: mdeg("speedup", self.speed_deg_s * k)?,
            accel: mdeg("speedup", self.accel_deg_s2 * k * k)?,
            settle_ms: ms(self.settle_ms),
            warmup_ms: ms(self.warmup_ms),
        })
    }

    fn mech_params(&self) -> MechParams {
        MechParams {
            speed_deg_s: self.speed_deg_s,
            accel_deg_s2: self.accel_deg_s2,
            res_mdeg: self.res_mdeg,
            min_deg: self.travel_limits_deg[0],
            max_deg: self.travel_limits_deg[1],
            switch_margin_deg: 2.0,
            warmup: Duration::from_millis(self.warmup_ms),
        }
    }

    /// A firmware (with mechanics) as configured, faults not yet armed.
    pub fn build_firmware(&self) -> Result<Firmware, SimError> {
        let caps = self.capabilities()?;
        let start = self.start_angle_deg.unwrap_or_else(|| {
            let mut rng = Rng::new(self.seed ^ 0x5151);
            -90.0 + 180.0 * rng.unit()
        });
        Ok(Firmware::new(
            caps,
            Mechanics::new(self.mech_params(), start),
        ))
    }
}

/// What a synthetic camera needs to render a frame: the rig's true state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimState {
    /// True physical arm angle (deg, rig frame), also while un-homed.
    pub angle_deg: f64,
    /// The lit lamp.
    pub lit_lamp: Option<u8>,
    /// Whether it is warm.
    pub lamp_ready: bool,
    /// Trigger pulses since power-on.
    pub trigger_count: u32,
    /// Whether the firmware believes it is homed.
    pub homed: bool,
    /// Whether a motion is in progress.
    pub moving: bool,
    /// Whether the pty is "plugged in".
    pub connected: bool,
}

/// Sent on every trigger pulse: the state at the moment the pulse started.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriggerPulse {
    /// The rig then.
    pub state: SimState,
    /// Pulse length, simulated ms.
    pub ms: u16,
}

/// Control messages to the runtime thread.
enum Control {
    Inject(Fault),
    Shutdown,
}

/// What the runtime publishes for the handle.
#[derive(Debug, Clone)]
struct Published {
    state: SimState,
    status: Status,
    counts: ActionCounts,
    /// Pty (re)creations, 1 after start.
    plug_ins: u32,
}

/// A cloneable handle to control and observe a running simulator.
#[derive(Clone)]
pub struct SimHandle {
    ctl: mpsc::Sender<Control>,
    published: Arc<Mutex<Published>>,
    triggers: broadcast::Sender<TriggerPulse>,
    path: PathBuf,
    /// Manual clock in simulated nanoseconds.
    manual: Arc<AtomicU64>,
    caps: Capabilities,
}

impl std::fmt::Debug for SimHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimHandle")
            .field("path", &self.path)
            .finish()
    }
}

impl SimHandle {
    /// The stable device path to open (a symlink to the current pty slave).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// What HELLO reports.
    pub fn capabilities(&self) -> Capabilities {
        self.caps
    }

    /// Injects a fault now.
    pub fn inject(&self, fault: Fault) {
        let _ = self.ctl.send(Control::Inject(fault));
    }

    /// The rig's true state.
    pub fn state(&self) -> SimState {
        self.lock().state
    }

    /// What STAT would report now.
    pub fn status(&self) -> Status {
        self.lock().status
    }

    /// What the firmware acted on since start (counters survive simulated power cycles).
    pub fn counts(&self) -> ActionCounts {
        self.lock().counts
    }

    /// How many times a pty was plugged in (1 + simulated reconnects).
    pub fn plug_ins(&self) -> u32 {
        self.lock().plug_ins
    }

    /// One message per trigger pulse, with the state at its start.
    pub fn subscribe_triggers(&self) -> broadcast::Receiver<TriggerPulse> {
        self.triggers.subscribe()
    }

    /// Moves a manual clock forward (no effect on a scaled clock).
    pub fn advance(&self, by: Duration) {
        let ns = u64::try_from(by.as_nanos()).unwrap_or(u64::MAX);
        self.manual.fetch_add(ns, Ordering::SeqCst);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Published> {
        self.published.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// A running simulator; dropping it stops the thread and removes the pty.
pub struct Simulator {
    handle: SimHandle,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Simulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.handle.fmt(f)
    }
}

impl Simulator {
    /// Creates the pty and starts the firmware on it.
    pub fn start(options: SimOptions) -> Result<Simulator, SimError> {
        let mut fw = options.build_firmware()?;
        let caps = *fw.capabilities();
        let mut link_faults = LinkFaults::default();
        link_faults.arm(Fault::Seed(options.seed));
        let mut now_disconnect = None;
        for f in options.faults.iter().cloned() {
            if let Some(rest) = link_faults.arm(f) {
                match rest {
                    Fault::Disconnect { off, .. } => now_disconnect = Some(off),
                    other => arm_mechanical(&mut fw, other),
                }
            }
        }
        let pty = pty::open_pair()?;
        let link = StableLink::new(&pty.slave_path)?;
        let path = link.path().to_path_buf();
        let (ctl, ctl_rx) = mpsc::channel();
        let published = Arc::new(Mutex::new(Published {
            state: sim_state(&fw, true),
            status: fw.status(),
            counts: fw.counts(),
            plug_ins: 1,
        }));
        let (triggers, _) = broadcast::channel(256);
        let manual = Arc::new(AtomicU64::new(0));
        let handle = SimHandle {
            ctl,
            published: published.clone(),
            triggers: triggers.clone(),
            path,
            manual: manual.clone(),
            caps,
        };
        let mut rt = Runtime {
            fw,
            faults: link_faults,
            pty: Some(pty),
            link,
            acc: LineAccumulator::new(),
            delayed: Vec::new(),
            down_until: None,
            clock: Clock {
                mode: options.clock,
                start: Instant::now(),
                speedup: options.speedup,
                manual,
            },
            ctl: ctl_rx,
            published,
            triggers,
        };
        if let Some(off) = now_disconnect {
            rt.unplug(off);
        }
        let thread = std::thread::Builder::new()
            .name("btfrig-rig-sim".into())
            .spawn(move || rt.run())
            .map_err(SimError::Thread)?;
        Ok(Simulator {
            handle,
            thread: Some(thread),
        })
    }

    /// A handle for control and observation.
    pub fn handle(&self) -> SimHandle {
        self.handle.clone()
    }

    /// The device path clients open.
    pub fn path(&self) -> &Path {
        self.handle.path()
    }
}

impl Drop for Simulator {
    fn drop(&mut self) {
        let _ = self.handle.ctl.send(Control::Shutdown);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn arm_mechanical(fw: &mut Firmware, fault: Fault) {
    let m = fw.mechanics_mut();
    match fault {
        Fault::Stall(mode) => m.arm_stall(mode),
        Fault::LampFail(h) => m.arm_lamp_fail(h),
        Fault::LimitSwitch { side, deg } => m.set_switch(side, deg),
        _ => {}
    }
}

fn sim_state(fw: &Firmware, connected: bool) -> SimState {
    let m = fw.mechanics();
    SimState {
        angle_deg: m.true_angle(),
        lit_lamp: m.lamp(),
        lamp_ready: m.lamp_ready(),
        trigger_count: m.triggers(),
        homed: m.homed(),
        moving: m.moving(),
        connected,
    }
}

/// The simulated clock.
struct Clock {
    mode: ClockMode,
    start: Instant,
    speedup: f64,
    manual: Arc<AtomicU64>,
}

impl Clock {
    fn now(&self) -> Duration {
        match self.mode {
            ClockMode::Scaled => self.start.elapsed().mul_f64(self.speedup),
            ClockMode::Manual => Duration::from_nanos(self.manual.load(Ordering::SeqCst)),
        }
    }

    /// Real time until simulated time `at` (None for a manual clock: poll).
    fn real_until(&self, at: Duration) -> Option<Duration> {
        match self.mode {
            ClockMode::Scaled => Some(at.saturating_sub(self.now()).div_f64(self.speedup)),
            ClockMode::Manual => None,
        }
    }
}

/// Longest sleep of the runtime loop (bounds control latency).
const MAX_POLL: Duration = Duration::from_millis(5);

struct Runtime {
    fw: Firmware,
    faults: LinkFaults,
    /// `None` while unplugged.
    pty: Option<Pty>,
    link: StableLink,
    acc: LineAccumulator<MAX_REQUEST_LINE>,
    /// Delayed replies: (real send time, bytes), in send order.
    delayed: Vec<(Instant, Vec<u8>)>,
    down_until: Option<Instant>,
    clock: Clock,
    ctl: mpsc::Receiver<Control>,
    published: Arc<Mutex<Published>>,
    triggers: broadcast::Sender<TriggerPulse>,
}

impl Runtime {
    fn run(mut self) {
        let mut buf = [0u8; 512];
        loop {
            loop {
                match self.ctl.try_recv() {
                    Ok(Control::Inject(f)) => self.inject(f),
                    Ok(Control::Shutdown) | Err(mpsc::TryRecvError::Disconnected) => return,
                    Err(mpsc::TryRecvError::Empty) => break,
                }
            }
            let now = self.clock.now();
            if let Some(until) = self.down_until {
                if Instant::now() >= until {
                    self.plug_in();
                } else {
                    std::thread::sleep(MAX_POLL.min(until - Instant::now()));
                    continue;
                }
            }
            self.fw.step(now);
            self.flush();
            self.publish();
            let wait = self.wait_time(now);
            let Some(pty) = self.pty.as_mut() else {
                continue;
            };
            let _ = pty.master.set_timeout(wait.max(Duration::from_micros(500)));
            match pty.master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    let mut bytes = buf[..n].to_vec();
                    self.faults.filter_rx(&mut bytes);
                    self.feed(&bytes);
                }
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    tracing::debug!(error = %e, "sim pty read failed");
                    std::thread::sleep(MAX_POLL);
                }
            }
        }
    }

    fn wait_time(&self, now: Duration) -> Duration {
        let mut wait = MAX_POLL;
        if let Some(at) = self.fw.next_deadline() {
            if let Some(real) = self.clock.real_until(at) {
                wait = wait.min(real);
            }
        } else if self.clock.mode == ClockMode::Manual {
            wait = Duration::from_millis(2);
        }
        if self.clock.mode == ClockMode::Manual {
            wait = wait.min(Duration::from_millis(2));
        }
        if let Some((at, _)) = self.delayed.first() {
            wait = wait.min(at.saturating_duration_since(Instant::now()));
        }
        let _ = now;
        wait
    }

    fn feed(&mut self, bytes: &[u8]) {
        let mut input = bytes;
        loop {
            let now = self.clock.now();
            let before = self.fw.counts();
            match self.acc.next_frame(&mut input) {
                Frame::Incomplete => break,
                Frame::Line(line) => {
                    let line = line.to_vec();
                    tracing::debug!(line = %String::from_utf8_lossy(&line), "sim <");
                    self.fw.receive(now, &line);
                }
                Frame::Overlong => self.fw.receive_overlong(now),
            }
            self.after_command(before);
            self.flush();
        }
    }

    /// Trigger notifications and motion-armed disconnects.
    fn after_command(&mut self, before: ActionCounts) {
        let after = self.fw.counts();
        if after.triggers > before.triggers {
            let state = sim_state(&self.fw, true);
            let ms = self.fw.mechanics().last_pulse_ms();
            let _ = self.triggers.send(TriggerPulse { state, ms });
        }
        let motions = after.homes + after.moves;
        if motions > before.homes + before.moves {
            if let Some(off) = self.faults.disconnect_on_motion.take() {
                // Let the OK go out first, then pull the plug mid-motion.
                self.flush();
                self.unplug(off);
            }
        }
    }

    fn inject(&mut self, f: Fault) {
        if let Some(rest) = self.faults.arm(f) {
            match rest {
                Fault::Disconnect { off, .. } => self.unplug(off),
                other => arm_mechanical(&mut self.fw, other),
            }
        }
    }

    fn flush(&mut self) {
        for out in self.fw.drain() {
            match self.faults.filter_tx(out.bytes, out.is_reply) {
                TxAction::Lose => {
                    tracing::debug!("sim: reply lost (fault)");
                }
                TxAction::Send(bytes, delay) if delay.is_zero() && self.delayed.is_empty() => {
                    self.write(&bytes)
                }
                TxAction::Send(bytes, delay) => {
                    let at = Instant::now() + delay;
                    let at = self.delayed.last().map_or(at, |(t, _)| at.max(*t));
                    self.delayed.push((at, bytes));
                }
            }
        }
        let now = Instant::now();
        while self.delayed.first().is_some_and(|(t, _)| *t <= now) {
            let (_, bytes) = self.delayed.remove(0);
            self.write(&bytes);
        }
    }

    fn write(&mut self, bytes: &[u8]) {
        let Some(pty) = self.pty.as_mut() else {
            return;
        };
        tracing::debug!(line = %String::from_utf8_lossy(bytes).trim_end(), "sim >");
        let _ = pty.master.set_timeout(Duration::from_millis(50));
        if let Err(e) = pty.master.write_all(bytes) {
            tracing::debug!(error = %e, "sim pty write failed (no reader?)");
        }
    }

    /// Closes the pty (the client sees EIO), removes the link, power-cycles the firmware.
    fn unplug(&mut self, off: Duration) {
        tracing::info!(off_ms = off.as_millis() as u64, "sim: unplugged");
        self.pty = None;
        self.link.remove();
        self.delayed.clear();
        self.acc.clear();
        let now = self.clock.now();
        self.fw.power_cycle(now);
        self.down_until = Some(Instant::now() + off);
        self.publish();
    }

    fn plug_in(&mut self) {
        match pty::open_pair() {
            Ok(p) => {
                if let Err(e) = self.link.point_at(&p.slave_path) {
                    tracing::warn!(error = %e, "sim: cannot re-point the pty link");
                }
                tracing::info!(path = %p.slave_path.display(), "sim: plugged in again");
                self.pty = Some(p);
                self.down_until = None;
                let mut p = self.published.lock().unwrap_or_else(|p| p.into_inner());
                p.plug_ins += 1;
            }
            Err(e) => {
                tracing::warn!(error = %e, "sim: cannot create a new pty; retrying");
                self.down_until = Some(Instant::now() + Duration::from_millis(50));
            }
        }
    }

    fn publish(&self) {
        let mut p = self.published.lock().unwrap_or_else(|p| p.into_inner());
        p.state = sim_state(&self.fw, self.pty.is_some());
        p.status = self.fw.status();
        p.counts = self.fw.counts();
    }
}
