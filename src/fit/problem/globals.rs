//! The rig calibration as a parameter block (eq 17, 18): every frame's commanded light in the
//! rig frame, the heights whose `eta` is free, and the layout of the "globals" vector
//! `(θ, q, t, free eta)` that the calibration and shape problems share, with its domain.

use nalgebra::Vector3;

use super::bases::BasisSet;
use crate::fit::gauge::intensity_reference;
use crate::fit::observations::FrameInfo;
use crate::fit::FitError;
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::Light;

/// Largest number of global parameters (θ and the calibration).
pub const MAX_K: usize = 48;

/// The calibration block of a problem over a fixed set of frames.
#[derive(Debug, Clone)]
pub struct CalibrationBlock {
    /// Commanded light of each frame in the rig frame (before eq 17).
    rig: Vec<Vector3<f64>>,
    /// Lamp height of each frame.
    heights: Vec<usize>,
    /// Heights whose `eta` is free: those with frames, minus the reference.
    free_heights: Vec<usize>,
    /// The held reference height (the intensity gauge).
    reference: usize,
}

impl CalibrationBlock {
    /// The block of `frames`, whose lights were computed with `in_force` (the commanded rig
    /// positions are recovered as `Q⁻¹ (l − t)`).
    pub fn new(frames: &[FrameInfo], in_force: &Calibration) -> Result<Self, FitError> {
        in_force.validate().map_err(|why| FitError::Options {
            field: "calibration".into(),
            why,
        })?;
        let qi = in_force
            .scale_rotation()
            .try_inverse()
            .ok_or_else(|| FitError::Data("calibration.q is singular".into()))?;
        let t = Vector3::from(in_force.t);
        if let Some(f) = frames.iter().find(|f| f.height >= HEIGHTS) {
            return Err(FitError::Data(format!(
                "{}: height {} is not a lamp height (0..{HEIGHTS})",
                f.file, f.height
            )));
        }
        let heights: Vec<usize> = frames.iter().map(|f| f.height).collect();
        let (reference, free_heights) = intensity_reference(&heights)
            .ok_or_else(|| FitError::Data("no frame to fit".into()))?;
        Ok(CalibrationBlock {
            rig: frames.iter().map(|f| qi * (f.light.position - t)).collect(),
            heights,
            free_heights,
            reference,
        })
    }

    /// The held height (intensity gauge).
    pub fn reference(&self) -> usize {
        self.reference
    }

    /// Heights whose `eta` is estimated.
    pub fn free_heights(&self) -> &[usize] {
        &self.free_heights
    }

    /// Number of calibration globals: `q` (4), `t` (3), free `eta`s.
    pub fn count(&self) -> usize {
        7 + self.free_heights.len()
    }

    /// Globals of a problem with `set`'s free θ: θ, then the calibration.
    pub fn globals(&self, set: &BasisSet) -> usize {
        set.parameter_count() + self.count()
    }

    /// Every frame's light under `calib` (eq 17, 18).
    pub fn lights(&self, calib: &Calibration) -> Vec<Light> {
        self.rig
            .iter()
            .zip(&self.heights)
            .map(|(&l, &h)| Light {
                position: calib.apply(l),
                d_position_dq: calib.apply_jacobian_q(l),
                eta: calib.eta[h],
                falloff: calib.falloff,
            })
            .collect()
    }

    /// Column (among the globals, after θ's `t` entries) of each height's `eta`; `None`: held.
    pub fn eta_columns(&self, t: usize) -> [Option<usize>; HEIGHTS] {
        let mut out = [None; HEIGHTS];
        for (j, &h) in self.free_heights.iter().enumerate() {
            out[h] = Some(t + 7 + j);
        }
        out
    }

    /// `(θ, q, t, free eta)` as one vector.
    pub fn pack(&self, set: &BasisSet, calib: &Calibration) -> Vec<f64> {
        let mut x = set.theta();
        x.extend_from_slice(&calib.q);
        x.extend_from_slice(&calib.t);
        x.extend(self.free_heights.iter().map(|&h| calib.eta[h]));
        x
    }

    /// The inverse of [`CalibrationBlock::pack`] (`x` may be longer: only its first entries
    /// are read).
    pub fn unpack(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        x: &[f64],
    ) -> (BasisSet, Calibration) {
        let t = set.parameter_count();
        let mut c = *calib;
        c.q.copy_from_slice(&x[t..t + 4]);
        c.t.copy_from_slice(&x[t + 4..t + 7]);
        for (j, &h) in self.free_heights.iter().enumerate() {
            c.eta[h] = x[t + 7 + j];
        }
        (set.with_theta(&x[..t]), c)
    }

    /// Whether a packed vector is inside the model's domain: finite, every `rho < 0`, every
    /// free `eta > 0` and a non-degenerate scale-rotation (`|q|² > 1e-6`).
    pub fn in_domain(&self, set: &BasisSet, x: &[f64]) -> bool {
        let t = set.parameter_count();
        let q2: f64 = x[t..t + 4].iter().map(|v| v * v).sum();
        x.iter().all(|v| v.is_finite())
            && set.rho_indices().iter().all(|&j| x[j] < 0.0)
            && x[t + 7..t + self.count()].iter().all(|&e| e > 0.0)
            && q2 > 1e-6
    }
}
