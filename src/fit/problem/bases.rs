//! The reflectance parameter blocks: the bases of eq 1 (each eq 2's `(d, s, rho)`), which of
//! their parameters are free, and the θ vector's layout that every problem shares.

use nalgebra::Vector3;
use serde::Serialize;

use crate::fit::linear::MAX_BASES;
use crate::model::{Basis, DiffuseLaw, LobeKind, DIELECTRIC_F0};

/// Largest number of reflectance-kernel columns (`N + T + 1`).
pub const MAX_COLUMNS: usize = 32;

/// Which reflection parameters of a basis the fit may change.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct Free {
    /// `d_m` (RGB).
    pub diffuse: bool,
    /// `s_m` (RGB).
    pub specular: bool,
    /// `rho_m`.
    pub rho: bool,
    /// The colour channel held during a solve (the colour gauge, see [`crate::fit::gauge`]):
    /// a free colour has its other two channels free. `None`: all three.
    pub anchor: Option<usize>,
}

/// The bases of eq 1 and which of their parameters are free.
#[derive(Debug, Clone, PartialEq)]
pub struct BasisSet {
    /// Current reflection parameters.
    pub bases: Vec<Basis>,
    /// What the fit may change, per basis.
    pub free: Vec<Free>,
}

/// One free θ entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Param {
    Diffuse(usize, usize),
    Specular(usize, usize),
    Rho(usize),
}

impl BasisSet {
    /// The paper's generic setup (section 2.2.1): three diffuse bases fixed at unit R, G, B, then
    /// `specular` bases with `s = (1, 1, 1)` free and `rho` free, starting at `-10` (the paper's
    /// value) for the first and `-10 * 4^k` for the k-th further one (distinct lobes, so two
    /// specular bases do not start as duplicated columns).
    pub fn generic(specular: usize) -> BasisSet {
        let mut bases = vec![
            Basis::diffuse(Vector3::x()),
            Basis::diffuse(Vector3::y()),
            Basis::diffuse(Vector3::z()),
        ];
        let mut free = vec![Free::default(); 3];
        for k in 0..specular {
            bases.push(Basis::specular(
                Vector3::repeat(1.0),
                -10.0 * 4f64.powi(k as i32),
            ));
            free.push(Free {
                diffuse: false,
                specular: true,
                rho: true,
                anchor: Some(1),
            });
        }
        BasisSet { bases, free }
    }

    /// The same set with specular basis `k` (in order, after the diffuse ones) given the lobe
    /// `lobes[min(k, len - 1)]` with Schlick's `f0[min(k, len - 1)]`; `lobes` empty: eq 2's
    /// Gaussian for all; `f0` empty: a dielectric's.
    pub fn with_lobes(mut self, lobes: &[LobeKind], f0: &[f64]) -> BasisSet {
        let nth = |list: &[f64], k: usize| list.get(k).or(list.last()).copied();
        if let Some(last) = lobes.last() {
            let specular = self
                .bases
                .iter_mut()
                .filter(|b| b.specular != Vector3::zeros());
            for (k, b) in specular.enumerate() {
                let f = nth(f0, k).unwrap_or(DIELECTRIC_F0);
                b.lobe = lobes.get(k).unwrap_or(last).with_f0(f);
            }
        }
        self
    }

    /// The same set with every basis that has a diffuse colour given the diffuse law `law`.
    pub fn with_diffuse_law(mut self, law: DiffuseLaw) -> BasisSet {
        for b in self
            .bases
            .iter_mut()
            .filter(|b| b.diffuse != Vector3::zeros())
        {
            b.diffuse_law = law;
        }
        self
    }

    /// Number of bases `N`.
    pub fn len(&self) -> usize {
        self.bases.len()
    }

    /// Whether there is no basis.
    pub fn is_empty(&self) -> bool {
        self.bases.is_empty()
    }

    /// The same set with every free colour anchored at its largest channel (the colour gauge
    /// held during a solve).
    pub fn anchored(&self) -> BasisSet {
        let mut out = self.clone();
        for (b, f) in out.bases.iter().zip(out.free.iter_mut()) {
            let colour = if f.specular { b.specular } else { b.diffuse };
            if f.specular || f.diffuse {
                f.anchor = Some(colour.iamax());
            }
        }
        out
    }

    /// The free θ entries in layout order.
    pub(crate) fn params(&self) -> Vec<Param> {
        let mut out = Vec::new();
        for (m, f) in self.free.iter().enumerate() {
            let channels = (0..3).filter(|&c| f.anchor != Some(c));
            if f.diffuse {
                out.extend(channels.clone().map(|c| Param::Diffuse(m, c)));
            }
            if f.specular {
                out.extend(channels.map(|c| Param::Specular(m, c)));
            }
            if f.rho {
                out.push(Param::Rho(m));
            }
        }
        out
    }

    /// Number of free θ entries `T`.
    pub fn parameter_count(&self) -> usize {
        self.params().len()
    }

    /// θ in layout order (per basis: `d` if free, `s` if free, `rho` if free).
    pub fn theta(&self) -> Vec<f64> {
        self.params()
            .iter()
            .map(|p| match *p {
                Param::Diffuse(m, c) => self.bases[m].diffuse[c],
                Param::Specular(m, c) => self.bases[m].specular[c],
                Param::Rho(m) => self.bases[m].rho,
            })
            .collect()
    }

    /// The same set with θ replaced.
    pub fn with_theta(&self, theta: &[f64]) -> BasisSet {
        let mut out = self.clone();
        for (p, &v) in self.params().iter().zip(theta) {
            match *p {
                Param::Diffuse(m, c) => out.bases[m].diffuse[c] = v,
                Param::Specular(m, c) => out.bases[m].specular[c] = v,
                Param::Rho(m) => out.bases[m].rho = v,
            }
        }
        out
    }

    /// Indices of θ entries that are `rho`s (kept negative by the solvers).
    pub fn rho_indices(&self) -> Vec<usize> {
        self.params()
            .iter()
            .enumerate()
            .filter_map(|(j, p)| matches!(p, Param::Rho(_)).then_some(j))
            .collect()
    }

    /// Sizes within the kernel's limits, lengths agree, every basis valid.
    pub fn validate(&self) -> Result<(), String> {
        if self.bases.is_empty() || self.bases.len() > MAX_BASES {
            return Err(format!("bases: need 1..={MAX_BASES} bases"));
        }
        if self.free.len() != self.bases.len() {
            return Err("bases: one free-flag set per basis".into());
        }
        if self.len() + self.parameter_count() + 1 > MAX_COLUMNS {
            return Err(format!(
                "bases: {} bases with {} free parameters exceed {MAX_COLUMNS} kernel columns",
                self.len(),
                self.parameter_count()
            ));
        }
        for (m, b) in self.bases.iter().enumerate() {
            b.validate().map_err(|e| format!("bases[{m}]: {e}"))?;
        }
        Ok(())
    }
}
