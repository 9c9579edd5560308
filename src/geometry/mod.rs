//! Geometry shared by the rig, the model and the synthesiser: the rig calibration of eq 17
//! (light positions from the rig frame into the object frame) and, in `camera`, the pinhole
//! camera of eq 12.

pub mod calibration;
pub mod camera;

pub use calibration::{Calibration, Falloff, FALLOFF_REFERENCE_MM};
pub use camera::Camera;
