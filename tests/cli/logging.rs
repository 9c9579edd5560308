//! The log on stderr: ANSI colour only on a terminal and never with `NO_COLOR`; JSON lines with
//! the fields as values under `--log-format json`.

use std::io::Read as _;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::{btfrig, text};

const ESC: &str = "\x1b[";

#[test]
fn no_colour_when_stderr_is_a_pipe() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = crate::write_config(dir.path(), "");
    let out = btfrig(&["plan", "--config", &config], &[("RUST_LOG", "debug")]);
    assert!(out.status.success());
    let err = text(&out.stderr);
    assert!(err.contains("config loaded"), "{err}");
    assert!(!err.contains(ESC), "ANSI codes in a pipe: {err:?}");
}

/// stderr of `btfrig plan` on a real pseudo-terminal.
fn stderr_on_a_terminal(no_color: Option<&str>) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = crate::write_config(dir.path(), "");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_btfrig"));
    cmd.args(["plan", "--config", &config])
        .env("RUST_LOG", "debug")
        .env_remove("NO_COLOR");
    if let Some(v) = no_color {
        cmd.env("NO_COLOR", v);
    }
    run_on_a_terminal(cmd)
}

/// Everything `cmd` writes to its stderr, a real pseudo-terminal, until it exits.
fn run_on_a_terminal(mut cmd: Command) -> String {
    let mut pty = btfrig::rig::pty::open_pair().expect("pty");
    let slave = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(&pty.slave_path)
        .expect("open the pty slave");
    cmd.stdout(Stdio::null()).stderr(slave);
    let mut child = cmd.spawn().expect("spawn");
    serialport::SerialPort::set_timeout(&mut pty.master, Duration::from_millis(100))
        .expect("timeout");
    let mut seen = Vec::new();
    let start = Instant::now();
    loop {
        let mut buf = [0u8; 4096];
        match pty.master.read(&mut buf) {
            Ok(n) => seen.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("reading the pty: {e}"),
        }
        if child.try_wait().expect("wait").is_some() && start.elapsed() > Duration::from_secs(1) {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "btfrig did not exit"
        );
    }
    text(&seen)
}

#[test]
fn colour_on_a_terminal_unless_no_color() {
    let coloured = stderr_on_a_terminal(None);
    assert!(coloured.contains("DEBUG"), "{coloured:?}");
    assert!(
        coloured.contains(ESC),
        "no colour on a terminal: {coloured:?}"
    );
    let plain = stderr_on_a_terminal(Some("1"));
    assert!(plain.contains("DEBUG"), "{plain:?}");
    assert!(!plain.contains(ESC), "NO_COLOR=1 still coloured: {plain:?}");
}

/// A capture on a terminal: a spinner with what happens while the rig opens and homes (the
/// amount of work is not known yet), then a bar counting frames (cleared at the end); never a
/// "0/0" bar.
#[test]
fn capture_progress_never_shows_an_empty_count() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = crate::write_config(
        dir.path(),
        "[rig.sim]\nspeedup = 25.0\n\
         [plan]\nheights = [2]\nstart_deg = -40.0\nstop_deg = 40.0\nstep_deg = 20.0\n\
         [camera]\nwidth = 96\nheight = 72\nfx = 195.0\nfy = 195.0\ncx = 47.5\ncy = 35.5\n",
    );
    let out = dir.path().join("session");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_btfrig"));
    cmd.args(["capture", "--config", &config, "--out"])
        .arg(&out)
        .env("NO_COLOR", "1")
        .env_remove("RUST_LOG");
    let seen = run_on_a_terminal(cmd);
    assert!(out.join("session.json").is_file(), "capture failed: {seen}");
    assert!(seen.contains("opening the rig on sim"), "{seen:?}");
    assert!(
        seen.contains("] 1/5 "),
        "the bar counts the frames: {seen:?}"
    );
    assert!(!seen.contains("0/0"), "an empty count was shown: {seen:?}");
}

#[test]
fn json_lines_with_fields_as_values() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = crate::write_config(dir.path(), "");
    let out = btfrig(
        &["--log-format", "json", "plan", "--config", &config],
        &[("RUST_LOG", "debug")],
    );
    assert!(out.status.success(), "{}", text(&out.stderr));
    let err = text(&out.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert!(!lines.is_empty(), "no log lines");
    let mut found = false;
    for line in lines {
        let v: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("{line:?}: {e}"));
        assert!(v["timestamp"].is_string() && v["level"].is_string(), "{v}");
        if v["message"] == "config loaded" {
            // A path is a field of its own, a plain string, not Debug text.
            assert_eq!(v["config"], config.as_str(), "{v}");
            found = true;
        }
    }
    assert!(found, "{err}");
}
