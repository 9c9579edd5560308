//! `[plan]`: which (height, angle) positions a capture visits, in which order.

use serde::{Deserialize, Serialize};

use super::MAX_ANGLES_PER_HEIGHT;

/// Order in which a plan visits its positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlanOrder {
    /// Each height's angles ascending.
    Ascending,
    /// Ascending on the first height, descending on the next, and so on: the arm never rewinds.
    Serpentine,
}

/// `[plan]`: which (height, angle) positions a capture visits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlanConfig {
    /// Lamp height indices (0..5) used, in capture order.
    pub heights: Vec<usize>,
    /// First rotation angle (degrees, rig frame).
    pub start_deg: f64,
    /// Last rotation angle, inclusive when the step lands on it.
    pub stop_deg: f64,
    /// Rotation step.
    pub step_deg: f64,
    /// Extra clearance around a bulb when testing whether it blocks the camera's view.
    pub occlusion_margin_mm: f64,
    /// Visiting order of the angles on each height.
    pub order: PlanOrder,
    /// Positions captured even if they occlude, or off the angle grid.
    pub force_include: Vec<PositionRef>,
    /// Grid positions never captured.
    pub force_skip: Vec<PositionRef>,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            heights: vec![1, 2, 3],
            start_deg: -85.0,
            stop_deg: 85.0,
            step_deg: 5.0,
            occlusion_margin_mm: 5.0,
            order: PlanOrder::Serpentine,
            force_include: Vec::new(),
            force_skip: Vec::new(),
        }
    }
}

impl PlanConfig {
    /// The angle grid: `start + i step` for every `i` with the angle at most `stop`.
    pub fn angles(&self) -> Vec<f64> {
        let span = (self.stop_deg - self.start_deg) / self.step_deg;
        if !(span.is_finite() && span >= 0.0) {
            return Vec::new();
        }
        let n = ((span + 1e-9).floor() as usize)
            .saturating_add(1)
            .min(MAX_ANGLES_PER_HEIGHT + 1);
        (0..n)
            .map(|i| self.start_deg + i as f64 * self.step_deg)
            .collect()
    }
}

/// A (height index, angle) position named in an override list.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionRef {
    /// Lamp height index 0..5.
    pub height: usize,
    /// Rotation angle in degrees.
    pub angle_deg: f64,
}
