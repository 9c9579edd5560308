//! Observation weights against their meaning: in every pass, an observation of weight 2 sums
//! exactly like the same observation present twice (the gold standard of the weighted
//! objective `sum w_k |r_k|²`), and a weight-1 list is the unweighted fit.

use super::*;
use crate::fit::fixture::{sphere, SphereSpec};
use crate::fit::linear::SolveStatus;
use crate::fit::observations::Observations;
use crate::geometry::Calibration;

/// `obs` with every third observation weighted 2, and `obs` with those listed twice.
fn weighted_and_duplicated(obs: &Observations) -> (Observations, Observations) {
    let mut weighted = obs.clone();
    weighted.weight = (0..obs.len())
        .map(|k| if k % 3 == 0 { 2.0 } else { 1.0 })
        .collect();
    let mut dup = obs.clone();
    dup.offsets = vec![0];
    dup.frame_of.clear();
    dup.rgb.clear();
    for p in 0..obs.pixel_count() {
        for k in obs.range(p) {
            for _ in 0..(if k % 3 == 0 { 2 } else { 1 }) {
                dup.frame_of.push(obs.frame_of[k]);
                dup.rgb.push(obs.rgb[k]);
            }
        }
        dup.offsets.push(dup.frame_of.len() as u32);
    }
    (weighted, dup)
}

fn close(a: &[f64], b: &[f64], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let scale = a
        .iter()
        .chain(b)
        .fold(0.0f64, |m, v| m.max(v.abs()))
        .max(1e-300);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= 1e-9 * scale, "{what}[{i}]: {x} vs {y}");
    }
}

fn scene() -> crate::fit::fixture::Synthetic {
    sphere(&SphereSpec {
        per_ring: 6,
        ..SphereSpec::small(4)
    })
}

#[test]
fn a_weight_of_two_is_the_observation_twice_in_the_reflectance_pass() {
    let s = scene();
    let (weighted, dup) = weighted_and_duplicated(&s.observations);
    let mut set = s.truth.clone();
    set.bases[3].rho = -30.0;
    let set = set.anchored();
    let run = |obs: &Observations| {
        let shading = ShadingTable::new(obs);
        let problem = ReflectanceProblem {
            obs,
            shading: &shading,
        };
        let (np, n) = (obs.pixel_count(), set.len());
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        let r = problem.pass(&set, Mode::Projected, &s.truth_weights, &mut w, &mut st);
        (r, w)
    };
    let ((a, wa), (b, wb)) = (run(&weighted), run(&dup));
    close(&[a.cost, a.penalty], &[b.cost, b.penalty], "cost");
    close(&a.jtj, &b.jtj, "JᵀJ");
    close(&a.jtr, &b.jtr, "Jᵀr");
    close(&wa, &wb, "eq 7 weights");
}

#[test]
fn a_weight_of_two_is_the_observation_twice_in_the_calibration_pass() {
    let s = scene();
    let (weighted, dup) = weighted_and_duplicated(&s.observations);
    let mut calib = Calibration::IDENTITY;
    calib.t = [3.0, -2.0, 1.0];
    let set = s.truth.anchored();
    let run = |obs: &Observations| {
        let problem = CalibrationProblem::new(obs, &Calibration::IDENTITY).expect("problem");
        let (np, n) = (obs.pixel_count(), set.len());
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        problem.pass(&set, &calib, true, &s.truth_weights, &mut w, &mut st)
    };
    let (a, b) = (run(&weighted), run(&dup));
    close(&[a.cost], &[b.cost], "cost");
    close(&a.jtj, &b.jtj, "JᵀJ");
    close(&a.jtr, &b.jtr, "Jᵀr");
}

#[test]
fn a_weight_of_two_is_the_observation_twice_in_the_shape_pass() {
    let s = scene();
    let (weighted, dup) = weighted_and_duplicated(&interior(&s.observations));
    let mut calib = Calibration::IDENTITY;
    calib.t = [3.0, -2.0, 1.0];
    let set = s.truth.anchored();
    let run = |obs: &Observations| {
        let problem = ShapeProblem::new(obs, &s.maps, &Calibration::IDENTITY).expect("problem");
        let mut lambda = problem.lambda_from(&s.maps).expect("range");
        for (i, l) in lambda.iter_mut().enumerate() {
            *l += 0.05 * ((i as f64) * 0.7).sin();
        }
        let (np, n) = (obs.pixel_count(), set.len());
        let k = problem.globals(&set);
        let mode = Weights::Projected { jacobian: true };
        let mut blocks = vec![0.0; np * ShapeProblem::stride(mode, n, k)];
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        let w0 = vec![0.5; np * n];
        let pass = problem.pass(
            &set,
            &calib,
            &lambda,
            mode,
            &w0,
            &mut w,
            &mut st,
            &mut blocks,
        );
        (pass, blocks, w)
    };
    let ((a, ba, wa), (b, bb, wb)) = (run(&weighted), run(&dup));
    close(&[a.cost, a.penalty], &[b.cost, b.penalty], "cost");
    close(&a.hgg, &b.hgg, "H_gg");
    close(&a.gg, &b.gg, "g_g");
    close(&ba, &bb, "per-pixel blocks");
    close(&wa, &wb, "eq 7 weights");
}
