//! The session journal `log.jsonl`: one JSON object per line, append-only, every command, reply,
//! event and capture with a monotonic and a wall-clock timestamp. `sync()` (fsync) is called at
//! least once per frame, so a power cut loses at most the exchanges of the frame in flight.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

use serde::{Deserialize, Serialize};

/// File name of the journal inside a session directory.
pub const JOURNAL: &str = "log.jsonl";

/// What a journal line records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Session lifecycle: created, resumed, interrupted, completed, failed.
    Session,
    /// A line sent to the rig.
    Command,
    /// A reply line from the rig.
    Reply,
    /// An asynchronous event line from the rig.
    Event,
    /// A frame committed to the session.
    Capture,
    /// A problem worth keeping (a retry, a reconnect, a retaken frame).
    Note,
}

/// One journal line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Milliseconds since this process opened the journal (monotonic).
    pub mono_ms: f64,
    /// Wall clock, RFC 3339 with milliseconds.
    pub wall: String,
    /// Process id of the writer, so that resumed runs can be told apart.
    pub pid: u32,
    pub kind: Kind,
    /// Kind-specific fields.
    #[serde(flatten)]
    pub data: serde_json::Map<String, serde_json::Value>,
}

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
    start: Instant,
}

impl Journal {
    /// Opens (creating if needed) `dir/log.jsonl` for appending. A torn last line left by a
    /// crash is terminated first, so that every later line parses.
    pub fn open(dir: &Path) -> io::Result<Journal> {
        let path = dir.join(JOURNAL);
        let mut file = OpenOptions::new()
            .create(true)
            .append(true)
            .read(true)
            .open(&path)?;
        let len = file.metadata()?.len();
        if len > 0 {
            use std::io::{Read, Seek, SeekFrom};
            let mut last = [0u8; 1];
            let mut reader = &file;
            reader.seek(SeekFrom::Start(len - 1))?;
            reader.read_exact(&mut last)?;
            if last[0] != b'\n' {
                file.write_all(b"\n")?;
            }
        }
        Ok(Journal {
            path,
            file,
            start: Instant::now(),
        })
    }

    /// Appends one entry (not yet fsynced).
    pub fn record(&mut self, kind: Kind, data: serde_json::Value) -> io::Result<()> {
        let data = match data {
            serde_json::Value::Object(map) => map,
            serde_json::Value::Null => serde_json::Map::new(),
            other => {
                let mut map = serde_json::Map::new();
                map.insert("value".into(), other);
                map
            }
        };
        let entry = Entry {
            mono_ms: self.start.elapsed().as_secs_f64() * 1e3,
            wall: wall_now(),
            pid: std::process::id(),
            kind,
            data,
        };
        let mut line = serde_json::to_vec(&entry).map_err(io::Error::other)?;
        line.push(b'\n');
        self.file.write_all(&line)
    }

    /// Fsyncs the journal.
    pub fn sync(&mut self) -> io::Result<()> {
        self.file.sync_data()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads every complete entry of a journal; a torn or garbled line is skipped and counted.
pub fn read(dir: &Path) -> io::Result<(Vec<Entry>, usize)> {
    let text = std::fs::read_to_string(dir.join(JOURNAL))?;
    let mut entries = Vec::new();
    let mut bad = 0;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match serde_json::from_str(line) {
            Ok(entry) => entries.push(entry),
            Err(_) => bad += 1,
        }
    }
    Ok((entries, bad))
}

/// The wall clock as RFC 3339 with milliseconds, UTC.
pub fn wall_now() -> String {
    humantime::format_rfc3339_millis(SystemTime::now()).to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn appends_across_reopen_and_survives_a_torn_line() {
        let dir = std::env::temp_dir().join(format!("btfrig-journal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut j = Journal::open(&dir).unwrap();
        j.record(Kind::Session, serde_json::json!({"what": "created"}))
            .unwrap();
        j.record(Kind::Command, serde_json::json!({"line": "1 HELLO 1 *XX"}))
            .unwrap();
        j.sync().unwrap();
        drop(j);
        // A crash mid-write leaves half a line.
        let mut f = OpenOptions::new()
            .append(true)
            .open(dir.join(JOURNAL))
            .unwrap();
        f.write_all(b"{\"mono_ms\": 3, \"wa").unwrap();
        drop(f);
        let mut j = Journal::open(&dir).unwrap();
        j.record(Kind::Session, serde_json::json!({"what": "resumed"}))
            .unwrap();
        drop(j);
        let (entries, bad) = read(&dir).unwrap();
        assert_eq!(bad, 1);
        let kinds: Vec<Kind> = entries.iter().map(|e| e.kind).collect();
        assert_eq!(kinds, [Kind::Session, Kind::Command, Kind::Session]);
        assert_eq!(entries[2].data["what"], "resumed");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
