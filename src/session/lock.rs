//! One capture per session directory: `capture.lock` in the session holds an exclusive `flock`
//! for as long as a capture writes there, and says who that is (pid, host, command, since). A
//! second capture or a `--resume` beside a running one is refused with the holder named.
//!
//! The kernel drops the lock when its holder dies, so a lock left by a killed process is simply
//! taken: the file still names the dead holder, which is reported ([`SessionLock::taken_over`])
//! and journalled. The file is emptied on a clean release and never deleted: deleting a lock
//! file races with a process that has opened it but not locked it yet.

use std::fs::{File, OpenOptions};
use std::io::{Read as _, Seek as _, SeekFrom, Write as _};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::flock::try_lock_exclusive;

/// The lock file inside a session directory.
pub const LOCK_FILE: &str = "capture.lock";

/// Who holds (or held) a session's lock: the content of `capture.lock`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LockHolder {
    pub pid: u32,
    #[serde(default)]
    pub host: String,
    /// The command line, for people (`btfrig capture --resume s`).
    #[serde(default)]
    pub command: String,
    /// When it took the lock (RFC 3339).
    #[serde(default)]
    pub since: String,
}

impl std::fmt::Display for LockHolder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pid {}", self.pid)?;
        if !self.host.is_empty() {
            write!(f, " on {}", self.host)?;
        }
        if !self.command.is_empty() {
            write!(f, " (`{}`)", self.command)?;
        }
        if !self.since.is_empty() {
            write!(f, " since {}", self.since)?;
        }
        Ok(())
    }
}

/// Why a session could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum SessionLockError {
    /// A capture is running on this session.
    #[error("{}: a capture is already writing this session: {}; wait for it to end or stop it (Ctrl-C in its terminal)", dir.display(), holder.as_ref().map_or_else(|| "another process".to_string(), LockHolder::to_string))]
    Busy {
        dir: PathBuf,
        holder: Option<LockHolder>,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// The held lock of one session directory; released when dropped.
#[derive(Debug)]
pub struct SessionLock {
    file: File,
    path: PathBuf,
    taken_over: Option<LockHolder>,
}

impl SessionLock {
    /// Locks `dir` (created if missing) for this process, or says who holds it.
    pub fn acquire(dir: &Path) -> Result<SessionLock, SessionLockError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| SessionLockError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        let locked = try_lock_exclusive(&file).map_err(io(&path))?;
        let recorded = read_holder(&mut file);
        if !locked {
            return Err(SessionLockError::Busy {
                dir: dir.to_path_buf(),
                holder: recorded,
            });
        }
        // We hold it: whoever the file still names died without releasing it.
        let taken_over = recorded;
        if let Some(h) = &taken_over {
            tracing::warn!(dir = %dir.display(), previous = %h, "took over a stale session lock (its holder is not running)");
        }
        let me = LockHolder {
            pid: std::process::id(),
            host: hostname(),
            command: std::env::args().collect::<Vec<_>>().join(" "),
            since: crate::session::journal::wall_now(),
        };
        let text = serde_json::to_string(&me).unwrap_or_default();
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)).map(|_| ()))
            .and_then(|()| file.write_all(format!("{text}\n").as_bytes()))
            .and_then(|()| file.sync_all())
            .map_err(io(&path))?;
        Ok(SessionLock {
            file,
            path,
            taken_over,
        })
    }

    /// The holder recorded by a process that died holding this lock, if any.
    pub fn taken_over(&self) -> Option<&LockHolder> {
        self.taken_over.as_ref()
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for SessionLock {
    fn drop(&mut self) {
        // Empty the record before the lock goes (closing the file releases it).
        let _ = self.file.set_len(0);
    }
}

fn read_holder(file: &mut File) -> Option<LockHolder> {
    let mut text = String::new();
    file.seek(SeekFrom::Start(0)).ok()?;
    file.read_to_string(&mut text).ok()?;
    serde_json::from_str(text.trim()).ok()
}

fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_is_refused_naming_the_holder_and_a_stale_one_is_taken_over() {
        let dir = tempfile::tempdir().expect("tempdir");
        let session = dir.path().join("s");
        let first = SessionLock::acquire(&session).expect("first");
        assert!(first.taken_over().is_none());
        let e = SessionLock::acquire(&session).expect_err("second");
        let text = e.to_string();
        assert!(
            text.contains(&format!("pid {}", std::process::id())),
            "{text}"
        );
        drop(first);
        // A clean release leaves an empty file: nothing to take over.
        let again = SessionLock::acquire(&session).expect("after release");
        assert!(again.taken_over().is_none());
        drop(again);
        // A record left by a dead process (kill -9 cannot empty the file).
        let dead = LockHolder {
            pid: 999_999,
            host: "lab".into(),
            command: "btfrig capture --out s".into(),
            since: "2026-01-01T00:00:00Z".into(),
        };
        std::fs::write(
            session.join(LOCK_FILE),
            serde_json::to_string(&dead).expect("json"),
        )
        .expect("write");
        let lock = SessionLock::acquire(&session).expect("stale lock is taken");
        assert_eq!(lock.taken_over(), Some(&dead));
    }
}
