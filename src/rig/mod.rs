//! The lighting rig: the capture plan (heights x angles, occluding positions skipped) and, later,
//! the serial driver and the simulated firmware.

pub mod plan;
