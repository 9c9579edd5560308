//! A scan whose end the scan database refuses to record for a while (a full disk, a lock held
//! by another process) still ends `done` once the database takes writes again, without a
//! restart: the worker retries the change instead of leaving the scan `fitting`.

use std::time::{Duration, Instant};

use crate::common::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_whose_end_cannot_be_recorded_at_first_ends_done_once_the_database_recovers() {
    let ts = TestServer::start(50.0).await;
    let s = &ts.server;
    let id = submit(
        s,
        r#"{"name": "outage", "fit": {"estimate": "reflectance", "images": false}}"#,
    )
    .await;
    let v = wait_for(s, &id, Duration::from_secs(120), |v| {
        state(v) == "fitting" || is_terminal(v)
    })
    .await;
    assert_eq!(state(&v), "fitting", "{v}");
    // Another process takes the database: every write of the server now fails after its
    // busy timeout (5 s).
    let db = rusqlite::Connection::open(ts.state_dir().join("queue.sqlite3")).expect("db");
    db.execute_batch("BEGIN EXCLUSIVE").expect("exclusive lock");
    let report = ts
        .state_dir()
        .join("scans")
        .join(&id)
        .join("fit/report.json");
    let deadline = Instant::now() + Duration::from_secs(120);
    while !report.is_file() {
        assert!(Instant::now() < deadline, "the fit wrote no report");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The fit has ended; its end cannot be recorded while the lock is held (one busy timeout
    // and a retry).
    tokio::time::sleep(Duration::from_secs(7)).await;
    assert_eq!(state(&scan(s, &id).await), "fitting");
    db.execute_batch("COMMIT").expect("release the lock");
    let v = wait_for(s, &id, Duration::from_secs(15), is_terminal).await;
    assert_eq!(state(&v), "done", "{v}");
    drop(db);
    ts.stop().await;
}
