//! Weight sanity: the pixels whose specular weight stands out from its neighbourhood's, which
//! a smooth surface does not do (a weight fitted to noise, a lobe the pixel barely sees, a
//! highlight held only by bounds). The fit flags them; it does not change them. Pure.

use serde::Serialize;

use super::observations::Observations;
use super::problem::BasisSet;

/// A weight is flagged above this many times its neighbourhood's median.
pub const FACTOR: f64 = 10.0;
/// The neighbourhood's median counts as at least this (the colour gauge puts a basis's median
/// active weight at 1), so that a small weight beside zero ones is not flagged.
pub const FLOOR: f64 = 0.1;
/// Flagged pixels listed in the report at most.
pub const LISTED: usize = 100;

/// report.json's `weight_outliers`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeightOutliers {
    /// The rule, in words.
    pub rule: String,
    /// Pixels flagged (for any specular basis).
    pub count: usize,
    /// The first [`LISTED`] of them, `(u, v)`, in row-major order.
    pub pixels: Vec<(u32, u32)>,
}

/// The pixels of `obs` where some specular basis's weight (`weights`, `P x N` over `set`) is
/// above [`FACTOR`] times the median of its 8-neighbours' in the fit (at least [`FLOOR`]), in
/// absolute value. A pixel without a fitted neighbour is not judged.
pub fn weight_outliers(obs: &Observations, set: &BasisSet, weights: &[f64]) -> WeightOutliers {
    let n = set.len();
    let (w, h) = (obs.width as usize, obs.height as usize);
    let mut index = vec![u32::MAX; w * h];
    for (p, px) in obs.pixels.iter().enumerate() {
        index[px.v as usize * w + px.u as usize] = p as u32;
    }
    let specular: Vec<usize> = (0..n)
        .filter(|&m| set.bases[m].specular.iter().any(|&c| c != 0.0))
        .collect();
    let mut flagged: Vec<(u32, u32)> = Vec::new();
    let mut near = Vec::with_capacity(8);
    for (p, px) in obs.pixels.iter().enumerate() {
        let out = specular.iter().any(|&m| {
            near.clear();
            for dv in -1i64..=1 {
                for du in -1i64..=1 {
                    let (u, v) = (i64::from(px.u) + du, i64::from(px.v) + dv);
                    if (du, dv) == (0, 0) || u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                        continue;
                    }
                    let q = index[v as usize * w + u as usize];
                    if q != u32::MAX {
                        near.push(weights[q as usize * n + m].abs());
                    }
                }
            }
            if near.is_empty() {
                return false;
            }
            near.sort_by(f64::total_cmp);
            let median = near[near.len() / 2].max(FLOOR);
            weights[p * n + m].abs() > FACTOR * median
        });
        if out {
            flagged.push((px.u, px.v));
        }
    }
    flagged.sort_by_key(|&(u, v)| (v, u));
    WeightOutliers {
        rule: format!(
            "a specular weight above {FACTOR} times its 8-neighbours' median (at least {FLOOR}), \
             in absolute value"
        ),
        count: flagged.len(),
        pixels: flagged.into_iter().take(LISTED).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};

    /// The truth's weights (smooth) flag nothing; one weight set 50x its value and one set
    /// below the floor beside zeros are judged as the rule says.
    #[test]
    fn a_weight_ten_times_its_neighbourhoods_is_flagged() {
        let s = sphere(&SphereSpec::small(2));
        let obs = &s.observations;
        let set = &s.truth;
        let n = set.len();
        let mut w = s.truth_weights.clone();
        // The gauge's convention: the median active weight near 1.
        let clean = weight_outliers(obs, set, &w);
        assert_eq!(clean.count, 0, "{clean:?}");
        let p = obs.pixel_count() / 2;
        w[p * n + 3] *= 50.0;
        let one = weight_outliers(obs, set, &w);
        assert_eq!(one.count, 1, "{one:?}");
        assert_eq!(one.pixels, vec![(obs.pixels[p].u, obs.pixels[p].v)]);
        // Below the floor: zero neighbours, a weight of 0.5 is not flagged, 2 is.
        for x in w.iter_mut().skip(3).step_by(n) {
            *x = 0.0;
        }
        w[p * n + 3] = 0.5;
        assert_eq!(weight_outliers(obs, set, &w).count, 0);
        w[p * n + 3] = 2.0;
        assert_eq!(weight_outliers(obs, set, &w).count, 1);
    }
}
