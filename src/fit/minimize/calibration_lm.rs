//! `calibration-lm`: the calibration problem ([`CalibrationProblem`]: reflectance and rig
//! calibration, shape held) on the shared LM loop. Its evaluation is the problem's pass (eq 7
//! per pixel, Kaufman's reduced `JᵀJ` over `(θ, q, t, free eta)`); its linear solve is the
//! small dense damped step ([`damped_step`]).

use super::control::Control;
use super::lm::{minimize, LeastSquares};
use super::reflectance::{check_start, Solution};
use super::summary::{Outcome, Recorder, Snapshot};
use crate::fit::gauge;
use crate::fit::linear::dense::damped_step;
use crate::fit::linear::SolveStatus;
use crate::fit::options::Options;
use crate::fit::problem::{BasisSet, CalibrationProblem, PassResult, MAX_K};
use crate::fit::FitError;
use crate::geometry::Calibration;

/// The calibration fit's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationSolution {
    /// Bases (colour gauge), weights and eq 7 statuses.
    pub solution: Solution,
    /// The fitted calibration (`eta` of the reference height and of unused heights as given).
    pub calibration: Calibration,
}

struct Point {
    set: BasisSet,
    calib: Calibration,
    weights: Vec<f64>,
    status: Vec<SolveStatus>,
}

struct CalibrationLm<'p> {
    problem: &'p CalibrationProblem<'p>,
    current: Point,
    trial: Point,
    last: PassResult,
    trial_pass: Option<PassResult>,
    step: Vec<f64>,
    passes: usize,
}

impl LeastSquares for CalibrationLm<'_> {
    fn linearize(&mut self, _: &Control) -> f64 {
        self.passes += 1;
        let c = &mut self.current;
        let t = &mut self.trial;
        self.last = self.problem.pass(
            &c.set,
            &c.calib,
            true,
            &c.weights,
            &mut t.weights,
            &mut t.status,
        );
        std::mem::swap(&mut c.weights, &mut t.weights);
        std::mem::swap(&mut c.status, &mut t.status);
        self.last.cost + self.last.penalty
    }

    fn solve(&mut self, mu: f64, _: &Control) -> Option<f64> {
        let (delta, predicted) = damped_step(&self.last.jtj, &self.last.jtr, mu)?;
        self.step = delta;
        Some(predicted)
    }

    fn try_step(&mut self, _: &Control) -> Option<f64> {
        let block = &self.problem.block;
        let c = &self.current;
        let x: Vec<f64> = block
            .pack(&c.set, &c.calib)
            .iter()
            .zip(&self.step)
            .map(|(a, d)| a + d)
            .collect();
        if !block.in_domain(&c.set, &x) {
            return None;
        }
        let (set, calib) = block.unpack(&c.set, &c.calib, &x);
        self.passes += 1;
        let t = &mut self.trial;
        let r = self.problem.pass(
            &set,
            &calib,
            false,
            &c.weights,
            &mut t.weights,
            &mut t.status,
        );
        (t.set, t.calib) = (set, calib);
        let objective = r.cost + r.penalty;
        self.trial_pass = Some(r);
        Some(objective)
    }

    fn accept(&mut self) {
        if let Some(r) = self.trial_pass.take() {
            std::mem::swap(&mut self.current, &mut self.trial);
            self.last = r;
        }
    }

    fn data_cost(&self) -> f64 {
        self.last.cost
    }

    fn snapshot(&self) -> Snapshot {
        Snapshot {
            set: Some(self.current.set.clone()),
            calibration: Some(self.current.calib),
            distances: None,
        }
    }
}

/// Solve the calibration problem from `initial` bases and the calibration `calib0`, as one
/// stage of `rec`.
pub fn solve_calibration(
    problem: &CalibrationProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    options: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(CalibrationSolution, Outcome), FitError> {
    // The colour gauge, held during the solve (see `fit::gauge`).
    let initial = &initial.anchored();
    let obs = problem.obs;
    check_start(options, initial, obs.len())?;
    calib0.validate().map_err(|why| FitError::Options {
        field: "calibration".into(),
        why,
    })?;
    let k = problem.block.globals(initial);
    if k > MAX_K {
        return Err(FitError::Options {
            field: "bases".into(),
            why: format!("{k} reduced parameters exceed {MAX_K}"),
        });
    }
    rec.begin_stage(obs.residuals());
    let (np, n) = (obs.pixel_count(), initial.len());
    let point = || Point {
        set: initial.clone(),
        calib: *calib0,
        weights: vec![0.0; np * n],
        status: vec![SolveStatus::default(); np],
    };
    let mut m = CalibrationLm {
        problem,
        current: point(),
        trial: point(),
        last: PassResult::empty(0),
        trial_pass: None,
        step: Vec::new(),
        passes: 0,
    };
    let r = minimize(&mut m, &options.lm(), control, &mut |c, it, m| {
        rec.record_point(c, it, || m.snapshot())
    });
    rec.count_passes(m.passes);
    let mut p = m.current;
    let energy = problem.basis_energy(&p.set, &p.calib);
    gauge::colour(&mut p.set, &mut p.weights, &energy);
    let outcome = Outcome {
        termination: r.termination,
        message: r.message,
        cost: m.last.cost,
        parameters: k + n * np,
        residuals: obs.residuals(),
        held_pixels: p.status.iter().filter(|s| s.is_held()).count(),
        regularised_pixels: p.status.iter().filter(|s| s.is_regularised()).count(),
    };
    let solution = CalibrationSolution {
        solution: Solution {
            set: p.set,
            weights: p.weights,
            status: p.status,
        },
        calibration: p.calib,
    };
    Ok((solution, outcome))
}
