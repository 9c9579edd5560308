//! An in-memory serial cable: the host end is a [`Connect`] like a serial port, the device end
//! ([`MemoryDevice`]) is handed each link the host opens. Unplugging it closes the open link
//! and makes opens fail until it is plugged in again, as a USB serial adapter would.
//!
//! Nothing here touches a clock or a thread: with the simulated firmware on the other end and
//! tokio's paused clock, a whole driver test runs deterministically in virtual time.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use futures_util::future::BoxFuture;
use tokio::sync::mpsc;

use super::{Connect, Link, LinkEvent, OpenError};

/// State both ends share.
struct Cable {
    name: String,
    plugged: AtomicBool,
    /// Each link the host opens, for the device end.
    attach: mpsc::UnboundedSender<DeviceEnd>,
}

/// The host end: opens links while the cable is plugged in.
#[derive(Clone)]
pub struct MemoryConnector {
    cable: Arc<Cable>,
}

/// The device end: receives the links the host opens, and can be unplugged.
pub struct MemoryDevice {
    cable: Arc<Cable>,
    attached: mpsc::UnboundedReceiver<DeviceEnd>,
}

/// The device's side of one open link.
pub struct DeviceEnd {
    /// Bytes the host sent, in order; `None` once the host closed the link.
    pub rx: mpsc::UnboundedReceiver<Vec<u8>>,
    tx: mpsc::UnboundedSender<LinkEvent>,
    closed: Arc<AtomicBool>,
}

/// A new cable, plugged in, named `name` in messages.
pub fn cable(name: &str) -> (MemoryConnector, MemoryDevice) {
    let (attach, attached) = mpsc::unbounded_channel();
    let cable = Arc::new(Cable {
        name: name.to_string(),
        plugged: AtomicBool::new(true),
        attach,
    });
    (
        MemoryConnector {
            cable: cable.clone(),
        },
        MemoryDevice { cable, attached },
    )
}

impl Connect for MemoryConnector {
    fn open(&self) -> BoxFuture<'static, Result<Link, OpenError>> {
        let cable = self.cable.clone();
        Box::pin(async move {
            let refuse = |reason: &str| OpenError {
                name: cable.name.clone(),
                reason: reason.to_string(),
            };
            if !cable.plugged.load(Ordering::SeqCst) {
                return Err(refuse("no such device (unplugged)"));
            }
            let (host_tx, device_rx) = mpsc::unbounded_channel();
            let (device_tx, host_rx) = mpsc::unbounded_channel();
            let closed = Arc::new(AtomicBool::new(false));
            let end = DeviceEnd {
                rx: device_rx,
                tx: device_tx,
                closed: closed.clone(),
            };
            cable
                .attach
                .send(end)
                .map_err(|_| refuse("the device is gone"))?;
            Ok(Link::new(
                host_tx,
                host_rx,
                closed,
                None,
                cable.name.clone(),
            ))
        })
    }

    fn name(&self) -> String {
        self.cable.name.clone()
    }
}

impl MemoryDevice {
    /// The next link the host opened (`None` when every connector is gone).
    pub async fn accept(&mut self) -> Option<DeviceEnd> {
        self.attached.recv().await
    }

    /// Whether the cable is plugged in.
    pub fn plugged(&self) -> bool {
        self.cable.plugged.load(Ordering::SeqCst)
    }

    /// Pulls the plug: opens fail until [`MemoryDevice::plug_in`]. The caller closes the link
    /// it holds ([`DeviceEnd::close`]).
    pub fn unplug(&self) {
        self.cable.plugged.store(false, Ordering::SeqCst);
    }

    /// Plugs the cable back in.
    pub fn plug_in(&self) {
        self.cable.plugged.store(true, Ordering::SeqCst);
    }
}

impl DeviceEnd {
    /// Sends device bytes to the host; false if the host closed the link.
    pub fn send(&self, bytes: Vec<u8>) -> bool {
        !self.closed.load(Ordering::Relaxed) && self.tx.send(LinkEvent::Data(bytes)).is_ok()
    }

    /// Closes the link; the host sees [`LinkEvent::Closed`] with `reason`.
    pub fn close(self, reason: &str) {
        self.closed.store(true, Ordering::Relaxed);
        let _ = self.tx.send(LinkEvent::Closed(reason.to_string()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn bytes_cross_both_ways_and_unplug_closes_and_refuses() {
        let (connector, mut device) = cable("test cable");
        let mut link = connector.open().await.expect("open");
        let mut end = device.accept().await.expect("attached");
        assert!(link.send(b"1 HELLO 2\n".to_vec()));
        assert_eq!(end.rx.recv().await.as_deref(), Some(&b"1 HELLO 2\n"[..]));
        assert!(end.send(b"1 OK\n".to_vec()));
        assert_eq!(
            link.rx.recv().await,
            Some(LinkEvent::Data(b"1 OK\n".to_vec()))
        );
        device.unplug();
        end.close("unplugged");
        assert_eq!(
            link.rx.recv().await,
            Some(LinkEvent::Closed("unplugged".into()))
        );
        assert!(!link.send(b"x".to_vec()));
        let e = connector.open().await.expect_err("unplugged");
        assert!(e.to_string().contains("unplugged"), "{e}");
        device.plug_in();
        let link = connector.open().await.expect("plugged in again");
        let end = device.accept().await.expect("attached again");
        drop(link);
        assert!(!end.send(b"late".to_vec()), "the host closed the link");
    }
}
