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

/// stderr on a real pseudo-terminal: everything the child writes there, until it exits.
fn stderr_on_a_terminal(no_color: Option<&str>) -> String {
    let mut pty = btfrig::rig::pty::open_pair().expect("pty");
    let slave = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(&pty.slave_path)
        .expect("open the pty slave");
    let dir = tempfile::tempdir().expect("tempdir");
    let config = crate::write_config(dir.path(), "");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_btfrig"));
    cmd.args(["plan", "--config", &config])
        .env("RUST_LOG", "debug")
        .env_remove("NO_COLOR")
        .stdout(Stdio::null())
        .stderr(slave);
    if let Some(v) = no_color {
        cmd.env("NO_COLOR", v);
    }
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
