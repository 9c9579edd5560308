//! A synthetic scene: shape, textures, the true bases, the TRUE rig calibration, the noise
//! settings and the seed. Everything a frame depends on except the camera and the rig geometry
//! (which come from the config); pure data, no I/O.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::noise::{domain, key, Stream};
use super::shapes::Shape;
use super::textures::Textures;
use crate::config::{CalibrationError, Config, RangeNoiseKind, SceneKind, SyntheticCameraConfig};
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::Basis;
use crate::model::DIELECTRIC_F0;

/// Standard deviation of the image noise, in 8-bit pixel units (before quantisation).
pub const NOISE_SIGMA: f64 = 2.0;

/// Specular strength `s0` of the main glaze: `s = s0 (1, 1, 1)`.
pub const MAIN_GLAZE_S0: f64 = 0.5;

/// The paper-like calibration error: `|q|^2` (scale), rotation angle, translation length.
pub const PAPER_SCALE: f64 = 1.01;
/// Rotation of the paper-like calibration error (degrees, about a seeded random axis).
pub const PAPER_ROTATION_DEG: f64 = 1.5;
/// Translation of the paper-like calibration error (mm, seeded random direction).
pub const PAPER_TRANSLATION_MM: f64 = 20.0;
/// Relative spread of the per-height intensities (uniform in `1 +- this`).
pub const PAPER_ETA_SPREAD: f64 = 0.1;

/// How the range finder's initial distance map is made (see [`super::range`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct RangeNoise {
    /// Exact, or the paper-like smooth + white error.
    pub kind: RangeNoiseKind,
    /// A few NaN discs (dropouts).
    pub holes: bool,
    /// A few large outliers.
    pub spikes: bool,
}

/// A synthetic scene with its ground truth parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Which scene.
    pub kind: SceneKind,
    /// The seed every random quantity derives from.
    pub seed: u64,
    /// The object.
    pub shape: Shape,
    /// Albedo, specular weight and glaze regions on the object.
    pub textures: Textures,
    /// The true basis models (3 diffuse RGB bases, then one specular basis per glaze).
    pub bases: Vec<Basis>,
    /// The true rig-to-object calibration (eq 17, 18) that places the lights in the renders.
    pub calibration: Calibration,
    /// The calibration in force (the config's): the commanded light positions use it.
    pub calibration_in_force: Calibration,
    /// How `calibration` was made from `calibration_in_force`.
    pub calibration_error: CalibrationError,
    /// Image noise standard deviation (8-bit units, before quantisation).
    pub sigma: f64,
    /// The range finder's error model.
    pub range_noise: RangeNoise,
    /// Whether renders include cast shadows (which the model does not have).
    pub cast_shadows: bool,
}

impl Scene {
    /// The scene described by `spec`, its true calibration derived from `in_force`.
    pub fn new(spec: &SyntheticCameraConfig, in_force: &Calibration) -> Scene {
        Scene::with_rig(spec, in_force, in_force)
    }

    /// The scene described by `spec` whose true calibration derives from `rig` (the simulated
    /// rig's own) while the lights are commanded under `in_force`.
    pub fn with_rig(
        spec: &SyntheticCameraConfig,
        rig: &Calibration,
        in_force: &Calibration,
    ) -> Scene {
        let two_glaze = spec.scene == SceneKind::TwoGlaze;
        let calibration = match spec.calibration_error {
            CalibrationError::None => *rig,
            CalibrationError::Paper => paper_calibration(spec.seed, rig),
            CalibrationError::Hard => offset_calibration(spec.seed, rig, &HARD_OFFSET),
        };
        Scene {
            kind: spec.scene,
            seed: spec.seed,
            shape: Shape::for_scene(spec.scene),
            textures: Textures::new(spec.seed, two_glaze),
            bases: true_bases(spec.seed, two_glaze)
                .into_iter()
                .map(|b| {
                    if b.specular == Vector3::zeros() {
                        b.with_diffuse_law(spec.diffuse_law)
                    } else {
                        b.with_lobe(spec.lobe.with_f0(DIELECTRIC_F0))
                    }
                })
                .collect(),
            calibration,
            calibration_in_force: *in_force,
            calibration_error: spec.calibration_error,
            sigma: NOISE_SIGMA,
            range_noise: RangeNoise {
                kind: spec.range_noise,
                holes: spec.range_holes,
                spikes: spec.range_spikes,
            },
            cast_shadows: spec.cast_shadows,
        }
    }

    /// The scene of `config.camera.synthetic` with the config's calibration in force.
    pub fn from_config(config: &Config) -> Scene {
        let spec = &config.camera.synthetic;
        let in_force = config.calibration();
        let rig = spec
            .rig_calibration
            .as_ref()
            .map_or(in_force, |c| c.calibration());
        Scene::with_rig(spec, &rig, &in_force)
    }

    /// The true object-frame light position of a bulb whose nominal rig-frame position is
    /// `l_rig` (eq 17 with the TRUE calibration).
    pub fn true_light_position(&self, l_rig: Vector3<f64>) -> Vector3<f64> {
        self.calibration.apply(l_rig)
    }
}

/// The true bases: R, G, B diffuse (`d` unit, `s = 0`), then the glazes' specular bases
/// (`d = 0`): the main glaze `s = s0 (1, 1, 1)`, `rho` in [-60, -40]; the second glaze (two-glaze
/// scenes) a warmer, broader lobe, `rho` in [-18, -12].
pub fn true_bases(seed: u64, two_glaze: bool) -> Vec<Basis> {
    let mut s = Stream::new(key(&[seed, domain::BASES]));
    let mut bases = vec![
        Basis::diffuse(Vector3::x()),
        Basis::diffuse(Vector3::y()),
        Basis::diffuse(Vector3::z()),
        Basis::specular(Vector3::repeat(MAIN_GLAZE_S0), s.uniform(-60.0, -40.0)),
    ];
    if two_glaze {
        bases.push(Basis::specular(
            Vector3::new(0.40, 0.34, 0.28),
            s.uniform(-18.0, -12.0),
        ));
    }
    bases
}

/// Hamilton product of quaternions (scalar first): `Q(a * b) = Q(a) Q(b)` for the
/// scale-rotation matrices of eq 17.
pub fn quaternion_product(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [a0, a1, a2, a3] = a;
    let [b0, b1, b2, b3] = b;
    [
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    ]
}

/// The seeded paper-like offset composed after `in_force`: `l_true = Q_e (Q_f l + t_f) + t_e`
/// with `|q_e|^2 = 1.01`, a 1.5 degree rotation about a random axis, `|t_e| = 20 mm` in a random
/// direction; `eta_h = eta_f,h (1 + u_h)`, `u_h` uniform in `[-0.1, 0.1]`.
pub fn paper_calibration(seed: u64, in_force: &Calibration) -> Calibration {
    offset_calibration(seed, in_force, &PAPER_OFFSET)
}

/// The size of a seeded calibration offset.
#[derive(Debug, Clone, Copy)]
pub struct OffsetSize {
    /// `|q|^2` of the offset.
    pub scale: f64,
    /// Rotation angle (degrees) about a seeded axis.
    pub rotation_deg: f64,
    /// Translation (mm) along a seeded direction.
    pub translation_mm: f64,
    /// Each height's eta is multiplied by `1 + U(-spread, spread)`.
    pub eta_spread: f64,
}

/// `CalibrationError::Paper`.
pub const PAPER_OFFSET: OffsetSize = OffsetSize {
    scale: PAPER_SCALE,
    rotation_deg: PAPER_ROTATION_DEG,
    translation_mm: PAPER_TRANSLATION_MM,
    eta_spread: PAPER_ETA_SPREAD,
};

/// `CalibrationError::Hard`: lamps ~37 mm off on the default rig.
pub const HARD_OFFSET: OffsetSize = OffsetSize {
    scale: 1.015,
    rotation_deg: 2.5,
    translation_mm: 28.0,
    eta_spread: 0.15,
};

/// A seeded offset of the given size composed after `in_force`.
pub fn offset_calibration(seed: u64, in_force: &Calibration, size: &OffsetSize) -> Calibration {
    let mut s = Stream::new(key(&[seed, domain::CALIBRATION]));
    let axis = s.unit_vector();
    let half = size.rotation_deg.to_radians() / 2.0;
    let norm = size.scale.sqrt();
    let qe = [
        norm * half.cos(),
        norm * half.sin() * axis.x,
        norm * half.sin() * axis.y,
        norm * half.sin() * axis.z,
    ];
    let te = s.unit_vector() * size.translation_mm;
    let offset = Calibration {
        q: qe,
        t: te.into(),
        eta: [1.0; HEIGHTS],
        falloff: in_force.falloff,
    };
    let mut eta = in_force.eta;
    for e in &mut eta {
        *e *= 1.0 + s.uniform(-size.eta_spread, size.eta_spread);
    }
    Calibration {
        q: quaternion_product(qe, in_force.q),
        t: offset.apply(Vector3::from(in_force.t)).into(),
        eta,
        falloff: in_force.falloff,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_calibration_has_the_stated_size_and_composes() {
        let in_force = Calibration {
            q: [0.99, 0.02, -0.03, 0.05],
            t: [5.0, -3.0, 2.0],
            eta: [1.0, 0.9, 1.1, 1.0, 1.2, 0.8],
            ..Calibration::IDENTITY
        };
        for seed in 0..20 {
            let id = paper_calibration(seed, &Calibration::IDENTITY);
            let n2: f64 = id.q.iter().map(|v| v * v).sum();
            assert!((n2 - 1.01).abs() < 1e-12);
            let angle = 2.0 * (id.q[0] / n2.sqrt()).acos().to_degrees();
            assert!((angle - 1.5).abs() < 1e-9, "{angle}");
            assert!((Vector3::from(id.t).norm() - 20.0).abs() < 1e-9);
            assert!(id.eta.iter().all(|e| (0.9..=1.1).contains(e)));
            // A light 600 mm away moves by ~ 6 (scale) + 16 (rotation) + 20 (translation) mm.
            let l = Vector3::new(500.0, 100.0, 300.0);
            let moved = (id.apply(l) - l).norm();
            assert!(moved > 5.0 && moved < 45.0, "{moved}");
            // Composition: the offset applied after the calibration in force.
            let composed = paper_calibration(seed, &in_force);
            let want = id.apply(in_force.apply(l));
            assert!((composed.apply(l) - want).norm() < 1e-9);
            for h in 0..HEIGHTS {
                assert!((composed.eta[h] / in_force.eta[h] - id.eta[h]).abs() < 1e-12);
            }
        }
        assert_ne!(
            paper_calibration(1, &Calibration::IDENTITY),
            paper_calibration(2, &Calibration::IDENTITY)
        );
    }

    #[test]
    fn bases_follow_the_glaze_rules() {
        let one = true_bases(5, false);
        assert_eq!(one.len(), 4);
        for (m, b) in one.iter().take(3).enumerate() {
            assert_eq!(b.specular, Vector3::zeros());
            assert_eq!(b.diffuse[m], 1.0);
            assert_eq!(b.diffuse.sum(), 1.0);
        }
        assert!((-60.0..=-40.0).contains(&one[3].rho));
        assert_eq!(one[3].diffuse, Vector3::zeros());
        let two = true_bases(5, true);
        assert_eq!(two.len(), 5);
        assert!(two[4].rho > -18.0 && two[4].rho < -12.0 && two[4].specular != two[3].specular);
        assert!(two.iter().all(|b| b.validate().is_ok()));
    }
}
