//! Layer (b): one basis reflectance model of eq 2 scaled by the light intensity of eq 18,
//! `M = eta (d cos beta + s exp(rho alpha^2) / cos gamma)`, and its derivatives with respect to
//! the basis parameters `(d, s, rho)`, the shading quantities and `eta`.
//!
//! The generic setup of section 2.2.1 is three diffuse bases (`d` = unit R, G, B; `s = 0`) and one
//! or two specular bases (`d = 0`, `s` RGB, `rho < 0`), but every basis here is the general eq 2.

use nalgebra::{Matrix3, Vector3};

use super::lobe::{lobe_factor, lobe_value, DiffuseLaw, Lobe};
use super::shading::Shading;

/// The reflection parameters of one basis model (eq 2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Basis {
    /// `d_m`: RGB diffuse colour.
    pub diffuse: Vector3<f64>,
    /// `s_m`: RGB specular colour (the light colour, `(1, 1, 1)`, to start with).
    pub specular: Vector3<f64>,
    /// `rho_m < 0`: the lobe's roughness; larger `|rho|` is a sharper highlight.
    pub rho: f64,
    /// The lobe's shape: eq 2's Gaussian, or a microfacet lobe with roughness `a^2 = -1/rho`.
    pub lobe: Lobe,
    /// The diffuse term's law: eq 2's Lambert, or under a dielectric coat.
    pub diffuse_law: DiffuseLaw,
}

impl Basis {
    /// A pure diffuse basis of colour `d`.
    pub fn diffuse(d: Vector3<f64>) -> Basis {
        Basis {
            diffuse: d,
            specular: Vector3::zeros(),
            rho: -1.0,
            lobe: Lobe::Gaussian,
            diffuse_law: DiffuseLaw::Lambert,
        }
    }

    /// A pure specular basis of colour `s` and roughness `rho`.
    pub fn specular(s: Vector3<f64>, rho: f64) -> Basis {
        Basis {
            diffuse: Vector3::zeros(),
            specular: s,
            rho,
            lobe: Lobe::Gaussian,
            diffuse_law: DiffuseLaw::Lambert,
        }
    }

    /// The same basis with the lobe `lobe`.
    pub fn with_lobe(self, lobe: Lobe) -> Basis {
        Basis { lobe, ..self }
    }

    /// The same basis with the diffuse law `law`.
    pub fn with_diffuse_law(self, diffuse_law: DiffuseLaw) -> Basis {
        Basis {
            diffuse_law,
            ..self
        }
    }

    /// All entries finite and `rho < 0`; the name of the first bad field otherwise.
    pub fn validate(&self) -> Result<(), String> {
        if !self.diffuse.iter().all(|v| v.is_finite()) {
            return Err("basis.diffuse is not finite".into());
        }
        if !self.specular.iter().all(|v| v.is_finite()) {
            return Err("basis.specular is not finite".into());
        }
        if !(self.rho.is_finite() && self.rho < 0.0) {
            return Err("basis.rho must be finite and < 0".into());
        }
        self.lobe.validate().map_err(|e| format!("basis.{e}"))
    }
}

/// One basis' response and derivatives at one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BasisResponse {
    /// `M` (RGB).
    pub m: Vector3<f64>,
    /// `dM/dd = d_diffuse * I3` (the block is diagonal): `eta cos beta`.
    pub d_diffuse: f64,
    /// `dM/ds = d_specular * I3`: `eta L / cos gamma` (`L = exp(rho alpha^2)` for eq 2).
    pub d_specular: f64,
    /// `dM/drho`: `eta s (dL/drho) / cos gamma`.
    pub d_rho: Vector3<f64>,
    /// `dM / d(cos beta, cos gamma, alpha^2)`, one column each.
    pub d_shading: Matrix3<f64>,
    /// `dM/deta = M / eta`.
    pub d_eta: Vector3<f64>,
}

/// `M` only (for `predict`). Skips the `exp` for a basis with `s = 0` (the generic diffuse
/// bases), whose specular term is exactly zero inside the usable set.
#[inline]
pub fn basis_value(basis: &Basis, eta: f64, s: &Shading) -> Vector3<f64> {
    let mut m = basis.diffuse * basis.diffuse_law.value(s.cos_beta);
    if basis.specular != Vector3::zeros() {
        let spec = lobe_value(basis.lobe, basis.rho, s) * (1.0 / s.cos_gamma);
        m += basis.specular * spec;
    }
    m * eta
}

/// `M` with its derivatives.
#[inline]
pub fn basis_response(basis: &Basis, eta: f64, s: &Shading) -> BasisResponse {
    if basis.lobe != Lobe::Gaussian || basis.diffuse_law != DiffuseLaw::Lambert {
        return general_response(basis, eta, s);
    }
    let inv_g = 1.0 / s.cos_gamma;
    let spec = (basis.rho * s.alpha2).exp() * inv_g;
    let unscaled = basis.diffuse * s.cos_beta + basis.specular * spec;
    let es = basis.specular * (eta * spec);
    BasisResponse {
        m: unscaled * eta,
        d_diffuse: eta * s.cos_beta,
        d_specular: eta * spec,
        d_rho: es * s.alpha2,
        d_shading: Matrix3::from_columns(&[basis.diffuse * eta, -es * inv_g, es * basis.rho]),
        d_eta: unscaled,
    }
}

/// [`basis_response`] of any lobe and diffuse law: `M = eta (d f(cos beta) + s L / cos gamma)`
/// with `f`'s and `L`'s own shading derivatives (eq 2's Lambert and Gaussian keep the shorter
/// path above).
fn general_response(basis: &Basis, eta: f64, s: &Shading) -> BasisResponse {
    let inv_g = 1.0 / s.cos_gamma;
    let l = lobe_factor(basis.lobe, basis.rho, s);
    let (f, df) = basis.diffuse_law.factor(s.cos_beta);
    let spec = l.value * inv_g;
    let unscaled = basis.diffuse * f + basis.specular * spec;
    let es = basis.specular * (eta * inv_g);
    BasisResponse {
        m: unscaled * eta,
        d_diffuse: eta * f,
        d_specular: eta * spec,
        d_rho: es * l.d_rho,
        d_shading: Matrix3::from_columns(&[
            basis.diffuse * (eta * df) + es * l.d_cos_beta,
            es * (l.d_cos_gamma - spec),
            es * l.d_alpha2,
        ]),
        d_eta: unscaled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::{assert_gradient, SeededRng};

    fn v3(p: &[f64]) -> Vector3<f64> {
        Vector3::new(p[0], p[1], p[2])
    }

    fn check(basis: Basis, eta: f64, s: Shading) {
        let r = basis_response(&basis, eta, &s);
        assert!((r.m - basis_value(&basis, eta, &s)).amax() < 1e-15);
        let id = |c: f64| [Vector3::x() * c, Vector3::y() * c, Vector3::z() * c];
        let fd = |p: &[f64]| {
            basis_value(
                &Basis {
                    diffuse: v3(p),
                    ..basis
                },
                eta,
                &s,
            )
        };
        assert_gradient(
            "dM/dd",
            fd,
            basis.diffuse.as_slice(),
            &id(r.d_diffuse),
            1e-3,
        );
        let fd = |p: &[f64]| {
            basis_value(
                &Basis {
                    specular: v3(p),
                    ..basis
                },
                eta,
                &s,
            )
        };
        assert_gradient(
            "dM/ds",
            fd,
            basis.specular.as_slice(),
            &id(r.d_specular),
            1e-3,
        );
        let fd = |p: &[f64]| basis_value(&Basis { rho: p[0], ..basis }, eta, &s);
        assert_gradient(
            "dM/drho",
            fd,
            &[basis.rho],
            &[r.d_rho],
            1e-3 * basis.rho.abs(),
        );
        let fd = |p: &[f64]| basis_value(&basis, p[0], &s);
        assert_gradient("dM/deta", fd, &[eta], &[r.d_eta], 1e-3);
        let fd = |p: &[f64]| {
            let s = Shading {
                cos_beta: p[0],
                cos_gamma: p[1],
                alpha2: p[2],
            };
            basis_value(&basis, eta, &s)
        };
        let cols: Vec<_> = (0..3).map(|j| r.d_shading.column(j).into_owned()).collect();
        let at = s.as_vector();
        assert_gradient("dM/dshading", fd, at.as_slice(), &cols, 1e-5);
    }

    fn random_basis(rng: &mut SeededRng, rho: f64, lobe: Lobe) -> Basis {
        let mut c = || Vector3::new(rng.uniform(0.0, 1.0), rng.uniform(0.0, 1.0), 0.5);
        let diffuse_law = if lobe == Lobe::Gaussian {
            DiffuseLaw::Lambert
        } else {
            DiffuseLaw::Fresnel
        };
        Basis {
            diffuse: c(),
            specular: c(),
            rho,
            lobe,
            diffuse_law,
        }
    }

    #[test]
    fn gradients_at_random_and_hard_points() {
        let mut rng = SeededRng::new(11);
        let lobes = [
            Lobe::Gaussian,
            Lobe::Beckmann { f0: 0.04 },
            Lobe::Ggx { f0: 0.04 },
        ];
        for lobe in lobes {
            for rho in [-400.0, -2.0, -10.0, -55.5] {
                for alpha2 in [0.0, 2e-12, 1e-4, 0.01, 0.3] {
                    for cos_gamma in [0.12, 0.5, 0.99] {
                        let s = Shading {
                            cos_beta: rng.uniform(0.05, 0.99),
                            cos_gamma,
                            alpha2,
                        };
                        check(random_basis(&mut rng, rho, lobe), rng.uniform(0.5, 1.5), s);
                    }
                }
            }
        }
    }

    #[test]
    fn generic_bases_reduce_to_albedo_and_lobe() {
        let s = Shading {
            cos_beta: 0.6,
            cos_gamma: 0.8,
            alpha2: 0.04,
        };
        let red = basis_value(&Basis::diffuse(Vector3::x()), 2.0, &s);
        assert_eq!(red, Vector3::new(1.2, 0.0, 0.0));
        let spec = basis_value(&Basis::specular(Vector3::repeat(1.0), -10.0), 1.0, &s);
        let expected = (-0.4f64).exp() / 0.8;
        assert!((spec - Vector3::repeat(expected)).amax() < 1e-15);
        assert!(Basis::specular(Vector3::zeros(), 0.0).validate().is_err());
        assert!(Basis::specular(Vector3::zeros(), -1.0).validate().is_ok());
        let bad = Basis::specular(Vector3::zeros(), -1.0).with_lobe(Lobe::Ggx { f0: 2.0 });
        assert!(bad.validate().unwrap_err().contains("f0"));
    }
}
