//! Capture sessions end to end: the simulated firmware on a real pseudo-terminal, the driver on
//! the real serialport crate, the synthetic camera, the session store on disk.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use btfrig::capture::run::{capture, capture_on, CaptureError};
use btfrig::config::{CameraBackend, Config};
use btfrig::rig::driver::RigOptions;
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::SimOptions;
use btfrig::session::journal::{self, EventRecord, Lifecycle, Record};
use btfrig::session::store::SessionStore;
use btfrig::session::Manifest;
use btfrig::synth::{Scene, Size};

/// `TTYPort::pair()` is not thread-safe: one in-process rig at a time.
static PTY: Mutex<()> = Mutex::new(());

fn pty_lock() -> std::sync::MutexGuard<'static, ()> {
    PTY.lock().unwrap_or_else(|e| e.into_inner())
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("btfrig-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// The embedded default at small size, a coarser plan (20-degree steps) and a fast simulator.
fn test_config() -> Config {
    let mut config = Config::embedded_default().expect("default config");
    Size::Small.apply(&mut config.camera);
    config.plan.step_deg = 20.0;
    config.rig.port = "sim".into();
    config.rig.sim.speedup = 200.0;
    config
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

fn no_cancel() -> tokio::sync::watch::Receiver<bool> {
    let (tx, rx) = tokio::sync::watch::channel(false);
    std::mem::forget(tx);
    rx
}

/// Frame index -> sha256 of a session on disk.
fn checksums(dir: &Path) -> BTreeMap<usize, String> {
    let m = Manifest::load(dir).expect("manifest");
    m.frames
        .iter()
        .map(|f| (f.index, f.sha256.clone().expect("sha256")))
        .collect()
}

/// The session lifecycle recorded in a journal, in order.
fn lifecycle(entries: &[journal::Entry]) -> Vec<&'static str> {
    entries
        .iter()
        .filter_map(|e| match &e.record {
            Record::Session(l) => Some(l.what()),
            _ => None,
        })
        .collect()
}

/// What `btfrig synth` writes for `config`'s scene.
fn synth_reference(config: &Config, name: &str) -> BTreeMap<usize, String> {
    let dir = temp_dir(name).join("synth");
    btfrig::synth::write_session(&Scene::from_config(config), config, &dir).expect("synth");
    checksums(&dir)
}

#[test]
fn capture_through_the_simulated_rig_matches_synth_frame_for_frame() {
    let _pty = pty_lock();
    let config = test_config();
    let root = temp_dir("e2e");
    let session = root.join("session");
    let summary = runtime()
        .block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect("capture");
    assert!(summary.complete, "{summary}");
    let m = Manifest::load(&session).expect("manifest");
    m.validate(&session.join("session.json")).expect("valid");
    assert!(m.complete && m.frames.len() == m.plan.len() && m.frames.len() > 20);
    for f in &m.frames {
        assert!(
            f.started.is_some() && f.captured.is_some(),
            "timestamps of {}",
            f.index
        );
    }
    assert_eq!(checksums(&session), synth_reference(&config, "e2e-ref"));
    // The journal holds every command with its reply, and the lifecycle.
    let (entries, torn) = journal::read(&session).expect("journal");
    assert_eq!(torn, 0);
    let commands = entries
        .iter()
        .filter(|e| matches!(e.record, Record::Command(_)))
        .count();
    let replies = entries
        .iter()
        .filter(|e| matches!(e.record, Record::Reply(_)))
        .count();
    assert_eq!(commands, replies);
    assert!(commands >= 4 * m.frames.len(), "{commands} commands");
    assert_eq!(lifecycle(&entries), ["created", "completed"]);
    assert!(entries.iter().all(|e| e.v == journal::JOURNAL_VERSION));

    // Replaying the journal against a fresh simulated rig ten times slower gives the same
    // replies, and the same timings once scaled by the two rigs' speeds; a reply altered in the
    // recording is reported with its line.
    let rt = runtime();
    let mut slower = config.clone();
    slower.rig.sim.speedup = config.rig.sim.speedup / 10.0;
    let report = rt
        .block_on(btfrig::capture::replay::replay_journal(
            &session, &slower, "sim",
        ))
        .expect("replay");
    assert_eq!(report.commands, commands);
    assert!(report.differences.is_empty(), "{report}");
    assert!((report.time_scale - 10.0).abs() < 0.01, "{report}");
    assert!(
        report.unscaled_timing_differences > 0,
        "unscaled, the slower rig looks late: {report}"
    );
    let log = session.join("log.jsonl");
    let text = std::fs::read_to_string(&log).expect("log");
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let (k, line) = lines
        .iter()
        .enumerate()
        .find(|(_, l)| l.contains(r#""kind":"reply""#) && l.contains(r#""cmd":"MOVE""#))
        .map(|(k, l)| (k, l.clone()))
        .expect("a MOVE reply");
    let key = r#""ok":{"angle_mdeg":"#;
    let ok = line.find(key).expect("ok field") + key.len();
    lines[k] = format!(
        "{}{}",
        &line[..ok],
        line[ok..].replacen(|c: char| c.is_ascii_digit(), "9", 1)
    );
    std::fs::write(&log, lines.join("\n") + "\n").expect("tamper");
    let report = rt
        .block_on(btfrig::capture::replay::replay_journal(
            &session, &config, "sim",
        ))
        .expect("replay");
    let replies: Vec<_> = report
        .differences
        .iter()
        .filter(|d| d.what == "reply")
        .collect();
    assert_eq!(replies.len(), 1, "{report}");
    assert_eq!(
        replies[0].line, k,
        "the command line just before the altered reply"
    );
}

#[test]
fn a_serial_disconnect_mid_capture_reconnects_rehomes_and_carries_on() {
    let _pty = pty_lock();
    let config = test_config();
    let root = temp_dir("disconnect");
    let session = root.join("session");
    let rt = runtime();
    let injected = AtomicBool::new(false);
    let (summary, rig) = rt.block_on(async {
        let rig = btfrig::rig::open_sim(
            SimOptions::from_config(&config.rig.sim),
            RigOptions::from_config(&config.rig),
        )
        .await
        .expect("open sim");
        let sim = rig.sim().expect("in-process simulator");
        let fault: Fault = "disconnect-now:300".parse().expect("fault spec");
        let progress = |p: &btfrig::capture::run::CaptureProgress| {
            if p.done == 6 && !injected.swap(true, Ordering::SeqCst) {
                sim.inject(fault.clone());
            }
        };
        let summary = capture_on(&rig, &config, &session, false, &progress, no_cancel())
            .await
            .expect("capture survives the disconnect");
        (summary, rig)
    });
    assert!(injected.load(Ordering::SeqCst));
    assert!(summary.complete, "{summary}");
    assert!(rig.stats().reconnects >= 1, "{:?}", rig.stats());
    assert!(rig.sim().expect("sim").plug_ins() >= 2);
    assert_eq!(
        checksums(&session),
        synth_reference(&config, "disconnect-ref")
    );
    let (entries, _) = journal::read(&session).expect("journal");
    assert!(
        entries
            .iter()
            .any(|e| matches!(e.record, Record::Event(EventRecord::Reconnected { .. }))),
        "the journal shows the reconnect"
    );
}

#[test]
fn a_corrupted_frame_is_detected_on_resume_named_and_retaken() {
    let _pty = pty_lock();
    let config = test_config();
    let root = temp_dir("corrupt");
    let session = root.join("session");
    let rt = runtime();
    rt.block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect("capture");
    let before = checksums(&session);
    let victim = session.join("frames/0003.png");
    let mut bytes = std::fs::read(&victim).expect("frame");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&victim, &bytes).expect("corrupt");
    // A half-written frame from a crash.
    std::fs::write(session.join("frames/0007.png.tmp"), b"\x89PNG half").expect("tmp");

    let inspection = btfrig::session::inspect::inspect(&session).expect("inspect");
    assert_eq!(inspection.bad_frames.len(), 1);
    assert!(
        inspection.bad_frames[0].1.contains("frames/0003.png"),
        "{inspection}"
    );

    let lock = btfrig::session::lock::SessionLock::acquire(&session).expect("lock");
    let (store, report) = SessionStore::resume(&session, lock).expect("resume");
    assert_eq!(report.rejected.len(), 1, "{report:?}");
    assert_eq!(report.rejected[0].0, "frames/0003.png");
    assert!(report.rejected[0].1.contains("checksum"), "{report:?}");
    assert_eq!(report.tmp_removed, ["frames/0007.png.tmp"]);
    assert_eq!(store.pending().len(), 1);
    drop(store);

    let summary = rt
        .block_on(capture(&config, &session, true, &|_| {}, no_cancel()))
        .expect("resume capture");
    assert!(summary.complete && summary.captured == 1, "{summary}");
    assert_eq!(
        checksums(&session),
        before,
        "the retaken frame is the same frame"
    );
    // The damaged file is kept aside, not deleted.
    let aside: Vec<_> = std::fs::read_dir(session.join("frames"))
        .expect("frames")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with("0003.png."))
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
}

/// A command camera whose script fails on the odd calls when `flaky`, or always when `broken`.
fn command_camera(root: &Path, config: &mut Config, mode: &str) -> PathBuf {
    let frame = root.join("frame.png");
    let (w, h) = (config.camera.width, config.camera.height);
    image::RgbImage::from_fn(w, h, |u, v| {
        image::Rgb([(u % 256) as u8, (v % 256) as u8, 90])
    })
    .save(&frame)
    .expect("frame");
    let calls = root.join("calls");
    let script = root.join("camera.sh");
    let body = format!(
        "#!/bin/sh\nn=$(cat {calls} 2>/dev/null || echo 0)\nn=$((n+1))\necho $n > {calls}\n\
         mode=$(cat {mode_file})\n\
         if [ \"$mode\" = broken ]; then echo 'camera not found' >&2; exit 1; fi\n\
         if [ \"$mode\" = flaky ] && [ $((n % 2)) = 1 ]; then echo 'usb busy' >&2; exit 1; fi\n\
         cp {frame} \"$1\"\n",
        calls = calls.display(),
        frame = frame.display(),
        mode_file = root.join("mode").display(),
    );
    std::fs::write(&script, body).expect("script");
    std::fs::write(root.join("mode"), mode).expect("mode");
    config.camera.backend = CameraBackend::Command;
    config.camera.command.template = format!("sh {} {{path}}", script.display());
    config.camera.command.retries = 2;
    config.camera.command.timeout_s = 10.0;
    calls
}

#[test]
fn a_flaky_camera_command_is_retried_and_a_broken_one_leaves_a_resumable_session() {
    let _pty = pty_lock();
    let root = temp_dir("camera");
    let mut config = test_config();
    config.plan.step_deg = 40.0;
    let calls = command_camera(&root, &mut config, "flaky");
    let rt = runtime();
    let flaky = root.join("flaky");
    let summary = rt
        .block_on(capture(&config, &flaky, false, &|_| {}, no_cancel()))
        .expect("a flaky camera is retried");
    let n: usize = std::fs::read_to_string(&calls)
        .expect("calls")
        .trim()
        .parse()
        .expect("count");
    assert!(summary.complete);
    assert_eq!(
        n,
        2 * summary.frames,
        "each frame failed once, then succeeded"
    );

    std::fs::write(root.join("mode"), "broken").expect("mode");
    let broken = root.join("broken");
    let err = rt
        .block_on(capture(&config, &broken, false, &|_| {}, no_cancel()))
        .expect_err("a broken camera ends the capture");
    assert!(
        matches!(err.cause(), CaptureError::Camera { index: 0, .. }),
        "{err}"
    );
    let text = err.to_string();
    assert!(
        text.contains("camera not found") && text.contains("camera.sh"),
        "{text}"
    );
    assert!(text.contains("--resume"), "says how to continue: {text}");
    assert!(err.resumable());
    // Fixed, the capture continues from where it stopped.
    std::fs::write(root.join("mode"), "ok").expect("mode");
    let summary = rt
        .block_on(capture(&config, &broken, true, &|_| {}, no_cancel()))
        .expect("resume after the camera is fixed");
    assert!(
        summary.complete && summary.captured == summary.total,
        "{summary}"
    );
    let (entries, _) = journal::read(&broken).expect("journal");
    assert_eq!(
        lifecycle(&entries),
        ["created", "failed", "resumed", "completed"]
    );
}

/// Runs `btfrig capture` as a child process; returns it.
fn spawn_capture(args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn btfrig")
}

#[test]
fn kill_9_at_random_points_then_resume_gives_the_uninterrupted_frame_set() {
    let root = temp_dir("kill");
    let mut config = test_config();
    config.rig.sim.speedup = 8.0;
    let config_path = root.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&config).expect("toml")).expect("config");
    let session = root.join("session");
    let (s, c) = (
        session.to_str().expect("utf8"),
        config_path.to_str().expect("utf8"),
    );
    // Kill points drawn from a fixed seed (xorshift), 0.3 to 2.5 s into each run (a run takes
    // several seconds at this speed-up).
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        0.3 + (x % 2200) as f64 / 1000.0
    };
    let mut child = spawn_capture(&["capture", "--config", c, "--out", s]);
    let mut kills = 0;
    for _ in 0..3 {
        std::thread::sleep(Duration::from_secs_f64(next()));
        if child.try_wait().expect("wait").is_some() {
            break;
        }
        child.kill().expect("kill -9");
        let _ = child.wait();
        kills += 1;
        if !session.join("session.json").exists() {
            // Killed before the session existed: start it again.
            child = spawn_capture(&["capture", "--config", c, "--out", s]);
        } else {
            child = spawn_capture(&["capture", "--resume", s]);
        }
    }
    let deadline = Instant::now() + Duration::from_secs(120);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        assert!(Instant::now() < deadline, "capture did not finish");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(status.success(), "final run: {status}");
    assert!(kills >= 1, "the capture was never interrupted");
    let m = Manifest::load(&session).expect("manifest");
    assert!(m.complete);
    assert_eq!(checksums(&session), synth_reference(&config, "kill-ref"));
    let (entries, _) = journal::read(&session).expect("journal");
    let resumed = entries
        .iter()
        .filter(|e| matches!(e.record, Record::Session(Lifecycle::Resumed { .. })))
        .count();
    let pids: std::collections::BTreeSet<u32> = entries.iter().map(|e| e.pid).collect();
    assert!(
        resumed >= 1 && pids.len() >= 2,
        "{resumed} resumes, pids {pids:?}"
    );
    // No frame was captured twice into the manifest, none is missing.
    assert_eq!(m.frames.len(), m.plan.len());
}

/// Runs `btfrig ARGS` to completion; its stdout, or a panic with its stderr.
fn btfrig(args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run btfrig");
    assert!(
        out.status.success(),
        "btfrig {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Two `{q, t, eta}` JSON values equal up to the float round trip through text.
fn assert_json_close(a: &serde_json::Value, b: &serde_json::Value) {
    let flat = |v: &serde_json::Value| -> Vec<f64> {
        ["q", "t", "eta"]
            .iter()
            .flat_map(|k| v[k].as_array().cloned().unwrap_or_default())
            .filter_map(|e| e.as_f64())
            .collect()
    };
    let (x, y) = (flat(a), flat(b));
    assert_eq!(x.len(), 13, "{a}");
    assert!(
        x.iter()
            .zip(&y)
            .all(|(p, q)| (p - q).abs() <= 1e-12 * q.abs().max(1.0)),
        "{a} vs {b}"
    );
}

/// The calibration loop through the CLI, across two captures of the simulated rig (paper-like
/// calibration error, exact range): `fit --estimate full --state-dir` records the fitted
/// calibration, `capture --state-dir` commands the next session's lights with it (the
/// simulated rig itself unchanged), so that session's reflectance-only RMS drops to the noise
/// floor; `calibration history|show|revert` read and change the history.
#[test]
fn calibration_loop_through_the_cli_across_two_captures() {
    let root = temp_dir("calibration-loop");
    let mut config = test_config();
    config.camera.synthetic.calibration_error = btfrig::config::CalibrationError::Paper;
    config.camera.synthetic.range_noise = btfrig::config::RangeNoiseKind::None;
    let config_path = root.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&config).expect("toml")).expect("config");
    let p = |name: &str| root.join(name).into_os_string();
    let os = |s: &str| std::ffi::OsString::from(s);
    let c = config_path.clone().into_os_string();
    let run = |args: &[std::ffi::OsString]| {
        let refs: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        btfrig(&refs)
    };
    let state = p("state");
    run(&[
        os("capture"),
        os("--config"),
        c.clone(),
        os("--out"),
        p("s1"),
    ]);
    let fit1 = run(&[
        os("fit"),
        p("s1"),
        os("--out"),
        p("f1"),
        os("--estimate"),
        os("full"),
        os("--no-images"),
        os("--state-dir"),
        state.clone(),
    ]);
    assert!(
        fit1.contains("calibration history entry #1 in force"),
        "{fit1}"
    );
    // Judged on every 8th frame, held out of the fit by default with --state-dir.
    assert!(
        fit1.contains("held-out rms with the lights as commanded"),
        "{fit1}"
    );
    let read = |path: PathBuf| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(path).expect("read")).expect("json")
    };
    let report1 = read(root.join("f1/report.json"));
    let history: serde_json::Value = serde_json::from_str(&run(&[
        os("calibration"),
        os("history"),
        os("--state-dir"),
        state.clone(),
        os("--config"),
        c.clone(),
        os("--json"),
    ]))
    .expect("history json");
    assert_eq!(history.as_array().map(Vec::len), Some(1), "{history}");
    assert_json_close(&history[0]["calibration"], &report1["calibration"]);
    assert_eq!(history[0]["rms"], report1["rms"]);
    assert_eq!(
        history[0]["previous"]["t"],
        serde_json::json!([0.0, 0.0, 0.0])
    );

    run(&[
        os("capture"),
        os("--config"),
        c.clone(),
        os("--out"),
        p("s2"),
        os("--state-dir"),
        state.clone(),
    ]);
    let manifest = read(root.join("s2/session.json"));
    assert_json_close(&manifest["calibration"], &report1["calibration"]);
    run(&[os("fit"), p("s2"), os("--out"), p("f2"), os("--no-images")]);
    let report2 = read(root.join("f2/report.json"));
    let (before, after) = (
        report1["rms_reflectance_only"].as_f64().expect("rms"),
        report2["rms"].as_f64().expect("rms"),
    );
    let at_truth = report2["truth"]["rms_at_truth"].as_f64().expect("truth");
    assert!(after <= 1.02 * at_truth, "{after} vs {at_truth}");
    assert!(after < 0.5 * before, "{after} vs {before}");

    let reverted = run(&[
        os("calibration"),
        os("revert"),
        os("--state-dir"),
        state.clone(),
        os("--config"),
        c.clone(),
    ]);
    assert!(reverted.contains("revert of #1"), "{reverted}");
    let shown: serde_json::Value = serde_json::from_str(&run(&[
        os("calibration"),
        os("show"),
        os("--state-dir"),
        state,
        os("--config"),
        c,
        os("--json"),
    ]))
    .expect("show json");
    assert_eq!(
        shown["calibration"]["t"],
        serde_json::json!([0.0, 0.0, 0.0])
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn sigterm_makes_the_rig_safe_and_leaves_a_resumable_session() {
    let root = temp_dir("sigterm");
    let mut config = test_config();
    config.rig.sim.speedup = 8.0;
    let config_path = root.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&config).expect("toml")).expect("config");
    let session = root.join("session");
    let (s, c) = (
        session.to_str().expect("utf8"),
        config_path.to_str().expect("utf8"),
    );
    let child = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(["capture", "--config", c, "--out", s])
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "0")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn btfrig");
    // Wait for a few frames, then SIGTERM.
    let deadline = Instant::now() + Duration::from_secs(60);
    while Manifest::load(&session).map_or(0, |m| m.frames.len()) < 3 {
        assert!(Instant::now() < deadline, "no frames");
        std::thread::sleep(Duration::from_millis(50));
    }
    let pid = child.id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill")
        .success());
    let out = child.wait_with_output().expect("wait");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("the rig is safe") && stderr.contains("--resume"),
        "{stderr}"
    );
    let (entries, _) = journal::read(&session).expect("journal");
    assert_eq!(lifecycle(&entries).last(), Some(&"interrupted"));
    // Lamps off and the current motion finished, without a STOP (which would latch an estop
    // that only an operator may clear).
    let safe_states: Vec<(&str, &str)> = entries
        .iter()
        .filter_map(|e| match &e.record {
            Record::Note(journal::Note::SafeState { action, result }) => {
                Some((action.as_str(), result.as_str()))
            }
            _ => None,
        })
        .collect();
    assert!(
        safe_states.iter().any(|&(action, result)| action
            == btfrig::capture::run::SAFE_STATE_MOTION
            && result != "still moving"),
        "{safe_states:?}"
    );
    // Results as values ("ok" or the error's message), and no Rust Debug text anywhere in
    // the journal.
    assert!(
        safe_states
            .iter()
            .filter(|(action, _)| action.starts_with("lamp "))
            .all(|&(_, result)| result == "ok"),
        "{safe_states:?}"
    );
    let raw = std::fs::read_to_string(session.join("log.jsonl")).expect("log.jsonl");
    for debug in ["Ok(", "Err(", "Some(", "Elapsed"] {
        assert!(
            !raw.contains(debug),
            "Debug text {debug:?} in the journal:\n{raw}"
        );
    }
    assert!(
        !safe_states.iter().any(|&(action, _)| action == "stop")
            && !entries.iter().any(|e| matches!(
                e.record,
                Record::Command(journal::RigCommand::Stop | journal::RigCommand::Reset)
                    | Record::Note(journal::Note::EmergencyStop { .. })
            )),
        "a cancel sends neither STOP nor RESET"
    );
    let m = Manifest::load(&session).expect("manifest");
    assert!(!m.complete && m.frames.len() < m.plan.len());

    let status = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(["capture", "--resume", s])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("resume");
    assert!(status.success());
    assert_eq!(checksums(&session), synth_reference(&config, "sigterm-ref"));
}

/// [`test_config`] with one lamp height (9 positions) and the bracket `exposures`.
fn bracket_config(exposures: &[f64]) -> Config {
    let mut config = test_config();
    config.plan.heights = vec![2];
    config.camera.exposures_s = exposures.to_vec();
    config
}

/// Sha256 of every image of a session: (frame index, exposure slot) -> checksum.
fn all_checksums(dir: &Path) -> BTreeMap<(usize, usize), String> {
    let m = Manifest::load(dir).expect("manifest");
    m.frames
        .iter()
        .flat_map(|f| {
            f.exposures()
                .enumerate()
                .map(|(k, e)| ((f.index, k), e.sha256.expect("sha256").to_string()))
                .collect::<Vec<_>>()
        })
        .collect()
}

#[test]
fn a_bracketed_capture_takes_every_exposure_in_one_settle_and_fits_every_exposure() {
    let _pty = pty_lock();
    let root = temp_dir("bracket");
    let exposures = [1.0, 0.25, 4.0];
    let config = bracket_config(&exposures);
    let session = root.join("session");
    let summary = runtime()
        .block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect("capture");
    assert!(summary.complete, "{summary}");
    assert_eq!(summary.exposures_s, exposures);
    assert!(
        summary.to_string().contains("exposures: 1 s (reference"),
        "{summary}"
    );
    let m = Manifest::load(&session).expect("manifest");
    assert_eq!(m.format_version, btfrig::session::FORMAT_VERSION);
    assert_eq!(m.camera.exposures_s.as_deref(), Some(&exposures[..]));
    for f in &m.frames {
        let taken: Vec<f64> = f
            .exposures()
            .map(|e| e.exposure_s.expect("exposure"))
            .collect();
        assert_eq!(taken, exposures, "frame {}", f.index);
    }

    // The same files as `btfrig synth` writes for the bracket, and the reference exposures
    // are the frames of a single-exposure capture.
    let synth = temp_dir("bracket-synth").join("synth");
    btfrig::synth::write_session(&Scene::from_config(&config), &config, &synth).expect("synth");
    assert_eq!(all_checksums(&session), all_checksums(&synth));
    let single = bracket_config(&exposures[..1]);
    let single_dir = root.join("single");
    btfrig::synth::write_session(&Scene::from_config(&single), &single, &single_dir)
        .expect("synth");
    assert_eq!(checksums(&session), checksums(&single_dir));

    // Clipping scales with the exposure: the 4 s frames saturate most, the 0.25 s ones least,
    // and an unclipped lit pixel is 4 times brighter at 4 s than at 1 s.
    let pixels = |file: &str| {
        image::open(session.join(file))
            .expect("frame")
            .to_rgb8()
            .into_raw()
    };
    let (mut clipped, mut ratios) = ([0usize; 3], Vec::new());
    for f in &m.frames {
        let images: Vec<Vec<u8>> = f.exposures().map(|e| pixels(e.file)).collect();
        for (k, img) in images.iter().enumerate() {
            clipped[k] += img.iter().filter(|&&v| v == 255).count();
        }
        for (&a, &b) in images[0].iter().zip(&images[2]) {
            if (40..60).contains(&a) && b < 250 {
                ratios.push(f64::from(b) / f64::from(a));
            }
        }
    }
    assert!(
        clipped[2] > clipped[0] && clipped[0] > clipped[1],
        "{clipped:?}"
    );
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(
        ratios.len() > 100 && (mean - 4.0).abs() < 0.1,
        "{mean} over {}",
        ratios.len()
    );

    // One settle per position: move, lamp on, one trigger per exposure, lamp off.
    let (entries, _) = journal::read(&session).expect("journal");
    let verbs: Vec<&str> = entries
        .iter()
        .filter_map(|e| match &e.record {
            Record::Command(c) => Some(c.verb()),
            _ => None,
        })
        .filter(|v| *v != "STAT" && *v != "HOME")
        .collect();
    let per_position = ["MOVE", "LAMP", "TRIG", "TRIG", "TRIG", "LAMP"];
    assert_eq!(
        verbs.len(),
        per_position.len() * m.frames.len(),
        "{verbs:?}"
    );
    for chunk in verbs.chunks(per_position.len()) {
        assert_eq!(chunk, per_position);
    }
    // The journal replays against a fresh rig without a difference.
    let report = runtime()
        .block_on(btfrig::capture::replay::replay_journal(
            &session, &config, "sim",
        ))
        .expect("replay");
    assert!(report.differences.is_empty(), "{report}");
    // `btfrig replay` verifies every image and names the exposures.
    let inspection = btfrig::session::inspect::inspect(&session).expect("inspect");
    assert_eq!((inspection.images, inspection.verified), (27, 27));
    let text = inspection.to_string();
    assert!(
        text.contains("exposures: 1 s (reference, the frames the fit reads), 0.25 s, 4 s")
            && text.contains("all 27 image checksums verified"),
        "{text}"
    );

    // The fit fuses every unsaturated exposure (fit::io::load::fuse): it keeps what the
    // reference exposure clips, and its RMS is noise-weighted, so the 4-s exposure's precise
    // samples (weight 16) count for more than the reference's.
    let options = btfrig::fit::FitOptions {
        estimate: btfrig::fit::Estimate::Reflectance,
        ..btfrig::fit::FitOptions::default()
    };
    let fit = |dir: &Path, out: &str| {
        btfrig::fit::fit_session(
            dir,
            &root.join(out),
            &options,
            &|_| {},
            &btfrig::fit::Cancel::new(),
        )
        .expect("fit")
    };
    let (a, b) = (fit(&session, "fit-bracket"), fit(&single_dir, "fit-single"));
    assert!(
        a.counts.saturated_observations < b.counts.saturated_observations
            && a.residuals > b.residuals,
        "bracket {:?} vs single {:?}",
        a.counts,
        b.counts
    );
    assert!(a.rms.is_finite() && a.termination == btfrig::fit::Termination::Converged);
    // report.json says which exposures the session has, the reference first.
    assert_eq!(a.exposures_s, exposures.to_vec());
    assert_eq!(b.exposures_s, vec![exposures[0]]);
    let written: serde_json::Value = serde_json::from_slice(
        &std::fs::read(root.join("fit-bracket/report.json")).expect("report.json"),
    )
    .expect("json");
    assert_eq!(written["exposures_s"], serde_json::json!(exposures));
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(synth.parent().expect("parent"));
}

#[test]
fn kill_9_in_the_middle_of_a_bracket_leaves_the_position_to_be_retaken_whole() {
    use std::os::unix::process::ExitStatusExt;
    let root = temp_dir("kill-bracket");
    let exposures = [0.5, 0.125, 2.0];
    let mut config = bracket_config(&exposures);
    config.plan.step_deg = 40.0;
    config.camera.backend = CameraBackend::Command;
    let script = root.join("camera.sh");
    config.camera.command.template = format!("sh {} {{path}} {{exposure_s}}", script.display());
    let plan = btfrig::rig::plan::Plan::from_config(&config).expect("plan");
    assert!(plan.positions.len() >= 4, "{}", plan.positions.len());
    let victim = plan.positions[2].index;
    // One source image per exposure, so that each file's exposure can be told.
    let (w, h) = (config.camera.width, config.camera.height);
    for (k, e) in exposures.iter().enumerate() {
        let img = image::RgbImage::from_pixel(w, h, image::Rgb([40 * k as u8 + 10, 20, 30]));
        img.save(root.join(format!("src-{e}.png")))
            .expect("source png");
    }
    // The camera: logs each shot, copies the exposure's image; the first time it is asked for
    // the victim's second exposure it kills the capture (its parent) with SIGKILL.
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\necho \"$(basename \"$1\") $2\" >> {root}/shots.log\n\
             case \"$1\" in *{victim:04}-e1.capture)\n\
             if [ ! -e {root}/killed ]; then touch {root}/killed; kill -9 $PPID; sleep 2; exit 1; fi;;\n\
             esac\ncp {root}/src-$2.png \"$1\"\n",
            root = root.display()
        ),
    )
    .expect("script");
    let config_path = root.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&config).expect("toml")).expect("config");
    let session = root.join("session");
    let (s, c) = (
        session.to_str().expect("utf8"),
        config_path.to_str().expect("utf8"),
    );
    let status = spawn_capture(&["capture", "--config", c, "--out", s])
        .wait()
        .expect("wait");
    assert_eq!(status.signal(), Some(9), "killed in the bracket: {status}");
    let m = Manifest::load(&session).expect("the killed capture left a session");
    assert!(!m.complete);
    assert!(
        m.frames.iter().all(|f| f.index != victim),
        "the interrupted position is not listed"
    );
    let before = m.frames.len();
    assert_eq!(before, 2, "the two positions before the victim");
    let status = spawn_capture(&["capture", "--resume", s])
        .wait()
        .expect("wait");
    assert!(status.success(), "resume: {status}");

    let m = Manifest::load(&session).expect("manifest");
    assert!(m.complete && m.frames.len() == plan.positions.len());
    let inspection = btfrig::session::inspect::inspect(&session).expect("inspect");
    assert!(inspection.bad_frames.is_empty(), "{inspection}");
    assert_eq!(inspection.images, 3 * plan.positions.len());
    for f in &m.frames {
        for (image, e) in f.exposures().zip(exposures) {
            assert_eq!(image.exposure_s, Some(e));
            let bytes = std::fs::read(session.join(image.file)).expect("frame");
            let src = std::fs::read(root.join(format!("src-{e}.png"))).expect("src");
            assert!(bytes == src, "{} holds the {e} s image", image.file);
        }
    }
    // The victim was taken again from its first exposure; every other shot once.
    let log = std::fs::read_to_string(root.join("shots.log")).expect("log");
    for p in &plan.positions {
        for (k, e) in exposures.iter().enumerate() {
            let name = match k {
                0 => format!("{:04}.capture {e}", p.index),
                k => format!("{:04}-e{k}.capture {e}", p.index),
            };
            let times = log.lines().filter(|l| *l == name).count();
            let want = match (p.index == victim, k) {
                (true, 0 | 1) => 2,
                _ => 1,
            };
            assert_eq!(times, want, "{name} in\n{log}");
        }
    }
    let (entries, _) = journal::read(&session).expect("journal");
    assert_eq!(lifecycle(&entries), ["created", "resumed", "completed"]);
    let _ = std::fs::remove_dir_all(&root);
}
