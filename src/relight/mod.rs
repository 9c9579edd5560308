//! Relighting and texture transfer (the paper's section 4.4): the fitted bases and weights
//! rendered under new lamps, on the object itself or on another shape, with the estimator's
//! own forward model (eq 1, 2 with eq 18: [`crate::fit::problem::predict_fast`] over
//! [`crate::model::shading`], normals by eq 11 from distances along the camera's rays).
//!
//! | module | owns |
//! |---|---|
//! | [`shapes`] | target shapes as distance maps in the fit's camera: the object, a sphere, a plane, a bumpy plane, a given depth map |
//! | [`texture`] | which weights a target pixel takes: its own, or a patch of the fit tiled (texture transfer) |
//! | [`render`] | the kernel: per pixel, the sum over lamps of the model's prediction |
//! | [`compare`] | a rendering against a measured frame: RMS, and measured / rendered / difference |
//! | [`io`] | `btfrig render` as a library call: read the fit, render, write the PNGs |
//! | [`holdout`] | `btfrig fit --holdout`: the held-out frames against the fitted model, into the fit's `holdout/` and report |
//!
//! Pixel values are linear 8-bit units, like the fit's reconstruction images: a lamp of
//! intensity 1 is a lamp of the session's reference height (`eta` = 1).
//!
//! Architecture Invariant: only [`io`] and [`holdout`] touch files (the latter writes only into
//! the fit directory it completes); the kernels take plain data and never
//! re-implement the model.

pub mod compare;
pub mod holdout;
pub mod io;
pub mod render;
pub mod shapes;
pub mod texture;

pub use compare::{compare, Comparison};
pub use io::{render_fit, RenderOutcome, RenderRequest};
pub use render::{render, Radiance};
pub use shapes::{Placement, Shape};
pub use texture::{Patch, Region, Texture};

/// Why a rendering could not be made.
#[derive(Debug, thiserror::Error)]
pub enum RelightError {
    #[error("invalid {field}: {why}")]
    Input { field: String, why: String },
    #[error(transparent)]
    Fitted(#[from] crate::fitted::FittedError),
    #[error(transparent)]
    Fit(#[from] crate::fit::FitError),
    #[error("{path}: {why}")]
    File {
        path: std::path::PathBuf,
        why: String,
    },
}

impl RelightError {
    pub(crate) fn input(field: &str, why: impl Into<String>) -> RelightError {
        RelightError::Input {
            field: field.into(),
            why: why.into(),
        }
    }
}
