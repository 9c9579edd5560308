//! The serial transport: a blocking `serialport` port read and written on its own threads and
//! bridged to tokio channels, so the async runtime never blocks on the port.
//!
//! Reads time out every [`READ_POLL`] so the reader notices shutdown. End of file, EIO, a hang-up
//! or any other read/write error closes the link: the reader reports [`LinkEvent::Closed`] once
//! and both threads end. A [`Connector`] remembers path and baud so the driver can reopen the
//! same port after a disconnect; [`Connector::open_port`] is the one place a port is opened.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use futures_util::future::BoxFuture;
use serialport::{ClearBuffer, SerialPort, TTYPort};
use tokio::sync::mpsc;

use super::{Connect, Link, LinkEvent, OpenError};

/// How often a blocked read wakes up to check for shutdown.
pub const READ_POLL: Duration = Duration::from_millis(20);

/// How to (re)open one serial port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connector {
    /// Device path (or a symlink to it).
    pub path: PathBuf,
    /// Line speed (115200 for protocols 1 and 2; ignored by pseudo-terminals).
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

    fn error(&self, reason: String) -> OpenError {
        OpenError {
            name: format!("serial port {}", self.path.display()),
            reason,
        }
    }

    /// Opens the port itself (an `open(2)` and a few ioctls), takes its exclusive `flock` and
    /// drops what the device sent while nobody listened: the one place a serial port is opened.
    pub fn open_port(&self) -> Result<TTYPort, OpenError> {
        // A pty chosen before `is_pty` could see it (a symlink re-pointed later) is fine: we
        // decide per open.
        let exclusive = self.exclusive && !crate::rig::pty::is_pty(&self.path);
        let mut port = serialport::new(self.path.to_string_lossy(), self.baud)
            .timeout(READ_POLL)
            .exclusive(false)
            .open_native()
            .map_err(|e| {
                self.error(crate::rig::lock::explain_open_failure(
                    &self.path,
                    e.to_string(),
                ))
            })?;
        // One owner per port (root included): "port in use by pid N" for a second opener.
        crate::rig::lock::acquire(&port, &self.path).map_err(|e| self.error(e.to_string()))?;
        if exclusive {
            port.set_exclusive(true)
                .map_err(|e| self.error(e.to_string()))?;
        }
        // Whatever the device sent while nobody listened is stale.
        let _ = port.clear(ClearBuffer::Input);
        Ok(port)
    }

    /// Opens the port and starts its reader and writer threads. Blocking; [`Connect::open`]
    /// runs it on `spawn_blocking`.
    pub fn open_blocking(&self) -> Result<Link, OpenError> {
        let port = self.open_port()?;
        start(port, self.path.display().to_string()).map_err(|e| self.error(e.to_string()))
    }
}

impl Connect for Connector {
    fn open(&self) -> BoxFuture<'static, Result<Link, OpenError>> {
        let c = self.clone();
        Box::pin(async move {
            tokio::task::spawn_blocking(move || c.open_blocking())
                .await
                .map_err(|e| OpenError {
                    name: "serial port".into(),
                    reason: e.to_string(),
                })?
        })
    }

    fn name(&self) -> String {
        self.path.display().to_string()
    }
}

/// The reader and writer threads of one open port, stopped when the link is dropped.
struct Threads {
    shutdown: Arc<AtomicBool>,
    handles: Vec<JoinHandle<()>>,
}

impl Drop for Threads {
    fn drop(&mut self) {
        // The link's sender is gone (the writer's blocking_recv ends); the reader notices the
        // flag within READ_POLL. Threads still running are detached: they end on their own.
        self.shutdown.store(true, Ordering::Relaxed);
        for t in self.handles.drain(..) {
            if t.is_finished() {
                let _ = t.join();
            }
        }
    }
}

fn thread_error(e: std::io::Error) -> serialport::Error {
    serialport::Error::new(serialport::ErrorKind::Io(e.kind()), e.to_string())
}

fn start(port: TTYPort, name: String) -> Result<Link, serialport::Error> {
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
        .map_err(thread_error)?;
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
        .map_err(thread_error)?;
    let threads = Threads {
        shutdown: shutdown.clone(),
        handles: vec![reader_thread, writer_thread],
    };
    Ok(Link::new(
        tx,
        ev_rx,
        shutdown,
        Some(Box::new(threads)),
        name,
    ))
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
