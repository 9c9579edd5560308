//! The specular weights' noise-scaled prior (`fit --weight-prior`): where a pixel's own
//! samples say less about a specular weight than the rest of the object does, the weight is
//! pulled towards the object's typical value instead of being left to fit noise or to float
//! above the bounds of censored highlights.
//!
//! # Rule
//! Built between rounds from the last round's end:
//! - `sigma²`, the noise per channel, is the round's mean squared (noise-weighted) residual,
//!   so the prior is measured from the data, not taken from the config;
//! - per pixel `p` and specular basis `m`, the data's information about `w_pm` is
//!   `I_pm = 1 / [A⁻¹]_mm` over the pixel's exact channels (a censored channel, a lower bound,
//!   says nothing about how high a weight may go), the other weights free;
//! - per basis, the best-determined [`REFERENCE_SHARE`] of the pixels (largest `I`) give the
//!   prior's mean `w̄_m` (their median weight) and spread `tau_m` (1.4826 x their median
//!   absolute deviation, at least [`SPREAD_FLOOR`] of `|w̄_m|`);
//! - the prior `lambda_m (w_pm - w̄_pm)²`, `lambda_m = sigma² / tau_m²`, is on where it knows
//!   more than the data (`I_pm < lambda_m`: the pixel **binds**), and off elsewhere; its mean
//!   `w̄_pm` is the median weight of the nearest pixels that do not bind ([`NEIGHBOURS`]), or
//!   `w̄_m` without them.
//!
//! Off where the data decide, because any term that is not invariant under `w -> c² w` pulls
//! the lamps along the fall-off's near-gauge ([`crate::fit::gauge`]): a binding weight sits
//! near `w̄`, so its pull is small, while a prior on every pixel would pull with the whole
//! object's spread. Diffuse weights (albedo) get none: every lit sample fixes them.
//!
//! Within a round the prior is fixed, like the observation set: eq 7 minimises the data plus
//! the prior, the objective includes it (beside eq 7's ridge, [`WeightPrior::cost`]), so the
//! variable-projection gradient stays exact. Pure: no I/O.

// Index loops mirror the formulas of the small dense kernels.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use super::linear::MAX_BASES;
use super::observations::Observations;
use super::problem::BasisSet;
use crate::model::{basis_value, shading};

/// The share of pixels (best-determined first) whose weights set a basis's prior.
pub const REFERENCE_SHARE: f64 = 0.25;
/// The prior's spread is at least this fraction of its mean: a uniform glaze does not make a
/// prior sharper than a quarter of its weight.
pub const SPREAD_FLOOR: f64 = 0.25;
/// Fewer reference pixels than this and a basis gets no prior.
pub const MIN_REFERENCE: usize = 20;
/// A binding weight's prior mean is the median weight of its [`NEIGHBOURS`] nearest pixels
/// whose data decide theirs (square rings of growing radius, up to [`SEARCH_RADIUS`]): a
/// glaze's weight varies smoothly over the object, so the nearest neighbours know it better
/// than the whole object does. Else the basis's reference median. Measured on the glossy small
/// vase (censored): the specular image's relative error 9.6% with the reference median for
/// every pixel, 8.5% with an 11x11 window's median, 5.8% with the 5 nearest.
pub const NEIGHBOURS: usize = 5;
/// See [`NEIGHBOURS`] (pixels).
pub const SEARCH_RADIUS: usize = 40;
/// Binding pixels listed in the report at most.
pub const LISTED: usize = 100;

/// Whether the prior is used (`fit --weight-prior`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PriorUse {
    /// From a fit's second round on (a one-round fit has no last round to build it from).
    #[default]
    On,
    /// Never (the paper's eq 7).
    Off,
}

impl PriorUse {
    /// Its name as the CLI and report spell it.
    pub fn name(self) -> &'static str {
        match self {
            PriorUse::On => "on",
            PriorUse::Off => "off",
        }
    }
}

/// One basis's prior.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BasisPrior {
    /// The basis index.
    pub basis: usize,
    /// `w̄`: the median weight of the reference pixels.
    pub mean: f64,
    /// `tau`: the prior's standard deviation.
    pub spread: f64,
    /// `lambda = sigma² / tau²`.
    pub strength: f64,
    /// Pixels where it binds.
    pub binding: usize,
}

/// The prior of one round: per specular basis its mean and strength, and per image pixel and
/// basis whether it binds. Keyed by image position, so a filtered copy of the observations
/// keeps it.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightPrior {
    /// Bases it was made for.
    n: usize,
    /// Image width (the key is `v * width + u`).
    width: usize,
    /// `w̄` per image pixel and basis where it binds (the neighbourhood's, else the basis's).
    mean: Vec<f32>,
    /// Per image pixel and basis: `lambda_m` where it binds, else 0.
    strength: Vec<f32>,
    /// The noise the strength was scaled by (per channel, objective units).
    pub sigma: f64,
    /// What each basis's prior is.
    pub bases: Vec<BasisPrior>,
}

impl WeightPrior {
    /// `lambda` (0: off) and `w̄` per basis of pixel `p` of `obs`, or `None` for a prior of
    /// another basis count (a candidate with other bases: no prior).
    #[inline]
    fn strengths(&self, obs: &Observations, p: usize, n: usize) -> Option<(&[f32], &[f32])> {
        if n != self.n {
            return None;
        }
        let px = &obs.pixels[p];
        let key = (px.v as usize * self.width + px.u as usize) * n;
        Some((
            self.strength.get(key..key + n)?,
            self.mean.get(key..key + n)?,
        ))
    }

    /// Eq 7's normal equations of pixel `p` (`a`: `n x n` row-major, upper triangle read; `b`)
    /// with the prior added as pseudo-observations: `A_mm += lambda`, `b_m += lambda w̄_m`.
    pub fn fold(&self, obs: &Observations, p: usize, n: usize, a: &mut [f64], b: &mut [f64]) {
        let Some((s, mean)) = self.strengths(obs, p, n) else {
            return;
        };
        for m in 0..n {
            let l = f64::from(s[m]);
            if l > 0.0 {
                a[m * n + m] += l;
                b[m] += l * f64::from(mean[m]);
            }
        }
    }

    /// The prior's term of the objective at pixel `p`'s weights `w`.
    pub fn cost(&self, obs: &Observations, p: usize, w: &[f64]) -> f64 {
        let Some((s, mean)) = self.strengths(obs, p, w.len()) else {
            return 0.0;
        };
        (0..w.len())
            .map(|m| {
                let d = w[m] - f64::from(mean[m]);
                f64::from(s[m]) * d * d
            })
            .sum()
    }

    /// Whether pixel `p`'s prior binds for any basis.
    pub fn binds(&self, obs: &Observations, p: usize) -> bool {
        self.strengths(obs, p, self.n)
            .is_some_and(|(s, _)| s.iter().any(|&l| l > 0.0))
    }
}

/// [`WeightPrior::fold`] of `obs`' prior, if it has one.
pub fn fold(obs: &Observations, p: usize, n: usize, a: &mut [f64], b: &mut [f64]) {
    if let Some(prior) = &obs.weight_prior {
        prior.fold(obs, p, n, a, b);
    }
}

/// [`WeightPrior::cost`] of `obs`' prior, if it has one.
pub fn cost(obs: &Observations, p: usize, w: &[f64]) -> f64 {
    obs.weight_prior
        .as_ref()
        .map_or(0.0, |prior| prior.cost(obs, p, w))
}

/// The prior for the next round over `obs` (its geometry and lights), from the last round's
/// bases `set` and weights (`P x N`), whose mean squared residual per channel was `sigma2`.
/// `None` when no basis is specular, the noise is not positive, or no basis has enough
/// well-determined pixels.
pub fn build(
    obs: &Observations,
    set: &BasisSet,
    weights: &[f64],
    sigma2: f64,
) -> Option<WeightPrior> {
    let n = set.len();
    let specular: Vec<usize> = (0..n)
        .filter(|&m| set.bases[m].specular != Vector3::zeros() || set.free[m].specular)
        .collect();
    if specular.is_empty() || !(sigma2 > 0.0 && sigma2.is_finite()) {
        return None;
    }
    let information: Vec<[f64; MAX_BASES]> = (0..obs.pixel_count())
        .into_par_iter()
        .map(|p| information(obs, set, p))
        .collect();
    let (width, height) = (obs.width as usize, obs.height as usize);
    let mut index = vec![u32::MAX; width * height];
    for (p, px) in obs.pixels.iter().enumerate() {
        index[px.v as usize * width + px.u as usize] = p as u32;
    }
    let mut prior = WeightPrior {
        n,
        width,
        mean: vec![0.0; width * height * n],
        strength: vec![0.0; width * height * n],
        sigma: sigma2.sqrt(),
        bases: Vec::new(),
    };
    for &m in &specular {
        let mut ranked: Vec<(f64, f64)> = (0..obs.pixel_count())
            .map(|p| (information[p][m], weights[p * n + m]))
            .filter(|(i, w)| *i > 0.0 && i.is_finite() && w.is_finite())
            .collect();
        ranked.sort_by(|a, b| b.0.total_cmp(&a.0));
        let take = ((ranked.len() as f64 * REFERENCE_SHARE).ceil() as usize).min(ranked.len());
        if take < MIN_REFERENCE {
            continue;
        }
        let mut reference: Vec<f64> = ranked[..take].iter().map(|r| r.1).collect();
        let mean = median(&mut reference);
        let mut deviations: Vec<f64> = reference.iter().map(|w| (w - mean).abs()).collect();
        let spread = (1.4826 * median(&mut deviations)).max(SPREAD_FLOOR * mean.abs());
        if !(spread > 0.0 && mean.is_finite()) {
            continue;
        }
        let strength = sigma2 / (spread * spread);
        let binds: Vec<bool> = (0..obs.pixel_count())
            .map(|p| {
                let i = information[p][m];
                i.is_nan() || i < strength
            })
            .collect();
        let mut binding = 0;
        let mut near = Vec::new();
        for (p, px) in obs.pixels.iter().enumerate() {
            if !binds[p] {
                continue;
            }
            binding += 1;
            let (u, v) = (px.u as usize, px.v as usize);
            near.clear();
            // Rings of growing radius until enough deciding neighbours are found.
            for r in 1..=SEARCH_RADIUS {
                let (y0, y1) = (v.saturating_sub(r), (v + r).min(height - 1));
                let (x0, x1) = (u.saturating_sub(r), (u + r).min(width - 1));
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let on_ring = y.abs_diff(v) == r || x.abs_diff(u) == r;
                        let q = index[y * width + x];
                        if on_ring && q != u32::MAX && !binds[q as usize] {
                            near.push(weights[q as usize * n + m]);
                        }
                    }
                }
                if near.len() >= NEIGHBOURS {
                    break;
                }
            }
            near.retain(|w| w.is_finite());
            let local = if near.len() >= NEIGHBOURS {
                median(&mut near)
            } else {
                mean
            };
            let key = (v * width + u) * n + m;
            prior.strength[key] = strength as f32;
            prior.mean[key] = local as f32;
        }
        prior.bases.push(BasisPrior {
            basis: m,
            mean,
            spread,
            strength,
            binding,
        });
    }
    (!prior.bases.is_empty()).then_some(prior)
}

/// Pixel `p`'s information about each weight, `1 / [A⁻¹]_mm` over its exact (not censored)
/// channels, the other weights free; 0 for a weight its samples do not see.
fn information(obs: &Observations, set: &BasisSet, p: usize) -> [f64; MAX_BASES] {
    let n = set.len();
    let pt = obs.pixels[p].point;
    let mut a = DMatrix::<f64>::zeros(n, n);
    for k in obs.range(p) {
        let light = &obs.frames[obs.frame_of[k] as usize].light;
        let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
        let e = light.irradiance_at(&pt.x);
        let cols: [Vector3<f64>; MAX_BASES] = std::array::from_fn(|m| {
            if m < n {
                basis_value(&set.bases[m], e, &s)
            } else {
                Vector3::zeros()
            }
        });
        let mask = obs.censored.get(k).copied().unwrap_or(0);
        let wk = obs.weight_of(k);
        for c in (0..3).filter(|c| mask & (1 << c) == 0) {
            for r in 0..n {
                for q in 0..n {
                    a[(r, q)] += wk * cols[r][c] * cols[q][c];
                }
            }
        }
    }
    let mut out = [0.0; MAX_BASES];
    // A column without signal: no information (its diagonal is what the regulariser below
    // would invert).
    let scale = (0..n).map(|m| a[(m, m)]).fold(0.0, f64::max);
    if !(scale > 0.0 && scale.is_finite()) {
        return out;
    }
    let mut reg = a.clone();
    for m in 0..n {
        reg[(m, m)] += 1e-12 * scale;
    }
    let Some(chol) = reg.cholesky() else {
        return out;
    };
    let inv = chol.inverse();
    for m in 0..n {
        let d = inv[(m, m)];
        out[m] = if d > 0.0 && d.is_finite() {
            1.0 / d
        } else {
            0.0
        };
    }
    out
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let k = v.len();
    if k == 0 {
        f64::NAN
    } else if k % 2 == 1 {
        v[k / 2]
    } else {
        0.5 * (v[k / 2 - 1] + v[k / 2])
    }
}

/// report.json's `weight_prior`: the prior of the final round, where it binds (as an image:
/// `images/weight_prior.png`, white where it binds).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PriorReport {
    /// `fit --weight-prior`.
    pub mode: PriorUse,
    /// The rule, in words.
    pub rule: String,
    /// The noise per channel it was scaled by (8-bit units; objective-weighted).
    pub sigma: f64,
    /// Per specular basis: mean, spread, strength, binding pixels.
    pub bases: Vec<BasisPrior>,
    /// Pixels where it binds for some basis.
    pub binding_pixels: usize,
    /// The first [`LISTED`] of them, `(u, v)`, in row-major order.
    pub pixels: Vec<(u32, u32)>,
}

impl PriorReport {
    /// The report of `prior` over `obs`' pixels.
    pub fn of(mode: PriorUse, prior: &WeightPrior, obs: &Observations) -> PriorReport {
        let mut pixels: Vec<(u32, u32)> = (0..obs.pixel_count())
            .filter(|&p| prior.binds(obs, p))
            .map(|p| (obs.pixels[p].u, obs.pixels[p].v))
            .collect();
        pixels.sort_by_key(|&(u, v)| (v, u));
        PriorReport {
            mode,
            rule: format!(
                "a specular weight is pulled towards the median of the best-determined \
                 {:.0}% of pixels, with the spread of their weights (at least {:.0}% of it) \
                 against the fit's own noise, where its samples say less than that",
                100.0 * REFERENCE_SHARE,
                100.0 * SPREAD_FLOOR
            ),
            sigma: prior.sigma,
            bases: prior.bases.clone(),
            binding_pixels: pixels.len(),
            pixels: pixels.into_iter().take(LISTED).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};
    use crate::fit::linear::SolveStatus;
    use crate::fit::problem::CalibrationProblem;
    use crate::geometry::Calibration;
    use std::sync::Arc;

    /// A prior of strength `lambda` and mean `mean` on basis `m` of every pixel of `obs`.
    fn everywhere(obs: &Observations, n: usize, m: usize, mean: f64, lambda: f64) -> WeightPrior {
        let (width, height) = (obs.width as usize, obs.height as usize);
        let mut strength = vec![0.0; width * height * n];
        let mut means = vec![0.0; width * height * n];
        for px in &obs.pixels {
            let key = (px.v as usize * width + px.u as usize) * n + m;
            strength[key] = lambda as f32;
            means[key] = mean as f32;
        }
        WeightPrior {
            n,
            width,
            mean: means,
            strength,
            sigma: 1.0,
            bases: Vec::new(),
        }
    }

    /// The variable-projection objective (data + ridge + prior at eq 7's weights) has the
    /// gradient `2 Jᵀr`: the prior is in the weights' solve and in the objective alike. A
    /// prior left out of either breaks the envelope theorem and this check.
    #[test]
    fn the_projected_gradient_is_the_objectives_with_a_prior() {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let mut obs = s.observations.clone();
        let mut set = s.truth.clone();
        set.bases[3].rho = -38.0;
        let set = set.anchored();
        let n = set.len();
        let np = obs.pixel_count();
        // As strong as a typical pixel's own information, away from the truth's weights.
        let mut info: Vec<f64> = (0..np).map(|p| information(&obs, &set, p)[3]).collect();
        let lambda = median(&mut info);
        assert!(lambda > 0.0, "the sphere's highlight is seen");
        obs.weight_prior = Some(Arc::new(everywhere(&obs, n, 3, 2.0, lambda)));
        let problem = CalibrationProblem::new(&obs, &Calibration::IDENTITY).expect("problem");
        let mut calib = Calibration::IDENTITY;
        calib.q = [1.002, 0.004, -0.003, 0.006];
        calib.t = [3.0, -2.0, 4.0];
        let x = problem.block.pack(&set, &calib);
        let objective = |x: &[f64], jacobian: bool| {
            let (cs, cc) = problem.block.unpack(&set, &calib, x);
            let mut w = vec![0.0; np * n];
            let mut st = vec![SolveStatus::default(); np];
            let r = problem.pass(&cs, &cc, jacobian, &vec![0.0; np * n], &mut w, &mut st);
            (r, w)
        };
        let (pass, w) = objective(&x, true);
        // The prior moved the weights: the check below is not of eq 7 alone.
        let plain = {
            let bare =
                CalibrationProblem::new(&s.observations, &Calibration::IDENTITY).expect("problem");
            let mut w0 = vec![0.0; np * n];
            let mut st = vec![SolveStatus::default(); np];
            bare.pass(&set, &calib, false, &vec![0.0; np * n], &mut w0, &mut st);
            w0
        };
        let moved = (0..np)
            .map(|p| (w[p * n + 3] - plain[p * n + 3]).abs())
            .fold(0.0, f64::max);
        assert!(
            moved > 0.05,
            "the prior moves the specular weights ({moved})"
        );
        assert!(pass.penalty > 0.0);
        for j in 0..x.len() {
            let h = 1e-6 * x[j].abs().max(1.0);
            let (mut plus, mut minus) = (x.clone(), x.clone());
            plus[j] += h;
            minus[j] -= h;
            let e = |x: &[f64]| {
                let (r, _) = objective(x, false);
                r.cost + r.penalty
            };
            let fd = (e(&plus) - e(&minus)) / (2.0 * h);
            let got = 2.0 * pass.jtr[j];
            assert!(
                (got - fd).abs() < 1e-4 * fd.abs() + 1e-7 * pass.cost,
                "dE/dx[{j}]: {got} vs {fd}"
            );
        }
    }

    /// On the noisy sphere the prior binds where the highlight is not seen, not where it is,
    /// and its mean is the true weights' scale (the fixture's specular weights are in
    /// [0.3, 1]).
    #[test]
    fn the_prior_binds_where_the_samples_say_less_than_it() {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let obs = &s.observations;
        let set = s.truth.anchored();
        let n = set.len();
        let prior = build(obs, &set, &s.truth_weights, s.sigma * s.sigma).expect("a prior");
        assert_eq!(prior.bases.len(), 1, "one specular basis");
        let b = prior.bases[0];
        assert_eq!(b.basis, 3);
        let mut truth: Vec<f64> = (0..obs.pixel_count())
            .map(|p| s.truth_weights[p * n + 3])
            .collect();
        let (lo, hi) = (
            truth.iter().copied().fold(f64::INFINITY, f64::min),
            truth.iter().copied().fold(0.0, f64::max),
        );
        assert!(b.mean >= lo && b.mean <= hi, "{b:?} within [{lo}, {hi}]");
        assert!((b.mean / median(&mut truth) - 1.0).abs() < 0.5, "{b:?}");
        assert!(b.spread >= SPREAD_FLOOR * b.mean);
        assert!(b.binding > 0 && b.binding < obs.pixel_count(), "{b:?}");
        for p in 0..obs.pixel_count() {
            let i = information(obs, &set, p)[3];
            assert_eq!(
                prior.binds(obs, p),
                i < b.strength,
                "pixel {p}: information {i}"
            );
        }
        // Diffuse weights get none, and a prior for other bases is ignored.
        assert!(!(0..3).any(|m| prior.bases.iter().any(|b| b.basis == m)));
        let mut a = [0.0; MAX_BASES * MAX_BASES];
        let mut rhs = [0.0; MAX_BASES];
        prior.fold(obs, 0, n + 1, &mut a, &mut rhs);
        assert!(a.iter().chain(&rhs).all(|&v| v == 0.0));
    }
}
