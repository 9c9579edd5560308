//! The hard cases of issue 14: each a synthetic scene with a stated expectation, checked
//! against its truth (the fit converges, then within stated tolerances) or against a precise
//! diagnosis (a [`Termination`] and a message naming the cause, or a load error naming the
//! field). In every one: nothing NaN, no silent divergence, no endless loop (every fit runs
//! under a finite budget and must end within it). The scenes are tiny: the whole module runs
//! in seconds in the debug profile.
//!
//! Cases also covered elsewhere are referenced from the test nearest to them.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use nalgebra::Vector3;

use super::fixture::{sphere, sphere_with_range, SphereSpec, Synthetic};
use super::minimize::{Control, Recorder, Silent, Termination};
use super::observations::{retain_usable, Observations, ShapeMaps};
use super::options::{Estimate, FitOptions};
use super::strategy::{fit, Anchor, Fitted, Input};
use super::FitError;
use crate::geometry::Calibration;

/// The iteration budget of every fit here: generous for these scenes, and what bounds them.
const BUDGET: usize = 60;

/// The fixture's sphere, smaller than [`SphereSpec::small`] (about 700 pixels).
fn tiny(seed: u64) -> SphereSpec {
    SphereSpec {
        width: 40,
        height: 40,
        focal: 90.0,
        per_ring: 12,
        ..SphereSpec::small(seed)
    }
}

/// Fit `obs` (over `maps`, calibration in force `in_force`) as `estimate` says, no shadows,
/// no images, within [`BUDGET`].
fn run(
    obs: &Observations,
    maps: &ShapeMaps,
    in_force: Calibration,
    estimate: Estimate,
) -> Result<Fitted, FitError> {
    let options = FitOptions {
        estimate,
        images: false,
        shadows: false,
        max_iterations: BUDGET,
        ..FitOptions::default()
    };
    let input = Input {
        observations: obs,
        maps,
        in_force,
        anchor: Anchor::Range,
        warm: None,
    };
    let mut silent = Silent;
    let mut rec = Recorder::new(&mut silent);
    fit(&input, &options, &mut rec, &Control::unlimited())
}

/// The invariants of every hard case: a named termination within the budget, every number
/// finite (RMS, history, weights, bases, calibration, lights).
fn assert_sane(f: &Fitted) {
    let s = &f.summary;
    assert!(!s.message.is_empty(), "{s:?}");
    assert!(s.iterations <= BUDGET, "{} iterations", s.iterations);
    assert!(s.rms.is_finite() && s.rms_initial.is_finite(), "{s:?}");
    assert!(s.history.iter().all(|r| r.rms.is_finite()), "{s:?}");
    assert!(f.solution.weights.iter().all(|w| w.is_finite()));
    assert!(f.solution.set.theta().iter().all(|x| x.is_finite()));
    let c = &f.calibration;
    assert!(c.q.iter().chain(&c.t).chain(&c.eta).all(|x| x.is_finite()));
    assert!(f
        .observations
        .frames
        .iter()
        .all(|fr| fr.light.position.iter().all(|x| x.is_finite())));
}

/// Relative error of the first specular basis' `rho`.
fn rho_error(f: &Fitted, truth: &Synthetic) -> f64 {
    let (got, want) = (f.solution.set.bases[3].rho, truth.truth.bases[3].rho);
    ((got - want) / want).abs()
}

/// Angle (degrees) between the first specular colours' directions (the colour gauge scales a
/// basis, so its direction is what the data fix).
fn specular_colour_error_deg(f: &Fitted, truth: &Synthetic) -> f64 {
    let (a, b) = (
        f.solution.set.bases[3].specular,
        truth.truth.bases[3].specular,
    );
    (a.dot(&b) / (a.norm() * b.norm()))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Each kept pixel's normal error (degrees) against the sphere's (centred at the origin).
fn normal_errors_deg(obs: &Observations) -> Vec<f64> {
    obs.pixels
        .iter()
        .map(|p| {
            let n = p.point.x.normalize();
            p.point.n.dot(&n).clamp(-1.0, 1.0).acos().to_degrees()
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    assert!(!v.is_empty(), "median of nothing");
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The worst distance (mm) between the fitted lights and the true ones, frame by frame.
fn worst_light_mm(f: &Fitted, truth: &Observations) -> f64 {
    assert_eq!(f.observations.frames.len(), truth.frames.len());
    f.observations
        .frames
        .iter()
        .zip(&truth.frames)
        .map(|(a, b)| (a.light.position - b.light.position).norm())
        .fold(0.0, f64::max)
}

/// The RMS the noise alone gives (sigma per channel).
fn noise_rms(s: &Synthetic) -> f64 {
    s.sigma
}

/// Grazing views near the silhouette (cos γ → 0). No observation seen at cos γ ≤ 0.1 (by the range map's normal) is
/// kept; the kept rim (cos γ < 0.35) is fitted with its
/// shape and lights free, and its normals stay within 5 degrees (median; measured 3.7) of the sphere's.
#[test]
fn grazing_views_near_the_silhouette_are_left_out_or_fitted() {
    let s = sphere(&tiny(21));
    let obs = &s.observations;
    let view = |p: &super::Pixel| {
        let pt = &p.point;
        (pt.camera - pt.x).normalize().dot(&pt.x.normalize())
    };
    // The selection rule sees the range map's normals (one-sided at the rim).
    let least = obs
        .pixels
        .iter()
        .map(|p| (p.point.camera - p.point.x).normalize().dot(&p.point.n))
        .fold(1.0, f64::min);
    assert!(least > 0.1, "a kept pixel at cos gamma {least}");
    let f = run(obs, &s.maps, Calibration::IDENTITY, Estimate::Full).expect("fit");
    assert_sane(&f);
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    let rim: Vec<f64> = f
        .observations
        .pixels
        .iter()
        .zip(normal_errors_deg(&f.observations))
        .filter(|(p, _)| view(p) < 0.35)
        .map(|(_, e)| e)
        .collect();
    let (n, med) = (rim.len(), median(rim));
    println!(
        "grazing: least kept cos gamma {least:.3}, {n} rim pixels' normals median {med:.3} \
         deg, rms {:.3}",
        f.summary.rms
    );
    assert!(n >= 10, "{n} rim pixels");
    assert!(med < 5.0, "rim normals median {med} deg");
    assert!(f.summary.rms < 1.1 * noise_rms(&s), "{:?}", f.summary);
}

/// Lamps below the surface tangent (unlit): a ring far below the equator lights only the
/// lower part of the sphere, and a height whose two lamps are behind the object lights
/// nothing. The unlit pairs are excluded (counted), the unlit height's `eta` has no data and
/// must stay at its value in force, and the rest is fitted to the truth.
#[test]
fn lamps_below_the_surface_tangent_are_excluded_and_their_eta_held() {
    let ring = |h: usize, z: f64| {
        (0..8).map(move |k| {
            let a = (-70.0 + 20.0 * k as f64).to_radians();
            (h, Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), z))
        })
    };
    let mut lights: Vec<_> = ring(0, 0.0).chain(ring(1, -900.0)).collect();
    lights.push((2, Vector3::new(-600.0, 60.0, 0.0)));
    lights.push((2, Vector3::new(-600.0, -60.0, 100.0)));
    let s = sphere(&SphereSpec {
        lights: Some(lights),
        ..tiny(22)
    });
    let obs = &s.observations;
    let per_frame = |f: usize| obs.frame_of.iter().filter(|&&x| x as usize == f).count();
    assert_eq!((per_frame(16), per_frame(17)), (0, 0), "behind the object");
    let below: usize = (8..16).map(per_frame).sum();
    let front: usize = (0..8).map(per_frame).sum();
    assert!(
        below > 0 && below < front,
        "the low ring lights part of the sphere: {below} vs {front}"
    );
    assert!(obs.counts.unusable_observations > 16 * obs.pixel_count() / 4);
    let mut in_force = Calibration::IDENTITY;
    in_force.eta[2] = 0.7;
    let f = run(obs, &s.maps, in_force, Estimate::Calibration).expect("fit");
    assert_sane(&f);
    println!(
        "unlit: {} unusable pairs, low ring {below} observations; {:?}: {}; eta {:?}, lights \
         {:.3} mm, rho {:.4}",
        obs.counts.unusable_observations,
        f.summary.termination,
        f.summary.message,
        f.calibration.eta,
        worst_light_mm(&f, obs),
        rho_error(&f, &s)
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert_eq!(
        f.calibration.eta[2], 0.7,
        "an unlit height's eta is not invented"
    );
    assert!(
        (f.calibration.eta[1] - 1.0).abs() < 0.02,
        "{:?}",
        f.calibration.eta
    );
    assert!(rho_error(&f, &s) < 0.03);
}

/// Saturated highlights: at 2.5 times the exposure the highlights clip at 255. The clipped
/// observations are excluded (counted, never fitted as values), and the lobe is still pinned
/// by the samples around each clipped core: `rho` within 3%, the specular colour within 1
/// degree. (On disk, with a bracket that recovers them:
/// `fit::tests::a_bracket_recovers_the_highlights_a_single_exposure_clips`.)
#[test]
fn saturated_highlights_are_excluded_and_the_lobe_still_fitted() {
    let s = sphere(&SphereSpec {
        gain: 2.5,
        ..tiny(23)
    });
    let obs = &s.observations;
    let saturated = obs.counts.saturated_observations;
    assert!(saturated > obs.len() / 50, "{:?}", obs.counts);
    assert!(obs.rgb.iter().flatten().all(|&c| c < 255.0));
    let f = run(obs, &s.maps, Calibration::IDENTITY, Estimate::Reflectance).expect("fit");
    assert_sane(&f);
    let (rho, colour) = (rho_error(&f, &s), specular_colour_error_deg(&f, &s));
    println!(
        "saturated: {saturated} of {} clipped; {:?}; rho {rho:.4}, colour {colour:.3} deg, rms {:.3}",
        saturated + obs.len(),
        f.summary.termination,
        f.summary.rms
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(rho < 0.03, "rho off by {rho}");
    assert!(colour < 1.0, "specular colour off by {colour} deg");
}

/// Pixels lit by three lamps or fewer: with three lamps in all, most pixels have 1-3
/// observations for 4 weights (eq 7 rank-deficient where fewer than two light them). Every
/// such pixel is regularised, held or bound by the weights' prior (counted), never NaN; the fit converges and explains its
/// samples to the noise. (The reflectance minimisers alone on a 4-lamp ring:
/// `fit::tests::rank_deficient_pixels_stay_finite_and_are_counted`.)
#[test]
fn pixels_lit_by_three_lamps_or_fewer_are_regularised_and_finite() {
    let lights = [-50.0f64, 0.0, 50.0]
        .iter()
        .map(|a| {
            let a = a.to_radians();
            (0, Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), 150.0))
        })
        .collect();
    let s = sphere(&SphereSpec {
        lights: Some(lights),
        ..tiny(24)
    });
    let obs = &s.observations;
    let few = (0..obs.pixel_count())
        .filter(|&p| obs.range(p).len() < 2)
        .count();
    assert!(few > 0, "some pixels are lit by one lamp");
    for estimate in [Estimate::Reflectance, Estimate::Calibration] {
        let f = run(obs, &s.maps, Calibration::IDENTITY, estimate).expect("fit");
        assert_sane(&f);
        let sum = &f.summary;
        println!(
            "three lamps ({estimate:?}): {few} pixels with one sample; {:?}: {}; {} regularised, \
             {} held; rms {:.3}",
            sum.termination, sum.message, sum.regularised_pixels, sum.held_pixels, sum.rms
        );
        assert!(matches!(sum.termination, Termination::Converged), "{sum:?}");
        // From the second round the weights' prior binds where eq 7 was rank-deficient.
        let fo = &f.observations;
        let bound = fo.weight_prior.as_ref().map_or(0, |prior| {
            (0..fo.pixel_count())
                .filter(|&p| prior.binds(fo, p))
                .count()
        });
        assert!(
            sum.regularised_pixels + sum.held_pixels + bound >= few,
            "{bound} bound by the prior; {sum:?}"
        );
        assert!(sum.rms < 1.05 * noise_rms(&s), "{sum:?}");
        let top = s.truth_weights.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        let wmax = f
            .solution
            .weights
            .iter()
            .fold(0.0f64, |a, b| a.max(b.abs()));
        assert!(wmax < 100.0 * top, "weights blew up: {wmax} vs {top}");
    }
}

/// A texture-less object (one albedo and one specular weight everywhere): nothing in the
/// images varies but the shading. The fit converges; the fitted weights are one colour
/// (their spread under 2% of their median), `rho` within 2%, normals within 0.5 degrees.
#[test]
fn a_texture_less_object_is_fitted() {
    let s = sphere(&SphereSpec {
        uniform: true,
        ..tiny(25)
    });
    let f = run(
        &s.observations,
        &s.maps,
        Calibration::IDENTITY,
        Estimate::Full,
    )
    .expect("fit");
    assert_sane(&f);
    let n = f.solution.set.len();
    let spread = (0..3)
        .map(|m| {
            let w: Vec<f64> = f
                .solution
                .weights
                .iter()
                .skip(m)
                .step_by(n)
                .copied()
                .collect();
            let med = median(w.clone());
            median(w.iter().map(|x| (x / med - 1.0).abs()).collect())
        })
        .fold(0.0f64, f64::max);
    let normals = median(normal_errors_deg(&f.observations));
    println!(
        "texture-less: {:?}: {}; albedo spread {spread:.4}, rho {:.4}, normals {normals:.3} deg",
        f.summary.termination,
        f.summary.message,
        rho_error(&f, &s)
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(spread < 0.02, "albedo spread {spread}");
    assert!(rho_error(&f, &s) < 0.02);
    assert!(normals < 0.5, "normals {normals} deg");
}

/// Fit the small sphere whose glaze has `rho`, from the generic start (ρ = −10) or, with
/// `from_truth`, from the true bases; its relative `rho` error, colour error and RMS.
fn lobe(rho: f64, from_truth: bool) -> (f64, f64, f64, Fitted) {
    let s = sphere(&SphereSpec {
        rho: Some(rho),
        ..SphereSpec::small(26)
    });
    let f = if from_truth {
        let shading = super::problem::ShadingTable::new(&s.observations);
        let problem = super::problem::ReflectanceProblem {
            obs: &s.observations,
            shading: &shading,
        };
        let mut silent = Silent;
        let mut rec = Recorder::new(&mut silent);
        let options = super::options::Options {
            max_iterations: BUDGET,
            ..super::options::Options::default()
        };
        let (solution, outcome) = super::minimize::solve_reflectance(
            &problem,
            &s.truth,
            &options,
            &mut rec,
            &Control::unlimited(),
        )
        .expect("fit");
        let mut f = run(
            &s.observations,
            &s.maps,
            Calibration::IDENTITY,
            Estimate::Reflectance,
        )
        .expect("fit");
        f.summary.rms = (outcome.cost / outcome.residuals as f64).sqrt();
        f.summary.termination = outcome.termination;
        f.summary.message = outcome.message;
        f.solution = solution;
        f
    } else {
        run(
            &s.observations,
            &s.maps,
            Calibration::IDENTITY,
            Estimate::Reflectance,
        )
        .expect("fit")
    };
    assert_sane(&f);
    let (e, c) = (rho_error(&f, &s), specular_colour_error_deg(&f, &s));
    println!(
        "lobe rho {rho} (from the truth: {from_truth}): {:?}: {}; fitted rho {:.3} ({e:.4}), \
         colour {c:.3} deg, rms {:.4}",
        f.summary.termination, f.summary.message, f.solution.set.bases[3].rho, f.summary.rms
    );
    (e, c, f.summary.rms, f)
}

/// A very broad lobe (ρ = −2, nearly a second diffuse term) from the generic start
/// (ρ = −10): converges to the truth, `rho` within 5% and the specular colour within 2
/// degrees.
#[test]
fn a_very_broad_lobe_is_fitted() {
    let (e, c, _, f) = lobe(-2.0, false);
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(e < 0.05, "rho off by {e}");
    assert!(c < 2.0, "colour off by {c} deg");
}

/// A mirror-like lobe (ρ = −400: the highlight a few pixels wide, `exp(ρ α²)` below f32's
/// smallest normal number past 17 degrees) from the generic start (ρ = −10). On this sphere
/// (64 px) the lobe is under-sampled and the objective's minimum is not at the truth:
/// measured, the fit started at the true bases ends at ρ ≈ −203 too, with a lower RMS than
/// the truth's. The expectation is therefore that the generic start is not trapped: it
/// converges to the same minimum as the start at the truth (ρ within 1%, RMS within 0.1%),
/// with the specular colour within 2 degrees.
#[test]
fn a_mirror_like_lobe_reaches_the_objectives_minimum() {
    let (_, _, rms_truth, at_truth) = lobe(-400.0, true);
    let (_, c, rms, f) = lobe(-400.0, false);
    let (a, b) = (
        at_truth.solution.set.bases[3].rho,
        f.solution.set.bases[3].rho,
    );
    println!("mirror: rho {b:.3} from the generic start, {a:.3} from the truth");
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(((a - b) / a).abs() < 0.01, "rho {b} vs {a}");
    assert!(
        (rms / rms_truth - 1.0).abs() < 1e-3,
        "rms {rms} vs {rms_truth}"
    );
    assert!(c < 2.0, "colour off by {c} deg");
}

/// All lamps at one height: `eta` of that height is the intensity gauge's reference and is
/// held at its value in force (here 1.3 against a true 1.0: the weights absorb it), the other
/// heights have no frame and are held too; nothing is invented. The lamps, commanded 4 mm
/// off, are found within 2 mm. (The gauge rule: `fit::gauge::tests::
/// the_reference_is_the_most_used_height_and_unused_heights_are_held`.)
#[test]
fn one_lamp_height_holds_eta() {
    let s = sphere(&SphereSpec {
        lamp_heights: vec![200.0],
        ..tiny(27)
    });
    let mut obs = s.observations.clone();
    let offset = Vector3::new(3.0f64, -2.0, 2.0);
    for fr in &mut obs.frames {
        fr.light.position += offset;
    }
    let mut in_force = Calibration::IDENTITY;
    in_force.eta = [1.3; crate::geometry::calibration::HEIGHTS];
    let f = run(&obs, &s.maps, in_force, Estimate::Calibration).expect("fit");
    assert_sane(&f);
    let worst = worst_light_mm(&f, &s.observations);
    println!(
        "one height: {:?}: {}; eta {:?}, reference {:?}, lights {worst:.3} mm (from {:.2})",
        f.summary.termination,
        f.summary.message,
        f.calibration.eta,
        f.eta_reference_height,
        offset.norm()
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert_eq!(f.calibration.eta, in_force.eta, "no eta is fitted");
    assert_eq!(f.eta_reference_height, Some(0));
    assert!(worst < 2.0, "lights {worst} mm off");
}

/// An initial calibration 5 cm off: every lamp commanded 50 mm from where it is. The
/// calibration fit finds them within 2 mm; or, if not, it must say so (this test fails on a
/// silent divergence: a converged fit with lamps still far off).
#[test]
fn a_calibration_five_centimetres_off_is_recovered() {
    let s = sphere(&tiny(28));
    let offset = Vector3::new(30.0f64, -30.0, 26.0);
    assert!((offset.norm() - 50.0).abs() < 0.5);
    let mut commanded = s.observations.clone();
    for fr in &mut commanded.frames {
        fr.light.position += offset;
    }
    // The loader selects under the commanded lights.
    let (commanded, dropped) = retain_usable(&commanded);
    let f = run(
        &commanded,
        &s.maps,
        Calibration::IDENTITY,
        Estimate::Calibration,
    )
    .expect("fit");
    assert_sane(&f);
    let worst = worst_light_mm(&f, &s.observations);
    println!(
        "5 cm off: {dropped} dropped at selection; {:?}: {}; lights {worst:.3} mm, t {:?}, \
         rms {:.3} (reflectance only {:?})",
        f.summary.termination,
        f.summary.message,
        f.calibration.t,
        f.summary.rms,
        f.rms_reflectance_only
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(f.summary.rms < 1.05 * noise_rms(&s), "{:?}", f.summary);
    let problem = super::problem::CalibrationProblem::new(&f.observations, &Calibration::IDENTITY)
        .expect("problem");
    match problem.standard_errors(&f.solution.set, &f.calibration, &f.solution.weights) {
        Err(why) => {
            println!("four frames: standard errors refused: {why}");
            assert!(why.contains("do not determine"), "{why}");
        }
        Ok(e) => {
            let se = e.light_se_mm.iter().copied().fold(0.0, f64::max);
            println!("four frames: lamps' standard error up to {se:.3} mm, actual {worst:.3} mm");
            assert!(
                se > worst / 3.0,
                "standard error {se} mm for an error of {worst} mm"
            );
        }
    }
}

/// Range data with holes and spikes: two NaN discs (radius 3 px) and every 23rd object pixel
/// 5-20 mm off. The holes' pixels are excluded (counted); the spikes' pixels are fitted from
/// the images against the range prior. Expectation: the fit converges, the spikes' fitted
/// distances end within 1 mm (median) of the truth, normals within 1 degree (median).
#[test]
fn range_holes_and_spikes_are_excluded_or_corrected() {
    let spec = tiny(29);
    let exact = sphere(&spec).maps.range;
    let (w, h) = (spec.width as usize, spec.height as usize);
    let mut spikes = Vec::new();
    let mut holes = 0;
    let s = sphere_with_range(&spec, |range| {
        for (cu, cv) in [(w / 2 - 4, h / 2 - 3), (w / 2 + 5, h / 2 + 5)] {
            for v in cv - 3..=cv + 3 {
                for u in cu - 3..=cu + 3 {
                    let (du, dv) = (u as f64 - cu as f64, v as f64 - cv as f64);
                    if du * du + dv * dv <= 9.0 && range[v * w + u].is_finite() {
                        range[v * w + u] = f32::NAN;
                        holes += 1;
                    }
                }
            }
        }
        let object: Vec<usize> = (0..w * h).filter(|&k| range[k].is_finite()).collect();
        for (i, &k) in object.iter().enumerate().filter(|(i, _)| i % 23 == 11) {
            range[k] += 5.0 + (i % 16) as f32;
            spikes.push(k);
        }
    });
    let obs = &s.observations;
    assert_eq!(obs.counts.excluded_no_range, holes, "{:?}", obs.counts);
    let f = run(obs, &s.maps, Calibration::IDENTITY, Estimate::Full).expect("fit");
    assert_sane(&f);
    let shape = f.shape.as_ref().expect("a shape fit");
    let fitted = &shape.fitted.range;
    let spike_errors: Vec<f64> = spikes
        .iter()
        .map(|&k| f64::from((fitted[k] - exact[k]).abs()))
        .collect();
    let recorded = median(
        spikes
            .iter()
            .map(|&k| f64::from((s.maps.range[k] - exact[k]).abs()))
            .collect(),
    );
    let (spike, normals) = (
        median(spike_errors),
        median(normal_errors_deg(&f.observations)),
    );
    println!(
        "holes and spikes: {holes} hole pixels, {} spikes recorded {recorded:.2} mm off, fitted \
         {spike:.3} mm; normals {normals:.3} deg; {:?}: {}; rms {:.3}",
        spikes.len(),
        f.summary.termination,
        f.summary.message,
        f.summary.rms
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(spike < 1.0, "spikes {spike} mm off");
    assert!(normals < 1.0, "normals {normals} deg");
}

/// A session written by `synth` with a tiny camera (64 x 48, 27 frames) and exact
/// calibration and range, once per process, under the system temp dir.
fn tiny_session() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("tiny");
        let config = tiny_config();
        let scene = crate::synth::Scene::from_config(&config);
        crate::synth::write_session(&scene, &config, &dir).expect("synthetic session");
        dir
    })
}

fn tiny_config() -> crate::config::Config {
    use crate::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
    let mut config = Config::embedded_default().expect("embedded config");
    let cam = &mut config.camera;
    (cam.width, cam.height) = (64, 48);
    (cam.fx, cam.fy, cam.cx, cam.cy) = (130.0, 130.0, 31.5, 23.5);
    let spec = &mut cam.synthetic;
    spec.scene = SceneKind::Vase;
    spec.calibration_error = CalibrationError::None;
    spec.range_noise = RangeNoiseKind::None;
    spec.seed = 3;
    config.plan.step_deg = 20.0;
    config
}

/// A fresh directory of this test process under the system temp dir.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir()
        .join(format!("btfrig-hard-cases-{}", std::process::id()))
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A copy of the tiny session (manifest, mask, range, frames) to damage.
fn tiny_copy(name: &str) -> PathBuf {
    let (src, dst) = (tiny_session(), scratch(name));
    for sub in ["", "frames", "truth"] {
        std::fs::create_dir_all(dst.join(sub)).expect("mkdir");
        for entry in std::fs::read_dir(src.join(sub)).expect("read_dir") {
            let entry = entry.expect("entry");
            if entry.file_type().expect("type").is_file() {
                std::fs::copy(entry.path(), dst.join(sub).join(entry.file_name())).expect("copy");
            }
        }
    }
    dst
}

/// Every frame of `dir` replaced by a float TIFF of its own values (full scale 1.0) edited by
/// `edit(frame, u, v, rgb)`.
fn float_frames(dir: &Path, edit: impl Fn(usize, u32, u32, &mut [f32; 3])) {
    use crate::session::Manifest;
    let mut m = Manifest::load(dir).expect("manifest");
    for (i, f) in m.frames.iter_mut().enumerate() {
        let img = image::open(dir.join(&f.file)).expect("frame").to_rgb8();
        let mut out = image::Rgb32FImage::new(img.width(), img.height());
        for (u, v, p) in img.enumerate_pixels() {
            let mut rgb = p.0.map(|c| f32::from(c) / 255.0);
            edit(i, u, v, &mut rgb);
            out.put_pixel(u, v, image::Rgb(rgb));
        }
        let file = format!("frames/{i:04}.tiff");
        out.save(dir.join(&file)).expect("float tiff");
        f.file = file;
        f.sha256 = None;
    }
    m.camera.bit_depth = None;
    m.save(dir).expect("save manifest");
}

/// The options of the on-disk cases: a reflectance fit, no images.
fn disk_options() -> FitOptions {
    FitOptions {
        estimate: Estimate::Reflectance,
        images: false,
        max_iterations: BUDGET,
        ..FitOptions::default()
    }
}

/// Fit the session `dir` into a fresh output directory.
fn fit_dir(dir: &Path, name: &str) -> Result<super::report::Report, FitError> {
    super::run::fit_session(
        dir,
        &scratch(name),
        &disk_options(),
        &|_| {},
        &super::minimize::Cancel::new(),
    )
}

/// NaN, Inf and negative values in the input. An infinite frame sample is an error naming
/// the file and pixel (NaN in a frame and Inf in the range map: `fit::tests::
/// non_finite_samples_are_errors_naming_frame_and_pixel`); a negative range is a hole
/// (counted, the rest fitted); small negative samples (what a dark-frame subtraction leaves)
/// are data and the fit still reaches the noise floor.
#[test]
fn nan_inf_and_negative_inputs_are_diagnosed_or_fitted() {
    // Inf in a float frame.
    let dir = tiny_copy("inf-frame");
    float_frames(&dir, |i, u, v, rgb| {
        if (i, u, v) == (4, 30, 20) {
            rgb[2] = f32::INFINITY;
        }
    });
    let e = fit_dir(&dir, "inf-frame-fit").expect_err("an infinite sample");
    assert!(
        matches!(&e, FitError::FramePixel { u: 30, v: 20, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("frames/0004.tiff"), "{e}");

    // Negative samples, within the noise (sigma 2 of 255), on every frame's first rows.
    let dir = tiny_copy("negative-frame");
    float_frames(&dir, |_, u, v, rgb| {
        if v < 24 && (u + v) % 3 == 0 {
            rgb[0] -= 0.012;
        }
    });
    let r = fit_dir(&dir, "negative-frame-fit").expect("negative samples are data");
    let t = r.truth.as_ref().expect("truth");
    println!(
        "negative samples: {:?}: {}; rms {:.3} vs {:.3} at truth, rho {:?}",
        r.termination, r.termination_message, r.rms, t.rms_at_truth, t.rho_relative_error
    );
    assert_eq!(
        r.termination,
        Termination::Converged,
        "{}",
        r.termination_message
    );
    assert!(
        r.rms <= 1.02 * t.rms_at_truth,
        "{} vs {}",
        r.rms,
        t.rms_at_truth
    );

    // A negative range is no range.
    let dir = tiny_copy("negative-range");
    let path = dir.join("range.npy");
    let mut range = crate::session::npy::Array::read(&path).expect("range");
    let k = range
        .data
        .iter()
        .position(|x| x.is_finite())
        .expect("a distance");
    range.data[k] = -range.data[k];
    std::fs::write(&path, range.to_bytes()).expect("write range");
    let r = fit_dir(&dir, "negative-range-fit").expect("fit");
    let exact = fit_dir(tiny_session(), "exact-fit").expect("fit");
    assert_eq!(
        r.counts.excluded_no_range,
        exact.counts.excluded_no_range + 1,
        "{:?}",
        r.counts
    );
    assert_eq!(
        r.termination,
        Termination::Converged,
        "{}",
        r.termination_message
    );
}

/// Exponents that overflow f32: samples near 1e30 (their squares, the cost's terms, are far
/// beyond f32's range; the kernels sum in f64) should fit exactly as the same scene at 1: the
/// same `rho` to 1e-6 and an RMS 1e30 times larger. While eq 7's ridge was `TIKHONOV iᵀi` in
/// absolute units it grew with the square of the scale, swamped eq 7 at 1e30, and the fit
/// stopped at its start (ρ = −10) reporting `Converged`; the ridge's unit is now the
/// session's (`Observations::ridge_unit`).
#[test]
fn values_beyond_f32_range_are_fitted_in_f64_or_named() {
    let s = sphere(&tiny(31));
    let mut big = s.observations.clone();
    for c in big.rgb.iter_mut().flatten() {
        *c *= 1e30;
    }
    let one = run(
        &s.observations,
        &s.maps,
        Calibration::IDENTITY,
        Estimate::Reflectance,
    )
    .expect("fit");
    let f = run(&big, &s.maps, Calibration::IDENTITY, Estimate::Reflectance).expect("fit");
    assert_sane(&f);
    let (a, b) = (one.solution.set.bases[3].rho, f.solution.set.bases[3].rho);
    println!(
        "1e30: {:?}: {}; rho {b} vs {a}, rms {:e}",
        f.summary.termination, f.summary.message, f.summary.rms
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(((a - b) / a).abs() < 1e-6, "rho {b} vs {a}");
    assert!((f.summary.rms / one.summary.rms / 1e30 - 1.0).abs() < 1e-6);
}

/// A frame whose recorded exposure (1e-40 s against the reference 1 s) makes its samples
/// overflow f32 when put on the reference exposure's scale: an error naming the frame, not an
/// infinite observation (before the loader checked, the fit converged and nothing named it).
#[test]
fn an_exposure_that_overflows_f32_is_named() {
    let dir = tiny_copy("overflowing-exposure");
    let mut m = crate::session::Manifest::load(&dir).expect("manifest");
    m.camera.exposure_s = Some(1.0);
    m.frames[2].exposure_s = Some(1e-40);
    m.save(&dir).expect("save manifest");
    let got = fit_dir(&dir, "overflowing-exposure-fit");
    println!(
        "exposure 1e-40: {:?}",
        got.as_ref()
            .map(|r| (r.termination, &r.termination_message))
    );
    let e = got.expect_err("an exposure that overflows the samples");
    assert!(e.to_string().contains(&m.frames[2].file), "{e}");
}

/// An object covering under 1% of the frame (a 6-pixel-radius sphere in 128 x 96): the full
/// fit converges; `rho` within 5%, normals within 1 degree (median), lights within 5 mm.
#[test]
fn an_object_under_one_percent_of_the_frame_is_fitted() {
    let s = sphere(&SphereSpec {
        width: 128,
        height: 96,
        focal: 36.0,
        ..SphereSpec::small(32)
    });
    let obs = &s.observations;
    let share = obs.counts.mask_pixels as f64 / (128.0 * 96.0);
    assert!(share < 0.01, "covers {share}");
    let f = run(obs, &s.maps, Calibration::IDENTITY, Estimate::Full).expect("fit");
    assert_sane(&f);
    let (normals, lights) = (
        median(normal_errors_deg(&f.observations)),
        worst_light_mm(&f, obs),
    );
    println!(
        "under 1%: {} pixels ({:.2}%); {:?}: {}; rho {:.4}, normals {normals:.3} deg, lights \
         {lights:.3} mm",
        obs.pixel_count(),
        100.0 * share,
        f.summary.termination,
        f.summary.message,
        rho_error(&f, &s)
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(rho_error(&f, &s) < 0.05);
    assert!(normals < 1.0, "normals {normals} deg");
    assert!(lights < 5.0, "lights {lights} mm");
}

/// Four frames only (two heights, two lamps each): the calibration fit converges (it overfits:
/// RMS below the noise), its one free `eta` (the other height is the reference) within 2%.
/// Four lamps barely constrain `q, t`: measured, the lamps commanded 4 mm off end ~6 mm off.
/// The expectation is honesty: the fitted calibration's standard errors either refuse ("do
/// not determine") or are at least a third of the actual lamp error, so the report does not
/// claim a precision the data lack.
#[test]
fn four_frames_only() {
    let lights = [
        (0, -40.0, 0.0),
        (0, 40.0, 0.0),
        (1, -25.0, 300.0),
        (1, 25.0, 300.0),
    ]
    .iter()
    .map(|&(h, a, z): &(usize, f64, f64)| {
        let a = a.to_radians();
        (h, Vector3::new(600.0 * a.cos(), 600.0 * a.sin(), z))
    })
    .collect();
    let s = sphere(&SphereSpec {
        lights: Some(lights),
        ..tiny(33)
    });
    let mut obs = s.observations.clone();
    let offset = Vector3::new(-2.0f64, 3.0, 2.0);
    for fr in &mut obs.frames {
        fr.light.position += offset;
    }
    let f = run(&obs, &s.maps, Calibration::IDENTITY, Estimate::Calibration).expect("fit");
    assert_sane(&f);
    let worst = worst_light_mm(&f, &s.observations);
    println!(
        "four frames: {:?}: {}; eta {:?}, lights {worst:.3} mm, rms {:.3}",
        f.summary.termination, f.summary.message, f.calibration.eta, f.summary.rms
    );
    assert_eq!(
        f.summary.termination,
        Termination::Converged,
        "{:?}",
        f.summary
    );
    assert!(
        (f.calibration.eta[1] - 1.0).abs() < 0.02,
        "{:?}",
        f.calibration.eta
    );
    assert!(f.summary.rms < 1.05 * noise_rms(&s), "{:?}", f.summary);
    let problem = super::problem::CalibrationProblem::new(&f.observations, &Calibration::IDENTITY)
        .expect("problem");
    match problem.standard_errors(&f.solution.set, &f.calibration, &f.solution.weights) {
        Err(why) => {
            println!("four frames: standard errors refused: {why}");
            assert!(why.contains("do not determine"), "{why}");
        }
        Ok(e) => {
            let se = e.light_se_mm.iter().copied().fold(0.0, f64::max);
            println!("four frames: lamps' standard error up to {se:.3} mm, actual {worst:.3} mm");
            assert!(
                se > worst / 3.0,
                "standard error {se} mm for an error of {worst} mm"
            );
        }
    }
}

/// NaN handed to the strategy past the loader (a caller that skips its checks) must stop with
/// `NumericalFailure` naming the cause, never a result. Eq 7's cost clamp keeps the cost
/// finite, so the loop finds no solvable damped step; it used to report that as `Converged`.
#[test]
fn nan_past_the_loader_is_a_numerical_failure() {
    let mut s = sphere(&tiny(30));
    let k = s.observations.range(s.observations.pixel_count() / 2).start;
    s.observations.rgb[k][1] = f32::NAN;
    let f = run(
        &s.observations,
        &s.maps,
        Calibration::IDENTITY,
        Estimate::Reflectance,
    )
    .expect("fit");
    println!(
        "NaN past the loader: {:?}: {}",
        f.summary.termination, f.summary.message
    );
    assert_eq!(f.summary.termination, Termination::NumericalFailure);
    assert!(
        f.summary.message.contains("not finite"),
        "{}",
        f.summary.message
    );
    assert_eq!(f.summary.iterations, 0);
}
