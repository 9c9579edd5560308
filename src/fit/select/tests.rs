//! The expectations of issue 14's model selection, on the fixture's sphere (exact shape,
//! 102 frames at three heights, sigma 2): a matte scene gets no specular basis, two glazes get
//! two, exact data are not refitted, lamps that are off are, and one lamp height frees no
//! intensity.

use nalgebra::Vector3;

use super::*;
use crate::fit::fixture::{sphere, SphereSpec, Synthetic};
use crate::fit::minimize::Silent;
use crate::fit::observations::retain_usable;
use crate::fit::strategy::Anchor;

/// The fixture's small sphere with the paper's lamp density: 3 heights x 34 positions.
fn scene(seed: u64) -> SphereSpec {
    SphereSpec {
        per_ring: 34,
        ..SphereSpec::small(seed)
    }
}

/// `--estimate auto` on `obs` (the fixture's maps, `in_force`), no shadows (a sphere casts
/// none), within a finite budget per fit.
fn select(obs: &Observations, s: &Synthetic, in_force: Calibration) -> Selected {
    let options = FitOptions {
        images: false,
        shadows: false,
        max_iterations: 80,
        ..FitOptions::default()
    };
    let input = Input {
        observations: obs,
        maps: &s.maps,
        in_force,
        anchor: Anchor::Range,
        warm: None,
    };
    let selected = fit(&input, &options, &mut Silent, &Control::unlimited()).expect("selection");
    let m = &selected.selection;
    for (i, c) in m.candidates.iter().enumerate() {
        println!(
            "{}{i} {:<6} {:?} {} {:?}: held-out {:?} over {}, {} parameters, rms {:.3}",
            if m.chosen.index == Some(i) { '*' } else { ' ' },
            c.stage,
            c.groups,
            c.specular_bases,
            c.terms,
            c.heldout_rms,
            c.heldout_observations,
            c.parameters,
            c.rms
        );
    }
    println!("chosen: {:?}: {}", m.chosen.estimate, m.chosen.why);
    assert!(
        m.candidates.iter().all(|c| c.heldout_rms.is_some()),
        "{m:?}"
    );
    assert!(m.held_out_frames.len() <= obs.frames.len() / SELECT_EVERY);
    selected
}

/// The fixture's lights moved by `offset`, observations selected under them (as the loader
/// selects under the commanded lights).
fn commanded_off(s: &Synthetic, offset: Vector3<f64>) -> Observations {
    let mut obs = s.observations.clone();
    for fr in &mut obs.frames {
        fr.light.position += offset;
    }
    retain_usable(&obs).0
}

/// The worst distance (mm) of a fit's lights from the fixture's true ones.
fn worst_light_mm(fitted: &Fitted, s: &Synthetic) -> f64 {
    fitted
        .observations
        .frames
        .iter()
        .zip(&s.observations.frames)
        .map(|(a, b)| (a.light.position - b.light.position).norm())
        .fold(0.0, f64::max)
}

#[test]
fn a_matte_scene_gets_no_specular_basis() {
    let s = sphere(&SphereSpec {
        specular: 0,
        ..scene(41)
    });
    let chosen = select(&s.observations, &s, Calibration::IDENTITY);
    assert_eq!(chosen.selection.chosen.specular_bases, 0);
    assert_eq!(
        chosen.fitted.solution.set.len(),
        3,
        "three diffuse bases only"
    );
    assert!(
        chosen.fitted.summary.rms < 1.05 * s.sigma,
        "{:?}",
        chosen.fitted.summary
    );
}

#[test]
fn the_two_glaze_scene_gets_two_specular_bases() {
    let s = sphere(&SphereSpec {
        specular: 2,
        ..scene(42)
    });
    let chosen = select(&s.observations, &s, Calibration::IDENTITY);
    let m = &chosen.selection;
    assert_eq!(m.chosen.specular_bases, 2, "{}", m.chosen.why);
    // One lobe for two glazes is clearly worse on the held-out frames, a third buys nothing.
    let bases: Vec<&CandidateReport> = m.candidates.iter().filter(|c| c.stage == "bases").collect();
    let rms = |b: usize| {
        bases
            .iter()
            .find(|c| c.specular_bases == b)
            .and_then(|c| c.heldout_rms)
    };
    let (one, two) = (rms(1).expect("one lobe tried"), rms(2).expect("two tried"));
    assert!(one > two * (1.0 + TOLERANCE), "one lobe {one}, two {two}");
    let mut rhos: Vec<f64> = chosen.fitted.solution.set.bases[3..]
        .iter()
        .map(|b| b.rho)
        .collect();
    rhos.sort_by(f64::total_cmp);
    println!("fitted rho {rhos:?} (truth -150, -45)");
    assert!((rhos[0] + 150.0).abs() < 0.05 * 150.0 && (rhos[1] + 45.0).abs() < 0.05 * 45.0);
}

#[test]
fn exact_range_and_calibration_are_not_refitted() {
    let s = sphere(&scene(43));
    let chosen = select(&s.observations, &s, Calibration::IDENTITY);
    let m = &chosen.selection;
    assert_eq!(m.chosen.estimate, Estimate::Reflectance, "{}", m.chosen.why);
    assert_eq!(chosen.fitted.groups, vec!["reflection", "weights"]);
    assert_eq!(m.chosen.specular_bases, 1);
    // The refits were tried, and did not predict the held-out frames better.
    let groups: Vec<&CandidateReport> = m
        .candidates
        .iter()
        .filter(|c| c.stage == "groups")
        .collect();
    assert_eq!(groups.len(), 3);
    let plain = groups[0].heldout_rms.expect("scored");
    for g in &groups[1..] {
        assert!(
            g.heldout_rms.expect("scored") > plain * (1.0 - TOLERANCE),
            "{g:?}"
        );
    }
    assert!(chosen.fitted.summary.rms < 1.05 * s.sigma);
}

#[test]
fn lamps_that_are_off_are_refitted() {
    let s = sphere(&scene(44));
    let obs = commanded_off(&s, Vector3::new(12.0, -9.0, 8.0));
    let chosen = select(&obs, &s, Calibration::IDENTITY);
    let m = &chosen.selection;
    assert!(
        m.chosen.groups.contains(&"light_position"),
        "{}",
        m.chosen.why
    );
    let worst = worst_light_mm(&chosen.fitted, &s);
    println!("lights {worst:.3} mm from the truth (commanded 17 mm off)");
    assert!(worst < 2.0, "{worst} mm");
}

#[test]
fn a_single_height_session_does_not_free_eta() {
    let s = sphere(&SphereSpec {
        lamp_heights: vec![200.0],
        per_ring: 40,
        ..scene(45)
    });
    let obs = commanded_off(&s, Vector3::new(6.0, -5.0, 4.0));
    let mut in_force = Calibration::IDENTITY;
    in_force.eta = [1.3; crate::geometry::calibration::HEIGHTS];
    let chosen = select(&obs, &s, in_force);
    let m = &chosen.selection;
    assert!(
        m.candidates
            .iter()
            .all(|c| !c.groups.contains(&"light_intensity")),
        "{m:?}"
    );
    assert!(!m.chosen.groups.contains(&"light_intensity"));
    assert_eq!(
        chosen.fitted.calibration.eta, in_force.eta,
        "no eta is fitted"
    );
}

/// A cancel raised during the selection ends it at once: the candidate being fitted is the
/// result, marked `Cancelled`, and the report says the selection did not finish.
#[test]
fn a_cancelled_selection_returns_its_candidate_marked_cancelled() {
    let s = sphere(&scene(46));
    let cancel = crate::fit::minimize::Cancel::new();
    cancel.cancel();
    let options = FitOptions {
        images: false,
        shadows: false,
        ..FitOptions::default()
    };
    let input = Input {
        observations: &s.observations,
        maps: &s.maps,
        in_force: Calibration::IDENTITY,
        anchor: Anchor::Range,
        warm: None,
    };
    let selected = fit(&input, &options, &mut Silent, &Control::new(cancel)).expect("selection");
    assert_eq!(selected.fitted.summary.termination, Termination::Cancelled);
    let m = &selected.selection;
    assert_eq!(m.chosen.index, None);
    assert!(m.chosen.why.starts_with("cancelled"), "{}", m.chosen.why);
    assert_eq!(m.candidates.len(), 1, "{m:?}");
    assert_eq!(m.candidates[0].stage, "cancelled");
}
