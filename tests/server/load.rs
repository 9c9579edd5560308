//! A bounded load test on loopback: 200 concurrent clients polling a scan's status (5 polls
//! each) and 20 SSE clients following it, while the scan captures. No errors allowed; the
//! latencies are printed (`cargo test --test server load -- --nocapture`).

use std::time::{Duration, Instant};

use btfrig::server::client::{self, Request};
use serde_json::Value;

use crate::common::*;

const POLLERS: usize = 200;
const POLLS_EACH: usize = 5;
const SSE_CLIENTS: usize = 20;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_polls_and_sse_while_capturing() {
    let ts = TestServer::start(4.0).await; // 125 ms a frame: the scan outlasts the load
    let s = ts.server.clone();
    let id = submit(&s, r#"{"name": "load"}"#).await;
    wait_for(&s, &id, Duration::from_secs(40), |v| frames_done(v) >= 1).await;

    let mut sse = Vec::new();
    for _ in 0..SSE_CLIENTS {
        let s = s.clone();
        let path = format!("/api/scans/{id}/events");
        sse.push(tokio::spawn(async move {
            let mut st = client::stream(
                &s,
                &Request {
                    method: "GET",
                    path: &path,
                    ..Request::default()
                },
            )
            .await
            .expect("sse connect");
            assert_eq!(st.status, 200);
            let mut events = 0usize;
            while let Some((_, data)) = st.next_event().await.expect("sse read") {
                events += 1;
                let v: Value = serde_json::from_str(&data).expect("event json");
                if is_terminal(&v) {
                    return (events, state(&v).to_string());
                }
            }
            panic!("sse stream ended before the scan did");
        }));
    }

    let started = Instant::now();
    let mut pollers = Vec::new();
    for _ in 0..POLLERS {
        let s = s.clone();
        let path = format!("/api/scans/{id}");
        pollers.push(tokio::spawn(async move {
            let mut lat = Vec::with_capacity(POLLS_EACH);
            for _ in 0..POLLS_EACH {
                let t = Instant::now();
                let r = client::send(
                    &s,
                    &Request {
                        method: "GET",
                        path: &path,
                        ..Request::default()
                    },
                )
                .await
                .expect("poll");
                lat.push(t.elapsed());
                assert_eq!(r.status, 200, "{}", r.text());
                assert!(r.json().expect("json")["state"].is_string());
            }
            lat
        }));
    }
    let mut lat: Vec<Duration> = Vec::new();
    for p in pollers {
        lat.extend(p.await.expect("poller"));
    }
    let wall = started.elapsed();
    let during = scan(&s, &id).await;
    assert_eq!(
        state(&during),
        "capturing",
        "the load ran while the scan captured: {during}"
    );

    for h in sse {
        let (events, end) = tokio::time::timeout(Duration::from_secs(40), h)
            .await
            .expect("sse clients see the end")
            .expect("sse task");
        assert_eq!(end, "done");
        assert!(events >= 3, "{events} events");
    }
    lat.sort();
    let pct = |p: f64| lat[((lat.len() - 1) as f64 * p).round() as usize].as_secs_f64() * 1e3;
    println!(
        "load: {} status polls from {POLLERS} concurrent clients + {SSE_CLIENTS} SSE clients during a capture: \
         p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms, {:.0} requests/s, 0 errors",
        lat.len(),
        pct(0.5),
        pct(0.99),
        pct(1.0),
        lat.len() as f64 / wall.as_secs_f64()
    );
    ts.stop().await;
}
