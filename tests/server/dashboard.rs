//! The dashboard in headless Chromium (Debian package `chromium`): the page's JavaScript renders
//! the first page of the queue, the rig panel (idle, and during a capture), a finished scan's
//! figures (with its held-out comparisons), its speed-against-error curve and the calibration
//! loop's history (the entry in force, a rejected one with its reasons); screenshots at a desktop and a phone size are saved
//! as artefacts under target/tmp/.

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

/// The DOM after the page's first render (`--dump-dom` prints it at the load event; a virtual
/// time budget would never end, the event stream stays open). Retried in case a slow start
/// missed the render: until it holds `<body data-ready>` and `want`.
async fn dump_dom(bin: &Path, profile: &Path, url: &str, want: &str) -> String {
    let mut dom = String::new();
    for _ in 0..5 {
        let (bin, profile, url) = (bin.to_path_buf(), profile.to_path_buf(), url.to_string());
        dom = tokio::task::spawn_blocking(move || {
            run_chromium(&bin, &profile, &["--dump-dom".into()], &url)
        })
        .await
        .expect("chromium task");
        if dom.contains("data-ready=\"1\"") && dom.contains(want) {
            break;
        }
    }
    dom
}

/// The text of the element `<TAG id="ID" ...>TEXT</TAG>` in a dumped DOM.
fn text_of<'a>(dom: &'a str, id: &str) -> &'a str {
    let open = format!("id=\"{id}\"");
    let at = dom
        .find(&open)
        .unwrap_or_else(|| panic!("no #{id}:\n{dom}"));
    let rest = &dom[at..];
    let start = rest.find('>').expect("tag end") + 1;
    let end = rest[start..].find('<').expect("text end");
    &rest[start..start + end]
}

/// A screenshot of `url` at `(w, h)` saved as `target/tmp/server-dashboard-NAME.png` (the
/// window's size, checked in the PNG header).
async fn screenshot(bin: &Path, profile: &Path, url: &str, name: &str, (w, h): (u32, u32)) {
    let shot =
        PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("server-dashboard-{name}.png"));
    let _ = std::fs::remove_file(&shot);
    {
        let (bin, profile, url, shot) = (
            bin.to_path_buf(),
            profile.to_path_buf(),
            url.to_string(),
            shot.clone(),
        );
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
    let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    assert_eq!(
        (be(&png[16..20]), be(&png[20..24])),
        (w, h),
        "{}",
        shot.display()
    );
    println!("dashboard screenshot: {}", shot.display());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_renders_in_headless_chromium() {
    let Some(bin) = chromium("dashboard_renders_in_headless_chromium") else {
        return;
    };
    // The camera brackets (two exposures a position): the results list them.
    let text = format!("{}exposures_s = [1.0, 0.5]\n", small_config(25.0));
    let config = btfrig::config::Config::from_toml_str(&text).expect("config");
    let ts = TestServer::start_with(config, TOKEN).await;
    let s = ts.server.clone();
    // A scan whose fit holds no frame out: the calibration loop has no evidence for its
    // refined calibration and stores it as rejected; the next one's is put in force.
    let blind = submit(
        &s,
        r#"{"name": "no evidence", "fit": {"holdout": 0, "images": false}}"#,
    )
    .await;
    wait_for(&s, &blind, Duration::from_secs(40), is_terminal).await;
    assert_eq!(state(&scan(&s, &blind).await), "done");
    let done = submit(&s, r#"{"name": "glazed vase", "fit": {"holdout": 2}}"#).await;
    wait_for(&s, &done, Duration::from_secs(40), is_terminal).await;
    assert_eq!(state(&scan(&s, &done).await), "done");
    let history = get(&s, "/api/calibration/history")
        .await
        .json()
        .expect("json");
    let entries = history["history"].as_array().expect("history");
    assert_eq!(entries.len(), 2, "{history}");
    assert_eq!(
        (&entries[0]["status"], &entries[1]["status"]),
        (&"rejected".into(), &"accepted".into()),
        "{history}"
    );
    assert_eq!(history["in_force"], entries[1]["seq"], "{history}");
    // Its held-out comparisons are served by the images route; the report that names them
    // holds paths relative to the fit, never a URL with a token.
    let report = get(&s, &format!("/api/scans/{done}/report")).await.text();
    assert!(!report.contains(TOKEN), "a token in report.json");
    let held: Vec<String> = serde_json::from_str::<serde_json::Value>(&report).expect("report")
        ["holdout"]["frames"]
        .as_array()
        .expect("holdout.frames")
        .iter()
        .map(|f| {
            let image = f["image"].as_str().expect("image");
            image
                .strip_prefix("holdout/")
                .expect("in holdout/")
                .to_string()
        })
        .collect();
    assert_eq!(held.len(), 2, "{report}");
    for name in &held {
        let r = get(&s, &format!("/api/scans/{done}/images/{name}")).await;
        assert_eq!(r.status, 200, "{name}: {}", r.text());
    }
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
    let total = CANCELLED + 3;
    let url = format!("http://{}/", s.authority);
    let profile = ts.dir.path().join("chromium-profile");

    // The page renders its embedded first page, the rig and the latest finished scan's figures
    // before the load event and then marks <body data-ready>.
    let dom = dump_dom(&bin, &profile, &url, "<polyline").await;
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
    let session = text_of(&dom, "exposures");
    assert!(
        session.starts_with("Session: exposures: 1 s (reference), 0.5 s, fused in the fit;")
            && session.contains(" images"),
        "{session}"
    );
    // The held-out frames: measured | rendered | difference, each with its RMS, and the
    // held-out RMS over all of them.
    for name in &held {
        assert!(
            dom.contains(&format!("/api/scans/{done}/images/{name}")),
            "held-out {name}:\n{dom}"
        );
    }
    assert!(dom.contains("Held-out frames"), "{dom}");
    let summary = text_of(&dom, "holdout-summary");
    assert!(
        summary.starts_with("2 frames kept out of the fit: rms ") && !summary.contains("–"),
        "{summary}"
    );
    assert_eq!(dom.matches("<figcaption>frame ").count(), 2, "{dom}");
    // `--estimate auto` (the scan's default): its candidates, the chosen one marked.
    let chosen = text_of(&dom, "selection-summary");
    assert!(
        chosen.starts_with("chosen: shape, light_position, light_intensity, 1 specular bases,"),
        "{chosen}"
    );
    let table = &dom[dom
        .find("id=\"model-selection\"")
        .expect("#model-selection")..];
    let table = &table[..table.find("</table>").expect("table end")];
    assert!(table.matches("<tr").count() >= 7, "{table}");
    assert_eq!(table.matches("class=\"chosen\"").count(), 1, "{table}");
    // The calibration panel: the entry in force, and the rejected one with its reason.
    let summary = text_of(&dom, "calibration-summary");
    assert!(
        summary.starts_with("in force: #2 from scan “glazed vase”"),
        "{summary}"
    );
    let rejected = dom
        .find("data-seq=\"1\" class=\"cal-rejected\"")
        .map(|at| &dom[at..])
        .unwrap_or_else(|| panic!("no rejected entry:\n{dom}"));
    let item = &rejected[..rejected.find("</li></ul></li>").unwrap_or(rejected.len())];
    assert!(item.contains("#1 rejected"), "{item}");
    assert!(item.contains("no frame was held out of the fit"), "{item}");
    assert!(
        dom.contains("data-seq=\"2\" class=\"cal-accepted\"") && dom.contains("#2 in force"),
        "{dom}"
    );
    assert!(dom.contains("held-out rms "), "the evidence of #2: {dom}");
    // Its speed-against-error curve: the report's (seconds, rms) history as a line with a
    // point per iteration record, its axes labelled with their units.
    assert!(
        dom.contains("<polyline") && text_of(&dom, "curve").is_empty(),
        "curve drawn:\n{dom}"
    );
    let parsed = serde_json::from_str::<serde_json::Value>(&report).expect("report");
    let records = parsed["history"].as_array().expect("history").len();
    assert!(records >= 3, "a fit of several iterations: {report}");
    let curve = &dom[dom.find("<polyline").expect("polyline")..];
    let curve = &curve[..curve.find("</svg>").expect("the curve's svg ends")];
    let points = curve
        .split("points=\"")
        .nth(1)
        .and_then(|p| p.split('"').next())
        .expect("polyline points");
    assert_eq!(
        points.split_whitespace().count(),
        records,
        "one point per iteration record: {curve}"
    );
    assert!(
        points.split_whitespace().all(|xy| xy
            .split(',')
            .all(|c| c.parse::<f64>().is_ok_and(f64::is_finite))),
        "{points}"
    );
    assert_eq!(curve.matches("<circle").count(), records, "{curve}");
    assert!(
        dom.contains("wall time of the solve (s)") && dom.contains("RMS (8-bit units)"),
        "axis titles with units: {dom}"
    );
    assert!(
        dom.contains(&format!("in {} iterations over ", parsed["iterations"]))
            && dom.contains(": rms "),
        "{dom}"
    );

    // The page at a desktop and a phone width, and the whole page with the figures further
    // down in a tall window.
    for (name, size) in [
        ("1400x1000", (1400, 1000)),
        ("390x844", (390, 844)),
        ("full-1400x3200", (1400, 3200)),
    ] {
        screenshot(&bin, &profile, &url, name, size).await;
    }
    ts.stop().await;

    // During a capture (slowed to ~18 s) the rig panel says in words which lamp is lit or that
    // the arm moves, and names the scan; never "idle".
    let slow = TestServer::start(0.5).await;
    let s = slow.server.clone();
    let id = submit(&s, r#"{"name": "slow pot"}"#).await;
    wait_for(&s, &id, Duration::from_secs(30), |v| frames_done(v) >= 1).await;
    let url = format!("http://{}/", s.authority);
    let profile = slow.dir.path().join("chromium-profile");
    let dom = dump_dom(&bin, &profile, &url, "capturing scan").await;
    let after = scan(&s, &id).await;
    assert_eq!(
        state(&after),
        "capturing",
        "the capture ended before the page was read; slow it down: {after}"
    );
    let head = text_of(&dom, "rig-state");
    let lit =
        head.starts_with("Lamp ") && head.contains(" lit at ") && head.ends_with("; arm still");
    let moving = head.starts_with("Arm moving to ") && head.ends_with("; no lamp lit");
    let still = head.starts_with("Arm still at ") && head.ends_with("; no lamp lit");
    assert!(
        lit || moving || still,
        "rig panel during a capture: {head:?}"
    );
    assert_eq!(
        dom.contains("id=\"rig-state\" class=\"lit\""),
        lit,
        "highlighted exactly when lit:\n{dom}"
    );
    assert!(
        text_of(&dom, "rig-detail").contains("capturing scan “slow pot”"),
        "{dom}"
    );
    assert!(
        text_of(&dom, "live").starts_with("slow pot: capturing, "),
        "{dom}"
    );
    screenshot(&bin, &profile, &url, "capturing-1400x1000", (1400, 1000)).await;
    let r = post(&s, &format!("/api/scans/{id}/cancel"), None, Some(TOKEN)).await;
    assert!(r.status == 200 || r.status == 202, "{}", r.text());
    slow.stop().await;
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
