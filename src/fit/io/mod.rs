//! The estimator's thin I/O ring: a session from disk ([`load`], and [`photometric`] for one without a range map), the comparison with a
//! synthetic session's ground truth ([`truth`]), `report.json` ([`report`]), the images
//! ([`images`]), the whole `btfrig fit` ([`run`]) and the benchmarks ([`bench`],
//! [`bench_joint`]). Only these modules of `fit` touch files.

pub mod bench;
pub mod bench_joint;
pub mod images;
pub mod load;
pub mod photometric;
pub mod report;
pub mod run;
pub mod truth;
