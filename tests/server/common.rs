//! A server on 127.0.0.1:0 in this process, a small fast config, and request helpers.

use std::path::Path;
use std::time::{Duration, Instant};

use btfrig::config::Config;
use btfrig::server::client::{self, Request, Response, Server};
use btfrig::server::{serve, ServeOptions, ServerError};
use serde_json::Value;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

pub const TOKEN: &str = "test-token-0123456789";

/// A small scene (96x72 pixels, 18 positions) whose simulated capture takes
/// `18 * 0.5 s / speedup` (SynthPipeline paces frames by the sim's settle + warm-up).
pub fn small_config(speedup: f64) -> String {
    format!(
        "[rig.sim]\nspeedup = {speedup:?}\n\
         [plan]\nheights = [2, 3]\nstart_deg = -80.0\nstop_deg = 80.0\nstep_deg = 20.0\n\
         [camera]\nwidth = 96\nheight = 72\nfx = 195.0\nfy = 195.0\ncx = 47.5\ncy = 35.5\n"
    )
}

pub struct TestServer {
    pub server: Server,
    pub dir: tempfile::TempDir,
    shutdown: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<Result<(), ServerError>>>,
}

impl TestServer {
    pub async fn start(speedup: f64) -> TestServer {
        let config = Config::from_toml_str(&small_config(speedup)).expect("test config");
        Self::start_with(config, TOKEN).await
    }

    /// A server with `config` and the API token `token`.
    pub async fn start_with(config: Config, token: &str) -> TestServer {
        let dir = tempfile::tempdir().expect("tempdir");
        let listener = btfrig::server::bind(([127, 0, 0, 1], 0).into()).expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (tx, rx) = oneshot::channel::<()>();
        let options = ServeOptions {
            config,
            state_dir: dir.path().join("state"),
            token: token.into(),
            pipeline: btfrig::server::pipeline::default_pipeline(),
        };
        let handle = tokio::spawn(serve(listener, options, async move {
            let _ = rx.await;
        }));
        TestServer {
            server: Server::parse(&format!("http://{addr}")).expect("url"),
            dir,
            shutdown: Some(tx),
            handle: Some(handle),
        }
    }

    pub fn state_dir(&self) -> std::path::PathBuf {
        self.dir.path().join("state")
    }

    pub async fn stop(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(h) = self.handle.take() {
            let r = tokio::time::timeout(Duration::from_secs(20), h)
                .await
                .expect("server stops within 20 s")
                .expect("server task");
            r.expect("server ran cleanly");
        }
    }
}

pub async fn get(server: &Server, path: &str) -> Response {
    client::send(
        server,
        &Request {
            method: "GET",
            path,
            ..Request::default()
        },
    )
    .await
    .unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

/// GET with a bearer token.
pub async fn get_with(server: &Server, path: &str, token: &str) -> Response {
    client::send(
        server,
        &Request {
            method: "GET",
            path,
            token: Some(token),
            ..Request::default()
        },
    )
    .await
    .unwrap_or_else(|e| panic!("GET {path}: {e}"))
}

pub async fn post(
    server: &Server,
    path: &str,
    body: Option<&str>,
    token: Option<&str>,
) -> Response {
    client::send(
        server,
        &Request {
            method: "POST",
            path,
            token,
            json: body.map(str::as_bytes),
            headers: &[],
        },
    )
    .await
    .unwrap_or_else(|e| panic!("POST {path}: {e}"))
}

/// Submit `body` with the right token; the new scan's id.
pub async fn submit(server: &Server, body: &str) -> String {
    let r = post(server, "/api/scans", Some(body), Some(TOKEN)).await;
    assert!(
        r.status == 201 || r.status == 202,
        "{} {}",
        r.status,
        r.text()
    );
    let v = r.json().expect("json");
    v["id"].as_str().expect("id").to_string()
}

pub async fn scan(server: &Server, id: &str) -> Value {
    let r = get(server, &format!("/api/scans/{id}")).await;
    assert_eq!(r.status, 200, "{}", r.text());
    r.json().expect("json")
}

/// Poll until `pred` holds for the scan (10 ms period), panicking after `timeout`.
pub async fn wait_for(
    server: &Server,
    id: &str,
    timeout: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let start = Instant::now();
    loop {
        let s = scan(server, id).await;
        if pred(&s) {
            return s;
        }
        assert!(
            start.elapsed() < timeout,
            "scan {id} did not reach the condition in {timeout:?}: {s}"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

pub fn state(s: &Value) -> &str {
    s["state"].as_str().unwrap_or("?")
}

pub fn is_terminal(s: &Value) -> bool {
    matches!(state(s), "done" | "failed" | "cancelled")
}

pub fn frames_done(s: &Value) -> u64 {
    if s["progress"]["stage"] == "capture" {
        s["progress"]["done"].as_u64().unwrap_or(0)
    } else {
        0
    }
}

/// Every file under `dir` (relative paths), for "nothing lost" checks.
pub fn files_under(dir: &Path) -> Vec<String> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if let Ok(rel) = p.strip_prefix(root) {
                out.push(rel.display().to_string());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}
