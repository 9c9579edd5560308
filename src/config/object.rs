//! `[object]`: the object's bounding sphere, mask and initial shape.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[object]`: a bounding sphere of the object, in the object frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectConfig {
    /// Centre of the bounding sphere.
    pub centre_mm: [f64; 3],
    /// Radius of the bounding sphere.
    pub radius_mm: f64,
    /// The object's mask (a grey PNG of the camera's size, white on the object), copied into
    /// each captured session; without one the whole image counts as the object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mask: Option<PathBuf>,
    /// The initial shape (range finder data: distance along each pixel's ray, mm, as a float32
    /// `.npy` of shape [height, width], NaN where unknown), copied into each captured session.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub range: Option<PathBuf>,
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            centre_mm: [0.0; 3],
            radius_mm: 100.0,
            mask: None,
            range: None,
        }
    }
}
