//! Messages people read, pinned: `replay`'s checksum and completeness lines say what was
//! checked, `replay --out` takes `fit`'s options, and `calibration` on a directory without a
//! history says so and creates nothing; `fit --max-iterations` keeps to its budget and says so;
//! the README counts the plan it describes.

use std::path::Path;

use crate::{btfrig, text};

/// A small synthetic session (every frame with its sha256, complete).
fn synth(dir: &Path) -> String {
    let out = dir.join("s");
    let o = btfrig(
        &[
            "synth",
            "--scene",
            "sphere",
            "--size",
            "small",
            "--out",
            out.to_str().expect("utf-8"),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", text(&o.stderr));
    out.display().to_string()
}

fn edit_manifest(session: &str, f: impl FnOnce(&mut serde_json::Value)) {
    let path = Path::new(session).join("session.json");
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).expect("read")).expect("json");
    f(&mut m);
    std::fs::write(&path, serde_json::to_vec_pretty(&m).expect("json")).expect("write");
}

#[test]
fn replay_says_what_it_verified_and_what_is_missing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = synth(dir.path());
    let out = btfrig(&["replay", &s], &[]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let frames = stdout
        .split(": ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse::<usize>().ok())
        .expect("frame count");
    assert!(stdout.contains("planned frames (complete)"), "{stdout}");
    assert!(
        stdout.contains(&format!("all {frames} frame checksums verified")),
        "{stdout}"
    );

    // No checksums at all: it says none was verified instead of "all verified".
    edit_manifest(&s, |m| {
        for f in m["frames"].as_array_mut().expect("frames") {
            f.as_object_mut().expect("frame").remove("sha256");
        }
    });
    let stdout = text(&btfrig(&["replay", &s], &[]).stdout);
    assert!(
        stdout.contains(&format!(
            "no frame has a checksum (sha256) in session.json: {frames} frame file(s) present \
             and readable, none verified"
        )),
        "{stdout}"
    );
    assert!(!stdout.contains("checksums verified"), "{stdout}");

    // Two frames of the plan left, still marked complete: not called complete.
    edit_manifest(&s, |m| {
        m["frames"].as_array_mut().expect("frames").truncate(2);
    });
    let stdout = text(&btfrig(&["replay", &s], &[]).stdout);
    let missing = frames - 2;
    assert!(
        stdout.contains(&format!(
            "2 of {frames} planned frames (INCOMPLETE: marked complete, but {missing} planned \
             position(s) have no frame)"
        )),
        "{stdout}"
    );
}

#[test]
fn replay_out_takes_the_options_of_fit() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = synth(dir.path());
    let fit = dir.path().join("fit");
    let out = btfrig(
        &[
            "replay",
            &s,
            "--out",
            fit.to_str().expect("utf-8"),
            "--estimate",
            "reflectance",
            "--max-iterations",
            "3",
            "--no-images",
        ],
        &[],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fit.join("report.json")).expect("report"))
            .expect("json");
    let estimate = report["estimate"].as_array().expect("estimate");
    assert!(
        !estimate
            .iter()
            .any(|g| g == "light_position" || g == "shape"),
        "reflectance only: {report}"
    );
    assert!(!fit.join("images").exists(), "--no-images honoured");
}

#[test]
fn calibration_without_a_history_says_so_and_creates_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let state = dir.path().join("state");
    let missing = state.to_str().expect("utf-8");
    let out = btfrig(&["calibration", "show", "--state-dir", missing], &[]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains(&format!("state directory {missing} does not exist")),
        "{}",
        text(&out.stderr)
    );
    assert!(!state.exists(), "show created the state directory");

    std::fs::create_dir(&state).expect("mkdir");
    let out = btfrig(&["calibration", "show", "--state-dir", missing], &[]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        text(&out.stdout).starts_with(&format!(
            "in force: the config's [calibration] ({missing} has no calibration history (no \
             queue.sqlite3))"
        )),
        "{}",
        text(&out.stdout)
    );
    let out = btfrig(&["calibration", "revert", "--state-dir", missing], &[]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("nothing to revert"),
        "{}",
        text(&out.stderr)
    );
    assert_eq!(
        std::fs::read_dir(&state).expect("read").count(),
        0,
        "nothing written into the state directory"
    );
}

/// The README's description of the demo's plan is the embedded default's plan.
#[test]
fn the_readme_counts_the_plan_it_describes() {
    let out = btfrig(&["plan", "--json"], &[]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let plan: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let mut per_height = std::collections::BTreeMap::<u64, usize>::new();
    for p in plan["positions"].as_array().expect("positions") {
        *per_height
            .entry(p["height"].as_u64().expect("height"))
            .or_default() += 1;
    }
    let counts: Vec<String> = per_height.values().map(usize::to_string).collect();
    let total: usize = per_height.values().sum();
    let sentence = format!("{} = {total} frames", counts.join(" + "));
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md"))
        .expect("README.md");
    // Line breaks as spaces.
    let readme = readme.split_whitespace().collect::<Vec<_>>().join(" ");
    assert!(
        readme.contains(&sentence),
        "README.md should say {sentence:?} (3 heights)"
    );
    assert!(
        readme.contains(&format!("{} lamp heights x 35 angles", per_height.len())),
        "README.md names the heights"
    );
}

/// `fit --max-iterations N` spends at most N iterations over all its stages, and says so.
#[test]
fn fit_says_how_many_iterations_it_spent_within_the_budget() {
    let dir = tempfile::tempdir().expect("tempdir");
    let s = synth(dir.path());
    let fit = dir.path().join("fit");
    let out = btfrig(
        &[
            "fit",
            &s,
            "--out",
            fit.to_str().expect("utf-8"),
            "--max-iterations",
            "2",
            "--no-images",
        ],
        &[],
    );
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fit.join("report.json")).expect("report"))
            .expect("json");
    let spent = report["iterations"].as_u64().expect("iterations");
    assert!(spent <= 2, "budget of 2, spent {spent}: {report}");
    assert!(
        stdout.contains(&format!(" in {spent} iterations")),
        "{stdout}"
    );
}
