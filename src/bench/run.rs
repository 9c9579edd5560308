//! The three solvers on one synthetic scene, each from the same loaded session and with its
//! own clock: ours (`fit --estimate full`: the reflectance start, then LM + PCG on shape,
//! calibration and reflectance in selection rounds), the paper's BDCG on the same joint
//! problem from the same reflectance start, and the paper's alternation (reflectance only:
//! shape and lights stay as the start has them). The slow two run under a time limit.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::curve::{CurvePoint, TruthCurve};
use super::grid::{SceneSpec, TimeLimit};
use super::BenchError;
use crate::fit::io::bench_joint::{seconds_to, JointStart};
use crate::fit::io::load::{load_session, Loaded};
use crate::fit::io::truth::read_truth;
use crate::fit::minimize::{Control, Recorder, Silent, Summary, Termination};
use crate::fit::options::{Estimate, FitOptions, Method, Options, SolverKind};
use crate::fit::problem::interior;
use crate::fit::strategy::{self, Anchor, Input, START_TOLERANCE};
use crate::fit::FitError;
use crate::synth::Scene;

/// The solvers, in the order of the table and the plots' legends.
pub const SOLVERS: [Solver; 3] = [Solver::Ours, Solver::Bdcg, Solver::Alternation];

/// A solver of the bench.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Solver {
    /// `fit --estimate full`: variable projection, then LM + PCG in selection rounds.
    Ours,
    /// The paper's block-diagonal preconditioned nonlinear CG on the joint problem.
    Bdcg,
    /// The paper's alternation on the reflectance alone.
    Alternation,
}

impl Solver {
    /// Its name in bench.json and the table.
    pub fn name(self) -> &'static str {
        match self {
            Solver::Ours => "ours",
            Solver::Bdcg => "bdcg",
            Solver::Alternation => "alternation",
        }
    }

    /// What it is, for legends.
    pub fn label(self) -> &'static str {
        match self {
            Solver::Ours => "ours (VarPro + LM-PCG, full fit)",
            Solver::Bdcg => "paper's BDCG (all parameters)",
            Solver::Alternation => "paper's alternation (reflectance only)",
        }
    }
}

/// One scene as made and loaded.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneReport {
    /// The spec's name.
    pub name: String,
    /// Object (mask) pixels of the render.
    pub object_pixels: usize,
    /// Pixels of the joint problem (interior pixels with a usable observation at the start).
    pub pixels: usize,
    /// Frames of the session.
    pub frames: usize,
    /// Observations of the joint problem at the start.
    pub observations: usize,
    /// Rendering and writing the session (`synth`).
    pub synth_seconds: f64,
    /// Loading it (decode and check every frame).
    pub load_seconds: f64,
    /// The slow solvers' time limit on this scene.
    pub time_limit_seconds: f64,
}

/// One solver on one scene.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// [`Solver::name`].
    pub solver: &'static str,
    /// The method of its last stage, as report.json's `solver` names it.
    pub method: &'static str,
    /// The scene's name.
    pub scene: String,
    /// The scene's pixels and frames (as [`SceneReport`]).
    pub pixels: usize,
    pub frames: usize,
    /// Observations of its final objective.
    pub observations: usize,
    /// Free parameters of its final problem.
    pub parameters: usize,
    /// Wall time of the solve (loading excluded).
    pub wall_seconds: f64,
    /// Evaluation passes over the observations.
    pub passes: usize,
    /// Iterations.
    pub iterations: usize,
    /// RMS at the start and at the end (8-bit units).
    pub rms_initial: f64,
    pub rms: f64,
    /// Seconds until the RMS is within 1% of its own final RMS.
    pub seconds_to_1pct: f64,
    /// Median normal error of the final iterate against the truth (degrees).
    pub normal_error_deg_median: f64,
    /// Worst light position error of the final iterate (mm).
    pub light_error_mm_max: f64,
    /// Why it stopped (`TimeLimit`: cut by the bench's limit).
    pub termination: Termination,
    /// The cause in words.
    pub message: String,
    /// The time limit it ran under (`None`: ours, never limited).
    pub time_limit_seconds: Option<f64>,
    /// Per recorded iteration.
    pub curve: Vec<CurvePoint>,
}

impl RunReport {
    fn of(
        solver: Solver,
        scene: &SceneReport,
        summary: &Summary,
        mut curve: Vec<CurvePoint>,
        limit: Option<f64>,
    ) -> RunReport {
        super::curve::spread_passes(&mut curve, summary.passes);
        let last = curve.last();
        RunReport {
            solver: solver.name(),
            method: summary.method.name(),
            scene: scene.name.clone(),
            pixels: scene.pixels,
            frames: scene.frames,
            observations: summary.residuals / 3,
            parameters: summary.parameters,
            wall_seconds: summary.wall_seconds,
            passes: summary.passes,
            iterations: summary.iterations,
            rms_initial: summary.rms_initial,
            rms: summary.rms,
            seconds_to_1pct: seconds_to(&summary.history, 1.01 * summary.rms),
            normal_error_deg_median: last.map_or(f64::NAN, |p| p.normal_error_deg),
            light_error_mm_max: last.map_or(f64::NAN, |p| p.light_error_mm),
            termination: summary.termination,
            message: summary.message.clone(),
            time_limit_seconds: limit,
            curve,
        }
    }
}

/// Make `spec`'s session in `dir` (which must not exist or be empty), run every solver on it
/// and report; `progress` hears what is running.
pub fn run_scene(
    spec: &SceneSpec,
    dir: &Path,
    limit: &TimeLimit,
    progress: &dyn Fn(&str),
) -> Result<(SceneReport, Vec<RunReport>), BenchError> {
    let config = spec.config()?;
    progress(&format!("{}: rendering the session", spec.name));
    let made = crate::synth::write_session(&Scene::from_config(&config), &config, dir)?;
    let t = Instant::now();
    let loaded = load_session(dir, &|| {})?;
    let load_seconds = t.elapsed().as_secs_f64();
    let joint = JointStart::new(&loaded);
    let rel = loaded.manifest.truth.as_deref().ok_or_else(|| {
        FitError::Data(format!(
            "{}: the session has no ground truth",
            dir.display()
        ))
    })?;
    let obs = &loaded.observations;
    let truth = read_truth(dir, rel, obs.width, obs.height)?;
    let scorer = TruthCurve::new(&loaded, truth, &interior(obs), &joint.start)?;
    let mut scene = SceneReport {
        name: spec.name.clone(),
        object_pixels: made.object_pixels,
        pixels: joint.observations.pixel_count(),
        frames: obs.frames.len(),
        observations: joint.observations.len(),
        synth_seconds: made.wall_seconds,
        load_seconds,
        time_limit_seconds: f64::NAN,
    };

    progress(&format!("{}: ours (the full fit)", spec.name));
    let (summary, curve) = ours(&loaded, &scorer)?;
    let seconds = limit.seconds(summary.wall_seconds);
    scene.time_limit_seconds = seconds;
    let mut runs = vec![RunReport::of(Solver::Ours, &scene, &summary, curve, None)];
    let limit = Duration::from_secs_f64(seconds);
    progress(&format!("{}: BDCG (at most {seconds:.0} s)", spec.name));
    let (summary, curve) = bdcg(&joint, limit, &scorer)?;
    runs.push(RunReport::of(
        Solver::Bdcg,
        &scene,
        &summary,
        curve,
        Some(seconds),
    ));
    progress(&format!(
        "{}: alternation (at most {seconds:.0} s)",
        spec.name
    ));
    let (summary, curve) = alternation(&joint, limit, &scorer)?;
    runs.push(RunReport::of(
        Solver::Alternation,
        &scene,
        &summary,
        curve,
        Some(seconds),
    ));
    Ok((scene, runs))
}

/// `fit --estimate full` with its defaults, as `fit_session` runs it (no images, no report).
fn ours(loaded: &Loaded, scorer: &TruthCurve) -> Result<(Summary, Vec<CurvePoint>), BenchError> {
    let input = Input {
        observations: &loaded.observations,
        maps: &loaded.maps,
        in_force: loaded.manifest.calibration,
        anchor: Anchor::Range,
        warm: None,
    };
    let options = FitOptions {
        estimate: Estimate::Full,
        images: false,
        ..FitOptions::default()
    };
    let mut silent = Silent;
    let mut rec = Recorder::keeping_iterates(&mut silent);
    let fitted = strategy::fit(&input, &options, &mut rec, &Control::unlimited())?;
    let curve = scorer.curve(&fitted.summary.history, rec.snapshots());
    Ok((fitted.summary, curve))
}

/// The reflectance start as the full fit makes it (variable projection to
/// [`START_TOLERANCE`]), then BDCG until `limit` (counted from the start of the whole run).
fn bdcg(
    joint: &JointStart,
    limit: Duration,
    scorer: &TruthCurve,
) -> Result<(Summary, Vec<CurvePoint>), BenchError> {
    let options = Options::default();
    let start = Options {
        solver: SolverKind::VarPro,
        function_tolerance: START_TOLERANCE,
        ..options.clone()
    };
    let mut silent = Silent;
    let mut rec = Recorder::keeping_iterates(&mut silent);
    let control = Control::unlimited().with_time_limit(Some(limit));
    let (refl, mut outcome) = joint.reflectance(&start, &mut rec, &control)?;
    let mut method = Method::Varpro;
    let left = limit.saturating_sub(Duration::from_secs_f64(rec.seconds()));
    if outcome.termination == Termination::Converged && !left.is_zero() {
        let problem = joint.problem()?;
        outcome = problem
            .bdcg(&refl.set, &joint.in_force, &options, left, &mut rec)?
            .1;
        method = Method::Bdcg;
    }
    let summary = Summary::assemble(method, outcome, &rec);
    let curve = scorer.curve(&summary.history, rec.snapshots());
    Ok((summary, curve))
}

/// The paper's alternation on the reflectance, shape and lights as the start has them.
fn alternation(
    joint: &JointStart,
    limit: Duration,
    scorer: &TruthCurve,
) -> Result<(Summary, Vec<CurvePoint>), BenchError> {
    let options = Options {
        solver: SolverKind::Alternation,
        ..Options::default()
    };
    let mut silent = Silent;
    let mut rec = Recorder::keeping_iterates(&mut silent);
    let control = Control::unlimited().with_time_limit(Some(limit));
    let (_, outcome) = joint.reflectance(&options, &mut rec, &control)?;
    let summary = Summary::assemble(Method::Alternation, outcome, &rec);
    let curve = scorer.curve(&summary.history, rec.snapshots());
    Ok((summary, curve))
}
