//! In-memory synthetic problems with known truth, for the fit's tests and benchmark: a sphere
//! (ray-cast exactly) under lights around the vertical axis, albedo patches, a smooth specular
//! weight, rendered with [`crate::model::predict`] plus seeded Gaussian noise, clipped at 255.
//! The observations go through the same [`Selection`] steps as a loaded session.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::observations::{pixel_geometry, FrameInfo, Observations, Selection, ShapeMaps};
use super::problem::BasisSet;
use crate::geometry::{Camera, Falloff};
use crate::model::{predict, Basis, Light};
use crate::rng::{SplitMix64, GOLDEN};

/// How to build the scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SphereSpec {
    /// Image width (px).
    pub width: u32,
    /// Image height (px).
    pub height: u32,
    /// Focal length (px); the sphere's radius in the image is about `focal * radius / distance`.
    pub focal: f64,
    /// Camera distance from the sphere's centre (mm), on +x.
    pub distance: f64,
    /// Sphere radius (mm).
    pub radius: f64,
    /// Lamp heights (mm), one ring of lights per height at 600 mm from the axis.
    pub lamp_heights: Vec<f64>,
    /// Lights per ring, evenly spaced over `(-170, 170)` degrees from the camera direction.
    pub per_ring: usize,
    /// Noise sigma (8-bit units).
    pub sigma: f64,
    /// Specular bases: 1 (one glaze) or 2 (left and right halves, two glazes).
    pub specular: usize,
    /// RNG seed.
    pub seed: u64,
    /// The first glaze's `rho` instead of its default (-45).
    pub rho: Option<f64>,
    /// One albedo and one specular weight everywhere (a texture-less object).
    pub uniform: bool,
    /// Radiance factor before noise and clipping (an exposure: above 1 the highlights clip).
    pub gain: f64,
    /// `(height index, position)` of every lamp instead of the rings of `lamp_heights`.
    pub lights: Option<Vec<(usize, Vector3<f64>)>>,
}

impl SphereSpec {
    /// A small scene (about 1,800 pixels x 48 frames) for unit tests.
    pub fn small(seed: u64) -> SphereSpec {
        SphereSpec {
            width: 64,
            height: 64,
            focal: 144.0,
            distance: 600.0,
            radius: 100.0,
            lamp_heights: vec![0.0, 200.0, 400.0],
            per_ring: 16,
            sigma: 2.0,
            specular: 1,
            seed,
            rho: None,
            uniform: false,
            gain: 1.0,
            lights: None,
        }
    }

    /// The paper's size: about 35,000 object pixels, 3 heights x 34 positions = 102 frames.
    pub fn paper(seed: u64) -> SphereSpec {
        SphereSpec {
            width: 640,
            height: 480,
            focal: 630.0,
            distance: 600.0,
            radius: 100.0,
            lamp_heights: vec![0.0, 200.0, 400.0],
            per_ring: 34,
            sigma: 2.0,
            specular: 1,
            seed,
            rho: None,
            uniform: false,
            gain: 1.0,
            lights: None,
        }
    }
}

/// A synthetic problem with its truth.
#[derive(Debug, Clone)]
pub struct Synthetic {
    /// The observations (exact shape and lights).
    pub observations: Observations,
    /// Mask and (exact) range.
    pub maps: ShapeMaps,
    /// True bases (generic layout: 3 diffuse + `specular`).
    pub truth: BasisSet,
    /// True weights per kept pixel, `P x N` row-major (same pixel order as the observations).
    pub truth_weights: Vec<f64>,
    /// Noise sigma.
    pub sigma: f64,
}

/// True bases of the fixture: generic diffuse plus one or two glazes.
pub fn truth_bases(specular: usize) -> BasisSet {
    truth_bases_with(specular, None)
}

/// [`truth_bases`] with the first glaze's `rho` replaced by `rho`.
fn truth_bases_with(specular: usize, rho: Option<f64>) -> BasisSet {
    let mut set = BasisSet::generic(specular);
    let glazes = [
        (Vector3::new(70.0, 75.0, 80.0), -45.0),
        (Vector3::new(90.0, 70.0, 55.0), -150.0),
    ];
    for k in 0..specular {
        let (s, rho0) = glazes[k % 2];
        let rho = if k == 0 { rho.unwrap_or(rho0) } else { rho0 };
        set.bases[3 + k] = Basis::specular(s, rho);
    }
    set
}

/// True weights at pixel `(u, v)` of an image `w x h` for `n` bases (`uniform`: those of the
/// image centre everywhere).
fn truth_weight(u: u32, v: u32, w: u32, h: u32, specular: usize, uniform: bool) -> Vec<f64> {
    let (u, v) = if uniform { (w / 2, h / 2) } else { (u, v) };
    const PALETTE: [[f64; 3]; 4] = [
        [180.0, 70.0, 50.0],
        [60.0, 150.0, 90.0],
        [80.0, 90.0, 190.0],
        [170.0, 160.0, 110.0],
    ];
    let cell = (w / 10).max(2);
    let k = ((u / cell + 2 * (v / cell)) % 4) as usize;
    let mut out = PALETTE[k].to_vec();
    let (x, y) = (f64::from(u) / f64::from(w), f64::from(v) / f64::from(h));
    let spec = 0.65 + 0.35 * (5.0 * x).sin() * (4.0 * y + 1.0).cos();
    for g in 0..specular {
        let mine = specular == 1 || (g == 0) == (u < w / 2);
        out.push(if mine { spec } else { 0.0 });
    }
    out
}

/// Build the sphere problem.
pub fn sphere(spec: &SphereSpec) -> Synthetic {
    sphere_with_range(spec, |_| {})
}

/// The sphere problem as a range finder that records the exact distances edited by
/// `damage` (holes, spikes) would give it: the pixels, their geometry and the usable
/// observations come from the damaged map, the images from the true sphere.
/// [`Synthetic::maps`] holds the damaged map.
pub fn sphere_with_range(spec: &SphereSpec, damage: impl FnOnce(&mut Vec<f32>)) -> Synthetic {
    let (w, h) = (spec.width, spec.height);
    let camera = Camera::look_at(
        spec.focal,
        spec.focal,
        f64::from(w - 1) / 2.0,
        f64::from(h - 1) / 2.0,
        w,
        h,
        Vector3::new(spec.distance, 0.0, 0.0),
        Vector3::zeros(),
        Vector3::z(),
    )
    .unwrap_or_else(|e| panic!("fixture camera: {e}"));
    let c = camera.centre();
    let mut mask = vec![false; (w * h) as usize];
    let mut range = vec![f32::NAN; (w * h) as usize];
    for v in 0..h {
        for u in 0..w {
            let r = camera.ray(f64::from(u), f64::from(v));
            // |c + λ r|² = R²: λ² + 2 λ (c·r) + |c|² − R² = 0, the nearer root.
            let bq = c.dot(&r);
            let disc = bq * bq - (c.norm_squared() - spec.radius * spec.radius);
            if disc > 0.0 {
                let k = (v * w + u) as usize;
                mask[k] = true;
                range[k] = (-bq - disc.sqrt()) as f32;
            }
        }
    }
    let exact = range.clone();
    damage(&mut range);
    let maps = ShapeMaps {
        camera,
        mask,
        range,
    };
    // The true surface point of each pixel, where the images come from.
    let true_points = {
        let exact_maps = ShapeMaps {
            range: exact,
            ..maps.clone()
        };
        let mut by_pixel = vec![None; (w * h) as usize];
        for px in pixel_geometry(&exact_maps).0 {
            by_pixel[(px.v * w + px.u) as usize] = Some(px.point);
        }
        by_pixel
    };
    let lights: Vec<(usize, Vector3<f64>)> = match &spec.lights {
        Some(l) => l.clone(),
        None => spec
            .lamp_heights
            .iter()
            .enumerate()
            .flat_map(|(hi, z)| {
                (0..spec.per_ring).map(move |k| {
                    let t = if spec.per_ring > 1 {
                        k as f64 / (spec.per_ring - 1) as f64
                    } else {
                        0.5
                    };
                    let angle = (-170.0 + 340.0 * t).to_radians();
                    (
                        hi,
                        Vector3::new(600.0 * angle.cos(), 600.0 * angle.sin(), *z),
                    )
                })
            })
            .collect(),
    };
    let frames: Vec<FrameInfo> = lights
        .iter()
        .enumerate()
        .map(|(i, &(height, pos))| FrameInfo {
            index: i,
            file: format!("frames/{i:04}.png"),
            height,
            light: Light::fixed(pos, 1.0, Falloff::InverseSquare),
        })
        .collect();
    let truth = truth_bases_with(spec.specular, spec.rho);
    let selection = Selection::new(&maps, frames);
    let n = truth.len();
    let weights_of = |u: u32, v: u32| truth_weight(u, v, w, h, spec.specular, spec.uniform);
    let samples: Vec<Vec<Option<[f32; 3]>>> = (0..selection.frames().len())
        .into_par_iter()
        .map(|f| {
            let seed = spec.seed.wrapping_mul(1_000_003).wrapping_add(f as u64) ^ GOLDEN;
            // The pool's reserve draws its own noise: the usable samples' is what it was
            // before the reserve existed.
            let (mut rng, mut reserve_rng) = (SplitMix64::new(seed), SplitMix64::new(!seed));
            let light = selection.frames()[f].light;
            selection
                .frame_pixels(f)
                .iter()
                .enumerate()
                .map(|(k, &p)| {
                    let rng = if selection.is_usable(f, k) {
                        &mut rng
                    } else {
                        &mut reserve_rng
                    };
                    let px = &selection.pixels()[p as usize];
                    let wt = weights_of(px.u, px.v);
                    // A pixel the damaged map invented (none here: damage only removes or
                    // moves) would render at its recorded point.
                    let point = true_points[(px.v * w + px.u) as usize].unwrap_or(px.point);
                    let at = predict(&point, &light, &truth.bases, &wt);
                    // Light from behind the true surface reaches nothing.
                    let rgb = if at.shading.cos_beta > 0.0 {
                        at.rgb * spec.gain
                    } else {
                        Vector3::zeros()
                    };
                    let noisy = rgb.map(|x| x + spec.sigma * rng.gaussian());
                    if noisy.iter().any(|&x| x >= 255.0) {
                        None
                    } else {
                        Some([noisy.x as f32, noisy.y as f32, noisy.z as f32])
                    }
                })
                .collect()
        })
        .collect();
    let observations = selection.assemble(samples);
    let truth_weights = observations
        .pixels
        .iter()
        .flat_map(|px| weights_of(px.u, px.v))
        .collect::<Vec<f64>>();
    debug_assert_eq!(truth_weights.len(), observations.pixel_count() * n);
    Synthetic {
        observations,
        maps,
        truth,
        truth_weights,
        sigma: spec.sigma,
    }
}
