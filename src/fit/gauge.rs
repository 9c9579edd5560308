//! Every gauge of the estimator in one place: the directions of parameter space along which the
//! images do not change, so that the data cannot fix them, and how each is fixed.
//!
//! | gauge | invariance | fixed by |
//! |---|---|---|
//! | colour | `(c s_m, c d_m, w_m / c)` for one basis `m` (`c` of either sign) | during a solve, the colour's largest channel is held ([`BasisSet::anchored`]); after it, [`colour`]: the median weight of each basis with a free colour over the pixels where it is active is +1 (so its colour is positive where most of its weights were negative) |
//! | intensity | `(c eta_h for every h, w / c)` | [`intensity_reference`]: `eta` of the height with most frames is held at its value in force; only ratios are measured |
//! | unused heights | `eta_h` of a height with no frame | held at its value ([`intensity_reference`] leaves it out of the free heights) |
//! | scene scale | `lambda -> c lambda`, `Q -> c Q` (`q -> sqrt(c) q`), `t -> c t + (1 - c) v` about the camera centre `v`; with inverse-square fall-off every lamp is then `c` times further from its points, so also `eta_h -> c² eta_h` for every `h` | without a range prior, after every accepted shape step, [`scene_scale`] puts the mean `lambda` back to the range map's; with one, the range data's absolute scale fixes it (the prior is not invariant) and the rule is not applied; a start from the images (no range data, no prior) is re-scaled after every shape round so that the nearest fitted point keeps the configured object's distance ([`crate::fit::strategy::Anchor`]) |
//!
//! The colour gauge must be held during a solve, not left to the damping: the weights' ridge
//! (part of the objective, see [`crate::fit::linear::Pseudo::penalty`]) is smaller for larger
//! `s` and smaller weights, so along the gauge the objective creeps down for ever (measured:
//! the shape fit spent dozens of iterations growing `s` 3000-fold, each lowering E by 2e-5).
//! The truth comparison applies the after-solve rule to the true weights, so errors compare
//! in one convention. The scene-scale invariance is exact: every point and light moves along its ray
//! from `v`, so every direction is unchanged, and every lamp-to-point distance is `c` times
//! what it was. Without fall-off (eq 18) that is all. With inverse-square fall-off the
//! irradiance drops by `1/c²`, which either the weights (`w -> c² w`) or the intensities
//! (`eta -> c² eta`) can make up. [`scene_scale`] moves the intensities, all heights alike, so
//! the weights, their ridge and the ratios between heights are unchanged and the move stays an
//! exact invariance of the objective (the ridge `rho |w|²` would break one through the
//! weights); the intensity gauge's reference `eta` then takes the new scale, and only ratios
//! are measured anyway.
//!
//! Fall-off adds a near-gauge: the lamps' scale about the object (`Q -> c Q`) changes every
//! distance by about `c`, which the weights absorb as `c²`; only the object's extent (parallax,
//! the fall-off across it) tells the scales apart. Any term that is not invariant under
//! `w -> c² w` pulls along it, which is why the weights' ridge must stay far below the noise
//! ([`crate::fit::linear::weights::TIKHONOV`]).
//!
//! Weakly determined but not a gauge: the lights' distance from the object against a
//! compensating smooth shape change (parallax tells them apart; the range prior ties it too).

use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use nalgebra::Vector3;

use super::problem::BasisSet;

/// The intensity gauge for frames of lamp heights `heights`: the reference height (most
/// frames, lowest index on ties), whose `eta` is held, and the other heights with frames,
/// whose `eta` is free. `None` without a frame.
pub fn intensity_reference(heights: &[usize]) -> Option<(usize, Vec<usize>)> {
    let mut count = [0usize; HEIGHTS];
    for &h in heights {
        if h < HEIGHTS {
            count[h] += 1;
        }
    }
    let reference = (0..HEIGHTS)
        .filter(|&h| count[h] > 0)
        .max_by_key(|&h| (count[h], std::cmp::Reverse(h)))?;
    let free = (0..HEIGHTS)
        .filter(|&h| count[h] > 0 && h != reference)
        .collect();
    Some((reference, free))
}

/// The colour gauge's scale of one basis: the median of its weights `w` over the pixels where
/// it is active, `energy >= 0.1 q95(energy)` (`energy` its column energy per pixel, q95 the
/// 95th percentile); `None` if undefined. A negative median is a scale too: dividing by it
/// makes the weights' median +1 and flips the colour's sign, so a basis whose weights are
/// mostly negative ends with a positive colour (measured before: a paper-size fit's specular
/// colour at -39 with 98% of its weights negative).
pub fn colour_scale(weights: &[f64], energy: &[f64]) -> Option<f64> {
    let mut e: Vec<f64> = energy.iter().copied().filter(|x| x.is_finite()).collect();
    if e.is_empty() {
        return None;
    }
    e.sort_by(f64::total_cmp);
    let q95 = e[((e.len() - 1) as f64 * 0.95).round() as usize];
    if q95.is_nan() || q95 <= 0.0 {
        return None;
    }
    let mut active: Vec<f64> = weights
        .iter()
        .zip(energy)
        .filter(|(w, &en)| w.is_finite() && en >= 0.1 * q95)
        .map(|(w, _)| *w)
        .collect();
    if active.is_empty() {
        return None;
    }
    active.sort_by(f64::total_cmp);
    let med = active[active.len() / 2];
    (med != 0.0).then_some(med)
}

/// Apply the colour gauge to every basis with a free colour; `energy` is the per-pixel,
/// per-basis column energy (`P x N`, scale-free, so either set's will do).
pub fn colour(set: &mut BasisSet, weights: &mut [f64], energy: &[f64]) {
    let n = set.len();
    for m in 0..n {
        let f = set.free[m];
        if !(f.specular || f.diffuse) {
            continue;
        }
        let wm: Vec<f64> = weights.iter().skip(m).step_by(n).copied().collect();
        let em: Vec<f64> = energy.iter().skip(m).step_by(n).copied().collect();
        if let Some(c) = colour_scale(&wm, &em) {
            set.bases[m].specular *= c;
            set.bases[m].diffuse *= c;
            for w in weights.iter_mut().skip(m).step_by(n) {
                *w /= c;
            }
        }
    }
}

/// The scene-scale gauge: move `(lambda, q, t)` (and, under fall-off, `eta`) along the exact
/// invariance about the camera centre `centre` so that the mean `lambda` is `mean0`.
pub fn scene_scale(centre: &Vector3<f64>, mean0: f64, lambda: &mut [f64], calib: &mut Calibration) {
    let mean = lambda.iter().sum::<f64>() / lambda.len().max(1) as f64;
    let c = mean0 / mean;
    if !(c.is_finite() && c > 0.0) || c == 1.0 {
        return;
    }
    for l in lambda.iter_mut() {
        *l *= c;
    }
    let s = c.sqrt();
    for q in &mut calib.q {
        *q *= s;
    }
    for (t, v) in calib.t.iter_mut().zip(centre.iter()) {
        *t = c * *t + (1.0 - c) * v;
    }
    if calib.falloff.is_on() {
        for e in &mut calib.eta {
            *e *= c * c;
        }
    }
}

#[cfg(test)]
mod sign_tests {
    use super::*;

    /// A specular basis fitted with a negative colour and mostly negative weights ends with a
    /// positive colour and a median weight of +1; every product `w s` is unchanged.
    #[test]
    fn a_negative_colour_is_flipped_with_its_weights() {
        let mut set = BasisSet::generic(1);
        set.bases[3].specular = Vector3::new(-39.0, -38.0, -37.0);
        let n = set.len();
        let mut weights = Vec::new();
        let mut energy = Vec::new();
        for p in 0..50 {
            let w = if p % 10 == 0 {
                0.5
            } else {
                -2.0 - 0.01 * p as f64
            };
            weights.extend([100.0, 90.0, 80.0, w]);
            energy.extend([1.0, 1.0, 1.0, 1.0]);
        }
        let before: Vec<f64> = (0..50).map(|p| weights[p * n + 3] * -39.0).collect();
        colour(&mut set, &mut weights, &energy);
        let s = set.bases[3].specular;
        assert!(s.iter().all(|&c| c > 0.0), "{s:?}");
        let w3: Vec<f64> = (0..50).map(|p| weights[p * n + 3]).collect();
        for (p, b) in before.iter().enumerate() {
            assert!((w3[p] * s.x - b).abs() < 1e-9 * b.abs(), "pixel {p}");
        }
        // The old median weight is now +1, and the old majority is positive.
        assert!(w3.iter().any(|&x| (x - 1.0).abs() < 1e-12), "{w3:?}");
        assert_eq!(w3.iter().filter(|&&x| x > 0.0).count(), 45);
        // Diffuse bases (colour held) are left alone.
        assert_eq!(weights[0], 100.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_is_the_most_used_height_and_unused_heights_are_held() {
        assert_eq!(intensity_reference(&[]), None);
        assert_eq!(intensity_reference(&[2, 2, 0, 4, 4]), Some((2, vec![0, 4])));
        assert_eq!(intensity_reference(&[3, 3, 3]), Some((3, vec![])));
    }

    #[test]
    fn colour_gauge_makes_the_active_median_one_and_keeps_the_images() {
        let mut set = BasisSet::generic(1);
        let mut w = vec![1.0, 1.0, 1.0, 4.0, 1.0, 1.0, 1.0, 6.0, 1.0, 1.0, 1.0, 0.0];
        let energy = vec![1.0, 1.0, 1.0, 5.0, 1.0, 1.0, 1.0, 5.0, 1.0, 1.0, 1.0, 0.0];
        let before: Vec<f64> = (0..3)
            .map(|p| w[4 * p + 3] * set.bases[3].specular.x)
            .collect();
        colour(&mut set, &mut w, &energy);
        // Active pixels 0 and 1 (weights 4 and 6): upper median 6.
        assert!((set.bases[3].specular.x - 6.0).abs() < 1e-12);
        let after: Vec<f64> = (0..3)
            .map(|p| w[4 * p + 3] * set.bases[3].specular.x)
            .collect();
        assert_eq!(before, after);
        assert_eq!(w[0], 1.0, "diffuse bases have no free colour");
    }
}
