//! The calibration loop through the CLI on fits it must not believe: two frames at one lamp
//! height (the 2-frame, single-height fit), whose calibration `fit --state-dir` stores
//! as rejected with every reason, `calibration history` shows as rejected (text and JSON),
//! `show` keeps out of force and `revert` has nothing to undo; and a fit without fall-off on a
//! scene rendered with it.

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

/// A fit whose model lacks the lamps' fall-off, on a scene rendered with it: refining the
/// lamps lowers the RMS on the fitted and the held-out frames alike (the missing fall-off goes
/// into `eta` and the lamps' geometry), so only the plausibility bounds catch it: the lamps'
/// scale shrinks by 27% (200 mm at the lamps). The same session fitted with fall-off is
/// accepted and put in force.
#[test]
fn a_fit_without_fall_off_on_fall_off_data_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = |name: &str| dir.path().join(name).display().to_string();
    let (session, state) = (p("S"), p("state"));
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
        "--falloff",
        "inverse-square",
        "--out",
        &session,
    ]);
    let fit = |out: &str, falloff: &str| {
        run(&[
            "fit",
            &session,
            "--out",
            &p(out),
            "--estimate",
            "calibration",
            "--falloff",
            falloff,
            "--no-images",
            "--state-dir",
            &state,
        ])
    };
    let without = fit("F-none", "none");
    let report = |out: &str| -> serde_json::Value {
        let path = dir.path().join(out).join("report.json");
        serde_json::from_str(&std::fs::read_to_string(path).expect("report")).expect("json")
    };
    let r = report("F-none");
    let f = |v: &serde_json::Value| v.as_f64().expect("number");
    let h = &r["holdout"];
    assert!(
        f(&r["rms"]) < 0.5 * f(&r["rms_reflectance_only"])
            && f(&h["rms_refined"]) < 0.5 * f(&h["rms_as_commanded"]),
        "the RMS falls, held out too: {h}"
    );
    assert!(
        without.contains("calibration history entry #1 REJECTED"),
        "{without}"
    );
    assert!(without.contains("  - scale changes by -2"), "{without}");
    let with = fit("F-inverse-square", "inverse-square");
    assert!(
        with.contains("calibration history entry #2 in force"),
        "{with}"
    );
    let json: serde_json::Value = serde_json::from_str(&run(&[
        "calibration",
        "history",
        "--state-dir",
        &state,
        "--json",
    ]))
    .expect("history json");
    assert_eq!(
        (&json[0]["status"], &json[1]["status"]),
        (&"rejected".into(), &"accepted".into()),
        "{json}"
    );
    let shown = run(&["calibration", "show", "--state-dir", &state]);
    assert!(shown.starts_with("in force: history entry\n#2 "), "{shown}");
}
