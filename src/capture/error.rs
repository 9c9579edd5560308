//! [`CaptureError`]: why a capture did not run or stopped early, and, once a session exists, what
//! is on disk and the command that continues it (`btfrig capture --resume DIR`, after a reset, a
//! freed disk or with `--port NEW` as the cause requires).

use std::path::PathBuf;

use crate::camera::CameraError;
use crate::rig::driver::RigError;
use crate::session::lock::SessionLockError;
use crate::session::store::StoreError;
use crate::synth::SynthError;

/// Why a capture stopped early.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{0}")]
    Setup(String),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Synth(#[from] SynthError),
    /// Not `#[from]`: that would make the error its own source and print it twice.
    #[error("rig: {0}")]
    Rig(RigError),
    #[error("camera, plan position {index}: {error}")]
    Camera { index: usize, error: CameraError },
    #[error(
        "capture interrupted with {done} of {total} frames on disk; the rig is safe; \
         continue with `btfrig capture --resume {}`", dir.display()
    )]
    Interrupted {
        done: usize,
        total: usize,
        dir: PathBuf,
    },
    /// The rig is in emergency stop or has a latched fault: only an operator clears that
    /// (PROTOCOL.md §7), never a capture.
    #[error(
        "the rig {state}; a capture never clears that by itself: once the rig has been checked, \
         an operator clears it with `btfrig rig reset {}`{}",
        reset_target(port),
        if port == "sim" { "" } else { " (or POST /api/rig/reset on the scan service that holds the port)" }
    )]
    RigHalted {
        /// What STAT said, in words.
        state: String,
        /// The rig's port as configured.
        port: String,
    },
    /// Another capture holds the session directory.
    #[error(transparent)]
    Busy(#[from] SessionLockError),
    /// The port recorded in the session is gone (unplugged, a simulator that ended).
    #[error(
        "the session's rig port {port} does not exist any more (unplugged, or a simulator that \
         has ended); give the current one: `btfrig capture --resume {} --port NEW`",
        dir.display()
    )]
    PortGone { port: String, dir: PathBuf },
    /// `--resume` with a config that is not the session's own.
    #[error(
        "--resume {}: the config given differs from the session's own {} in {}; resume without \
         --config (the session's own is used), overriding at most the port (--port) and the \
         simulator's speed-up (--speedup)",
        dir.display(), super::run::CONFIG_FILE, keys.join(", ")
    )]
    ConfigMismatch { dir: PathBuf, keys: Vec<String> },
    /// A failure after the session existed: the cause, what is on disk, how to continue.
    #[error("{cause}\n{done} of {total} frames are on disk in {}; {hint}", dir.display())]
    Ended {
        cause: Box<CaptureError>,
        done: usize,
        total: usize,
        dir: PathBuf,
        hint: String,
    },
}

fn reset_target(port: &str) -> String {
    if port == "sim" {
        "--port sim".into()
    } else {
        format!("--port {port}")
    }
}

impl CaptureError {
    /// A failure that leaves a session worth resuming.
    pub fn resumable(&self) -> bool {
        !matches!(
            self.cause(),
            CaptureError::Setup(_) | CaptureError::Busy(_) | CaptureError::ConfigMismatch { .. }
        )
    }

    /// The error itself, without the [`CaptureError::Ended`] wrapper.
    pub fn cause(&self) -> &CaptureError {
        match self {
            CaptureError::Ended { cause, .. } => cause,
            other => other,
        }
    }

    /// Whether the rig's emergency stop or a latched fault ended the capture.
    pub fn halted(&self) -> bool {
        match self.cause() {
            CaptureError::RigHalted { .. } => true,
            CaptureError::Rig(e) => rig_halted(e),
            _ => false,
        }
    }

    /// Whether the disk (or quota) filled up.
    pub fn disk_full(&self) -> bool {
        matches!(self.cause(), CaptureError::Store(e) if e.is_disk_full())
    }

    /// Wraps a failure of a capture into session `dir` with what is on disk and how to go on.
    pub fn ended(self, done: usize, total: usize, dir: PathBuf, port: &str) -> CaptureError {
        // These already say how to go on.
        if matches!(
            self,
            CaptureError::Interrupted { .. }
                | CaptureError::Ended { .. }
                | CaptureError::PortGone { .. }
                | CaptureError::Busy(_)
                | CaptureError::ConfigMismatch { .. }
        ) {
            return self;
        }
        let resume = format!("`btfrig capture --resume {}`", dir.display());
        let hint = if self.halted() {
            if port == "sim" {
                format!("the simulated rig ends with this process: continue with {resume}")
            } else {
                format!(
                    "the rig's emergency stop (or a motor fault) is latched: once the rig has \
                     been checked, clear it with `btfrig rig reset --port {port}` (or POST \
                     /api/rig/reset), then continue with {resume}"
                )
            }
        } else if self.disk_full() {
            format!("the disk is full: free space on it, then continue with {resume}")
        } else if matches!(
            &self,
            CaptureError::Rig(
                RigError::Disconnected { .. }
                    | RigError::Timeout { .. }
                    | RigError::Open(_)
                    | RigError::Closed
            )
        ) {
            format!(
                "the rig link is lost: reconnect the rig, then continue with {resume} (add \
                 `--port NEW` if its device name changed)"
            )
        } else {
            format!("continue with {resume}")
        };
        CaptureError::Ended {
            cause: Box::new(self),
            done,
            total,
            dir,
            hint,
        }
    }
}

/// A rig error that means an estop or a fault is latched.
pub fn rig_halted(e: &RigError) -> bool {
    match e {
        RigError::Stopped { .. } | RigError::Fault { .. } => true,
        RigError::Device { name, .. } => matches!(*name, "ESTOP" | "FAULT"),
        _ => false,
    }
}

impl From<RigError> for CaptureError {
    fn from(e: RigError) -> Self {
        CaptureError::Rig(e)
    }
}

impl From<std::io::Error> for CaptureError {
    fn from(e: std::io::Error) -> Self {
        CaptureError::Store(StoreError::Io {
            path: PathBuf::from(crate::session::journal::JOURNAL),
            source: e,
        })
    }
}

/// Errors after which capturing the same position (or homing) again may work.
pub fn retryable(e: &CaptureError) -> bool {
    match e {
        CaptureError::Rig(RigError::Disconnected { .. } | RigError::Timeout { .. }) => true,
        // A command that raced a recovery's homing.
        CaptureError::Rig(RigError::Device { name, .. }) => {
            matches!(*name, "BUSY" | "NOT_HOMED")
        }
        _ => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_disk_and_an_emergency_stop_say_how_to_continue() {
        let full = CaptureError::Store(StoreError::Io {
            path: "s/frames/0003.png".into(),
            source: std::io::Error::from_raw_os_error(libc::ENOSPC),
        })
        .ended(3, 10, "s".into(), "/dev/ttyUSB0");
        let text = full.to_string();
        assert!(full.disk_full(), "{text}");
        assert!(text.contains("s/frames/0003.png"), "{text}");
        assert!(
            text.contains("disk is full") && text.contains("--resume s"),
            "{text}"
        );
        assert!(text.contains("3 of 10 frames"), "{text}");

        let stop = CaptureError::Rig(RigError::Stopped { what: "MOVE" }).ended(
            1,
            10,
            "s".into(),
            "/dev/ttyUSB0",
        );
        let text = stop.to_string();
        assert!(stop.halted() && !stop.disk_full(), "{text}");
        assert!(text.contains("emergency stop"), "{text}");
        assert!(
            text.contains("btfrig rig reset --port /dev/ttyUSB0") && text.contains("--resume s"),
            "{text}"
        );
        let lost = CaptureError::Rig(RigError::Disconnected {
            reason: "gave up reconnecting after 30s".into(),
        })
        .ended(0, 10, "s".into(), "/dev/ttyUSB0");
        let text = lost.to_string();
        assert!(
            text.contains("--resume s") && text.contains("--port NEW"),
            "{text}"
        );
    }
}
