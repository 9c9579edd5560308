//! The shape problem (eq 19): reflectance, distances along the rays (eq 12, normals by eq 11)
//! and the rig calibration (eq 17, 18), all free. This module owns the problem's layout and its
//! evaluation passes; `lm-pcg` ([`crate::fit::minimize::lm_pcg`]) and `bdcg`
//! ([`crate::fit::minimize::bdcg`]) are its minimisers.
//!
//! # Layout
//! - A **node** is one `lambda`: every pixel that is a stencil point of a fitted pixel. Nodes
//!   are numbered in row-major image order; `node_ray[a]` is its unit ray.
//! - Fitted pixels are the **interior** ones (central differences both ways, see
//!   [`interior`]). A one-sided pixel at the silhouette or a mask edge is a node only: its
//!   `lambda` is set by its interior neighbours' normals, its own observations are not fitted.
//!   Why: its one-sided normal is biased by `O(h)` towards the interior chord (see
//!   [`crate::model::normal`]); fitting its shading would bend its `lambda` until the chord
//!   matches the true normal, a lip along the whole boundary. Its interior neighbour's central
//!   difference `x_rim - x_inner` is second-order accurate, so the rim point lands on the surface.
//! - Per pixel the residuals depend on its weights, the 5 `lambda`s of its stencil, θ and the
//!   globals `(q, t, free eta)` — the `K` "global" columns, in [`CalibrationBlock::pack`]'s order.
//!
//! # Passes
//! [`ShapeProblem::pass`] evaluates every pixel in parallel. In [`Weights::Projected`] mode
//! the weights come from eq 7 (variable projection) and, with the Jacobian, each pixel writes
//! Kaufman's reduced `JᵀJ` over its `5 + K` columns and `Jᵀr`; the sparse node system is then
//! assembled by [`ShapeProblem::assemble`] (no dense Hessian: `H_λλ` has at most 13 entries per
//! row, `H_λg` is `nodes x K`). In [`Weights::Fixed`] mode (BDCG) the weights are parameters: the
//! pass gives the full gradient and the blocks of the block-diagonal Hessian.
//!
//! # Gauge
//! Besides the calibration problem's, the scene scale about the camera centre (exact, since
//! eq 2 has no fall-off): fixed after every accepted step by
//! [`crate::fit::gauge::scene_scale`], which the minimiser calls with [`ShapeProblem::centre`].

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use nalgebra::Vector3;
use rayon::prelude::*;

use std::sync::Arc;

use super::bases::{BasisSet, Param};
use super::globals::{CalibrationBlock, MAX_K};
use super::pixel::{basis_energy, observed, Columns, Gram, NormalEquations};
use crate::fit::linear::node_system::Aggregates;
use crate::fit::linear::{solve_weights, NodeSystem, Pattern, SolveStatus, MAX_BASES};
use crate::fit::observations::{Observations, ShapeMaps};
use crate::fit::weight_prior;
use crate::fit::FitError;
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::{
    observation_jacobian, BasisBlock, Light, PixelGeometry, Stencil, SurfacePoint,
    NEIGHBOUR_OFFSETS,
};

/// Pixels per parallel task.
const CHUNK: usize = 64;

/// Aggregates (image tiles) of the two-level preconditioner's coarse space: enough for the
/// smooth distance modes, few enough that its dense factorisation (`~(count + K)³ / 3`) stays
/// a few tens of milliseconds.
pub const COARSE_AGGREGATES: usize = 600;

/// A trial with an observation whose normal faces away from the camera (or a pixel without a
/// normal) is rejected: such a point cannot be seen. Near-grazing trials are left to the cost
/// test (the specular term's `1 / cos gamma` makes them expensive); a stricter floor (0.02 was
/// tried) let one grazing pixel veto every step of the whole problem. Observations that end
/// below the selection's `cos gamma > 0.1` are dropped by the next selection round.
pub const COS_GAMMA_FLOOR: f64 = 0.0;

/// The interior pixels of `obs` (central differences in both directions), with their CSR.
pub fn interior(obs: &Observations) -> Observations {
    let (mut out, _) = obs.filtered(
        |p| obs.pixels[p].stencil == Stencil::CENTRAL,
        |_, _| true,
        false,
    );
    out.counts.pixels = out.pixels.len();
    out.counts.observations = out.frame_of.len();
    out
}

/// How a pass treats the weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Weights {
    /// Eq 7 per pixel (variable projection); with `jacobian`, Kaufman's reduced blocks.
    Projected { jacobian: bool },
    /// The given weights are parameters; with `gradient`, the gradient and block diagonal.
    Fixed { gradient: bool },
}

/// What a pass returns besides the per-pixel blocks.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapePass {
    /// `E`.
    pub cost: f64,
    /// The weights' ridge term (projected modes): the objective is `cost + penalty`.
    pub penalty: f64,
    /// Pixels without a normal or with an observation below [`COS_GAMMA_FLOOR`]: a trial with
    /// any is rejected.
    pub invalid: usize,
    /// Pixels where eq 7 held a weight.
    pub held_pixels: usize,
    /// Pixels where eq 7 was rank-deficient.
    pub regularised_pixels: usize,
    /// Global-global block (`K x K`, full): reduced `JᵀJ` (projected) or `GᵀG` (fixed).
    pub hgg: Vec<f64>,
    /// Global gradient half `Jᵀr` (`K`).
    pub gg: Vec<f64>,
}

impl ShapePass {
    fn empty(k: usize) -> ShapePass {
        ShapePass {
            cost: 0.0,
            penalty: 0.0,
            invalid: 0,
            held_pixels: 0,
            regularised_pixels: 0,
            hgg: vec![0.0; k * k],
            gg: vec![0.0; k],
        }
    }

    fn add(&mut self, o: &ShapePass) {
        self.cost += o.cost;
        self.penalty += o.penalty;
        self.invalid += o.invalid;
        self.held_pixels += o.held_pixels;
        self.regularised_pixels += o.regularised_pixels;
        for (a, b) in self.hgg.iter_mut().zip(&o.hgg) {
            *a += b;
        }
        for (a, b) in self.gg.iter_mut().zip(&o.gg) {
            *a += b;
        }
    }
}

/// The shape problem.
pub struct ShapeProblem<'a> {
    /// Observations (interior pixels only).
    obs: &'a Observations,
    /// Commanded lights, free heights, the globals' layout.
    pub block: CalibrationBlock,
    centre: Vector3<f64>,
    /// Unit ray of each node.
    node_ray: Vec<Vector3<f64>>,
    /// Image position of each node.
    node_pixel: Vec<(u32, u32)>,
    /// Per pixel: the node of each stencil point (own, left, right, up, down).
    stencil: Vec<[u32; 5]>,
    /// Node of each pixel itself.
    own: Vec<u32>,
    /// Per node, the `(pixel, slot)` pairs whose stencil holds it (CSR).
    ref_offsets: Vec<u32>,
    refs: Vec<(u32, u8)>,
    /// The `H_λλ` pattern.
    pattern: Arc<Pattern>,
    /// Eq 7's ridge unit of `obs` ([`Observations::ridge_unit`]).
    ridge_unit: f64,
}

impl<'a> ShapeProblem<'a> {
    /// The problem over `obs` (interior pixels only: see [`interior`]), whose lights were
    /// computed with `in_force`; `maps` gives the camera.
    pub fn new(
        obs: &'a Observations,
        maps: &ShapeMaps,
        in_force: &Calibration,
    ) -> Result<ShapeProblem<'a>, FitError> {
        if let Some(px) = obs.pixels.iter().find(|px| px.stencil != Stencil::CENTRAL) {
            return Err(FitError::Data(format!(
                "pixel ({}, {}) is not interior; fit interior(obs)",
                px.u, px.v
            )));
        }
        let block = CalibrationBlock::new(&obs.frames, in_force)?;
        let (w, h) = (obs.width as usize, obs.height as usize);
        // Mark the nodes, then number them row-major.
        let mut index = vec![u32::MAX; w * h];
        for px in &obs.pixels {
            for (du, dv) in NEIGHBOUR_OFFSETS {
                let (u, v) = (px.u as i64 + i64::from(du), px.v as i64 + i64::from(dv));
                if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                    return Err(FitError::Data(format!(
                        "pixel ({}, {}): stencil leaves the image",
                        px.u, px.v
                    )));
                }
                index[v as usize * w + u as usize] = 0;
            }
        }
        let mut node_pixel = Vec::new();
        for (k, slot) in index.iter_mut().enumerate() {
            if *slot == 0 {
                *slot = node_pixel.len() as u32;
                node_pixel.push(((k % w) as u32, (k / w) as u32));
            }
        }
        let camera = &maps.camera;
        let node_ray = node_pixel
            .iter()
            .map(|&(u, v)| camera.ray(f64::from(u), f64::from(v)))
            .collect();
        let stencil: Vec<[u32; 5]> = obs
            .pixels
            .iter()
            .map(|px| {
                NEIGHBOUR_OFFSETS.map(|(du, dv)| {
                    let u = (px.u as i64 + i64::from(du)) as usize;
                    let v = (px.v as i64 + i64::from(dv)) as usize;
                    index[v * w + u]
                })
            })
            .collect();
        let own = stencil.iter().map(|s| s[0]).collect();
        let nn = node_pixel.len();
        let mut count = vec![0u32; nn + 1];
        for s in &stencil {
            for &a in s {
                count[a as usize + 1] += 1;
            }
        }
        for a in 0..nn {
            count[a + 1] += count[a];
        }
        let ref_offsets = count.clone();
        let mut refs = vec![(0u32, 0u8); count[nn] as usize];
        let mut cursor = count;
        for (p, s) in stencil.iter().enumerate() {
            for (k, &a) in s.iter().enumerate() {
                refs[cursor[a as usize] as usize] = (p as u32, k as u8);
                cursor[a as usize] += 1;
            }
        }
        let rows = (0..nn)
            .map(|a| {
                refs[ref_offsets[a] as usize..ref_offsets[a + 1] as usize]
                    .iter()
                    .flat_map(|&(p, _)| stencil[p as usize])
                    .collect()
            })
            .collect();
        let aggregates = Aggregates::tiles(&node_pixel, COARSE_AGGREGATES);
        let pattern = Arc::new(Pattern::from_rows(rows).with_aggregates(aggregates));
        Ok(ShapeProblem {
            obs,
            block,
            centre: camera.centre(),
            node_ray,
            node_pixel,
            stencil,
            own,
            ref_offsets,
            refs,
            pattern,
            ridge_unit: obs.ridge_unit(),
        })
    }

    /// The observations.
    pub fn obs(&self) -> &'a Observations {
        self.obs
    }

    /// Number of nodes (`lambda`s).
    pub fn nodes(&self) -> usize {
        self.node_ray.len()
    }

    /// Image position of each node.
    pub fn node_pixels(&self) -> &[(u32, u32)] {
        &self.node_pixel
    }

    /// Node of each pixel itself.
    pub fn own_nodes(&self) -> &[u32] {
        &self.own
    }

    /// Global columns for `set`: θ, q, t, free eta.
    pub fn globals(&self, set: &BasisSet) -> usize {
        self.block.globals(set)
    }

    /// Per-pixel block stride of a pass in `mode` with `n` bases and `k` globals.
    pub fn stride(mode: Weights, n: usize, k: usize) -> usize {
        match mode {
            Weights::Projected { jacobian: true } => 25 + 5 * k + 5,
            Weights::Fixed { gradient: true } => 2 * n + n * n + 10,
            _ => 0,
        }
    }

    /// The initial `lambda` of every node from the range map (`None` names a node without one).
    pub fn lambda_from(&self, maps: &ShapeMaps) -> Result<Vec<f64>, FitError> {
        let w = maps.camera.width() as usize;
        self.node_pixel
            .iter()
            .map(|&(u, v)| {
                let l = f64::from(maps.range[v as usize * w + u as usize]);
                if l.is_finite() && l > 0.0 {
                    Ok(l)
                } else {
                    Err(FitError::Data(format!(
                        "range at pixel ({u}, {v}) is {l}: a stencil point needs one"
                    )))
                }
            })
            .collect()
    }

    /// Pixel `p`'s geometry under `lambda`.
    #[inline]
    fn geometry(&self, p: usize, lambda: &[f64]) -> Option<PixelGeometry> {
        let nodes = &self.stencil[p];
        let rays = nodes.map(|a| self.node_ray[a as usize]);
        let lambdas = nodes.map(|a| lambda[a as usize]);
        PixelGeometry::new(&self.centre, &Stencil::CENTRAL, &rays, &lambdas)
    }

    /// The observations with every pixel's point and normal under `lambda` and the lights under
    /// `calib` (the report, truth comparison and images use them). `None` if a pixel has no
    /// normal there.
    pub fn observations_at(&self, lambda: &[f64], calib: &Calibration) -> Option<Observations> {
        let mut out = self.obs.clone();
        for (f, l) in out.frames.iter_mut().zip(self.block.lights(calib)) {
            f.light = l;
        }
        for (p, px) in out.pixels.iter_mut().enumerate() {
            px.point = self.geometry(p, lambda)?.point;
        }
        Some(out)
    }

    /// One pass over every pixel. `w_in` are the given weights (fixed mode) or the prior of
    /// held ones (projected); `w_out` receives the weights used. `blocks` (length `pixels x`
    /// [`ShapeProblem::stride`]) receives the per-pixel blocks when the mode computes them.
    #[allow(clippy::too_many_arguments)]
    pub fn pass(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        lambda: &[f64],
        mode: Weights,
        w_in: &[f64],
        w_out: &mut [f64],
        status: &mut [SolveStatus],
        blocks: &mut [f64],
    ) -> ShapePass {
        self.pass_reusing(
            set,
            calib,
            lambda,
            mode,
            w_in,
            w_out,
            status,
            blocks,
            Reuse::None,
        )
    }

    /// [`Self::pass`], keeping or taking every pixel's eq 7 normal equations (see [`Reuse`]).
    #[allow(clippy::too_many_arguments)]
    pub fn pass_reusing(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        lambda: &[f64],
        mode: Weights,
        w_in: &[f64],
        w_out: &mut [f64],
        status: &mut [SolveStatus],
        blocks: &mut [f64],
        reuse: Reuse<'_>,
    ) -> ShapePass {
        let n = set.len();
        let params = set.params();
        let k = self.globals(set);
        assert!(k <= MAX_K && n <= MAX_BASES, "at most MAX_K globals");
        let np = self.obs().pixel_count();
        assert!(w_in.len() == np * n && w_out.len() == np * n && status.len() == np);
        assert_eq!(lambda.len(), self.nodes());
        let stride = Self::stride(mode, n, k);
        assert_eq!(blocks.len(), np * stride);
        let eta_col = self.block.eta_columns(params.len());
        let lights = self.block.lights(calib);
        let ctx = Ctx {
            set,
            params: &params,
            lights: &lights,
            eta_col,
            k,
            mode,
            lambda,
        };
        let kk = if stride > 0 { k } else { 0 };
        let stride_or_1 = stride.max(1);
        // Zero-stride modes still need chunked slices: use an empty per-chunk view.
        let mut dummy = vec![0.0; if stride == 0 { np } else { 0 }];
        let blocks: &mut [f64] = if stride == 0 { &mut dummy } else { blocks };
        // One slot per pixel to keep into, or none (`Keep` fills them all).
        let (mut keep, taken): (&mut [Option<NormalEquations>], _) = match reuse {
            Reuse::None => (&mut [], None),
            Reuse::Keep(k) => {
                assert_eq!(k.len(), np, "one kept slot per pixel");
                (k, None)
            }
            Reuse::Take(t) => {
                assert_eq!(t.len(), np, "one kept slot per pixel");
                (&mut [], Some(t))
            }
        };
        let keeping = !keep.is_empty();
        let mut no_slots = vec![None; if keeping { 0 } else { np }];
        if !keeping {
            keep = &mut no_slots;
        }
        let partials: Vec<ShapePass> = w_out
            .par_chunks_mut(CHUNK * n)
            .zip(status.par_chunks_mut(CHUNK))
            .zip(blocks.par_chunks_mut(CHUNK * stride_or_1))
            .zip(keep.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(chunk, (((w_chunk, st_chunk), b_chunk), k_chunk))| {
                let mut acc = ShapePass::empty(kk);
                for (i, (w_px, st)) in w_chunk.chunks_mut(n).zip(st_chunk.iter_mut()).enumerate() {
                    let p = chunk * CHUNK + i;
                    let b = &mut b_chunk[i * stride_or_1..(i + 1) * stride_or_1];
                    let given = taken.and_then(|t| t[p].as_ref());
                    let slot = keeping.then(|| &mut k_chunk[i]);
                    let w = &w_in[p * n..(p + 1) * n];
                    self.pixel(&ctx, p, w, w_px, st, b, &mut acc, given, slot);
                }
                acc
            })
            .collect();
        let mut total = ShapePass::empty(kk);
        for part in &partials {
            total.add(part);
        }
        total
    }

    #[allow(clippy::too_many_arguments)]
    fn pixel(
        &self,
        ctx: &Ctx<'_>,
        p: usize,
        w_in: &[f64],
        w_out: &mut [f64],
        st: &mut SolveStatus,
        block: &mut [f64],
        acc: &mut ShapePass,
        given: Option<&NormalEquations>,
        keep: Option<&mut Option<NormalEquations>>,
    ) {
        let set = ctx.set;
        let n = set.len();
        let obs = self.obs();
        let Some(geom) = self.geometry(p, ctx.lambda) else {
            acc.invalid += 1;
            w_out.copy_from_slice(w_in);
            return;
        };
        let pt: &SurfacePoint = &geom.point;
        // Loop 1: eq 7's normal equations (and the cost), unless a pass at this point kept them.
        let ne = match given {
            Some(ne) => ne.clone(),
            None => NormalEquations::of_pixel(obs, p, pt, &set.bases, ctx.lights),
        };
        if let Some(slot) = keep {
            *slot = Some(ne.clone());
        }
        acc.invalid += usize::from(ne.min_cos_gamma <= COS_GAMMA_FLOOR);
        let projected = matches!(ctx.mode, Weights::Projected { .. });
        let pseudo = if projected {
            let (mut pa, mut pb) = (ne.a, ne.b);
            weight_prior::fold(obs, p, n, &mut pa, &mut pb);
            let ps = solve_weights(n, &pa, &pb, ne.ii * self.ridge_unit, w_in, w_out);
            *st = ps.status();
            acc.held_pixels += usize::from(st.is_held());
            acc.regularised_pixels += usize::from(st.is_regularised());
            Some(ps)
        } else {
            w_out.copy_from_slice(w_in);
            None
        };
        let w = &*w_out;
        acc.cost += ne.cost(w);
        if let Some(ps) = &pseudo {
            acc.penalty += ps.penalty(w) + weight_prior::cost(obs, p, w);
        }
        let wanted = matches!(
            ctx.mode,
            Weights::Projected { jacobian: true } | Weights::Fixed { gradient: true }
        );
        if !wanted {
            return;
        }
        // Loop 2: G = d(Mw)/d(λ slots, globals), L = 5 + K columns.
        let kg = ctx.k;
        let l = 5 + kg;
        let mut blocks = [BasisBlock::default(); MAX_BASES];
        let mut gram = Gram::new(l, 5 + ctx.params.len() + 7, n);
        let mut mtr = [0.0; MAX_BASES];
        let mut g = Columns::new();
        for k in obs.range(p) {
            let f = obs.frame_of[k] as usize;
            let light: &Light = &ctx.lights[f];
            let i = observed(obs, k);
            let oj = observation_jacobian(&geom, light, &set.bases, w, &i, &mut blocks[..n]);
            for (j, d) in oj.d_lambda.iter().enumerate() {
                g.set(j, d);
            }
            let eta_col = ctx.eta_col[obs.frames[f].height];
            g.set_globals(5, ctx.params, &blocks[..n], &oj, eta_col);
            let wk = obs.weight_of(k);
            gram.add(&g, &blocks[..n], &oj.residual, wk);
            for m in 0..n {
                mtr[m] += wk * blocks[m].d_weight.dot(&oj.residual);
            }
        }
        gram.symmetrize();
        let Gram { gtr, gtg, mtg, .. } = gram;
        match pseudo {
            Some(ps) => {
                // Kaufman: H = GᵀG − Cᵀ A⁺ C with C = MᵀG; gradient Gᵀr (Mᵀr = 0 at eq 7).
                let mut ac = vec![0.0; l * MAX_BASES];
                let mut cc = [0.0; MAX_BASES];
                for x in 0..l {
                    for m in 0..n {
                        cc[m] = mtg[m * l + x];
                    }
                    ps.apply(&cc[..n], &mut ac[x * MAX_BASES..x * MAX_BASES + n]);
                }
                let h = |x: usize, y: usize| {
                    let dot: f64 = (0..n).map(|m| mtg[m * l + x] * ac[y * MAX_BASES + m]).sum();
                    gtg[x * l + y] - dot
                };
                let (ll, rest) = block.split_at_mut(25);
                let (lg, gl) = rest.split_at_mut(5 * kg);
                for x in 0..5 {
                    for y in 0..5 {
                        ll[x * 5 + y] = h(x, y);
                    }
                    for j in 0..kg {
                        lg[x * kg + j] = h(x, 5 + j);
                    }
                    gl[x] = gtr[x];
                }
                for i in 0..kg {
                    acc.gg[i] += gtr[5 + i];
                    for j in 0..kg {
                        acc.hgg[i * kg + j] += h(5 + i, 5 + j);
                    }
                }
            }
            None => {
                // Fixed weights: gradient over (w, λ slots, globals) and the block diagonal's
                // pieces: A = MᵀM, Mᵀ G_own, and each slot's GᵀG diagonal.
                let (gw, rest) = block.split_at_mut(n);
                let (gl, rest) = rest.split_at_mut(5);
                let (aa, rest) = rest.split_at_mut(n * n);
                let (cw, dll) = rest.split_at_mut(n);
                for m in 0..n {
                    gw[m] = mtr[m];
                    cw[m] = mtg[m * l];
                    for c in 0..n {
                        aa[m * n + c] = ne.at(m, c);
                    }
                }
                for x in 0..5 {
                    gl[x] = gtr[x];
                    dll[x] = gtg[x * l + x];
                }
                for i in 0..kg {
                    acc.gg[i] += gtr[5 + i];
                    for j in 0..kg {
                        acc.hgg[i * kg + j] += gtg[(5 + i) * l + 5 + j];
                    }
                }
            }
        }
    }

    /// Scatter a projected Jacobian pass's per-pixel blocks into the node system.
    pub fn assemble(&self, k: usize, pass: &ShapePass, blocks: &[f64]) -> NodeSystem {
        let stride = Self::stride(Weights::Projected { jacobian: true }, 0, k);
        let nn = self.nodes();
        let pattern = &*self.pattern;
        let mut vals = vec![0.0; pattern.cols.len()];
        let mut hlg = vec![0.0; nn * k];
        let mut g = vec![0.0; nn + k];
        let offsets = &pattern.row_offsets;
        // Split the value array by row so rows fill in parallel.
        let mut rows: Vec<&mut [f64]> = Vec::with_capacity(nn);
        let mut rest: &mut [f64] = &mut vals;
        for a in 0..nn {
            let len = (offsets[a + 1] - offsets[a]) as usize;
            let (row, tail) = rest.split_at_mut(len);
            rows.push(row);
            rest = tail;
        }
        rows.into_par_iter()
            .zip(hlg.par_chunks_mut(k.max(1)))
            .zip(g[..nn].par_iter_mut())
            .enumerate()
            .for_each(|(a, ((row, hl), ga))| {
                let cols = pattern.row(a);
                for &(p, slot) in self.node_refs(a) {
                    let (p, x) = (p as usize, slot as usize);
                    let b = &blocks[p * stride..(p + 1) * stride];
                    for (y, &node) in self.stencil[p].iter().enumerate() {
                        let pos = cols.binary_search(&node).unwrap_or_else(|_| unreachable!());
                        row[pos] += b[x * 5 + y];
                    }
                    for j in 0..k {
                        hl[j] += b[25 + x * k + j];
                    }
                    *ga += b[25 + 5 * k + x];
                }
            });
        g[nn..].copy_from_slice(&pass.gg);
        NodeSystem {
            pattern: Arc::clone(&self.pattern),
            k,
            vals,
            hlg,
            hgg: pass.hgg.clone(),
            g,
        }
    }

    /// The `H_λλ` pattern.
    pub fn pattern(&self) -> &Pattern {
        &self.pattern
    }

    /// The camera centre (the scene-scale gauge's fixed point).
    pub fn centre(&self) -> &Vector3<f64> {
        &self.centre
    }

    /// The `(pixel, slot)` references of node `a`.
    pub fn node_refs(&self, a: usize) -> &[(u32, u8)] {
        &self.refs[self.ref_offsets[a] as usize..self.ref_offsets[a + 1] as usize]
    }

    /// Per pixel the nodes of its stencil.
    pub fn stencils(&self) -> &[[u32; 5]] {
        &self.stencil
    }

    /// Per pixel and basis the column energy under `(calib, lambda)` (for the colour gauge).
    pub fn basis_energy(&self, set: &BasisSet, calib: &Calibration, lambda: &[f64]) -> Vec<f64> {
        basis_energy(self.obs(), set, &self.block.lights(calib), |p| {
            self.geometry(p, lambda).map(|g| g.point)
        })
    }
}

/// Eq 7's per-pixel normal equations carried from one pass to the next at the same point: the
/// trial pass of a step the minimiser accepts keeps them, and the linearisation at that point
/// takes them instead of summing every observation again (the same numbers: the sums depend
/// only on the point).
pub enum Reuse<'a> {
    /// Neither.
    None,
    /// Keep every pixel's (one slot per pixel; `None` where the pixel has no geometry).
    Keep(&'a mut [Option<NormalEquations>]),
    /// Take them from a pass at exactly this point.
    Take(&'a [Option<NormalEquations>]),
}

/// What every pixel of a pass shares.
struct Ctx<'c> {
    set: &'c BasisSet,
    params: &'c [Param],
    lights: &'c [Light],
    /// Global column of each height's `eta` (None: held).
    eta_col: [Option<usize>; HEIGHTS],
    /// Global columns.
    k: usize,
    mode: Weights,
    lambda: &'c [f64],
}

#[cfg(test)]
mod tests;
