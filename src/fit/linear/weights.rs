//! Eq 7, robustly: one pixel's weights `w_p = argmin |M'_p w - i'_p|^2` from its normal equations
//! `A = M'^T M'`, `b = M'^T i'` (accumulated in f64 by the caller), for a handful of bases.
//!
//! # Method
//! 1. Columns with no signal (`A_jj <= NO_SIGNAL * max_k A_kk`, or not finite) are **held**:
//!    their weight keeps its prior value `w0_j` (a basis that sees no light here says nothing).
//! 2. The remaining block is scaled to unit diagonal, `Â = D^-1 A D^-1` with `D = sqrt(diag A)`,
//!    which removes any dynamic range between bases (a dim specular lobe next to a bright albedo).
//! 3. A small ridge `rho = TIKHONOV iᵀi u` (the pixel's observed energy, so the same at every
//!    parameter value, in the session's unit `u`, which makes it free of the data's scale:
//!    [`crate::fit::observations::Observations::ridge_unit`]), `A + rho I` (in the scaled form `Â_jj += rho / A_jj`), then Cholesky.
//!    A basis with strong signal moves by about `rho / A_jj` relative (see [`TIKHONOV`] for why
//!    that must stay small); a basis whose column is weak here (a lobe the pixel only grazes,
//!    far below the noise) is shrunk smoothly towards 0 instead of taking a weight of `1e10`
//!    that fits noise (which also makes the cost in θ extremely stiff for a fixed-weight step). Nearly
//!    collinear columns (a pixel lit by few lights, two bases that look alike there) stay finite
//!    and split evenly (duplicated columns: the minimum-norm solution). A pixel is counted as
//!    **regularised** when the term is at least 1% of a column's diagonal (`weak`) or a
//!    squared Cholesky pivot of the scaled matrix falls below `REGULARISED` (`truncated`).
//! 4. A symmetric eigen-decomposition as the fallback should Cholesky still fail.
//!
//! The result is never NaN: a non-finite outcome holds every weight at `w0`. The weights are
//! the minimiser of eq 3 plus `rho |w|²` ([`Pseudo::penalty`]), and a variable-projection
//! objective includes that term: then the gradient at fixed weights is the exact gradient of
//! the objective (the weights' own derivative vanishes). That needs `rho` to be the same at
//! every parameter value, hence its scale is the data's `iᵀi`, not a diagonal of `A`.

// Index loops mirror the formulas of small dense kernels.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, SymmetricEigen};

/// Largest number of bases per pixel (sizes the stack buffers).
pub const MAX_BASES: usize = 8;
/// A column whose squared norm is below this fraction of the largest is "no signal".
pub const NO_SIGNAL: f64 = 1e-24;
/// The ridge, relative to the pixel's observed energy `iᵀi`. A diffuse basis has unit colour,
/// so its weight is the albedo (~100 in 8-bit units) and its column energy is ~`iᵀi / 10^4`:
/// the albedo shrinks by ~`10^4 TIKHONOV` relative, ~1e-8.
///
/// What matters more than the shrink is the ridge's share of the objective, `rho |w|²` against
/// the residuals' `3 sigma²` per observation: about `TIKHONOV |i|² |w|² / (3 sigma²)`, ~1e-4
/// here. Along a direction the data barely fix, any term that is not invariant pulls. At 1e-9
/// the share was ~2.5%, and under inverse-square fall-off the ridge (which prefers small
/// weights, so bright irradiance, so near lamps) pulled the lamps' scale 2.4-4.8% inward on
/// the paper vase: worst light 17-35 mm, where 1e-12 gives 0.2-0.3 mm (docs/estimator.md).
/// Without fall-off the same change took the median distance error from 0.099 to 0.013 mm.
pub const TIKHONOV: f64 = 1e-12;
/// A pixel whose smallest squared Cholesky pivot is below this is "regularised".
pub const REGULARISED: f64 = 1e-4;
/// Smallest acceptable Cholesky pivot² (else: eigen path).
const PIVOT_MIN: f64 = 1e-12;
/// Eigenvalues below this fraction of the largest are dropped (fallback path).
const EIGEN_MIN: f64 = 1e-10;

/// How one pixel's solve went (all zero: a plain full-rank solve).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SolveStatus {
    /// Columns with no signal, whose weights were held at their prior.
    pub held: u8,
    /// Columns whose diagonal the Tikhonov term raised by at least 1% (weak signal).
    pub weak: u8,
    /// Directions where the Tikhonov term dominated (rank-deficient or nearly so): the count of
    /// pivots below [`REGULARISED`], or of eigen-directions dropped on the fallback path.
    pub truncated: u8,
}

impl SolveStatus {
    /// Whether any weight was held.
    pub fn is_held(&self) -> bool {
        self.held > 0
    }

    /// Whether the system was rank-deficient among the columns with signal.
    pub fn is_regularised(&self) -> bool {
        self.truncated > 0 || self.weak > 0
    }
}

/// A factorised pseudo-inverse of one pixel's `A`, reusable for several right-hand sides (the
/// variable-projection Jacobian needs `A^+ C`).
#[derive(Debug, Clone)]
pub struct Pseudo {
    n: usize,
    /// `1 / sqrt(A_jj)` for active columns, 0 for held ones.
    inv_scale: [f64; MAX_BASES],
    /// Active column indices (those with signal), `m` of them.
    active: [usize; MAX_BASES],
    m: usize,
    kind: Kind,
    status: SolveStatus,
    /// The ridge added to every active diagonal of `A` (`TIKHONOV` times its largest).
    ridge: f64,
}

#[derive(Debug, Clone)]
enum Kind {
    /// Lower Cholesky factor of `Â` (row-major `m x m`).
    Cholesky([f64; MAX_BASES * MAX_BASES]),
    /// `Â^+ = V diag(inv) V^T` (V row-major `m x m`).
    Eigen {
        v: [f64; MAX_BASES * MAX_BASES],
        inv: [f64; MAX_BASES],
    },
    /// Nothing usable: every weight is held.
    None,
}

impl Pseudo {
    /// Factorise the symmetric `n x n` matrix `a` (row-major; only the upper triangle is read)
    /// with the ridge `ridge` on every active diagonal.
    pub fn new(n: usize, a: &[f64], ridge: f64) -> Pseudo {
        assert!(
            n <= MAX_BASES && a.len() >= n * n,
            "at most MAX_BASES bases"
        );
        let mut p = Pseudo {
            n,
            inv_scale: [0.0; MAX_BASES],
            active: [0; MAX_BASES],
            m: 0,
            kind: Kind::None,
            status: SolveStatus::default(),
            ridge: 0.0,
        };
        let at = |i: usize, j: usize| {
            let (i, j) = if i <= j { (i, j) } else { (j, i) };
            a[i * n + j]
        };
        let finite = (0..n).all(|i| (i..n).all(|j| at(i, j).is_finite()));
        let max_d = (0..n).map(|i| at(i, i)).fold(0.0f64, f64::max);
        if !finite || max_d.is_nan() || max_d <= 0.0 {
            p.status.held = n as u8;
            return p;
        }
        for j in 0..n {
            let d = at(j, j);
            if d > NO_SIGNAL * max_d {
                p.active[p.m] = j;
                p.inv_scale[j] = 1.0 / d.sqrt();
                p.m += 1;
            }
        }
        p.status.held = (n - p.m) as u8;
        p.ridge = if ridge.is_finite() {
            ridge.max(0.0)
        } else {
            0.0
        };
        let m = p.m;
        let mut s = [0.0; MAX_BASES * MAX_BASES];
        for r in 0..m {
            for c in 0..m {
                let (i, j) = (p.active[r], p.active[c]);
                s[r * m + c] = at(i, j) * p.inv_scale[i] * p.inv_scale[j];
            }
            let ridge = p.ridge * p.inv_scale[p.active[r]].powi(2);
            if ridge >= 0.01 {
                p.status.weak += 1;
            }
            s[r * m + r] += ridge;
        }
        if let Some(l) = cholesky(m, &s) {
            p.status.truncated = (0..m)
                .filter(|&r| l[r * m + r].powi(2) < REGULARISED)
                .count() as u8;
            p.kind = Kind::Cholesky(l);
            return p;
        }
        let mat = DMatrix::from_fn(m, m, |r, c| s[r * m + c]);
        let eig = SymmetricEigen::new(mat);
        let lmax = eig.eigenvalues.iter().fold(0.0f64, |x, &y| x.max(y));
        if !(lmax > 0.0 && lmax.is_finite()) {
            p.status.held = n as u8;
            p.m = 0;
            return p;
        }
        let mut v = [0.0; MAX_BASES * MAX_BASES];
        let mut inv = [0.0; MAX_BASES];
        let mut dropped = 0u8;
        for k in 0..m {
            let l = eig.eigenvalues[k];
            if l > EIGEN_MIN * lmax {
                inv[k] = 1.0 / l;
            } else {
                dropped += 1;
            }
            for r in 0..m {
                v[r * m + k] = eig.eigenvectors[(r, k)];
            }
        }
        p.status.truncated = dropped;
        p.kind = Kind::Eigen { v, inv };
        p
    }

    /// What the factorisation had to do.
    pub fn status(&self) -> SolveStatus {
        self.status
    }

    /// The ridge's term of the objective at weights `w`: `ridge * sum of the active w_j²`.
    /// Eq 7's weights minimise the data term plus this, so a variable-projection objective
    /// must include it: then its gradient at fixed weights is exact (the weights' own
    /// derivative vanishes), where without it a weak column's `dw/dx` leaks into the
    /// gradient (measured: the shape fit's predicted slopes off by up to 7x near the noise
    /// floor, every late step rejected).
    pub fn penalty(&self, w: &[f64]) -> f64 {
        if matches!(self.kind, Kind::None) {
            return 0.0;
        }
        self.ridge
            * self.active[..self.m]
                .iter()
                .map(|&j| w[j] * w[j])
                .sum::<f64>()
    }

    /// `out = A^+ rhs` (length `n`; held components are 0).
    pub fn apply(&self, rhs: &[f64], out: &mut [f64]) {
        let m = self.m;
        out[..self.n].fill(0.0);
        let mut y = [0.0; MAX_BASES];
        for r in 0..m {
            let j = self.active[r];
            y[r] = rhs[j] * self.inv_scale[j];
        }
        match &self.kind {
            Kind::None => return,
            Kind::Cholesky(l) => {
                for r in 0..m {
                    let mut s = y[r];
                    for c in 0..r {
                        s -= l[r * m + c] * y[c];
                    }
                    y[r] = s / l[r * m + r];
                }
                for r in (0..m).rev() {
                    let mut s = y[r];
                    for c in r + 1..m {
                        s -= l[c * m + r] * y[c];
                    }
                    y[r] = s / l[r * m + r];
                }
            }
            Kind::Eigen { v, inv } => {
                let mut z = [0.0; MAX_BASES];
                for k in 0..m {
                    let dot: f64 = (0..m).map(|r| v[r * m + k] * y[r]).sum();
                    z[k] = dot * inv[k];
                }
                for r in 0..m {
                    y[r] = (0..m).map(|k| v[r * m + k] * z[k]).sum();
                }
            }
        }
        for r in 0..m {
            let j = self.active[r];
            out[j] = y[r] * self.inv_scale[j];
        }
    }
}

/// Cholesky of a unit-diagonal SPD matrix; `None` if a pivot is below [`PIVOT_MIN`].
fn cholesky(m: usize, s: &[f64]) -> Option<[f64; MAX_BASES * MAX_BASES]> {
    let mut l = [0.0; MAX_BASES * MAX_BASES];
    for r in 0..m {
        for c in 0..=r {
            let mut sum = s[r * m + c];
            for k in 0..c {
                sum -= l[r * m + k] * l[c * m + k];
            }
            if r == c {
                if sum.is_nan() || sum <= PIVOT_MIN {
                    return None;
                }
                l[r * m + r] = sum.sqrt();
            } else {
                l[r * m + c] = sum / l[c * m + c];
            }
        }
    }
    Some(l)
}

/// Eq 7 for one pixel with the rules of the module docs. `a` is the `n x n` normal matrix
/// (row-major, upper triangle read), `b = M'^T i'`, `ii = i'^T i'` times the session's ridge unit
/// (the ridge's scale, [`crate::fit::observations::Observations::ridge_unit`]), `w0`
/// the prior that held weights keep. Returns the factorisation (for further right-hand sides)
/// and writes `w`.
pub fn solve_weights(n: usize, a: &[f64], b: &[f64], ii: f64, w0: &[f64], w: &mut [f64]) -> Pseudo {
    let pseudo = Pseudo::new(n, a, TIKHONOV * ii);
    let at = |i: usize, j: usize| if i <= j { a[i * n + j] } else { a[j * n + i] };
    // Held columns are zero in A (no signal), so their prior does not move the others.
    let held: [bool; MAX_BASES] = std::array::from_fn(|j| j < n && pseudo.inv_scale[j] == 0.0);
    let mut rhs = [0.0; MAX_BASES];
    for i in 0..n {
        rhs[i] = b[i]
            - (0..n)
                .filter(|&j| held[j])
                .map(|j| at(i, j) * w0[j])
                .sum::<f64>();
    }
    let mut sol = [0.0; MAX_BASES];
    pseudo.apply(&rhs, &mut sol);
    let ok = sol[..n].iter().all(|d| d.is_finite());
    for i in 0..n {
        let prior = if w0[i].is_finite() { w0[i] } else { 0.0 };
        w[i] = if ok && !held[i] { sol[i] } else { prior };
    }
    if !ok {
        let mut held = pseudo.clone();
        held.status.held = n as u8;
        held.kind = Kind::None;
        return held;
    }
    pseudo
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::gradient_check::SeededRng;
    use nalgebra::DVector;

    /// Normal equations of a dense `rows x n` system.
    fn normal(m: &DMatrix<f64>, i: &DVector<f64>) -> (Vec<f64>, Vec<f64>) {
        let a = m.transpose() * m;
        let b = m.transpose() * i;
        let n = m.ncols();
        (
            (0..n * n).map(|k| a[(k / n, k % n)]).collect(),
            b.iter().copied().collect(),
        )
    }

    fn random(rng: &mut SeededRng, rows: usize, cols: usize) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |_, _| rng.uniform(-1.0, 1.0))
    }

    /// Least squares by SVD (the dense reference).
    fn lstsq(m: &DMatrix<f64>, i: &DVector<f64>) -> DVector<f64> {
        m.clone()
            .svd(true, true)
            .solve(i, 1e-12)
            .expect("svd solve")
    }

    fn solve(m: &DMatrix<f64>, i: &DVector<f64>, w0: &[f64]) -> (Vec<f64>, SolveStatus) {
        let (a, b) = normal(m, i);
        let mut w = vec![0.0; m.ncols()];
        let p = solve_weights(m.ncols(), &a, &b, i.norm_squared(), w0, &mut w);
        (w, p.status())
    }

    #[test]
    fn full_rank_matches_dense_qr() {
        let mut rng = SeededRng::new(1);
        for n in 1..=MAX_BASES {
            for _ in 0..20 {
                let rows = 3 * (n + 2 + (rng.next_u64() % 30) as usize);
                let m = random(&mut rng, rows, n);
                let i = DVector::from_fn(rows, |_, _| rng.uniform(-5.0, 5.0));
                let reference = lstsq(&m, &i);
                let w0: Vec<f64> = (0..n).map(|_| rng.uniform(-3.0, 3.0)).collect();
                let (w, st) = solve(&m, &i, &w0);
                assert_eq!(st, SolveStatus::default());
                for k in 0..n {
                    assert!((w[k] - reference[k]).abs() < 1e-5 * (1.0 + reference[k].abs()));
                }
            }
        }
    }

    #[test]
    fn zero_column_is_held_at_its_prior() {
        let mut rng = SeededRng::new(2);
        let mut m = random(&mut rng, 30, 4);
        m.column_mut(2).fill(0.0);
        let i = DVector::from_fn(30, |_, _| rng.uniform(0.0, 5.0));
        let (w, st) = solve(&m, &i, &[0.0, 0.0, 7.5, 0.0]);
        assert_eq!(st.held, 1);
        assert_eq!(w[2], 7.5);
        let sub = m.clone().remove_column(2);
        let reference = lstsq(&sub, &i);
        for (k, j) in [(0, 0), (1, 1), (3, 2)] {
            assert!((w[k] - reference[j]).abs() < 1e-5 * (1.0 + reference[j].abs()));
        }
    }

    /// The dense reference of the ridge: `(A + TIKHONOV iᵀi I)^-1 b`.
    fn ridge(m: &DMatrix<f64>, i: &DVector<f64>) -> DVector<f64> {
        let a = m.transpose() * m;
        let h = &a + DMatrix::identity(a.nrows(), a.nrows()) * (TIKHONOV * i.norm_squared());
        h.lu().solve(&(m.transpose() * i)).expect("ridge solve")
    }

    #[test]
    fn one_observation_fits_and_stays_finite() {
        let mut rng = SeededRng::new(3);
        // 3 rows, 4 unknowns: rank 3; the ridge picks one exact fit, finite.
        let m = random(&mut rng, 3, 4);
        let i = DVector::from_fn(3, |_, _| rng.uniform(0.0, 5.0));
        let (w, st) = solve(&m, &i, &[0.1, 0.2, 0.3, 0.4]);
        assert!(st.is_regularised(), "{st:?}");
        assert!(w.iter().all(|x| x.is_finite()));
        let r = &m * DVector::from_column_slice(&w) - &i;
        assert!(r.norm() < 1e-3 * i.norm(), "residual {}", r.norm());
        let reference = ridge(&m, &i);
        for k in 0..4 {
            let want = reference[k];
            assert!((w[k] - want).abs() < 1e-4 * (1.0 + want.abs()), "{w:?}");
        }
    }

    #[test]
    fn duplicated_columns_split_evenly() {
        let mut rng = SeededRng::new(4);
        let mut m = random(&mut rng, 60, 4);
        let c1 = m.column(1).into_owned();
        m.set_column(3, &c1);
        let i = DVector::from_fn(60, |_, _| rng.uniform(0.0, 5.0));
        let (w, st) = solve(&m, &i, &[0.0; 4]);
        assert_eq!(st.truncated, 1);
        // The split is exact up to ~eps / TIKHONOV = 2e-4 (the ridge is all that picks it).
        assert!((w[1] - w[3]).abs() < 1e-3 * (1.0 + w[1].abs()), "{w:?}");
        let sub = m.clone().remove_column(3);
        let reference = lstsq(&sub, &i);
        assert!((w[1] + w[3] - reference[1]).abs() < 1e-5 * (1.0 + reference[1].abs()));
        assert!((w[0] - reference[0]).abs() < 1e-5 * (1.0 + reference[0].abs()));
    }

    #[test]
    fn dynamic_range_within_the_ridge_keeps_precision() {
        let mut rng = SeededRng::new(5);
        for _ in 0..10 {
            let mut m = random(&mut rng, 90, 4);
            // Amplitudes within 1/30 of the brightest: the ridge stays below 1% of each diagonal.
            let scales = [30.0, 1.0, 3.0, 10.0];
            for (k, s) in scales.iter().enumerate() {
                m.column_mut(k).scale_mut(*s);
            }
            let truth = DVector::from_fn(4, |k, _| rng.uniform(0.5, 2.0) / scales[k]);
            let i = &m * &truth;
            let (w, st) = solve(&m, &i, &[0.0; 4]);
            assert_eq!(st, SolveStatus::default());
            for k in 0..4 {
                let rel = (w[k] - truth[k]).abs() / truth[k].abs();
                assert!(rel < 1e-2, "column {k}: relative error {rel:e}");
            }
            let reference = ridge(&m, &i);
            for k in 0..4 {
                assert!((w[k] - reference[k]).abs() < 1e-8 * (1.0 + reference[k].abs()));
            }
        }
    }

    #[test]
    fn weak_column_is_shrunk_not_blown_up() {
        let mut rng = SeededRng::new(6);
        let mut m = random(&mut rng, 90, 4);
        m.column_mut(3).scale_mut(1e-6); // a lobe the pixel only grazes
        let i = DVector::from_fn(90, |_, _| rng.uniform(0.0, 5.0));
        let (w, st) = solve(&m, &i, &[0.0; 4]);
        assert!(st.weak >= 1 && st.is_regularised(), "{st:?}");
        assert!(w.iter().all(|x| x.is_finite()));
        let reference = ridge(&m, &i);
        for k in 0..4 {
            assert!(
                (w[k] - reference[k]).abs() < 1e-6 * (1.0 + reference[k].abs()),
                "{w:?}"
            );
        }
        // Unregularised least squares would give this weight ~1e6 times the others.
        assert!(w[3].abs() < 1e4, "{w:?}");
    }

    #[test]
    fn non_finite_input_holds_everything() {
        let a = [1.0, f64::NAN, f64::NAN, 1.0];
        let mut w = [0.0; 2];
        let p = solve_weights(2, &a, &[1.0, 1.0], 2.0, &[3.0, 4.0], &mut w);
        assert_eq!(p.status().held, 2);
        assert_eq!(w, [3.0, 4.0]);
        let p = solve_weights(2, &[0.0; 4], &[0.0, 0.0], 0.0, &[3.0, 4.0], &mut w);
        assert_eq!(p.status().held, 2);
        assert_eq!(w, [3.0, 4.0]);
    }
}
