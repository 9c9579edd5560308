//! The simulated device apart from its transport: the firmware, link faults around it, replies
//! held back by a delay fault, the simulated clock, and what it publishes for the handle. The
//! runners ([`super::pty_runner`], [`super::memory_runner`]) move bytes between it and a pty or
//! an in-memory cable and carry out the [`Action`]s it returns.
//!
//! Real time here is `tokio::time::Instant`: the memory runner's clock is tokio's (paused in
//! deterministic tests); on the pty runner's own thread it is plain monotonic time.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use firmware_protocol::{Frame, LineAccumulator, MAX_REQUEST_LINE};
use tokio::sync::broadcast;
use tokio::time::Instant;

use super::faults::{Fault, LinkFaults, TxAction};
use super::firmware::{ActionCounts, Firmware};
use super::{ClockMode, Published, TriggerPulse};

/// What the runner must do with its transport, in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(super) enum Action {
    /// Send these bytes to the host now.
    Write(Vec<u8>),
    /// Pull the plug: close the transport; come back at [`Device::down_until`].
    Unplug,
}

/// The simulated clock.
pub(super) struct Clock {
    pub(super) mode: ClockMode,
    pub(super) start: Instant,
    pub(super) speedup: f64,
    /// Manual clock in simulated nanoseconds.
    pub(super) manual: Arc<AtomicU64>,
}

impl Clock {
    /// Simulated time since start.
    pub(super) fn now(&self) -> Duration {
        match self.mode {
            ClockMode::Scaled => self.start.elapsed().mul_f64(self.speedup),
            ClockMode::Manual => Duration::from_nanos(self.manual.load(Ordering::SeqCst)),
        }
    }

    /// The real instant at which simulated time reaches `at` (rounded up, so that [`Clock::now`]
    /// is then at least `at`); `None` on a manual clock.
    pub(super) fn real_at(&self, at: Duration) -> Option<Instant> {
        match self.mode {
            ClockMode::Scaled => {
                let ns = (at.as_nanos() as f64 / self.speedup).ceil() + 1.0;
                Some(self.start + Duration::from_nanos(ns.min(u64::MAX as f64) as u64))
            }
            ClockMode::Manual => None,
        }
    }
}

/// The device: firmware, faults, held replies, clock, publication.
pub(super) struct Device {
    pub(super) fw: Firmware,
    pub(super) faults: LinkFaults,
    acc: LineAccumulator<MAX_REQUEST_LINE>,
    /// Delayed replies: (real send time, bytes), in send order.
    delayed: VecDeque<(Instant, Vec<u8>)>,
    /// While unplugged: when to plug in again.
    pub(super) down_until: Option<Instant>,
    pub(super) clock: Clock,
    published: Arc<Mutex<Published>>,
    triggers: broadcast::Sender<TriggerPulse>,
}

impl Device {
    pub(super) fn new(
        fw: Firmware,
        faults: LinkFaults,
        clock: Clock,
        published: Arc<Mutex<Published>>,
        triggers: broadcast::Sender<TriggerPulse>,
    ) -> Self {
        Device {
            fw,
            faults,
            acc: LineAccumulator::new(),
            delayed: VecDeque::new(),
            down_until: None,
            clock,
            published,
            triggers,
        }
    }

    /// Advances the firmware to now and returns the lines due.
    pub(super) fn step(&mut self) -> Vec<Action> {
        let mut out = Vec::new();
        if self.down_until.is_none() {
            self.fw.step(self.clock.now());
            self.flush(&mut out);
        }
        self.publish();
        out
    }

    /// Bytes from the host (faults may drop some), framed and answered.
    pub(super) fn receive(&mut self, bytes: &[u8]) -> Vec<Action> {
        let mut out = Vec::new();
        if self.down_until.is_some() {
            return out; // unplugged: the bytes are gone
        }
        let mut bytes = bytes.to_vec();
        self.faults.filter_rx(&mut bytes);
        let mut input = &bytes[..];
        loop {
            let now = self.clock.now();
            let before = self.fw.counts();
            match self.acc.next_frame(&mut input) {
                Frame::Incomplete => break,
                Frame::Line(line) => {
                    let line = line.to_vec();
                    tracing::debug!(line = %String::from_utf8_lossy(&line), "sim <");
                    self.fw.receive(now, &line);
                }
                Frame::Overlong => self.fw.receive_overlong(now),
            }
            self.flush(&mut out);
            if self.after_command(before, &mut out) {
                break; // unplugged mid-stream: the rest is lost
            }
        }
        self.publish();
        out
    }

    /// A fault injected now.
    pub(super) fn inject(&mut self, f: Fault) -> Vec<Action> {
        let mut out = Vec::new();
        if let Some(rest) = self.faults.arm(f) {
            match rest {
                Fault::Disconnect { off, .. } => self.unplug(off, &mut out),
                other => super::arm_mechanical(&mut self.fw, other),
            }
        }
        self.publish();
        out
    }

    /// When the device next has something to do (real time), if ever on its own.
    pub(super) fn next_wake(&self) -> Option<Instant> {
        if let Some(t) = self.down_until {
            return Some(t);
        }
        let fw = self
            .fw
            .next_deadline()
            .and_then(|at| self.clock.real_at(at));
        let held = self.delayed.front().map(|(t, _)| *t);
        match (fw, held) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Plugged in again (the runner has a transport for the host again).
    pub(super) fn plugged_in(&mut self) {
        self.down_until = None;
        let mut p = self.lock();
        p.plug_ins += 1;
        drop(p);
        self.publish();
    }

    /// Trigger notifications and motion-armed disconnects; true if it unplugged.
    fn after_command(&mut self, before: ActionCounts, out: &mut Vec<Action>) -> bool {
        let after = self.fw.counts();
        if after.triggers > before.triggers {
            let state = super::sim_state(&self.fw, true);
            let ms = self.fw.mechanics().last_pulse_ms();
            let camera_fails = self.faults.camera_fails();
            let _ = self.triggers.send(TriggerPulse {
                state,
                ms,
                camera_fails,
            });
        }
        let motions = after.homes + after.moves;
        if motions > before.homes + before.moves {
            if let Some(off) = self
                .faults
                .disconnect_on_motion
                .take()
                .or_else(|| self.faults.random_disconnect())
            {
                // The OK went out first (flushed above); now pull the plug mid-motion.
                self.unplug(off, out);
                return true;
            }
        }
        false
    }

    /// Sends what the firmware produced through the link faults; releases held replies due.
    fn flush(&mut self, out: &mut Vec<Action>) {
        for line in self.fw.drain() {
            match self.faults.filter_tx(line.bytes, line.is_reply) {
                TxAction::Lose => tracing::debug!("sim: reply lost (fault)"),
                TxAction::Send(bytes, delay) if delay.is_zero() && self.delayed.is_empty() => {
                    out.push(Action::Write(bytes))
                }
                TxAction::Send(bytes, delay) => {
                    let at = Instant::now() + delay;
                    let at = self.delayed.back().map_or(at, |(t, _)| at.max(*t));
                    self.delayed.push_back((at, bytes));
                }
            }
        }
        let now = Instant::now();
        while self.delayed.front().is_some_and(|(t, _)| *t <= now) {
            if let Some((_, bytes)) = self.delayed.pop_front() {
                out.push(Action::Write(bytes));
            }
        }
    }

    /// Power lost with the cable: the firmware power-cycles, held lines are gone.
    fn unplug(&mut self, off: Duration, out: &mut Vec<Action>) {
        tracing::info!(off_ms = off.as_millis() as u64, "sim: unplugged");
        self.delayed.clear();
        self.acc.clear();
        let now = self.clock.now();
        self.fw.power_cycle(now);
        self.down_until = Some(Instant::now() + off);
        out.push(Action::Unplug);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Published> {
        self.published.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Publishes the state for the handle (after every change, so tests read it at once).
    pub(super) fn publish(&self) {
        let connected = self.down_until.is_none();
        let mut p = self.lock();
        p.state = super::sim_state(&self.fw, connected);
        p.status = self.fw.status();
        p.counts = self.fw.counts();
    }
}
