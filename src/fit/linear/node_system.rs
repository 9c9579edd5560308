// Index loops mirror the formulas.
#![allow(clippy::needless_range_loop)]

//! The shape fit's sparse normal equations (the "node system"):
//! `H = [[H_λλ, H_λg], [H_gλ, H_gg]]` over one distance `λ` per node and `K` globals, with
//! half gradient `g`. `H_λλ` is sparse (a pixel couples the 5 nodes of its stencil: at most
//! 13 entries per row, CSR with a fixed pattern), `H_λg` is `nodes x K` dense, `H_gg` is
//! `K x K`. Nothing denser exists anywhere: the product is `O(nodes (13 + 2K))`.

use std::sync::Arc;

use rayon::prelude::*;

/// Rows per parallel task of the product.
const ROWS: usize = 1024;

/// The fixed sparsity pattern of `H_λλ` (CSR, sorted columns), where each row's diagonal is,
/// and how nodes group into aggregates for a two-level preconditioner.
#[derive(Debug, Clone, PartialEq)]
pub struct Pattern {
    /// Row `a` is `cols[row_offsets[a]..row_offsets[a + 1]]`.
    pub row_offsets: Vec<u32>,
    /// Column indices.
    pub cols: Vec<u32>,
    /// Index of each row's diagonal in `cols`.
    pub diag_pos: Vec<u32>,
    /// The coarse space of the two-level preconditioner (none: it falls back to the arrow).
    pub aggregates: Option<Aggregates>,
}

/// The coarse space of the two-level preconditioner: the nodes grouped into image tiles, and
/// on each tile [`MODES`] functions: the constant and the three parity patterns `(-1)^u`,
/// `(-1)^v`, `(-1)^(u+v)`. Why the parities: eq 11's central differences never see a
/// distance change that alternates with the pixel parity (the differences span two pixels), so
/// such changes with a smooth envelope are held only by the range prior and the points' own
/// positions — the smallest eigenvalues of the system, which CG would otherwise find a few
/// nodes at a time. Smooth shape changes (the lights' weak mode) are the constants.
#[derive(Debug, Clone, PartialEq)]
pub struct Aggregates {
    /// The tile of each node.
    pub of_node: Vec<u32>,
    /// The parity `(u & 1) | (v & 1) << 1` of each node.
    pub parity: Vec<u8>,
    /// Number of tiles.
    pub count: usize,
}

/// Coarse functions per tile.
pub const MODES: usize = 4;

impl Aggregates {
    /// Square image tiles over the nodes at `pixels`, sized so that there are about `target`
    /// coarse functions (tiles times [`MODES`]).
    pub fn tiles(pixels: &[(u32, u32)], target: usize) -> Aggregates {
        let tiles = (target / MODES).max(1);
        let side = ((pixels.len() as f64 / tiles as f64).sqrt().ceil() as u32).max(2);
        let mut ids = std::collections::HashMap::new();
        let of_node = pixels
            .iter()
            .map(|&(u, v)| {
                let n = ids.len() as u32;
                *ids.entry((u / side, v / side)).or_insert(n)
            })
            .collect();
        Aggregates {
            of_node,
            parity: pixels
                .iter()
                .map(|&(u, v)| ((u & 1) | ((v & 1) << 1)) as u8)
                .collect(),
            count: ids.len(),
        }
    }

    /// The coarse functions' values at node `a`: their indices and signs.
    #[inline]
    pub fn functions(&self, a: usize) -> [(usize, f64); MODES] {
        let t = self.of_node[a] as usize * MODES;
        let p = self.parity[a];
        let su = if p & 1 == 0 { 1.0 } else { -1.0 };
        let sv = if p & 2 == 0 { 1.0 } else { -1.0 };
        [(t, 1.0), (t + 1, su), (t + 2, sv), (t + 3, su * sv)]
    }

    /// Number of coarse functions.
    pub fn dim(&self) -> usize {
        self.count * MODES
    }
}

impl Pattern {
    /// The pattern of rows `rows` (each sorted, duplicates removed, containing its own index).
    pub fn from_rows(rows: Vec<Vec<u32>>) -> Pattern {
        let mut row_offsets = vec![0u32];
        let mut cols = Vec::new();
        let mut diag_pos = Vec::with_capacity(rows.len());
        for (a, mut row) in rows.into_iter().enumerate() {
            row.sort_unstable();
            row.dedup();
            let d = row
                .binary_search(&(a as u32))
                .expect("a row of H_λλ contains its diagonal");
            diag_pos.push((cols.len() + d) as u32);
            cols.extend(row);
            row_offsets.push(cols.len() as u32);
        }
        Pattern {
            row_offsets,
            cols,
            diag_pos,
            aggregates: None,
        }
    }

    /// The same pattern with a coarse space.
    pub fn with_aggregates(mut self, aggregates: Aggregates) -> Pattern {
        assert_eq!(
            aggregates.of_node.len(),
            self.rows(),
            "one aggregate per node"
        );
        self.aggregates = Some(aggregates);
        self
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.row_offsets.len() - 1
    }

    /// The columns of row `a`.
    pub fn row(&self, a: usize) -> &[u32] {
        &self.cols[self.row_offsets[a] as usize..self.row_offsets[a + 1] as usize]
    }
}

/// The normal equations of one LM iteration of the shape fit.
#[derive(Debug, Clone)]
pub struct NodeSystem {
    /// The pattern of `H_λλ`.
    pub pattern: Arc<Pattern>,
    /// Global columns `K`.
    pub k: usize,
    /// `H_λλ` values in the pattern.
    pub vals: Vec<f64>,
    /// `H_λg`, `nodes x K` row-major.
    pub hlg: Vec<f64>,
    /// `H_gg`, `K x K` row-major.
    pub hgg: Vec<f64>,
    /// `Jᵀr` over `[λ (nodes), globals (K)]`.
    pub g: Vec<f64>,
}

impl NodeSystem {
    /// Nodes.
    pub fn nodes(&self) -> usize {
        self.pattern.rows()
    }

    /// Unknowns: nodes and globals.
    pub fn dim(&self) -> usize {
        self.nodes() + self.k
    }

    /// The diagonal of `H` over `[λ, globals]`.
    pub fn diagonal(&self) -> Vec<f64> {
        let k = self.k;
        self.pattern
            .diag_pos
            .iter()
            .map(|&d| self.vals[d as usize])
            .chain((0..k).map(|j| self.hgg[j * k + j]))
            .collect()
    }

    /// Add `w` to every `λ`'s diagonal and `w (λ_a − anchor_a)` to its gradient: a Gaussian
    /// prior of weight `w` per node (the range map as a measurement).
    pub fn add_node_prior(&mut self, weight: f64, lambda: &[f64], anchor: &[f64]) {
        for (a, (&l, &m)) in lambda.iter().zip(anchor).enumerate() {
            self.vals[self.pattern.diag_pos[a] as usize] += weight;
            self.g[a] += weight * (l - m);
        }
    }

    /// `y = (H + diag(damp)) x` over `[λ, globals]` (`damp` may be all zeros).
    pub fn apply(&self, damp: &[f64], x: &[f64], y: &mut [f64]) {
        let (nn, k) = (self.nodes(), self.k);
        let p = &*self.pattern;
        let (xl, xg) = x.split_at(nn);
        let (yl, yg) = y.split_at_mut(nn);
        yl.par_chunks_mut(ROWS).enumerate().for_each(|(c, out)| {
            for (i, yv) in out.iter_mut().enumerate() {
                let a = c * ROWS + i;
                let mut s = damp[a] * xl[a];
                for pos in p.row_offsets[a] as usize..p.row_offsets[a + 1] as usize {
                    s += self.vals[pos] * xl[p.cols[pos] as usize];
                }
                let hl = &self.hlg[a * k..(a + 1) * k];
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
                    let hl = &self.hlg[a * k..(a + 1) * k];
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
                s += self.hgg[i * k + j] * xg[j];
            }
            yg[i] = s;
        }
    }

    /// `H` as a dense matrix (tests and small systems only).
    pub fn to_dense(&self) -> nalgebra::DMatrix<f64> {
        let (nn, k) = (self.nodes(), self.k);
        let mut m = nalgebra::DMatrix::zeros(nn + k, nn + k);
        for a in 0..nn {
            let r = self.pattern.row_offsets[a] as usize..self.pattern.row_offsets[a + 1] as usize;
            for pos in r {
                m[(a, self.pattern.cols[pos] as usize)] = self.vals[pos];
            }
            for j in 0..k {
                m[(a, nn + j)] = self.hlg[a * k + j];
                m[(nn + j, a)] = self.hlg[a * k + j];
            }
        }
        for i in 0..k {
            for j in 0..k {
                m[(nn + i, nn + j)] = self.hgg[i * k + j];
            }
        }
        m
    }
}
