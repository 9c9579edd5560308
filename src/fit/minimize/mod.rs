//! The minimisers (Ceres' "minimizer" layer): the one trust-region LM loop ([`lm`]) and the
//! methods on it — [`reflectance`] (`varpro`, `alternation`), [`calibration_lm`], [`lm_pcg`] —
//! each keeping only its evaluation and its linear solve; the paper's BDCG ([`bdcg`]); the
//! outside limits of a solve ([`control`]: cancel, time limit) and its outcome as data
//! ([`summary`]).
//!
//! Architecture Invariant: no I/O and no tokio; a minimiser changes parameters, never the
//! observation selection (the strategy re-selects between solves).

pub mod bdcg;
pub mod calibration_lm;
pub mod control;
pub mod lm;
pub mod lm_pcg;
pub mod reflectance;
pub mod summary;

pub use calibration_lm::{solve_calibration, CalibrationSolution};
pub use control::{Cancel, Control};
pub use lm_pcg::{solve_shape, ShapeSolution};
pub use reflectance::{solve_reflectance, Solution};
pub use summary::{IterationRecord, Observer, Outcome, Recorder, Silent, Summary, Termination};
