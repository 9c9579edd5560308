//! Layer (d): one observation's prediction `i = sum_m w_m M_m` (eq 1, 18) and the analytic
//! Jacobian of its RGB residual `r = i - i_observed` with respect to every parameter of eq 19.
//!
//! Per-pixel work ([`PixelGeometry`]) and per-image work ([`Light`]) are built once by the caller;
//! [`predict`] and [`observation_jacobian`] are the per-observation kernels: no allocation, no
//! I/O, a handful of branches (the basis loop).

use nalgebra::{Matrix3, Matrix3x4, Vector3};

use super::basis::{basis_response, basis_value, Basis};
use super::normal::{PixelGeometry, SurfacePoint, OWN};
use super::shading::{shading, shading_jacobian, Shading};
use crate::geometry::{Calibration, Falloff};

/// One image's light, in the object frame, with what the Jacobian needs (built once per image).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// `l' = Q(q) l_rig + t` (eq 17), mm.
    pub position: Vector3<f64>,
    /// `dl'/dq` (3x4); `dl'/dt` is the identity.
    pub d_position_dq: Matrix3x4<f64>,
    /// `eta_h` of the bulb's height (eq 18).
    pub eta: f64,
    /// How the irradiance falls off with the distance to the lamp.
    pub falloff: Falloff,
}

impl Light {
    /// Apply the calibration to a commanded position on lamp height `height`; `None` if
    /// `height` is not a lamp height (`height >= calib.eta.len()`).
    pub fn from_calibration(
        calib: &Calibration,
        l_rig: Vector3<f64>,
        height: usize,
    ) -> Option<Light> {
        let eta = *calib.eta.get(height)?;
        Some(Light {
            position: calib.apply(l_rig),
            d_position_dq: calib.apply_jacobian_q(l_rig),
            eta,
            falloff: calib.falloff,
        })
    }

    /// A light known directly in the object frame (`dl'/dq` zero: no calibration to refine).
    pub fn fixed(position: Vector3<f64>, eta: f64, falloff: Falloff) -> Light {
        Light {
            position,
            d_position_dq: Matrix3x4::zeros(),
            eta,
            falloff,
        }
    }

    /// The irradiance at surface point `x`: `eta` times the fall-off factor. This is the
    /// `eta` every basis response is scaled by.
    #[inline]
    pub fn irradiance_at(&self, x: &Vector3<f64>) -> f64 {
        match self.falloff {
            Falloff::None => self.eta,
            f => self.eta * f.factor((self.position - x).norm_squared()),
        }
    }

    /// `d ln(irradiance) / dx` at `x` (`-` that is the derivative in the light position):
    /// `2 (l - x) / |l - x|^2` under inverse-square fall-off, zero without.
    #[inline]
    pub fn log_irradiance_gradient_x(&self, x: &Vector3<f64>) -> Vector3<f64> {
        match self.falloff {
            Falloff::None => Vector3::zeros(),
            Falloff::InverseSquare => {
                let d = self.position - x;
                d * (2.0 / d.norm_squared())
            }
        }
    }
}

/// A prediction with the shading it was made under (for [`crate::model::usable`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// `i = sum_m w_m M_m`, RGB.
    pub rgb: Vector3<f64>,
    /// `cos beta`, `cos gamma`, `alpha^2`.
    pub shading: Shading,
}

/// Eq 1 with eq 18: the predicted RGB of one observation. `bases` and `weights` pair up
/// (`weights[m]` is `w_mp`); lengths must match.
#[inline]
pub fn predict(
    point: &SurfacePoint,
    light: &Light,
    bases: &[Basis],
    weights: &[f64],
) -> Prediction {
    assert_eq!(bases.len(), weights.len(), "one weight per basis");
    let s = shading(&point.n, &point.x, &point.camera, &light.position);
    let e = light.irradiance_at(&point.x);
    let mut rgb = Vector3::zeros();
    for (b, w) in bases.iter().zip(weights) {
        rgb += basis_value(b, e, &s) * *w;
    }
    Prediction { rgb, shading: s }
}

/// Per-basis Jacobian blocks of one observation's residual (basis `m`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BasisBlock {
    /// `dr/dw_m = M_m` (3x1).
    pub d_weight: Vector3<f64>,
    /// `dr/dd_m = d_diffuse * I3`: `w_m eta cos beta`.
    pub d_diffuse: f64,
    /// `dr/ds_m = d_specular * I3`: `w_m eta exp(rho_m alpha^2) / cos gamma`.
    pub d_specular: f64,
    /// `dr/drho_m` (3x1): `w_m eta s_m alpha^2 exp(rho_m alpha^2) / cos gamma`.
    pub d_rho: Vector3<f64>,
}

/// The residual of one observation and its Jacobian blocks other than the per-basis ones.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationJacobian {
    /// `r = sum_m w_m M_m - i_observed` (RGB).
    pub residual: Vector3<f64>,
    /// The shading the observation was evaluated under.
    pub shading: Shading,
    /// `dr/dlambda_k` for the stencil points in stencil order (own, left, right, up, down);
    /// zero for points the pixel's stencil does not use.
    pub d_lambda: [Vector3<f64>; 5],
    /// `dr/dq` (3x4).
    pub d_q: Matrix3x4<f64>,
    /// `dr/dt` (3x3).
    pub d_t: Matrix3<f64>,
    /// `dr/deta_h` for this image's height `h` (3x1); zero for the other heights.
    pub d_eta: Vector3<f64>,
}

/// The residual of one observation of pixel `p` in image `f` and its analytic Jacobian.
///
/// Ceres-style layout: one residual block of 3 rows (R, G, B) and, in eq 19 order, these
/// parameter blocks (every block is 3 rows x its size):
///
/// | parameters                | size | where                                          |
/// |---------------------------|------|------------------------------------------------|
/// | `d_m` per basis           | 3    | `basis_out[m].d_diffuse * I3`                  |
/// | `s_m` per basis           | 3    | `basis_out[m].d_specular * I3`                 |
/// | `rho_m` per basis         | 1    | `basis_out[m].d_rho`                           |
/// | `w_mp` per basis          | 1    | `basis_out[m].d_weight`                        |
/// | `lambda` of own, left, right, up, down | 1 each | `d_lambda[k]` (zero if unused) |
/// | `q0..q3`                  | 4    | `d_q`                                          |
/// | `tx, ty, tz`              | 3    | `d_t`                                          |
/// | `eta_h`, this image's h   | 1    | `d_eta`                                        |
///
/// Chain: `S = (cos beta, cos gamma, alpha^2)`; `A = dr/dS = sum_m w_m dM_m/dS`;
/// `dr/dlambda_k = A (dS/dn dn/dlambda_k + [k = own] dS/dx ray)`; `dr/dl = A dS/dl`,
/// `dr/dq = dr/dl dl/dq`, `dr/dt = dr/dl`.
///
/// `bases`, `weights` and `basis_out` must have the same length (panics otherwise).
#[inline]
pub fn observation_jacobian(
    pixel: &PixelGeometry,
    light: &Light,
    bases: &[Basis],
    weights: &[f64],
    observed: &Vector3<f64>,
    basis_out: &mut [BasisBlock],
) -> ObservationJacobian {
    assert!(
        bases.len() == weights.len() && bases.len() == basis_out.len(),
        "one weight and one output block per basis"
    );
    let p = &pixel.point;
    let sj = shading_jacobian(&p.n, &p.x, &p.camera, &light.position);
    let e = light.irradiance_at(&p.x);
    let mut prediction = Vector3::zeros();
    let mut d_shading = Matrix3::zeros();
    for ((b, &w), out) in bases.iter().zip(weights).zip(basis_out.iter_mut()) {
        let resp = basis_response(b, e, &sj.value);
        prediction += resp.m * w;
        d_shading += resp.d_shading * w;
        *out = BasisBlock {
            d_weight: resp.m,
            d_diffuse: resp.d_diffuse * w,
            d_specular: resp.d_specular * w,
            d_rho: resp.d_rho * w,
        };
    }
    // The prediction is linear in the irradiance `e = eta f(|l - x|)`: `dr/deta = i / eta`,
    // and the fall-off adds `i (d ln f / dx)^T` to `dr/dx` and its negative to `dr/dl`.
    let d_eta = prediction / light.eta;
    let g = light.log_irradiance_gradient_x(&p.x);
    let mut d_lambda = [Vector3::zeros(); 5];
    for (k, out) in d_lambda.iter_mut().enumerate() {
        let mut ds = sj.d_n * pixel.d_n[k];
        if k == OWN {
            ds += sj.d_x * pixel.ray;
        }
        *out = d_shading * ds;
    }
    d_lambda[OWN] += prediction * g.dot(&pixel.ray);
    let d_l = d_shading * sj.d_l - prediction * g.transpose();
    ObservationJacobian {
        residual: prediction - observed,
        shading: sj.value,
        d_lambda,
        d_q: d_l * light.d_position_dq,
        d_t: d_l,
        d_eta,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Camera;
    use crate::model::gradient_check::{assert_gradient, SeededRng};
    use crate::model::normal::{surface_point, Stencil, NEIGHBOUR_OFFSETS};
    use crate::model::Lobe;
    use std::time::Instant;

    /// Everything one observation depends on, as plain parameters.
    #[derive(Debug, Clone)]
    struct Scene {
        centre: Vector3<f64>,
        rays: [Vector3<f64>; 5],
        lambdas: [f64; 5],
        stencil: Stencil,
        calib: Calibration,
        l_rig: Vector3<f64>,
        height: usize,
        bases: Vec<Basis>,
        weights: Vec<f64>,
        observed: Vector3<f64>,
    }

    impl Scene {
        /// The residual through the no-derivative path (`surface_point`, `predict`).
        fn residual(&self) -> Vector3<f64> {
            let Some(point) = surface_point(&self.centre, &self.stencil, &self.rays, &self.lambdas)
            else {
                return Vector3::repeat(f64::NAN);
            };
            let light = Light::from_calibration(&self.calib, self.l_rig, self.height)
                .expect("height in range");
            predict(&point, &light, &self.bases, &self.weights).rgb - self.observed
        }

        fn jacobian(&self) -> (ObservationJacobian, Vec<BasisBlock>) {
            let g = PixelGeometry::new(&self.centre, &self.stencil, &self.rays, &self.lambdas)
                .expect("stencil normal");
            let light = Light::from_calibration(&self.calib, self.l_rig, self.height)
                .expect("height in range");
            let mut blocks = vec![BasisBlock::default(); self.bases.len()];
            let j = observation_jacobian(
                &g,
                &light,
                &self.bases,
                &self.weights,
                &self.observed,
                &mut blocks,
            );
            (j, blocks)
        }

        /// Check every parameter group of eq 19 against finite differences of `residual`.
        fn check_all(&self) {
            let (j, blocks) = self.jacobian();
            assert!((j.residual - self.residual()).amax() < 1e-12);
            let with = |edit: &dyn Fn(&mut Scene, &[f64]), p: &[f64]| {
                let mut s = self.clone();
                edit(&mut s, p);
                s.residual()
            };
            let lambda = |s: &mut Scene, p: &[f64]| s.lambdas.copy_from_slice(p);
            let f = |p: &[f64]| with(&lambda, p);
            assert_gradient("dr/dlambda", f, &self.lambdas, &j.d_lambda, 1e-3);
            let cols = |m: &[f64], n: usize| -> Vec<Vector3<f64>> {
                (0..n)
                    .map(|c| Vector3::new(m[3 * c], m[3 * c + 1], m[3 * c + 2]))
                    .collect()
            };
            let f = |p: &[f64]| with(&|s: &mut Scene, p: &[f64]| s.calib.q.copy_from_slice(p), p);
            assert_gradient("dr/dq", f, &self.calib.q, &cols(j.d_q.as_slice(), 4), 1e-4);
            let f = |p: &[f64]| with(&|s: &mut Scene, p: &[f64]| s.calib.t.copy_from_slice(p), p);
            assert_gradient("dr/dt", f, &self.calib.t, &cols(j.d_t.as_slice(), 3), 1e-2);
            let h = self.height;
            let f = |p: &[f64]| with(&|s: &mut Scene, p: &[f64]| s.calib.eta[h] = p[0], p);
            assert_gradient("dr/deta", f, &[self.calib.eta[h]], &[j.d_eta], 1e-3);
            let f = |p: &[f64]| with(&|s: &mut Scene, p: &[f64]| s.weights.copy_from_slice(p), p);
            let dw: Vec<_> = blocks.iter().map(|b| b.d_weight).collect();
            assert_gradient("dr/dw", f, &self.weights, &dw, 1e-3);
            for (m, (basis, block)) in self.bases.iter().zip(&blocks).enumerate() {
                let id = |c: f64| [Vector3::x() * c, Vector3::y() * c, Vector3::z() * c];
                let set_d =
                    |s: &mut Scene, p: &[f64]| s.bases[m].diffuse = Vector3::from_row_slice(p);
                let f = |p: &[f64]| with(&set_d, p);
                assert_gradient(
                    "dr/dd_m",
                    f,
                    basis.diffuse.as_slice(),
                    &id(block.d_diffuse),
                    1e-3,
                );
                let set_s =
                    |s: &mut Scene, p: &[f64]| s.bases[m].specular = Vector3::from_row_slice(p);
                let f = |p: &[f64]| with(&set_s, p);
                assert_gradient(
                    "dr/ds_m",
                    f,
                    basis.specular.as_slice(),
                    &id(block.d_specular),
                    1e-3,
                );
                let f = |p: &[f64]| with(&|s: &mut Scene, p: &[f64]| s.bases[m].rho = p[0], p);
                assert_gradient(
                    "dr/drho_m",
                    f,
                    &[basis.rho],
                    &[block.d_rho],
                    1e-3 * basis.rho.abs(),
                );
            }
        }
    }

    /// How to build a test observation.
    #[derive(Clone, Copy)]
    struct Opts {
        stencil: Stencil,
        /// Prescribed `cos gamma` of the (noise-free) surface normal.
        cos_gamma: Option<f64>,
        /// Prescribed angle between the normal and the half vector.
        alpha: Option<f64>,
        rhos: [f64; 2],
        /// Depth noise on the neighbours (mm), making the surface non-planar.
        noise: f64,
    }

    impl Opts {
        fn new(stencil: Stencil) -> Opts {
            Opts {
                stencil,
                cos_gamma: None,
                alpha: None,
                rhos: [-10.0, -60.0],
                noise: 0.05,
            }
        }
    }

    fn camera() -> Camera {
        Camera::look_at(
            800.0,
            800.0,
            319.5,
            239.5,
            640,
            480,
            Vector3::new(0.0, -400.0, 500.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("valid camera")
    }

    fn scene(rng: &mut SeededRng, cam: &Camera, o: Opts) -> Scene {
        let c = cam.centre();
        let (u, v) = (rng.uniform(50.0, 590.0), rng.uniform(50.0, 430.0));
        let rays = NEIGHBOUR_OFFSETS.map(|(du, dv)| cam.ray(u + f64::from(du), v + f64::from(dv)));
        let lambda = rng.uniform(500.0, 800.0);
        let x = c + rays[0] * lambda;
        let vh = (c - x).normalize();
        let perp = vh.cross(&rng.unit_vector()).normalize();
        let g = o.cos_gamma.unwrap_or_else(|| rng.uniform(0.4, 1.0));
        let plane_n = vh * g + perp * (1.0 - g * g).sqrt();
        let mut lambdas = [0.0; 5];
        for k in 0..5 {
            lambdas[k] = (x - c).dot(&plane_n) / rays[k].dot(&plane_n);
            if k != 0 {
                lambdas[k] += rng.uniform(-o.noise, o.noise);
            }
        }
        let point = surface_point(&c, &o.stencil, &rays, &lambdas).expect("normal");
        let n = point.n;
        let dist = rng.uniform(400.0, 900.0);
        let l = match o.alpha {
            Some(alpha) => {
                let mirror = n * (2.0 * n.dot(&vh)) - vh;
                let axis = n.cross(&vh).normalize();
                let dir = mirror * (2.0 * alpha).cos() + axis.cross(&mirror) * (2.0 * alpha).sin();
                x + dir * dist
            }
            None => loop {
                let dir = (n + rng.unit_vector() * 0.9).normalize();
                if dir.dot(&n) > 0.2 {
                    break x + dir * dist;
                }
            },
        };
        let mut q = [1.0 + rng.uniform(-0.05, 0.05), 0.0, 0.0, 0.0];
        for qi in &mut q[1..] {
            *qi = rng.uniform(-0.05, 0.05);
        }
        let t = [0; 3].map(|_: i32| rng.uniform(-20.0, 20.0));
        let mut calib = Calibration {
            q,
            t,
            ..Calibration::IDENTITY
        };
        for e in &mut calib.eta {
            *e = rng.uniform(0.7, 1.3);
        }
        let qm = calib.scale_rotation();
        let n2: f64 = q.iter().map(|v| v * v).sum();
        let l_rig = qm.transpose() * (l - Vector3::from(t)) / (n2 * n2);
        assert!((calib.apply(l_rig) - l).norm() < 1e-9);
        let colour = |rng: &mut SeededRng| {
            Vector3::new(
                rng.uniform(0.2, 1.0),
                rng.uniform(0.2, 1.0),
                rng.uniform(0.2, 1.0),
            )
        };
        let mut bases = vec![
            Basis::diffuse(Vector3::x()),
            Basis::diffuse(Vector3::y()),
            Basis::diffuse(Vector3::z()),
        ];
        for rho in o.rhos {
            bases.push(Basis::specular(colour(rng), rho));
        }
        // One fully general eq 2 basis as well.
        bases.push(Basis {
            diffuse: colour(rng),
            specular: colour(rng),
            rho: -25.0,
            lobe: Lobe::Gaussian,
            diffuse_law: crate::model::DiffuseLaw::Lambert,
        });
        bases.push(Basis::diffuse(colour(rng)).with_diffuse_law(crate::model::DiffuseLaw::Fresnel));
        // And the microfacet lobes, whose shading derivatives chain through the same layers.
        bases.push(Basis::specular(colour(rng), -40.0).with_lobe(Lobe::Beckmann { f0: 0.04 }));
        bases.push(Basis::specular(colour(rng), -12.0).with_lobe(Lobe::Ggx { f0: 0.04 }));
        let weights = (0..bases.len()).map(|_| rng.uniform(0.1, 1.0)).collect();
        let observed = colour(rng);
        Scene {
            centre: c,
            rays,
            lambdas,
            stencil: o.stencil,
            calib,
            l_rig,
            height: (rng.next_u64() % 6) as usize,
            bases,
            weights,
            observed,
        }
    }

    fn stencils() -> Vec<Stencil> {
        let mut out = Vec::new();
        for mask in 0..16u8 {
            let b = |i: u8| mask & (1 << i) != 0;
            out.extend(Stencil::from_mask(b(0), b(1), b(2), b(3)));
        }
        out
    }

    #[test]
    fn gradients_at_random_points_all_stencils() {
        let cam = camera();
        let mut rng = SeededRng::new(100);
        for stencil in stencils() {
            for _ in 0..8 {
                let mut o = Opts::new(stencil);
                o.rhos = [rng.uniform(-100.0, -2.0), rng.uniform(-100.0, -2.0)];
                scene(&mut rng, &cam, o).check_all();
            }
        }
    }

    /// Every test scene has inverse-square fall-off (`Calibration::IDENTITY`'s); this one
    /// checks the paper's eq 18 without it, and that fall-off changes what it should.
    #[test]
    fn gradients_without_falloff_and_the_falloff_factor() {
        let cam = camera();
        let mut rng = SeededRng::new(101);
        for stencil in stencils() {
            let mut s = scene(&mut rng, &cam, Opts::new(stencil));
            let with = s.residual() + s.observed;
            s.calib.falloff = Falloff::None;
            s.check_all();
            let without = s.residual() + s.observed;
            // Same shading, scaled by (D0 / d)^2.
            let light = Light::from_calibration(&s.calib, s.l_rig, s.height).expect("height");
            let point = surface_point(&s.centre, &s.stencil, &s.rays, &s.lambdas).expect("point");
            let d2 = (light.position - point.x).norm_squared();
            let factor = crate::geometry::FALLOFF_REFERENCE_MM.powi(2) / d2;
            assert!((with - without * factor).amax() < 1e-12 * with.amax().max(1.0));
        }
    }

    #[test]
    fn gradients_near_grazing_view() {
        let cam = camera();
        let mut rng = SeededRng::new(101);
        for stencil in [
            Stencil::CENTRAL,
            Stencil::from_mask(true, false, false, true).expect("one-sided"),
        ] {
            for _ in 0..5 {
                let mut o = Opts::new(stencil);
                o.cos_gamma = Some(0.12);
                o.noise = 0.0;
                let s = scene(&mut rng, &cam, o);
                let g = s.jacobian().0.shading.cos_gamma;
                assert!((g - 0.12).abs() < 1e-6, "cos gamma {g}");
                s.check_all();
            }
        }
    }

    #[test]
    fn gradients_with_alpha_near_zero() {
        let cam = camera();
        let mut rng = SeededRng::new(102);
        // alpha = sqrt(2e-12) is cos alpha = 1 - 1e-12; alpha = 0 is the exact mirror direction
        // (cos alpha = 1 up to rounding; the exactly-1 case is covered in `shading`).
        for (alpha, lo, hi) in [((2e-12f64).sqrt(), 1.9e-12, 2.1e-12), (0.0, 0.0, 1e-20)] {
            for rhos in [[-400.0, -2.0], [-10.0, -60.0]] {
                let mut o = Opts::new(Stencil::CENTRAL);
                o.alpha = Some(alpha);
                o.rhos = rhos;
                let s = scene(&mut rng, &cam, o);
                let a2 = s.jacobian().0.shading.alpha2;
                assert!((lo..=hi).contains(&a2), "alpha^2 = {a2:e}");
                s.check_all();
            }
        }
    }

    #[test]
    fn gradients_in_sharp_and_broad_lobes() {
        let cam = camera();
        let mut rng = SeededRng::new(103);
        for rhos in [[-400.0, -400.0], [-2.0, -2.0], [-400.0, -2.0]] {
            // alpha inside the -400 lobe (alpha^2 ~ 1/400) and further out.
            for alpha in [0.02, 0.05, 0.2] {
                for stencil in [
                    Stencil::CENTRAL,
                    Stencil::from_mask(false, true, true, true).expect("s"),
                ] {
                    let mut o = Opts::new(stencil);
                    o.alpha = Some(alpha);
                    o.rhos = rhos;
                    scene(&mut rng, &cam, o).check_all();
                }
            }
        }
    }

    #[test]
    fn unused_neighbours_have_zero_derivative() {
        let cam = camera();
        let mut rng = SeededRng::new(104);
        let stencil = Stencil::from_mask(false, true, true, false).expect("corner");
        let s = scene(&mut rng, &cam, Opts::new(stencil));
        let (j, _) = s.jacobian();
        assert_eq!(j.d_lambda[crate::model::LEFT], Vector3::zeros());
        assert_eq!(j.d_lambda[crate::model::DOWN], Vector3::zeros());
        assert!(j.d_lambda[OWN].amax() > 0.0 && j.d_lambda[crate::model::RIGHT].amax() > 0.0);
    }

    #[test]
    fn identity_calibration_leaves_lights_unchanged() {
        let l = Vector3::new(-250.0, 120.0, 480.0);
        let light = Light::from_calibration(&Calibration::IDENTITY, l, 3).expect("height 3");
        assert_eq!(light.position, l);
        assert_eq!(light.eta, 1.0);
        assert!(Light::from_calibration(&Calibration::IDENTITY, l, 6).is_none());
    }

    /// A measurement, not an assertion: single-thread ns per observation of the two kernels.
    /// `cargo test --release -- --ignored --nocapture kernel_timing`
    #[test]
    #[ignore]
    fn kernel_timing() {
        let cam = camera();
        let mut rng = SeededRng::new(7);
        let scenes: Vec<Scene> = (0..1000)
            .map(|_| scene(&mut rng, &cam, Opts::new(Stencil::CENTRAL)))
            .collect();
        let lights: Vec<Light> = (0..100)
            .map(|i| {
                let l_rig = Vector3::new(
                    rng.uniform(-500.0, 500.0),
                    rng.uniform(-500.0, 500.0),
                    400.0,
                );
                Light::from_calibration(&scenes[0].calib, l_rig, i % 6).expect("height")
            })
            .collect();
        let geoms: Vec<PixelGeometry> = scenes
            .iter()
            .map(|s| PixelGeometry::new(&s.centre, &s.stencil, &s.rays, &s.lambdas).expect("g"))
            .collect();
        let (bases, weights) = (&scenes[0].bases[..4], &scenes[0].weights[..4]);
        let n_obs = (geoms.len() * lights.len()) as f64;
        for _round in 0..3 {
            let start = Instant::now();
            let mut acc = Vector3::zeros();
            for g in &geoms {
                for l in &lights {
                    acc += predict(std::hint::black_box(&g.point), l, bases, weights).rgb;
                }
            }
            let predict_ns = start.elapsed().as_nanos() as f64 / n_obs;
            let start = Instant::now();
            let mut blocks = [BasisBlock::default(); 4];
            let observed = Vector3::repeat(0.5);
            for g in &geoms {
                for l in &lights {
                    let j = observation_jacobian(
                        std::hint::black_box(g),
                        l,
                        bases,
                        weights,
                        &observed,
                        &mut blocks,
                    );
                    acc += j.d_lambda[0] + blocks[3].d_rho;
                }
            }
            let jac_ns = start.elapsed().as_nanos() as f64 / n_obs;
            let start = Instant::now();
            for s in &scenes {
                let g = PixelGeometry::new(&s.centre, &s.stencil, &s.rays, &s.lambdas);
                acc += std::hint::black_box(g).map_or(Vector3::zeros(), |g| g.d_n[1]);
            }
            let pixel_ns = start.elapsed().as_nanos() as f64 / scenes.len() as f64;
            println!(
                "MEASUREMENT (4 bases, 1 thread): predict {predict_ns:.1} ns/obs, \
                 observation_jacobian {jac_ns:.1} ns/obs, PixelGeometry::new {pixel_ns:.1} ns/pixel \
                 (checksum {:.3})",
                acc.sum()
            );
        }
    }
}
