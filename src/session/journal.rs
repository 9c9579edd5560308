//! The session journal `log.jsonl`: one JSON object per line, append-only, every command, reply,
//! event and capture with a monotonic and a wall-clock timestamp, as the typed [`Record`]s of
//! `record` (journal version 2; `v1` reads the lines written before). `sync()` (fsync) is called
//! at least once per frame, so a power cut loses at most the exchanges of the frame in flight.

mod record;
mod v1;

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime};

pub use record::*;

/// File name of the journal inside a session directory.
pub const JOURNAL: &str = "log.jsonl";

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

    /// Appends one record (not yet fsynced).
    pub fn record(&mut self, record: Record) -> io::Result<()> {
        let entry = Entry {
            v: JOURNAL_VERSION,
            mono_ms: self.start.elapsed().as_secs_f64() * 1e3,
            wall: wall_now(),
            pid: std::process::id(),
            record,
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

/// One journal line as typed, or `None` for a torn, garbled or unknown line. Lines without `v`
/// are version 1 and are read as the records they meant; a line of a newer version than this
/// build knows is not read.
pub fn parse_line(line: &str) -> Option<Entry> {
    let value: serde_json::Value = serde_json::from_str(line).ok()?;
    match value.get("v").and_then(serde_json::Value::as_u64) {
        None => v1::upgrade(&value),
        Some(v) if v <= u64::from(JOURNAL_VERSION) => serde_json::from_value(value).ok(),
        Some(_) => None,
    }
}

/// Reads every complete entry of a journal; a torn, garbled or newer-version line is skipped and
/// counted.
pub fn read(dir: &Path) -> io::Result<(Vec<Entry>, usize)> {
    let text = std::fs::read_to_string(dir.join(JOURNAL))?;
    let mut entries = Vec::new();
    let mut bad = 0;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        match parse_line(line) {
            Some(entry) => entries.push(entry),
            None => bad += 1,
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
        let dir = tempfile::tempdir().unwrap();
        let dir = dir.path();
        let mut j = Journal::open(dir).unwrap();
        j.record(Record::Session(Lifecycle::Created { name: "t".into() }))
            .unwrap();
        j.record(Record::Command(RigCommand::Move { angle_deg: 35.0 }))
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
        let mut j = Journal::open(dir).unwrap();
        j.record(Record::Session(Lifecycle::Completed { frames: 2 }))
            .unwrap();
        drop(j);
        let (entries, bad) = read(dir).unwrap();
        assert_eq!(bad, 1);
        let kinds: Vec<&str> = entries.iter().map(|e| e.record.kind()).collect();
        assert_eq!(kinds, ["session", "command", "session"]);
        assert!(entries.iter().all(|e| e.v == JOURNAL_VERSION));
        assert_eq!(
            entries[2].record,
            Record::Session(Lifecycle::Completed { frames: 2 })
        );
    }

    #[test]
    fn records_round_trip_and_keep_the_documented_shape() {
        let reply = Record::Reply(RigReply {
            cmd: "MOVE".into(),
            ok: Some(OkValue {
                angle_mdeg: Some(35_000),
                ..OkValue::default()
            }),
            error: None,
            ms: 12.5,
        });
        let mut j = Journal::open(tempfile::tempdir().unwrap().path()).unwrap();
        j.record(reply.clone()).unwrap();
        let entry = Entry {
            v: 2,
            mono_ms: 1.0,
            wall: "w".into(),
            pid: 3,
            record: reply,
        };
        let text = serde_json::to_string(&entry).unwrap();
        assert_eq!(
            text,
            r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"reply","cmd":"MOVE","ok":{"angle_mdeg":35000},"ms":12.5}"#
        );
        assert_eq!(parse_line(&text), Some(entry));
        let command = r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"command","cmd":"LAMP","height":2,"on":true}"#;
        assert_eq!(
            parse_line(command).map(|e| e.record),
            Some(Record::Command(RigCommand::Lamp {
                height: 2,
                on: true
            }))
        );
        let event = r#"{"v":2,"mono_ms":1.0,"wall":"w","pid":3,"kind":"event","event":"reconnected","homed":true}"#;
        assert_eq!(
            parse_line(event).map(|e| e.record),
            Some(Record::Event(EventRecord::Reconnected { homed: true }))
        );
        // A newer journal version is not guessed at.
        assert_eq!(parse_line(&command.replace("\"v\":2", "\"v\":3")), None);
    }
}
