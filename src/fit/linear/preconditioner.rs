//! Preconditioners of the damped node system `H + diag(damp)` ([`super::NodeSystem`]), each
//! an exact inverse of a simpler matrix:
//! - [`Kind::Jacobi`]: the damped diagonal.
//! - [`Kind::BlockJacobi`]: the damped node diagonal and the dense damped `H_gg` (the
//!   coupling `H_λg` dropped).
//! - [`Kind::Arrow`] (the default): the "arrow" matrix `[[D, B], [Bᵀ, C]]` with `D` the damped
//!   node diagonal, `B = H_λg` and `C` the damped `H_gg`, inverted through its Schur
//!   complement `S = C − Bᵀ D⁻¹ B` (`K x K`). Block Jacobi misses the coupling of every
//!   distance to the lights, and CG then crawls along the weak mode of the problem (the
//!   lights' distance from the object against a compensating shape). Falls back to block
//!   Jacobi if `S` is not positive definite.
//! - [`Kind::TwoLevel`]: the arrow plus a coarse correction, additively:
//!   `P⁻¹ = A⁻¹_arrow + Z (Zᵀ H_d Z)⁻¹ Zᵀ` with `Z` the coarse functions of the pattern's
//!   [`Aggregates`] (per image tile: constant and parity patterns) and the globals, `H_d` the
//!   damped system. The arrow leaves CG to find the system's weakest modes (smooth and
//!   parity-alternating distance changes) a few nodes per iteration: hundreds of iterations
//!   near the noise floor, where the damping is small. Without aggregates: the arrow.

// Index loops mirror the formulas.
#![allow(clippy::needless_range_loop)]

use nalgebra::{DMatrix, DVector};

use super::node_system::{Aggregates, NodeSystem};

/// Which preconditioner.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Kind {
    /// The damped diagonal.
    Jacobi,
    /// Node diagonal and the global block.
    BlockJacobi,
    /// Node diagonal, global block and their coupling (exact Schur complement).
    Arrow,
    /// The arrow plus a coarse correction on the aggregates and globals.
    #[default]
    TwoLevel,
}

/// A factorised preconditioner.
pub struct Preconditioner {
    inv_diag: Vec<f64>,
    /// Cholesky of `S` (arrow) or of `C` (block Jacobi); `None`: plain diagonal over the
    /// globals too.
    global: Option<nalgebra::Cholesky<f64, nalgebra::Dyn>>,
    inv_global_diag: Vec<f64>,
    arrow: bool,
    k: usize,
    hlg: Vec<f64>,
    coarse: Option<Coarse>,
}

/// The coarse level: its functions, and the Cholesky factor of the damped system restricted
/// to them and the globals.
struct Coarse {
    aggregates: Aggregates,
    factor: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl Coarse {
    fn new(sys: &NodeSystem, damp: &[f64]) -> Option<Coarse> {
        let agg = sys.pattern.aggregates.as_ref()?;
        let (nn, k, m) = (sys.nodes(), sys.k, agg.dim());
        let p = &*sys.pattern;
        let mut a = DMatrix::zeros(m + k, m + k);
        for r in 0..nn {
            let fr = agg.functions(r);
            for pos in p.row_offsets[r] as usize..p.row_offsets[r + 1] as usize {
                let c = p.cols[pos] as usize;
                let v = sys.vals[pos] + if c == r { damp[r] } else { 0.0 };
                for (j, sc) in agg.functions(c) {
                    for &(i, sr) in &fr {
                        a[(i, j)] += sr * sc * v;
                    }
                }
            }
            for j in 0..k {
                let v = sys.hlg[r * k + j];
                for &(i, sr) in &fr {
                    a[(i, m + j)] += sr * v;
                    a[(m + j, i)] += sr * v;
                }
            }
        }
        for i in 0..k {
            for j in 0..k {
                a[(m + i, m + j)] += sys.hgg[i * k + j];
            }
            a[(m + i, m + i)] += damp[nn + i];
        }
        // A function with no node (an empty parity class on a tile) leaves a zero row.
        for i in 0..m {
            if a[(i, i)] == 0.0 {
                a[(i, i)] = 1.0;
            }
        }
        Some(Coarse {
            aggregates: agg.clone(),
            factor: a.cholesky()?,
        })
    }

    /// `z += Z (Zᵀ H_d Z)⁻¹ Zᵀ r`.
    fn add(&self, r: &[f64], z: &mut [f64]) {
        let agg = &self.aggregates;
        let (nn, m) = (agg.of_node.len(), agg.dim());
        let k = r.len() - nn;
        let mut rc = DVector::zeros(m + k);
        for (a, &ra) in r[..nn].iter().enumerate() {
            for (i, s) in agg.functions(a) {
                rc[i] += s * ra;
            }
        }
        for j in 0..k {
            rc[m + j] = r[nn + j];
        }
        let y = self.factor.solve(&rc);
        for (a, za) in z[..nn].iter_mut().enumerate() {
            for (i, s) in agg.functions(a) {
                *za += s * y[i];
            }
        }
        for j in 0..k {
            z[nn + j] += y[m + j];
        }
    }
}

fn inv(d: f64) -> f64 {
    if d > 0.0 {
        1.0 / d
    } else {
        0.0
    }
}

impl Preconditioner {
    /// Factorise `kind` for `sys` damped by `damp` (over `[λ, globals]`).
    pub fn new(sys: &NodeSystem, damp: &[f64], kind: Kind) -> Preconditioner {
        let (nn, k) = (sys.nodes(), sys.k);
        let diag = sys.diagonal();
        let inv_diag: Vec<f64> = (0..nn).map(|a| inv(diag[a] + damp[a])).collect();
        let inv_global_diag = (0..k).map(|j| inv(diag[nn + j] + damp[nn + j])).collect();
        let c = DMatrix::from_fn(k, k, |r, c| {
            sys.hgg[r * k + c] + if r == c { damp[nn + r] } else { 0.0 }
        });
        let (global, arrow) = match kind {
            Kind::Jacobi => (None, false),
            Kind::BlockJacobi => (c.cholesky(), false),
            Kind::Arrow | Kind::TwoLevel => {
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
                match (&c - btdb).cholesky() {
                    Some(s) => (Some(s), true),
                    None => (c.cholesky(), false),
                }
            }
        };
        Preconditioner {
            inv_diag,
            global,
            inv_global_diag,
            arrow,
            k,
            hlg: if arrow { sys.hlg.clone() } else { Vec::new() },
            coarse: match kind {
                Kind::TwoLevel => Coarse::new(sys, damp),
                _ => None,
            },
        }
    }

    /// Whether the coarse level is in use (aggregates given and their system factorised).
    pub fn is_two_level(&self) -> bool {
        self.coarse.is_some()
    }

    /// Whether the arrow form is in use (its Schur complement was positive definite).
    pub fn is_arrow(&self) -> bool {
        self.arrow
    }

    /// `z = P⁻¹ r`.
    pub fn apply(&self, r: &[f64], z: &mut [f64]) {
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
            None => DVector::from_fn(k, |j, _| s[j] * self.inv_global_diag[j]),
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
        if let Some(c) = &self.coarse {
            c.add(r, z);
        }
    }
}
