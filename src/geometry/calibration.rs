//! The rig calibration: eq 17 (a non-unit quaternion scale-rotation plus a translation that maps
//! commanded light positions from the rig frame into the object frame) and eq 18 (one intensity
//! per lamp height).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Number of lamp heights on the rig.
pub const HEIGHTS: usize = 6;

/// The calibration in force for a rig: `l_object = Q(q) l_rig + t`, intensity `eta[h]` per height.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Non-unit quaternion (q0 scalar part first); `Q(q)` is `|q|^2` times a rotation.
    pub q: [f64; 4],
    /// Translation in mm, object frame.
    pub t: [f64; 3],
    /// Relative light intensity per lamp height (eq 18), 1.0 when uncalibrated.
    pub eta: [f64; HEIGHTS],
}

impl Default for Calibration {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Calibration {
    /// No correction: lights exactly where they were commanded, all intensities 1.
    pub const IDENTITY: Calibration = Calibration {
        q: [1.0, 0.0, 0.0, 0.0],
        t: [0.0; 3],
        eta: [1.0; HEIGHTS],
    };

    /// The scale-rotation matrix `Q(q)` of eq 17 (not normalised: `det Q = |q|^6`).
    pub fn scale_rotation(&self) -> Matrix3<f64> {
        scale_rotation(self.q)
    }

    /// Eq 17: a commanded light position in the rig frame, in the object frame.
    pub fn apply(&self, l_rig: Vector3<f64>) -> Vector3<f64> {
        self.scale_rotation() * l_rig + Vector3::from(self.t)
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
}
