//! `estimate full` after the reflectance fit with the lights as commanded: shape, calibration
//! and reflectance together ([`super::shape`], [`super::shape_lm`]), then once more on the
//! observations still usable under the fitted shape and lights if some are not (an observation
//! selected under the noisy range normals may be past the terminator or grazing under the true
//! ones, where the renderer or camera clamped it and the smooth model would be biased), up to
//! [`ROUNDS`] times. The range map enters the shape fit as a weak measurement
//! ([`RangePrior`], `sigma` [`RANGE_SIGMA_MM`]).
//! A calibration-only stage with the shape held before it ([`super::joint`]) was tried and
//! dropped: on a noisy range map it moves the lights towards what the noisy normals want, and
//! without it the paper vase reached 1% above its final RMS ~30% sooner and the tile's worst
//! light went from 6.7 to 4.4 mm. That fit remains `estimate calibration`
//! ([`estimate_calibration`]), for an object whose shape is known exactly (a calibration
//! target). Pure: no I/O.

use std::sync::atomic::AtomicBool;

use super::joint::{solve_joint, JointProblem};
use super::observations::{retain_usable, Observations, ShapeMaps};
use super::run::FitProgress;
use super::shape::ShapeProblem;
use super::shape_lm::{solve_shape, RangePrior};
use super::solver::{IterationRecord, Options, Solution, Summary};
use super::FitError;
use crate::geometry::Calibration;

/// Selection rounds of the shape fit at most (measured at paper size: round 1 drops ~100,000
/// of 6.8 M observations, round 2 ~30,000, round 3 ~1,000).
pub const ROUNDS: usize = 3;

/// Noise of one image channel the range prior is weighed against (8-bit units).
pub const IMAGE_SIGMA: f64 = 2.0;
/// The range map's error scale for the prior (mm): its smooth component (~1 mm) is what the
/// images must correct, so the prior is weak against them and only ties the weak directions.
pub const RANGE_SIGMA_MM: f64 = 1.0;

/// The outcome of a full fit.
pub struct FullFit {
    /// The final solution over [`FullFit::observations`].
    pub solution: Solution,
    /// All stages' records, numbered and timed continuously from the reflectance fit's start.
    pub summary: Summary,
    /// The fitted calibration.
    pub calibration: Calibration,
    /// The held `eta` height.
    pub reference_height: usize,
    /// The observations with the fitted shape and lights.
    pub observations: Observations,
    /// The shape the fit started from (mask and range).
    pub initial: ShapeMaps,
    /// The fitted shape: `initial` with the fitted distances at every node.
    pub distance: ShapeMaps,
    /// The pixels whose distance was fitted (the last round's nodes).
    pub nodes: Vec<(u32, u32)>,
}

/// `summary` followed by `next` (whose iterations and seconds restart at 0).
fn append(summary: Summary, next: &Summary) -> Summary {
    let offset = summary.iterations + 1;
    let seconds = summary.wall_seconds;
    let mut history = summary.history.clone();
    history.extend(next.history.iter().map(|r| IterationRecord {
        iteration: r.iteration + offset,
        seconds: r.seconds + seconds,
        rms: r.rms,
    }));
    Summary {
        iterations: summary.iterations + next.iterations + 1,
        passes: summary.passes + next.passes,
        rms_initial: summary.rms_initial,
        wall_seconds: seconds + next.wall_seconds,
        history,
        ..next.clone()
    }
}

/// Progress of a stage that starts after `summary`.
fn continuing<'p>(
    summary: &Summary,
    progress: &'p (dyn Fn(&FitProgress) + Sync),
) -> impl FnMut(&IterationRecord) + 'p {
    let offset = summary.iterations + 1;
    let seconds = summary.wall_seconds;
    move |r: &IterationRecord| {
        progress(&FitProgress {
            iteration: r.iteration + offset,
            seconds: r.seconds + seconds,
            rms: r.rms,
        })
    }
}

/// The calibration-only estimate (shape held as recorded) from the reflectance fit over `obs`
/// (lights under `in_force`): the joint fit of [`super::joint`], then once more on the
/// observations still usable under the fitted lights if some are not. Returns the solution,
/// the summary, the calibration, the reference height and the relit observations.
pub fn estimate_calibration(
    obs: &Observations,
    in_force: &Calibration,
    solution: Solution,
    mut summary: Summary,
    options: &Options,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &AtomicBool,
) -> Result<(Solution, Summary, Calibration, usize, Observations), FitError> {
    let mut set = solution.set;
    let mut calibration = *in_force;
    let mut current: Option<Observations> = None;
    for round in 1..=2 {
        let cur = current.as_ref().unwrap_or(obs);
        let jp = JointProblem::new(cur, in_force)?;
        let (js, jsum) = solve_joint(
            &jp,
            &set,
            &calibration,
            options,
            &mut continuing(&summary, progress),
            cancel,
        )?;
        summary = append(summary, &jsum);
        calibration = js.calibration;
        set = js.set.clone();
        let (next, dropped) = jp.reselect(&calibration);
        tracing::info!(
            round,
            dropped,
            "observations re-selected under the fitted lights"
        );
        if dropped == 0 || round == 2 {
            let solution = Solution {
                set: js.set,
                weights: js.weights,
                status: js.status,
            };
            return Ok((
                solution,
                summary,
                calibration,
                jp.reference(),
                jp.relit(&calibration),
            ));
        }
        current = Some(next);
    }
    Err(FitError::Data("no selection round ran".into()))
}

/// Run the full estimate from the reflectance fit `(solution, summary)` over `obs` (interior
/// pixels with the geometry of `start`, lights under `in_force`); `recorded` is the range map
/// as measured (the prior's anchor and the report's "initial").
#[allow(clippy::too_many_arguments)]
pub fn estimate_full(
    obs: &Observations,
    start: &ShapeMaps,
    recorded: &ShapeMaps,
    in_force: &Calibration,
    mut solution: Solution,
    mut summary: Summary,
    options: &Options,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &AtomicBool,
) -> Result<FullFit, FitError> {
    let jp = JointProblem::new(obs, in_force)?;
    let reference_height = jp.reference();
    let mut calibration = *in_force;
    // Shape, calibration and reflectance together, in up to ROUNDS selection rounds.
    let mut current = jp.relit(&calibration);
    let mut lights_of_current = calibration;
    let mut shape = start.clone();
    let mut round = 0;
    loop {
        round += 1;
        let sp = ShapeProblem::new(&current, &shape, &lights_of_current)?;
        let lambda0 = sp.lambda_from(&shape)?;
        let prior = RangePrior {
            anchor: sp.lambda_from(recorded)?,
            weight: (IMAGE_SIGMA / RANGE_SIGMA_MM).powi(2),
        };
        let (ss, ssum) = solve_shape(
            &sp,
            &solution.set,
            &calibration,
            &lambda0,
            None,
            Some(&prior),
            options,
            &mut continuing(&summary, progress),
            cancel,
        )?;
        tracing::info!(
            round,
            iterations = ssum.iterations,
            cg = ss.cg_iterations,
            rms = ssum.rms,
            "shape fit"
        );
        summary = append(summary, &ssum);
        calibration = ss.calibration;
        let w = shape.camera.width() as usize;
        for (&(u, v), &l) in sp.node_pixels().iter().zip(&ss.lambda) {
            shape.range[v as usize * w + u as usize] = l as f32;
        }
        let at = sp
            .observations_at(&ss.lambda, &calibration)
            .ok_or_else(|| {
                FitError::Data("the fitted shape has a pixel without a normal".into())
            })?;
        solution = Solution {
            set: ss.set,
            weights: ss.weights,
            status: ss.status,
        };
        let (next, dropped) = retain_usable(&at);
        tracing::info!(
            round,
            dropped,
            "observations re-selected under the fitted shape"
        );
        if dropped == 0 || round == ROUNDS {
            return Ok(FullFit {
                solution,
                summary,
                calibration,
                reference_height,
                observations: at,
                initial: recorded.clone(),
                distance: shape,
                nodes: sp.node_pixels().to_vec(),
            });
        }
        current = next;
        lights_of_current = calibration;
    }
}
