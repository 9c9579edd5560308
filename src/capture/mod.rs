//! Capture sessions: running the plan against the rig and a camera, recording into a session.
//!
//! Architecture Invariant: the capture loop owns the order of operations at a position (move,
//! lamp on, settle, trigger, frame, lamp off) and nothing else; bytes on disk go through
//! `session::store`, bytes on the wire through `rig::driver`.

pub mod error;
pub mod occlusion;
pub mod occlusion_data;
mod records;
pub mod replay;
pub mod resume;
pub mod run;
pub mod source;
