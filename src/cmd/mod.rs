//! Subcommand bodies of the `btfrig` binary that are more than a few lines: they parse nothing
//! (clap does) and compute nothing (the library does); they wire progress, signals and output.

pub mod bench;
pub mod calibration;
pub mod capture;
pub mod fit;
pub mod logging;
pub mod progress;
pub mod render;
pub mod rig;
pub mod server;
pub mod signals;
pub mod soak;
