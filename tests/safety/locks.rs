//! One owner per serial port and per session (defects 4 and 6 of issue 15), also for root: these
//! tests run as whatever user CI is, root included, and `flock` binds both.

use std::time::Duration;

use btfrig::rig::driver::{Rig, RigOptions};
use btfrig::rig::transport::Connector;
use btfrig::session::journal::{self, Lifecycle, Record};

use crate::*;

#[test]
fn a_second_opener_of_a_port_is_refused_with_the_holders_pid() {
    let _serial = serial();
    let sim = start_sim(50.0, vec![]);
    let path = sim.path().to_path_buf();
    let port = path.display().to_string();
    let me = std::process::id();
    runtime().block_on(async {
        let first = Rig::open(Connector::new(&path, 115_200), RigOptions::default())
            .await
            .expect("first opener");
        let e = Rig::open(Connector::new(&path, 115_200), RigOptions::default())
            .await
            .expect_err("second opener in this process");
        assert!(
            e.to_string().contains(&format!("port in use by pid {me}")),
            "{e}"
        );
        let out = tokio::task::spawn_blocking({
            let port = port.clone();
            move || btfrig(&["rig", "status", "--port", &port])
        })
        .await
        .expect("join");
        assert!(!out.status.success());
        assert!(
            stderr(&out).contains(&format!("port in use by pid {me}")),
            "{}",
            stderr(&out)
        );
        // The holder is undisturbed.
        first.status().await.expect("first still talks to the rig");
        drop(first);
        // Released when the holder closes the port (its threads end within a poll period).
        let mut again = None;
        for _ in 0..50 {
            match Rig::open(Connector::new(&path, 115_200), RigOptions::default()).await {
                Ok(rig) => {
                    again = Some(rig);
                    break;
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        }
        assert!(again.is_some(), "the port is free again");
    });
}

#[test]
fn a_resume_beside_a_running_capture_is_refused_and_a_killed_holders_lock_is_taken_over() {
    let _serial = serial();
    let root = temp_dir("session-lock");
    let sim = start_sim(8.0, vec![]);
    let config = config_on(sim.path());
    let c = write_config(&root, &config);
    let session = root.join("session");
    let (s, c) = (session.to_str().expect("utf8"), c.to_str().expect("utf8"));
    let mut child = spawn(&["capture", "--config", c, "--out", s]);
    wait_until(Duration::from_secs(60), "2 frames", || {
        frames_on_disk(&session) >= 2
    });

    let out = btfrig(&["capture", "--resume", s]);
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(
        text.contains("a capture is already writing this session")
            && text.contains(&format!("pid {}", child.id())),
        "{text}"
    );
    // The running capture goes on undisturbed.
    let n = frames_on_disk(&session);
    wait_until(Duration::from_secs(60), "the next frame", || {
        frames_on_disk(&session) > n
    });
    let (entries, _) = journal::read(&session).expect("journal");
    assert!(
        !entries
            .iter()
            .any(|e| matches!(e.record, Record::Session(Lifecycle::Resumed { .. }))),
        "nobody resumed beside it"
    );

    // kill -9: no clean release, the lock file still names the dead holder.
    let dead = child.id();
    child.kill().expect("kill -9");
    let _ = child.wait();
    let out = btfrig(&["capture", "--resume", s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let (entries, _) = journal::read(&session).expect("journal");
    let stale = entries
        .iter()
        .find_map(|e| match &e.record {
            Record::Session(Lifecycle::Resumed {
                stale_lock_taken_over,
                ..
            }) => Some(stale_lock_taken_over.clone()),
            _ => None,
        })
        .expect("resumed");
    assert_eq!(
        stale.map(|h| h.pid),
        Some(dead),
        "the dead holder is journalled"
    );
    assert_eq!(
        checksums(&session),
        synth_reference(&config, &root.join("ref"))
    );
    let _ = std::fs::remove_dir_all(&root);
}
