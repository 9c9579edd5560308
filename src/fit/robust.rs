//! A robust loss by iteratively reweighted least squares, for what the model still lacks
//! (inter-reflection, the soft edges of cast shadows, lobes the bases do not contain): each
//! observation `k` gets a weight `w_k` from its residual norm `e_k = |r_k|` (three channels)
//! at the end of a selection round, and the next round minimises `sum w_k |r_k|²`. A round is
//! one IRLS step; within it the weights are fixed, so the LM loop sees one objective.
//!
//! The scale comes from the data: `sigma = sqrt(median(e²) / 2.366)`, 2.366 being the median of
//! a chi-square with three degrees of freedom (Gaussian noise `sigma` per channel gives
//! `e² / sigma² ~ chi²₃`), so a fit at the noise floor has `sigma` = its per-channel noise.
//! With `c = K sigma` ([`K`]: the square root of chi²₃'s 95% point, so 5% of Gaussian
//! observations reach it):
//! - Huber: `w = 1` for `e <= c`, `c / e` beyond (linear growth of the loss);
//! - Cauchy: `w = 1 / (1 + (e / c)²)` (bounded influence: a far outlier counts for nothing).
//!
//! Pure: no I/O.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::minimize::Solution;
use super::observations::Observations;
use crate::model::predict;

/// `sqrt` of chi²₃'s 95% point (7.815).
pub const K: f64 = 2.7955;
/// The median of chi²₃.
const CHI2_3_MEDIAN: f64 = 2.366;
/// IRLS has settled when a round changes the weights by less than this on average.
pub const SETTLED: f64 = 0.01;

/// The loss of `fit --robust`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Least squares (the paper's).
    #[default]
    None,
    /// Huber: quadratic to `K sigma`, linear beyond.
    Huber,
    /// Cauchy: `log(1 + (e / c)²)`.
    Cauchy,
}

impl Loss {
    /// Its name as the CLI and report spell it.
    pub fn name(self) -> &'static str {
        match self {
            Loss::None => "none",
            Loss::Huber => "huber",
            Loss::Cauchy => "cauchy",
        }
    }

    /// The IRLS weight of residual norm `e` at threshold `c`.
    pub fn weight(self, e: f64, c: f64) -> f64 {
        match self {
            Loss::None => 1.0,
            Loss::Huber if e <= c => 1.0,
            Loss::Huber => c / e,
            Loss::Cauchy => 1.0 / (1.0 + (e / c).powi(2)),
        }
    }
}

/// `e_k²` of every observation of `obs` (its points and lights) under `solution` (bases and
/// per-pixel weights over `obs`' pixels).
pub fn squared_residuals(obs: &Observations, solution: &Solution) -> Vec<f64> {
    let n = solution.set.len();
    let bases = &solution.set.bases;
    (0..obs.pixel_count())
        .into_par_iter()
        .flat_map_iter(|p| {
            let pt = obs.pixels[p].point;
            let w = &solution.weights[p * n..(p + 1) * n];
            obs.range(p).map(move |k| {
                let light = &obs.frames[obs.frame_of[k] as usize].light;
                let i = obs.rgb[k];
                let r = predict(&pt, light, bases, w).rgb
                    - nalgebra::Vector3::new(f64::from(i[0]), f64::from(i[1]), f64::from(i[2]));
                r.norm_squared()
            })
        })
        .collect()
}

/// One IRLS step's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Reweighting {
    /// Per observation.
    pub weights: Vec<f32>,
    /// The robust scale `sigma` (8-bit units per channel).
    pub sigma: f64,
    /// Observations weighted below 1.
    pub downweighted: usize,
    /// The mean weight.
    pub mean_weight: f64,
}

/// The weights of `loss` for the squared residual norms `e2`; `None` when there is no scale
/// (no observation, or a median of zero: an exact fit needs no robust loss).
pub fn reweight(loss: Loss, e2: &[f64]) -> Option<Reweighting> {
    let mut sorted: Vec<f64> = e2.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return None;
    }
    let mid = sorted.len() / 2;
    let (_, median, _) = sorted.select_nth_unstable_by(mid, f64::total_cmp);
    let sigma = (*median / CHI2_3_MEDIAN).sqrt();
    if !(sigma.is_finite() && sigma > 0.0) {
        return None;
    }
    let c = K * sigma;
    let weights: Vec<f32> = e2
        .iter()
        // A non-finite residual gets no say.
        .map(|&v| {
            if v.is_finite() {
                loss.weight(v.sqrt(), c) as f32
            } else {
                0.0
            }
        })
        .collect();
    let downweighted = weights.iter().filter(|&&w| w < 1.0).count();
    let mean_weight = weights.iter().map(|&w| f64::from(w)).sum::<f64>() / weights.len() as f64;
    Some(Reweighting {
        weights,
        sigma,
        downweighted,
        mean_weight,
    })
}

/// The mean absolute change between two weight lists (an empty list is all ones).
pub fn change(old: &[f32], new: &[f32]) -> f64 {
    if new.is_empty() {
        return 0.0;
    }
    let sum: f64 = new
        .iter()
        .enumerate()
        .map(|(k, &w)| (f64::from(w) - f64::from(old.get(k).copied().unwrap_or(1.0))).abs())
        .sum();
    sum / new.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Gaussian noise of known sigma (three channels) with 5% gross outliers: the scale is the
    /// noise's, the inliers keep weight 1 (but for ~5% of them at the threshold), and the
    /// outliers are weighted down, Cauchy far more than Huber.
    #[test]
    fn the_scale_is_the_noise_and_outliers_are_weighted_down() {
        let mut rng = crate::rng::SplitMix64::new(7);
        let sigma = 2.0;
        let e2: Vec<f64> = (0..20_000)
            .map(|k| {
                let r: [f64; 3] = std::array::from_fn(|_| rng.gaussian() * sigma);
                let e2 = r.iter().map(|v| v * v).sum::<f64>();
                if k % 20 == 0 {
                    e2 + 60.0f64.powi(2)
                } else {
                    e2
                }
            })
            .collect();
        let h = reweight(Loss::Huber, &e2).expect("scale");
        assert!((h.sigma / sigma - 1.0).abs() < 0.05, "sigma {}", h.sigma);
        let inliers_down = (0..e2.len())
            .filter(|k| k % 20 != 0 && h.weights[*k] < 1.0)
            .count() as f64
            / (e2.len() as f64 * 0.95);
        assert!(inliers_down < 0.08, "{inliers_down}");
        let c = reweight(Loss::Cauchy, &e2).expect("scale");
        for k in (0..e2.len()).step_by(20) {
            assert!(h.weights[k] < 0.2, "huber outlier {}", h.weights[k]);
            assert!(c.weights[k] < 0.02, "cauchy outlier {}", c.weights[k]);
        }
        assert_eq!(Loss::None.weight(1e9, 1.0), 1.0);
        assert!(reweight(Loss::Huber, &[0.0; 10]).is_none());
        assert!(reweight(Loss::Huber, &[]).is_none());
        assert_eq!(
            reweight(Loss::Huber, &[4.0, f64::NAN, 4.0]).map(|r| r.weights[1]),
            Some(0.0)
        );
    }

    #[test]
    fn change_is_the_mean_absolute_difference() {
        assert_eq!(change(&[], &[1.0, 0.5]), 0.25);
        assert_eq!(change(&[1.0, 0.5], &[1.0, 0.5]), 0.0);
        assert_eq!(change(&[0.5], &[]), 0.0);
    }

    /// Glints the model has no term for (every 25th observation 60 brighter in every channel,
    /// as an inter-reflection or a lobe the bases lack would make them) pull a least-squares
    /// fit's lamps; Huber's IRLS weighs them down and ends nearer the truth. The sphere (exact
    /// range, 48 frames) with the lamps commanded 6 mm off.
    #[test]
    fn huber_resists_glints_that_pull_least_squares() {
        use crate::fit::fixture::{sphere, SphereSpec};
        use crate::fit::minimize::{Control, Recorder, Silent};
        use crate::fit::options::{Estimate, FitOptions};
        use crate::fit::strategy::{fit, Anchor, Input};
        use crate::geometry::Calibration;
        let s = sphere(&SphereSpec::small(11));
        let mut obs = s.observations.clone();
        for (k, i) in obs.rgb.iter_mut().enumerate() {
            if k % 25 == 7 {
                for c in i.iter_mut() {
                    *c += 60.0;
                }
            }
        }
        let mut in_force = Calibration::IDENTITY;
        in_force.t = [4.0, -3.0, 3.0];
        let worst_light = |loss: Loss| {
            let options = FitOptions {
                estimate: Estimate::Full,
                images: false,
                shadows: false,
                robust: loss,
                ..FitOptions::default()
            };
            let input = Input {
                observations: &obs,
                maps: &s.maps,
                in_force,
                anchor: Anchor::Range,
                warm: None,
            };
            let mut silent = Silent;
            let mut rec = Recorder::new(&mut silent);
            let fitted = fit(&input, &options, &mut rec, &Control::unlimited()).expect("fit");
            let truth = &s.observations.frames;
            let worst = fitted
                .observations
                .frames
                .iter()
                .zip(truth)
                .map(|(a, b)| (a.light.position - b.light.position).norm())
                .fold(0.0f64, f64::max);
            (worst, fitted.robust, fitted.summary.rms)
        };
        let (ls, none, ls_rms) = worst_light(Loss::None);
        let (huber, robust, huber_rms) = worst_light(Loss::Huber);
        println!("worst light: least squares {ls:.3} mm (rms {ls_rms:.3}), huber {huber:.3} mm (rms {huber_rms:.3}) {robust:?}");
        assert!(none.is_none());
        let r = robust.expect("a robust block");
        assert!(r.reweightings >= 1 && r.downweighted > 0, "{r:?}");
        assert!(huber < 0.7 * ls, "huber {huber} vs least squares {ls}");
    }
}
