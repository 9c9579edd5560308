//! btfrig: a lighting-rig control daemon plus a BTF acquisition-and-fit service.
//!
//! See ARCHITECTURE.md for the map of modules and their invariants.

pub mod bench;
pub mod camera;
pub mod capture;
pub mod config;
pub mod doctor;
pub mod export;
pub mod fit;
pub mod fitted;
pub mod flock;
pub mod geometry;
pub mod model;
pub mod relight;
pub mod rig;
pub mod rng;
pub mod server;
pub mod session;
pub mod soak;
pub mod synth;

#[cfg(test)]
mod fuzz_tests;
