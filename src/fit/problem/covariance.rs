//! How well the data determine a fitted rig calibration: the Gauss-Newton covariance of the
//! calibration problem at the fit's end, `σ² (JᵀJ)⁻¹` over `(θ, q, t, free eta)` with the
//! weights eliminated (Kaufman's reduced `JᵀJ` is the Schur complement of the weights, so its
//! inverse is the globals' marginal covariance), `σ² = E / (residuals − parameters)`. Each
//! frame's lamp `l = Q(q) r + t` then has `cov_l = J_l Σ_qt J_lᵀ`, `J_l = [∂l/∂q | I]`; its
//! standard error is `sqrt(trace cov_l)` (mm). For a fit that also freed the shape this is the
//! error given the fitted shape: a lower bound of the marginal one, and what flags data that
//! cannot place the lamps (one height, two frames: the matrix is singular or nearly so).
//! Pure.

use nalgebra::{DMatrix, Matrix3, SMatrix};

use super::bases::BasisSet;
use super::calibration::CalibrationProblem;
use crate::fit::linear::SolveStatus;
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Calibration;

/// The smallest eigenvalue of the unit-diagonal `JᵀJ` over its largest below which the
/// calibration counts as undetermined (a direction the data do not see).
pub const CONDITION_FLOOR: f64 = 1e-12;

/// The standard errors of a fitted calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationErrors {
    /// Residual standard deviation per channel (8-bit units), `sqrt(E / dof)`.
    pub sigma: f64,
    /// Standard error of each frame's lamp position (mm), in the problem's frame order.
    pub light_se_mm: Vec<f64>,
    /// Standard error of `t` per axis (mm).
    pub t_se_mm: [f64; 3],
    /// Standard error of each height's `eta` (`None`: held by a gauge or unused).
    pub eta_se: [Option<f64>; HEIGHTS],
}

/// The globals' Kaufman-reduced `JᵀJ` (`K x K` row-major, the weights eliminated, the shape
/// held) and the data cost at a fit's end: what the standard errors are computed from. The
/// calibration problem's pass gives it, and so does the shape fit's last linearisation when it
/// was made at the final point (its `H_gg`: the same sums), which saves a pass.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalsNormal {
    /// `JᵀJ` over `(θ, q, t, free eta)` of the anchored bases.
    pub jtj: Vec<f64>,
    /// The data cost `E`.
    pub cost: f64,
}

impl CalibrationProblem<'_> {
    /// The standard errors of `calib` with the bases `set` and eq 7 weights `weights` (the
    /// fit's end, over the problem's observations); why not when the data do not determine it.
    pub fn standard_errors(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        weights: &[f64],
    ) -> Result<CalibrationErrors, String> {
        // The colour gauge held, as in the solve: otherwise θ has a null direction.
        let set = &set.anchored();
        let (np, n) = (self.obs.pixel_count(), set.len());
        let mut w = vec![0.0; np * n];
        let mut status = vec![SolveStatus::default(); np];
        let pass = self.pass(set, calib, true, weights, &mut w, &mut status);
        let normal = GlobalsNormal {
            jtj: pass.jtj,
            cost: pass.cost,
        };
        self.standard_errors_from(set, calib, &normal)
    }

    /// The standard errors of `calib` from the normal matrix `normal` of the bases `set` at the
    /// fit's end.
    pub fn standard_errors_from(
        &self,
        set: &BasisSet,
        calib: &Calibration,
        normal: &GlobalsNormal,
    ) -> Result<CalibrationErrors, String> {
        let set = &set.anchored();
        let (np, n) = (self.obs.pixel_count(), set.len());
        let k = self.block.globals(set);
        if normal.jtj.len() != k * k {
            return Err(format!(
                "a normal matrix of {} entries for {k} globals",
                normal.jtj.len()
            ));
        }
        let parameters = k + n * np;
        let residuals = self.obs.residuals();
        if residuals <= parameters {
            return Err(format!(
                "{residuals} residuals for {parameters} parameters: nothing left to estimate \
                 the noise"
            ));
        }
        let sigma2 = normal.cost / (residuals - parameters) as f64;
        let jtj = DMatrix::from_row_slice(k, k, &normal.jtj);
        let cov = inverse_scaled(&jtj)? * sigma2;
        let t0 = set.parameter_count();
        let qt = SMatrix::<f64, 7, 7>::from_fn(|r, c| cov[(t0 + r, t0 + c)]);
        let light_se_mm = self
            .lights(calib)
            .iter()
            .map(|l| {
                let mut j = SMatrix::<f64, 3, 7>::zeros();
                j.fixed_view_mut::<3, 4>(0, 0).copy_from(&l.d_position_dq);
                j.fixed_view_mut::<3, 3>(0, 4)
                    .copy_from(&Matrix3::identity());
                (j * qt * j.transpose()).trace().max(0.0).sqrt()
            })
            .collect();
        let mut eta_se = [None; HEIGHTS];
        for (h, col) in self.block.eta_columns(t0).iter().enumerate() {
            if let Some(c) = *col {
                eta_se[h] = Some(cov[(c, c)].max(0.0).sqrt());
            }
        }
        Ok(CalibrationErrors {
            sigma: sigma2.sqrt(),
            light_se_mm,
            t_se_mm: std::array::from_fn(|a| cov[(t0 + 4 + a, t0 + 4 + a)].max(0.0).sqrt()),
            eta_se,
        })
    }
}

/// `m⁻¹` of a symmetric positive semi-definite `m`, through its unit-diagonal scaling (so
/// that millimetres and colour units compare); an error naming the reason when a column has
/// no signal or the scaled matrix is singular to [`CONDITION_FLOOR`].
fn inverse_scaled(m: &DMatrix<f64>) -> Result<DMatrix<f64>, String> {
    let k = m.nrows();
    let d: Vec<f64> = (0..k).map(|i| m[(i, i)]).collect();
    if let Some(i) = d.iter().position(|&x| !(x.is_finite() && x > 0.0)) {
        return Err(format!(
            "parameter {i} of the calibration problem has no signal in the data"
        ));
    }
    let s: Vec<f64> = d.iter().map(|x| 1.0 / x.sqrt()).collect();
    let scaled = DMatrix::from_fn(k, k, |r, c| m[(r, c)] * s[r] * s[c]);
    let eig = nalgebra::SymmetricEigen::new(scaled);
    let (lo, hi) = eig
        .eigenvalues
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), &l| {
            (lo.min(l), hi.max(l))
        });
    // NaN eigenvalues count as singular too.
    let determined = lo > CONDITION_FLOOR * hi;
    if !determined {
        return Err(format!(
            "the data do not determine the calibration (normal matrix condition {:.1e})",
            hi / lo.max(f64::MIN_POSITIVE)
        ));
    }
    let v = &eig.eigenvectors;
    let inv_l = DMatrix::from_diagonal(&eig.eigenvalues.map(|l| 1.0 / l));
    let inner = v * inv_l * v.transpose();
    Ok(DMatrix::from_fn(k, k, |r, c| inner[(r, c)] * s[r] * s[c]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::fixture::{sphere, SphereSpec};
    use crate::fit::minimize::{solve_calibration, Cancel, Control, Recorder};
    use crate::fit::options::Options;

    /// The standard errors predict the spread of the fitted lamps over noise seeds: the scene
    /// (exact shape) fitted from the truth with eight noise draws, the RMS over seeds of each
    /// lamp's error against its predicted standard error.
    #[test]
    fn standard_errors_match_the_spread_over_noise_seeds() {
        let spec = |seed| SphereSpec {
            per_ring: 8,
            sigma: 4.0,
            ..SphereSpec::small(seed)
        };
        let (mut sq, mut predicted, mut count) = (0.0, 0.0, 0usize);
        for seed in 0..8 {
            let s = sphere(&spec(seed));
            let obs = &s.observations;
            let problem = CalibrationProblem::new(obs, &Calibration::IDENTITY).expect("problem");
            let mut observer = |_: &crate::fit::minimize::IterationRecord| {};
            let mut rec = Recorder::new(&mut observer);
            let control = Control::new(Cancel::new());
            let options = Options {
                function_tolerance: 1e-10,
                ..Options::default()
            };
            let (fit, _) = solve_calibration(
                &problem,
                &s.truth,
                &Calibration::IDENTITY,
                &options,
                &mut rec,
                &control,
            )
            .expect("fit");
            let e = problem
                .standard_errors(&fit.solution.set, &fit.calibration, &fit.solution.weights)
                .expect("determined");
            assert!((e.sigma / 4.0 - 1.0).abs() < 0.1, "sigma {}", e.sigma);
            let truth = problem.lights(&Calibration::IDENTITY);
            for ((l, t), se) in problem
                .lights(&fit.calibration)
                .iter()
                .zip(&truth)
                .zip(&e.light_se_mm)
            {
                sq += (l.position - t.position).norm_squared();
                predicted += se * se;
                count += 1;
            }
        }
        let (spread, se) = (
            (sq / count as f64).sqrt(),
            (predicted / count as f64).sqrt(),
        );
        println!("lamp error over seeds {spread:.4} mm RMS, predicted standard error {se:.4} mm");
        assert!(spread > 0.67 * se && spread < 1.5 * se, "{spread} vs {se}");
    }

    /// One height and two frames do not place the lamps: refused with the reason.
    #[test]
    fn two_frames_at_one_height_are_undetermined() {
        // Lamps at -170, -57, 57 and 170 degrees: the two behind the sphere light nothing.
        let s = sphere(&SphereSpec {
            lamp_heights: vec![200.0],
            per_ring: 4,
            ..SphereSpec::small(3)
        });
        let obs = &s.observations;
        let mut seen: Vec<u16> = obs.frame_of.clone();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), 2, "two frames with observations");
        let problem = CalibrationProblem::new(obs, &Calibration::IDENTITY).expect("problem");
        let n = s.truth.len();
        let w = vec![1.0; obs.pixel_count() * n];
        let why = problem
            .standard_errors(&s.truth, &Calibration::IDENTITY, &w)
            .map(|e| e.light_se_mm.iter().cloned().fold(0.0, f64::max));
        match why {
            Err(why) => assert!(why.contains("do not determine"), "{why}"),
            Ok(se) => assert!(se > 100.0, "two frames place the lamps to {se} mm"),
        }
    }
}
