//! The range finder's initial distance map (the paper's structured-light scanner), and the
//! angular error of the normals it implies.
//!
//! - `none`: the exact ray-cast distances.
//! - `paper`: the truth plus a smooth low-frequency error field (six random plane waves in image
//!   coordinates, wavelengths 5..15% of the image width, i.e. ~25..80 mm on the object at either
//!   size; RMS [`SMOOTH_RMS_MM`], so ~1 mm amplitude) plus white noise of [`WHITE_SIGMA_MM`] per
//!   pixel. Differentiated by eq 11 over ~1 mm pixels, the white part alone tilts normals by
//!   ~10 degrees: the paper's spurious bumps.
//! - holes (flag): [`HOLES`] discs of NaN (radius 3% of the width) centred on object pixels.
//! - spikes (flag): a fraction [`SPIKE_FRACTION`] of the object pixels off by 5..20 mm.
//!
//! Holes and spikes are off for `paper` by default: the paper's range data had neither visibly,
//! and a fit that starts from the range map would need an inpainting step for holes. Outside
//! the mask the map is NaN (the scanner's background is not part of the session).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::noise::{domain, key, Stream};
use super::scene::Scene;
use super::truth::{pixel_point, GroundTruth};
use crate::config::RangeNoiseKind;
use crate::geometry::Camera;
use crate::model::COS_GAMMA_MIN;

/// RMS of the smooth error field (mm).
pub const SMOOTH_RMS_MM: f64 = 0.7;
/// Standard deviation of the white range noise (mm).
pub const WHITE_SIGMA_MM: f64 = 0.3;
/// `RangeNoiseKind::Hard` scales both parts of the paper's error by this.
pub const HARD_FACTOR: f64 = 2.0;
/// Number of plane waves in the smooth field.
const WAVES: usize = 6;
/// Number of NaN holes when holes are on.
pub const HOLES: usize = 4;
/// Fraction of object pixels that are spikes when spikes are on.
pub const SPIKE_FRACTION: f64 = 0.002;

/// The range map (mm along each pixel's ray, row-major, NaN outside the mask and in holes).
pub fn range_map(scene: &Scene, truth: &GroundTruth) -> Vec<f64> {
    let mut map = truth.distance_map();
    let rn = scene.range_noise;
    let (w, h) = (truth.width, truth.height);
    let base = key(&[scene.seed, domain::RANGE]);
    if rn.kind != RangeNoiseKind::None {
        let factor = if rn.kind == RangeNoiseKind::Hard {
            HARD_FACTOR
        } else {
            1.0
        };
        let mut s = Stream::new(key(&[base, 1]));
        let amplitude = factor * SMOOTH_RMS_MM * (2.0 / WAVES as f64).sqrt();
        let waves: Vec<(f64, f64, f64)> = (0..WAVES)
            .map(|_| {
                let dir = s.uniform(0.0, std::f64::consts::TAU);
                let k = std::f64::consts::TAU / (s.uniform(0.05, 0.15) * w as f64);
                (
                    k * dir.cos(),
                    k * dir.sin(),
                    s.uniform(0.0, std::f64::consts::TAU),
                )
            })
            .collect();
        let white = key(&[base, 2]);
        map.par_iter_mut().enumerate().for_each(|(i, l)| {
            if l.is_finite() {
                let (u, v) = ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5);
                let smooth: f64 = waves
                    .iter()
                    .map(|(ku, kv, ph)| (ku * u + kv * v + ph).sin())
                    .sum::<f64>()
                    * amplitude;
                let z = Stream::new(key(&[white, i as u64])).gaussian();
                *l += smooth + factor * WHITE_SIGMA_MM * z;
            }
        });
    }
    if rn.spikes {
        let spikes = key(&[base, 3]);
        for &i in &truth.pixels {
            let mut s = Stream::new(key(&[spikes, i as u64]));
            if s.unit() < SPIKE_FRACTION {
                let size = s.uniform(5.0, 20.0);
                map[i] += if s.unit() < 0.5 { -size } else { size };
            }
        }
    }
    if rn.holes && !truth.pixels.is_empty() {
        let mut s = Stream::new(key(&[base, 4]));
        let radius = 0.03 * w as f64;
        for _ in 0..HOLES {
            let centre = truth.pixels[(s.next_u64() % truth.pixels.len() as u64) as usize];
            let (cu, cv) = ((centre % w) as f64, (centre / w) as f64);
            for (i, l) in map.iter_mut().enumerate() {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                if (u - cu).hypot(v - cv) <= radius {
                    *l = f64::NAN;
                }
            }
        }
    }
    debug_assert_eq!(map.len(), w * h);
    map
}

/// Angular error statistics (degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AngleStats {
    /// Pixels compared.
    pub count: usize,
    /// Median error.
    pub median_deg: f64,
    /// 95th percentile.
    pub p95_deg: f64,
    /// Largest error.
    pub max_deg: f64,
}

impl AngleStats {
    /// Statistics of a list of angles (all zero when empty).
    pub fn of(mut errors: Vec<f64>) -> AngleStats {
        errors.sort_by(f64::total_cmp);
        let n = errors.len();
        let at = |q: f64| {
            if n == 0 {
                0.0
            } else {
                errors[((n - 1) as f64 * q).round() as usize]
            }
        };
        AngleStats {
            count: n,
            median_deg: at(0.5),
            p95_deg: at(0.95),
            max_deg: at(1.0),
        }
    }
}

fn angle_deg(a: &nalgebra::Vector3<f64>, b: &nalgebra::Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

/// The error of the eq 11 normals computed from `lambda` (same mask and stencils) against the
/// truth's stencil normals, over object pixels whose true view is not grazing
/// (`cos gamma > COS_GAMMA_MIN`) and whose stencil has finite distances.
pub fn normal_error(camera: &Camera, truth: &GroundTruth, lambda: &[f64]) -> AngleStats {
    let (w, h) = (truth.width, truth.height);
    let errors: Vec<f64> = truth
        .pixels
        .par_iter()
        .enumerate()
        .filter_map(|(k, &i)| {
            let t = &truth.points[k];
            if t.n.dot(&(t.camera - t.x).normalize()) <= COS_GAMMA_MIN {
                return None;
            }
            let (_, p) = pixel_point(camera, lambda, &truth.mask, w, h, i)?;
            Some(angle_deg(&p.n, &t.n))
        })
        .collect();
    AngleStats::of(errors)
}

/// The error of the truth's stencil normals against the analytic normals (the discretisation
/// error of eq 11 and its boundary rule), over the same pixels as [`normal_error`].
pub fn stencil_error(truth: &GroundTruth) -> AngleStats {
    let errors: Vec<f64> = truth
        .points
        .iter()
        .zip(&truth.analytic_normals)
        .filter(|(t, _)| t.n.dot(&(t.camera - t.x).normalize()) > COS_GAMMA_MIN)
        .map(|(t, a)| angle_deg(&t.n, a))
        .collect();
    AngleStats::of(errors)
}
