//! Rendering a frame: `i = sum_m w_m eta_h M_m` from the model's own [`predict`] at the ground
//! truth (stencil normals from the true distances, the TRUE light position and `eta_h`), scaled
//! to pixel values, plus Gaussian noise, quantised to 8 bit and clipped (saturation).
//!
//! # Units
//! The model's intensity `i` is the pixel value divided by [`FULL_SCALE`] (255) and by the
//! exposure: `pixel = round(255 exposure_s i + sigma z)` clipped to `0..=255`, `z ~ N(0, 1)`
//! per channel. So weights and `s` are on a 0..1 scale; with the default exposure (1 s) a
//! fit that divides pixel values by 255 sees exactly the true parameters.
//!
//! # Observations the model does not use
//! Usable observations ([`crate::model::usable`]) are rendered exactly as `predict` says.
//! Others, excluded from any fit, only need to look plausible:
//! - unlit (`cos beta <= 0`): diffuse 0 and no highlight (black plus noise);
//! - lit but unusable (`0 < cos beta <= COS_BETA_MIN`, or `cos gamma <= COS_GAMMA_MIN`): the
//!   model with `cos gamma` clamped at `COS_GAMMA_MIN` in the specular denominator, and no
//!   highlight at all where `cos gamma <= 0` (a normal facing away from the camera);
//! - with cast shadows on (a scene flag, off by default): an observation whose shadow ray from
//!   the surface point to the light hits the object is rendered as unlit. The model has no
//!   shadows, so such scenes are not exact at the truth.
//!
//! Background pixels are black plus noise.
//!
//! # Noise
//! Every pixel's noise comes from a stream keyed by (scene seed, lamp height, commanded angle
//! in millidegrees, pixel index) ([`frame_key`]), so a frame does not depend on which frames
//! were rendered before it.

use image::RgbImage;
use nalgebra::Vector3;
use rayon::prelude::*;

use super::noise::{domain, key, millidegrees, mix, Stream};
use super::scene::Scene;
use super::truth::GroundTruth;
use crate::model::{basis_value, predict, Basis, Light, Shading, SurfacePoint, COS_GAMMA_MIN};

/// Full scale of an 8-bit channel: the model's `i = 1` is this pixel value (at exposure 1 s).
pub const FULL_SCALE: f64 = 255.0;

/// The saturation level: pixel values at or above it are saturated.
pub const SATURATION: u8 = 255;

/// Offset of shadow rays from the surface along the analytic normal (mm).
const SHADOW_OFFSET_MM: f64 = 1e-3;

/// Counts over the object pixels of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Object pixels (observations).
    pub observations: usize,
    /// Object observations with any channel at [`SATURATION`].
    pub saturated: usize,
    /// Observations usable by the model's rule.
    pub usable: usize,
    /// Usable observations with a saturated channel.
    pub usable_saturated: usize,
    /// Lit observations rendered black because of a cast shadow.
    pub shadowed: usize,
}

impl std::ops::AddAssign for FrameStats {
    fn add_assign(&mut self, o: FrameStats) {
        self.observations += o.observations;
        self.saturated += o.saturated;
        self.usable += o.usable;
        self.usable_saturated += o.usable_saturated;
        self.shadowed += o.shadowed;
    }
}

/// The noise key of the frame taken at lamp height `height`, commanded angle `angle_deg`.
pub fn frame_key(seed: u64, height: usize, angle_deg: f64) -> u64 {
    key(&[
        seed,
        domain::FRAME,
        height as u64,
        millidegrees(angle_deg) as u64,
    ])
}

/// One exposure of a bracket: its time and its place in `camera.exposures_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Exposure {
    /// Exposure time (s): the pixel value of the model's unit intensity is `FULL_SCALE * seconds`,
    /// so saturation (8-bit clipping) comes at an intensity inversely proportional to it.
    pub seconds: f64,
    /// 0 for the reference exposure (the first), whose noise is the single-exposure frame's.
    pub slot: usize,
}

/// The noise key of exposure `slot` of the frame at `height`, `angle_deg`: [`frame_key`] for the
/// first (so a bracket's reference frames are byte-identical to a single-exposure capture's),
/// an independent stream for each further one.
pub fn exposure_key(seed: u64, height: usize, angle_deg: f64, slot: usize) -> u64 {
    let base = frame_key(seed, height, angle_deg);
    match slot {
        0 => base,
        k => key(&[base, domain::BRACKET, k as u64]),
    }
}

/// The noise-free intensity of one observation under the rules of the module docs (model
/// units), and its shading.
pub fn radiance(
    point: &SurfacePoint,
    light: &Light,
    bases: &[Basis],
    weights: &[f64],
) -> (Vector3<f64>, Shading) {
    let p = predict(point, light, bases, weights);
    let s = p.shading;
    if s.usable() {
        return (p.rgb, s);
    }
    if s.cos_beta <= 0.0 {
        return (Vector3::zeros(), s);
    }
    let clamped = Shading {
        cos_beta: s.cos_beta,
        cos_gamma: s.cos_gamma.max(COS_GAMMA_MIN),
        alpha2: if s.cos_gamma > 0.0 {
            s.alpha2
        } else {
            f64::INFINITY
        },
    };
    let e = light.irradiance_at(&point.x);
    let rgb = bases
        .iter()
        .zip(weights)
        .map(|(b, w)| basis_value(b, e, &clamped) * *w)
        .sum();
    (rgb, s)
}

/// Render the frame lit by `light` (TRUE object-frame position and `eta`), with the noise of
/// `noise_key` ([`frame_key`]); `scale` is `FULL_SCALE * exposure_s`.
pub fn render_frame(
    scene: &Scene,
    truth: &GroundTruth,
    light: &Light,
    noise_key: u64,
    scale: f64,
) -> (RgbImage, FrameStats) {
    let (w, h) = (truth.width, truth.height);
    // Noise-free object intensities first (in pixel units), with their usability.
    let object: Vec<(Vector3<f64>, bool, bool)> = (0..truth.pixels.len())
        .into_par_iter()
        .map(|k| {
            let point = &truth.points[k];
            let (mut rgb, s) = radiance(point, light, &scene.bases, truth.pixel_weights(k));
            let mut shadowed = false;
            if scene.cast_shadows && s.cos_beta > 0.0 {
                let n = scene.shape.normal(&point.x);
                let start = point.x + n * SHADOW_OFFSET_MM;
                let to_light = light.position - start;
                let dist = to_light.norm();
                if scene
                    .shape
                    .intersect(&start, &(to_light / dist), 0.0, dist)
                    .is_some()
                {
                    rgb = Vector3::zeros();
                    shadowed = true;
                }
            }
            (rgb * scale, s.usable(), shadowed)
        })
        .collect();
    let sigma = scene.sigma;
    let mut buf = vec![0u8; w * h * 3];
    let stats = buf
        .par_chunks_mut(w * 3)
        .enumerate()
        .map(|(v, row)| {
            let mut stats = FrameStats::default();
            for u in 0..w {
                let i = v * w + u;
                let mut s = Stream::new(mix(
                    noise_key ^ (i as u64).wrapping_mul(0xD6E8_FEB8_6659_FD93)
                ));
                let (z0, z1) = s.gaussian_pair();
                let z2 = s.gaussian();
                let slot = truth.slot[i];
                let (clean, usable, shadowed) = if slot == u32::MAX {
                    (Vector3::zeros(), false, false)
                } else {
                    object[slot as usize]
                };
                let mut saturated = false;
                for (c, z) in [z0, z1, z2].into_iter().enumerate() {
                    let value = (clean[c] + sigma * z).round().clamp(0.0, 255.0) as u8;
                    saturated |= value == SATURATION;
                    row[3 * u + c] = value;
                }
                if slot != u32::MAX {
                    stats.observations += 1;
                    stats.saturated += usize::from(saturated);
                    stats.usable += usize::from(usable);
                    stats.usable_saturated += usize::from(usable && saturated);
                    stats.shadowed += usize::from(shadowed);
                }
            }
            stats
        })
        .reduce(FrameStats::default, |mut a, b| {
            a += b;
            a
        });
    // The buffer is w * h * 3 bytes by construction.
    let image = RgbImage::from_raw(w as u32, h as u32, buf).expect("frame buffer fits the image");
    (image, stats)
}
