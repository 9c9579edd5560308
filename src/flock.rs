//! `flock(2)` and who holds one: the primitive behind "one owner per serial port"
//! ([`crate::rig::lock`]) and "one capture per session" ([`crate::session::lock`]).
//!
//! Why `flock` and not `TIOCEXCL` alone: `TIOCEXCL` does not stop root (it is waived for
//! `CAP_SYS_ADMIN`), and a process killed with `kill -9` leaves it set on a pseudo-terminal whose
//! other end stays open. An `flock` binds every process, root included, and the kernel drops it
//! when the last descriptor of its holder closes, so a crash never leaves a stale lock behind.

use std::io;
use std::os::fd::AsRawFd;
use std::os::unix::fs::MetadataExt as _;
use std::path::Path;

/// Tries to take an exclusive lock on the open file `fd` without waiting. `Ok(false)`: someone
/// else (another process, or another open of the same file in this one) holds a lock on it. A
/// shared lock already held through `fd` is converted.
pub fn try_lock_exclusive(fd: &impl AsRawFd) -> io::Result<bool> {
    // SAFETY: flock(2) only reads the descriptor number; a closed or foreign descriptor yields
    // EBADF, never memory unsafety.
    let rc = unsafe { libc::flock(fd.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc == 0 {
        return Ok(true);
    }
    let e = io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
        Ok(false)
    } else {
        Err(e)
    }
}

/// A process holding an `flock` on a file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Holder {
    /// Its pid (as this process's pid namespace sees it).
    pub pid: u32,
    /// Its command name (`/proc/PID/comm`), when readable.
    pub name: Option<String>,
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pid {}", self.pid)?;
        if let Some(name) = &self.name {
            write!(f, " ({name})")?;
        }
        Ok(())
    }
}

/// The processes holding an `flock` on the file `path` names (symlinks followed), exclusive
/// holders first, from `/proc/locks`. Empty when nobody does or `/proc` is not readable.
pub fn holders(path: &Path) -> Vec<Holder> {
    let Ok(meta) = std::fs::metadata(path) else {
        return Vec::new();
    };
    let Ok(locks) = std::fs::read_to_string("/proc/locks") else {
        return Vec::new();
    };
    let wanted = device_key(meta.dev(), meta.ino());
    let mut found: Vec<(bool, u32)> = locks
        .lines()
        .filter_map(|line| parse_lock_line(line, &wanted))
        .collect();
    // Writers (exclusive) first, then readers; one entry per pid.
    found.sort_by_key(|&(exclusive, pid)| (!exclusive, pid));
    let mut out: Vec<Holder> = Vec::new();
    for (_, pid) in found {
        if pid != 0 && !out.iter().any(|h| h.pid == pid) {
            let name = std::fs::read_to_string(format!("/proc/{pid}/comm"))
                .ok()
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty());
            out.push(Holder { pid, name });
        }
    }
    out
}

/// `MAJOR:MINOR:INODE` as `/proc/locks` prints it (major and minor in hex, glibc's split of
/// `st_dev`).
fn device_key(dev: u64, ino: u64) -> String {
    let major = ((dev >> 8) & 0xfff) | ((dev >> 32) & !0xfff);
    let minor = (dev & 0xff) | ((dev >> 12) & !0xff);
    format!("{major:02x}:{minor:02x}:{ino}")
}

/// `(exclusive, pid)` of a `/proc/locks` line for the file `key`, if it is a granted FLOCK.
/// Lines look like `3: FLOCK  ADVISORY  WRITE 1234 00:1a:5 0 EOF`; blocked waiters have `->`.
fn parse_lock_line(line: &str, key: &str) -> Option<(bool, u32)> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.get(1) == Some(&"->") || fields.get(1) != Some(&"FLOCK") {
        return None;
    }
    let (mode, pid, file) = (fields.get(3)?, fields.get(4)?, fields.get(5)?);
    if !file.eq_ignore_ascii_case(key) {
        return None;
    }
    Some((*mode == "WRITE", pid.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_locks_lines_parse() {
        let key = device_key(0xfe00, 5_316_880);
        assert_eq!(key, "fe:00:5316880");
        let w = "1: FLOCK  ADVISORY  WRITE 6479 fe:00:5316880 0 EOF";
        assert_eq!(parse_lock_line(w, &key), Some((true, 6479)));
        let r = "2: FLOCK  ADVISORY  READ 77 fe:00:5316880 0 EOF";
        assert_eq!(parse_lock_line(r, &key), Some((false, 77)));
        let other = "3: FLOCK  ADVISORY  WRITE 6479 fe:00:1 0 EOF";
        assert_eq!(parse_lock_line(other, &key), None);
        let waiter = "4: -> FLOCK  ADVISORY  WRITE 99 fe:00:5316880 0 EOF";
        assert_eq!(parse_lock_line(waiter, &key), None);
        let posix = "5: POSIX  ADVISORY  WRITE 99 fe:00:5316880 0 EOF";
        assert_eq!(parse_lock_line(posix, &key), None);
    }

    #[test]
    fn a_second_open_in_the_same_process_is_refused_and_the_holder_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("f");
        let a = std::fs::File::create(&path).expect("create");
        let b = std::fs::File::open(&path).expect("open");
        assert!(try_lock_exclusive(&a).expect("lock a"));
        assert!(!try_lock_exclusive(&b).expect("lock b"));
        let h = holders(&path);
        assert_eq!(h.first().map(|h| h.pid), Some(std::process::id()), "{h:?}");
        drop(a);
        assert!(try_lock_exclusive(&b).expect("lock b after a closed"));
    }
}
