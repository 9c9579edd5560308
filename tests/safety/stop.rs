//! The emergency stop and the operator's reset (defects 2 and 4 of issue 15): a stop during a
//! capture, the capture refusing to go on, a reset, a resume that completes; no code path sends
//! RESET by itself.

use std::time::Duration;

use btfrig::capture::run::capture;
use btfrig::rig::driver::{Rig, RigError, RigOptions};
use btfrig::rig::oplog;
use btfrig::rig::transport::Connector;

use crate::*;

#[test]
fn a_stop_during_a_capture_holds_until_an_operator_resets_then_resume_completes() {
    let _serial = serial();
    let root = temp_dir("sequence");
    let sim = start_sim(8.0, vec![]);
    let h = sim.handle();
    let port = sim.path().display().to_string();
    let config = config_on(sim.path());
    let c = write_config(&root, &config);
    let session = root.join("session");
    let state = root.join("state");
    let (s, c, st) = (
        session.to_str().expect("utf8"),
        c.to_str().expect("utf8"),
        state.to_str().expect("utf8"),
    );
    let child = spawn(&["capture", "--config", c, "--out", s]);
    wait_until(Duration::from_secs(60), "3 frames", || {
        frames_on_disk(&session) >= 3
    });

    // One owner per port: a second process is refused, and told who holds it.
    let out = btfrig(&["rig", "status", "--port", &port]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains(&format!("port in use by pid {} (btfrig)", child.id())),
        "{}",
        stderr(&out)
    );

    // The operator's stop reaches the rig through the capture that owns the port.
    let out = btfrig(&["rig", "stop", "--port", &port, "--state-dir", st]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stdout(&out).contains("SIGUSR1"), "{}", stdout(&out));
    let out = child.wait_with_output().expect("capture ends");
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(text.contains("emergency stop"), "{text}");
    assert!(
        text.contains(&format!("btfrig rig reset --port {port}")) && text.contains("--resume"),
        "says how to go on: {text}"
    );
    assert!(
        !text.contains("LAMP warm-up did not complete") && !text.contains("link lost"),
        "{text}"
    );
    assert!(h.status().estop, "the stop is latched on the rig");
    let stopped_at = frames_on_disk(&session);
    assert!(stopped_at < Manifest::load(&session).expect("m").plan.len());

    // A resume refuses while the stop is latched, and moves nothing.
    let before = h.counts();
    let out = btfrig(&["capture", "--resume", s]);
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(
        text.contains("emergency stop (estop=1)") && text.contains("btfrig rig reset --port"),
        "{text}"
    );
    let after = h.counts();
    assert_eq!(
        (after.resets, after.homes, after.moves, after.lamp_on),
        (0, before.homes, before.moves, before.lamp_on),
        "a refused resume sends no RESET and moves nothing"
    );
    assert!(h.status().estop);
    assert_eq!(frames_on_disk(&session), stopped_at);

    // The operator resets; the resume then completes.
    let out = btfrig(&["rig", "reset", "--port", &port, "--state-dir", st]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!h.status().estop);
    assert_eq!(h.counts().resets, 1);
    let out = btfrig(&["capture", "--resume", s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let m = Manifest::load(&session).expect("manifest");
    assert!(m.complete);
    assert_eq!(
        checksums(&session),
        synth_reference(&config, &root.join("ref"))
    );
    assert_eq!(h.counts().resets, 1, "no RESET but the operator's");

    // Both operator actions are journalled, with who asked.
    let log = oplog::read(&state).expect("operator log");
    let actions: Vec<(&str, &str)> = log
        .iter()
        .map(|e| (e.action.as_str(), e.result.as_str()))
        .collect();
    assert_eq!(actions, [("stop", "ok"), ("reset", "ok")], "{log:?}");
    assert!(log
        .iter()
        .all(|e| e.by.starts_with("cli user") && e.port == port));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_capture_finding_a_latched_fault_refuses_and_sends_no_reset() {
    let _serial = serial();
    let root = temp_dir("fault");
    let sim = start_sim(200.0, vec!["stall".parse().expect("fault")]);
    let h = sim.handle();
    let rt = runtime();
    rt.block_on(async {
        let rig = Rig::open(Connector::new(sim.path(), 115_200), RigOptions::default())
            .await
            .expect("open");
        rig.home().await.expect("home");
        let e = rig.move_to(30.0).await.expect_err("stall");
        assert!(matches!(e, RigError::Fault { .. }), "{e}");
    });
    assert!(h.status().fault.is_some(), "fault latched");
    let before = h.counts();
    let config = config_on(sim.path());
    for (name, resume) in [("new", false), ("resumed", true)] {
        let session = root.join("session");
        let err = rt
            .block_on(capture(&config, &session, resume, &|_| {}, no_cancel()))
            .expect_err(name);
        let text = err.to_string();
        assert!(err.halted(), "{name}: {text}");
        assert!(
            text.contains("latched motor fault STALL") && text.contains("btfrig rig reset"),
            "{name}: {text}"
        );
        assert!(text.contains("--resume"), "{name}: {text}");
    }
    let after = h.counts();
    assert_eq!(
        (after.resets, after.homes, after.moves),
        (before.resets, before.homes, before.moves),
        "no RESET, no motion"
    );
    let _ = std::fs::remove_dir_all(&root);
}
