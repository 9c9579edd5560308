//! The seam between the rig driver and whatever carries its bytes: a [`Link`] is a channel
//! pair (bytes out, [`LinkEvent`]s in), and a [`Connect`] opens a fresh one (again after a lost
//! link). Two transports implement it: [`serial`] (a real serial port or the simulator's
//! pseudo-terminal, through the `serialport` crate on blocking threads) and [`memory`] (an
//! in-memory cable to the simulated firmware, for tests on a paused clock).

pub mod memory;
pub mod serial;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use thiserror::Error;
use tokio::sync::mpsc;

pub use serial::Connector;

/// Why a link could not be opened.
#[derive(Debug, Clone, Error)]
#[error("cannot open {name}: {reason}")]
pub struct OpenError {
    /// The port or cable asked for.
    pub name: String,
    /// What the OS (or the cable) said.
    pub reason: String,
}

/// What the device side of a link delivers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkEvent {
    /// Bytes as they arrived (any chunking).
    Data(Vec<u8>),
    /// The link is gone (EIO, hang-up, end of file, write failure, unplugged); nothing follows.
    Closed(String),
}

/// Opens links to one rig: the driver calls it once at start and again after every lost link.
pub trait Connect: Send + Sync + 'static {
    /// A fresh link. Never blocks the runtime (blocking opens go to `spawn_blocking`).
    fn open(&self) -> BoxFuture<'static, Result<Link, OpenError>>;
    /// The port's name, for messages (a device path, or a name for the in-memory cable).
    fn name(&self) -> String;
}

/// An open link: send bytes with [`Link::send`], receive [`LinkEvent`]s from [`Link::rx`].
/// Dropping it closes the link (a serial port's threads stop within their poll interval).
pub struct Link {
    /// Bytes to the device, in order.
    tx: mpsc::UnboundedSender<Vec<u8>>,
    /// What the device side delivers.
    pub rx: mpsc::UnboundedReceiver<LinkEvent>,
    /// Set when either side closed the link.
    closed: Arc<AtomicBool>,
    /// Whatever must live as long as the link (a serial port's threads).
    _owner: Option<Box<dyn Send>>,
    /// For messages.
    name: String,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link").field("name", &self.name).finish()
    }
}

impl Link {
    /// A link over this channel pair. `closed` is shared with the device side, which sets it
    /// when it goes away; `owner` is dropped with the link.
    pub fn new(
        tx: mpsc::UnboundedSender<Vec<u8>>,
        rx: mpsc::UnboundedReceiver<LinkEvent>,
        closed: Arc<AtomicBool>,
        owner: Option<Box<dyn Send>>,
        name: String,
    ) -> Link {
        Link {
            tx,
            rx,
            closed,
            _owner: owner,
            name,
        }
    }

    /// Queues bytes for the device; false if the link is closed.
    pub fn send(&self, bytes: Vec<u8>) -> bool {
        !self.closed.load(Ordering::Relaxed) && self.tx.send(bytes).is_ok()
    }

    /// The port's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.closed.store(true, Ordering::Relaxed);
    }
}
