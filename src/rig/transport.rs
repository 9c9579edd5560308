//! The serial transport: a blocking `serialport` port read and written on its own threads and
//! bridged to tokio channels, so the async runtime never blocks on the port.
//!
//! Reads time out every [`READ_POLL`] so the reader notices shutdown. End of file, EIO, a hang-up
//! or any other read/write error closes the link: the reader reports [`LinkEvent::Closed`] once
//! and both threads end. A [`Connector`] remembers path and baud so the driver can reopen the
//! same port after a disconnect.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use serialport::{ClearBuffer, SerialPort, TTYPort};
use thiserror::Error;
use tokio::sync::mpsc;

/// How often a blocked read wakes up to check for shutdown.
pub const READ_POLL: Duration = Duration::from_millis(20);

/// Why a port could not be opened.
#[derive(Debug, Error)]
#[error("cannot open serial port {}: {reason}", path.display())]
pub struct OpenError {
    /// The port asked for.
    pub path: PathBuf,
    /// What serialport or the OS said.
    pub reason: String,
}

/// What the reader thread reports.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkEvent {
    /// Bytes as they arrived (any chunking).
    Data(Vec<u8>),
    /// The port is gone (EIO, hang-up, end of file, write failure); no more events follow.
    Closed(String),
}

/// How to (re)open one serial port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connector {
    /// Device path (or a symlink to it).
    pub path: PathBuf,
    /// Line speed (115200 for protocol 1; ignored by pseudo-terminals).
    pub baud: u32,
    /// Also set `TIOCEXCL` (refuses non-root openers that ignore `flock`). Real devices: yes.
    /// Pseudo-terminals: no, a killed client would leave it set while the simulator keeps the
    /// pty open. Every port is `flock`ed exclusively either way ([`crate::rig::lock`]).
    pub exclusive: bool,
}

impl Connector {
    /// A connector for `path`; exclusive unless the path is a pseudo-terminal.
    pub fn new(path: impl Into<PathBuf>, baud: u32) -> Self {
        let path = path.into();
        let exclusive = !crate::rig::pty::is_pty(&path);
        Connector {
            path,
            baud,
            exclusive,
        }
    }

    /// Opens the port and starts its reader and writer threads. Blocking (an `open(2)` and a
    /// few ioctls); call from `spawn_blocking` or accept a short stall.
    pub fn open(&self) -> Result<Link, OpenError> {
        let err = |reason: String| OpenError {
            path: self.path.clone(),
            reason,
        };
        // A pty chosen before `is_pty` could see it (a symlink re-pointed later) is fine: we
        // decide per open.
        let exclusive = self.exclusive && !crate::rig::pty::is_pty(&self.path);
        let mut port = serialport::new(self.path.to_string_lossy(), self.baud)
            .timeout(READ_POLL)
            .exclusive(false)
            .open_native()
            .map_err(|e| {
                err(crate::rig::lock::explain_open_failure(
                    &self.path,
                    e.to_string(),
                ))
            })?;
        // One owner per port (root included): "port in use by pid N" for a second opener.
        crate::rig::lock::acquire(&port, &self.path).map_err(|e| err(e.to_string()))?;
        if exclusive {
            port.set_exclusive(true).map_err(|e| err(e.to_string()))?;
        }
        // Whatever the device sent while nobody listened is stale.
        let _ = port.clear(ClearBuffer::Input);
        Link::start(port, self.path.clone()).map_err(|e| err(e.to_string()))
    }
}

/// An open port: send bytes with [`Link::send`], receive [`LinkEvent`]s from [`Link::rx`].
/// Dropping it stops both threads (within [`READ_POLL`]) and closes the port.
#[derive(Debug)]
pub struct Link {
    /// Where the bytes go (the writer thread takes them in order).
    tx: mpsc::UnboundedSender<Vec<u8>>,
    /// Reader output.
    pub rx: mpsc::UnboundedReceiver<LinkEvent>,
    /// Tells both threads to stop.
    shutdown: Arc<AtomicBool>,
    /// Reader and writer threads, joined on drop.
    threads: Vec<JoinHandle<()>>,
    /// For messages.
    path: PathBuf,
}

impl Link {
    fn start(port: TTYPort, path: PathBuf) -> Result<Link, serialport::Error> {
        let mut reader = port.try_clone_native()?;
        let mut writer = port;
        let shutdown = Arc::new(AtomicBool::new(false));
        let (ev_tx, ev_rx) = mpsc::unbounded_channel();
        let (tx, mut out_rx) = mpsc::unbounded_channel::<Vec<u8>>();
        let r_stop = shutdown.clone();
        let r_events = ev_tx.clone();
        let reader_thread = std::thread::Builder::new()
            .name("btfrig-serial-rx".into())
            .spawn(move || {
                let mut buf = [0u8; 512];
                let reason = loop {
                    if r_stop.load(Ordering::Relaxed) {
                        return;
                    }
                    match reader.read(&mut buf) {
                        Ok(0) => break "end of file".to_string(),
                        Ok(n) => {
                            if r_events.send(LinkEvent::Data(buf[..n].to_vec())).is_err() {
                                return;
                            }
                        }
                        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => break format!("read failed: {e}"),
                    }
                };
                r_stop.store(true, Ordering::Relaxed);
                let _ = r_events.send(LinkEvent::Closed(reason));
            })
            .map_err(|e| {
                serialport::Error::new(serialport::ErrorKind::Io(e.kind()), e.to_string())
            })?;
        let w_stop = shutdown.clone();
        let writer_thread = std::thread::Builder::new()
            .name("btfrig-serial-tx".into())
            .spawn(move || {
                while let Some(bytes) = out_rx.blocking_recv() {
                    if w_stop.load(Ordering::Relaxed) {
                        break;
                    }
                    if let Err(e) = write_all(&mut writer, &bytes, &w_stop) {
                        w_stop.store(true, Ordering::Relaxed);
                        let _ = ev_tx.send(LinkEvent::Closed(format!("write failed: {e}")));
                        break;
                    }
                }
                // Leave the tty shareable for the next opener (clears TIOCEXCL).
                if writer.exclusive() {
                    let _ = writer.set_exclusive(false);
                }
            })
            .map_err(|e| {
                serialport::Error::new(serialport::ErrorKind::Io(e.kind()), e.to_string())
            })?;
        Ok(Link {
            tx,
            rx: ev_rx,
            shutdown,
            threads: vec![reader_thread, writer_thread],
            path,
        })
    }

    /// Queues bytes for the writer thread; false if the link is closed.
    pub fn send(&self, bytes: Vec<u8>) -> bool {
        !self.shutdown.load(Ordering::Relaxed) && self.tx.send(bytes).is_ok()
    }

    /// The port's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Writes everything, riding out write timeouts (a full pty buffer) until shutdown.
fn write_all(port: &mut TTYPort, mut bytes: &[u8], stop: &AtomicBool) -> std::io::Result<()> {
    while !bytes.is_empty() {
        match port.write(bytes) {
            Ok(0) => return Err(std::io::Error::other("wrote 0 bytes")),
            Ok(n) => bytes = &bytes[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
                ) =>
            {
                if stop.load(Ordering::Relaxed) {
                    return Err(e);
                }
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

impl Drop for Link {
    fn drop(&mut self) {
        self.shutdown.store(true, Ordering::Relaxed);
        // Closing our sender ends the writer's blocking_recv; the reader notices the flag within
        // READ_POLL. Threads still running are detached: they end on their own.
        let (dead_tx, _) = mpsc::unbounded_channel();
        drop(std::mem::replace(&mut self.tx, dead_tx));
        self.rx.close();
        for t in self.threads.drain(..) {
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}
