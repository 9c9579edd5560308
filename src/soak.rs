//! `btfrig soak`: the scan service under faults for a while, then an audit. A `btfrig serve`
//! child process runs on the simulated rig, scan after scan, while the rig's link drops and
//! flips bytes, the cable is unplugged at random motions, the camera fails at random triggers,
//! the daemon is killed with SIGKILL and restarted, and (on a small tmpfs, when root may mount
//! one) the disk is filled. Afterwards every scan must have ended `done` (its frames identical,
//! by checksum, to `btfrig synth` of the same scene: none lost, none duplicated) or `failed`
//! with its reason, and every scan submitted must still be in the queue.
//!
//! The report ([`SoakReport`], JSON) feeds `docs/reliability.md`.

use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;
use serde_json::Value;

use crate::config::Config;
use crate::server::client::{self, Request, Server};
use crate::session::Manifest;

/// Why a soak could not run (not what it found: that is in the report).
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    #[error("soak setup: {0}")]
    Setup(String),
    #[error("soak: the daemon: {0}")]
    Daemon(String),
}

/// How long and how hard.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    /// Minutes of faults; then a drain without daemon kills or disk fills.
    pub minutes: f64,
    /// Working directory (config, logs, the state directory).
    pub dir: PathBuf,
    /// Seed of the soak's own dice (kills, disk fills); each scan's simulator draws its own.
    pub seed: u64,
    /// The `btfrig` binary to run as the daemon.
    pub exe: PathBuf,
    /// Size of the tmpfs for the state directory, MB (when it can be mounted).
    pub tmpfs_mb: u64,
}

/// The fault rates in force (per event named).
#[derive(Debug, Clone, Serialize)]
pub struct Rates {
    /// Probability that a line the rig sends has one bit flipped.
    pub flip_per_line: f64,
    /// Probability that a byte the rig receives is lost.
    pub drop_per_byte: f64,
    /// Probability that a motion start unplugs the cable (for `unplug_ms`).
    pub unplug_per_motion: f64,
    pub unplug_ms: u64,
    /// Probability that a trigger's camera delivers no frame.
    pub camera_fail_per_trigger: f64,
    /// Mean seconds between SIGKILLs of the daemon.
    pub kill_every_s: f64,
    /// Mean seconds between disk fills (0: none).
    pub fill_disk_every_s: f64,
}

/// What the soak did and found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct SoakReport {
    pub minutes: f64,
    pub seed: u64,
    pub rates: Option<Rates>,
    /// Scans submitted.
    pub submitted: usize,
    /// Scans that ended done and whose frames all matched.
    pub done: usize,
    /// Scans that ended failed: (id, reason).
    pub failed: Vec<(String, String)>,
    /// Failed scans by the kind of reason (camera, disk, rig, interrupted, ...).
    pub failed_by_reason: BTreeMap<String, usize>,
    /// Scans that ended in another state (cancelled) or not at all: (id, state).
    pub unfinished: Vec<(String, String)>,
    /// Submitted scans the queue no longer lists.
    pub lost: Vec<String>,
    /// Frames compared with the reference, and the mismatches (scan, index, why).
    pub frames_checked: usize,
    pub frame_mismatches: Vec<(String, usize, String)>,
    /// Done scans whose session lacked a planned frame or had one twice.
    pub incomplete_sessions: Vec<String>,
    /// Faults injected by the soak itself.
    pub kills: usize,
    pub disk_fills: usize,
    /// Why the disk was not filled, if it was not.
    pub disk_fill_skipped: Option<String>,
    /// What the simulated rigs' journals recorded: disconnects, reconnects, resends are in the
    /// daemon logs; these are counted from the sessions' journals.
    pub link_disconnects: usize,
    pub link_reconnects: usize,
    pub position_retries: usize,
    /// HTTP answers 500..599 the soak saw, other than 507.
    pub http_5xx: usize,
    /// 507 answers (the disk is full, said so) while the soak filled the disk.
    pub http_507_disk_full: usize,
    /// Daemon exits the soak did not cause.
    pub daemon_crashes: usize,
    /// Times the daemon stopped or would not start because the disk was full, saying so.
    pub refused_full_disk: usize,
    /// Whether every check held.
    pub ok: bool,
}

const TOKEN: &str = "soak-token-0123456789abcdef";

fn rates(tmpfs: bool) -> Rates {
    Rates {
        flip_per_line: 0.004,
        drop_per_byte: 0.0003,
        unplug_per_motion: 0.01,
        unplug_ms: 300,
        camera_fail_per_trigger: 0.003,
        kill_every_s: 45.0,
        fill_disk_every_s: if tmpfs { 90.0 } else { 0.0 },
    }
}

/// The daemon's config: a small scene (10 positions), a fast simulator with the link faults
/// (its dice seeded afresh for every scan's simulator, so that scans do not repeat each other).
fn config_text(r: &Rates) -> String {
    format!(
        "[rig.sim]\nspeedup = 40.0\nfaults = [\"seed:auto\", \"flip-p:{}\", \"drop-p:{}\", \
         \"disconnect-p:{}:{}\", \"camera-fail-p:{}\"]\n\
         [plan]\nheights = [2, 3]\nstart_deg = -80.0\nstop_deg = 80.0\nstep_deg = 40.0\n\
         [camera]\nwidth = 96\nheight = 72\nfx = 195.0\nfy = 195.0\ncx = 47.5\ncy = 35.5\n",
        r.flip_per_line,
        r.drop_per_byte,
        r.unplug_per_motion,
        r.unplug_ms,
        r.camera_fail_per_trigger
    )
}

/// A running `btfrig serve`.
struct Daemon {
    child: Child,
    server: Server,
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_daemon(o: &SoakOptions, state: &Path, run: usize) -> Result<Daemon, SoakError> {
    let log = std::fs::File::create(o.dir.join(format!("serve-{run}.log")))
        .map_err(|e| SoakError::Setup(format!("daemon log: {e}")))?;
    let mut child = Command::new(&o.exe)
        .args(["serve", "--listen", "127.0.0.1:0", "--config"])
        .arg(o.dir.join("config.toml"))
        .arg("--state-dir")
        .arg(state)
        .env("BTFRIG_TOKEN", TOKEN)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .map_err(|e| SoakError::Daemon(format!("cannot start {}: {e}", o.exe.display())))?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| SoakError::Daemon("no stdout".into()))?;
    let mut line = String::new();
    let mut stdout = std::io::BufReader::new(stdout);
    stdout
        .read_line(&mut line)
        .map_err(|e| SoakError::Daemon(format!("reading its first line: {e}")))?;
    // Drain the rest of stdout so that the daemon never blocks writing to it.
    std::thread::spawn(move || {
        let _ = std::io::copy(&mut std::io::BufReader::new(stdout), &mut std::io::sink());
    });
    let url = line
        .trim()
        .strip_prefix("listening on ")
        .ok_or_else(|| SoakError::Daemon(format!("unexpected first line {line:?} (run {run})")))?
        .to_string();
    let server = Server::parse(&url).map_err(|e| SoakError::Daemon(e.to_string()))?;
    Ok(Daemon { child, server })
}

/// Writes zeros to `path` until the file system is full.
fn fill(path: &Path) {
    use std::io::Write;
    let Ok(mut f) = std::fs::File::create(path) else {
        return;
    };
    let chunk = vec![0u8; 1 << 20];
    while f.write_all(&chunk).is_ok() {}
    let _ = f.sync_all();
}

/// Mounts a tmpfs of `mb` MB on `dir`; the reason when it cannot.
fn mount_tmpfs(dir: &Path, mb: u64) -> Result<(), String> {
    let out = Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={mb}m"), "tmpfs"])
        .arg(dir)
        .output()
        .map_err(|e| format!("cannot run mount: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).trim().to_string())
    }
}

fn unmount(dir: &Path) {
    let _ = Command::new("umount").arg(dir).status();
}

async fn request(
    report: &mut SoakReport,
    server: &Server,
    method: &str,
    path: &str,
    body: Option<&str>,
) -> Option<(u16, Value)> {
    let r = client::send(
        server,
        &Request {
            method,
            path,
            token: Some(TOKEN),
            json: body.map(str::as_bytes),
            headers: &[],
        },
    )
    .await
    .ok()?;
    if r.status == 507 {
        // The disk is full and the server says so: expected while the soak fills it.
        report.http_507_disk_full += 1;
    } else if (500..600).contains(&r.status) {
        report.http_5xx += 1;
        tracing::warn!(status = r.status, path, body = %r.text(), "soak: server error");
    }
    Some((r.status, r.json().unwrap_or(Value::Null)))
}

/// The kind of a failure reason, for the table.
fn reason_kind(reason: &str) -> String {
    let r = reason.to_lowercase();
    let kind = if r.contains("camera") {
        "camera failed"
    } else if r.contains("no space") || r.contains("disk") || r.contains("full") {
        "disk full"
    } else if r.contains("interrupted") || r.contains("attempt") {
        "interrupted too often"
    } else if r.contains("rig") {
        "rig"
    } else {
        "other"
    };
    kind.to_string()
}

/// Compares a done scan's session with the reference; counts what its journal recorded.
fn audit_session(
    report: &mut SoakReport,
    id: &str,
    session: &Path,
    want: &BTreeMap<usize, String>,
) {
    let m = match Manifest::load(session) {
        Ok(m) => m,
        Err(e) => {
            report
                .frame_mismatches
                .push((id.into(), usize::MAX, format!("manifest: {e}")));
            return;
        }
    };
    let indices: Vec<usize> = m.frames.iter().map(|f| f.index).collect();
    let unique: BTreeSet<usize> = indices.iter().copied().collect();
    if !m.complete || unique.len() != indices.len() || unique.len() != want.len() {
        report.incomplete_sessions.push(id.into());
    }
    for f in &m.frames {
        report.frames_checked += 1;
        let bytes = std::fs::read(session.join(&f.file)).unwrap_or_default();
        let got = crate::session::store::sha256_hex(&bytes);
        match want.get(&f.index) {
            Some(w) if *w == got && f.sha256.as_deref() == Some(w.as_str()) => {}
            Some(_) => report.frame_mismatches.push((
                id.into(),
                f.index,
                "checksum differs from synth".into(),
            )),
            None => {
                report
                    .frame_mismatches
                    .push((id.into(), f.index, "not a planned position".into()))
            }
        }
    }
    if let Ok((entries, _)) = crate::session::journal::read(session) {
        use crate::session::journal::{EventRecord, Note, Record};
        for e in entries {
            match e.record {
                Record::Event(EventRecord::Disconnected { .. }) => report.link_disconnects += 1,
                Record::Event(EventRecord::Reconnected { .. }) => report.link_reconnects += 1,
                Record::Note(Note::PositionRetried { .. }) => report.position_retries += 1,
                _ => {}
            }
        }
    }
}

/// Runs the soak; the report says what held.
pub async fn run(o: &SoakOptions) -> Result<SoakReport, SoakError> {
    let setup = |what: &str| {
        let what = what.to_string();
        move |e: std::io::Error| SoakError::Setup(format!("{what}: {e}"))
    };
    std::fs::create_dir_all(&o.dir).map_err(setup("working directory"))?;
    let state = o.dir.join("state");
    std::fs::create_dir_all(&state).map_err(setup("state directory"))?;
    let tmpfs = match mount_tmpfs(&state, o.tmpfs_mb) {
        Ok(()) => true,
        Err(why) => {
            tracing::warn!(%why, "soak: no tmpfs for the state directory; no disk-full faults");
            false
        }
    };
    let r = rates(tmpfs);
    std::fs::write(o.dir.join("config.toml"), config_text(&r)).map_err(setup("config.toml"))?;
    let config = Config::load(o.dir.join("config.toml"))
        .map_err(|e| SoakError::Setup(format!("config: {e}")))?;
    // The frames every done scan must hold: what `btfrig synth` writes for the same scene.
    let reference_dir = o.dir.join("reference");
    let _ = std::fs::remove_dir_all(&reference_dir);
    crate::synth::write_session(
        &crate::synth::Scene::from_config(&config),
        &config,
        &reference_dir,
    )
    .map_err(|e| SoakError::Setup(format!("reference session: {e}")))?;
    let want: BTreeMap<usize, String> = Manifest::load(&reference_dir)
        .map_err(|e| SoakError::Setup(format!("reference manifest: {e}")))?
        .frames
        .iter()
        .filter_map(|f| Some((f.index, f.sha256.clone()?)))
        .collect();

    let mut report = SoakReport {
        minutes: o.minutes,
        seed: o.seed,
        disk_fill_skipped: (!tmpfs).then(|| "no tmpfs could be mounted (not root?)".into()),
        ..SoakReport::default()
    };
    let result = soak_loop(o, &state, &r, &want, &mut report).await;
    if tmpfs {
        unmount(&state);
    }
    result?;
    report.rates = Some(r);
    report.ok = report.lost.is_empty()
        && report.unfinished.is_empty()
        && report.frame_mismatches.is_empty()
        && report.incomplete_sessions.is_empty()
        && report.http_5xx == 0
        && report.daemon_crashes == 0
        && report.failed.iter().all(|(_, why)| !why.trim().is_empty());
    Ok(report)
}

async fn soak_loop(
    o: &SoakOptions,
    state: &Path,
    r: &Rates,
    want: &BTreeMap<usize, String>,
    report: &mut SoakReport,
) -> Result<(), SoakError> {
    // The crate's one seeded generator, as the simulator's fault dice.
    let mut dice = crate::rng::SplitMix64::new(o.seed);
    let started = Instant::now();
    let faults_until = started + Duration::from_secs_f64(o.minutes * 60.0);
    // After the faults: let every scan finish (each takes seconds; a resumed one a bit more).
    let drain_until = faults_until + Duration::from_secs(240);
    let mut run = 0;
    let mut daemon = start_daemon(o, state, run)?;
    let mut submitted: Vec<String> = Vec::new();
    let mut settled: BTreeSet<String> = BTreeSet::new();
    let ballast = state.join("ballast");
    let mut ballast_until: Option<Instant> = None;
    let tick = Duration::from_millis(500);
    let fit = r#"{"estimate": "reflectance", "max_iterations": 2, "images": false}"#;
    loop {
        let now = Instant::now();
        let faulting = now < faults_until;
        if !faulting && (submitted.len() == settled.len() || now > drain_until) {
            break;
        }
        tokio::time::sleep(tick).await;
        // The daemon died on its own?
        if let Ok(Some(status)) = daemon.child.try_wait() {
            let log = o.dir.join(format!("serve-{run}.log"));
            let text = std::fs::read_to_string(&log).unwrap_or_default();
            if crate::session::atomic::says_disk_full(&text) {
                // It refused to run on a full disk, saying so: free the disk and start again.
                report.refused_full_disk += 1;
                let _ = std::fs::remove_file(&ballast);
                ballast_until = None;
            } else {
                report.daemon_crashes += 1;
                tracing::error!(%status, run, "soak: the daemon exited by itself; restarting it");
            }
            run += 1;
            daemon = start_daemon(o, state, run)?;
        }
        // Faults the soak throws: SIGKILL, a full disk.
        let p_tick = |every: f64| {
            if every > 0.0 {
                tick.as_secs_f64() / every
            } else {
                0.0
            }
        };
        if faulting && dice.unit() < p_tick(r.kill_every_s) {
            report.kills += 1;
            tracing::info!(run, "soak: kill -9 the daemon");
            let _ = daemon.child.kill();
            let _ = daemon.child.wait();
            run += 1;
            daemon = start_daemon(o, state, run)?;
        }
        if faulting && ballast_until.is_none() && dice.unit() < p_tick(r.fill_disk_every_s) {
            // Fill what is left of the tmpfs; the scan on the rig then fails writing.
            fill(&ballast);
            report.disk_fills += 1;
            ballast_until = Some(now + Duration::from_secs(8));
            tracing::info!("soak: disk full");
        }
        if ballast_until.is_some_and(|t| now >= t) {
            let _ = std::fs::remove_file(&ballast);
            ballast_until = None;
        }
        // Keep two scans waiting while faulting.
        let pending = submitted.len() - settled.len();
        if faulting && pending < 2 {
            let body = format!(r#"{{"name": "soak-{}", "fit": {fit}}}"#, submitted.len());
            if let Some((201 | 202, v)) =
                request(report, &daemon.server, "POST", "/api/scans", Some(&body)).await
            {
                if let Some(id) = v["id"].as_str() {
                    submitted.push(id.to_string());
                    report.submitted += 1;
                }
            }
        }
        // Audit the scans that ended.
        for id in submitted
            .iter()
            .filter(|id| !settled.contains(*id))
            .cloned()
            .collect::<Vec<_>>()
        {
            let Some((200, scan)) = request(
                report,
                &daemon.server,
                "GET",
                &format!("/api/scans/{id}"),
                None,
            )
            .await
            else {
                continue;
            };
            let st = scan["state"].as_str().unwrap_or("").to_string();
            match st.as_str() {
                "done" => {
                    let scan_dir = state.join("scans").join(&id);
                    audit_session(report, &id, &scan_dir.join("session"), want);
                    report.done += 1;
                    // Room for the next scans on the small tmpfs (the queue keeps the scan).
                    let _ = std::fs::remove_dir_all(&scan_dir);
                }
                "failed" => {
                    let why = scan["error"].as_str().unwrap_or("").to_string();
                    *report
                        .failed_by_reason
                        .entry(reason_kind(&why))
                        .or_default() += 1;
                    report.failed.push((id.clone(), why));
                    let _ = std::fs::remove_dir_all(state.join("scans").join(&id));
                }
                "cancelled" => report.unfinished.push((id.clone(), st.clone())),
                _ => continue,
            }
            settled.insert(id);
        }
    }
    let _ = std::fs::remove_file(&ballast);
    // The queue lost nothing: every scan submitted is still listed.
    if let Some((200, list)) = request(report, &daemon.server, "GET", "/api/scans", None).await {
        let listed: BTreeSet<String> = list
            .as_array()
            .or_else(|| list["scans"].as_array())
            .map(|a| {
                a.iter()
                    .filter_map(|s| s["id"].as_str().map(String::from))
                    .collect()
            })
            .unwrap_or_default();
        report.lost = submitted
            .iter()
            .filter(|id| !listed.contains(*id))
            .cloned()
            .collect();
    } else {
        report.lost = submitted.clone();
    }
    for id in submitted.iter().filter(|id| !settled.contains(*id)) {
        report.unfinished.push((id.clone(), "not finished".into()));
    }
    // A clean stop.
    let pid = daemon.child.id().to_string();
    let _ = Command::new("kill").args(["-TERM", &pid]).status();
    let deadline = Instant::now() + Duration::from_secs(20);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = daemon.child.try_wait() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(())
}
