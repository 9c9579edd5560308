//! The dashboard in headless Chromium (Debian package `chromium`): the page's JavaScript renders
//! the queue from the API, and a screenshot is saved as an artefact under target/tmp/.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

fn find_chromium() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH")?
                .to_str()?
                .split(':')
                .map(|d| Path::new(d).join(name))
                .find(|p| p.is_file())
        })
}

/// The browser, or `None` (the test `test` is skipped, saying so) when there is none. CI installs
/// chromium (.ci/run): there, a missing browser is a failure, not a skip.
fn chromium(test: &str) -> Option<PathBuf> {
    let found = find_chromium();
    if found.is_none() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but no chromium is on PATH: .ci/run must install Debian's chromium"
        );
        eprintln!("SKIPPED {test}: no chromium on PATH (Debian: apt-get install -y chromium)");
    }
    found
}

/// Run chromium headless with `args` and the URL; stdout, killed after 60 s.
fn run_chromium(bin: &Path, profile: &Path, args: &[String], url: &str) -> String {
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1280,900",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn chromium");
    let out = child.stdout.take().expect("stdout");
    let reader = std::thread::spawn(move || std::io::read_to_string(out).unwrap_or_default());
    let start = Instant::now();
    while child.try_wait().expect("wait").is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            panic!("chromium did not finish within 60 s");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    reader.join().unwrap_or_default()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_renders_in_headless_chromium() {
    let Some(bin) = chromium("dashboard_renders_in_headless_chromium") else {
        return;
    };
    let ts = TestServer::start(25.0).await;
    let s = ts.server.clone();
    let done = submit(&s, r#"{"name": "glazed vase"}"#).await;
    wait_for(&s, &done, Duration::from_secs(40), is_terminal).await;
    let _later = submit(
        &s,
        r#"{"name": "tonight </script><i>x", "not_before": "2999-01-01T00:00:00Z"}"#,
    )
    .await;
    let url = format!("http://{}/", s.authority);
    let profile = ts.dir.path().join("chromium-profile");

    // --dump-dom prints the DOM at the load event, which may come before the page's fetches
    // finish; the page marks <body data-ready> after its first render, so retry until it has.
    let mut dom = String::new();
    for _ in 0..5 {
        let (bin, profile, url) = (bin.clone(), profile.clone(), url.clone());
        dom = tokio::task::spawn_blocking(move || {
            run_chromium(&bin, &profile, &["--dump-dom".into()], &url)
        })
        .await
        .expect("chromium task");
        if dom.contains("data-ready=\"1\"") {
            break;
        }
    }
    assert!(
        dom.contains("data-ready=\"1\""),
        "page never finished its first render:\n{dom}"
    );
    // The script filled the queue from /api/scans and the rig line from /api/rig.
    assert!(
        dom.contains("glazed vase") && dom.contains("tonight"),
        "queue not rendered:\n{dom}"
    );
    assert!(dom.contains("state-done"), "{dom}");
    assert!(
        !dom.contains("<i>x"),
        "a scan name cannot inject markup: {dom}"
    );
    assert!(dom.contains("EMERGENCY STOP"));
    assert!(!dom.contains("loading…"), "{dom}");
    assert!(
        dom.contains(&format!("/api/scans/{done}/frames/")),
        "last frame shown: {dom}"
    );

    let shot = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("server-dashboard.png");
    let _ = std::fs::remove_file(&shot);
    {
        let shot = shot.clone();
        tokio::task::spawn_blocking(move || {
            run_chromium(
                &bin,
                &profile,
                &[
                    "--timeout=3000".into(),
                    format!("--screenshot={}", shot.display()),
                ],
                &url,
            )
        })
        .await
        .expect("chromium task");
    }
    let png = std::fs::read(&shot).expect("screenshot written");
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "screenshot {} bytes",
        png.len()
    );
    println!("dashboard screenshot: {}", shot.display());
    ts.stop().await;
}

/// The real dashboard page (as `GET /` serves it), run from a file with its base at the service,
/// `window.prompt` recording any call, and EMERGENCY STOP clicked once loaded. The stop's POST
/// is a simple request, so the browser sends it whatever the page's origin.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_emergency_stop_button_stops_the_rig_without_asking_anything() {
    let Some(bin) = chromium("the_emergency_stop_button_stops_the_rig_without_asking_anything")
    else {
        return;
    };
    let ts = TestServer::start(25.0).await;
    let s = ts.server.clone();
    let base = format!("http://{}/", s.authority);
    let page = get(&s, "/").await.text();
    let probe = "<script>window.prompt = () => { document.title = 'PROMPTED'; return null; };\
                 window.alert = () => {};\
                 addEventListener('load', () => document.getElementById('estop').click());</script>";
    let page = page.replacen("<head>", &format!("<head><base href=\"{base}\">{probe}"), 1);
    let file = ts.dir.path().join("dashboard.html");
    std::fs::write(&file, page).expect("page");
    let profile = ts.dir.path().join("chromium-profile");
    let url = format!("file://{}", file.display());
    let dom = tokio::task::spawn_blocking(move || {
        run_chromium(
            &bin,
            &profile,
            &["--virtual-time-budget=3000".into(), "--dump-dom".into()],
            &url,
        )
    })
    .await
    .expect("chromium task");
    assert!(dom.contains("EMERGENCY STOP"), "{dom}");
    assert!(
        !dom.contains("<title>PROMPTED</title>"),
        "the button asked for something: {dom}"
    );
    let start = Instant::now();
    loop {
        let rig = get(&s, "/api/rig").await.json().expect("json");
        if rig["estop"] == true {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the click did not stop the rig: {rig}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let log = btfrig::rig::oplog::read(&ts.state_dir()).expect("operator log");
    assert_eq!(log.len(), 1, "{log:?}");
    assert_eq!(log[0].action, "stop");
    ts.stop().await;
}
