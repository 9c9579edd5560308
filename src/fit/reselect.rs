//! Re-selection both ways: an observation dropped in one round comes back in a later one when
//! the fitted shape and lights make it usable again. Pure: no I/O.
//!
//! The load keeps, beside the usable observations, a [`Pool`]: the samples of every
//! `(pixel, frame)` pair within [`RESERVE_MARGIN`] of the usability rule under the recorded
//! geometry (the range map's normal, the commanded light). The rule is applied at load under a
//! normal 10-20 degrees off and lights ~25 mm off, so the pairs near its edge are the ones a
//! fitted geometry moves across, both ways. Between rounds [`reselect`] takes, for each pixel
//! still fitted, the pool's observations usable under the pixel's current point and normal and
//! the current lights and, with shadows on, not in a cast shadow of the current shape (one out
//! of the fit must be [`READMIT_BAND`] inside the rule, a band against flipping):
//! - an observation already in the fit keeps its state (a censored channel's target, a robust
//!   weight);
//! - one that is not comes back with its sample as loaded (a censored one is held out until
//!   its first re-targeting, as in the first round, [`crate::fit::censor`]; a robust weight
//!   starts at 1);
//! - a censored one comes back only into a fit that keeps censored samples (an excluding fit
//!   left them out on purpose).
//!
//! The first round's selection (under the smoothed range map, not a fitted shape) and the
//! model-selection screens stay one-way (docs/estimator.md, "Re-selection both ways", has the
//! measurements). A pixel left without observations stays out: the rounds after it fit the others' shape, and
//! its weights would be held by whatever came back alone. Without a pool (an in-memory set built
//! without one) this is [`super::observations::retain_usable`]: drops only.

use std::ops::Range;

use rayon::prelude::*;

use super::observations::Observations;
use super::shadows::ShadowTest;
use crate::model::{shading, Light, COS_BETA_MIN, COS_GAMMA_MIN};

/// How far below the usability thresholds (`cos beta`, `cos gamma`) the load still keeps an
/// observation's sample: 0.25 is about 15 degrees at grazing incidence, what the range map's
/// normals are off by near a silhouette and past a terminator.
pub const RESERVE_MARGIN: f64 = 0.25;

/// How far inside the usability thresholds an observation out of the fit must be to come back:
/// a band between dropping and taking back, so that pairs on the edge, whose normals move by
/// tenths of a degree between rounds, do not flip every round (without it the Mitsuba jar's
/// second round dropped 2,684 and took back 6,670, and its third needed 46 iterations).
pub const READMIT_BAND: f64 = 0.02;

/// Whether an observation is kept in the [`Pool`] (the usability rule, relaxed by
/// [`RESERVE_MARGIN`]).
#[inline]
pub fn in_reserve(cos_beta: f64, cos_gamma: f64) -> bool {
    cos_beta > COS_BETA_MIN - RESERVE_MARGIN && cos_gamma > COS_GAMMA_MIN - RESERVE_MARGIN
}

/// Every loaded sample a fit may use, per pixel in row-major order (CSR, each list by frame).
#[derive(Debug, Clone, PartialEq)]
pub struct Pool {
    width: u32,
    /// `v * width + u` of each pixel, increasing.
    keys: Vec<u32>,
    offsets: Vec<u32>,
    frame_of: Vec<u16>,
    rgb: Vec<[f32; 3]>,
    /// Empty: every precision is 1.
    precision: Vec<f32>,
    /// Empty: nothing is censored.
    censored: Vec<u8>,
}

impl Pool {
    /// The samples of `obs` as loaded (targets are the samples: nothing is re-targeted yet).
    pub fn of(obs: &Observations) -> Pool {
        let keys = obs
            .pixels
            .iter()
            .map(|px| px.v * obs.width + px.u)
            .collect();
        debug_assert!(obs
            .pixels
            .windows(2)
            .all(|w| (w[0].v, w[0].u) < (w[1].v, w[1].u)));
        Pool {
            width: obs.width,
            keys,
            offsets: obs.offsets.clone(),
            frame_of: obs.frame_of.clone(),
            rgb: obs.rgb.clone(),
            precision: obs.precision.clone(),
            censored: obs.censored.clone(),
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.frame_of.len()
    }

    /// Whether there is none.
    pub fn is_empty(&self) -> bool {
        self.frame_of.is_empty()
    }

    /// The pool less the frames `keep` rejects (by index into the observations' frames).
    pub fn keeping_frames(&self, keep: impl Fn(usize) -> bool) -> Pool {
        self.without(|_, _, f| !keep(usize::from(f)))
    }

    /// The pool less the samples `drop(u, v, frame)` names.
    pub fn without(&self, drop: impl Fn(u32, u32, u16) -> bool) -> Pool {
        let mut out = self.empty();
        for (p, &key) in self.keys.iter().enumerate() {
            let (u, v) = (key % self.width, key / self.width);
            for k in self.range(p).filter(|&k| !drop(u, v, self.frame_of[k])) {
                out.push(self, k);
            }
            out.offsets.push(out.frame_of.len() as u32);
        }
        out
    }

    /// The same pixels, no sample yet (`offsets` to be pushed per pixel).
    fn empty(&self) -> Pool {
        Pool {
            width: self.width,
            keys: self.keys.clone(),
            offsets: vec![0],
            frame_of: Vec::new(),
            rgb: Vec::new(),
            precision: Vec::new(),
            censored: Vec::new(),
        }
    }

    /// Append `from`'s sample `k`.
    fn push(&mut self, from: &Pool, k: usize) {
        self.frame_of.push(from.frame_of[k]);
        self.rgb.push(from.rgb[k]);
        if let Some(&w) = from.precision.get(k) {
            self.precision.push(w);
        }
        if let Some(&c) = from.censored.get(k) {
            self.censored.push(c);
        }
    }

    fn range(&self, p: usize) -> Range<usize> {
        self.offsets[p] as usize..self.offsets[p + 1] as usize
    }

    /// The sample range of the pixel at `(u, v)` (empty if it has none).
    fn range_at(&self, u: u32, v: u32) -> Range<usize> {
        match self.keys.binary_search(&(v * self.width + u)) {
            Ok(p) => self.range(p),
            Err(_) => 0..0,
        }
    }
}

/// What one re-selection did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Reselection {
    /// Observations of the fit no longer usable.
    pub dropped: usize,
    /// Observations of the pool that came back.
    pub readmitted: usize,
}

impl Reselection {
    /// Observations that changed sides.
    pub fn changed(&self) -> usize {
        self.dropped + self.readmitted
    }
}

/// Where an observation of the new set comes from.
#[derive(Clone, Copy)]
enum Source {
    /// Index into the fit's observations.
    Kept(usize),
    /// Index into the pool.
    Back(usize),
}

/// `obs` re-selected both ways (see the module docs) under `lights` (per frame of `obs`) and its
/// pixels' points; `shadows`: the cast-shadow test a returning observation must pass. Frames
/// and the weights' prior are `obs`'; a pixel left without an observation is dropped and counted
/// as `excluded_no_observations`.
pub fn reselect(
    obs: &Observations,
    lights: &[Light],
    shadows: Option<&ShadowTest<'_>>,
) -> (Observations, Reselection) {
    assert_eq!(lights.len(), obs.frames.len(), "one light per frame");
    let pool = obs.pool.as_deref();
    let keeps_censored = !obs.censored.is_empty();
    let sources: Vec<Vec<Source>> = (0..obs.pixel_count())
        .into_par_iter()
        .map(|p| {
            let px = &obs.pixels[p];
            let pt = &px.point;
            let shade =
                |f: u16| shading(&pt.n, &pt.x, &pt.camera, &lights[usize::from(f)].position);
            let usable = |f: u16| shade(f).usable();
            let welcome = |f: u16| {
                let s = shade(f);
                crate::model::usable(s.cos_beta - READMIT_BAND, s.cos_gamma - READMIT_BAND)
            };
            let mut out = Vec::new();
            let (mut k, kept_end) = (obs.range(p).start, obs.range(p).end);
            let pooled = pool.map_or(0..0, |q| q.range_at(px.u, px.v));
            let (mut j, pool_end) = (pooled.start, pooled.end);
            // Both lists are in frame order: merge them.
            while k < kept_end || j < pool_end {
                let kept_frame = (k < kept_end).then(|| obs.frame_of[k]);
                let pool_frame = pool.filter(|_| j < pool_end).map(|q| q.frame_of[j]);
                if let Some(q) =
                    pool.filter(|_| pool_frame.is_some_and(|b| kept_frame.is_none_or(|f| b < f)))
                {
                    let f = q.frame_of[j];
                    let censored = q.censored.get(j).is_some_and(|&c| c != 0);
                    let lamp = &lights[usize::from(f)].position;
                    if welcome(f)
                        && (keeps_censored || !censored)
                        && !shadows.is_some_and(|t| t.shadowed(&pt.x, lamp))
                    {
                        out.push(Source::Back(j));
                    }
                    j += 1;
                    continue;
                }
                let Some(f) = kept_frame else { break };
                if pool_frame == Some(f) {
                    j += 1;
                }
                if usable(f) {
                    out.push(Source::Kept(k));
                }
                k += 1;
            }
            out
        })
        .collect();
    assemble(obs, pool, &sources)
}

/// The observations `sources` name, in order, with their counts.
fn assemble(
    obs: &Observations,
    pool: Option<&Pool>,
    sources: &[Vec<Source>],
) -> (Observations, Reselection) {
    let readmitted: usize = sources
        .iter()
        .flatten()
        .filter(|s| matches!(s, Source::Back(_)))
        .count();
    let kept = sources.iter().map(Vec::len).sum::<usize>() - readmitted;
    // A returning censored sample is held out (weight 0) until it is re-targeted.
    let back_censored = pool.is_some_and(|q| {
        sources
            .iter()
            .flatten()
            .any(|s| matches!(s, Source::Back(j) if q.censored.get(*j).is_some_and(|&c| c != 0)))
    });
    let weighted = !obs.weight.is_empty() || back_censored;
    let precise = !obs.precision.is_empty();
    let censored = !obs.censored.is_empty();
    let mut out = obs.emptied();
    let mut emptied = 0;
    for (p, list) in sources.iter().enumerate() {
        if list.is_empty() {
            emptied += 1;
            continue;
        }
        for s in list {
            match (*s, pool) {
                (Source::Kept(k), _) => {
                    out.frame_of.push(obs.frame_of[k]);
                    out.rgb.push(obs.rgb[k]);
                    if weighted {
                        out.weight.push(obs.weight.get(k).copied().unwrap_or(1.0));
                    }
                    if precise {
                        out.precision.push(obs.precision[k]);
                    }
                    if censored {
                        out.censored.push(obs.censored[k]);
                        out.bound.push(obs.bound[k]);
                    }
                }
                (Source::Back(j), Some(q)) => {
                    let mask = q.censored.get(j).copied().unwrap_or(0);
                    out.frame_of.push(q.frame_of[j]);
                    out.rgb.push(q.rgb[j]);
                    if weighted {
                        out.weight.push(if mask != 0 { 0.0 } else { 1.0 });
                    }
                    if precise {
                        out.precision
                            .push(q.precision.get(j).copied().unwrap_or(1.0));
                    }
                    if censored {
                        out.censored.push(mask);
                        out.bound.push(q.rgb[j]);
                    }
                }
                (Source::Back(_), None) => unreachable!("a returning sample has a pool"),
            }
        }
        out.pixels.push(obs.pixels[p]);
        out.offsets.push(out.frame_of.len() as u32);
    }
    let re = Reselection {
        dropped: obs.len() - kept,
        readmitted,
    };
    out.counts.unusable_observations += re.dropped;
    out.counts.readmitted_observations += re.readmitted;
    out.counts.excluded_no_observations += emptied;
    out.counts.observations = out.len();
    out.counts.pixels = out.pixels.len();
    (out, re)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::observations::{FrameInfo, Selection, ShapeMaps};
    use crate::geometry::Camera;
    use nalgebra::Vector3;

    /// A plane z = 0 seen from 500 mm above, 20x20 pixels.
    fn plane() -> ShapeMaps {
        let camera = Camera::look_at(
            100.0,
            100.0,
            9.5,
            9.5,
            20,
            20,
            Vector3::new(0.0, 0.0, 500.0),
            Vector3::zeros(),
            Vector3::y(),
        )
        .expect("camera");
        let c = camera.centre();
        let mut range = Vec::new();
        for v in 0..20 {
            for u in 0..20 {
                let r = camera.ray(f64::from(u), f64::from(v));
                range.push((-c.z / r.z) as f32);
            }
        }
        ShapeMaps {
            camera,
            mask: vec![true; 400],
            range,
        }
    }

    fn frame(index: usize, position: Vector3<f64>) -> FrameInfo {
        FrameInfo {
            index,
            file: format!("frames/{index:04}.png"),
            height: 0,
            light: Light::fixed(position, 1.0, crate::geometry::Falloff::None),
        }
    }

    /// A lamp 5 m away at elevation `deg` above the plane, one per azimuth.
    fn lamp(deg: f64, azimuth: f64) -> Vector3<f64> {
        let (e, a) = (deg.to_radians(), azimuth.to_radians());
        5000.0 * Vector3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin())
    }

    /// Observations of the plane under frames lit from 10 degrees (usable) and from -4 degrees
    /// (in the reserve), every sample 50.
    fn loaded() -> Observations {
        let frames = vec![
            frame(0, lamp(10.0, 0.0)),
            frame(1, lamp(-4.0, 90.0)),
            frame(2, lamp(30.0, 180.0)),
        ];
        let sel = Selection::new(&plane(), frames);
        let samples = (0..3)
            .map(|f| vec![Some([50.0f32; 3]); sel.frame_pixels(f).len()])
            .collect();
        sel.assemble(samples)
    }

    #[test]
    fn the_load_keeps_the_pairs_near_the_rule_in_its_pool() {
        let obs = loaded();
        let pool = obs.pool.as_deref().expect("a pool");
        let np = obs.pixel_count();
        assert!(np > 300, "{np} pixels");
        // Frame 1 is 4 degrees below the horizon: in the pool only.
        assert_eq!(obs.len(), 2 * np);
        assert_eq!(pool.len(), 3 * np);
        assert!(obs.frame_of.iter().all(|&f| f != 1));
        assert_eq!(obs.counts.unusable_observations, np);
    }

    #[test]
    fn an_observation_dropped_comes_back_when_usable_again() {
        let obs = loaded();
        let np = obs.pixel_count();
        let lights = |deg: f64| -> Vec<Light> {
            let mut l: Vec<Light> = obs.frames.iter().map(|f| f.light).collect();
            l[0].position = lamp(deg, 0.0);
            l[1].position = lamp(deg, 90.0);
            l
        };
        // Frame 0's lamp sinks below the rule: dropped, the others kept.
        let (down, re) = reselect(&obs, &lights(1.0), None);
        assert_eq!(
            re,
            Reselection {
                dropped: np,
                readmitted: 0
            }
        );
        assert!(down.frame_of.iter().all(|&f| f == 2));
        // Both rise: frame 0 comes back, and frame 1, never fitted, joins.
        let mut up_lights = lights(12.0);
        up_lights[2] = down.frames[2].light;
        let (up, re) = reselect(&down, &up_lights, None);
        assert_eq!(
            re,
            Reselection {
                dropped: 0,
                readmitted: 2 * np
            }
        );
        assert_eq!(up.len(), 3 * np);
        assert_eq!(up.counts.readmitted_observations, 2 * np);
        for p in 0..up.pixel_count() {
            let frames: Vec<u16> = up.range(p).map(|k| up.frame_of[k]).collect();
            assert_eq!(
                frames,
                [0, 1, 2],
                "pixel {p}: each list stays in frame order"
            );
        }
        assert!(up.rgb.iter().all(|c| *c == [50.0; 3]));
    }

    #[test]
    fn a_kept_observation_keeps_its_state_and_a_returning_one_starts_fresh() {
        let mut obs = loaded();
        obs.weight = vec![0.5; obs.len()];
        let mut l: Vec<Light> = obs.frames.iter().map(|f| f.light).collect();
        l[1].position = lamp(12.0, 90.0);
        let (out, re) = reselect(&obs, &l, None);
        assert_eq!(re.readmitted, obs.pixel_count());
        for (k, &f) in out.frame_of.iter().enumerate() {
            let expected = if f == 1 { 1.0 } else { 0.5 };
            assert_eq!(out.weight[k], expected, "observation {k} of frame {f}");
        }
    }

    #[test]
    fn a_frame_kept_out_of_the_pool_never_comes_back() {
        let mut obs = loaded();
        let pool = obs
            .pool
            .as_deref()
            .expect("pool")
            .keeping_frames(|f| f != 1);
        obs.pool = Some(std::sync::Arc::new(pool));
        let mut l: Vec<Light> = obs.frames.iter().map(|f| f.light).collect();
        l[1].position = lamp(12.0, 90.0);
        let (out, re) = reselect(&obs, &l, None);
        assert_eq!(re, Reselection::default());
        assert_eq!(out.len(), obs.len());
    }

    /// On a sphere under lights moved 200 mm: exactly the observations that became unusable are
    /// dropped, exactly the pool's that became usable by the band come back, and the CSR stays
    /// consistent.
    #[test]
    fn under_moved_lights_exactly_the_changed_observations_move() {
        use crate::fit::fixture::{sphere, SphereSpec};
        use crate::fit::problem::CalibrationProblem;
        use crate::geometry::Calibration;
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let obs = &s.observations;
        let problem = CalibrationProblem::new(obs, &Calibration::IDENTITY).expect("problem");
        let (same, re) = reselect(obs, &problem.lights(&Calibration::IDENTITY), None);
        assert_eq!((re, same.len()), (Reselection::default(), obs.len()));
        let moved = Calibration {
            t: [150.0, -80.0, -120.0],
            ..Calibration::IDENTITY
        };
        let lights = problem.lights(&moved);
        let shade = |p: usize, f: u16| {
            let pt = &obs.pixels[p].point;
            shading(&pt.n, &pt.x, &pt.camera, &lights[usize::from(f)].position)
        };
        let usable = |p: usize, f: u16| shade(p, f).usable();
        let welcome = |p: usize, f: u16| {
            let s = shade(p, f);
            crate::model::usable(s.cos_beta - READMIT_BAND, s.cos_gamma - READMIT_BAND)
        };
        let dropped = (0..obs.pixel_count())
            .flat_map(|p| obs.range(p).map(move |k| (p, k)))
            .filter(|&(p, k)| !usable(p, obs.frame_of[k]))
            .count();
        let pool = obs.pool.as_deref().expect("a pool");
        let back = (0..obs.pixel_count())
            .map(|p| {
                let px = &obs.pixels[p];
                let active: Vec<u16> = obs.range(p).map(|k| obs.frame_of[k]).collect();
                pool.range_at(px.u, px.v)
                    .filter(|&j| {
                        !active.contains(&pool.frame_of[j]) && welcome(p, pool.frame_of[j])
                    })
                    .count()
            })
            .sum::<usize>();
        let (kept, re) = reselect(obs, &lights, None);
        assert!(dropped > 0 && back > 0, "dropped {dropped}, back {back}");
        assert_eq!(
            re,
            Reselection {
                dropped,
                readmitted: back
            }
        );
        assert_eq!(kept.len(), obs.len() - dropped + back);
        assert_eq!(kept.offsets.len(), kept.pixel_count() + 1);
        assert_eq!(kept.counts.observations, kept.len());
        assert_eq!(
            kept.counts.unusable_observations,
            obs.counts.unusable_observations + dropped
        );
        // Without its pool the same re-selection only drops.
        let one_way = Observations {
            pool: None,
            ..obs.clone()
        };
        let (_, re) = reselect(&one_way, &lights, None);
        assert_eq!(
            re,
            Reselection {
                dropped,
                readmitted: 0
            }
        );
    }
}
