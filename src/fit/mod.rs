//! The estimator: reflectance (eq 1, 2), shape (eq 11, 12) and rig calibration (eq 17, 18)
//! fitted to a session's images. Layered as Ceres is (docs/estimator.md has the detail):
//!
//! | layer | module | owns |
//! |---|---|---|
//! | data | [`observations`], [`reselect`] (the pool a later round takes observations back from), [`fixture`], [`holdout`] (the frames `--holdout` keeps out) | pixels with geometry and their usable samples (CSR); in-memory test scenes |
//! | problem | [`problem`] | parameter blocks (bases, calibration), the three problems and their evaluation passes, the range prior |
//! | gauges | [`gauge`] | every invariance of the model and how it is fixed |
//! | linear | [`linear`] | eq 7 per pixel, dense damped steps, the node system, preconditioners, PCG |
//! | minimisers | [`minimize`] | the one LM loop and its methods, BDCG, cancellation, summaries |
//! | start | [`start`] | the initial shape without range data: photometric stereo, normals integrated to distances |
//! | strategy | [`strategy`] | the stages of each `--estimate`, selection rounds, the iteration budget |
//! | selection | [`select`] | `--estimate auto`: candidates fitted without every fifth frame, the simplest that predicts it as well as the best |
//! | options | [`options`] | what a user asks for, validated; method names |
//! | I/O | [`io`] | loading, truth comparison, report, images, `fit_session`, benchmarks |
//!
//! Architecture Invariant: only [`io`] touches files; nothing in `fit` knows tokio; no import
//! points upwards (options <- problem <- minimize <- strategy <- select <- io).

pub mod censor;
pub mod fixture;
pub mod gauge;
pub mod holdout;
pub mod io;
pub mod linear;
pub mod minimize;
pub mod observations;
pub mod options;
pub mod problem;
pub mod reselect;
pub mod robust;
pub mod sanity;
pub mod select;
pub mod shadows;
pub mod start;
pub mod strategy;
pub mod weight_prior;

use std::path::PathBuf;

pub use io::{bench, bench_joint, images, load, report, run, truth};
pub use minimize::{
    Cancel, Control, IterationRecord, Observer, Silent, Solution, Summary, Termination,
};
pub use observations::{Counts, FrameInfo, Observations, Pixel, Selection, ShapeMaps};
pub use options::{Estimate, FitOptions, Method, Options, SolverKind};
pub use problem::{BasisSet, Free, ReflectanceProblem, ShadingTable};
pub use run::fit_session;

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
mod hard_cases;
#[cfg(test)]
mod tests;
