//! Serves the simulated device on a real pseudo-terminal, on its own thread: reads the master
//! with a timeout bounded by the device's next deadline, writes its lines, and on an unplug
//! closes the pty and removes the stable link until a fresh pair is plugged in.

use std::io::{Read, Write};
use std::time::Duration;

use serialport::SerialPort as _;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::device::{Action, Device};
use super::{ClockMode, Control};
use crate::rig::pty::{self, Pty, StableLink};

/// Longest sleep of the loop (bounds control latency).
const MAX_POLL: Duration = Duration::from_millis(5);

pub(super) struct PtyRunner {
    pub(super) device: Device,
    /// `None` while unplugged.
    pub(super) pty: Option<Pty>,
    pub(super) link: StableLink,
    pub(super) ctl: mpsc::UnboundedReceiver<Control>,
}

impl PtyRunner {
    pub(super) fn run(mut self) {
        let mut buf = [0u8; 512];
        loop {
            if !self.poll_control() {
                return;
            }
            if let Some(until) = self.device.down_until {
                if Instant::now() >= until {
                    self.plug_in();
                } else {
                    std::thread::sleep(MAX_POLL.min(until - Instant::now()));
                    continue;
                }
            }
            let actions = self.device.step();
            self.apply(actions);
            let wait = self.wait_time();
            let Some(pty) = self.pty.as_mut() else {
                continue;
            };
            let _ = pty.master.set_timeout(wait.max(Duration::from_micros(500)));
            match pty.master.read(&mut buf) {
                Ok(n) if n > 0 => {
                    // A fault injected before the host wrote these bytes must apply to them:
                    // `inject` happened-before the write, so its message is already queued.
                    if !self.poll_control() {
                        return;
                    }
                    let actions = self.device.receive(&buf[..n]);
                    self.apply(actions);
                }
                Ok(_) => {}
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    tracing::debug!(error = %e, "sim pty read failed");
                    std::thread::sleep(MAX_POLL);
                }
            }
        }
    }

    /// Applies queued control messages; false on shutdown.
    fn poll_control(&mut self) -> bool {
        loop {
            match self.ctl.try_recv() {
                Ok(Control::Inject(f)) => {
                    let actions = self.device.inject(f);
                    self.apply(actions);
                }
                Ok(Control::Wake) => {}
                Ok(Control::Shutdown) | Err(mpsc::error::TryRecvError::Disconnected) => {
                    return false
                }
                Err(mpsc::error::TryRecvError::Empty) => return true,
            }
        }
    }

    fn wait_time(&self) -> Duration {
        let mut wait = MAX_POLL;
        if let Some(at) = self.device.next_wake() {
            wait = wait.min(at.saturating_duration_since(Instant::now()));
        }
        if self.device.clock.mode == ClockMode::Manual {
            wait = wait.min(Duration::from_millis(2));
        }
        wait
    }

    fn apply(&mut self, actions: Vec<Action>) {
        for a in actions {
            match a {
                Action::Write(bytes) => self.write(&bytes),
                Action::Unplug => {
                    // Closing the pty gives the client EIO; the link disappears with it.
                    self.pty = None;
                    self.link.remove();
                }
            }
        }
    }

    fn write(&mut self, bytes: &[u8]) {
        let Some(pty) = self.pty.as_mut() else {
            return;
        };
        tracing::debug!(line = %String::from_utf8_lossy(bytes).trim_end(), "sim >");
        let _ = pty.master.set_timeout(Duration::from_millis(50));
        if let Err(e) = pty.master.write_all(bytes) {
            tracing::debug!(error = %e, "sim pty write failed (no reader?)");
        }
    }

    fn plug_in(&mut self) {
        match pty::open_pair() {
            Ok(p) => {
                if let Err(e) = self.link.point_at(&p.slave_path) {
                    tracing::warn!(error = %e, "sim: cannot re-point the pty link");
                }
                tracing::info!(path = %p.slave_path.display(), "sim: plugged in again");
                self.pty = Some(p);
                self.device.plugged_in();
            }
            Err(e) => {
                tracing::warn!(error = %e, "sim: cannot create a new pty; retrying");
                self.device.down_until = Some(Instant::now() + Duration::from_millis(50));
            }
        }
    }
}
