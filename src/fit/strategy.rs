//! What a fit does, stage by stage, for each [`Estimate`]: which observations each stage
//! fits, where it starts, which minimiser runs it, and when the observations are re-selected.
//! One iteration budget (`max_iterations`) and one [`Recorder`] span all stages. Pure: no I/O.
//!
//! - `reflectance`: the reflectance fit (`varpro` or `alternation`) on every loaded
//!   observation, shape and lights as recorded.
//! - `calibration`: the reflectance fit as the start, then `calibration-lm` (shape held), then
//!   once more on the observations still usable under the fitted lights if some are not.
//! - `full`: on the interior pixels ([`interior`]) with the range map smoothed
//!   inside the mask as the start ([`SMOOTHING_PASSES`]) and the observations still usable under
//!   it; the reflectance fit with the lights as commanded (its RMS is the report's
//!   `rms_reflectance_only`, the paper's 18.2 beside its 7.7), then `lm-pcg` on shape,
//!   calibration and reflectance together, in up to [`ROUNDS`] selection rounds: an
//!   observation selected under the noisy range normals may be past the terminator or grazing
//!   under the fitted ones, where the renderer or camera clamped it and the smooth model would
//!   be biased, so each round drops those and fits again. The raw range map enters every round
//!   as a weak measurement ([`RangePrior`], [`RANGE_SIGMA_MM`] against [`IMAGE_SIGMA`]); a
//!   start made from the images (no `range.npy`, `fit::start`) is no measurement and does not.
//!
//! `auto` is chosen among these by [`crate::fit::select`]; here it runs as `full`.
//!
//! The measurements behind each choice are in docs/estimator.md.

use super::censor::{self, Retarget, CENSOR_ROUNDS};
use super::gauge::{intensity_reference, scene_scale};
use super::minimize::lm_pcg::solve_shape;
use super::minimize::reflectance::solve_reflectance;
use super::minimize::{
    solve_calibration, Control, Outcome, Recorder, Solution, Summary, Termination,
};
use super::observations::{retain_usable, smoothed, with_geometry, Observations, ShapeMaps};
use super::options::{Estimate, FitOptions, Method, Options};
use super::problem::{
    interior, BasisSet, CalibrationProblem, GlobalsNormal, RangePrior, ReflectanceProblem,
    ShadingTable, ShapeProblem,
};
use super::reselect::{reselect, Reselection};
use super::robust::{self, Loss};
use super::shadows::{drop_shadowed, ShadowTest};
use super::weight_prior;
use super::FitError;
use crate::geometry::Calibration;
use crate::model::Light;
use serde::Serialize;
use std::sync::Arc;

/// Selection rounds of the shape fit at most (measured at paper size: round 1 drops ~100,000
/// of 6.8 M observations, round 2 ~30,000, round 3 ~1,000).
pub const ROUNDS: usize = 3;
/// Selection rounds of a shape fit with a robust loss at most (each after the first is one
/// IRLS reweighting).
pub const ROBUST_ROUNDS: usize = 5;
/// Selection rounds of the calibration fit at most.
pub const CALIBRATION_ROUNDS: usize = 2;
/// Noise of one image channel the range prior is weighed against (8-bit units).
pub const IMAGE_SIGMA: f64 = 2.0;
/// The range map's error scale for the prior (mm): its smooth component (~1 mm) is what the
/// images must correct, so the prior is weak against them and only ties the weak directions.
pub const RANGE_SIGMA_MM: f64 = 1.0;
/// Passes of [`smoothed`] over the range map before a shape fit starts from it.
pub const SMOOTHING_PASSES: usize = 3;
/// The relative decrease at which the reflectance fit that starts a calibration or shape fit
/// stops (also on the extrapolated decrease): its θ is refined with everything else next, so
/// its tail is wasted work. Under the commanded lights and the raw range normals its steps buy
/// little (the paper vase: 10.95 to 10.48 in five iterations, which the shape fit's first step
/// makes irrelevant), so it mostly stops at its first step (docs/estimator.md, "Loose stages").
pub const START_TOLERANCE: f64 = 3e-2;
/// The relative decrease at which a shape round that is not the last stops (also on the
/// extrapolated decrease): the next round re-selects the observations and fits again from its
/// end, so its tail is wasted work. The last round runs to the fit's own tolerance; a loose
/// round that drops nothing is followed by a tight one on the same observations
/// (docs/estimator.md, "Selection rounds" and "Loose stages").
pub const ROUND_TOLERANCE: f64 = 1e-2;
/// A re-selection that drops less than this share of a round's observations changes the
/// problem too little for another loose round: the next round is the last, run to the fit's
/// tolerance (the paper vase's first re-selection drops 1.7%, its second 0.05%; a third round
/// bought 1e-5 of the RMS for ~20% of the time).
pub const LAST_ROUND_DROP: f64 = 0.05;

/// What a fit starts from: the loaded observations (commanded lights, geometry from the
/// range map), the shape as recorded and the calibration in force.
pub struct Input<'a> {
    /// Every usable unsaturated observation of the session.
    pub observations: &'a Observations,
    /// Mask and range map as recorded.
    pub maps: &'a ShapeMaps,
    /// The calibration in force at capture.
    pub in_force: Calibration,
    /// What fixes the shape's absolute distances.
    pub anchor: Anchor,
    /// `full`: start the shape rounds from an earlier fit of the same session instead of the
    /// smoothed range map and the calibration in force (the model selection's candidate).
    pub warm: Option<&'a WarmStart>,
}

/// Where an earlier fit of the same session ended: `full` starts its shape rounds there. The
/// reflectance fit with the lights as commanded is still made from the recorded shape, so
/// `rms_reflectance_only` and [`AsCommanded`] (the calibration loop's evidence) keep their
/// meaning.
#[derive(Debug, Clone)]
pub struct WarmStart {
    /// Its distances along the rays (the layout of `ShapeMaps::range`).
    pub range: Vec<f32>,
    /// Its calibration.
    pub calibration: Calibration,
    /// Its bases (the same count as the fit's).
    pub bases: BasisSet,
}

/// What `maps.range` is, and so what fixes the scene scale of a shape fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Anchor {
    /// A range finder's measurement: the shape fit keeps it as a weak prior, which also fixes
    /// the scale.
    Range,
    /// A start made from the images themselves (`fit::start`): a guess from the same data, so
    /// no prior ties the shape to it; after every round the scene-scale gauge puts the
    /// nearest fitted point (`fit::start::nearest`) at this distance (mm), the start's rule,
    /// so that the fitted shape and lights keep the scale of the configured object.
    NearestPoint(f64),
}

/// What a shape fit adds to the outputs.
pub struct ShapeFit {
    /// The fitted pixels with the range map's normals (the "before" of figure 9).
    pub before: Observations,
    /// Pixels whose distance was fitted (the last round's nodes).
    pub nodes: Vec<(u32, u32)>,
    /// Mask and range as recorded.
    pub initial: ShapeMaps,
    /// The same with the fitted distances.
    pub fitted: ShapeMaps,
}

/// The reflectance-only fit with the lights as commanded that starts a calibration or shape
/// fit (its RMS is `rms_reflectance_only`): the model a refined calibration must beat on
/// frames held out of the fit.
pub struct AsCommanded {
    /// Its bases, weights (over `pixels`) and eq 7 statuses.
    pub solution: Solution,
    /// Its pixels `(u, v)`, in the order of the solution's weights.
    pub pixels: Vec<(u32, u32)>,
    /// The shape it held: the range map (`calibration`) or its smoothed start (`full`).
    pub maps: ShapeMaps,
}

impl AsCommanded {
    fn of(solution: &Solution, obs: &Observations, maps: &ShapeMaps) -> AsCommanded {
        AsCommanded {
            solution: solution.clone(),
            pixels: obs.pixels.iter().map(|p| (p.u, p.v)).collect(),
            maps: maps.clone(),
        }
    }
}

/// The result of a fit.
pub struct Fitted {
    /// Bases, weights, eq 7 statuses over [`Fitted::observations`].
    pub solution: Solution,
    /// Every stage's records; termination and method of the last.
    pub summary: Summary,
    /// The fitted calibration (the one in force when the fit holds it).
    pub calibration: Calibration,
    /// The parameter groups that were free.
    pub groups: Vec<&'static str>,
    /// `calibration` and `full`: the RMS of the reflectance fit with the lights as commanded.
    pub rms_reflectance_only: Option<f64>,
    /// `calibration` and `full`: the height whose `eta` is held (the intensity gauge).
    pub eta_reference_height: Option<usize>,
    /// The final observations, with the fitted geometry and lights.
    pub observations: Observations,
    /// `full`: the shape's before and after.
    pub shape: Option<ShapeFit>,
    /// `calibration` and `full`: the reflectance-only model with the lights as commanded.
    pub as_commanded: Option<AsCommanded>,
    /// `full`: the globals' normal matrix at the final point over [`Fitted::observations`]
    /// when the last shape round left one (the standard errors are computed from it).
    pub normal: Option<GlobalsNormal>,
    /// `full` with a robust loss: how IRLS ended.
    pub robust: Option<RobustFit>,
    /// A robust fit: the robust objective's RMS (the summary's is then without the IRLS
    /// weights).
    pub rms_weighted: Option<f64>,
    /// Censored samples: how their re-selection ended.
    pub censoring: Option<CensorFit>,
}

/// How the re-targeting of a fit's censored channels ended ([`crate::fit::censor`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CensorFit {
    /// Observations with a censored channel.
    pub censored_observations: usize,
    /// Their censored channels.
    pub censored_channels: usize,
    /// Of those, the ones the final model meets (at or above the bound).
    pub satisfied_channels: usize,
    /// The mean absolute change of their targets at the last re-targeting (8-bit units).
    pub mean_shift: f64,
    /// Re-targetings made (one per round).
    pub retargetings: usize,
    /// Whether the last re-targeting moved the targets by less than [`censor::SETTLED`].
    pub settled: bool,
}

impl CensorFit {
    /// `previous` updated by one re-targeting of `obs`, `None` when nothing is censored.
    fn after(previous: Option<CensorFit>, obs: &Observations, r: Retarget) -> Option<CensorFit> {
        (r.censored > 0).then(|| CensorFit {
            censored_observations: obs.censored.iter().filter(|&&m| m != 0).count(),
            censored_channels: r.censored,
            satisfied_channels: r.satisfied,
            mean_shift: r.mean_shift,
            retargetings: previous.map_or(1, |p| p.retargetings + 1),
            settled: r.settled(),
        })
    }
}

/// How a robust fit's IRLS ended ([`crate::fit::robust`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobustFit {
    /// The loss.
    pub loss: Loss,
    /// The robust scale of the last reweighting (8-bit units per channel).
    pub sigma: f64,
    /// Observations weighted below 1 by it (Cauchy: every one).
    pub downweighted: usize,
    /// Their mean weight.
    pub mean_weight: f64,
    /// Reweightings made (one per selection round after the first).
    pub reweightings: usize,
}

/// The groups a calibration (`shape`: or shape) fit frees over `frames`: the intensities only
/// where a second lamp height has frames (one height's `eta` is the intensity gauge).
fn calibration_groups(frames: &[super::observations::FrameInfo], shape: bool) -> Vec<&'static str> {
    let heights: Vec<usize> = frames.iter().map(|f| f.height).collect();
    let mut groups = vec!["reflection", "weights"];
    if shape {
        groups.push("shape");
    }
    groups.push("light_position");
    if intensity_reference(&heights).is_some_and(|(_, free)| !free.is_empty()) {
        groups.push("light_intensity");
    }
    groups
}

/// Whether a stage's end stops the whole fit (cancel, time limit, budget, failure).
fn stops(outcome: &Outcome) -> bool {
    outcome.termination != Termination::Converged
}

/// Whether a stage was stopped from outside or failed (not merely out of budget).
fn interrupted(outcome: &Outcome) -> bool {
    matches!(
        outcome.termination,
        Termination::Cancelled | Termination::TimeLimit | Termination::NumericalFailure
    )
}

/// The options of the next stage: what is left of the iteration budget (`None`: none left).
fn stage_options(options: &Options, rec: &Recorder<'_>, tolerance: f64) -> Option<Options> {
    let left = options.max_iterations.checked_sub(rec.iterations())?;
    (left > 0).then(|| Options {
        max_iterations: left,
        function_tolerance: tolerance,
        ..options.clone()
    })
}

/// The options of a stage whose tail the next stage redoes (a reflectance start, a loose
/// shape round): at `tolerance`, stopping on the extrapolated decrease too.
fn loose(options: &Options, tolerance: f64) -> Options {
    Options {
        function_tolerance: options.function_tolerance.max(tolerance),
        extrapolated_stop: true,
        ..options.clone()
    }
}

/// The outcome of a stage that could not run because the budget was spent.
fn budget_spent(options: &Options, cost: f64, like: &Outcome) -> Outcome {
    Outcome {
        termination: Termination::NoConvergence,
        message: format!("the iteration budget ({}) ran out", options.max_iterations),
        cost,
        ..like.clone()
    }
}

/// Fit `input` as `options` say (see the module docs).
pub fn fit(
    input: &Input<'_>,
    options: &FitOptions,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<Fitted, FitError> {
    options.validate()?;
    let solver = options.solver_options();
    tracing::debug!(
        ridge_unit = input.observations.ridge_unit(),
        "eq 7's ridge unit"
    );
    let fitted = match options.estimate {
        Estimate::Reflectance => reflectance_only(input, options, &solver, rec, control),
        Estimate::Calibration => calibration(input, options, &solver, rec, control),
        Estimate::Full | Estimate::Auto => full(input, options, &solver, rec, control),
    }?;
    // Censored observations are held out of the first round by an IRLS weight, not a loss.
    Ok(if options.robust == Loss::None {
        fitted
    } else {
        plain(fitted)
    })
}

/// A fit with a robust loss reports the RMS without its IRLS weights over the final
/// observations (still weighted by their noise: fused exposures' residuals are whitened to one
/// reference exposure, where a plain RMS would be dominated by the short exposures' noise),
/// the robust objective's beside it, and hands on observations without the IRLS weights (what
/// the report's comparisons and images evaluate).
fn plain(mut fitted: Fitted) -> Fitted {
    let obs = &mut fitted.observations;
    if !obs.weight.is_empty() {
        let summary = &mut fitted.summary;
        fitted.rms_weighted = Some(summary.rms);
        let e2 = robust::squared_residuals(obs, &fitted.solution);
        let cost: f64 = e2
            .iter()
            .enumerate()
            .map(|(k, v)| v * obs.precision.get(k).map_or(1.0, |&p| f64::from(p)))
            .sum();
        summary.cost = cost;
        summary.rms = (cost / summary.residuals.max(1) as f64).sqrt();
        obs.weight.clear();
    }
    fitted
}

/// `estimate reflectance`: the reflectance fit on every loaded observation, shape and lights
/// as recorded; with censored samples, again from its end until their re-selection settles.
fn reflectance_only(
    input: &Input<'_>,
    options: &FitOptions,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<Fitted, FitError> {
    let mut obs = unshadowed(input.observations, input.maps, options);
    let set = options.basis_set(options.specular_bases);
    let (mut solution, mut outcome) = reflectance_from(&obs, &set, solver, rec, control)?;
    let mut censoring = None;
    loop {
        let targets = censor::settle(&mut obs, &solution);
        censoring = CensorFit::after(censoring, &obs, targets);
        let rounds = censoring.map_or(0, |c| c.retargetings);
        log_retarget(rounds, &outcome, &targets);
        if stops(&outcome) || targets.settled() || rounds >= CENSOR_ROUNDS {
            break;
        }
        let Some(stage) = stage_options(solver, rec, solver.function_tolerance) else {
            outcome = budget_spent(solver, outcome.cost, &outcome);
            break;
        };
        with_prior(&mut obs, &solution.weights, options, &solution, &outcome);
        (solution, outcome) = reflectance_from(&obs, &solution.set, &stage, rec, control)?;
    }
    Ok(Fitted {
        solution,
        summary: Summary::assemble(solver.solver.method(), outcome, rec),
        calibration: input.in_force,
        groups: vec!["reflection", "weights"],
        rms_reflectance_only: None,
        eta_reference_height: None,
        observations: obs,
        shape: None,
        as_commanded: None,
        normal: None,
        robust: None,
        rms_weighted: None,
        censoring,
    })
}

/// Log one re-targeting of the censored channels (none: nothing).
fn log_retarget(round: usize, outcome: &Outcome, targets: &Retarget) {
    if targets.censored > 0 {
        tracing::info!(
            round,
            rms = (outcome.cost / outcome.residuals.max(1) as f64).sqrt(),
            satisfied = targets.satisfied,
            censored = targets.censored,
            shift = targets.mean_shift,
            "censored channels re-targeted"
        );
    }
}

/// Give `obs` the specular weights' prior for the next round (`fit --weight-prior`,
/// [`weight_prior`]), from the round that ended at `solution` with `outcome` (`weights`: its
/// weights on `obs`' pixels, [`weights_on`]): its noise is that round's mean squared residual.
/// Set where the next round's observations are final, so the prior a fit reports is the one its
/// last round solved with (and re-targeted its censored channels with).
fn with_prior(
    obs: &mut Observations,
    weights: &[f64],
    options: &FitOptions,
    solution: &Solution,
    outcome: &Outcome,
) {
    if options.weight_prior == weight_prior::PriorUse::Off {
        return;
    }
    let sigma2 = outcome.cost / outcome.residuals.max(1) as f64;
    let built = weight_prior::build(obs, &solution.set, weights, sigma2);
    if let Some(p) = &built {
        for b in &p.bases {
            tracing::info!(
                basis = b.basis,
                mean = b.mean,
                spread = b.spread,
                binding = b.binding,
                sigma = p.sigma,
                "specular weights' prior"
            );
        }
    }
    obs.weight_prior = built.map(Arc::new);
}

/// `weights` (`n` per pixel of `from`) on the pixels of `to`, by image position: a
/// re-selection may drop a pixel, and the prior must not read the next pixel's weights (a
/// pixel `from` lacks gets NaN, which the prior skips).
fn weights_on(to: &Observations, from: &Observations, weights: &[f64], n: usize) -> Vec<f64> {
    if to.pixels.len() == from.pixels.len() {
        return weights.to_vec();
    }
    let mut out = vec![f64::NAN; to.pixel_count() * n];
    let mut q = 0;
    for (p, px) in to.pixels.iter().enumerate() {
        // Both in row-major order, `to`'s a subset of `from`'s.
        while q < from.pixels.len() && (from.pixels[q].v, from.pixels[q].u) < (px.v, px.u) {
            q += 1;
        }
        if from
            .pixels
            .get(q)
            .is_some_and(|f| (f.u, f.v) == (px.u, px.v))
        {
            out[p * n..(p + 1) * n].copy_from_slice(&weights[q * n..(q + 1) * n]);
        }
    }
    out
}

/// The reflectance fit over `obs` with its lights and geometry, from the generic bases.
fn reflectance(
    obs: &Observations,
    options: &FitOptions,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(Solution, Outcome), FitError> {
    let set = options.basis_set(options.specular_bases);
    reflectance_from(obs, &set, solver, rec, control)
}

/// The reflectance fit over `obs` with its lights and geometry, from `set`.
fn reflectance_from(
    obs: &Observations,
    set: &BasisSet,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(Solution, Outcome), FitError> {
    let shading = ShadingTable::new(obs);
    let problem = ReflectanceProblem {
        obs,
        shading: &shading,
    };
    solve_reflectance(&problem, set, solver, rec, control)
}

/// The reflectance start of a calibration or shape fit (tolerance [`START_TOLERANCE`]).
fn start(
    obs: &Observations,
    options: &FitOptions,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(Solution, Outcome), FitError> {
    reflectance(obs, options, &loose(solver, START_TOLERANCE), rec, control)
}

/// `obs` less its observations in cast shadows of the recorded shape, with `options.shadows`.
fn unshadowed(obs: &Observations, maps: &ShapeMaps, options: &FitOptions) -> Observations {
    if !options.shadows {
        return obs.clone();
    }
    let (lit, shadowed) = drop_shadowed(obs, maps);
    tracing::info!(
        shadowed,
        "observations in cast shadows of the recorded shape dropped"
    );
    lit
}

/// `obs` re-selected both ways ([`reselect`]) under `lights` and its pixels' points; with
/// shadows on, an observation coming back must be lit in `shape`. Logged.
fn reselected(
    obs: &Observations,
    lights: &[Light],
    shape: &ShapeMaps,
    options: &FitOptions,
    round: usize,
) -> (Observations, Reselection) {
    let test = if options.shadows {
        ShadowTest::new(shape)
    } else {
        None
    };
    let (out, re) = reselect(obs, lights, test.as_ref());
    tracing::info!(
        round,
        dropped = re.dropped,
        readmitted = re.readmitted,
        "observations re-selected"
    );
    (out, re)
}

/// Every frame's light as `obs` holds it.
fn lights_of(obs: &Observations) -> Vec<Light> {
    obs.frames.iter().map(|f| f.light).collect()
}

/// `estimate calibration` (see the module docs).
fn calibration(
    input: &Input<'_>,
    options: &FitOptions,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<Fitted, FitError> {
    // The shape is held: one shadow test under the commanded lights is all there is.
    let lit = unshadowed(input.observations, input.maps, options);
    let obs = &lit;
    let in_force = input.in_force;
    let (mut solution, mut outcome) = start(obs, options, solver, rec, control)?;
    let rms_reflectance_only = Some((outcome.cost / outcome.residuals as f64).sqrt());
    let as_commanded = AsCommanded::of(&solution, obs, input.maps);
    let mut method = solver.solver.method();
    let mut calibration = in_force;
    let mut current = obs.clone();
    let reference = intensity_reference(&obs.frames.iter().map(|f| f.height).collect::<Vec<_>>())
        .map(|(r, _)| r);
    let start_stopped = interrupted(&outcome);
    let mut censoring = None;
    let rounds = if obs.censored.is_empty() {
        CALIBRATION_ROUNDS
    } else {
        CENSOR_ROUNDS
    };
    for round in 1..=rounds {
        if start_stopped {
            break;
        }
        let Some(stage) = stage_options(solver, rec, solver.function_tolerance) else {
            outcome = budget_spent(solver, outcome.cost, &outcome);
            break;
        };
        let problem = CalibrationProblem::new(&current, &in_force)?;
        let (fitted, o) =
            solve_calibration(&problem, &solution.set, &calibration, &stage, rec, control)?;
        method = Method::CalibrationLm;
        outcome = o;
        solution = fitted.solution;
        calibration = fitted.calibration;
        let mut relit = problem.relit(&calibration);
        let targets = censor::settle(&mut relit, &solution);
        censoring = CensorFit::after(censoring, &relit, targets);
        log_retarget(round, &outcome, &targets);
        let lights = lights_of(&relit);
        let (mut next, re) = reselected(&relit, &lights, input.maps, options, round);
        if stops(&outcome) || (re.changed() == 0 && targets.settled()) || round == rounds {
            current = relit;
            break;
        }
        // The next problem computes its lights from the commanded ones (and starts at the
        // fitted calibration): its frames are the commanded, its targets the settled ones.
        next.frames.clone_from(&current.frames);
        let weights = weights_on(&next, &relit, &solution.weights, solution.set.len());
        with_prior(&mut next, &weights, options, &solution, &outcome);
        current = next;
    }
    Ok(Fitted {
        solution,
        summary: Summary::assemble(method, outcome, rec),
        calibration,
        groups: calibration_groups(&obs.frames, false),
        rms_reflectance_only,
        eta_reference_height: reference,
        observations: current,
        shape: None,
        as_commanded: Some(as_commanded),
        normal: None,
        robust: None,
        rms_weighted: None,
        censoring,
    })
}

/// `estimate full` (see the module docs).
fn full(
    input: &Input<'_>,
    options: &FitOptions,
    solver: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<Fitted, FitError> {
    let in_force = input.in_force;
    let recorded = input.maps;
    let start_maps = smoothed(recorded, SMOOTHING_PASSES);
    let before = interior(input.observations);
    // The selection was made under the raw range normals (10-20 degrees off); the
    // observations unusable under the smoothed ones (mostly clamped past the terminator)
    // would pull the first round away.
    // One way here: observations come back only under a fitted geometry. The smoothed map is
    // not one, and what it alone admitted took the Mitsuba jar's two-basis fit (GGX and the
    // coat) into another minimum (RMS 4.14 against 2.65, lamps 267 mm off against 111).
    let mut first = retain_usable(&with_geometry(&before, &start_maps)).0;
    if options.shadows {
        let (lit, shadowed) = drop_shadowed(&first, &start_maps);
        tracing::info!(
            shadowed,
            "observations in cast shadows of the start shape dropped"
        );
        first = lit;
    }
    let (mut solution, mut outcome) = start(&first, options, solver, rec, control)?;
    let rms_reflectance_only = Some((outcome.cost / outcome.residuals as f64).sqrt());
    let as_commanded = AsCommanded::of(&solution, &first, &start_maps);
    let mut method = solver.solver.method();
    let mut calibration = in_force;
    let mut current = first;
    let mut lights_of_current = in_force;
    let mut shape = start_maps.clone();
    // A warm start keeps the reflectance start, the result should no shape round run.
    let mut reflectance_start = None;
    if let Some(w) = input.warm.filter(|w| w.bases.len() == solution.set.len()) {
        shape.range.clone_from(&w.range);
        let relit = CalibrationProblem::new(&with_geometry(&before, &shape), &in_force)?
            .relit(&w.calibration);
        let mut warm = reselect(&relit, &lights_of(&relit), None).0;
        if options.shadows {
            warm = drop_shadowed(&warm, &shape).0;
        }
        (calibration, lights_of_current) = (w.calibration, w.calibration);
        let warm_solution = Solution {
            set: w.bases.clone(),
            ..solution.clone()
        };
        reflectance_start = Some((
            std::mem::replace(&mut solution, warm_solution),
            std::mem::replace(&mut current, warm),
        ));
        tracing::info!(
            observations = current.len(),
            "shape rounds start where the chosen candidate ended"
        );
    }
    let mut nodes = Vec::new();
    let mut reference = None;
    let mut fitted_obs = None;
    let mut normal = None;
    let mut robust_fit: Option<RobustFit> = None;
    let mut censoring = None;
    let mut max_rounds = ROUNDS;
    if options.robust != Loss::None {
        max_rounds = max_rounds.max(ROBUST_ROUNDS);
    }
    if !current.censored.is_empty() {
        max_rounds = max_rounds.max(CENSOR_ROUNDS);
    }
    let start_stopped = interrupted(&outcome);
    let tight = solver.function_tolerance;
    let loose_round = loose(solver, ROUND_TOLERANCE);
    let mut round = 0;
    let mut damping: Option<f64> = None;
    // Whether the current round is the last: a round that drops nothing is final only once it
    // has run at the tight tolerance.
    let mut last = ROUNDS == 1;
    loop {
        if start_stopped {
            break;
        }
        round += 1;
        let (stage_solver, tolerance) = if last {
            (solver, tight)
        } else {
            (&loose_round, loose_round.function_tolerance)
        };
        let Some(mut stage) = stage_options(stage_solver, rec, tolerance) else {
            outcome = budget_spent(solver, outcome.cost, &outcome);
            break;
        };
        // A later round's problem is the last one's less a few observations: its damping
        // carries over (restarting at the initial damping cost ~6 over-damped iterations in
        // the last round of the paper vase).
        if let Some(mu) = damping {
            stage.initial_damping = mu.min(solver.initial_damping);
        }
        let sp = ShapeProblem::new(&current, &shape, &lights_of_current)?;
        reference = Some(sp.block.reference());
        let lambda0 = sp.lambda_from(&shape)?;
        let prior = match input.anchor {
            Anchor::Range => Some(RangePrior::new(
                sp.lambda_from(recorded)?,
                IMAGE_SIGMA,
                RANGE_SIGMA_MM,
            )),
            Anchor::NearestPoint(_) => None,
        };
        let (mut ss, o) = solve_shape(
            &sp,
            &solution.set,
            &calibration,
            &lambda0,
            prior.as_ref(),
            &stage,
            rec,
            control,
        )?;
        tracing::info!(
            round,
            iterations = rec.iterations(),
            cg = ss.cg_iterations,
            rms = (o.cost / o.residuals as f64).sqrt(),
            termination = ?o.termination,
            "shape fit"
        );
        method = Method::LmPcg;
        outcome = o;
        // The nearest-point anchor rescales the point below: its normal matrix is not the
        // final point's.
        normal = ss
            .final_normal
            .take()
            .filter(|_| matches!(input.anchor, Anchor::Range));
        damping = Some(ss.damping);
        calibration = ss.calibration;
        let mut lambda = ss.lambda;
        if let Anchor::NearestPoint(nearest) = input.anchor {
            let low = super::start::nearest(&lambda);
            let mean = lambda.iter().sum::<f64>() / lambda.len().max(1) as f64;
            let centre = shape.camera.centre();
            scene_scale(&centre, mean * nearest / low, &mut lambda, &mut calibration);
        }
        let w = shape.camera.width() as usize;
        for (&(u, v), &l) in sp.node_pixels().iter().zip(&lambda) {
            shape.range[v as usize * w + u as usize] = l as f32;
        }
        nodes = sp.node_pixels().to_vec();
        let at = sp.observations_at(&lambda, &calibration).ok_or_else(|| {
            FitError::Data("the fitted shape has a pixel without a normal".into())
        })?;
        solution = ss.solution;
        // Censored channels: re-targeted to this round's end. A last round whose targets
        // moved is run again.
        let mut at = at;
        let targets = censor::settle(&mut at, &solution);
        censoring = CensorFit::after(censoring, &at, targets);
        log_retarget(round, &outcome, &targets);
        if stops(&outcome) || (last && (targets.settled() || round >= max_rounds)) {
            fitted_obs = Some(at);
            break;
        }
        let mut settled = targets.settled();
        // IRLS: the next round weighs each observation by its residual at this round's end.
        if options.robust != Loss::None && !last {
            // Whitened by the noise weights, so the scale is in one reference exposure's units.
            let mut e2 = robust::squared_residuals(&at, &solution);
            for (k, v) in e2.iter_mut().enumerate() {
                *v *= at.precision.get(k).map_or(1.0, |&p| f64::from(p));
            }
            if let Some(rw) = robust::reweight(options.robust, &e2) {
                let change = robust::change(&at.weight, &rw.weights);
                settled &= change < robust::SETTLED;
                tracing::info!(
                    round,
                    sigma = rw.sigma,
                    downweighted = rw.downweighted,
                    change,
                    "robust weights"
                );
                robust_fit = Some(RobustFit {
                    loss: options.robust,
                    sigma: rw.sigma,
                    downweighted: rw.downweighted,
                    mean_weight: rw.mean_weight,
                    reweightings: robust_fit.map_or(1, |r: RobustFit| r.reweightings + 1),
                });
                at.weight = rw.weights;
            }
        }
        let (mut next, re) = reselected(&at, &lights_of(&at), &shape, options, round);
        let mut dropped = re.changed();
        fitted_obs = Some(at);
        // The fitted observations' shadows are re-tested once, on the first fitted shape:
        // later rounds move the shape by hundredths of a millimetre (the paper vase's second
        // test dropped 0.02%), at ~1.3 s a test. Those coming back are tested every round.
        if options.shadows && round == 1 {
            let (lit, shadowed) = drop_shadowed(&next, &shape);
            next = lit;
            dropped += shadowed;
        }
        tracing::info!(
            round,
            dropped,
            "observations changed under the fitted shape"
        );
        if dropped == 0 && tolerance <= tight && settled {
            break;
        }
        // Few dropped: the next round is the last, to the tight tolerance (nothing dropped: the
        // same observations once more); with a robust loss or censored samples, once the
        // weights and the released channels have settled too.
        last = last
            || ((dropped as f64) < LAST_ROUND_DROP * current.len() as f64 && settled)
            || round + 1 >= max_rounds;
        if let Some(fitted) = &fitted_obs {
            let weights = weights_on(&next, fitted, &solution.weights, solution.set.len());
            with_prior(&mut next, &weights, options, &solution, &outcome);
        }
        current = next;
        lights_of_current = calibration;
    }
    let Some(observations) = fitted_obs else {
        // Stopped before a shape round: the reflectance start is the result.
        if let Some((s, o)) = reflectance_start {
            (solution, current, calibration) = (s, o, in_force);
        }
        let groups = vec!["reflection", "weights"];
        return Ok(Fitted {
            solution,
            summary: Summary::assemble(method, outcome, rec),
            calibration,
            groups,
            rms_reflectance_only,
            eta_reference_height: None,
            observations: current,
            shape: None,
            as_commanded: None,
            normal: None,
            robust: None,
            rms_weighted: None,
            censoring: None,
        });
    };
    Ok(Fitted {
        solution,
        summary: Summary::assemble(method, outcome, rec),
        calibration,
        groups: calibration_groups(&observations.frames, true),
        rms_reflectance_only,
        eta_reference_height: reference,
        observations,
        shape: Some(ShapeFit {
            before,
            nodes,
            initial: recorded.clone(),
            fitted: shape,
        }),
        as_commanded: Some(as_commanded),
        normal,
        robust: robust_fit,
        rms_weighted: None,
        censoring,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};

    /// A re-selection that drops a pixel: every other pixel still gets its own weights, the
    /// dropped one's are nowhere, and a pixel the fit lacked gets NaN.
    #[test]
    fn weights_follow_their_pixels_across_a_dropped_pixel() {
        let s = sphere(&SphereSpec::small(3));
        let from = &s.observations;
        let n = 2;
        let weights: Vec<f64> = (0..from.pixel_count() * n).map(|i| i as f64).collect();
        let gone = from.pixel_count() / 2;
        let (to, _) = from.filtered(|p| p != gone, |_, _| true, true);
        let on = weights_on(&to, from, &weights, n);
        assert_eq!(on.len(), to.pixel_count() * n);
        for (p, px) in to.pixels.iter().enumerate() {
            let q = from
                .pixels
                .iter()
                .position(|f| (f.u, f.v) == (px.u, px.v))
                .expect("a pixel of the fit");
            assert_eq!(
                on[p * n..(p + 1) * n],
                weights[q * n..(q + 1) * n],
                "pixel {p}"
            );
        }
        let (lacking, _) = to.filtered(|_| true, |_, _| true, true);
        let back = weights_on(from, &lacking, &on, n);
        assert!(back[gone * n..(gone + 1) * n].iter().all(|w| w.is_nan()));
    }
}
