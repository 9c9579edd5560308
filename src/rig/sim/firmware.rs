//! The simulated firmware's protocol state machine: decodes host lines with `firmware_protocol`,
//! answers them per PROTOCOL.md (HELLO first and negotiating protocol 1 or 2, resend memory of
//! the last 8 seqs, STOP at any time, numbered errors), drives the [`Mechanics`] and turns what
//! they do into events, every line sealed with the checksum the session agreed.
//!
//! No I/O and no clock of its own: the runtime passes the simulated time to every call and
//! collects [`Outgoing`] lines with [`Firmware::drain`]. [`ActionCounts`] records what the rig
//! actually *did*, so tests can prove a resent command was not acted on twice.

use std::collections::VecDeque;
use std::time::Duration;

use firmware_protocol::{
    Capabilities, Checksum, Command, DeviceLine, ErrorCode, ErrorReply, Event, EventKind,
    FaultCode, Lookup, Motion, OkBody, ReplayCache, Reply, Request, Status, MAX_DEVICE_LINE,
    PROTO_OLDEST,
};

use super::mechanics::{MechEvent, Mechanics, MotionKind};

/// A line for the host, LF included.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outgoing {
    /// Reply (subject to reply faults) or event.
    pub is_reply: bool,
    /// The bytes, ending in LF.
    pub bytes: Vec<u8>,
}

/// What the firmware acted on (replays from the resend memory are not actions).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ActionCounts {
    /// Lines framed (including malformed and empty ones).
    pub lines: u64,
    /// HELLOs executed.
    pub hellos: u32,
    /// HOME motions started.
    pub homes: u32,
    /// MOVE motions started.
    pub moves: u32,
    /// Lamps switched on (a repeated ON of the lit lamp is not a switch).
    pub lamp_on: u32,
    /// Lamps switched off (OFF of a lamp that was lit).
    pub lamp_off: u32,
    /// Trigger pulses fired.
    pub triggers: u32,
    /// STOPs executed.
    pub stops: u32,
    /// RESETs executed.
    pub resets: u32,
    /// STATs answered (not from memory).
    pub stats: u32,
    /// Requests answered byte for byte from the resend memory.
    pub replayed: u32,
    /// Lines answered `0 ERR 1 CHECKSUM`.
    pub checksum_errors: u32,
    /// Commands refused with an ERR (decode errors included).
    pub refused: u32,
}

/// A TRIG whose reply waits for the pulse end.
#[derive(Debug, Clone)]
struct PendingTrig {
    seq: u16,
    line: Vec<u8>,
}

/// The firmware.
#[derive(Debug, Clone)]
pub struct Firmware {
    /// What HELLO reports (`proto` is the newest protocol it speaks).
    caps: Capabilities,
    mech: Mechanics,
    replay: ReplayCache,
    /// A HELLO of a version we speak since power-on.
    hello: bool,
    /// The session's checksum: CRC-8 until a HELLO agrees on protocol 2.
    checksum: Checksum,
    estop: bool,
    fault: Option<FaultCode>,
    /// Next event seq.
    evseq: u16,
    /// The TRIG being pulsed.
    trig: Option<PendingTrig>,
    /// Lines that arrived during a pulse (a real firmware reads them after it).
    held: VecDeque<Vec<u8>>,
    out: Vec<Outgoing>,
    counts: ActionCounts,
    /// Simulated time of the last call.
    now: Duration,
    /// A lamp that failed on this command's ON: its LAMP_FAIL follows the OK.
    fail_event_after_reply: Option<u8>,
}

impl Firmware {
    /// A freshly powered-on firmware with these capabilities and mechanics.
    pub fn new(caps: Capabilities, mech: Mechanics) -> Self {
        Firmware {
            caps,
            mech,
            replay: ReplayCache::new(),
            hello: false,
            checksum: Checksum::Crc8,
            estop: false,
            fault: None,
            evseq: 1,
            trig: None,
            held: VecDeque::new(),
            out: Vec::new(),
            counts: ActionCounts::default(),
            now: Duration::ZERO,
            fail_event_after_reply: None,
        }
    }

    /// The mechanics (read only).
    pub fn mechanics(&self) -> &Mechanics {
        &self.mech
    }

    /// The mechanics, to arm faults.
    pub fn mechanics_mut(&mut self) -> &mut Mechanics {
        &mut self.mech
    }

    /// What the firmware did so far.
    pub fn counts(&self) -> ActionCounts {
        self.counts
    }

    /// The capabilities HELLO reports.
    pub fn capabilities(&self) -> &Capabilities {
        &self.caps
    }

    /// The STAT body now.
    pub fn status(&self) -> Status {
        Status {
            angle: self.mech.reported_angle(),
            homed: self.mech.homed(),
            moving: self.mech.moving(),
            lamp: self.mech.lamp(),
            ready: self.mech.lamp_ready(),
            estop: self.estop,
            fault: self.fault,
            trig: self.mech.triggers(),
        }
    }

    /// Lines produced since the last call.
    pub fn drain(&mut self) -> Vec<Outgoing> {
        std::mem::take(&mut self.out)
    }

    /// When `step` next has work (simulated time).
    pub fn next_deadline(&self) -> Option<Duration> {
        self.mech.next_deadline()
    }

    /// Power lost and back (a USB unplug that resets the board): everything but the arm's
    /// physical position and the armed faults is forgotten. The action counters are
    /// instrumentation, not firmware state: they keep counting.
    pub fn power_cycle(&mut self, now: Duration) {
        self.now = now.max(self.now);
        self.mech.power_cycle(self.now);
        self.replay.clear();
        self.hello = false;
        self.checksum = Checksum::Crc8;
        self.estop = false;
        self.fault = None;
        self.evseq = 1;
        self.trig = None;
        self.held.clear();
        self.out.clear();
    }

    /// Advances the mechanics to `now`: emits events and the reply of a finished pulse, then
    /// takes lines held during the pulse.
    pub fn step(&mut self, now: Duration) {
        self.now = now.max(self.now);
        for ev in self.mech.step(self.now) {
            self.mech_event(ev);
        }
        while self.trig.is_none() {
            let Some(line) = self.held.pop_front() else {
                break;
            };
            self.handle(&line);
        }
    }

    fn mech_event(&mut self, ev: MechEvent) {
        let kind = match ev {
            MechEvent::Done { kind, angle } => EventKind::Done {
                motion: match kind {
                    MotionKind::Home => Motion::Home,
                    MotionKind::Move => Motion::Move,
                },
                angle,
            },
            MechEvent::Limit { side, angle } => EventKind::Limit { side, angle },
            MechEvent::Stalled => {
                self.fault = Some(FaultCode::Stall);
                EventKind::Fault {
                    fault: FaultCode::Stall,
                }
            }
            MechEvent::LampReady { height } => EventKind::LampReady { height },
            MechEvent::LampFailed { height } => EventKind::LampFail { height },
            MechEvent::PulseEnded { count } => {
                if let Some(p) = self.trig.take() {
                    let reply = Reply {
                        seq: p.seq,
                        result: Ok(OkBody::Trigger { count }),
                    };
                    self.reply_remembered(p.seq, &p.line, reply);
                }
                return;
            }
        };
        self.event(kind);
    }

    fn event(&mut self, kind: EventKind) {
        let ev = Event {
            seq: self.evseq,
            kind,
        };
        self.evseq = firmware_protocol::next_seq(self.evseq);
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        if let Ok(n) = DeviceLine::Event(ev).encode_as(&mut buf, self.checksum) {
            self.out.push(Outgoing {
                is_reply: false,
                bytes: buf[..n].to_vec(),
            });
        }
    }

    fn encode_reply(reply: &Reply, checksum: Checksum) -> Vec<u8> {
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        match reply.encode_as(&mut buf, checksum) {
            Ok(n) => buf[..n].to_vec(),
            // Cannot happen for replies we build; answer something verifiable rather than panic.
            Err(_) => {
                firmware_protocol::seal_line_as(&format!("{} ERR 2 SYNTAX", reply.seq), checksum)
                    .into_bytes()
                    .into_iter()
                    .chain(std::iter::once(b'\n'))
                    .collect()
            }
        }
    }

    fn reply_plain(&mut self, reply: Reply) {
        if reply.result.is_err() {
            self.counts.refused += 1;
        }
        let bytes = Self::encode_reply(&reply, self.checksum);
        self.out.push(Outgoing {
            is_reply: true,
            bytes,
        });
    }

    fn reply_remembered(&mut self, seq: u16, line: &[u8], reply: Reply) {
        if reply.result.is_err() {
            self.counts.refused += 1;
        }
        let bytes = Self::encode_reply(&reply, self.checksum);
        self.replay.store(seq, line, &bytes);
        self.out.push(Outgoing {
            is_reply: true,
            bytes,
        });
    }

    /// A line longer than the receive buffer ended.
    pub fn receive_overlong(&mut self, now: Duration) {
        self.step(now);
        self.counts.lines += 1;
        self.counts.checksum_errors += 1;
        self.reply_plain(Reply {
            seq: 0,
            result: Err(ErrorReply::new(ErrorCode::Checksum)),
        });
    }

    /// One line from the host (without LF).
    pub fn receive(&mut self, now: Duration, line: &[u8]) {
        self.step(now);
        self.counts.lines += 1;
        if self.trig.is_some() {
            // Only STOP interrupts a pulse; everything else waits for its end.
            if matches!(
                Request::decode_in_session(line, self.checksum),
                Ok(Request {
                    command: Command::Stop,
                    ..
                })
            ) {
                self.handle(line);
            } else {
                self.held.push_back(line.to_vec());
            }
            return;
        }
        self.handle(line);
    }

    fn handle(&mut self, line: &[u8]) {
        let req = match Request::decode_in_session(line, self.checksum) {
            Ok(r) => r,
            Err(e) => {
                let Some(reply) = e.reply() else {
                    return; // empty line
                };
                if reply.seq == 0 {
                    if e.error_code() == Some(ErrorCode::Checksum) {
                        self.counts.checksum_errors += 1;
                    }
                    self.reply_plain(reply);
                } else {
                    self.reply_remembered(reply.seq, line, reply);
                }
                return;
            }
        };
        let seq = req.seq;
        if let Command::Hello { proto } = req.command {
            self.counts.hellos += 1;
            self.replay.clear();
            let newest = self.caps.proto;
            let result = if (PROTO_OLDEST..=newest).contains(&proto) {
                // The OK is sealed with the agreed protocol's checksum, and so is all that follows.
                self.hello = true;
                self.checksum = Checksum::for_proto(proto);
                let mut caps = self.caps;
                caps.proto = proto;
                Ok(OkBody::Hello(caps))
            } else {
                // An ERR to a HELLO goes out in CRC-8, so that a host of any version reads it.
                let reply = Reply {
                    seq,
                    result: Err(ErrorReply::version(newest)),
                };
                self.counts.refused += 1;
                let bytes = Self::encode_reply(&reply, Checksum::Crc8);
                self.replay.store(seq, line, &bytes);
                self.out.push(Outgoing {
                    is_reply: true,
                    bytes,
                });
                return;
            };
            return self.reply_remembered(seq, line, Reply { seq, result });
        }
        match self.replay.lookup(seq, line) {
            Lookup::Repeat(bytes) => {
                let bytes = bytes.to_vec();
                self.counts.replayed += 1;
                self.out.push(Outgoing {
                    is_reply: true,
                    bytes,
                });
                return;
            }
            Lookup::Reused | Lookup::Stale => {
                return self.reply_plain(Reply {
                    seq,
                    result: Err(ErrorReply::new(ErrorCode::SeqReused)),
                });
            }
            Lookup::New => {}
        }
        if !self.hello {
            return self.reply_remembered(
                seq,
                line,
                Reply {
                    seq,
                    result: Err(ErrorReply::new(ErrorCode::NoHello)),
                },
            );
        }
        match self.execute(req.command) {
            Some(result) => {
                self.reply_remembered(seq, line, Reply { seq, result });
                if let Some(height) = self.fail_event_after_reply.take() {
                    self.event(EventKind::LampFail { height });
                }
            }
            None => {
                self.trig = Some(PendingTrig {
                    seq,
                    line: line.to_vec(),
                })
            }
        }
    }

    /// Runs a command; `None` means the reply is deferred (TRIG, until the pulse ends).
    fn execute(&mut self, command: Command) -> Option<Result<OkBody, ErrorReply>> {
        let now = self.now;
        let err = |c: ErrorCode| Some(Err(ErrorReply::new(c)));
        // Checks in PROTOCOL.md order: estop and a latched fault come before homing and busy.
        let blocked = |fw: &Self| {
            if fw.estop {
                Some(ErrorCode::Estop)
            } else if fw.fault.is_some() {
                Some(ErrorCode::Fault)
            } else {
                None
            }
        };
        match command {
            Command::Hello { .. } => None, // handled before the resend memory
            Command::Home => {
                if let Some(c) = blocked(self) {
                    return err(c);
                }
                if self.mech.moving() {
                    return err(ErrorCode::Busy);
                }
                self.mech.start_home(now);
                self.counts.homes += 1;
                Some(Ok(OkBody::Home))
            }
            Command::Move { angle } => {
                if let Some(c) = blocked(self) {
                    return err(c);
                }
                if !self.mech.homed() {
                    return err(ErrorCode::NotHomed);
                }
                if self.mech.moving() {
                    return err(ErrorCode::Busy);
                }
                let (min, max) = self.mech.limits();
                if angle < min || angle > max {
                    return err(ErrorCode::Limit);
                }
                self.mech.start_move(now, angle);
                self.counts.moves += 1;
                Some(Ok(OkBody::Move))
            }
            Command::Lamp { height, on: true } => {
                if self.estop {
                    return err(ErrorCode::Estop);
                }
                match self.mech.lamp() {
                    Some(h) if h != height => return err(ErrorCode::LampBusy),
                    _ => {}
                }
                if self.mech.lamp_failed(height) {
                    return err(ErrorCode::LampFailed);
                }
                let was_lit = self.mech.lamp() == Some(height);
                if self.mech.lamp_on(now, height) {
                    if !was_lit {
                        self.counts.lamp_on += 1;
                    }
                } else {
                    self.counts.lamp_on += 1;
                    // Reply first, then the failure event.
                    let reply = Some(Ok(OkBody::Lamp));
                    self.fail_event_after_reply = Some(height);
                    return reply;
                }
                Some(Ok(OkBody::Lamp))
            }
            Command::Lamp { height, on: false } => {
                if self.mech.lamp() == Some(height) {
                    self.counts.lamp_off += 1;
                }
                self.mech.lamp_off(height);
                Some(Ok(OkBody::Lamp))
            }
            Command::Trigger { ms } => {
                if self.estop {
                    return err(ErrorCode::Estop);
                }
                self.mech.trigger(now, ms);
                self.counts.triggers += 1;
                None
            }
            Command::Status => {
                self.counts.stats += 1;
                Some(Ok(OkBody::Status(self.status())))
            }
            Command::Stop => {
                self.counts.stops += 1;
                self.mech.halt(now);
                self.mech.lamps_off();
                self.estop = true;
                Some(Ok(OkBody::Stop))
            }
            Command::Reset => {
                self.counts.resets += 1;
                self.mech.reset(now);
                self.estop = false;
                self.fault = None;
                Some(Ok(OkBody::Reset))
            }
        }
    }
}

/// Replays the golden exchanges against a firmware on a manual clock. Shared by the unit test
/// and the pty integration test's setup.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::sim::faults::Fault;
    use crate::rig::sim::mechanics::StallMode;
    use crate::rig::sim::SimOptions;
    use firmware_protocol::vectors::{
        parse_exchanges, parse_malformed, Direction, Step, EXCHANGES, EXCHANGES_V2,
    };

    /// The faults an exchange's title calls for.
    pub(crate) fn faults_for(title: &str) -> Vec<Fault> {
        if title.starts_with("motor stall") {
            vec![Fault::Stall(StallMode::Fault)]
        } else if title.starts_with("end-of-travel") {
            vec![Fault::LimitSwitch {
                side: firmware_protocol::Side::Max,
                deg: 165.25,
            }]
        } else if title.starts_with("a failed lamp") {
            vec![Fault::LampFail(4)]
        } else {
            Vec::new()
        }
    }

    fn firmware_for(title: &str) -> Firmware {
        firmware_speaking(title, firmware_protocol::PROTO_VERSION)
    }

    fn firmware_speaking(title: &str, protocol: u16) -> Firmware {
        let mut fw = SimOptions {
            protocol,
            ..SimOptions::as_vectors_assume()
        }
        .build_firmware()
        .expect("vector firmware");
        for f in faults_for(title) {
            let m = fw.mechanics_mut();
            match f {
                Fault::Stall(mode) => m.arm_stall(mode),
                Fault::LimitSwitch { side, deg } => m.set_switch(side, deg),
                Fault::LampFail(h) => m.arm_lamp_fail(h),
                _ => {}
            }
        }
        fw
    }

    /// Replays every device-side exchange of `text` against a firmware speaking up to
    /// `protocol`, skipping the titles `skip` names; returns how many ran.
    fn replay_vectors(text: &str, protocol: u16, skip: impl Fn(&str) -> bool) -> usize {
        let exchanges = parse_exchanges(text).expect("vectors parse");
        let mut replayed = 0;
        for ex in &exchanges {
            if ex.steps.iter().any(|s| matches!(s, Step::Tolerate { .. })) || skip(&ex.title) {
                continue; // a foreign device's lines: host-side only
            }
            let mut fw = firmware_speaking(&ex.title, protocol);
            let mut now = Duration::ZERO;
            let mut pending: VecDeque<Outgoing> = VecDeque::new();
            for step in &ex.steps {
                let (want, is_reply) = match step {
                    Step::Send(line) => {
                        fw.receive(now, line.as_bytes());
                        pending.extend(fw.drain());
                        continue;
                    }
                    Step::Reply(l) => (l, true),
                    Step::Event(l) => (l, false),
                    Step::Tolerate { .. } => unreachable!(),
                };
                // Let simulated time pass (10 ms steps, at most 60 s) until a line comes out.
                let mut waited = Duration::ZERO;
                while pending.is_empty() && waited < Duration::from_secs(60) {
                    now += Duration::from_millis(10);
                    waited += Duration::from_millis(10);
                    fw.step(now);
                    pending.extend(fw.drain());
                }
                let got = pending
                    .pop_front()
                    .unwrap_or_else(|| panic!("{}: nothing sent, expected {want}", ex.title));
                assert_eq!(
                    String::from_utf8_lossy(&got.bytes),
                    format!("{want}\n"),
                    "{}",
                    ex.title
                );
                assert_eq!(got.is_reply, is_reply, "{}: {want}", ex.title);
            }
            // Nothing further is sent, even after a long while.
            fw.step(now + Duration::from_secs(60));
            let extra = fw.drain();
            assert!(extra.is_empty(), "{}: unexpected {extra:?}", ex.title);
            replayed += 1;
        }
        replayed
    }

    #[test]
    fn golden_exchanges_replay_byte_for_byte() {
        let all = parse_exchanges(EXCHANGES).expect("parse").len();
        // A protocol-1 firmware: every device-side exchange (one is host-side only).
        assert_eq!(replay_vectors(EXCHANGES, 1, |_| false), all - 1);
        // The protocol-2 firmware still speaks protocol 1 to a host asking for it; only the
        // version-mismatch exchange (a protocol-1-only device) differs.
        let mismatch = |t: &str| t.starts_with("protocol version mismatch");
        assert_eq!(replay_vectors(EXCHANGES, 2, mismatch), all - 2);
        let v2 = parse_exchanges(EXCHANGES_V2).expect("parse").len();
        assert_eq!(replay_vectors(EXCHANGES_V2, 2, |_| false), v2);
    }

    #[test]
    fn malformed_requests_get_their_replies_and_no_action() {
        let mut fw = firmware_for("");
        fw.receive(Duration::ZERO, b"1 HELLO 1 *1E");
        fw.drain();
        let before = fw.counts();
        for m in parse_malformed(firmware_protocol::vectors::MALFORMED).expect("parse") {
            if m.direction != Direction::Request {
                continue;
            }
            fw.receive(Duration::ZERO, &m.raw);
            let out = fw.drain();
            let got: Vec<String> = out
                .iter()
                .map(|o| String::from_utf8_lossy(&o.bytes).trim_end().to_string())
                .collect();
            let want: Vec<String> = m.reply.iter().cloned().collect();
            assert_eq!(got, want, "{}", m.title);
        }
        let after = fw.counts();
        assert_eq!(
            (after.homes, after.moves, after.lamp_on, after.triggers),
            (before.homes, before.moves, before.lamp_on, before.triggers),
            "malformed lines must not act"
        );
    }

    #[test]
    fn resent_trig_during_its_pulse_fires_once() {
        let mut fw = firmware_for("");
        fw.receive(Duration::ZERO, b"1 HELLO 1 *1E");
        fw.drain();
        let t = firmware_protocol::seal_line("2 TRIG 100");
        fw.receive(Duration::from_millis(1), t.as_bytes());
        // The host timed out and resends while the pulse still runs; STOP goes through.
        fw.receive(Duration::from_millis(50), t.as_bytes());
        fw.receive(
            Duration::from_millis(60),
            firmware_protocol::seal_line("3 STOP").as_bytes(),
        );
        let early = fw.drain();
        assert_eq!(early.len(), 1, "only the STOP answered during the pulse");
        fw.step(Duration::from_millis(200));
        let late = fw.drain();
        assert_eq!(late.len(), 2, "TRIG reply, then the replay of it");
        assert_eq!(late[0].bytes, late[1].bytes);
        assert_eq!(fw.counts().triggers, 1);
        assert_eq!(fw.counts().replayed, 1);
    }
}
