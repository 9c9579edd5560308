//! Target shapes, each as a mask and a distance along every pixel's ray in the fit's own
//! camera, so that the estimator's eq 11 normals and eq 12 points describe them exactly as
//! they describe the fitted object. The analytic shapes are placed where the object is
//! ([`Placement`]): centred on the ray through its points' centroid, as wide as it.
//!
//! - `object`: the fitted distances.
//! - `sphere`: radius the object's half-extent, its front at the centroid's depth.
//! - `plane`: a square facing the camera through the centroid, side twice that radius.
//! - `bumps`: the same square displaced towards the camera by a smooth height field (a few
//!   crossed sinusoids, slopes up to ~30 degrees), the paper's "rough surface".
//! - a depth map: a float32 `[height, width]` array of distances along the rays (mm), like
//!   `range.npy` and a fit's `distance.npy`; NaN where there is no surface.

use nalgebra::Vector3;

use crate::fit::observations::{Pixel, ShapeMaps};
use crate::geometry::Camera;

/// A target shape.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// The fitted object.
    Object,
    /// A sphere where the object is.
    Sphere,
    /// A square facing the camera.
    Plane,
    /// The square with bumps.
    Bumps,
    /// Distances along the rays, row-major `height x width` (NaN: none).
    Depth(Vec<f32>),
}

impl Shape {
    /// The name for messages.
    pub fn name(&self) -> &'static str {
        match self {
            Shape::Object => "object",
            Shape::Sphere => "sphere",
            Shape::Plane => "plane",
            Shape::Bumps => "bumps",
            Shape::Depth(_) => "depth map",
        }
    }
}

/// Where the object is, seen from the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placement {
    /// The camera centre.
    pub camera: Vector3<f64>,
    /// The centroid of the fitted surface points.
    pub centroid: Vector3<f64>,
    /// Unit direction from the camera to the centroid.
    pub view: Vector3<f64>,
    /// Unit direction of increasing image `u`, orthogonal to `view`.
    pub right: Vector3<f64>,
    /// Unit direction of increasing image `v`, orthogonal to both.
    pub down: Vector3<f64>,
    /// Half the larger extent of the points across the view (mm).
    pub radius: f64,
}

impl Placement {
    /// The placement of `pixels` (the fitted surface) seen by `camera`; `None` without pixels.
    pub fn of(camera: &Camera, pixels: &[Pixel]) -> Option<Placement> {
        if pixels.is_empty() {
            return None;
        }
        let centroid = pixels.iter().map(|p| p.point.x).sum::<Vector3<f64>>() / pixels.len() as f64;
        let c = camera.centre();
        let view = (centroid - c).normalize();
        let (cu, cv) = camera.project(&centroid);
        let along = |d: Vector3<f64>| (d - view * d.dot(&view)).normalize();
        let right = along(camera.ray(cu + 1.0, cv) - camera.ray(cu, cv));
        let down = view.cross(&right);
        let extent = |axis: &Vector3<f64>| {
            let (lo, hi) = pixels
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                    let s = (p.point.x - centroid).dot(axis);
                    (lo.min(s), hi.max(s))
                });
            hi - lo
        };
        let radius = 0.5 * extent(&right).max(extent(&down));
        (radius > 0.0 && radius.is_finite()).then_some(Placement {
            camera: c,
            centroid,
            view,
            right,
            down,
            radius,
        })
    }

    /// Coordinates of `x` in the plane through the centroid: along `right`, along `down`, and
    /// the height towards the camera.
    fn local(&self, x: &Vector3<f64>) -> (f64, f64, f64) {
        let d = x - self.centroid;
        (d.dot(&self.right), d.dot(&self.down), -d.dot(&self.view))
    }
}

/// The height field of `bumps` at plane coordinates `(s, t)`, for a square of half-side `r`.
pub fn bump_height(s: f64, t: f64, r: f64) -> f64 {
    let k = std::f64::consts::TAU / (0.5 * r);
    let (a, b) = (s * k, t * k);
    let h = (a + 0.3).sin() * (b + 1.1).sin()
        + 0.5 * (1.7 * (0.6 * a + 0.8 * b) + 2.0).sin()
        + 0.25 * (2.9 * (-0.8 * a + 0.6 * b) + 0.7).sin();
    0.03 * r * h / 1.75
}

/// The target's mask and distances in `camera`'s image. `object` is the fit's own maps;
/// a depth map must have the image's size (checked by the caller when read).
pub fn target_maps(shape: &Shape, fitted: &ShapeMaps, placement: &Placement) -> ShapeMaps {
    let camera = &fitted.camera;
    let (w, h) = (camera.width() as usize, camera.height() as usize);
    let mut range = vec![f32::NAN; w * h];
    match shape {
        Shape::Object => return fitted.clone(),
        Shape::Depth(d) => range.copy_from_slice(d),
        Shape::Sphere | Shape::Plane | Shape::Bumps => {
            for v in 0..h {
                for u in 0..w {
                    let ray = camera.ray(u as f64, v as f64);
                    if let Some(l) = intersect(shape, placement, &ray) {
                        range[v * w + u] = l as f32;
                    }
                }
            }
        }
    }
    let mask = range.iter().map(|l| l.is_finite() && *l > 0.0).collect();
    ShapeMaps {
        camera: camera.clone(),
        mask,
        range,
    }
}

/// Distance along the unit `ray` from the camera to the first hit of an analytic shape.
fn intersect(shape: &Shape, p: &Placement, ray: &Vector3<f64>) -> Option<f64> {
    let r = p.radius;
    let facing = ray.dot(&p.view);
    if facing <= 0.0 {
        return None;
    }
    let within = |x: &Vector3<f64>| {
        let (s, t, _) = p.local(x);
        s.abs() <= r && t.abs() <= r
    };
    // The plane through the centroid facing the camera: (x - centroid) . view = 0.
    let plane = (p.centroid - p.camera).dot(&p.view) / facing;
    match shape {
        Shape::Sphere => {
            let depth = (p.centroid - p.camera).dot(&p.view);
            let centre = p.camera + p.view * (depth + r);
            let oc = p.camera - centre;
            let b = oc.dot(ray);
            let disc = b * b - (oc.norm_squared() - r * r);
            (disc >= 0.0).then(|| -b - disc.sqrt()).filter(|l| *l > 0.0)
        }
        Shape::Plane => {
            let x = p.camera + ray * plane;
            within(&x).then_some(plane)
        }
        Shape::Bumps => {
            // Fixed point of "height at the hit = bump height there" along the ray: the
            // height changes by the slope times the ray's tilt per step, well below 1.
            let mut l = plane;
            for _ in 0..60 {
                let x = p.camera + ray * l;
                let (s, t, _) = p.local(&x);
                let next = plane - bump_height(s, t, r) / facing;
                let done = (next - l).abs() < 1e-9 * l;
                l = next;
                if done {
                    break;
                }
            }
            let x = p.camera + ray * l;
            let (s, t, height) = p.local(&x);
            let converged = (height - bump_height(s, t, r)).abs() < 1e-6 * r;
            (converged && within(&x)).then_some(l)
        }
        Shape::Object | Shape::Depth(_) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::observations::pixel_geometry;

    fn camera() -> Camera {
        Camera::look_at(
            400.0,
            400.0,
            63.5,
            47.5,
            128,
            96,
            Vector3::new(0.0, -500.0, 100.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera")
    }

    /// A 40 mm wide patch of pixels around the origin, as a fit's surface would be.
    fn placement() -> (Camera, Placement) {
        let cam = camera();
        let c = cam.centre();
        let mut maps = ShapeMaps {
            camera: cam.clone(),
            mask: vec![false; 128 * 96],
            range: vec![f32::NAN; 128 * 96],
        };
        // A plane through the origin facing the camera, 40 x 40 mm.
        let n = (c - Vector3::zeros()).normalize();
        let d = n.cross(&Vector3::x()).normalize();
        for v in 0..96 {
            for u in 0..128 {
                let ray = cam.ray(u as f64, v as f64);
                let l = (-c).dot(&n) / ray.dot(&n);
                let x = c + ray * l;
                if x.x.abs() <= 20.0 && x.dot(&d).abs() <= 20.0 {
                    maps.mask[v * 128 + u] = true;
                    maps.range[v * 128 + u] = l as f32;
                }
            }
        }
        let (pixels, _) = pixel_geometry(&maps);
        let p = Placement::of(&cam, &pixels).expect("placement");
        (cam, p)
    }

    #[test]
    fn the_placement_is_the_objects_centroid_and_half_extent() {
        let (_, p) = placement();
        assert!(p.centroid.norm() < 0.5, "{:?}", p.centroid);
        assert!((p.radius - 20.0).abs() < 0.5, "{}", p.radius);
        assert!(p.right.dot(&p.view).abs() < 1e-12 && p.down.dot(&p.view).abs() < 1e-12);
        // u grows along +x for this camera (looking along +y, z up).
        assert!(
            p.right.x > 0.99 && p.down.z < -0.95,
            "{:?} {:?}",
            p.right,
            p.down
        );
    }

    #[test]
    fn analytic_shapes_have_the_normals_their_geometry_says() {
        let (cam, p) = placement();
        let fitted = ShapeMaps {
            camera: cam.clone(),
            mask: vec![false; 128 * 96],
            range: vec![f32::NAN; 128 * 96],
        };
        // Sphere: normals point from its centre through the point; the front is at the
        // centroid's depth.
        let maps = target_maps(&Shape::Sphere, &fitted, &p);
        let (pixels, _) = pixel_geometry(&maps);
        let depth = (p.centroid - p.camera).dot(&p.view);
        let centre = p.camera + p.view * (depth + p.radius);
        assert!(pixels.len() > 500, "{}", pixels.len());
        let mut worst: f64 = 0.0;
        for px in &pixels {
            assert!(((px.point.x - centre).norm() - p.radius).abs() < 1e-3);
            let want = (px.point.x - centre).normalize();
            if px.point.n.dot(&(p.camera - px.point.x).normalize()) > 0.5 {
                worst = worst.max(px.point.n.dot(&want).clamp(-1.0, 1.0).acos().to_degrees());
            }
        }
        assert!(worst < 1.0, "sphere normals off by {worst} deg");

        // Plane: every normal faces the camera along -view; the square is 2r wide.
        let maps = target_maps(&Shape::Plane, &fitted, &p);
        let (pixels, _) = pixel_geometry(&maps);
        for px in &pixels {
            assert!(px.point.n.dot(&-p.view) > 1.0 - 1e-9);
            let (s, t, h) = p.local(&px.point.x);
            // Distances are stored as f32: ~3e-5 mm at 500 mm.
            assert!(s.abs() <= p.radius + 1e-3 && t.abs() <= p.radius + 1e-3 && h.abs() < 1e-3);
        }

        // Bumps: every point on the height field; normals tilt (the plane's do not).
        let maps = target_maps(&Shape::Bumps, &fitted, &p);
        let (pixels, _) = pixel_geometry(&maps);
        assert!(pixels.len() > 500);
        let mut tilt: f64 = 0.0;
        for px in &pixels {
            let (s, t, h) = p.local(&px.point.x);
            assert!((h - bump_height(s, t, p.radius)).abs() < 1e-3);
            tilt = tilt.max(
                px.point
                    .n
                    .dot(&-p.view)
                    .clamp(-1.0, 1.0)
                    .acos()
                    .to_degrees(),
            );
        }
        assert!((10.0..45.0).contains(&tilt), "largest bump tilt {tilt} deg");
    }
}
