//! One owner per serial port: the driver holds an exclusive `flock` on the device it opened, so a
//! second `btfrig` (or any program that honours `flock`, like picocom) is refused with the pid
//! that holds it, root included. See [`crate::flock`] for why `flock` and not `TIOCEXCL` alone.

use std::os::fd::AsRawFd;
use std::path::Path;

use crate::flock::{holders, try_lock_exclusive, Holder};

/// Why a port cannot be taken.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PortLockError {
    /// Another process (or another handle in this one) holds the port.
    #[error("port in use by {}", holder.as_ref().map_or_else(|| "another process (its pid is not visible here)".to_string(), Holder::to_string))]
    InUse {
        /// Who, when `/proc/locks` tells.
        holder: Option<Holder>,
    },
    /// `flock` itself failed.
    #[error("cannot lock the port: {0}")]
    Lock(String),
}

/// Takes the exclusive lock on the open port `fd` (the device `path` names). The kernel releases
/// it when the port closes, also when the process dies.
pub fn acquire(fd: &impl AsRawFd, path: &Path) -> Result<(), PortLockError> {
    match try_lock_exclusive(fd) {
        Ok(true) => Ok(()),
        Ok(false) => Err(PortLockError::InUse {
            holder: holder(path),
        }),
        Err(e) => Err(PortLockError::Lock(e.to_string())),
    }
}

/// Who holds the port `path` names, other than this process when someone else does too.
pub fn holder(path: &Path) -> Option<Holder> {
    let all = holders(path);
    let me = std::process::id();
    all.iter()
        .find(|h| h.pid != me)
        .or_else(|| all.first())
        .cloned()
}

/// An open failure reworded when the port is held: serialport's own shared lock at open fails
/// ("Unable to acquire shared lock") when someone holds the exclusive one.
pub fn explain_open_failure(path: &Path, reason: String) -> String {
    match holder(path) {
        Some(h) if reason.contains("lock") => PortLockError::InUse { holder: Some(h) }.to_string(),
        _ => reason,
    }
}
