//! The reflectance problem (shape, lights and eta fixed; θ and the per-pixel weights free):
//! the per-observation shading precomputed once, and the cost kernel — one pass over all observations that, per pixel, accumulates a small
//! Gram matrix and turns it into the cost, eq 7's weights and the θ-Jacobian products.
//!
//! # Model and derivatives (eq 2 with eq 18)
//! Per observation `o` of pixel `p`: `a = eta cos beta`, `b = eta / cos gamma` and the shading
//! (precomputed, [`ShadingTable`]); per basis the lobe `L_m` (`exp(rho_m alpha^2)` for eq 2, see
//! [`crate::model::lobe`]) and `M_m = d_m a + s_m b L_m` (RGB). Free θ entries and their columns
//! `D_j = dM_m/dθ_j`: `d_m,c -> a u_c`, `s_m,c -> b L_m u_c`, `rho_m -> s_m b dL_m/drho`
//! (`alpha^2 L_m` for eq 2; `u_c` the unit RGB vector).
//!
//! # Pixel Gram (the layout the solvers read)
//! Columns `[M_1..M_N | D_1..D_T | i]` (RGB rows of all of the pixel's observations stacked);
//! `Γ = Xᵀ X` (upper triangle). Then `A = Γ[M, M]`, `b = Γ[M, i]` (eq 7's normal equations),
//! `E_p = Γ[i, i] − 2 wᵀ b + wᵀ A w`, and with `G = ∂(M w)/∂θ` (column `j` is `w_m(j) D_j`):
//! `GᵀG = W Γ[D, D] W`, `Mᵀ G = Γ[M, D] W`, `Gᵀ r = W (Γ[D, M] w − Γ[D, i])`.
//! Alternation uses `J = G` (weights fixed); variable projection uses Kaufman's
//! `J = (I − P) G`, `JᵀJ = GᵀG − (MᵀG)ᵀ A⁺ (MᵀG)`, and `Jᵀr = Gᵀr` (since `r ⊥ range M`).

// Index loops mirror the formulas of the per-pixel kernel.
#![allow(clippy::needless_range_loop)]

use nalgebra::Vector3;
use rayon::prelude::*;

use super::bases::{BasisSet, Param, MAX_COLUMNS};
use crate::fit::linear::{solve_weights, SolveStatus, MAX_BASES};
use crate::fit::observations::Observations;
use crate::fit::weight_prior;
use crate::model::{lobe_factor, shading, Basis, DiffuseLaw, Shading};

/// One observation's light: the irradiance `eta` (with fall-off) and the shading of eq 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lit {
    /// `eta_h` times the fall-off at the surface point.
    pub irradiance: f64,
    /// `cos beta`, `cos gamma`, `alpha^2`.
    pub shading: Shading,
}

impl Lit {
    /// `eta cos beta`: the diffuse columns' factor (eq 2's Lambert).
    #[inline]
    pub fn a(&self) -> f64 {
        self.irradiance * self.shading.cos_beta
    }

    /// `eta f(cos beta)`: the diffuse columns' factor of a basis with diffuse law `law`.
    #[inline]
    pub fn a_of(&self, law: DiffuseLaw) -> f64 {
        match law {
            DiffuseLaw::Lambert => self.a(),
            law => self.irradiance * law.value(self.shading.cos_beta),
        }
    }

    /// `eta / cos gamma`: the specular columns' factor.
    #[inline]
    pub fn b(&self) -> f64 {
        self.irradiance / self.shading.cos_gamma
    }
}

/// The specular part of basis `basis` at `lit` without its colour: `b L`.
#[inline]
fn specular_factor(basis: &Basis, lit: &Lit) -> f64 {
    crate::model::lobe_value(basis.lobe, basis.rho, &lit.shading) * lit.b()
}

/// Every observation's [`Lit`], computed once for fixed shape and lights.
#[derive(Debug, Clone)]
pub struct ShadingTable {
    /// Indexed like `Observations::rgb`.
    pub lit: Vec<Lit>,
    /// Eq 7's ridge unit of these observations ([`Observations::ridge_unit`]).
    pub ridge_unit: f64,
}

impl ShadingTable {
    /// Shading of every observation under its frame's light.
    pub fn new(obs: &Observations) -> ShadingTable {
        let dark = Lit {
            irradiance: 0.0,
            shading: Shading {
                cos_beta: 0.0,
                cos_gamma: 1.0,
                alpha2: 0.0,
            },
        };
        let mut lit = vec![dark; obs.len()];
        let mut chunks: Vec<(usize, &mut [Lit])> = Vec::new();
        let mut rest: &mut [Lit] = &mut lit;
        for p in 0..obs.pixel_count() {
            let (head, tail) = rest.split_at_mut(obs.range(p).len());
            chunks.push((p, head));
            rest = tail;
        }
        chunks.into_par_iter().for_each(|(p, out)| {
            let pt = &obs.pixels[p].point;
            for (k, o) in obs.range(p).zip(out.iter_mut()) {
                let light = &obs.frames[obs.frame_of[k] as usize].light;
                *o = Lit {
                    irradiance: light.irradiance_at(&pt.x),
                    shading: shading(&pt.n, &pt.x, &pt.camera, &light.position),
                };
            }
        });
        ShadingTable {
            lit,
            ridge_unit: obs.ridge_unit(),
        }
    }
}

/// What a pass computes per pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Cost only, with the given weights.
    CostFixed,
    /// Solve eq 7 for the weights, then cost.
    CostSolve,
    /// Weights fixed; cost, `GᵀG` and `Gᵀr` (alternation's θ step).
    JacobianFixed,
    /// Solve eq 7, then cost, `GᵀG` and `Gᵀr` with the new weights (alternation's w step).
    JacobianSolve,
    /// Solve eq 7, then cost and Kaufman's projected `JᵀJ`, `Jᵀr` (variable projection).
    Projected,
}

impl Mode {
    /// Whether the pass solves eq 7 (writes weights and statuses).
    pub fn solves(self) -> bool {
        matches!(
            self,
            Mode::CostSolve | Mode::JacobianSolve | Mode::Projected
        )
    }
    fn jacobian(self) -> bool {
        matches!(
            self,
            Mode::JacobianFixed | Mode::JacobianSolve | Mode::Projected
        )
    }
}

/// The sums of one pass.
#[derive(Debug, Clone, PartialEq)]
pub struct PassResult {
    /// `E = sum r^T r`.
    pub cost: f64,
    /// The weights' ridge term (solving modes; see [`crate::fit::linear::Pseudo::penalty`]):
    /// a variable-projection objective is `cost + penalty`.
    pub penalty: f64,
    /// `JᵀJ` (`T x T`, row-major, full) when the mode computes it.
    pub jtj: Vec<f64>,
    /// `Jᵀr`.
    pub jtr: Vec<f64>,
    /// Pixels where eq 7 held some weight.
    pub held_pixels: usize,
    /// Pixels where eq 7 was rank-deficient.
    pub regularised_pixels: usize,
}

impl PassResult {
    /// Zero sums for a `t`-parameter Jacobian (`t = 0`: a cost-only pass).
    pub fn empty(t: usize) -> PassResult {
        PassResult {
            cost: 0.0,
            penalty: 0.0,
            jtj: vec![0.0; t * t],
            jtr: vec![0.0; t],
            held_pixels: 0,
            regularised_pixels: 0,
        }
    }

    /// Adds another chunk's sums (same mode, so the same lengths).
    pub fn add(&mut self, part: &PassResult) {
        self.cost += part.cost;
        self.penalty += part.penalty;
        self.held_pixels += part.held_pixels;
        self.regularised_pixels += part.regularised_pixels;
        for (a, b) in self.jtj.iter_mut().zip(&part.jtj) {
            *a += b;
        }
        for (a, b) in self.jtr.iter_mut().zip(&part.jtr) {
            *a += b;
        }
    }
}

/// The problem: observations, their shading, and the evaluation pass.
pub struct ReflectanceProblem<'a> {
    /// The observations (geometry and samples).
    pub obs: &'a Observations,
    /// Their precomputed shading.
    pub shading: &'a ShadingTable,
}

/// Pixels per parallel task.
const CHUNK: usize = 64;

impl ReflectanceProblem<'_> {
    /// One pass over all observations with `set`'s parameters. `w_in` (`P x N`) are the current
    /// weights (used as is, or as eq 7's prior for held directions); solving modes write the new
    /// weights into `w_out` and per-pixel statuses into `status`.
    pub fn pass(
        &self,
        set: &BasisSet,
        mode: Mode,
        w_in: &[f64],
        w_out: &mut [f64],
        status: &mut [SolveStatus],
    ) -> PassResult {
        let n = set.len();
        let params = set.params();
        let t = params.len();
        let pairs = pair_plan(set, &params, mode);
        let np = self.obs.pixel_count();
        assert!(w_in.len() == np * n && w_out.len() == np * n && status.len() == np);
        let partials: Vec<PassResult> = w_out
            .par_chunks_mut(CHUNK * n)
            .zip(status.par_chunks_mut(CHUNK))
            .enumerate()
            .map(|(chunk, (w_chunk, st_chunk))| {
                let mut acc = PassResult::empty(if mode.jacobian() { t } else { 0 });
                let mut gram = [0.0; MAX_COLUMNS * MAX_COLUMNS];
                for (k, (w_px, st)) in w_chunk.chunks_mut(n).zip(st_chunk.iter_mut()).enumerate() {
                    let p = chunk * CHUNK + k;
                    let w0 = &w_in[p * n..(p + 1) * n];
                    let scratch = (&mut gram, &mut acc);
                    self.pixel(set, &params, &pairs, mode, p, w0, w_px, st, scratch);
                }
                acc
            })
            .collect();
        let mut total = PassResult::empty(if mode.jacobian() { t } else { 0 });
        for part in &partials {
            total.add(part);
        }
        total
    }

    /// One pixel: Gram, weights, cost and Jacobian products (see the module docs).
    #[allow(clippy::too_many_arguments)] // a kernel with its scratch and outputs spelled out
    #[inline]
    fn pixel(
        &self,
        set: &BasisSet,
        params: &[Param],
        pairs: &[Pair],
        mode: Mode,
        p: usize,
        w0: &[f64],
        w_out: &mut [f64],
        status: &mut SolveStatus,
        (gram, acc): (&mut [f64; MAX_COLUMNS * MAX_COLUMNS], &mut PassResult),
    ) {
        let n = set.len();
        let t = if mode.jacobian() { params.len() } else { 0 };
        let c = n + t + 1;
        let ic = n + t;
        gram[..c * c].fill(0.0);
        let bases = &set.bases;
        let has_spec: [bool; MAX_BASES] = std::array::from_fn(|m| {
            m < n && (bases[m].specular != Vector3::zeros() || set.free[m].specular)
        });
        let mut cols = [[0.0f64; 3]; MAX_COLUMNS];
        for k in self.obs.range(p) {
            let lit = &self.shading.lit[k];
            let b = lit.b();
            // Per basis `eta f(cos beta)`, `b L` and `b dL/drho`.
            let mut a = [0.0; MAX_BASES];
            let mut e = [0.0; MAX_BASES];
            let mut de = [0.0; MAX_BASES];
            for m in 0..n {
                let bm = &bases[m];
                a[m] = lit.a_of(bm.diffuse_law);
                let am = a[m];
                let mut col = [bm.diffuse.x * am, bm.diffuse.y * am, bm.diffuse.z * am];
                if has_spec[m] {
                    let l = lobe_factor(bm.lobe, bm.rho, &lit.shading);
                    e[m] = l.value * b;
                    de[m] = l.d_rho * b;
                    for ch in 0..3 {
                        col[ch] += bm.specular[ch] * e[m];
                    }
                }
                cols[m] = col;
            }
            for (j, prm) in params.iter().take(t).enumerate() {
                cols[n + j] = match *prm {
                    Param::Diffuse(m, ch) => unit(ch, a[m]),
                    Param::Specular(m, ch) => unit(ch, e[m]),
                    Param::Rho(m) => {
                        let s = &bases[m].specular;
                        let f = de[m];
                        [s.x * f, s.y * f, s.z * f]
                    }
                };
            }
            let i = self.obs.rgb[k];
            cols[ic] = [f64::from(i[0]), f64::from(i[1]), f64::from(i[2])];
            let wk = self.obs.weight_of(k);
            for &Pair { r, s, channel } in pairs {
                let (x, y) = (&cols[r as usize], &cols[s as usize]);
                gram[r as usize * c + s as usize] += wk
                    * match channel {
                        0..=2 => x[channel as usize] * y[channel as usize],
                        _ => x[0] * y[0] + x[1] * y[1] + x[2] * y[2],
                    };
            }
        }
        let g = |r: usize, s: usize| {
            if r <= s {
                gram[r * c + s]
            } else {
                gram[s * c + r]
            }
        };
        let mut a_mat = [0.0; MAX_BASES * MAX_BASES];
        let mut bv = [0.0; MAX_BASES];
        for r in 0..n {
            for s in 0..n {
                a_mat[r * n + s] = g(r, s);
            }
            bv[r] = g(r, ic);
        }
        let pseudo = if mode.solves() {
            let ridge_scale = g(ic, ic) * self.shading.ridge_unit;
            // The weights' prior as pseudo-observations: in the solve and the penalty, not in
            // the data's cost.
            let (mut pa, mut pb) = (a_mat, bv);
            weight_prior::fold(self.obs, p, n, &mut pa, &mut pb);
            let ps = solve_weights(n, &pa, &pb, ridge_scale, w0, w_out);
            *status = ps.status();
            acc.held_pixels += usize::from(status.is_held());
            acc.regularised_pixels += usize::from(status.is_regularised());
            Some(ps)
        } else {
            w_out.copy_from_slice(w0);
            None
        };
        let w = &*w_out;
        let mut cost = g(ic, ic);
        for r in 0..n {
            cost -= 2.0 * w[r] * bv[r];
            for s in 0..n {
                cost += w[r] * a_mat[r * n + s] * w[s];
            }
        }
        acc.cost += cost.max(0.0);
        if let Some(ps) = &pseudo {
            acc.penalty += ps.penalty(w) + weight_prior::cost(self.obs, p, w);
        }
        if t == 0 {
            return;
        }
        let wj: [f64; MAX_COLUMNS] = std::array::from_fn(|j| {
            if j < t {
                w[match params[j] {
                    Param::Diffuse(m, _) | Param::Specular(m, _) | Param::Rho(m) => m,
                }]
            } else {
                0.0
            }
        });
        for j in 0..t {
            let dj = n + j;
            let mut gr = -g(dj, ic);
            for r in 0..n {
                gr += g(r, dj) * w[r];
            }
            acc.jtr[j] += wj[j] * gr;
            for k in 0..t {
                acc.jtj[j * t + k] += wj[j] * wj[k] * g(dj, n + k);
            }
        }
        if let (Mode::Projected, Some(ps)) = (mode, pseudo) {
            // JᵀJ -= Cᵀ A⁺ C with C = Mᵀ G (n x t).
            let mut cmat = [[0.0; MAX_BASES]; MAX_COLUMNS];
            let mut ac = [[0.0; MAX_BASES]; MAX_COLUMNS];
            for j in 0..t {
                for r in 0..n {
                    cmat[j][r] = g(r, n + j) * wj[j];
                }
                ps.apply(&cmat[j][..n], &mut ac[j][..n]);
            }
            for j in 0..t {
                for k in 0..t {
                    let dot: f64 = (0..n).map(|r| cmat[j][r] * ac[k][r]).sum();
                    acc.jtj[j * t + k] -= dot;
                }
            }
        }
    }
}

impl ReflectanceProblem<'_> {
    /// Per pixel and basis the column energy `A_mm = sum_o |M_m|^2` (`P x N`): how much signal
    /// basis `m` has at the pixel (the gauge's notion of "active").
    pub fn basis_energy(&self, set: &BasisSet) -> Vec<f64> {
        let n = set.len();
        let mut out = vec![0.0; self.obs.pixel_count() * n];
        out.par_chunks_mut(n).enumerate().for_each(|(p, e)| {
            for k in self.obs.range(p) {
                let lit = &self.shading.lit[k];
                for (m, bm) in set.bases.iter().enumerate() {
                    let mut col = bm.diffuse * lit.a_of(bm.diffuse_law);
                    if bm.specular != Vector3::zeros() {
                        col += bm.specular * specular_factor(bm, lit);
                    }
                    e[m] += self.obs.weight_of(k) * col.norm_squared();
                }
            }
        });
        out
    }
}

/// One Gram entry `Γ[r][s]` (`r <= s`) to accumulate: from one channel (`0..=2`, when either
/// column has a single non-zero channel, a diffuse basis or an RGB-component derivative) or all
/// three (`3`). Pairs of single-channel columns on different channels are always 0 and absent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pair {
    r: u8,
    s: u8,
    channel: u8,
}

/// The Gram entries a pass needs, fixed by the structure of the bases (the same for every
/// observation): a third of the multiplications of the dense `Xᵀ X` for the generic bases.
fn pair_plan(set: &BasisSet, params: &[Param], mode: Mode) -> Vec<Pair> {
    let n = set.len();
    let t = if mode.jacobian() { params.len() } else { 0 };
    // Some(k): the column is zero except in channel k; None: dense.
    let mut channel: Vec<Option<u8>> = Vec::with_capacity(n + t + 1);
    for (m, b) in set.bases.iter().enumerate() {
        let spec = b.specular != Vector3::zeros() || set.free[m].specular;
        let nonzero: Vec<usize> = (0..3).filter(|&k| b.diffuse[k] != 0.0).collect();
        channel.push(match (spec, nonzero.as_slice()) {
            (false, [k]) => Some(*k as u8),
            _ => None,
        });
    }
    for prm in params.iter().take(t) {
        channel.push(match *prm {
            Param::Diffuse(_, k) | Param::Specular(_, k) => Some(k as u8),
            Param::Rho(_) => None,
        });
    }
    channel.push(None); // the observed RGB
    let c = channel.len();
    let mut pairs = Vec::new();
    for r in 0..c {
        for s in r..c {
            let ch = match (channel[r], channel[s]) {
                (Some(a), Some(b)) if a != b => continue,
                (Some(a), _) | (None, Some(a)) => a,
                (None, None) => 3,
            };
            pairs.push(Pair {
                r: r as u8,
                s: s as u8,
                channel: ch,
            });
        }
    }
    pairs
}

#[inline]
fn unit(ch: usize, v: f64) -> [f64; 3] {
    let mut out = [0.0; 3];
    out[ch] = v;
    out
}

/// The model's prediction of one observation from the precomputed shading (RGB, 8-bit units).
#[inline]
pub fn predict_fast(bases: &[Basis], weights: &[f64], lit: &Lit) -> Vector3<f64> {
    let mut rgb = Vector3::zeros();
    for (bm, w) in bases.iter().zip(weights) {
        let mut m = bm.diffuse * lit.a_of(bm.diffuse_law);
        if bm.specular != Vector3::zeros() {
            m += bm.specular * specular_factor(bm, lit);
        }
        rgb += m * *w;
    }
    rgb
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec, Synthetic};

    fn scene() -> (Synthetic, ShadingTable, BasisSet) {
        let s = sphere(&SphereSpec {
            per_ring: 6,
            ..SphereSpec::small(5)
        });
        let shading = ShadingTable::new(&s.observations);
        // Away from the truth, so that residuals and gradients are not noise only.
        let mut set = s.truth.clone();
        set.bases[3].rho = -38.0;
        set.bases[3]
            .specular
            .component_mul_assign(&Vector3::new(1.1, 0.9, 1.0));
        (s, shading, set)
    }

    fn run(
        problem: &ReflectanceProblem<'_>,
        set: &BasisSet,
        mode: Mode,
        w: &[f64],
    ) -> (PassResult, Vec<f64>) {
        let np = problem.obs.pixel_count();
        let mut out = vec![0.0; w.len()];
        let mut st = vec![SolveStatus::default(); np];
        let r = problem.pass(set, mode, w, &mut out, &mut st);
        (r, out)
    }

    /// Residuals with fixed weights, straight from the model (the slow reference).
    fn residuals(problem: &ReflectanceProblem<'_>, set: &BasisSet, w: &[f64]) -> Vec<f64> {
        let n = set.len();
        let obs = problem.obs;
        let mut out = Vec::with_capacity(obs.residuals());
        for p in 0..obs.pixel_count() {
            for k in obs.range(p) {
                let pred =
                    predict_fast(&set.bases, &w[p * n..(p + 1) * n], &problem.shading.lit[k]);
                for c in 0..3 {
                    out.push(pred[c] - f64::from(obs.rgb[k][c]));
                }
            }
        }
        out
    }

    #[test]
    fn fixed_weight_pass_matches_the_dense_reference() {
        let (s, shading, set) = scene();
        let problem = ReflectanceProblem {
            obs: &s.observations,
            shading: &shading,
        };
        let theta = set.theta();
        let t = theta.len();
        let (pass, _) = run(&problem, &set, Mode::JacobianFixed, &s.truth_weights);
        let r0 = residuals(&problem, &set, &s.truth_weights);
        let cost: f64 = r0.iter().map(|x| x * x).sum();
        assert!(
            (pass.cost - cost).abs() < 1e-9 * cost,
            "{} vs {cost}",
            pass.cost
        );
        // Central-difference Jacobian of the residual vector, then JᵀJ and Jᵀr.
        let cols: Vec<Vec<f64>> = (0..t)
            .map(|j| {
                let h = 1e-6 * theta[j].abs().max(1.0);
                let mut plus = theta.clone();
                plus[j] += h;
                let mut minus = theta.clone();
                minus[j] -= h;
                let rp = residuals(&problem, &set.with_theta(&plus), &s.truth_weights);
                let rm = residuals(&problem, &set.with_theta(&minus), &s.truth_weights);
                rp.iter()
                    .zip(&rm)
                    .map(|(a, b)| (a - b) / (2.0 * h))
                    .collect()
            })
            .collect();
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        for j in 0..t {
            let g = dot(&cols[j], &r0);
            assert!(
                (pass.jtr[j] - g).abs() < 1e-5 * (g.abs() + 1.0),
                "Jᵀr[{j}] {} vs {g}",
                pass.jtr[j]
            );
            for k in 0..t {
                let h = dot(&cols[j], &cols[k]);
                let got = pass.jtj[j * t + k];
                assert!(
                    (got - h).abs() < 1e-5 * (h.abs() + 1.0),
                    "JᵀJ[{j},{k}] {got} vs {h}"
                );
            }
        }
    }

    #[test]
    fn projected_pass_is_the_fixed_pass_at_the_eliminated_weights() {
        // Kaufman's Jᵀr is Gᵀr at eq 7's weights, and its JᵀJ is GᵀG minus a PSD correction.
        // (Eq 7's ridge scales with the largest diagonal, which moves with θ, so Jᵀr is the
        // gradient of E at fixed weights, not exactly of the eliminated cost; see linear.rs.)
        let (s, shading, set) = scene();
        let problem = ReflectanceProblem {
            obs: &s.observations,
            shading: &shading,
        };
        let t = set.parameter_count();
        let (proj, w_star) = run(&problem, &set, Mode::Projected, &s.truth_weights);
        let (solve, w_solve) = run(&problem, &set, Mode::CostSolve, &s.truth_weights);
        assert_eq!(w_star, w_solve);
        assert!((proj.cost - solve.cost).abs() < 1e-9 * solve.cost);
        let (fixed, _) = run(&problem, &set, Mode::JacobianFixed, &w_star);
        assert!((fixed.cost - proj.cost).abs() < 1e-9 * proj.cost);
        for j in 0..t {
            let (a, b) = (proj.jtr[j], fixed.jtr[j]);
            assert!(
                (a - b).abs() < 1e-8 * (b.abs() + 1.0),
                "Jᵀr[{j}] {a} vs {b}"
            );
        }
        let diff =
            nalgebra::DMatrix::from_fn(t, t, |r, c| fixed.jtj[r * t + c] - proj.jtj[r * t + c]);
        let eig = nalgebra::SymmetricEigen::new(diff);
        let top = fixed.jtj.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        assert!(
            eig.eigenvalues.iter().all(|&l| l > -1e-9 * top),
            "{:?}",
            eig.eigenvalues
        );
    }
}
