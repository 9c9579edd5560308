//! Preconditioned conjugate gradients on the damped node system, `(H + diag(damp)) x = b`
//! from `x = 0`. The LM step is inexact (truncated Newton): CG stops at a relative residual
//! of `tolerance` or after `max_iterations`; the LM loop's accept/reject test keeps that safe.
//! A cancelled fit stops CG between iterations.

use super::node_system::NodeSystem;
use super::preconditioner::{Kind, Preconditioner};
use crate::fit::minimize::control::Control;

/// When CG stops.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Stop when `|r| <= tolerance |b|`.
    pub tolerance: f64,
    /// Iterations at most.
    pub max_iterations: usize,
    /// The preconditioner.
    pub preconditioner: Kind,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            tolerance: 1e-3,
            max_iterations: 400,
            preconditioner: Kind::TwoLevel,
        }
    }
}

/// The outcome of one solve.
#[derive(Debug, Clone, PartialEq)]
pub struct Solved {
    /// The approximate solution.
    pub x: Vec<f64>,
    /// CG iterations done.
    pub iterations: usize,
    /// `|r| / |b|` at the end.
    pub relative_residual: f64,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Solve `(H + diag(damp)) x = b` (see the module docs).
pub fn pcg(
    sys: &NodeSystem,
    damp: &[f64],
    b: &[f64],
    settings: &Settings,
    control: &Control,
) -> Solved {
    let dim = b.len();
    assert_eq!(dim, sys.dim(), "one right-hand side entry per unknown");
    let pre = Preconditioner::new(sys, damp, settings.preconditioner);
    let mut x = vec![0.0; dim];
    let mut r = b.to_vec();
    let mut z = vec![0.0; dim];
    pre.apply(&r, &mut z);
    let mut d = z.clone();
    let mut q = vec![0.0; dim];
    let mut rz = dot(&r, &z);
    let norm_b = dot(b, b).sqrt();
    let stop = settings.tolerance * norm_b;
    let mut it = 0;
    while it < settings.max_iterations && dot(&r, &r).sqrt() > stop && !control.is_cancelled() {
        sys.apply(damp, &d, &mut q);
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
    Solved {
        relative_residual: dot(&r, &r).sqrt() / norm_b.max(f64::MIN_POSITIVE),
        x,
        iterations: it,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::linear::node_system::{Aggregates, Pattern};
    use crate::model::gradient_check::SeededRng;
    use std::sync::Arc;

    /// A node system shaped like the shape fit's: nodes on a small grid whose rows couple
    /// 4-neighbours and neighbours of neighbours, a dense coupling to `k` globals, built as
    /// `JᵀJ` of a random sparse Jacobian so that it is positive semi-definite, plus a prior.
    fn system(rng: &mut SeededRng, w: usize, h: usize, k: usize) -> NodeSystem {
        let nn = w * h;
        let idx = |u: usize, v: usize| (v * w + u) as u32;
        // Residual rows: per interior node, a 5-point stencil and all globals.
        let mut rows: Vec<Vec<(usize, f64)>> = Vec::new();
        for v in 1..h - 1 {
            for u in 1..w - 1 {
                for _ in 0..3 {
                    let mut row: Vec<(usize, f64)> = [
                        idx(u, v),
                        idx(u - 1, v),
                        idx(u + 1, v),
                        idx(u, v - 1),
                        idx(u, v + 1),
                    ]
                    .iter()
                    .map(|&a| (a as usize, rng.uniform(-1.0, 1.0)))
                    .collect();
                    row.extend((0..k).map(|j| (nn + j, 0.3 * rng.uniform(-1.0, 1.0))));
                    rows.push(row);
                }
            }
        }
        let dim = nn + k;
        let mut dense = nalgebra::DMatrix::zeros(dim, dim);
        for row in &rows {
            for &(a, x) in row {
                for &(b, y) in row {
                    dense[(a, b)] += x * y;
                }
            }
        }
        for a in 0..nn {
            dense[(a, a)] += 0.5; // the range prior
        }
        let pattern_rows: Vec<Vec<u32>> = (0..nn)
            .map(|a| {
                (0..nn)
                    .filter(|&b| dense[(a, b)] != 0.0 || a == b)
                    .map(|b| b as u32)
                    .collect()
            })
            .collect();
        let pixels: Vec<(u32, u32)> = (0..nn).map(|a| ((a % w) as u32, (a / w) as u32)).collect();
        let pattern = Arc::new(
            Pattern::from_rows(pattern_rows).with_aggregates(Aggregates::tiles(&pixels, nn / 6)),
        );
        let mut vals = Vec::new();
        for a in 0..nn {
            for &b in pattern.row(a) {
                vals.push(dense[(a, b as usize)]);
            }
        }
        let hlg = (0..nn * k).map(|i| dense[(i / k, nn + i % k)]).collect();
        let hgg = (0..k * k)
            .map(|i| dense[(nn + i / k, nn + i % k)])
            .collect();
        let g = (0..dim).map(|_| rng.uniform(-1.0, 1.0)).collect();
        NodeSystem {
            pattern,
            k,
            vals,
            hlg,
            hgg,
            g,
        }
    }

    /// Every preconditioner's PCG solves the same small systems as a dense Cholesky, damped
    /// and undamped; the arrow preconditioner needs no more iterations than (block) Jacobi, and
    /// the two-level one no more than block Jacobi (its coarse modes pay off on smooth,
    /// image-sized systems, not on these random ones: see docs/estimator.md).
    #[test]
    fn pcg_with_each_preconditioner_matches_a_dense_cholesky() {
        let mut rng = SeededRng::new(7);
        for (w, h, k) in [(6, 5, 3), (9, 7, 13)] {
            let sys = system(&mut rng, w, h, k);
            let d = sys.to_dense();
            assert!((&d - d.transpose()).amax() < 1e-12, "H is symmetric");
            for mu in [0.0, 1e-2] {
                let damp: Vec<f64> = sys.diagonal().iter().map(|d| mu * d).collect();
                let mut a = sys.to_dense();
                for i in 0..sys.dim() {
                    a[(i, i)] += damp[i];
                }
                let b: Vec<f64> = sys.g.iter().map(|v| -v).collect();
                let exact = a
                    .clone()
                    .cholesky()
                    .expect("positive definite")
                    .solve(&nalgebra::DVector::from_column_slice(&b));
                let mut counts = Vec::new();
                for kind in [Kind::Jacobi, Kind::BlockJacobi, Kind::Arrow, Kind::TwoLevel] {
                    let s = Settings {
                        tolerance: 1e-12,
                        max_iterations: 10 * sys.dim(),
                        preconditioner: kind,
                    };
                    let got = pcg(&sys, &damp, &b, &s, &Control::unlimited());
                    let err = got
                        .x
                        .iter()
                        .zip(exact.iter())
                        .map(|(x, y)| (x - y).abs())
                        .fold(0.0, f64::max);
                    assert!(
                        err < 1e-8 * exact.amax(),
                        "{kind:?} mu {mu}: error {err:e} in {} iterations",
                        got.iterations
                    );
                    counts.push(got.iterations);
                }
                assert!(
                    counts[2] <= counts[1] && counts[2] <= counts[0],
                    "{counts:?}"
                );
                assert!(counts[3] <= counts[1], "{counts:?}");
            }
        }
    }

    #[test]
    fn a_cancelled_solve_stops_at_once() {
        let mut rng = SeededRng::new(8);
        let sys = system(&mut rng, 6, 5, 3);
        let damp = vec![0.0; sys.dim()];
        let control = Control::unlimited();
        control.cancel().cancel();
        let got = pcg(&sys, &damp, &sys.g, &Settings::default(), &control);
        assert_eq!(got.iterations, 0);
    }
}
