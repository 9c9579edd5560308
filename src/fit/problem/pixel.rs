//! Per-pixel sums every variable-projection pass shares: eq 7's normal equations and cost of
//! one pixel (`NormalEquations`), the column energies of the colour gauge (`basis_energy`),
//! and the small vector helpers of the kernels. Pure numerics, no I/O.

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use nalgebra::Vector3;
use rayon::prelude::*;

use super::bases::BasisSet;
use crate::fit::linear::MAX_BASES;
use crate::fit::observations::Observations;
use crate::model::{basis_value, shading, Light, SurfacePoint};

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
            for (m, bm) in set.bases.iter().enumerate() {
                e[m] += basis_value(bm, light.eta, &s).norm_squared();
            }
        }
    });
    out
}

/// Eq 7's normal equations of one pixel over its observations: `A = MᵀM` (upper triangle,
/// row-major `n x n`), `b = Mᵀi`, `iᵀi`, and the smallest `cos gamma` met (the shape fit's
/// grazing test). Shared by every variable-projection pass.
pub(crate) struct NormalEquations {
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
            let cols: [Vector3<f64>; MAX_BASES] = std::array::from_fn(|m| {
                if m < n {
                    basis_value(&bases[m], light.eta, &s)
                } else {
                    Vector3::zeros()
                }
            });
            let i = observed(obs, k);
            for r in 0..n {
                ne.b[r] += cols[r].dot(&i);
                for c in r..n {
                    ne.a[r * n + c] += cols[r].dot(&cols[c]);
                }
            }
            ne.ii += i.norm_squared();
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

#[inline]
pub(crate) fn observed(obs: &Observations, k: usize) -> Vector3<f64> {
    let i = obs.rgb[k];
    Vector3::new(f64::from(i[0]), f64::from(i[1]), f64::from(i[2]))
}

#[inline]
pub(crate) fn unit(ch: usize, v: f64) -> Vector3<f64> {
    let mut out = Vector3::zeros();
    out[ch] = v;
    out
}
