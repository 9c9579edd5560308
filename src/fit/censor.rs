//! Saturated samples as lower bounds (`fit --saturation censored`): a channel at the sensor's
//! saturation level `b` says "at least `b`", a one-sided (censored) residual `min(0, m - b)`
//! for the model `m`, in place of an exclusion. The paper throws such samples away (its 4.3),
//! which on a glossy object is the data that pins the specular lobe.
//!
//! # Method: majorise-minimise
//! Between rounds each censored channel's target becomes `t = max(b, m₀)`, `m₀` the model at the
//! round's end ([`retarget`]), and the next round fits `(m - t)²` like any sample. That is a
//! majoriser of the censored loss touching it at `m₀`: if `m₀ ≥ b`, `(m - m₀)² ≥ min(0, m - b)²`
//! for every `m`; if `m₀ < b` the two agree below `b` and the square is larger above. So each
//! round lowers the censored objective, the fit's machinery (eq 7, the shape and calibration
//! passes) is unchanged, and at the fixed point the objective and its gradient are the censored
//! loss's (a satisfied bound has residual zero, a violated one `m - b`; the loss is once
//! differentiable at the kink).
//!
//! Dropping the satisfied bounds instead (an active set: weight zero above `b`) diverged on the
//! glossy small vase: a free channel could fall far below its bound within a round, and the
//! next one bound it with a large residual (RMS 1.65, 2.0, 7.7, 9.0, 6.5 over six rounds).
//!
//! The first round holds every censored observation out (IRLS weight zero): it is the
//! exclusion fit, a well-posed start. Pure: no I/O.

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::linear::{solve_weights, Pseudo, MAX_BASES, TIKHONOV};
use super::minimize::Solution;
use super::observations::Observations;
use super::problem::BasisSet;
use super::weight_prior;
use crate::model::{basis_value, predict, shading, Basis};
use nalgebra::Vector3;

/// Re-targeting rounds of a fit with censored samples at most.
pub const CENSOR_ROUNDS: usize = 8;
/// The targets have settled when a round moves them by less than this on average (8-bit units
/// per censored channel; a tenth of a typical camera's noise).
pub const SETTLED: f64 = 0.01;
/// What a saturated sample becomes (`fit --saturation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Saturation {
    /// Under `--estimate auto`, whichever predicts the held-out frames better
    /// ([`crate::fit::select`]); `exclude` under any other estimate.
    #[default]
    Auto,
    /// Left out (the paper's rule).
    Exclude,
    /// Kept as a lower bound.
    Censored,
}

impl Saturation {
    /// Its name as the CLI and report spell it.
    pub fn name(self) -> &'static str {
        match self {
            Saturation::Auto => "auto",
            Saturation::Exclude => "exclude",
            Saturation::Censored => "censored",
        }
    }
}

/// How one re-targeting went.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Retarget {
    /// Censored channels.
    pub censored: usize,
    /// Of them, those whose model is at or above the bound (satisfied).
    pub satisfied: usize,
    /// The mean absolute change of their targets (8-bit units).
    pub mean_shift: f64,
}

impl Retarget {
    /// Whether the targets have settled ([`SETTLED`]).
    pub fn settled(&self) -> bool {
        self.mean_shift <= SETTLED
    }
}

/// Set each censored channel's target to `max(bound, model)` under `solution` (bases and
/// per-pixel weights over `obs`' pixels, `obs`' points and lights), and let every censored
/// observation count (the first round held them out).
pub fn retarget(obs: &mut Observations, solution: &Solution) -> Retarget {
    retarget_by(obs, &solution.set, &solution.weights)
}

/// [`retarget`] by the model of bases `set` and per-pixel weights `weights`.
pub fn retarget_by(obs: &mut Observations, set: &BasisSet, weights: &[f64]) -> Retarget {
    if obs.censored.is_empty() {
        return Retarget::default();
    }
    let n = set.len();
    let bases = &set.bases;
    let view = &*obs;
    let targets: Vec<Option<[f32; 3]>> = (0..view.pixel_count())
        .into_par_iter()
        .flat_map_iter(|p| {
            let pt = view.pixels[p].point;
            let w = &weights[p * n..(p + 1) * n];
            view.range(p).map(move |k| {
                let mask = view.censored[k];
                (mask != 0).then(|| {
                    let light = &view.frames[view.frame_of[k] as usize].light;
                    let m = predict(&pt, light, bases, w).rgb;
                    std::array::from_fn(|c| {
                        if mask & (1 << c) != 0 {
                            (m[c] as f32).max(view.bound[k][c])
                        } else {
                            view.rgb[k][c]
                        }
                    })
                })
            })
        })
        .collect();
    let mut out = Retarget::default();
    let mut shift = 0.0;
    for (k, t) in targets.into_iter().enumerate() {
        let Some(t) = t else { continue };
        let mask = obs.censored[k];
        for c in (0..3).filter(|c| mask & (1 << c) != 0) {
            out.censored += 1;
            if t[c] > obs.bound[k][c] {
                out.satisfied += 1;
            }
            shift += f64::from((t[c] - obs.rgb[k][c]).abs());
        }
        obs.rgb[k] = t;
        if let Some(w) = obs.weight.get_mut(k) {
            *w = 1.0;
        }
    }
    out.mean_shift = shift / out.censored.max(1) as f64;
    if obs.weight.iter().all(|&w| w == 1.0) {
        obs.weight.clear();
    }
    out
}

/// Active-set iterations of one pixel's censored eq 7 at most ([`pixel_weights`]).
pub const ACTIVE_SET_ITERATIONS: usize = 8;

/// [`retarget`], after eq 7 is solved for each pixel's weights under the censored loss itself,
/// the bases held ([`pixel_weights`]): the per-pixel part of the problem is solved exactly
/// between rounds, so only the bases, shape and lights move under the majoriser's anchors.
pub fn settle(obs: &mut Observations, solution: &Solution) -> Retarget {
    // Also lets the observations held out of the first round count.
    let first = retarget(obs, solution);
    if first.censored == 0 {
        return first;
    }
    let set = &solution.set;
    let n = set.len();
    let mut weights = solution.weights.clone();
    let unit = obs.ridge_unit();
    weights
        .par_chunks_mut(n)
        .enumerate()
        .for_each(|(p, w)| pixel_weights(obs, p, &set.bases, unit, w));
    let last = retarget_by(obs, set, &weights);
    // The first shift says how far the round's end was from its targets.
    Retarget {
        mean_shift: first.mean_shift,
        ..last
    }
}

/// Pixel `p`'s weights (`w`: in, the start; out, the solution) minimising its censored loss
/// under `bases`: eq 7 ([`solve_weights`]) over its exact channels and the bounds its model
/// lies below, until that set stops changing ([`ACTIVE_SET_ITERATIONS`] at most). `ridge_unit`
/// is `obs`'s ([`Observations::ridge_unit`]).
pub fn pixel_weights(
    obs: &Observations,
    p: usize,
    bases: &[Basis],
    ridge_unit: f64,
    w: &mut [f64],
) {
    let n = bases.len();
    let pt = obs.pixels[p].point;
    let cols: Vec<[Vector3<f64>; MAX_BASES]> = obs
        .range(p)
        .map(|k| {
            let light = &obs.frames[obs.frame_of[k] as usize].light;
            let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
            let e = light.irradiance_at(&pt.x);
            std::array::from_fn(|m| {
                if m < n {
                    basis_value(&bases[m], e, &s)
                } else {
                    Vector3::zeros()
                }
            })
        })
        .collect();
    let model = |w: &[f64], i: usize| -> Vector3<f64> { (0..n).map(|m| cols[i][m] * w[m]).sum() };
    // Per observation, the censored channels whose bound counts (the model below it).
    let below = |w: &[f64]| -> Vec<u8> {
        obs.range(p)
            .enumerate()
            .map(|(i, k)| {
                let m = model(w, i);
                (0..3)
                    .filter(|&c| {
                        obs.censored[k] & (1 << c) != 0 && m[c] < f64::from(obs.bound[k][c])
                    })
                    .fold(0u8, |bits, c| bits | (1 << c))
            })
            .collect()
    };
    // The censored loss itself: the active-set steps may cycle, so the best point is kept.
    let loss = |w: &[f64]| -> f64 {
        obs.range(p)
            .enumerate()
            .map(|(i, k)| {
                let m = model(w, i);
                let e: f64 = (0..3)
                    .map(|c| {
                        let r = if obs.censored[k] & (1 << c) == 0 {
                            m[c] - f64::from(obs.rgb[k][c])
                        } else {
                            (m[c] - f64::from(obs.bound[k][c])).min(0.0)
                        };
                        r * r
                    })
                    .sum();
                obs.weight_of(k) * e
            })
            .sum::<f64>()
            + weight_prior::cost(obs, p, w)
    };
    // Eq 7's sums over the exact channels and the bounds in `active`.
    let normal = |active: &[u8]| {
        let mut a = [0.0; MAX_BASES * MAX_BASES];
        let mut b = [0.0; MAX_BASES];
        let mut ii = 0.0;
        for (i, k) in obs.range(p).enumerate() {
            let wk = obs.weight_of(k);
            for c in 0..3 {
                let bit = 1 << c;
                let y = if obs.censored[k] & bit == 0 {
                    f64::from(obs.rgb[k][c])
                } else if active[i] & bit != 0 {
                    f64::from(obs.bound[k][c])
                } else {
                    continue;
                };
                for r in 0..n {
                    b[r] += wk * cols[i][r][c] * y;
                    for s in r..n {
                        a[r * n + s] += wk * cols[i][r][c] * cols[i][s][c];
                    }
                }
                ii += wk * y * y;
            }
        }
        weight_prior::fold(obs, p, n, &mut a, &mut b);
        (a, b, ii)
    };
    // The gate: a pixel whose exact samples (and prior) leave a weight undetermined keeps its
    // weights (the bounds alone would let that weight take any value that clears them).
    let (a, _, ii) = normal(&vec![0; cols.len()]);
    let exact = Pseudo::new(n, &a, TIKHONOV * ii * ridge_unit).status();
    if exact.is_held() || exact.is_regularised() {
        return;
    }
    let mut best = (loss(w), w.to_vec());
    let mut active = below(w);
    for _ in 0..ACTIVE_SET_ITERATIONS {
        let (a, b, ii) = normal(&active);
        let w0 = w.to_vec();
        solve_weights(n, &a, &b, ii * ridge_unit, &w0, w);
        let l = loss(w);
        if l < best.0 {
            best = (l, w.to_vec());
        }
        let next = below(w);
        if next == active {
            break;
        }
        active = next;
    }
    w.copy_from_slice(&best.1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};
    use crate::fit::linear::SolveStatus;
    use crate::fit::problem::{Mode, ReflectanceProblem, ShadingTable};

    /// The censored loss with the weights `w` fixed, straight from the model: exact channels
    /// `(m - i)²`, bounds `min(0, m - b)²`.
    fn censored_loss(obs: &Observations, set: &BasisSet, w: &[f64]) -> f64 {
        let n = set.len();
        let mut sum = 0.0;
        for p in 0..obs.pixel_count() {
            for k in obs.range(p) {
                let light = &obs.frames[obs.frame_of[k] as usize].light;
                let m = predict(
                    &obs.pixels[p].point,
                    light,
                    &set.bases,
                    &w[p * n..(p + 1) * n],
                )
                .rgb;
                for c in 0..3 {
                    let r = if obs.censored[k] & (1 << c) == 0 {
                        m[c] - f64::from(obs.rgb[k][c])
                    } else {
                        (m[c] - f64::from(obs.bound[k][c])).min(0.0)
                    };
                    sum += r * r;
                }
            }
        }
        sum
    }

    /// A sphere whose every third observation is censored in every channel, at a bound 20%
    /// above its model (violated) or 20% below it (satisfied), alternately; off the truth.
    fn censored_scene() -> (Observations, BasisSet, Vec<f64>) {
        let s = sphere(&SphereSpec::small(4));
        let mut set = s.truth.clone();
        set.bases[3].rho = -10.0;
        let set = set.anchored();
        let w = s.truth_weights.clone();
        let mut obs = s.observations.clone();
        let n = set.len();
        obs.censored = vec![0; obs.len()];
        obs.bound = obs.rgb.clone();
        for p in 0..obs.pixel_count() {
            for k in obs.range(p).filter(|k| k % 3 == 0) {
                let light = &obs.frames[obs.frame_of[k] as usize].light;
                let m = predict(
                    &obs.pixels[p].point,
                    light,
                    &set.bases,
                    &w[p * n..(p + 1) * n],
                )
                .rgb;
                let f = if k % 2 == 0 { 1.2 } else { 0.8 };
                obs.censored[k] = 0b111;
                obs.bound[k] = std::array::from_fn(|c| (m[c] * f) as f32);
                obs.rgb[k] = obs.bound[k];
            }
        }
        (obs, set, w)
    }

    /// Re-targeted at `θ₀`, the least-squares gradient `2 Gᵀr` of the reflectance pass (weights
    /// fixed) is the central-difference gradient of the censored loss there: the majoriser is
    /// tangent to the one-sided residuals.
    #[test]
    fn the_retargeted_gradient_is_the_censored_losss() {
        let (mut obs, set, w) = censored_scene();
        let r = retarget_by(&mut obs, &set, &w);
        assert_eq!(
            r.censored,
            3 * obs.censored.iter().filter(|&&m| m != 0).count()
        );
        assert!(
            r.satisfied > r.censored / 3 && r.satisfied < 2 * r.censored / 3,
            "{r:?}"
        );
        let shading = ShadingTable::new(&obs);
        let problem = ReflectanceProblem {
            obs: &obs,
            shading: &shading,
        };
        let mut out = vec![0.0; w.len()];
        let mut status = vec![SolveStatus::default(); obs.pixel_count()];
        let pass = problem.pass(&set, Mode::JacobianFixed, &w, &mut out, &mut status);
        let c0 = censored_loss(&obs, &set, &w);
        assert!((pass.cost - c0).abs() < 1e-9 * c0, "{} vs {c0}", pass.cost);
        let theta = set.theta();
        for (j, &x) in theta.iter().enumerate() {
            let h = 1e-6 * x.abs().max(1.0);
            let at = |d: f64| {
                let mut t = theta.clone();
                t[j] += d;
                censored_loss(&obs, &set.with_theta(&t), &w)
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            let analytic = 2.0 * pass.jtr[j];
            let scale = fd.abs().max(analytic.abs()).max(1e-6 * c0);
            assert!(
                (fd - analytic).abs() < 1e-5 * scale,
                "theta[{j}]: fd {fd} vs 2 G^T r {analytic}"
            );
        }
    }

    /// A pixel's censored eq 7 lowers its censored loss from the start and is a minimiser of
    /// it (up to eq 7's ridge): no small move of a weight lowers it. Pixels whose exact
    /// samples leave a weight undetermined are gated (left as they are).
    #[test]
    fn a_pixels_censored_weights_minimise_its_censored_loss() {
        let (obs, set, w) = censored_scene();
        let n = set.len();
        let mut improved = 0;
        for p in 0..obs.pixel_count() {
            let start = &w[p * n..(p + 1) * n];
            let mut solved = start.to_vec();
            pixel_weights(&obs, p, &set.bases, obs.ridge_unit(), &mut solved);
            let loss = |x: &[f64]| {
                let one = obs.filtered(|q| q == p, |_, _| true, true).0;
                censored_loss(&one, &set, x)
            };
            let (l0, l1) = (loss(start), loss(&solved));
            assert!(l1 <= l0 * (1.0 + 1e-12), "pixel {p}: {l1} > {l0}");
            if solved == start {
                continue;
            }
            for m in 0..n {
                let h = 1e-4 * solved[m].abs().max(1e-3);
                for d in [h, -h] {
                    let mut x = solved.clone();
                    x[m] += d;
                    let l = loss(&x);
                    assert!(l >= l1 - 1e-5 * l0, "pixel {p} weight {m}: {l} < {l1}");
                }
            }
            if l1 < l0 * 0.9 {
                improved += 1;
            }
        }
        assert!(
            improved > obs.pixel_count() / 2,
            "{improved} of {} pixels improved",
            obs.pixel_count()
        );
    }
}
