//! Where a fit starts when the session has no range map: the distances along every mask
//! pixel's ray from the images themselves. Pure: the frames' samples come in as plain data
//! ([`crate::fit::io::photometric`] reads them).
//!
//! Near-light photometric stereo and integration, alternated ([`ROUNDS`] at most):
//! 1. every pixel's point is its ray at the current distance (at first one distance for all);
//! 2. its normal from its most nearly diffuse samples under the commanded lamps
//!    ([`photometric::pixel_normal`]: the light directions depend on where the point is,
//!    which is why the rounds repeat);
//! 3. the normals integrated to log-distances over the mask ([`poisson`]);
//! 4. the scale ([`Scale`]): the integration leaves one factor free per connected region, and
//!    the model has no fall-off to fix it, so it comes from the configured object: the nearest
//!    point of the surface ([`nearest`]) is put at `D - rho`, `D` the distance from the camera centre to the
//!    object's centre (`session.json`'s `object.centre_mm`, the config's `[object] centre_mm`),
//!    `rho` the object's half-width, from the smaller angular half-extent of the mask about the
//!    centre (the radius of the sphere that fills that angle). Exact for a sphere centred
//!    there and for an object of revolution seen across its axis (a vase, a pot), whose depth
//!    is its width.
//!
//! Then the fit runs unchanged on this map as it would on a range finder's. The scene scale
//! is a gauge of a full fit (`fit::gauge`), so an error in `D` moves the fitted lights, not
//! the normals.

pub mod photometric;
pub mod poisson;

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::Serialize;

use crate::geometry::Camera;
use crate::model::Light;
use photometric::{pixel_normal, Sample};
use poisson::{degrees, edge_difference, integrate, Edge};

/// Rounds of normals and integration at most.
pub const ROUNDS: usize = 5;
/// A round whose distances move less than this (mm, at every pixel) ends the rounds.
pub const SETTLED_MM: f64 = 0.05;
/// CG tolerance of the integration (relative residual).
pub const CG_TOLERANCE: f64 = 1e-9;
/// CG iterations at most per integration.
pub const CG_MAX_ITERATIONS: usize = 20_000;

/// What the start needs: the camera, the mask, each frame's lamp as commanded, each mask
/// pixel's samples, and the configured object centre.
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    /// The camera (eq 12).
    pub camera: &'a Camera,
    /// Object pixels, row-major.
    pub mask: &'a [bool],
    /// Per frame its lamp: commanded position (object frame) and `eta` in force.
    pub lamps: &'a [Light],
    /// Per mask pixel (row-major order), its unsaturated samples `(frame, grey)`: the mean
    /// of the linear channels in 8-bit units.
    pub samples: &'a [Vec<(u16, f32)>],
    /// The object's centre, object frame (mm).
    pub object_centre: Vector3<f64>,
}

/// How the scale was fixed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scale {
    /// Distance from the camera centre to the object's centre (mm).
    pub object_distance_mm: f64,
    /// The object's half-width: the radius seen under the mask's smaller angular half-extent
    /// about the centre (mm).
    pub half_width_mm: f64,
    /// Where the nearest surface point was put: `object_distance_mm - half_width_mm`.
    pub nearest_mm: f64,
}

/// The start, for the fit and its report (`initial_shape`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Start {
    /// Distance along each pixel's ray (mm), row-major, NaN off the mask and where no
    /// distance could be integrated.
    #[serde(skip)]
    pub range: Vec<f32>,
    /// `photometric-stereo`.
    pub source: &'static str,
    /// Mask pixels.
    pub mask_pixels: usize,
    /// Pixels with a photometric normal (last round).
    pub normals: usize,
    /// Pixels with a distance (a normal, or a neighbour with one).
    pub pixels: usize,
    /// Rounds run.
    pub rounds: usize,
    /// The largest distance change of the last round (mm).
    pub last_change_mm: f64,
    /// CG iterations of the last integration.
    pub cg_iterations: usize,
    /// How the scale was fixed.
    pub scale: Scale,
    /// Wall time (s).
    pub seconds: f64,
}

/// The fraction of the distances below a surface's "nearest point" ([`nearest`]).
pub const NEAREST_QUANTILE: f64 = 0.002;

/// A surface's nearest distance, robustly: the [`NEAREST_QUANTILE`] quantile of `lambda` (at
/// least the third smallest), so that one stray pixel does not set the scale. On a smooth
/// convex object it is within ~0.1 mm of the minimum (the vase: 0.0002 mm). `NaN` if empty.
pub fn nearest(lambda: &[f64]) -> f64 {
    let mut v: Vec<f64> = lambda.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let k = ((NEAREST_QUANTILE * v.len() as f64) as usize).max(2);
    v[k.min(v.len() - 1)]
}

/// Why there is no start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StartError {
    #[error("the mask has no object pixel")]
    EmptyMask,
    #[error("the object centre {0:?} is at the camera centre")]
    CentreAtCamera([f64; 3]),
    #[error(
        "the nearest surface point would be at {nearest_mm:.1} mm (object distance \
         {distance_mm:.1} mm, half-width {half_width_mm:.1} mm): object.centre_mm is not in \
         front of the camera or the mask is wider than the object"
    )]
    BadScale {
        nearest_mm: f64,
        distance_mm: f64,
        half_width_mm: f64,
    },
    #[error(
        "photometric stereo found no normal at any of the {0} mask pixels (too few lit, \
         unsaturated samples, or lamps in one plane)"
    )]
    NoNormal(usize),
}

/// The distances of every mask pixel from the images (see the module docs).
pub fn photometric_start(input: &Input<'_>) -> Result<Start, StartError> {
    let started = std::time::Instant::now();
    let cam = input.camera;
    let (w, h) = (cam.width() as usize, cam.height() as usize);
    let pixels: Vec<usize> = (0..w * h).filter(|&k| input.mask[k]).collect();
    assert_eq!(pixels.len(), input.samples.len(), "samples per mask pixel");
    if pixels.is_empty() {
        return Err(StartError::EmptyMask);
    }
    let centre = cam.centre();
    let rays: Vec<Vector3<f64>> = pixels
        .iter()
        .map(|&k| cam.ray((k % w) as f64, (k / w) as f64))
        .collect();
    let scale = scale_of(cam, &rays, &input.object_centre)?;
    let node_of = {
        let mut node = vec![u32::MAX; w * h];
        for (i, &k) in pixels.iter().enumerate() {
            node[k] = i as u32;
        }
        node
    };
    let samples: Vec<Vec<Sample>> = input
        .samples
        .iter()
        .map(|s| {
            s.iter()
                .map(|&(f, grey)| {
                    let lamp = &input.lamps[usize::from(f)];
                    Sample {
                        lamp: lamp.position,
                        eta: lamp.eta,
                        falloff: lamp.falloff,
                        grey: f64::from(grey),
                    }
                })
                .collect()
        })
        .collect();

    let mut lambda = vec![scale.nearest_mm; pixels.len()];
    let mut log_lambda = Vec::new();
    let (mut rounds, mut change, mut cg, mut normals_found) = (0, f64::INFINITY, 0, 0);
    let mut has_edge = vec![false; pixels.len()];
    while rounds < ROUNDS && change > SETTLED_MM {
        rounds += 1;
        let normals: Vec<Option<Vector3<f64>>> = (0..pixels.len())
            .into_par_iter()
            .map(|i| {
                let x = centre + rays[i] * lambda[i];
                pixel_normal(&x, &centre, &samples[i]).map(|p| p.normal)
            })
            .collect();
        normals_found = normals.iter().flatten().count();
        if normals_found == 0 {
            return Err(StartError::NoNormal(pixels.len()));
        }
        let edges = edges_of(&pixels, &node_of, w, h, &normals, &rays);
        let (l, stats) = integrate(
            pixels.len(),
            &edges,
            &log_lambda,
            CG_TOLERANCE,
            CG_MAX_ITERATIONS,
        );
        cg = stats.iterations;
        has_edge = degrees(pixels.len(), &edges)
            .iter()
            .map(|&d| d > 0)
            .collect();
        let reached: Vec<f64> = l
            .iter()
            .zip(&has_edge)
            .filter(|(_, &e)| e)
            .map(|(l, _)| *l)
            .collect();
        let low = nearest(&reached);
        let next: Vec<f64> = l
            .iter()
            .map(|x| scale.nearest_mm * (x - low).exp())
            .collect();
        change = next
            .iter()
            .zip(&lambda)
            .zip(&has_edge)
            .filter(|(_, &e)| e)
            .map(|((a, b), _)| (a - b).abs())
            .fold(0.0, f64::max);
        lambda = next;
        log_lambda = l;
    }
    let mut range = vec![f32::NAN; w * h];
    for (i, &k) in pixels.iter().enumerate() {
        if has_edge[i] {
            range[k] = lambda[i] as f32;
        }
    }
    Ok(Start {
        range,
        source: "photometric-stereo",
        mask_pixels: pixels.len(),
        normals: normals_found,
        pixels: has_edge.iter().filter(|&&e| e).count(),
        rounds,
        last_change_mm: change,
        cg_iterations: cg,
        scale,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// The 4-neighbour edges between mask pixels where at least one end has a normal (a pixel
/// without one takes its neighbour's for the edge).
fn edges_of(
    pixels: &[usize],
    node_of: &[u32],
    w: usize,
    h: usize,
    normals: &[Option<Vector3<f64>>],
    rays: &[Vector3<f64>],
) -> Vec<Edge> {
    let mut edges = Vec::new();
    for (a, &k) in pixels.iter().enumerate() {
        let (u, v) = (k % w, k / w);
        let right = (u + 1 < w).then_some(k + 1);
        let down = (v + 1 < h).then_some(k + w);
        for kk in [right, down].into_iter().flatten() {
            let b = node_of[kk];
            if b == u32::MAX {
                continue;
            }
            let b = b as usize;
            let (na, nb) = match (normals[a], normals[b]) {
                (Some(na), Some(nb)) => (na, nb),
                (Some(n), None) | (None, Some(n)) => (n, n),
                (None, None) => continue,
            };
            if let Some(d) = edge_difference(&na, &nb, &rays[a], &rays[b]) {
                edges.push(Edge {
                    a: a as u32,
                    b: b as u32,
                    difference: d,
                });
            }
        }
    }
    edges
}

/// The scale rule of the module docs, from the mask pixels' `rays`.
fn scale_of(
    cam: &Camera,
    rays: &[Vector3<f64>],
    object_centre: &Vector3<f64>,
) -> Result<Scale, StartError> {
    let to_centre = object_centre - cam.centre();
    let distance = to_centre.norm();
    if !distance.is_finite() || distance <= 1e-9 {
        return Err(StartError::CentreAtCamera((*object_centre).into()));
    }
    let axis = to_centre / distance;
    // Image directions on that plane: the camera's u and v axes made orthogonal to `axis`.
    let along = |d: Vector3<f64>| (d - axis * d.dot(&axis)).normalize();
    let e1 = along(cam.r_inv().column(0).into_owned());
    let e2 = axis.cross(&e1);
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for r in rays {
        let t = r.dot(&axis);
        if t <= 0.0 {
            continue;
        }
        let p = r * (distance / t) - to_centre;
        for (i, e) in [e1, e2].iter().enumerate() {
            let x = p.dot(e);
            lo[i] = lo[i].min(x);
            hi[i] = hi[i].max(x);
        }
    }
    // The silhouette is where the view cone touches the object: a half-extent `e` on the
    // plane is the angle atan(e / D), and the radius of a sphere (or of a body of revolution
    // across its axis) seen under that angle is D sin(atan(e / D)).
    // Pixel centres: the silhouette lies half a pixel further out on average.
    let (cu, cv) = (f64::from(cam.width()) / 2.0, f64::from(cam.height()) / 2.0);
    let pixel = distance * cam.ray(cu, cv).angle(&cam.ray(cu + 1.0, cv));
    let extent = 0.5 * (hi[0] - lo[0]).min(hi[1] - lo[1]) + 0.5 * pixel;
    let half_width = distance * (extent / distance).atan().sin();
    let nearest = distance - half_width;
    if !(nearest.is_finite() && nearest > 0.05 * distance) {
        return Err(StartError::BadScale {
            nearest_mm: nearest,
            distance_mm: distance,
            half_width_mm: half_width,
        });
    }
    Ok(Scale {
        object_distance_mm: distance,
        half_width_mm: half_width,
        nearest_mm: nearest,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};

    /// The fixture's sphere (radius 100 mm at 600 mm, lamps on three rings), its samples
    /// grey and by mask pixel: the start finds the sphere, scale included.
    #[test]
    fn the_fixture_sphere_is_recovered_from_its_images() {
        let spec = SphereSpec::small(3);
        let s = sphere(&spec);
        let (w, h) = (spec.width as usize, spec.height as usize);
        let obs = &s.observations;
        let mut node = vec![usize::MAX; w * h];
        let mut count = 0;
        for (n, &m) in node.iter_mut().zip(&s.maps.mask) {
            if m {
                *n = count;
                count += 1;
            }
        }
        let mut samples = vec![Vec::new(); count];
        for (p, px) in obs.pixels.iter().enumerate() {
            let i = node[px.v as usize * w + px.u as usize];
            for k in obs.range(p) {
                let grey = obs.rgb[k].iter().sum::<f32>() / 3.0;
                samples[i].push((obs.frame_of[k], grey));
            }
        }
        let lamps: Vec<Light> = obs.frames.iter().map(|f| f.light).collect();
        let start = photometric_start(&Input {
            camera: &s.maps.camera,
            mask: &s.maps.mask,
            lamps: &lamps,
            samples: &samples,
            object_centre: Vector3::zeros(),
        })
        .expect("start");
        // The sphere's nearest point is at 500 mm; its half-width is the radius (up to the
        // mask's pixel steps).
        assert!((start.scale.object_distance_mm - 600.0).abs() < 1e-9);
        assert!(
            (start.scale.half_width_mm - 100.0).abs() < 3.0,
            "{:?}",
            start.scale
        );
        let mut errors = Vec::new();
        for k in 0..w * h {
            if s.maps.mask[k] && start.range[k].is_finite() {
                errors.push((f64::from(start.range[k]) - f64::from(s.maps.range[k])).abs());
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        assert!(start.pixels > count * 9 / 10, "{} of {count}", start.pixels);
        assert!(median < 3.0, "median distance error {median} mm, {start:?}");
    }
}

#[cfg(test)]
mod session_tests;
