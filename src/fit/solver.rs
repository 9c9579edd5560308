//! The minimisers of the reflectance fit (eq 3 over θ and the weights, shape and lights fixed),
//! behind one enum, with Ceres-style options, summary and observer.
//!
//! - [`SolverKind::Alternation`], the paper's baseline: Levenberg-Marquardt on θ with the weights
//!   fixed (eq 9, 10; up to `inner_iterations` steps), then eq 7 for the weights; repeat until
//!   the relative decrease of E per outer iteration is below `function_tolerance`.
//! - [`SolverKind::VarPro`]: variable projection. The weights are eliminated exactly (eq 7 inside
//!   every cost evaluation), and LM runs on the few θ parameters with Kaufman's reduced Jacobian
//!   (`JᵀJ` accumulated per pixel in f64, see [`super::problem`]).
//!
//! # Gauge
//! A basis' colour (`s_m`, and `d_m` when free) and its weights trade scale: `(c s_m, w_mp / c)`
//! give identical images. After a solve every basis with a free colour is rescaled so that the
//! median of its weights over the pixels where it is **active** (`w_mp >= 0.1 q95(w_m)`, q95 the
//! 95th percentile of its weights) is 1 ([`gauge_scale`]). Compare with the truth in the same
//! convention (rescale the truth with [`gauge_scale`] of the true weights). The global `eta`
//! scale likewise trades with every weight; eta is fixed in this fit.
//!
//! Outcomes are data ([`Termination`] in [`Summary`]); `Err` only for invalid options or data.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::Serialize;

use super::linear::SolveStatus;
use super::problem::{BasisSet, Mode, PassResult, Problem};
use super::FitError;

/// Which minimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// Variable projection (weights eliminated, LM on θ).
    VarPro,
    /// The paper's alternation (LM on θ, then eq 7).
    Alternation,
}

impl SolverKind {
    /// Its name in the CLI and report.
    pub fn name(self) -> &'static str {
        match self {
            SolverKind::VarPro => "varpro",
            SolverKind::Alternation => "alternation",
        }
    }
}

/// Solver options; check with [`Options::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// The minimiser.
    pub solver: SolverKind,
    /// Outer iterations at most.
    pub max_iterations: usize,
    /// Stop when the relative decrease of E in an iteration is below this.
    pub function_tolerance: f64,
    /// Alternation: LM steps on θ per outer iteration.
    pub inner_iterations: usize,
    /// Initial LM damping (relative to the diagonal of `JᵀJ`).
    pub initial_damping: f64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            solver: SolverKind::VarPro,
            max_iterations: 100,
            function_tolerance: 1e-9,
            inner_iterations: 3,
            initial_damping: 1e-3,
        }
    }
}

impl Options {
    /// Every field in range; the bad field named otherwise.
    pub fn validate(&self) -> Result<(), FitError> {
        let bad = |field: &str, why: &str| {
            Err(FitError::Options {
                field: field.into(),
                why: why.into(),
            })
        };
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be > 0");
        }
        if !(self.function_tolerance.is_finite() && self.function_tolerance >= 0.0) {
            return bad("function_tolerance", "must be finite and >= 0");
        }
        if self.inner_iterations == 0 {
            return bad("inner_iterations", "must be > 0");
        }
        if !(self.initial_damping.is_finite() && self.initial_damping > 0.0) {
            return bad("initial_damping", "must be finite and > 0");
        }
        Ok(())
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Termination {
    /// Relative decrease below the tolerance (or no step decreases E any more).
    Converged,
    /// Iteration limit reached.
    NoConvergence,
    /// The cost became non-finite.
    NumericalFailure,
    /// The cancellation flag was raised.
    Cancelled,
}

/// One observer record.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IterationRecord {
    /// 0 is the start (after the initial eq 7).
    pub iteration: usize,
    /// Seconds since the solve began.
    pub seconds: f64,
    /// RMS residual (8-bit units) after this iteration.
    pub rms: f64,
}

/// Receives one record per iteration (for logs and progress bars).
pub trait Observer {
    /// Called after the initial evaluation and after every iteration.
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

/// The records of one solve: its clock (started at [`Recorder::new`]), its (iteration, seconds,
/// RMS) history and the observer each record is sent to.
pub(crate) struct Recorder<'o> {
    start: Instant,
    residuals: f64,
    observer: &'o mut dyn Observer,
    history: Vec<IterationRecord>,
}

impl<'o> Recorder<'o> {
    /// Start the clock of a solve over `residuals` residuals.
    pub(crate) fn new(residuals: usize, observer: &'o mut dyn Observer) -> Self {
        Recorder {
            start: Instant::now(),
            residuals: residuals as f64,
            observer,
            history: Vec::new(),
        }
    }

    /// The RMS of a cost `E`.
    pub(crate) fn rms(&self, cost: f64) -> f64 {
        (cost / self.residuals).sqrt()
    }

    /// Seconds since the start.
    pub(crate) fn seconds(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Record iteration `iteration` at cost `cost` and tell the observer.
    pub(crate) fn record(&mut self, iteration: usize, cost: f64) {
        let r = IterationRecord {
            iteration,
            seconds: self.seconds(),
            rms: self.rms(cost),
        };
        self.history.push(r);
        self.observer.iteration(&r);
    }

    /// The RMS of the first record (NaN before any).
    pub(crate) fn rms_initial(&self) -> f64 {
        self.history.first().map_or(f64::NAN, |r| r.rms)
    }

    /// The history, and the seconds since the start.
    pub(crate) fn finish(self) -> (Vec<IterationRecord>, f64) {
        let seconds = self.seconds();
        (self.history, seconds)
    }
}

/// The checks every solver with the rig calibration free makes of its start: options in range,
/// the bases and the calibration valid (the bad field named), observations present.
pub(crate) fn check_start(
    options: &Options,
    initial: &BasisSet,
    calibration: &crate::geometry::Calibration,
    observations: usize,
) -> Result<(), FitError> {
    options.validate()?;
    initial.validate().map_err(|why| FitError::Options {
        field: "bases".into(),
        why,
    })?;
    calibration.validate().map_err(|why| FitError::Options {
        field: "calibration".into(),
        why,
    })?;
    if observations == 0 {
        return Err(FitError::Data("no usable observation".into()));
    }
    Ok(())
}

/// What happened, as data.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// The minimiser.
    pub solver: SolverKind,
    /// Why it stopped.
    pub termination: Termination,
    /// Outer iterations done.
    pub iterations: usize,
    /// Passes over all observations (cost evaluations).
    pub passes: usize,
    /// RMS at the start (initial θ, weights by eq 7).
    pub rms_initial: f64,
    /// Final RMS.
    pub rms: f64,
    /// Final E.
    pub cost: f64,
    /// (iteration, seconds, RMS) records.
    pub history: Vec<IterationRecord>,
    /// Wall time of the solve.
    pub wall_seconds: f64,
    /// Free parameters: θ plus `N` weights per pixel.
    pub parameters: usize,
    /// Residual count: 3 per observation.
    pub residuals: usize,
    /// Pixels whose final eq 7 held some weight (a basis with no signal).
    pub held_pixels: usize,
    /// Pixels whose final eq 7 was rank-deficient among bases with signal.
    pub regularised_pixels: usize,
}

/// The estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Final bases (in the gauge of the module docs).
    pub set: BasisSet,
    /// Weights, `P x N` row-major.
    pub weights: Vec<f64>,
    /// Final eq 7 status per pixel.
    pub status: Vec<SolveStatus>,
}

/// Solve the reflectance fit from `initial` (weights start at 0 and come from eq 7).
pub fn solve(
    problem: &Problem<'_>,
    initial: &BasisSet,
    options: &Options,
    observer: &mut dyn Observer,
    cancel: &AtomicBool,
) -> Result<(Solution, Summary), FitError> {
    options.validate()?;
    initial.validate().map_err(|why| FitError::Options {
        field: "bases".into(),
        why,
    })?;
    if problem.obs.is_empty() {
        return Err(FitError::Data("no usable observation".into()));
    }
    if problem.shading.abq.len() != problem.obs.len() {
        return Err(FitError::Data(
            "shading table does not match the observations".into(),
        ));
    }
    let mut state = State::new(problem, initial, options, observer);
    let termination = match options.solver {
        SolverKind::VarPro => state.varpro(cancel),
        SolverKind::Alternation => state.alternation(cancel),
    };
    Ok(state.finish(termination))
}

/// Failed LM tries (damping times 8 each) before a step is given up as converged.
const MAX_REJECTIONS: usize = 12;

/// Working state shared by both minimisers.
struct State<'p, 'o> {
    problem: &'p Problem<'p>,
    options: &'p Options,
    rec: Recorder<'o>,
    set: BasisSet,
    weights: Vec<f64>,
    scratch: Vec<f64>,
    status: Vec<SolveStatus>,
    scratch_status: Vec<SolveStatus>,
    last: PassResult,
    passes: usize,
    iterations: usize,
    mu: f64,
}

impl<'p, 'o> State<'p, 'o> {
    fn new(
        problem: &'p Problem<'p>,
        initial: &BasisSet,
        options: &'p Options,
        observer: &'o mut dyn Observer,
    ) -> Self {
        let np = problem.obs.pixel_count();
        let n = initial.len();
        State {
            problem,
            options,
            rec: Recorder::new(problem.obs.residuals(), observer),
            set: initial.clone(),
            weights: vec![0.0; np * n],
            scratch: vec![0.0; np * n],
            status: vec![SolveStatus::default(); np],
            scratch_status: vec![SolveStatus::default(); np],
            last: PassResult {
                cost: f64::NAN,
                jtj: vec![],
                jtr: vec![],
                held_pixels: 0,
                regularised_pixels: 0,
            },
            passes: 0,
            iterations: 0,
            mu: options.initial_damping,
        }
    }

    fn record(&mut self) {
        self.rec.record(self.iterations, self.last.cost);
    }

    /// Evaluate at `set` into the scratch weights (accepted by `accept`).
    fn trial(&mut self, set: &BasisSet, mode: Mode) -> PassResult {
        self.passes += 1;
        self.problem.pass(
            set,
            mode,
            &self.weights,
            &mut self.scratch,
            &mut self.scratch_status,
        )
    }

    fn accept(&mut self, set: BasisSet, result: PassResult, mode: Mode) {
        self.set = set;
        std::mem::swap(&mut self.weights, &mut self.scratch);
        if mode.solves() {
            std::mem::swap(&mut self.status, &mut self.scratch_status);
        }
        self.last = result;
    }

    /// A full pass at the current point in `mode` (which computes `JᵀJ`, `Jᵀr`), accepted.
    fn refresh(&mut self, mode: Mode) -> bool {
        let set = self.set.clone();
        let r = self.trial(&set, mode);
        let ok = r.cost.is_finite();
        self.accept(set, r, mode);
        ok
    }

    /// LM steps on θ from `self.last` (which must carry `JᵀJ`, `Jᵀr`) until one decreases E:
    /// `Some(relative decrease)`, or `None` if none of [`MAX_REJECTIONS`] tries does. Trials are
    /// cost-only passes in `trial_mode` (a third of a Jacobian pass); the caller refreshes the
    /// Jacobian at the accepted point only when another step follows.
    fn lm_step(&mut self, trial_mode: Mode) -> Option<f64> {
        let t = self.set.parameter_count();
        let theta = self.set.theta();
        let rhos = self.set.rho_indices();
        let cost = self.last.cost;
        let jtj = std::mem::take(&mut self.last.jtj);
        let jtr = std::mem::take(&mut self.last.jtr);
        if jtj.len() != t * t || jtr.len() != t {
            return None;
        }
        let max_diag = (0..t).map(|j| jtj[j * t + j]).fold(0.0f64, f64::max);
        for _ in 0..MAX_REJECTIONS {
            let mut h = nalgebra::DMatrix::from_fn(t, t, |r, c| jtj[r * t + c]);
            for j in 0..t {
                let d = jtj[j * t + j].max(1e-12 * max_diag).max(1e-300);
                h[(j, j)] += self.mu * d;
            }
            let g = nalgebra::DVector::from_fn(t, |j, _| -jtr[j]);
            let Some(delta) = h.cholesky().map(|c| c.solve(&g)) else {
                self.mu *= 10.0;
                continue;
            };
            let cand: Vec<f64> = theta.iter().zip(delta.iter()).map(|(a, d)| a + d).collect();
            let valid = cand.iter().all(|v| v.is_finite()) && rhos.iter().all(|&j| cand[j] < 0.0);
            if valid {
                let set = self.set.with_theta(&cand);
                let result = self.trial(&set, trial_mode);
                if result.cost.is_finite() && result.cost < cost {
                    let rel = (cost - result.cost) / cost.max(f64::MIN_POSITIVE);
                    self.accept(set, result, trial_mode);
                    self.mu = (self.mu / 3.0).max(1e-12);
                    return Some(rel);
                }
            }
            self.mu *= 8.0;
        }
        None
    }

    fn varpro(&mut self, cancel: &AtomicBool) -> Termination {
        if !self.refresh(Mode::Projected) {
            return Termination::NumericalFailure;
        }
        self.record();
        while self.iterations < self.options.max_iterations {
            if cancel.load(Ordering::Relaxed) {
                return Termination::Cancelled;
            }
            let step = self.lm_step(Mode::CostSolve);
            self.iterations += 1;
            self.record();
            match step {
                Some(rel) if rel >= self.options.function_tolerance => {
                    if !self.refresh(Mode::Projected) {
                        return Termination::NumericalFailure;
                    }
                }
                _ => return Termination::Converged,
            }
        }
        Termination::NoConvergence
    }

    fn alternation(&mut self, cancel: &AtomicBool) -> Termination {
        if !self.refresh(Mode::JacobianSolve) {
            return Termination::NumericalFailure;
        }
        self.record();
        while self.iterations < self.options.max_iterations {
            if cancel.load(Ordering::Relaxed) {
                return Termination::Cancelled;
            }
            let before = self.last.cost;
            // θ with the weights fixed (eq 9, 10).
            for inner in 0..self.options.inner_iterations {
                match self.lm_step(Mode::CostFixed) {
                    Some(rel)
                        if rel >= self.options.function_tolerance
                            && inner + 1 < self.options.inner_iterations =>
                    {
                        self.refresh(Mode::JacobianFixed);
                    }
                    _ => break,
                }
            }
            // The weights by eq 7 (and the Jacobian at the new weights for the next θ step).
            if !self.refresh(Mode::JacobianSolve) {
                return Termination::NumericalFailure;
            }
            self.iterations += 1;
            self.record();
            let rel = (before - self.last.cost) / before.max(f64::MIN_POSITIVE);
            if rel < self.options.function_tolerance {
                return Termination::Converged;
            }
        }
        Termination::NoConvergence
    }

    fn finish(mut self, termination: Termination) -> (Solution, Summary) {
        let n = self.set.len();
        let energy = self.problem.basis_energy(&self.set);
        gauge(&mut self.set, &mut self.weights, &energy);
        let held = self.status.iter().filter(|s| s.is_held()).count();
        let regularised = self.status.iter().filter(|s| s.is_regularised()).count();
        let obs = self.problem.obs;
        let (rms_initial, rms) = (self.rec.rms_initial(), self.rec.rms(self.last.cost));
        let (history, wall_seconds) = self.rec.finish();
        let summary = Summary {
            solver: self.options.solver,
            termination,
            iterations: self.iterations,
            passes: self.passes,
            rms_initial,
            rms,
            cost: self.last.cost,
            history,
            wall_seconds,
            parameters: self.set.parameter_count() + n * obs.pixel_count(),
            residuals: obs.residuals(),
            held_pixels: held,
            regularised_pixels: regularised,
        };
        let solution = Solution {
            set: self.set,
            weights: self.weights,
            status: self.status,
        };
        (solution, summary)
    }
}

/// The gauge scale of one basis: the median of its weights `w` over the pixels where it is
/// active, `energy >= 0.1 q95(energy)` (`energy` its column energy per pixel,
/// [`Problem::basis_energy`], q95 the 95th percentile); `None` if undefined.
pub fn gauge_scale(weights: &[f64], energy: &[f64]) -> Option<f64> {
    let mut e: Vec<f64> = energy.iter().copied().filter(|x| x.is_finite()).collect();
    if e.is_empty() {
        return None;
    }
    e.sort_by(f64::total_cmp);
    let q95 = e[((e.len() - 1) as f64 * 0.95).round() as usize];
    if q95.is_nan() || q95 <= 0.0 {
        return None;
    }
    let mut active: Vec<f64> = weights
        .iter()
        .zip(energy)
        .filter(|(w, &en)| w.is_finite() && en >= 0.1 * q95)
        .map(|(w, _)| *w)
        .collect();
    if active.is_empty() {
        return None;
    }
    active.sort_by(f64::total_cmp);
    let med = active[active.len() / 2];
    (med > 0.0).then_some(med)
}

/// Apply the gauge to every basis with a free colour (see the module docs); `energy` is
/// [`Problem::basis_energy`] (`P x N`, scale-free, so either set's energy will do).
pub fn gauge(set: &mut BasisSet, weights: &mut [f64], energy: &[f64]) {
    let n = set.len();
    for m in 0..n {
        let f = set.free[m];
        if !(f.specular || f.diffuse) {
            continue;
        }
        let wm: Vec<f64> = weights.iter().skip(m).step_by(n).copied().collect();
        let em: Vec<f64> = energy.iter().skip(m).step_by(n).copied().collect();
        if let Some(c) = gauge_scale(&wm, &em) {
            rescale(set, weights, m, c);
        }
    }
}

/// `(c s_m, c d_m, w_m / c)`: the same images.
fn rescale(set: &mut BasisSet, weights: &mut [f64], m: usize, c: f64) {
    let n = set.len();
    set.bases[m].specular *= c;
    set.bases[m].diffuse *= c;
    for w in weights.iter_mut().skip(m).step_by(n) {
        *w /= c;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec, Synthetic};
    use crate::fit::problem::ShadingTable;

    fn cost_at_truth(s: &Synthetic, shading: &ShadingTable) -> f64 {
        let problem = Problem {
            obs: &s.observations,
            shading,
        };
        let np = s.observations.pixel_count();
        let mut out = vec![0.0; s.truth_weights.len()];
        let mut st = vec![SolveStatus::default(); np];
        problem
            .pass(
                &s.truth,
                Mode::CostFixed,
                &s.truth_weights,
                &mut out,
                &mut st,
            )
            .cost
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn both_solvers_recover_the_truth_and_agree() {
        let s = sphere(&SphereSpec::small(11));
        let obs = &s.observations;
        assert!(obs.pixel_count() > 1000, "{:?}", obs.counts);
        let shading = ShadingTable::new(obs);
        let problem = Problem {
            obs,
            shading: &shading,
        };
        let rms_truth = (cost_at_truth(&s, &shading) / obs.residuals() as f64).sqrt();
        assert!((rms_truth - 2.0).abs() < 0.1, "rms at truth {rms_truth}");
        let n = s.truth.len();
        let mut truth = s.truth.clone();
        let mut tw = s.truth_weights.clone();
        gauge(&mut truth, &mut tw, &problem.basis_energy(&s.truth));
        let mut costs = Vec::new();
        for solver in [SolverKind::VarPro, SolverKind::Alternation] {
            let options = Options {
                solver,
                max_iterations: 500,
                ..Options::default()
            };
            let cancel = AtomicBool::new(false);
            let mut records = 0;
            let mut obs_cb = |_: &IterationRecord| records += 1;
            let (sol, sum) = solve(
                &problem,
                &BasisSet::generic(1),
                &options,
                &mut obs_cb,
                &cancel,
            )
            .expect("valid");
            assert_eq!(sum.termination, Termination::Converged, "{sum:?}");
            assert_eq!(records, sum.history.len());
            assert!(
                sum.rms <= 1.02 * rms_truth,
                "{solver:?}: rms {} vs {rms_truth}",
                sum.rms
            );
            assert!(sum.rms_initial > 2.0 * sum.rms, "{sum:?}");
            let (b, t) = (&sol.set.bases[3], &truth.bases[3]);
            let rho_err = (b.rho - t.rho).abs() / t.rho.abs();
            assert!(rho_err < 0.02, "{solver:?}: rho {} vs {}", b.rho, t.rho);
            for c in 0..3 {
                let e = (b.specular[c] - t.specular[c]).abs() / t.specular[c];
                assert!(
                    e < 0.02,
                    "{solver:?}: s {:?} vs {:?}",
                    b.specular,
                    t.specular
                );
            }
            let albedo_err = median(
                (0..obs.pixel_count() * n)
                    .filter(|k| k % n < 3)
                    .map(|k| (sol.weights[k] - tw[k]).abs() / tw[k])
                    .collect(),
            );
            assert!(albedo_err < 0.02, "{solver:?}: albedo error {albedo_err}");
            println!(
                "{solver:?}: {} iterations, {} passes, rms {:.4} (truth {rms_truth:.4}), \
                 rho {:.3}, albedo error {albedo_err:.4}",
                sum.iterations, sum.passes, sum.rms, b.rho
            );
            costs.push(sum.cost);
        }
        // Not the same minimum to the last digit: variable projection also reaches pixels whose
        // weak lobe the alternation's fixed-weight steps cannot exploit (see docs/estimator.md).
        let rel = (costs[0] - costs[1]).abs() / costs[0];
        assert!(rel < 2e-3, "final costs differ: {costs:?}");
    }

    #[test]
    fn cancellation_and_bad_options() {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(3)
        });
        let shading = ShadingTable::new(&s.observations);
        let problem = Problem {
            obs: &s.observations,
            shading: &shading,
        };
        let cancel = AtomicBool::new(true);
        for solver in [SolverKind::VarPro, SolverKind::Alternation] {
            let options = Options {
                solver,
                ..Options::default()
            };
            let (_, sum) = solve(
                &problem,
                &BasisSet::generic(1),
                &options,
                &mut Silent,
                &cancel,
            )
            .expect("valid");
            assert_eq!(sum.termination, Termination::Cancelled);
            assert_eq!(sum.iterations, 0);
            assert!(sum.rms.is_finite());
        }
        let bad = Options {
            max_iterations: 0,
            ..Options::default()
        };
        let e = solve(&problem, &BasisSet::generic(1), &bad, &mut Silent, &cancel).unwrap_err();
        assert!(e.to_string().contains("max_iterations"), "{e}");
        let mut set = BasisSet::generic(1);
        set.bases[3].rho = 1.0;
        let e = solve(&problem, &set, &Options::default(), &mut Silent, &cancel).unwrap_err();
        assert!(e.to_string().contains("bases[3]"), "{e}");
    }
}
