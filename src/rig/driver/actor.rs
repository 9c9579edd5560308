//! The actor task that owns the link: one command in flight with its reply timeout and resends,
//! STOPs beside it, device lines and events, and reconnecting with back-off after a lost link.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use firmware_protocol::{
    Capabilities, Checksum, Command, DecodeError, DeviceLine, ErrorCode, Event, EventKind, Frame,
    LineAccumulator, Millideg, OkBody, Reply, Request, MAX_DEVICE_LINE,
};
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio::time::Instant;

use super::error::{device_error, RigError};
use super::port::Port;
use super::{RigEvent, RigOptions, RigStats};
use crate::rig::transport::{Connect, Link, LinkEvent};

/// A queued command.
pub(super) struct Job {
    pub(super) command: Command,
    pub(super) done: oneshot::Sender<Result<OkBody, RigError>>,
}

/// State shared by handles and the actor.
#[derive(Default)]
pub(super) struct Shared {
    pub(super) stats: RigStats,
    pub(super) caps: Option<Capabilities>,
    /// Last known reported angle (for motion timeouts).
    pub(super) angle: Option<Millideg>,
}

/// Starts the actor task on an open link; returns the command path for the handles.
pub(super) fn spawn(
    connector: Arc<dyn Connect>,
    options: RigOptions,
    link: Link,
    shutdown_rx: oneshot::Receiver<()>,
) -> Port {
    let (jobs_tx, jobs_rx) = mpsc::channel(16);
    let (internal_tx, internal_rx) = mpsc::channel(16);
    let (stops_tx, stops_rx) = mpsc::channel(16);
    let (recovered_tx, recovered_rx) = mpsc::channel(4);
    let (events, _) = broadcast::channel(256);
    let shared = Arc::new(Mutex::new(Shared::default()));
    let internal = Port {
        jobs: internal_tx,
        stops: stops_tx.clone(),
        events: events.clone(),
        shared: shared.clone(),
    };
    let actor = Actor {
        connector,
        options,
        link: Some(link),
        acc: LineAccumulator::new(),
        checksum: Checksum::Crc8,
        seq: 0,
        inflight: None,
        stops: Vec::new(),
        jobs: jobs_rx,
        internal: internal_rx,
        stop_rx: stops_rx,
        recovered_tx,
        recovered_rx,
        internal_port: internal,
        events: events.clone(),
        shared: shared.clone(),
        ready: true,
        last_evseq: None,
        down: None,
        dead: None,
        recovery: None,
    };
    tokio::spawn(actor.run(shutdown_rx));
    Port {
        jobs: jobs_tx,
        stops: stops_tx,
        events,
        shared,
    }
}

/// A line awaiting its reply.
struct InFlight {
    seq: u16,
    command: Command,
    /// The exact bytes sent (LF included): resends repeat them.
    bytes: Vec<u8>,
    deadline: Instant,
    /// Sends so far, the first included.
    attempts: u32,
    done: Waiter,
}

/// Who gets the reply.
enum Waiter {
    Job(oneshot::Sender<Result<OkBody, RigError>>),
    Stop(oneshot::Sender<Result<(), RigError>>),
}

impl Waiter {
    fn fail(self, e: RigError) {
        match self {
            Waiter::Job(tx) => {
                let _ = tx.send(Err(e));
            }
            Waiter::Stop(tx) => {
                let _ = tx.send(Err(e));
            }
        }
    }
}

/// The link is down: when to try again.
struct Down {
    since: Instant,
    next: Instant,
    backoff: Duration,
    reason: String,
}

struct Actor {
    connector: Arc<dyn Connect>,
    options: RigOptions,
    link: Option<Link>,
    acc: LineAccumulator<MAX_DEVICE_LINE>,
    /// The session's checksum: CRC-8 until an `OK HELLO` agrees on protocol 2.
    checksum: Checksum,
    /// Last seq used.
    seq: u16,
    /// The one command in flight (not STOP).
    inflight: Option<InFlight>,
    /// STOPs in flight.
    stops: Vec<InFlight>,
    jobs: mpsc::Receiver<Job>,
    internal: mpsc::Receiver<Job>,
    stop_rx: mpsc::Receiver<oneshot::Sender<Result<(), RigError>>>,
    recovered_tx: mpsc::Sender<Result<bool, RigError>>,
    recovered_rx: mpsc::Receiver<Result<bool, RigError>>,
    internal_port: Port,
    events: broadcast::Sender<RigEvent>,
    shared: Arc<Mutex<Shared>>,
    /// User commands may go out (false while recovering).
    ready: bool,
    last_evseq: Option<u16>,
    down: Option<Down>,
    /// Gave up: every command fails with this.
    dead: Option<RigError>,
    recovery: Option<tokio::task::JoinHandle<()>>,
}

impl Actor {
    fn stats(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    async fn run(mut self, mut shutdown: oneshot::Receiver<()>) {
        loop {
            let deadline = self
                .stops
                .iter()
                .chain(self.inflight.iter())
                .map(|f| f.deadline)
                .min();
            let can_send = self.inflight.is_none() && self.link.is_some();
            // Only while the port is closed: after a reopen, `down` stays set until the recovery
            // reports, and retrying then would open the port again and again.
            let retry_at = self
                .down
                .as_ref()
                .filter(|_| self.link.is_none())
                .map(|d| d.next);
            tokio::select! {
                biased;
                _ = &mut shutdown => break,
                Some(done) = self.stop_rx.recv() => self.send_stop(done),
                ev = recv_link(&mut self.link) => self.on_link(ev),
                Some(r) = self.recovered_rx.recv() => self.on_recovered(r),
                Some(job) = self.internal.recv(), if can_send => self.send_job(job),
                job = self.jobs.recv(), if (can_send && self.ready) || self.dead.is_some() => {
                    match job {
                        Some(job) => self.send_job(job),
                        None => break,
                    }
                }
                _ = sleep_until_opt(deadline), if deadline.is_some() => self.on_timeout(),
                _ = sleep_until_opt(retry_at), if retry_at.is_some() => self.try_reconnect().await,
            }
        }
        if let Some(r) = self.recovery.take() {
            r.abort();
        }
    }

    fn next_seq(&mut self) -> u16 {
        self.seq = firmware_protocol::next_seq(self.seq);
        self.seq
    }

    fn write(&mut self, bytes: &[u8], resend: bool) -> bool {
        let Some(link) = &self.link else {
            return false;
        };
        tracing::debug!(
            line = %String::from_utf8_lossy(bytes).trim_end(),
            resend,
            "rig >"
        );
        let ok = link.send(bytes.to_vec());
        let mut s = self.stats();
        s.stats.lines_sent += 1;
        if resend {
            s.stats.resends += 1;
        }
        ok
    }

    fn encode(&mut self, command: Command) -> Result<(u16, Vec<u8>), RigError> {
        let seq = self.next_seq();
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        // HELLO goes out in CRC-8 so that a device of any protocol version can read it.
        let checksum = match command {
            Command::Hello { .. } => Checksum::Crc8,
            _ => self.checksum,
        };
        let n = Request { seq, command }
            .encode_as(&mut buf, checksum)
            .map_err(|e| RigError::Argument {
                field: command.verb(),
                problem: e.to_string(),
            })?;
        Ok((seq, buf[..n].to_vec()))
    }

    fn send_job(&mut self, job: Job) {
        if let Some(e) = &self.dead {
            let _ = job.done.send(Err(e.clone()));
            return;
        }
        let (seq, bytes) = match self.encode(job.command) {
            Ok(x) => x,
            Err(e) => {
                let _ = job.done.send(Err(e));
                return;
            }
        };
        let deadline = Instant::now() + reply_timeout(self.options.reply_timeout, &job.command);
        self.write(&bytes, false);
        self.inflight = Some(InFlight {
            seq,
            command: job.command,
            bytes,
            deadline,
            attempts: 1,
            done: Waiter::Job(job.done),
        });
    }

    fn send_stop(&mut self, done: oneshot::Sender<Result<(), RigError>>) {
        if let Some(e) = &self.dead {
            let _ = done.send(Err(e.clone()));
            return;
        }
        if self.link.is_none() {
            let reason = self
                .down
                .as_ref()
                .map_or("not connected".to_string(), |d| d.reason.clone());
            let _ = done.send(Err(RigError::Disconnected { reason }));
            return;
        }
        let (seq, bytes) = match self.encode(Command::Stop) {
            Ok(x) => x,
            Err(e) => {
                let _ = done.send(Err(e));
                return;
            }
        };
        self.write(&bytes, false);
        self.stops.push(InFlight {
            seq,
            command: Command::Stop,
            bytes,
            deadline: Instant::now() + self.options.reply_timeout,
            attempts: 1,
            done: Waiter::Stop(done),
        });
    }

    fn on_link(&mut self, ev: Option<LinkEvent>) {
        match ev {
            Some(LinkEvent::Data(bytes)) => {
                let mut input = &bytes[..];
                loop {
                    let line = match self.acc.next_frame(&mut input) {
                        Frame::Incomplete => break,
                        Frame::Line(l) => l.to_vec(),
                        Frame::Overlong => b"<overlong>".to_vec(),
                    };
                    if !line.is_empty() {
                        self.on_line(&line);
                    }
                }
            }
            Some(LinkEvent::Closed(reason)) => self.lose_link(reason),
            None => self.lose_link("serial threads ended".into()),
        }
    }

    fn on_line(&mut self, line: &[u8]) {
        tracing::debug!(line = %String::from_utf8_lossy(line), "rig <");
        self.stats().stats.lines_received += 1;
        // While a HELLO is in flight the answer may come in either checksum (a v1 device
        // answers in CRC-8, a v2 device agreeing on protocol 2 in CRC-16); otherwise only the
        // session's checksum is accepted.
        let hello = self
            .inflight
            .as_ref()
            .is_some_and(|f| matches!(f.command, Command::Hello { .. }));
        let decoded = if hello {
            DeviceLine::decode_any(line)
        } else {
            DeviceLine::decode_as(line, self.checksum)
        };
        match decoded {
            Ok(DeviceLine::Reply(r)) => self.on_reply(r, line),
            Ok(DeviceLine::Event(e)) => self.on_event(e),
            Err(e) => self.on_bad_line(e, line),
        }
    }

    fn on_reply(&mut self, r: Reply, line: &[u8]) {
        if r.seq == 0 {
            match r.result {
                Err(e) if e.code == ErrorCode::Checksum => {
                    self.stats().stats.checksum_errors += 1;
                    tracing::debug!("device could not verify our line; resending");
                    self.resend_all();
                }
                _ => {
                    let detail = format!("seq-0 reply {}", String::from_utf8_lossy(line));
                    if let Some(f) = self.inflight.take() {
                        let cmd = f.command.verb();
                        f.done.fail(RigError::Protocol { cmd, detail });
                    }
                }
            }
            return;
        }
        if let Some(i) = self.stops.iter().position(|f| f.seq == r.seq) {
            let f = self.stops.swap_remove(i);
            if let Waiter::Stop(tx) = f.done {
                let result = match r.result {
                    Ok(OkBody::Stop) => Ok(()),
                    Ok(other) => Err(RigError::Protocol {
                        cmd: "STOP",
                        detail: format!("answered with OK {}", other.verb()),
                    }),
                    Err(e) => Err(device_error("STOP", &e)),
                };
                if result.is_ok() {
                    let _ = self.events.send(RigEvent::Stopped);
                }
                let _ = tx.send(result);
            }
            return;
        }
        let Some(f) = self.inflight.take_if(|f| f.seq == r.seq) else {
            self.stats().stats.stale_replies += 1;
            tracing::debug!(
                seq = r.seq,
                "reply for no command in flight (late duplicate)"
            );
            return;
        };
        let cmd = f.command.verb();
        if let (Command::Hello { .. }, Ok(OkBody::Hello(caps))) = (&f.command, &r.result) {
            // Every later line of this session is sealed with the agreed protocol's checksum.
            self.checksum = Checksum::for_proto(caps.proto);
        }
        let result = match r.result {
            Ok(body) if body.answers(&f.command) => Ok(body),
            Ok(body) => Err(RigError::Protocol {
                cmd,
                detail: format!("answered with OK {}", body.verb()),
            }),
            Err(e) => Err(device_error(cmd, &e)),
        };
        let rebooted = matches!(
            &result,
            Err(RigError::Device { code, .. }) if *code == ErrorCode::NoHello.code()
        );
        if let Waiter::Job(tx) = f.done {
            let _ = tx.send(result);
        }
        if rebooted && !matches!(f.command, Command::Hello { .. }) && self.recovery.is_none() {
            tracing::warn!("rig answered NO_HELLO: it rebooted; handshaking again");
            let _ = self
                .events
                .send(RigEvent::Disconnected("rig rebooted (NO_HELLO)".into()));
            self.start_recovery();
        }
    }

    fn on_event(&mut self, e: Event) {
        if let Some(last) = self.last_evseq {
            if e.seq != firmware_protocol::next_seq(last) {
                tracing::debug!(last, got = e.seq, "gap in event seqs");
                self.stats().stats.events_lost += 1;
                let _ = self.events.send(RigEvent::EventLost);
            }
        }
        self.last_evseq = Some(e.seq);
        {
            let mut s = self.stats();
            s.stats.events += 1;
            match e.kind {
                EventKind::Done { angle, .. } => s.angle = Some(angle),
                EventKind::Limit { .. } | EventKind::Fault { .. } => s.angle = None,
                _ => {}
            }
        }
        let _ = self.events.send(RigEvent::Device(e));
    }

    fn on_bad_line(&mut self, e: DecodeError, line: &[u8]) {
        let unverifiable = e.seq().is_none() && !matches!(e, DecodeError::BadSeq);
        tracing::debug!(error = %e, line = %String::from_utf8_lossy(line), "bad device line");
        if unverifiable {
            self.stats().stats.checksum_errors += 1;
            if line.first() == Some(&b'!') || (self.inflight.is_none() && self.stops.is_empty()) {
                self.stats().stats.events_lost += 1;
                let _ = self.events.send(RigEvent::EventLost);
            } else {
                self.resend_all();
            }
            return;
        }
        // Verified but malformed: a firmware bug. Fail the command it answers.
        if let Some(seq) = e.seq() {
            if let Some(f) = self.inflight.take_if(|f| f.seq == seq) {
                let cmd = f.command.verb();
                f.done.fail(RigError::Protocol {
                    cmd,
                    detail: format!("{e}: {}", String::from_utf8_lossy(line)),
                });
            }
        }
    }

    /// Resends every line in flight (same seq, same bytes).
    fn resend_all(&mut self) {
        let mut lost = None;
        let timeout = self.options.reply_timeout;
        let max = self.options.max_resends;
        let mut lines = Vec::new();
        for f in self.stops.iter_mut().chain(self.inflight.iter_mut()) {
            if f.attempts > max {
                lost = Some((f.command.verb(), f.seq, f.attempts));
                continue;
            }
            f.attempts += 1;
            f.deadline = Instant::now() + reply_timeout(timeout, &f.command);
            lines.push(f.bytes.clone());
        }
        for l in lines {
            self.write(&l, true);
        }
        if let Some((cmd, seq, attempts)) = lost {
            self.fail_timeout(cmd, seq, attempts);
        }
    }

    fn on_timeout(&mut self) {
        let now = Instant::now();
        let due = self
            .stops
            .iter()
            .chain(self.inflight.iter())
            .any(|f| f.deadline <= now);
        if !due {
            return;
        }
        self.stats().stats.timeouts += 1;
        let expired: Vec<(&'static str, u16, u32)> = self
            .stops
            .iter()
            .chain(self.inflight.iter())
            .filter(|f| f.deadline <= now && f.attempts > self.options.max_resends)
            .map(|f| (f.command.verb(), f.seq, f.attempts))
            .collect();
        if let Some(&(cmd, seq, attempts)) = expired.first() {
            return self.fail_timeout(cmd, seq, attempts);
        }
        let timeout = self.options.reply_timeout;
        let mut lines = Vec::new();
        for f in self.stops.iter_mut().chain(self.inflight.iter_mut()) {
            if f.deadline <= now {
                f.attempts += 1;
                f.deadline = now + reply_timeout(timeout, &f.command);
                tracing::debug!(
                    seq = f.seq,
                    attempt = f.attempts,
                    "reply timeout; resending"
                );
                lines.push(f.bytes.clone());
            }
        }
        for l in lines {
            self.write(&l, true);
        }
    }

    /// A line exhausted its resends: fail it with `Timeout` and treat the link as lost.
    fn fail_timeout(&mut self, cmd: &'static str, seq: u16, attempts: u32) {
        let err = RigError::Timeout { cmd, seq, attempts };
        tracing::warn!(%err, "rig link lost");
        if let Some(f) = self.inflight.take_if(|f| f.seq == seq) {
            f.done.fail(err.clone());
        }
        if let Some(i) = self.stops.iter().position(|f| f.seq == seq) {
            self.stops.swap_remove(i).done.fail(err.clone());
        }
        self.lose_link(err.to_string());
    }

    fn lose_link(&mut self, reason: String) {
        if self.link.is_none() && self.down.is_some() {
            return;
        }
        tracing::warn!(%reason, "rig link lost; reconnecting");
        self.link = None;
        self.acc.clear();
        self.last_evseq = None;
        self.ready = false;
        if let Some(r) = self.recovery.take() {
            r.abort();
        }
        let err = RigError::Disconnected {
            reason: reason.clone(),
        };
        if let Some(f) = self.inflight.take() {
            f.done.fail(err.clone());
        }
        for f in self.stops.drain(..) {
            f.done.fail(err.clone());
        }
        let now = Instant::now();
        let prev = self.down.take();
        self.down = Some(Down {
            since: prev.as_ref().map_or(now, |d| d.since),
            next: now + self.options.backoff_min,
            backoff: self.options.backoff_min,
            reason: reason.clone(),
        });
        let _ = self.events.send(RigEvent::Disconnected(reason));
    }

    async fn try_reconnect(&mut self) {
        let Some(down) = self.down.as_mut() else {
            return;
        };
        match self.connector.open().await {
            Ok(link) => {
                tracing::info!(port = %self.connector.name(), "rig port reopened");
                self.link = Some(link);
                self.start_recovery();
            }
            Err(e) => {
                let why = e.to_string();
                let now = Instant::now();
                if now.duration_since(down.since) > self.options.reconnect_for {
                    let reason = format!(
                        "gave up reconnecting after {:?}: {why}",
                        self.options.reconnect_for
                    );
                    tracing::error!(%reason);
                    self.dead = Some(RigError::Disconnected { reason });
                    self.down = None;
                    return;
                }
                tracing::debug!(%why, "reopen failed; backing off");
                down.backoff = (down.backoff * 2).min(self.options.backoff_max);
                down.next = now + down.backoff;
            }
        }
    }

    fn start_recovery(&mut self) {
        self.ready = false;
        let port = self.internal_port.clone();
        let tx = self.recovered_tx.clone();
        self.recovery = Some(tokio::spawn(async move {
            let r = port.recover().await;
            let _ = tx.send(r).await;
        }));
    }

    fn on_recovered(&mut self, r: Result<bool, RigError>) {
        self.recovery = None;
        match r {
            Ok(homed) => {
                self.down = None;
                self.ready = true;
                self.stats().stats.reconnects += 1;
                tracing::info!(homed, "rig reconnected");
                let _ = self.events.send(RigEvent::Reconnected { homed });
            }
            Err(e @ RigError::Version { .. }) => {
                tracing::error!(%e, "rig changed protocol version; giving up");
                self.link = None;
                self.down = None;
                self.dead = Some(e);
            }
            Err(e @ (RigError::Disconnected { .. } | RigError::Timeout { .. })) => {
                // The reopened link does not answer: drop it and try again after a back-off
                // (a no-op when it is already gone).
                if self.link.is_some() {
                    self.lose_link(format!("recovery after reconnect failed: {e}"));
                }
            }
            Err(e) => {
                // Connected, but homing failed (a fault, a limit): let commands through and
                // report; the caller decides.
                tracing::warn!(%e, "rig reconnected but recovery failed");
                self.down = None;
                self.ready = true;
                self.stats().stats.reconnects += 1;
                let _ = self.events.send(RigEvent::Reconnected { homed: false });
            }
        }
    }
}

async fn recv_link(link: &mut Option<Link>) -> Option<LinkEvent> {
    match link {
        Some(l) => l.rx.recv().await,
        None => std::future::pending().await,
    }
}

async fn sleep_until_opt(at: Option<Instant>) {
    match at {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}

/// How long to wait for the reply to `command`: `base`, plus a TRIG's pulse (the device replies
/// when the pulse ends; PROTOCOL.md §9 Timing).
fn reply_timeout(base: Duration, command: &Command) -> Duration {
    match command {
        Command::Trigger { ms } => base + Duration::from_millis(u64::from(*ms)),
        _ => base,
    }
}
