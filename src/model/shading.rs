//! Layer (a): the three shading quantities of eq 2 for one surface point, one camera and one
//! light — `cos(beta)`, `cos(gamma)` and `alpha^2` — with their gradients with respect to the
//! normal `n`, the surface point `x` and the light position `l`.
//!
//! Definitions (`N[.]` normalises): `cos beta = n . N[l - x]`, `cos gamma = n . N[v - x]`,
//! `cos alpha = n . N[N[l - x] + N[v - x]]`, `alpha = acos(cos alpha)` in `[0, pi]`.
//!
//! # Unlit and grazing observations
//! Eq 2 is not smooth where `cos beta` changes sign (the light passes the horizon) and diverges
//! as `cos gamma -> 0` (the `1 / cos gamma` of the specular term). The rule: observations are
//! **selected once**, before a fit (and possibly again between outer iterations, never inside a
//! line search), by [`usable`]: `cos beta > COS_BETA_MIN` and `cos gamma > COS_GAMMA_MIN`. Within
//! the selected set the model is used exactly as written, with no clamping of `cos beta` at zero
//! and no guard on `cos gamma`, so the objective is a fixed sum of smooth terms whose derivatives
//! are the ones below. A solver step that pushes a selected observation past `cos gamma = 0`
//! shows up as a non-finite or huge cost and must be rejected by the line search.
//!
//! # `alpha` near zero
//! `alpha` is computed as `atan2(|n x h|, n . h)` (with `h` the unit half vector), accurate to
//! full precision at `alpha -> 0`, where `acos` of a rounded `cos alpha` loses half the digits; it
//! needs no clamp of `|cos alpha| <= 1`. The derivative `d alpha^2 / d cos alpha = -2 alpha /
//! sin alpha` is evaluated with the series `-2 (1 + alpha^2/6 + 7 alpha^4/360)` below
//! `alpha = 1e-3`, so it is `-2` (not NaN) at `cos alpha = 1` exactly.
//!
//! # Normal gradients
//! Eq 2 only ever sees unit normals, so `d_n` is the derivative with respect to `n` moving on the
//! unit sphere: each row is projected onto the plane orthogonal to `n`. Chained with the normal
//! layer (whose `dn/dlambda` are orthogonal to `n`) this gives the full derivative.

use nalgebra::{Matrix3, Vector3};

/// Observations with `cos beta` at or below this are unlit (or nearly so) and not used.
pub const COS_BETA_MIN: f64 = 0.05;
/// Observations with `cos gamma` at or below this are grazing views and not used.
pub const COS_GAMMA_MIN: f64 = 0.1;

/// The selection rule for observations (see the module docs): lit and not grazing.
#[inline]
pub fn usable(cos_beta: f64, cos_gamma: f64) -> bool {
    cos_beta > COS_BETA_MIN && cos_gamma > COS_GAMMA_MIN
}

/// The shading quantities of eq 2 for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shading {
    /// `n . N[l - x]`: the diffuse foreshortening.
    pub cos_beta: f64,
    /// `n . N[v - x]`: the view foreshortening (divides the specular term).
    pub cos_gamma: f64,
    /// `alpha^2`, alpha the angle between the normal and the half vector.
    pub alpha2: f64,
}

impl Shading {
    /// `(cos beta, cos gamma, alpha^2)` as a vector: the row order of [`ShadingJacobian`].
    #[inline]
    pub fn as_vector(&self) -> Vector3<f64> {
        Vector3::new(self.cos_beta, self.cos_gamma, self.alpha2)
    }

    /// [`usable`] applied to this observation.
    #[inline]
    pub fn usable(&self) -> bool {
        usable(self.cos_beta, self.cos_gamma)
    }
}

/// [`Shading`] with its derivatives. Each matrix has rows `(cos beta, cos gamma, alpha^2)` and
/// columns the three coordinates of the variable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShadingJacobian {
    /// The values.
    pub value: Shading,
    /// With respect to the unit normal (tangent-projected, see the module docs).
    pub d_n: Matrix3<f64>,
    /// With respect to the surface point `x`.
    pub d_x: Matrix3<f64>,
    /// With respect to the light position `l` (the `cos gamma` row is zero).
    pub d_l: Matrix3<f64>,
}

/// `alpha / sin(alpha)` for `alpha = atan2(s, c)` in `[0, pi)`, stable at 0 (`sin alpha` is
/// `s / |(s, c)|`, so no `sin` is evaluated).
#[inline]
fn alpha_over_sin(alpha: f64, s: f64, c: f64) -> f64 {
    if alpha < 1e-3 {
        let a2 = alpha * alpha;
        1.0 + a2 * (1.0 / 6.0 + a2 * (7.0 / 360.0))
    } else {
        alpha * s.hypot(c) / s
    }
}

/// `atan2(y, x)` for `y >= 0`: an angle in `[0, pi]`, within about an ulp of [`f64::atan2`]
/// (Cephes' `atan`: a range reduction and a rational approximation) at a fraction of its cost
/// (glibc's `atan2` was ~9% of a shape fit's time). NaN in, NaN out.
#[inline]
pub fn angle(y: f64, x: f64) -> f64 {
    const P: [f64; 5] = [
        -8.750_608_600_031_904e-1,
        -1.615_753_718_733_365e1,
        -7.500_855_792_314_705e1,
        -1.228_866_684_490_136e2,
        -6.485_021_904_942_025e1,
    ];
    const Q: [f64; 5] = [
        2.485_846_490_142_306e1,
        1.650_270_098_316_988e2,
        4.328_810_604_912_903e2,
        4.853_903_996_359_137e2,
        1.945_506_571_482_614e2,
    ];
    const TAN_3PI_8: f64 = 2.414_213_562_373_095;
    // pi/2 = FRAC_PI_2 + MOREBITS to twice the precision.
    const MOREBITS: f64 = 6.123_233_995_736_766e-17;
    // atan(t), t >= 0.
    let atan = |t: f64| -> f64 {
        let (base, t, extra) = if t > TAN_3PI_8 {
            (std::f64::consts::FRAC_PI_2, -1.0 / t, MOREBITS)
        } else if t <= 0.66 {
            (0.0, t, 0.0)
        } else {
            (
                std::f64::consts::FRAC_PI_4,
                (t - 1.0) / (t + 1.0),
                0.5 * MOREBITS,
            )
        };
        let z = t * t;
        let p = P.iter().fold(0.0, |acc, &c| acc * z + c);
        let q = Q.iter().fold(1.0, |acc, &c| acc * z + c);
        base + (t * (z * p / q) + t + extra)
    };
    if x > 0.0 {
        atan(y / x)
    } else if x == 0.0 {
        if y > 0.0 {
            std::f64::consts::FRAC_PI_2
        } else {
            0.0
        }
    } else {
        std::f64::consts::PI - atan(y / -x)
    }
}

/// The shading values only (for `predict`).
#[inline]
pub fn shading(n: &Vector3<f64>, x: &Vector3<f64>, v: &Vector3<f64>, l: &Vector3<f64>) -> Shading {
    let lh = (l - x).normalize();
    let vh = (v - x).normalize();
    let hh = (lh + vh).normalize();
    let ca = n.dot(&hh);
    let alpha = angle(n.cross(&hh).norm(), ca);
    Shading {
        cos_beta: n.dot(&lh),
        cos_gamma: n.dot(&vh),
        alpha2: alpha * alpha,
    }
}

/// The shading values and their derivatives with respect to `n`, `x` and `l` (`v` is fixed).
///
/// `n` must be a unit vector. Undefined (NaN) only where `l = x`, `v = x`, or the light is
/// exactly opposite the view (`N[l - x] = -N[v - x]`), all far outside the usable set.
#[inline]
pub fn shading_jacobian(
    n: &Vector3<f64>,
    x: &Vector3<f64>,
    v: &Vector3<f64>,
    l: &Vector3<f64>,
) -> ShadingJacobian {
    let lv = l - x;
    let l_len = lv.norm();
    let lh = lv / l_len;
    let vv = v - x;
    let v_len = vv.norm();
    let vh = vv / v_len;
    let h = lh + vh;
    let h_len = h.norm();
    let hh = h / h_len;

    let cb = n.dot(&lh);
    let cg = n.dot(&vh);
    let ca = n.dot(&hh);
    let sa = n.cross(&hh).norm();
    let alpha = angle(sa, ca);
    // d alpha^2 / d cos alpha
    let k = -2.0 * alpha_over_sin(alpha, sa, ca);

    // Gradients of the cosines; unit-vector derivative d N[a]/da = (I - a^ a^T) / |a|.
    let cb_l = (n - lh * cb) / l_len;
    let cg_x = -(n - vh * cg) / v_len;
    let g_h = (n - hh * ca) / h_len; // d cos alpha / d h
    let ca_l = (g_h - lh * lh.dot(&g_h)) / l_len;
    let ca_x = -ca_l - (g_h - vh * vh.dot(&g_h)) / v_len;
    // Tangent-projected normal gradients.
    let cb_n = lh - n * cb;
    let cg_n = vh - n * cg;
    let ca_n = hh - n * ca;

    let d_n = Matrix3::from_rows(&[cb_n.transpose(), cg_n.transpose(), (ca_n * k).transpose()]);
    let d_x = Matrix3::from_rows(&[
        (-cb_l).transpose(),
        cg_x.transpose(),
        (ca_x * k).transpose(),
    ]);
    let d_l = Matrix3::from_rows(&[
        cb_l.transpose(),
        Vector3::zeros().transpose(),
        (ca_l * k).transpose(),
    ]);
    ShadingJacobian {
        value: Shading {
            cos_beta: cb,
            cos_gamma: cg,
            alpha2: alpha * alpha,
        },
        d_n,
        d_x,
        d_l,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::{assert_gradient, SeededRng};

    fn v3(p: &[f64]) -> Vector3<f64> {
        Vector3::new(p[0], p[1], p[2])
    }

    fn cols(m: &Matrix3<f64>) -> Vec<Vector3<f64>> {
        (0..3).map(|j| m.column(j).into_owned()).collect()
    }

    /// Check all three gradient blocks at one configuration.
    fn check_all(n: Vector3<f64>, x: Vector3<f64>, v: Vector3<f64>, l: Vector3<f64>) {
        let j = shading_jacobian(&n, &x, &v, &l);
        let plain = shading(&n, &x, &v, &l);
        assert!((plain.as_vector() - j.value.as_vector()).amax() < 1e-15);
        let fd_n = |p: &[f64]| shading(&v3(p).normalize(), &x, &v, &l).as_vector();
        assert_gradient("dS/dn", fd_n, n.as_slice(), &cols(&j.d_n), 1e-4);
        let fd_x = |p: &[f64]| shading(&n, &v3(p), &v, &l).as_vector();
        assert_gradient("dS/dx", fd_x, x.as_slice(), &cols(&j.d_x), 1e-2);
        let fd_l = |p: &[f64]| shading(&n, &x, &v, &v3(p)).as_vector();
        assert_gradient("dS/dl", fd_l, l.as_slice(), &cols(&j.d_l), 1e-2);
    }

    #[test]
    fn gradients_at_random_points() {
        let mut rng = SeededRng::new(3);
        let mut checked = 0;
        while checked < 200 {
            let n = rng.unit_vector();
            let x = Vector3::new(rng.uniform(-50.0, 50.0), rng.uniform(-50.0, 50.0), 0.0);
            let v = x + rng.unit_vector() * rng.uniform(300.0, 900.0);
            let l = x + rng.unit_vector() * rng.uniform(300.0, 900.0);
            let s = shading(&n, &x, &v, &l);
            if s.cos_beta > 0.0 && s.cos_gamma > 0.05 {
                check_all(n, x, v, l);
                checked += 1;
            }
        }
    }

    /// A configuration whose half vector is exactly +z: light and camera mirror-symmetric.
    fn mirror() -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        (
            Vector3::zeros(),
            Vector3::new(-300.0, 0.0, 400.0),
            Vector3::new(300.0, 0.0, 400.0),
        )
    }

    #[test]
    fn alpha_exactly_zero_is_finite_with_derivative_minus_two() {
        let (x, v, l) = mirror();
        let n = Vector3::z();
        let j = shading_jacobian(&n, &x, &v, &l);
        assert_eq!(j.value.alpha2, 0.0);
        assert!(j
            .d_n
            .iter()
            .chain(j.d_x.iter())
            .chain(j.d_l.iter())
            .all(|v| v.is_finite()));
        assert_eq!(alpha_over_sin(0.0, 0.0, 1.0), 1.0);
        check_all(n, x, v, l);
    }

    #[test]
    fn alpha_near_zero() {
        // cos alpha = 1 - 1e-12: tilt the normal by alpha = sqrt(2e-12) about y.
        let (x, v, l) = mirror();
        let a = (2e-12f64).sqrt();
        let n = Vector3::new(a.sin(), 0.0, a.cos());
        let j = shading_jacobian(&n, &x, &v, &l);
        assert!(
            (j.value.alpha2 - 2e-12).abs() < 1e-20,
            "alpha2 = {}",
            j.value.alpha2
        );
        check_all(n, x, v, l);
        // Either side of the series switch-over agrees.
        let at = |a: f64| alpha_over_sin(a, a.sin(), a.cos());
        let (below, above) = (at(1e-3 - 1e-12), at(1e-3 + 1e-12));
        assert!((below - above).abs() < 1e-15);
    }

    #[test]
    fn angle_agrees_with_atan2_to_an_ulp_or_two() {
        let mut rng = SeededRng::new(11);
        let mut worst = 0.0f64;
        for i in 0..200_000 {
            // Magnitudes over many decades, both signs of x.
            let y = rng.uniform(0.0, 1.0) * 10f64.powi(-(i % 12));
            let x = rng.uniform(-1.0, 1.0) * 10f64.powi(-(i % 7));
            let (got, want) = (angle(y, x), y.atan2(x));
            worst = worst.max((got - want).abs() / want.max(f64::MIN_POSITIVE));
        }
        assert!(worst <= 4.0 * f64::EPSILON, "relative error {worst:e}");
        for (y, x) in [
            (0.0, 1.0),
            (0.0, -1.0),
            (1.0, 0.0),
            (0.0, 0.0),
            (1e-300, 1.0),
            (1.0, 1e-300),
        ] {
            assert_eq!(angle(y, x), y.atan2(x), "({y}, {x})");
        }
        assert!(angle(f64::NAN, 1.0).is_nan() && angle(1.0, f64::NAN).is_nan());
    }

    #[test]
    fn near_grazing_view() {
        let x = Vector3::zeros();
        let n = Vector3::z();
        let g: f64 = 0.12;
        let v = Vector3::new((1.0 - g * g).sqrt(), 0.0, g) * 600.0;
        let l = Vector3::new(-100.0, 200.0, 500.0);
        let s = shading(&n, &x, &v, &l);
        assert!((s.cos_gamma - g).abs() < 1e-12);
        check_all(n, x, v, l);
    }

    #[test]
    fn usable_rule() {
        assert!(usable(0.06, 0.11));
        assert!(!usable(COS_BETA_MIN, 0.5) && !usable(-0.3, 0.5));
        assert!(!usable(0.5, COS_GAMMA_MIN) && !usable(0.5, -0.2));
    }
}
