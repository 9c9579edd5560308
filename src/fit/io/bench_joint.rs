//! The joint-fit benchmark (`btfrig fit-bench --joint`): on one session, the reflectance fit as
//! set-up (untimed here, the start `fit` uses), then from that same start, in one run, the
//! shape-free joint problem by LM + PCG ([`super::shape_lm`]) and by the paper's BDCG
//! ([`super::bdcg`]) on the same observations and objective. Reported: each's time to 1% above
//! the LM's final RMS, the ratio, and, where BDCG does not get there within
//! [`BDCG_TIME_FACTOR`] times the LM's time, the RMS it reached; peak memory of the process.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::load::{load_session, Loaded};
use crate::fit::linear::SolveStatus;
use crate::fit::minimize::bdcg::solve_bdcg;
use crate::fit::minimize::{
    solve_reflectance, solve_shape, Control, IterationRecord, Outcome, Recorder, ShapeSolution,
    Silent, Solution, Summary,
};
use crate::fit::observations::{retain_usable, smoothed, with_geometry, Observations, ShapeMaps};
use crate::fit::options::{Method, Options, SolverKind};
use crate::fit::problem::{
    interior, BasisSet, RangePrior, ReflectanceProblem, ShadingTable, ShapeProblem, Weights,
};
use crate::fit::strategy::{IMAGE_SIGMA, RANGE_SIGMA_MM, SMOOTHING_PASSES};
use crate::fit::FitError;
use crate::geometry::Calibration;

/// BDCG runs at most this many times the LM's time to its target.
pub const BDCG_TIME_FACTOR: f64 = 20.0;

/// One solver's run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointSolverBench {
    /// `lm-pcg` or `bdcg`.
    pub solver: &'static str,
    /// RMS at the start and at the end.
    pub rms_initial: f64,
    pub rms: f64,
    /// Wall time of the run.
    pub seconds: f64,
    /// Iterations.
    pub iterations: usize,
    /// Passes over the data (value and Jacobian passes alike).
    pub passes: usize,
    /// `seconds` in units of one value pass of the shape problem (`eval_pass_seconds`).
    pub seconds_in_passes: f64,
    /// Seconds until the RMS is within 1% above the LM's final RMS (NaN: never).
    pub seconds_to_target: f64,
    /// `seconds_to_target` in value passes.
    pub to_target_in_passes: f64,
    /// (iteration, seconds, RMS).
    pub history: Vec<IterationRecord>,
}

/// The benchmark's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct JointBenchReport {
    /// The session.
    pub session: String,
    /// Rayon threads.
    pub threads: usize,
    /// Fitted pixels, distance nodes, observations, residuals, parameters.
    pub pixels: usize,
    pub nodes: usize,
    pub observations: usize,
    pub residuals: usize,
    pub parameters: usize,
    /// Load and reflectance fit (the common start).
    pub setup_seconds: f64,
    /// One value pass of the shape problem (eq 7 per pixel and the cost, no Jacobian) at the
    /// start; the fastest of 3. The unit of the `*_in_passes` figures.
    pub eval_pass_seconds: f64,
    /// The target: 1% above the LM's final RMS.
    pub target_rms: f64,
    /// The two runs.
    pub lm: JointSolverBench,
    pub bdcg: JointSolverBench,
    /// `bdcg.seconds_to_target / lm.seconds_to_target` (NaN if BDCG did not reach it).
    pub speedup: f64,
    /// CG iterations over all LM steps.
    pub lm_cg_iterations: usize,
    /// Peak resident memory of the process (MB; /proc/self/status VmHWM).
    pub peak_memory_mb: f64,
}

/// Seconds of the first record at or below `target` RMS (NaN: never).
pub fn seconds_to(history: &[IterationRecord], target: f64) -> f64 {
    history
        .iter()
        .find(|r| r.rms <= target)
        .map_or(f64::NAN, |r| r.seconds)
}

/// Peak resident set size of this process in MB (NaN where /proc is unavailable).
pub fn peak_memory_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// What both joint solvers start from, as `fit --estimate full` makes it: the interior pixels
/// with the range map smoothed inside the mask ([`SMOOTHING_PASSES`]) and the observations
/// still usable under it, the lights as commanded. `btfrig bench` starts every solver here.
pub struct JointStart {
    /// The observations of the start.
    pub observations: Observations,
    /// The smoothed range map (the start shape).
    pub start: ShapeMaps,
    /// Mask and range map as recorded (the range prior's measurement).
    pub recorded: ShapeMaps,
    /// The calibration in force (the lights as commanded).
    pub in_force: Calibration,
}

/// The shape problem of a [`JointStart`] with its start distances and range prior.
pub struct JointProblem<'a> {
    /// The problem.
    pub problem: ShapeProblem<'a>,
    /// The start distances.
    pub lambda0: Vec<f64>,
    /// The range map as a weak measurement.
    pub prior: RangePrior,
}

impl JointStart {
    /// The start of `loaded`.
    pub fn new(loaded: &Loaded) -> JointStart {
        let start = smoothed(&loaded.maps, SMOOTHING_PASSES);
        let observations = retain_usable(&with_geometry(&interior(&loaded.observations), &start)).0;
        JointStart {
            observations,
            start,
            recorded: loaded.maps.clone(),
            in_force: loaded.manifest.calibration,
        }
    }

    /// The reflectance fit (`options.solver`, one specular basis) with the shape and lights of
    /// the start, as one stage of `rec`.
    pub fn reflectance(
        &self,
        options: &Options,
        rec: &mut Recorder<'_>,
        control: &Control,
    ) -> Result<(Solution, Outcome), FitError> {
        let shading = ShadingTable::new(&self.observations);
        let problem = ReflectanceProblem {
            obs: &self.observations,
            shading: &shading,
        };
        solve_reflectance(&problem, &BasisSet::generic(1), options, rec, control)
    }

    /// The shape problem over the start's observations.
    pub fn problem(&self) -> Result<JointProblem<'_>, FitError> {
        let problem = ShapeProblem::new(&self.observations, &self.start, &self.in_force)?;
        let lambda0 = problem.lambda_from(&self.start)?;
        let prior = RangePrior::new(
            problem.lambda_from(&self.recorded)?,
            IMAGE_SIGMA,
            RANGE_SIGMA_MM,
        );
        Ok(JointProblem {
            problem,
            lambda0,
            prior,
        })
    }
}

impl JointProblem<'_> {
    /// The paper's BDCG from `set` and the lights in force, as one stage of `rec`, stopped only
    /// by convergence to zero decrease or by `limit` (from now): a benchmark lets it run.
    pub fn bdcg(
        &self,
        set: &BasisSet,
        in_force: &Calibration,
        options: &Options,
        limit: Duration,
        rec: &mut Recorder<'_>,
    ) -> Result<(ShapeSolution, Outcome), FitError> {
        solve_bdcg(
            &self.problem,
            set,
            in_force,
            &self.lambda0,
            Some(&self.prior),
            &Options {
                max_iterations: usize::MAX,
                function_tolerance: 0.0,
                ..options.clone()
            },
            rec,
            &Control::unlimited().with_time_limit(Some(limit)),
        )
    }
}

/// Run the benchmark on `session` (which needs a range map; synthetic sessions with range
/// noise and calibration error are the point).
pub fn bench_joint(session: &Path, max_iterations: usize) -> Result<JointBenchReport, FitError> {
    let setup = Instant::now();
    let loaded = load_session(session, &|| {})?;
    // The start `fit` uses: interior pixels with the smoothed range map's geometry.
    let joint = JointStart::new(&loaded);
    let in_force = joint.in_force;
    let options = Options {
        max_iterations,
        ..Options::default()
    };
    let unlimited = Control::unlimited();
    let mut silent = Silent;
    let mut rec = Recorder::new(&mut silent);
    let start_options = Options {
        solver: SolverKind::VarPro,
        ..options.clone()
    };
    let (refl, _) = joint.reflectance(&start_options, &mut rec, &unlimited)?;
    let relit = &joint.observations;
    let jp = joint.problem()?;
    let (sp, lambda0, prior) = (&jp.problem, &jp.lambda0, &jp.prior);
    let setup_seconds = setup.elapsed().as_secs_f64();

    let eval_pass_seconds = {
        let (np, n) = (relit.pixel_count(), refl.set.len());
        let anchored = refl.set.anchored();
        let (mut w, mut st) = (vec![0.0; np * n], vec![SolveStatus::default(); np]);
        (0..3)
            .map(|_| {
                let t = Instant::now();
                let value = Weights::Projected { jacobian: false };
                sp.pass(
                    &anchored,
                    &in_force,
                    lambda0,
                    value,
                    &refl.weights,
                    &mut w,
                    &mut st,
                    &mut [],
                );
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };

    let mut silent = Silent;
    let mut rec = Recorder::new(&mut silent);
    let (lm_sol, outcome) = solve_shape(
        sp,
        &refl.set,
        &in_force,
        lambda0,
        Some(prior),
        &options,
        &mut rec,
        &unlimited,
    )?;
    let lm = Summary::assemble(Method::LmPcg, outcome, &rec);
    let target = 1.01 * lm.rms;
    let lm_to_target = seconds_to(&lm.history, target);
    let limit = BDCG_TIME_FACTOR * lm_to_target.max(lm.wall_seconds.min(1.0));
    let mut silent = Silent;
    let mut rec = Recorder::new(&mut silent);
    let (_, outcome) = jp.bdcg(
        &refl.set,
        &in_force,
        &options,
        Duration::from_secs_f64(limit),
        &mut rec,
    )?;
    let bd = Summary::assemble(Method::Bdcg, outcome, &rec);
    let bd_to_target = seconds_to(&bd.history, target);
    let run = |name, s: &Summary| JointSolverBench {
        solver: name,
        rms_initial: s.rms_initial,
        rms: s.rms,
        seconds: s.wall_seconds,
        seconds_in_passes: s.wall_seconds / eval_pass_seconds,
        iterations: s.iterations,
        passes: s.passes,
        seconds_to_target: seconds_to(&s.history, target),
        to_target_in_passes: seconds_to(&s.history, target) / eval_pass_seconds,
        history: s.history.clone(),
    };
    Ok(JointBenchReport {
        session: session.display().to_string(),
        threads: rayon::current_num_threads(),
        pixels: relit.pixel_count(),
        nodes: sp.nodes(),
        observations: relit.len(),
        residuals: relit.residuals(),
        parameters: lm.parameters,
        setup_seconds,
        eval_pass_seconds,
        target_rms: target,
        speedup: bd_to_target / lm_to_target,
        lm: run("lm-pcg", &lm),
        bdcg: run("bdcg", &bd),
        lm_cg_iterations: lm_sol.cg_iterations,
        peak_memory_mb: peak_memory_mb(),
    })
}
