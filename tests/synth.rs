//! Synthetic scenes against the forward model: at the TRUE parameters the model explains every
//! rendered, usable, unsaturated observation down to the noise (σ plus quantisation); at the
//! initial parameters a fit would start from (commanded lights under the calibration in force,
//! the noisy range map) it is far off. And `btfrig synth` writes, for every scene, a session
//! that `session::Manifest::load` accepts, with its ground truth beside it.

use std::path::{Path, PathBuf};
use std::process::Command;

use btfrig::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use btfrig::model::{predict, Light, SurfacePoint};
use btfrig::rig::plan::Plan;
use btfrig::session::Manifest;
use btfrig::synth::range::range_map;
use btfrig::synth::render::SATURATION;
use btfrig::synth::truth::pixel_point;
use btfrig::synth::{Size, SyntheticCamera, TruthManifest};
use sha2::{Digest, Sha256};

const SCENES: [(SceneKind, &str); 4] = [
    (SceneKind::Sphere, "sphere"),
    (SceneKind::Vase, "vase"),
    (SceneKind::Tile, "tile"),
    (SceneKind::TwoGlaze, "two-glaze"),
];

/// The small-size config of `kind` with paper-like calibration error and range noise.
fn small_config(kind: SceneKind) -> Config {
    let mut config = Config::embedded_default().expect("embedded default config");
    let spec = &mut config.camera.synthetic;
    spec.scene = kind;
    spec.seed = 7;
    spec.calibration_error = CalibrationError::Paper;
    spec.range_noise = RangeNoiseKind::Paper;
    // The forward model's own scenes: it has no cast shadows, and this test checks that it
    // explains them to the noise (fit::tests covers the shadowed default).
    spec.cast_shadows = false;
    Size::Small.apply(&mut config.camera);
    config
}

/// Sum of squared residuals and count of residuals (per channel) of the model against frames.
#[derive(Debug, Default, Clone, Copy)]
struct Rms {
    sum: f64,
    n: usize,
}

impl Rms {
    fn add(&mut self, r: f64) {
        self.sum += r * r;
        self.n += 1;
    }
    fn value(&self) -> f64 {
        (self.sum / self.n as f64).sqrt()
    }
}

/// RMS of `model − pixel` (8-bit units) over observations usable under both the true and the
/// initial geometry and unsaturated, at the truth and at the initial parameters. Every
/// `stride`-th plan position, to stay fast in a debug build.
fn rms_truth_and_initial(kind: SceneKind, stride: usize) -> (Rms, Rms, f64) {
    let config = small_config(kind);
    let cam = SyntheticCamera::from_config(&config).expect("synthetic camera");
    let scene = cam.scene();
    let truth = cam.truth();
    let plan = Plan::from_config(&config).expect("plan");
    let in_force = config.calibration();
    assert_ne!(scene.calibration, in_force, "paper calibration error is on");

    // Initial shape: eq 11 normals from the range finder's noisy distances, same mask.
    let range = range_map(scene, truth);
    let initial: Vec<Option<SurfacePoint>> = truth
        .pixels
        .iter()
        .map(|&i| {
            pixel_point(
                cam.camera(),
                &range,
                &truth.mask,
                truth.width,
                truth.height,
                i,
            )
            .map(|(_, p)| p)
        })
        .collect();

    let scale = cam.intensity_scale();
    let (mut at_truth, mut at_init) = (Rms::default(), Rms::default());
    for p in plan.positions.iter().step_by(stride) {
        let image = cam.frame(p.height, p.angle_deg).expect("frame");
        let true_light = cam.true_light(p.height, p.angle_deg).expect("light");
        let commanded = Light::fixed(
            p.light_object.into(),
            in_force.eta[p.height],
            in_force.falloff,
        );
        for (k, &i) in truth.pixels.iter().enumerate() {
            let (u, v) = ((i % truth.width) as u32, (i / truth.width) as u32);
            let px = image.get_pixel(u, v).0;
            if px.contains(&SATURATION) {
                continue;
            }
            let Some(init_point) = &initial[k] else {
                continue;
            };
            let w = truth.pixel_weights(k);
            let t = predict(&truth.points[k], &true_light, &scene.bases, w);
            let s = predict(init_point, &commanded, &scene.bases, w);
            if !(t.shading.usable() && s.shading.usable()) {
                continue;
            }
            for (c, &value) in px.iter().enumerate() {
                at_truth.add(t.rgb[c] * scale - f64::from(value));
                at_init.add(s.rgb[c] * scale - f64::from(value));
            }
        }
    }
    (at_truth, at_init, scene.sigma)
}

#[test]
fn model_at_truth_explains_frames_down_to_the_noise_and_initial_is_far_off() {
    let mut report = Vec::new();
    for (kind, name) in SCENES {
        let (truth, init, sigma) = rms_truth_and_initial(kind, 12);
        let (rt, ri) = (truth.value(), init.value());
        let quantised = (sigma * sigma + 1.0 / 12.0).sqrt();
        report.push(format!(
            "{name}: {} residuals, rms at truth {rt:.5} (sigma {sigma}, sqrt(sigma^2+1/12) \
             {quantised:.4}, ratio {:.4}), rms at initial {ri:.4} = {:.1} x truth",
            truth.n,
            rt / sigma,
            ri / rt
        ));
        assert!(truth.n > 20_000, "{name}: only {} residuals", truth.n);
        assert!(
            (rt / sigma - 1.0).abs() < 0.05,
            "{name}: rms at truth {rt} vs sigma {sigma}"
        );
        assert!(
            (rt / quantised - 1.0).abs() < 0.02,
            "{name}: rms at truth {rt} vs sqrt(sigma^2 + 1/12) = {quantised}"
        );
        assert!(ri > 3.0 * rt, "{name}: rms at initial {ri} vs truth {rt}");
    }
    println!("MEASUREMENT\n{}", report.join("\n"));
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("btfrig-synth-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The checks a reader of a synthetic session relies on.
fn check_session(dir: &Path, name: &str, frames: usize) {
    let manifest = Manifest::load(dir).unwrap_or_else(|e| panic!("{name}: {e}"));
    manifest
        .validate(&dir.join("session.json"))
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    assert!(manifest.complete, "{name}");
    assert_eq!(manifest.frames.len(), frames, "{name}");
    for f in &manifest.frames {
        let bytes = std::fs::read(dir.join(&f.file)).unwrap_or_else(|e| panic!("{}: {e}", f.file));
        assert_eq!(
            f.sha256.as_deref(),
            Some(format!("{:x}", Sha256::digest(&bytes)).as_str()),
            "{name}: {}",
            f.file
        );
    }
    let truth_file = manifest
        .truth
        .as_deref()
        .unwrap_or_else(|| panic!("{name}: session.json names no truth"));
    let truth = TruthManifest::read(&dir.join(truth_file)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(truth.lights.len(), manifest.frames.len(), "{name}");
    assert!(
        (3_000..=9_000).contains(&truth.object_pixels),
        "{name}: small size has {} object pixels",
        truth.object_pixels
    );
    let truth_dir = dir.join(truth_file).parent().map(Path::to_path_buf);
    let truth_dir = truth_dir.unwrap_or_else(|| dir.to_path_buf());
    for array in [
        &truth.distance,
        &truth.weights,
        &truth.normals,
        &truth.normals_analytic,
    ] {
        let p = truth_dir.join(array);
        assert!(p.is_file(), "{name}: missing {}", p.display());
    }
}

#[test]
fn btfrig_synth_writes_a_valid_session_with_truth_for_every_scene() {
    // The default config with a 30-degree plan (17 frames instead of 102), to stay fast in a
    // debug build; everything else as shipped.
    let mut c = Config::embedded_default().expect("embedded default config");
    c.plan.step_deg = 30.0;
    let frames = Plan::from_config(&c).expect("plan").positions.len();
    let config = scratch("config.toml");
    std::fs::write(&config, toml::to_string(&c).expect("config serialises")).expect("write config");
    for (_, name) in SCENES {
        let dir = scratch(name);
        let out = Command::new(env!("CARGO_BIN_EXE_btfrig"))
            .args(["synth", "--scene", name, "--size", "small", "--seed", "3"])
            .arg("--config")
            .arg(&config)
            .args(["--calibration-error", "paper", "--range-noise", "paper"])
            .arg("--out")
            .arg(&dir)
            .output()
            .expect("run btfrig synth");
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        check_session(&dir, name, frames);
        let _ = std::fs::remove_dir_all(&dir);
    }
    let _ = std::fs::remove_file(&config);
}
