//! Serves the simulated device on an in-memory cable, as a tokio task: it sleeps until the
//! device's next deadline, a control message or bytes from the host, so on tokio's paused clock
//! a whole session runs in virtual time, deterministically and without a thread of its own.

use tokio::sync::mpsc;
use tokio::time::Instant;

use super::device::{Action, Device};
use super::Control;
use crate::rig::transport::memory::{DeviceEnd, MemoryDevice};

pub(super) struct MemoryRunner {
    pub(super) device: Device,
    pub(super) cable: MemoryDevice,
    /// The link the host has open, if any.
    pub(super) end: Option<DeviceEnd>,
    pub(super) ctl: mpsc::UnboundedReceiver<Control>,
}

impl MemoryRunner {
    pub(super) async fn run(mut self) {
        loop {
            if self.device.down_until.is_some_and(|t| t <= Instant::now()) {
                self.cable.plug_in();
                self.device.plugged_in();
            }
            let actions = self.device.step();
            self.apply(actions);
            let wake = self.device.next_wake();
            tokio::select! {
                biased;
                ctl = self.ctl.recv() => match ctl {
                    Some(Control::Inject(f)) => {
                        let actions = self.device.inject(f);
                        self.apply(actions);
                    }
                    Some(Control::Wake) => {}
                    Some(Control::Shutdown) | None => return,
                },
                end = self.cable.accept() => match end {
                    // Opened while unplugged (a race with the unplug): refuse it.
                    Some(end) if self.device.down_until.is_some() => end.close("unplugged"),
                    // A reopen replaces the old link, as reopening a tty would.
                    Some(end) => self.end = Some(end),
                    None => return,
                },
                bytes = recv(&mut self.end) => match bytes {
                    Some(bytes) => {
                        let actions = self.device.receive(&bytes);
                        self.apply(actions);
                    }
                    None => self.end = None, // the host closed the link
                },
                _ = sleep_until(wake) => {}
            }
        }
    }

    fn apply(&mut self, actions: Vec<Action>) {
        for a in actions {
            match a {
                Action::Write(bytes) => {
                    tracing::debug!(line = %String::from_utf8_lossy(&bytes).trim_end(), "sim >");
                    if let Some(end) = &self.end {
                        end.send(bytes);
                    }
                }
                Action::Unplug => {
                    self.cable.unplug();
                    if let Some(end) = self.end.take() {
                        end.close("device unplugged");
                    }
                }
            }
        }
    }
}

async fn recv(end: &mut Option<DeviceEnd>) -> Option<Vec<u8>> {
    match end {
        Some(e) => e.rx.recv().await,
        None => std::future::pending().await,
    }
}

async fn sleep_until(at: Option<Instant>) {
    match at {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}
