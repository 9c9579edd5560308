//! Synthetic scenes with full ground truth, for tests, the demo and benchmarks: analytic shapes
//! ray-cast per pixel ([`shapes`]), procedural textures ([`textures`]), the scene with its TRUE
//! rig calibration ([`scene`]), the per-pixel truth ([`truth`]), rendering with the model's own
//! `predict` ([`render`]), the range finder's initial shape ([`range`]), the synthetic camera
//! ([`camera`]) and whole sessions on disk ([`session`]).
//!
//! Architecture Invariant: only [`session`] does I/O; everything else is pure and
//! deterministic given the scene seed. Frame noise is keyed by (seed, lamp height, commanded
//! angle), never by the order frames are taken in.

pub mod camera;
pub mod noise;
pub mod range;
pub mod render;
pub mod scene;
pub mod session;
pub mod shapes;
pub mod textures;
pub mod truth;

pub use camera::{Size, SyntheticCamera};
pub use scene::Scene;
pub use session::{write_session, Summary, TruthManifest};
pub use truth::GroundTruth;

use std::path::PathBuf;

/// Why a synthetic frame or session could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// The config is invalid.
    #[error("invalid config: {0}")]
    Config(#[from] crate::config::ValidationError),
    /// The capture plan could not be made.
    #[error(transparent)]
    Plan(#[from] crate::rig::plan::PlanError),
    /// The camera of the config is invalid.
    #[error(transparent)]
    Camera(#[from] crate::geometry::camera::CameraError),
    /// A lamp height index the rig does not have.
    #[error("lamp height {height} is not a height index 0..{max}")]
    Height {
        /// The index asked for.
        height: usize,
        /// The largest valid index.
        max: usize,
    },
    /// A commanded angle that is not finite.
    #[error("rig angle {angle_deg} is not finite")]
    Angle {
        /// The angle asked for.
        angle_deg: f64,
    },
    /// The ray-cast object covers no pixel.
    #[error("the object covers no pixel of the {width}x{height} image")]
    EmptyMask {
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
    },
    /// The output directory exists and is not empty.
    #[error("{}: refusing to overwrite: the directory exists and is not empty", path.display())]
    NotEmpty {
        /// The directory.
        path: PathBuf,
    },
    /// A file could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The reason.
        source: std::io::Error,
    },
    /// A frame could not be encoded.
    #[error("{}: {source}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// The encoder's reason.
        source: image::ImageError,
    },
    /// The manifest could not be written.
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    /// The truth manifest could not be serialised.
    #[error("truth/truth.json: {0}")]
    Json(#[from] serde_json::Error),
}
