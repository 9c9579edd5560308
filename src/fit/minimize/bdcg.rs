//! `bdcg`: the paper's solver of the shape problem (eq 16), the faithful baseline for
//! [`super::lm_pcg`]: nonlinear conjugate gradients over every parameter of eq 19 — weights,
//! distances, θ, calibration — preconditioned by the block diagonal of the Gauss-Newton
//! Hessian, with a line search.
//!
//! Blocks of `C`: per pixel `(w_p, lambda_p)` (`N + 1`: eq 7's `MᵀM`, the weights' coupling to
//! the pixel's own distance, and that distance's diagonal summed over every residual that
//! depends on it); a `1 x 1` block for a node that is no fitted pixel (a rim point); one dense
//! block for θ and the calibration globals. Direction `d_k = C_k⁻¹ g_k + b_k d_{k-1}` with
//! `b_k = g_kᵀ C_k⁻¹ g_k / g_{k-1}ᵀ C_{k-1}⁻¹ g_{k-1}` (restarted when not a descent direction);
//! step `p_{k+1} = p_k - a_k d_k` with `a_k` from a quadratic line search (at most
//! [`LINE_SEARCH_TRIES`] cost passes). The objective is the same as the LM solver's (range
//! prior included), so their RMS curves compare.

// Index loops mirror the formulas.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector};
use rayon::prelude::*;

use super::control::Control;
use super::lm_pcg::{check_shape_start, ShapeSolution};
use super::reflectance::Solution;
use super::summary::{Outcome, Recorder, Snapshot, Termination};
use crate::fit::linear::{SolveStatus, MAX_BASES};
use crate::fit::options::Options;
use crate::fit::problem::{BasisSet, RangePrior, ShapeProblem, Weights};
use crate::fit::FitError;
use crate::geometry::Calibration;

/// Cost passes per line search at most.
pub const LINE_SEARCH_TRIES: usize = 8;

/// Relative ridge on every block's diagonal (keeps `C` positive definite where a weight has no
/// signal).
const RIDGE: f64 = 1e-9;

fn snapshot_of(
    problem: &ShapeProblem<'_>,
    set: &BasisSet,
    calib: &Calibration,
    lambda: &[f64],
) -> Snapshot {
    Snapshot {
        set: Some(set.clone()),
        calibration: Some(*calib),
        distances: Some(
            problem
                .node_pixels()
                .iter()
                .copied()
                .zip(lambda.iter().copied())
                .collect(),
        ),
    }
}

/// Solve the shape problem by BDCG from the same start as [`super::lm_pcg::solve_shape`]
/// (weights from eq 7 there), as one stage of `rec`; stops at `options.max_iterations`, at a
/// relative decrease below `options.function_tolerance`, or when `control` says (its time
/// limit gives [`Termination::TimeLimit`]).
#[allow(clippy::too_many_arguments)]
pub fn solve_bdcg(
    problem: &ShapeProblem<'_>,
    initial: &BasisSet,
    calib0: &Calibration,
    lambda0: &[f64],
    range_prior: Option<&RangePrior>,
    options: &Options,
    rec: &mut Recorder<'_>,
    control: &Control,
) -> Result<(ShapeSolution, Outcome), FitError> {
    // The colour gauge, held during the solve (see `fit::gauge`).
    let initial = &initial.anchored();
    check_shape_start(problem, initial, calib0, lambda0, options)?;
    let obs = problem.obs();
    rec.begin_stage(obs.residuals());
    let snapshot = |s: &BasisSet, c: &Calibration, l: &[f64]| snapshot_of(problem, s, c, l);
    let np = obs.pixel_count();
    let n = initial.len();
    let t = initial.parameter_count();
    let k = problem.globals(initial);
    let nn = problem.nodes();
    let nw = np * n;
    let dim = nw + nn + k;
    let rhos = initial.rho_indices();
    let prior_cost = |l: &[f64]| range_prior.map_or(0.0, |p| p.cost(l));
    let mode = Weights::Fixed { gradient: true };
    let stride = ShapeProblem::stride(mode, n, k);
    let mut blocks = vec![0.0; np * stride];
    let mut status = vec![SolveStatus::default(); np];
    let mut scratch = vec![0.0; nw];

    // Start: eq 7's weights at the initial state.
    let mut set = initial.clone();
    let mut calib = *calib0;
    let mut lambda = lambda0.to_vec();
    let mut weights = vec![0.0; nw];
    problem.pass(
        &set,
        &calib,
        &lambda,
        Weights::Projected { jacobian: false },
        &vec![0.0; nw],
        &mut weights,
        &mut status,
        &mut [],
    );
    let own = problem.own_nodes();
    let mut owner = vec![u32::MAX; nn];
    for (p, &a) in own.iter().enumerate() {
        owner[a as usize] = p as u32;
    }

    let mut passes = 0;
    let mut iterations = 0;
    let mut d = vec![0.0; dim];
    let mut gz_prev = 0.0;
    // Set when a line search along a conjugate direction found no decrease: the next iteration
    // restarts from the preconditioned gradient (b = 0); a failure there ends the solve.
    let mut restart = false;
    let mut data_cost;
    let termination = 'outer: loop {
        // Gradient half g = Jᵀr and the block diagonal at the current point.
        passes += 1;
        let pass = problem.pass(
            &set,
            &calib,
            &lambda,
            mode,
            &weights,
            &mut scratch,
            &mut status,
            &mut blocks,
        );
        data_cost = pass.cost;
        let cost = pass.cost + prior_cost(&lambda);
        if iterations == 0 {
            rec.record_point(data_cost, false, || snapshot(&set, &calib, &lambda));
        }
        if !cost.is_finite() || pass.invalid > 0 {
            break 'outer Termination::NumericalFailure;
        }
        if iterations >= options.max_iterations {
            break 'outer Termination::NoConvergence;
        }
        if let Some(stop) = control.stop() {
            break 'outer stop.into();
        }
        let mut g = vec![0.0; dim];
        let mut dnode = vec![0.0; nn];
        for p in 0..np {
            let b = &blocks[p * stride..(p + 1) * stride];
            g[p * n..(p + 1) * n].copy_from_slice(&b[..n]);
        }
        for a in 0..nn {
            for &(p, slot) in problem.node_refs(a) {
                let b = &blocks[p as usize * stride..(p as usize + 1) * stride];
                g[nw + a] += b[n + slot as usize];
                dnode[a] += b[2 * n + n * n + n + slot as usize];
            }
            if let Some(pr) = range_prior {
                g[nw + a] += pr.weight * (lambda[a] - pr.anchor[a]);
                dnode[a] += pr.weight;
            }
        }
        g[nw + nn..].copy_from_slice(&pass.gg);
        // z = C⁻¹ g, block by block.
        let mut z = vec![0.0; dim];
        {
            let (zw, zrest) = z.split_at_mut(nw);
            let (zl, zg) = zrest.split_at_mut(nn);
            // Pixel blocks (w_p, lambda_own): solved in parallel, their lambda parts written after.
            let own_parts: Vec<f64> = zw
                .par_chunks_mut(n)
                .enumerate()
                .map(|(p, zp)| {
                    let b = &blocks[p * stride..(p + 1) * stride];
                    let a = own[p] as usize;
                    let m = n + 1;
                    let mut h = DMatrix::zeros(m, m);
                    for r in 0..n {
                        for c in 0..n {
                            h[(r, c)] = b[n + 5 + r * n + c];
                        }
                        let cw = b[n + 5 + n * n + r];
                        h[(r, n)] = cw;
                        h[(n, r)] = cw;
                    }
                    h[(n, n)] = dnode[a];
                    let top = (0..m).map(|j| h[(j, j)]).fold(0.0f64, f64::max);
                    for j in 0..m {
                        h[(j, j)] += RIDGE * top + 1e-300;
                    }
                    let mut rhs = DVector::zeros(m);
                    for r in 0..n {
                        rhs[r] = g[p * n + r];
                    }
                    rhs[n] = g[nw + a];
                    let sol = h
                        .clone()
                        .cholesky()
                        .map(|c| c.solve(&rhs))
                        .unwrap_or_else(|| DVector::from_fn(m, |j, _| rhs[j] / h[(j, j)]));
                    zp.copy_from_slice(&sol.as_slice()[..n]);
                    sol[n]
                })
                .collect();
            for a in 0..nn {
                zl[a] = match owner[a] {
                    u32::MAX if dnode[a] > 0.0 => g[nw + a] / dnode[a],
                    u32::MAX => 0.0,
                    p => own_parts[p as usize],
                };
            }
            let mut hg = DMatrix::from_fn(k, k, |r, c| pass.hgg[r * k + c]);
            let top = (0..k).map(|j| hg[(j, j)]).fold(0.0f64, f64::max);
            for j in 0..k {
                hg[(j, j)] += RIDGE * top + 1e-300;
            }
            let rhs = DVector::from_column_slice(&g[nw + nn..]);
            let sol = hg
                .clone()
                .cholesky()
                .map(|c| c.solve(&rhs))
                .unwrap_or_else(|| DVector::from_fn(k, |j, _| rhs[j] / hg[(j, j)]));
            zg.copy_from_slice(sol.as_slice());
        }
        let gz: f64 = g.iter().zip(&z).map(|(a, b)| a * b).sum();
        let beta = if iterations == 0 || gz_prev <= 0.0 || restart {
            0.0
        } else {
            gz / gz_prev
        };
        gz_prev = gz;
        for i in 0..dim {
            d[i] = z[i] + beta * d[i];
        }
        let mut slope: f64 = g.iter().zip(&d).map(|(a, b)| a * b).sum();
        if slope.is_nan() || slope <= 0.0 {
            d.copy_from_slice(&z);
            slope = gz;
        }
        // Line search along -d: phi(a) = E(x - a d), phi'(0) = -2 gᵀd.
        let xg = problem.block.pack(&set, &calib);
        let eval =
            |a: f64, w_out: &mut Vec<f64>| -> Option<(f64, f64, BasisSet, Calibration, Vec<f64>)> {
                let cand: Vec<f64> = xg
                    .iter()
                    .zip(&d[nw + nn..])
                    .map(|(x, s)| x - a * s)
                    .collect();
                let q2: f64 = cand[t..t + 4].iter().map(|v| v * v).sum();
                if !(rhos.iter().all(|&j| cand[j] < 0.0)
                    && (t + 7..k).all(|j| cand[j] > 0.0)
                    && q2 > 1e-6)
                {
                    return None;
                }
                let l: Vec<f64> = lambda
                    .iter()
                    .zip(&d[nw..nw + nn])
                    .map(|(x, s)| x - a * s)
                    .collect();
                if !l.iter().all(|v| v.is_finite() && *v > 0.0) {
                    return None;
                }
                let w: Vec<f64> = weights
                    .iter()
                    .zip(&d[..nw])
                    .map(|(x, s)| x - a * s)
                    .collect();
                let (cs, cc) = problem.block.unpack(&set, &calib, &cand);
                let mut st = vec![SolveStatus::default(); np];
                let r = problem.pass(
                    &cs,
                    &cc,
                    &l,
                    Weights::Fixed { gradient: false },
                    &w,
                    w_out,
                    &mut st,
                    &mut [],
                );
                let total = r.cost + prior_cost(&l);
                (r.invalid == 0 && total.is_finite()).then_some((total, r.cost, cs, cc, l))
            };
        let phi0 = cost;
        let dphi0 = -2.0 * slope;
        let mut best: Option<(f64, f64, f64, BasisSet, Calibration, Vec<f64>)> = None;
        let mut a = 1.0;
        let mut w_try = vec![0.0; nw];
        for _ in 0..LINE_SEARCH_TRIES {
            passes += 1;
            let Some((phi, data, cs, cc, l)) = eval(a, &mut w_try) else {
                a *= 0.25;
                continue;
            };
            // The quadratic through phi(0), phi'(0) and phi(a) gives the next trial.
            let c = (phi - phi0 - dphi0 * a) / (a * a);
            let next = if c > 0.0 { -dphi0 / (2.0 * c) } else { 4.0 * a };
            if phi < best.as_ref().map_or(phi0, |b| b.1) {
                best = Some((a, phi, data, cs, cc, l));
            }
            if best.is_some() && (next - a).abs() < 0.2 * a {
                break;
            }
            a = next.clamp(0.05 * a, 4.0 * a);
        }
        iterations += 1;
        let Some((step, phi, data, cs, cc, l)) = best else {
            rec.record_point(data_cost, true, || snapshot(&set, &calib, &lambda));
            if restart || beta == 0.0 {
                break 'outer Termination::Converged;
            }
            restart = true;
            continue;
        };
        restart = false;
        for (x, s) in weights.iter_mut().zip(&d[..nw]) {
            *x -= step * s;
        }
        set = cs;
        calib = cc;
        lambda = l;
        data_cost = data;
        rec.record_point(data_cost, true, || snapshot(&set, &calib, &lambda));
        let rel = (phi0 - phi) / phi0.max(f64::MIN_POSITIVE);
        if rel < options.function_tolerance {
            break 'outer Termination::Converged;
        }
    };
    rec.count_passes(passes);
    let message = match termination {
        Termination::Converged => "no line search lowered the cost enough".to_string(),
        Termination::NoConvergence => {
            format!("the iteration budget ({}) ran out", options.max_iterations)
        }
        Termination::TimeLimit => "the time limit passed".to_string(),
        Termination::Cancelled => "stopped by request".to_string(),
        Termination::NumericalFailure => "the cost became non-finite".to_string(),
    };
    let outcome = Outcome {
        termination,
        message,
        cost: data_cost,
        parameters: dim,
        residuals: obs.residuals(),
        held_pixels: 0,
        regularised_pixels: 0,
    };
    debug_assert!(n <= MAX_BASES);
    Ok((
        ShapeSolution {
            solution: Solution {
                set,
                weights,
                status,
            },
            calibration: calib,
            lambda,
            cg_iterations: 0,
            final_normal: None,
            damping: options.initial_damping,
        },
        outcome,
    ))
}
