//! The real `btfrig serve` binary killed with SIGKILL in the middle of a capture, then stopped
//! with SIGTERM in the middle of another: on every restart on the same state directory each
//! scan is still there and the interrupted one resumes to done (or fails with its reason).

use std::io::BufRead as _;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use btfrig::server::client::Server;

use crate::common::*;

const LONG: Duration = Duration::from_secs(40);

struct Daemon {
    child: Child,
    server: Server,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        // A failing test must not leave a daemon behind.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(dir: &Path, run: usize) -> Daemon {
    let log = std::fs::File::create(dir.join(format!("serve-{run}.log"))).expect("log file");
    let mut child = Command::new(env!("CARGO_BIN_EXE_btfrig"))
        .args(["--log-format", "json"])
        .args(["serve", "--listen", "127.0.0.1:0", "--config"])
        .arg(dir.join("config.toml"))
        .arg("--state-dir")
        .arg(dir.join("state"))
        .env("BTFRIG_TOKEN", TOKEN)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .expect("spawn btfrig serve");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    std::io::BufReader::new(stdout)
        .read_line(&mut line)
        .expect("first line");
    let url = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    Daemon {
        child,
        server: Server::parse(&url).expect("url"),
    }
}

/// The daemon's log (`--log-format json`): one JSON object per line, no colour; an access line
/// (method, path, status, latency) for requests, without the token; each captured frame and
/// fit iteration at info level.
fn check_log(path: &Path) {
    let text = std::fs::read_to_string(path).expect("daemon log");
    assert!(!text.contains("\x1b["), "colour codes in a file");
    assert!(!text.contains(TOKEN), "the token is in the log");
    let lines: Vec<serde_json::Value> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect();
    let access: Vec<&serde_json::Value> = lines
        .iter()
        .filter(|v| v["target"] == "btfrig::access")
        .collect();
    assert!(
        access.iter().any(|v| v["method"] == "POST"
            && v["path"] == "/api/scans"
            && v["status"] == 201
            && v["latency_ms"].is_number()
            && v["level"] == "INFO"),
        "no access line for the submission"
    );
    assert!(
        access
            .iter()
            .any(|v| v["method"] == "GET" && v["status"] == 200),
        "no access line for a read"
    );
    let frame = lines
        .iter()
        .find(|v| v["message"] == "frame captured")
        .expect("capture progress at info level");
    assert!(
        frame["level"] == "INFO" && frame["frame"].is_u64() && frame["total"].is_u64(),
        "{frame}"
    );
    let fit = lines
        .iter()
        .find(|v| v["message"] == "fit progress")
        .expect("fit progress at info level");
    assert!(fit["iteration"].is_u64() && fit["rms"].is_number(), "{fit}");
    assert!(
        lines
            .iter()
            .any(|v| v["message"] == "capture ended" && v["outcome"].is_string()),
        "the capture's end with its outcome as a field"
    );
}

async fn wait_exit(child: &mut Child, within: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            return status;
        }
        assert!(
            start.elapsed() < within,
            "btfrig serve did not exit within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn restart_mid_scan_resumes_and_loses_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("config.toml"), small_config(10.0)).expect("config");

    // Run 1: two scans queued, killed -9 while the first is capturing.
    let mut d = start(dir.path(), 1);
    let a = submit(&d.server, r#"{"name": "interrupted"}"#).await;
    let b = submit(&d.server, r#"{"name": "waiting"}"#).await;
    wait_for(&d.server, &a, LONG, |v| frames_done(v) >= 3).await;
    d.child.kill().expect("SIGKILL");
    let status = wait_exit(&mut d.child, Duration::from_secs(10)).await;
    assert!(!status.success(), "killed: {status:?}");

    // Run 2: both scans are there; the interrupted one resumes and both finish.
    let mut d = start(dir.path(), 2);
    let list = get(&d.server, "/api/scans").await.json().expect("json");
    let ids: Vec<&str> = list
        .as_array()
        .expect("list")
        .iter()
        .filter_map(|s| s["id"].as_str())
        .collect();
    assert_eq!(
        ids,
        [b.as_str(), a.as_str()],
        "every scan survives, in order (the listing is newest first)"
    );
    let va = wait_for(&d.server, &a, LONG, is_terminal).await;
    println!(
        "after kill -9: {} (attempts {}, note {}, error {})",
        state(&va),
        va["attempts"],
        va["note"],
        va["error"]
    );
    match state(&va) {
        "done" => {
            assert_eq!(va["attempts"], 2, "{va}");
            assert!(
                va["note"].as_str().unwrap_or("").contains("interrupted"),
                "{va}"
            );
        }
        "failed" => assert!(
            va["error"].as_str().is_some_and(|e| !e.is_empty()),
            "failed with a reason: {va}"
        ),
        other => panic!("interrupted scan ended {other}: {va}"),
    }
    let vb = wait_for(&d.server, &b, LONG, is_terminal).await;
    assert_eq!(state(&vb), "done", "{vb}");
    assert_eq!(vb["attempts"], 1);
    for id in [&a, &b] {
        if state(&scan(&d.server, id).await) == "done" {
            assert_eq!(
                get(&d.server, &format!("/api/scans/{id}/report"))
                    .await
                    .status,
                200
            );
        }
    }

    // Run 2 stopped by SIGTERM mid-capture: a clean exit, the scan queued again.
    let c = submit(&d.server, r#"{"name": "terminated"}"#).await;
    wait_for(&d.server, &c, LONG, |v| frames_done(v) >= 2).await;
    let pid = d.child.id().to_string();
    let kill = Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(kill.success());
    let status = wait_exit(&mut d.child, Duration::from_secs(15)).await;
    assert!(status.success(), "graceful exit: {status:?}");
    check_log(&dir.path().join("serve-2.log"));

    // Run 3: the terminated scan resumes; the finished ones are untouched.
    let before = files_under(&dir.path().join("state/scans").join(&b));
    let mut d = start(dir.path(), 3);
    let vc = scan(&d.server, &c).await;
    assert!(
        vc["note"].as_str().unwrap_or("").contains("shutdown"),
        "{vc}"
    );
    let vc = wait_for(&d.server, &c, LONG, is_terminal).await;
    assert_eq!(state(&vc), "done", "{vc}");
    assert_eq!(state(&scan(&d.server, &b).await), "done");
    assert_eq!(
        files_under(&dir.path().join("state/scans").join(&b)),
        before,
        "a done scan's files stay"
    );
    d.child.kill().expect("kill");
    wait_exit(&mut d.child, Duration::from_secs(10)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_interrupted_three_times_fails_with_the_reason() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("config.toml"), small_config(10.0)).expect("config");
    let mut id = String::new();
    for run in 1..=3 {
        let mut d = start(dir.path(), run);
        if run == 1 {
            id = submit(&d.server, r#"{"name": "unlucky"}"#).await;
        }
        // The progress saved before a kill survives the restart: wait for this run's attempt.
        let v = wait_for(&d.server, &id, LONG, |v| {
            state(v) == "capturing" && v["attempts"] == run && frames_done(v) >= 1
        })
        .await;
        assert_eq!(v["attempts"], run, "{v}");
        d.child.kill().expect("SIGKILL");
        wait_exit(&mut d.child, Duration::from_secs(10)).await;
    }
    let d = start(dir.path(), 4);
    let v = wait_for(&d.server, &id, LONG, is_terminal).await;
    assert_eq!(state(&v), "failed", "{v}");
    assert!(
        v["error"]
            .as_str()
            .unwrap_or("")
            .contains("interrupted 3 times"),
        "{v}"
    );
    // Its session is still there for a look.
    assert!(dir
        .path()
        .join("state/scans")
        .join(&id)
        .join("session/session.json")
        .is_file());
}
