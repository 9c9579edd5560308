//! Near-light photometric stereo at one pixel: its normal from its samples under point lamps at
//! known (commanded) positions, for a given guess of where the surface point is. Pure numerics.
//!
//! The model's diffuse part (eq 1, 2) is Lambertian without fall-off: a channel is
//! `eta_k (w . d) (n . l_k)` with `l_k` the unit direction from the point to lamp `k`. So the
//! grey value over the lamp's intensity, `y_k = I_k / eta_k`, is `b . l_k` with `b = a n`
//! (`a` the grey albedo) on the observations where the specular lobe is negligible and the
//! point is lit. [`pixel_normal`] fits `b` by least squares on the most nearly diffuse of
//! them, in [`ROUNDS`] rounds:
//! - first, by brightness alone: drop the unlit and shadowed (darker than [`DARK`] times the
//!   brightest sample) and the brightest [`BRIGHT`] fraction of the rest (the highlights);
//! - then, under the fitted normal: keep the samples lit at `n . l > `[`MIN_COS`] (away from
//!   the terminator, where the camera clipped and the model's usability rule cuts), and of
//!   those drop the [`BRIGHT`] fraction with the largest residual above the Lambertian fit
//!   (a highlight only ever adds light).

use nalgebra::{Matrix3, Vector3};

use crate::geometry::Falloff;

/// Samples darker than this fraction of a pixel's brightest are taken as unlit or shadowed.
pub const DARK: f64 = 0.05;
/// The fraction of the brightest samples (first round) or of the largest positive residuals
/// (later rounds) left out as possibly specular.
pub const BRIGHT: f64 = 0.15;
/// Samples with `n . l` at most this are left out after the first round.
pub const MIN_COS: f64 = 0.2;
/// Rounds of selection and least squares.
pub const ROUNDS: usize = 3;
/// Samples a fit needs at least (3 unknowns; more so that trimming leaves a margin).
pub const MIN_SAMPLES: usize = 6;

/// One sample of a pixel: its lamp's position and intensity `eta`, and the grey value (mean
/// of the linear channels, 8-bit units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The lamp, object frame (mm).
    pub lamp: Vector3<f64>,
    /// The lamp's intensity (eq 18).
    pub eta: f64,
    /// How its irradiance falls off with distance.
    pub falloff: Falloff,
    /// Grey value.
    pub grey: f64,
}

/// A pixel's photometric normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelNormal {
    /// Unit normal, facing the camera.
    pub normal: Vector3<f64>,
    /// Grey albedo `|b|` (8-bit units at `n . l = 1`, `eta = 1`).
    pub albedo: f64,
    /// Samples in the last fit.
    pub used: usize,
}

/// The normal at `point` seen from `camera` (see the module docs); `None` with fewer than
/// [`MIN_SAMPLES`] usable samples, lamp directions that do not span 3-D, or a normal that
/// does not face the camera.
pub fn pixel_normal(
    point: &Vector3<f64>,
    camera: &Vector3<f64>,
    samples: &[Sample],
) -> Option<PixelNormal> {
    let dirs: Vec<Vector3<f64>> = samples
        .iter()
        .map(|s| (s.lamp - point).normalize())
        .collect();
    let y: Vec<f64> = samples
        .iter()
        .map(|s| s.grey / (s.eta * s.falloff.factor((s.lamp - point).norm_squared())))
        .collect();
    let brightest = y.iter().copied().fold(0.0, f64::max);
    if brightest <= 0.0 {
        return None;
    }
    let mut chosen: Vec<usize> = (0..samples.len())
        .filter(|&k| y[k] > DARK * brightest)
        .collect();
    chosen.sort_by(|&a, &b| y[a].total_cmp(&y[b]));
    chosen.truncate(keep(chosen.len()));
    let mut b = solve(&dirs, &y, &chosen)?;
    let mut used = chosen.len();
    for _ in 1..ROUNDS {
        let n = b.normalize();
        let mut lit: Vec<(usize, f64)> = (0..samples.len())
            .filter(|&k| n.dot(&dirs[k]) > MIN_COS && y[k] > 0.0)
            .map(|k| (k, y[k] - b.dot(&dirs[k])))
            .collect();
        lit.sort_by(|a, b| a.1.total_cmp(&b.1));
        lit.truncate(keep(lit.len()));
        let chosen: Vec<usize> = lit.into_iter().map(|(k, _)| k).collect();
        b = solve(&dirs, &y, &chosen)?;
        used = chosen.len();
    }
    let albedo = b.norm();
    let normal = b / albedo;
    (normal.dot(&(camera - point)) > 0.0).then_some(PixelNormal {
        normal,
        albedo,
        used,
    })
}

/// How many of `n` candidates are kept after dropping the [`BRIGHT`] fraction.
fn keep(n: usize) -> usize {
    n - (BRIGHT * n as f64).round() as usize
}

/// Least-squares `b` of `y_k = b . l_k` over `chosen`; `None` if too few or degenerate.
fn solve(dirs: &[Vector3<f64>], y: &[f64], chosen: &[usize]) -> Option<Vector3<f64>> {
    if chosen.len() < MIN_SAMPLES {
        return None;
    }
    let mut a = Matrix3::zeros();
    let mut rhs = Vector3::zeros();
    for &k in chosen {
        a += dirs[k] * dirs[k].transpose();
        rhs += dirs[k] * y[k];
    }
    // Lamps nearly in one plane leave b undetermined across it.
    let eig = a.symmetric_eigenvalues();
    if eig.min() < 1e-4 * eig.max() {
        return None;
    }
    let b = a.cholesky()?.solve(&rhs);
    (b.norm() > 0.0 && b.iter().all(|x| x.is_finite())).then_some(b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{predict, Basis, Light, SurfacePoint};

    /// Lamps on three rings at 600 mm from the z axis, every 10 degrees.
    fn lamps() -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for z in [-150.0, 150.0, 450.0] {
            for k in 0..36 {
                let a = f64::from(k * 10).to_radians();
                out.push(Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), z));
            }
        }
        out
    }

    /// The model's own prediction (diffuse plus a glaze), clamped where unusable, noise-free.
    fn samples(point: &SurfacePoint, w: &[f64], bases: &[Basis]) -> Vec<Sample> {
        lamps()
            .iter()
            .enumerate()
            .filter_map(|(k, &l)| {
                let eta = 0.8 + 0.1 * (k % 3) as f64;
                let p = predict(point, &Light::fixed(l, eta, Falloff::None), bases, w);
                let grey = if p.shading.usable() {
                    p.rgb.sum() / 3.0
                } else {
                    0.0
                };
                (grey < 255.0).then_some(Sample {
                    lamp: l,
                    eta,
                    falloff: Falloff::None,
                    grey,
                })
            })
            .collect()
    }

    #[test]
    fn a_glazed_lambertian_points_normal_is_found_despite_its_highlights() {
        let bases = [
            Basis::diffuse(Vector3::x()),
            Basis::diffuse(Vector3::y()),
            Basis::diffuse(Vector3::z()),
            Basis::specular(Vector3::new(70.0, 75.0, 80.0), -45.0),
        ];
        let camera = Vector3::new(1000.0, 0.0, 0.0);
        let mut worst: f64 = 0.0;
        for (k, n) in [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.8, 0.5, 0.2),
            Vector3::new(0.6, -0.6, -0.3),
            Vector3::new(0.5, 0.1, 0.7),
        ]
        .iter()
        .enumerate()
        {
            let n = n.normalize();
            let x = n * 80.0;
            let point = SurfacePoint { x, n, camera };
            let w = [150.0, 90.0, 60.0, 0.4 + 0.2 * k as f64];
            let got = pixel_normal(&x, &camera, &samples(&point, &w, &bases)).expect("normal");
            let err = got.normal.dot(&n).clamp(-1.0, 1.0).acos().to_degrees();
            worst = worst.max(err);
            // Grey albedo: the mean diffuse weight.
            assert!((got.albedo - 100.0).abs() < 3.0, "{}", got.albedo);
        }
        // The lobe's tail (exp(rho alpha^2) at the kept samples) is the only model error left.
        assert!(worst < 1.0, "worst normal error {worst} deg");
    }

    #[test]
    fn too_few_or_coplanar_lamps_give_no_normal() {
        let camera = Vector3::new(1000.0, 0.0, 0.0);
        let x = Vector3::new(80.0, 0.0, 0.0);
        let flat: Vec<Sample> = (0..20)
            .map(|k| {
                let a = f64::from(k * 4 - 40).to_radians();
                Sample {
                    lamp: Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), 0.0) + x,
                    eta: 1.0,
                    falloff: Falloff::None,
                    grey: 100.0 * a.cos(),
                }
            })
            .collect();
        assert!(pixel_normal(&x, &camera, &flat).is_none());
        assert!(pixel_normal(&x, &camera, &flat[..3]).is_none());
        assert!(pixel_normal(&x, &camera, &[]).is_none());
    }
}
