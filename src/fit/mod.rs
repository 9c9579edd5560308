//! The estimator: observations from a session, eq 7 per pixel, the reflectance fit (reflection
//! parameters θ and weights with shape, lights and eta fixed) by two minimisers, the joint fit
//! of reflectance and rig calibration ([`joint`], `estimate full`; shape fixed), and the report
//! and images of a fit.
//!
//! Layout (Ceres-like): [`observations`] (the data, built by pure steps), [`problem`] (parameter
//! blocks, precomputed shading, the cost kernel and its Jacobian products), [`linear`] (eq 7,
//! robust), [`solver`] (options, LM-based minimisers, summary, observer, cancellation),
//! [`joint`] (variable projection over θ and the calibration globals q, t, eta);
//! [`load`], [`truth`], [`report`], [`images`] and [`run`] are the thin I/O modules around them;
//! [`fixture`] builds in-memory scenes with known truth for tests and benchmarks.
//!
//! Architecture Invariant: `observations`, `problem`, `linear`, `solver` and `joint` do no I/O
//! and know no tokio or paths; only `load`, `truth`, `report`, `images` and `run` touch files.

pub mod bdcg;
pub mod bench;
pub mod bench_joint;
pub mod fixture;
pub mod full;
pub mod images;
pub mod joint;
pub mod linear;
pub mod load;
pub mod observations;
pub mod pixel;
pub mod problem;
pub mod report;
pub mod run;
pub mod shape;
pub mod shape_lm;
pub mod solver;
pub mod truth;

use std::path::PathBuf;

pub use observations::{Counts, FrameInfo, Observations, Pixel, Selection, ShapeMaps};
pub use problem::{BasisSet, Free, Problem, ShadingTable};
pub use solver::{
    solve, IterationRecord, Observer, Options, Silent, Solution, SolverKind, Summary, Termination,
};

/// Why a fit could not start (invalid options, unreadable or mismatched data). Outcomes of a
/// solve that did start are in [`Summary`], not here.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("invalid option {field}: {why}")]
    Options { field: String, why: String },
    #[error("{0}")]
    Data(String),
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error("{file}: {why}")]
    Frame { file: PathBuf, why: String },
    #[error("{file}: pixel (u={u}, v={v}): {why}")]
    FramePixel {
        file: PathBuf,
        u: u32,
        v: u32,
        why: String,
    },
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

#[cfg(test)]
mod tests;
