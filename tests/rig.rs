//! The driver against the simulated firmware, one test per injectable [`Fault`]: the driver
//! recovers or fails with a typed error, never hangs past its timeout, and never acts twice on one
//! command (the simulator's action counts).
//!
//! Most tests run on the in-memory cable with tokio's clock paused (`start_paused`): the
//! simulated firmware is a task on the test's runtime, every reply timeout, resend, back-off and
//! motion happens in virtual time, and the order of events is fixed. So their time bounds are
//! exact, they need no sleeps, and a loaded machine cannot fail them. Three tests go through a
//! real pseudo-terminal (the `serialport` crate on both ends) to prove the serial path: a clean
//! session, an unplug mid-motion (a new pty behind the re-pointed symlink), and the golden
//! exchanges byte for byte. Pty pairs come from `btfrig::rig::pty::open_pair`, which serialises
//! `TTYPort::pair()`.

use std::time::Duration;

use btfrig::rig::driver::{Rig, RigError, RigEvent, RigOptions};
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::mechanics::StallMode;
use btfrig::rig::sim::{SimHandle, SimOptions};
use firmware_protocol::{Millideg, Side};
use tokio::time::Instant;

/// Upper bound for any single step. Virtual time on the paused clock (a hang fails at once);
/// real time for the pty tests.
const HANG: Duration = Duration::from_secs(300);
/// The protocol's host reply timeout and resend budget (PROTOCOL.md), as the driver defaults.
const REPLY: Duration = Duration::from_millis(firmware_protocol::HOST_REPLY_TIMEOUT_MS as u64);
const SENDS: u32 = firmware_protocol::HOST_MAX_RESENDS + 1;
/// Timer granularity of tokio (1 ms) plus the odd tick: the slack of an exact virtual bound.
const TICK: Duration = Duration::from_millis(5);

/// The simulated rig at real speed (time is free on the paused clock).
fn sim(faults: Vec<Fault>) -> SimOptions {
    SimOptions {
        speedup: 1.0,
        start_angle_deg: Some(10.0),
        faults,
        seed: 3,
        ..SimOptions::default()
    }
}

async fn open(faults: Vec<Fault>) -> (Rig, SimHandle) {
    open_with(sim(faults), RigOptions::default()).await
}

async fn open_with(options: SimOptions, rig: RigOptions) -> (Rig, SimHandle) {
    let rig = within(btfrig::rig::open_sim_in_memory(options, rig))
        .await
        .expect("open the in-memory sim");
    let handle = rig.sim().expect("in-process simulator");
    (rig, handle)
}

/// Awaits `f`, failing the test if it takes longer than [`HANG`].
async fn within<F: std::future::Future>(f: F) -> F::Output {
    tokio::time::timeout(HANG, f)
        .await
        .expect("driver call hung past the test bound")
}

fn deg(d: i32) -> Millideg {
    Millideg(d * 1000)
}

/// Real-speed motion time from HELLO's capabilities (the sim runs at speed-up 1).
fn motion(rig: &Rig, from: i32, to: i32) -> Duration {
    let caps = rig.capabilities().expect("caps");
    let d = (i64::from(to - from) * 1000).unsigned_abs() as u32;
    Duration::from_millis(u64::from(caps.motion_time_ms(d)))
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

/// Lets the other tasks run until `done` holds, without letting virtual time pass.
async fn until(mut done: impl FnMut() -> bool) {
    for _ in 0..10_000 {
        if done() {
            return;
        }
        tokio::task::yield_now().await;
    }
    panic!("condition never held");
}

#[tokio::test(start_paused = true)]
async fn clean_link_acts_exactly_once_per_command() {
    let (rig, h) = open(vec![]).await;
    assert_eq!(
        rig.capabilities().expect("caps").proto,
        2,
        "protocol 2 agreed"
    );
    within(rig.home()).await.expect("home");
    let t = Instant::now();
    assert_eq!(within(rig.move_to(45.0)).await.expect("move"), deg(45));
    let took = t.elapsed();
    let m = motion(&rig, 0, 45);
    assert!(took >= m - TICK && took <= m + TICK, "{took:?} vs {m:?}");
    within(rig.lamp(2, true)).await.expect("lamp on");
    assert_eq!(within(rig.trigger(20)).await.expect("trig"), 1);
    within(rig.lamp(2, false)).await.expect("lamp off");
    let s = within(rig.status()).await.expect("stat");
    assert!(s.homed && !s.moving && s.lamp.is_none() && !s.estop && s.fault.is_none());
    assert_eq!(s.angle, deg(45));
    let c = h.counts();
    assert_eq!(
        (c.hellos, c.homes, c.moves, c.lamp_on, c.lamp_off, c.triggers),
        (1, 1, 1, 1, 1, 1)
    );
    assert_eq!((c.replayed, c.checksum_errors, c.refused), (0, 0, 0));
    let st = rig.stats();
    assert_eq!((st.resends, st.timeouts, st.checksum_errors), (0, 0, 0));
}

/// A firmware that speaks only protocol 1 answers `HELLO 2` with VERSION; the driver asks again
/// for protocol 1 and works as before (CRC-8 lines).
#[tokio::test(start_paused = true)]
async fn a_protocol_1_firmware_is_spoken_to_in_protocol_1() {
    let (rig, h) = open_with(
        SimOptions {
            protocol: 1,
            ..sim(vec![])
        },
        RigOptions::default(),
    )
    .await;
    assert_eq!(rig.capabilities().expect("caps").proto, 1);
    within(rig.home()).await.expect("home");
    assert_eq!(within(rig.move_to(-20.0)).await.expect("move"), deg(-20));
    let c = h.counts();
    assert_eq!((c.hellos, c.refused, c.moves), (2, 1, 1), "{c:?}");
    assert_eq!(rig.stats().checksum_errors, 0);
    // A host configured for protocol 1 does not even ask for 2.
    let (rig, h) = open_with(
        sim(vec![]),
        RigOptions {
            protocol: 1,
            ..RigOptions::default()
        },
    )
    .await;
    assert_eq!(rig.capabilities().expect("caps").proto, 1);
    assert_eq!((h.counts().hellos, h.counts().refused), (1, 0));
}

/// Bytes lost on the way to the rig: the rig cannot verify the line (or never sees its end),
/// the driver resends the same line, and the command runs once.
#[tokio::test(start_paused = true)]
async fn dropped_bytes_are_resent_and_act_once() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let before = h.counts();
    for (i, n) in [1u32, 2, 3, 5, 12].into_iter().enumerate() {
        h.inject(Fault::DropNext(n));
        let t = Instant::now();
        let target = 10 * (i as i32 + 1);
        assert_eq!(
            within(rig.move_to(f64::from(target))).await.expect("move"),
            deg(target),
            "drop {n}"
        );
        let bound = REPLY * SENDS + motion(&rig, target - 10, target);
        assert!(t.elapsed() <= bound, "drop {n}: {:?}", t.elapsed());
    }
    let c = h.counts();
    assert_eq!(c.moves - before.moves, 5, "each MOVE acted on once");
    assert!(rig.stats().resends >= 5, "{:?}", rig.stats());
}

/// A corrupted reply: the driver resends with the same seq, the firmware answers from its
/// resend memory without acting again, for every command that acts.
#[tokio::test(start_paused = true)]
async fn flipped_replies_are_resent_and_replayed_not_reexecuted() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let before = h.counts();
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
    let c = h.counts();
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
    assert_eq!(c.replayed - before.replayed, 5, "{c:?}");
    assert_eq!(rig.stats().checksum_errors, 5, "{:?}", rig.stats());
}

/// A corrupted DONE event: the driver notices the lost event and asks STAT at once.
#[tokio::test(start_paused = true)]
async fn flipped_event_is_detected_and_motion_confirmed_by_status() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    h.inject(Fault::FlipEvents(1));
    let t = Instant::now();
    assert_eq!(within(rig.move_to(-60.0)).await.expect("move"), deg(-60));
    let m = motion(&rig, 0, -60);
    assert!(t.elapsed() <= m + TICK, "{:?} vs {m:?}", t.elapsed());
    assert_eq!(rig.stats().events_lost, 1, "{:?}", rig.stats());
    assert_eq!(h.counts().moves, 1);
}

/// Random noise on both directions over a whole mini-session: every command succeeds and the
/// firmware acted exactly as often as commands were issued.
#[tokio::test(start_paused = true)]
async fn noisy_link_session_acts_once_per_command() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let before = h.counts();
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
    let c = h.counts();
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
    assert!(rig.stats().checksum_errors > 0, "the noise was felt");
}

/// A reply later than the reply timeout (but within the resend budget): the resends are answered
/// from memory without acting; the device keeps its replies in order, so the replays follow the
/// late original, which is accepted, and are discarded as stale.
#[tokio::test(start_paused = true)]
async fn delayed_reply_within_budget_is_accepted_once() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let before = h.counts();
    // Shorter than the reply timeout: no resend at all.
    h.inject(Fault::Delay {
        by: Duration::from_millis(100),
        count: Some(1),
    });
    within(rig.move_to(20.0)).await.expect("move");
    assert_eq!(rig.stats().resends, 0);
    // Longer than the reply timeout: resent twice, the original arrives, one action.
    let delay = REPLY * 2 + Duration::from_millis(100);
    h.inject(Fault::Delay {
        by: delay,
        count: Some(1),
    });
    let t = Instant::now();
    within(rig.move_to(40.0)).await.expect("move");
    let took = t.elapsed();
    // The DONE is not delayed: the call ends at the later of the OK and the motion's end.
    let expected = delay.max(motion(&rig, 20, 40));
    assert!(
        took >= expected && took <= expected + TICK,
        "{took:?} vs {expected:?}"
    );
    let c = h.counts();
    assert_eq!(c.moves - before.moves, 2);
    assert_eq!(c.replayed - before.replayed, 2, "{c:?}");
    assert_eq!((rig.stats().resends, rig.stats().stale_replies), (2, 2));
}

/// Every reply far too late: the call fails with `Timeout` after exactly the resend budget; the
/// driver then reconnects on its own once replies flow again.
#[tokio::test(start_paused = true)]
async fn replies_later_than_every_resend_time_out_then_recover() {
    let (rig, h) = open(vec![]).await;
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
        took >= REPLY * SENDS && took <= REPLY * SENDS + TICK,
        "{took:?}"
    );
    h.inject(Fault::Delay {
        by: Duration::ZERO,
        count: None,
    });
    assert!(reconnected(&mut events).await, "re-homed");
    within(rig.move_to(5.0)).await.expect("move after recovery");
    assert_eq!(rig.stats().reconnects, 1);
}

/// One lost reply: resend after the reply timeout, answered from memory.
#[tokio::test(start_paused = true)]
async fn lost_reply_is_resent_with_the_same_seq() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let before = h.counts();
    h.inject(Fault::Lose(1));
    let t = Instant::now();
    within(rig.lamp(3, true)).await.expect("lamp");
    // The resend's OK comes at REPLY; LAMP_READY at the warm-up's end, whichever is later.
    let warmup = Duration::from_millis(u64::from(rig.capabilities().expect("caps").warmup_ms));
    let expected = REPLY.max(warmup);
    assert!(
        t.elapsed() >= expected && t.elapsed() <= expected + TICK,
        "{:?}",
        t.elapsed()
    );
    h.inject(Fault::Lose(2));
    assert_eq!(within(rig.trigger(15)).await.expect("trig"), 1);
    let c = h.counts();
    assert_eq!((c.lamp_on - before.lamp_on, c.triggers), (1, 1));
    assert_eq!(c.replayed - before.replayed, 3);
    assert_eq!(rig.stats().timeouts, 3);
}

/// All replies of a command lost: `Timeout` after exactly the resend budget; the firmware acted
/// once (the resends were replays); the driver reconnects, re-homes and goes on.
#[tokio::test(start_paused = true)]
async fn all_replies_lost_is_a_timeout_and_one_action() {
    let (rig, h) = open(vec![]).await;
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
    assert!(
        took >= REPLY * SENDS && took <= REPLY * SENDS + TICK,
        "{took:?}"
    );
    assert!(reconnected(&mut events).await);
    let c = h.counts();
    assert_eq!(c.moves, 1, "the resends did not move again");
    assert_eq!(c.replayed, SENDS - 1);
    assert_eq!(c.homes, 2, "re-homed after the link was declared lost");
    assert_eq!(within(rig.move_to(-20.0)).await.expect("move"), deg(-20));
}

/// A stall with a FAULT event: the move fails with a typed fault when the stall strikes (40%
/// into the move); commands are refused until RESET; RESET + HOME recover.
#[tokio::test(start_paused = true)]
async fn stall_fault_is_typed_and_reset_recovers() {
    let (rig, h) = open(vec![]).await;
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
    assert!(t.elapsed() < motion(&rig, 0, 120), "{:?}", t.elapsed());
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
    let c = h.counts();
    assert_eq!((c.moves, c.homes, c.resets), (2, 2, 1));
}

/// A silent stall (moving forever, no event): the wait ends exactly at the motion timeout
/// computed from HELLO, the driver stops the rig, and the error says what STAT showed.
#[tokio::test(start_paused = true)]
async fn silent_stall_times_out_at_the_motion_timeout_and_stops() {
    let (rig, h) = open(vec![]).await;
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
        took >= limit && took <= limit + TICK,
        "{took:?} vs {limit:?}"
    );
    let c = h.counts();
    assert_eq!((c.moves, c.stops), (1, 1), "stopped once, never re-moved");
    assert!(h.status().estop);
}

/// Unplugged mid-motion: the move fails with `Disconnected` at once; the driver reopens the
/// port after its back-off, says HELLO, re-homes, announces `Reconnected`; the move is not resent.
#[tokio::test(start_paused = true)]
async fn disconnect_mid_motion_reconnects_and_rehomes() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    disconnect_mid_motion(&rig, &h, Duration::from_millis(300), TICK).await;
}

/// The body of the disconnect test, on either transport; `slack` bounds the timing.
async fn disconnect_mid_motion(rig: &Rig, h: &SimHandle, off: Duration, slack: Duration) {
    let mut events = rig.subscribe();
    h.inject(Fault::Disconnect {
        off,
        on_motion: true,
    });
    let t = Instant::now();
    let e = within(rig.move_to(150.0)).await.expect_err("unplugged");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
    assert!(t.elapsed() <= slack, "{:?}", t.elapsed());
    // STOP while unplugged fails at once instead of waiting.
    let e = within(rig.stop()).await.expect_err("no link");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
    assert!(reconnected(&mut events).await, "re-homed");
    let back = t.elapsed();
    // Back within the outage, the last back-off and the re-home from where the arm stopped.
    let bound = off + RigOptions::default().backoff_max + motion(rig, -185, 185) + slack;
    assert!(back >= off && back <= bound, "{back:?}");
    assert_eq!(h.plug_ins(), 2);
    let c = h.counts();
    assert_eq!((c.moves, c.homes, c.hellos), (1, 2, 2), "{c:?}");
    assert_eq!(rig.stats().reconnects, 1);
    assert!(h.state().homed);
    assert_eq!(within(rig.move_to(150.0)).await.expect("move"), deg(150));
}

/// Unplugged while idle, with a command issued during the outage: the command waits for the
/// reconnect and then runs once.
#[tokio::test(start_paused = true)]
async fn disconnect_when_idle_queues_commands_until_reconnected() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let mut events = rig.subscribe();
    let off = Duration::from_millis(200);
    h.inject(Fault::Disconnect {
        off,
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
    assert!(t.elapsed() >= off, "{:?}", t.elapsed());
    let c = h.counts();
    assert_eq!((c.homes, c.hellos, c.moves), (2, 2, 0));
}

/// The port never comes back: after `reconnect_for` the driver gives up and every command,
/// queued or new, fails with `Disconnected` instead of hanging.
#[tokio::test(start_paused = true)]
async fn permanent_disconnect_gives_up_after_reconnect_for() {
    let opts = RigOptions {
        reconnect_for: Duration::from_millis(400),
        backoff_max: Duration::from_millis(100),
        ..RigOptions::default()
    };
    let (rig, h) = open_with(sim(vec![]), opts.clone()).await;
    let mut events = rig.subscribe();
    h.inject(Fault::Disconnect {
        off: Duration::from_secs(30),
        on_motion: false,
    });
    let lost = loop {
        if let RigEvent::Disconnected(_) = within(events.recv()).await.expect("event") {
            break Instant::now();
        }
    };
    let e = within(rig.status()).await.expect_err("gone");
    assert!(
        matches!(&e, RigError::Disconnected { reason } if reason.contains("gave up")),
        "{e}"
    );
    let gave_up = lost.elapsed();
    assert!(
        gave_up >= opts.reconnect_for && gave_up <= opts.reconnect_for + opts.backoff_max + TICK,
        "{gave_up:?}"
    );
    let e = within(rig.home()).await.expect_err("still gone");
    assert!(matches!(e, RigError::Disconnected { .. }), "{e}");
}

/// A lamp that fails when switched on: typed `LampFailed`; switching it on again is refused
/// with `LAMP_FAILED`; another lamp works; RESET clears it.
#[tokio::test(start_paused = true)]
async fn failed_lamp_is_typed_and_reset_clears_it() {
    let (rig, h) = open(vec![Fault::LampFail(4)]).await;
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
    assert_eq!(
        h.counts().lamp_on,
        3,
        "failed attempt, lamp 5, lamp 4 after reset"
    );
}

/// An end switch inside the travel: the move ends with a typed `Limit` naming the side, the
/// rig is un-homed (MOVE refused), HOME recovers.
#[tokio::test(start_paused = true)]
async fn limit_switch_is_typed_and_home_recovers() {
    let (rig, h) = open(vec![Fault::LimitSwitch {
        side: Side::Max,
        deg: 40.0,
    }])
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
    assert!(t.elapsed() < motion(&rig, 0, 80), "{:?}", t.elapsed());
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
    h.inject(Fault::LimitSwitch {
        side: Side::Min,
        deg: -50.0,
    });
    let e = within(rig.move_to(-80.0)).await.expect_err("min limit");
    assert!(matches!(e, RigError::Limit { side: "min", .. }), "{e}");
    assert_eq!(h.counts().moves, 3);
}

/// STOP during a long move: answered at once (no reply timeout passes), the move ends with
/// `Stopped`, the arm halts short of its target; RESET + HOME bring the rig back.
#[tokio::test(start_paused = true)]
async fn emergency_stop_during_a_long_move_returns_promptly() {
    let (rig, h) = open(vec![]).await;
    within(rig.home()).await.expect("home");
    let mover = {
        let rig = rig.clone();
        tokio::spawn(async move {
            let t = Instant::now();
            (rig.move_to(170.0).await, t.elapsed())
        })
    };
    // Two seconds into the move (the paused clock jumps there).
    until(|| h.state().moving).await;
    tokio::time::advance(Duration::from_secs(2)).await;
    let s = within(rig.status()).await.expect("stat mid-move");
    assert!(
        s.moving && s.angle.0 > 10_000 && s.angle.0 < 150_000,
        "{s:?}"
    );
    let t = Instant::now();
    within(rig.stop()).await.expect("stop");
    assert!(t.elapsed() < REPLY, "{:?}", t.elapsed());
    let (r, took) = within(mover).await.expect("join");
    assert_eq!(r, Err(RigError::Stopped { what: "MOVE" }));
    assert!(took <= Duration::from_secs(2) + TICK, "{took:?}");
    let s = within(rig.status()).await.expect("stat");
    assert!(s.estop && !s.moving && s.angle.0 < 150_000, "{s:?}");
    let e = within(rig.move_to(0.0)).await.expect_err("estop latched");
    assert!(matches!(e, RigError::Device { name: "ESTOP", .. }), "{e}");
    within(rig.reset()).await.expect("reset");
    within(rig.home()).await.expect("home");
    let c = h.counts();
    assert_eq!((c.moves, c.stops), (1, 1));
}

/// STOP jumps the queue: while a command waits for a resend (its reply lost) and others queue
/// behind it, STOP goes out at once and is answered first.
#[tokio::test(start_paused = true)]
async fn emergency_stop_overtakes_a_command_awaiting_its_reply() {
    let (rig, h) = open(vec![]).await;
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
    // The lamp command has reached the firmware (its reply is lost): it waits for its resend.
    until(|| h.counts().lamp_on == 1).await;
    let t = Instant::now();
    within(rig.stop()).await.expect("stop");
    assert_eq!(t.elapsed(), Duration::ZERO, "stop waited for the queue");
    let mut done = Vec::new();
    for q in queued {
        done.push(within(q).await.expect("join"));
    }
    // The lamp was switched on before the STOP (its reply was lost; the resend gets the stored
    // OK), the STOP switched it off again before it was warm, so its wait ends `Stopped`; the
    // STATs queued behind it run.
    assert_eq!(done[0], Err(RigError::Stopped { what: "LAMP" }), "{done:?}");
    assert!(done[1..].iter().all(Result::is_ok), "{done:?}");
    let c = h.counts();
    assert_eq!((c.lamp_on, c.stops), (1, 1));
    assert!(h.status().estop && h.status().lamp.is_none());
}

/// An 8-bit checksum passes 1 in 256 mangled lines, and some dropped prefixes ("423", "434",
/// "544", "553") have a CRC-8 of 0 and are invisible: "4235 TRIG 10" losing its first 3 bytes
/// verifies as "5 TRIG 10" in protocol 1. The device must not act on it: its seq is older than
/// the newest seq it acted on (hosts count up), so it answers SEQ_REUSED, and the host's resend
/// of 4235 fires the trigger once. Raw lines on the in-memory cable, no driver.
#[tokio::test(start_paused = true)]
async fn dropped_zero_crc_prefix_must_not_fire_twice() {
    use btfrig::rig::transport::{Connect, LinkEvent};
    let (sim, connector) =
        btfrig::rig::sim::Simulator::start_in_memory(sim(vec![])).expect("simulator");
    let h = sim.handle();
    let mut link = connector.open().await.expect("open");
    let send = |link: &btfrig::rig::transport::Link, text: &str| {
        let sealed = format!("{}\n", firmware_protocol::seal_line(text));
        assert!(link.send(sealed.into_bytes()));
    };
    let mut got = String::new();
    async fn lines_until(link: &mut btfrig::rig::transport::Link, got: &mut String, n: usize) {
        while got.matches('\n').count() < n {
            match within(link.rx.recv()).await {
                Some(LinkEvent::Data(b)) => got.push_str(&String::from_utf8_lossy(&b)),
                other => panic!("link: {other:?}"),
            }
        }
    }
    send(&link, "4234 HELLO 1");
    lines_until(&mut link, &mut got, 1).await;
    // The next 3 bytes sent ("423") are lost on the way.
    h.inject(Fault::DropNext(3));
    send(&link, "4235 TRIG 10");
    // The host saw no verified reply for seq 4235 and resends the same line.
    send(&link, "4235 TRIG 10");
    lines_until(&mut link, &mut got, 3).await;
    let lines: Vec<&str> = got.lines().collect();
    assert!(lines[0].starts_with("4234 OK HELLO"), "{got}");
    assert_eq!(
        lines[1],
        firmware_protocol::seal_line("5 ERR 12 SEQ_REUSED"),
        "{got}"
    );
    assert!(lines[2].starts_with("4235 OK TRIG n=1"), "{got}");
    assert_eq!(h.counts().triggers, 1, "one TRIG command fired twice");
}

/// The host side of the protocol-2 golden handshake, byte for byte: a scripted device on the
/// in-memory cable plays the vector file's `<` and `!` lines and checks that every line the
/// driver sends is the vector's `>` line.
#[tokio::test(start_paused = true)]
async fn the_driver_sends_the_protocol_2_golden_handshake_byte_for_byte() {
    use btfrig::rig::transport::memory;
    use firmware_protocol::vectors::{parse_exchanges, Step, EXCHANGES_V2};
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;
    let ex = parse_exchanges(EXCHANGES_V2)
        .expect("vectors")
        .into_iter()
        .find(|e| e.title.starts_with("protocol 2: handshake"))
        .expect("the handshake exchange");
    let (connector, mut device) = memory::cable("scripted device");
    let progress = Arc::new(AtomicUsize::new(0));
    let script = {
        let progress = progress.clone();
        tokio::spawn(async move {
            let mut end = device.accept().await.expect("the driver opens the cable");
            let mut buf = Vec::new();
            for (i, step) in ex.steps.iter().enumerate() {
                match step {
                    Step::Send(want) => {
                        while !buf.contains(&b'\n') {
                            buf.extend(end.rx.recv().await.expect("host line"));
                        }
                        let n = buf.iter().position(|&b| b == b'\n').expect("line");
                        let got: Vec<u8> = buf.drain(..=n).collect();
                        assert_eq!(String::from_utf8_lossy(&got[..n]), *want, "step {i}");
                    }
                    Step::Reply(l) | Step::Event(l) => {
                        assert!(end.send(format!("{l}\n").into_bytes()));
                    }
                    Step::Tolerate { .. } => unreachable!(),
                }
                progress.store(i + 1, Ordering::SeqCst);
            }
            buf
        })
    };
    let rig = within(Rig::open(connector, RigOptions::default()))
        .await
        .expect("handshake");
    assert_eq!(rig.capabilities().expect("caps").proto, 2);
    within(rig.status()).await.expect("stat");
    let e = within(rig.move_to(-85.0)).await.expect_err("not homed");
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
    let mover = {
        let rig = rig.clone();
        tokio::spawn(async move { rig.move_to(-85.0).await })
    };
    // Once the device said `5 OK MOVE` (step 11), a second move is refused as BUSY.
    until(|| progress.load(Ordering::SeqCst) >= 11).await;
    let e = within(rig.move_to(10.0)).await.expect_err("busy");
    assert!(matches!(e, RigError::Device { name: "BUSY", .. }), "{e}");
    assert_eq!(within(mover).await.expect("join"), Ok(deg(-85)));
    within(rig.lamp(2, true)).await.expect("lamp on");
    assert_eq!(within(rig.trigger(50)).await.expect("trig"), 1);
    within(rig.lamp(2, false)).await.expect("lamp off");
    let s = within(rig.status()).await.expect("stat");
    assert_eq!(s.angle, deg(-85));
    let rest = within(script).await.expect("the script ran to its end");
    assert!(rest.is_empty(), "{}", String::from_utf8_lossy(&rest));
}

// ---- the real serial path: three tests on a pseudo-terminal ----

/// Simulated seconds per real second for the pty tests.
const FAST: f64 = 20.0;

async fn open_pty(faults: Vec<Fault>) -> (Rig, SimHandle) {
    let rig = within(btfrig::rig::open_sim(
        SimOptions {
            speedup: FAST,
            ..sim(faults)
        },
        RigOptions::default(),
    ))
    .await
    .expect("open sim");
    let handle = rig.sim().expect("in-process simulator");
    (rig, handle)
}

/// The simulator publishes its counters as it acts; a reply can reach the driver first, so
/// give its thread a moment (pty tests only).
async fn settled_counts(h: &SimHandle) -> btfrig::rig::sim::firmware::ActionCounts {
    let mut last = h.counts();
    for _ in 0..50 {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let now = h.counts();
        if now == last {
            return now;
        }
        last = now;
    }
    last
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pty_clean_link_acts_exactly_once_per_command() {
    let (rig, h) = open_pty(vec![]).await;
    assert_eq!(rig.capabilities().expect("caps").proto, 2);
    within(rig.home()).await.expect("home");
    assert_eq!(within(rig.move_to(45.0)).await.expect("move"), deg(45));
    within(rig.lamp(2, true)).await.expect("lamp on");
    assert_eq!(within(rig.trigger(20)).await.expect("trig"), 1);
    within(rig.lamp(2, false)).await.expect("lamp off");
    let s = within(rig.status()).await.expect("stat");
    assert!(s.homed && !s.moving && s.lamp.is_none() && s.angle == deg(45));
    let c = settled_counts(&h).await;
    assert_eq!(
        (c.hellos, c.homes, c.moves, c.lamp_on, c.lamp_off, c.triggers),
        (1, 1, 1, 1, 1, 1)
    );
    assert_eq!((c.replayed, c.checksum_errors, c.refused), (0, 0, 0));
}

/// Unplugged mid-motion over the pty: the pty is closed (EIO), a new one appears behind the
/// re-pointed symlink, and the driver reopens it, handshakes and re-homes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pty_disconnect_mid_motion_reconnects_and_rehomes() {
    let (rig, h) = open_pty(vec![]).await;
    within(rig.home()).await.expect("home");
    disconnect_mid_motion(&rig, &h, Duration::from_millis(300), Duration::from_secs(2)).await;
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

/// Every device-side golden exchange of protocols 1 and 2, byte for byte, through the
/// simulator's pty runner and a real pty (the firmware unit test covers the state machine).
#[test]
fn golden_exchanges_replay_byte_for_byte_over_the_pty() {
    use firmware_protocol::vectors::{parse_exchanges, Step, EXCHANGES, EXCHANGES_V2};
    use std::io::Write as _;
    let mut replayed = 0;
    let mut total = 0;
    for (text, protocol) in [(EXCHANGES, 1), (EXCHANGES_V2, 2)] {
        let exchanges = parse_exchanges(text).expect("vectors parse");
        total += exchanges.len();
        for ex in &exchanges {
            if ex.steps.iter().any(|s| matches!(s, Step::Tolerate { .. })) {
                continue; // a foreign device's lines: host-side only
            }
            let sim = btfrig::rig::sim::Simulator::start(SimOptions {
                faults: vector_faults(&ex.title),
                protocol,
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
    }
    assert_eq!(replayed, total - 1, "all device-side exchanges ran");
}
