//! The fit's input in memory: per object pixel its surface point and normal (eq 12 from the range
//! map, eq 11 by the model's stencil rule) and, in CSR form, its usable observations (frame index,
//! linear RGB in 8-bit units).
//!
//! Built in two pure steps so that a session on disk ([`super::load`]) and an in-memory scene
//! ([`super::fixture`]) go through the same code: [`Selection::new`] picks the pixels and, with
//! the COMMANDED lights, the usable `(pixel, frame)` pairs ([`crate::model::usable`]); then
//! [`Selection::assemble`] takes one sample per selected pair (a saturated sample is `None`,
//! or kept with its saturated channels as lower bounds: [`Observations::censored`]).
//! Pixels with no range, no normal or no unsaturated usable observation are excluded and counted.

use std::sync::Arc;

use nalgebra::Vector3;
use serde::Serialize;

use super::reselect::{in_reserve, Pool};
use super::weight_prior::WeightPrior;
use crate::geometry::Camera;
use crate::model::{shading, stencil_rays, surface_point, Light, Stencil, SurfacePoint};
use crate::session::format::Response;

/// One frame as the fit sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInfo {
    /// The plan index of the frame (for the report and images).
    pub index: usize,
    /// Its file, relative to the session (names it in messages).
    pub file: String,
    /// Lamp height index (selects `eta`).
    pub height: usize,
    /// The light used by this fit: commanded position in the object frame, eta of its height.
    pub light: Light,
}

/// An object pixel kept for the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pixel {
    /// Image column.
    pub u: u32,
    /// Image row.
    pub v: u32,
    /// Surface point, normal and camera centre from the range map.
    pub point: SurfacePoint,
    /// Whether the normal is central in both directions (interior) or one-sided (boundary).
    pub stencil: Stencil,
}

/// Why pixels and observations were left out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Pixels inside the mask.
    pub mask_pixels: usize,
    /// Mask pixels whose range is NaN, not positive or absent (holes).
    pub excluded_no_range: usize,
    /// Mask pixels without a normal (no neighbour on either side in one direction, degenerate).
    pub excluded_no_normal: usize,
    /// Pixels with a normal but no usable unsaturated observation.
    pub excluded_no_observations: usize,
    /// `(pixel, frame)` pairs rejected by the usability rule (unlit or grazing).
    pub unusable_observations: usize,
    /// Usable observations left out because a channel was at or above saturation.
    pub saturated_observations: usize,
    /// Saturated observations kept as lower bounds (`fit --saturation censored`,
    /// [`crate::fit::censor`]); they are among `observations`, not `saturated_observations`.
    pub censored_observations: usize,
    /// Usable observations left out because the object hides their lamp (a cast shadow of the
    /// fitted shape, [`crate::fit::shadows`]).
    pub shadowed_observations: usize,
    /// Observations dropped in an earlier round that came back under a later round's
    /// geometry, and reserve ones that joined ([`crate::fit::reselect`]).
    pub readmitted_observations: usize,
    /// Observations kept.
    pub observations: usize,
    /// Pixels kept.
    pub pixels: usize,
}

/// The RMS channel value (8-bit units) at which eq 7's ridge is `TIKHONOV` times a pixel's
/// observed energy, unscaled ([`Observations::ridge_unit`]).
pub const RIDGE_LEVEL: f64 = 100.0;

/// The fit's observations: pixels, frames and per-pixel CSR lists.
#[derive(Debug, Clone)]
pub struct Observations {
    /// Image width (for images).
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// The frames, in session order; `frame_of` indexes this.
    pub frames: Vec<FrameInfo>,
    /// The pixels kept.
    pub pixels: Vec<Pixel>,
    /// CSR: pixel `p`'s observations are `offsets[p]..offsets[p + 1]`.
    pub offsets: Vec<u32>,
    /// Frame of each observation (index into `frames`).
    pub frame_of: Vec<u16>,
    /// Linear RGB of each observation in 8-bit units (16-bit and float frames are rescaled).
    pub rgb: Vec<[f32; 3]>,
    /// The robust loss's IRLS weight of each observation ([`crate::fit::robust`]); empty:
    /// every weight is 1.
    pub weight: Vec<f32>,
    /// The noise weight of each observation: its precision relative to one reference exposure
    /// with read noise only (a bracket fused into one observation has more,
    /// [`crate::fit::io::load`]); empty: every precision is 1.
    pub precision: Vec<f32>,
    /// Which channels of each observation are lower bounds ([`crate::fit::censor`], `fit
    /// --saturation censored`): bit `c` for a saturated channel `c`. Empty: nothing is censored.
    pub censored: Vec<u8>,
    /// The lower bound (the saturation level) of each censored channel; `rgb` holds its current
    /// target there, `max(bound, model)` at the last re-targeting. Empty with `censored`.
    pub bound: Vec<[f32; 3]>,
    /// The specular weights' prior of this round ([`crate::fit::weight_prior`]); `None`: eq 7 alone.
    /// Keyed by image position, so a filtered copy keeps it.
    pub weight_prior: Option<Arc<WeightPrior>>,
    /// Every sample loaded, the ones near the usability rule included, that a later round may
    /// take back ([`crate::fit::reselect`]); `None`: what is here is all there is.
    pub pool: Option<Arc<Pool>>,
    /// What was excluded.
    pub counts: Counts,
}

impl Observations {
    /// The unit of eq 7's ridge ([`crate::fit::linear::TIKHONOV`] times a pixel's observed
    /// energy times this): [`RIDGE_LEVEL`]² over the mean squared channel value, weighted as
    /// the objective weighs each observation. The ridge is then the same share of the
    /// objective whatever the data's units (samples x1e30 fit as at x1), and the one
    /// `TIKHONOV` was tuned at for 8-bit data near [`RIDGE_LEVEL`]; a weight of 2 is the
    /// observation twice. Computed from the samples and weights alone, so it is the same at
    /// every parameter value (the variable-projection gradient needs that).
    pub fn ridge_unit(&self) -> f64 {
        let (mut sum, mut weight) = (0.0, 0.0);
        for (k, rgb) in self.rgb.iter().enumerate() {
            let e: f64 = rgb.iter().map(|&c| f64::from(c) * f64::from(c)).sum();
            let w = self.weight_of(k);
            if e.is_finite() && w.is_finite() {
                sum += w * e;
                weight += 3.0 * w;
            }
        }
        let mean = if weight > 0.0 { sum / weight } else { 0.0 };
        if mean > 0.0 && mean.is_finite() {
            RIDGE_LEVEL * RIDGE_LEVEL / mean
        } else {
            1.0
        }
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.pixels.len()
    }

    /// Number of observations.
    pub fn len(&self) -> usize {
        self.frame_of.len()
    }

    /// Whether there is no observation.
    pub fn is_empty(&self) -> bool {
        self.frame_of.is_empty()
    }

    /// Weight of observation `k` in the objective `sum_k weight_of(k) |r_k|²`: its precision
    /// times its IRLS weight.
    #[inline]
    pub fn weight_of(&self, k: usize) -> f64 {
        self.precision.get(k).map_or(1.0, |&w| f64::from(w))
            * self.weight.get(k).map_or(1.0, |&w| f64::from(w))
    }

    /// Whether any observation's weight may differ from 1.
    pub fn is_weighted(&self) -> bool {
        !(self.weight.is_empty() && self.precision.is_empty())
    }

    /// Observation index range of pixel `p`.
    pub fn range(&self, p: usize) -> std::ops::Range<usize> {
        self.offsets[p] as usize..self.offsets[p + 1] as usize
    }

    /// A copy without pixels or observations (frames, prior, pool and counts kept), for a filter
    /// to push into.
    pub fn emptied(&self) -> Observations {
        Observations {
            pixels: Vec::new(),
            offsets: vec![0],
            frame_of: Vec::new(),
            rgb: Vec::new(),
            weight: Vec::new(),
            precision: Vec::new(),
            censored: Vec::new(),
            bound: Vec::new(),
            frames: self.frames.clone(),
            weight_prior: self.weight_prior.clone(),
            pool: self.pool.clone(),
            ..*self
        }
    }

    /// A copy with the pixels `p` where `keep_pixel(p)` and, of those, the samples `k` where
    /// `keep_sample(p, k)`; with `drop_empty`, a pixel left without a sample is dropped too
    /// (how many is returned), else kept with none. Counts are the caller's to update.
    pub fn filtered(
        &self,
        keep_pixel: impl Fn(usize) -> bool,
        keep_sample: impl Fn(usize, usize) -> bool,
        drop_empty: bool,
    ) -> (Observations, usize) {
        let mut out = self.emptied();
        let weighted = !self.weight.is_empty();
        let precise = !self.precision.is_empty();
        let censored = !self.censored.is_empty();
        let mut emptied = 0;
        for (p, px) in self.pixels.iter().enumerate() {
            if !keep_pixel(p) {
                continue;
            }
            let before = out.frame_of.len();
            for k in self.range(p).filter(|&k| keep_sample(p, k)) {
                out.frame_of.push(self.frame_of[k]);
                out.rgb.push(self.rgb[k]);
                if weighted {
                    out.weight.push(self.weight[k]);
                }
                if precise {
                    out.precision.push(self.precision[k]);
                }
                if censored {
                    out.censored.push(self.censored[k]);
                    out.bound.push(self.bound[k]);
                }
            }
            if drop_empty && out.frame_of.len() == before {
                emptied += 1;
                continue;
            }
            out.pixels.push(*px);
            out.offsets.push(out.frame_of.len() as u32);
        }
        (out, emptied)
    }

    /// A copy with the observations of the frames `keep` accepts (by index into `frames`), in
    /// the fit and in its pool (so a later round takes none of the others back); a pixel left
    /// without one is dropped. Counts are the caller's to update.
    pub fn keeping_frames(&self, keep: impl Fn(usize) -> bool) -> Observations {
        let (mut out, _) =
            self.filtered(|_| true, |_, k| keep(usize::from(self.frame_of[k])), true);
        out.pool = self
            .pool
            .as_deref()
            .map(|q| Arc::new(q.keeping_frames(&keep)));
        out
    }

    /// Residual count: three channels per observation.
    pub fn residuals(&self) -> usize {
        3 * self.len()
    }
}

/// The shape in image form: mask and range map, row-major `height x width`.
#[derive(Debug, Clone)]
pub struct ShapeMaps {
    /// The camera of eq 12.
    pub camera: Camera,
    /// Object pixels.
    pub mask: Vec<bool>,
    /// Distance along each pixel's ray (mm); NaN where unknown.
    pub range: Vec<f32>,
}

/// The first step: pixels with geometry and the usable frames of each.
#[derive(Debug, Clone)]
pub struct Selection {
    width: u32,
    height: u32,
    frames: Vec<FrameInfo>,
    pixels: Vec<Pixel>,
    /// For each frame, the selected pixels (increasing indices into `pixels`).
    by_frame: Vec<Vec<u32>>,
    /// Parallel to `by_frame`: whether the pair is usable (else it is in the reserve only).
    usable: Vec<Vec<bool>>,
    counts: Counts,
}

/// The surface points of every mask pixel with a finite positive range and a normal, by the
/// model's stencil rule (a neighbour counts when it is in the mask with a finite range), in
/// row-major order; also the counts of the pixels excluded.
pub fn pixel_geometry(maps: &ShapeMaps) -> (Vec<Pixel>, Counts) {
    let (w, h) = (maps.camera.width() as usize, maps.camera.height() as usize);
    let valid = |u: i64, v: i64| -> bool {
        if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
            return false;
        }
        let k = v as usize * w + u as usize;
        maps.mask[k] && maps.range[k].is_finite() && maps.range[k] > 0.0
    };
    let mut counts = Counts::default();
    let mut pixels = Vec::new();
    let centre = maps.camera.centre();
    for v in 0..h {
        for u in 0..w {
            if !maps.mask[v * w + u] {
                continue;
            }
            counts.mask_pixels += 1;
            let (ui, vi) = (u as i64, v as i64);
            if !valid(ui, vi) {
                counts.excluded_no_range += 1;
                continue;
            }
            let Some(stencil) = Stencil::from_mask(
                valid(ui - 1, vi),
                valid(ui + 1, vi),
                valid(ui, vi - 1),
                valid(ui, vi + 1),
            ) else {
                counts.excluded_no_normal += 1;
                continue;
            };
            let rays = stencil_rays(&maps.camera, u as f64, v as f64);
            let mut lambdas = [f64::NAN; 5];
            for (k, (du, dv)) in crate::model::NEIGHBOUR_OFFSETS.iter().enumerate() {
                if valid(ui + i64::from(*du), vi + i64::from(*dv)) {
                    let kk = (vi + i64::from(*dv)) as usize * w + (ui + i64::from(*du)) as usize;
                    lambdas[k] = f64::from(maps.range[kk]);
                }
            }
            match surface_point(&centre, &stencil, &rays, &lambdas) {
                Some(point) => pixels.push(Pixel {
                    u: u as u32,
                    v: v as u32,
                    point,
                    stencil,
                }),
                None => counts.excluded_no_normal += 1,
            }
        }
    }
    (pixels, counts)
}

impl Selection {
    /// Pixels with geometry, and per frame the pixels whose observation is usable under the
    /// frame's (commanded) light, or within [`crate::fit::reselect::RESERVE_MARGIN`] of it (the
    /// pool's reserve, [`Selection::is_usable`] tells which).
    pub fn new(maps: &ShapeMaps, frames: Vec<FrameInfo>) -> Selection {
        let (pixels, mut counts) = pixel_geometry(maps);
        use rayon::prelude::*;
        let selected: Vec<(Vec<u32>, Vec<bool>)> = frames
            .par_iter()
            .map(|f| {
                let l = f.light.position;
                (0..pixels.len() as u32)
                    .filter_map(|p| {
                        let pt = &pixels[p as usize].point;
                        let s = shading(&pt.n, &pt.x, &pt.camera, &l);
                        in_reserve(s.cos_beta, s.cos_gamma).then(|| (p, s.usable()))
                    })
                    .unzip()
            })
            .collect();
        let (by_frame, usable): (Vec<_>, Vec<_>) = selected.into_iter().unzip();
        let strict: usize = usable
            .iter()
            .map(|u: &Vec<bool>| u.iter().filter(|&&x| x).count())
            .sum();
        counts.unusable_observations = pixels.len() * frames.len() - strict;
        Selection {
            width: maps.camera.width(),
            height: maps.camera.height(),
            frames,
            pixels,
            by_frame,
            usable,
            counts,
        }
    }

    /// The frames.
    pub fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    /// The pixels with geometry.
    pub fn pixels(&self) -> &[Pixel] {
        &self.pixels
    }

    /// Frame `f`'s selected pixels (indices into [`Selection::pixels`]).
    pub fn frame_pixels(&self, f: usize) -> &[u32] {
        &self.by_frame[f]
    }

    /// Whether frame `f`'s `k`-th selected pixel is usable under the recorded geometry (else
    /// its sample is only kept in the pool).
    pub fn is_usable(&self, f: usize, k: usize) -> bool {
        self.usable[f][k]
    }

    /// The second step: `samples[f][k]` is the linear RGB (8-bit units) of pixel
    /// `frame_pixels(f)[k]` in frame `f`, `None` if saturated. Panics if the shapes disagree.
    pub fn assemble(self, samples: Vec<Vec<Option<[f32; 3]>>>) -> Observations {
        self.assemble_with(samples, None, None)
    }

    /// [`Selection::assemble`] with each sample's precision (`precision[f][k]`, like
    /// `samples`; see [`Observations::precision`]) and its censored channels (`censored[f][k]`,
    /// see [`Observations::censored`]; a sample with one counts as saturated too).
    pub fn assemble_with(
        self,
        samples: Vec<Vec<Option<[f32; 3]>>>,
        precision: Option<Vec<Vec<f32>>>,
        censored: Option<Vec<Vec<u8>>>,
    ) -> Observations {
        let pool = self.build(&samples, precision.as_ref(), censored.as_ref(), |_, _| true);
        let mut obs = self.build(&samples, precision.as_ref(), censored.as_ref(), |f, i| {
            self.usable[f][i]
        });
        obs.pool = Some(Arc::new(Pool::of(&pool)));
        obs
    }

    /// The observations of the pairs `take(f, i)` accepts, counted.
    fn build(
        &self,
        samples: &[Vec<Option<[f32; 3]>>],
        precision: Option<&Vec<Vec<f32>>>,
        censored: Option<&Vec<Vec<u8>>>,
        take: impl Fn(usize, usize) -> bool,
    ) -> Observations {
        assert_eq!(
            samples.len(),
            self.frames.len(),
            "one sample list per frame"
        );
        assert!(
            self.frames.len() <= usize::from(u16::MAX),
            "frame index fits u16"
        );
        let np = self.pixels.len();
        let mut count = vec![0u32; np];
        // Samples that are not bounds: a pixel without one is excluded, bounds and all (its
        // weights would be held by bounds alone, which allow any value above them).
        let mut exact = vec![0u32; np];
        let mut counts = self.counts;
        let is_bound = |f: usize, i: usize| censored.as_ref().is_some_and(|c| c[f][i] != 0);
        for (f, s) in samples.iter().enumerate() {
            assert_eq!(
                s.len(),
                self.by_frame[f].len(),
                "one sample per selected pixel"
            );
            for (i, (&p, v)) in self.by_frame[f].iter().zip(s).enumerate() {
                if !take(f, i) {
                    continue;
                }
                match v {
                    Some(_) => count[p as usize] += 1,
                    None => counts.saturated_observations += 1,
                }
                if v.is_some() && !is_bound(f, i) {
                    exact[p as usize] += 1;
                }
            }
        }
        // Renumber the pixels that keep at least one exact observation.
        let mut new_index = vec![u32::MAX; np];
        let mut pixels = Vec::new();
        let mut offsets = vec![0u32];
        for p in 0..np {
            if exact[p] > 0 {
                new_index[p] = pixels.len() as u32;
                pixels.push(self.pixels[p]);
                offsets.push(offsets[offsets.len() - 1] + count[p]);
            } else {
                counts.excluded_no_observations += 1;
            }
        }
        let total = offsets[pixels.len()] as usize;
        let mut cursor: Vec<u32> = offsets[..pixels.len()].to_vec();
        let mut frame_of = vec![0u16; total];
        let mut rgb = vec![[0f32; 3]; total];
        let mut prec = if precision.is_some() {
            vec![1f32; total]
        } else {
            Vec::new()
        };
        let (mut bounds, mut bound, mut weight) = if censored.is_some() {
            (vec![0u8; total], vec![[0f32; 3]; total], vec![1f32; total])
        } else {
            (Vec::new(), Vec::new(), Vec::new())
        };
        // Frames in order, so each pixel's list is sorted by frame.
        for (f, s) in samples.iter().enumerate() {
            for (i, (&p, v)) in self.by_frame[f].iter().zip(s).enumerate() {
                if !take(f, i) {
                    continue;
                }
                if new_index[p as usize] == u32::MAX {
                    if is_bound(f, i) {
                        counts.saturated_observations += 1;
                    }
                    continue;
                }
                if let Some(v) = v {
                    if is_bound(f, i) {
                        counts.censored_observations += 1;
                    }
                    let q = new_index[p as usize] as usize;
                    let k = cursor[q] as usize;
                    cursor[q] += 1;
                    frame_of[k] = f as u16;
                    rgb[k] = *v;
                    if let Some(pr) = &precision {
                        prec[k] = pr[f][i];
                    }
                    if let Some(c) = &censored {
                        bounds[k] = c[f][i];
                        bound[k] = *v;
                        // Held out of the first round ([`crate::fit::censor`]).
                        if c[f][i] != 0 {
                            weight[k] = 0.0;
                        }
                    }
                }
            }
        }
        counts.observations = total;
        counts.pixels = pixels.len();
        Observations {
            width: self.width,
            height: self.height,
            frames: self.frames.clone(),
            pixels,
            offsets,
            frame_of,
            rgb,
            weight,
            precision: prec,
            censored: bounds,
            bound,
            weight_prior: None,
            pool: None,
            counts,
        }
    }
}

/// The range map smoothed inside the mask, the start of a shape fit: `passes` times, every
/// valid distance (in the mask, finite, positive) becomes the mean of itself and its valid
/// 4-neighbours; holes stay holes. A range finder's pixel-scale noise (0.3 mm on ~1 mm pixels
/// tilts eq 11's normals by 10-20 degrees) scatters the highlights so far that the reflectance
/// fit can settle on a broad lobe and the lights follow it; three passes cut that noise ~3x.
/// Measured from the raw map (paper size, seed 1): the vase ends in a local minimum (RMS 2.10
/// vs 1.995, lights 34 mm off), the tile converges but takes 54 s instead of 36. The fit
/// itself is anchored to the raw map, not to this one.
pub fn smoothed(maps: &ShapeMaps, passes: usize) -> ShapeMaps {
    let (w, h) = (maps.camera.width() as usize, maps.camera.height() as usize);
    let valid = |r: &[f32], k: usize| maps.mask[k] && r[k].is_finite() && r[k] > 0.0;
    let mut range = maps.range.clone();
    for _ in 0..passes {
        let prev = range.clone();
        for v in 0..h {
            for u in 0..w {
                let k = v * w + u;
                if !valid(&prev, k) {
                    continue;
                }
                let (mut sum, mut count) = (f64::from(prev[k]), 1.0);
                let mut add = |kk: usize| {
                    if valid(&prev, kk) {
                        sum += f64::from(prev[kk]);
                        count += 1.0;
                    }
                };
                if u > 0 {
                    add(k - 1);
                }
                if u + 1 < w {
                    add(k + 1);
                }
                if v > 0 {
                    add(k - w);
                }
                if v + 1 < h {
                    add(k + w);
                }
                range[k] = (sum / count) as f32;
            }
        }
    }
    ShapeMaps {
        camera: maps.camera.clone(),
        mask: maps.mask.clone(),
        range,
    }
}

/// `obs` with every pixel's point and normal recomputed from `maps` by the pixel's own stencil
/// (a pixel whose stencil points lack a range there keeps its geometry).
pub fn with_geometry(obs: &Observations, maps: &ShapeMaps) -> Observations {
    let mut out = obs.clone();
    let w = maps.camera.width() as usize;
    let centre = maps.camera.centre();
    for px in &mut out.pixels {
        let rays = stencil_rays(&maps.camera, f64::from(px.u), f64::from(px.v));
        let mut lambdas = [f64::NAN; 5];
        for (k, (du, dv)) in crate::model::NEIGHBOUR_OFFSETS.iter().enumerate() {
            if k == 0 || px.stencil.uses(k) {
                let u = (i64::from(px.u) + i64::from(*du)) as usize;
                let v = (i64::from(px.v) + i64::from(*dv)) as usize;
                lambdas[k] = f64::from(maps.range[v * w + u]);
            }
        }
        if let Some(point) = surface_point(&centre, &px.stencil, &rays, &lambdas) {
            px.point = point;
        }
    }
    out
}

/// The observations still usable ([`crate::model::usable`]) under their own points, normals
/// and lights, and how many were dropped; pixels left without one are dropped too (counted as
/// `excluded_no_observations`). Drops only: the rounds of a fit re-select both ways, from the
/// pool ([`crate::fit::reselect`]).
pub fn retain_usable(obs: &Observations) -> (Observations, usize) {
    let (mut out, emptied) = obs.filtered(
        |_| true,
        |p, k| {
            let pt = &obs.pixels[p].point;
            let light = &obs.frames[obs.frame_of[k] as usize].light;
            shading(&pt.n, &pt.x, &pt.camera, &light.position).usable()
        },
        true,
    );
    out.counts.excluded_no_observations += emptied;
    let dropped = obs.len() - out.len();
    out.counts.observations = out.len();
    out.counts.pixels = out.pixels.len();
    out.counts.unusable_observations += dropped;
    (out, dropped)
}

/// How stored pixel values map to linear 8-bit units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoding {
    /// Full-scale value of the stored samples (255, 65535, or 1.0 for float frames).
    pub full_scale: f64,
    /// A sample with any channel at or above this is saturated.
    pub saturation: f64,
    /// The stored response curve.
    pub response: Response,
}

impl Encoding {
    /// Linear radiance of a stored value, in 8-bit units (`full_scale -> 255`).
    #[inline]
    pub fn linear(&self, raw: f64) -> f64 {
        let x = raw / self.full_scale;
        let lin = match self.response {
            Response::Linear => x,
            Response::Srgb => srgb_to_linear(x),
        };
        lin * 255.0
    }
}

/// The sRGB decoding curve (IEC 61966-2-1) on `[0, 1]`.
pub fn srgb_to_linear(x: f64) -> f64 {
    if x <= 0.04045 {
        x / 12.92
    } else {
        ((x + 0.055) / 1.055).powf(2.4)
    }
}

/// A decoded frame's raw samples, row-major RGB.
#[derive(Debug, Clone, Copy)]
pub enum RawPixels<'a> {
    /// 8-bit samples.
    U8(&'a [u8]),
    /// 16-bit samples.
    U16(&'a [u16]),
    /// Float samples (full scale 1.0).
    F32(&'a [f32]),
}

impl RawPixels<'_> {
    /// Sample `k` (row-major RGB) as a number.
    #[inline]
    pub fn get(&self, k: usize) -> f64 {
        match self {
            RawPixels::U8(d) => f64::from(d[k]),
            RawPixels::U16(d) => f64::from(d[k]),
            RawPixels::F32(d) => f64::from(d[k]),
        }
    }
}

/// A sample that is not a number (float frames).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NonFinite {
    /// Column.
    pub u: u32,
    /// Row.
    pub v: u32,
}

/// Frame `f`'s samples of its selected pixels, as [`Selection::assemble`] takes them.
/// `raw` is `width x height` RGB (3 samples per pixel).
pub fn sample_frame(
    selection: &Selection,
    f: usize,
    raw: RawPixels<'_>,
    encoding: &Encoding,
) -> Result<Vec<Option<[f32; 3]>>, NonFinite> {
    let w = selection.width as usize;
    selection.by_frame[f]
        .iter()
        .map(|&p| {
            let px = &selection.pixels[p as usize];
            let k = 3 * (px.v as usize * w + px.u as usize);
            let vals = [raw.get(k), raw.get(k + 1), raw.get(k + 2)];
            if vals.iter().any(|x| !x.is_finite()) {
                return Err(NonFinite { u: px.u, v: px.v });
            }
            if vals.iter().any(|&x| x >= encoding.saturation) {
                return Ok(None);
            }
            Ok(Some(vals.map(|x| encoding.linear(x) as f32)))
        })
        .collect()
}

/// One frame's samples of its selected pixels (`None`: saturated, excluded).
pub type FrameSamples = Vec<Option<[f32; 3]>>;

/// [`sample_frame`] keeping the saturated samples as lower bounds: each sample's censored
/// channels beside it ([`Observations::censored`]'s low bits), whose value is the linear
/// saturation level.
pub fn sample_frame_censored(
    selection: &Selection,
    f: usize,
    raw: RawPixels<'_>,
    encoding: &Encoding,
) -> Result<(FrameSamples, Vec<u8>), NonFinite> {
    let w = selection.width as usize;
    let bound = encoding.linear(encoding.saturation) as f32;
    selection.by_frame[f]
        .iter()
        .map(|&p| {
            let px = &selection.pixels[p as usize];
            let k = 3 * (px.v as usize * w + px.u as usize);
            let vals = [raw.get(k), raw.get(k + 1), raw.get(k + 2)];
            if vals.iter().any(|x| !x.is_finite()) {
                return Err(NonFinite { u: px.u, v: px.v });
            }
            let mut mask = 0u8;
            let rgb = std::array::from_fn(|c| {
                if vals[c] >= encoding.saturation {
                    mask |= 1 << c;
                    bound
                } else {
                    encoding.linear(vals[c]) as f32
                }
            });
            Ok((Some(rgb), mask))
        })
        .collect::<Result<Vec<_>, _>>()
        .map(|v| v.into_iter().unzip())
}

/// The lights of a frame list as a vector (for kernels that index by frame).
pub fn light_positions(frames: &[FrameInfo]) -> Vec<Vector3<f64>> {
    frames.iter().map(|f| f.light.position).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera(w: u32, h: u32) -> Camera {
        Camera::look_at(
            100.0,
            100.0,
            f64::from(w - 1) / 2.0,
            f64::from(h - 1) / 2.0,
            w,
            h,
            Vector3::new(0.0, 0.0, 500.0),
            Vector3::zeros(),
            Vector3::y(),
        )
        .expect("camera")
    }

    /// A plane z = 0 seen from above: λ per pixel from the ray.
    fn plane(w: u32, h: u32) -> ShapeMaps {
        let cam = camera(w, h);
        let c = cam.centre();
        let mut range = Vec::new();
        for v in 0..h {
            for u in 0..w {
                let r = cam.ray(f64::from(u), f64::from(v));
                range.push((-c.z / r.z) as f32);
            }
        }
        ShapeMaps {
            camera: cam,
            mask: vec![true; (w * h) as usize],
            range,
        }
    }

    fn frame(i: usize, l: Vector3<f64>) -> FrameInfo {
        FrameInfo {
            index: i,
            file: format!("frames/{i:04}.png"),
            height: 0,
            light: Light::fixed(l, 1.0, crate::geometry::Falloff::None),
        }
    }

    #[test]
    fn holes_and_isolated_pixels_are_counted_and_normals_face_up() {
        let mut maps = plane(8, 6);
        maps.range[2 * 8 + 3] = f32::NAN; // a hole
        maps.mask[5 * 8 + 7] = false;
        maps.mask[5 * 8 + 6] = false; // (5, 5) keeps its left and up neighbours
        let (pixels, counts) = pixel_geometry(&maps);
        assert_eq!(counts.mask_pixels, 46);
        assert_eq!(counts.excluded_no_range, 1);
        assert_eq!(counts.excluded_no_normal, 0);
        assert_eq!(pixels.len(), 45);
        for p in &pixels {
            assert!((p.point.n - Vector3::z()).norm() < 1e-5, "{:?}", p.point.n);
        }
        // A one-pixel-wide column has no u neighbours: no normal.
        let mut maps = plane(5, 5);
        for v in 0..5 {
            for u in 0..5 {
                maps.mask[v * 5 + u] = u == 2;
            }
        }
        let (pixels, counts) = pixel_geometry(&maps);
        assert_eq!((pixels.len(), counts.excluded_no_normal), (0, 5));
    }

    #[test]
    fn selection_uses_commanded_lights_and_assemble_drops_saturated() {
        let maps = plane(6, 4);
        // A light above the plane, and one below it (unlit everywhere).
        let frames = vec![
            frame(0, Vector3::new(0.0, 0.0, 400.0)),
            frame(1, Vector3::new(0.0, 0.0, -400.0)),
        ];
        let sel = Selection::new(&maps, frames);
        assert_eq!(sel.frame_pixels(0).len(), 24);
        assert_eq!(sel.frame_pixels(1).len(), 0);
        let mut s0: Vec<Option<[f32; 3]>> = (0..24).map(|k| Some([k as f32; 3])).collect();
        s0[5] = None;
        let obs = sel.assemble(vec![s0, vec![]]);
        assert_eq!(obs.counts.saturated_observations, 1);
        assert_eq!(obs.counts.unusable_observations, 24);
        assert_eq!(obs.counts.excluded_no_observations, 1);
        assert_eq!(obs.pixel_count(), 23);
        assert_eq!(obs.len(), 23);
        assert_eq!(obs.rgb[5], [6.0; 3]);
        assert_eq!(obs.range(5), 5..6);
    }

    #[test]
    fn encodings_linearise_and_saturate() {
        let e = Encoding {
            full_scale: 65535.0,
            saturation: 65535.0,
            response: Response::Linear,
        };
        assert!((e.linear(65535.0 / 2.0) - 127.5).abs() < 1e-9);
        let s = Encoding {
            full_scale: 255.0,
            saturation: 255.0,
            response: Response::Srgb,
        };
        // sRGB 50% grey is about 21.4% linear.
        assert!((s.linear(127.5) / 255.0 - 0.2140).abs() < 1e-3);
        assert_eq!(s.linear(255.0), 255.0);
        let maps = plane(3, 3);
        let sel = Selection::new(&maps, vec![frame(0, Vector3::new(0.0, 0.0, 400.0))]);
        let mut raw = vec![10u8; 27];
        raw[3 * 4] = 255; // centre pixel saturated in red
        let got = sample_frame(&sel, 0, RawPixels::U8(&raw), &s).expect("finite");
        assert_eq!(got.iter().filter(|x| x.is_none()).count(), 1);
        let mut rawf = vec![0.5f32; 27];
        rawf[3 * 5 + 1] = f32::NAN;
        let e = sample_frame(&sel, 0, RawPixels::F32(&rawf), &s).unwrap_err();
        assert_eq!(e, NonFinite { u: 2, v: 1 });
    }
}
