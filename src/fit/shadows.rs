//! Cast shadows from the fit's own shape: an observation whose lamp is hidden from its surface
//! point by the object itself is not modelled by eq 1 (it is dark, or lit only by
//! inter-reflection), so it is excluded, like unlit and grazing ones, and re-selected between
//! rounds as the shape and the lights move. Pure: no I/O.
//!
//! # The test
//! The distance map is the only shape there is, so the object is taken as a solid between its
//! visible surface and that surface mirrored about the depth of its outline: a point on pixel
//! `(u, v)` at distance `d` along the ray is inside when `front + tol < d < 2 mid − front`,
//! `front` the map's distance there, `mid` the median distance of the mask's outline pixels
//! (for a body of revolution seen from the side, the depth of its axis). That is exact for a
//! sphere, gives a vase its body, and no thickness at the outline, so that the space behind a
//! silhouette (which the camera cannot see either) is not mistaken for the object; a flat tile
//! facing the camera gets almost none (its bumps cast no shadow). The segment from the surface
//! point `x` towards the lamp is marched from [`START_MM`] off the surface to where it leaves
//! the object's bounding sphere (the sphere around every mapped point) or the mapped pixels'
//! bounding box, in steps of about [`STEP_PX`] pixel of its projection; the lamp is hidden when
//! a step is inside (`tol` = [`DEPTH_TOLERANCE_MM`]). Steps outside the mask or on a range hole
//! see free space.
//!
//! Near `x`, on a locally planar surface seen from the camera's side, a step towards a lamp
//! that lights `x` (`cos beta > 0`) stays in front of the surface, so the test does not shadow
//! a point by its own surface; [`START_MM`] absorbs curvature and the map's noise. What it cannot see: a thin object's back (a handle, a rim) is taken as solid
//! down to the bounding sphere.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::observations::{Observations, ShapeMaps};
use crate::geometry::Camera;

/// The march starts this far from the surface point (mm).
pub const START_MM: f64 = 2.0;
/// Steps of about this much of the segment's projection (pixels): an occluder narrower than
/// that along the march may be missed.
pub const STEP_PX: f64 = 2.0;
/// A step is inside when the mapped surface is this much nearer the camera (mm). At 1 mm the
/// test missed 4.9% of the true vase's cast shadows (shallow chords through its belly, whose
/// samples render black and were fitted as lit: RMS at the truth +10%); at 0 it misses 2.2% and
/// calls as many lit pairs shadowed as before (`the_distance_map_test_agrees_with_the_true_vases_shadows`).
/// A shadow missed biases the fit; one called wrongly loses a sample.
pub const DEPTH_TOLERANCE_MM: f64 = 0.0;
/// Most steps of one march (a segment crossing a whole 640-pixel frame).
const MAX_STEPS: usize = 1024;
/// The march looks at [`GROUP`] steps at a time first against the bounds of the
/// [`TILE`]-pixel tiles around them (see [`ShadowTest::clear`]): most groups of a lit
/// observation's march are in front of every surface near them and need no per-step look.
const GROUP: usize = 8;
/// Side of a tile of the coarse bounds (pixels).
const TILE: usize = 16;

/// The shadow test of one shape ([`ShadowTest::new`]).
#[derive(Debug, Clone)]
pub struct ShadowTest<'a> {
    camera: &'a Camera,
    camera_centre: Vector3<f64>,
    /// Per pixel, the squared distances along its ray between which a point is inside (see the
    /// module docs; empty where unmapped): `(front + tol + slope)²` and `(2 mid - front)²`,
    /// `slope` the map's largest change to a mapped 4-neighbour (a step rounded to this pixel
    /// may be that far off the surface, most where it is seen at a grazing angle).
    inside: Vec<(f64, f64)>,
    /// Per tile of [`TILE`] x [`TILE`] pixels, the least `near` and the largest `far` of
    /// `inside` over it and its 8 neighbours (row-major, `tiles_wide` per row).
    coarse: Vec<(f64, f64)>,
    tiles_wide: usize,
    /// The least `near` and the largest `far` of `inside` over the whole map: a rest of a march
    /// whose squared distances all lie below the one or above the other is clear.
    whole: (f64, f64),
    /// The bounding sphere of the mapped points.
    centre: Vector3<f64>,
    radius: f64,
    /// The mapped pixels' bounding box `(u0, v0, u1, v1)`: a march whose projection leaves it
    /// cannot come back (the projection of a segment is a segment, the box is convex).
    bbox: (f64, f64, f64, f64),
}

impl<'a> ShadowTest<'a> {
    /// The test against `maps`' shape; `None` when no pixel is mapped.
    pub fn new(maps: &'a ShapeMaps) -> Option<ShadowTest<'a>> {
        let cam = &maps.camera;
        let w = cam.width() as usize;
        let mapped: Vec<usize> = (0..maps.range.len())
            .filter(|&i| maps.mask[i] && maps.range[i].is_finite() && maps.range[i] > 0.0)
            .collect();
        if mapped.is_empty() {
            return None;
        }
        let h = cam.height() as usize;
        let in_mask = |u: i64, v: i64| {
            u >= 0
                && v >= 0
                && (u as usize) < w
                && (v as usize) < h
                && maps.mask[v as usize * w + u as usize]
        };
        let mut outline: Vec<f64> = mapped
            .iter()
            .filter(|&&i| {
                let (u, v) = ((i % w) as i64, (i / w) as i64);
                !(in_mask(u - 1, v) && in_mask(u + 1, v) && in_mask(u, v - 1) && in_mask(u, v + 1))
            })
            .map(|&i| f64::from(maps.range[i]))
            .collect();
        outline.sort_by(f64::total_cmp);
        let mid = outline.get(outline.len() / 2).copied()?;
        let mut bbox = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for &i in &mapped {
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            bbox = (bbox.0.min(u), bbox.1.min(v), bbox.2.max(u), bbox.3.max(v));
        }
        let points: Vec<Vector3<f64>> = mapped
            .iter()
            .map(|&i| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                cam.point(u, v, f64::from(maps.range[i]))
            })
            .collect();
        let centre = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
        let radius = points
            .iter()
            .map(|p| (p - centre).norm())
            .fold(0.0, f64::max);
        let range = &maps.range;
        let inside: Vec<(f64, f64)> = (0..range.len())
            .map(|k| {
                let front = f64::from(range[k]);
                if !(maps.mask[k] && front.is_finite()) {
                    return (f64::INFINITY, f64::NEG_INFINITY);
                }
                let (u, v) = ((k % w) as i64, (k / w) as i64);
                let slope = [(u - 1, v), (u + 1, v), (u, v - 1), (u, v + 1)]
                    .into_iter()
                    .filter(|&(a, b)| in_mask(a, b))
                    .map(|(a, b)| (f64::from(range[b as usize * w + a as usize]) - front).abs())
                    .filter(|d| d.is_finite())
                    .fold(0.0, f64::max);
                let near = front + DEPTH_TOLERANCE_MM + slope;
                let far = (2.0 * mid - front).max(0.0);
                (near * near, far * far)
            })
            .collect();
        let (coarse, tiles_wide) = coarse_bounds(&inside, w, h);
        let whole = inside.iter().fold(
            (f64::INFINITY, f64::NEG_INFINITY),
            |(n, f), &(near, far)| (n.min(near), f.max(far)),
        );
        Some(ShadowTest {
            camera: cam,
            camera_centre: cam.centre(),
            inside,
            coarse,
            tiles_wide,
            whole,
            centre,
            radius: radius + DEPTH_TOLERANCE_MM,
            // Up to +0.49 so that a step in the box rounds to a pixel of the frame.
            bbox: (bbox.0 - 0.5, bbox.1 - 0.5, bbox.2 + 0.49, bbox.3 + 0.49),
        })
    }

    /// Whether the object hides `lamp` from the surface point `x` (see the module docs).
    pub fn shadowed(&self, x: &Vector3<f64>, lamp: &Vector3<f64>) -> bool {
        self.march(x, lamp, true)
    }

    /// [`Self::shadowed`], with the coarse look ahead of the steps or without it (the same
    /// answer, slower: for the tests).
    fn march(&self, x: &Vector3<f64>, lamp: &Vector3<f64>, coarse: bool) -> bool {
        let d = lamp - x;
        let len = d.norm();
        // A NaN length (a non-finite point) is no shadow either.
        if len.is_nan() || len <= START_MM {
            return false;
        }
        let dir = d / len;
        // Where the ray x + s dir leaves the bounding sphere (s in mm), at most at the lamp.
        let oc = x - self.centre;
        let b = oc.dot(&dir);
        let disc = b * b - (oc.norm_squared() - self.radius * self.radius);
        if disc <= 0.0 {
            return false;
        }
        let end = (-b + disc.sqrt()).min(len);
        if end <= START_MM {
            return false;
        }
        let a = x + dir * START_MM;
        let z = x + dir * end;
        // The projection is linear in homogeneous coordinates along the segment.
        let p = self.camera.p();
        let (ha, hz) = (p * a.push(1.0), p * z.push(1.0));
        if ha.z <= 0.0 || hz.z <= 0.0 {
            return false;
        }
        let px = ((hz.x / hz.z - ha.x / ha.z).powi(2) + (hz.y / hz.z - ha.y / ha.z).powi(2)).sqrt();
        let steps = ((px / STEP_PX).ceil() as usize).clamp(1, MAX_STEPS);
        let w = self.camera.width() as usize;
        let (u0, v0, u1, v1) = self.bbox;
        let (ya, dy) = (a - self.camera_centre, z - a);
        let dh = hz - ha;
        let sample = |i: usize| {
            let t = i as f64 / steps as f64;
            let h = ha + dh * t;
            (h.x / h.z, h.y / h.z, t)
        };
        let in_box = |u: f64, v: f64| u >= u0 && u <= u1 && v >= v0 && v <= v1;
        let d2 = |t: f64| (ya + dy * t).norm_squared();
        // `d2` is convex in `t`: on `[t, 1]` it is at most `max(d2(t), d2(1))`, and at least its
        // value at the vertex (clamped), so the rest of a march can be cleared at once.
        let vertex = -ya.dot(&dy) / dy.norm_squared();
        let end_d2 = d2(1.0);
        let rest_clear = |t: f64| {
            let least = d2(if vertex.is_finite() {
                vertex.clamp(t, 1.0)
            } else {
                t
            });
            d2(t).max(end_d2) <= self.whole.0 || least >= self.whole.1
        };
        let mut first = 0;
        while first <= steps {
            if coarse && rest_clear(first as f64 / steps as f64) {
                return false;
            }
            let last = (first + GROUP - 1).min(steps);
            if coarse && self.clear(sample(first), sample(last), &ya, &dy, in_box) {
                first = last + 1;
                continue;
            }
            for i in first..=last {
                let (u, v, t) = sample(i);
                if !in_box(u, v) {
                    // Started inside the box (at the surface point's pixel): gone for good.
                    if i > 0 {
                        return false;
                    }
                    continue;
                }
                // In the box, u and v >= -0.5: truncating `+ 0.5` rounds (and is not a libm
                // call).
                let k = (v + 0.5) as usize * w + (u + 0.5) as usize;
                let (near, far) = self.inside[k];
                let d2 = (ya + dy * t).norm_squared();
                if d2 > near && d2 < far {
                    return true;
                }
            }
            first = last + 1;
        }
        false
    }

    /// Whether no step from sample `a` to sample `b` (each `(u, v, t)`, both in the box) of the
    /// march `ya + t dy` (from the camera centre) can be inside: the steps' squared distances
    /// lie between the segment's least and largest (`|ya + t dy|²` is convex in `t`), and
    /// their pixels in the tiles around `a`'s when `b`'s tile is one of them (the projection
    /// is a straight segment).
    fn clear(
        &self,
        a: (f64, f64, f64),
        b: (f64, f64, f64),
        ya: &Vector3<f64>,
        dy: &Vector3<f64>,
        in_box: impl Fn(f64, f64) -> bool,
    ) -> bool {
        let ((ua, va, ta), (ub, vb, tb)) = (a, b);
        if !(in_box(ua, va) && in_box(ub, vb)) {
            return false;
        }
        let tile = |u: f64, v: f64| ((u + 0.5) as usize / TILE, (v + 0.5) as usize / TILE);
        let ((xa, ya_t), (xb, yb_t)) = (tile(ua, va), tile(ub, vb));
        if xa.abs_diff(xb) > 1 || ya_t.abs_diff(yb_t) > 1 {
            return false;
        }
        let (near, far) = self.coarse[ya_t * self.tiles_wide + xa];
        let d2 = |t: f64| (ya + dy * t).norm_squared();
        let largest = d2(ta).max(d2(tb));
        let vertex = -ya.dot(dy) / dy.norm_squared();
        let least = d2(if vertex.is_finite() {
            vertex.clamp(ta, tb)
        } else {
            ta
        });
        largest <= near || least >= far
    }
}

/// Per tile of [`TILE`] pixels, the least `near` and the largest `far` of `inside` over the
/// tile and its 8 neighbours, and the number of tiles per row.
fn coarse_bounds(inside: &[(f64, f64)], w: usize, h: usize) -> (Vec<(f64, f64)>, usize) {
    let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let mut own = vec![(f64::INFINITY, f64::NEG_INFINITY); tw * th];
    for (k, &(near, far)) in inside.iter().enumerate() {
        let t = &mut own[(k / w) / TILE * tw + (k % w) / TILE];
        *t = (t.0.min(near), t.1.max(far));
    }
    let mut around = own.clone();
    for ty in 0..th {
        for tx in 0..tw {
            let mut b = (f64::INFINITY, f64::NEG_INFINITY);
            for ny in ty.saturating_sub(1)..(ty + 2).min(th) {
                for nx in tx.saturating_sub(1)..(tx + 2).min(tw) {
                    let o = own[ny * tw + nx];
                    b = (b.0.min(o.0), b.1.max(o.1));
                }
            }
            around[ty * tw + tx] = b;
        }
    }
    (around, tw)
}

/// `obs` less the observations in a cast shadow of `maps`' shape (under each observation's own
/// point and light), and how many were dropped; pixels left without one are dropped too
/// (counted as `excluded_no_observations`).
pub fn drop_shadowed(obs: &Observations, maps: &ShapeMaps) -> (Observations, usize) {
    let Some(test) = ShadowTest::new(maps) else {
        return (obs.clone(), 0);
    };
    let keep: Vec<Vec<bool>> = (0..obs.pixel_count())
        .into_par_iter()
        .map(|p| {
            let x = obs.pixels[p].point.x;
            obs.range(p)
                .map(|k| !test.shadowed(&x, &obs.frames[obs.frame_of[k] as usize].light.position))
                .collect()
        })
        .collect();
    let (mut out, emptied) = obs.filtered(|_| true, |p, k| keep[p][k - obs.range(p).start], true);
    let dropped = obs.len() - out.len();
    out.counts.excluded_no_observations += emptied;
    out.counts.observations = out.len();
    out.counts.pixels = out.pixels.len();
    out.counts.shadowed_observations += dropped;
    (out, dropped)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera 1000 mm from the origin on +x looking at it, 200x200 pixels.
    fn camera() -> Camera {
        Camera::look_at(
            600.0,
            600.0,
            99.5,
            99.5,
            200,
            200,
            Vector3::new(1000.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera")
    }

    /// The distance map of a sphere of radius `r` at the origin, and its mask.
    fn sphere_maps(r: f64) -> ShapeMaps {
        let camera = camera();
        let c = camera.centre();
        let (w, h) = (200usize, 200usize);
        let mut mask = vec![false; w * h];
        let mut range = vec![f32::NAN; w * h];
        for v in 0..h {
            for u in 0..w {
                let ray = camera.ray(u as f64, v as f64);
                let b = c.dot(&ray);
                let disc = b * b - (c.norm_squared() - r * r);
                if disc > 0.0 {
                    mask[v * w + u] = true;
                    range[v * w + u] = (-b - disc.sqrt()) as f32;
                }
            }
        }
        ShapeMaps {
            camera,
            mask,
            range,
        }
    }

    /// A sphere of radius 20 at (200, 0, 0), in front of one of radius 100 at the origin.
    fn two_spheres() -> ShapeMaps {
        let camera = camera();
        let c = camera.centre();
        let (w, h) = (200usize, 200usize);
        let big = (Vector3::zeros(), 100.0);
        let small = (Vector3::new(200.0, 0.0, 0.0), 20.0);
        let mut mask = vec![false; w * h];
        let mut range = vec![f32::NAN; w * h];
        for v in 0..h {
            for u in 0..w {
                let ray = camera.ray(u as f64, v as f64);
                let hit = |(o, r): (Vector3<f64>, f64)| {
                    let oc = c - o;
                    let b = oc.dot(&ray);
                    let disc = b * b - (oc.norm_squared() - r * r);
                    (disc > 0.0).then(|| -b - disc.sqrt())
                };
                let t = match (hit(small), hit(big)) {
                    (Some(a), _) => Some(a),
                    (None, b) => b,
                };
                if let Some(t) = t {
                    mask[v * w + u] = true;
                    range[v * w + u] = t as f32;
                }
            }
        }
        ShapeMaps {
            camera,
            mask,
            range,
        }
    }

    #[test]
    fn a_convex_object_shadows_only_points_facing_away_from_the_lamp() {
        let maps = sphere_maps(100.0);
        let test = ShadowTest::new(&maps).expect("mapped");
        let c = maps.camera.centre();
        let mut checked = 0;
        // Every visible point against lamps all around: on a sphere, the lamp is hidden
        // exactly when it is below the point's horizon (cos beta < 0); lit points are never
        // shadowed and points well past the terminator are.
        for (i, lambda) in maps.range.iter().enumerate().step_by(37) {
            if !lambda.is_finite() {
                continue;
            }
            let (u, v) = ((i % 200) as f64, (i / 200) as f64);
            let x = maps.camera.point(u, v, f64::from(*lambda));
            let n = x.normalize();
            for a in (-170..=170).step_by(20) {
                let a = f64::from(a).to_radians();
                let lamp = Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), 150.0);
                let cos_beta = n.dot(&(lamp - x).normalize());
                let hidden = test.shadowed(&x, &lamp);
                if cos_beta > 0.05 {
                    assert!(!hidden, "lit point {x:?} lamp {lamp:?} cos beta {cos_beta}");
                    checked += 1;
                } else if cos_beta < -0.2 && (x - c).dot(&(lamp - x)) < 0.0 {
                    // Towards the far side (away from the camera): through the solid.
                    assert!(hidden, "{x:?} lamp {lamp:?} cos beta {cos_beta}");
                    checked += 1;
                }
            }
        }
        assert!(checked > 1000, "{checked}");
    }

    #[test]
    fn the_coarse_look_ahead_changes_no_answer() {
        let maps = two_spheres();
        let test = ShadowTest::new(&maps).expect("mapped");
        let mut rng = crate::rng::SplitMix64::new(5);
        let (mut hidden, mut checked) = (0, 0);
        for (i, lambda) in maps.range.iter().enumerate().step_by(7) {
            if !lambda.is_finite() {
                continue;
            }
            let (u, v) = ((i % 200) as f64, (i / 200) as f64);
            let x = maps.camera.point(u, v, f64::from(*lambda));
            for _ in 0..8 {
                let a = rng.uniform(-std::f64::consts::PI, std::f64::consts::PI);
                let lamp =
                    Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), rng.uniform(-300.0, 300.0));
                let want = test.march(&x, &lamp, false);
                assert_eq!(test.march(&x, &lamp, true), want, "{x:?} lamp {lamp:?}");
                hidden += usize::from(want);
                checked += 1;
            }
        }
        // Both answers are common, so both paths of the look-ahead were taken.
        assert!(
            hidden > checked / 10 && hidden < checked * 9 / 10,
            "{hidden} of {checked}"
        );
    }

    #[test]
    fn a_body_in_front_casts_a_shadow_behind_it() {
        // A small sphere in front of a large one (nearer the camera): the large one's points
        // behind it, seen from a lamp behind the camera's side of the small one, are hidden.
        let maps = two_spheres();
        let c = maps.camera.centre();
        let small = (Vector3::new(200.0, 0.0, 0.0), 20.0);
        let test = ShadowTest::new(&maps).expect("mapped");
        // A point on the big sphere's front, high enough that the camera sees it past the
        // small one (its ray passes 35 mm above the small sphere's centre).
        let x = Vector3::new((100.0f64.powi(2) - 40.0f64.powi(2)).sqrt(), 0.0, 40.0);
        assert!(
            !test.shadowed(&x, &(c + (x - c) * 0.5)),
            "towards the camera: lit"
        );
        // The lamp straight out through the small sphere: hidden. Rotated aside: lit.
        let through = x + (small.0 - x).normalize() * 600.0;
        assert!(test.shadowed(&x, &through));
        let aside = Vector3::new(500.0, 400.0, 100.0);
        assert!(!test.shadowed(&x, &aside));
    }

    /// The test against the renderer's: `synth` intersects the true vase; this test marches
    /// through its distance map. On the small vase with the true distances and lights, over
    /// every lit (pixel, frame) pair of every third plan position, a true cast shadow is a hit
    /// beyond [`START_MM`] (a nearer one is the surface's own curvature at a grazing lamp, dark
    /// either way). Measured: 2,632 shadowed by both, 60 missed (2.2%), 145 called shadowed
    /// that are lit, of 133,672 lit pairs (at a 1 mm depth tolerance: 131 missed, 141 extra).
    /// Tolerances: under 3% missed, under 10% extra.
    #[test]
    fn the_distance_map_test_agrees_with_the_true_vases_shadows() {
        use crate::config::{Config, SceneKind};
        use crate::model::shading;
        use crate::rig::plan::Plan;
        use crate::synth::{Size, SyntheticCamera};
        let mut config = Config::embedded_default().expect("embedded config");
        config.camera.synthetic.scene = SceneKind::Vase;
        Size::Small.apply(&mut config.camera);
        let cam = SyntheticCamera::from_config(&config).expect("camera");
        let (scene, truth) = (cam.scene(), cam.truth());
        let maps = ShapeMaps {
            camera: cam.camera().clone(),
            mask: truth.mask.clone(),
            range: truth.hit_lambda.iter().map(|&l| l as f32).collect(),
        };
        let test = ShadowTest::new(&maps).expect("mapped");
        let plan = Plan::from_config(&config).expect("plan");
        let (mut lit, mut both, mut missed, mut extra) = (0usize, 0usize, 0usize, 0usize);
        let mut missed_at = Vec::new();
        for p in plan.positions.iter().step_by(3) {
            let light = cam.true_light(p.height, p.angle_deg).expect("light");
            for (k, point) in truth.points.iter().enumerate() {
                let s = shading(&point.n, &point.x, &point.camera, &light.position);
                if s.cos_beta <= 0.0 {
                    continue;
                }
                lit += 1;
                let n = scene.shape.normal(&point.x);
                let start = point.x + n * 1e-3;
                let to = light.position - start;
                let d = to.norm();
                // A hit within START_MM of the point is the surface's own curvature at a
                // grazing lamp (cos beta ~ 0, so dark either way): not a cast shadow.
                let truly = scene
                    .shape
                    .intersect(&start, &(to / d), START_MM, d)
                    .is_some();
                let ours = test.shadowed(&point.x, &light.position);
                match (truly, ours) {
                    (true, true) => both += 1,
                    (true, false) => {
                        missed += 1;
                        missed_at.push((truth.pixels[k], p.height, p.angle_deg));
                    }
                    (false, true) => extra += 1,
                    (false, false) => {}
                }
            }
        }
        println!(
            "lit {lit}: shadowed by both {both}, missed {missed}, extra {extra}; first missed \
             (pixel, height, angle) {:?}",
            &missed_at[..missed_at.len().min(6)]
        );
        let truly = both + missed;
        assert!(truly > 1000, "{truly} true shadows");
        assert!(missed * 100 < 3 * truly, "missed {missed} of {truly}");
        assert!(extra * 10 < truly, "extra {extra} against {truly}");
    }
}
