//! `[calibration_acceptance]`: when the calibration loop puts a refined rig calibration in
//! force (`server::calibration::record_fit`): only when it predicts held-out frames better
//! than the lights as commanded and stays within these bounds of the calibration in force.
//! Otherwise it is stored as rejected, with its reasons.

use serde::{Deserialize, Serialize};

/// `[calibration_acceptance]`: the held-out rule and the plausibility bounds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationAcceptanceConfig {
    /// Every k-th frame is held out of a fit that estimates the rig calibration for the loop
    /// (a scan's fit, `btfrig fit --state-dir`), unless the fit asks for its own hold-out.
    pub holdout_every: usize,
    /// Largest relative change of the scale of `Q` (its cube-root determinant).
    pub max_scale_change: f64,
    /// Largest rotation of the refined rig frame against the one in force (degrees).
    pub max_rotation_deg: f64,
    /// Largest translation of the refined rig frame against the one in force (mm).
    pub max_translation_mm: f64,
    /// Each fitted height's `eta` over the one in force must lie within
    /// `[1 / max_eta_factor, max_eta_factor]`.
    pub max_eta_factor: f64,
    /// Largest standard error of any fitted lamp position (mm, from the fit's covariance).
    pub max_light_se_mm: f64,
    /// Fewest lamp heights with fitted frames.
    pub min_heights: usize,
    /// Fewest fitted frames.
    pub min_frames: usize,
}

impl Default for CalibrationAcceptanceConfig {
    /// A rig that drifted between sessions, not one that was rebuilt (see config/default.toml).
    fn default() -> Self {
        Self {
            holdout_every: 8,
            max_scale_change: 0.05,
            max_rotation_deg: 5.0,
            max_translation_mm: 50.0,
            max_eta_factor: 1.5,
            max_light_se_mm: 5.0,
            min_heights: 2,
            min_frames: 12,
        }
    }
}
