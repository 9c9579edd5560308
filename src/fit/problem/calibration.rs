//! The calibration problem (eq 3 with eq 17 and 18; shape held): reflectance θ, the
//! per-pixel weights and the rig calibration globals `q` (4), `t` (3) and the free `eta_h`.
//! Its minimiser (`calibration-lm`) eliminates the weights by eq 7 inside every evaluation
//! (variable projection) and runs LM on the small dense reduced system (`T + 7 + heights`,
//! ~10-17 parameters).
//!
//! # Kernel
//! Per pixel two loops over its observations, lights recomputed from the commanded rig-frame
//! positions under the current calibration (once per pass and frame): (1) `A = MᵀM`, `b = Mᵀi`,
//! eq 7; (2) with the model's analytic [`observation_jacobian`], `G = ∂(Mw)/∂(θ, q, t, eta)`
//! (3 rows per observation) and the sums `GᵀG`, `MᵀG`, `Gᵀr`, then Kaufman's
//! `JᵀJ = GᵀG − (MᵀG)ᵀ A⁺ (MᵀG)`, `Jᵀr = Gᵀr`. Parallel over pixels with rayon; the observation
//! selection (made with the commanded lights) is not revisited while the lights move, so the
//! objective stays one fixed smooth sum (see [`crate::model::shading()`]).
//!
//! Gauges: [`crate::fit::gauge`] (colour, intensity, unused heights). With the shape held the
//! light scale `|q|²` is measured, weakly, through the parallax of the light directions.

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use nalgebra::Vector3;
use rayon::prelude::*;

use super::bases::{BasisSet, Param};
use super::globals::{CalibrationBlock, MAX_K};
use super::pixel::{basis_energy, observed, Columns, Gram, NormalEquations};
use super::reflectance::PassResult;
use crate::fit::linear::{solve_weights, SolveStatus, MAX_BASES};
use crate::fit::observations::Observations;
use crate::fit::weight_prior;
use crate::fit::FitError;
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::{basis_value, observation_jacobian, shading, BasisBlock, Light, PixelGeometry};

/// Pixels per parallel task.
const CHUNK: usize = 64;

/// The calibration problem: observations (geometry fixed) and the calibration block.
pub struct CalibrationProblem<'a> {
    /// The observations.
    pub obs: &'a Observations,
    /// Commanded lights, free heights, the globals' layout.
    pub block: CalibrationBlock,
    /// Eq 7's ridge unit of `obs` ([`Observations::ridge_unit`]).
    ridge_unit: f64,
}

impl<'a> CalibrationProblem<'a> {
    /// The problem over `obs`, whose frame lights were computed with `in_force`.
    pub fn new(obs: &'a Observations, in_force: &Calibration) -> Result<Self, FitError> {
        Ok(CalibrationProblem {
            obs,
            block: CalibrationBlock::new(&obs.frames, in_force)?,
            ridge_unit: obs.ridge_unit(),
        })
    }

    /// Every frame's light under `calib` (eq 17, 18).
    pub fn lights(&self, calib: &Calibration) -> Vec<Light> {
        self.block.lights(calib)
    }

    /// A copy of the observations with every frame's light under `calib` (for the report,
    /// the truth comparison and the images).
    pub fn relit(&self, calib: &Calibration) -> Observations {
        let mut out = self.obs.clone();
        for (f, l) in out.frames.iter_mut().zip(self.lights(calib)) {
            f.light = l;
        }
        out
    }

    /// One pass: eq 7 per pixel (weights into `w_out`, statuses into `status`; `w_in` is the
    /// prior of held weights), the cost and, with `jacobian`, Kaufman's reduced `JᵀJ`, `Jᵀr` over
    /// `(θ, q, t, free eta)` in that order.
    pub fn pass(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        jacobian: bool,
        w_in: &[f64],
        w_out: &mut [f64],
        status: &mut [SolveStatus],
    ) -> PassResult {
        let n = set.len();
        let params = set.params();
        let k_total = self.block.globals(set);
        assert!(k_total <= MAX_K && n <= MAX_BASES);
        let eta_col = self.block.eta_columns(params.len());
        let lights = self.lights(calib);
        let np = self.obs.pixel_count();
        assert!(w_in.len() == np * n && w_out.len() == np * n && status.len() == np);
        let kk = if jacobian { k_total } else { 0 };
        let ctx = Ctx {
            set,
            params: &params,
            lights: &lights,
            eta_col,
            k: kk,
        };
        let empty = || PassResult::empty(kk);
        let partials: Vec<PassResult> = w_out
            .par_chunks_mut(CHUNK * n)
            .zip(status.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(chunk, (w_chunk, st_chunk))| {
                let mut acc = empty();
                for (k, (w_px, st)) in w_chunk.chunks_mut(n).zip(st_chunk.iter_mut()).enumerate() {
                    let p = chunk * CHUNK + k;
                    self.pixel(&ctx, p, &w_in[p * n..(p + 1) * n], w_px, st, &mut acc);
                }
                acc
            })
            .collect();
        let mut total = empty();
        for part in &partials {
            total.add(part);
        }
        total
    }

    fn pixel(
        &self,
        ctx: &Ctx<'_>,
        p: usize,
        w0: &[f64],
        w_out: &mut [f64],
        st: &mut SolveStatus,
        acc: &mut PassResult,
    ) {
        let set = ctx.set;
        let n = set.len();
        let obs = self.obs;
        let px = &obs.pixels[p];
        let pt = &px.point;
        let ne = NormalEquations::of_pixel(obs, p, pt, &set.bases, ctx.lights);
        let (mut pa, mut pb) = (ne.a, ne.b);
        weight_prior::fold(obs, p, n, &mut pa, &mut pb);
        let ps = solve_weights(n, &pa, &pb, ne.ii * self.ridge_unit, w0, w_out);
        *st = ps.status();
        acc.held_pixels += usize::from(st.is_held());
        acc.regularised_pixels += usize::from(st.is_regularised());
        let w = &*w_out;
        acc.cost += ne.cost(w);
        acc.penalty += ps.penalty(w) + weight_prior::cost(obs, p, w);
        let kt = ctx.k;
        if kt == 0 {
            return;
        }
        let geom = PixelGeometry {
            point: *pt,
            ray: Vector3::zeros(),
            d_n: [Vector3::zeros(); 5],
            stencil: px.stencil,
        };
        let mut blocks = [BasisBlock::default(); MAX_BASES];
        let mut gram = Gram::new(kt, ctx.params.len() + 7, n);
        let mut g = Columns::new();
        for k in obs.range(p) {
            let f = obs.frame_of[k] as usize;
            let light = &ctx.lights[f];
            let i = observed(obs, k);
            let oj = observation_jacobian(&geom, light, &set.bases, w, &i, &mut blocks[..n]);
            let eta_col = ctx.eta_col[obs.frames[f].height];
            g.set_globals(0, ctx.params, &blocks[..n], &oj, eta_col);
            gram.add(&g, &blocks[..n], &oj.residual, obs.weight_of(k));
        }
        let Gram { gtr, gtg, mtg, .. } = gram;
        // JᵀJ = GᵀG − Cᵀ A⁺ C with C = MᵀG (n x K).
        let mut ac = [[0.0; MAX_BASES]; MAX_K];
        let mut cc = [[0.0; MAX_BASES]; MAX_K];
        for x in 0..kt {
            for m in 0..n {
                cc[x][m] = mtg[m * kt + x];
            }
            ps.apply(&cc[x][..n], &mut ac[x][..n]);
        }
        for x in 0..kt {
            acc.jtr[x] += gtr[x];
            for y in x..kt {
                let dot: f64 = (0..n).map(|m| cc[x][m] * ac[y][m]).sum();
                let v = gtg[x * kt + y] - dot;
                acc.jtj[x * kt + y] += v;
                if y != x {
                    acc.jtj[y * kt + x] += v;
                }
            }
        }
    }

    /// `E` with the weights `w` fixed (the slow reference of the tests).
    pub fn cost_fixed(&self, set: &BasisSet, calib: &Calibration, w: &[f64]) -> f64 {
        let n = set.len();
        let lights = self.lights(calib);
        let obs = self.obs;
        (0..obs.pixel_count())
            .map(|p| {
                let pt = &obs.pixels[p].point;
                obs.range(p)
                    .map(|k| {
                        let light = &lights[obs.frame_of[k] as usize];
                        let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
                        let e = light.irradiance_at(&pt.x);
                        let pred: Vector3<f64> = (0..n)
                            .map(|m| basis_value(&set.bases[m], e, &s) * w[p * n + m])
                            .sum();
                        obs.weight_of(k) * (pred - observed(obs, k)).norm_squared()
                    })
                    .sum::<f64>()
            })
            .sum()
    }

    /// Per pixel and basis the column energy under `calib` (for the colour gauge).
    pub fn basis_energy(&self, set: &BasisSet, calib: &Calibration) -> Vec<f64> {
        let obs = self.obs;
        basis_energy(obs, set, &self.lights(calib), |p| Some(obs.pixels[p].point))
    }
}

/// What every pixel of a pass shares.
struct Ctx<'c> {
    set: &'c BasisSet,
    params: &'c [Param],
    lights: &'c [Light],
    /// Column of each height's `eta` in the reduced system (None: held).
    eta_col: [Option<usize>; HEIGHTS],
    /// Reduced parameters when the pass computes the Jacobian, else 0.
    k: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};
    use nalgebra::DMatrix;

    /// `Jᵀr` at eq 7's weights is half the gradient of E at those weights held fixed (every
    /// column of `G`: θ, q, t, eta), and the pass's cost is E there.
    #[test]
    fn reduced_gradient_matches_central_differences() {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let obs = &s.observations;
        let calib0 = Calibration::IDENTITY;
        let problem = CalibrationProblem::new(obs, &calib0).expect("problem");
        let mut set = s.truth.clone();
        set.bases[3].rho = -38.0;
        // Away from the truth in every global.
        let mut calib = calib0;
        calib.q = [1.002, 0.004, -0.003, 0.006];
        calib.t = [3.0, -2.0, 4.0];
        for &h in problem.block.free_heights() {
            calib.eta[h] = 1.0 + 0.03 * h as f64;
        }
        let np = obs.pixel_count();
        let n = set.len();
        let x = problem.block.pack(&set, &calib);
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        let pass = problem.pass(&set, &calib, true, &vec![0.0; np * n], &mut w, &mut st);
        let cost_at = |x: &[f64]| {
            let (cs, cc) = problem.block.unpack(&set, &calib, x);
            problem.cost_fixed(&cs, &cc, &w)
        };
        assert!((pass.cost - cost_at(&x)).abs() < 1e-9 * pass.cost);
        let k = x.len();
        assert_eq!(k, set.parameter_count() + problem.block.count());
        assert_eq!(problem.block.free_heights().len(), 2, "eta columns tested");
        assert_eq!(pass.jtr.len(), k);
        for j in 0..k {
            let h = 1e-6 * x[j].abs().max(1.0);
            let mut plus = x.clone();
            plus[j] += h;
            let mut minus = x.clone();
            minus[j] -= h;
            let fd = (cost_at(&plus) - cost_at(&minus)) / (2.0 * h);
            let got = 2.0 * pass.jtr[j];
            assert!(
                (got - fd).abs() < 1e-4 * fd.abs() + 1e-7 * pass.cost,
                "dE/dx[{j}]: {got} vs {fd}"
            );
        }
        // JᵀJ is symmetric positive semi-definite.
        let m = DMatrix::from_fn(k, k, |r, c| pass.jtj[r * k + c]);
        assert!((&m - m.transpose()).amax() < 1e-9 * m.amax());
        let eig = nalgebra::SymmetricEigen::new(m.clone());
        assert!(eig.eigenvalues.iter().all(|&l| l > -1e-9 * m.amax()));
    }
}
