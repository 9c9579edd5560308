//! The reflectance fit's minimisers (eq 3 over θ and the weights; shape, lights and eta
//! fixed), on the shared LM loop ([`super::lm`]):
//!
//! - `varpro` (the default): variable projection. The weights are eliminated exactly (eq 7
//!   inside every cost evaluation), and LM runs on the few θ with Kaufman's reduced Jacobian
//!   (`JᵀJ` accumulated per pixel in f64, see [`crate::fit::problem::reflectance`]). Trials are
//!   cost-only passes (a third of a Jacobian pass); the Jacobian is computed only at accepted
//!   points.
//! - `alternation`, the paper's baseline: LM on θ with the weights fixed (eq 9, 10; up to
//!   `inner_iterations` steps of the shared loop), then eq 7 for the weights; repeat until an
//!   outer iteration lowers E by less than `function_tolerance`.
//!
//! After either, the colour gauge ([`crate::fit::gauge::colour`]). Outcomes are data
//! ([`Outcome`]); `Err` only for invalid options or data.

use super::control::Control;
use super::lm::{minimize, LeastSquares};
use super::summary::{Outcome, Recorder, Snapshot, Termination};
use crate::fit::gauge;
use crate::fit::linear::dense::damped_step;
use crate::fit::linear::SolveStatus;
use crate::fit::options::{Options, SolverKind};
use crate::fit::problem::{BasisSet, Mode, PassResult, ReflectanceProblem};
use crate::fit::FitError;

/// The estimate of a reflectance fit (and of every fit, in the parts the reflectance owns).
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Final bases (in the colour gauge).
    pub set: BasisSet,
    /// Weights, `P x N` row-major.
    pub weights: Vec<f64>,
    /// Final eq 7 status per pixel.
    pub status: Vec<SolveStatus>,
}

/// The evaluation state both reflectance methods share: the current point and a trial.
struct State<'p> {
    problem: &'p ReflectanceProblem<'p>,
    set: BasisSet,
    weights: Vec<f64>,
    status: Vec<SolveStatus>,
    trial: BasisSet,
    scratch: Vec<f64>,
    scratch_status: Vec<SolveStatus>,
    /// The last pass at the current point (its `JᵀJ`, `Jᵀr` when it computed them).
    last: PassResult,
    step: Vec<f64>,
    passes: usize,
}

impl<'p> State<'p> {
    fn new(problem: &'p ReflectanceProblem<'p>, initial: &BasisSet) -> Self {
        let (np, n) = (problem.obs.pixel_count(), initial.len());
        State {
            problem,
            set: initial.clone(),
            weights: vec![0.0; np * n],
            status: vec![SolveStatus::default(); np],
            trial: initial.clone(),
            scratch: vec![0.0; np * n],
            scratch_status: vec![SolveStatus::default(); np],
            last: PassResult::empty(0),
            step: Vec::new(),
            passes: 0,
        }
    }

    /// A pass at the current point in `mode`, made current (weights too, if it solves); its
    /// objective (the data term plus, when it solves, the weights' ridge).
    fn refresh(&mut self, mode: Mode) -> f64 {
        self.passes += 1;
        let r = self.problem.pass(
            &self.set,
            mode,
            &self.weights,
            &mut self.scratch,
            &mut self.scratch_status,
        );
        std::mem::swap(&mut self.weights, &mut self.scratch);
        if mode.solves() {
            std::mem::swap(&mut self.status, &mut self.scratch_status);
        }
        self.last = r;
        self.last.cost + self.last.penalty
    }

    fn solve(&mut self, mu: f64) -> Option<f64> {
        let (delta, predicted) = damped_step(&self.last.jtj, &self.last.jtr, mu)?;
        self.step = delta;
        Some(predicted)
    }

    /// The pass at θ + step in `mode` (the trial's weights into the scratch).
    fn try_step(&mut self, mode: Mode) -> Option<PassResult> {
        let theta: Vec<f64> = self
            .set
            .theta()
            .iter()
            .zip(&self.step)
            .map(|(a, d)| a + d)
            .collect();
        let valid = theta.iter().all(|v| v.is_finite())
            && self.set.rho_indices().iter().all(|&j| theta[j] < 0.0);
        if !valid {
            return None;
        }
        self.trial = self.set.with_theta(&theta);
        self.passes += 1;
        Some(self.problem.pass(
            &self.trial,
            mode,
            &self.weights,
            &mut self.scratch,
            &mut self.scratch_status,
        ))
    }

    fn accept(&mut self, mode: Mode, result: PassResult) {
        std::mem::swap(&mut self.set, &mut self.trial);
        std::mem::swap(&mut self.weights, &mut self.scratch);
        if mode.solves() {
            std::mem::swap(&mut self.status, &mut self.scratch_status);
        }
        self.last = result;
    }
}

/// Variable projection: LM on θ, weights by eq 7 inside every evaluation; the objective is
/// the data term plus the weights' ridge.
struct VarPro<'p>(State<'p>, Option<PassResult>);

impl LeastSquares for VarPro<'_> {
    fn linearize(&mut self, _: &Control) -> f64 {
        self.0.refresh(Mode::Projected)
    }
    fn solve(&mut self, mu: f64, _: &Control) -> Option<f64> {
        self.0.solve(mu)
    }
    fn try_step(&mut self, _: &Control) -> Option<f64> {
        let r = self.0.try_step(Mode::CostSolve)?;
        let objective = r.cost + r.penalty;
        self.1 = Some(r);
        Some(objective)
    }
    fn accept(&mut self) {
        if let Some(r) = self.1.take() {
            self.0.accept(Mode::CostSolve, r);
        }
    }
    fn data_cost(&self) -> f64 {
        self.0.last.cost
    }
    fn snapshot(&self) -> Snapshot {
        Snapshot {
            set: Some(self.0.set.clone()),
            ..Snapshot::default()
        }
    }
}

/// The alternation's θ step: LM on θ with the weights held. Its first linearisation is the
/// eq 7 pass that precedes it (`fresh`), so no pass is repeated.
struct FixedWeights<'s, 'p> {
    state: &'s mut State<'p>,
    fresh: bool,
    trial: Option<PassResult>,
}

impl LeastSquares for FixedWeights<'_, '_> {
    fn linearize(&mut self, _: &Control) -> f64 {
        if std::mem::take(&mut self.fresh) {
            return self.state.last.cost;
        }
        self.state.refresh(Mode::JacobianFixed)
    }
    fn solve(&mut self, mu: f64, _: &Control) -> Option<f64> {
        self.state.solve(mu)
    }
    fn try_step(&mut self, _: &Control) -> Option<f64> {
        let r = self.state.try_step(Mode::CostFixed)?;
        let cost = r.cost;
        self.trial = Some(r);
        Some(cost)
    }
    fn accept(&mut self) {
        if let Some(r) = self.trial.take() {
            self.state.accept(Mode::CostFixed, r);
        }
    }
    fn data_cost(&self) -> f64 {
        self.state.last.cost
    }
    fn snapshot(&self) -> Snapshot {
        Snapshot {
            set: Some(self.state.set.clone()),
            ..Snapshot::default()
        }
    }
}

/// The start checks of every solve: options in range, the bases valid (the bad field named),
/// observations present.
pub(crate) fn check_start(
    options: &Options,
    initial: &BasisSet,
    observations: usize,
) -> Result<(), FitError> {
    options.validate()?;
    initial.validate().map_err(|why| FitError::Options {
        field: "bases".into(),
        why,
    })?;
    if observations == 0 {
        return Err(FitError::Data("no usable observation".into()));
    }
    Ok(())
}

/// Solve the reflectance fit from `initial` (weights start at 0 and come from eq 7), as one
/// stage of `rec` (which it opens).
pub fn solve_reflectance(
    problem: &ReflectanceProblem<'_>,
    initial: &BasisSet,
    options: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(Solution, Outcome), FitError> {
    // The colour gauge, held during the solve (see `fit::gauge`).
    let initial = &initial.anchored();
    check_start(options, initial, problem.obs.len())?;
    if problem.shading.lit.len() != problem.obs.len() {
        return Err(FitError::Data(
            "shading table does not match the observations".into(),
        ));
    }
    rec.begin_stage(problem.obs.residuals());
    let mut state = State::new(problem, initial);
    let (termination, message) = match options.solver {
        SolverKind::VarPro => {
            let mut m = VarPro(state, None);
            let r = minimize(&mut m, &options.lm(), control, &mut |c, it, m| {
                rec.record_point(c, it, || m.snapshot())
            });
            state = m.0;
            (r.termination, r.message)
        }
        SolverKind::Alternation => alternation(&mut state, options, rec, control),
    };
    rec.count_passes(state.passes);
    let energy = problem.basis_energy(&state.set);
    gauge::colour(&mut state.set, &mut state.weights, &energy);
    let n = state.set.len();
    let outcome = Outcome {
        termination,
        message,
        cost: state.last.cost,
        parameters: state.set.parameter_count() + n * problem.obs.pixel_count(),
        residuals: problem.obs.residuals(),
        held_pixels: state.status.iter().filter(|s| s.is_held()).count(),
        regularised_pixels: state.status.iter().filter(|s| s.is_regularised()).count(),
    };
    let solution = Solution {
        set: state.set,
        weights: state.weights,
        status: state.status,
    };
    Ok((solution, outcome))
}

/// The reflectance fit on its own: one stage with its own silent recorder, summarised.
pub fn solve(
    problem: &ReflectanceProblem<'_>,
    initial: &BasisSet,
    options: &Options,
    control: &Control,
) -> Result<(Solution, super::Summary), FitError> {
    let mut silent = super::Silent;
    let mut rec = Recorder::new(&mut silent);
    let (solution, outcome) = solve_reflectance(problem, initial, options, &mut rec, control)?;
    let summary = super::Summary::assemble(options.solver.method(), outcome, &rec);
    Ok((solution, summary))
}

/// The paper's alternation (see the module docs); records one iteration per outer step.
fn alternation(
    state: &mut State<'_>,
    options: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> (Termination, String) {
    if !state.refresh(Mode::JacobianSolve).is_finite() {
        return (
            Termination::NumericalFailure,
            "the cost at the start is not finite".into(),
        );
    }
    let point = |s: &State<'_>| Snapshot {
        set: Some(s.set.clone()),
        ..Snapshot::default()
    };
    rec.record_point(state.last.cost, false, || point(state));
    let inner = options.with_max_iterations(options.inner_iterations).lm();
    for _ in 0..options.max_iterations {
        if let Some(stop) = control.stop() {
            return (stop.into(), "stopped by request".into());
        }
        let before = state.last.cost;
        // θ with the weights fixed (eq 9, 10), then the weights by eq 7 (and the Jacobian at
        // the new weights for the next θ step).
        let mut step = FixedWeights {
            state,
            fresh: true,
            trial: None,
        };
        minimize(&mut step, &inner, control, &mut |_, _, _| {});
        if !state.refresh(Mode::JacobianSolve).is_finite() {
            return (
                Termination::NumericalFailure,
                "the cost became non-finite".into(),
            );
        }
        rec.record_point(state.last.cost, true, || point(state));
        let rel = (before - state.last.cost) / before.max(f64::MIN_POSITIVE);
        if rel < options.function_tolerance {
            let why = format!("an outer iteration lowered the cost by {rel:.1e}");
            return (Termination::Converged, why);
        }
    }
    let why = format!("the iteration budget ({}) ran out", options.max_iterations);
    (Termination::NoConvergence, why)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec, Synthetic};
    use crate::fit::minimize::IterationRecord;
    use crate::fit::problem::ShadingTable;

    fn cost_at_truth(s: &Synthetic, shading: &ShadingTable) -> f64 {
        let problem = ReflectanceProblem {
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
        let problem = ReflectanceProblem {
            obs,
            shading: &shading,
        };
        let rms_truth = (cost_at_truth(&s, &shading) / obs.residuals() as f64).sqrt();
        assert!((rms_truth - 2.0).abs() < 0.1, "rms at truth {rms_truth}");
        let n = s.truth.len();
        let mut truth = s.truth.clone();
        let mut tw = s.truth_weights.clone();
        gauge::colour(&mut truth, &mut tw, &problem.basis_energy(&s.truth));
        let mut costs = Vec::new();
        for solver in [SolverKind::VarPro, SolverKind::Alternation] {
            let options = Options {
                solver,
                max_iterations: 500,
                ..Options::default()
            };
            let mut records = 0;
            let mut obs_cb = |_: &IterationRecord| records += 1;
            let mut rec = Recorder::new(&mut obs_cb);
            let (sol, outcome) = solve_reflectance(
                &problem,
                &BasisSet::generic(1),
                &options,
                &mut rec,
                &Control::unlimited(),
            )
            .expect("valid");
            let sum = super::super::Summary::assemble(solver.method(), outcome, &rec);
            drop(rec);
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
        let problem = ReflectanceProblem {
            obs: &s.observations,
            shading: &shading,
        };
        let cancel = Control::unlimited();
        cancel.cancel().cancel();
        for solver in [SolverKind::VarPro, SolverKind::Alternation] {
            let options = Options {
                solver,
                ..Options::default()
            };
            let (_, sum) =
                solve(&problem, &BasisSet::generic(1), &options, &cancel).expect("valid");
            assert_eq!(sum.termination, Termination::Cancelled);
            assert_eq!(sum.iterations, 0);
            assert!(sum.rms.is_finite());
        }
        let bad = Options {
            max_iterations: 0,
            ..Options::default()
        };
        let e = solve(&problem, &BasisSet::generic(1), &bad, &cancel).unwrap_err();
        assert!(e.to_string().contains("max_iterations"), "{e}");
        let mut set = BasisSet::generic(1);
        set.bases[3].rho = 1.0;
        let e = solve(&problem, &set, &Options::default(), &cancel).unwrap_err();
        assert!(e.to_string().contains("bases[3]"), "{e}");
    }
}
