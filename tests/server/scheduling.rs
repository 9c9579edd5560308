//! The scheduling rules with the default pipeline behind a gate on its fit: a finished capture's
//! fit runs beside the next capture, and a scan cancelled during its fit stays cancelled.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use btfrig::config::{Config, RigConfig};
use btfrig::server::pipeline::{default_pipeline, CaptureJob, FitJob, Pipeline, PipelineError};
use btfrig::server::{serve, ServeOptions};
use futures_util::future::BoxFuture;
use serde_json::Value;

use crate::common::*;

/// The default pipeline, with each fit held until the test opens the gate.
struct Gated {
    inner: Arc<dyn Pipeline>,
    open: Mutex<bool>,
    changed: Condvar,
}

impl Gated {
    fn set(&self, open: bool) {
        *self.open.lock().expect("gate") = open;
        self.changed.notify_all();
    }
}

impl Pipeline for Gated {
    fn capture(&self, job: CaptureJob) -> BoxFuture<'_, Result<(), PipelineError>> {
        self.inner.capture(job)
    }
    fn fit(&self, job: FitJob) -> Result<Value, PipelineError> {
        let guard = self.open.lock().expect("gate");
        drop(self.changed.wait_while(guard, |open| !*open).expect("gate"));
        self.inner.fit(job)
    }
    fn check_fit_options(&self, options: &Value) -> Result<(), String> {
        self.inner.check_fit_options(options)
    }
    fn emergency_stop<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>> {
        self.inner.emergency_stop(rig)
    }
    fn reset<'a>(&'a self, rig: &'a RigConfig) -> BoxFuture<'a, Result<(), String>> {
        self.inner.reset(rig)
    }
    fn describe(&self) -> Value {
        self.inner.describe()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fit_runs_beside_the_next_capture_and_cancel_during_fit_sticks() {
    let gate = Arc::new(Gated {
        inner: default_pipeline(),
        open: Mutex::new(false),
        changed: Condvar::new(),
    });
    let dir = tempfile::tempdir().expect("tempdir");
    let listener = btfrig::server::bind(([127, 0, 0, 1], 0).into()).expect("bind");
    let s = btfrig::server::client::Server::parse(&format!(
        "http://{}",
        listener.local_addr().expect("addr")
    ))
    .expect("url");
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let options = ServeOptions {
        config: Config::from_toml_str(&small_config(10.0)).expect("config"),
        state_dir: dir.path().join("state"),
        token: TOKEN.into(),
        pipeline: gate.clone(),
    };
    let server = tokio::spawn(serve(listener, options, async move {
        let _ = rx.await;
    }));

    let a = submit(&s, r#"{"name": "a"}"#).await;
    let b = submit(&s, r#"{"name": "b"}"#).await;
    let c = submit(&s, r#"{"name": "c"}"#).await;
    let long = Duration::from_secs(40);
    // a's fit is held; b captures meanwhile.
    wait_for(&s, &b, long, |v| frames_done(v) >= 1).await;
    assert_eq!(state(&scan(&s, &a).await), "fitting");
    assert_eq!(state(&scan(&s, &b).await), "capturing");
    // Cancel a during its fit: it is cancelled at once and stays so when the fit returns.
    let r = post(&s, &format!("/api/scans/{a}/cancel"), None, Some(TOKEN)).await;
    assert_eq!(
        (r.status, state(&r.json().expect("json"))),
        (200, "cancelled")
    );
    gate.set(true);
    let vb = wait_for(&s, &b, long, is_terminal).await;
    let vc = wait_for(&s, &c, long, is_terminal).await;
    assert_eq!((state(&vb), state(&vc)), ("done", "done"), "{vb} {vc}");
    let va = scan(&s, &a).await;
    assert_eq!(state(&va), "cancelled", "{va}");
    assert_eq!(get(&s, &format!("/api/scans/{a}/report")).await.status, 409);
    let _ = tx.send(());
    server.await.expect("join").expect("server");
}
