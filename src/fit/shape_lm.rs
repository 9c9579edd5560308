//! The fast solver of the shape-free joint problem ([`super::shape`]): variable projection
//! (weights by eq 7 inside every evaluation, i.e. the per-pixel weight blocks eliminated by
//! their exact Schur complement, Kaufman's form) and Levenberg-Marquardt on `(lambda, θ, q, t,
//! eta)`, whose damped step `(H + mu D) delta = -g` is solved by preconditioned conjugate
//! gradients on the sparse node system. Nothing dense beyond `K x K`: `H_λλ` has at most 13
//! entries per row, `H_λg` is `nodes x K`.
//!
//! Preconditioner: block Jacobi — each node's diagonal, and the dense global block factorised
//! once per damping. The step is inexact (truncated Newton): CG stops at a relative residual of
//! [`PCG_TOLERANCE`] or after [`PCG_MAX_ITERATIONS`]; LM's accept/reject test keeps that safe.

// Index loops mirror the formulas.
#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::joint::MAX_REJECTIONS;
use super::linear::SolveStatus;
use super::problem::BasisSet;
use super::shape::{NodeSystem, ShapePass, ShapeProblem, Weights};
use super::solver::{check_start, gauge, Observer, Options, Recorder, Summary, Termination};
use super::FitError;
use crate::geometry::Calibration;

/// CG stops when `|r| <= PCG_TOLERANCE |b|`.
pub const PCG_TOLERANCE: f64 = 1e-3;
/// CG iterations per LM step at most.
pub const PCG_MAX_ITERATIONS: usize = 400;

/// Rows per parallel task of the matrix-vector product.
const ROWS: usize = 1024;

/// The shape LM stops when an iteration lowers the cost by less than this fraction (or the
/// options' tolerance, if larger): every iteration is a Jacobian pass (~1.2 s at paper size),
/// and below it the tail only creeps (paper vase: RMS 1.99543 vs 1.99538 at 1e-7, worst light
/// 0.684 vs 0.683 mm, solve 22.6 vs 29.8 s).
pub const STALL_TOLERANCE: f64 = 1e-6;

/// The shape-free joint estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeSolution {
    /// Final bases (colour gauge of [`super::solver::gauge`]).
    pub set: BasisSet,
    /// Weights, `P x N`.
    pub weights: Vec<f64>,
    /// Final eq 7 status per pixel.
    pub status: Vec<SolveStatus>,
    /// The fitted calibration.
    pub calibration: Calibration,
    /// The fitted distance of every node (see [`ShapeProblem::node_pixels`]).
    pub lambda: Vec<f64>,
    /// CG iterations over all LM steps.
    pub cg_iterations: usize,
}

/// `y = (H + diag(damp)) x` over `[λ, globals]`.
fn apply(sys: &NodeSystem, pattern: (&[u32], &[u32]), damp: &[f64], x: &[f64], y: &mut [f64]) {
    let (nn, k) = (sys.nodes, sys.k);
    let (offsets, cols) = pattern;
    let (xl, xg) = x.split_at(nn);
    let (yl, yg) = y.split_at_mut(nn);
    yl.par_chunks_mut(ROWS).enumerate().for_each(|(c, out)| {
        for (i, yv) in out.iter_mut().enumerate() {
            let a = c * ROWS + i;
            let mut s = damp[a] * xl[a];
            for pos in offsets[a] as usize..offsets[a + 1] as usize {
                s += sys.vals[pos] * xl[cols[pos] as usize];
            }
            let hl = &sys.hlg[a * k..(a + 1) * k];
            for j in 0..k {
                s += hl[j] * xg[j];
            }
            *yv = s;
        }
    });
    let part = (0..nn.div_ceil(ROWS))
        .into_par_iter()
        .map(|c| {
            let mut acc = vec![0.0; k];
            for a in c * ROWS..((c + 1) * ROWS).min(nn) {
                let hl = &sys.hlg[a * k..(a + 1) * k];
                for j in 0..k {
                    acc[j] += hl[j] * xl[a];
                }
            }
            acc
        })
        .reduce(
            || vec![0.0; k],
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    *x += y;
                }
                a
            },
        );
    for i in 0..k {
        let mut s = part[i] + damp[nn + i] * xg[i];
        for j in 0..k {
            s += sys.hgg[i * k + j] * xg[j];
        }
        yg[i] = s;
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The preconditioner of `H + diag(damp)`: the "arrow" matrix `[[D, B], [Bᵀ, C]]` with `D` the
/// damped diagonal of `H_λλ`, `B = H_λg`, `C` the damped `H_gg`, inverted exactly through its
/// Schur complement `S = C − Bᵀ D⁻¹ B` (`K x K`). Plain block Jacobi (`B` dropped) misses the
/// coupling of every distance to the lights, and CG then crawls along the weak mode of the
/// problem (the lights' distance from the object against a compensating shape). Falls back to
/// block Jacobi if `S` is not positive definite.
struct Preconditioner {
    inv_diag: Vec<f64>,
    /// Cholesky of `S` (arrow) or of `C` (block Jacobi fallback).
    global: Option<nalgebra::Cholesky<f64, nalgebra::Dyn>>,
    arrow: bool,
    k: usize,
    hlg: Vec<f64>,
}

impl Preconditioner {
    fn new(sys: &NodeSystem, damp: &[f64]) -> Preconditioner {
        let (nn, k) = (sys.nodes, sys.k);
        let inv_diag: Vec<f64> = (0..nn)
            .map(|a| {
                let d = sys.vals[sys.diag_pos[a] as usize] + damp[a];
                if d > 0.0 {
                    1.0 / d
                } else {
                    0.0
                }
            })
            .collect();
        let c = DMatrix::from_fn(k, k, |r, c| {
            sys.hgg[r * k + c] + if r == c { damp[nn + r] } else { 0.0 }
        });
        let mut btdb = DMatrix::zeros(k, k);
        for a in 0..nn {
            let b = &sys.hlg[a * k..(a + 1) * k];
            for i in 0..k {
                let bi = b[i] * inv_diag[a];
                for j in 0..k {
                    btdb[(i, j)] += bi * b[j];
                }
            }
        }
        let (global, arrow) = match (&c - btdb).cholesky() {
            Some(s) => (Some(s), true),
            None => (c.cholesky(), false),
        };
        Preconditioner {
            inv_diag,
            global,
            arrow,
            k,
            hlg: sys.hlg.clone(),
        }
    }

    fn apply(&self, r: &[f64], z: &mut [f64]) {
        let (nn, k) = (self.inv_diag.len(), self.k);
        let mut s = DVector::from_column_slice(&r[nn..]);
        if self.arrow {
            // y = S⁻¹ (s − Bᵀ D⁻¹ r), x = D⁻¹ (r − B y).
            for a in 0..nn {
                let f = r[a] * self.inv_diag[a];
                for j in 0..k {
                    s[j] -= self.hlg[a * k + j] * f;
                }
            }
        }
        let y = match &self.global {
            Some(c) => c.solve(&s),
            None => s,
        };
        for a in 0..nn {
            let mut v = r[a];
            if self.arrow {
                for j in 0..k {
                    v -= self.hlg[a * k + j] * y[j];
                }
            }
            z[a] = v * self.inv_diag[a];
        }
        z[nn..].copy_from_slice(y.as_slice());
    }
}

/// Solve `(H + diag(damp)) x = b` by preconditioned CG from 0; returns `(x, iterations)`.
pub fn pcg(
    sys: &NodeSystem,
    pattern: (&[u32], &[u32]),
    damp: &[f64],
    b: &[f64],
) -> (Vec<f64>, usize) {
    let dim = b.len();
    let pre = Preconditioner::new(sys, damp);
    let mut x = vec![0.0; dim];
    let mut r = b.to_vec();
    let mut z = vec![0.0; dim];
    pre.apply(&r, &mut z);
    let mut d = z.clone();
    let mut q = vec![0.0; dim];
    let mut rz = dot(&r, &z);
    let stop = PCG_TOLERANCE * dot(b, b).sqrt();
    let mut it = 0;
    while it < PCG_MAX_ITERATIONS && dot(&r, &r).sqrt() > stop {
        apply(sys, pattern, damp, &d, &mut q);
        let dq = dot(&d, &q);
        if dq.is_nan() || dq <= 0.0 {
            break;
        }
        let alpha = rz / dq;
        for i in 0..dim {
            x[i] += alpha * d[i];
            r[i] -= alpha * q[i];
        }
        pre.apply(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..dim {
            d[i] = z[i] + beta * d[i];
        }
        it += 1;
    }
    (x, it)
}

/// The range map as a measurement: `weight * (lambda - anchor)^2` per node is added to E
/// (`weight = (sigma_image / sigma_range)^2`, so it is in the images' units). It ties the
/// shape's weakest directions (see [`super::shape`]'s gauge notes) to the range finder.
#[derive(Debug, Clone, PartialEq)]
pub struct RangePrior {
    /// The range map's distance at every node.
    pub anchor: Vec<f64>,
    /// Weight per node.
    pub weight: f64,
}

impl RangePrior {
    /// The prior's term of E.
    pub fn cost(&self, lambda: &[f64]) -> f64 {
        self.weight
            * lambda
                .iter()
                .zip(&self.anchor)
                .map(|(l, a)| (l - a) * (l - a))
                .sum::<f64>()
    }
}

/// The state of the iteration: what a step changes.
#[derive(Clone)]
struct State {
    set: BasisSet,
    calib: Calibration,
    lambda: Vec<f64>,
}

/// Solve the shape-free joint problem from `initial` bases, calibration `calib0` and node
/// distances `lambda0` (their mean fixes the scale gauge); `weights0` is the prior of held
/// weights (zeros if `None`).
#[allow(clippy::too_many_arguments)]
pub fn solve_shape(
    problem: &ShapeProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    lambda0: &[f64],
    weights0: Option<&[f64]>,
    range_prior: Option<&RangePrior>,
    options: &Options,
    observer: &mut dyn Observer,
    cancel: &AtomicBool,
) -> Result<(ShapeSolution, Summary), FitError> {
    let obs = problem.obs();
    check_start(options, initial, calib0, obs.len())?;
    if lambda0.len() != problem.nodes() || lambda0.iter().any(|l| !(l.is_finite() && *l > 0.0)) {
        return Err(FitError::Data(
            "initial distances: one finite positive value per node".into(),
        ));
    }
    let mut rec = Recorder::new(obs.residuals(), observer);
    let np = obs.pixel_count();
    let n = initial.len();
    let t = initial.parameter_count();
    let k = problem.globals(initial);
    if k > super::joint::MAX_K {
        return Err(FitError::Options {
            field: "bases".into(),
            why: "too many global parameters".into(),
        });
    }
    let nn = problem.nodes();
    let rhos = initial.rho_indices();
    let eta_range = t + 7..k;
    let mean0 = lambda0.iter().sum::<f64>() / nn as f64;
    let jac = Weights::Projected { jacobian: true };
    let stride = ShapeProblem::stride(jac, n, k);
    let mut blocks = vec![0.0; np * stride];

    let mut state = State {
        set: initial.clone(),
        calib: *calib0,
        lambda: lambda0.to_vec(),
    };
    let prior = weights0.map_or_else(|| vec![0.0; np * n], <[f64]>::to_vec);
    let mut weights = vec![0.0; np * n];
    let mut scratch = vec![0.0; np * n];
    let mut status = vec![SolveStatus::default(); np];
    let mut scratch_status = status.clone();
    let mut passes = 1;
    let mut iterations = 0;
    let mut cg_total = 0;
    let mut mu = options.initial_damping;
    let eval = |st: &State,
                mode: Weights,
                w_in: &[f64],
                w_out: &mut [f64],
                status: &mut [SolveStatus],
                blocks: &mut [f64]|
     -> ShapePass {
        problem.pass(
            &st.set, &st.calib, &st.lambda, mode, w_in, w_out, status, blocks,
        )
    };
    let mut last = eval(&state, jac, &prior, &mut weights, &mut status, &mut blocks);
    let prior_cost = |lambda: &[f64]| range_prior.map_or(0.0, |p| p.cost(lambda));
    // LM minimises data + prior; the records and the summary report the data's RMS.
    let mut data_cost = last.cost;
    last.cost += prior_cost(&state.lambda);
    rec.record(0, data_cost);
    let termination = 'outer: {
        if !last.cost.is_finite() || last.invalid > 0 {
            break 'outer Termination::NumericalFailure;
        }
        while iterations < options.max_iterations {
            if cancel.load(Ordering::Relaxed) {
                break 'outer Termination::Cancelled;
            }
            let mut sys = problem.assemble(k, &last, &blocks);
            if let Some(p) = range_prior {
                for a in 0..nn {
                    sys.vals[sys.diag_pos[a] as usize] += p.weight;
                    sys.g[a] += p.weight * (state.lambda[a] - p.anchor[a]);
                }
            }
            let diag: Vec<f64> = (0..nn)
                .map(|a| sys.vals[sys.diag_pos[a] as usize])
                .chain((0..k).map(|j| sys.hgg[j * k + j]))
                .collect();
            let max_l = diag[..nn].iter().copied().fold(0.0f64, f64::max);
            let max_g = diag[nn..].iter().copied().fold(0.0f64, f64::max);
            let floor: Vec<f64> = diag
                .iter()
                .enumerate()
                .map(|(j, &d)| d.max(1e-9 * if j < nn { max_l } else { max_g }).max(1e-300))
                .collect();
            let b: Vec<f64> = sys.g.iter().map(|v| -v).collect();
            let xg = problem.joint.pack(&state.set, &state.calib);
            let mut step = None;
            for _ in 0..MAX_REJECTIONS {
                let damp: Vec<f64> = floor.iter().map(|d| mu * d).collect();
                let (delta, cg) = pcg(&sys, problem.pattern(), &damp, &b);
                cg_total += cg;
                let lambda: Vec<f64> = state
                    .lambda
                    .iter()
                    .zip(&delta[..nn])
                    .map(|(l, d)| l + d)
                    .collect();
                let cand: Vec<f64> = xg.iter().zip(&delta[nn..]).map(|(a, d)| a + d).collect();
                let q2: f64 = cand[t..t + 4].iter().map(|v| v * v).sum();
                let valid = cand.iter().chain(&lambda).all(|v| v.is_finite())
                    && lambda.iter().all(|&l| l > 0.0)
                    && rhos.iter().all(|&j| cand[j] < 0.0)
                    && eta_range.clone().all(|j| cand[j] > 0.0)
                    && q2 > 1e-6;
                if valid {
                    let (set, calib) = problem.joint.unpack(&state.set, &state.calib, &cand);
                    let trial = State { set, calib, lambda };
                    passes += 1;
                    let r = eval(
                        &trial,
                        Weights::Projected { jacobian: false },
                        &weights,
                        &mut scratch,
                        &mut scratch_status,
                        &mut [],
                    );
                    tracing::debug!(mu, cg, cost = r.cost, invalid = r.invalid, "shape LM trial");
                    let total = r.cost + prior_cost(&trial.lambda);
                    if r.invalid == 0 && total.is_finite() && total < last.cost {
                        let rel = (last.cost - total) / last.cost.max(f64::MIN_POSITIVE);
                        state = trial;
                        problem.fix_scale(mean0, &mut state.lambda, &mut state.calib);
                        std::mem::swap(&mut weights, &mut scratch);
                        last.cost = total;
                        data_cost = r.cost;
                        mu = (mu / 3.0).max(1e-12);
                        step = Some(rel);
                        break;
                    }
                }
                mu *= 8.0;
            }
            iterations += 1;
            rec.record(iterations, data_cost);
            match step {
                Some(rel) if rel >= options.function_tolerance.max(STALL_TOLERANCE) => {
                    passes += 1;
                    last = eval(
                        &state,
                        jac,
                        &weights,
                        &mut scratch,
                        &mut scratch_status,
                        &mut blocks,
                    );
                    std::mem::swap(&mut weights, &mut scratch);
                    std::mem::swap(&mut status, &mut scratch_status);
                    if !last.cost.is_finite() {
                        break 'outer Termination::NumericalFailure;
                    }
                    last.cost += prior_cost(&state.lambda);
                }
                _ => break 'outer Termination::Converged,
            }
        }
        Termination::NoConvergence
    };
    // The final weights and statuses at the final state.
    let fin = eval(
        &state,
        Weights::Projected { jacobian: false },
        &weights,
        &mut scratch,
        &mut scratch_status,
        &mut [],
    );
    passes += 1;
    std::mem::swap(&mut weights, &mut scratch);
    std::mem::swap(&mut status, &mut scratch_status);
    let energy = problem.basis_energy(&state.set, &state.calib, &state.lambda);
    let mut set = state.set;
    gauge(&mut set, &mut weights, &energy);
    let (rms_initial, rms) = (rec.rms_initial(), rec.rms(fin.cost));
    let (history, wall_seconds) = rec.finish();
    let summary = Summary {
        solver: options.solver,
        termination,
        iterations,
        passes,
        rms_initial,
        rms,
        cost: fin.cost,
        history,
        wall_seconds,
        parameters: k + n * np + nn,
        residuals: obs.residuals(),
        held_pixels: fin.held_pixels,
        regularised_pixels: fin.regularised_pixels,
    };
    Ok((
        ShapeSolution {
            set,
            weights,
            status,
            calibration: state.calib,
            lambda: state.lambda,
            cg_iterations: cg_total,
        },
        summary,
    ))
}
