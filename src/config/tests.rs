//! Loading, parse errors, validation messages and the camera projection of `Config`.

use nalgebra::Vector3;

use super::*;

fn err_of(s: &str) -> String {
    match Config::from_toml_str(s) {
        Ok(_) => panic!("config was accepted:\n{s}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn embedded_default_parses_validates_and_matches_code_defaults() {
    let c = Config::embedded_default().expect("default.toml must load");
    assert_eq!(
        c,
        Config::default(),
        "default.toml and Default impls differ"
    );
    // An empty file means every default.
    assert_eq!(Config::from_toml_str("").expect("empty"), Config::default());
}

#[test]
fn example_lab_parses_and_validates() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/example-lab.toml");
    let c = Config::load(path).expect("example-lab.toml must load");
    assert_eq!(c.rig.port, "/dev/ttyUSB0");
    assert!(!c.rig.is_simulated());
    assert_eq!(c.camera.backend, CameraBackend::Command);
    assert!(c.camera.command.template.starts_with("gphoto2"));
    assert_eq!(c.camera.exposures_s, [0.125, 0.03125, 0.5]);
    assert!(c.camera.command.template.contains("shutterspeed={shutter}"));
}

#[test]
fn exposures_are_one_number_or_a_bracket_and_bad_ones_are_named() {
    let c = Config::from_toml_str("[camera]\nexposure_s = 0.5\n").expect("one number");
    assert_eq!(c.camera.exposures_s, [0.5]);
    let c = Config::from_toml_str("[camera]\nexposures_s = [0.5, 0.125, 2]\n").expect("bracket");
    assert_eq!(c.camera.exposures_s, [0.5, 0.125, 2.0]);
    assert_eq!(c.camera.reference_exposure(), 0.5);
    // Saved and read back, a bracket is the same config (what a session's capture.toml does).
    let back = Config::from_toml_str(&toml::to_string(&c).expect("toml")).expect("round trip");
    assert_eq!(back, c);
    let e = err_of("[camera]\nexposures_s = []\n");
    assert!(e.contains("camera.exposures_s must list 1 to 16"), "{e}");
    let e = err_of("[camera]\nexposures_s = [0.5, -1.0]\n");
    assert!(
        e.contains("camera.exposures_s[1] must be a finite time > 0"),
        "{e}"
    );
    let e = err_of("[camera]\nexposures_s = [0.5, nan]\n");
    assert!(e.contains("camera.exposures_s[1]"), "{e}");
    let e = err_of("[camera]\nexposures_s = [0.5, 0.25, 0.5]\n");
    assert!(
        e.contains("camera.exposures_s[2] (0.5 s) repeats camera.exposures_s[0]"),
        "{e}"
    );
    let e = err_of("[camera]\nexposures_s = [\"1/8\"]\n");
    assert!(e.contains("camera.exposures_s"), "{e}");
    let e = err_of("[camera]\nexposure_s = 0.5\nexposures_s = [0.5, 1.0]\n");
    assert!(e.contains("duplicate field"), "{e}");
    let e = err_of(&format!(
        "[camera]\nexposures_s = [{}]\n",
        vec!["1"; 17].join(", ")
    ));
    assert!(e.contains("found 17"), "{e}");
    // A command camera must be told each exposure of a bracket.
    let e = err_of(
        "[camera]\nbackend = \"command\"\nexposures_s = [0.5, 1.0]\n\
         [camera.command]\ntemplate = \"gphoto2 --filename {path}\"\n",
    );
    assert!(
        e.contains("camera.command.template has neither {exposure_s} nor {shutter}"),
        "{e}"
    );
    Config::from_toml_str(
        "[camera]\nbackend = \"command\"\nexposures_s = [0.5, 1.0]\n\
         [camera.command]\ntemplate = \"shoot --t {exposure_s} {path}\"\n",
    )
    .expect("told by a placeholder");
}

#[test]
fn malformed_toml_names_file_and_line() {
    let e = err_of("[rig]\nport = \"sim\"\nbaud = = 3\n");
    assert!(e.starts_with("<string>:3:"), "{e}");
    assert!(e.contains("baud = = 3"), "excerpt missing: {e}");
}

#[test]
fn unknown_field_names_its_path() {
    let e = err_of("[rig.geometry]\nradius_mm = 400.0\nbulb_radus_mm = 20.0\n");
    assert!(e.contains("rig.geometry.bulb_radus_mm"), "{e}");
    assert!(e.contains("unknown field"), "{e}");
    assert!(e.contains(":3:1"), "{e}");
    let e = err_of("[plann]\nstep_deg = 5.0\n");
    assert!(e.contains("plann") && e.contains("unknown field"), "{e}");
}

#[test]
fn wrong_type_names_its_path() {
    let e = err_of("[rig.geometry]\nradius_mm = \"big\"\n");
    assert!(e.contains("rig.geometry.radius_mm"), "{e}");
    assert!(e.contains("invalid type"), "{e}");
    let e = err_of("[[plan.force_skip]]\nheight = 1\nangle_deg = \"zero\"\n");
    assert!(e.contains("plan.force_skip[0].angle_deg"), "{e}");
}

#[test]
fn non_finite_values_are_rejected() {
    let e = err_of("[object]\nradius_mm = nan\n");
    assert!(
        e.contains("object.radius_mm must be a finite number"),
        "{e}"
    );
    let e = err_of("[camera]\neye_mm = [1000.0, inf, 0.0]\n");
    assert!(
        e.contains("camera.eye_mm[1] must be a finite number"),
        "{e}"
    );
    let e = err_of("[calibration]\nq = [1.0, 0.0, -inf, 0.0]\n");
    assert!(e.contains("calibration.q[2] is not finite"), "{e}");
    let e = err_of("[plan]\nstart_deg = -inf\n");
    assert!(e.contains("plan.start_deg must be a finite number"), "{e}");
}

#[test]
fn five_lamp_heights_are_rejected() {
    let e = err_of("[rig.geometry]\nlamp_heights_mm = [0.0, 100.0, 200.0, 300.0, 400.0]\n");
    assert!(
        e.contains("rig.geometry.lamp_heights_mm must have 6 entries"),
        "{e}"
    );
    assert!(e.contains("found 5"), "{e}");
}

#[test]
fn zero_or_negative_step_is_rejected() {
    let e = err_of("[plan]\nstep_deg = 0.0\n");
    assert!(e.contains("plan.step_deg must be > 0"), "{e}");
    let e = err_of("[plan]\nstep_deg = -5.0\n");
    assert!(e.contains("plan.step_deg must be > 0"), "{e}");
}

#[test]
fn height_index_out_of_range_is_rejected() {
    let e = err_of("[plan]\nheights = [1, 7]\n");
    assert!(e.contains("plan.heights[1] (7) is out of range"), "{e}");
    let e = err_of("[[plan.force_include]]\nheight = 6\nangle_deg = 0.0\n");
    assert!(e.contains("plan.force_include[0].height (6)"), "{e}");
    let e = err_of("[plan]\nheights = [2, 2]\n");
    assert!(e.contains("plan.heights[1] repeats height 2"), "{e}");
}

#[test]
fn camera_intrinsics_nonsense_is_rejected() {
    let e = err_of("[camera]\nfx = 0.0\n");
    assert!(e.contains("camera.fx must be > 0"), "{e}");
    let e = err_of("[camera]\nwidth = 0\n");
    assert!(e.contains("camera.width must be > 0"), "{e}");
    let e = err_of("[camera]\ncx = 900.0\n");
    assert!(
        e.contains("camera.cx") && e.contains("inside the image"),
        "{e}"
    );
    let e = err_of("[camera]\nup = [-1.0, 0.0, 0.0]\n");
    assert!(e.contains("camera.up") && e.contains("parallel"), "{e}");
    let e = err_of("[camera]\nbit_depth = 12\n");
    assert!(e.contains("camera.bit_depth must be 8 or 16"), "{e}");
    let e = err_of("[camera]\nsaturation_level = 300\n");
    assert!(
        e.contains("camera.saturation_level must be in 1..=255"),
        "{e}"
    );
    let e = err_of("[camera]\nbackend = \"command\"\n[camera.command]\ntemplate = \"gphoto2\"\n");
    assert!(
        e.contains("camera.command.template must contain {path}"),
        "{e}"
    );
    let e = err_of("[camera]\nbackend = \"webcam\"\n");
    assert!(
        e.contains("camera.backend") && e.contains("unknown variant"),
        "{e}"
    );
    let e = err_of("[camera]\neye_mm = [50.0, 0.0, 0.0]\n");
    assert!(e.contains("inside the object's bounding sphere"), "{e}");
}

#[test]
fn sizes_counts_and_secrets_are_bounded() {
    let e = err_of("[camera]\nwidth = 20000\ncx = 100.0\n");
    assert!(
        e.contains("camera.width (20000) must be in 1..=16384"),
        "{e}"
    );
    // 6 heights x 18,001 angles is more than a session can hold.
    let e = err_of(
        "[rig.sim]\ntravel_limits_deg = [-200.0, 200.0]\n\
         [plan]\nheights = [0, 1, 2, 3, 4, 5]\nstart_deg = -90.0\nstop_deg = 90.0\nstep_deg = 0.01\n",
    );
    assert!(e.contains("plan.step_deg gives 108006 positions"), "{e}");
    let e = err_of("[server]\ntoken = \"a\"\ntoken_file = \"/etc/btfrig/token\"\n");
    assert!(e.contains("server.token_file"), "{e}");
    let c = Config::from_toml_str("[server]\ntoken = \"hunter2\"\n").expect("config");
    assert!(
        !format!("{c:?}").contains("hunter2"),
        "Debug redacts the token"
    );
    let saved = toml::to_string(&c.without_secrets()).expect("toml");
    assert!(!saved.contains("hunter2"), "{saved}");
}

#[test]
fn differing_keys_are_named_by_their_dotted_paths() {
    let a = Config::default();
    let mut b = a.clone();
    b.camera.exposures_s = vec![0.5];
    b.plan.heights = vec![1];
    b.server.token = Some("x".into());
    assert_eq!(
        a.differing_keys(&b),
        ["camera.exposures_s", "plan.heights", "server.token"]
    );
    assert!(a.differing_keys(&a).is_empty());
}

#[test]
fn other_ranges_are_rejected() {
    let e = err_of("[plan]\nstart_deg = 10.0\nstop_deg = -10.0\n");
    assert!(e.contains("plan.stop_deg must be >= plan.start_deg"), "{e}");
    let e = err_of("[plan]\nstop_deg = 190.0\n");
    assert!(
        e.contains("plan.stop_deg (190) is outside rig.sim.travel_limits_deg"),
        "{e}"
    );
    let e = err_of("[server]\nlisten = \"localhost\"\n");
    assert!(e.contains("server.listen"), "{e}");
    let e = err_of("[calibration]\neta = [1.0, 1.0, 0.0, 1.0, 1.0, 1.0]\n");
    assert!(
        e.contains("calibration.eta[2] must be finite and > 0"),
        "{e}"
    );
}

#[test]
fn load_names_the_file() {
    let dir = std::env::temp_dir().join(format!("btfrig-config-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[plan]\nstep_deg = 0\n").expect("write");
    let e = Config::load(&path).expect_err("must fail").to_string();
    assert!(e.starts_with(&path.display().to_string()), "{e}");
    assert!(e.contains("plan.step_deg"), "{e}");
    let missing = dir.join("missing.toml");
    let e = Config::load(&missing).expect_err("must fail").to_string();
    assert!(
        e.contains("cannot read config file") && e.contains("missing.toml"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn look_at_projection_maps_target_to_principal_point_and_round_trips_eye() {
    let cam = CameraConfig {
        eye_mm: [800.0, 300.0, 200.0],
        target_mm: [10.0, -20.0, 5.0],
        ..CameraConfig::default()
    };
    let p = cam.projection_matrix();
    let x = p * nalgebra::Vector4::new(10.0, -20.0, 5.0, 1.0);
    assert!((x.x / x.z - cam.cx).abs() < 1e-9 && (x.y / x.z - cam.cy).abs() < 1e-9);
    assert!(x.z > 0.0, "target must be in front of the camera");
    // A point above the target appears higher in the image (smaller v).
    let above = p * nalgebra::Vector4::new(10.0, -20.0, 55.0, 1.0);
    assert!(above.y / above.z < cam.cy);
    let rows: [[f64; 4]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| p[(r, c)]));
    let explicit = CameraConfig {
        projection: Some(rows),
        ..CameraConfig::default()
    };
    assert!((explicit.eye() - Vector3::new(800.0, 300.0, 200.0)).norm() < 1e-9);
}

#[test]
fn projection_conflicting_with_pose_is_rejected() {
    // K [I | (0, 0, 1000)]: the camera centre is at z = -1000.
    let proj = "projection = [[1800.0, 0.0, 319.5, 319500.0], [0.0, 1800.0, 239.5, 239500.0], \
                [0.0, 0.0, 1.0, 1000.0]]\n";
    let ok = Config::from_toml_str(&format!("[camera]\n{proj}")).expect("projection alone");
    assert!((ok.camera.eye() - Vector3::new(0.0, 0.0, -1000.0)).norm() < 1e-9);
    let e = err_of(&format!("[camera]\n{proj}eye_mm = [1.0, 2.0, 3.0]\n"));
    assert!(
        e.contains("camera.projection conflicts with camera.eye_mm"),
        "{e}"
    );
    let e = err_of("[camera]\nprojection = [[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 1.0]]\n");
    assert!(
        e.contains("camera.projection has a singular left 3x3"),
        "{e}"
    );
}

#[test]
fn serialised_default_round_trips() {
    let text = toml::to_string(&Config::default()).expect("serialise");
    assert_eq!(
        Config::from_toml_str(&text).expect("reparse"),
        Config::default()
    );
}

#[test]
fn calibration_acceptance_values_are_checked_by_name() {
    let e = err_of("[calibration_acceptance]\nmax_translation = 30.0\n");
    assert!(
        e.contains("calibration_acceptance") && e.contains("max_translation"),
        "{e}"
    );
    for (body, field) in [
        ("holdout_every = 1", "calibration_acceptance.holdout_every"),
        ("holdout_every = 0", "calibration_acceptance.holdout_every"),
        (
            "max_scale_change = 0.0",
            "calibration_acceptance.max_scale_change",
        ),
        (
            "max_rotation_deg = 200.0",
            "calibration_acceptance.max_rotation_deg",
        ),
        (
            "max_translation_mm = -1.0",
            "calibration_acceptance.max_translation_mm",
        ),
        (
            "max_eta_factor = 0.9",
            "calibration_acceptance.max_eta_factor",
        ),
        (
            "max_light_se_mm = nan",
            "calibration_acceptance.max_light_se_mm",
        ),
        ("min_heights = 7", "calibration_acceptance.min_heights"),
        ("min_frames = 0", "calibration_acceptance.min_frames"),
    ] {
        let e = err_of(&format!("[calibration_acceptance]\n{body}\n"));
        assert!(e.contains(field), "{body}: {e}");
    }
    let c = Config::from_toml_str(
        "[calibration_acceptance]\nholdout_every = 5\nmax_translation_mm = 30.0\n",
    )
    .expect("valid");
    assert_eq!(c.calibration_acceptance.holdout_every, 5);
    assert_eq!(c.calibration_acceptance.max_translation_mm, 30.0);
    assert_eq!(c.calibration_acceptance.min_frames, 12, "the rest default");
}
