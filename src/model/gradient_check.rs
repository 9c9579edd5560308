//! Derivative checking in the style of Ceres' `gradient_checker`: compare an analytic Jacobian
//! with central finite differences, so that each derivative test is one line.
//!
//! The numeric derivative is Richardson-extrapolated central differences at steps `h`, `h/2`,
//! `h/4` (truncation error `O(h^6)`), which stays accurate even where the step has to be large
//! relative to the function's length scale (sharp specular lobes, mm-scale depths). Errors are
//! measured per parameter (per Jacobian column):
//! `|analytic - numeric|_inf / max(|analytic|_inf, |numeric|_inf, VALUE_FLOOR |f(x0)|_inf,
//! ABS_FLOOR)`. The `VALUE_FLOOR` term is there because a central difference cannot resolve a
//! derivative below about `eps |f| / h`: columns that small (a specular lobe's far tail, `rho`
//! at `alpha^2 = 1e-12`) are compared absolutely, at `1e-6 * VALUE_FLOOR |f|`; every column
//! larger than `VALUE_FLOOR |f|` is held to a true relative error.
//!
//! Also holds [`SeededRng`], a tiny deterministic generator for the tests' random points.

use nalgebra::Vector3;

/// Columns smaller than this fraction of the function's value are compared absolutely.
pub const VALUE_FLOOR: f64 = 1e-4;

/// Columns smaller than this (when the function's value is zero too) are compared absolutely.
pub const ABS_FLOOR: f64 = 1e-12;

/// The default pass threshold of [`assert_gradient`].
pub const RELATIVE_TOLERANCE: f64 = 1e-6;

/// The worst column of a gradient check.
#[derive(Debug, Clone, PartialEq)]
pub struct GradientReport {
    /// Index of the parameter whose column disagrees most.
    pub worst_column: usize,
    /// Its column-normalised error.
    pub worst_error: f64,
    /// The numeric Jacobian, column by column.
    pub numeric: Vec<Vector3<f64>>,
}

/// Richardson-extrapolated central difference of `f` at `x0` along parameter `j` with step `h`.
pub fn numeric_column<F: Fn(&[f64]) -> Vector3<f64>>(
    f: &F,
    x0: &[f64],
    j: usize,
    h: f64,
) -> Vector3<f64> {
    let mut x = x0.to_vec();
    let mut central = |step: f64| {
        x[j] = x0[j] + step;
        let plus = f(&x);
        x[j] = x0[j] - step;
        let minus = f(&x);
        x[j] = x0[j];
        (plus - minus) / (2.0 * step)
    };
    let d1 = central(h);
    let d2 = central(h / 2.0);
    let d4 = central(h / 4.0);
    let r1 = (d2 * 4.0 - d1) / 3.0;
    let r2 = (d4 * 4.0 - d2) / 3.0;
    (r2 * 16.0 - r1) / 15.0
}

/// Compare `analytic[j] = d f / d x_j` at `x0` with finite differences of step `h` (absolute).
pub fn check_gradient<F: Fn(&[f64]) -> Vector3<f64>>(
    f: F,
    x0: &[f64],
    analytic: &[Vector3<f64>],
    h: f64,
) -> GradientReport {
    assert_eq!(
        x0.len(),
        analytic.len(),
        "one analytic column per parameter"
    );
    let mut report = GradientReport {
        worst_column: 0,
        worst_error: 0.0,
        numeric: Vec::with_capacity(x0.len()),
    };
    let floor = (f(x0).amax() * VALUE_FLOOR).max(ABS_FLOOR);
    for (j, a) in analytic.iter().enumerate() {
        let n = numeric_column(&f, x0, j, h);
        let scale = a.amax().max(n.amax()).max(floor);
        let error = (a - n).amax() / scale;
        // NaN anywhere must fail, so compare with `!(error <= ..)`.
        if error.is_nan() || error > report.worst_error {
            report.worst_error = error;
            report.worst_column = j;
        }
        report.numeric.push(n);
    }
    report
}

/// [`check_gradient`] that panics (naming `label`, the column and both values) when the
/// column-normalised error exceeds [`RELATIVE_TOLERANCE`].
#[track_caller]
pub fn assert_gradient<F: Fn(&[f64]) -> Vector3<f64>>(
    label: &str,
    f: F,
    x0: &[f64],
    analytic: &[Vector3<f64>],
    h: f64,
) {
    let report = check_gradient(f, x0, analytic, h);
    let j = report.worst_column;
    assert!(
        report.worst_error < RELATIVE_TOLERANCE,
        "{label}: column {j} error {:.3e}\n analytic {:?}\n numeric  {:?}\n at {x0:?}",
        report.worst_error,
        analytic[j].as_slice(),
        report.numeric[j].as_slice(),
    );
}

/// The seeded generator of the derivative tests' points: the crate's one generator
/// ([`crate::rng`]).
pub use crate::rng::SplitMix64 as SeededRng;

#[cfg(test)]
mod tests {
    use super::*;

    fn f(p: &[f64]) -> Vector3<f64> {
        Vector3::new(p[0].sin() * p[1], (p[0] * p[1]).exp(), p[1] * p[1] * p[1])
    }

    #[test]
    fn accepts_a_correct_jacobian() {
        let (a, b): (f64, f64) = (0.7, -1.3);
        let cols = [
            Vector3::new(a.cos() * b, b * (a * b).exp(), 0.0),
            Vector3::new(a.sin(), a * (a * b).exp(), 3.0 * b * b),
        ];
        let report = check_gradient(f, &[a, b], &cols, 1e-2);
        assert!(report.worst_error < 1e-10, "{report:?}");
    }

    #[test]
    fn rejects_a_jacobian_wrong_in_one_entry() {
        let (a, b): (f64, f64) = (0.7, -1.3);
        let cols = [
            Vector3::new(a.cos() * b, b * (a * b).exp(), 0.0),
            Vector3::new(a.sin(), a * (a * b).exp(), 3.0 * b * b * (1.0 + 1e-5)),
        ];
        let report = check_gradient(f, &[a, b], &cols, 1e-2);
        assert_eq!(report.worst_column, 1);
        assert!(report.worst_error > 5e-6, "{report:?}");
    }

    #[test]
    fn rng_is_deterministic_and_in_range() {
        let mut a = SeededRng::new(9);
        let mut b = SeededRng::new(9);
        for _ in 0..100 {
            let x = a.uniform(-2.0, 3.0);
            assert_eq!(x, b.uniform(-2.0, 3.0));
            assert!((-2.0..3.0).contains(&x));
        }
        assert!((a.unit_vector().norm() - 1.0).abs() < 1e-15);
    }
}
