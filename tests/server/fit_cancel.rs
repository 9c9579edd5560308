//! Cancelling a scan while it is fitting stops the fit itself (not just the scan's state), and
//! the next scan's fit runs.

use std::time::{Duration, Instant};

use btfrig::config::Config;

use crate::common::*;

/// A scene large enough that its fit runs for many seconds even in release: 240x180 pixels,
/// 18 frames, and a fit told never to stop on its own (function tolerance 0).
fn larger_config() -> String {
    "[rig.sim]\nspeedup = 50.0\n\
     [plan]\nheights = [2, 3]\nstart_deg = -80.0\nstop_deg = 80.0\nstep_deg = 20.0\n\
     [camera]\nwidth = 240\nheight = 180\nfx = 487.5\nfy = 487.5\ncx = 119.5\ncy = 89.5\n"
        .to_string()
}

fn fit_iteration(v: &serde_json::Value) -> u64 {
    if state(v) == "fitting" && v["progress"]["stage"] == "fit" {
        v["progress"]["done"].as_u64().unwrap_or(0)
    } else {
        0
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cancelling_a_fitting_scan_stops_its_fit_within_two_seconds() {
    let config = Config::from_toml_str(&larger_config()).expect("test config");
    let ts = TestServer::start_with(config, TOKEN).await;
    let s = &ts.server;
    let long = submit(
        s,
        r#"{"name": "endless fit", "fit": {"estimate": "full", "function_tolerance": 0.0, "max_iterations": 10000, "images": false}}"#,
    )
    .await;
    // Past loading: the minimiser has reported an iteration.
    wait_for(s, &long, Duration::from_secs(120), |v| {
        fit_iteration(v) >= 1 || is_terminal(v)
    })
    .await;
    let asked = Instant::now();
    let r = post(s, &format!("/api/scans/{long}/cancel"), None, Some(TOKEN)).await;
    assert!(matches!(r.status, 200 | 202), "{}", r.text());
    let v = wait_for(s, &long, Duration::from_secs(10), is_terminal).await;
    let took = asked.elapsed();
    assert_eq!(state(&v), "cancelled", "{v}");
    assert!(took <= Duration::from_secs(2), "cancel took {took:?}");
    // The fit itself stopped: it wrote its report, marked cancelled, within the 2 s.
    let report = ts
        .state_dir()
        .join("scans")
        .join(&long)
        .join("fit/report.json");
    let written = loop {
        if let Ok(text) = std::fs::read_to_string(&report) {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) {
                break v;
            }
        }
        assert!(
            asked.elapsed() <= Duration::from_secs(2),
            "no report from the cancelled fit at {report:?} after {:?}",
            asked.elapsed()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(written["termination"], "Cancelled", "{written}");

    // The worker is free: the next scan is captured and its (default, bounded) fit runs.
    let next = submit(
        s,
        r#"{"name": "after", "fit": {"estimate": "reflectance", "images": false}}"#,
    )
    .await;
    let v = wait_for(s, &next, Duration::from_secs(300), is_terminal).await;
    assert_eq!(state(&v), "done", "{v}");
    ts.stop().await;
}
