//! Analytic shapes in the object frame (mm, z up, centred at the origin, ~100 mm radius), and
//! exact ray casting: the distance `lambda` along a pixel's unit ray to the first surface point
//! (eq 12), in f64.
//!
//! Every shape is a solid given by an implicit function `g` (negative inside, zero on the
//! surface) with a known Lipschitz bound `L` along any unit direction. Rays are sphere-traced
//! (steps of `g / L` can never jump over the surface, with a floor of [`MIN_STEP`] so grazing
//! rays progress) and the first sign change is bisected to machine precision, so a hit lies on
//! the analytic surface to ~1e-9 mm. The sphere is intersected in closed form. A grazing chord
//! shorter than [`MIN_STEP`] may be missed; such pixels see the surface edge-on and would be
//! unusable anyway.

use nalgebra::Vector3;

use crate::config::SceneKind;

/// Smallest sphere-tracing step (mm).
pub const MIN_STEP: f64 = 1e-3;

/// Bound on sphere-tracing steps per ray (grazing rays take many small steps).
const MAX_STEPS: usize = 200_000;

/// A sphere.
#[derive(Debug, Clone, PartialEq)]
pub struct Sphere {
    /// Centre (object frame).
    pub centre: Vector3<f64>,
    /// Radius (mm).
    pub radius: f64,
}

/// A pot-like solid of revolution about the z axis: a smooth profile `r(z)` with a narrow foot,
/// a belly and a neck under a slightly flared lip, closed by flat caps at `z0` and `z1`.
#[derive(Debug, Clone, PartialEq)]
pub struct Vase {
    /// Bottom cap height.
    pub z0: f64,
    /// Top cap (mouth) height.
    pub z1: f64,
    /// Lipschitz bound of `rho - r(z)` along a unit direction: `1 + max |r'|` (with margin).
    lipschitz: f64,
}

/// A square tile facing +x (the default camera) whose front face is the height field
/// `x = h(y, z)` of gentle bumps (amplitude ~2 mm, slopes < 0.33), `|y|, |z| <= half`, a slab of
/// thickness `thickness` behind it.
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    /// Half the side length (mm).
    pub half: f64,
    /// Slab thickness behind the front face (mm).
    pub thickness: f64,
}

/// One of the analytic shapes.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// See [`Sphere`].
    Sphere(Sphere),
    /// See [`Vase`].
    Vase(Vase),
    /// See [`Tile`].
    Tile(Tile),
}

impl Vase {
    /// The pot: 180 mm tall, belly radius 85 mm at z ~ -22, neck radius ~37 mm, lip 43 mm.
    pub fn pot() -> Vase {
        let mut vase = Vase {
            z0: -90.0,
            z1: 90.0,
            lipschitz: 0.0,
        };
        // Max |r'| over a range wider than [z0, z1] (the profile's tails are evaluated outside
        // the caps too, where max() with the caps takes over).
        let (lo, hi) = (vase.z0 - 90.0, vase.z1 + 90.0);
        let n = 20_000;
        let max_slope = (0..=n)
            .map(|i| vase.profile(lo + (hi - lo) * i as f64 / n as f64).1.abs())
            .fold(0.0, f64::max);
        vase.lipschitz = 1.0 + 1.05 * max_slope + 1e-3;
        vase
    }

    /// `(r(z), r'(z))`.
    pub fn profile(&self, z: f64) -> (f64, f64) {
        let span = self.z1 - self.z0;
        let s = (z - self.z0) / span;
        let (a, wa) = (s - 0.38, 0.22);
        let (b, wb) = (s - 1.0, 0.12);
        let e1 = (-(a / wa).powi(2)).exp();
        let e2 = (-(b / wb).powi(2)).exp();
        let r = 35.0 + 50.0 * e1 + 8.0 * e2;
        let dr_ds = 50.0 * e1 * (-2.0 * a / (wa * wa)) + 8.0 * e2 * (-2.0 * b / (wb * wb));
        (r, dr_ds / span)
    }
}

impl Tile {
    /// The default tile: 150 mm square, 10 mm thick.
    pub fn bumpy() -> Tile {
        Tile {
            half: 75.0,
            thickness: 10.0,
        }
    }

    /// `(h, dh/dy, dh/dz)` of the front face.
    pub fn height(&self, y: f64, z: f64) -> (f64, f64, f64) {
        let k1 = std::f64::consts::TAU / 45.0;
        let k2 = std::f64::consts::TAU / 70.0;
        let (sy, cy) = (k1 * y).sin_cos();
        let (sz, cz) = (k1 * z).sin_cos();
        let ph = k2 * (y + 0.6 * z) + 0.5;
        let (sp, cp) = ph.sin_cos();
        let h = 1.2 * sy * sz + 0.8 * cp;
        let hy = 1.2 * k1 * cy * sz - 0.8 * k2 * sp;
        let hz = 1.2 * k1 * sy * cz - 0.8 * k2 * 0.6 * sp;
        (h, hy, hz)
    }

    /// Bound on `|grad h|`: `1.2 k1 sqrt(2) + 0.8 k2 sqrt(1.36)`.
    fn max_slope() -> f64 {
        let k1 = std::f64::consts::TAU / 45.0;
        let k2 = std::f64::consts::TAU / 70.0;
        1.2 * k1 * 2f64.sqrt() + 0.8 * k2 * 1.36f64.sqrt()
    }
}

impl Shape {
    /// The shape of a scene (the two-glaze scene is the vase).
    pub fn for_scene(kind: SceneKind) -> Shape {
        match kind {
            SceneKind::Sphere => Shape::Sphere(Sphere {
                centre: Vector3::zeros(),
                radius: 90.0,
            }),
            SceneKind::Vase | SceneKind::TwoGlaze => Shape::Vase(Vase::pot()),
            SceneKind::Tile => Shape::Tile(Tile::bumpy()),
        }
    }

    /// Radius of a sphere about the origin that contains the shape.
    pub fn bounding_radius(&self) -> f64 {
        match self {
            Shape::Sphere(s) => s.centre.norm() + s.radius,
            Shape::Vase(v) => {
                // Profile radius at most 85.1 mm, caps at +-90 mm.
                let r_max = 86.0;
                (r_max * r_max + v.z0.abs().max(v.z1.abs()).powi(2)).sqrt()
            }
            Shape::Tile(t) => (2.0 * t.half * t.half + (t.thickness + 3.0).powi(2)).sqrt(),
        }
    }

    /// The implicit function: negative inside, zero on the surface, Lipschitz with
    /// [`Shape::lipschitz`] along unit directions.
    pub fn implicit(&self, x: &Vector3<f64>) -> f64 {
        match self {
            Shape::Sphere(s) => (x - s.centre).norm() - s.radius,
            Shape::Vase(v) => {
                let rho = x.x.hypot(x.y);
                let side = rho - v.profile(x.z).0;
                side.max(v.z0 - x.z).max(x.z - v.z1)
            }
            Shape::Tile(t) => {
                let h = t.height(x.y, x.z).0;
                let front = x.x - h;
                front
                    .max(-t.thickness - front)
                    .max(x.y.abs() - t.half)
                    .max(x.z.abs() - t.half)
            }
        }
    }

    /// A Lipschitz bound of [`Shape::implicit`] along any unit direction.
    pub fn lipschitz(&self) -> f64 {
        match self {
            Shape::Sphere(_) => 1.0,
            Shape::Vase(v) => v.lipschitz,
            Shape::Tile(_) => (1.0 + Tile::max_slope().powi(2)).sqrt() * 1.01,
        }
    }

    /// The analytic outward unit normal at a surface point `x` (of the face that is active
    /// there: side or cap, front or edge).
    pub fn normal(&self, x: &Vector3<f64>) -> Vector3<f64> {
        match self {
            Shape::Sphere(s) => (x - s.centre).normalize(),
            Shape::Vase(v) => {
                let rho = x.x.hypot(x.y);
                let (r, dr) = v.profile(x.z);
                let side = rho - r;
                let (bottom, top) = (v.z0 - x.z, x.z - v.z1);
                if side >= bottom && side >= top && rho > 0.0 {
                    Vector3::new(x.x / rho, x.y / rho, -dr).normalize()
                } else if top >= bottom {
                    Vector3::z()
                } else {
                    -Vector3::z()
                }
            }
            Shape::Tile(t) => {
                let (h, hy, hz) = t.height(x.y, x.z);
                let front = x.x - h;
                let terms = [
                    front,
                    -t.thickness - front,
                    x.y.abs() - t.half,
                    x.z.abs() - t.half,
                ];
                let k = (0..4)
                    .max_by(|&a, &b| terms[a].total_cmp(&terms[b]))
                    .unwrap_or(0);
                match k {
                    0 => Vector3::new(1.0, -hy, -hz).normalize(),
                    1 => Vector3::new(-1.0, hy, hz).normalize(),
                    2 => Vector3::y() * x.y.signum(),
                    _ => Vector3::z() * x.z.signum(),
                }
            }
        }
    }

    /// The first `t` in `(t_min, t_max)` where the ray `origin + t dir` (`dir` unit) enters the
    /// solid; `None` if it misses or `origin` is inside.
    pub fn intersect(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> Option<f64> {
        if let Shape::Sphere(s) = self {
            let oc = origin - s.centre;
            let b = dir.dot(&oc);
            let c = oc.norm_squared() - s.radius * s.radius;
            let disc = b * b - c;
            if c <= 0.0 || disc < 0.0 {
                return None;
            }
            // The nearer root, computed without cancellation (b < 0 when the sphere is ahead).
            let q = -b + disc.sqrt() * (-b).signum();
            let (t0, t1) = (q, c / q);
            let t = t0.min(t1);
            return (t > t_min && t < t_max).then_some(t);
        }
        self.trace(origin, dir, t_min, t_max)
    }

    /// Sphere tracing with bisection of the first sign change (see the module docs).
    fn trace(
        &self,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
        t_min: f64,
        t_max: f64,
    ) -> Option<f64> {
        let l = self.lipschitz();
        let at = |t: f64| self.implicit(&(origin + dir * t));
        let mut t = t_min;
        let mut g = at(t);
        if g <= 0.0 {
            return None;
        }
        for _ in 0..MAX_STEPS {
            let next = t + (g / l).max(MIN_STEP);
            if next >= t_max {
                return None;
            }
            let g_next = at(next);
            if g_next <= 0.0 {
                return Some(bisect(&at, t, next));
            }
            t = next;
            g = g_next;
        }
        None
    }
}

/// The root of `f` in `[lo, hi]` with `f(lo) > 0 >= f(hi)`, to the last bits of f64.
fn bisect(f: &impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if f(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Camera;

    fn camera(f: f64, w: u32, h: u32) -> Camera {
        Camera::look_at(
            f,
            f,
            f64::from(w) / 2.0 - 0.5,
            f64::from(h) / 2.0 - 0.5,
            w,
            h,
            Vector3::new(1000.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera")
    }

    /// Every ray-cast distance re-projects to its pixel and lies on the analytic surface; a
    /// point slightly before it is outside, and the normal is a unit vector facing the ray.
    #[test]
    fn hits_reproject_and_lie_on_the_surface() {
        let cam = camera(520.0, 128, 96);
        let c = cam.centre();
        for kind in [SceneKind::Sphere, SceneKind::Vase, SceneKind::Tile] {
            let shape = Shape::for_scene(kind);
            let t_max = c.norm() + 2.0 * shape.bounding_radius();
            let mut hits = 0;
            for v in 0..96 {
                for u in 0..128 {
                    let (uf, vf) = (f64::from(u), f64::from(v));
                    let ray = cam.ray(uf, vf);
                    let Some(lambda) = shape.intersect(&c, &ray, 0.0, t_max) else {
                        continue;
                    };
                    hits += 1;
                    let x = cam.point(uf, vf, lambda);
                    let (pu, pv) = cam.project(&x);
                    assert!((pu - uf).abs() < 1e-9 && (pv - vf).abs() < 1e-9, "{kind:?}");
                    let g = shape.implicit(&x);
                    assert!(g.abs() < 1e-6, "{kind:?} ({u}, {v}): g = {g:e}");
                    assert!(shape.implicit(&cam.point(uf, vf, lambda - 0.01)) > 0.0);
                    let n = shape.normal(&x);
                    assert!((n.norm() - 1.0).abs() < 1e-12);
                    assert!(n.dot(&ray) < 1e-9, "{kind:?} normal faces away at ({u}, {v})");
                }
            }
            assert!(hits > 1000, "{kind:?}: {hits} hits");
        }
    }

    #[test]
    fn vase_profile_derivative_and_shape() {
        let v = Vase::pot();
        for i in 0..=100 {
            let z = -90.0 + 1.8 * f64::from(i);
            let h = 1e-5;
            let fd = (v.profile(z + h).0 - v.profile(z - h).0) / (2.0 * h);
            assert!((fd - v.profile(z).1).abs() < 1e-7, "r'({z})");
        }
        let (belly, _) = v.profile(-90.0 + 0.38 * 180.0);
        let (neck, _) = v.profile(-90.0 + 0.8 * 180.0);
        assert!(belly > 84.0 && belly < 86.0 && neck < 40.0, "{belly} {neck}");
        let tile = Tile::bumpy();
        let (_, hy, hz) = tile.height(3.0, -7.0);
        let d = 1e-6;
        let fy = (tile.height(3.0 + d, -7.0).0 - tile.height(3.0 - d, -7.0).0) / (2.0 * d);
        let fz = (tile.height(3.0, -7.0 + d).0 - tile.height(3.0, -7.0 - d).0) / (2.0 * d);
        assert!((fy - hy).abs() < 1e-7 && (fz - hz).abs() < 1e-7);
        // The analytic bound really bounds the slope.
        let mut worst: f64 = 0.0;
        for i in 0..200 {
            for j in 0..200 {
                let (_, a, b) = tile.height(f64::from(i) - 100.0, f64::from(j) - 100.0);
                worst = worst.max(a.hypot(b));
            }
        }
        assert!(worst <= Tile::max_slope() && worst > 0.2, "{worst}");
    }

    /// The bounding radius really bounds: sample hits from many directions.
    #[test]
    fn shapes_fit_their_bounding_sphere() {
        let mut s = crate::synth::noise::Stream::new(9);
        for kind in [SceneKind::Sphere, SceneKind::Vase, SceneKind::Tile] {
            let shape = Shape::for_scene(kind);
            let r = shape.bounding_radius();
            for _ in 0..500 {
                let dir = s.unit_vector();
                let origin = -dir * (3.0 * r);
                if let Some(t) = shape.intersect(&origin, &dir, 0.0, 6.0 * r) {
                    assert!((origin + dir * t).norm() <= r + 1e-9, "{kind:?}");
                }
            }
        }
    }
}
