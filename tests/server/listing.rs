//! The queue as a lab lists it: `GET /api/scans` newest first, filtered and paged with the total
//! in `X-Total-Count`, a bad parameter answered 400 naming it; and `btfrig scan list --state S
//! --limit N --json` on the same server.

use std::collections::HashSet;

use serde_json::Value;

use crate::common::*;

/// `btfrig scan list ARGS --server URL` in a blocking task: (success, stdout, stderr).
async fn scan_list(url: &str, args: &[&str]) -> (bool, String, String) {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_btfrig"));
    cmd.args(["scan", "list"])
        .args(args)
        .args(["--server", url])
        .env_remove("BTFRIG_TOKEN")
        .env_remove("RUST_LOG");
    let out = tokio::task::spawn_blocking(move || cmd.output().expect("run btfrig scan list"))
        .await
        .expect("join");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn ids(list: &Value) -> Vec<String> {
    list.as_array()
        .expect("a list")
        .iter()
        .map(|s| s["id"].as_str().expect("id").to_string())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_queue_is_listed_newest_first_filtered_and_paged() {
    let ts = TestServer::start(25.0).await;
    let s = ts.server.clone();
    // Seven scans that wait (none reaches the rig), submitted in order; four of them cancelled.
    let mut submitted = Vec::new();
    for n in 0..7 {
        let name = if n % 2 == 0 {
            format!("Vase {n}")
        } else {
            format!("tile {n}")
        };
        let id = submit(
            &s,
            &format!(r#"{{"name": "{name}", "not_before": "2999-01-01T00:00:00Z"}}"#),
        )
        .await;
        submitted.push(id);
    }
    let cancelled: HashSet<&String> = [0, 2, 3, 5].iter().map(|&i| &submitted[i]).collect();
    for id in &cancelled {
        let r = post(&s, &format!("/api/scans/{id}/cancel"), None, Some(TOKEN)).await;
        assert_eq!(r.status, 200, "{}", r.text());
    }
    let newest_first: Vec<String> = submitted.iter().rev().cloned().collect();

    // Everything, newest first, with the total.
    let r = get(&s, "/api/scans").await;
    assert_eq!(r.status, 200);
    assert_eq!(ids(&r.json().expect("json")), newest_first);
    assert_eq!(r.header("x-total-count"), Some("7"));

    // A page: the total still counts every match.
    let r = get(&s, "/api/scans?limit=3&offset=2").await;
    assert_eq!(ids(&r.json().expect("json")), newest_first[2..5].to_vec());
    assert_eq!(r.header("x-total-count"), Some("7"));

    // By state, by name (ignoring case) and by day.
    let r = get(&s, "/api/scans?state=cancelled").await;
    let got = ids(&r.json().expect("json"));
    let want: Vec<String> = newest_first
        .iter()
        .filter(|id| cancelled.contains(id))
        .cloned()
        .collect();
    assert_eq!(got, want);
    assert_eq!(r.header("x-total-count"), Some("4"));
    let r = get(&s, "/api/scans?state=queued&name=VASE").await;
    let list = r.json().expect("json");
    assert_eq!(ids(&list), vec![submitted[6].clone(), submitted[4].clone()]);
    assert!(list
        .as_array()
        .expect("list")
        .iter()
        .all(|s| s["state"] == "queued"));
    // The days the scans were submitted on (one, unless the test ran across midnight UTC).
    let all = get(&s, "/api/scans").await.json().expect("json");
    let (first, last) = (day(&all, 6), day(&all, 0));
    let r = get(&s, &format!("/api/scans?from={first}&to={last}")).await;
    assert_eq!(r.header("x-total-count"), Some("7"), "all submitted then");
    let r = get(&s, "/api/scans?from=2999-01-02").await;
    assert_eq!(r.header("x-total-count"), Some("0"));
    assert_eq!(ids(&r.json().expect("json")), Vec::<String>::new());

    // A bad parameter is named, not ignored.
    for (query, field) in [
        ("state=finished", "state"),
        ("limit=0", "limit"),
        ("limit=many", "limit"),
        ("from=yesterday", "from"),
        ("colour=red", "colour"),
    ] {
        let r = get(&s, &format!("/api/scans?{query}")).await;
        assert_eq!(r.status, 400, "{query}: {}", r.text());
        assert_eq!(r.json().expect("json")["field"], field, "{query}");
    }

    // The CLI: the same filters, as JSON and as a table that says there is more.
    let url = format!("http://{}", s.authority);
    let (ok, out, err) = scan_list(&url, &["--state", "cancelled", "--limit", "2", "--json"]).await;
    assert!(ok, "{err}");
    let list: Value = serde_json::from_str(&out).expect("--json prints JSON");
    assert_eq!(ids(&list), want[..2].to_vec());
    let (ok, out, err) = scan_list(&url, &["--state", "cancelled", "--limit", "2"]).await;
    assert!(ok, "{err}");
    assert!(
        out.contains("1-2 of 4, newest first; --offset 2 for older ones"),
        "{out}"
    );
    assert_eq!(
        out.lines().filter(|l| l.contains(" cancelled ")).count(),
        2,
        "{out}"
    );
    let (ok, out, _) = scan_list(&url, &["--name", "no such scan"]).await;
    assert!(ok);
    assert_eq!(out, "no scan matches\n");
    let (ok, _, err) = scan_list(&url, &["--state", "finished"]).await;
    assert!(!ok, "a bad state is refused");
    assert!(
        err.contains("400") && err.contains("\"finished\" is not a state"),
        "{err}"
    );
    ts.stop().await;
}

/// The UTC day scan `i` of `list` was submitted on (`created`'s date).
fn day(list: &Value, i: usize) -> String {
    list[i]["created"].as_str().expect("created")[..10].to_string()
}
