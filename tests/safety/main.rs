//! Operator safety, end to end (issue 15): the emergency stop and the operator's reset, one owner
//! per serial port and per session, resume that changes nothing it should not, a lost link
//! anywhere, bounds on what a session may hold, and a full disk. The simulated firmware runs
//! behind a real pseudo-terminal, driven by the real serialport crate; the CLI is the real
//! binary.

mod bounds;
mod disk;
mod locks;
mod resume;
mod stop;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

use btfrig::config::Config;
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::{SimOptions, Simulator};
use btfrig::session::Manifest;
use btfrig::synth::{Scene, Size};

/// The tests drive rigs in real time on 2 shared cores: one at a time keeps their timing sane.
static SERIAL: Mutex<()> = Mutex::new(());

pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

pub fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("btfrig-safety-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// The embedded default at small size with a coarser plan (20-degree steps: 27 positions).
pub fn test_config() -> Config {
    let mut config = Config::embedded_default().expect("default config");
    Size::Small.apply(&mut config.camera);
    config.plan.step_deg = 20.0;
    config
}

/// The simulated firmware on its own pseudo-terminal (as `btfrig rig-sim` runs it), `speedup`
/// times faster than real time.
pub fn start_sim(speedup: f64, faults: Vec<Fault>) -> Simulator {
    let mut options = SimOptions::from_config(&test_config().rig.sim);
    options.speedup = speedup;
    options.faults = faults;
    Simulator::start(options).expect("simulator")
}

/// [`test_config`] on the rig at `port`.
pub fn config_on(port: &Path) -> Config {
    let mut config = test_config();
    config.rig.port = port.display().to_string();
    config
}

pub fn write_config(dir: &Path, config: &Config) -> PathBuf {
    let path = dir.join("config.toml");
    std::fs::write(&path, toml::to_string(config).expect("toml")).expect("config");
    path
}

pub fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

pub fn no_cancel() -> tokio::sync::watch::Receiver<bool> {
    let (tx, rx) = tokio::sync::watch::channel(false);
    std::mem::forget(tx);
    rx
}

fn command(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_btfrig"));
    c.args(args)
        .env("RUST_LOG", "warn")
        .env("RUST_BACKTRACE", "0")
        .env_remove("BTFRIG_TOKEN");
    c
}

/// `btfrig ARGS`, run to completion.
pub fn btfrig(args: &[&str]) -> Output {
    command(args).output().expect("run btfrig")
}

/// `btfrig ARGS` in the background, stderr captured.
pub fn spawn(args: &[&str]) -> Child {
    command(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn btfrig")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Frame index -> sha256 of a session on disk.
pub fn checksums(dir: &Path) -> BTreeMap<usize, String> {
    let m = Manifest::load(dir).expect("manifest");
    m.frames
        .iter()
        .map(|f| (f.index, f.sha256.clone().expect("sha256")))
        .collect()
}

/// What `btfrig synth` writes for `config`'s scene (a capture's frames depend only on the scene,
/// the lamp and the commanded angle).
pub fn synth_reference(config: &Config, dir: &Path) -> BTreeMap<usize, String> {
    btfrig::synth::write_session(&Scene::from_config(config), config, dir).expect("synth");
    checksums(dir)
}

pub fn frames_on_disk(session: &Path) -> usize {
    Manifest::load(session).map_or(0, |m| m.frames.len())
}

/// Polls `cond` every 20 ms, panicking with `what` after `timeout`.
pub fn wait_until(timeout: Duration, what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Every file under `dir` with its bytes, for "nothing changed" checks.
pub fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if let Ok(rel) = p.strip_prefix(root) {
                out.insert(
                    rel.display().to_string(),
                    std::fs::read(&p).expect("read file"),
                );
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(dir, dir, &mut out);
    out
}
