//! End-to-end tests of the fit on sessions on disk written by `synth` (the small vase, lights and
//! shape exact), and of the loader's checks on damaged copies of that session.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use super::censor::Saturation;
use super::fixture::{sphere, SphereSpec};
use super::load::load_session;
use super::minimize::reflectance::solve;
use super::minimize::{Cancel, Control};
use super::options::{Estimate, FitOptions, Options, SolverKind};
use super::problem::{BasisSet, ReflectanceProblem, ShadingTable};
use super::report::Report;
use super::run::{fit_session, FitProgress};
use super::FitError;
use crate::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use crate::session::Manifest;
use crate::synth::{write_session, Scene, Size};

/// A directory of this test process under the system temp dir.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir()
        .join(format!("btfrig-fit-tests-{}", std::process::id()))
        .join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.parent().expect("has a parent")).expect("temp dir");
    dir
}

/// The small vase session (seed 1, calibration and range exact, no cast shadows), written once
/// per process.
fn small_vase() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("vase-small");
        let config = small_vase_config(CalibrationError::None);
        let scene = Scene::from_config(&config);
        write_session(&scene, &config, &dir).expect("synthetic session");
        dir
    })
}

/// The small vase (seed 1) with the paper-like calibration error (1% scale, 1.5 degrees,
/// 20 mm, eta within 10%) and exact range, written once per process.
fn small_vase_miscalibrated() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("vase-small-calibration-error");
        let config = small_vase_config(CalibrationError::Paper);
        let scene = Scene::from_config(&config);
        write_session(&scene, &config, &dir).expect("synthetic session");
        dir
    })
}

/// Equal up to JSON's float round trip (the history stores JSON text).
fn assert_close(a: &crate::geometry::Calibration, b: &crate::geometry::Calibration) {
    let (x, y) = (serde_json::to_value(a), serde_json::to_value(b));
    let flat = |v: serde_json::Value| -> Vec<f64> {
        ["q", "t", "eta"]
            .iter()
            .flat_map(|k| v[k].as_array().cloned().unwrap_or_default())
            .filter_map(|e| e.as_f64())
            .collect()
    };
    let (x, y) = (flat(x.expect("json")), flat(y.expect("json")));
    assert_eq!(x.len(), 13);
    assert!(
        x.iter()
            .zip(&y)
            .all(|(a, b)| (a - b).abs() <= 1e-12 * b.abs().max(1.0)),
        "{a:?} vs {b:?}"
    );
}

/// The small vase's config (seed 1, exact range) with `error`, rendered without cast shadows:
/// btfrig's forward model exactly, so these tests can hold the fit to the noise floor. With
/// shadows (`synth`'s default) the fit's shadow test misses some of the renderer's
/// (`the_fits_shadow_test_misses_few_of_the_renderers_cast_shadows`).
fn small_vase_config(error: CalibrationError) -> Config {
    let mut config = Config::embedded_default().expect("embedded config");
    let spec = &mut config.camera.synthetic;
    spec.scene = SceneKind::Vase;
    spec.calibration_error = error;
    spec.range_noise = RangeNoiseKind::None;
    spec.cast_shadows = false;
    spec.seed = 1;
    Size::Small.apply(&mut config.camera);
    config
}

/// The calibration loop across two captures of the same (simulated) rig: the first session's
/// `full` fit is recorded in a state directory's history; the second capture takes its
/// commanded lights from the calibration in force there, so its reflectance-only fit (lights as
/// commanded) is already at the noise floor and its lights are within the first fit's error.
#[test]
fn calibration_loop_second_capture_uses_the_refined_calibration() {
    use crate::server::calibration::{apply_in_force, history, open_store, record_fit};
    use crate::server::plausibility::Bounds;
    let first = small_vase_miscalibrated();
    // The loop's default: every 8th frame held out, to judge the refined lamps on.
    let full = FitOptions {
        estimate: Estimate::Calibration,
        images: false,
        holdout_every: 8,
        ..FitOptions::default()
    };
    let report1 = crate::relight::holdout::fit_with_holdout(
        first,
        &scratch("loop-fit-1"),
        &full,
        &|_| {},
        &Cancel::new(),
    )
    .expect("fit 1");
    let store = open_store(&scratch("loop-state")).expect("store");
    let json1 = serde_json::to_value(&report1).expect("json");
    let h = report1.holdout.as_ref().expect("held out");
    let (commanded, refined) = (
        h.rms_as_commanded.expect("as commanded"),
        h.rms_refined.expect("refined"),
    );
    let se = report1
        .calibration_standard_error
        .as_ref()
        .and_then(|s| s.light_position_mm_max)
        .expect("standard error");
    println!(
        "held out {} frames: rms {commanded:.4} as commanded, {refined:.4} refined over {} \
         observations; lamps' standard error up to {se:.4} mm",
        h.frames.len(),
        h.paired_observations
    );
    assert!(refined < 0.6 * commanded, "{h:?}");
    let recorded = record_fit(&store, "first", &json1, &Bounds::default())
        .expect("record")
        .expect("stored");
    assert!(recorded.accepted(), "{:?}", recorded.reasons);

    // The second capture: the history's calibration in force, the same simulated rig.
    let first_scene = Scene::from_config(&small_vase_config(CalibrationError::Paper));
    let mut config = small_vase_config(CalibrationError::Paper);
    let row = apply_in_force(&mut config, &store).expect("in force");
    assert_eq!(row.map(|r| r.session), Some("first".to_string()));
    assert_close(&config.calibration.calibration(), &report1.calibration);
    let scene = Scene::from_config(&config);
    assert_eq!(
        scene.calibration, first_scene.calibration,
        "the rig did not move"
    );
    assert_close(&scene.calibration_in_force, &report1.calibration);
    let second = scratch("loop-session-2");
    write_session(&scene, &config, &second).expect("second session");
    let manifest = Manifest::load(&second).expect("manifest");
    assert_close(&manifest.calibration, &report1.calibration);

    let reflectance = FitOptions {
        estimate: Estimate::Reflectance,
        images: false,
        ..FitOptions::default()
    };
    let report2 = fit_session(
        &second,
        &scratch("loop-fit-2"),
        &reflectance,
        &|_| {},
        &Cancel::new(),
    )
    .expect("fit 2");
    let truth2 = report2.truth.as_ref().expect("truth");
    let before = report1
        .rms_reflectance_only
        .expect("first rms as commanded");
    println!(
        "first session as commanded {before:.4}; second session reflectance-only {:.4} \
         (truth {:.4}), its commanded lights within {:.3} mm",
        report2.rms, truth2.rms_at_truth, truth2.light_position_error_mm_max
    );
    assert!(truth2.rms_ratio <= 1.02, "{truth2:?}");
    assert!(report2.rms < 0.5 * before, "{} vs {before}", report2.rms);
    assert!(truth2.light_position_error_mm_max <= 2.0, "{truth2:?}");
    // A reflectance fit leaves the history alone.
    let json2 = serde_json::to_value(&report2).expect("json");
    assert_eq!(
        record_fit(&store, "second", &json2, &Bounds::default()).expect("record"),
        None
    );
    assert_eq!(
        history(&store, &config.calibration).expect("history").len(),
        1
    );
}

/// The calibration loop cannot be fooled by a fit that lowers its own RMS but predicts new
/// frames worse. The session's fitted frames come from the rig with the paper-like calibration
/// error, its held-out frames (every 8th) from the same rig and scene with the lamps exactly as
/// commanded (a rig that moved during the session): refining the lamps takes the fitted
/// frames' RMS from 5.8 to the noise, 2.0, and is plausible, yet the lamps as commanded predict
/// the held-out frames better (3.2 against 6.3). Stored as rejected, for that reason alone.
#[test]
fn a_fit_that_lowers_its_rms_but_not_the_held_out_rms_is_rejected() {
    use crate::fit::holdout::HoldOut;
    use crate::fit::load::{load_session_with, LoadOptions};
    use crate::server::calibration::{history, in_force, open_store, record_fit};
    use crate::server::plausibility::Bounds;
    let dir = copy_of(small_vase_miscalibrated(), "spliced");
    let held = load_session_with(
        &dir,
        &LoadOptions {
            holdout: HoldOut::Every(8),
            ..LoadOptions::default()
        },
        &|| {},
    )
    .expect("load")
    .held_out;
    assert_eq!(held.len(), 12);
    let exact = Manifest::load(small_vase()).expect("exact session");
    edit_manifest(&dir, |m| {
        for f in m
            .frames
            .iter_mut()
            .filter(|f| held.iter().any(|h| h.index == f.index))
        {
            let twin = exact
                .frames
                .iter()
                .find(|e| e.index == f.index)
                .expect("twin");
            std::fs::copy(small_vase().join(&twin.file), dir.join(&f.file)).expect("copy");
            f.sha256.clone_from(&twin.sha256);
        }
    });
    let options = FitOptions {
        estimate: Estimate::Calibration,
        images: false,
        holdout_every: 8,
        ..FitOptions::default()
    };
    let out = scratch("spliced-fit");
    let report =
        crate::relight::holdout::fit_with_holdout(&dir, &out, &options, &|_| {}, &Cancel::new())
            .expect("fit");
    let before = report.rms_reflectance_only.expect("as commanded");
    let h = report.holdout.as_ref().expect("held out");
    let (commanded, refined) = (
        h.rms_as_commanded.expect("as commanded"),
        h.rms_refined.expect("refined"),
    );
    println!(
        "fitted frames: rms {before:.3} as commanded -> {:.3} refined; held-out frames: \
         {commanded:.3} as commanded, {refined:.3} refined",
        report.rms
    );
    assert!(report.rms < 0.5 * before, "the fit's own RMS falls");
    assert!(refined > 1.5 * commanded, "{h:?}");
    let store = open_store(&scratch("spliced-state")).expect("store");
    let json = serde_json::to_value(&report).expect("json");
    let r = record_fit(&store, "spliced", &json, &Bounds::default())
        .expect("record")
        .expect("stored");
    assert_eq!(r.reasons.len(), 1, "{:?}", r.reasons);
    assert!(
        r.reasons[0].starts_with("held-out RMS ") && r.reasons[0].contains("not below"),
        "{:?}",
        r.reasons
    );
    let config = crate::config::CalibrationConfig::default();
    let rows = history(&store, &config).expect("history");
    assert!(rows.len() == 1 && rows[0].rejected(), "stored as rejected");
    assert_eq!(in_force(&store, &config).expect("in force"), (config, None));
}

/// `--estimate calibration` (shape exact and held): the rig calibration is recovered.
/// Tolerances (measured in brackets): RMS within 2% of the RMS at the truth; every light within
/// 1 mm (0.31; the lights are ~600 mm away, the paper-like error moves them by 20-40 mm); eta
/// within 0.001 (1.2e-4) in the truth's intensity scale (the gauge holds the reference height);
/// the reflectance-only RMS at least 2.5x higher (5.73 vs 2.00; the paper has 18.2 vs 7.7).
#[test]
fn small_vase_calibration_fit_recovers_the_rig_calibration() {
    let out = scratch("fit-small-full");
    let options = FitOptions {
        estimate: Estimate::Calibration,
        images: false,
        ..FitOptions::default()
    };
    let seen = Mutex::new(Vec::<FitProgress>::new());
    let progress = |p: &FitProgress| seen.lock().expect("lock").push(*p);
    let report = fit_session(
        small_vase_miscalibrated(),
        &out,
        &options,
        &progress,
        &Cancel::new(),
    )
    .expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    let before = report.rms_reflectance_only.expect("reflectance-only rms");
    println!(
        "rms {:.4} (truth {:.4}, reflectance only {before:.4}), light error {:.3} mm, \
         eta error {:.5}, {} iterations, {:.1} s, calibration {:?}",
        report.rms,
        truth.rms_at_truth,
        truth.light_position_error_mm_max,
        truth.eta_error_max,
        report.iterations,
        report.solve_seconds,
        report.calibration
    );
    assert!(truth.rms_ratio <= 1.02, "{truth:?}");
    assert!(truth.light_position_error_mm_max <= 1.0, "{truth:?}");
    assert!(truth.eta_error_max <= 0.001, "{truth:?}");
    assert!(before >= 2.5 * report.rms, "{before} vs {}", report.rms);
    assert!(truth.rho_relative_error[0] < 0.02, "{truth:?}");
    assert!(truth.albedo_relative_error_median < 0.02, "{truth:?}");
    assert_eq!(
        report.estimate,
        ["reflection", "weights", "light_position", "light_intensity"]
    );
    assert_ne!(report.calibration, report.calibration_in_force);
    assert!(report.warnings.is_empty(), "{:?}", report.warnings);
    let h = report.eta_reference_height.expect("reference height");
    assert_eq!(
        report.calibration.eta[h],
        report.calibration_in_force.eta[h]
    );
    let seen = seen.into_inner().expect("lock");
    assert_eq!(seen.len(), report.history.len());
    // One clock and one iteration count over every stage: each record is one iteration on,
    // except a stage's start, which opens the next stage at the same count.
    assert!(seen.windows(2).all(|w| {
        let next = w[1].iteration == w[0].iteration + 1 && w[1].stage == w[0].stage;
        let stage = w[1].iteration == w[0].iteration && w[1].stage == w[0].stage + 1;
        (next || stage) && w[1].seconds >= w[0].seconds
    }));
    assert_eq!(report.iterations, seen.last().expect("records").iteration);
}

/// `--estimate calibration` with saturated samples kept as bounds: the calibration it reports
/// (the one the calibration loop would put in force) is the rig's. Its later rounds once took
/// the fitted lights for commanded ones, so the lamps came out right and the reported
/// calibration was only the last round's change to it: identity, 20 mm from the truth's `t`.
/// Tolerances (measured in brackets): `t` within 1 mm of the truth's (0.03), lights within 1 mm (0.20).
#[test]
fn a_censored_calibration_fit_reports_the_rigs_calibration() {
    let dir = small_vase_miscalibrated();
    let out = scratch("fit-small-calibration-censored");
    let options = FitOptions {
        estimate: Estimate::Calibration,
        saturation: Saturation::Censored,
        images: false,
        ..FitOptions::default()
    };
    let report = fit_session(dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    let text = std::fs::read_to_string(dir.join("truth/truth.json")).expect("truth.json");
    let truth: serde_json::Value = serde_json::from_str(&text).expect("truth.json parses");
    let t: Vec<f64> = (0..3)
        .map(|i| truth["calibration"]["t"][i].as_f64().expect("truth t"))
        .collect();
    let off = (0..3)
        .map(|i| (report.calibration.t[i] - t[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    let lights = report
        .truth
        .as_ref()
        .expect("truth")
        .light_position_error_mm_max;
    println!(
        "censored calibration: t {:?} (truth {t:?}, {off:.3} mm off), lights {lights:.3} mm, \
         {} censored",
        report.calibration.t, report.counts.censored_observations
    );
    assert!(report.counts.censored_observations > 0);
    assert!(lights <= 1.0, "lights {lights} mm");
    assert!(off <= 1.0, "t {off} mm from the truth's");
}

/// Without image noise (8-bit quantisation only) and with the shape exact, the rig calibration
/// must come out at the truth: nothing but a bias of the objective can move it. This caught the
/// weights' ridge (`fit::linear::TIKHONOV`) shrinking the albedo of highlight pixels, which put
/// the lights and eta off (at paper size 0.74 mm and 0.25%, RMS 1.047x the truth's).
/// Tolerances (measured in brackets): RMS at most the truth's (0.99x: eq 7 fits some
/// quantisation), worst light 0.15 mm (0.105), eta 3e-4 (2.2e-4), rho 1e-3 relative (2.4e-4).
/// The light and eta figures are quantisation noise, not bias: a tighter function tolerance
/// (1e-10) leaves them unchanged (0.100 mm, 2.19e-4).
#[test]
fn noise_free_calibration_fit_is_unbiased() {
    let dir = scratch("vase-small-noise-free");
    let config = small_vase_config(CalibrationError::Paper);
    let mut scene = Scene::from_config(&config);
    scene.sigma = 0.0;
    write_session(&scene, &config, &dir).expect("synthetic session");
    let out = scratch("fit-small-noise-free");
    let options = FitOptions {
        estimate: Estimate::Calibration,
        images: false,
        ..FitOptions::default()
    };
    let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    println!("rms {:.4}, {truth:?}", report.rms);
    assert!(truth.rms_ratio <= 1.0, "{truth:?}");
    assert!(truth.light_position_error_mm_max <= 0.15, "{truth:?}");
    assert!(truth.eta_error_max <= 3e-4, "{truth:?}");
    assert!(truth.rho_relative_error[0] <= 1e-3, "{truth:?}");
}

/// The small vase (seed 1) with the paper-like calibration error and range noise (white
/// 0.3 mm plus a smooth ~1 mm field: range normals off by ~5 degrees median at this size),
/// fitted with `--estimate auto` (= full). Tolerances, set from one measured run (in brackets):
/// RMS within 1% of the RMS at the truth (0.990); reflectance-only RMS with the lights as
/// commanded (on the smoothed range map the fit starts from) at least 3x the joint RMS (8.11 vs
/// 2.00); median normal error from above 4 degrees (4.95, the raw range map) to at most 0.25
/// (0.13) and its 90th percentile at most 0.5 (0.31); distances and the rim's distances closer
/// to the truth than the range map was (the rim treatment of `fit::shape` keeps the silhouette
/// from bending); every light within 1.5 mm (0.55) and eta within 0.002 (1.9e-4): the issue's
/// paper-size targets, met here too (the paper-size figures are in the README). Figure 9's
/// normal maps and distance.npy are written.
#[test]
fn small_vase_shape_fit_from_noisy_range_reaches_the_noise_floor() {
    let dir = scratch("vase-small-range-noise");
    let mut config = small_vase_config(CalibrationError::Paper);
    config.camera.synthetic.range_noise = RangeNoiseKind::Paper;
    // `synth`'s default: the full fit re-tests the shadows on its fitted shape.
    config.camera.synthetic.cast_shadows = true;
    let scene = Scene::from_config(&config);
    write_session(&scene, &config, &dir).expect("synthetic session");
    let out = scratch("fit-small-shape");
    let options = FitOptions {
        estimate: Estimate::Auto,
        frames: vec![0],
        ..FitOptions::default()
    };
    let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    let shape = truth.shape.as_ref().expect("shape block");
    let before = report.rms_reflectance_only.expect("reflectance-only rms");
    println!(
        "rms {:.4} (reflectance only {before:.4}), {truth:?}",
        report.rms
    );
    assert!(truth.rms_ratio <= 1.01, "{truth:?}");
    assert!(before >= 3.0 * report.rms, "{before} vs {}", report.rms);
    // `auto` chose this: lamps ~20 mm off and a noisy range map need every group, one glaze
    // one specular basis, and the fall-off it was rendered with.
    let selection = report.model_selection.as_ref().expect("auto selects");
    println!("model selection: {:?}", selection.chosen);
    assert_eq!(selection.chosen.estimate, Estimate::Full, "{selection:?}");
    assert_eq!(selection.chosen.specular_bases, 1, "{selection:?}");
    assert!(selection
        .chosen
        .terms
        .iter()
        .any(|t| t == "falloff:inverse-square"));
    assert!(selection.candidates.len() >= 6, "{selection:?}");
    // The coated glaze (GGX and the coat's diffuse law) was screened and lost: this vase was
    // rendered with eq 2's lobe and Lambert.
    let coat = |terms: &[String]| terms.iter().any(|t| t == "diffuse:fresnel");
    assert!(
        selection.candidates.iter().any(|c| coat(&c.terms)),
        "{selection:?}"
    );
    assert!(!coat(&selection.chosen.terms), "{selection:?}");
    let json = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    let json: serde_json::Value = serde_json::from_str(&json).expect("json");
    for key in ["chosen", "tolerance", "candidates"] {
        assert!(
            json["model_selection"].get(key).is_some(),
            "model_selection.{key}"
        );
    }
    for key in [
        "groups",
        "specular_bases",
        "terms",
        "heldout_rms",
        "parameters",
        "seconds",
    ] {
        assert!(
            json["model_selection"]["candidates"][0].get(key).is_some(),
            "{key}"
        );
    }
    assert!(shape.normal_error_deg_median_initial > 4.0, "{shape:?}");
    assert!(shape.normal_error_deg_median <= 0.25, "{shape:?}");
    assert!(shape.normal_error_deg_p90 <= 0.5, "{shape:?}");
    assert!(shape.distance_error_mm_median < 0.5 * shape.distance_error_mm_median_initial);
    assert!(shape.rim_distance_error_mm_median < shape.rim_distance_error_mm_median_initial);
    assert!(shape.rim_nodes > 100, "{shape:?}");
    assert!(truth.light_position_error_mm_max <= 1.5, "{truth:?}");
    assert!(truth.eta_error_max <= 0.002, "{truth:?}");
    for f in [
        "images/normals_before_after.png",
        "images/normal_error_after.png",
    ] {
        assert!(
            report.images.iter().any(|i| i == f),
            "{f} in {:?}",
            report.images
        );
        assert!(out.join(f).is_file());
    }
    let d = crate::session::npy::Array::read(&out.join("distance.npy")).expect("distance.npy");
    assert_eq!(
        d.shape,
        [config.camera.height as usize, config.camera.width as usize]
    );
}

/// The flat tile (seed 1, small, paper-like calibration error and range noise): a plane is the
/// hard case (light distance and the plane's tilt trade), and its mask edges are straight rims.
/// Measured in one run (brackets): RMS ratio 0.991 (<= 1.01); reflectance-only 9.83 vs 2.00
/// (>= 3x); median normal error 8.5 -> 0.16 degrees (<= 0.5), p90 0.26 (<= 0.6); rim distances
/// must improve (0.50 -> 0.15 mm: the edges do not bend); lights 3.6 mm (<= 4.5: at this size
/// the plane pins their distance less than the vase does; the previous estimator ended at
/// 1.26 mm on a re-selected set 38 observations smaller, and a function tolerance of 1e-12
/// only reaches 3.27 mm: it is the weak direction, not the stopping rule), eta 1.7e-3 (<= 0.003).
#[test]
fn small_tile_shape_fit_keeps_its_edges_straight() {
    let dir = scratch("tile-small-range-noise");
    let mut config = small_vase_config(CalibrationError::Paper);
    config.camera.synthetic.scene = SceneKind::Tile;
    config.camera.synthetic.range_noise = RangeNoiseKind::Paper;
    // The model's exact case (see `small_vase_config`).
    config.camera.synthetic.cast_shadows = false;
    let scene = Scene::from_config(&config);
    write_session(&scene, &config, &dir).expect("synthetic session");
    let options = FitOptions {
        images: false,
        estimate: Estimate::Full,
        ..FitOptions::default()
    };
    let report = fit_session(
        &dir,
        &scratch("fit-small-tile"),
        &options,
        &|_| {},
        &Cancel::new(),
    )
    .expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    let shape = truth.shape.as_ref().expect("shape block");
    let before = report.rms_reflectance_only.expect("reflectance-only rms");
    println!(
        "rms {:.4} (reflectance only {before:.4}), {truth:?}",
        report.rms
    );
    assert!(truth.rms_ratio <= 1.01, "{truth:?}");
    assert!(before >= 3.0 * report.rms, "{before} vs {}", report.rms);
    assert!(shape.normal_error_deg_median_initial > 6.0, "{shape:?}");
    assert!(shape.normal_error_deg_median <= 0.5, "{shape:?}");
    assert!(shape.normal_error_deg_p90 <= 0.6, "{shape:?}");
    assert!(shape.rim_distance_error_mm_median < shape.rim_distance_error_mm_median_initial);
    assert!(truth.light_position_error_mm_max <= 4.5, "{truth:?}");
    assert!(truth.eta_error_max <= 0.003, "{truth:?}");
}

/// A copy of the small vase session to damage.
fn copy_of_small_vase(name: &str) -> PathBuf {
    copy_of(small_vase(), name)
}

/// A copy of the session `src` (its manifest, mask, range and frames; not its truth).
fn copy_of(src: &Path, name: &str) -> PathBuf {
    let dst = scratch(name);
    for sub in ["", "frames"] {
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

fn edit_manifest(dir: &Path, edit: impl FnOnce(&mut Manifest)) {
    let mut m = Manifest::load(dir).expect("manifest");
    edit(&mut m);
    m.save(dir).expect("save manifest");
}

/// A session with no usable observation says why: each cause in its own words.
#[test]
fn no_usable_observation_names_its_cause() {
    use crate::fit::load::no_observation_cause;
    use crate::fit::observations::Counts;
    let c = |f: &dyn Fn(&mut Counts)| {
        let mut c = Counts {
            mask_pixels: 100,
            ..Counts::default()
        };
        f(&mut c);
        no_observation_cause(&c)
    };
    assert!(c(&|c| c.mask_pixels = 0).contains("mask has no object pixel"));
    assert!(c(&|c| c.excluded_no_range = 100).contains("range.npy has no finite"));
    assert!(c(&|c| {
        c.excluded_no_range = 60;
        c.excluded_no_normal = 40;
    })
    .contains("no mask pixel has a normal"));
    assert!(c(&|c| {
        c.saturated_observations = 500;
        c.unusable_observations = 20;
    })
    .contains("every lit observation is saturated (500 saturated; 20 more"));
    assert!(c(&|c| c.unusable_observations = 700).contains("unlit or grazing"));
    // Through the loader: an all-zero mask.
    let dir = copy_of_small_vase("empty-mask");
    let mask = image::open(dir.join("mask.png")).expect("mask").to_luma8();
    image::GrayImage::new(mask.width(), mask.height())
        .save(dir.join("mask.png"))
        .expect("save mask");
    let e = load_session(&dir, &|| {}).expect_err("nothing to fit");
    assert!(
        e.to_string()
            .contains("no usable observation: the mask has no object pixel"),
        "{e}"
    );
}

/// The occlusion flags docs/session-format.md documents for `frames[].flags`: every quoted
/// `occluded...` token in that table row.
fn documented_occlusion_flags() -> Vec<String> {
    let doc = include_str!("../../docs/session-format.md");
    let row = doc
        .lines()
        .find(|l| l.starts_with("| `frames[].flags`"))
        .expect("session-format.md documents frames[].flags");
    let mut flags: Vec<String> = row
        .split('`')
        .skip(1)
        .step_by(2)
        .map(|t| t.trim_matches('"').to_string())
        .filter(|t| t.starts_with("occluded"))
        .collect();
    flags.dedup();
    flags
}

/// The flags with a test of their own below.
const TESTED_OCCLUSION_FLAGS: [&str; 3] = ["occluded", "occluded:bulb", "occluded:arm"];

#[test]
fn every_documented_occlusion_flag_has_a_test() {
    let documented = documented_occlusion_flags();
    assert!(documented.len() >= 3, "{documented:?}");
    for f in &documented {
        assert!(
            TESTED_OCCLUSION_FLAGS.contains(&f.as_str()),
            "{f} is documented but has no test"
        );
    }
    for f in TESTED_OCCLUSION_FLAGS {
        assert!(
            documented.iter().any(|d| d == f),
            "{f} is tested but not documented"
        );
    }
}

/// A frame flagged `flag` (with a harmless flag beside it) is skipped and reported with the
/// flag; a frame with only a note is fitted.
fn flag_skips_its_frame(flag: &str) {
    let dir = copy_of_small_vase(&format!("flag-{}", flag.replace(':', "-")));
    edit_manifest(&dir, |m| {
        m.frames[2].flags = vec!["note:retaken".into(), flag.into()];
        m.frames[3].flags = vec!["note:retaken".into()];
    });
    let m = Manifest::load(&dir).expect("manifest");
    let loaded = load_session(&dir, &|| {}).expect("load");
    assert_eq!(
        loaded.skipped_frames,
        vec![crate::fit::load::SkippedFrame {
            index: m.frames[2].index,
            file: m.frames[2].file.clone(),
            flags: vec![flag.to_string()],
        }]
    );
    assert_eq!(loaded.observations.frames.len(), m.frames.len() - 1);
    assert!(loaded
        .observations
        .frames
        .iter()
        .all(|f| f.index != m.frames[2].index));
}

#[test]
fn the_occluded_flag_skips_its_frame() {
    flag_skips_its_frame("occluded");
}

#[test]
fn the_occluded_bulb_flag_skips_its_frame() {
    flag_skips_its_frame("occluded:bulb");
}

#[test]
fn the_occluded_arm_flag_skips_its_frame() {
    flag_skips_its_frame("occluded:arm");
}

/// The report says how many frames were skipped and why: `skipped_frames` with each frame's
/// flags, and one warning per frame naming them; none of them is fitted or held out.
#[test]
fn the_report_lists_the_skipped_frames_with_their_flags() {
    let dir = copy_of_small_vase("skipped-report");
    edit_manifest(&dir, |m| {
        m.frames[0].flags = vec!["occluded:bulb".into()];
        m.frames[5].flags = vec!["occluded:bulb".into(), "occluded:arm".into()];
        m.frames[9].flags = vec!["occluded".into()];
    });
    let options = FitOptions {
        estimate: Estimate::Reflectance,
        images: false,
        holdout_every: 4,
        ..FitOptions::default()
    };
    let out = scratch("skipped-report-fit");
    let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    let m = Manifest::load(&dir).expect("manifest");
    let skipped: Vec<(usize, Vec<String>)> = report
        .skipped_frames
        .iter()
        .map(|f| (f.index, f.flags.clone()))
        .collect();
    assert_eq!(
        skipped,
        vec![
            (m.frames[0].index, vec!["occluded:bulb".to_string()]),
            (
                m.frames[5].index,
                vec!["occluded:bulb".to_string(), "occluded:arm".to_string()]
            ),
            (m.frames[9].index, vec!["occluded".to_string()]),
        ]
    );
    let usable = m.frames.len() - 3;
    let held = report.holdout.as_ref().expect("held out").frames.len();
    assert_eq!(held, usable / 4, "every 4th of the usable frames");
    assert_eq!(report.frames + held, usable);
    let warned = |file: &str, why: &str| {
        report
            .warnings
            .iter()
            .any(|w| w == &format!("{file}: skipped (flagged {why})"))
    };
    assert!(
        warned(&m.frames[5].file, "occluded:bulb, occluded:arm"),
        "{:?}",
        report.warnings
    );
    assert!(
        warned(&m.frames[9].file, "occluded"),
        "{:?}",
        report.warnings
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).expect("read"))
            .expect("json");
    assert_eq!(json["skipped_frames"].as_array().map(Vec::len), Some(3));
    assert_eq!(json["skipped_frames"][1]["flags"][1], "occluded:arm");
}

/// `synth`'s default scene has cast shadows, which the fit drops by its own test on the
/// distance map (`fit::shadows`: the object as a solid between its visible surface and that
/// surface mirrored about its outline's depth). The renderer intersects the true vase. With the
/// shape and lights exact, what the fit's test misses shows as RMS at the truth above the noise;
/// measured: 2.152 against the noise's 2.021 (+6.5%), where the same scene without shadows is at
/// 2.02 (`small_vase_fit_meets_the_accuracy_targets`); with the march's depth tolerance at 1 mm
/// it was 2.231 (+10.4%). The lobe is recovered (rho 0.12%, s 0.13% off). Tolerances: RMS at the
/// truth within 10% of the noise, rho and s within 2%.
#[test]
fn the_fits_shadow_test_misses_few_of_the_renderers_cast_shadows() {
    let dir = scratch("vase-small-shadows");
    let mut config = small_vase_config(CalibrationError::None);
    config.camera.synthetic.cast_shadows = true;
    let scene = Scene::from_config(&config);
    write_session(&scene, &config, &dir).expect("synthetic session");
    let out = scratch("fit-small-shadows");
    let options = FitOptions {
        estimate: Estimate::Reflectance,
        images: false,
        ..FitOptions::default()
    };
    let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    println!(
        "rms at truth {:.3} vs noise {:.3}; rho {:?} s {:?}",
        truth.rms_at_truth,
        truth.expected_rms_at_truth,
        truth.rho_relative_error,
        truth.s_relative_error
    );
    assert!(
        report.counts.shadowed_observations > 1000,
        "{:?}",
        report.counts
    );
    assert!(
        truth.rms_at_truth < 1.10 * truth.expected_rms_at_truth,
        "{truth:?}"
    );
    assert!(truth.rho_relative_error[0] < 0.02, "{truth:?}");
    assert!(truth.s_relative_error[0] < 0.02, "{truth:?}");
}

#[test]
fn small_vase_fit_meets_the_accuracy_targets() {
    let out = scratch("fit-small");
    let options = FitOptions {
        estimate: Estimate::Reflectance,
        ..FitOptions::default()
    };
    let seen = Mutex::new(Vec::<FitProgress>::new());
    let progress = |p: &FitProgress| seen.lock().expect("lock").push(*p);
    let report = fit_session(small_vase(), &out, &options, &progress, &Cancel::new()).expect("fit");
    let truth = report.truth.as_ref().expect("truth block");
    assert!(
        report.rms <= 1.02 * truth.rms_at_truth,
        "rms {} vs {} at truth",
        report.rms,
        truth.rms_at_truth
    );
    // The truth is exact here: the model at the truth is the image noise (sigma 2, quantised).
    assert!(
        (truth.rms_at_truth - truth.expected_rms_at_truth).abs() < 0.05,
        "{truth:?}"
    );
    assert_eq!(truth.rho_relative_error.len(), 1);
    assert!(truth.rho_relative_error[0] < 0.02, "{truth:?}");
    assert!(truth.s_relative_error[0] < 0.02, "{truth:?}");
    assert!(truth.albedo_relative_error_median < 0.02, "{truth:?}");
    assert!(truth.normal_error_deg_median < 1e-3 && truth.light_position_error_mm_max < 1e-6);
    assert!(report.rms_initial > 2.0 * report.rms, "{report:?}");
    assert_eq!(report.estimate, ["reflection", "weights"]);
    assert!(report.rms_reflectance_only.is_none());
    // One round: no round's end to build the weights' prior from, so neither it nor its map.
    assert!(report.weight_prior.is_none());
    assert!(!report.images.iter().any(|i| i == "images/weight_prior.png"));
    assert_eq!(report.calibration, report.calibration_in_force);
    // Progress: once at the start and per iteration, as in the history.
    let seen = seen.into_inner().expect("lock");
    assert_eq!(seen.len(), report.history.len());
    assert!(seen
        .windows(2)
        .all(|w| w[1].iteration == w[0].iteration + 1));
    // The file on disk has the contract's keys.
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("json");
    for key in [
        "solver",
        "estimate",
        "parameters",
        "residuals",
        "rms_initial",
        "rms",
        "wall_seconds",
        "iterations",
        "history",
        "bases",
        "calibration",
        "truth",
    ] {
        assert!(json.get(key).is_some(), "report.json lacks {key}");
    }
    for key in [
        "rms_at_truth",
        "normal_error_deg_median",
        "light_position_error_mm_max",
        "eta_error_max",
    ] {
        assert!(
            json["truth"].get(key).is_some_and(|v| v.is_number()),
            "truth.{key}"
        );
    }
    assert_eq!(json["solver"], "varpro");
    assert_eq!(report.residuals, 3 * report.counts.observations);
    for img in &report.images {
        let decoded = image::open(out.join(img)).expect("image decodes");
        assert!(decoded.width() > 0);
    }
    assert!(report.images.iter().any(|i| i.starts_with("images/strip_")));
    assert!(report.images.iter().any(|i| i == "images/residuals.png"));
    assert!(out.join("weights.npy").is_file());
}

#[test]
fn damaged_frames_are_errors_naming_the_file() {
    // A flipped byte: the checksum catches it.
    let dir = copy_of_small_vase("corrupt");
    let frame = dir.join("frames/0005.png");
    let mut bytes = std::fs::read(&frame).expect("frame");
    let k = bytes.len() / 2;
    bytes[k] ^= 0xff;
    std::fs::write(&frame, &bytes).expect("write");
    let e = load_session(&dir, &|| {})
        .expect_err("corrupt frame")
        .to_string();
    assert!(
        e.contains("frames/0005.png") && e.contains("checksum"),
        "{e}"
    );

    // Missing.
    std::fs::remove_file(&frame).expect("rm");
    let e = load_session(&dir, &|| {})
        .expect_err("missing frame")
        .to_string();
    assert!(
        e.contains("frames/0005.png") && e.contains("cannot read"),
        "{e}"
    );

    // Wrong size and wrong bit depth (no checksum recorded, so the decoder sees them).
    image::RgbImage::new(10, 10)
        .save(&frame)
        .expect("small png");
    edit_manifest(&dir, |m| m.frames[5].sha256 = None);
    let e = load_session(&dir, &|| {})
        .expect_err("wrong size")
        .to_string();
    assert!(e.contains("frames/0005.png") && e.contains("10x10"), "{e}");
    let m = Manifest::load(&dir).expect("manifest");
    let img16 = image::ImageBuffer::<image::Rgb<u16>, _>::new(m.camera.width, m.camera.height);
    img16.save(&frame).expect("16-bit png");
    let e = load_session(&dir, &|| {})
        .expect_err("wrong depth")
        .to_string();
    assert!(e.contains("frames/0005.png") && e.contains("16-bit"), "{e}");
}

#[test]
fn non_finite_samples_are_errors_naming_frame_and_pixel() {
    let dir = copy_of_small_vase("nan");
    let m = Manifest::load(&dir).expect("manifest");
    let (w, h) = (m.camera.width, m.camera.height);
    let mut img = image::Rgb32FImage::new(w, h);
    img.put_pixel(17, 9, image::Rgb([0.5, f32::NAN, 0.5]));
    img.save(dir.join("frames/0003.tiff")).expect("float tiff");
    edit_manifest(&dir, |m| {
        m.camera.bit_depth = None;
        m.frames[3].file = "frames/0003.tiff".into();
        m.frames[3].sha256 = None;
    });
    let e = load_session(&dir, &|| {}).expect_err("NaN sample");
    assert!(
        matches!(&e, FitError::FramePixel { u: 17, v: 9, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("frames/0003.tiff"), "{e}");

    // An infinite range (NaN there means "no data" and is allowed).
    let dir = copy_of_small_vase("inf-range");
    let path = dir.join("range.npy");
    let mut range = crate::session::npy::Array::read(&path).expect("range");
    range.data[4 * w as usize + 11] = f32::INFINITY;
    std::fs::write(&path, range.to_bytes()).expect("write range");
    let e = load_session(&dir, &|| {}).expect_err("infinite range");
    assert!(
        matches!(&e, FitError::FramePixel { u: 11, v: 4, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("range.npy"), "{e}");
}

#[test]
fn rank_deficient_pixels_stay_finite_and_are_counted() {
    // Four lights on one ring (two behind the sphere): pixels see one or two lights, three or six
    // residuals for four weights.
    let s = sphere(&SphereSpec {
        per_ring: 4,
        lamp_heights: vec![0.0],
        ..SphereSpec::small(7)
    });
    let shading = ShadingTable::new(&s.observations);
    let problem = ReflectanceProblem {
        obs: &s.observations,
        shading: &shading,
    };
    for solver in [SolverKind::VarPro, SolverKind::Alternation] {
        let options = Options {
            solver,
            max_iterations: 20,
            ..Options::default()
        };
        let (sol, sum) = solve(
            &problem,
            &BasisSet::generic(1),
            &options,
            &Control::unlimited(),
        )
        .expect("solve");
        assert!(sol.weights.iter().all(|w| w.is_finite()), "{solver:?}");
        assert!(sum.rms.is_finite() && sum.history.iter().all(|r| r.rms.is_finite()));
        assert!(sum.regularised_pixels + sum.held_pixels > 0, "{sum:?}");
        assert!(sol.set.theta().iter().all(|x| x.is_finite()));
    }
}

#[test]
fn fit_options_from_json_deny_unknown_fields() {
    let o: FitOptions =
        serde_json::from_str(r#"{"solver": "alternation", "max_iterations": 5}"#).expect("valid");
    assert_eq!(o.solver, SolverKind::Alternation);
    assert_eq!(o.max_iterations, 5);
    // Unset fields take the defaults: `auto` (the model selection) is what a scan's fit does
    // unless told.
    assert_eq!(o.estimate, Estimate::Auto);
    let e = serde_json::from_str::<FitOptions>(r#"{"solvr": "varpro"}"#).expect_err("unknown");
    assert!(e.to_string().contains("solvr"), "{e}");
    let bad = FitOptions {
        specular_bases: crate::fit::linear::MAX_BASES - 2,
        ..FitOptions::default()
    };
    assert!(bad
        .validate()
        .expect_err("invalid")
        .to_string()
        .contains("specular_bases"));
    // The lobes over HTTP's JSON, and a bad count or f0 named.
    let o: FitOptions =
        serde_json::from_str(r#"{"lobes": ["ggx"], "diffuse": "fresnel", "fresnel_f0": [0.05]}"#)
            .expect("valid");
    assert_eq!(o.lobes, [crate::model::LobeKind::Ggx]);
    assert_eq!(o.diffuse, crate::model::DiffuseLaw::Fresnel);
    assert!(o.validate().is_ok());
    let named = |o: FitOptions| o.validate().expect_err("invalid").to_string();
    let two = FitOptions {
        estimate: Estimate::Full,
        lobes: vec![crate::model::LobeKind::Ggx; 2],
        ..FitOptions::default()
    };
    assert!(named(two).contains("lobes"));
    let f0 = FitOptions {
        fresnel_f0: vec![1.5],
        ..FitOptions::default()
    };
    assert!(named(f0).contains("fresnel_f0"));
    assert!(serde_json::from_str::<FitOptions>(r#"{"lobes": ["phong"]}"#).is_err());
}

/// A glossy small vase (exact calibration and range) whose highlights saturate at its
/// reference exposure (2 s: radiance x2 in 8 bits; 35% of the samples clip), fitted three ways:
/// that exposure with the saturated samples excluded (the paper's rule), the same exposure with
/// them censored (lower bounds, `fit::censor`), and bracketed `[2, 0.5, 0.125]`, whose
/// unsaturated exposures are fused (`fit::io::load::fuse`) into the observations the single
/// exposure loses. The errors of `s`, `rho` and the specular-only image against the truth are
/// printed (the HDR issue's note quotes them). Expectations: censored within 5% and its
/// objective minimised to the truth's level; bracketed within 2%; the highlights of both
/// nearer the truth than the excluded fit's. On btfrig's own model the excluded fit's `s` and
/// `rho` are not clearly off (the samples left around a clipped highlight still pin an exact
/// lobe), but its specular image is (relative error 1.38: weights fitted to the few samples a
/// pixel's lobe leaves). Censored, a bound leaves a weight free above it; the weights'
/// noise-scaled prior ([`crate::fit::weight_prior`]) holds those (measured in one run: 0.041
/// relative with it, 8.3 without; bracketed 0.012).
#[test]
fn a_bracket_or_censored_samples_recover_the_highlights_a_single_exposure_clips() {
    let fit = |exposures: Vec<f64>, saturation: Saturation, name: &str| -> (Report, PathBuf) {
        let dir = scratch(name);
        let mut config = small_vase_config(CalibrationError::None);
        config.camera.exposures_s = exposures;
        let scene = Scene::from_config(&config);
        write_session(&scene, &config, &dir).expect("synthetic session");
        // Images for the censored fit alone: its prior's map is checked.
        let options = FitOptions {
            estimate: Estimate::Reflectance,
            images: saturation == Saturation::Censored,
            saturation,
            ..FitOptions::default()
        };
        let out = scratch(&format!("{name}-fit"));
        let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
        (report, out)
    };
    let (single, _) = fit(vec![2.0], Saturation::Exclude, "glossy-single");
    let (censored, censored_out) = fit(vec![2.0], Saturation::Censored, "glossy-censored");
    let (bracket, _) = fit(
        vec![3.0, 0.75, 0.1875],
        Saturation::Exclude,
        "glossy-bracket",
    );
    let truth = |r: &Report| r.truth.clone().expect("truth");
    let (ts, tc, tb) = (truth(&single), truth(&censored), truth(&bracket));
    for (name, r, t) in [
        ("excluded", &single, &ts),
        ("censored", &censored, &tc),
        ("bracket", &bracket, &tb),
    ] {
        println!(
            "{name}: rho {:.4} s {:.4} specular image rms {:.3} ({:.4} relative); {} saturated, \
             {} censored, {} observations, rms {:.4} (at truth {:.4}), {} iterations, censoring \
             {:?}, prior {:?}",
            t.rho_relative_error[0],
            t.s_relative_error[0],
            t.specular_image_rms,
            t.specular_image_relative_error,
            r.counts.saturated_observations,
            r.counts.censored_observations,
            r.counts.observations,
            r.rms,
            t.rms_at_truth,
            r.iterations,
            r.censoring,
            r.weight_prior
                .as_ref()
                .map(|p| (p.binding_pixels, p.bases.clone()))
        );
    }
    // Kept as bounds but for the pixels without an unsaturated sample.
    assert!(
        censored.counts.censored_observations > single.counts.saturated_observations / 2,
        "the censored fit keeps what the excluded one drops: {:?}",
        censored.counts
    );
    assert_eq!(
        censored.counts.censored_observations + censored.counts.saturated_observations,
        single.counts.saturated_observations
    );
    let c = censored.censoring.expect("censoring reported");
    assert!(c.settled && c.satisfied_channels > 0, "{c:?}");
    assert!(tc.rho_relative_error[0] < 0.05, "{tc:?}");
    assert!(tc.s_relative_error[0] < 0.05, "{tc:?}");
    // The censored objective is minimised at least as well as the truth meets it.
    assert!(
        censored.rms <= tc.rms_at_truth * 1.01,
        "rms {} vs {} at the truth",
        censored.rms,
        tc.rms_at_truth
    );
    // The prior holds the weights a bound leaves free: no weight stands out, and the
    // highlights come out within 5% (measured 4.05%), far nearer than the excluded fit's.
    let prior = censored
        .weight_prior
        .as_ref()
        .expect("the censored fit has a prior");
    assert!(prior.binding_pixels > 0, "{prior:?}");
    assert_eq!(
        censored.weight_outliers.count, 0,
        "{:?}",
        censored.weight_outliers
    );
    assert!(tc.specular_image_relative_error < 0.05, "{tc:?}");
    assert!(
        tc.specular_image_rms < ts.specular_image_rms / 4.0,
        "censored {} vs excluded {}",
        tc.specular_image_rms,
        ts.specular_image_rms
    );
    // One-round fits have no prior; the censored one's is mapped, white where it binds.
    assert!(single.weight_prior.is_none() && bracket.weight_prior.is_none());
    let map = image::open(censored_out.join("images/weight_prior.png"))
        .expect("the prior's map")
        .to_rgb8();
    let white = map.pixels().filter(|p| p.0 == [255, 255, 255]).count();
    assert_eq!(white, prior.binding_pixels);
    assert!(
        single.counts.saturated_observations > 1000,
        "the reference exposure clips: {:?}",
        single.counts
    );
    assert!(
        bracket.counts.saturated_observations < single.counts.saturated_observations / 20,
        "the bracket keeps what the reference clips: {:?}",
        bracket.counts
    );
    assert!(tb.rho_relative_error[0] < 0.02, "{tb:?}");
    assert!(tb.s_relative_error[0] < 0.02, "{tb:?}");
    assert!(
        tb.specular_image_rms < ts.specular_image_rms / 4.0,
        "bracket {} vs excluded {}",
        tb.specular_image_rms,
        ts.specular_image_rms
    );
    // Noise-weighted, the RMS is the reference exposure's noise (sigma 2, quantised).
    assert!(
        (bracket.rms / tb.expected_rms_at_truth - 1.0).abs() < 0.05,
        "rms {} vs {}",
        bracket.rms,
        tb.expected_rms_at_truth
    );
}

/// A glaze as a physically based renderer has it: a GGX lobe with Schlick's Fresnel and a
/// diffuse body under the coat (`synth --lobe ggx --diffuse fresnel`, the paper's calibration
/// error, exact range). Fitted with that model, the rig calibration comes back to the noise
/// floor; fitted with eq 2's Gaussian lobe and Lambert's diffuse, the coat's darkening towards
/// grazing light is explained by moving the lamps, which end far off (measured 118 mm, against
/// 24 mm as commanded): the Mitsuba renders' gap in miniature (docs/renders.md).
#[test]
fn a_coated_glaze_is_fitted_by_its_own_model_and_biases_eq_2s() {
    use crate::model::{DiffuseLaw, LobeKind};
    let dir = scratch("vase-small-coated");
    let mut config = small_vase_config(CalibrationError::Paper);
    config.camera.synthetic.lobe = LobeKind::Ggx;
    config.camera.synthetic.diffuse_law = DiffuseLaw::Fresnel;
    let scene = Scene::from_config(&config);
    write_session(&scene, &config, &dir).expect("synthetic session");
    let fit = |lobe: LobeKind, diffuse: DiffuseLaw, name: &str| {
        let options = FitOptions {
            estimate: Estimate::Calibration,
            lobes: vec![lobe],
            diffuse,
            images: false,
            ..FitOptions::default()
        };
        let out = scratch(name);
        fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit")
    };
    let own = fit(LobeKind::Ggx, DiffuseLaw::Fresnel, "coated-own");
    let t = own.truth.as_ref().expect("truth block");
    assert_eq!(own.bases[3].lobe, crate::model::Lobe::Ggx { f0: 0.04 });
    assert_eq!(own.bases[0].diffuse_law, DiffuseLaw::Fresnel);
    assert!(own.rms <= 1.02 * t.rms_at_truth, "{own:?}");
    assert!(t.light_position_error_mm_max < 1.0, "{t:?}");
    assert!(t.eta_error_max < 1e-3, "{t:?}");
    assert!(
        t.rho_relative_error[0] < 0.01 && t.s_relative_error[0] < 0.01,
        "{t:?}"
    );
    let eq2 = fit(LobeKind::Gaussian, DiffuseLaw::Lambert, "coated-eq2");
    let t2 = eq2.truth.as_ref().expect("truth block");
    assert!(t2.light_position_error_mm_max > 50.0, "{t2:?}");
    assert!(eq2.rms > 1.3 * own.rms, "{} vs {}", eq2.rms, own.rms);
}
