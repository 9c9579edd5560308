//! Property-based fuzzing of the parsers that take files from outside: the config, the session
//! manifest, journal lines and the session loader (`SessionStore::resume`, `inspect`). Each gets
//! valid inputs damaged at random (bytes replaced, inserted, deleted; JSON values swapped for
//! others) and must answer with a value or a typed error naming what is wrong, never a panic.
//! The protocol decoder and the line accumulator are fuzzed in `firmware-protocol`'s tests.
//!
//! Bounded for CI (seeded, a few hundred cases each); `BTFRIG_FUZZ_CASES=N` runs N cases per
//! target (`scripts/fuzz` runs them longer, with `cargo fuzz` when a nightly toolchain exists).

use std::path::Path;

use proptest::prelude::*;
use proptest::test_runner::{Config as PropConfig, RngSeed};
use serde_json::Value;

use crate::config::{Config, DEFAULT_TOML};
use crate::session::journal::parse_line;
use crate::session::Manifest;

/// Cases per target: `BTFRIG_FUZZ_CASES`, or `default`.
fn cases(default: u32) -> PropConfig {
    let cases = std::env::var("BTFRIG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default);
    PropConfig {
        cases,
        rng_seed: RngSeed::Fixed(0xB7F5),
        failure_persistence: None,
        ..PropConfig::default()
    }
}

/// One byte-level edit: (where, byte, replace / insert / delete).
fn edits() -> impl Strategy<Value = Vec<(usize, u8, u8)>> {
    proptest::collection::vec((any::<usize>(), any::<u8>(), 0..3u8), 1..8)
}

fn damage(text: &str, edits: &[(usize, u8, u8)]) -> String {
    let mut b = text.as_bytes().to_vec();
    for &(at, byte, op) in edits {
        if b.is_empty() {
            b.push(byte);
            continue;
        }
        let i = at % b.len();
        match op {
            0 => b[i] = byte,
            1 => b.insert(i, byte),
            _ => {
                b.remove(i);
            }
        }
    }
    String::from_utf8_lossy(&b).into_owned()
}

/// JSON values that types and validators trip on.
fn nasty_value() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(Value::from),
        any::<f64>()
            .prop_map(|v| serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)),
        Just(Value::from(u64::MAX)),
        Just(Value::from(-1)),
        Just(Value::from(1e300)),
        "[ -~]{0,12}".prop_map(Value::from),
        Just(Value::from("../../etc/passwd")),
        Just(Value::from("x".repeat(5000))),
        Just(serde_json::json!([])),
        Just(serde_json::json!({})),
        Just(serde_json::json!([1, 2, 3, 4, 5, 6, 7])),
    ]
}

/// Replaces the `k`-th node (depth first) of `v` with `with`; returns whether it found it.
fn replace_node(v: &mut Value, k: &mut usize, with: &Value) -> bool {
    if *k == 0 {
        *v = with.clone();
        return true;
    }
    *k -= 1;
    match v {
        Value::Array(a) => a.iter_mut().any(|x| replace_node(x, k, with)),
        Value::Object(o) => o.values_mut().any(|x| replace_node(x, k, with)),
        _ => false,
    }
}

/// A valid manifest (a 4x3 camera, two planned positions, one frame).
const MANIFEST: &str = r#"{
  "format_version": 1, "name": "fuzz", "source": "manual",
  "camera": {"width": 4, "height": 3,
             "projection": [[100.0, 0.0, 2.0, 0.0], [0.0, 100.0, 1.5, 0.0], [0.0, 0.0, 1.0, 500.0]],
             "bit_depth": 8, "response": "linear", "saturation": 255, "exposure_s": 0.02},
  "calibration": {"q": [1, 0, 0, 0], "t": [0, 0, 0], "eta": [1, 1, 1, 1, 1, 1]},
  "plan": [{"index": 0, "height": 1, "angle_deg": -90.0, "light_rig": [0.0, -600.0, 0.0], "light_object": [0.0, -600.0, 0.0]},
           {"index": 1, "height": 2, "angle_deg": 0.0, "light_rig": [600.0, 0.0, 150.0], "light_object": [600.0, 0.0, 150.0]}],
  "mask": "mask.png",
  "frames": [{"index": 0, "file": "frames/0000.png", "height": 1, "angle_deg": -90.0,
              "light_rig": [0.0, -600.0, 0.0], "light_object": [0.0, -600.0, 0.0], "flags": []}],
  "complete": false
}"#;

/// Journal lines of both versions, as written.
const JOURNAL_LINES: [&str; 4] = [
    r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"reply","cmd":"MOVE","ok":{"angle_mdeg":35000},"ms":12.5}"#,
    r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"reply","cmd":"STAT","ok":{"status":{"angle_mdeg":0,"homed":true,"moving":false,"lamp":2,"ready":true,"estop":false,"fault":null,"trig":3}},"ms":0.5}"#,
    r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"session","what":"resumed","kept":2,"rejected":[["frames/0001.png","checksum"]],"tmp_removed":[],"orphans":[]}"#,
    r#"{"mono_ms":9.5,"wall":"w","pid":7,"kind":"event","event":"Device(Event { seq: 2, kind: Done { motion: Move, angle: Millideg(-90000) } })"}"#,
];

fn check_config(text: &str) -> Result<(), TestCaseError> {
    match Config::from_toml_str(text) {
        Ok(c) => prop_assert!(c.validate().is_ok()),
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(
                msg.contains("<string>"),
                "the error names its origin: {}",
                msg
            );
        }
    }
    Ok(())
}

fn check_manifest(text: &str) -> Result<(), TestCaseError> {
    let path = Path::new("fuzz/session.json");
    match Manifest::from_json(text, path) {
        Ok(m) => {
            // What was accepted is saved and read back (floats may move by an ulp on the way).
            let again = serde_json::to_string(&m).expect("a manifest serialises");
            let back = Manifest::from_json(&again, path);
            prop_assert!(back.is_ok(), "{:?}", back.err());
        }
        Err(crate::session::SessionError::Invalid { field, why, .. }) => {
            prop_assert!(!field.is_empty() && !why.is_empty());
        }
        Err(_) => {}
    }
    Ok(())
}

fn check_journal_line(text: &str) -> Result<(), TestCaseError> {
    if let Some(e) = parse_line(text) {
        if e.v == crate::session::journal::JOURNAL_VERSION {
            let again = serde_json::to_string(&e).expect("an entry serialises");
            prop_assert_eq!(parse_line(&again), Some(e));
        }
    }
    Ok(())
}

#[test]
fn the_fixtures_are_valid() {
    assert!(Config::from_toml_str(DEFAULT_TOML).is_ok());
    Manifest::from_json(MANIFEST, Path::new("m")).expect("the manifest fixture is valid");
    for l in JOURNAL_LINES {
        assert!(parse_line(l).is_some(), "{l}");
    }
}

proptest! {
    #![proptest_config(cases(512))]

    #[test]
    fn config_parser_survives_damaged_files(e in edits()) {
        check_config(&damage(DEFAULT_TOML, &e))?;
    }

    #[test]
    fn config_parser_survives_any_text(text in "[ -~\n\t\\[\\]=\"]{0,400}") {
        check_config(&text)?;
    }

    #[test]
    fn manifest_loader_survives_damaged_text(e in edits()) {
        check_manifest(&damage(MANIFEST, &e))?;
    }

    #[test]
    fn manifest_loader_survives_any_value_anywhere(k in 0usize..120, v in nasty_value()) {
        let mut m: Value = serde_json::from_str(MANIFEST).expect("fixture");
        let mut k = k;
        replace_node(&mut m, &mut k, &v);
        check_manifest(&m.to_string())?;
    }

    #[test]
    fn journal_lines_survive_damage(i in 0usize..4, e in edits()) {
        check_journal_line(&damage(JOURNAL_LINES[i], &e))?;
    }

    #[test]
    fn journal_lines_survive_any_value_anywhere(i in 0usize..4, k in 0usize..40, v in nasty_value()) {
        let mut line: Value = serde_json::from_str(JOURNAL_LINES[i]).expect("fixture");
        let mut k = k;
        replace_node(&mut line, &mut k, &v);
        check_journal_line(&line.to_string())?;
    }
}

proptest! {
    #![proptest_config(cases(48))]

    /// The session loader on a directory with a damaged manifest and stray files: a value or a
    /// typed error, and nothing recorded is deleted (files only move aside).
    #[test]
    fn session_loader_survives_damaged_directories(
        e in edits(),
        frame in proptest::collection::vec(any::<u8>(), 0..64),
        stray in "[a-z0-9]{1,8}\\.(png|tiff|tmp|png\\.tmp)",
    ) {
        let dir = tempfile::tempdir().expect("tempdir");
        let d = dir.path();
        std::fs::create_dir_all(d.join("frames")).expect("frames");
        std::fs::write(d.join("session.json"), damage(MANIFEST, &e)).expect("manifest");
        std::fs::write(d.join("frames/0000.png"), &frame).expect("frame");
        std::fs::write(d.join("frames").join(&stray), b"x").expect("stray");
        let _ = crate::session::inspect::inspect(d);
        let before = std::fs::read_dir(d.join("frames")).expect("ls").count();
        // A capture holds the session's lock while it resumes (capture.lock, beside the
        // manifest, so the frames count below is unaffected).
        let lock = crate::session::lock::SessionLock::acquire(d).expect("lock");
        let _ = crate::session::store::SessionStore::resume(d, lock);
        let after = std::fs::read_dir(d.join("frames")).expect("ls").count();
        // Only half-written `.tmp` files may go; everything else is kept (moved aside at most).
        let tmp = usize::from(stray.ends_with(".tmp"));
        prop_assert!(after + tmp >= before, "{} files became {}", before, after);
    }
}
