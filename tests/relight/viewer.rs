//! The exported glTF in a real viewer: Debian's three.js (libjs-three) in Debian's headless
//! Chromium loads it through its GLTFLoader (docs/viewer/index.html) with WebGL on
//! SwiftShader; the page reports what it loaded and a screenshot is kept under target/tmp/.
//! Skips, saying why, without chromium or three.js. No network: everything is file://.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

const THREE: &str = "/usr/share/javascript/three";

fn chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH")?
                .to_str()?
                .split(':')
                .map(|d| Path::new(d).join(name))
                .find(|p| p.is_file())
        })
}

/// Run chromium headless on `url` with `args`; its stdout. Killed after 60 s.
fn run_chromium(bin: &Path, profile: &Path, args: &[String], url: &str) -> String {
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--allow-file-access-from-files",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=960,720",
            "--virtual-time-budget=10000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn chromium");
    let out = child.stdout.take().expect("stdout");
    let reader = std::thread::spawn(move || std::io::read_to_string(out).unwrap_or_default());
    let start = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("chromium did not finish within 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    reader.join().unwrap_or_default()
}

/// The value of `data-NAME="..."` on the body, unescaped.
fn data_attribute(dom: &str, name: &str) -> Option<String> {
    let key = format!("data-{name}=\"");
    let start = dom.find(&key)? + key.len();
    let end = start + dom[start..].find('"')?;
    Some(
        dom[start..end]
            .replace("&quot;", "\"")
            .replace("&amp;", "&"),
    )
}

#[test]
fn exported_gltf_renders_in_headless_chromium_with_three_js() {
    let Some(bin) = chromium() else {
        eprintln!("SKIPPED exported_gltf_renders_in_headless_chromium_with_three_js: no chromium on PATH (Debian: apt-get install -y chromium)");
        return;
    };
    if !Path::new(THREE)
        .join("examples/js/loaders/GLTFLoader.js")
        .is_file()
    {
        eprintln!("SKIPPED exported_gltf_renders_in_headless_chromium_with_three_js: no three.js in {THREE} (Debian: apt-get install -y libjs-three)");
        return;
    }
    let f = fixture();
    let files = fit_files(f);
    let dir = export(f, "gltf", "viewer");
    let page = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/viewer/index.html");
    std::fs::copy(page, dir.join("index.html")).expect("copy the viewer page");
    let _ = std::fs::remove_file(dir.join("three"));
    std::os::unix::fs::symlink(THREE, dir.join("three")).expect("link three.js");
    let url = format!("file://{}/index.html?model=model.gltf", dir.display());
    let profile = dir.join("chromium-profile");

    let mut dom = String::new();
    for _ in 0..3 {
        dom = run_chromium(&bin, &profile, &["--dump-dom".into()], &url);
        if dom.contains("data-ready") || dom.contains("data-error") {
            break;
        }
    }
    if let Some(err) = data_attribute(&dom, "error") {
        panic!("the viewer failed: {err}");
    }
    let ready = data_attribute(&dom, "ready")
        .unwrap_or_else(|| panic!("the page never loaded the model:\n{dom}"));
    let loaded: serde_json::Value = serde_json::from_str(&ready).expect("data-ready JSON");
    assert_eq!(
        loaded["vertices"].as_u64(),
        Some(files.pixels.len() as u64),
        "{loaded}"
    );
    for key in ["tangents", "map", "normalMap", "roughnessMap"] {
        assert_eq!(loaded[key], serde_json::json!(true), "{key}: {loaded}");
    }
    // three.js's bounding box of the mesh is the fit's (object frame as glTF's, metres).
    let lo_y = files
        .pixels
        .iter()
        .map(|p| p.point.z / 1000.0)
        .fold(f64::INFINITY, f64::min);
    let hi_y = files
        .pixels
        .iter()
        .map(|p| p.point.z / 1000.0)
        .fold(f64::NEG_INFINITY, f64::max);
    let y = (
        loaded["min"][1].as_f64().expect("min"),
        loaded["max"][1].as_f64().expect("max"),
    );
    assert!(
        (y.0 - lo_y).abs() < 1e-5 && (y.1 - hi_y).abs() < 1e-5,
        "{y:?} vs ({lo_y}, {hi_y})"
    );

    let shot = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("relight-gltf-viewer.png");
    let _ = std::fs::remove_file(&shot);
    run_chromium(
        &bin,
        &profile,
        &[format!("--screenshot={}", shot.display())],
        &url,
    );
    let img = image::open(&shot).expect("screenshot written").to_rgb8();
    // The model covers part of the window, in more than a few colours (textured and shaded).
    let background = img.get_pixel(0, 0).0;
    let object: Vec<[u8; 3]> = img
        .pixels()
        .map(|p| p.0)
        .filter(|p| *p != background)
        .collect();
    let share = object.len() as f64 / f64::from(img.width() * img.height());
    let colours: std::collections::HashSet<[u8; 3]> =
        object.iter().map(|p| p.map(|c| c / 16)).collect();
    assert!(
        share > 0.03,
        "the model covers {:.1}% of the window",
        100.0 * share
    );
    assert!(colours.len() > 50, "{} distinct colours", colours.len());
    println!("glTF viewer screenshot: {}", shot.display());
}
