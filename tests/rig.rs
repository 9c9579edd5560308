//! The driver against the simulated firmware through a real pseudo-terminal (the real
//! `serialport` crate on both ends), one test per injectable [`Fault`]: the driver recovers or
//! fails with a typed error, never hangs past its timeout, and never acts twice on one command
//! (the simulator's action counts).
//!
//! Pty pairs are created only through `btfrig::rig::pty::open_pair`, which serialises
//! `TTYPort::pair()` under a process-wide mutex, so these tests may run in parallel. Timing bounds
//! are generous (the machine is shared): they catch hangs, not jitter.

use std::time::{Duration, Instant};

use btfrig::rig::driver::{Rig, RigError, RigEvent, RigOptions};
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::firmware::ActionCounts;
use btfrig::rig::sim::mechanics::StallMode;
use btfrig::rig::sim::{SimHandle, SimOptions};
use firmware_protocol::{Millideg, Side};

/// Simulated seconds per real second for most tests.
const FAST: f64 = 20.0;
/// Upper bound for any single test step: a hang fails the test instead of blocking the suite.
const HANG: Duration = Duration::from_secs(20);
/// The protocol's host reply timeout and resend budget (PROTOCOL.md), as the driver defaults.
const REPLY: Duration = Duration::from_millis(firmware_protocol::HOST_REPLY_TIMEOUT_MS as u64);
const SENDS: u32 = firmware_protocol::HOST_MAX_RESENDS + 1;

fn sim(speedup: f64, faults: Vec<Fault>) -> SimOptions {
    SimOptions {
        speedup,
        start_angle_deg: Some(10.0),
        faults,
        seed: 3,
        ..SimOptions::default()
    }
}

async fn open(options: SimOptions) -> (Rig, SimHandle) {
    open_with(options, RigOptions::default()).await
}

async fn open_with(options: SimOptions, rig: RigOptions) -> (Rig, SimHandle) {
    let rig = within(Rig::open_sim(options, rig)).await.expect("open sim");
    let handle = rig.sim().expect("in-process simulator");
    (rig, handle)
}

/// Awaits `f`, failing the test if it takes longer than [`HANG`].
async fn within<F: std::future::Future>(f: F) -> F::Output {
    tokio::time::timeout(HANG, f)
        .await
        .expect("driver call hung past the test bound")
}

/// The simulator publishes its counters once per loop turn (≤ 5 ms); let it catch up.
async fn counts(h: &SimHandle) -> ActionCounts {
    tokio::time::sleep(Duration::from_millis(30)).await;
    h.counts()
}

fn deg(d: i32) -> Millideg {
    Millideg(d * 1000)
}

/// Waits for a `Reconnected` event (after a disconnect) and returns whether it re-homed.
async fn reconnected(rx: &mut tokio::sync::broadcast::Receiver<RigEvent>) -> bool {
    loop {
        match within(rx.recv()).await {
            Ok(RigEvent::Reconnected { homed }) => return homed,
            Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
            Err(e) => panic!("event stream ended: {e}"),
        }
    }
}

#[tokio::test]
async fn clean_link_acts_exactly_once_per_command() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    assert_eq!(within(rig.move_to(45.0)).await.expect("move"), deg(45));
    within(rig.lamp(2, true)).await.expect("lamp on");
    assert_eq!(within(rig.trigger(20)).await.expect("trig"), 1);
    within(rig.lamp(2, false)).await.expect("lamp off");
    let s = within(rig.status()).await.expect("stat");
    assert!(s.homed && !s.moving && s.lamp.is_none() && !s.estop && s.fault.is_none());
    assert_eq!(s.angle, deg(45));
    let c = counts(&h).await;
    assert_eq!(
        (c.hellos, c.homes, c.moves, c.lamp_on, c.lamp_off, c.triggers),
        (1, 1, 1, 1, 1, 1)
    );
    assert_eq!((c.replayed, c.checksum_errors, c.refused), (0, 0, 0));
    let st = rig.stats();
    assert_eq!((st.resends, st.timeouts, st.checksum_errors), (0, 0, 0));
}

/// Bytes lost on the way to the rig: the rig cannot verify the line (or never sees its end),
/// the driver resends the same line, and the command runs once.
#[tokio::test]
async fn dropped_bytes_are_resent_and_act_once() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let before = counts(&h).await;
    // Not 3 bytes of seq 4: CRC-8/SMBUS of "4 M" is 0 (init 0x00), so "OVE 20.000 *9F" still
    // verifies and gets `0 ERR 2 SYNTAX seq` (RigError::Protocol) instead of a resend; see the
    // report on the protocol's CRC initial value.
    for (i, n) in [1u32, 2, 5, 12].into_iter().enumerate() {
        h.inject(Fault::DropNext(n));
        let t = Instant::now();
        let target = 10 * (i as i32 + 1);
        assert_eq!(
            within(rig.move_to(f64::from(target))).await.expect("move"),
            deg(target),
            "drop {n}"
        );
        assert!(
            t.elapsed() < REPLY * SENDS + Duration::from_secs(2),
            "drop {n}"
        );
    }
    let c = counts(&h).await;
    assert_eq!(c.moves - before.moves, 4, "each MOVE acted on once");
    assert!(rig.stats().resends >= 4, "{:?}", rig.stats());
}

/// A corrupted reply: the driver resends with the same seq, the firmware answers from its
/// resend memory without acting again, for every command that acts.
#[tokio::test]
async fn flipped_replies_are_resent_and_replayed_not_reexecuted() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let before = counts(&h).await;
    h.inject(Fault::FlipReplies(1));
    assert_eq!(within(rig.move_to(30.0)).await.expect("move"), deg(30));
    h.inject(Fault::FlipReplies(1));
    within(rig.lamp(1, true)).await.expect("lamp on");
    h.inject(Fault::FlipReplies(1));
    assert_eq!(within(rig.trigger(30)).await.expect("trig"), 1);
    h.inject(Fault::FlipReplies(1));
    within(rig.lamp(1, false)).await.expect("lamp off");
    h.inject(Fault::FlipReplies(1));
    within(rig.home()).await.expect("home again");
    let c = counts(&h).await;
    assert_eq!(
        (
            c.moves - before.moves,
            c.lamp_on - before.lamp_on,
            c.triggers - before.triggers,
            c.lamp_off - before.lamp_off,
            c.homes - before.homes
        ),
        (1, 1, 1, 1, 1)
    );
    assert!(c.replayed - before.replayed >= 5, "{c:?}");
    assert!(rig.stats().checksum_errors >= 5, "{:?}", rig.stats());
}

/// A corrupted DONE event: the driver notices the lost event and asks STAT instead.
#[tokio::test]
async fn flipped_event_is_detected_and_motion_confirmed_by_status() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    h.inject(Fault::FlipEvents(1));
    let t = Instant::now();
    assert_eq!(within(rig.move_to(-60.0)).await.expect("move"), deg(-60));
    assert!(t.elapsed() < Duration::from_secs(3));
    assert!(rig.stats().events_lost >= 1, "{:?}", rig.stats());
    assert_eq!(counts(&h).await.moves, 1);
}

/// Random noise on both directions over a whole mini-session: every command succeeds and the
/// firmware acted exactly as often as commands were issued.
#[tokio::test]
async fn noisy_link_session_acts_once_per_command() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let before = counts(&h).await;
    h.inject(Fault::Seed(11));
    h.inject(Fault::DropProb(0.004));
    h.inject(Fault::FlipProb(0.04));
    let mut n = 0;
    for (i, a) in [-30.0, -15.0, 0.0, 15.0, 30.0, 45.0]
        .into_iter()
        .enumerate()
    {
        let lamp = (i % 3) as u8;
        within(rig.move_to(a)).await.expect("move");
        within(rig.lamp(lamp, true)).await.expect("lamp on");
        within(rig.trigger(10)).await.expect("trig");
        within(rig.lamp(lamp, false)).await.expect("lamp off");
        n += 1;
    }
    h.inject(Fault::DropProb(0.0));
    h.inject(Fault::FlipProb(0.0));
    let c = counts(&h).await;
    assert_eq!(
        (
            c.moves - before.moves,
            c.lamp_on - before.lamp_on,
            c.triggers - before.triggers,
            c.lamp_off - before.lamp_off
        ),
        (n, n, n, n),
        "stats {:?}",
        rig.stats()
    );
    assert_eq!(rig.stats().reconnects, 0);
}

/// A reply later than the reply timeout (but within the resend budget): the resend is answered
/// from memory, the late original is accepted, the replay is discarded as stale.
#[tokio::test]
async fn delayed_reply_within_budget_is_accepted_once() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let before = counts(&h).await;
    // Shorter than the reply timeout: no resend at all.
    h.inject(Fault::Delay {
        by: Duration::from_millis(100),
        count: Some(1),
    });
    within(rig.move_to(20.0)).await.expect("move");
    assert_eq!(rig.stats().resends, 0);
    // Longer than the reply timeout: resent, still one action.
    h.inject(Fault::Delay {
        by: REPLY * 2 + Duration::from_millis(100),
        count: Some(1),
    });
    let t = Instant::now();
    within(rig.move_to(40.0)).await.expect("move");
    assert!(t.elapsed() >= REPLY * 2, "{:?}", t.elapsed());
    assert!(t.elapsed() < REPLY * SENDS + Duration::from_secs(2));
    let c = counts(&h).await;
    assert_eq!(c.moves - before.moves, 2);
    assert!(c.replayed - before.replayed >= 2, "{c:?}");
    assert!(rig.stats().resends >= 2 && rig.stats().stale_replies >= 1);
}

/// Every reply far too late: the call fails with `Timeout` after the resend budget, not later;
/// the driver then reconnects on its own once replies flow again.
#[tokio::test]
async fn replies_later_than_every_resend_time_out_then_recover() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let mut events = rig.subscribe();
    h.inject(Fault::Delay {
        by: Duration::from_secs(3),
        count: None,
    });
    let t = Instant::now();
    let e = within(rig.status()).await.expect_err("no reply in time");
    let took = t.elapsed();
    assert!(
        matches!(e, RigError::Timeout { cmd: "STAT", attempts, .. } if attempts == SENDS),
        "{e}"
    );
    assert!(
        took >= REPLY * SENDS - Duration::from_millis(20),
        "{took:?}"
    );
    assert!(took < REPLY * SENDS + Duration::from_secs(2), "{took:?}");
    h.inject(Fault::Delay {
        by: Duration::ZERO,
        count: None,
    });
    assert!(reconnected(&mut events).await, "re-homed");
    within(rig.move_to(5.0)).await.expect("move after recovery");
    assert!(rig.stats().reconnects >= 1);
}

/// One lost reply: resend after the reply timeout, answered from memory.
#[tokio::test]
async fn lost_reply_is_resent_with_the_same_seq() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let before = counts(&h).await;
    h.inject(Fault::Lose(1));
    let t = Instant::now();
    within(rig.lamp(3, true)).await.expect("lamp");
    assert!(t.elapsed() >= REPLY - Duration::from_millis(20));
    assert!(t.elapsed() < REPLY * 2 + Duration::from_secs(1));
    h.inject(Fault::Lose(2));
    assert_eq!(within(rig.trigger(15)).await.expect("trig"), 1);
    let c = counts(&h).await;
    assert_eq!((c.lamp_on - before.lamp_on, c.triggers), (1, 1));
    assert_eq!(c.replayed - before.replayed, 3);
    assert_eq!(rig.stats().timeouts, 3);
}

/// All replies of a command lost: `Timeout` after exactly the resend budget; the firmware acted
/// once (the resends were replays); the driver reconnects, re-homes and goes on.
#[tokio::test]
async fn all_replies_lost_is_a_timeout_and_one_action() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let mut events = rig.subscribe();
    h.inject(Fault::Lose(SENDS));
    let t = Instant::now();
    let e = within(rig.move_to(90.0))
        .await
        .expect_err("all replies lost");
    let took = t.elapsed();
    assert!(
        matches!(e, RigError::Timeout { cmd: "MOVE", attempts, .. } if attempts == SENDS),
        "{e}"
    );
    assert!(took < REPLY * SENDS + Duration::from_secs(2), "{took:?}");
    assert!(reconnected(&mut events).await);
    let c = counts(&h).await;
    assert_eq!(c.moves, 1, "the resends did not move again");
    assert_eq!(c.replayed, SENDS - 1);
    assert_eq!(c.homes, 2, "re-homed after the link was declared lost");
    assert_eq!(within(rig.move_to(-20.0)).await.expect("move"), deg(-20));
}

/// A stall with a FAULT event: the move fails with a typed fault at once; commands are refused
/// until RESET; RESET + HOME recover.
#[tokio::test]
async fn stall_fault_is_typed_and_reset_recovers() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    h.inject(Fault::Stall(StallMode::Fault));
    let t = Instant::now();
    let e = within(rig.move_to(120.0)).await.expect_err("stall");
    assert!(
        matches!(
            e,
            RigError::Fault {
                name: "STALL",
                what: "MOVE",
                ..
            }
        ),
        "{e}"
    );
    assert!(t.elapsed() < Duration::from_secs(3));
    let e = within(rig.move_to(0.0)).await.expect_err("latched");
    assert!(matches!(e, RigError::Device { name: "FAULT", .. }), "{e}");
    within(rig.reset()).await.expect("reset");
    let e = within(rig.move_to(0.0)).await.expect_err("un-homed");
    assert!(
        matches!(
            e,
            RigError::Device {
                name: "NOT_HOMED",
                ..
            }
        ),
        "{e}"
    );
    within(rig.home()).await.expect("home");
    assert_eq!(within(rig.move_to(60.0)).await.expect("move"), deg(60));
    let c = counts(&h).await;
    assert_eq!((c.moves, c.homes, c.resets), (2, 2, 1));
}

/// A silent stall (moving forever, no event): the wait ends at the motion timeout computed from
/// HELLO, the driver stops the rig, and the error says what STAT showed.
#[tokio::test]
async fn silent_stall_times_out_at_the_motion_timeout_and_stops() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let caps = rig.capabilities().expect("caps");
    let limit = Duration::from_millis(u64::from(caps.move_timeout_ms(deg(0), deg(90))));
    h.inject(Fault::Stall(StallMode::Silent));
    let t = Instant::now();
    let e = within(rig.move_to(90.0)).await.expect_err("silent stall");
    let took = t.elapsed();
    match &e {
        RigError::NotCompleted { what, ms, state } => {
            assert_eq!((*what, u64::from(*ms)), ("MOVE", limit.as_millis() as u64));
            assert!(state.contains("moving=1"), "{state}");
        }
        other => panic!("expected NotCompleted, got {other}"),
    }
    assert!(
        took >= limit - Duration::from_millis(20),
        "{took:?} < {limit:?}"
    );
    assert!(took < limit + Duration::from_secs(2), "{took:?}");
    let c = counts(&h).await;
    assert_eq!((c.moves, c.stops), (1, 1), "stopped once, never re-moved");
    assert!(h.status().estop);
}

/// Unplugged mid-motion: the move fails with `Disconnected` at once; the driver reopens the
/// (re-created) port, says HELLO, re-homes, announces `Reconnected`; the move is not resent.
#[tokio::test]
async fn disconnect_mid_motion_reconnects_and_rehomes() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let mut events = rig.subscribe();
    let off = Duration::from_millis(300);
    h.inject(Fault::Disconnect {
        off,
        on_motion: true,
    });
    let t = Instant::now();
    let e = within(rig.move_to(150.0)).await.expect_err("unplugged");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
    assert!(t.elapsed() < Duration::from_secs(1), "{:?}", t.elapsed());
    // STOP while unplugged fails at once instead of waiting.
    let e = within(rig.stop()).await.expect_err("no link");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
    assert!(reconnected(&mut events).await, "re-homed");
    assert!(t.elapsed() >= off);
    assert!(
        t.elapsed() < off + Duration::from_secs(4),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(h.plug_ins(), 2);
    let c = counts(&h).await;
    assert_eq!((c.moves, c.homes, c.hellos), (1, 2, 2), "{c:?}");
    assert_eq!(rig.stats().reconnects, 1);
    assert!(h.state().homed);
    assert_eq!(within(rig.move_to(150.0)).await.expect("move"), deg(150));
}

/// Unplugged while idle, with a command issued during the outage: the command waits for the
/// reconnect and then runs once.
#[tokio::test]
async fn disconnect_when_idle_queues_commands_until_reconnected() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    let mut events = rig.subscribe();
    h.inject(Fault::Disconnect {
        off: Duration::from_millis(200),
        on_motion: false,
    });
    loop {
        if let RigEvent::Disconnected(_) = within(events.recv()).await.expect("event") {
            break;
        }
    }
    let t = Instant::now();
    let s = within(rig.status()).await.expect("stat after reconnect");
    assert!(s.homed, "status runs after the re-home");
    assert!(t.elapsed() < Duration::from_secs(4));
    let c = counts(&h).await;
    assert_eq!((c.homes, c.hellos, c.moves), (2, 2, 0));
}

/// The port never comes back: after `reconnect_for` the driver gives up and every command,
/// queued or new, fails with `Disconnected` instead of hanging.
#[tokio::test]
async fn permanent_disconnect_gives_up_after_reconnect_for() {
    let opts = RigOptions {
        reconnect_for: Duration::from_millis(400),
        backoff_max: Duration::from_millis(100),
        ..RigOptions::default()
    };
    let (rig, h) = open_with(sim(FAST, vec![]), opts).await;
    h.inject(Fault::Disconnect {
        off: Duration::from_secs(30),
        on_motion: false,
    });
    tokio::time::sleep(Duration::from_millis(50)).await;
    let t = Instant::now();
    let e = within(rig.status()).await.expect_err("gone");
    assert!(
        matches!(&e, RigError::Disconnected { reason } if reason.contains("gave up")),
        "{e}"
    );
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    let e = within(rig.home()).await.expect_err("still gone");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
}

/// A lamp that fails when switched on: typed `LampFailed`; switching it on again is refused
/// with `LAMP_FAILED`; another lamp works; RESET clears it.
#[tokio::test]
async fn failed_lamp_is_typed_and_reset_clears_it() {
    let (rig, h) = open(sim(FAST, vec![Fault::LampFail(4)])).await;
    within(rig.home()).await.expect("home");
    let e = within(rig.lamp(4, true)).await.expect_err("lamp fails");
    assert_eq!(e, RigError::LampFailed { height: 4 });
    let e = within(rig.lamp(4, true)).await.expect_err("failed lamp");
    assert!(
        matches!(
            e,
            RigError::Device {
                code: 10,
                name: "LAMP_FAILED",
                ..
            }
        ),
        "{e}"
    );
    within(rig.lamp(5, true)).await.expect("another lamp");
    within(rig.lamp(5, false)).await.expect("off");
    within(rig.reset()).await.expect("reset");
    within(rig.lamp(4, true)).await.expect("lamp 4 after reset");
    let c = counts(&h).await;
    assert_eq!(c.lamp_on, 3, "failed attempt, lamp 5, lamp 4 after reset");
}

/// An end switch inside the travel: the move ends with a typed `Limit` naming the side, the
/// rig is un-homed (MOVE refused), HOME recovers.
#[tokio::test]
async fn limit_switch_is_typed_and_home_recovers() {
    let (rig, h) = open(sim(
        FAST,
        vec![Fault::LimitSwitch {
            side: Side::Max,
            deg: 40.0,
        }],
    ))
    .await;
    within(rig.home()).await.expect("home");
    let t = Instant::now();
    let e = within(rig.move_to(80.0)).await.expect_err("limit");
    match e {
        RigError::Limit { side, angle, what } => {
            assert_eq!((side, what), ("max", "MOVE"));
            assert!((angle.0 - 40_000).abs() <= 2_000, "{angle}");
        }
        other => panic!("expected Limit, got {other}"),
    }
    assert!(t.elapsed() < Duration::from_secs(3));
    let e = within(rig.move_to(0.0)).await.expect_err("un-homed");
    assert!(
        matches!(
            e,
            RigError::Device {
                name: "NOT_HOMED",
                ..
            }
        ),
        "{e}"
    );
    within(rig.home()).await.expect("home");
    assert_eq!(within(rig.move_to(-40.0)).await.expect("move"), deg(-40));
    let h_min = Fault::LimitSwitch {
        side: Side::Min,
        deg: -50.0,
    };
    h.inject(h_min);
    let e = within(rig.move_to(-80.0)).await.expect_err("min limit");
    assert!(matches!(e, RigError::Limit { side: "min", .. }), "{e}");
    assert_eq!(counts(&h).await.moves, 3);
}

/// STOP during a long move: answered promptly, the move ends with `Stopped`, the arm halts
/// short of its target; RESET + HOME bring the rig back.
#[tokio::test]
async fn emergency_stop_during_a_long_move_returns_promptly() {
    // Slow clock: 170 degrees take several real seconds.
    let (rig, h) = open(sim(2.0, vec![])).await;
    within(rig.home()).await.expect("home");
    let mover = {
        let rig = rig.clone();
        tokio::spawn(async move {
            let t = Instant::now();
            (rig.move_to(170.0).await, t.elapsed())
        })
    };
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(h.state().moving);
    let t = Instant::now();
    within(rig.stop()).await.expect("stop");
    let stop_took = t.elapsed();
    assert!(stop_took < Duration::from_millis(500), "{stop_took:?}");
    let (r, took) = within(mover).await.expect("join");
    assert_eq!(r, Err(RigError::Stopped { what: "MOVE" }));
    assert!(took < Duration::from_secs(2), "{took:?}");
    let s = within(rig.status()).await.expect("stat");
    assert!(s.estop && !s.moving && s.angle.0 < 150_000, "{s:?}");
    let e = within(rig.move_to(0.0)).await.expect_err("estop latched");
    assert!(matches!(e, RigError::Device { name: "ESTOP", .. }), "{e}");
    within(rig.reset()).await.expect("reset");
    within(rig.home()).await.expect("home");
    let c = counts(&h).await;
    assert_eq!((c.moves, c.stops), (1, 1));
}

/// STOP jumps the queue: while a command waits for a resend (its reply lost) and others queue
/// behind it, STOP goes out at once and is answered first.
#[tokio::test]
async fn emergency_stop_overtakes_a_command_awaiting_its_reply() {
    let (rig, h) = open(sim(FAST, vec![])).await;
    within(rig.home()).await.expect("home");
    h.inject(Fault::Lose(1));
    let queued: Vec<_> = (0..3)
        .map(|i| {
            let rig = rig.clone();
            tokio::spawn(async move {
                if i == 0 {
                    rig.lamp(0, true).await
                } else {
                    rig.status().await.map(|_| ())
                }
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(40)).await;
    let t = Instant::now();
    within(rig.stop()).await.expect("stop");
    let took = t.elapsed();
    // Waiting behind the lamp would mean returning after its resend at REPLY (250 ms), i.e.
    // taking at least REPLY - 40 ms.
    assert!(
        took < REPLY - Duration::from_millis(50),
        "stop waited for the queue: {took:?}"
    );
    let mut done = Vec::new();
    for q in queued {
        done.push(within(q).await.expect("join"));
    }
    // The lamp was switched on before the STOP (its reply was lost; the resend gets the stored
    // OK) and the STOP switched it off again.
    assert!(done.iter().all(Result::is_ok), "{done:?}");
    let c = counts(&h).await;
    assert_eq!((c.lamp_on, c.stops), (1, 1));
    assert!(h.status().estop && h.status().lamp.is_none());
}

/// The faults an exchange's title calls for (mirrors the unit test in `rig::sim::firmware`,
/// which replays the same vectors against the firmware state machine without a pty).
fn vector_faults(title: &str) -> Vec<Fault> {
    if title.starts_with("motor stall") {
        vec![Fault::Stall(StallMode::Fault)]
    } else if title.starts_with("end-of-travel") {
        vec![Fault::LimitSwitch {
            side: Side::Max,
            deg: 165.25,
        }]
    } else if title.starts_with("a failed lamp") {
        vec![Fault::LampFail(4)]
    } else {
        Vec::new()
    }
}

/// Reads one LF-terminated line from `port`, advancing the simulator's manual clock while
/// nothing arrives (at most `max_sim` of simulated time).
fn read_line(
    port: &mut serialport::TTYPort,
    buf: &mut Vec<u8>,
    h: &SimHandle,
    max_sim: Duration,
) -> Option<String> {
    use std::io::Read as _;
    let mut advanced = Duration::ZERO;
    let mut first = true;
    loop {
        if let Some(end) = buf.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = buf.drain(..=end).collect();
            return Some(String::from_utf8_lossy(&line[..end]).into_owned());
        }
        // Whatever is already due arrives within real milliseconds; only then let time pass.
        let wait = if first { 15 } else { 3 };
        first = false;
        serialport::SerialPort::set_timeout(port, Duration::from_millis(wait)).expect("timeout");
        let mut chunk = [0u8; 256];
        match port.read(&mut chunk) {
            Ok(n) if n > 0 => {
                buf.extend_from_slice(&chunk[..n]);
                continue;
            }
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(e) => panic!("pty read: {e}"),
        }
        if advanced >= max_sim {
            return None;
        }
        // Coarse steps: only one line is ever pending here, so its content does not depend on
        // how late (in simulated time) it is read.
        h.advance(Duration::from_millis(50));
        advanced += Duration::from_millis(50);
    }
}

/// Every device-side golden exchange, byte for byte, through the simulator's runtime and a
/// real pty (the firmware unit test covers the state machine alone).
#[test]
fn golden_exchanges_replay_byte_for_byte_over_the_pty() {
    use firmware_protocol::vectors::{parse_exchanges, Step, EXCHANGES};
    use std::io::Write as _;
    let exchanges = parse_exchanges(EXCHANGES).expect("vectors parse");
    let mut replayed = 0;
    for ex in &exchanges {
        if ex.steps.iter().any(|s| matches!(s, Step::Tolerate { .. })) {
            continue; // a foreign device's lines: host-side only
        }
        let sim = btfrig::rig::sim::Simulator::start(SimOptions {
            faults: vector_faults(&ex.title),
            ..SimOptions::as_vectors_assume()
        })
        .expect("simulator");
        let h = sim.handle();
        let mut port = serialport::new(h.path().to_string_lossy(), 115_200)
            .exclusive(false)
            .timeout(Duration::from_millis(30))
            .open_native()
            .expect("open the pty");
        let mut buf = Vec::new();
        for step in &ex.steps {
            let want = match step {
                Step::Send(line) => {
                    port.write_all(format!("{line}\n").as_bytes())
                        .expect("write");
                    continue;
                }
                Step::Reply(l) | Step::Event(l) => l,
                Step::Tolerate { .. } => unreachable!(),
            };
            let got = read_line(&mut port, &mut buf, &h, Duration::from_secs(60))
                .unwrap_or_else(|| panic!("{}: nothing sent, expected {want}", ex.title));
            assert_eq!(&got, want, "{}", ex.title);
        }
        let extra = read_line(&mut port, &mut buf, &h, Duration::from_secs(1));
        assert_eq!(extra, None, "{}: unexpected line", ex.title);
        replayed += 1;
    }
    assert_eq!(
        replayed,
        exchanges.len() - 1,
        "all device-side exchanges ran"
    );
}

/// KNOWN PROTOCOL WEAKNESS, kept as a failing check: the checksum is CRC-8/SMBUS with initial
/// value 0, so a dropped prefix whose CRC is 0 ("423", "434", "544", "553") is invisible.
/// "4235 TRIG 10" losing its first 3 bytes verifies as "5 TRIG 10" (seq 5): the rig fires, its
/// reply (seq 5) is stale to the host, the host resends seq 4235, and the rig fires again.
/// Un-ignore when the protocol's CRC gets a non-zero initial value (or the seq is otherwise
/// bound to the line).
#[test]
#[ignore = "protocol bug: CRC-8 init 0 lets a dropped zero-CRC prefix pass; see the note above"]
fn dropped_zero_crc_prefix_must_not_fire_twice() {
    use std::io::Write as _;
    let sim = btfrig::rig::sim::Simulator::start(sim(FAST, vec![])).expect("simulator");
    let h = sim.handle();
    let mut port = serialport::new(h.path().to_string_lossy(), 115_200)
        .exclusive(false)
        .timeout(Duration::from_millis(300))
        .open_native()
        .expect("open the pty");
    let hello = firmware_protocol::seal_line("1 HELLO 1");
    port.write_all(format!("{hello}\n").as_bytes())
        .expect("write");
    std::thread::sleep(Duration::from_millis(100));
    let trig = format!("{}\n", firmware_protocol::seal_line("4235 TRIG 10"));
    h.inject(Fault::DropNext(3));
    std::thread::sleep(Duration::from_millis(20));
    port.write_all(trig.as_bytes()).expect("write");
    std::thread::sleep(Duration::from_millis(100));
    // The host saw no reply for seq 4235 and resends the same line.
    port.write_all(trig.as_bytes()).expect("write");
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(h.counts().triggers, 1, "one TRIG command fired twice");
}
