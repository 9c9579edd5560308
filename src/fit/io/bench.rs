//! The reflectance-fit benchmark (`btfrig fit-bench`): on one loaded session, the time of one
//! model-evaluation pass over all observations, then both solvers from the same start in one
//! run (`repeat` times, alternating, medians reported: the machine is shared), each's time to
//! reach 1% above its own final RMS, and the time of each to common targets (1% and 0.1% above
//! the worse of the two finals) with the ratios alternation / varpro.

use std::path::Path;
use std::time::Instant;

use serde::Serialize;

use super::load::load_session;
use crate::fit::linear::SolveStatus;
use crate::fit::minimize::{solve_reflectance, Control, Recorder, Silent, Summary};
use crate::fit::options::{Options, SolverKind};
use crate::fit::problem::{BasisSet, Mode, ReflectanceProblem, ShadingTable};
use crate::fit::FitError;

/// One solver's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolverBench {
    /// `varpro` or `alternation`.
    pub solver: &'static str,
    /// Final RMS.
    pub rms: f64,
    /// Total solve time.
    pub seconds: f64,
    /// Outer iterations.
    pub iterations: usize,
    /// Passes over all observations.
    pub passes: usize,
    /// `seconds` in units of one evaluation pass (`eval_pass_seconds`): the same on any machine.
    pub seconds_in_passes: f64,
    /// Seconds until the RMS is within 1% of its own final value.
    pub seconds_to_1pct: f64,
    /// `seconds_to_1pct` in evaluation passes.
    pub to_1pct_in_passes: f64,
    /// Seconds until the RMS reaches the common target (NaN if never).
    pub seconds_to_target: f64,
    /// Seconds until the RMS reaches the tight common target (NaN if never).
    pub seconds_to_tight_target: f64,
    /// Each run's seconds to the common target (the medians above are over these).
    pub runs_to_target: Vec<f64>,
}

/// The benchmark's result.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// The session.
    pub session: String,
    /// Rayon threads.
    pub threads: usize,
    /// Frames, pixels, observations.
    pub frames: usize,
    /// Pixels kept.
    pub pixels: usize,
    /// Observations kept.
    pub observations: usize,
    /// Loading the session (decode and check every frame).
    pub load_seconds: f64,
    /// Precomputing the shading of every observation (once per fit).
    pub shading_seconds: f64,
    /// One pass evaluating the model (cost with fixed weights) over all observations; median of 5.
    pub eval_pass_seconds: f64,
    /// One variable-projection pass (eq 7 per pixel, cost, reduced JᵀJ); median of 5.
    pub varpro_pass_seconds: f64,
    /// Per solver.
    pub solvers: Vec<SolverBench>,
    /// The common target: 1.01 times the larger final RMS.
    pub target_rms: f64,
    /// Alternation's time to the target divided by variable projection's.
    pub speedup_varpro_vs_alternation: f64,
    /// The tight target: 1.001 times the larger final RMS.
    pub tight_target_rms: f64,
    /// The same ratio at the tight target.
    pub speedup_at_tight_target: f64,
}

fn first_at(summary: &Summary, rms: f64) -> f64 {
    summary
        .history
        .iter()
        .find(|r| r.rms <= rms)
        .map_or(f64::NAN, |r| r.seconds)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn median_time(mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..5)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[2]
}

/// Run the benchmark on `session` (both solvers with `max_iterations` each).
pub fn bench_session(
    session: &Path,
    max_iterations: usize,
    repeat: usize,
) -> Result<BenchReport, FitError> {
    let start = Instant::now();
    let loaded = load_session(session, &|| {})?;
    let load_seconds = start.elapsed().as_secs_f64();
    let obs = &loaded.observations;
    let t = Instant::now();
    let shading = ShadingTable::new(obs);
    let shading_seconds = t.elapsed().as_secs_f64();
    let problem = ReflectanceProblem {
        obs,
        shading: &shading,
    };
    let set = BasisSet::generic(1);
    let np = obs.pixel_count();
    let n = set.len();
    let w_in = vec![50.0; np * n];
    let mut w_out = vec![0.0; np * n];
    let mut status = vec![SolveStatus::default(); np];
    let eval_pass_seconds = median_time(|| {
        problem.pass(&set, Mode::CostFixed, &w_in, &mut w_out, &mut status);
    });
    let varpro_pass_seconds = median_time(|| {
        problem.pass(&set, Mode::Projected, &w_in, &mut w_out, &mut status);
    });
    let kinds = [SolverKind::VarPro, SolverKind::Alternation];
    let mut runs: [Vec<Summary>; 2] = [Vec::new(), Vec::new()];
    for _ in 0..repeat.max(1) {
        for (k, &solver) in kinds.iter().enumerate() {
            let options = Options {
                solver,
                max_iterations,
                ..Options::default()
            };
            let mut silent = Silent;
            let mut rec = Recorder::new(&mut silent);
            let (_, outcome) =
                solve_reflectance(&problem, &set, &options, &mut rec, &Control::unlimited())?;
            let summary = Summary::assemble(solver.method(), outcome, &rec);
            runs[k].push(summary);
        }
    }
    // The solvers are deterministic: every run has the same history up to timing.
    let worst = runs.iter().map(|r| r[0].rms).fold(0.0, f64::max);
    let (target_rms, tight_target_rms) = (1.01 * worst, 1.001 * worst);
    let solvers: Vec<SolverBench> = runs
        .iter()
        .map(|r| {
            let s = &r[0];
            let at = |rms: f64| median(r.iter().map(|s| first_at(s, rms)).collect());
            let seconds = median(r.iter().map(|s| s.wall_seconds).collect());
            let to_1pct = at(1.01 * s.rms);
            SolverBench {
                solver: s.method.name(),
                rms: s.rms,
                seconds,
                seconds_in_passes: seconds / eval_pass_seconds,
                iterations: s.iterations,
                passes: s.passes,
                seconds_to_1pct: to_1pct,
                to_1pct_in_passes: to_1pct / eval_pass_seconds,
                seconds_to_target: at(target_rms),
                seconds_to_tight_target: at(tight_target_rms),
                runs_to_target: r.iter().map(|s| first_at(s, target_rms)).collect(),
            }
        })
        .collect();
    Ok(BenchReport {
        session: session.display().to_string(),
        threads: rayon::current_num_threads(),
        frames: obs.frames.len(),
        pixels: np,
        observations: obs.len(),
        load_seconds,
        shading_seconds,
        eval_pass_seconds,
        varpro_pass_seconds,
        speedup_varpro_vs_alternation: solvers[1].seconds_to_target / solvers[0].seconds_to_target,
        speedup_at_tight_target: solvers[1].seconds_to_tight_target
            / solvers[0].seconds_to_tight_target,
        tight_target_rms,
        solvers,
        target_rms,
    })
}
