//! The shared fixture and independent readers of what a fit writes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use btfrig::config::Config;
use btfrig::session::npy::Array;
use nalgebra::{Matrix3, Matrix3x4, Vector3};

/// A fitted synthetic session with one frame held out.
pub struct Fixture {
    pub session: PathBuf,
    pub fit: PathBuf,
    /// Plan index of the frame flagged `occluded` before the fit (so the fit never saw it).
    pub held_out: usize,
    /// A frame the fit used.
    pub fitted_frame: usize,
    /// Scratch space for the tests' outputs.
    pub scratch: PathBuf,
}

/// Run the btfrig binary; the output (the test fails on a non-zero exit unless `may_fail`).
pub fn btfrig(args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(args)
        .output()
        .expect("run btfrig");
    assert!(
        out.status.success(),
        "btfrig {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Run the btfrig binary expecting it to fail; its stderr.
pub fn btfrig_fails(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(args)
        .output()
        .expect("run btfrig");
    assert!(!out.status.success(), "btfrig {} succeeded", args.join(" "));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn path(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// The fixture, made once per test binary.
pub fn fixture() -> &'static Fixture {
    static FIXTURE: OnceLock<Fixture> = OnceLock::new();
    FIXTURE.get_or_init(make)
}

fn make() -> Fixture {
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("relight");
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).expect("scratch");
    // The default camera at half size; `--size small` takes 0.4 of that: 128 x 96 pixels,
    // ~1,400 on the vase.
    let mut c = Config::embedded_default().expect("embedded default config");
    let cam = &mut c.camera;
    (cam.width, cam.height) = (cam.width / 2, cam.height / 2);
    (cam.fx, cam.fy) = (cam.fx / 2.0, cam.fy / 2.0);
    (cam.cx, cam.cy) = ((cam.cx + 0.5) / 2.0 - 0.5, (cam.cy + 0.5) / 2.0 - 0.5);
    let config = root.join("config.toml");
    std::fs::write(&config, toml::to_string(&c).expect("config")).expect("write config");
    let session = root.join("session");
    btfrig(&[
        "synth",
        "--scene",
        "vase",
        "--size",
        "small",
        "--config",
        path(&config),
        "--out",
        path(&session),
    ]);

    // Hold one frame out: the fit skips frames flagged occluded.
    let manifest_path = session.join("session.json");
    let text = std::fs::read_to_string(&manifest_path).expect("session.json");
    let mut manifest: serde_json::Value = serde_json::from_str(&text).expect("json");
    let frames = manifest["frames"].as_array_mut().expect("frames");
    let k = frames.len() / 2 + 3;
    let held_out = frames[k]["index"].as_u64().expect("index") as usize;
    let fitted_frame = frames[k + 1]["index"].as_u64().expect("index") as usize;
    frames[k]["flags"] = serde_json::json!(["occluded"]);
    std::fs::write(
        &manifest_path,
        serde_json::to_string_pretty(&manifest).expect("json"),
    )
    .expect("write session.json");

    let fit = root.join("fit");
    btfrig(&["fit", path(&session), "--out", path(&fit), "--no-images"]);
    let scratch = root.join("out");
    std::fs::create_dir_all(&scratch).expect("scratch");
    Fixture {
        session,
        fit,
        held_out,
        fitted_frame,
        scratch,
    }
}

/// `btfrig export` of the fixture's fit as `format` into scratch directory `name`.
pub fn export(f: &Fixture, format: &str, name: &str) -> PathBuf {
    let dir = f.scratch.join(name);
    btfrig(&[
        "export",
        path(&f.fit),
        "--format",
        format,
        "--out",
        path(&dir),
    ]);
    dir
}

/// `report.json` as JSON.
pub fn report(f: &Fixture) -> serde_json::Value {
    let text = std::fs::read_to_string(f.fit.join("report.json")).expect("report.json");
    serde_json::from_str(&text).expect("report json")
}

/// `session.json` as JSON.
pub fn manifest(f: &Fixture) -> serde_json::Value {
    let text = std::fs::read_to_string(f.session.join("session.json")).expect("session.json");
    serde_json::from_str(&text).expect("session json")
}

pub fn npy(p: &Path) -> Array {
    Array::read(p).unwrap_or_else(|e| panic!("{e}"))
}

/// What the fit wrote, read independently of btfrig's readers: per fitted pixel (finite
/// weights) its point from distance.npy and the session's projection (eq 12), its weights,
/// and its true normal.
pub struct FitPixel {
    /// `(u, v)`.
    pub pixel: (u32, u32),
    /// Eq 12's point, object frame (mm).
    pub point: Vector3<f64>,
    /// The fitted weights.
    pub weights: Vec<f64>,
    /// The scene's true normal.
    pub truth: Vector3<f64>,
}

pub struct FitFiles {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<FitPixel>,
    /// The camera centre.
    pub centre: Vector3<f64>,
}

pub fn fit_files(f: &Fixture) -> FitFiles {
    let m = manifest(f);
    let (w, h) = (
        m["camera"]["width"].as_u64().expect("width") as usize,
        m["camera"]["height"].as_u64().expect("height") as usize,
    );
    let p = Matrix3x4::from_fn(|r, c| m["camera"]["projection"][r][c].as_f64().expect("P"));
    let r_inv: Matrix3<f64> = p
        .fixed_view::<3, 3>(0, 0)
        .into_owned()
        .try_inverse()
        .expect("R");
    let centre = -(r_inv * p.column(3));
    let weights = npy(&f.fit.join("weights.npy"));
    let distance = npy(&f.fit.join("distance.npy"));
    let truth = npy(&f.session.join("truth/normals.npy"));
    let n = weights.shape[2];
    let mut pixels = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let k = v * w + u;
            let ws: Vec<f64> = weights.data[k * n..(k + 1) * n]
                .iter()
                .map(|&x| f64::from(x))
                .collect();
            if !ws.iter().all(|x| x.is_finite()) {
                continue;
            }
            let ray = (r_inv * Vector3::new(u as f64, v as f64, 1.0)).normalize();
            let x = centre + ray * f64::from(distance.data[k]);
            let t = Vector3::from_fn(|c, _| f64::from(truth.data[3 * k + c]));
            pixels.push(FitPixel {
                pixel: (u as u32, v as u32),
                point: x,
                weights: ws,
                truth: t,
            });
        }
    }
    FitFiles {
        width: w,
        height: h,
        pixels,
        centre,
    }
}

/// The angle between two unit vectors, degrees.
pub fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.normalize()
        .dot(&b.normalize())
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// sRGB-encoded 0..1 from linear (the glTF colour texture encoding).
pub fn srgb(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}
