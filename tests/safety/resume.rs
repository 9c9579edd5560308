//! `--resume` (defects 5 and 6 of issue 15): a complete session is left as it is, byte for
//! byte and without touching the rig; a resume runs with the session's own config; a link lost
//! during the first HOME goes through the reconnect; a capture that ends names `--resume`, and
//! `--port NEW` when the recorded port is gone.

use std::time::{Duration, Instant};

use btfrig::capture::run::{capture, capture_on, resume_config};
use btfrig::rig::driver::{Rig, RigOptions};
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::transport::Connector;
use btfrig::session::journal::{self, EventRecord, Record};

use crate::*;

#[test]
fn resuming_a_complete_session_changes_nothing_and_moves_nothing() {
    let _serial = serial();
    let root = temp_dir("complete");
    let sim = start_sim(200.0, vec![]);
    let h = sim.handle();
    let config = config_on(sim.path());
    let session = root.join("session");
    let summary = runtime()
        .block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect("capture");
    assert!(summary.complete);
    let before = snapshot(&session);
    let counts = h.counts();
    let s = session.to_str().expect("utf8");
    let out = btfrig(&["capture", "--resume", s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stdout(&out).contains("already complete"),
        "{}",
        stdout(&out)
    );
    assert_eq!(h.counts(), counts, "the rig was not even opened");
    let after = snapshot(&session);
    assert_eq!(
        before.keys().collect::<Vec<_>>(),
        after.keys().collect::<Vec<_>>()
    );
    for (name, bytes) in &before {
        assert!(after[name] == *bytes, "{name} changed");
    }
    // Also with the rig gone altogether.
    drop(sim);
    let out = btfrig(&["capture", "--resume", s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(snapshot(&session) == before);
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_resume_uses_the_sessions_own_config_and_refuses_another_naming_the_keys() {
    let _serial = serial();
    let root = temp_dir("own-config");
    let sim = start_sim(200.0, vec![]);
    let config = config_on(sim.path());
    let session = root.join("session");
    // Interrupted after 3 frames.
    let (tx, rx) = tokio::sync::watch::channel(false);
    let err = runtime()
        .block_on(capture(
            &config,
            &session,
            false,
            &|p| {
                if p.done >= 3 {
                    let _ = tx.send(true);
                }
            },
            rx,
        ))
        .expect_err("interrupted");
    assert!(err.to_string().contains("--resume"), "{err}");
    let before = snapshot(&session);

    let mut other = config.clone();
    other.camera.exposures_s = vec![0.5];
    other.plan.step_deg = 10.0;
    let other_path = root.join("other.toml");
    std::fs::write(&other_path, toml::to_string(&other).expect("toml")).expect("write");
    let s = session.to_str().expect("utf8");
    let out = btfrig(&[
        "capture",
        "--resume",
        s,
        "--config",
        other_path.to_str().expect("utf8"),
    ]);
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(
        text.contains("camera.exposures_s") && text.contains("plan.step_deg"),
        "names the differing keys: {text}"
    );
    assert!(
        snapshot(&session) == before,
        "a refused resume writes nothing"
    );

    // The port and the speed-up may be overridden explicitly; the rest comes from the session.
    let sim2 = start_sim(200.0, vec![]);
    let out = btfrig(&[
        "capture",
        "--resume",
        s,
        "--port",
        sim2.path().to_str().expect("utf8"),
        "--speedup",
        "300",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        sim2.handle().counts().triggers > 0,
        "captured on the new port"
    );
    assert_eq!(
        checksums(&session),
        synth_reference(&config, &root.join("ref"))
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_link_lost_during_the_first_home_reconnects_and_the_capture_completes() {
    let _serial = serial();
    let root = temp_dir("first-home");
    // The first motion of a capture is its HOME: the port vanishes for 800 ms then.
    let fault = Fault::Disconnect {
        off: Duration::from_millis(800),
        on_motion: true,
    };
    let sim = start_sim(200.0, vec![fault]);
    let config = config_on(sim.path());
    let session = root.join("session");
    let summary = runtime()
        .block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect("the capture survives a link lost during HOME");
    assert!(summary.complete, "{summary}");
    assert!(sim.handle().plug_ins() >= 2, "the port really went away");
    let (entries, _) = journal::read(&session).expect("journal");
    assert!(entries
        .iter()
        .any(|e| matches!(e.record, Record::Event(EventRecord::Reconnected { .. }))));
    assert_eq!(
        checksums(&session),
        synth_reference(&config, &root.join("ref"))
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_link_given_up_names_resume_and_a_gone_port_names_port_new() {
    let _serial = serial();
    let root = temp_dir("gone");
    let rt = runtime();
    let session = root.join("session");
    let config = {
        let sim = start_sim(200.0, vec![]);
        let mut config = config_on(sim.path());
        config.rig.reconnect_s = 1.0;
        // A few frames, then the port goes for good in the middle of a move.
        let sim_h = sim.handle();
        let started = Instant::now();
        let err = rt
            .block_on(async {
                let options = RigOptions::from_config(&config.rig);
                let rig = Rig::open(Connector::new(sim.path(), 115_200), options)
                    .await
                    .expect("open");
                capture_on(
                    &rig,
                    &config,
                    &session,
                    false,
                    &|p| {
                        if p.done == 3 {
                            sim_h.inject(Fault::Disconnect {
                                off: Duration::from_secs(300),
                                on_motion: true,
                            });
                        }
                    },
                    no_cancel(),
                )
                .await
            })
            .expect_err("the link is given up");
        let text = err.to_string();
        assert!(started.elapsed() < Duration::from_secs(30), "{text}");
        assert!(
            text.contains("gave up reconnecting") || text.contains("link lost"),
            "{text}"
        );
        assert!(
            text.contains("btfrig capture --resume") && text.contains("--port NEW"),
            "{text}"
        );
        config
    };
    let done = frames_on_disk(&session);
    assert!(done >= 3, "{done}");
    // The simulator has ended: its pseudo-terminal is gone.
    let err = rt
        .block_on(capture(&config, &session, true, &|_| {}, no_cancel()))
        .expect_err("recorded port gone");
    let text = err.to_string();
    assert!(
        text.contains("does not exist any more") && text.contains("--port NEW"),
        "{text}"
    );
    assert_eq!(frames_on_disk(&session), done);
    // A new rig on another port: --port NEW.
    let sim = start_sim(200.0, vec![]);
    let resumed = resume_config(
        &session,
        Some(sim.path().display().to_string()),
        None,
        test_config(),
    )
    .expect("config");
    let summary = rt
        .block_on(capture(&resumed, &session, true, &|_| {}, no_cancel()))
        .expect("resume on the new port");
    assert!(summary.complete, "{summary}");
    assert_eq!(
        checksums(&session),
        synth_reference(&config, &root.join("ref"))
    );
    let _ = std::fs::remove_dir_all(&root);
}
