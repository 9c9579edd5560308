//! The dashboard in headless Chromium (Debian package `chromium`): the page's JavaScript renders
//! the first page of the queue, the rig panel and a finished scan's figures; screenshots at a
//! desktop and a phone size are saved as artefacts under target/tmp/.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

fn chromium() -> Option<PathBuf> {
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

/// Run chromium headless with `args` and the URL; stdout, killed after 60 s.
fn run_chromium(bin: &Path, profile: &Path, args: &[String], url: &str) -> String {
    run_chromium_sized(bin, profile, args, url, (1400, 1000))
}

fn run_chromium_sized(
    bin: &Path,
    profile: &Path,
    args: &[String],
    url: &str,
    (w, h): (u32, u32),
) -> String {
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
            "--hide-scrollbars",
        ])
        .arg(format!("--window-size={w},{h}"))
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
    let Some(bin) = chromium() else {
        eprintln!("SKIPPED dashboard_renders_in_headless_chromium: no chromium on PATH (Debian: apt-get install -y chromium)");
        return;
    };
    let ts = TestServer::start(25.0).await;
    let s = ts.server.clone();
    let done = submit(&s, r#"{"name": "glazed vase"}"#).await;
    wait_for(&s, &done, Duration::from_secs(40), is_terminal).await;
    assert_eq!(state(&scan(&s, &done).await), "done");
    // More scans than a page: cancelled ones (the queue used to grow without limit), then one
    // waiting, whose name tries to inject markup.
    const CANCELLED: usize = 24;
    for n in 0..CANCELLED {
        let id = submit(
            &s,
            &format!(r#"{{"name": "abandoned {n}", "not_before": "2999-01-01T00:00:00Z"}}"#),
        )
        .await;
        let r = post(&s, &format!("/api/scans/{id}/cancel"), None, Some(TOKEN)).await;
        assert_eq!(r.status, 200, "{}", r.text());
    }
    let _later = submit(
        &s,
        r#"{"name": "tonight </script><i>x", "not_before": "2999-01-01T00:00:00Z"}"#,
    )
    .await;
    let total = CANCELLED + 2;
    let url = format!("http://{}/", s.authority);
    let profile = ts.dir.path().join("chromium-profile");

    // --dump-dom prints the DOM at the load event (a virtual time budget would never end: the
    // event stream stays open). The page renders its embedded first page, the rig and the
    // latest finished scan's figures before that event and then marks <body data-ready>;
    // retry in case a slow start missed it.
    let mut dom = String::new();
    for _ in 0..5 {
        let (bin, profile, url) = (bin.clone(), profile.clone(), url.clone());
        dom = tokio::task::spawn_blocking(move || {
            run_chromium(&bin, &profile, &["--dump-dom".into()], &url)
        })
        .await
        .expect("chromium task");
        if dom.contains("data-ready=\"1\"") && dom.contains("normals after") {
            break;
        }
    }
    assert!(
        dom.contains("data-ready=\"1\""),
        "page never finished its first render:\n{dom}"
    );
    // The first page: 20 rows, newest first, and how many there are in all.
    let rows = dom.matches("<tr data-id=").count();
    assert_eq!(rows, 20, "one page of rows:\n{dom}");
    assert!(dom.contains(&format!("1–20 of {total}")), "pager:\n{dom}");
    assert!(dom.contains("tonight"), "the newest scan is first:\n{dom}");
    assert!(
        !dom.contains("<i>x"),
        "a scan name cannot inject markup: {dom}"
    );
    assert!(
        !dom.contains("glazed vase</td>"),
        "the oldest scan is on a later page:\n{dom}"
    );
    // Cancelled scans say how they ended; none claims a result.
    assert!(dom.contains("state-cancelled"), "{dom}");
    assert!(dom.contains("cancelled before it started"), "{dom}");
    assert!(!dom.contains("done: rms"), "{dom}");
    // The rig panel says plainly that nothing is lit or moving.
    assert!(dom.contains("Idle: no lamp lit, arm still"), "{dom}");
    assert!(dom.contains("EMERGENCY STOP"));
    assert!(!dom.contains("loading…"), "{dom}");
    // The finished scan's figures: input frames beside reconstruction, diffuse, specular, and
    // the normal maps before and after.
    assert!(
        dom.contains("(glazed vase)"),
        "results of the finished scan:\n{dom}"
    );
    for part in [
        "reconstruction_",
        "diffuse_",
        "specular_",
        "normals_before.png",
        "normals_after.png",
    ] {
        assert!(
            dom.contains(&format!("/api/scans/{done}/images/{part}")),
            "{part}:\n{dom}"
        );
    }
    assert!(
        dom.contains(&format!("/api/scans/{done}/frames/")),
        "input frames and the last frame shown: {dom}"
    );

    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    for (w, h) in [(1400, 1000), (390, 844)] {
        let shot = dir.join(format!("server-dashboard-{w}x{h}.png"));
        let _ = std::fs::remove_file(&shot);
        {
            let (bin, profile, url, shot) =
                (bin.clone(), profile.clone(), url.clone(), shot.clone());
            tokio::task::spawn_blocking(move || {
                run_chromium_sized(
                    &bin,
                    &profile,
                    &[
                        "--timeout=4000".into(),
                        format!("--screenshot={}", shot.display()),
                    ],
                    &url,
                    (w, h),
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
        // The PNG's size is the window's: IHDR width and height.
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        assert_eq!(
            (be(&png[16..20]), be(&png[20..24])),
            (w, h),
            "{}",
            shot.display()
        );
        println!("dashboard screenshot: {}", shot.display());
    }
    ts.stop().await;
}
