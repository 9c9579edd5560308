//! Pseudo-terminals for the simulated firmware: a (master, slave) pair that survives clients
//! closing and reopening the slave, and a stable symlink that can be re-pointed at a fresh pair
//! to model a USB unplug/replug that keeps its device name.
//!
//! `serialport::TTYPort::pair()` is not thread-safe; every pair in the process is created under
//! one global mutex ([`open_pair`]).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use serialport::TTYPort;
use thiserror::Error;

/// Serialises `TTYPort::pair()` across the whole process.
static PAIR_LOCK: Mutex<()> = Mutex::new(());

/// Distinguishes the link directories of several simulators in one process.
static LINK_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Why a pseudo-terminal could not be set up.
#[derive(Debug, Error)]
pub enum PtyError {
    /// `posix_openpt` and friends failed.
    #[error("cannot create a pseudo-terminal: {0}")]
    Create(#[source] serialport::Error),
    /// The slave has no path (should not happen on Linux).
    #[error("pseudo-terminal slave has no device path")]
    NoPath,
    /// The stable link (directory or symlink) could not be written.
    #[error("cannot write pty link {}: {source}", path.display())]
    Link {
        /// The link or directory.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
}

/// One pseudo-terminal: the simulator talks on `master`; clients open `slave_path`.
pub struct Pty {
    /// The simulator's end.
    pub master: TTYPort,
    /// Held open so that clients closing the slave do not hang up the master.
    _slave: TTYPort,
    /// `/dev/pts/N`.
    pub slave_path: PathBuf,
}

impl std::fmt::Debug for Pty {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Pty")
            .field("slave_path", &self.slave_path)
            .finish()
    }
}

/// Creates a pty pair (under the global lock) and keeps the slave open, unlocked: `pair()` sets
/// neither `TIOCEXCL` nor an `flock` on it, so a client (the driver, picocom) can open the slave
/// and take its exclusive `flock` while we hold it.
pub fn open_pair() -> Result<Pty, PtyError> {
    let (master, slave) = {
        let _guard = PAIR_LOCK.lock().unwrap_or_else(|p| p.into_inner());
        TTYPort::pair().map_err(PtyError::Create)?
    };
    let slave_path = serialport::SerialPort::name(&slave)
        .map(PathBuf::from)
        .ok_or(PtyError::NoPath)?;
    Ok(Pty {
        master,
        _slave: slave,
        slave_path,
    })
}

/// Whether `path` (after following symlinks) is a pseudo-terminal slave. Such ports get no
/// `TIOCEXCL` (only the exclusive `flock`): the simulator holds the slave open itself.
pub fn is_pty(path: &Path) -> bool {
    std::fs::canonicalize(path)
        .map(|p| p.starts_with("/dev/pts"))
        .unwrap_or(false)
}

/// A symlink in a private temp directory that names the current pty slave.
#[derive(Debug)]
pub struct StableLink {
    /// The private directory (removed on drop).
    dir: PathBuf,
    /// `dir/tty`: what clients open.
    link: PathBuf,
}

impl StableLink {
    /// Creates the directory and a link to `target`.
    pub fn new(target: &Path) -> Result<Self, PtyError> {
        let n = LINK_COUNTER.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("btfrig-sim-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|source| PtyError::Link {
            path: dir.clone(),
            source,
        })?;
        let link = dir.join("tty");
        let this = StableLink { dir, link };
        this.point_at(target)?;
        Ok(this)
    }

    /// The path clients open.
    pub fn path(&self) -> &Path {
        &self.link
    }

    /// Atomically re-points the link at `target` (write a new link, rename over the old one).
    pub fn point_at(&self, target: &Path) -> Result<(), PtyError> {
        let tmp = self.dir.join("tty.new");
        let _ = std::fs::remove_file(&tmp);
        let err = |path: &Path| {
            let path = path.to_path_buf();
            move |source| PtyError::Link { path, source }
        };
        std::os::unix::fs::symlink(target, &tmp).map_err(err(&tmp))?;
        std::fs::rename(&tmp, &self.link).map_err(err(&self.link))
    }

    /// Removes the link (the port is "unplugged").
    pub fn remove(&self) {
        let _ = std::fs::remove_file(&self.link);
    }
}

impl Drop for StableLink {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};
    use std::time::Duration;

    #[test]
    fn slave_reopens_and_link_follows_a_new_pair() {
        let a = open_pair().expect("pair a");
        let link = StableLink::new(&a.slave_path).expect("link");
        assert!(is_pty(link.path()));
        let mut master = a.master;
        for round in 0..2u8 {
            let mut client = serialport::new(link.path().to_string_lossy(), 115_200)
                .timeout(Duration::from_millis(500))
                .exclusive(false)
                .open_native()
                .expect("open slave");
            client.write_all(&[b'a' + round]).expect("write");
            let mut b = [0u8; 1];
            master
                .set_timeout(Duration::from_millis(500))
                .expect("timeout");
            master.read_exact(&mut b).expect("master read");
            assert_eq!(b[0], b'a' + round);
        }
        let b = open_pair().expect("pair b");
        assert_ne!(a.slave_path, b.slave_path);
        link.point_at(&b.slave_path).expect("repoint");
        assert_eq!(
            std::fs::canonicalize(link.path()).expect("canon"),
            std::fs::canonicalize(&b.slave_path).expect("canon b")
        );
    }

    use serialport::SerialPort as _;
}
