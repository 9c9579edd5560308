//! `[rig]`: the rig connection, the simulated firmware's timing and the lamps' geometry.

use serde::{Deserialize, Serialize};

/// `[rig]`: how to reach the rig's firmware.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RigConfig {
    /// `"sim"` for the built-in simulated firmware, or a serial device path.
    pub port: String,
    /// Serial line speed; the firmware protocol fixes 115200.
    pub baud: u32,
    /// How long to wait for a reply before resending (protocol default 250 ms).
    pub reply_timeout_ms: u64,
    /// How many times a command is resent before the link counts as lost (protocol default 3).
    pub retries: u32,
    /// How long the driver keeps reconnecting a lost link before the capture gives up (30 s).
    pub reconnect_s: f64,
    /// Behaviour of the simulated firmware (used only when `port = "sim"`).
    pub sim: SimConfig,
    /// Where the lamps are.
    pub geometry: GeometryConfig,
}

impl Default for RigConfig {
    fn default() -> Self {
        Self {
            port: "sim".into(),
            baud: 115_200,
            reply_timeout_ms: 250,
            retries: 3,
            reconnect_s: 30.0,
            sim: SimConfig::default(),
            geometry: GeometryConfig::default(),
        }
    }
}

impl RigConfig {
    /// Whether the rig is the built-in simulated firmware rather than a serial device.
    pub fn is_simulated(&self) -> bool {
        self.port == "sim"
    }
}

/// `[rig.sim]`: the simulated firmware's timing and limits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Time compression: 10 runs the simulated motion ten times faster than real time.
    pub speedup: f64,
    /// Cruise rotation speed, as a real rig's stepper (paper-like 30 deg/s).
    pub rotation_speed_deg_s: f64,
    /// Rotation acceleration and deceleration (60 deg/s²).
    pub accel_deg_s2: f64,
    /// Time after a move before the arm stops swinging (200 ms).
    pub settle_ms: u64,
    /// Time for a lamp to reach full brightness after switching on (300 ms).
    pub warmup_ms: u64,
    /// Lowest and highest rotation the arm can reach, in degrees ([-185, 185]).
    pub travel_limits_deg: [f64; 2],
    /// Faults injected from the start (`btfrig rig-sim --fault` forms, e.g. `"flip-p:0.001"`);
    /// empty: a perfect rig. For soak tests and demonstrations.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<String>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            speedup: 1.0,
            rotation_speed_deg_s: 30.0,
            accel_deg_s2: 60.0,
            settle_ms: 200,
            warmup_ms: 300,
            travel_limits_deg: [-185.0, 185.0],
            faults: Vec::new(),
        }
    }
}

/// `[rig.geometry]`: the lamps in the rig frame (z up along the rotation axis, origin on the axis
/// at the object's centre height, angle 0 along +x).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometryConfig {
    /// z of each of the six lamp heights, indexed 0..5 as the firmware numbers them.
    pub lamp_heights_mm: Vec<f64>,
    /// Distance of the bulbs from the rotation axis.
    pub radius_mm: f64,
    /// [x, y] of the rotation axis in the rig frame (normally [0, 0]).
    pub axis_mm: [f64; 2],
    /// Radius of a bulb (with its holder), for the occlusion test.
    pub bulb_radius_mm: f64,
}

impl Default for GeometryConfig {
    fn default() -> Self {
        Self {
            lamp_heights_mm: vec![-250.0, 0.0, 250.0, 500.0, 750.0, 1000.0],
            radius_mm: 500.0,
            axis_mm: [0.0, 0.0],
            bulb_radius_mm: 20.0,
        }
    }
}
