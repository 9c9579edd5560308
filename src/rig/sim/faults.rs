//! Fault injection for the simulated firmware: link faults (dropped bytes, flipped bits, delayed
//! or lost replies, a disconnect) applied by the runtime around the firmware, and mechanical
//! faults (stall, failed lamp, a misplaced end switch) armed in the mechanics.
//!
//! Faults come from CLI flags (`--fault SPEC`, parsed by [`Fault::from_str`]) or from the control
//! handle at run time. Randomness is a seeded xorshift, so a run is reproducible.

use std::str::FromStr;
use std::time::Duration;

use firmware_protocol::{Side, LAMPS};
use thiserror::Error;

use super::mechanics::StallMode;

/// The `--fault` forms, for `--help` and error messages.
pub const FAULT_HELP: &str = "\
drop:N          drop the next N bytes the rig receives
drop-p:P        drop each received byte with probability P (0..1)
flip:N          flip one bit in each of the next N replies the rig sends
flip-event:N    flip one bit in each of the next N events the rig sends
flip-p:P        flip one bit in any sent line with probability P
delay:MS[:N]    delay the next N replies (all, without N) by MS real milliseconds
lose:N          never send the next N replies
stall           the next MOVE stalls: FAULT STALL, it never completes
stall-silent    the next MOVE stops without any event (moving=1 forever)
disconnect:MS   when the next motion starts, unplug for MS real ms, then come back un-homed
disconnect-now:MS  unplug at once for MS real ms
disconnect-p:P:MS  when a motion starts, unplug with probability P for MS real ms
camera-fail-p:P each trigger pulse's camera fails (no frame) with probability P
lamp-fail:H     lamp H fails when next switched on (LAMP_FAIL, then ERR 10)
limit-max:DEG   the max end switch sits at DEG (a move beyond it hits LIMIT)
limit-min:DEG   the min end switch sits at DEG
seed:N          seed of the fault RNG (default 1); seed:auto draws one per simulator start
                (so that the simulators of successive scans do not repeat one another)";

/// One injectable fault.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// Drop the next N received bytes.
    DropNext(u32),
    /// Drop each received byte with this probability.
    DropProb(f64),
    /// Flip one bit in each of the next N reply lines.
    FlipReplies(u32),
    /// Flip one bit in each of the next N event lines.
    FlipEvents(u32),
    /// Flip one bit in any sent line with this probability.
    FlipProb(f64),
    /// Delay replies by `by`, for the next `count` replies (all when `None`).
    Delay {
        /// How long (real time).
        by: Duration,
        /// How many replies; `None`: until cleared.
        count: Option<u32>,
    },
    /// Never send the next N replies.
    Lose(u32),
    /// The next MOVE stalls.
    Stall(StallMode),
    /// Unplug the port for `off` (real time), now or when the next motion starts.
    Disconnect {
        /// How long the port is gone.
        off: Duration,
        /// Wait for the next HOME/MOVE to start (mid-motion unplug).
        on_motion: bool,
    },
    /// Each motion start unplugs with probability `p` for `off`.
    DisconnectProb {
        /// Probability per motion.
        p: f64,
        /// How long the port is gone.
        off: Duration,
    },
    /// The camera of each trigger pulse fails with this probability.
    CameraFailProb(f64),
    /// Lamp h fails when next switched on.
    LampFail(u8),
    /// An end switch at a given true angle.
    LimitSwitch {
        /// Which switch.
        side: Side,
        /// Where, in degrees.
        deg: f64,
    },
    /// Reseed the fault RNG.
    Seed(u64),
}

/// A `--fault` spec that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("bad fault spec '{spec}': {problem}; valid forms:\n{FAULT_HELP}")]
pub struct FaultSpecError {
    /// The text given.
    pub spec: String,
    /// What is wrong.
    pub problem: String,
}

impl FromStr for Fault {
    type Err = FaultSpecError;

    fn from_str(spec: &str) -> Result<Self, Self::Err> {
        let bad = |problem: &str| FaultSpecError {
            spec: spec.to_string(),
            problem: problem.to_string(),
        };
        let mut parts = spec.split(':');
        let kind = parts.next().unwrap_or("");
        let args: Vec<&str> = parts.collect();
        let arg = |i: usize| args.get(i).copied().ok_or_else(|| bad("missing argument"));
        let count = |s: &str| {
            s.parse::<u32>()
                .map_err(|_| bad("count must be an integer"))
        };
        let prob = |s: &str| match s.parse::<f64>() {
            Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
            _ => Err(bad("probability must be in 0..=1")),
        };
        let ms = |s: &str| {
            s.parse::<u64>()
                .map(Duration::from_millis)
                .map_err(|_| bad("milliseconds must be an integer"))
        };
        let deg = |s: &str| match s.parse::<f64>() {
            Ok(d) if d.is_finite() => Ok(d),
            _ => Err(bad("angle must be a finite number of degrees")),
        };
        let max_args = match kind {
            "stall" | "stall-silent" => 0,
            "delay" | "disconnect-p" => 2,
            _ => 1,
        };
        if args.len() > max_args {
            return Err(bad("too many ':' arguments"));
        }
        Ok(match kind {
            "drop" => Fault::DropNext(count(arg(0)?)?),
            "drop-p" => Fault::DropProb(prob(arg(0)?)?),
            "flip" => Fault::FlipReplies(count(arg(0)?)?),
            "flip-event" => Fault::FlipEvents(count(arg(0)?)?),
            "flip-p" => Fault::FlipProb(prob(arg(0)?)?),
            "delay" => Fault::Delay {
                by: ms(arg(0)?)?,
                count: args.get(1).map(|s| count(s)).transpose()?,
            },
            "lose" => Fault::Lose(count(arg(0)?)?),
            "stall" => Fault::Stall(StallMode::Fault),
            "stall-silent" => Fault::Stall(StallMode::Silent),
            "disconnect" => Fault::Disconnect {
                off: ms(arg(0)?)?,
                on_motion: true,
            },
            "disconnect-now" => Fault::Disconnect {
                off: ms(arg(0)?)?,
                on_motion: false,
            },
            "disconnect-p" => Fault::DisconnectProb {
                p: prob(arg(0)?)?,
                off: ms(arg(1)?)?,
            },
            "camera-fail-p" => Fault::CameraFailProb(prob(arg(0)?)?),
            "lamp-fail" => {
                let h: u8 = arg(0)?.parse().map_err(|_| bad("lamp must be 0..=5"))?;
                if h >= LAMPS {
                    return Err(bad("lamp must be 0..=5"));
                }
                Fault::LampFail(h)
            }
            "limit-max" => Fault::LimitSwitch {
                side: Side::Max,
                deg: deg(arg(0)?)?,
            },
            "limit-min" => Fault::LimitSwitch {
                side: Side::Min,
                deg: deg(arg(0)?)?,
            },
            "seed" if arg(0)? == "auto" => Fault::Seed(auto_seed()),
            "seed" => Fault::Seed(
                arg(0)?
                    .parse()
                    .map_err(|_| bad("seed must be an integer or auto"))?,
            ),
            _ => return Err(bad("unknown fault")),
        })
    }
}

/// A seed that differs per call and per process (`seed:auto`).
fn auto_seed() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static STARTS: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let n = STARTS.fetch_add(1, Ordering::Relaxed);
    (nanos ^ (u64::from(std::process::id()) << 32) ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15)) | 1
}

/// xorshift64*: small, seeded, good enough for fault dice.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed` (0 is replaced by a fixed odd constant).
    pub fn new(seed: u64) -> Self {
        Rng(if seed == 0 {
            0x9E37_79B9_7F4A_7C15
        } else {
            seed
        })
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x >> 12;
        x ^= x << 25;
        x ^= x >> 27;
        self.0 = x;
        x.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// What to do with one outgoing line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TxAction {
    /// Send these bytes after this (real) delay.
    Send(Vec<u8>, Duration),
    /// Do not send it.
    Lose,
}

/// The link-fault state the runtime consults for every byte and line.
#[derive(Debug, Clone)]
pub struct LinkFaults {
    rng: Rng,
    drop_next: u32,
    drop_p: f64,
    flip_replies: u32,
    flip_events: u32,
    flip_p: f64,
    delay: Option<(Duration, Option<u32>)>,
    lose: u32,
    /// A disconnect waiting for the next motion.
    pub disconnect_on_motion: Option<Duration>,
    /// Random disconnects at motion starts: (probability, outage).
    disconnect_p: Option<(f64, Duration)>,
    camera_fail_p: f64,
}

impl Default for LinkFaults {
    fn default() -> Self {
        LinkFaults {
            rng: Rng::new(1),
            drop_next: 0,
            drop_p: 0.0,
            flip_replies: 0,
            flip_events: 0,
            flip_p: 0.0,
            delay: None,
            lose: 0,
            disconnect_on_motion: None,
            disconnect_p: None,
            camera_fail_p: 0.0,
        }
    }
}

impl LinkFaults {
    /// Takes a link fault; returns the fault back if it is not a link fault (mechanical,
    /// or an immediate disconnect, which the runtime handles).
    pub fn arm(&mut self, fault: Fault) -> Option<Fault> {
        match fault {
            Fault::DropNext(n) => self.drop_next = self.drop_next.saturating_add(n),
            Fault::DropProb(p) => self.drop_p = p,
            Fault::FlipReplies(n) => self.flip_replies = self.flip_replies.saturating_add(n),
            Fault::FlipEvents(n) => self.flip_events = self.flip_events.saturating_add(n),
            Fault::FlipProb(p) => self.flip_p = p,
            Fault::Delay { by, count } => {
                self.delay = if by.is_zero() {
                    None
                } else {
                    Some((by, count))
                }
            }
            Fault::Lose(n) => self.lose = self.lose.saturating_add(n),
            Fault::Seed(s) => self.rng = Rng::new(s),
            Fault::Disconnect {
                off,
                on_motion: true,
            } => self.disconnect_on_motion = Some(off),
            Fault::DisconnectProb { p, off } => {
                self.disconnect_p = (p > 0.0).then_some((p, off));
            }
            Fault::CameraFailProb(p) => self.camera_fail_p = p,
            other => return Some(other),
        }
        None
    }

    /// A motion started: the outage of a random disconnect, if the dice say so.
    pub fn random_disconnect(&mut self) -> Option<Duration> {
        let (p, off) = self.disconnect_p?;
        (self.rng.unit() < p).then_some(off)
    }

    /// A trigger pulse fired: whether its camera fails.
    pub fn camera_fails(&mut self) -> bool {
        self.camera_fail_p > 0.0 && self.rng.unit() < self.camera_fail_p
    }

    /// Removes dropped bytes from what the host sent.
    pub fn filter_rx(&mut self, bytes: &mut Vec<u8>) {
        if self.drop_next == 0 && self.drop_p <= 0.0 {
            return;
        }
        let mut kept = Vec::with_capacity(bytes.len());
        for &b in bytes.iter() {
            if self.drop_next > 0 {
                self.drop_next -= 1;
                continue;
            }
            if self.drop_p > 0.0 && self.rng.unit() < self.drop_p {
                continue;
            }
            kept.push(b);
        }
        *bytes = kept;
    }

    /// Decides the fate of one outgoing line (with its LF).
    pub fn filter_tx(&mut self, mut line: Vec<u8>, is_reply: bool) -> TxAction {
        if is_reply && self.lose > 0 {
            self.lose -= 1;
            return TxAction::Lose;
        }
        let targeted = if is_reply {
            take_one(&mut self.flip_replies)
        } else {
            take_one(&mut self.flip_events)
        };
        if targeted || (self.flip_p > 0.0 && self.rng.unit() < self.flip_p) {
            // Flip a bit of a content byte (not the LF: the line must still end).
            let n = line.len().saturating_sub(1);
            if n > 0 {
                let i = self.rng.below(n);
                let bit = self.rng.below(7);
                line[i] ^= 1 << bit;
                // A flip that makes an LF would split the line; flip a different bit instead.
                if line[i] == b'\n' {
                    line[i] ^= (1 << bit) | 1;
                }
            }
        }
        let mut delay = Duration::ZERO;
        if is_reply {
            if let Some((by, count)) = self.delay.as_mut() {
                delay = *by;
                if let Some(c) = count.as_mut() {
                    *c = c.saturating_sub(1);
                    if *c == 0 {
                        self.delay = None;
                    }
                }
            }
        }
        TxAction::Send(line, delay)
    }
}

fn take_one(n: &mut u32) -> bool {
    if *n > 0 {
        *n -= 1;
        true
    } else {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_errors_name_the_problem() {
        assert_eq!("drop:3".parse::<Fault>(), Ok(Fault::DropNext(3)));
        assert_eq!(
            "delay:300:2".parse::<Fault>(),
            Ok(Fault::Delay {
                by: Duration::from_millis(300),
                count: Some(2)
            })
        );
        assert_eq!(
            "stall-silent".parse::<Fault>(),
            Ok(Fault::Stall(StallMode::Silent))
        );
        assert_eq!(
            "limit-max:165.25".parse::<Fault>(),
            Ok(Fault::LimitSwitch {
                side: Side::Max,
                deg: 165.25
            })
        );
        let e = "lamp-fail:6".parse::<Fault>().expect_err("bad lamp");
        assert!(e.to_string().contains("lamp must be 0..=5"), "{e}");
        let e = "drop-p:1.5".parse::<Fault>().expect_err("bad p");
        assert!(e.to_string().contains("probability"), "{e}");
        assert_eq!(
            "disconnect-p:0.1:300".parse::<Fault>(),
            Ok(Fault::DisconnectProb {
                p: 0.1,
                off: Duration::from_millis(300)
            })
        );
        assert_eq!(
            "camera-fail-p:0.5".parse::<Fault>(),
            Ok(Fault::CameraFailProb(0.5))
        );
        assert!("teleport".parse::<Fault>().is_err());
        assert!("stall:3".parse::<Fault>().is_err());
    }

    #[test]
    fn link_faults_apply_exactly_as_armed() {
        let mut f = LinkFaults::default();
        f.arm(Fault::DropNext(2));
        let mut b = b"4 HOME *E1\n".to_vec();
        f.filter_rx(&mut b);
        assert_eq!(b, b"HOME *E1\n");
        let mut b = b"ab".to_vec();
        f.filter_rx(&mut b);
        assert_eq!(b, b"ab");

        f.arm(Fault::FlipReplies(1));
        let line = b"4 OK HOME *1B\n".to_vec();
        match f.filter_tx(line.clone(), false) {
            TxAction::Send(l, d) => assert_eq!((l, d), (line.clone(), Duration::ZERO)),
            TxAction::Lose => panic!("event lost"),
        }
        match f.filter_tx(line.clone(), true) {
            TxAction::Send(l, _) => {
                let diff: u32 = l.iter().zip(&line).map(|(a, b)| (a ^ b).count_ones()).sum();
                assert_eq!(diff, 1, "exactly one bit flipped");
                assert_eq!(l.last(), Some(&b'\n'));
            }
            TxAction::Lose => panic!("reply lost"),
        }
        f.arm(Fault::Lose(1));
        f.arm(Fault::Delay {
            by: Duration::from_millis(5),
            count: Some(1),
        });
        assert_eq!(f.filter_tx(line.clone(), true), TxAction::Lose);
        assert_eq!(
            f.filter_tx(line.clone(), true),
            TxAction::Send(line.clone(), Duration::from_millis(5))
        );
        assert_eq!(
            f.filter_tx(line.clone(), true),
            TxAction::Send(line, Duration::ZERO)
        );
    }

    #[test]
    fn probabilistic_drop_is_seeded_and_near_its_rate() {
        let run = |seed| {
            let mut f = LinkFaults::default();
            f.arm(Fault::Seed(seed));
            f.arm(Fault::DropProb(0.25));
            let mut b = vec![b'x'; 10_000];
            f.filter_rx(&mut b);
            b.len()
        };
        assert_eq!(run(7), run(7));
        let kept = run(7) as f64 / 10_000.0;
        assert!((kept - 0.75).abs() < 0.02, "kept fraction {kept}");
    }
}
