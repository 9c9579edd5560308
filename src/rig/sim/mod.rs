//! The simulated rig firmware: [`mechanics`] (the pure, clock-driven model), [`firmware`] (the
//! protocol state machine, protocols 1 and 2) and [`faults`] (injection), wrapped in a transport-
//! free `device` and served either on a real pseudo-terminal by a thread (`pty_runner`, what
//! `--port sim` and `btfrig rig-sim` use) or on an in-memory cable by a tokio task
//! (`memory_runner`, for driver tests on tokio's paused clock).
//!
//! Pty clients open [`SimHandle::path`], a symlink that is re-pointed at a fresh pty after a
//! simulated unplug. With `speedup` K the simulated clock runs K times faster than real time, and
//! `HELLO` reports speed·K, accel·K², settle/K and warmup/K, so a host's timeouts computed from
//! HELLO stay right in real time.

mod device;
pub mod faults;
pub mod firmware;
pub mod mechanics;
mod memory_runner;
mod pty_runner;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use firmware_protocol::{Capabilities, FwText, Millideg, Status, LAMPS};
use thiserror::Error;
use tokio::sync::{broadcast, mpsc};

use crate::config::SimConfig;
use crate::rig::pty::{self, PtyError, StableLink};
use crate::rig::transport::memory::{self, MemoryConnector};
use device::{Clock, Device};
use faults::{Fault, LinkFaults, Rng};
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
    /// The newest protocol version the firmware speaks (1 or 2; it speaks every older one).
    pub protocol: u16,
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
            // Validated with the config (`rig.sim.faults[i]`); a bad one cannot get here.
            faults: c.faults.iter().filter_map(|f| f.parse().ok()).collect(),
            seed: 1,
            clock: ClockMode::Scaled,
            protocol: firmware_protocol::PROTO_VERSION,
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
        if !(firmware_protocol::PROTO_OLDEST..=firmware_protocol::PROTO_VERSION)
            .contains(&self.protocol)
        {
            return bad("protocol", "must be 1 or 2");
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
                    problem: format!(
                        "gives {v} deg/s(²) in real time, which the wire cannot carry"
                    ),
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
            proto: self.protocol,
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
    /// An injected camera fault: the camera this pulse triggers delivers no frame.
    pub camera_fails: bool,
}

/// Control messages to the runner.
enum Control {
    Inject(Fault),
    /// The manual clock moved: look at the deadlines again.
    Wake,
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
    ctl: mpsc::UnboundedSender<Control>,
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
    /// The stable device path to open (a symlink to the current pty slave); for an in-memory
    /// simulator, just its name.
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
        let _ = self.ctl.send(Control::Wake);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Published> {
        self.published.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// What runs the device.
enum Runner {
    /// The pty thread.
    Thread(Option<JoinHandle<()>>),
    /// The in-memory task.
    Task(tokio::task::JoinHandle<()>),
}

/// A running simulator; dropping it stops its runner (and removes the pty).
pub struct Simulator {
    handle: SimHandle,
    runner: Runner,
}

impl std::fmt::Debug for Simulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.handle.fmt(f)
    }
}

/// The pieces both runners start from.
struct Parts {
    device: Device,
    handle: SimHandle,
    ctl: mpsc::UnboundedReceiver<Control>,
    /// An immediate disconnect armed at start.
    unplug_at_start: Option<Duration>,
}

fn parts(options: SimOptions, path: PathBuf) -> Result<Parts, SimError> {
    let mut fw = options.build_firmware()?;
    let caps = *fw.capabilities();
    let mut link_faults = LinkFaults::default();
    link_faults.arm(Fault::Seed(options.seed));
    let mut unplug_at_start = None;
    for f in options.faults.iter().cloned() {
        if let Some(rest) = link_faults.arm(f) {
            match rest {
                Fault::Disconnect { off, .. } => unplug_at_start = Some(off),
                other => arm_mechanical(&mut fw, other),
            }
        }
    }
    let (ctl, ctl_rx) = mpsc::unbounded_channel();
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
    let clock = Clock {
        mode: options.clock,
        start: tokio::time::Instant::now(),
        speedup: options.speedup,
        manual,
    };
    Ok(Parts {
        device: Device::new(fw, link_faults, clock, published, triggers),
        handle,
        ctl: ctl_rx,
        unplug_at_start,
    })
}

impl Simulator {
    /// Creates the pty and starts the firmware on it, on a thread of its own.
    pub fn start(options: SimOptions) -> Result<Simulator, SimError> {
        options.check()?;
        let pty = pty::open_pair()?;
        let link = StableLink::new(&pty.slave_path)?;
        let mut p = parts(options, link.path().to_path_buf())?;
        let mut runner = pty_runner::PtyRunner {
            device: p.device,
            pty: Some(pty),
            link,
            ctl: p.ctl,
        };
        if let Some(off) = p.unplug_at_start.take() {
            runner.device.inject(Fault::Disconnect {
                off,
                on_motion: false,
            });
            runner.pty = None;
            runner.link.remove();
        }
        let thread = std::thread::Builder::new()
            .name("btfrig-rig-sim".into())
            .spawn(move || runner.run())
            .map_err(SimError::Thread)?;
        Ok(Simulator {
            handle: p.handle,
            runner: Runner::Thread(Some(thread)),
        })
    }

    /// Starts the firmware on an in-memory cable, as a task on the current tokio runtime; the
    /// connector opens links to it like a serial port. On a paused tokio clock the simulated
    /// clock (scaled by `speedup`) is paused too.
    pub fn start_in_memory(options: SimOptions) -> Result<(Simulator, MemoryConnector), SimError> {
        options.check()?;
        let (connector, cable) = memory::cable("in-memory simulated rig");
        let mut p = parts(options, PathBuf::from("in-memory simulated rig"))?;
        let mut device = p.device;
        if let Some(off) = p.unplug_at_start.take() {
            device.inject(Fault::Disconnect {
                off,
                on_motion: false,
            });
            cable.unplug();
        }
        let runner = memory_runner::MemoryRunner {
            device,
            cable,
            end: None,
            ctl: p.ctl,
        };
        let task = tokio::spawn(runner.run());
        Ok((
            Simulator {
                handle: p.handle,
                runner: Runner::Task(task),
            },
            connector,
        ))
    }

    /// A handle for control and observation.
    pub fn handle(&self) -> SimHandle {
        self.handle.clone()
    }

    /// The device path clients open (a name for an in-memory simulator).
    pub fn path(&self) -> &Path {
        self.handle.path()
    }
}

impl Drop for Simulator {
    fn drop(&mut self) {
        let _ = self.handle.ctl.send(Control::Shutdown);
        match &mut self.runner {
            Runner::Thread(t) => {
                if let Some(t) = t.take() {
                    let _ = t.join();
                }
            }
            Runner::Task(t) => t.abort(),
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
