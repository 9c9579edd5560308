//! Per-pixel sums every variable-projection pass shares: eq 7's normal equations and cost of
//! one pixel (`NormalEquations`), one observation's Jacobian columns and their Gram sums
//! (`Columns`, `Gram`), the column energies of the colour gauge (`basis_energy`),
//! and the small vector helpers of the kernels. Pure numerics, no I/O.

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use nalgebra::Vector3;
use rayon::prelude::*;

use super::bases::{BasisSet, Param};
use super::globals::MAX_K;
use crate::fit::linear::MAX_BASES;
use crate::fit::observations::Observations;
use crate::model::{basis_value, shading, BasisBlock, Light, ObservationJacobian, SurfacePoint};

/// Per pixel and basis `sum |M_m|²` over the pixel's observations under `lights`, with pixel
/// `p`'s point from `point` (zero where it has none): the colour gauge's input.
pub(crate) fn basis_energy(
    obs: &Observations,
    set: &BasisSet,
    lights: &[Light],
    point: impl Fn(usize) -> Option<SurfacePoint> + Sync,
) -> Vec<f64> {
    let n = set.len();
    let mut out = vec![0.0; obs.pixel_count() * n];
    out.par_chunks_mut(n).enumerate().for_each(|(p, e)| {
        let Some(pt) = point(p) else {
            return;
        };
        for k in obs.range(p) {
            let light = &lights[obs.frame_of[k] as usize];
            let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
            let irradiance = light.irradiance_at(&pt.x);
            for (m, bm) in set.bases.iter().enumerate() {
                e[m] += basis_value(bm, irradiance, &s).norm_squared();
            }
        }
    });
    out
}

/// Eq 7's normal equations of one pixel over its observations: `A = MᵀM` (upper triangle,
/// row-major `n x n`), `b = Mᵀi`, `iᵀi`, and the smallest `cos gamma` met (the shape fit's
/// grazing test). Shared by every variable-projection pass.
#[derive(Debug, Clone)]
pub struct NormalEquations {
    pub a: [f64; MAX_BASES * MAX_BASES],
    pub b: [f64; MAX_BASES],
    pub ii: f64,
    pub min_cos_gamma: f64,
    n: usize,
}

impl NormalEquations {
    /// Accumulate pixel `p` of `obs` at surface point `pt` under `lights` (one per frame).
    pub(crate) fn of_pixel(
        obs: &Observations,
        p: usize,
        pt: &SurfacePoint,
        bases: &[crate::model::Basis],
        lights: &[Light],
    ) -> NormalEquations {
        let n = bases.len();
        let mut ne = NormalEquations {
            a: [0.0; MAX_BASES * MAX_BASES],
            b: [0.0; MAX_BASES],
            ii: 0.0,
            min_cos_gamma: f64::INFINITY,
            n,
        };
        for k in obs.range(p) {
            let light = &lights[obs.frame_of[k] as usize];
            let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
            // A NaN cos gamma counts as grazing.
            ne.min_cos_gamma = if s.cos_gamma.is_nan() {
                f64::NEG_INFINITY
            } else {
                ne.min_cos_gamma.min(s.cos_gamma)
            };
            let e = light.irradiance_at(&pt.x);
            let cols: [Vector3<f64>; MAX_BASES] = std::array::from_fn(|m| {
                if m < n {
                    basis_value(&bases[m], e, &s)
                } else {
                    Vector3::zeros()
                }
            });
            let i = observed(obs, k);
            let wk = obs.weight_of(k);
            for r in 0..n {
                ne.b[r] += wk * cols[r].dot(&i);
                for c in r..n {
                    ne.a[r * n + c] += wk * cols[r].dot(&cols[c]);
                }
            }
            ne.ii += wk * i.norm_squared();
        }
        ne
    }

    /// `A[r][c]` from the upper triangle.
    pub(crate) fn at(&self, r: usize, c: usize) -> f64 {
        let n = self.n;
        if r <= c {
            self.a[r * n + c]
        } else {
            self.a[c * n + r]
        }
    }

    /// The pixel's `E` at weights `w`: `iᵀi − 2 wᵀb + wᵀAw` (clamped at 0 against rounding).
    pub(crate) fn cost(&self, w: &[f64]) -> f64 {
        let mut cost = self.ii;
        for r in 0..self.n {
            cost -= 2.0 * w[r] * self.b[r];
            for c in 0..self.n {
                cost += w[r] * self.at(r, c) * w[c];
            }
        }
        cost.max(0.0)
    }
}

/// The Jacobian columns of one observation, channel by channel (structure of arrays, so the
/// Gram sums below run along contiguous rows and vectorise): `x[j]`, `y[j]`, `z[j]` are the R,
/// G, B rows of column `j`. The `eta` columns are sparse (an observation has only its own
/// height's), so that one is kept apart in `eta` and [`Gram::add`] adds only its products.
pub(crate) struct Columns {
    pub x: [f64; 5 + MAX_K],
    pub y: [f64; 5 + MAX_K],
    pub z: [f64; 5 + MAX_K],
    /// The one non-zero `eta` column: its index and its rows.
    pub eta: Option<(usize, Vector3<f64>)>,
}

impl Columns {
    pub(crate) fn new() -> Columns {
        Columns {
            x: [0.0; 5 + MAX_K],
            y: [0.0; 5 + MAX_K],
            z: [0.0; 5 + MAX_K],
            eta: None,
        }
    }

    /// Column `j` := `v`.
    #[inline]
    pub(crate) fn set(&mut self, j: usize, v: &Vector3<f64>) {
        self.x[j] = v.x;
        self.y[j] = v.y;
        self.z[j] = v.z;
    }

    /// Column `j` := `v` in channel `ch`, zero in the others.
    #[inline]
    fn set_unit(&mut self, j: usize, ch: usize, v: f64) {
        self.x[j] = if ch == 0 { v } else { 0.0 };
        self.y[j] = if ch == 1 { v } else { 0.0 };
        self.z[j] = if ch == 2 { v } else { 0.0 };
    }

    /// One observation's global columns `∂r/∂(θ, q, t, free eta)` into columns `offset..offset
    /// + k` ([`super::CalibrationBlock::pack`]'s order): θ from the basis blocks, `q` and `t`
    /// from `oj` (the dense columns, up to `offset + T + 7`), and `oj.d_eta` as the sparse
    /// column `eta_col` (this frame's height, relative to `offset`; the other heights' columns
    /// are zero, and so are all of them when its `eta` is held).
    #[inline]
    pub(crate) fn set_globals(
        &mut self,
        offset: usize,
        params: &[Param],
        blocks: &[BasisBlock],
        oj: &ObservationJacobian,
        eta_col: Option<usize>,
    ) {
        let t = params.len();
        for (j, prm) in params.iter().enumerate() {
            match *prm {
                Param::Diffuse(m, c) => self.set_unit(offset + j, c, blocks[m].d_diffuse),
                Param::Specular(m, c) => self.set_unit(offset + j, c, blocks[m].d_specular),
                Param::Rho(m) => self.set(offset + j, &blocks[m].d_rho),
            }
        }
        for j in 0..4 {
            self.set(offset + t + j, &oj.d_q.column(j).into_owned());
        }
        for j in 0..3 {
            self.set(offset + t + 4 + j, &oj.d_t.column(j).into_owned());
        }
        self.eta = eta_col.map(|c| (offset + c, oj.d_eta));
    }
}

/// The Gram sums of a pixel's columns `G` (`l` of them) against themselves, the basis columns
/// `M` (`n`) and the residual, over its observations: `Gᵀr`, the upper triangle of `GᵀG`
/// (row-major `l x l`) and `MᵀG` (row-major `n x l`). Columns `0..dense` are dense, the rest
/// are the sparse `eta` columns ([`Columns::eta`]), whose products with each other are zero.
pub(crate) struct Gram {
    pub gtr: Vec<f64>,
    pub gtg: Vec<f64>,
    pub mtg: Vec<f64>,
    l: usize,
    dense: usize,
}

impl Gram {
    pub(crate) fn new(l: usize, dense: usize, n: usize) -> Gram {
        assert!(dense <= l, "dense columns are the first of the l");
        Gram {
            gtr: vec![0.0; l],
            gtg: vec![0.0; l * l],
            mtg: vec![0.0; n * l],
            l,
            dense,
        }
    }

    /// Add one observation of weight `wk` ([`Observations::weight`]): its columns `g`, its
    /// basis blocks (their `d_weight` is `M`) and its residual `r`.
    #[inline]
    pub(crate) fn add(&mut self, g: &Columns, blocks: &[BasisBlock], r: &Vector3<f64>, wk: f64) {
        let (l, dense) = (self.l, self.dense);
        let (gx, gy, gz) = (&g.x[..dense], &g.y[..dense], &g.z[..dense]);
        // Row `x` of the triangle, `M_m`'s row and `r`'s: `row += a gx + b gy + c gz`.
        let axpy3 = |row: &mut [f64], a: f64, b: f64, c: f64, from: usize| {
            for (((v, &p), &q), &s) in row
                .iter_mut()
                .zip(&gx[from..])
                .zip(&gy[from..])
                .zip(&gz[from..])
            {
                *v += a * p + b * q + c * s;
            }
        };
        // The weight scales the left factor of every product (1 in the unweighted fit).
        let r = r * wk;
        axpy3(&mut self.gtr[..dense], r.x, r.y, r.z, 0);
        for x in 0..dense {
            axpy3(
                &mut self.gtg[x * l + x..x * l + dense],
                wk * gx[x],
                wk * gy[x],
                wk * gz[x],
                x,
            );
        }
        for (m, b) in blocks.iter().enumerate() {
            let w = b.d_weight * wk;
            axpy3(&mut self.mtg[m * l..m * l + dense], w.x, w.y, w.z, 0);
        }
        if let Some((c, e)) = g.eta {
            debug_assert!(c >= dense && c < l, "an eta column past the dense ones");
            let we = e * wk;
            for x in 0..dense {
                self.gtg[x * l + c] += gx[x] * we.x + gy[x] * we.y + gz[x] * we.z;
            }
            self.gtg[c * l + c] += we.dot(&e);
            self.gtr[c] += e.dot(&r);
            for (m, b) in blocks.iter().enumerate() {
                self.mtg[m * l + c] += b.d_weight.dot(&we);
            }
        }
    }

    /// Fill the lower triangle of `GᵀG` from the upper.
    pub(crate) fn symmetrize(&mut self) {
        let l = self.l;
        for x in 0..l {
            for y in 0..x {
                self.gtg[x * l + y] = self.gtg[y * l + x];
            }
        }
    }
}

#[inline]
pub(crate) fn observed(obs: &Observations, k: usize) -> Vector3<f64> {
    let i = obs.rgb[k];
    Vector3::new(f64::from(i[0]), f64::from(i[1]), f64::from(i[2]))
}
