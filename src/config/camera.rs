//! `[camera]`: frame source, pixel format, intrinsics and pose (and the synthetic scene).

use std::path::PathBuf;

use nalgebra::{Matrix3, Matrix3x4, Vector3};
use serde::{Deserialize, Serialize};

use super::CalibrationConfig;
use crate::model::{DiffuseLaw, LobeKind};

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
    /// Program and arguments, split on whitespace (no shell); `{path}` becomes the frame's file,
    /// `{exposure_s}` the exposure time in seconds (`0.125`) and `{shutter}` the same as a
    /// camera writes it (`1/8`; `2` for two seconds): run once per exposure of `exposures_s`.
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
    /// A harder start: ~1.5% scale, ~2.5 deg rotation, ~28 mm, eta +-15% (lamps ~37 mm off, median over the plan).
    Hard,
}

/// How the synthetic range finder's initial distance map departs from the truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RangeNoiseKind {
    /// The exact distances.
    None,
    /// A smooth ~1 mm low-frequency error plus 0.3 mm white noise.
    Paper,
    /// Twice the paper's error: ~2 mm smooth plus 0.6 mm white (initial normals ~20 deg off).
    Hard,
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
    /// Render cast shadows: an observation whose lamp the object hides is dark (the fit drops
    /// such observations). Default on; off renders the scenes made before it was.
    pub cast_shadows: bool,
    /// The glazes' specular lobe: `gaussian` (eq 2, the default), or the microfacet `ggx` or
    /// `beckmann` with a dielectric's Fresnel (`f0 = 0.04`) and the same `rho`.
    #[serde(skip_serializing_if = "LobeKind::is_gaussian")]
    pub lobe: LobeKind,
    /// The diffuse law: `lambert` (eq 2, the default) or `fresnel` (a diffuse body under a
    /// dielectric coat, see `fit --diffuse`).
    #[serde(skip_serializing_if = "DiffuseLaw::is_lambert")]
    pub diffuse_law: DiffuseLaw,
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
            cast_shadows: true,
            lobe: LobeKind::Gaussian,
            diffuse_law: DiffuseLaw::Lambert,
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
    /// The exposure times (s) taken at every position, in this order, all with the lamp lit in
    /// one settle (a bracket); the first is the reference exposure, the one `frames[].file`
    /// holds and the fit reads. One entry (the default) is a single exposure. `exposure_s = X`
    /// is accepted for `exposures_s = [X]`. The synthetic backend scales radiance by each.
    #[serde(alias = "exposure_s", deserialize_with = "one_or_many")]
    pub exposures_s: Vec<f64>,
    /// Read noise of one exposure: its standard deviation in 8-bit units of the raw value.
    /// With `shot_noise` it weighs a bracket's exposures in the fit (only their ratio matters).
    pub read_noise: f64,
    /// Photon (shot) noise: the variance added per 8-bit unit of raw signal (0: read noise
    /// only, as the synthetic camera has).
    pub shot_noise: f64,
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
pub(super) const POSE_KEYS: [&str; 7] = ["fx", "fy", "cx", "cy", "eye_mm", "target_mm", "up"];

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
            exposures_s: vec![1.0],
            read_noise: 2.0,
            shot_noise: 0.0,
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

/// The placeholders of `[camera.command] template` that become the exposure being taken:
/// `{exposure_s}` in seconds (`0.125`), `{shutter}` as cameras write it (`1/8`, `2`).
pub const EXPOSURE_PLACEHOLDERS: [&str; 2] = ["{exposure_s}", "{shutter}"];

/// Most exposures a bracket may list.
pub const MAX_EXPOSURES: usize = 16;

/// `exposures_s`: one number (a single exposure, as `exposure_s` always was) or a list.
fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged, expecting = "an exposure time in seconds or a list of them")]
    enum OneOrMany {
        One(f64),
        Many(Vec<f64>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(x) => vec![x],
        OneOrMany::Many(v) => v,
    })
}

impl CameraConfig {
    /// The reference exposure (s): the first of `exposures_s` (`frames[].file`), whose scale
    /// the fit works in; 1 s if the list is empty (which `validate` rejects).
    pub fn reference_exposure(&self) -> f64 {
        self.exposures_s.first().copied().unwrap_or(1.0)
    }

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
