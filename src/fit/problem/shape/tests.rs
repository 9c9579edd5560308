use super::*;
use crate::fit::fixture::{sphere, SphereSpec, Synthetic};
use crate::geometry::Falloff;

fn scene() -> Synthetic {
    sphere(&SphereSpec {
        per_ring: 6,
        ..SphereSpec::small(5)
    })
}

/// Every node a little off the range map (a bumpy shape), deterministic.
fn bumpy(lambda: &mut [f64]) {
    for (i, l) in lambda.iter_mut().enumerate() {
        *l += 0.3 * ((i as f64) * 0.7).sin();
    }
}

/// The assembled gradient half `Jᵀr` of a projected pass is half the gradient of E with the
/// weights held at eq 7's values, in every node and global; `H_λλ` is symmetric.
#[test]
fn assembled_gradient_matches_central_differences() {
    let s = scene();
    let obs = interior(&s.observations);
    let problem = ShapeProblem::new(&obs, &s.maps, &Calibration::IDENTITY).expect("problem");
    let mut lambda = problem.lambda_from(&s.maps).expect("range");
    bumpy(&mut lambda);
    let mut set = s.truth.clone();
    set.bases[3].rho = -38.0;
    let mut calib = Calibration::IDENTITY;
    calib.q = [1.002, 0.004, -0.003, 0.006];
    calib.t = [3.0, -2.0, 4.0];
    for &h in problem.block.free_heights() {
        calib.eta[h] = 1.0 + 0.03 * h as f64;
    }
    let (np, n) = (obs.pixel_count(), set.len());
    let k = problem.globals(&set);
    let mode = Weights::Projected { jacobian: true };
    let mut blocks = vec![0.0; np * ShapeProblem::stride(mode, n, k)];
    let mut w = vec![0.0; np * n];
    let mut st = vec![SolveStatus::default(); np];
    let pass = problem.pass(
        &set,
        &calib,
        &lambda,
        mode,
        &vec![0.0; np * n],
        &mut w,
        &mut st,
        &mut blocks,
    );
    assert_eq!(pass.invalid, 0);
    let sys = problem.assemble(k, &pass, &blocks);
    let cost = |set: &BasisSet, calib: &Calibration, lambda: &[f64]| {
        let mut scratch = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        problem
            .pass(
                set,
                calib,
                lambda,
                Weights::Fixed { gradient: false },
                &w,
                &mut scratch,
                &mut st,
                &mut [],
            )
            .cost
    };
    assert!((cost(&set, &calib, &lambda) - pass.cost).abs() < 1e-9 * pass.cost);
    let nn = problem.nodes();
    for a in (0..nn).step_by(nn / 23) {
        let h = 1e-4;
        let (mut plus, mut minus) = (lambda.clone(), lambda.clone());
        plus[a] += h;
        minus[a] -= h;
        let fd = (cost(&set, &calib, &plus) - cost(&set, &calib, &minus)) / (2.0 * h);
        let got = 2.0 * sys.g[a];
        assert!(
            (got - fd).abs() < 1e-4 * fd.abs() + 1e-7 * pass.cost,
            "dE/dlambda[{a}]: {got} vs {fd}"
        );
    }
    let x = problem.block.pack(&set, &calib);
    assert_eq!(x.len(), k);
    for j in 0..k {
        let h = 1e-6 * x[j].abs().max(1.0);
        let (mut plus, mut minus) = (x.clone(), x.clone());
        plus[j] += h;
        minus[j] -= h;
        let (sp, cp) = problem.block.unpack(&set, &calib, &plus);
        let (sm, cm) = problem.block.unpack(&set, &calib, &minus);
        let fd = (cost(&sp, &cp, &lambda) - cost(&sm, &cm, &lambda)) / (2.0 * h);
        let got = 2.0 * sys.g[nn + j];
        assert!(
            (got - fd).abs() < 1e-4 * fd.abs() + 1e-7 * pass.cost,
            "dE/dglobal[{j}]: {got} vs {fd}"
        );
    }
    let (offsets, cols) = (&problem.pattern().row_offsets, &problem.pattern().cols);
    for a in 0..nn {
        for pos in offsets[a] as usize..offsets[a + 1] as usize {
            let b = cols[pos] as usize;
            let back = cols[offsets[b] as usize..offsets[b + 1] as usize]
                .binary_search(&(a as u32))
                .expect("symmetric pattern");
            let v = sys.vals[offsets[b] as usize + back];
            assert!((v - sys.vals[pos]).abs() <= 1e-9 * sys.vals[pos].abs().max(1e-9));
        }
        assert!(offsets[a + 1] - offsets[a] <= 13);
    }
}

/// The scale gauge is exact: scaling about the camera leaves the cost unchanged, with and
/// without fall-off (with it, `eta` takes the `c²`).
#[test]
fn scale_gauge_leaves_the_cost_unchanged() {
    for falloff in [Falloff::InverseSquare, Falloff::None] {
        scale_gauge_leaves_the_cost_unchanged_under(falloff);
    }
}

fn scale_gauge_leaves_the_cost_unchanged_under(falloff: Falloff) {
    let s = scene();
    let obs = interior(&s.observations);
    let problem = ShapeProblem::new(&obs, &s.maps, &Calibration::IDENTITY).expect("problem");
    let mut lambda = problem.lambda_from(&s.maps).expect("range");
    bumpy(&mut lambda);
    let set = s.truth.clone();
    let mut calib = Calibration::IDENTITY.with_falloff(falloff);
    calib.t = [3.0, -2.0, 4.0];
    let (np, n) = (obs.pixel_count(), set.len());
    let cost = |calib: &Calibration, lambda: &[f64]| {
        let mut w = vec![0.0; np * n];
        let mut st = vec![SolveStatus::default(); np];
        problem
            .pass(
                &set,
                calib,
                lambda,
                Weights::Projected { jacobian: false },
                &vec![0.0; np * n],
                &mut w,
                &mut st,
                &mut [],
            )
            .cost
    };
    let before = cost(&calib, &lambda);
    let mean = lambda.iter().sum::<f64>() / lambda.len() as f64;
    crate::fit::gauge::scene_scale(problem.centre(), 1.05 * mean, &mut lambda, &mut calib);
    let after = cost(&calib, &lambda);
    let mean_after = lambda.iter().sum::<f64>() / lambda.len() as f64;
    assert!((mean_after / mean - 1.05).abs() < 1e-12);
    assert!(
        (after - before).abs() < 1e-9 * before,
        "{falloff:?}: {before} vs {after}"
    );
    let eta_scale = if falloff.is_on() { 1.05 * 1.05 } else { 1.0 };
    assert!((calib.eta[0] - eta_scale).abs() < 1e-9, "{:?}", calib.eta);
}
