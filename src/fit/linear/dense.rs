//! The damped step of a small dense system (the reduced θ and calibration problems, K ≤ ~50):
//! `(H + mu D) δ = -g` by Cholesky, with `D` the diagonal of `H` floored at
//! [`DIAGONAL_FLOOR`] of its largest entry (Marquardt's scaling, so the damping is
//! scale-free per parameter and a parameter without curvature still gets some).

use nalgebra::{DMatrix, DVector};

/// A diagonal entry counts as at least this fraction of the largest.
pub const DIAGONAL_FLOOR: f64 = 1e-12;

/// The damped step of `H` (`k x k`, row-major, symmetric) and half gradient `g`, with the
/// decrease of the quadratic model `E(x + δ) ≈ E + 2 gᵀδ + δᵀHδ` it predicts. `None` if the
/// damped matrix is not positive definite or the step is not finite.
pub fn damped_step(h: &[f64], g: &[f64], mu: f64) -> Option<(Vec<f64>, f64)> {
    let k = g.len();
    assert_eq!(h.len(), k * k, "H is k x k");
    let max_diag = (0..k).map(|j| h[j * k + j]).fold(0.0f64, f64::max);
    let mut a = DMatrix::from_fn(k, k, |r, c| h[r * k + c]);
    for j in 0..k {
        let d = h[j * k + j].max(DIAGONAL_FLOOR * max_diag).max(1e-300);
        a[(j, j)] += mu * d;
    }
    let rhs = DVector::from_fn(k, |j, _| -g[j]);
    let delta = a.cholesky()?.solve(&rhs);
    if !delta.iter().all(|v| v.is_finite()) {
        return None;
    }
    let hm = DMatrix::from_row_slice(k, k, h);
    let gv = DVector::from_column_slice(g);
    let predicted = -(2.0 * gv.dot(&delta) + delta.dot(&(hm * &delta)));
    Some((delta.iter().copied().collect(), predicted))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undamped_step_is_the_newton_step_and_predicts_its_decrease() {
        // E(x) = |A x - b|²: H = AᵀA, g = -Aᵀb at x = 0, E(0) = |b|².
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 2.0, 0.5, -1.0, 3.0, 0.1]);
        let b = DVector::from_row_slice(&[1.0, -2.0, 0.5]);
        let h = a.transpose() * &a;
        let g = -(a.transpose() * &b);
        let hv: Vec<f64> = (0..4).map(|i| h[(i / 2, i % 2)]).collect();
        let (delta, pred) = damped_step(&hv, g.as_slice(), 0.0).expect("spd");
        let x = DVector::from_vec(delta);
        let exact = a.clone().svd(true, true).solve(&b, 1e-14).expect("lstsq");
        assert!((&x - &exact).amax() < 1e-12);
        let decrease = b.norm_squared() - (&a * &x - &b).norm_squared();
        assert!((pred - decrease).abs() < 1e-12 * decrease.abs().max(1.0));
        // Damping shortens the step and lowers the predicted decrease.
        let (d2, p2) = damped_step(&hv, g.as_slice(), 1.0).expect("spd");
        assert!(DVector::from_vec(d2).norm() < x.norm() && p2 < pred);
        assert!(damped_step(&[-1.0], &[1.0], 0.0).is_none());
    }
}
