//! The problems the estimator solves, as parameter blocks and evaluation passes (Ceres'
//! "problem" and "evaluator" layers): the reflectance bases and θ layout ([`bases`]), the rig
//! calibration block ([`globals`]), the three problems — [`reflectance`] (shape and lights
//! fixed), [`calibration`] (shape fixed), [`shape`] (everything free) — the per-pixel sums they
//! share ([`pixel`]), the range prior ([`prior`]) and the fitted calibration's standard errors
//! ([`covariance`]).
//!
//! Architecture Invariant: pure numerics over [`crate::fit::observations`]; no I/O, no paths,
//! no tokio; a pass never changes the observation selection.

pub mod bases;
pub mod calibration;
pub mod covariance;
pub mod globals;
pub mod pixel;
pub mod prior;
pub mod reflectance;
pub mod shape;

pub use bases::{BasisSet, Free, MAX_COLUMNS};
pub use calibration::CalibrationProblem;
pub use covariance::{CalibrationErrors, GlobalsNormal};
pub use globals::{CalibrationBlock, MAX_K};
pub use pixel::NormalEquations;
pub use prior::RangePrior;
pub use reflectance::{predict_fast, Lit, Mode, PassResult, ReflectanceProblem, ShadingTable};
pub use shape::{interior, Reuse, ShapePass, ShapeProblem, Weights};

#[cfg(test)]
mod weighted_tests;
