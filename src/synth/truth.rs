//! The per-pixel ground truth of a scene seen by a camera: the exact ray-cast distance map
//! (eq 12), the object mask, the model's eq 11 stencil normals computed FROM THE TRUE DISTANCES
//! (the normals the forward model sees at the truth, so that the model is exact there), the
//! analytic normals, and the true weights.
//!
//! Mask rule: a pixel is in the mask when its ray hits the object and its stencil normal is
//! computable under the model's boundary rule ([`Stencil::from_mask`] with the mask itself) and
//! not degenerate. Dropping a pixel can change its neighbours' stencils, so the rule is applied
//! until nothing changes: the mask written to `mask.png` is a fixed point, and a fit that derives
//! stencils from it gets exactly these normals.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::scene::Scene;
use crate::geometry::Camera;
use crate::model::{stencil_rays, surface_point, Stencil, SurfacePoint, NEIGHBOUR_OFFSETS};

/// Ground truth maps, row-major `v * width + u`.
#[derive(Debug, Clone)]
pub struct GroundTruth {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Ray-cast distance along each pixel's ray (mm); NaN where the ray misses.
    pub hit_lambda: Vec<f64>,
    /// Object mask (see the module docs).
    pub mask: Vec<bool>,
    /// The mask pixels' indices, ascending.
    pub pixels: Vec<usize>,
    /// Per image pixel: its number in `pixels`, or `u32::MAX` outside the mask.
    pub slot: Vec<u32>,
    /// Per mask pixel: the point on its ray and the eq 11 stencil normal from the true distances.
    pub points: Vec<SurfacePoint>,
    /// Per mask pixel: the stencil used.
    pub stencils: Vec<Stencil>,
    /// Per mask pixel: the analytic normal of the shape at the point.
    pub analytic_normals: Vec<Vector3<f64>>,
    /// Per mask pixel, `n_bases` true weights each (basis order of `Scene::bases`).
    pub weights: Vec<f64>,
    /// Number of bases.
    pub n_bases: usize,
}

impl GroundTruth {
    /// Ray-cast the scene through every pixel and derive the maps.
    pub fn compute(scene: &Scene, camera: &Camera) -> GroundTruth {
        let (w, h) = (camera.width() as usize, camera.height() as usize);
        let c = camera.centre();
        let t_max = c.norm() + 2.0 * scene.shape.bounding_radius();
        let hit_lambda: Vec<f64> = (0..w * h)
            .into_par_iter()
            .map(|i| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                scene
                    .shape
                    .intersect(&c, &camera.ray(u, v), 0.0, t_max)
                    .unwrap_or(f64::NAN)
            })
            .collect();
        let mut mask: Vec<bool> = hit_lambda.iter().map(|l| l.is_finite()).collect();
        let (stencils, points) = loop {
            prune_to_fixed_point(&mut mask, w, h);
            let pixels: Vec<usize> = (0..w * h).filter(|&i| mask[i]).collect();
            let geometry: Vec<Option<(Stencil, SurfacePoint)>> = pixels
                .par_iter()
                .map(|&i| pixel_point(camera, &hit_lambda, &mask, w, h, i))
                .collect();
            let mut dropped = false;
            for (&i, g) in pixels.iter().zip(&geometry) {
                if g.is_none() {
                    mask[i] = false;
                    dropped = true;
                }
            }
            if !dropped {
                let (s, p): (Vec<Stencil>, Vec<SurfacePoint>) = geometry.into_iter().flatten().unzip();
                break (s, p);
            }
        };
        let pixels: Vec<usize> = (0..w * h).filter(|&i| mask[i]).collect();
        let mut slot = vec![u32::MAX; w * h];
        for (k, &i) in pixels.iter().enumerate() {
            slot[i] = k as u32;
        }
        let analytic_normals: Vec<Vector3<f64>> =
            points.iter().map(|p| scene.shape.normal(&p.x)).collect();
        let n_bases = scene.bases.len();
        let weights: Vec<f64> = points
            .par_iter()
            .flat_map_iter(|p| scene.textures.weights(&p.x))
            .collect();
        debug_assert_eq!(weights.len(), pixels.len() * n_bases);
        GroundTruth {
            width: w,
            height: h,
            hit_lambda,
            mask,
            pixels,
            slot,
            points,
            stencils,
            analytic_normals,
            weights,
            n_bases,
        }
    }

    /// The true weights of mask pixel number `k` (index into `pixels`).
    pub fn pixel_weights(&self, k: usize) -> &[f64] {
        &self.weights[k * self.n_bases..(k + 1) * self.n_bases]
    }

    /// Number of object pixels.
    pub fn object_pixels(&self) -> usize {
        self.pixels.len()
    }

    /// The true distance map restricted to the mask (NaN elsewhere).
    pub fn distance_map(&self) -> Vec<f64> {
        self.hit_lambda
            .iter()
            .zip(&self.mask)
            .map(|(&l, &m)| if m { l } else { f64::NAN })
            .collect()
    }
}

/// Whether pixel `(u + du, v + dv)` exists and is in the mask.
fn inside(mask: &[bool], w: usize, h: usize, i: usize, (du, dv): (i32, i32)) -> bool {
    let (u, v) = ((i % w) as i64 + i64::from(du), (i / w) as i64 + i64::from(dv));
    u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h && mask[v as usize * w + u as usize]
}

/// The stencil of mask pixel `i` under the model's boundary rule, if any.
pub fn stencil_of(mask: &[bool], w: usize, h: usize, i: usize) -> Option<Stencil> {
    let n = NEIGHBOUR_OFFSETS.map(|o| inside(mask, w, h, i, o));
    Stencil::from_mask(n[1], n[2], n[3], n[4])
}

/// Drop mask pixels without a stencil until every remaining one has one.
fn prune_to_fixed_point(mask: &mut [bool], w: usize, h: usize) {
    loop {
        let drop: Vec<usize> = (0..w * h)
            .filter(|&i| mask[i] && stencil_of(mask, w, h, i).is_none())
            .collect();
        if drop.is_empty() {
            return;
        }
        for i in drop {
            mask[i] = false;
        }
    }
}

/// The stencil, point and eq 11 normal of mask pixel `i` from the distance map `lambda`
/// (`None` if it has no stencil, or its stencil uses a non-finite distance or is degenerate).
pub fn pixel_point(
    camera: &Camera,
    lambda: &[f64],
    mask: &[bool],
    w: usize,
    h: usize,
    i: usize,
) -> Option<(Stencil, SurfacePoint)> {
    let stencil = stencil_of(mask, w, h, i)?;
    let (u, v) = ((i % w) as f64, (i / w) as f64);
    let rays = stencil_rays(camera, u, v);
    let mut lambdas = [f64::NAN; 5];
    for (k, (du, dv)) in NEIGHBOUR_OFFSETS.iter().enumerate() {
        if k == 0 || stencil.uses(k) {
            let j = ((v as i64 + i64::from(*dv)) as usize) * w + (u as i64 + i64::from(*du)) as usize;
            lambdas[k] = lambda[j];
            if !lambdas[k].is_finite() {
                return None;
            }
        }
    }
    let point = surface_point(&camera.centre(), &stencil, &rays, &lambdas)?;
    Some((stencil, point))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SceneKind, SyntheticCameraConfig};
    use crate::geometry::Calibration;

    fn camera() -> Camera {
        Camera::look_at(
            520.0,
            520.0,
            63.5,
            47.5,
            128,
            96,
            Vector3::new(1000.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera")
    }

    #[test]
    fn mask_is_a_fixed_point_and_normals_match_the_surface() {
        for scene_kind in [SceneKind::Sphere, SceneKind::Vase, SceneKind::Tile] {
            let spec = SyntheticCameraConfig {
                scene: scene_kind,
                ..SyntheticCameraConfig::default()
            };
            let scene = Scene::new(&spec, &Calibration::IDENTITY);
            let cam = camera();
            let t = GroundTruth::compute(&scene, &cam);
            let (w, h) = (t.width, t.height);
            assert!(t.object_pixels() > 1000, "{scene_kind:?}");
            let c = cam.centre();
            let mut central_err: f64 = 0.0;
            for (k, &i) in t.pixels.iter().enumerate() {
                // Fixed point: the stencil from the final mask is the one used.
                assert_eq!(stencil_of(&t.mask, w, h, i), Some(t.stencils[k]));
                let p = &t.points[k];
                assert!((p.x - cam.point((i % w) as f64, (i / w) as f64, t.hit_lambda[i])).norm() < 1e-9);
                assert!(scene.shape.implicit(&p.x).abs() < 1e-6);
                let view = (c - p.x).normalize();
                let n_true = t.analytic_normals[k];
                if t.stencils[k] == Stencil::CENTRAL && n_true.dot(&view) > 0.5 {
                    let err = p.n.dot(&n_true).clamp(-1.0, 1.0).acos().to_degrees();
                    central_err = central_err.max(err);
                }
            }
            // Smooth surfaces away from the silhouette: the eq 11 normal is the analytic one
            // up to the O(h) discretisation (pixel footprint ~2 mm here), except on the Voronoi-
            // free geometry edges (tile rim, vase caps are invisible from this camera).
            assert!(central_err < 3.0, "{scene_kind:?}: {central_err} deg");
            assert_eq!(t.weights.len(), t.object_pixels() * scene.bases.len());
        }
    }
}
