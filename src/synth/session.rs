//! Writing a complete synthetic session (docs/session-format.md, `source: "synth"`): every plan
//! position's frame, the mask, the range finder's initial shape, the manifest with the
//! COMMANDED light positions (the plan's, under the calibration in force), and `truth/` with the
//! true distances, weights, normals, bases, calibration and per-frame true lights.
//! The only module of `synth` that does I/O.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::time::Instant;

use image::{GrayImage, ImageFormat, RgbImage};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::camera::{camera_of, SyntheticCamera};
use super::range::{self, AngleStats};
use super::render::{Exposure, FrameStats, SATURATION};
use super::scene::{RangeNoise, Scene};
use super::SynthError;
use crate::config::{CalibrationError, Config, SceneKind};
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::{DiffuseLaw, Lobe};
use crate::rig::plan::Plan;
use crate::session::format::{
    planned, recorded_bracket, BracketRecord, CameraRecord, ObjectRecord, Response, RigRecord,
};
use crate::session::npy::Array;
use crate::session::{atomic::write_atomic, FrameRecord, Manifest, FORMAT_VERSION};

/// Version of `truth/truth.json`.
pub const TRUTH_VERSION: u32 = 1;

/// One true basis in `truth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BasisRecord {
    /// Diffuse colour `d`.
    pub d: [f64; 3],
    /// Specular colour `s`.
    pub s: [f64; 3],
    /// Roughness `rho < 0`.
    pub rho: f64,
    /// The lobe; absent for eq 2's Gaussian.
    #[serde(default, skip_serializing_if = "Lobe::is_gaussian")]
    pub lobe: Lobe,
    /// The diffuse law; absent for eq 2's Lambert.
    #[serde(default, skip_serializing_if = "DiffuseLaw::is_lambert")]
    pub diffuse_law: DiffuseLaw,
}

/// The true light of one frame in `truth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueLight {
    /// The frame's index (as in `session.json`).
    pub index: usize,
    /// Lamp height index.
    pub height: usize,
    /// Commanded rig angle (degrees).
    pub angle_deg: f64,
    /// TRUE object-frame light position: `calibration` applied to the frame's `light_rig`.
    pub light_object: [f64; 3],
    /// TRUE intensity `eta_h` of the frame's height.
    pub eta: f64,
    /// Object observations of the frame with a saturated channel.
    pub saturated: usize,
    /// Object observations usable by the model's rule at the truth.
    pub usable: usize,
    /// Lit observations darkened by a cast shadow (0 unless `cast_shadows`).
    pub shadowed: usize,
}

/// The range finder's error model as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RangeRecord {
    /// Kind and flags.
    #[serde(flatten)]
    pub noise: RangeNoise,
    /// RMS of the smooth error field (mm; 0 for `none`).
    pub smooth_rms_mm: f64,
    /// White noise standard deviation (mm; 0 for `none`).
    pub white_sigma_mm: f64,
}

/// `truth/truth.json` (docs/session-format.md, "truth/").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthManifest {
    /// [`TRUTH_VERSION`].
    pub format_version: u32,
    /// The scene.
    pub scene: SceneKind,
    /// Its seed.
    pub seed: u64,
    /// Pixel value of the model's unit intensity (`255 * exposure_s`): `pixel = intensity_scale
    /// * i + noise`, rounded and clipped to 0..=255.
    pub intensity_scale: f64,
    /// Standard deviation of the Gaussian image noise, pixel units, before quantisation.
    pub noise_sigma: f64,
    /// `sqrt(sigma^2 + 1/12)`: the RMS a fit reaches at the truth over unsaturated usable
    /// observations (noise plus quantisation).
    pub expected_rms_at_truth: f64,
    /// Pixel value at or above which a sample is saturated.
    pub saturation: u8,
    /// The true bases in weight order (3 diffuse RGB, then one specular per glaze).
    pub bases: Vec<BasisRecord>,
    /// The TRUE calibration (eq 17, 18): where the lights really were.
    pub calibration: Calibration,
    /// The calibration in force (as in `session.json`), used for the commanded lights.
    pub calibration_in_force: Calibration,
    /// How the true calibration departs from the one in force.
    pub calibration_error: CalibrationError,
    /// The range finder's error model behind `range.npy`.
    pub range_noise: RangeRecord,
    /// Whether frames include cast shadows (then the model is not exact at the truth).
    pub cast_shadows: bool,
    /// Number of mask pixels.
    pub object_pixels: usize,
    /// True distances, float32 `[H, W]`, NaN outside the mask.
    pub distance: String,
    /// True weights, float32 `[H, W, N]`, NaN outside the mask.
    pub weights: String,
    /// Eq 11 stencil normals from the true distances, float32 `[H, W, 3]`: what the model sees
    /// at the truth (the frames were rendered with these).
    pub normals: String,
    /// Analytic surface normals, float32 `[H, W, 3]`.
    pub normals_analytic: String,
    /// Per frame: the true light and counts.
    pub lights: Vec<TrueLight>,
    /// Error of the eq 11 normals of `range.npy` against `normals` (non-grazing pixels).
    pub range_normal_error: AngleStats,
    /// Error of `normals` against `normals_analytic` (the stencil's discretisation error).
    pub stencil_normal_error: AngleStats,
}

impl TruthManifest {
    /// Read `truth.json` at `path`.
    pub fn read(path: &Path) -> Result<TruthManifest, SynthError> {
        let text = std::fs::read_to_string(path).map_err(|source| SynthError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(serde_json::from_str(&text)?)
    }
}

/// What [`write_session`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// The session directory.
    pub dir: PathBuf,
    /// Frames written.
    pub frames: usize,
    /// Object (mask) pixels.
    pub object_pixels: usize,
    /// Counts over all frames' object observations.
    pub stats: FrameStats,
    /// Fraction of object observations with a saturated channel.
    pub saturated_fraction: f64,
    /// Fraction of usable observations with a saturated channel.
    pub usable_saturated_fraction: f64,
    /// Range-derived normal error (see [`TruthManifest::range_normal_error`]).
    pub range_normal_error: AngleStats,
    /// Stencil-vs-analytic normal error.
    pub stencil_normal_error: AngleStats,
    /// Wall time of the whole write.
    pub wall_seconds: f64,
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "wrote {}: {} frames, {} object pixels, {:.2}% of object observations saturated \
             ({:.2}% of usable ones), {} in cast shadows, {:.1} s",
            self.dir.display(),
            self.frames,
            self.object_pixels,
            100.0 * self.saturated_fraction,
            100.0 * self.usable_saturated_fraction,
            self.stats.shadowed,
            self.wall_seconds
        )?;
        let e = &self.range_normal_error;
        write!(
            f,
            "range-derived normals vs truth: median {:.1} deg, p95 {:.1} deg, max {:.1} deg over {} pixels",
            e.median_deg, e.p95_deg, e.max_deg, e.count
        )
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Refuse a non-empty directory; create it (and `frames/`, `truth/`) otherwise.
fn prepare(out_dir: &Path) -> Result<(), SynthError> {
    if out_dir.exists() {
        let mut entries = std::fs::read_dir(out_dir).map_err(io(out_dir))?;
        if entries.next().is_some() {
            return Err(SynthError::NotEmpty {
                path: out_dir.to_path_buf(),
            });
        }
    }
    for sub in ["frames", "truth"] {
        let dir = out_dir.join(sub);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    }
    Ok(())
}

fn png_bytes(image: &RgbImage, path: &Path) -> Result<Vec<u8>, SynthError> {
    let mut bytes = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|source| SynthError::Image {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(bytes)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), SynthError> {
    write_atomic(path, bytes).map_err(io(path))
}

/// Per-pixel vectors as a float32 `[H, W, C]` array, NaN outside the mask.
fn pixel_array(cam: &SyntheticCamera, channels: usize, value: impl Fn(usize) -> Vec<f64>) -> Array {
    let t = cam.truth();
    let mut a = Array::filled(&[t.height, t.width, channels], f32::NAN);
    for (k, &i) in t.pixels.iter().enumerate() {
        for (c, v) in value(k).into_iter().enumerate() {
            a.data[i * channels + c] = v as f32;
        }
    }
    a
}

fn map_array(cam: &SyntheticCamera, map: &[f64]) -> Array {
    let t = cam.truth();
    Array {
        shape: vec![t.height, t.width],
        data: map.iter().map(|&v| v as f32).collect(),
    }
}

/// The encoded PNG of the frame at lamp `height`, rig angle `angle_deg`, and its counts. The
/// bytes depend only on the scene, the camera and (height, angle): `btfrig synth` and a capture
/// through the simulated rig produce identical files.
pub fn encode_frame(
    cam: &SyntheticCamera,
    height: usize,
    angle_deg: f64,
    name: &Path,
) -> Result<(Vec<u8>, FrameStats), SynthError> {
    let (image, stats) = cam.frame_with_stats(height, angle_deg)?;
    Ok((png_bytes(&image, name)?, stats))
}

/// [`encode_frame`] for one exposure of a bracket.
pub fn encode_exposure(
    cam: &SyntheticCamera,
    height: usize,
    angle_deg: f64,
    exposure: Exposure,
    name: &Path,
) -> Result<(Vec<u8>, FrameStats), SynthError> {
    let (image, stats) = cam.exposed_with_stats(height, angle_deg, exposure)?;
    Ok((png_bytes(&image, name)?, stats))
}

/// The counts of every plan position's frame (rendered, not encoded), in plan order.
pub fn plan_stats(cam: &SyntheticCamera, plan: &Plan) -> Result<Vec<FrameStats>, SynthError> {
    plan.positions
        .par_iter()
        .map(|p| Ok(cam.frame_with_stats(p.height, p.angle_deg)?.1))
        .collect()
}

/// What [`write_truth`] measured.
#[derive(Debug, Clone, Copy)]
pub struct TruthSummary {
    pub range_normal_error: AngleStats,
    pub stencil_normal_error: AngleStats,
}

/// Writes `mask.png`, `range.npy` and `truth/` of the scene into `out_dir`; `stats` are the
/// plan's frame counts in plan order.
pub fn write_truth(
    cam: &SyntheticCamera,
    plan: &Plan,
    stats: &[FrameStats],
    out_dir: &Path,
) -> Result<TruthSummary, SynthError> {
    let scene = cam.scene();
    let truth = cam.truth();
    let (w, h) = (truth.width as u32, truth.height as u32);
    let truth_dir = out_dir.join("truth");
    std::fs::create_dir_all(&truth_dir).map_err(io(&truth_dir))?;
    let mask = GrayImage::from_fn(w, h, |u, v| {
        image::Luma([if truth.mask[(v * w + u) as usize] {
            255
        } else {
            0
        }])
    });
    let mask_path = out_dir.join("mask.png");
    let mut mask_bytes = Vec::new();
    mask.write_to(&mut Cursor::new(&mut mask_bytes), ImageFormat::Png)
        .map_err(|source| SynthError::Image {
            path: mask_path.clone(),
            source,
        })?;
    write_file(&mask_path, &mask_bytes)?;

    let range_map = range::range_map(scene, truth);
    let range_normal_error = range::normal_error(cam.camera(), truth, &range_map);
    let stencil_normal_error = range::stencil_error(truth);
    let range_path = out_dir.join("range.npy");
    write_file(&range_path, &map_array(cam, &range_map).to_bytes())?;

    let arrays = [
        ("distance.npy", map_array(cam, &truth.distance_map())),
        (
            "weights.npy",
            pixel_array(cam, truth.n_bases, |k| truth.pixel_weights(k).to_vec()),
        ),
        (
            "normals.npy",
            pixel_array(cam, 3, |k| truth.points[k].n.as_slice().to_vec()),
        ),
        (
            "normals_analytic.npy",
            pixel_array(cam, 3, |k| truth.analytic_normals[k].as_slice().to_vec()),
        ),
    ];
    for (name, array) in &arrays {
        write_file(&truth_dir.join(name), &array.to_bytes())?;
    }
    let lights = plan
        .positions
        .iter()
        .zip(stats)
        .map(|(p, s)| {
            let light = cam.true_light(p.height, p.angle_deg)?;
            Ok(TrueLight {
                index: p.index,
                height: p.height,
                angle_deg: p.angle_deg,
                light_object: light.position.into(),
                eta: light.eta,
                saturated: s.saturated,
                usable: s.usable,
                shadowed: s.shadowed,
            })
        })
        .collect::<Result<Vec<_>, SynthError>>()?;
    let white = scene.range_noise.kind != crate::config::RangeNoiseKind::None;
    let truth_manifest = TruthManifest {
        format_version: TRUTH_VERSION,
        scene: scene.kind,
        seed: scene.seed,
        intensity_scale: cam.intensity_scale(),
        noise_sigma: scene.sigma,
        expected_rms_at_truth: (scene.sigma * scene.sigma + 1.0 / 12.0).sqrt(),
        saturation: SATURATION,
        bases: scene
            .bases
            .iter()
            .map(|b| BasisRecord {
                d: b.diffuse.into(),
                s: b.specular.into(),
                rho: b.rho,
                lobe: b.lobe,
                diffuse_law: b.diffuse_law,
            })
            .collect(),
        calibration: scene.calibration,
        calibration_in_force: scene.calibration_in_force,
        calibration_error: scene.calibration_error,
        range_noise: RangeRecord {
            noise: scene.range_noise,
            smooth_rms_mm: if white { range::SMOOTH_RMS_MM } else { 0.0 },
            white_sigma_mm: if white { range::WHITE_SIGMA_MM } else { 0.0 },
        },
        cast_shadows: scene.cast_shadows,
        object_pixels: truth.object_pixels(),
        distance: "distance.npy".into(),
        weights: "weights.npy".into(),
        normals: "normals.npy".into(),
        normals_analytic: "normals_analytic.npy".into(),
        lights,
        range_normal_error,
        stencil_normal_error,
    };
    let mut text = serde_json::to_string_pretty(&truth_manifest)?;
    text.push('\n');
    write_file(&truth_dir.join("truth.json"), text.as_bytes())?;
    Ok(TruthSummary {
        range_normal_error,
        stencil_normal_error,
    })
}

/// The manifest of a synthetic session of `cam` under `config` and `plan`, with no frames yet.
pub fn session_manifest(
    cam: &SyntheticCamera,
    config: &Config,
    plan: &Plan,
) -> Result<Manifest, SynthError> {
    let scene = cam.scene();
    let p = cam.camera().p();
    let g = &config.rig.geometry;
    debug_assert!(HEIGHTS == g.lamp_heights_mm.len());
    Ok(Manifest {
        format_version: FORMAT_VERSION,
        name: format!(
            "synth-{}-seed{}",
            serde_json::to_value(scene.kind)?
                .as_str()
                .unwrap_or("scene"),
            scene.seed
        ),
        created: None,
        source: Some("synth".into()),
        camera: CameraRecord {
            width: cam.camera().width(),
            height: cam.camera().height(),
            projection: std::array::from_fn(|r| std::array::from_fn(|c| p[(r, c)])),
            bit_depth: Some(8),
            response: Response::Linear,
            saturation: Some(u32::from(SATURATION)),
            exposure_s: Some(config.camera.reference_exposure()),
            exposures_s: recorded_bracket(&config.camera.exposures_s),
            read_noise: Some(scene.sigma),
            shot_noise: Some(0.0),
        },
        rig: Some(RigRecord::from_geometry(g)),
        object: Some(ObjectRecord::from_config(&config.object)),
        calibration: config.calibration(),
        plan: planned(plan),
        mask: "mask.png".into(),
        range: Some("range.npy".into()),
        truth: Some("truth/truth.json".into()),
        frames: Vec::new(),
        complete: false,
    })
}

/// Write the session of `scene` under `config`'s camera, rig and plan into `out_dir`, which must
/// not exist or be empty.
pub fn write_session(
    scene: &Scene,
    config: &Config,
    out_dir: &Path,
) -> Result<Summary, SynthError> {
    let start = Instant::now();
    let plan = Plan::from_config(config)?;
    let camera = camera_of(&config.camera)?;
    let cam = SyntheticCamera::new(
        scene.clone(),
        camera,
        config.rig.geometry.clone(),
        config.camera.reference_exposure(),
    )?;
    prepare(out_dir)?;

    // Frames, in parallel; each frame's noise depends only on its (height, angle).
    let rendered: Vec<(FrameRecord, FrameStats)> = plan
        .positions
        .par_iter()
        .map(|p| {
            let file = format!("frames/{:04}.png", p.index);
            let path = out_dir.join(&file);
            let (bytes, stats) = encode_frame(&cam, p.height, p.angle_deg, &path)?;
            write_file(&path, &bytes)?;
            // The bracket's further exposures, named as a capture names them.
            let exposures = &config.camera.exposures_s;
            let bracket = (1..exposures.len())
                .map(|slot| {
                    let file = format!("frames/{:04}-e{slot}.png", p.index);
                    let path = out_dir.join(&file);
                    let exposure = Exposure {
                        seconds: exposures[slot],
                        slot,
                    };
                    let (bytes, _) = encode_exposure(&cam, p.height, p.angle_deg, exposure, &path)?;
                    write_file(&path, &bytes)?;
                    Ok(BracketRecord {
                        exposure_s: exposure.seconds,
                        file,
                        sha256: Some(format!("{:x}", Sha256::digest(&bytes))),
                    })
                })
                .collect::<Result<Vec<_>, SynthError>>()?;
            let record = FrameRecord {
                index: p.index,
                file,
                height: p.height,
                angle_deg: Some(p.angle_deg),
                light_rig: Some(p.light_rig),
                light_object: Some(p.light_object),
                started: None,
                captured: None,
                exposure_s: Some(config.camera.reference_exposure()),
                sha256: Some(format!("{:x}", Sha256::digest(&bytes))),
                flags: Vec::new(),
                bracket,
            };
            Ok((record, stats))
        })
        .collect::<Result<_, SynthError>>()?;
    let mut stats = FrameStats::default();
    let mut frames = Vec::with_capacity(rendered.len());
    let mut per_frame = Vec::with_capacity(rendered.len());
    for (record, s) in rendered {
        stats += s;
        frames.push(record);
        per_frame.push(s);
    }
    let measured = write_truth(&cam, &plan, &per_frame, out_dir)?;
    let mut manifest = session_manifest(&cam, config, &plan)?;
    manifest.frames = frames;
    manifest.complete = true;
    manifest.save(out_dir)?;

    let obs = stats.observations.max(1) as f64;
    Ok(Summary {
        dir: out_dir.to_path_buf(),
        frames: manifest.frames.len(),
        object_pixels: cam.truth().object_pixels(),
        stats,
        saturated_fraction: stats.saturated as f64 / obs,
        usable_saturated_fraction: stats.usable_saturated as f64 / stats.usable.max(1) as f64,
        range_normal_error: measured.range_normal_error,
        stencil_normal_error: measured.stencil_normal_error,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}
