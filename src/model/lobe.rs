//! Layer (b'): the shape of a specular basis' lobe, the factor `L` of
//! `M = eta (d cos beta + s L / cos gamma)`, with its derivatives in the shading quantities and
//! in the basis' `rho`.
//!
//! - [`Lobe::Gaussian`], eq 2: `L = exp(rho alpha^2)`.
//! - [`Lobe::Beckmann`] and [`Lobe::Ggx`]: a Cook-Torrance microfacet lobe,
//!   `L = D^(alpha) F^(v.h) G1(cos beta) G1(cos gamma)`, with
//!   - `D^ = D(alpha) / D(0)`, the distribution normalised to 1 at the mirror direction, so that
//!     `s` keeps eq 2's meaning (the peak's colour, `D(0) = 1 / (pi a^2)` and the `1/4` folded
//!     into it) and `rho` shapes the lobe without scaling it;
//!   - the roughness `a^2 = -1 / rho` (so `rho` stays negative and sharper is more negative, as
//!     in eq 2; for small `alpha` the Beckmann lobe is eq 2's Gaussian with the same `rho`);
//!   - Schlick's Fresnel normalised to its value at normal incidence,
//!     `F^ = 1 + (1/f0 - 1)(1 - v.h)^5` (`f0 = 0.04` for a dielectric of index 1.5; `f0 = 1` is
//!     no Fresnel);
//!   - the separable Smith masking of the distribution (for Beckmann, Walter et al.'s rational
//!     approximation, the one Mitsuba 3 uses).
//!
//! Everything is a function of eq 2's shading quantities alone: with unit `l`, `v` and
//! `h = N[l + v]`, `|l + v| = 2 v.h`, so `cos alpha = n.h = (cos beta + cos gamma) / (2 v.h)`,
//! that is `v.h = (cos beta + cos gamma) / (2 cos alpha)`. With `t = tan^2 alpha`:
//! - Beckmann `D^ = (1 + t)^2 exp(rho t)`; GGX `D^ = ((1 + t) / (1 - rho t))^2`;
//! - `v.h = (cos beta + cos gamma) sqrt(1 + t) / 2`.
//!
//! So the shape, light and calibration derivatives chain through [`super::shading`] unchanged.
//!
//! The diffuse term has a law too ([`DiffuseLaw`]): eq 2's Lambert `d cos beta`, or a diffuse
//! body under a dielectric coat (glaze, plastic; Mitsuba's `roughplastic`), whose light enters
//! and leaves through the coat's Fresnel transmittance: `d cos beta T(cos beta) T(cos gamma)`.
//! `T(cos gamma)` depends on the pixel alone (the camera is fixed), so the pixel's weights carry
//! it; Schlick's `T(c) / T(1) = 1 - (1 - c)^5` is what remains, the same for every `f0`.

use serde::{Deserialize, Serialize};

use super::shading::Shading;

/// Schlick's reflectance at normal incidence of a dielectric of refractive index 1.5 (glaze,
/// plastic): `((1.5 - 1) / (1.5 + 1))^2`.
pub const DIELECTRIC_F0: f64 = 0.04;

/// The lobe of a specular basis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lobe {
    /// Eq 2's `exp(rho alpha^2)`.
    #[default]
    Gaussian,
    /// Cook-Torrance with the Beckmann distribution; `f0` Schlick's reflectance at normal
    /// incidence.
    Beckmann {
        /// In `(0, 1]`.
        f0: f64,
    },
    /// Cook-Torrance with the GGX (Trowbridge-Reitz) distribution.
    Ggx {
        /// In `(0, 1]`.
        f0: f64,
    },
}

impl Lobe {
    /// The name used by the CLI, the config and report.json: `gaussian`, `beckmann`, `ggx`.
    pub fn name(&self) -> &'static str {
        match self {
            Lobe::Gaussian => "gaussian",
            Lobe::Beckmann { .. } => "beckmann",
            Lobe::Ggx { .. } => "ggx",
        }
    }

    /// The lobe called `name` (see [`Lobe::name`]) with Fresnel `f0` (unused by the Gaussian).
    pub fn from_name(name: &str, f0: f64) -> Result<Lobe, String> {
        let kind = match name {
            "gaussian" => LobeKind::Gaussian,
            "beckmann" => LobeKind::Beckmann,
            "ggx" => LobeKind::Ggx,
            other => {
                return Err(format!(
                    "unknown lobe {other:?} (expected gaussian, beckmann or ggx)"
                ))
            }
        };
        let lobe = kind.with_f0(f0);
        lobe.validate()?;
        Ok(lobe)
    }

    /// Schlick's `f0`, for a microfacet lobe.
    pub fn f0(&self) -> Option<f64> {
        match *self {
            Lobe::Gaussian => None,
            Lobe::Beckmann { f0 } | Lobe::Ggx { f0 } => Some(f0),
        }
    }

    /// Whether this is eq 2's Gaussian (for `skip_serializing_if`, so files written before
    /// the microfacet lobes existed read and write back unchanged).
    pub fn is_gaussian(&self) -> bool {
        *self == Lobe::Gaussian
    }

    /// `f0` in `(0, 1]`; the reason otherwise.
    pub fn validate(&self) -> Result<(), String> {
        match self.f0() {
            Some(f0) if !(f0 > 0.0 && f0 <= 1.0) => {
                Err(format!("lobe f0 must be in (0, 1], not {f0}"))
            }
            _ => Ok(()),
        }
    }
}

/// The diffuse term's dependence on the light: `d f(cos beta)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DiffuseLaw {
    /// Eq 2: `f = cos beta`.
    #[default]
    Lambert,
    /// Under a dielectric coat: `f = cos beta (1 - (1 - cos beta)^5)` (see the module docs).
    Fresnel,
}

impl DiffuseLaw {
    /// `f(cos beta)` and `df / d cos beta`.
    #[inline]
    pub fn factor(self, cos_beta: f64) -> (f64, f64) {
        match self {
            DiffuseLaw::Lambert => (cos_beta, 1.0),
            DiffuseLaw::Fresnel => {
                let x = 1.0 - cos_beta;
                let x4 = (x * x) * (x * x);
                let t = 1.0 - x4 * x;
                (cos_beta * t, t + 5.0 * cos_beta * x4)
            }
        }
    }

    /// `f(cos beta)`.
    #[inline]
    pub fn value(self, cos_beta: f64) -> f64 {
        match self {
            DiffuseLaw::Lambert => cos_beta,
            DiffuseLaw::Fresnel => self.factor(cos_beta).0,
        }
    }

    /// The name used by the CLI and report.json.
    pub fn name(&self) -> &'static str {
        match self {
            DiffuseLaw::Lambert => "lambert",
            DiffuseLaw::Fresnel => "fresnel",
        }
    }

    /// Whether this is eq 2's Lambert (for `skip_serializing_if`).
    pub fn is_lambert(&self) -> bool {
        *self == DiffuseLaw::Lambert
    }
}

/// A lobe's kind, without its parameters: what the CLI, the config and a fit's options name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LobeKind {
    /// [`Lobe::Gaussian`].
    #[default]
    Gaussian,
    /// [`Lobe::Beckmann`].
    Beckmann,
    /// [`Lobe::Ggx`].
    Ggx,
}

impl LobeKind {
    /// [`Lobe::name`].
    pub fn name(self) -> &'static str {
        self.with_f0(1.0).name()
    }

    /// Whether this is eq 2's Gaussian (for `skip_serializing_if`).
    pub fn is_gaussian(&self) -> bool {
        *self == LobeKind::Gaussian
    }

    /// The lobe of this kind with Schlick's `f0` (unused by the Gaussian).
    pub fn with_f0(self, f0: f64) -> Lobe {
        match self {
            LobeKind::Gaussian => Lobe::Gaussian,
            LobeKind::Beckmann => Lobe::Beckmann { f0 },
            LobeKind::Ggx => Lobe::Ggx { f0 },
        }
    }
}

/// `L` and its derivatives at one observation.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LobeFactor {
    /// `L`.
    pub value: f64,
    /// `dL / d cos beta`.
    pub d_cos_beta: f64,
    /// `dL / d cos gamma`.
    pub d_cos_gamma: f64,
    /// `dL / d alpha^2`.
    pub d_alpha2: f64,
    /// `dL / d rho`.
    pub d_rho: f64,
}

/// `L` alone.
#[inline]
pub fn lobe_value(lobe: Lobe, rho: f64, s: &Shading) -> f64 {
    match lobe {
        Lobe::Gaussian => (rho * s.alpha2).exp(),
        _ => lobe_factor(lobe, rho, s).value,
    }
}

/// `L` and its derivatives (see the module docs for the formulas).
#[inline]
pub fn lobe_factor(lobe: Lobe, rho: f64, s: &Shading) -> LobeFactor {
    let (cb, cg, q) = (s.cos_beta, s.cos_gamma, s.alpha2);
    let (ggx, f0) = match lobe {
        Lobe::Gaussian => {
            let e = (rho * q).exp();
            return LobeFactor {
                value: e,
                d_cos_beta: 0.0,
                d_cos_gamma: 0.0,
                d_alpha2: rho * e,
                d_rho: q * e,
            };
        }
        Lobe::Beckmann { f0 } => (false, f0),
        Lobe::Ggx { f0 } => (true, f0),
    };
    let alpha = q.abs().sqrt();
    if q >= std::f64::consts::FRAC_PI_2.powi(2) {
        // The half vector below the surface: no microfacet faces it.
        return LobeFactor::default();
    }
    // t = tan^2 alpha and dt/d alpha^2 = (tan alpha / alpha) (1 + t), stable at alpha -> 0;
    // continued analytically below alpha^2 = 0 (tan^2 of an imaginary angle is -tanh^2), which
    // no observation reaches but keeps the lobe smooth through the mirror direction.
    let (t, tan_over_alpha) = if alpha < 1e-4 {
        (q * (1.0 + q * (2.0 / 3.0)), 1.0 + q / 3.0)
    } else if q > 0.0 {
        let tan = alpha.tan();
        (tan * tan, tan / alpha)
    } else {
        let tanh = alpha.tanh();
        (-tanh * tanh, tanh / alpha)
    };
    let dt_dq = tan_over_alpha * (1.0 + t);

    // D^(t, rho).
    let k = -rho; // 1 / a^2
    let (d, d_t, d_rho) = if ggx {
        let ratio = (1.0 + t) / (1.0 + k * t);
        let d = ratio * ratio;
        (
            d,
            2.0 * d * (1.0 / (1.0 + t) - k / (1.0 + k * t)),
            2.0 * d * t / (1.0 + k * t),
        )
    } else {
        let d = (1.0 + t) * (1.0 + t) * (rho * t).exp();
        (d, d * (2.0 / (1.0 + t) + rho), d * t)
    };

    // F^(v.h), v.h = (cb + cg) sqrt(1 + t) / 2.
    let root = (1.0 + t).sqrt();
    let vh = 0.5 * (cb + cg) * root;
    let c_f = 1.0 / f0 - 1.0;
    let x = 1.0 - vh;
    let x4 = (x * x) * (x * x);
    let fr = 1.0 + c_f * x4 * x;
    let fr_vh = -5.0 * c_f * x4;
    let vh_cos = 0.5 * root; // d v.h / d cb = d v.h / d cg
    let vh_t = 0.25 * (cb + cg) / root;

    // Smith masking.
    let (gb, gb_x, gb_rho) = smith_g1(ggx, cb, k);
    let (gg, gg_x, gg_rho) = smith_g1(ggx, cg, k);
    let g = gb * gg;

    let value = d * fr * g;
    LobeFactor {
        value,
        d_cos_beta: d * (fr_vh * vh_cos * g + fr * gb_x * gg),
        d_cos_gamma: d * (fr_vh * vh_cos * g + fr * gb * gg_x),
        d_alpha2: (d_t * fr + d * fr_vh * vh_t) * g * dt_dq,
        d_rho: fr * (d_rho * g + d * (gb_rho * gg + gb * gg_rho)),
    }
}

/// Smith's `G1` at `cos theta = x` for `1 / a^2 = k`, with `dG1/dx` and `dG1/drho`
/// (`rho = -k`).
#[inline]
fn smith_g1(ggx: bool, x: f64, k: f64) -> (f64, f64, f64) {
    let s2 = 1.0 - x * x;
    if s2 <= 0.0 {
        return (1.0, 0.0, 0.0);
    }
    if ggx {
        // G1 = 2x / (x + r), r = sqrt(x^2 + a^2 (1 - x^2)).
        let a2 = 1.0 / k;
        let r = (x * x + a2 * s2).sqrt();
        let den = (x + r) * (x + r);
        let r_x = x * (1.0 - a2) / r;
        let r_a2 = 0.5 * s2 / r;
        let g = 2.0 * x / (x + r);
        // d a^2 / d rho = 1 / rho^2 = a^4.
        (
            g,
            2.0 * (r - x * r_x) / den,
            -2.0 * x * r_a2 / den * (a2 * a2),
        )
    } else {
        // c = x / (a sqrt(1 - x^2)); G1 = (3.535 c + 2.181 c^2) / (1 + 2.276 c + 2.577 c^2)
        // below c = 1.6, else 1 (where the two meet to 4 digits).
        let c = x * (k / s2).sqrt();
        if c >= 1.6 {
            return (1.0, 0.0, 0.0);
        }
        let p = c * (3.535 + 2.181 * c);
        let qd = 1.0 + c * (2.276 + 2.577 * c);
        let g = p / qd;
        let g_c = ((3.535 + 4.362 * c) * qd - p * (2.276 + 5.154 * c)) / (qd * qd);
        let c_x = k.sqrt() / (s2 * s2.sqrt());
        let c_rho = -0.5 * c / k;
        (g, g_c * c_x, g_c * c_rho)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::{assert_gradient, SeededRng};
    use nalgebra::Vector3;

    fn at(p: &[f64]) -> Shading {
        Shading {
            cos_beta: p[0],
            cos_gamma: p[1],
            alpha2: p[2],
        }
    }

    fn check(lobe: Lobe, rho: f64, s: Shading) {
        let f = lobe_factor(lobe, rho, &s);
        assert!((f.value - lobe_value(lobe, rho, &s)).abs() <= 1e-15 * f.value.abs());
        let by_shading = |p: &[f64]| Vector3::repeat(lobe_value(lobe, rho, &at(p)));
        let x = s.as_vector();
        for (j, (name, want)) in [
            ("dL/dcos_beta", f.d_cos_beta),
            ("dL/dcos_gamma", f.d_cos_gamma),
            ("dL/dalpha2", f.d_alpha2),
        ]
        .into_iter()
        .enumerate()
        {
            let one = |p: &[f64]| {
                let mut y = x;
                y[j] = p[0];
                by_shading(y.as_slice())
            };
            assert_gradient(
                &format!("{} {name} at {s:?}", lobe.name()),
                one,
                &[x[j]],
                &[Vector3::repeat(want)],
                // The lobe varies over 1/|rho| in alpha^2, over 1 in the cosines.
                if j == 2 { 2e-4 / rho.abs() } else { 1e-5 },
            );
        }
        let by_rho = |p: &[f64]| Vector3::repeat(lobe_value(lobe, p[0], &s));
        assert_gradient(
            &format!("{} dL/drho at {s:?}", lobe.name()),
            by_rho,
            &[rho],
            &[Vector3::repeat(f.d_rho)],
            1e-6 * rho.abs(),
        );
    }

    #[test]
    fn gradients_at_random_and_hard_points() {
        let mut rng = SeededRng::new(5);
        let lobes = [
            Lobe::Gaussian,
            Lobe::Beckmann { f0: 0.04 },
            Lobe::Ggx { f0: 0.04 },
            Lobe::Ggx { f0: 1.0 },
        ];
        for lobe in lobes {
            for rho in [-400.0, -69.4, -25.0, -2.0] {
                for alpha2 in [0.0, 2e-12, 1e-4, 0.01, 0.3] {
                    for cos_gamma in [0.12, 0.5, 0.97] {
                        let s = Shading {
                            cos_beta: rng.uniform(0.06, 0.99),
                            cos_gamma,
                            alpha2,
                        };
                        check(lobe, rho, s);
                    }
                }
            }
        }
    }

    #[test]
    fn the_diffuse_laws_derivatives_and_limits() {
        for law in [DiffuseLaw::Lambert, DiffuseLaw::Fresnel] {
            for cb in [0.051, 0.2, 0.5, 0.9, 0.999] {
                let (f, df) = law.factor(cb);
                assert_eq!(f, law.value(cb));
                assert_gradient(
                    law.name(),
                    |p: &[f64]| Vector3::repeat(law.value(p[0])),
                    &[cb],
                    &[Vector3::repeat(df)],
                    1e-6,
                );
            }
        }
        // Head-on the coat changes nothing; at grazing light it takes a third.
        let f = |c: f64| DiffuseLaw::Fresnel.value(c) / c;
        assert!((f(1.0) - 1.0).abs() < 1e-15);
        assert!((f(0.2) - (1.0 - 0.8f64.powi(5))).abs() < 1e-15 && f(0.2) < 0.68);
    }

    #[test]
    fn the_beckmann_lobe_is_eq_2s_gaussian_near_the_mirror_direction() {
        // Without Fresnel and masking (head-on, f0 = 1), D^ = (1 + t)^2 exp(rho t) with
        // t = tan^2 alpha = alpha^2 + O(alpha^4).
        let rho = -50.0;
        for alpha in [0.0f64, 0.01, 0.05] {
            let s = Shading {
                cos_beta: 1.0,
                cos_gamma: 1.0,
                alpha2: alpha * alpha,
            };
            let b = lobe_value(Lobe::Beckmann { f0: 1.0 }, rho, &s);
            let g = lobe_value(Lobe::Gaussian, rho, &s);
            assert!((b - g).abs() <= 0.05 * g, "alpha {alpha}: {b} vs {g}");
        }
        let peak = Shading {
            cos_beta: 1.0,
            cos_gamma: 1.0,
            alpha2: 0.0,
        };
        for lobe in [Lobe::Beckmann { f0: 0.04 }, Lobe::Ggx { f0: 0.04 }] {
            assert!((lobe_value(lobe, rho, &peak) - 1.0).abs() < 1e-12);
        }
    }

    /// Mitsuba 3's `roughconductor` (`tools/mitsuba_lobes.py` wrote the values): without Fresnel
    /// its `f cos theta_o = D G / (4 cos gamma)` is the lobe times `D(0) / 4 = 1 / (4 pi a^2)`
    /// to f32 precision; with a dielectric's exact Fresnel, Schlick's approximation stays within
    /// 25% (its largest error, at `v.h` near 0.5).
    #[test]
    fn the_microfacet_lobes_match_mitsubas_roughconductor() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/mitsuba-lobes.json");
        let text = std::fs::read_to_string(path).expect("tests/data/mitsuba-lobes.json");
        let doc: serde_json::Value = serde_json::from_str(&text).expect("fixture JSON");
        let cases = doc["cases"].as_array().expect("cases");
        assert_eq!(cases.len(), 12);
        for case in cases {
            let a = case["alpha"].as_f64().expect("alpha");
            let exact_fresnel = case["fresnel"] == "dielectric";
            let f0 = if exact_fresnel { DIELECTRIC_F0 } else { 1.0 };
            let lobe =
                Lobe::from_name(case["distribution"].as_str().expect("name"), f0).expect("lobe");
            let rho = -1.0 / (a * a);
            let peak = 1.0 / (4.0 * std::f64::consts::PI * a * a);
            let mut worst: f64 = 0.0;
            for sample in case["samples"].as_array().expect("samples") {
                let v3 = |key: &str| {
                    let x: Vec<f64> = sample[key]
                        .as_array()
                        .expect(key)
                        .iter()
                        .map(|c| c.as_f64().expect("coordinate"))
                        .collect();
                    nalgebra::Vector3::new(x[0], x[1], x[2])
                };
                let (light, view) = (v3("light"), v3("view"));
                let h = (light + view).normalize();
                let alpha = h.xy().norm().atan2(h.z);
                let s = Shading {
                    cos_beta: light.z,
                    cos_gamma: view.z,
                    alpha2: alpha * alpha,
                };
                let ours = f0 * peak * lobe_value(lobe, rho, &s) / s.cos_gamma;
                let theirs = sample["f_cos"].as_f64().expect("f_cos");
                worst = worst.max((ours - theirs).abs() / theirs.max(1e-3 * f0 * peak));
            }
            let bound = if exact_fresnel { 0.25 } else { 1e-4 };
            assert!(
                worst < bound,
                "{} a {a} fresnel {}: worst relative error {worst}",
                case["distribution"],
                case["fresnel"]
            );
        }
    }

    #[test]
    fn names_round_trip_and_bad_f0_is_named() {
        for lobe in [
            Lobe::Gaussian,
            Lobe::Beckmann { f0: 0.04 },
            Lobe::Ggx { f0: 0.5 },
        ] {
            assert_eq!(
                Lobe::from_name(lobe.name(), lobe.f0().unwrap_or(1.0)),
                Ok(lobe)
            );
        }
        assert!(Lobe::from_name("phong", 0.04)
            .unwrap_err()
            .contains("phong"));
        assert!(Lobe::from_name("ggx", 0.0).unwrap_err().contains("f0"));
        assert!(Lobe::from_name("ggx", f64::NAN).is_err());
    }
}
