//! The operator log: every emergency stop and every reset, who asked for it (a client address,
//! or the user and pid of a `btfrig rig` command), on which port, and what the rig answered.
//! One JSON object a line in `STATE_DIR/operator.jsonl`, appended and fsynced; the scan service
//! and `btfrig rig stop|reset` write to the same file when they share a state directory.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The log's file name in a state directory.
pub const OPLOG_FILE: &str = "operator.jsonl";

/// One operator action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorEntry {
    /// RFC 3339, UTC.
    pub time: String,
    /// `stop` or `reset`.
    pub action: String,
    /// Who: `http 10.0.0.7:51234`, `cli user alice pid 4242`.
    pub by: String,
    /// The rig port.
    pub port: String,
    /// `ok`, or what went wrong.
    pub result: String,
    /// The scan it concerned, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scan: Option<String>,
}

impl OperatorEntry {
    /// An entry stamped now.
    pub fn now(action: &str, by: String, port: &str, result: &Result<(), String>) -> Self {
        OperatorEntry {
            time: crate::session::journal::wall_now(),
            action: action.to_string(),
            by,
            port: port.to_string(),
            result: match result {
                Ok(()) => "ok".to_string(),
                Err(e) => e.clone(),
            },
            scan: None,
        }
    }
}

/// The operator log of `state_dir`.
pub fn path(state_dir: &Path) -> PathBuf {
    state_dir.join(OPLOG_FILE)
}

/// Appends `entry` (creating the directory and the file) and fsyncs it.
pub fn append(state_dir: &Path, entry: &OperatorEntry) -> std::io::Result<()> {
    std::fs::create_dir_all(state_dir)?;
    let mut line = serde_json::to_string(entry).map_err(std::io::Error::other)?;
    line.push('\n');
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path(state_dir))?;
    file.write_all(line.as_bytes())?;
    file.sync_data()
}

/// Every entry of `state_dir`'s log (a torn last line is skipped).
pub fn read(state_dir: &Path) -> std::io::Result<Vec<OperatorEntry>> {
    let text = match std::fs::read_to_string(path(state_dir)) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// Who runs this command: `cli user NAME pid N`.
pub fn cli_operator() -> String {
    let user = std::env::var("USER")
        .or_else(|_| std::env::var("LOGNAME"))
        .unwrap_or_else(|_| "?".into());
    format!("cli user {user} pid {}", std::process::id())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_append_and_read_back() {
        let dir = tempfile::tempdir().expect("tempdir");
        let a = OperatorEntry::now("stop", "http 127.0.0.1:5".into(), "sim", &Ok(()));
        let b = OperatorEntry::now(
            "reset",
            cli_operator(),
            "/dev/ttyUSB0",
            &Err("link lost".into()),
        );
        append(dir.path(), &a).expect("a");
        append(dir.path(), &b).expect("b");
        assert_eq!(read(dir.path()).expect("read"), [a, b]);
    }
}
