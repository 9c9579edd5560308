//! The session manifest `session.json` (docs/session-format.md, version 2; version 1 is read
//! too): serde types, loading with validation that names the bad field, and saving (atomically).

use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;

/// The format version this build writes. Version 2 added exposure brackets (`frames[].bracket`,
/// `camera.exposures_s`); a version 1 manifest is the same without them and is read as it is.
pub const FORMAT_VERSION: u32 = 2;

/// The oldest format version this build reads.
pub const OLDEST_FORMAT_VERSION: u32 = 1;

/// File name of the manifest inside a session directory.
pub const MANIFEST: &str = "session.json";

/// Most positions a plan, and frames a session, may have: the fit numbers frames in 16 bits.
pub const MAX_FRAMES: usize = u16::MAX as usize;

/// Longest image side, in pixels.
pub const MAX_SIDE: u32 = 16_384;

/// Most pixels of an image (64 Mi: a frame decodes to 4 bytes a pixel or more).
pub const MAX_PIXELS: u64 = 1 << 26;

/// The first of `camera.width`, `camera.height` out of bounds, as (field, why).
pub fn check_image_size(width: u32, height: u32) -> Result<(), (&'static str, String)> {
    for (field, v) in [("camera.width", width), ("camera.height", height)] {
        if v == 0 || v > MAX_SIDE {
            return Err((field, format!("({v}) must be in 1..={MAX_SIDE} pixels")));
        }
    }
    let pixels = u64::from(width) * u64::from(height);
    if pixels > MAX_PIXELS {
        return Err((
            "camera.width",
            format!("{width}x{height} is {pixels} pixels, more than {MAX_PIXELS}"),
        ));
    }
    Ok(())
}

/// Why a session could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid JSON: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{path}: format_version {found} is not supported (this build reads 1 to {supported})")]
    Version {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    #[error("{path}: {field}: {why}")]
    Invalid {
        path: PathBuf,
        field: String,
        why: String,
    },
}

/// The camera as recorded: a 3x4 projection in pixel units (eq 12) and the sensor's encoding.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraRecord {
    pub width: u32,
    pub height: u32,
    /// Rows of `P = [R | t]`.
    pub projection: [[f64; 4]; 3],
    /// 8 or 16; `None` means "whatever the files are" (they must agree).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bit_depth: Option<u8>,
    #[serde(default)]
    pub response: Response,
    /// Values at or above this are saturated and unused; default full scale of the bit depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub saturation: Option<u32>,
    /// The reference exposure (s): every frame's `file` was taken with it (unless the frame's
    /// own `exposure_s` says otherwise; the fit then scales its values to this one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_s: Option<f64>,
    /// The bracket every position was taken with, in order, `exposure_s` first (version 2;
    /// absent for a single exposure).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposures_s: Option<Vec<f64>>,
    /// Read noise of one exposure (standard deviation, 8-bit units of the raw value); with
    /// `shot_noise` it weighs a bracket's exposures in the fit. Absent: read noise only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub read_noise: Option<f64>,
    /// Variance per 8-bit unit of raw signal (photon noise); absent: 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shot_noise: Option<f64>,
}

/// A further exposure of a bracketed frame (version 2), taken in the same settle with the same
/// lamp as its frame's `file`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BracketRecord {
    /// Exposure time (s).
    pub exposure_s: f64,
    /// Image path relative to the session directory.
    pub file: String,
    /// Hex SHA-256 of the file, checked on resume (and by `replay`) when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
}

/// How stored pixel values map to linear radiance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Response {
    #[default]
    Linear,
    Srgb,
}

/// The rig geometry as recorded (informational for the fit; lights are per frame).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigRecord {
    pub lamp_heights_mm: [f64; HEIGHTS],
    pub radius_mm: f64,
    #[serde(default)]
    pub axis_mm: [f64; 2],
    #[serde(default)]
    pub bulb_radius_mm: f64,
    /// The firmware's HELLO identification, when captured on a rig.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub firmware: Option<String>,
}

/// The object as configured (`[object]`): the fit without a range map takes its scale from the
/// centre's distance to the camera (docs/session-format.md).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectRecord {
    /// Centre of the object's bounding sphere, object frame (mm).
    pub centre_mm: [f64; 3],
    /// Its radius (mm), informational.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius_mm: Option<f64>,
}

impl ObjectRecord {
    /// The record of a (validated) config's `[object]`.
    pub fn from_config(o: &crate::config::ObjectConfig) -> ObjectRecord {
        ObjectRecord {
            centre_mm: o.centre_mm,
            radius_mm: Some(o.radius_mm),
        }
    }
}

impl RigRecord {
    /// The record of a (validated) config's rig geometry.
    pub fn from_geometry(g: &crate::config::GeometryConfig) -> RigRecord {
        RigRecord {
            lamp_heights_mm: std::array::from_fn(|i| {
                g.lamp_heights_mm.get(i).copied().unwrap_or(0.0)
            }),
            radius_mm: g.radius_mm,
            axis_mm: g.axis_mm,
            bulb_radius_mm: g.bulb_radius_mm,
            firmware: None,
        }
    }
}

/// `camera.exposures_s` as a manifest records it: the list for a bracket, nothing for a single
/// exposure (whose `camera.exposure_s` says it all, as in version 1).
pub fn recorded_bracket(exposures_s: &[f64]) -> Option<Vec<f64>> {
    (exposures_s.len() > 1).then(|| exposures_s.to_vec())
}

/// The manifest's plan: every position of `plan`.
pub fn planned(plan: &crate::rig::plan::Plan) -> Vec<PlannedPosition> {
    plan.positions
        .iter()
        .map(|p| PlannedPosition {
            index: p.index,
            height: p.height,
            angle_deg: p.angle_deg,
            light_rig: p.light_rig,
            light_object: p.light_object,
        })
        .collect()
}

/// One planned position (captured or not).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannedPosition {
    pub index: usize,
    pub height: usize,
    pub angle_deg: f64,
    pub light_rig: [f64; 3],
    pub light_object: [f64; 3],
}

/// One captured frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameRecord {
    /// Position index in the plan; unique within the session.
    pub index: usize,
    /// Image path relative to the session directory.
    pub file: String,
    /// Lamp height index 0..5 (selects eta).
    pub height: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub light_rig: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub light_object: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub started: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub captured: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exposure_s: Option<f64>,
    /// Hex SHA-256 of the file, checked on resume and fit when present.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flags: Vec<String>,
    /// The position's other exposures, in the order taken after `file` (version 2; empty for
    /// a single exposure). A position is listed only once every exposure is on disk.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bracket: Vec<BracketRecord>,
}

/// One image of a frame: the reference (`file`) or one of its `bracket`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExposureFile<'a> {
    /// Exposure time (s), when recorded.
    pub exposure_s: Option<f64>,
    pub file: &'a str,
    pub sha256: Option<&'a str>,
}

/// `session.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    #[serde(default)]
    pub name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    pub camera: CameraRecord,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rig: Option<RigRecord>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<ObjectRecord>,
    #[serde(default)]
    pub calibration: Calibration,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub plan: Vec<PlannedPosition>,
    pub mask: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<String>,
    #[serde(default)]
    pub frames: Vec<FrameRecord>,
    #[serde(default = "yes")]
    pub complete: bool,
}

fn yes() -> bool {
    true
}

impl Manifest {
    /// Reads and validates `dir/session.json`.
    pub fn load(dir: &Path) -> Result<Manifest, SessionError> {
        let path = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path).map_err(|source| SessionError::Io {
            path: path.clone(),
            source,
        })?;
        Self::from_json(&text, &path)
    }

    /// Parses and validates manifest text; `path` names the file in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<Manifest, SessionError> {
        let path = path.to_path_buf();
        // Look at the version first so that a newer file gets a version error, not a field error.
        #[derive(Deserialize)]
        struct Version {
            format_version: Option<u32>,
        }
        let version: Version = serde_json::from_str(text).map_err(|source| SessionError::Json {
            path: path.clone(),
            source,
        })?;
        match version.format_version {
            Some(OLDEST_FORMAT_VERSION..=FORMAT_VERSION) => {}
            Some(found) => {
                return Err(SessionError::Version {
                    path,
                    found,
                    supported: FORMAT_VERSION,
                })
            }
            None => {
                return Err(SessionError::Invalid {
                    path,
                    field: "format_version".into(),
                    why: "missing".into(),
                })
            }
        }
        // The JSON is well formed (the version parsed): a type error names its field's path.
        let mut de = serde_json::Deserializer::from_str(text);
        let manifest: Manifest =
            serde_path_to_error::deserialize(&mut de).map_err(|e| SessionError::Invalid {
                path: path.clone(),
                field: e.path().to_string(),
                why: e.inner().to_string(),
            })?;
        manifest.validate(&path)?;
        Ok(manifest)
    }

    /// Writes `dir/session.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<(), SessionError> {
        let path = dir.join(MANIFEST);
        let mut text = serde_json::to_string_pretty(self).map_err(|source| SessionError::Json {
            path: path.clone(),
            source,
        })?;
        text.push('\n');
        super::atomic::write_atomic(&path, text.as_bytes())
            .map_err(|source| SessionError::Io { path, source })
    }

    /// Checks every field a reader relies on; `path` names the file in errors.
    pub fn validate(&self, path: &Path) -> Result<(), SessionError> {
        let invalid = |field: String, why: String| SessionError::Invalid {
            path: path.to_path_buf(),
            field,
            why,
        };
        let cam = &self.camera;
        check_image_size(cam.width, cam.height)
            .map_err(|(field, why)| invalid(field.into(), why))?;
        for (field, n) in [("frames", self.frames.len()), ("plan", self.plan.len())] {
            if n > MAX_FRAMES {
                return Err(invalid(
                    field.into(),
                    format!("has {n} entries, at most {MAX_FRAMES} are supported"),
                ));
            }
        }
        let mut planned = std::collections::HashSet::new();
        for (i, p) in self.plan.iter().enumerate() {
            let field = |name: &str| format!("plan[{i}].{name}");
            if !planned.insert(p.index) {
                return Err(invalid(
                    field("index"),
                    format!("index {} appears twice", p.index),
                ));
            }
            if p.height >= HEIGHTS {
                return Err(invalid(
                    field("height"),
                    format!("{} is not a lamp height index 0..{}", p.height, HEIGHTS - 1),
                ));
            }
            let finite = p.angle_deg.is_finite()
                && p.light_rig
                    .iter()
                    .chain(&p.light_object)
                    .all(|v| v.is_finite());
            if !finite {
                return Err(invalid(
                    field("angle_deg"),
                    "angle or light not finite".into(),
                ));
            }
        }
        for (r, row) in cam.projection.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(invalid(
                        format!("camera.projection[{r}][{c}]"),
                        "not finite".into(),
                    ));
                }
            }
        }
        let r = nalgebra::Matrix3::from_fn(|i, j| cam.projection[i][j]);
        if r.determinant().abs() < 1e-12 * r.norm().powi(3).max(1e-300) {
            return Err(invalid(
                "camera.projection".into(),
                "its left 3x3 block is singular".into(),
            ));
        }
        check_exposures(self, &invalid)?;
        if let Some(depth) = cam.bit_depth {
            if depth != 8 && depth != 16 {
                return Err(invalid("camera.bit_depth".into(), "must be 8 or 16".into()));
            }
        }
        self.calibration
            .validate()
            .map_err(|why| invalid("calibration".into(), why))?;
        if let Some(o) = &self.object {
            if !o.centre_mm.iter().all(|v| v.is_finite()) {
                return Err(invalid("object.centre_mm".into(), "not finite".into()));
            }
            if o.radius_mm.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
                return Err(invalid(
                    "object.radius_mm".into(),
                    "must be finite and > 0".into(),
                ));
            }
        }
        check_relative(&self.mask).map_err(|why| invalid("mask".into(), why))?;
        if let Some(range) = &self.range {
            check_relative(range).map_err(|why| invalid("range".into(), why))?;
        }
        if let Some(truth) = &self.truth {
            check_relative(truth).map_err(|why| invalid("truth".into(), why))?;
        }
        let mut seen = std::collections::HashSet::new();
        for (i, frame) in self.frames.iter().enumerate() {
            let field = |name: &str| format!("frames[{i}].{name}");
            check_relative(&frame.file).map_err(|why| invalid(field("file"), why))?;
            if !seen.insert(frame.index) {
                return Err(invalid(
                    field("index"),
                    format!("index {} appears twice", frame.index),
                ));
            }
            if frame.height >= HEIGHTS {
                return Err(invalid(
                    field("height"),
                    format!(
                        "{} is not a lamp height index 0..{}",
                        frame.height,
                        HEIGHTS - 1
                    ),
                ));
            }
            if frame.light_rig.is_none() && frame.light_object.is_none() {
                return Err(invalid(
                    field("light_object"),
                    "a frame needs light_object or light_rig".into(),
                ));
            }
            for (name, l) in [
                ("light_rig", frame.light_rig),
                ("light_object", frame.light_object),
            ] {
                if l.is_some_and(|l| l.iter().any(|v| !v.is_finite())) {
                    return Err(invalid(field(name), "not finite".into()));
                }
            }
        }
        Ok(())
    }
}

/// The exposure fields: positive finite times, `camera.exposures_s` beginning with
/// `camera.exposure_s`, brackets only from version 2 on, each bracket file a distinct path.
fn check_exposures(
    m: &Manifest,
    invalid: &dyn Fn(String, String) -> SessionError,
) -> Result<(), SessionError> {
    let time = |field: String, e: f64| {
        if e.is_finite() && e > 0.0 {
            Ok(())
        } else {
            Err(invalid(
                field,
                format!("must be a finite time > 0 s, found {e}"),
            ))
        }
    };
    if let Some(e) = m.camera.exposure_s {
        time("camera.exposure_s".into(), e)?;
    }
    if let Some(list) = &m.camera.exposures_s {
        for (i, &e) in list.iter().enumerate() {
            time(format!("camera.exposures_s[{i}]"), e)?;
        }
        match (list.first(), m.camera.exposure_s) {
            (None, _) => {
                return Err(invalid(
                    "camera.exposures_s".into(),
                    "is empty (leave it out for a single exposure)".into(),
                ))
            }
            (Some(&first), Some(reference)) if first != reference => {
                return Err(invalid(
                    "camera.exposures_s[0]".into(),
                    format!("({first} s) must be camera.exposure_s ({reference} s), the reference"),
                ))
            }
            _ => {}
        }
    }
    for (i, frame) in m.frames.iter().enumerate() {
        let field = |name: &str| format!("frames[{i}].{name}");
        if let Some(e) = frame.exposure_s {
            time(field("exposure_s"), e)?;
        }
        if frame.bracket.is_empty() {
            continue;
        }
        if m.format_version < 2 {
            return Err(invalid(
                field("bracket"),
                format!("needs format_version 2, the file says {}", m.format_version),
            ));
        }
        if frame.exposure_s.is_none() {
            return Err(invalid(
                field("exposure_s"),
                "is required on a bracketed frame".into(),
            ));
        }
        let mut files = std::collections::HashSet::from([frame.file.as_str()]);
        for (k, b) in frame.bracket.iter().enumerate() {
            let field = |name: &str| format!("frames[{i}].bracket[{k}].{name}");
            time(field("exposure_s"), b.exposure_s)?;
            check_relative(&b.file).map_err(|why| invalid(field("file"), why))?;
            if !files.insert(b.file.as_str()) {
                return Err(invalid(
                    field("file"),
                    format!("{:?} is listed twice in the frame", b.file),
                ));
            }
        }
    }
    Ok(())
}

impl FrameRecord {
    /// Every image of the frame: the reference `file` first, then its `bracket`.
    pub fn exposures(&self) -> impl Iterator<Item = ExposureFile<'_>> {
        std::iter::once(ExposureFile {
            exposure_s: self.exposure_s,
            file: &self.file,
            sha256: self.sha256.as_deref(),
        })
        .chain(self.bracket.iter().map(|b| ExposureFile {
            exposure_s: Some(b.exposure_s),
            file: &b.file,
            sha256: b.sha256.as_deref(),
        }))
    }

    /// The commanded light in the object frame: recorded, or from `light_rig` via the calibration.
    pub fn light_object(&self, calibration: &Calibration) -> [f64; 3] {
        match (self.light_object, self.light_rig) {
            (Some(l), _) => l,
            (None, Some(l)) => calibration.apply(nalgebra::Vector3::from(l)).into(),
            (None, None) => [f64::NAN; 3], // rejected by Manifest::validate
        }
    }

    /// The commanded light in the rig frame: recorded, or `Q⁻¹ (light_object − t)`.
    pub fn light_rig(&self, calibration: &Calibration) -> [f64; 3] {
        match (self.light_rig, self.light_object) {
            (Some(l), _) => l,
            (None, Some(l)) => {
                let q = calibration.scale_rotation();
                let rel = nalgebra::Vector3::from(l) - nalgebra::Vector3::from(calibration.t);
                q.try_inverse()
                    .map_or([f64::NAN; 3], |qi| (qi * rel).into())
            }
            (None, None) => [f64::NAN; 3],
        }
    }
}

/// A path inside the session directory: relative, no `..`, no root.
pub fn check_relative(path: &str) -> Result<(), String> {
    if path.is_empty() {
        return Err("empty path".into());
    }
    let p = Path::new(path);
    if p.components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(format!(
            "{path:?} must be a relative path inside the session"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn minimal() -> Manifest {
        serde_json::from_str(
            r#"{"format_version": 1,
                "camera": {"width": 4, "height": 3,
                           "projection": [[100,0,2,0],[0,100,1.5,0],[0,0,1,500]]},
                "mask": "mask.png",
                "frames": [{"index": 0, "file": "frames/0000.png", "height": 2,
                            "light_object": [600, 0, 100]}]}"#,
        )
        .unwrap()
    }

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("btfrig-fmt-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn minimal_hand_written_manifest_is_valid_and_round_trips() {
        let m = minimal();
        let d = dir("rt");
        m.save(&d).unwrap();
        assert_eq!(Manifest::load(&d).unwrap(), m);
        assert!(m.complete);
        assert_eq!(m.calibration, Calibration::IDENTITY);
        assert_eq!(m.frames[0].light_rig(&m.calibration), [600.0, 0.0, 100.0]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn errors_name_the_field() {
        let p = Path::new("s/session.json");
        let mut m = minimal();
        m.frames[0].height = 6;
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[0].height"), "{e}");
        let mut m = minimal();
        m.frames[0].file = "../../etc/passwd".into();
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[0].file"), "{e}");
        let mut m = minimal();
        m.camera.projection[1][2] = f64::NAN;
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("camera.projection[1][2]"), "{e}");
        let mut m = minimal();
        m.frames.push(m.frames[0].clone());
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[1].index"), "{e}");
    }

    #[test]
    fn counts_and_sizes_are_bounded_naming_the_field() {
        let p = Path::new("s/session.json");
        let mut m = minimal();
        m.camera.width = MAX_SIDE + 1;
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("camera.width"), "{e}");
        let mut m = minimal();
        m.camera.width = MAX_SIDE;
        m.camera.height = MAX_SIDE;
        m.camera.projection[0][2] = 8000.0;
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("camera.width") && e.contains("pixels"), "{e}");
        let mut m = minimal();
        m.camera.height = 0;
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("camera.height"), "{e}");
        let mut m = minimal();
        let f = m.frames[0].clone();
        m.frames = (0..=MAX_FRAMES)
            .map(|i| FrameRecord {
                index: i,
                file: format!("frames/{i}.png"),
                ..f.clone()
            })
            .collect();
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames") && e.contains("65535"), "{e}");
        let mut m = minimal();
        m.plan = vec![PlannedPosition {
            index: 0,
            height: 6,
            angle_deg: 0.0,
            light_rig: [1.0; 3],
            light_object: [1.0; 3],
        }];
        let e = m.validate(p).unwrap_err().to_string();
        assert!(e.contains("plan[0].height"), "{e}");
    }

    #[test]
    fn a_malformed_entry_names_its_path() {
        let d = dir("path");
        let mut v = serde_json::to_value(minimal()).unwrap();
        v["frames"][0].as_object_mut().unwrap().remove("file");
        v["frames"][0]["height"] = serde_json::json!("two");
        std::fs::write(d.join(MANIFEST), v.to_string()).unwrap();
        let e = Manifest::load(&d).unwrap_err().to_string();
        assert!(e.contains("frames[0].height"), "{e}");
        v["frames"][0]["height"] = serde_json::json!(2);
        std::fs::write(d.join(MANIFEST), v.to_string()).unwrap();
        let e = Manifest::load(&d).unwrap_err().to_string();
        assert!(e.contains("frames[0]") && e.contains("`file`"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_bracket_needs_version_2_and_its_fields_are_checked_by_name() {
        let p = Path::new("s/session.json");
        let mut m = minimal();
        m.frames[0].exposure_s = Some(1.0);
        m.frames[0].bracket = vec![BracketRecord {
            exposure_s: 0.25,
            file: "frames/0000-e1.png".into(),
            sha256: None,
        }];
        let e = m.validate(p).unwrap_err().to_string();
        assert!(
            e.contains("frames[0].bracket") && e.contains("format_version 2"),
            "{e}"
        );
        m.format_version = 2;
        m.camera.exposure_s = Some(1.0);
        m.camera.exposures_s = Some(vec![1.0, 0.25]);
        m.validate(p).expect("a version 2 bracket");
        let files: Vec<_> = m.frames[0]
            .exposures()
            .map(|e| (e.file, e.exposure_s))
            .collect();
        assert_eq!(
            files,
            [
                ("frames/0000.png", Some(1.0)),
                ("frames/0000-e1.png", Some(0.25))
            ]
        );
        // Written and read back whole; a version 1 file (no exposure fields) is still read.
        let d = dir("bracket");
        m.save(&d).unwrap();
        assert_eq!(Manifest::load(&d).unwrap(), m);
        minimal().save(&d).unwrap();
        assert_eq!(Manifest::load(&d).unwrap().format_version, 1);
        std::fs::remove_dir_all(&d).unwrap();

        let mut bad = m.clone();
        bad.frames[0].exposure_s = None;
        let e = bad.validate(p).unwrap_err().to_string();
        assert!(
            e.contains("frames[0].exposure_s") && e.contains("required"),
            "{e}"
        );
        let mut bad = m.clone();
        bad.frames[0].bracket[0].file = "frames/0000.png".into();
        let e = bad.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[0].bracket[0].file"), "{e}");
        let mut bad = m.clone();
        bad.frames[0].bracket[0].exposure_s = f64::NAN;
        let e = bad.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[0].bracket[0].exposure_s"), "{e}");
        let mut bad = m.clone();
        bad.frames[0].bracket[0].file = "/etc/passwd".into();
        let e = bad.validate(p).unwrap_err().to_string();
        assert!(e.contains("frames[0].bracket[0].file"), "{e}");
        let mut bad = m.clone();
        bad.camera.exposures_s = Some(vec![0.25, 1.0]);
        let e = bad.validate(p).unwrap_err().to_string();
        assert!(
            e.contains("camera.exposures_s[0]") && e.contains("reference"),
            "{e}"
        );
    }

    #[test]
    fn newer_version_is_refused_with_both_numbers() {
        let d = dir("ver");
        std::fs::write(d.join(MANIFEST), r#"{"format_version": 7, "whatever": 1}"#).unwrap();
        let e = Manifest::load(&d).unwrap_err().to_string();
        assert!(e.contains('7') && e.contains('1'), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
