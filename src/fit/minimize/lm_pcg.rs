//! `lm-pcg`: the shape problem ([`ShapeProblem`]) on the shared LM loop. Its evaluation is
//! variable projection (weights by eq 7 inside every pass, i.e. the per-pixel weight blocks
//! eliminated by their exact Schur complement, Kaufman's form) over `(lambda, θ, q, t, eta)`,
//! assembled into the sparse node system ([`NodeSystem`]); its linear solve is preconditioned
//! CG on that system ([`pcg`], the arrow preconditioner by default). Nothing dense beyond
//! `K x K`. The range map enters as a [`RangePrior`]; the scene-scale gauge is fixed after
//! every accepted step ([`gauge::scene_scale`]).

use super::control::Control;
use super::lm::{minimize, LeastSquares};
use super::reflectance::{check_start, Solution};
use super::summary::{Outcome, Recorder, Snapshot};
use crate::fit::gauge;
use crate::fit::linear::pcg::{pcg, Settings as PcgSettings};
use crate::fit::linear::{NodeSystem, SolveStatus};
use crate::fit::options::Options;
use crate::fit::problem::{
    BasisSet, GlobalsNormal, NormalEquations, RangePrior, Reuse, ShapePass, ShapeProblem, Weights,
    MAX_K,
};
use crate::fit::FitError;
use crate::geometry::Calibration;

/// A node's or global's diagonal counts as at least this fraction of its group's largest
/// (the LM scaling).
const DIAGONAL_FLOOR: f64 = 1e-9;

/// The shape fit's estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeSolution {
    /// Bases (colour gauge), weights and eq 7 statuses.
    pub solution: Solution,
    /// The fitted calibration.
    pub calibration: Calibration,
    /// The fitted distance of every node (see [`ShapeProblem::node_pixels`]).
    pub lambda: Vec<f64>,
    /// CG iterations over all LM steps.
    pub cg_iterations: usize,
    /// The LM damping at the end (the next selection round starts from it).
    pub damping: f64,
    /// The globals' block of the last linearisation with the data cost, when it was made at
    /// the final point (the fit ended on a predicted decrease, not on an accepted step): what
    /// the calibration's standard errors need, without another pass.
    pub final_normal: Option<GlobalsNormal>,
}

/// What a step changes.
#[derive(Clone)]
struct Point {
    set: BasisSet,
    calib: Calibration,
    lambda: Vec<f64>,
}

struct LmPcg<'p> {
    problem: &'p ShapeProblem<'p>,
    prior: Option<&'p RangePrior>,
    pcg: PcgSettings,
    /// The scale gauge's mean distance.
    mean0: f64,
    current: Point,
    trial: Option<Point>,
    weights: Vec<f64>,
    status: Vec<SolveStatus>,
    scratch: Vec<f64>,
    scratch_status: Vec<SolveStatus>,
    blocks: Vec<f64>,
    /// The node system at the current point, its scaling and the kept step.
    sys: Option<NodeSystem>,
    scale: Vec<f64>,
    step: Vec<f64>,
    /// Data cost at the current point, and the trial's.
    data: f64,
    trial_data: f64,
    /// Held and regularised pixels at the current point, and the trial's.
    counts: (usize, usize),
    trial_counts: (usize, usize),
    passes: usize,
    cg_iterations: usize,
    /// Every pixel's eq 7 normal equations from the last trial pass, and whether they are the
    /// current point's (its trial was accepted and the gauge did not move it): then the next
    /// linearisation takes them ([`Reuse`]).
    kept: Vec<Option<NormalEquations>>,
    kept_is_current: bool,
}

impl LmPcg<'_> {
    fn prior_cost(&self, lambda: &[f64]) -> f64 {
        self.prior.map_or(0.0, |p| p.cost(lambda))
    }

    /// A pass at `point`; a linearisation (`blocks`) takes the kept normal equations when they
    /// are the current point's, a trial keeps its own.
    fn eval(&mut self, point: &Point, mode: Weights, blocks: bool) -> ShapePass {
        self.passes += 1;
        let mut kept = std::mem::take(&mut self.kept);
        let reuse = match (blocks, self.kept_is_current) {
            (true, true) => Reuse::Take(&kept),
            (true, false) => Reuse::None,
            (false, _) => Reuse::Keep(&mut kept),
        };
        let out = if blocks {
            &mut self.blocks[..]
        } else {
            &mut []
        };
        let pass = self.problem.pass_reusing(
            &point.set,
            &point.calib,
            &point.lambda,
            mode,
            &self.weights,
            &mut self.scratch,
            &mut self.scratch_status,
            out,
            reuse,
        );
        self.kept = kept;
        self.kept_is_current = false;
        pass
    }
}

impl LeastSquares for LmPcg<'_> {
    fn linearize(&mut self, _: &Control) -> f64 {
        let current = self.current.clone();
        let pass = self.eval(&current, Weights::Projected { jacobian: true }, true);
        std::mem::swap(&mut self.weights, &mut self.scratch);
        std::mem::swap(&mut self.status, &mut self.scratch_status);
        if pass.invalid > 0 {
            return f64::NAN;
        }
        let k = self.problem.globals(&current.set);
        let mut sys = self.problem.assemble(k, &pass, &self.blocks);
        if let Some(p) = self.prior {
            sys.add_node_prior(p.weight, &current.lambda, &p.anchor);
        }
        let diag = sys.diagonal();
        let nn = sys.nodes();
        let max_l = diag[..nn].iter().copied().fold(0.0f64, f64::max);
        let max_g = diag[nn..].iter().copied().fold(0.0f64, f64::max);
        self.scale = diag
            .iter()
            .enumerate()
            .map(|(j, &d)| {
                let top = if j < nn { max_l } else { max_g };
                d.max(DIAGONAL_FLOOR * top).max(1e-300)
            })
            .collect();
        self.sys = Some(sys);
        self.data = pass.cost;
        self.counts = (pass.held_pixels, pass.regularised_pixels);
        pass.cost + pass.penalty + self.prior_cost(&current.lambda)
    }

    fn solve(&mut self, mu: f64, control: &Control) -> Option<f64> {
        let sys = self.sys.as_ref()?;
        let damp: Vec<f64> = self.scale.iter().map(|d| mu * d).collect();
        let b: Vec<f64> = sys.g.iter().map(|v| -v).collect();
        let solved = pcg(sys, &damp, &b, &self.pcg, control);
        self.cg_iterations += solved.iterations;
        if !solved.x.iter().all(|v| v.is_finite()) {
            return None;
        }
        // Predicted decrease of the undamped model: -(2 gᵀδ + δᵀHδ).
        let mut hx = vec![0.0; sys.dim()];
        sys.apply(&vec![0.0; sys.dim()], &solved.x, &mut hx);
        let g_delta: f64 = sys.g.iter().zip(&solved.x).map(|(a, b)| a * b).sum();
        let d_h_d: f64 = solved.x.iter().zip(&hx).map(|(a, b)| a * b).sum();
        self.step = solved.x;
        let predicted = -(2.0 * g_delta + d_h_d);
        tracing::debug!(
            mu,
            cg = solved.iterations,
            residual = solved.relative_residual,
            predicted,
            "shape LM step"
        );
        Some(predicted)
    }

    fn try_step(&mut self, control: &Control) -> Option<f64> {
        let nn = self.problem.nodes();
        let block = &self.problem.block;
        let c = &self.current;
        let lambda: Vec<f64> = c
            .lambda
            .iter()
            .zip(&self.step[..nn])
            .map(|(l, d)| l + d)
            .collect();
        let x: Vec<f64> = block
            .pack(&c.set, &c.calib)
            .iter()
            .zip(&self.step[nn..])
            .map(|(a, d)| a + d)
            .collect();
        if !(block.in_domain(&c.set, &x) && lambda.iter().all(|&l| l.is_finite() && l > 0.0)) {
            return None;
        }
        let (set, calib) = block.unpack(&c.set, &c.calib, &x);
        let trial = Point { set, calib, lambda };
        let r = self.eval(&trial, Weights::Projected { jacobian: false }, false);
        if r.invalid > 0 || control.is_cancelled() {
            return None;
        }
        let total = r.cost + r.penalty + self.prior_cost(&trial.lambda);
        tracing::debug!(cost = r.cost, total, "shape LM trial");
        self.trial = Some(trial);
        self.trial_data = r.cost;
        self.trial_counts = (r.held_pixels, r.regularised_pixels);
        Some(total)
    }

    fn accept(&mut self) {
        if let Some(mut t) = self.trial.take() {
            // With a range prior the range data fixes the scale; without one the mean
            // distance is held (see `fit::gauge::scene_scale`).
            if self.prior.is_none() {
                gauge::scene_scale(
                    self.problem.centre(),
                    self.mean0,
                    &mut t.lambda,
                    &mut t.calib,
                );
            }
            // Without the gauge's move the trial's normal equations are the new point's.
            self.kept_is_current = self.prior.is_some();
            self.current = t;
            // The trial's pass left its weights and statuses in the scratch buffers.
            std::mem::swap(&mut self.weights, &mut self.scratch);
            std::mem::swap(&mut self.status, &mut self.scratch_status);
            self.data = self.trial_data;
            self.counts = self.trial_counts;
            self.sys = None;
        }
    }

    fn data_cost(&self) -> f64 {
        self.data
    }

    fn snapshot(&self) -> Snapshot {
        let pixels = self.problem.node_pixels();
        Snapshot {
            set: Some(self.current.set.clone()),
            calibration: Some(self.current.calib),
            distances: Some(
                pixels
                    .iter()
                    .copied()
                    .zip(self.current.lambda.iter().copied())
                    .collect(),
            ),
        }
    }
}

/// The checks every shape minimiser makes of its start: options, bases, observations, the
/// calibration, one finite positive distance per node, and at most [`MAX_K`] globals.
pub(crate) fn check_shape_start(
    problem: &ShapeProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    lambda0: &[f64],
    options: &Options,
) -> Result<(), FitError> {
    check_start(options, initial, problem.obs().len())?;
    calib0.validate().map_err(|why| FitError::Options {
        field: "calibration".into(),
        why,
    })?;
    if lambda0.len() != problem.nodes() || lambda0.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
        return Err(FitError::Data(
            "initial distances: one finite positive value per node".into(),
        ));
    }
    let k = problem.globals(initial);
    if k > MAX_K {
        return Err(FitError::Options {
            field: "bases".into(),
            why: format!("{k} global parameters exceed {MAX_K}"),
        });
    }
    Ok(())
}

/// Solve the shape problem from `initial` bases, calibration `calib0` and node distances
/// `lambda0` (their mean fixes the scale gauge), as one stage of `rec`.
#[allow(clippy::too_many_arguments)]
pub fn solve_shape(
    problem: &ShapeProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    lambda0: &[f64],
    range_prior: Option<&RangePrior>,
    options: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(ShapeSolution, Outcome), FitError> {
    // The colour gauge, held during the solve (see `fit::gauge`).
    let initial = &initial.anchored();
    check_shape_start(problem, initial, calib0, lambda0, options)?;
    let obs = problem.obs();
    let nn = problem.nodes();
    let k = problem.globals(initial);
    rec.begin_stage(obs.residuals());
    let (np, n) = (obs.pixel_count(), initial.len());
    let stride = ShapeProblem::stride(Weights::Projected { jacobian: true }, n, k);
    let mut m = LmPcg {
        problem,
        prior: range_prior,
        pcg: PcgSettings {
            tolerance: 1e-3,
            max_iterations: 400,
            ..PcgSettings::default()
        },
        mean0: lambda0.iter().sum::<f64>() / nn as f64,
        current: Point {
            set: initial.clone(),
            calib: *calib0,
            lambda: lambda0.to_vec(),
        },
        trial: None,
        weights: vec![0.0; np * n],
        status: vec![SolveStatus::default(); np],
        scratch: vec![0.0; np * n],
        scratch_status: vec![SolveStatus::default(); np],
        blocks: vec![0.0; np * stride],
        sys: None,
        scale: Vec::new(),
        step: Vec::new(),
        data: f64::NAN,
        trial_data: f64::NAN,
        counts: (0, 0),
        trial_counts: (0, 0),
        passes: 0,
        cg_iterations: 0,
        kept: vec![None; np],
        kept_is_current: false,
    };
    let r = minimize(&mut m, &options.lm(), control, &mut |c, it, m| {
        rec.record_point(c, it, || m.snapshot())
    });
    // `weights`, `status`, `data` and `counts` always belong to the current point: no final
    // pass is needed.
    rec.count_passes(m.passes);
    let (held_pixels, regularised_pixels) = m.counts;
    // `accept` drops the system, so one left over was made at the current point.
    let final_normal = m.sys.take().map(|sys| GlobalsNormal {
        jtj: sys.hgg,
        cost: m.data,
    });
    let Point {
        mut set,
        calib,
        lambda,
    } = m.current;
    let mut weights = m.weights;
    let energy = problem.basis_energy(&set, &calib, &lambda);
    gauge::colour(&mut set, &mut weights, &energy);
    let outcome = Outcome {
        termination: r.termination,
        message: r.message,
        cost: m.data,
        parameters: k + n * np + nn,
        residuals: obs.residuals(),
        held_pixels,
        regularised_pixels,
    };
    let solution = ShapeSolution {
        solution: Solution {
            set,
            weights,
            status: m.status,
        },
        calibration: calib,
        lambda,
        cg_iterations: m.cg_iterations,
        damping: r.damping,
        final_normal,
    };
    Ok((solution, outcome))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};
    use crate::fit::minimize::{Silent, Summary};
    use crate::fit::options::Method;
    use crate::fit::problem::interior;

    fn scene() -> crate::fit::fixture::Synthetic {
        sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        })
    }

    /// Both solvers of the joint problem from the same perturbed start (bumpy distances, moved
    /// lights, rho off; 18 frames only): LM + PCG gets near the noise floor (RMS within 3% of the
    /// RMS at the truth: measured 1.739 against 1.803 in 6 iterations); BDCG never increases E and
    /// makes progress, but in 20 iterations still ends far above LM's 6 (the paper's solver is the
    /// slow baseline; measured 2.138 -> 1.973 in 6).
    #[test]
    fn lm_reaches_the_noise_floor_and_bdcg_descends() {
        let s = scene();
        let obs = interior(&s.observations);
        let problem = ShapeProblem::new(&obs, &s.maps, &Calibration::IDENTITY).expect("problem");
        let truth_lambda = problem.lambda_from(&s.maps).expect("range");
        let mut lambda = truth_lambda.clone();
        for (i, l) in lambda.iter_mut().enumerate() {
            *l += 0.1 * ((i as f64) * 0.7).sin();
        }
        let mut set = s.truth.clone();
        set.bases[3].rho = -30.0;
        let mut calib = Calibration::IDENTITY;
        calib.t = [4.0, -3.0, 2.0];
        let (np, n) = (obs.pixel_count(), set.len());
        let at_truth = {
            let mut w = vec![0.0; np * n];
            let mut st = vec![SolveStatus::default(); np];
            let r = problem.pass(
                &s.truth,
                &Calibration::IDENTITY,
                &truth_lambda,
                Weights::Projected { jacobian: false },
                &vec![0.0; np * n],
                &mut w,
                &mut st,
                &mut [],
            );
            (r.cost / obs.residuals() as f64).sqrt()
        };
        let control = Control::unlimited();
        let options = Options {
            max_iterations: 100,
            ..Options::default()
        };
        let mut silent = Silent;
        let mut rec = Recorder::new(&mut silent);
        let (_, out) = solve_shape(
            &problem, &set, &calib, &lambda, None, &options, &mut rec, &control,
        )
        .expect("lm");
        let lm = Summary::assemble(Method::LmPcg, out, &rec);
        println!(
            "lm {:?} {} iterations, rms {} (truth {at_truth})",
            lm.termination, lm.iterations, lm.rms
        );
        assert!(
            lm.rms <= 1.03 * at_truth,
            "lm {} vs truth {at_truth}",
            lm.rms
        );
        let mut silent = Silent;
        let mut rec = Recorder::new(&mut silent);
        let (_, out) = super::super::bdcg::solve_bdcg(
            &problem,
            &set,
            &calib,
            &lambda,
            None,
            &Options {
                max_iterations: 20,
                ..options
            },
            &mut rec,
            &control,
        )
        .expect("bdcg");
        let bd = Summary::assemble(Method::Bdcg, out, &rec);
        assert!(bd.history.windows(2).all(|w| w[1].rms <= w[0].rms));
        assert!(bd.rms < 0.9 * bd.rms_initial, "{:?}", bd.history);
        println!(
            "bdcg {:?} {} iterations, rms {}",
            bd.termination, bd.iterations, bd.rms
        );
        assert!(bd.rms > lm.rms, "bdcg {} lm {}", bd.rms, lm.rms);
    }

    /// The standard errors from the fit's last linearisation (its `H_gg`, saved with the
    /// solution) are the ones a fresh calibration-problem pass at the final point gives: the
    /// same sums, so the report need not pay that pass. Not to the last digit: the fresh pass
    /// runs on the colour-gauged bases, and the held and regularised pixels' eq 7 weights are
    /// not invariant under that gauge (measured 0.45% apart on this 18-frame sphere, 4e-6 on
    /// the paper vase); a wrong layout or point would be off by far more.
    #[test]
    fn the_final_normal_matrix_gives_the_standard_errors_of_a_fresh_pass() {
        let s = scene();
        let obs = interior(&s.observations);
        let problem = ShapeProblem::new(&obs, &s.maps, &Calibration::IDENTITY).expect("problem");
        let mut lambda = problem.lambda_from(&s.maps).expect("range");
        for (i, l) in lambda.iter_mut().enumerate() {
            *l += 0.05 * ((i as f64) * 0.7).sin();
        }
        let mut calib = Calibration::IDENTITY;
        calib.t = [2.0, -1.0, 1.0];
        let options = Options {
            function_tolerance: 1e-9,
            ..Options::default()
        };
        let mut silent = Silent;
        let mut rec = Recorder::new(&mut silent);
        let (ss, _) = solve_shape(
            &problem,
            &s.truth,
            &calib,
            &lambda,
            None,
            &options,
            &mut rec,
            &Control::unlimited(),
        )
        .expect("lm");
        let normal = ss
            .final_normal
            .as_ref()
            .expect("ended on a predicted decrease");
        let at = problem
            .observations_at(&ss.lambda, &ss.calibration)
            .expect("normals");
        let cp = crate::fit::problem::CalibrationProblem::new(&at, &ss.calibration)
            .expect("calibration problem");
        let sol = &ss.solution;
        let fresh = cp
            .standard_errors(&sol.set, &ss.calibration, &sol.weights)
            .expect("determined");
        let reused = cp
            .standard_errors_from(&sol.set, &ss.calibration, normal)
            .expect("determined");
        let close = |a: f64, b: f64| (a - b).abs() <= 0.01 * a.abs().max(b.abs());
        assert!(close(fresh.sigma, reused.sigma), "{fresh:?} vs {reused:?}");
        for (a, b) in fresh.light_se_mm.iter().zip(&reused.light_se_mm) {
            assert!(close(*a, *b), "{fresh:?} vs {reused:?}");
        }
        for (a, b) in fresh.t_se_mm.iter().zip(&reused.t_se_mm) {
            assert!(close(*a, *b), "{fresh:?} vs {reused:?}");
        }
    }
}
