//! Linear algebra of the estimator: eq 7 per pixel ([`weights`]), the damped step of a small
//! dense system ([`dense`]), the shape fit's sparse node system ([`node_system`]), its
//! preconditioners ([`preconditioner`]) and preconditioned CG ([`pcg`]). Pure numerics.

pub mod dense;
pub mod node_system;
pub mod pcg;
pub mod preconditioner;
pub mod weights;

pub use node_system::{NodeSystem, Pattern};
pub use weights::{solve_weights, Pseudo, SolveStatus, MAX_BASES, TIKHONOV};
