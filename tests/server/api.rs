//! The API on a real socket: flow, auth, bodies, traversal, cancel, emergency stop.

use std::time::Duration;

use btfrig::server::client::{self, Request};
use serde_json::Value;

use crate::common::*;

const LONG: Duration = Duration::from_secs(40);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submit_capture_fit_and_download() {
    let ts = TestServer::start(25.0).await;
    let s = &ts.server;
    let mut rig_events = client::stream(
        s,
        &Request {
            method: "GET",
            path: "/api/rig/events",
            ..Request::default()
        },
    )
    .await
    .expect("rig sse");
    assert_eq!(rig_events.status, 200);

    // Only a name is a valid scan: 201 with an id and a Location.
    let r = post(
        s,
        "/api/scans",
        Some(r#"{"name": "vase run"}"#),
        Some(TOKEN),
    )
    .await;
    assert_eq!(r.status, 201, "{}", r.text());
    let created = r.json().expect("json");
    let id = created["id"].as_str().expect("id").to_string();
    assert_eq!(
        r.header("location"),
        Some(format!("/api/scans/{id}").as_str())
    );
    assert!(
        matches!(state(&created), "queued" | "capturing"),
        "{created}"
    );

    // Follow it over SSE to its end; states only move forward.
    let path = format!("/api/scans/{id}/events");
    let mut events = client::stream(
        s,
        &Request {
            method: "GET",
            path: &path,
            ..Request::default()
        },
    )
    .await
    .expect("sse");
    assert_eq!(events.status, 200);
    assert!(events
        .headers
        .iter()
        .any(|(n, v)| n == "content-type" && v.starts_with("text/event-stream")));
    let order = ["queued", "capturing", "fitting", "done"];
    let mut rank = 0;
    let mut max_frames = 0;
    let last = tokio::time::timeout(LONG, async {
        loop {
            let (event, data) = events
                .next_event()
                .await
                .expect("event")
                .expect("stream ended early");
            assert_eq!(event, "scan");
            let v: Value = serde_json::from_str(&data).expect("event json");
            let r = order
                .iter()
                .position(|o| *o == state(&v))
                .unwrap_or_else(|| panic!("{v}"));
            assert!(r >= rank, "state went back: {v}");
            rank = r;
            max_frames = max_frames.max(frames_done(&v));
            if is_terminal(&v) {
                return v;
            }
        }
    })
    .await
    .expect("scan done in time");
    assert_eq!(state(&last), "done", "{last}");
    assert!(
        events.next_event().await.expect("end").is_none(),
        "stream ends after done"
    );
    assert_eq!(max_frames, 18, "progress counted every frame");

    // The rig's stream showed it idle, then capturing this scan frame by frame, then idle.
    let mut seen = Vec::new();
    let mut doing = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            let (event, data) = rig_events
                .next_event()
                .await
                .expect("rig event")
                .expect("rig stream open");
            assert_eq!(event, "rig");
            let v: Value = serde_json::from_str(&data).expect("rig json");
            seen.push((
                v["state"].as_str().unwrap_or("?").to_string(),
                v["frame"].as_u64(),
            ));
            doing.push((
                v["doing"].as_str().unwrap_or("?").to_string(),
                v["lamp_lit"].as_u64(),
                v["moving"].as_bool(),
            ));
            if seen.len() > 2 && v["state"] == "idle" {
                break;
            }
        }
    })
    .await
    .expect("rig events");
    assert_eq!(seen[0].0, "idle", "{seen:?}");
    assert!(
        seen.iter().any(|(st, f)| st == "capturing" && f.is_some()),
        "{seen:?}"
    );
    // What is lit and what moves, as the capture commanded it; idle at the end: nothing lit,
    // nothing moving.
    assert!(
        doing
            .iter()
            .any(|(d, lamp, moving)| d == "lit" && lamp.is_some() && *moving == Some(false)),
        "{doing:?}"
    );
    assert!(
        doing
            .iter()
            .any(|(d, lamp, moving)| d == "moving" && lamp.is_none() && *moving == Some(true)),
        "{doing:?}"
    );
    // The capture never moves the arm with a lamp lit, and a lamp is named only when lit.
    assert!(
        doing
            .iter()
            .all(|(d, lamp, moving)| (d == "lit") == lamp.is_some()
                && !(lamp.is_some() && *moving == Some(true))),
        "{doing:?}"
    );
    assert_eq!(
        doing.last(),
        Some(&("idle".to_string(), None, Some(false))),
        "{doing:?}"
    );

    let got = scan(s, &id).await;
    assert_eq!(state(&got), "done");
    assert_eq!(got["attempts"], 1);
    assert!(got["finished"].is_string() && got["started"].is_string());

    // Results: report.json, images, a frame, the session archive.
    let r = get(s, &format!("/api/scans/{id}/report")).await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/json"));
    let report = r.json().expect("report json");
    assert!(
        report.is_object() && report["solver"].is_string(),
        "{report}"
    );
    let on_disk = std::fs::read(
        ts.state_dir()
            .join("scans")
            .join(&id)
            .join("fit/report.json"),
    )
    .expect("report on disk");
    assert_eq!(r.body, on_disk);

    let images = get(s, &format!("/api/scans/{id}/images"))
        .await
        .json()
        .expect("json");
    let images = images["images"].as_array().expect("images");
    // The fit writes reconstructions, diffuse/specular, strips, weight maps, residuals.
    assert!(images.len() >= 5, "{images:?}");
    for im in images {
        let r = get(s, im["url"].as_str().expect("url")).await;
        assert_eq!(r.status, 200);
        assert!(r
            .header("content-type")
            .is_some_and(|t| t.starts_with("image/")));
        assert!(!r.body.is_empty());
    }

    let r = get(s, &format!("/api/scans/{id}/frames/0")).await;
    assert_eq!(r.status, 200);
    assert!(
        r.body.starts_with(b"\x89PNG")
            || r.body.starts_with(b"II*\0")
            || r.body.starts_with(b"MM\0*")
    );

    let r = get(s, &format!("/api/scans/{id}/session.tar")).await;
    assert_eq!(r.status, 200);
    assert_eq!(r.header("content-type"), Some("application/x-tar"));
    let names = tar_names(&r.body);
    let session_dir = ts.state_dir().join("scans").join(&id).join("session");
    let expected: Vec<String> = files_under(&session_dir)
        .iter()
        .map(|f| format!("{id}-session/{f}"))
        .collect();
    for f in &expected {
        assert!(names.contains(f), "{f} missing from the archive");
    }
    assert!(names.contains(&format!("{id}-session/session.json")));

    // Listing, rig, calibration, OpenAPI.
    let list = get(s, "/api/scans").await.json().expect("json");
    assert!(list
        .as_array()
        .expect("list")
        .iter()
        .any(|x| x["id"] == id.as_str()));
    let rig = get(s, "/api/rig").await.json().expect("json");
    assert_eq!(rig["state"], "idle");
    assert_eq!(rig["estop"], false);
    let cal = get(s, "/api/calibration").await.json().expect("json");
    assert_eq!(
        cal["calibration"]["q"].as_array().map(Vec::len),
        Some(4),
        "{cal}"
    );
    // The scan asked for no estimate: `auto` fits the rig calibration too, and the refined
    // calibration is the one in force for the next scan.
    assert!(
        report["estimate"]
            .as_array()
            .is_some_and(|e| e.iter().any(|g| g == "light_position")),
        "{report}"
    );
    let hist = get(s, "/api/calibration/history").await;
    assert_eq!(hist.status, 200);
    let hist = hist.json().expect("json");
    assert_eq!(hist["history"].as_array().map(Vec::len), Some(1), "{hist}");
    assert_eq!(hist["history"][0]["status"], "accepted", "{hist}");
    assert_eq!(hist["in_force"], hist["history"][0]["seq"], "{hist}");
    assert_eq!(cal["source"], "fit", "{cal}");
    assert_eq!(cal["scan"], id.as_str(), "{cal}");
    assert_eq!(cal["calibration"], report["calibration"], "{cal}");
    // It was judged on frames held out of the fit by default (every 8th of 18: 2).
    let h = &report["holdout"];
    assert_eq!(h["every"], 8, "{h}");
    assert_eq!(h["frames"].as_array().map(Vec::len), Some(2), "{h}");
    assert!(
        h["rms_refined"].as_f64() < h["rms_as_commanded"].as_f64(),
        "{h}"
    );
    // The generated OpenAPI document: every route, every answer validates (openapi.rs).
    crate::openapi::check_document(s, &id).await;
    let page = get(s, "/").await;
    assert_eq!(page.status, 200);
    assert!(page.text().contains("EMERGENCY STOP"));
    ts.stop().await;
}

/// Entry names of a ustar archive.
fn tar_names(bytes: &[u8]) -> Vec<String> {
    let mut names = Vec::new();
    let mut at = 0;
    while at + 512 <= bytes.len() {
        let h = &bytes[at..at + 512];
        if h.iter().all(|&b| b == 0) {
            break;
        }
        assert_eq!(&h[257..262], b"ustar", "ustar magic at {at}");
        let field = |r: std::ops::Range<usize>| {
            String::from_utf8_lossy(&h[r])
                .trim_end_matches('\0')
                .to_string()
        };
        let (name, prefix) = (field(0..100), field(345..500));
        names.push(if prefix.is_empty() {
            name
        } else {
            format!("{prefix}/{name}")
        });
        let size = u64::from_str_radix(field(124..135).trim(), 8).expect("size");
        at += 512 + (size as usize).div_ceil(512) * 512;
    }
    names
}

/// A daemon whose camera brackets (`exposures_s`): the scan's session lists the exposures, each
/// one is served, and the fit runs on the reference.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bracketed_scan_lists_its_exposures_and_serves_each() {
    let text = format!("{}exposures_s = [1.0, 0.25]\n", small_config(25.0));
    let config = btfrig::config::Config::from_toml_str(&text).expect("config");
    let ts = TestServer::start_with(config, TOKEN).await;
    let s = &ts.server;
    let id = submit(
        s,
        r#"{"name": "bracket", "fit": {"estimate": "reflectance", "holdout": 0, "images": false}}"#,
    )
    .await;
    wait_for(s, &id, LONG, is_terminal).await;
    assert_eq!(state(&scan(s, &id).await), "done", "{}", scan(s, &id).await);
    let session = get(s, &format!("/api/scans/{id}/session"))
        .await
        .json()
        .expect("json");
    assert_eq!(
        session["exposures_s"],
        serde_json::json!([1.0, 0.25]),
        "{session}"
    );
    assert_eq!(session["format_version"], 2, "{session}");
    let frames = session["frames"].as_u64().expect("frames");
    assert!(frames > 0 && session["complete"] == true, "{session}");
    assert_eq!(session["images"].as_u64(), Some(2 * frames), "{session}");
    // The reference and the short exposure are different images of one position.
    let reference = get(s, &format!("/api/scans/{id}/frames/0")).await;
    let short = get(s, &format!("/api/scans/{id}/frames/0?exposure=1")).await;
    assert_eq!((reference.status, short.status), (200, 200));
    assert!(short.body.starts_with(b"\x89PNG") && short.body != reference.body);
    let explicit = get(s, &format!("/api/scans/{id}/frames/0?exposure=0")).await;
    assert!(explicit.body == reference.body);
    let r = get(s, &format!("/api/scans/{id}/frames/0?exposure=2")).await;
    assert_eq!(r.status, 404, "{}", r.text());
    let r = get(s, &format!("/api/scans/{id}/frames/0?exposure=short")).await;
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(r.text().contains("exposure"), "{}", r.text());
    let report = get(s, &format!("/api/scans/{id}/report"))
        .await
        .json()
        .expect("report");
    assert!(
        report["rms"].as_f64().is_some_and(f64::is_finite),
        "{report}"
    );
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auth_missing_wrong_right() {
    let ts = TestServer::start(25.0).await;
    let s = &ts.server;
    let body = Some(r#"{"name": "a"}"#);
    for (token, status, msg) in [
        (None, 401, "missing"),
        (Some("wrong"), 401, "wrong"),
        (Some(""), 401, ""),
    ] {
        let r = post(s, "/api/scans", body, token).await;
        assert_eq!(r.status, status, "{token:?}: {}", r.text());
        assert_eq!(r.header("www-authenticate"), Some("Bearer"));
        assert!(r.text().contains(msg));
    }
    // Other mutating endpoints too (but the emergency stop, which needs no token), and a
    // token with a right prefix is still wrong.
    for path in ["/api/rig/reset", "/api/scans/0123456789abcdef/cancel"] {
        assert_eq!(post(s, path, None, None).await.status, 401, "{path}");
        assert_eq!(
            post(s, path, None, Some(&TOKEN[..10])).await.status,
            401,
            "{path}"
        );
    }
    assert!(get(s, "/api/scans")
        .await
        .json()
        .expect("json")
        .as_array()
        .expect("list")
        .is_empty());
    let r = post(s, "/api/scans", body, Some(TOKEN)).await;
    assert_eq!(r.status, 201, "{}", r.text());
    // The token never appears in what the server wrote to disk besides nothing at all: it was
    // given, not generated, so there is no token file.
    assert!(!ts.state_dir().join("token").exists());
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_and_oversized_bodies() {
    let ts = TestServer::start(25.0).await;
    let s = &ts.server;
    let cases: &[(&str, u16, Option<&str>)] = &[
        (r#"{"name": "#, 400, None),
        (r#"{"name": "a"} trailing"#, 400, None),
        (r#"{"name": "a", "colour": "red"}"#, 422, Some("colour")),
        (r#"{}"#, 422, Some("name")),
        (r#"{"name": 5}"#, 422, Some("name")),
        (r#"{"name": ""}"#, 422, Some("name")),
        (r#"{"name": "a\u0007"}"#, 422, Some("name")),
        (
            r#"{"name": "a", "plan": {"step": 5}}"#,
            422,
            Some("plan.step"),
        ),
        (
            r#"{"name": "a", "plan": {"heights": ["x"]}}"#,
            422,
            Some("plan.heights[0]"),
        ),
        (
            r#"{"name": "a", "plan": {"heights": [9]}}"#,
            422,
            Some("plan.heights"),
        ),
        (
            r#"{"name": "a", "plan": {"step_deg": 0.0}}"#,
            422,
            Some("plan.step_deg"),
        ),
        (
            r#"{"name": "a", "not_before": "tomorrow"}"#,
            422,
            Some("not_before"),
        ),
        (
            r#"{"name": "a", "fit": {"no_such_option_xyz": 1}}"#,
            422,
            Some("fit"),
        ),
        (r#"{"name": "a", "fit": 3}"#, 422, Some("fit")),
        (r#"[1, 2]"#, 422, Some("(body)")),
    ];
    for (body, status, field) in cases {
        let r = post(s, "/api/scans", Some(body), Some(TOKEN)).await;
        assert_eq!(r.status, *status, "{body}: {}", r.text());
        let v = r.json().expect("error json");
        assert!(v["error"].is_string(), "{v}");
        if let Some(field) = field {
            let got = v["field"].as_str().unwrap_or("");
            assert!(
                got.starts_with(field),
                "{body}: field {got:?}, want {field:?} ({v})"
            );
            assert!(
                v["error"].as_str().unwrap_or("").contains(got),
                "message names the field: {v}"
            );
        }
    }
    let long_name = format!(r#"{{"name": "{}"}}"#, "n".repeat(101));
    let r = post(s, "/api/scans", Some(&long_name), Some(TOKEN)).await;
    assert_eq!(
        (r.status, r.json().expect("json")["field"].as_str()),
        (422, Some("name"))
    );

    // Over the 16 KiB limit: 413, whatever its content.
    let big = format!(r#"{{"name": "{}"}}"#, "x".repeat(20 * 1024));
    let r = post(s, "/api/scans", Some(&big), Some(TOKEN)).await;
    assert_eq!(r.status, 413, "{}", r.text());
    assert!(r.text().contains("16384"), "{}", r.text());

    // Not JSON at all.
    let r = raw(s, &format!("POST /api/scans HTTP/1.1\r\nHost: x\r\nConnection: close\r\nAuthorization: Bearer {TOKEN}\r\nContent-Type: text/plain\r\nContent-Length: 12\r\n\r\n{{\"name\":\"a\"}}")).await;
    assert!(r.starts_with("HTTP/1.1 415"), "{r}");
    assert!(
        get(s, "/api/scans")
            .await
            .json()
            .expect("json")
            .as_array()
            .expect("list")
            .is_empty(),
        "no scan from bad bodies"
    );
    ts.stop().await;
}

/// Send raw bytes and read the raw answer.
async fn raw(s: &btfrig::server::client::Server, text: &str) -> String {
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};
    let mut c = tokio::net::TcpStream::connect(&s.authority)
        .await
        .expect("connect");
    c.write_all(text.as_bytes()).await.expect("write");
    let mut out = Vec::new();
    let _ = tokio::time::timeout(Duration::from_secs(10), c.read_to_end(&mut out)).await;
    String::from_utf8_lossy(&out).into_owned()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn path_traversal_is_refused() {
    let ts = TestServer::start(50.0).await;
    let s = &ts.server;
    let id = submit(s, r#"{"name": "t"}"#).await;
    wait_for(s, &id, LONG, is_terminal).await;
    let scan_dir = ts.state_dir().join("scans").join(&id);
    // A secret outside the scan's directories, and traps inside them.
    let secret = "SECRET-outside-the-scan-0xdeadbeef";
    std::fs::write(ts.state_dir().join("secret.png"), secret).expect("write");
    std::fs::write(ts.dir.path().join("secret.png"), secret).expect("write");
    std::os::unix::fs::symlink(
        ts.state_dir().join("secret.png"),
        scan_dir.join("fit/images/link.png"),
    )
    .expect("symlink");
    let manifest_path = scan_dir.join("session/session.json");
    let mut manifest: Value =
        serde_json::from_slice(&std::fs::read(&manifest_path).expect("read")).expect("json");
    manifest["frames"][1]["file"] = "../../../secret.png".into();
    manifest["frames"][2]["file"] = ts
        .state_dir()
        .join("secret.png")
        .display()
        .to_string()
        .into();
    std::fs::write(&manifest_path, serde_json::to_vec(&manifest).expect("ser")).expect("write");

    let attempts = [
        "/api/scans/../secret.png".to_string(),
        "/api/scans/..%2Fsecret.png".to_string(),
        "/api/scans/%2e%2e/report".to_string(),
        "/api/scans/..%2F..%2Fstate/report".to_string(),
        format!("/api/scans/{}/report", id.to_uppercase()),
        format!("/api/scans/{id}x/report"),
        format!("/api/scans/{id}/images/..%2F..%2F..%2Fsecret.png"),
        format!("/api/scans/{id}/images/..%2F..%2Fqueue.sqlite3"),
        format!("/api/scans/{id}/images/%2e%2e"),
        format!("/api/scans/{id}/images/.hidden.png"),
        format!("/api/scans/{id}/images/link.png"),
        format!("/api/scans/{id}/images/report.json"),
        format!("/api/scans/{id}/images/%2Fetc%2Fpasswd"),
        format!("/api/scans/{id}/frames/1"),
        format!("/api/scans/{id}/frames/2"),
        format!("/api/scans/{id}/frames/..%2F1"),
        format!("/api/scans/{id}/frames/-1"),
        format!("/api/scans/{id}/frames/99999"),
        "/api/../state/secret.png".to_string(),
        "/api/scans/0123456789abcdef/session.tar".to_string(),
        "/secret.png".to_string(),
        "/api/secret.png".to_string(),
    ];
    // Raw requests: an HTTP client library would normalise `..` and `%2e%2e` away before
    // sending, and the point is what the server does with them.
    for path in &attempts {
        let answer = raw(
            s,
            &format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"),
        )
        .await;
        let status = answer.split_whitespace().nth(1).unwrap_or("");
        assert!(matches!(status, "400" | "404"), "{path}: {answer}");
        assert!(!answer.contains(secret), "{path} leaked the secret");
        assert!(
            !answer.contains("SQLite format"),
            "{path} leaked the database"
        );
    }
    // The good frame and image still work; the archive skips the symlink-free tree as is.
    assert_eq!(
        get(s, &format!("/api/scans/{id}/frames/0")).await.status,
        200
    );
    let tar = get(s, &format!("/api/scans/{id}/session.tar")).await;
    assert_eq!(tar.status, 200);
    assert!(!String::from_utf8_lossy(&tar.body).contains(secret));
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancel_and_emergency_stop() {
    let ts = TestServer::start(5.0).await; // 100 ms a frame
    let s = &ts.server;
    let a = submit(s, r#"{"name": "a"}"#).await;
    let later = submit(
        s,
        r#"{"name": "later", "not_before": "2999-01-01T00:00:00Z"}"#,
    )
    .await;
    wait_for(s, &a, LONG, |v| frames_done(v) >= 2).await;
    // A queued scan is cancelled at once; the capturing one stops at its next frame.
    let r = post(
        s,
        &format!("/api/scans/{later}/cancel"),
        Some(""),
        Some(TOKEN),
    )
    .await;
    assert_eq!(
        (r.status, state(&r.json().expect("json"))),
        (200, "cancelled")
    );
    let r = post(s, &format!("/api/scans/{a}/cancel"), None, Some(TOKEN)).await;
    assert_eq!(r.status, 202, "{}", r.text());
    let v = wait_for(s, &a, LONG, is_terminal).await;
    assert_eq!(state(&v), "cancelled", "{v}");
    assert!(frames_done(&v) < 18, "stopped before the end: {v}");
    let r = post(s, &format!("/api/scans/{a}/cancel"), None, Some(TOKEN)).await;
    assert_eq!(r.status, 409);

    // Emergency stop: the capture fails with the reason, nothing starts until reset.
    let b = submit(s, r#"{"name": "b"}"#).await;
    wait_for(s, &b, LONG, |v| frames_done(v) >= 1).await;
    let r = post(s, "/api/rig/stop", None, Some(TOKEN)).await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json().expect("json")["stopped_scan"], b.as_str());
    let v = wait_for(s, &b, LONG, is_terminal).await;
    assert_eq!(state(&v), "failed");
    assert!(
        v["error"].as_str().unwrap_or("").contains("emergency stop"),
        "{v}"
    );
    let rig = get(s, "/api/rig").await.json().expect("json");
    assert_eq!(
        (rig["estop"].as_bool(), rig["state"].as_str()),
        (Some(true), Some("stopped"))
    );
    let c = submit(s, r#"{"name": "c"}"#).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert_eq!(
        state(&scan(s, &c).await),
        "queued",
        "no capture while the stop is latched"
    );
    let r = post(s, "/api/rig/reset", None, Some(TOKEN)).await;
    assert_eq!(r.status, 200);
    let v = wait_for(s, &c, LONG, |v| frames_done(v) >= 1 || is_terminal(v)).await;
    assert_ne!(state(&v), "queued");
    post(s, &format!("/api/scans/{c}/cancel"), None, Some(TOKEN)).await;
    wait_for(s, &c, LONG, is_terminal).await;
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_overrides_merge_onto_the_daemons_plan() {
    let ts = TestServer::start(50.0).await;
    let s = &ts.server;
    // The daemon's plan has heights [2, 3] and 20-degree steps (9 angles): 18 positions. Only the
    // step changes here: 40 degrees gives 5 angles on each of the daemon's two heights.
    let id = submit(s, r#"{"name": "coarse", "plan": {"step_deg": 40.0}}"#).await;
    let v = wait_for(s, &id, LONG, is_terminal).await;
    assert_eq!(state(&v), "done", "{v}");
    let manifest: Value = serde_json::from_slice(
        &std::fs::read(
            ts.state_dir()
                .join("scans")
                .join(&id)
                .join("session/session.json"),
        )
        .expect("manifest"),
    )
    .expect("json");
    let frames = manifest["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 10, "2 heights x 5 angles");
    assert!(frames
        .iter()
        .all(|f| matches!(f["height"].as_u64(), Some(2 | 3))));
    assert_eq!(
        v["request"]["plan"]["step_deg"], 40.0,
        "the request is kept as submitted"
    );
    ts.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scan_client_submit_watch_list_cancel() {
    let ts = TestServer::start(25.0).await;
    let url = format!("http://{}", ts.server.authority);
    let run = |args: Vec<String>, token: Option<&'static str>| {
        let url = url.clone();
        tokio::task::spawn_blocking(move || {
            let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_btfrig"));
            cmd.arg("scan")
                .args(&args)
                .args(["--server", &url])
                .env_remove("BTFRIG_TOKEN");
            if let Some(t) = token {
                cmd.env("BTFRIG_TOKEN", t);
            }
            cmd.output().expect("run btfrig scan")
        })
    };
    let out = run(
        vec![
            "submit".into(),
            "--name".into(),
            "from the cli".into(),
            "--watch".into(),
        ],
        Some(TOKEN),
    )
    .await
    .expect("join");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let id = stdout.lines().next().expect("id line").trim().to_string();
    assert!(btfrig::server::model::is_valid_id(&id), "{stdout}");
    assert!(
        stdout
            .lines()
            .any(|l| l.contains("capturing capture 18/18")),
        "{stdout}"
    );
    assert!(
        stdout.trim_end().ends_with("done fit 1/1") || stdout.contains(" done "),
        "{stdout}"
    );

    let out = run(vec!["list".into()], None).await.expect("join");
    let listing = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success());
    assert!(
        listing
            .lines()
            .any(|l| l.starts_with(&id) && l.contains("done") && l.contains("from the cli")),
        "{listing}"
    );

    let out = run(vec!["cancel".into(), id.clone()], Some(TOKEN))
        .await
        .expect("join");
    assert!(!out.status.success(), "cancelling a done scan fails");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("409"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = run(vec!["submit".into(), "--name".into(), "x".into()], None)
        .await
        .expect("join");
    assert!(!out.status.success(), "no token, no scan");
    assert!(String::from_utf8_lossy(&out.stderr).contains("401"));
    ts.stop().await;
}
