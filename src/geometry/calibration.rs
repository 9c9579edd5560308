//! The rig calibration: eq 17 (a non-unit quaternion scale-rotation plus a translation that maps
//! commanded light positions from the rig frame into the object frame) and eq 18 (one intensity
//! per lamp height), and how a lamp's irradiance falls off with distance.
//!
//! # Fall-off
//! The paper's eq 18 takes a lamp's distance to the object as constant while the rig rotates:
//! the irradiance at a surface point is `eta_h`. With a 500-600 mm radius and a 100-200 mm
//! object it is not, so the default model is a point lamp with inverse-square fall-off:
//! `eta_h (D0 / |l' - x|)^2`, `D0 = FALLOFF_REFERENCE_MM`. `D0` only fixes the unit of `eta`
//! (the irradiance at `D0`); another `D0` would rescale every `eta` by one factor, which the
//! intensity gauge absorbs.

use nalgebra::{Matrix3, Matrix3x4, Vector3};
use serde::{Deserialize, Serialize};

/// Number of lamp heights on the rig.
pub const HEIGHTS: usize = 6;

/// The distance at which a lamp's irradiance is `eta` under inverse-square fall-off (mm).
pub const FALLOFF_REFERENCE_MM: f64 = 600.0;

/// How a lamp's irradiance at a surface point depends on its distance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Falloff {
    /// A point lamp: `eta (D0 / d)^2` at distance `d` (the physics of a real bulb).
    #[default]
    InverseSquare,
    /// The paper's eq 18: `eta`, whatever the distance.
    None,
}

impl Falloff {
    /// Every fall-off model, for `--help` and error messages.
    pub const NAMES: [&'static str; 2] = ["inverse-square", "none"];

    /// The model's name as configs and reports spell it.
    pub fn name(self) -> &'static str {
        match self {
            Falloff::InverseSquare => "inverse-square",
            Falloff::None => "none",
        }
    }

    /// The model named `name` ([`Falloff::NAMES`]).
    pub fn from_name(name: &str) -> Option<Falloff> {
        match name {
            "inverse-square" => Some(Falloff::InverseSquare),
            "none" => Some(Falloff::None),
            _ => None,
        }
    }

    /// The irradiance factor at squared distance `d2` (mm²) from the lamp.
    #[inline]
    pub fn factor(self, d2: f64) -> f64 {
        match self {
            Falloff::InverseSquare => FALLOFF_REFERENCE_MM * FALLOFF_REFERENCE_MM / d2,
            Falloff::None => 1.0,
        }
    }

    /// Whether the factor depends on the distance at all.
    #[inline]
    pub fn is_on(self) -> bool {
        self != Falloff::None
    }
}

/// The calibration in force for a rig: `l_object = Q(q) l_rig + t`, intensity `eta[h]` per
/// height, under the fall-off model `falloff` (which gives `eta` its meaning).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Non-unit quaternion (q0 scalar part first); `Q(q)` is `|q|^2` times a rotation.
    pub q: [f64; 4],
    /// Translation in mm, object frame.
    pub t: [f64; 3],
    /// Relative light intensity per lamp height (eq 18), 1.0 when uncalibrated.
    pub eta: [f64; HEIGHTS],
    /// The fall-off model `eta` is measured under. A record without it (written before
    /// fall-off existed) reads as the default, inverse-square: a real rig's physics.
    #[serde(default)]
    pub falloff: Falloff,
}

impl Default for Calibration {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Calibration {
    /// No correction: lights exactly where they were commanded, all intensities 1, with
    /// inverse-square fall-off.
    pub const IDENTITY: Calibration = Calibration {
        q: [1.0, 0.0, 0.0, 0.0],
        t: [0.0; 3],
        eta: [1.0; HEIGHTS],
        falloff: Falloff::InverseSquare,
    };

    /// This calibration under the fall-off model `falloff`.
    pub fn with_falloff(self, falloff: Falloff) -> Calibration {
        Calibration { falloff, ..self }
    }

    /// The scale-rotation matrix `Q(q)` of eq 17 (not normalised: `det Q = |q|^6`).
    pub fn scale_rotation(&self) -> Matrix3<f64> {
        scale_rotation(self.q)
    }

    /// Eq 17: a commanded light position in the rig frame, in the object frame.
    pub fn apply(&self, l_rig: Vector3<f64>) -> Vector3<f64> {
        self.scale_rotation() * l_rig + Vector3::from(self.t)
    }

    /// Derivative of eq 17's corrected light position with respect to `q` (3x4, column j is
    /// `d l' / d q_j`). The derivative with respect to `t` is the identity.
    pub fn apply_jacobian_q(&self, l_rig: Vector3<f64>) -> Matrix3x4<f64> {
        scale_rotation_jacobian(self.q, l_rig)
    }

    /// Every field finite and every eta positive; the name of the first bad field otherwise.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(i) = self.q.iter().position(|v| !v.is_finite()) {
            return Err(format!("calibration.q[{i}] is not finite"));
        }
        if self.q.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err("calibration.q is zero".into());
        }
        if let Some(i) = self.t.iter().position(|v| !v.is_finite()) {
            return Err(format!("calibration.t[{i}] is not finite"));
        }
        if let Some(i) = self.eta.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(format!("calibration.eta[{i}] must be finite and > 0"));
        }
        Ok(())
    }
}

/// `Q(q)` for a non-unit quaternion `q = (q0, q1, q2, q3)`, `q0` the scalar part.
pub fn scale_rotation(q: [f64; 4]) -> Matrix3<f64> {
    let [a, b, c, d] = q;
    Matrix3::new(
        a * a + b * b - c * c - d * d,
        2.0 * (b * c - a * d),
        2.0 * (b * d + a * c),
        2.0 * (b * c + a * d),
        a * a - b * b + c * c - d * d,
        2.0 * (c * d - a * b),
        2.0 * (b * d - a * c),
        2.0 * (c * d + a * b),
        a * a - b * b - c * c + d * d,
    )
}

/// `d (Q(q) l) / d q` for a fixed vector `l` (3x4, column j is `(dQ/dq_j) l`).
///
/// Every entry of `Q(q)` is a quadratic form in `q`, so each column is linear in `q`.
pub fn scale_rotation_jacobian(q: [f64; 4], l: Vector3<f64>) -> Matrix3x4<f64> {
    let [a, b, c, d] = q;
    let [x, y, z] = [l.x, l.y, l.z];
    // dQ/da = 2 [[a, -d, c], [d, a, -b], [-c, b, a]], and likewise for b, c, d.
    let da = Vector3::new(
        a * x - d * y + c * z,
        d * x + a * y - b * z,
        -c * x + b * y + a * z,
    );
    let db = Vector3::new(
        b * x + c * y + d * z,
        c * x - b * y - a * z,
        d * x + a * y - b * z,
    );
    let dc = Vector3::new(
        -c * x + b * y + a * z,
        b * x + c * y + d * z,
        -a * x + d * y - c * z,
    );
    let dd = Vector3::new(
        -d * x - a * y + b * z,
        a * x - d * y + c * z,
        b * x + c * y + d * z,
    );
    Matrix3x4::from_columns(&[da * 2.0, db * 2.0, dc * 2.0, dd * 2.0])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_leaves_lights_unchanged() {
        let l = Vector3::new(123.0, -45.0, 600.0);
        assert_eq!(Calibration::IDENTITY.apply(l), l);
    }

    #[test]
    fn scale_rotation_is_scaled_orthogonal() {
        let q = [0.9, 0.1, -0.2, 0.3];
        let n2: f64 = q.iter().map(|v| v * v).sum();
        let m = scale_rotation(q);
        assert!((m.determinant() - n2.powi(3)).abs() < 1e-12);
        let mtm = m.transpose() * m;
        assert!((mtm - Matrix3::identity() * n2 * n2).norm() < 1e-12);
    }

    #[test]
    fn scale_rotation_jacobian_matches_finite_differences() {
        let mut rng = crate::model::gradient_check::SeededRng::new(17);
        for _ in 0..20 {
            let q0: Vec<f64> = (0..4)
                .map(|i| rng.uniform(-1.0, 1.0) + f64::from(i == 0))
                .collect();
            let l = Vector3::new(
                rng.uniform(-600.0, 600.0),
                rng.uniform(-600.0, 600.0),
                400.0,
            );
            let q = [q0[0], q0[1], q0[2], q0[3]];
            let jac = scale_rotation_jacobian(q, l);
            let cols: Vec<Vector3<f64>> = (0..4).map(|j| jac.column(j).into_owned()).collect();
            let f = |p: &[f64]| scale_rotation([p[0], p[1], p[2], p[3]]) * l;
            crate::model::gradient_check::assert_gradient("d(Q l)/dq", f, &q0, &cols, 1e-3);
        }
    }

    #[test]
    fn scale_rotation_is_scaled_orthogonal_at_random_q() {
        let mut rng = crate::model::gradient_check::SeededRng::new(5);
        for _ in 0..50 {
            let q = [0; 4].map(|_: i32| rng.uniform(-2.0, 2.0));
            let n2: f64 = q.iter().map(|v| v * v).sum();
            let m = scale_rotation(q);
            let tol = 1e-12 * n2.powi(3).max(1.0);
            assert!(
                (m.determinant() - n2.powi(3)).abs() < tol,
                "det Q != |q|^6 at {q:?}"
            );
            let mtm = m.transpose() * m;
            assert!(
                (mtm - Matrix3::identity() * n2 * n2).norm() < tol,
                "QtQ != |q|^4 I at {q:?}"
            );
        }
    }
}
