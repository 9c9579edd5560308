//! How a solver's time grows with the problem: the least-squares line through
//! `(log size, log seconds)`, whose slope is the growth exponent (`t ∝ size^exponent`).

use serde::Serialize;

/// A power law fitted in log-log space.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PowerLaw {
    /// The slope in log-log: `t ∝ size^exponent` (NaN with fewer than two distinct sizes).
    pub exponent: f64,
    /// `t` at size 1 (the line's intercept, `exp` of it).
    pub coefficient: f64,
    /// The points used: positive, finite `(size, seconds)`.
    pub points: Vec<[f64; 2]>,
}

impl PowerLaw {
    /// The least-squares fit of `ln t = ln c + e ln size` over the points with positive,
    /// finite coordinates.
    pub fn fit(points: &[(f64, f64)]) -> PowerLaw {
        let kept: Vec<[f64; 2]> = points
            .iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite() && *x > 0.0 && *y > 0.0)
            .map(|&(x, y)| [x, y])
            .collect();
        let n = kept.len() as f64;
        let (lx, ly): (Vec<f64>, Vec<f64>) = kept.iter().map(|p| (p[0].ln(), p[1].ln())).unzip();
        let mx = lx.iter().sum::<f64>() / n;
        let my = ly.iter().sum::<f64>() / n;
        let sxx: f64 = lx.iter().map(|x| (x - mx).powi(2)).sum();
        let sxy: f64 = lx.iter().zip(&ly).map(|(x, y)| (x - mx) * (y - my)).sum();
        let (exponent, coefficient) = if kept.len() >= 2 && sxx > 1e-12 {
            let e = sxy / sxx;
            (e, (my - e * mx).exp())
        } else {
            (f64::NAN, f64::NAN)
        };
        PowerLaw {
            exponent,
            coefficient,
            points: kept,
        }
    }

    /// The fitted time at `size`.
    pub fn at(&self, size: f64) -> f64 {
        self.coefficient * size.powf(self.exponent)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_an_exact_power_law() {
        let pts: Vec<(f64, f64)> = [1e4, 3e5, 2e6, 1.4e7]
            .iter()
            .map(|&x: &f64| (x, 3e-6 * x.powf(1.25)))
            .collect();
        let law = PowerLaw::fit(&pts);
        assert!((law.exponent - 1.25).abs() < 1e-12, "{law:?}");
        assert!((law.coefficient / 3e-6 - 1.0).abs() < 1e-9, "{law:?}");
        assert!((law.at(1e6) / (3e-6 * 1e6f64.powf(1.25)) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn is_the_least_squares_slope_of_noisy_points() {
        // ln y = 2 + 0.5 ln x + r with residuals r = (+0.1, -0.1, -0.1, +0.1) on ln x = 0..3:
        // the residuals are orthogonal to ln x - mean, so the slope stays 0.5 exactly.
        let r = [0.1, -0.1, -0.1, 0.1];
        let pts: Vec<(f64, f64)> = (0..4)
            .map(|k| {
                let lx = f64::from(k);
                (lx.exp(), (2.0 + 0.5 * lx + r[k as usize]).exp())
            })
            .collect();
        assert!((PowerLaw::fit(&pts).exponent - 0.5).abs() < 1e-12);
        // A residual that is not orthogonal tilts it: (0, 0, 0, 0.3) on ln x = 0..3 adds
        // 0.3 * (3 - 1.5) / 5 = 0.09.
        let pts: Vec<(f64, f64)> = (0..4)
            .map(|k| {
                let lx = f64::from(k);
                let extra = if k == 3 { 0.3 } else { 0.0 };
                (lx.exp(), (2.0 + 0.5 * lx + extra).exp())
            })
            .collect();
        assert!((PowerLaw::fit(&pts).exponent - 0.59).abs() < 1e-12);
    }

    #[test]
    fn skips_unusable_points_and_needs_two_sizes() {
        let law = PowerLaw::fit(&[(1e3, 1.0), (1e4, f64::NAN), (0.0, 2.0), (1e5, 100.0)]);
        assert_eq!(law.points.len(), 2);
        assert!((law.exponent - 1.0).abs() < 1e-12);
        assert!(PowerLaw::fit(&[(1e3, 1.0)]).exponent.is_nan());
        assert!(PowerLaw::fit(&[(1e3, 1.0), (1e3, 2.0)]).exponent.is_nan());
        assert!(PowerLaw::fit(&[]).exponent.is_nan());
    }
}
