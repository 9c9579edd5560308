//! The one trust-region Levenberg-Marquardt loop of the estimator. Every LM method (variable
//! projection on θ, the alternation's θ step, the calibration fit, the shape fit's LM + PCG)
//! implements [`LeastSquares`] — its evaluation and its linear solve — and this loop owns the
//! rest: damping, acceptance, stopping, cancellation.
//!
//! # The loop
//! At the current point `x` with objective `E(x)`, Gauss-Newton Hessian `H` and half
//! gradient `g = Jᵀr`, the method solves `(H + mu D) δ = -g` (`D` its own scaling, e.g. the
//! floored diagonal of `H`) and reports the decrease its quadratic model predicts,
//! `pred = -(2 gᵀδ + δᵀ H δ)`. The trial `x + δ` is accepted when it lowers `E`; then the
//! damping follows the gain ratio `ρ = (E(x) − E(x + δ)) / pred` (Nielsen's rule, as in Ceres'
//! `LevenbergMarquardtStrategy`): `mu *= max(1/3, 1 − (2ρ − 1)³)`. A rejected or unsolvable
//! step multiplies `mu` by `ν` and doubles `ν`.
//!
//! # Stopping
//! - `Converged`: an accepted step lowered `E` by less than `function_tolerance` relative, or
//!   the model predicts less than that (no trial pass is spent then: at the noise floor every
//!   step is noise), or [`MAX_REJECTIONS`] steps in a row did not lower `E`. With
//!   `extrapolate`, also when the next step's decrease, extrapolated geometrically from the
//!   last two accepted ones (`rel² / prev`), is below the tolerance: for a stage whose tail the
//!   next stage redoes, this saves the linearisation that would only confirm convergence.
//! - `NoConvergence`: the iteration budget ran out.
//! - `NumericalFailure`: the cost at the start or after a linearisation is not finite.
//! - `Cancelled` / `TimeLimit`: checked before every linear solve and trial, so the result is
//!   always the last accepted point.

use super::control::Control;
use super::summary::{Snapshot, Termination};

/// Steps in a row that fail to lower the cost before the loop gives up (converged).
pub const MAX_REJECTIONS: usize = 10;
/// Damping beyond which a step is too small to matter (converged).
const MAX_DAMPING: f64 = 1e16;
/// Damping is never lowered below this.
const MIN_DAMPING: f64 = 1e-15;

/// One LM method: its evaluation and its linear solve (see the module docs).
pub trait LeastSquares {
    /// Evaluate and linearise at the current point; returns the objective (data and priors),
    /// not finite if the evaluation failed.
    fn linearize(&mut self, control: &Control) -> f64;
    /// Solve the damped normal equations at damping `mu` (relative to the method's scaling)
    /// and keep the step; return the decrease of the objective the quadratic model predicts,
    /// or `None` if no step can be formed at this damping.
    fn solve(&mut self, mu: f64, control: &Control) -> Option<f64>;
    /// The objective at the current point moved by the kept step, kept as the pending trial;
    /// `None` if the step leaves the domain (a rho >= 0, an eta <= 0, a degenerate q, a pixel
    /// that would lose its normal or face away) or the evaluation was cancelled.
    fn try_step(&mut self, control: &Control) -> Option<f64>;
    /// Make the pending trial the current point.
    fn accept(&mut self);
    /// The data term of the current point's objective (what records report).
    fn data_cost(&self) -> f64;
    /// The current point (for recorders that keep every iterate, e.g. the benchmark's
    /// re-evaluation on one fixed objective).
    fn snapshot(&self) -> Snapshot;
}

/// The loop's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Iterations at most.
    pub max_iterations: usize,
    /// Stop when an iteration lowers the objective (or is predicted to) by less than this
    /// fraction.
    pub function_tolerance: f64,
    /// Initial damping.
    pub initial_damping: f64,
    /// Also stop on the extrapolated decrease of the next step (see the module docs).
    pub extrapolate: bool,
}

/// How the loop ended.
#[derive(Debug, Clone, PartialEq)]
pub struct LmResult {
    /// Why.
    pub termination: Termination,
    /// The cause in words.
    pub message: String,
    /// Iterations done.
    pub iterations: usize,
    /// The objective at the final (current) point.
    pub cost: f64,
    /// The damping at the end (a next stage on a similar problem may start from it).
    pub damping: f64,
}

/// Run the loop on `method` from its current point. `record(data_cost, iterated, method)` is
/// called at the start (`false`) and after every iteration (`true`).
pub fn minimize(
    method: &mut dyn LeastSquares,
    settings: &Settings,
    control: &Control,
    record: &mut dyn FnMut(f64, bool, &dyn LeastSquares),
) -> LmResult {
    let end = |termination, message: String, iterations, cost, damping| LmResult {
        termination,
        message,
        iterations,
        cost,
        damping,
    };
    // The start is always evaluated, so even a fit cancelled at once reports a finite point.
    let mut cost = method.linearize(control);
    if let Some(stop) = control.stop() {
        return end(
            stop.into(),
            "stopped at the start".into(),
            0,
            cost,
            settings.initial_damping,
        );
    }
    if !cost.is_finite() {
        return end(
            Termination::NumericalFailure,
            "the cost at the start is not finite".into(),
            0,
            cost,
            settings.initial_damping,
        );
    }
    record(method.data_cost(), false, &*method);
    let tol = settings.function_tolerance;
    let mut mu = settings.initial_damping;
    let mut nu = 2.0;
    let mut iterations = 0;
    let mut previous: Option<f64> = None;
    loop {
        if iterations >= settings.max_iterations {
            let why = format!("the iteration budget ({}) ran out", settings.max_iterations);
            return end(Termination::NoConvergence, why, iterations, cost, mu);
        }
        // One iteration: damp until a step lowers the objective.
        let mut decrease = None;
        let mut why_none = String::new();
        // Whether any damping gave a step: none at all is a failure, not convergence.
        let mut solved = false;
        for _ in 0..MAX_REJECTIONS {
            if let Some(stop) = control.stop() {
                return end(
                    stop.into(),
                    "stopped by request".into(),
                    iterations,
                    cost,
                    mu,
                );
            }
            let Some(predicted) = method.solve(mu, control) else {
                why_none = "no damped step could be solved".into();
                (mu, nu) = (mu * nu, nu * 2.0);
                continue;
            };
            solved = true;
            // NaN counts as no decrease.
            let decreases = predicted > tol * cost;
            if !decreases {
                let why = format!(
                    "the model predicts a relative decrease of {:.1e} (< {tol:.0e})",
                    predicted / cost
                );
                return end(Termination::Converged, why, iterations, cost, mu);
            }
            match method.try_step(control) {
                Some(trial) if trial.is_finite() && trial < cost => {
                    let rho = (cost - trial) / predicted;
                    mu =
                        (mu * (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(MIN_DAMPING);
                    nu = 2.0;
                    method.accept();
                    decrease = Some((cost - trial) / cost);
                    cost = trial;
                    break;
                }
                Some(_) => why_none = "no damped step lowers the cost".into(),
                None => why_none = "every damped step left the domain".into(),
            }
            (mu, nu) = (mu * nu, nu * 2.0);
            if mu > MAX_DAMPING {
                break;
            }
        }
        let Some(rel) = decrease else {
            if let Some(stop) = control.stop() {
                return end(
                    stop.into(),
                    "stopped by request".into(),
                    iterations,
                    cost,
                    mu,
                );
            }
            if !solved {
                let why = "no damped step could be solved at any damping: the normal equations \
                           are not finite or not positive definite"
                    .to_string();
                return end(Termination::NumericalFailure, why, iterations, cost, mu);
            }
            return end(Termination::Converged, why_none, iterations, cost, mu);
        };
        iterations += 1;
        record(method.data_cost(), true, &*method);
        if rel < tol {
            let why = format!("the last step lowered the cost by {rel:.1e} (< {tol:.0e})");
            return end(Termination::Converged, why, iterations, cost, mu);
        }
        if let Some(next) = previous
            .filter(|&prev| settings.extrapolate && rel < prev)
            .map(|prev| rel * rel / prev)
        {
            if next < tol {
                let why = format!(
                    "the next step would lower the cost by about {next:.1e} (< {tol:.0e}), \
                     extrapolated from the last two"
                );
                return end(Termination::Converged, why, iterations, cost, mu);
            }
        }
        previous = Some(rel);
        if let Some(stop) = control.stop() {
            return end(
                stop.into(),
                "stopped by request".into(),
                iterations,
                cost,
                mu,
            );
        }
        cost = method.linearize(control);
        if let Some(stop) = control.stop() {
            return end(
                stop.into(),
                "stopped by request".into(),
                iterations,
                cost,
                mu,
            );
        }
        if !cost.is_finite() {
            let why = "the cost became non-finite at an accepted point".into();
            return end(Termination::NumericalFailure, why, iterations, cost, mu);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A small dense least-squares problem `r(x)` with a numerical Jacobian: the gold
    /// standard the shared loop is tested on.
    pub(crate) struct Dense<F: Fn(&[f64]) -> Vec<f64>> {
        pub residual: F,
        pub x: Vec<f64>,
        trial: Vec<f64>,
        step: Vec<f64>,
        jtj: DMatrix<f64>,
        jtr: DVector<f64>,
        pub evaluations: usize,
    }

    impl<F: Fn(&[f64]) -> Vec<f64>> Dense<F> {
        pub(crate) fn new(residual: F, x0: Vec<f64>) -> Self {
            let n = x0.len();
            Dense {
                residual,
                trial: x0.clone(),
                x: x0,
                step: vec![0.0; n],
                jtj: DMatrix::zeros(n, n),
                jtr: DVector::zeros(n),
                evaluations: 0,
            }
        }

        fn cost(&self, x: &[f64]) -> f64 {
            (self.residual)(x).iter().map(|r| r * r).sum()
        }
    }

    impl<F: Fn(&[f64]) -> Vec<f64>> LeastSquares for Dense<F> {
        fn linearize(&mut self, _: &Control) -> f64 {
            self.evaluations += 1;
            let n = self.x.len();
            let r0 = (self.residual)(&self.x);
            let j = DMatrix::from_fn(r0.len(), n, |i, k| {
                let h = 1e-7 * self.x[k].abs().max(1.0);
                let mut p = self.x.clone();
                p[k] += h;
                let mut m = self.x.clone();
                m[k] -= h;
                ((self.residual)(&p)[i] - (self.residual)(&m)[i]) / (2.0 * h)
            });
            let r = DVector::from_vec(r0);
            self.jtj = j.transpose() * &j;
            self.jtr = j.transpose() * &r;
            r.norm_squared()
        }

        fn solve(&mut self, mu: f64, _: &Control) -> Option<f64> {
            let n = self.x.len();
            let mut h = self.jtj.clone();
            let top = (0..n).map(|i| h[(i, i)]).fold(0.0f64, f64::max);
            for i in 0..n {
                h[(i, i)] += mu * self.jtj[(i, i)].max(1e-12 * top).max(1e-300);
            }
            let delta = h.cholesky()?.solve(&(-&self.jtr));
            self.step = delta.iter().copied().collect();
            let pred = -(2.0 * self.jtr.dot(&delta) + delta.dot(&(&self.jtj * &delta)));
            Some(pred)
        }

        fn try_step(&mut self, _: &Control) -> Option<f64> {
            self.evaluations += 1;
            self.trial = self.x.iter().zip(&self.step).map(|(a, b)| a + b).collect();
            Some(self.cost(&self.trial))
        }

        fn accept(&mut self) {
            self.x.clone_from(&self.trial);
        }

        fn data_cost(&self) -> f64 {
            self.cost(&self.x)
        }

        fn snapshot(&self) -> Snapshot {
            Snapshot::default()
        }
    }

    fn settings(max_iterations: usize) -> Settings {
        Settings {
            extrapolate: false,
            max_iterations,
            function_tolerance: 1e-12,
            initial_damping: 1e-3,
        }
    }

    /// Rosenbrock as least squares: a curved valley, minimum 0 at (1, 1).
    #[test]
    fn reaches_the_known_minimum_of_rosenbrock() {
        let mut m = Dense::new(
            |x: &[f64]| vec![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]],
            vec![-1.2, 1.0],
        );
        let mut costs = Vec::new();
        let r = minimize(
            &mut m,
            &settings(200),
            &Control::unlimited(),
            &mut |c, _, _| costs.push(c),
        );
        assert_eq!(r.termination, Termination::Converged, "{r:?}");
        assert!(
            (m.x[0] - 1.0).abs() < 1e-6 && (m.x[1] - 1.0).abs() < 1e-6,
            "{:?}",
            m.x
        );
        assert!(costs.windows(2).all(|w| w[1] < w[0]), "monotone: {costs:?}");
        assert_eq!(costs.len(), r.iterations + 1);
    }

    /// An exponential fit with a non-zero residual at its minimum: the loop ends where the
    /// gradient vanishes, at the least-squares solution of the data.
    #[test]
    fn ends_at_a_stationary_point_with_nonzero_residual() {
        let t: Vec<f64> = (0..12).map(|i| i as f64 * 0.25).collect();
        let y: Vec<f64> = t
            .iter()
            .enumerate()
            .map(|(i, &t)| 2.0 * (-0.7 * t).exp() + if i % 2 == 0 { 0.05 } else { -0.04 })
            .collect();
        let res = move |x: &[f64]| -> Vec<f64> {
            t.iter()
                .zip(&y)
                .map(|(&t, &y)| x[0] * (x[1] * t).exp() - y)
                .collect()
        };
        let mut m = Dense::new(res, vec![1.0, 0.0]);
        let r = minimize(
            &mut m,
            &settings(100),
            &Control::unlimited(),
            &mut |_, _, _| {},
        );
        assert_eq!(r.termination, Termination::Converged, "{r:?}");
        let cost = m.data_cost();
        assert!(cost > 1e-3, "the data has a residual: {cost}");
        // The gradient at the end is zero (relative to the cost's scale).
        m.linearize(&Control::unlimited());
        assert!(m.jtr.amax() < 1e-6, "gradient {:?}", m.jtr);
        assert!(
            (m.x[0] - 2.0).abs() < 0.05 && (m.x[1] + 0.7).abs() < 0.05,
            "{:?}",
            m.x
        );
    }

    /// The extrapolated stop saves the confirming linearisation of a loose stage and ends
    /// where the plain stop would, to the tolerance: on an exponential fit with a large
    /// residual (Gauss-Newton converges linearly there), the same tolerance with and without.
    #[test]
    fn the_extrapolated_stop_ends_earlier_at_the_same_cost() {
        let t: Vec<f64> = (0..16).map(|i| i as f64 * 0.25).collect();
        let y: Vec<f64> = t
            .iter()
            .enumerate()
            .map(|(i, &t)| 2.0 * (-0.7 * t).exp() + if i % 2 == 0 { 0.4 } else { -0.3 })
            .collect();
        let res = move |x: &[f64]| -> Vec<f64> {
            t.iter()
                .zip(&y)
                .map(|(&t, &y)| x[0] * (x[1] * t).exp() - y)
                .collect()
        };
        let (tol, x0) = (1e-3, vec![10.0, 2.0]);
        let run = |extrapolate: bool| {
            let mut m = Dense::new(res.clone(), x0.clone());
            let s = Settings {
                extrapolate,
                function_tolerance: tol,
                ..settings(100)
            };
            let r = minimize(&mut m, &s, &Control::unlimited(), &mut |_, _, _| {});
            (r, m.data_cost(), m.evaluations)
        };
        let (plain, plain_cost, plain_evaluations) = run(false);
        let (early, early_cost, early_evaluations) = run(true);
        println!("plain {plain:?}\nextrapolated {early:?}");
        assert_eq!(early.termination, Termination::Converged, "{early:?}");
        assert!(early.message.contains("extrapolated"), "{}", early.message);
        // Measured: both take 13 steps; the plain stop then linearises once more to learn
        // that the next would predict 5.7e-5.
        assert!(
            early.iterations <= plain.iterations,
            "{early:?} vs {plain:?}"
        );
        assert!(
            early_evaluations < plain_evaluations,
            "{early_evaluations} vs {plain_evaluations}"
        );
        assert!(
            (early_cost - plain_cost) / plain_cost < 3.0 * tol,
            "{early_cost} vs {plain_cost}"
        );
    }

    #[test]
    fn budget_cancel_and_non_finite_start_are_reported() {
        let rosen = |x: &[f64]| vec![10.0 * (x[1] - x[0] * x[0]), 1.0 - x[0]];
        let mut m = Dense::new(rosen, vec![-1.2, 1.0]);
        let r = minimize(
            &mut m,
            &settings(2),
            &Control::unlimited(),
            &mut |_, _, _| {},
        );
        assert_eq!(
            (r.termination, r.iterations),
            (Termination::NoConvergence, 2)
        );
        let control = Control::unlimited();
        control.cancel().cancel();
        let r = minimize(&mut m, &settings(100), &control, &mut |_, _, _| {});
        assert_eq!((r.termination, r.iterations), (Termination::Cancelled, 0));
        let mut bad = Dense::new(|_: &[f64]| vec![f64::NAN], vec![0.0]);
        let r = minimize(
            &mut bad,
            &settings(100),
            &Control::unlimited(),
            &mut |_, _, _| {},
        );
        assert_eq!(r.termination, Termination::NumericalFailure);
        assert!(r.message.contains("not finite"), "{}", r.message);
    }
}
