//! The calibrated pinhole camera of eq 12: projection `P = [R | t]`, pixel rays, and the
//! one-parameter surface point `x(lambda)` on each pixel's ray.
//!
//! Conventions (shared with `crate::model`):
//! - Units are mm; the object frame is the world frame in which `P` is expressed; z is up.
//! - `P` maps homogeneous world points to homogeneous pixels: `(u w, v w, w) = R x + t`. `R` is
//!   any invertible 3x3 matrix (typically `K Rot`), `t` the right column.
//! - Image `u` grows to the right and `v` downwards; pixel centres sit at integer `(u, v)`, so the
//!   image covers `u` in `[-0.5, width - 0.5)` and `v` in `[-0.5, height - 0.5)`.
//! - `P` is only defined up to scale; we require `det R > 0`. That fixes the sign (`P` and `-P`
//!   project alike), makes the homogeneous depth `w` of points in front of the camera positive,
//!   and is what makes the eq 11 normals of `crate::model::normal` face the camera.
//! - `lambda` is the Euclidean distance from the camera centre along the unit ray (eq 12).

use nalgebra::{Matrix3, Matrix3x4, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A camera that failed validation, naming the offending field.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("camera.{field}: {reason}")]
pub struct CameraError {
    /// The field at fault, e.g. `p[1][3]` or `width`.
    pub field: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

fn err(field: impl Into<String>, reason: &'static str) -> CameraError {
    CameraError {
        field: field.into(),
        reason,
    }
}

/// The plain serialised form of a [`Camera`] (`p` row-major); validated on the way in.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSpec {
    /// Rows of the 3x4 projection matrix `P = [R | t]`.
    pub p: [[f64; 4]; 3],
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

/// A validated pinhole camera. Construct with [`Camera::new`] or [`Camera::look_at`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "CameraSpec", into = "CameraSpec")]
pub struct Camera {
    /// The projection `P = [R | t]`.
    p: Matrix3x4<f64>,
    /// Image width in pixels (bounds for `contains`).
    width: u32,
    /// Image height in pixels.
    height: u32,
    /// `R^-1`, precomputed because every ray and point needs it.
    r_inv: Matrix3<f64>,
    /// `-R^-1 t`, the camera centre (the `v` of eq 2).
    centre: Vector3<f64>,
}

impl Camera {
    /// Validate and build: every entry finite, image non-empty, `R` invertible with `det R > 0`.
    pub fn new(p: Matrix3x4<f64>, width: u32, height: u32) -> Result<Camera, CameraError> {
        for i in 0..3 {
            for j in 0..4 {
                if !p[(i, j)].is_finite() {
                    return Err(err(format!("p[{i}][{j}]"), "is not finite"));
                }
            }
        }
        if width == 0 {
            return Err(err("width", "must be > 0"));
        }
        if height == 0 {
            return Err(err("height", "must be > 0"));
        }
        let r: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into_owned();
        let det = r.determinant();
        let scale: f64 = (0..3).map(|i| r.row(i).norm()).product();
        if !det.is_finite() || det.abs() <= 1e-12 * scale {
            return Err(err("p", "left 3x3 block r is singular"));
        }
        if det < 0.0 {
            return Err(err(
                "p",
                "det r < 0: scale p by -1 so points in front of the camera have positive depth",
            ));
        }
        let r_inv = r
            .try_inverse()
            .ok_or_else(|| err("p", "left 3x3 block r is singular"))?;
        let centre = -(r_inv * p.column(3));
        Ok(Camera {
            p,
            width,
            height,
            r_inv,
            centre,
        })
    }

    /// A camera at `eye` looking at `target`, with `up` projecting upwards in the image.
    ///
    /// `P = K [Rot | -Rot eye]` with `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`; the camera axes
    /// are x right, y down (image v), z forward. `fx`, `fy` must be positive.
    #[allow(clippy::too_many_arguments)] // the signature mirrors the textbook intrinsics + pose
    pub fn look_at(
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
        eye: Vector3<f64>,
        target: Vector3<f64>,
        up: Vector3<f64>,
    ) -> Result<Camera, CameraError> {
        for (name, v) in [("fx", fx), ("fy", fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(name, "must be finite and > 0"));
            }
        }
        for (name, v) in [("cx", cx), ("cy", cy)] {
            if !v.is_finite() {
                return Err(err(name, "is not finite"));
            }
        }
        for (name, v) in [("eye", eye), ("target", target), ("up", up)] {
            if !v.iter().all(|c| c.is_finite()) {
                return Err(err(name, "is not finite"));
            }
        }
        let forward = target - eye;
        if forward.norm() < 1e-9 {
            return Err(err("target", "coincides with eye"));
        }
        let z = forward.normalize();
        let right = z.cross(&up);
        let up_norm = up.norm();
        if up_norm == 0.0 || right.norm() < 1e-9 * up_norm {
            return Err(err("up", "is zero or parallel to the viewing direction"));
        }
        let x = right.normalize();
        let y = z.cross(&x);
        let rot = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        let k = Matrix3::new(fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0);
        let r = k * rot;
        let t = -(r * eye);
        let p = Matrix3x4::from_columns(&[r.column(0), r.column(1), r.column(2), t.column(0)]);
        Camera::new(p, width, height)
    }

    /// The projection matrix `P = [R | t]`.
    pub fn p(&self) -> &Matrix3x4<f64> {
        &self.p
    }

    /// Image width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// `R^-1`.
    pub fn r_inv(&self) -> &Matrix3<f64> {
        &self.r_inv
    }

    /// The camera centre `c = -R^-1 t` (eq 2's view point `v`).
    pub fn centre(&self) -> Vector3<f64> {
        self.centre
    }

    /// The unit ray `N[R^-1 (u, v, 1)]` of pixel `(u, v)`, pointing into the scene.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        (self.r_inv * Vector3::new(u, v, 1.0)).normalize()
    }

    /// Eq 12: the point at distance `lambda` from the centre on pixel `(u, v)`'s ray.
    pub fn point(&self, u: f64, v: f64, lambda: f64) -> Vector3<f64> {
        self.centre + self.ray(u, v) * lambda
    }

    /// The homogeneous depth `w = (P x~)_3`: positive in front of the camera.
    pub fn depth(&self, x: &Vector3<f64>) -> f64 {
        let p = &self.p;
        p[(2, 0)] * x.x + p[(2, 1)] * x.y + p[(2, 2)] * x.z + p[(2, 3)]
    }

    /// Pixel coordinates `(u, v)` of a world point (meaningless for `depth(x) <= 0`).
    pub fn project(&self, x: &Vector3<f64>) -> (f64, f64) {
        let h = self.p * x.push(1.0);
        (h.x / h.z, h.y / h.z)
    }

    /// The eq 12 distance of a point on a pixel's ray: `|x - c|`, negative behind the camera.
    pub fn lambda_of(&self, x: &Vector3<f64>) -> f64 {
        (x - self.centre).norm().copysign(self.depth(x))
    }

    /// Whether `(u, v)` falls inside the image (pixel centres at integers).
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5
            && v >= -0.5
            && u < f64::from(self.width) - 0.5
            && v < f64::from(self.height) - 0.5
    }
}

impl TryFrom<CameraSpec> for Camera {
    type Error = CameraError;

    fn try_from(spec: CameraSpec) -> Result<Camera, CameraError> {
        let p = Matrix3x4::from_fn(|i, j| spec.p[i][j]);
        Camera::new(p, spec.width, spec.height)
    }
}

impl From<Camera> for CameraSpec {
    fn from(cam: Camera) -> CameraSpec {
        CameraSpec {
            p: [0, 1, 2].map(|i| [0, 1, 2, 3].map(|j| cam.p[(i, j)])),
            width: cam.width,
            height: cam.height,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::SeededRng;

    fn test_camera() -> Camera {
        Camera::look_at(
            800.0,
            810.0,
            319.5,
            239.5,
            640,
            480,
            Vector3::new(100.0, -350.0, 420.0),
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::z(),
        )
        .expect("valid test camera")
    }

    #[test]
    fn point_projects_back_to_its_pixel() {
        let cam = test_camera();
        let mut rng = SeededRng::new(1);
        for _ in 0..1000 {
            let (u, v) = (rng.uniform(-0.5, 639.5), rng.uniform(-0.5, 479.5));
            let lambda = rng.uniform(100.0, 2000.0);
            let x = cam.point(u, v, lambda);
            let (pu, pv) = cam.project(&x);
            assert!(
                (pu - u).abs() < 1e-9 && (pv - v).abs() < 1e-9,
                "({u}, {v}) -> ({pu}, {pv})"
            );
            assert!((cam.lambda_of(&x) - lambda).abs() < 1e-9 * lambda);
            assert!(cam.depth(&x) > 0.0);
        }
    }

    #[test]
    fn look_at_puts_target_at_principal_point_and_up_up() {
        let cam = test_camera();
        let (u, v) = cam.project(&Vector3::zeros());
        assert!((u - 319.5).abs() < 1e-9 && (v - 239.5).abs() < 1e-9);
        // A point above the target appears higher in the image (smaller v).
        let (_, v_up) = cam.project(&Vector3::new(0.0, 0.0, 10.0));
        assert!(v_up < v);
        let centre = Vector3::new(100.0, -350.0, 420.0);
        assert!((cam.centre() - centre).norm() < 1e-9);
        assert!(cam.p().fixed_view::<3, 3>(0, 0).determinant() > 0.0);
        assert!((cam.ray(319.5, 239.5) - (-centre).normalize()).norm() < 1e-12);
    }

    #[test]
    fn validation_names_the_field() {
        let mut p = *test_camera().p();
        p[(1, 3)] = f64::NAN;
        assert_eq!(Camera::new(p, 640, 480).unwrap_err().field, "p[1][3]");
        let good = *test_camera().p();
        assert_eq!(Camera::new(good, 0, 480).unwrap_err().field, "width");
        assert_eq!(Camera::new(good, 640, 0).unwrap_err().field, "height");
        let e = Camera::new(-good, 640, 480).unwrap_err();
        assert!(e.to_string().contains("det r < 0"), "{e}");
        let mut singular = good;
        singular.set_row(2, &(good.row(0) * 2.0));
        assert!(Camera::new(singular, 640, 480)
            .unwrap_err()
            .to_string()
            .contains("singular"));
        let z = Vector3::zeros();
        let e = Camera::look_at(800.0, 800.0, 0.0, 0.0, 1, 1, Vector3::z(), z, Vector3::z());
        assert_eq!(e.unwrap_err().field, "up");
        let e = Camera::look_at(-1.0, 800.0, 0.0, 0.0, 1, 1, Vector3::z(), z, Vector3::x());
        assert_eq!(e.unwrap_err().field, "fx");
    }

    #[test]
    fn serde_round_trip_validates() {
        let cam = test_camera();
        let json = serde_json::to_string(&cam).expect("serialise");
        let back: Camera = serde_json::from_str(&json).expect("deserialise");
        assert!((back.p() - cam.p()).norm() < 1e-12);
        let bad = json.replace("\"width\":640", "\"width\":0");
        let e = serde_json::from_str::<Camera>(&bad).unwrap_err();
        assert!(e.to_string().contains("camera.width"), "{e}");
    }

    #[test]
    fn contains_uses_integer_pixel_centres() {
        let cam = test_camera();
        assert!(cam.contains(-0.5, -0.5) && cam.contains(639.49, 479.49));
        assert!(!cam.contains(639.5, 0.0) && !cam.contains(0.0, -0.51));
    }
}
