//! The calibration loop through the CLI on a fit the data cannot support: two frames at one
//! lamp height (the 2-frame, single-height fit). `fit --state-dir` stores its
//! calibration as rejected with every reason, `calibration history` shows it as rejected (text
//! and JSON), `show` keeps the config's in force and `revert` has nothing to undo.

use crate::{btfrig, text};

fn run(args: &[&str]) -> String {
    let out = btfrig(args, &[]);
    assert!(
        out.status.success(),
        "btfrig {args:?}: {}",
        text(&out.stderr)
    );
    text(&out.stdout)
}

#[test]
fn a_two_frame_single_height_fit_is_stored_as_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = |name: &str| dir.path().join(name).display().to_string();
    let (session, fit, state) = (p("S"), p("F"), p("state"));
    run(&[
        "synth",
        "--scene",
        "vase",
        "--size",
        "small",
        "--calibration-error",
        "paper",
        "--range-noise",
        "none",
        "--out",
        &session,
    ]);
    // Keep the two frames either side of the middle of the first height's sweep.
    let manifest = dir.path().join("S/session.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&manifest).expect("read")).expect("json");
    let frames = m["frames"].as_array().expect("frames").clone();
    let h = frames[0]["height"].clone();
    let sweep: Vec<serde_json::Value> = frames.into_iter().filter(|f| f["height"] == h).collect();
    let mid = sweep.len() / 2;
    m["frames"] = serde_json::Value::Array(sweep[mid - 1..=mid].to_vec());
    std::fs::write(&manifest, m.to_string()).expect("write");

    let out = run(&[
        "fit",
        &session,
        "--out",
        &fit,
        "--estimate",
        "calibration",
        "--no-images",
        "--state-dir",
        &state,
    ]);
    assert!(out.contains("fit (calibration-lm): 2 frames"), "{out}");
    assert!(
        out.contains(
            "calibration history entry #1 REJECTED, the calibration in force is unchanged"
        ),
        "{out}"
    );
    let reasons = [
        "no frame was held out of the fit",
        "the data do not determine the calibration",
        "frames at 1 lamp height(s), at least 2 needed",
        "2 frames, at least 12 needed",
    ];
    for r in reasons {
        assert!(out.contains(r), "{r}: {out}");
    }
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("F/report.json")).expect("report"),
    )
    .expect("json");
    assert!(
        report["calibration_standard_error"]["undetermined"]
            .as_str()
            .is_some_and(|w| w.contains("do not determine")),
        "{}",
        report["calibration_standard_error"]
    );

    let history = run(&["calibration", "history", "--state-dir", &state]);
    assert!(history.starts_with("#1 "), "{history}");
    assert!(history.contains(": REJECTED, not in force\n"), "{history}");
    let listed: Vec<&str> = history.lines().filter(|l| l.starts_with("  - ")).collect();
    for r in reasons {
        assert!(listed.iter().any(|l| l.contains(r)), "{r}: {history}");
    }
    let json: serde_json::Value = serde_json::from_str(&run(&[
        "calibration",
        "history",
        "--state-dir",
        &state,
        "--json",
    ]))
    .expect("history json");
    assert_eq!(json[0]["status"], "rejected", "{json}");
    assert!(
        json[0]["reasons"].as_array().is_some_and(|r| r.len() >= 4),
        "{json}"
    );
    assert_eq!(json[0]["calibration"], report["calibration"], "{json}");
    assert_eq!(json[0]["evidence"]["heldout_frames"], 0, "{json}");

    let shown = run(&["calibration", "show", "--state-dir", &state]);
    assert!(
        shown
            .starts_with("in force: the config's [calibration] (no accepted entry in the history)"),
        "{shown}"
    );
    let out = btfrig(&["calibration", "revert", "--state-dir", &state], &[]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("no calibration in the history was put in force"),
        "{}",
        text(&out.stderr)
    );
}
