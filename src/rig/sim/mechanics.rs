//! The simulated rig's mechanics, pure and clock-driven: the arm's angle under a trapezoidal
//! motion profile, homing onto the home switch at 0, end-of-travel switches, six lamps (one lit
//! at a time, with warm-up and failure), the camera trigger output and injected motor stalls.
//!
//! Time is a simulated clock (`Duration` since power-on) passed to every call; [`Mechanics::step`]
//! advances the model to `now` and returns what happened, in time order. Nothing here knows the
//! wire protocol, threads or real time: `--speedup K` is the caller scaling its clock.

use std::time::Duration;

use firmware_protocol::{Millideg, Side, LAMPS};

/// Number of lamps (one per height).
const N_LAMPS: usize = LAMPS as usize;

/// The physical constants of the simulated rig, in simulated time.
#[derive(Debug, Clone, PartialEq)]
pub struct MechParams {
    /// Cruise speed, deg/s.
    pub speed_deg_s: f64,
    /// Acceleration and deceleration, deg/s².
    pub accel_deg_s2: f64,
    /// Positioning resolution in millidegrees: targets and reported angles are multiples of it.
    pub res_mdeg: u32,
    /// Lowest commandable angle (soft travel limit).
    pub min_deg: f64,
    /// Highest commandable angle.
    pub max_deg: f64,
    /// The end-of-travel switches sit this far beyond the soft limits (never hit normally).
    pub switch_margin_deg: f64,
    /// Lamp warm-up from switch-on to full brightness.
    pub warmup: Duration,
}

impl Default for MechParams {
    fn default() -> Self {
        MechParams {
            speed_deg_s: 30.0,
            accel_deg_s2: 60.0,
            res_mdeg: 10,
            min_deg: -180.0,
            max_deg: 180.0,
            switch_margin_deg: 2.0,
            warmup: Duration::from_millis(300),
        }
    }
}

/// Duration of a rest-to-rest trapezoidal move over `distance` degrees (triangle when short).
pub fn profile_time(distance: f64, v: f64, a: f64) -> f64 {
    let d = distance.abs();
    if d * a >= v * v {
        d / v + v / a
    } else {
        2.0 * (d / a).sqrt()
    }
}

/// Distance covered `t` seconds into a trapezoidal move over `distance` (≥ 0) degrees.
pub fn profile_distance(distance: f64, v: f64, a: f64, t: f64) -> f64 {
    let d = distance.abs();
    let total = profile_time(d, v, a);
    if t <= 0.0 {
        return 0.0;
    }
    if t >= total {
        return d;
    }
    // Peak speed: v for a trapezoid, sqrt(a d) for a triangle.
    let vp = v.min((a * d).sqrt());
    let t_ramp = vp / a;
    if t < t_ramp {
        0.5 * a * t * t
    } else if t <= total - t_ramp {
        0.5 * a * t_ramp * t_ramp + vp * (t - t_ramp)
    } else {
        let tr = total - t;
        d - 0.5 * a * tr * tr
    }
}

/// Which motion is running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionKind {
    /// Seeking the home switch at 0.
    Home,
    /// Moving to a commanded angle.
    Move,
}

/// How an injected stall shows itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StallMode {
    /// The driver detects it: motion stops, `FAULT STALL`, fault latched, un-homed.
    Fault,
    /// Undetected: the arm stops but the firmware still thinks it is moving; no event ever.
    Silent,
}

/// Something the mechanics did, for the firmware to report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MechEvent {
    /// A motion completed; `angle` is the reported (encoder) angle.
    Done {
        /// Which motion.
        kind: MotionKind,
        /// Where it ended.
        angle: Millideg,
    },
    /// An end-of-travel switch stopped the motion; the rig lost its homing.
    Limit {
        /// Which switch.
        side: Side,
        /// The reported angle at the switch.
        angle: Millideg,
    },
    /// The motor stalled (fault mode): motion stopped, homing lost.
    Stalled,
    /// The lit lamp finished (or had finished) warming up.
    LampReady {
        /// Lamp index.
        height: u8,
    },
    /// A lamp failed on switch-on and is now off.
    LampFailed {
        /// Lamp index.
        height: u8,
    },
    /// A trigger pulse ended.
    PulseEnded {
        /// Pulses since power-on, this one included.
        count: u32,
    },
}

/// A running motion.
#[derive(Debug, Clone, Copy)]
struct Motion {
    kind: MotionKind,
    /// Simulated time it started.
    start: Duration,
    /// True angle at the start.
    from: f64,
    /// True angle of the target.
    to: f64,
    /// Reported angle at the end (the rounded target, exact).
    target: Millideg,
    /// When (since `start`) an armed stall strikes, and how.
    stall: Option<(f64, StallMode)>,
    /// Set once a silent stall struck: the arm sits here, "moving" forever.
    frozen: Option<f64>,
}

impl Motion {
    /// True angle `t` seconds after its start (ignoring stalls).
    fn angle_after(&self, p: &MechParams, t: f64) -> f64 {
        let d = self.to - self.from;
        let s = profile_distance(d, p.speed_deg_s, p.accel_deg_s2, t);
        self.from + s.copysign(d)
    }

    fn duration(&self, p: &MechParams) -> f64 {
        profile_time(self.to - self.from, p.speed_deg_s, p.accel_deg_s2)
    }
}

/// The lit lamp.
#[derive(Debug, Clone, Copy)]
struct Lit {
    height: u8,
    /// When it was switched on.
    since: Duration,
    /// Warm-up finished (and `LampReady` was emitted).
    ready: bool,
    /// A repeated `ON` while warm: emit `LampReady` again at the next step.
    ready_again: bool,
}

/// The whole mechanical state of the simulated rig.
#[derive(Debug, Clone)]
pub struct Mechanics {
    p: MechParams,
    /// Simulated time of the last step.
    now: Duration,
    /// True physical angle of the arm when not moving (deg, rig frame).
    angle: f64,
    /// Encoder zero: reported angle = true angle - offset. Power-on sets it to the current
    /// angle (the counter starts at 0); homing sets it to 0.
    offset: f64,
    homed: bool,
    motion: Option<Motion>,
    lit: Option<Lit>,
    /// Failed lamps (until reset).
    failed: [bool; N_LAMPS],
    /// Lamps that will fail the next time they are switched on.
    fail_armed: [bool; N_LAMPS],
    /// Pulses since power-on.
    triggers: u32,
    /// End of the running trigger pulse.
    pulse_end: Option<Duration>,
    /// Length of the last pulse (ms), for trigger notifications.
    pulse_ms: u16,
    /// The next MOVE stalls like this.
    stall_armed: Option<StallMode>,
    /// True angles of the min and max end-of-travel switches.
    switches: [f64; 2],
}

impl Mechanics {
    /// A rig just powered on with its arm at true angle `start_deg` (not homed).
    pub fn new(p: MechParams, start_deg: f64) -> Self {
        let switches = [
            p.min_deg - p.switch_margin_deg,
            p.max_deg + p.switch_margin_deg,
        ];
        Mechanics {
            p,
            now: Duration::ZERO,
            angle: start_deg,
            offset: start_deg,
            homed: false,
            motion: None,
            lit: None,
            failed: [false; N_LAMPS],
            fail_armed: [false; N_LAMPS],
            triggers: 0,
            pulse_end: None,
            pulse_ms: 0,
            stall_armed: None,
            switches,
        }
    }

    /// The parameters.
    pub fn params(&self) -> &MechParams {
        &self.p
    }

    /// True physical angle now (deg), also mid-motion.
    pub fn true_angle(&self) -> f64 {
        match &self.motion {
            Some(m) => match m.frozen {
                Some(a) => a,
                None => m.angle_after(&self.p, secs(self.now.saturating_sub(m.start))),
            },
            None => self.angle,
        }
    }

    /// The encoder angle the firmware reports, rounded to the resolution.
    pub fn reported_angle(&self) -> Millideg {
        self.to_reported(self.true_angle())
    }

    fn to_reported(&self, true_deg: f64) -> Millideg {
        let res = f64::from(self.p.res_mdeg.max(1));
        let mdeg = ((true_deg - self.offset) * 1000.0 / res).round() * res;
        Millideg(mdeg.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32)
    }

    /// Whether a HOME completed since power-on, reset, limit or stall.
    pub fn homed(&self) -> bool {
        self.homed
    }

    /// Whether a motion is in progress (also a silently stalled one).
    pub fn moving(&self) -> bool {
        self.motion.is_some()
    }

    /// The lit lamp.
    pub fn lamp(&self) -> Option<u8> {
        self.lit.map(|l| l.height)
    }

    /// Whether the lit lamp is warm.
    pub fn lamp_ready(&self) -> bool {
        self.lit.is_some_and(|l| l.ready)
    }

    /// Whether lamp `h` failed.
    pub fn lamp_failed(&self, h: u8) -> bool {
        self.failed.get(usize::from(h)).copied().unwrap_or(false)
    }

    /// Pulses since power-on.
    pub fn triggers(&self) -> u32 {
        self.triggers
    }

    /// Length of the last trigger pulse, ms.
    pub fn last_pulse_ms(&self) -> u16 {
        self.pulse_ms
    }

    /// Whether a trigger pulse is running.
    pub fn pulse_active(&self) -> bool {
        self.pulse_end.is_some()
    }

    /// The reported `[min, max]` soft limits as millidegrees.
    pub fn limits(&self) -> (Millideg, Millideg) {
        let m = |d: f64| Millideg((d * 1000.0).round() as i32);
        (m(self.p.min_deg), m(self.p.max_deg))
    }

    /// The earliest future time at which `step` has something to do (for the caller's sleep).
    pub fn next_deadline(&self) -> Option<Duration> {
        let mut t: Option<Duration> = self.pulse_end;
        let mut take = |d: Duration| t = Some(t.map_or(d, |x| x.min(d)));
        if let Some(m) = &self.motion {
            if m.frozen.is_none() {
                let end = m.stall.map_or(m.duration(&self.p), |(s, _)| s);
                take(m.start + Duration::from_secs_f64(end.max(0.0)));
                // Switches can be crossed mid-motion: keep stepping while moving.
                take(self.now + Duration::from_millis(10));
            }
        }
        if let Some(l) = &self.lit {
            if l.ready_again {
                take(self.now);
            } else if !l.ready {
                take(l.since + self.p.warmup);
            }
        }
        t
    }

    /// Advances to `now` (never backwards) and returns what happened, in time order.
    pub fn step(&mut self, now: Duration) -> Vec<MechEvent> {
        let now = now.max(self.now);
        self.now = now;
        let mut out: Vec<(Duration, MechEvent)> = Vec::new();
        if let Some(m) = self.motion {
            if m.frozen.is_none() {
                self.step_motion(m, now, &mut out);
            }
        }
        if let Some(lit) = self.lit.as_mut() {
            if lit.ready_again {
                lit.ready_again = false;
                out.push((now, MechEvent::LampReady { height: lit.height }));
            } else if !lit.ready && now >= lit.since + self.p.warmup {
                lit.ready = true;
                out.push((
                    lit.since + self.p.warmup,
                    MechEvent::LampReady { height: lit.height },
                ));
            }
        }
        if let Some(end) = self.pulse_end {
            if now >= end {
                self.pulse_end = None;
                out.push((
                    end,
                    MechEvent::PulseEnded {
                        count: self.triggers,
                    },
                ));
            }
        }
        out.sort_by_key(|(t, _)| *t);
        out.into_iter().map(|(_, e)| e).collect()
    }

    fn step_motion(&mut self, m: Motion, now: Duration, out: &mut Vec<(Duration, MechEvent)>) {
        let t = secs(now.saturating_sub(m.start));
        let total = m.duration(&self.p);
        // A stall strikes first if it is due before the end.
        if let Some((ts, mode)) = m.stall {
            if t >= ts {
                let at = m.angle_after(&self.p, ts);
                if let Some(side) = self.crossed_switch(m.from, at) {
                    return self.hit_switch(side, m.start, out);
                }
                let when = m.start + Duration::from_secs_f64(ts.max(0.0));
                match mode {
                    StallMode::Fault => {
                        self.angle = at;
                        self.motion = None;
                        self.homed = false;
                        out.push((when, MechEvent::Stalled));
                    }
                    StallMode::Silent => {
                        if let Some(mm) = self.motion.as_mut() {
                            mm.frozen = Some(at);
                        }
                    }
                }
                return;
            }
        }
        let pos = m.angle_after(&self.p, t);
        if let Some(side) = self.crossed_switch(m.from, pos) {
            return self.hit_switch(side, now, out);
        }
        if t >= total {
            self.angle = m.to;
            self.motion = None;
            let angle = match m.kind {
                MotionKind::Home => {
                    self.offset = 0.0;
                    self.homed = true;
                    Millideg::ZERO
                }
                MotionKind::Move => m.target,
            };
            let end = m.start + Duration::from_secs_f64(total);
            out.push((
                end,
                MechEvent::Done {
                    kind: m.kind,
                    angle,
                },
            ));
        }
    }

    /// The switch lying between `from` and `pos` (inclusive of `pos`), if any.
    fn crossed_switch(&self, from: f64, pos: f64) -> Option<Side> {
        let [lo, hi] = self.switches;
        if pos >= hi && from < hi {
            Some(Side::Max)
        } else if pos <= lo && from > lo {
            Some(Side::Min)
        } else {
            None
        }
    }

    fn hit_switch(&mut self, side: Side, when: Duration, out: &mut Vec<(Duration, MechEvent)>) {
        let at = match side {
            Side::Min => self.switches[0],
            Side::Max => self.switches[1],
        };
        self.angle = at;
        self.motion = None;
        let angle = self.to_reported(at);
        self.homed = false;
        out.push((when, MechEvent::Limit { side, angle }));
    }

    fn start(&mut self, now: Duration, kind: MotionKind, to: f64, target: Millideg) {
        self.step(now);
        let from = self.true_angle();
        let armed = if kind == MotionKind::Move {
            self.stall_armed.take()
        } else {
            None
        };
        let stall = armed.map(|mode| {
            let total = profile_time(to - from, self.p.speed_deg_s, self.p.accel_deg_s2);
            (0.4 * total, mode)
        });
        self.motion = Some(Motion {
            kind,
            start: now,
            from,
            to,
            target,
            stall,
            frozen: None,
        });
    }

    /// Starts seeking the home switch (true angle 0). The caller checked it may.
    pub fn start_home(&mut self, now: Duration) {
        self.start(now, MotionKind::Home, 0.0, Millideg::ZERO);
    }

    /// The target rounded to the resolution, as the firmware will report it at the end.
    pub fn round_target(&self, target: Millideg) -> Millideg {
        let res = i64::from(self.p.res_mdeg.max(1));
        let t = i64::from(target.0);
        let r = (t + res.div_euclid(2) * t.signum()) / res * res;
        Millideg(i32::try_from(r).unwrap_or(target.0))
    }

    /// Starts a move to the reported angle `target` (rounded to the resolution). The caller
    /// checked homing, limits and that nothing moves.
    pub fn start_move(&mut self, now: Duration, target: Millideg) {
        let target = self.round_target(target);
        let to = f64::from(target.0) / 1000.0 + self.offset;
        self.start(now, MotionKind::Move, to, target);
    }

    /// Halts any motion at once (no `Done`), keeping the position and the homing.
    pub fn halt(&mut self, now: Duration) {
        self.step(now);
        if self.motion.is_some() {
            self.angle = self.true_angle();
            self.motion = None;
        }
    }

    /// Switches lamp `h` on (the caller checked no other lamp is lit and it has not failed).
    /// Returns false if the lamp failed instead (an armed failure).
    pub fn lamp_on(&mut self, now: Duration, h: u8) -> bool {
        self.step(now);
        let i = usize::from(h).min(N_LAMPS - 1);
        match self.lit.as_mut() {
            Some(l) if l.height == h => {
                if l.ready {
                    l.ready_again = true;
                }
                return true;
            }
            _ => {}
        }
        if std::mem::take(&mut self.fail_armed[i]) {
            self.failed[i] = true;
            self.lit = None;
            return false;
        }
        self.lit = Some(Lit {
            height: h,
            since: now,
            ready: false,
            ready_again: false,
        });
        true
    }

    /// Switches lamp `h` off (nothing if it is not lit).
    pub fn lamp_off(&mut self, h: u8) {
        if self.lit.is_some_and(|l| l.height == h) {
            self.lit = None;
        }
    }

    /// All lamps off.
    pub fn lamps_off(&mut self) {
        self.lit = None;
    }

    /// Starts a trigger pulse of `ms` simulated milliseconds; returns the pulse count.
    pub fn trigger(&mut self, now: Duration, ms: u16) -> u32 {
        self.step(now);
        self.triggers = self.triggers.saturating_add(1);
        self.pulse_ms = ms;
        self.pulse_end = Some(now + Duration::from_millis(u64::from(ms)));
        self.triggers
    }

    /// `RESET`: motion halted, lamps off and repaired, homing lost.
    pub fn reset(&mut self, now: Duration) {
        self.halt(now);
        self.lit = None;
        self.failed = [false; N_LAMPS];
        self.homed = false;
    }

    /// Power lost and back: motion and lamps stop, the encoder counter restarts at 0 wherever
    /// the arm is, homing and trigger count are lost. Armed faults stay armed.
    pub fn power_cycle(&mut self, now: Duration) {
        self.step(now);
        self.angle = self.true_angle();
        self.motion = None;
        self.offset = self.angle;
        self.homed = false;
        self.lit = None;
        self.failed = [false; N_LAMPS];
        self.triggers = 0;
        self.pulse_end = None;
    }

    /// The next MOVE (not HOME) stalls 40% into its profile.
    pub fn arm_stall(&mut self, mode: StallMode) {
        self.stall_armed = Some(mode);
    }

    /// Lamp `h` fails the next time it is switched on.
    pub fn arm_lamp_fail(&mut self, h: u8) {
        if let Some(a) = self.fail_armed.get_mut(usize::from(h)) {
            *a = true;
        }
    }

    /// Moves an end-of-travel switch to true angle `deg` (an obstacle, a misplaced switch).
    pub fn set_switch(&mut self, side: Side, deg: f64) {
        match side {
            Side::Min => self.switches[0] = deg,
            Side::Max => self.switches[1] = deg,
        }
    }
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: fn(u64) -> Duration = Duration::from_millis;

    fn rig(start: f64) -> Mechanics {
        Mechanics::new(MechParams::default(), start)
    }

    #[test]
    fn profile_matches_the_protocol_formula_and_is_continuous() {
        // 90 deg at 30 deg/s, 60 deg/s²: 3.5 s (the crate's timing test); 3.75 deg: 0.5 s.
        assert!((profile_time(90.0, 30.0, 60.0) - 3.5).abs() < 1e-12);
        assert!((profile_time(3.75, 30.0, 60.0) - 0.5).abs() < 1e-12);
        for &d in &[0.5, 3.75, 15.0, 90.0, 360.0] {
            let total = profile_time(d, 30.0, 60.0);
            let mut prev = 0.0;
            let n = 2000;
            for i in 0..=n {
                let t = total * f64::from(i) / f64::from(n);
                let s = profile_distance(d, 30.0, 60.0, t);
                let v = (s - prev) / (total / f64::from(n));
                assert!(s >= prev - 1e-12, "monotonic at d={d} t={t}");
                assert!(v <= 30.0 + 1e-6, "speed {v} above cruise at d={d} t={t}");
                prev = s;
            }
            assert!((prev - d).abs() < 1e-9);
        }
    }

    #[test]
    fn home_then_move_reports_exact_targets_at_the_right_times() {
        let mut m = rig(37.0);
        assert_eq!(m.reported_angle(), Millideg(0), "encoder starts at 0");
        m.start_home(Duration::ZERO);
        let t_home = profile_time(37.0, 30.0, 60.0);
        assert!(m.step(Duration::from_secs_f64(t_home - 0.01)).is_empty());
        assert!(m.moving());
        let ev = m.step(Duration::from_secs_f64(t_home + 0.001));
        assert_eq!(
            ev,
            [MechEvent::Done {
                kind: MotionKind::Home,
                angle: Millideg(0)
            }]
        );
        assert!(m.homed() && !m.moving());
        assert!(m.true_angle().abs() < 1e-12);
        let t0 = Duration::from_secs(10);
        m.start_move(t0, Millideg(-85_004));
        let t = profile_time(85.0, 30.0, 60.0);
        // Halfway through the move the arm is halfway (symmetric profile).
        m.step(t0 + Duration::from_secs_f64(t / 2.0));
        assert!((m.true_angle() + 42.5).abs() < 1e-6, "{}", m.true_angle());
        let ev = m.step(t0 + Duration::from_secs_f64(t + 0.001));
        assert_eq!(
            ev,
            [MechEvent::Done {
                kind: MotionKind::Move,
                angle: Millideg(-85_000)
            }]
        );
        assert_eq!(m.reported_angle(), Millideg(-85_000));
    }

    #[test]
    fn switch_stops_motion_and_unhomes() {
        let mut m = rig(0.0);
        m.start_home(Duration::ZERO);
        m.step(MS(10));
        assert!(m.homed());
        m.set_switch(Side::Max, 165.25);
        m.start_move(MS(100), Millideg(170_000));
        let mut events = Vec::new();
        for i in 1..200 {
            events.extend(m.step(MS(100 + 50 * i)));
        }
        assert_eq!(
            events,
            [MechEvent::Limit {
                side: Side::Max,
                angle: Millideg(165_250)
            }]
        );
        assert!(!m.homed() && !m.moving());
    }

    #[test]
    fn stalls_lamps_and_pulses() {
        let mut m = rig(0.0);
        m.start_home(Duration::ZERO);
        m.step(MS(1));
        m.arm_stall(StallMode::Fault);
        m.start_move(MS(10), Millideg(45_000));
        let ev = m.step(MS(10_000));
        assert_eq!(ev, [MechEvent::Stalled]);
        let stalled_at = m.true_angle();
        assert!(stalled_at > 0.0 && stalled_at < 45.0, "{stalled_at}");
        assert!(!m.homed());
        // Silent stall: moving forever, no event.
        m.start_home(MS(20_000));
        m.step(MS(30_000));
        m.arm_stall(StallMode::Silent);
        m.start_move(MS(30_000), Millideg(90_000));
        assert!(m.step(MS(100_000)).is_empty());
        assert!(m.moving());
        m.halt(MS(100_001));
        assert!(!m.moving() && m.homed());

        // Lamps: warm-up, repeat ON while warm, armed failure.
        assert!(m.lamp_on(MS(200_000), 2));
        assert!(!m.lamp_ready());
        assert_eq!(m.step(MS(200_299)), []);
        assert_eq!(m.step(MS(200_300)), [MechEvent::LampReady { height: 2 }]);
        assert!(m.lamp_on(MS(200_400), 2));
        assert_eq!(m.step(MS(200_400)), [MechEvent::LampReady { height: 2 }]);
        m.lamp_off(2);
        m.arm_lamp_fail(4);
        assert!(!m.lamp_on(MS(201_000), 4));
        assert!(m.lamp_failed(4) && m.lamp().is_none());
        m.reset(MS(201_001));
        assert!(!m.lamp_failed(4));

        // Pulses end after their length and are counted.
        assert_eq!(m.trigger(MS(300_000), 50), 1);
        assert!(m.step(MS(300_049)).is_empty());
        assert_eq!(m.step(MS(300_050)), [MechEvent::PulseEnded { count: 1 }]);
        m.power_cycle(MS(300_100));
        assert_eq!(m.triggers(), 0);
        assert_eq!(m.reported_angle(), Millideg(0));
    }

    #[test]
    fn rounding_to_resolution() {
        let m = rig(0.0);
        assert_eq!(m.round_target(Millideg(10_004)), Millideg(10_000));
        assert_eq!(m.round_target(Millideg(10_005)), Millideg(10_010));
        assert_eq!(m.round_target(Millideg(-10_005)), Millideg(-10_010));
        assert_eq!(m.round_target(Millideg(-4)), Millideg(0));
    }
}
