//! Layer (c): the shape of eq 11 and 12 — surface points on pixel rays, `x = c + lambda ray`, and
//! the normal from the neighbouring pixels with its Jacobian with respect to each `lambda`.
//!
//! # Stencil
//! Every `[_; 5]` array here is indexed [`OWN`], [`LEFT`], [`RIGHT`], [`UP`], [`DOWN`]: the pixel
//! `(u, v)` and its neighbours `(u-1, v)`, `(u+1, v)`, `(u, v-1)`, `(u, v+1)` (u right, v down; see
//! [`NEIGHBOUR_OFFSETS`]). Eq 11 is `n = N[t_u x t_v]` with `t_u = x_right - x_left` and
//! `t_v = x_up - x_down`.
//!
//! # Boundary rule (the paper leaves it open)
//! Where a neighbour is outside the object mask, the difference in that direction becomes
//! one-sided with the pixel itself: `t_u = x_right - x_own` (no left) or `x_own - x_left` (no
//! right), and `t_v = x_own - x_down` (no up) or `x_up - x_own` (no down). A pixel missing both
//! neighbours in one direction has no normal and is excluded ([`Stencil::from_mask`] gives
//! `None`). Why this is sound: `x_right - x_own = h dx/du + O(h^2)` while the central difference
//! is `2h dx/du + O(h^3)`, and `N[(a t_u) x (b t_v)] = N[t_u x t_v]` for any `a, b > 0`, so
//! mixing one-sided and central differences needs no rescaling and the normal is first-order
//! consistent: its error is `O(h)` (pixel footprint times curvature) and vanishes with
//! resolution (tested: halving the pixel spacing halves it). It samples only the object itself;
//! a neighbour from outside the mask (background, or another surface's depth) would tilt the
//! normal by an amount that does not shrink at all. What remains is the `O(h)` term, whose sign
//! is systematic at the silhouette of a convex object: the chord to the inner neighbour tilts the
//! normal towards the camera (measured on a 75 px sphere: mean 5 deg, worst 14 deg over
//! one-sided pixels with `cos gamma > 0.1`; central normals at the same steepness err up to
//! 5 deg the other way, and below 0.05 deg wherever `cos gamma >= 0.5`). A fit that worries
//! about it can hold one-sided pixels to a stricter `cos gamma` threshold.
//! [`Stencil`] reports which `lambda`s a pixel's normal depends on, and with which coefficients.
//!
//! # Orientation
//! With `x(u, v) = c + lambda(u, v) d(u, v)`, `(x_u x x_v) . d = lambda^2 (d_u x d_v) . d`, whose
//! sign is `sign(det R^-1)` whatever the depths `lambda(u, v)` are. Since `t_v ~ -x_v`, eq 11's
//! normal satisfies `n . (c - x) > 0` for every camera with `det R > 0` (which
//! [`crate::geometry::Camera`] enforces): it faces the camera, to first order. We do not flip a
//! normal that faces away (possible only across a depth discontinuity inside the mask): it has
//! `cos gamma < 0` and fails [`crate::model::usable`], which is where such pixels belong.

use nalgebra::Vector3;

use crate::geometry::Camera;

/// Index of the pixel itself in the stencil arrays.
pub const OWN: usize = 0;
/// Index of `(u - 1, v)`.
pub const LEFT: usize = 1;
/// Index of `(u + 1, v)`.
pub const RIGHT: usize = 2;
/// Index of `(u, v - 1)` (the pixel above: v grows downwards).
pub const UP: usize = 3;
/// Index of `(u, v + 1)`.
pub const DOWN: usize = 4;
/// Pixel offsets `(du, dv)` of the stencil points, in stencil order.
pub const NEIGHBOUR_OFFSETS: [(i32, i32); 5] = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)];

/// How the tangent in one image direction is differenced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Difference {
    /// Both neighbours: `x_{+} - x_{-}`.
    Central,
    /// Only the neighbour at `+1` (right, or down): one-sided with the pixel itself.
    PlusOnly,
    /// Only the neighbour at `-1` (left, or up): one-sided with the pixel itself.
    MinusOnly,
}

/// Which stencil points a pixel's normal uses, and with which coefficients.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Stencil {
    /// Differencing along u (left/right).
    pub u: Difference,
    /// Differencing along v (up/down).
    pub v: Difference,
}

/// `[minus, own, plus]` coefficients of `x_{+} - x_{-}` under a difference rule.
const fn pattern(d: Difference) -> [f64; 3] {
    match d {
        Difference::Central => [-1.0, 0.0, 1.0],
        Difference::PlusOnly => [0.0, -1.0, 1.0],
        Difference::MinusOnly => [-1.0, 1.0, 0.0],
    }
}

impl Stencil {
    /// The interior stencil of eq 11.
    pub const CENTRAL: Stencil = Stencil {
        u: Difference::Central,
        v: Difference::Central,
    };

    /// The stencil for a pixel given which neighbours are inside the object mask; `None` when a
    /// direction has neither neighbour (no normal: the pixel is excluded).
    pub fn from_mask(left: bool, right: bool, up: bool, down: bool) -> Option<Stencil> {
        let rule = |minus: bool, plus: bool| match (minus, plus) {
            (true, true) => Some(Difference::Central),
            (false, true) => Some(Difference::PlusOnly),
            (true, false) => Some(Difference::MinusOnly),
            (false, false) => None,
        };
        Some(Stencil {
            u: rule(left, right)?,
            v: rule(up, down)?,
        })
    }

    /// Coefficients `c_k` with `t_u = sum_k c_k x_k`, in stencil order.
    pub const fn u_coefficients(&self) -> [f64; 5] {
        let [minus, own, plus] = pattern(self.u);
        [own, minus, plus, 0.0, 0.0]
    }

    /// Coefficients `c_k` with `t_v = sum_k c_k x_k = x_up - x_down` (or its one-sided form).
    pub const fn v_coefficients(&self) -> [f64; 5] {
        let [minus, own, plus] = pattern(self.v);
        // t_v = -(x_{v+1} - x_{v-1}): negate the pattern; up is the minus side.
        [-own, 0.0, 0.0, -minus, -plus]
    }

    /// Whether stencil point `k` takes part (so the normal depends on its `lambda`).
    pub fn uses(&self, k: usize) -> bool {
        k < 5 && (self.u_coefficients()[k] != 0.0 || self.v_coefficients()[k] != 0.0)
    }
}

/// A surface point with its normal, as eq 2 needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// `x_p`, on the pixel's ray.
    pub x: Vector3<f64>,
    /// `n_p`, unit, from eq 11.
    pub n: Vector3<f64>,
    /// The camera centre `v` (the same for every pixel; kept here so kernels take one struct).
    pub camera: Vector3<f64>,
}

/// A pixel's surface point and normal with their derivatives with respect to the stencil's
/// `lambda`s: built once per pixel, reused for all of its observations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelGeometry {
    /// Point, normal, camera.
    pub point: SurfacePoint,
    /// `dx_p / dlambda_p`: the pixel's unit ray (x depends on no other `lambda`).
    pub ray: Vector3<f64>,
    /// `dn_p / dlambda_k` in stencil order; zero for points the stencil does not use. Each is
    /// orthogonal to `n_p`.
    pub d_n: [Vector3<f64>; 5],
    /// The stencil in use.
    pub stencil: Stencil,
}

/// Eq 12: `x = c + lambda ray` (`ray` unit, `c = -R^-1 t`).
#[inline]
pub fn ray_point(centre: &Vector3<f64>, ray: &Vector3<f64>, lambda: f64) -> Vector3<f64> {
    centre + ray * lambda
}

/// The unit rays of pixel `(u, v)`'s stencil points, in stencil order (compute once per pixel).
pub fn stencil_rays(camera: &Camera, u: f64, v: f64) -> [Vector3<f64>; 5] {
    NEIGHBOUR_OFFSETS.map(|(du, dv)| camera.ray(u + f64::from(du), v + f64::from(dv)))
}

/// The two tangents `(t_u, t_v)` of the stencil from its points (unused points are ignored).
#[inline]
fn tangents(stencil: &Stencil, points: &[Vector3<f64>; 5]) -> (Vector3<f64>, Vector3<f64>) {
    let (cu, cv) = (stencil.u_coefficients(), stencil.v_coefficients());
    let mut tu = Vector3::zeros();
    let mut tv = Vector3::zeros();
    for k in 0..5 {
        if cu[k] != 0.0 {
            tu += points[k] * cu[k];
        }
        if cv[k] != 0.0 {
            tv += points[k] * cv[k];
        }
    }
    (tu, tv)
}

/// `t_u x t_v` with a check that it is not degenerate (collinear or coincident points).
#[inline]
fn cross_checked(tu: &Vector3<f64>, tv: &Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
    let m = tu.cross(tv);
    let len = m.norm();
    (len.is_finite() && len > 1e-12 * tu.norm() * tv.norm()).then_some((m, len))
}

/// Eq 11: the unit normal from the stencil's points; `None` if they are degenerate.
pub fn stencil_normal(stencil: &Stencil, points: &[Vector3<f64>; 5]) -> Option<Vector3<f64>> {
    let (tu, tv) = tangents(stencil, points);
    cross_checked(&tu, &tv).map(|(m, len)| m / len)
}

/// The points `x_k = c + lambda_k ray_k` of the stencil's participants (zero elsewhere, so
/// unused entries of `rays`/`lambdas` may hold anything).
#[inline]
fn stencil_points(
    centre: &Vector3<f64>,
    stencil: &Stencil,
    rays: &[Vector3<f64>; 5],
    lambdas: &[f64; 5],
) -> [Vector3<f64>; 5] {
    let mut points = [Vector3::zeros(); 5];
    for k in 0..5 {
        if k == OWN || stencil.uses(k) {
            points[k] = ray_point(centre, &rays[k], lambdas[k]);
        }
    }
    points
}

/// The surface point and normal of a pixel from its stencil's rays and distances.
pub fn surface_point(
    centre: &Vector3<f64>,
    stencil: &Stencil,
    rays: &[Vector3<f64>; 5],
    lambdas: &[f64; 5],
) -> Option<SurfacePoint> {
    let points = stencil_points(centre, stencil, rays, lambdas);
    Some(SurfacePoint {
        x: points[OWN],
        n: stencil_normal(stencil, &points)?,
        camera: *centre,
    })
}

impl PixelGeometry {
    /// Point, normal and `dn/dlambda_k`: with `m = t_u x t_v`,
    /// `dm/dlambda_k = cu_k ray_k x t_v + cv_k t_u x ray_k` and `dn = (I - n n^T) dm / |m|`.
    /// `None` if the stencil's points are degenerate.
    pub fn new(
        centre: &Vector3<f64>,
        stencil: &Stencil,
        rays: &[Vector3<f64>; 5],
        lambdas: &[f64; 5],
    ) -> Option<PixelGeometry> {
        let points = stencil_points(centre, stencil, rays, lambdas);
        let (tu, tv) = tangents(stencil, &points);
        let (m, len) = cross_checked(&tu, &tv)?;
        let n = m / len;
        let (cu, cv) = (stencil.u_coefficients(), stencil.v_coefficients());
        let mut d_n = [Vector3::zeros(); 5];
        for k in 0..5 {
            if cu[k] != 0.0 || cv[k] != 0.0 {
                let dm = rays[k].cross(&tv) * cu[k] + tu.cross(&rays[k]) * cv[k];
                d_n[k] = (dm - n * n.dot(&dm)) / len;
            }
        }
        Some(PixelGeometry {
            point: SurfacePoint {
                x: points[OWN],
                n,
                camera: *centre,
            },
            ray: rays[OWN],
            d_n,
            stencil: *stencil,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::{assert_gradient, SeededRng};

    fn all_stencils() -> Vec<Stencil> {
        let mut out = Vec::new();
        for mask in 0..16u8 {
            let b = |i: u8| mask & (1 << i) != 0;
            out.extend(Stencil::from_mask(b(0), b(1), b(2), b(3)));
        }
        out
    }

    #[test]
    fn stencil_rules() {
        assert_eq!(all_stencils().len(), 9);
        assert_eq!(Stencil::from_mask(false, false, true, true), None);
        assert_eq!(Stencil::from_mask(true, true, false, false), None);
        let s = Stencil::from_mask(false, true, true, false).expect("one-sided both ways");
        assert_eq!(s.u_coefficients(), [-1.0, 0.0, 1.0, 0.0, 0.0]);
        assert_eq!(s.v_coefficients(), [-1.0, 0.0, 0.0, 1.0, 0.0]);
        assert!(s.uses(OWN) && s.uses(RIGHT) && s.uses(UP) && !s.uses(LEFT) && !s.uses(DOWN));
        let c = Stencil::CENTRAL;
        assert_eq!(c.u_coefficients(), [0.0, -1.0, 1.0, 0.0, 0.0]);
        assert_eq!(c.v_coefficients(), [0.0, 0.0, 0.0, 1.0, -1.0]);
        assert!(!c.uses(OWN));
    }

    fn test_camera() -> Camera {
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

    #[test]
    fn normal_jacobian_matches_finite_differences() {
        let cam = test_camera();
        let c = cam.centre();
        let mut rng = SeededRng::new(21);
        for stencil in all_stencils() {
            for _ in 0..10 {
                let (u, v) = (rng.uniform(100.0, 500.0), rng.uniform(100.0, 400.0));
                let rays = stencil_rays(&cam, u, v);
                let base = rng.uniform(500.0, 800.0);
                let mut lambdas = [0.0; 5].map(|_: f64| base + rng.uniform(-0.4, 0.4));
                // Garbage where the stencil does not look must not matter.
                for (k, l) in lambdas.iter_mut().enumerate() {
                    if k != OWN && !stencil.uses(k) {
                        *l = f64::NAN;
                    }
                }
                let g = PixelGeometry::new(&c, &stencil, &rays, &lambdas).expect("normal");
                assert!(g.d_n.iter().all(|d| d.dot(&g.point.n).abs() < 1e-12));
                let f = |p: &[f64]| {
                    let l = [p[0], p[1], p[2], p[3], p[4]];
                    surface_point(&c, &stencil, &rays, &l)
                        .map_or(Vector3::repeat(f64::NAN), |s| s.n)
                };
                assert_gradient("dn/dlambda", f, &lambdas, &g.d_n, 1e-3);
                let fx = |p: &[f64]| ray_point(&c, &rays[OWN], p[0]);
                assert_gradient("dx/dlambda", fx, &lambdas[..1], &[g.ray], 1e-3);
            }
        }
    }

    /// Ray-sphere intersection distance (nearest), if any.
    fn hit(c: &Vector3<f64>, d: &Vector3<f64>, centre: &Vector3<f64>, r: f64) -> Option<f64> {
        let oc = c - centre;
        let b = oc.dot(d);
        let disc = b * b - (oc.norm_squared() - r * r);
        (disc >= 0.0).then(|| -b - disc.sqrt())
    }

    /// Normal errors (degrees) on a sphere, split by stencil kind, for pixels whose true
    /// `cos gamma` lies in `[lo, hi)`.
    #[derive(Debug, Default)]
    struct SphereStats {
        central: Vec<f64>,
        one_sided: Vec<f64>,
        /// One-sided normals whose `cos gamma` exceeds the truth's (tilted towards the camera).
        one_sided_towards_camera: usize,
    }

    impl SphereStats {
        fn worst(v: &[f64]) -> f64 {
            v.iter().copied().fold(0.0, f64::max)
        }
        fn mean(v: &[f64]) -> f64 {
            v.iter().sum::<f64>() / v.len().max(1) as f64
        }
    }

    /// Render a sphere's depths with a camera of focal length `f` (image `w` x `h`), compute
    /// every mask pixel's stencil normal, assert it faces the camera, and collect errors.
    fn sphere_stats(f: f64, w: i32, h: i32, lo: f64, hi: f64) -> SphereStats {
        let eye = Vector3::new(0.0, -400.0, 500.0);
        let (cx, cy) = (f64::from(w) / 2.0 - 0.5, f64::from(h) / 2.0 - 0.5);
        let cam = Camera::look_at(
            f,
            f,
            cx,
            cy,
            w as u32,
            h as u32,
            eye,
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("valid camera");
        let c = cam.centre();
        let (sc, r) = (Vector3::new(5.0, -3.0, 2.0), 60.0);
        let lam: Vec<Option<f64>> = (0..w * h)
            .map(|i| hit(&c, &cam.ray(f64::from(i % w), f64::from(i / w)), &sc, r))
            .collect();
        let at = |u: i32, v: i32| -> Option<f64> {
            (u >= 0 && v >= 0 && u < w && v < h)
                .then(|| lam[(v * w + u) as usize])
                .flatten()
        };
        let mut stats = SphereStats::default();
        for v in 0..h {
            for u in 0..w {
                let Some(own) = at(u, v) else { continue };
                let nb = NEIGHBOUR_OFFSETS.map(|(du, dv)| at(u + du, v + dv));
                let inside = nb.map(|l| l.is_some());
                let Some(stencil) = Stencil::from_mask(inside[1], inside[2], inside[3], inside[4])
                else {
                    continue;
                };
                let lambdas = nb.map(|l| l.unwrap_or(f64::NAN));
                let rays = stencil_rays(&cam, f64::from(u), f64::from(v));
                let g = PixelGeometry::new(&c, &stencil, &rays, &lambdas).expect("normal");
                let x = g.point.x;
                assert!((x - cam.point(f64::from(u), f64::from(v), own)).norm() < 1e-9);
                let (n, view) = (g.point.n, (c - x).normalize());
                assert!(n.dot(&view) > 0.0, "normal faces away at ({u}, {v})");
                let truth = (x - sc) / r;
                let cos_gamma = truth.dot(&view);
                if !(lo..hi).contains(&cos_gamma) {
                    continue;
                }
                let err = n.dot(&truth).clamp(-1.0, 1.0).acos().to_degrees();
                if stencil == Stencil::CENTRAL {
                    stats.central.push(err);
                } else {
                    stats.one_sided.push(err);
                    stats.one_sided_towards_camera += usize::from(n.dot(&view) > cos_gamma);
                }
            }
        }
        stats
    }

    #[test]
    fn sphere_normals_face_the_camera_and_match_truth() {
        // Sphere of radius 60 mm about 640 mm away: about 75 px radius at f = 800.
        let all = sphere_stats(800.0, 640, 480, crate::model::COS_GAMMA_MIN, 1.01);
        let steep = sphere_stats(800.0, 640, 480, crate::model::COS_GAMMA_MIN, 0.2);
        let (ci, cs) = (
            SphereStats::worst(&all.central),
            SphereStats::worst(&steep.central),
        );
        let frontal = sphere_stats(800.0, 640, 480, 0.5, 1.01);
        eprintln!(
            "sphere: {} central, {} one-sided usable; central worst {ci:.3} deg ({cs:.3} deg at \
             cos gamma < 0.2, {:.3} deg at >= 0.5); one-sided worst {:.3} mean {:.3} deg",
            all.central.len(),
            all.one_sided.len(),
            SphereStats::worst(&frontal.central),
            SphereStats::worst(&all.one_sided),
            SphereStats::mean(&all.one_sided),
        );
        assert!(all.central.len() > 10_000 && all.one_sided.len() > 100);
        assert!(SphereStats::worst(&frontal.central) < 0.05);
        assert!(ci < 6.0, "central normal error {ci} deg");
        assert!(SphereStats::worst(&all.one_sided) < 15.0);
        assert!(SphereStats::mean(&all.one_sided) < 6.0);
        // At a convex silhouette the missing neighbour is the outer one, and the chord to the
        // inner one tilts the normal towards the camera: the sign of the O(h) error there.
        assert!(all.one_sided_towards_camera * 10 > all.one_sided.len() * 9);
    }

    #[test]
    fn one_sided_normals_are_first_order_consistent() {
        // The same surface points seen at pixel spacings h, h/2, h/4 (focal length doubled):
        // one-sided errors must shrink like h, central ones like h^2.
        let eye = Vector3::new(0.0, -400.0, 500.0);
        let (sc, r) = (Vector3::new(5.0, -3.0, 2.0), 60.0);
        let to_eye = (eye - sc).normalize();
        let side = to_eye.cross(&Vector3::z()).normalize();
        let one_sided: Vec<Stencil> = (0..16u8)
            .filter_map(|m| Stencil::from_mask(m & 1 != 0, m & 2 != 0, m & 4 != 0, m & 8 != 0))
            .filter(|s| *s != Stencil::CENTRAL)
            .collect();
        let mut rng = SeededRng::new(8);
        for g in [0.3, 0.6, 0.9] {
            let spin = rng.uniform(0.0, std::f64::consts::TAU);
            let perp = side * spin.cos() + to_eye.cross(&side) * spin.sin();
            let x = sc + (to_eye * g + perp * (1.0 - g * g).sqrt()) * r;
            let truth = (x - sc) / r;
            let error = |stencil: &Stencil, f: f64| {
                let cam =
                    Camera::look_at(f, f, 0.0, 0.0, 1, 1, eye, sc, Vector3::z()).expect("cam");
                let (u, v) = cam.project(&x);
                let rays = stencil_rays(&cam, u, v);
                let lambdas = rays.map(|d| hit(&cam.centre(), &d, &sc, r).unwrap_or(f64::NAN));
                let g = PixelGeometry::new(&cam.centre(), stencil, &rays, &lambdas).expect("n");
                g.point.n.dot(&truth).clamp(-1.0, 1.0).acos()
            };
            for stencil in &one_sided {
                let e = [800.0, 1600.0, 3200.0].map(|f| error(stencil, f));
                let (r1, r2) = (e[1] / e[0], e[2] / e[1]);
                assert!(
                    (0.4..0.6).contains(&r1) && (0.45..0.55).contains(&r2),
                    "{stencil:?} at cos gamma ~{g}: errors {e:?} (ratios {r1:.3}, {r2:.3})"
                );
            }
            let e = [800.0, 1600.0, 3200.0].map(|f| error(&Stencil::CENTRAL, f));
            assert!(
                e[2] / e[1] < 0.3 && e[1] / e[0] < 0.3,
                "central at {g}: {e:?}"
            );
        }
    }
}
