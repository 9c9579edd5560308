//! The joint fit of reflectance and rig calibration (eq 3 with eq 17 and 18; shape fixed):
//! variable projection again — the per-pixel weights are eliminated exactly by eq 7 inside every
//! evaluation — and Levenberg-Marquardt on θ plus the calibration globals `q` (4), `t` (3) and
//! the free `eta_h`. The reduced system is small and dense (`T + 7 + heights`, ~10-17).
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
//! # Gauge (what the data cannot tell apart, and how it is fixed)
//! - `eta_h` of a height with no frame: no residual depends on it. Held at its value.
//! - One global intensity scale: `(c eta_h for all h, w / c)` gives identical images, because
//!   every basis (diffuse colours fixed at unit RGB, specular colours free) is multiplied by its
//!   pixel's weights. Fixed by holding `eta` of the [`reference_height`] (the height with most
//!   frames, lowest index on ties) at its value in force. Only ratios `eta_h / eta_ref` are
//!   measured; the truth comparison rescales accordingly.
//! - A basis colour against its weights (`c s_m`, `w_m / c`): as in the reflectance fit, left to
//!   LM's damping during the solve and fixed after it by [`super::solver::gauge`].
//! - With the shape fixed, the light scale `|q|²` is measured (weakly: through the parallax of
//!   the light directions across the object); once distances along the rays are free as well,
//!   scaling the scene about the camera centre (`lambda c`, `Q -> c Q`, `t -> c t + (1 − c) v`)
//!   is a further gauge that a shape fit must tie.

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::{DMatrix, DVector, Vector3};
use rayon::prelude::*;

use super::linear::{solve_weights, SolveStatus, MAX_BASES};
use super::observations::Observations;
use super::pixel::{basis_energy, observed, unit, NormalEquations};
use super::problem::{BasisSet, Param, PassResult};
use super::solver::{check_start, gauge, Observer, Options, Recorder, Summary, Termination};
use super::FitError;
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;
use crate::model::{basis_value, observation_jacobian, shading, BasisBlock, Light, PixelGeometry};

/// Largest number of reduced parameters (θ and globals).
pub(crate) const MAX_K: usize = 48;

/// Pixels per parallel task.
const CHUNK: usize = 64;

/// Failed LM tries (damping times 8 each) before a step is given up as converged.
pub(crate) const MAX_REJECTIONS: usize = 12;

/// The height with most frames (lowest index on ties): its `eta` is held (the intensity gauge).
pub fn reference_height(obs: &Observations) -> Option<usize> {
    let mut count = [0usize; HEIGHTS];
    for f in &obs.frames {
        if f.height < HEIGHTS {
            count[f.height] += 1;
        }
    }
    (0..HEIGHTS)
        .filter(|&h| count[h] > 0)
        .max_by_key(|&h| (count[h], std::cmp::Reverse(h)))
}

/// The joint problem: observations, the commanded rig-frame light of each frame, and which
/// heights' `eta` are free.
pub struct JointProblem<'a> {
    /// The observations (geometry fixed).
    pub obs: &'a Observations,
    /// Commanded light of each frame in the rig frame (before eq 17).
    rig: Vec<Vector3<f64>>,
    /// Heights whose `eta` is free: those with frames, minus the reference.
    free_heights: Vec<usize>,
    /// The held reference height.
    reference: usize,
}

impl<'a> JointProblem<'a> {
    /// The problem over `obs`, whose frame lights were computed with `in_force` (the commanded
    /// rig positions are recovered as `Q⁻¹ (l − t)`).
    pub fn new(obs: &'a Observations, in_force: &Calibration) -> Result<Self, FitError> {
        in_force.validate().map_err(|why| FitError::Options {
            field: "calibration".into(),
            why,
        })?;
        let qi = in_force
            .scale_rotation()
            .try_inverse()
            .ok_or_else(|| FitError::Data("calibration.q is singular".into()))?;
        let t = Vector3::from(in_force.t);
        let rig = obs
            .frames
            .iter()
            .map(|f| qi * (f.light.position - t))
            .collect();
        if obs.frames.iter().any(|f| f.height >= HEIGHTS) {
            return Err(FitError::Data(
                "a frame's height is not a lamp height".into(),
            ));
        }
        let reference = reference_height(obs).ok_or_else(|| FitError::Data("no frame".into()))?;
        let mut used = [false; HEIGHTS];
        for f in &obs.frames {
            used[f.height] = true;
        }
        let free_heights = (0..HEIGHTS)
            .filter(|&h| used[h] && h != reference)
            .collect();
        Ok(JointProblem {
            obs,
            rig,
            free_heights,
            reference,
        })
    }

    /// The held height (intensity gauge).
    pub fn reference(&self) -> usize {
        self.reference
    }

    /// Heights whose `eta` is estimated.
    pub fn free_heights(&self) -> &[usize] {
        &self.free_heights
    }

    /// Number of calibration globals: `q` (4), `t` (3), free `eta`s.
    pub fn globals_count(&self) -> usize {
        7 + self.free_heights.len()
    }

    /// Every frame's light under `calib` (eq 17, 18).
    pub fn lights(&self, calib: &Calibration) -> Vec<Light> {
        self.obs
            .frames
            .iter()
            .zip(&self.rig)
            .map(|(f, &l)| Light {
                position: calib.apply(l),
                d_position_dq: calib.apply_jacobian_q(l),
                eta: calib.eta[f.height],
            })
            .collect()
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

    /// The observations still usable ([`crate::model::usable`]) under `calib`'s lights, and
    /// how many were dropped. The selection was made with the commanded lights; where the
    /// fitted ones put an observation past the terminator or at a grazing view, its sample
    /// was clamped by the renderer (or the camera) and would bias the smooth model.
    /// Observations are only dropped, never added (their samples were not kept).
    pub fn reselect(&self, calib: &Calibration) -> (Observations, usize) {
        let lights = self.lights(calib);
        let obs = self.obs;
        let (mut out, _) = obs.filtered(
            |_| true,
            |p, k| {
                let pt = &obs.pixels[p].point;
                let light = &lights[obs.frame_of[k] as usize];
                shading(&pt.n, &pt.x, &pt.camera, &light.position).usable()
            },
            false,
        );
        let dropped = obs.len() - out.len();
        out.counts.observations = out.len();
        out.counts.unusable_observations += dropped;
        (out, dropped)
    }

    /// `(θ, q, t, free eta)` as one vector.
    pub(crate) fn pack(&self, set: &BasisSet, calib: &Calibration) -> Vec<f64> {
        let mut x = set.theta();
        x.extend_from_slice(&calib.q);
        x.extend_from_slice(&calib.t);
        x.extend(self.free_heights.iter().map(|&h| calib.eta[h]));
        x
    }

    /// The inverse of [`JointProblem::pack`] (`x` may be longer: only its first entries are read).
    pub(crate) fn unpack(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        x: &[f64],
    ) -> (BasisSet, Calibration) {
        let t = set.parameter_count();
        let mut c = *calib;
        c.q.copy_from_slice(&x[t..t + 4]);
        c.t.copy_from_slice(&x[t + 4..t + 7]);
        for (j, &h) in self.free_heights.iter().enumerate() {
            c.eta[h] = x[t + 7 + j];
        }
        (set.with_theta(&x[..t]), c)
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
        let k_total = params.len() + self.globals_count();
        assert!(k_total <= MAX_K && n <= MAX_BASES);
        let mut eta_col = [None; HEIGHTS];
        for (j, &h) in self.free_heights.iter().enumerate() {
            eta_col[h] = Some(params.len() + 7 + j);
        }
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
        let empty = || PassResult {
            cost: 0.0,
            jtj: vec![0.0; kk * kk],
            jtr: vec![0.0; kk],
            held_pixels: 0,
            regularised_pixels: 0,
        };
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
        let ps = solve_weights(n, &ne.a, &ne.b, w0, w_out);
        *st = ps.status();
        acc.held_pixels += usize::from(st.is_held());
        acc.regularised_pixels += usize::from(st.is_regularised());
        let w = &*w_out;
        acc.cost += ne.cost(w);
        let kt = ctx.k;
        if kt == 0 {
            return;
        }
        let t = ctx.params.len();
        let geom = PixelGeometry {
            point: *pt,
            ray: Vector3::zeros(),
            d_n: [Vector3::zeros(); 5],
            stencil: px.stencil,
        };
        let mut blocks = [BasisBlock::default(); MAX_BASES];
        let mut gtg = [0.0; MAX_K * MAX_K];
        let mut mtg = [0.0; MAX_BASES * MAX_K];
        let mut gtr = [0.0; MAX_K];
        for k in obs.range(p) {
            let f = obs.frame_of[k] as usize;
            let light = &ctx.lights[f];
            let i = observed(obs, k);
            let oj = observation_jacobian(&geom, light, &set.bases, w, &i, &mut blocks[..n]);
            let mut g = [Vector3::zeros(); MAX_K];
            for (j, prm) in ctx.params.iter().enumerate() {
                g[j] = match *prm {
                    Param::Diffuse(m, c) => unit(c, blocks[m].d_diffuse),
                    Param::Specular(m, c) => unit(c, blocks[m].d_specular),
                    Param::Rho(m) => blocks[m].d_rho,
                };
            }
            for j in 0..4 {
                g[t + j] = oj.d_q.column(j).into_owned();
            }
            for j in 0..3 {
                g[t + 4 + j] = oj.d_t.column(j).into_owned();
            }
            if let Some(c) = ctx.eta_col[obs.frames[f].height] {
                g[c] = oj.d_eta;
            }
            let r = oj.residual;
            for x in 0..kt {
                gtr[x] += g[x].dot(&r);
                for y in x..kt {
                    gtg[x * kt + y] += g[x].dot(&g[y]);
                }
                for m in 0..n {
                    mtg[m * kt + x] += blocks[m].d_weight.dot(&g[x]);
                }
            }
        }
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
                        let pred: Vector3<f64> = (0..n)
                            .map(|m| basis_value(&set.bases[m], light.eta, &s) * w[p * n + m])
                            .sum();
                        (pred - observed(obs, k)).norm_squared()
                    })
                    .sum::<f64>()
            })
            .sum()
    }

    /// Per pixel and basis the column energy under `calib` (for the colour gauge).
    fn basis_energy(&self, set: &BasisSet, calib: &Calibration) -> Vec<f64> {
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

/// The joint estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSolution {
    /// Final bases (colour gauge of [`super::solver::gauge`]).
    pub set: BasisSet,
    /// Weights, `P x N`.
    pub weights: Vec<f64>,
    /// Final eq 7 status per pixel.
    pub status: Vec<SolveStatus>,
    /// The fitted calibration (`eta` of the reference height and of unused heights as given).
    pub calibration: Calibration,
}

/// Solve the joint fit from `initial` bases and the calibration `calib0` (in force).
pub fn solve_joint(
    problem: &JointProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    options: &Options,
    observer: &mut dyn Observer,
    cancel: &AtomicBool,
) -> Result<(JointSolution, Summary), FitError> {
    let obs = problem.obs;
    check_start(options, initial, calib0, obs.len())?;
    if initial.parameter_count() + problem.globals_count() > MAX_K {
        return Err(FitError::Options {
            field: "bases".into(),
            why: format!("more than {MAX_K} reduced parameters"),
        });
    }
    let mut rec = Recorder::new(obs.residuals(), observer);
    let np = obs.pixel_count();
    let n = initial.len();
    let t = initial.parameter_count();
    let k = t + problem.globals_count();
    let rhos = initial.rho_indices();
    let eta_range = t + 7..k;

    let mut set = initial.clone();
    let mut calib = *calib0;
    let mut weights = vec![0.0; np * n];
    let mut scratch = vec![0.0; np * n];
    let mut status = vec![SolveStatus::default(); np];
    let mut scratch_status = status.clone();
    let mut passes = 1;
    let mut iterations = 0;
    let mut mu = options.initial_damping;
    let mut last = problem.pass(
        &set,
        &calib,
        true,
        &vec![0.0; np * n],
        &mut weights,
        &mut status,
    );
    rec.record(0, last.cost);
    let termination = 'outer: {
        if !last.cost.is_finite() {
            break 'outer Termination::NumericalFailure;
        }
        while iterations < options.max_iterations {
            if cancel.load(Ordering::Relaxed) {
                break 'outer Termination::Cancelled;
            }
            let x = problem.pack(&set, &calib);
            let max_diag = (0..k).map(|j| last.jtj[j * k + j]).fold(0.0f64, f64::max);
            let mut step = None;
            for _ in 0..MAX_REJECTIONS {
                let mut h = DMatrix::from_fn(k, k, |r, c| last.jtj[r * k + c]);
                for j in 0..k {
                    let d = last.jtj[j * k + j].max(1e-12 * max_diag).max(1e-300);
                    h[(j, j)] += mu * d;
                }
                let g = DVector::from_fn(k, |j, _| -last.jtr[j]);
                let Some(delta) = h.cholesky().map(|c| c.solve(&g)) else {
                    mu *= 10.0;
                    continue;
                };
                let cand: Vec<f64> = x.iter().zip(delta.iter()).map(|(a, d)| a + d).collect();
                let q2: f64 = cand[t..t + 4].iter().map(|v| v * v).sum();
                let valid = cand.iter().all(|v| v.is_finite())
                    && rhos.iter().all(|&j| cand[j] < 0.0)
                    && eta_range.clone().all(|j| cand[j] > 0.0)
                    && q2 > 1e-6;
                if valid {
                    let (cset, ccal) = problem.unpack(&set, &calib, &cand);
                    passes += 1;
                    let r = problem.pass(
                        &cset,
                        &ccal,
                        false,
                        &weights,
                        &mut scratch,
                        &mut scratch_status,
                    );
                    if r.cost.is_finite() && r.cost < last.cost {
                        let rel = (last.cost - r.cost) / last.cost.max(f64::MIN_POSITIVE);
                        set = cset;
                        calib = ccal;
                        std::mem::swap(&mut weights, &mut scratch);
                        std::mem::swap(&mut status, &mut scratch_status);
                        last.cost = r.cost;
                        mu = (mu / 3.0).max(1e-12);
                        step = Some(rel);
                        break;
                    }
                }
                mu *= 8.0;
            }
            iterations += 1;
            rec.record(iterations, last.cost);
            match step {
                Some(rel) if rel >= options.function_tolerance => {
                    passes += 1;
                    last = problem.pass(
                        &set,
                        &calib,
                        true,
                        &weights,
                        &mut scratch,
                        &mut scratch_status,
                    );
                    std::mem::swap(&mut weights, &mut scratch);
                    std::mem::swap(&mut status, &mut scratch_status);
                    if !last.cost.is_finite() {
                        break 'outer Termination::NumericalFailure;
                    }
                }
                _ => break 'outer Termination::Converged,
            }
        }
        Termination::NoConvergence
    };
    let energy = problem.basis_energy(&set, &calib);
    gauge(&mut set, &mut weights, &energy);
    let (rms_initial, rms) = (rec.rms_initial(), rec.rms(last.cost));
    let (history, wall_seconds) = rec.finish();
    let summary = Summary {
        solver: options.solver,
        termination,
        iterations,
        passes,
        rms_initial,
        rms,
        cost: last.cost,
        history,
        wall_seconds,
        parameters: k + n * np,
        residuals: obs.residuals(),
        held_pixels: status.iter().filter(|s| s.is_held()).count(),
        regularised_pixels: status.iter().filter(|s| s.is_regularised()).count(),
    };
    Ok((
        JointSolution {
            set,
            weights,
            status,
            calibration: calib,
        },
        summary,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};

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
        let problem = JointProblem::new(obs, &calib0).expect("problem");
        let mut set = s.truth.clone();
        set.bases[3].rho = -38.0;
        // Away from the truth in every global.
        let mut calib = calib0;
        calib.q = [1.002, 0.004, -0.003, 0.006];
        calib.t = [3.0, -2.0, 4.0];
        for &h in problem.free_heights() {
            calib.eta[h] = 1.0 + 0.03 * h as f64;
        }
        let np = obs.pixel_count();
        let n = set.len();
        let x = problem.pack(&set, &calib);
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        let pass = problem.pass(&set, &calib, true, &vec![0.0; np * n], &mut w, &mut st);
        let cost_at = |x: &[f64]| {
            let (cs, cc) = problem.unpack(&set, &calib, x);
            problem.cost_fixed(&cs, &cc, &w)
        };
        assert!((pass.cost - cost_at(&x)).abs() < 1e-9 * pass.cost);
        let k = x.len();
        assert_eq!(k, 4 + problem.globals_count());
        assert_eq!(problem.free_heights().len(), 2, "eta columns tested");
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

    /// Under the lights the selection was made with nothing is dropped; under moved lights
    /// exactly the observations that became unusable are, and the CSR stays consistent.
    #[test]
    fn reselect_drops_exactly_the_newly_unusable_observations() {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let obs = &s.observations;
        let problem = JointProblem::new(obs, &Calibration::IDENTITY).expect("problem");
        let (same, dropped) = problem.reselect(&Calibration::IDENTITY);
        assert_eq!((dropped, same.len()), (0, obs.len()));
        let moved = Calibration {
            t: [150.0, -80.0, -120.0],
            ..Calibration::IDENTITY
        };
        let lights = problem.lights(&moved);
        let expected = (0..obs.pixel_count())
            .flat_map(|p| obs.range(p).map(move |k| (p, k)))
            .filter(|&(p, k)| {
                let pt = &obs.pixels[p].point;
                let l = &lights[obs.frame_of[k] as usize];
                !shading(&pt.n, &pt.x, &pt.camera, &l.position).usable()
            })
            .count();
        let (kept, dropped) = problem.reselect(&moved);
        assert!(dropped > 0);
        assert_eq!(dropped, expected);
        assert_eq!(kept.len() + dropped, obs.len());
        assert_eq!(kept.offsets.len(), obs.pixel_count() + 1);
        assert_eq!(kept.counts.observations, kept.len());
        assert_eq!(
            kept.counts.unusable_observations,
            obs.counts.unusable_observations + dropped
        );
    }
}
