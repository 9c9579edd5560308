//! The typed TOML configuration: rig port and simulated firmware, rig geometry, capture plan,
//! camera, object bounds, calibration in force and HTTP server. Loading rejects typos (unknown
//! fields), wrong types and bad values with an error naming the file, the field path and what is
//! wrong; every omitted field takes the default documented in `config/default.toml`.

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix3x4, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::Calibration;

mod parse_error;
mod validate;

use parse_error::{parse_error, render_parse};
use validate::check_projection_conflict;

/// Number of lamp heights on the rig (the length of the calibration's per-height intensities).
pub const HEIGHTS: usize = Calibration::IDENTITY.eta.len();

/// The documented default configuration, embedded in the binary.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");

/// Largest number of angles per height a plan may enumerate (guards against a tiny step).
pub const MAX_ANGLES_PER_HEIGHT: usize = 100_000;

/// Why a configuration could not be loaded.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read at all.
    #[error("cannot read config file {}: {source}", path.display())]
    Read {
        /// The file asked for.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The text is not TOML, or does not match the schema (unknown field, wrong type).
    #[error("{}", render_parse(origin, *location, field.as_deref(), message, excerpt.as_deref()))]
    Parse {
        /// The file name, or `<embedded default>` / `<string>`.
        origin: String,
        /// 1-based line and column of the offending text, when toml reports a span.
        location: Option<(usize, usize)>,
        /// Dotted path of the offending field (`rig.geometry.radius_mm`), when it can be found.
        field: Option<String>,
        /// What toml or serde said was wrong.
        message: String,
        /// The offending source line with a caret marker under the span.
        excerpt: Option<String>,
    },
    /// Well-formed, but a value is out of range or inconsistent.
    #[error("{origin}: {invalid}")]
    Invalid {
        /// The file name, or `<embedded default>` / `<string>`.
        origin: String,
        /// The first bad field found.
        invalid: ValidationError,
    },
}

/// One bad value: the dotted field path and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{field} {problem}")]
pub struct ValidationError {
    /// Dotted path, e.g. `rig.geometry.lamp_heights_mm`.
    pub field: String,
    /// Lowercase description, e.g. `must have 6 entries`.
    pub problem: String,
}

impl ValidationError {
    /// A validation error for `field`.
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// The rig connection, the simulated firmware and the rig's geometry.
    pub rig: RigConfig,
    /// Which positions a capture visits.
    pub plan: PlanConfig,
    /// How frames are taken and the camera's intrinsics and pose.
    pub camera: CameraConfig,
    /// Where the object is, for occlusion tests and framing.
    pub object: ObjectConfig,
    /// The rig-to-object calibration in force (eq 17, 18).
    pub calibration: CalibrationConfig,
    /// The HTTP service.
    pub server: ServerConfig,
}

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

/// Order in which a plan visits its positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanOrder {
    /// Each height's angles ascending.
    Ascending,
    /// Ascending on the first height, descending on the next, and so on: the arm never rewinds.
    Serpentine,
}

/// `[plan]`: which (height, angle) positions a capture visits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanConfig {
    /// Lamp height indices (0..5) used, in capture order.
    pub heights: Vec<usize>,
    /// First rotation angle (degrees, rig frame).
    pub start_deg: f64,
    /// Last rotation angle, inclusive when the step lands on it.
    pub stop_deg: f64,
    /// Rotation step.
    pub step_deg: f64,
    /// Extra clearance around a bulb when testing whether it blocks the camera's view.
    pub occlusion_margin_mm: f64,
    /// Visiting order of the angles on each height.
    pub order: PlanOrder,
    /// Positions captured even if they occlude, or off the angle grid.
    pub force_include: Vec<PositionRef>,
    /// Grid positions never captured.
    pub force_skip: Vec<PositionRef>,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            heights: vec![1, 2, 3],
            start_deg: -85.0,
            stop_deg: 85.0,
            step_deg: 5.0,
            occlusion_margin_mm: 5.0,
            order: PlanOrder::Serpentine,
            force_include: Vec::new(),
            force_skip: Vec::new(),
        }
    }
}

impl PlanConfig {
    /// The angle grid: `start + i step` for every `i` with the angle at most `stop`.
    pub fn angles(&self) -> Vec<f64> {
        let span = (self.stop_deg - self.start_deg) / self.step_deg;
        if !(span.is_finite() && span >= 0.0) {
            return Vec::new();
        }
        let n = ((span + 1e-9).floor() as usize)
            .saturating_add(1)
            .min(MAX_ANGLES_PER_HEIGHT + 1);
        (0..n)
            .map(|i| self.start_deg + i as f64 * self.step_deg)
            .collect()
    }
}

/// A (height index, angle) position named in an override list.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionRef {
    /// Lamp height index 0..5.
    pub height: usize,
    /// Rotation angle in degrees.
    pub angle_deg: f64,
}

/// Where the camera's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraBackend {
    /// Rendered from a synthetic scene (tests, demo).
    Synthetic,
    /// An external program writes each frame (e.g. gphoto2).
    Command,
    /// Frames appear in a watched directory (a tethering tool saves them).
    Watch,
}

/// How pixel values relate to radiance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Response {
    /// Values proportional to radiance (raw or linear TIFF).
    Linear,
    /// sRGB-encoded (typical JPEG/PNG from a camera); linearised before fitting.
    Srgb,
}

/// `[camera.command]`: the external capture program.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CommandCameraConfig {
    /// Program and arguments, split on whitespace (no shell); `{path}` becomes the frame's file.
    pub template: String,
    /// How long one capture may take before it is killed.
    pub timeout_s: f64,
    /// How many times a failed capture is retried.
    pub retries: u32,
}

impl Default for CommandCameraConfig {
    fn default() -> Self {
        Self {
            template: "gphoto2 --capture-image-and-download --force-overwrite --filename {path}"
                .into(),
            timeout_s: 30.0,
            retries: 2,
        }
    }
}

/// `[camera.watch]`: a directory into which another tool saves frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WatchCameraConfig {
    /// Directory watched for new image files.
    pub dir: PathBuf,
    /// How long to wait for a new frame after the trigger.
    pub timeout_s: f64,
}

impl Default for WatchCameraConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("incoming"),
            timeout_s: 30.0,
        }
    }
}

/// Which synthetic scene is rendered (`crate::synth::shapes` and `textures`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneKind {
    /// A sphere, one glaze.
    Sphere,
    /// A pot-like surface of revolution (belly and neck), one glaze.
    Vase,
    /// A gently bumpy tile facing the camera, one glaze.
    Tile,
    /// The vase with two glazes (two specular bases).
    TwoGlaze,
}

/// How far the true rig calibration of a synthetic scene is from the one in force.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CalibrationError {
    /// The true calibration is the one in force.
    None,
    /// A seeded paper-like offset: ~1% scale, ~1.5 deg rotation, ~20 mm, eta +-10%.
    Paper,
}

/// How the synthetic range finder's initial distance map departs from the truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RangeNoiseKind {
    /// The exact distances.
    None,
    /// A smooth ~1 mm low-frequency error plus 0.3 mm white noise.
    Paper,
}

/// `[camera.synthetic]`: the scene of the `synthetic` backend. The same values give
/// byte-identical frames for the same positions, whatever order they are taken in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SyntheticCameraConfig {
    /// Which shape and material set.
    pub scene: SceneKind,
    /// Seeds textures, the true calibration offset, range noise and image noise.
    pub seed: u64,
    /// Distance of the true calibration from the one in force.
    pub calibration_error: CalibrationError,
    /// Error model of the initial distance map (`range.npy`).
    pub range_noise: RangeNoiseKind,
    /// Punch a few NaN holes into the range map (a range finder's dropouts).
    pub range_holes: bool,
    /// Add a few large outliers to the range map.
    pub range_spikes: bool,
    /// Render cast shadows (the model has none, so the fit is no longer exact at the truth).
    pub cast_shadows: bool,
    /// The calibration the simulated rig's TRUE calibration derives from (with
    /// `calibration_error`); absent: `[calibration]`. The calibration loop sets it to the
    /// config's `[calibration]` when it replaces the calibration in force with a refined one,
    /// so the simulated rig stays the same physical rig across captures.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rig_calibration: Option<CalibrationConfig>,
}

impl Default for SyntheticCameraConfig {
    fn default() -> Self {
        Self {
            scene: SceneKind::Vase,
            seed: 1,
            calibration_error: CalibrationError::Paper,
            range_noise: RangeNoiseKind::Paper,
            range_holes: false,
            range_spikes: false,
            cast_shadows: false,
            rig_calibration: None,
        }
    }
}

/// `[camera]`: frame source, pixel format, intrinsics and pose. Plain data: the Camera type is
/// built from it elsewhere. Positions are in the object frame (mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Frame source.
    pub backend: CameraBackend,
    /// Options of the `command` backend.
    pub command: CommandCameraConfig,
    /// Options of the `watch` backend.
    pub watch: WatchCameraConfig,
    /// The scene the `synthetic` backend (and `btfrig synth`) renders.
    pub synthetic: SyntheticCameraConfig,
    /// Bits per channel of the frames, 8 or 16.
    pub bit_depth: u8,
    /// Tone curve of the frames.
    pub response: Response,
    /// Raw value at or above which a sample is saturated and not used (paper: saturated
    /// observations are dropped).
    pub saturation_level: u32,
    /// Exposure time (s) recorded with each frame; the synthetic backend scales radiance by it.
    pub exposure_s: f64,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length in pixels along x.
    pub fx: f64,
    /// Focal length in pixels along y.
    pub fy: f64,
    /// Principal point x (pixels, 0 = left edge of the first pixel's centre).
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Camera centre.
    pub eye_mm: [f64; 3],
    /// Point the optical axis goes through.
    pub target_mm: [f64; 3],
    /// Direction that appears up in the image.
    pub up: [f64; 3],
    /// An explicit 3x4 projection `P = K [R | t]` (rows); replaces fx..up when given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub projection: Option<[[f64; 4]; 3]>,
}

/// Keys of `[camera]` that an explicit `projection` replaces.
const POSE_KEYS: [&str; 7] = ["fx", "fy", "cx", "cy", "eye_mm", "target_mm", "up"];

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            backend: CameraBackend::Synthetic,
            command: CommandCameraConfig::default(),
            watch: WatchCameraConfig::default(),
            synthetic: SyntheticCameraConfig::default(),
            bit_depth: 8,
            response: Response::Linear,
            saturation_level: 255,
            exposure_s: 1.0,
            width: 640,
            height: 480,
            fx: 1300.0,
            fy: 1300.0,
            cx: 319.5,
            cy: 239.5,
            eye_mm: [1000.0, 0.0, 0.0],
            target_mm: [0.0, 0.0, 0.0],
            up: [0.0, 0.0, 1.0],
            projection: None,
        }
    }
}

impl CameraConfig {
    /// The camera centre: `eye_mm`, or `-R⁻¹ t` of the explicit projection (eq 12). NaN when
    /// the projection's left 3x3 is singular (which `validate` rejects).
    pub fn eye(&self) -> Vector3<f64> {
        match &self.projection {
            None => Vector3::from(self.eye_mm),
            Some(p) => {
                let m = Matrix3x4::from_fn(|r, c| p[r][c]);
                let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
                let t = m.column(3).into_owned();
                r.lu().solve(&(-t)).unwrap_or(Vector3::repeat(f64::NAN))
            }
        }
    }

    /// The 3x4 projection `P = K [R | -R eye]` (OpenCV axes: x right, y down, z forward), or
    /// the explicit `projection` when given.
    pub fn projection_matrix(&self) -> Matrix3x4<f64> {
        if let Some(p) = &self.projection {
            return Matrix3x4::from_fn(|r, c| p[r][c]);
        }
        let eye = Vector3::from(self.eye_mm);
        let forward = (Vector3::from(self.target_mm) - eye).normalize();
        let right = forward.cross(&Vector3::from(self.up)).normalize();
        let down = forward.cross(&right);
        let rot = Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
        let k = Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0);
        let mut rt = Matrix3x4::zeros();
        rt.fixed_view_mut::<3, 3>(0, 0).copy_from(&rot);
        rt.set_column(3, &(-rot * eye));
        k * rt
    }
}

/// `[object]`: a bounding sphere of the object, in the object frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectConfig {
    /// Centre of the bounding sphere.
    pub centre_mm: [f64; 3],
    /// Radius of the bounding sphere.
    pub radius_mm: f64,
    /// The object's mask (a grey PNG of the camera's size, white on the object), copied into
    /// each captured session; without one the whole image counts as the object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask: Option<PathBuf>,
    /// The initial shape (range finder data: distance along each pixel's ray, mm, as a float32
    /// `.npy` of shape [height, width], NaN where unknown), copied into each captured session.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range: Option<PathBuf>,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            centre_mm: [0.0; 3],
            radius_mm: 100.0,
            mask: None,
            range: None,
        }
    }
}

/// `[calibration]`: the calibration in force, as in `geometry::Calibration` (eq 17, 18).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Non-unit quaternion, scalar first.
    pub q: [f64; 4],
    /// Translation (mm, object frame).
    pub t: [f64; 3],
    /// Relative intensity per lamp height.
    pub eta: [f64; HEIGHTS],
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Calibration::IDENTITY.into()
    }
}

impl From<Calibration> for CalibrationConfig {
    fn from(c: Calibration) -> Self {
        Self {
            q: c.q,
            t: c.t,
            eta: c.eta,
        }
    }
}

impl CalibrationConfig {
    /// The calibration these values describe.
    pub fn calibration(&self) -> Calibration {
        Calibration {
            q: self.q,
            t: self.t,
            eta: self.eta,
        }
    }
}

/// `[server]`: the HTTP service (data only for now).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address and port to listen on.
    pub listen: String,
    /// Bearer token required by the API; `BTFRIG_TOKEN` overrides it; none: one is generated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// Where the scan queue and results are kept.
    pub state_dir: PathBuf,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            token: None,
            state_dir: PathBuf::from("btfrig-state"),
        }
    }
}

impl Config {
    /// Read, parse and validate a config file.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parse and validate TOML text (errors name the origin `<string>`).
    pub fn from_toml_str(s: &str) -> Result<Config, ConfigError> {
        Self::parse(s, "<string>")
    }

    /// The documented default: simulated rig, synthetic camera, a paper-sized plan.
    pub fn embedded_default() -> Result<Config, ConfigError> {
        Self::parse(DEFAULT_TOML, "<embedded default>")
    }

    /// Parse and validate `s`, naming `origin` in errors.
    pub fn parse(s: &str, origin: &str) -> Result<Config, ConfigError> {
        let config: Config = toml::from_str(s).map_err(|e| parse_error(s, origin, &e))?;
        check_projection_conflict(s).map_err(|invalid| ConfigError::Invalid {
            origin: origin.to_string(),
            invalid,
        })?;
        config.validate().map_err(|invalid| ConfigError::Invalid {
            origin: origin.to_string(),
            invalid,
        })?;
        Ok(config)
    }

    /// The calibration in force.
    pub fn calibration(&self) -> Calibration {
        self.calibration.calibration()
    }

    /// Lamp z (rig frame) of height index `h`, if it exists.
    pub fn lamp_height_mm(&self, h: usize) -> Option<f64> {
        self.rig.geometry.lamp_heights_mm.get(h).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn err_of(s: &str) -> String {
        match Config::from_toml_str(s) {
            Ok(_) => panic!("config was accepted:\n{s}"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn embedded_default_parses_validates_and_matches_code_defaults() {
        let c = Config::embedded_default().expect("default.toml must load");
        assert_eq!(
            c,
            Config::default(),
            "default.toml and Default impls differ"
        );
        // An empty file means every default.
        assert_eq!(Config::from_toml_str("").expect("empty"), Config::default());
    }

    #[test]
    fn example_lab_parses_and_validates() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/example-lab.toml");
        let c = Config::load(path).expect("example-lab.toml must load");
        assert_eq!(c.rig.port, "/dev/ttyUSB0");
        assert!(!c.rig.is_simulated());
        assert_eq!(c.camera.backend, CameraBackend::Command);
        assert!(c.camera.command.template.starts_with("gphoto2"));
    }

    #[test]
    fn malformed_toml_names_file_and_line() {
        let e = err_of("[rig]\nport = \"sim\"\nbaud = = 3\n");
        assert!(e.starts_with("<string>:3:"), "{e}");
        assert!(e.contains("baud = = 3"), "excerpt missing: {e}");
    }

    #[test]
    fn unknown_field_names_its_path() {
        let e = err_of("[rig.geometry]\nradius_mm = 400.0\nbulb_radus_mm = 20.0\n");
        assert!(e.contains("rig.geometry.bulb_radus_mm"), "{e}");
        assert!(e.contains("unknown field"), "{e}");
        assert!(e.contains(":3:1"), "{e}");
        let e = err_of("[plann]\nstep_deg = 5.0\n");
        assert!(e.contains("plann") && e.contains("unknown field"), "{e}");
    }

    #[test]
    fn wrong_type_names_its_path() {
        let e = err_of("[rig.geometry]\nradius_mm = \"big\"\n");
        assert!(e.contains("rig.geometry.radius_mm"), "{e}");
        assert!(e.contains("invalid type"), "{e}");
        let e = err_of("[[plan.force_skip]]\nheight = 1\nangle_deg = \"zero\"\n");
        assert!(e.contains("plan.force_skip[0].angle_deg"), "{e}");
    }

    #[test]
    fn non_finite_values_are_rejected() {
        let e = err_of("[object]\nradius_mm = nan\n");
        assert!(
            e.contains("object.radius_mm must be a finite number"),
            "{e}"
        );
        let e = err_of("[camera]\neye_mm = [1000.0, inf, 0.0]\n");
        assert!(
            e.contains("camera.eye_mm[1] must be a finite number"),
            "{e}"
        );
        let e = err_of("[calibration]\nq = [1.0, 0.0, -inf, 0.0]\n");
        assert!(e.contains("calibration.q[2] is not finite"), "{e}");
        let e = err_of("[plan]\nstart_deg = -inf\n");
        assert!(e.contains("plan.start_deg must be a finite number"), "{e}");
    }

    #[test]
    fn five_lamp_heights_are_rejected() {
        let e = err_of("[rig.geometry]\nlamp_heights_mm = [0.0, 100.0, 200.0, 300.0, 400.0]\n");
        assert!(
            e.contains("rig.geometry.lamp_heights_mm must have 6 entries"),
            "{e}"
        );
        assert!(e.contains("found 5"), "{e}");
    }

    #[test]
    fn zero_or_negative_step_is_rejected() {
        let e = err_of("[plan]\nstep_deg = 0.0\n");
        assert!(e.contains("plan.step_deg must be > 0"), "{e}");
        let e = err_of("[plan]\nstep_deg = -5.0\n");
        assert!(e.contains("plan.step_deg must be > 0"), "{e}");
    }

    #[test]
    fn height_index_out_of_range_is_rejected() {
        let e = err_of("[plan]\nheights = [1, 7]\n");
        assert!(e.contains("plan.heights[1] (7) is out of range"), "{e}");
        let e = err_of("[[plan.force_include]]\nheight = 6\nangle_deg = 0.0\n");
        assert!(e.contains("plan.force_include[0].height (6)"), "{e}");
        let e = err_of("[plan]\nheights = [2, 2]\n");
        assert!(e.contains("plan.heights[1] repeats height 2"), "{e}");
    }

    #[test]
    fn camera_intrinsics_nonsense_is_rejected() {
        let e = err_of("[camera]\nfx = 0.0\n");
        assert!(e.contains("camera.fx must be > 0"), "{e}");
        let e = err_of("[camera]\nwidth = 0\n");
        assert!(e.contains("camera.width must be > 0"), "{e}");
        let e = err_of("[camera]\ncx = 900.0\n");
        assert!(
            e.contains("camera.cx") && e.contains("inside the image"),
            "{e}"
        );
        let e = err_of("[camera]\nup = [-1.0, 0.0, 0.0]\n");
        assert!(e.contains("camera.up") && e.contains("parallel"), "{e}");
        let e = err_of("[camera]\nbit_depth = 12\n");
        assert!(e.contains("camera.bit_depth must be 8 or 16"), "{e}");
        let e = err_of("[camera]\nsaturation_level = 300\n");
        assert!(
            e.contains("camera.saturation_level must be in 1..=255"),
            "{e}"
        );
        let e =
            err_of("[camera]\nbackend = \"command\"\n[camera.command]\ntemplate = \"gphoto2\"\n");
        assert!(
            e.contains("camera.command.template must contain {path}"),
            "{e}"
        );
        let e = err_of("[camera]\nbackend = \"webcam\"\n");
        assert!(
            e.contains("camera.backend") && e.contains("unknown variant"),
            "{e}"
        );
        let e = err_of("[camera]\neye_mm = [50.0, 0.0, 0.0]\n");
        assert!(e.contains("inside the object's bounding sphere"), "{e}");
    }

    #[test]
    fn other_ranges_are_rejected() {
        let e = err_of("[plan]\nstart_deg = 10.0\nstop_deg = -10.0\n");
        assert!(e.contains("plan.stop_deg must be >= plan.start_deg"), "{e}");
        let e = err_of("[plan]\nstop_deg = 190.0\n");
        assert!(
            e.contains("plan.stop_deg (190) is outside rig.sim.travel_limits_deg"),
            "{e}"
        );
        let e = err_of("[server]\nlisten = \"localhost\"\n");
        assert!(e.contains("server.listen"), "{e}");
        let e = err_of("[calibration]\neta = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]\n");
        assert!(
            e.contains("calibration.eta[2] must be finite and > 0"),
            "{e}"
        );
    }

    #[test]
    fn load_names_the_file() {
        let dir = std::env::temp_dir().join(format!("btfrig-config-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("bad.toml");
        std::fs::write(&path, "[plan]\nstep_deg = 0\n").expect("write");
        let e = Config::load(&path).expect_err("must fail").to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        assert!(e.contains("plan.step_deg"), "{e}");
        let missing = dir.join("missing.toml");
        let e = Config::load(&missing).expect_err("must fail").to_string();
        assert!(
            e.contains("cannot read config file") && e.contains("missing.toml"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn look_at_projection_maps_target_to_principal_point_and_round_trips_eye() {
        let cam = CameraConfig {
            eye_mm: [800.0, 300.0, 200.0],
            target_mm: [10.0, -20.0, 5.0],
            ..CameraConfig::default()
        };
        let p = cam.projection_matrix();
        let x = p * nalgebra::Vector4::new(10.0, -20.0, 5.0, 1.0);
        assert!((x.x / x.z - cam.cx).abs() < 1e-9 && (x.y / x.z - cam.cy).abs() < 1e-9);
        assert!(x.z > 0.0, "target must be in front of the camera");
        // A point above the target appears higher in the image (smaller v).
        let above = p * nalgebra::Vector4::new(10.0, -20.0, 55.0, 1.0);
        assert!(above.y / above.z < cam.cy);
        let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| p[(r, c)]));
        let explicit = CameraConfig {
            projection: Some(rows),
            ..CameraConfig::default()
        };
        assert!((explicit.eye() - Vector3::new(800.0, 300.0, 200.0)).norm() < 1e-9);
    }

    #[test]
    fn projection_conflicting_with_pose_is_rejected() {
        // K [I | (0, 0, 1000)]: the camera centre is at z = -1000.
        let proj = "projection = [[1800.0, 0.0, 319.5, 319500.0], [0.0, 1800.0, 239.5, 239500.0], \
                    [0.0, 0.0, 1.0, 1000.0]]\n";
        let ok = Config::from_toml_str(&format!("[camera]\n{proj}")).expect("projection alone");
        assert!((ok.camera.eye() - Vector3::new(0.0, 0.0, -1000.0)).norm() < 1e-9);
        let e = err_of(&format!("[camera]\n{proj}eye_mm = [1.0, 2.0, 3.0]\n"));
        assert!(
            e.contains("camera.projection conflicts with camera.eye_mm"),
            "{e}"
        );
        let e = err_of("[camera]\nprojection = [[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]]\n");
        assert!(
            e.contains("camera.projection has a singular left 3x3"),
            "{e}"
        );
    }

    #[test]
    fn serialised_default_round_trips() {
        let text = toml::to_string(&Config::default()).expect("serialise");
        assert_eq!(
            Config::from_toml_str(&text).expect("reparse"),
            Config::default()
        );
    }
}
