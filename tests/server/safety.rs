//! Operator safety on the scan service (defects 1, 2 and 3 of issue 15): the emergency stop
//! needs no token and really stops the rig, the reset needs one and is journalled, no capture
//! resets the rig by itself, reads need the token off loopback, and no artefact of a scan holds
//! the token.

use std::process::Command;
use std::time::Duration;

use btfrig::config::Config;
use btfrig::rig::driver::{Rig, RigOptions};
use btfrig::rig::oplog;
use btfrig::rig::sim::{SimOptions, Simulator};
use btfrig::rig::transport::Connector;
use btfrig::server::client::{self, Request};
use serde_json::Value;

use crate::common::*;

const LONG: Duration = Duration::from_secs(40);

/// The simulated firmware on its own pseudo-terminal, and the small config on it.
fn sim_and_config(speedup: f64) -> (Simulator, Config) {
    let mut config = Config::from_toml_str(&small_config(speedup)).expect("config");
    let mut options = SimOptions::from_config(&config.rig.sim);
    options.speedup = speedup;
    let sim = Simulator::start(options).expect("simulator");
    config.rig.port = sim.path().display().to_string();
    (sim, config)
}

/// `btfrig ARGS` on a blocking thread (the server runs on this runtime).
async fn btfrig(args: Vec<String>) -> std::process::Output {
    tokio::task::spawn_blocking(move || {
        Command::new(env!("CARGO_BIN_EXE_btfrig"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .env_remove("BTFRIG_TOKEN")
            .output()
            .expect("run btfrig")
    })
    .await
    .expect("join")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stop_needs_no_token_and_the_reset_needs_one_and_both_are_journalled() {
    let (sim, config) = sim_and_config(5.0);
    let h = sim.handle();
    let ts = TestServer::start_with(config, TOKEN).await;
    let s = &ts.server;
    let url = format!("http://{}", s.authority);
    let a = submit(s, r#"{"name": "a"}"#).await;
    wait_for(s, &a, LONG, |v| frames_done(v) >= 2).await;

    // No token, no prompt: the rig stops at once and the capture fails with the reason.
    let r = post(s, "/api/rig/stop", None, None).await;
    assert_eq!(r.status, 200, "{}", r.text());
    let body = r.json().expect("json");
    assert_eq!(body["stopped_scan"], a.as_str(), "{body}");
    assert!(body["rig_stop_error"].is_null(), "{body}");
    assert!(h.status().estop, "STOP reached the rig");
    let v = wait_for(s, &a, LONG, is_terminal).await;
    assert_eq!(state(&v), "failed");
    assert!(
        v["error"].as_str().unwrap_or("").contains("emergency stop"),
        "{v}"
    );
    // Again, from the CLI: never refused.
    let out = btfrig(vec![
        "rig".into(),
        "stop".into(),
        "--server".into(),
        url.clone(),
    ])
    .await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // The reset is an operator's decision: the token, and the rig stays stopped without it.
    assert_eq!(post(s, "/api/rig/reset", None, None).await.status, 401);
    let out = btfrig(vec![
        "rig".into(),
        "reset".into(),
        "--server".into(),
        url.clone(),
    ])
    .await;
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("401"));
    assert!(h.status().estop);
    assert_eq!(h.counts().resets, 0);
    let out = btfrig(vec![
        "rig".into(),
        "reset".into(),
        "--server".into(),
        url.clone(),
        "--token".into(),
        TOKEN.into(),
    ])
    .await;
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!h.status().estop);
    assert_eq!(h.counts().resets, 1);

    // The queue runs again, and nothing but the operator ever reset the rig.
    let b = submit(s, r#"{"name": "b"}"#).await;
    let v = wait_for(s, &b, Duration::from_secs(90), is_terminal).await;
    assert_eq!(state(&v), "done", "{v}");
    assert_eq!(h.counts().resets, 1);

    let log = oplog::read(&ts.state_dir()).expect("operator log");
    let actions: Vec<&str> = log.iter().map(|e| e.action.as_str()).collect();
    assert_eq!(actions, ["stop", "stop", "reset"], "{log:?}");
    assert!(
        log.iter()
            .all(|e| e.by.starts_with("http 127.0.0.1:") && e.result == "ok"),
        "each with the client's address: {log:?}"
    );
    assert_eq!(log[0].scan.as_deref(), Some(a.as_str()));
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_finding_the_rig_stopped_fails_says_how_to_reset_and_latches() {
    let (sim, config) = sim_and_config(25.0);
    let h = sim.handle();
    // Someone stopped the rig before the service started.
    let rig = Rig::open(Connector::new(sim.path(), 115_200), RigOptions::default())
        .await
        .expect("open");
    rig.stop().await.expect("stop");
    drop(rig);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let before = h.counts();
    let ts = TestServer::start_with(config, TOKEN).await;
    let s = &ts.server;
    let id = submit(s, r#"{"name": "a"}"#).await;
    let v = wait_for(s, &id, LONG, is_terminal).await;
    assert_eq!(state(&v), "failed", "{v}");
    let error = v["error"].as_str().unwrap_or("");
    assert!(
        error.contains("emergency stop") && error.contains("reset"),
        "{error}"
    );
    let rig = get(s, "/api/rig").await.json().expect("json");
    assert_eq!(rig["estop"], true, "the service latches its stop too");
    let after = h.counts();
    assert_eq!(
        (after.resets, after.homes, after.moves),
        (before.resets, before.homes, before.moves),
        "no RESET, no motion"
    );
    ts.stop().await;
}

/// Everything a client can download about scan `id` (and the service), as (path, body).
async fn every_artefact(s: &client::Server, id: &str, token: &str) -> Vec<(String, Vec<u8>)> {
    let mut paths: Vec<String> = [
        "/",
        "/api/scans",
        "/api/rig",
        "/api/calibration",
        "/api/calibration/history",
        "/api/openapi.json",
    ]
    .iter()
    .map(|p| p.to_string())
    .collect();
    for p in ["", "/report", "/images", "/session.tar"] {
        paths.push(format!("/api/scans/{id}{p}"));
    }
    let images = get_with(s, &format!("/api/scans/{id}/images"), token)
        .await
        .json()
        .expect("images");
    for im in images["images"].as_array().expect("list") {
        paths.push(im["url"].as_str().expect("url").to_string());
    }
    // Every frame the session lists.
    let tar = get_with(s, &format!("/api/scans/{id}/session.tar"), token).await;
    let frames = String::from_utf8_lossy(&tar.body)
        .matches("frames/0")
        .count();
    assert!(frames >= 18, "{frames}");
    for i in 0..18 {
        paths.push(format!("/api/scans/{id}/frames/{i}"));
    }
    let mut out = Vec::new();
    for path in paths {
        let r = get_with(s, &path, token).await;
        assert_eq!(r.status, 200, "{path}: {}", r.text());
        out.push((path, r.body));
    }
    // The event stream's opening.
    let mut events = client::stream(
        s,
        &Request {
            method: "GET",
            path: "/api/events",
            token: Some(token),
            ..Request::default()
        },
    )
    .await
    .expect("sse");
    assert_eq!(events.status, 200);
    let (_, data) = events.next_event().await.expect("event").expect("one");
    out.push(("/api/events".into(), data.into_bytes()));
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_artefact_of_a_scan_holds_the_token_and_reads_need_it_unless_public() {
    const SECRET: &str = "s3cret-token-that-must-never-leak-0123456789";
    let mut config = Config::from_toml_str(&small_config(25.0)).expect("config");
    config.server.token = Some(SECRET.into());
    config.server.public_read = Some(false);
    let ts = TestServer::start_with(config, SECRET).await;
    let s = &ts.server;
    // Reads need the token now; the stop, the rig's state and the page do not.
    for path in ["/api/scans", "/api/calibration", "/api/events"] {
        assert_eq!(get(s, path).await.status, 401, "{path}");
    }
    for path in ["/api/rig", "/api/health", "/api/openapi.json", "/"] {
        assert_eq!(get(s, path).await.status, 200, "{path}");
    }
    let r = post(
        s,
        "/api/scans",
        Some(r#"{"name": "secret-keeper"}"#),
        Some(SECRET),
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    let id = r.json().expect("json")["id"]
        .as_str()
        .expect("id")
        .to_string();
    let start = std::time::Instant::now();
    loop {
        let v: Value = get_with(s, &format!("/api/scans/{id}"), SECRET)
            .await
            .json()
            .expect("scan");
        if is_terminal(&v) {
            assert_eq!(state(&v), "done", "{v}");
            break;
        }
        assert!(start.elapsed() < Duration::from_secs(90), "{v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for p in ["", "/report", "/frames/0", "/session.tar", "/images"] {
        let path = format!("/api/scans/{id}{p}");
        assert_eq!(get(s, &path).await.status, 401, "{path} without the token");
    }
    // The page embeds no scan for a reader without the token.
    assert!(!get(s, "/").await.text().contains("secret-keeper"));
    // The dashboard's cookie counts for reads.
    let r = client::send(
        s,
        &Request {
            method: "GET",
            path: "/api/scans",
            headers: &[&format!("Cookie: btfrig_token={SECRET}")],
            ..Request::default()
        },
    )
    .await
    .expect("cookie read");
    assert_eq!(r.status, 200);

    let artefacts = every_artefact(s, &id, SECRET).await;
    assert!(artefacts.len() > 25, "{}", artefacts.len());
    for (path, body) in &artefacts {
        assert!(
            !String::from_utf8_lossy(body).contains(SECRET),
            "{path} holds the token"
        );
    }
    // Nor does anything the service wrote to disk.
    for file in files_under(&ts.state_dir()) {
        let bytes = std::fs::read(ts.state_dir().join(&file)).expect("read");
        assert!(
            !String::from_utf8_lossy(&bytes).contains(SECRET),
            "{file} holds the token"
        );
    }
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_requests_counts_are_bounded_naming_the_field() {
    let ts = TestServer::start(25.0).await;
    let s = &ts.server;
    for (body, field) in [
        // 2 heights x 40,001 angles: more positions than a session can hold.
        (
            r#"{"name": "n", "plan": {"start_deg": -80.0, "stop_deg": 80.0, "step_deg": 0.004}}"#,
            "plan.step_deg",
        ),
        (
            r#"{"name": "n", "fit": {"max_iterations": 1000000000000}}"#,
            "fit.max_iterations",
        ),
        (r#"{"name": "n", "fit": {"frames": [70000]}}"#, "fit.frames"),
    ] {
        let r = post(s, "/api/scans", Some(body), Some(TOKEN)).await;
        assert_eq!(r.status, 422, "{body}: {}", r.text());
        let v = r.json().expect("json");
        assert_eq!(v["field"], field, "{body}: {v}");
        // The message names the field once, in front: "fit.frames: ...".
        let error = v["error"].as_str().expect("error text");
        assert!(error.starts_with(&format!("{field}: ")), "{error}");
        assert_eq!(error.matches(field).count(), 1, "{error}");
    }
    assert!(get(s, "/api/scans")
        .await
        .json()
        .expect("json")
        .as_array()
        .expect("list")
        .is_empty());
    ts.stop().await;
}
