//! Whether a refined rig calibration is plausible enough to put in force: the calibration loop
//! refuses a fit that moves the rig further than any real drift would, or that the data cannot
//! support (one lamp height, a handful of frames). Measured on images from an independent
//! renderer, a fit whose model lacked the lamps' fall-off moved them 102-276 mm while its RMS
//! fell, and a 2-frame single-height fit put the translation 117 mm off: a lower RMS alone is
//! no evidence. Pure: no I/O.

use nalgebra::Vector3;

use crate::config::CalibrationAcceptanceConfig;
use crate::geometry::Calibration;

/// How far a refined calibration may move from the one in force (`[calibration_acceptance]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    /// Largest relative change of the scale of `Q` (its cube-root determinant).
    pub max_scale_change: f64,
    /// Largest rotation of the refined rig frame against the one in force (degrees).
    pub max_rotation_deg: f64,
    /// Largest translation of the refined rig frame against the one in force (mm).
    pub max_translation_mm: f64,
    /// Each fitted height's `eta` over the one in force must lie in this range.
    pub eta_ratio: (f64, f64),
    /// Fewest lamp heights with frames (one height leaves `eta` and the lamps' vertical
    /// placement unidentified).
    pub min_heights: usize,
    /// Fewest frames.
    pub min_frames: usize,
    /// Largest standard error of a fitted lamp position (mm).
    pub max_light_se_mm: f64,
}

impl From<&CalibrationAcceptanceConfig> for Bounds {
    fn from(c: &CalibrationAcceptanceConfig) -> Bounds {
        Bounds {
            max_scale_change: c.max_scale_change,
            max_rotation_deg: c.max_rotation_deg,
            max_translation_mm: c.max_translation_mm,
            eta_ratio: (1.0 / c.max_eta_factor, c.max_eta_factor),
            min_heights: c.min_heights,
            min_frames: c.min_frames,
            max_light_se_mm: c.max_light_se_mm,
        }
    }
}

impl Default for Bounds {
    /// A rig that drifted between sessions, not one that was rebuilt: the paper-like error
    /// `synth --calibration-error paper` uses (1% scale, 1.5°, 20 mm, eta ±10%) and the hard
    /// one (1.5%, 2.5°, 28 mm, ±15%) pass with room (the config's default).
    fn default() -> Bounds {
        Bounds::from(&CalibrationAcceptanceConfig::default())
    }
}

/// The reasons `fitted` is implausible against `in_force` (empty: plausible), for a fit of
/// `frames_per_height` frames at each height.
pub fn check(
    fitted: &Calibration,
    in_force: &Calibration,
    frames_per_height: &[usize],
    bounds: &Bounds,
) -> Vec<String> {
    let mut why = Vec::new();
    let frames: usize = frames_per_height.iter().sum();
    let heights = frames_per_height.iter().filter(|&&n| n > 0).count();
    if heights < bounds.min_heights {
        why.push(format!(
            "frames at {heights} lamp height(s), at least {} needed",
            bounds.min_heights
        ));
    }
    if frames < bounds.min_frames {
        why.push(format!(
            "{frames} frames, at least {} needed",
            bounds.min_frames
        ));
    }
    // The refined frame against the one in force: l_fit = Q_o l_in + t_o.
    let (qf, qi) = (fitted.scale_rotation(), in_force.scale_rotation());
    let Some(qi_inv) = qi.try_inverse() else {
        why.push("the calibration in force is singular".into());
        return why;
    };
    let qo = qf * qi_inv;
    let det = qo.determinant();
    if !(det.is_finite() && det > 0.0) {
        why.push("the refined scale-rotation is singular or a reflection".into());
        return why;
    }
    let scale = det.cbrt();
    let rotation = qo / scale;
    let cos = ((rotation.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
    let angle = cos.acos().to_degrees();
    let to = Vector3::from(fitted.t) - qo * Vector3::from(in_force.t);
    if (scale - 1.0).abs() > bounds.max_scale_change {
        why.push(format!(
            "scale changes by {:+.1}% (at most ±{:.1}%)",
            100.0 * (scale - 1.0),
            100.0 * bounds.max_scale_change
        ));
    }
    if angle > bounds.max_rotation_deg {
        why.push(format!(
            "rotates by {angle:.2}° (at most {:.2}°)",
            bounds.max_rotation_deg
        ));
    }
    if to.norm() > bounds.max_translation_mm {
        why.push(format!(
            "translates by {:.1} mm (at most {:.1} mm)",
            to.norm(),
            bounds.max_translation_mm
        ));
    }
    let (lo, hi) = bounds.eta_ratio;
    for (h, (&ef, &ei)) in fitted.eta.iter().zip(&in_force.eta).enumerate() {
        let n = frames_per_height.get(h).copied().unwrap_or(0);
        let ratio = ef / ei;
        if n > 0 && !(lo..=hi).contains(&ratio) {
            why.push(format!(
                "eta of height {h} changes by x{ratio:.3} (between x{lo:.3} and x{hi:.3})"
            ));
        }
    }
    why
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scene::{offset_calibration, HARD_OFFSET, PAPER_OFFSET};

    const SPREAD: [usize; 6] = [0, 32, 35, 35, 0, 0];

    #[test]
    fn the_synthetic_offsets_are_plausible_over_many_seeds() {
        let in_force = Calibration {
            q: [0.99, 0.02, -0.03, 0.05],
            t: [5.0, -3.0, 2.0],
            eta: [1.0, 0.9, 1.1, 1.0, 1.2, 0.8],
            ..Calibration::IDENTITY
        };
        for seed in 0..50 {
            for size in [&PAPER_OFFSET, &HARD_OFFSET] {
                let fitted = offset_calibration(seed, &in_force, size);
                let why = check(&fitted, &in_force, &SPREAD, &Bounds::default());
                assert!(why.is_empty(), "seed {seed}: {why:?}");
            }
        }
    }

    #[test]
    fn the_default_bounds_are_the_configs() {
        let b = Bounds::default();
        assert_eq!(
            (b.max_scale_change, b.max_rotation_deg, b.max_translation_mm),
            (0.05, 5.0, 50.0)
        );
        assert_eq!((b.min_heights, b.min_frames), (2, 12));
        assert!((b.eta_ratio.0 - 2.0 / 3.0).abs() < 1e-15 && b.eta_ratio.1 == 1.5);
        let tight = CalibrationAcceptanceConfig {
            max_translation_mm: 10.0,
            max_eta_factor: 1.25,
            ..CalibrationAcceptanceConfig::default()
        };
        let c = Calibration {
            t: [0.0, 12.0, 0.0],
            ..Calibration::IDENTITY
        };
        let why = check(&c, &Calibration::IDENTITY, &SPREAD, &Bounds::from(&tight));
        assert!(
            why.len() == 1 && why[0].contains("at most 10.0 mm"),
            "{why:?}"
        );
        assert!(check(&c, &Calibration::IDENTITY, &SPREAD, &b).is_empty());
        assert_eq!(Bounds::from(&tight).eta_ratio, (0.8, 1.25));
    }

    #[test]
    fn each_bound_names_its_reason() {
        let b = Bounds::default();
        let base = Calibration::IDENTITY;
        let moved = |f: &dyn Fn(&mut Calibration)| {
            let mut c = base;
            f(&mut c);
            check(&c, &base, &SPREAD, &b)
        };
        let far = moved(&|c| c.t = [0.0, 117.0, 0.0]);
        assert_eq!(far.len(), 1);
        assert!(far[0].contains("translates by 117.0 mm"), "{far:?}");
        // 10 degrees about z: q = (cos 5°, 0, 0, sin 5°).
        let (s, c5) = (5f64.to_radians().sin(), 5f64.to_radians().cos());
        let turned = moved(&|c| c.q = [c5, 0.0, 0.0, s]);
        assert!(
            turned.len() == 1 && turned[0].contains("rotates by 10.00°"),
            "{turned:?}"
        );
        let scaled = moved(&|c| c.q = [1.1f64.sqrt(), 0.0, 0.0, 0.0]);
        assert!(
            scaled.len() == 1 && scaled[0].contains("scale changes by +10.0%"),
            "{scaled:?}"
        );
        let bright = moved(&|c| c.eta[2] = 1.8);
        assert!(
            bright.len() == 1 && bright[0].contains("height 2"),
            "{bright:?}"
        );
        // An unused height's eta is not judged.
        assert!(moved(&|c| c.eta[5] = 9.0).is_empty());
        let one_height = check(&base, &base, &[0, 2, 0, 0, 0, 0], &b);
        assert_eq!(one_height.len(), 2, "{one_height:?}");
        assert!(one_height[0].contains("1 lamp height"));
        assert!(one_height[1].contains("2 frames"));
    }
}
