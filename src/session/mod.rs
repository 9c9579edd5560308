//! Recorded sessions: the on-disk format (docs/session-format.md), atomic file writes, and the
//! `.npy` arrays that carry range data and ground truth.
//!
//! Architecture Invariant: this module knows files, not the rig or the estimator; it never
//! overwrites a recorded frame and every file it writes appears whole or not at all.

pub mod atomic;
pub mod format;
pub mod inspect;
pub mod journal;
pub mod lock;
pub mod npy;
pub mod store;

pub use format::{FrameRecord, Manifest, SessionError, FORMAT_VERSION};
