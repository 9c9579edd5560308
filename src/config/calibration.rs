//! `[calibration]`: the rig-to-object calibration in force (eq 17, 18).

use serde::{Deserialize, Serialize};

use super::HEIGHTS;
use crate::geometry::{Calibration, Falloff};

/// `[calibration]`: the calibration in force, as in `geometry::Calibration` (eq 17, 18). Its
/// schema (`ToSchema`) describes it in the scan service's OpenAPI document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Non-unit quaternion, scalar first.
    pub q: [f64; 4],
    /// Translation (mm, object frame).
    pub t: [f64; 3],
    /// Relative intensity per lamp height.
    pub eta: [f64; HEIGHTS],
    /// The fall-off model `eta` is measured under: `inverse-square` (a point lamp, the
    /// default) or `none` (the paper's eq 18).
    pub falloff: Falloff,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Calibration::IDENTITY.into()
    }
}

impl From<Calibration> for CalibrationConfig {
    fn from(c: Calibration) -> Self {
        Self {
            q: c.q,
            t: c.t,
            eta: c.eta,
            falloff: c.falloff,
        }
    }
}

impl CalibrationConfig {
    /// The calibration these values describe.
    pub fn calibration(&self) -> Calibration {
        Calibration {
            q: self.q,
            t: self.t,
            eta: self.eta,
            falloff: self.falloff,
        }
    }
}
