//! Outcomes as data (Ceres' `Solver::Summary`): why a solve stopped, its (iteration, seconds,
//! RMS) history, and the one [`Recorder`] every minimiser and every stage of a fit writes to, so
//! that a whole fit has one clock, one iteration count and one history.

use std::time::Instant;

use serde::Serialize;

use super::control::Stop;
use crate::fit::options::Method;
use crate::fit::problem::BasisSet;
use crate::geometry::Calibration;

/// Why a solve (or a whole fit) stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Termination {
    /// The relative decrease (achieved or predicted) fell below the tolerance, or no step
    /// decreases the cost any more.
    Converged,
    /// The iteration budget ran out first.
    NoConvergence,
    /// The cost or a step became non-finite, or the start was invalid.
    NumericalFailure,
    /// The cancel flag was raised; the result is the last accepted iterate.
    Cancelled,
    /// The time limit passed; the result is the last accepted iterate.
    TimeLimit,
}

impl From<Stop> for Termination {
    fn from(s: Stop) -> Termination {
        match s {
            Stop::Cancelled => Termination::Cancelled,
            Stop::TimeLimit => Termination::TimeLimit,
        }
    }
}

/// One observer record.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IterationRecord {
    /// Iterations done so far in the whole fit (0: the start).
    pub iteration: usize,
    /// Seconds since the fit's solve began.
    pub seconds: f64,
    /// RMS residual (8-bit units) of the stage's objective after this iteration.
    pub rms: f64,
    /// Stage of the fit the record belongs to (0: the first).
    pub stage: usize,
    /// Evaluation passes over the observations so far in the whole fit (the machine-free
    /// clock of `btfrig bench`).
    pub passes: usize,
}

/// Receives one record per iteration (for logs and progress bars).
pub trait Observer {
    /// Called after each stage's first evaluation and after every iteration.
    fn iteration(&mut self, record: &IterationRecord);
}

/// An observer that ignores everything.
pub struct Silent;

impl Observer for Silent {
    fn iteration(&mut self, _: &IterationRecord) {}
}

impl<F: FnMut(&IterationRecord)> Observer for F {
    fn iteration(&mut self, record: &IterationRecord) {
        self(record)
    }
}

/// One iterate of a solve, as a recorder that keeps them stores it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Snapshot {
    /// The bases (before the colour gauge).
    pub set: Option<BasisSet>,
    /// The calibration, when the solve moves it.
    pub calibration: Option<Calibration>,
    /// Fitted distances by image position, when the solve moves the shape.
    pub distances: Option<Vec<((u32, u32), f64)>>,
}

/// The records of one fit: one clock, one iteration counter, the history, the observer. A
/// fit of several stages (the reflectance start, then selection rounds) passes the same
/// recorder to each, which opens a stage with [`Recorder::begin_stage`].
pub struct Recorder<'o> {
    start: Instant,
    residuals: f64,
    observer: &'o mut dyn Observer,
    history: Vec<IterationRecord>,
    iterations: usize,
    stage: Option<usize>,
    passes: usize,
    /// Every recorded iterate (history index, point), when asked for.
    snapshots: Option<Vec<(usize, Snapshot)>>,
}

impl<'o> Recorder<'o> {
    /// Start the clock.
    pub fn new(observer: &'o mut dyn Observer) -> Self {
        Recorder {
            start: Instant::now(),
            residuals: 1.0,
            observer,
            history: Vec::new(),
            iterations: 0,
            stage: None,
            passes: 0,
            snapshots: None,
        }
    }

    /// A recorder that also keeps every iterate ([`Recorder::record_point`]).
    pub fn keeping_iterates(observer: &'o mut dyn Observer) -> Self {
        Recorder {
            snapshots: Some(Vec::new()),
            ..Recorder::new(observer)
        }
    }

    /// Record as [`Recorder::record`], and keep the iterate if this recorder keeps them.
    pub fn record_point(&mut self, cost: f64, iterated: bool, point: impl FnOnce() -> Snapshot) {
        if let Some(s) = &mut self.snapshots {
            s.push((self.history.len(), point()));
        }
        self.record(cost, iterated);
    }

    /// The kept iterates (empty unless [`Recorder::keeping_iterates`]).
    pub fn snapshots(&self) -> &[(usize, Snapshot)] {
        self.snapshots.as_deref().unwrap_or(&[])
    }

    /// Open the next stage, whose objective has `residuals` residuals.
    pub fn begin_stage(&mut self, residuals: usize) {
        self.residuals = residuals.max(1) as f64;
        self.stage = Some(self.stage.map_or(0, |s| s + 1));
    }

    /// The RMS of a cost `E` of the current stage.
    pub fn rms(&self, cost: f64) -> f64 {
        (cost / self.residuals).sqrt()
    }

    /// Seconds since the start.
    pub fn seconds(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Iterations done in the whole fit.
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Evaluation passes over the observations in the whole fit.
    pub fn passes(&self) -> usize {
        self.passes
    }

    /// Count `n` evaluation passes.
    pub fn count_passes(&mut self, n: usize) {
        self.passes += n;
    }

    /// Record the current point of the stage at cost `cost`: after an iteration when
    /// `iterated` (the counter advances), else the stage's start.
    pub fn record(&mut self, cost: f64, iterated: bool) {
        if iterated {
            self.iterations += 1;
        }
        let r = IterationRecord {
            iteration: self.iterations,
            seconds: self.seconds(),
            rms: self.rms(cost),
            stage: self.stage.unwrap_or(0),
            passes: self.passes,
        };
        self.history.push(r);
        self.observer.iteration(&r);
    }

    /// The RMS of the first record (NaN before any).
    pub fn rms_initial(&self) -> f64 {
        self.history.first().map_or(f64::NAN, |r| r.rms)
    }

    /// The history so far.
    pub fn history(&self) -> &[IterationRecord] {
        &self.history
    }
}

/// What a solve or a whole fit did, as data.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The method of the (last) solve.
    pub method: Method,
    /// Why it stopped.
    pub termination: Termination,
    /// The cause in words (what a user reads next to the termination).
    pub message: String,
    /// Iterations done.
    pub iterations: usize,
    /// Evaluation passes over all observations.
    pub passes: usize,
    /// RMS at the start.
    pub rms_initial: f64,
    /// Final RMS of the final objective.
    pub rms: f64,
    /// Final `E` (data term).
    pub cost: f64,
    /// (iteration, seconds, RMS, stage) records.
    pub history: Vec<IterationRecord>,
    /// Wall time since the recorder started.
    pub wall_seconds: f64,
    /// Free parameters.
    pub parameters: usize,
    /// Residual count: 3 per observation.
    pub residuals: usize,
    /// Pixels whose final eq 7 held some weight (a basis with no signal).
    pub held_pixels: usize,
    /// Pixels whose final eq 7 was rank-deficient among bases with signal.
    pub regularised_pixels: usize,
}

/// The parts of a [`Summary`] a minimiser knows at its end.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// Why it stopped.
    pub termination: Termination,
    /// The cause in words.
    pub message: String,
    /// Final data cost.
    pub cost: f64,
    /// Free parameters and residuals of the problem solved.
    pub parameters: usize,
    pub residuals: usize,
    /// Eq 7 statistics of the final weights.
    pub held_pixels: usize,
    pub regularised_pixels: usize,
}

impl Summary {
    /// The summary of everything `rec` recorded, ending with `outcome` of `method`: the one
    /// place a summary is assembled.
    pub fn assemble(method: Method, outcome: Outcome, rec: &Recorder<'_>) -> Summary {
        let rms = (outcome.cost / outcome.residuals.max(1) as f64).sqrt();
        Summary {
            method,
            termination: outcome.termination,
            message: outcome.message,
            iterations: rec.iterations(),
            passes: rec.passes(),
            rms_initial: rec.rms_initial(),
            rms,
            cost: outcome.cost,
            history: rec.history().to_vec(),
            wall_seconds: rec.seconds(),
            parameters: outcome.parameters,
            residuals: outcome.residuals,
            held_pixels: outcome.held_pixels,
            regularised_pixels: outcome.regularised_pixels,
        }
    }
}
