//! How the candidates are scored and picked: each held-out sample's error under a candidate,
//! the RMS over the samples a stage's candidates all predict, and the simplest within
//! [`TOLERANCE`] of the best. Pure.

use rayon::prelude::*;

use super::{Spec, Trial, TOLERANCE};
use crate::fit::minimize::Termination;
use crate::fit::observations::{Observations, ShapeMaps};
use crate::fit::shadows::ShadowTest;
use crate::fit::strategy::Fitted;
use crate::geometry::Falloff;
use crate::model::{predict, Stencil};

/// Each held-out sample's weighted squared residual norm under `fitted` (its pixels' points,
/// weights and lights). NaN where, with `shadows`, `maps`' shape hides its lamp (the fits drop
/// such samples rather than model them); at a rim pixel (not [`Stencil::CENTRAL`]); where
/// `fitted` has no such pixel or left its weights [`undetermined`]; or where the sample is
/// unusable (unlit or grazing: its own fits drop those, [`crate::model::usable`]). A censored
/// channel counts only when the model is below its bound.
pub(super) fn heldout_errors(
    validation: &Observations,
    fitted: &Fitted,
    maps: &ShapeMaps,
    shadows: bool,
) -> Vec<f64> {
    let obs = &fitted.observations;
    let w = obs.width as usize;
    let mut index = vec![u32::MAX; w * obs.height as usize];
    for (q, px) in obs.pixels.iter().enumerate() {
        index[px.v as usize * w + px.u as usize] = q as u32;
    }
    let test = shadows.then(|| ShadowTest::new(maps)).flatten();
    let n = fitted.solution.set.len();
    let bases = &fitted.solution.set.bases;
    (0..validation.pixel_count())
        .into_par_iter()
        .flat_map_iter(|p| {
            let px = validation.pixels[p];
            // Rim pixels (one-sided normals, grazing views, a few samples each) are judged by
            // no candidate: `full` does not fit them, and their weights extrapolate.
            let rim = px.stencil != Stencil::CENTRAL;
            let q = if rim {
                u32::MAX
            } else {
                index[px.v as usize * w + px.u as usize]
            };
            let test = test.as_ref();
            validation.range(p).map(move |k| {
                let q = q as usize;
                if q == u32::MAX as usize || undetermined(fitted, q) {
                    return f64::NAN;
                }
                let point = obs.pixels[q].point;
                let light = &obs.frames[validation.frame_of[k] as usize].light;
                // A cast shadow is dropped from the fits, not modelled as dark: judged neither.
                if test.is_some_and(|t| t.shadowed(&point.x, &light.position)) {
                    return f64::NAN;
                }
                let at = predict(&point, light, bases, &fitted.solution.weights[q * n..][..n]);
                if !at.shading.usable() {
                    return f64::NAN;
                }
                let m = at.rgb;
                let mask = validation.censored.get(k).copied().unwrap_or(0);
                let target = if mask == 0 {
                    validation.rgb[k]
                } else {
                    validation.bound[k]
                };
                let e: f64 = (0..3)
                    .map(|c| {
                        let r = m[c] - f64::from(target[c]);
                        if mask & (1 << c) != 0 {
                            r.min(0.0).powi(2)
                        } else {
                            r * r
                        }
                    })
                    .sum();
                e * validation.precision.get(k).map_or(1.0, |&x| f64::from(x))
            })
        })
        .collect()
}

/// Whether `fitted` left a weight of pixel `q` undetermined (eq 7 held or regularised a
/// column): its prediction of a frame whose lobe its training frames did not see is the
/// prior's or the ridge's, not the data's.
fn undetermined(fitted: &Fitted, q: usize) -> bool {
    fitted
        .solution
        .status
        .get(q)
        .is_some_and(|s| s.is_held() || s.is_regularised())
}

/// The held-out RMS of each of `among` over the samples all of them predict, with their
/// count (`None`: no such sample).
pub(super) fn common_rms(trials: &[Trial], among: &[usize]) -> Vec<(Option<f64>, usize)> {
    let len = among.first().map_or(0, |&i| trials[i].errors.len());
    // Saturated samples count only where the rule for them is being chosen.
    let with_censored = among.iter().any(|&i| trials[i].spec.censored);
    let common: Vec<bool> = (0..len)
        .map(|k| {
            (with_censored || !trials[among[0]].censored_sample(k))
                && among.iter().all(|&i| trials[i].errors[k].is_finite())
        })
        .collect();
    let count = common.iter().filter(|&&c| c).count();
    among
        .iter()
        .map(|&i| {
            let sum: f64 = trials[i]
                .errors
                .iter()
                .zip(&common)
                .filter(|(_, &c)| c)
                .map(|(e, _)| e)
                .sum();
            (
                (count > 0).then(|| (sum / (3 * count) as f64).sqrt()),
                count,
            )
        })
        .collect()
}

/// Terms beyond the session's own.
fn extra_terms(spec: &Spec, session: Falloff) -> usize {
    usize::from(spec.falloff != session) + usize::from(spec.censored) + usize::from(spec.coat)
}

/// The BIC of a trial's fit.
pub(super) fn bic(t: &Trial) -> f64 {
    let s = &t.fitted.summary;
    let n = s.residuals.max(1) as f64;
    n * (s.cost.max(f64::MIN_POSITIVE) / n).ln() + s.parameters as f64 * n.ln()
}

/// The simplest of `among` within [`TOLERANCE`] of the best held-out RMS (see the module
/// docs); the first when none could be scored.
pub(super) fn pick(trials: &[Trial], among: &[usize], session: Falloff) -> usize {
    let rms = common_rms(trials, among);
    let scored = |j: usize| {
        let t = &trials[among[j]];
        let ok = !matches!(t.fitted.summary.termination, Termination::NumericalFailure);
        rms[j].0.filter(|r| ok && r.is_finite())
    };
    let best = (0..among.len())
        .filter_map(scored)
        .fold(f64::INFINITY, f64::min);
    if !best.is_finite() {
        return among[0];
    }
    let key = |j: usize| {
        let t = &trials[among[j]];
        (
            t.fitted.summary.parameters,
            extra_terms(&t.spec, session),
            bic(t),
        )
    };
    (0..among.len())
        .filter(|&j| scored(j).is_some_and(|r| r <= best * (1.0 + TOLERANCE)))
        .min_by(|&a, &b| {
            let (ka, kb) = (key(a), key(b));
            (ka.0, ka.1).cmp(&(kb.0, kb.1)).then(ka.2.total_cmp(&kb.2))
        })
        .map_or(among[0], |j| among[j])
}

/// The reason for the choice, a clause per stage: every candidate's held-out RMS over that
/// stage's common samples, and the one kept.
pub(super) fn why(
    trials: &[Trial],
    stages: &[(&'static str, Vec<usize>)],
    winner: usize,
    chosen: usize,
    session: Falloff,
) -> String {
    let mut parts = Vec::new();
    for (name, among) in stages {
        let rms = common_rms(trials, among);
        let kept = if *name == "groups" {
            winner
        } else {
            pick(trials, among, session)
        };
        let scores: Vec<String> = among
            .iter()
            .zip(&rms)
            .map(|(i, r)| match r.0 {
                Some(r) => format!("{i}: {r:.3}"),
                None => format!("{i}: -"),
            })
            .collect();
        parts.push(format!(
            "{name} ({}): {kept}{}",
            scores.join(", "),
            if *name == "groups" || kept != chosen {
                ""
            } else {
                ", chosen"
            }
        ));
    }
    format!(
        "held-out RMS per stage (the simplest within {:.0}% of the best kept): {}",
        TOLERANCE * 100.0,
        parts.join("; ")
    )
}
