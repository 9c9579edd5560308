//! Sessions rendered by a renderer btfrig did not write (Mitsuba 3, `tools/render_mitsuba.py`;
//! how and why: docs/renders.md, tests/data/README.md). The sessions are committed, so these
//! tests need no renderer.
//!
//! - every render loads through `fit::load` and its truth is consistent with the manifest, the
//!   default plan, the paper-like calibration error, the range noise, and the eq 11 normals of
//!   btfrig's own model code;
//! - `fit --estimate full` on the vase, with the defaults and with the renders' lobe and the
//!   coat's diffuse law, against bounds on its accuracy (issue 13's targets where they are met).

use std::path::{Path, PathBuf};

use btfrig::config::Config;
use btfrig::fit::load::load_session;
use btfrig::fit::truth::read_truth;
use btfrig::fit::{fit_session, Cancel, Estimate, FitOptions};
use btfrig::geometry::Camera;
use btfrig::model::{DiffuseLaw, LobeKind};
use btfrig::rig::plan::Plan;
use btfrig::session::npy::Array;
use btfrig::session::Manifest;
use btfrig::synth::scene::paper_calibration;
use btfrig::synth::truth::pixel_point;
use nalgebra::{Matrix3x4, Vector3};

const RENDERS: [&str; 3] = ["mitsuba-vase", "mitsuba-tile", "mitsuba-jar"];

fn session(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// The fields `truth.json` has beyond `btfrig synth`'s (read as plain JSON).
fn extras(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("truth/truth.json")).expect("truth.json");
    serde_json::from_str(&text).expect("truth.json parses")
}

fn camera(manifest: &Manifest) -> Camera {
    let c = &manifest.camera;
    Camera::new(
        Matrix3x4::from_fn(|r, k| c.projection[r][k]),
        c.width,
        c.height,
    )
    .expect("camera")
}

#[test]
fn every_render_loads_and_its_truth_is_consistent() {
    let config = Config::embedded_default().expect("default config");
    let plan = Plan::from_config(&config).expect("default plan");
    for name in RENDERS {
        let dir = session(name);
        let manifest = Manifest::load(&dir).expect("manifest");
        let (w, h) = (manifest.camera.width, manifest.camera.height);
        assert_eq!((w, h), (256, 192), "{name}");
        assert!(manifest.complete, "{name}");

        // The default plan: same heights, angles and order, skipped positions skipped.
        assert_eq!(manifest.frames.len(), plan.positions.len(), "{name}");
        for (f, p) in manifest.frames.iter().zip(&plan.positions) {
            assert_eq!((f.index, f.height), (p.index, p.height), "{name}");
            assert_eq!(f.angle_deg, Some(p.angle_deg), "{name}");
            assert!(
                f.sha256.is_some(),
                "{name}: frame {} has no checksum",
                f.index
            );
        }

        // The loader checks every frame (present, size, bit depth, checksum).
        let loaded = load_session(&dir, &|| {}).expect("fit::load");
        assert_eq!(loaded.observations.frames.len(), manifest.frames.len());
        assert!(loaded.skipped_frames.is_empty(), "{name}");
        let pixels = loaded.observations.pixel_count();
        assert!(pixels > 5_000, "{name}: {pixels} pixels");

        let truth = read_truth(&dir, "truth/truth.json", w, h).expect("truth");
        let t = &truth.manifest;
        assert_eq!(t.calibration_in_force, manifest.calibration, "{name}");
        assert_eq!(t.lights.len(), manifest.frames.len(), "{name}");
        assert!(t.cast_shadows, "{name}");
        // The true calibration is `synth --calibration-error paper`'s for the same seed.
        let paper = paper_calibration(t.seed, &manifest.calibration);
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(
            close(&paper.q, &t.calibration.q),
            "{name}: {paper:?} vs {:?}",
            t.calibration
        );
        assert!(close(&paper.t, &t.calibration.t), "{name}");
        assert!(close(&paper.eta, &t.calibration.eta), "{name}");
        let mut worst_commanded: f64 = 0.0;
        for (f, l) in manifest.frames.iter().zip(&t.lights) {
            assert_eq!((l.index, l.height), (f.index, f.height), "{name}");
            let rig = Vector3::from(f.light_rig.expect("light_rig"));
            let commanded = Vector3::from(f.light_object.expect("light_object"));
            assert!((manifest.calibration.apply(rig) - commanded).norm() < 1e-9);
            let true_light = Vector3::from(l.light_object);
            assert!(
                (t.calibration.apply(rig) - true_light).norm() < 1e-6,
                "{name}"
            );
            // The paper-like offset: ~1% scale, 1.5 deg, 20 mm at a 500-700 mm lamp.
            let off = (true_light - commanded).norm();
            assert!(
                (5.0..=45.0).contains(&off),
                "{name}: lamp {} off by {off} mm",
                f.index
            );
            worst_commanded = worst_commanded.max(off);
            let ratio = l.eta / manifest.calibration.eta[l.height];
            assert!((0.9..=1.1).contains(&ratio), "{name}: eta ratio {ratio}");
            assert_eq!(l.eta, t.calibration.eta[l.height]);
        }

        // Mask, truth distances and range map agree; the range map is noisy but close.
        let mask = &loaded.maps.mask;
        let range = Array::read(&dir.join("range.npy")).expect("range.npy");
        assert_eq!(mask.len(), (w * h) as usize, "{name}: mask size");
        let mut sq = 0.0;
        let mut count = 0usize;
        for (i, &inside) in mask.iter().enumerate() {
            let (d, r) = (truth.distance.data[i], range.data[i]);
            assert_eq!(d.is_finite(), inside, "{name}: distance vs mask at {i}");
            assert_eq!(r.is_finite(), inside, "{name}: range vs mask at {i}");
            if inside {
                assert!((800.0..1100.0).contains(&d), "{name}: distance {d} at {i}");
                sq += f64::from(r - d).powi(2);
                count += 1;
            }
        }
        assert_eq!(count, t.object_pixels, "{name}");
        let range_rms = (sq / count as f64).sqrt();
        assert!(
            (0.3..=2.0).contains(&range_rms),
            "{name}: range RMS {range_rms}"
        );

        // The truth's normals are the eq 11 normals of the true distances by btfrig's own code.
        let cam = camera(&manifest);
        let lambda: Vec<f64> = truth.distance.data.iter().map(|&v| f64::from(v)).collect();
        let mut worst: f64 = 0.0;
        for i in (0..mask.len()).filter(|&i| mask[i]) {
            let (_, p) = pixel_point(&cam, &lambda, mask, w as usize, h as usize, i)
                .expect("every mask pixel has a normal");
            let nt = Vector3::from_fn(|c, _| f64::from(truth.normals.data[3 * i + c]));
            worst = worst.max(p.n.dot(&nt).clamp(-1.0, 1.0).acos().to_degrees());
            assert!(
                p.n.dot(&(p.camera - p.x)) > 0.0,
                "{name}: normal faces away"
            );
        }
        assert!(
            worst < 0.05,
            "{name}: truth normals off eq 11 by {worst} deg"
        );

        // The renders' own noise level is recorded and plausible for sigma = 2 plus sampling.
        let x = extras(&dir);
        let noise = x["noise_rms"].as_f64().expect("noise_rms");
        assert!((1.0..=5.0).contains(&noise), "{name}: noise_rms {noise}");
        assert_eq!(x["renderer"]["name"], "mitsuba");
        println!(
            "{name}: {} frames, {pixels} pixels fitted of {count}, noise RMS {noise:.3} \
             (lit {:.3}, Monte Carlo {:.3}), range RMS {range_rms:.2} mm, lamps as commanded up \
             to {worst_commanded:.1} mm off",
            manifest.frames.len(),
            x["noise_rms_lit"].as_f64().unwrap_or(f64::NAN),
            x["noise_rms_monte_carlo"].as_f64().unwrap_or(f64::NAN),
        );
    }
}

/// `fit --estimate full` (inverse-square fall-off, cast shadows) on the vase render, against
/// the renderer's truth. Issue 13's targets (normals 1 deg, lights 3 mm, eta 1%, RMS within
/// 15% of the noise) are not met yet; these bounds pin what fall-off and shadows bought, with
/// some margin over what was measured (docs/renders.md): without fall-off the same fit gave
/// eta ratios 30-42% off, the worst light 263 mm, normals 2.2 deg and RMS 1.6x the noise.
#[test]
fn full_fit_on_a_render_models_the_falloff() {
    let fit = fit_and_print("mitsuba-vase", 1, FitOptions::default());
    assert!(fit.eta_ratio_error <= 0.03, "{fit:?}");
    assert!(fit.rms_over_noise <= 1.5, "{fit:?}");
    assert!(fit.normal_error_deg <= 1.7, "{fit:?}");
    assert!(fit.worst_light_mm <= 120.0, "{fit:?}");
}

/// The same with the model terms the renders' BSDFs have: the microfacet lobe (GGX, with
/// Schlick's Fresnel and Smith masking) and roughplastic's diffuse under a dielectric coat
/// (`fit --lobe ggx --diffuse fresnel`). Issue 13's normals, eta and RMS targets are met on this
/// render; the lamps are not (measured 10.7 mm against 3 mm; eq 2's model: 91 mm).
#[test]
fn full_fit_on_a_render_with_its_lobe_and_the_coats_diffuse_law() {
    let options = FitOptions {
        lobes: vec![LobeKind::Ggx],
        diffuse: DiffuseLaw::Fresnel,
        ..FitOptions::default()
    };
    let fit = fit_and_print("mitsuba-vase", 1, options);
    assert!(fit.normal_error_deg <= 1.0, "{fit:?}");
    assert!(fit.eta_ratio_error <= 0.01, "{fit:?}");
    assert!(fit.rms_over_lit_noise <= 1.15, "{fit:?}");
    assert!(fit.worst_light_mm <= 20.0, "{fit:?}");
}

/// The same on every render (slow in a debug build): `cargo test --release --test renders --
/// --ignored --nocapture` prints the figures of docs/renders.md.
#[test]
#[ignore = "minutes: fits all three renders; run for the figures of docs/renders.md"]
fn full_fit_on_every_render_prints_its_figures() {
    use btfrig::geometry::Falloff;
    let renders = [
        ("mitsuba-vase", 1, LobeKind::Ggx),
        ("mitsuba-tile", 1, LobeKind::Beckmann),
        ("mitsuba-jar", 2, LobeKind::Ggx),
    ];
    for (name, specular_bases, lobe) in renders {
        for (falloff, shadows) in [
            (Falloff::InverseSquare, true),
            (Falloff::InverseSquare, false),
            (Falloff::None, true),
        ] {
            println!("{name}: falloff {falloff:?}, shadows {shadows}");
            let options = FitOptions {
                falloff: Some(falloff),
                shadows,
                ..FitOptions::default()
            };
            fit_and_print(name, specular_bases, options);
        }
        for (lobe, diffuse) in [
            (lobe, DiffuseLaw::Lambert),
            (LobeKind::Gaussian, DiffuseLaw::Fresnel),
            (lobe, DiffuseLaw::Fresnel),
        ] {
            println!("{name}: lobe {lobe:?}, diffuse {diffuse:?}");
            let options = FitOptions {
                lobes: vec![lobe],
                diffuse,
                ..FitOptions::default()
            };
            fit_and_print(name, specular_bases, options);
        }
    }
}

/// What a fit on a render got right, against the renderer's truth.
#[derive(Debug)]
#[allow(dead_code)] // Read through `Debug` in the assertions' messages.
struct RenderFit {
    rms_over_noise: f64,
    /// Over `noise_rms_lit`, the noise of pixels lit in every channel (docs/renders.md).
    rms_over_lit_noise: f64,
    normal_error_deg: f64,
    worst_light_mm: f64,
    /// The largest relative error of a fitted eta ratio to the reference height.
    eta_ratio_error: f64,
}

fn fit_and_print(name: &str, specular_bases: usize, options: FitOptions) -> RenderFit {
    let dir = session(name);
    let out = std::env::temp_dir().join(format!("btfrig-renders-{name}-{}", std::process::id()));
    let options = FitOptions {
        estimate: Estimate::Full,
        specular_bases,
        images: false,
        ..options
    };
    let report = fit_session(&dir, &out, &options, &|_| {}, &Cancel::new()).expect("fit");
    assert!(
        report.rms.is_finite() && report.rms > 0.0,
        "rms {}",
        report.rms
    );
    assert!(out.join("report.json").is_file());
    let truth = report.truth.as_ref().expect("truth block");
    let noise = extras(&dir)["noise_rms"].as_f64().expect("noise_rms");
    let t = read_truth(&dir, "truth/truth.json", 256, 192).expect("truth");
    // Eta ratios to the reference height, fitted against true.
    let mut heights: Vec<usize> = t.manifest.lights.iter().map(|l| l.height).collect();
    heights.sort_unstable();
    heights.dedup();
    let reference = report.eta_reference_height.unwrap_or(heights[0]);
    let ratio = |c: &btfrig::geometry::Calibration, h: usize| c.eta[h] / c.eta[reference];
    let mut eta_ratio_error: f64 = 0.0;
    let ratios: Vec<String> = heights
        .iter()
        .map(|&h| {
            let (fitted, want) = (
                ratio(&report.calibration, h),
                ratio(&t.manifest.calibration, h),
            );
            eta_ratio_error = eta_ratio_error.max((fitted / want - 1.0).abs());
            format!(
                "h{h} {fitted:.3} (true {want:.3}, error {:+.1}%)",
                100.0 * (fitted / want - 1.0)
            )
        })
        .collect();
    println!(
        "{name} full fit: rms {:.3} (initial {:.3}) vs noise {noise:.3} (ratio {:.2}); rms at the \
         stand-in truth {:.3}; median normal error {:.2} deg; worst light {:.1} mm; eta error max \
         {:.3}; eta ratios to h{reference}: {}; {} iterations, {:.0} s, {:?}",
        report.rms,
        report.rms_initial,
        report.rms / noise,
        truth.rms_at_truth,
        truth.normal_error_deg_median,
        truth.light_position_error_mm_max,
        truth.eta_error_max,
        ratios.join(", "),
        report.iterations,
        report.wall_seconds,
        report.termination,
    );
    if let Some(s) = &truth.shape {
        println!(
            "  shape: normals {:.2} -> {:.2} deg median (p90 {:.2}); distance {:.2} -> {:.2} mm",
            s.normal_error_deg_median_initial,
            s.normal_error_deg_median,
            s.normal_error_deg_p90,
            s.distance_error_mm_median_initial,
            s.distance_error_mm_median
        );
    }
    let _ = std::fs::remove_dir_all(&out);
    RenderFit {
        rms_over_noise: report.rms / noise,
        rms_over_lit_noise: report.rms / extras(&dir)["noise_rms_lit"].as_f64().expect("lit"),
        normal_error_deg: truth.normal_error_deg_median,
        worst_light_mm: truth.light_position_error_mm_max,
        eta_ratio_error,
    }
}
