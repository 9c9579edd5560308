//! The `btfrig` binary as a user runs it: its log on stderr (colour only on a terminal,
//! `NO_COLOR`, `--log-format json`), `btfrig doctor`, and the wording of messages people read
//! (replay's checksum and completeness lines, `calibration` on a directory without history),
//! and the calibration loop rejecting a fit the data cannot support.

mod calibration_loop;
mod doctor;
mod logging;
mod messages;

use std::path::Path;
use std::process::{Command, Output};

/// Run the binary with `args` (no inherited `RUST_LOG`, `NO_COLOR` or token).
pub fn btfrig(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_btfrig"));
    cmd.args(args)
        .env_remove("RUST_LOG")
        .env_remove("NO_COLOR")
        .env_remove("BTFRIG_TOKEN");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("run btfrig")
}

pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A small config whose `[server] state_dir` and `[rig] port` are given.
pub fn write_config(dir: &Path, body: &str) -> String {
    let path = dir.join("config.toml");
    std::fs::write(&path, body).expect("config");
    path.display().to_string()
}
