//! [`Port`], the command path into the actor task (one command, its reply) and the waits built on
//! it: motion completion, lamp warm-up and the recovery after a reconnect.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use firmware_protocol::{
    Capabilities, Command, EventKind, Millideg, Motion, OkBody, Status, PROTO_OLDEST, PROTO_VERSION,
};
use tokio::sync::{broadcast, mpsc, oneshot};
use tokio::time::Instant;

use super::actor::{Job, Shared};
use super::error::{describe, fault_error, side_name, RigError};
use super::RigEvent;

/// The internal command path (user or recovery) plus what waiting needs.
#[derive(Clone)]
pub(super) struct Port {
    pub(super) jobs: mpsc::Sender<Job>,
    pub(super) stops: mpsc::Sender<oneshot::Sender<Result<(), RigError>>>,
    pub(super) events: broadcast::Sender<RigEvent>,
    pub(super) shared: Arc<Mutex<Shared>>,
}

impl Port {
    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, Shared> {
        self.shared.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub(super) async fn request(&self, command: Command) -> Result<OkBody, RigError> {
        let (done, rx) = oneshot::channel();
        self.jobs
            .send(Job { command, done })
            .await
            .map_err(|_| RigError::Closed)?;
        rx.await.map_err(|_| RigError::Closed)?
    }

    /// The first HELLO: asks for `newest` and, when the device answers `VERSION` with an older
    /// protocol this driver also speaks, asks again for that one (PROTOCOL.md §7).
    pub(super) async fn negotiate(&self, newest: u16) -> Result<Capabilities, RigError> {
        let newest = newest.clamp(PROTO_OLDEST, PROTO_VERSION);
        match self.hello_with(newest).await {
            Err(RigError::Version { device, .. }) if (PROTO_OLDEST..newest).contains(&device) => {
                tracing::info!(device, "rig firmware speaks an older protocol; using it");
                self.hello_with(device).await
            }
            other => other,
        }
    }

    /// HELLO with the protocol agreed before (after a reconnect: the same firmware).
    pub(super) async fn hello(&self) -> Result<Capabilities, RigError> {
        let proto = self.lock().caps.map_or(PROTO_VERSION, |c| c.proto);
        self.hello_with(proto).await
    }

    async fn hello_with(&self, proto: u16) -> Result<Capabilities, RigError> {
        match self.request(Command::Hello { proto }).await? {
            OkBody::Hello(caps) if caps.proto == proto => {
                self.lock().caps = Some(caps);
                Ok(caps)
            }
            OkBody::Hello(caps) => Err(RigError::Version {
                host: proto,
                device: caps.proto,
            }),
            other => Err(RigError::Protocol {
                cmd: "HELLO",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    pub(super) async fn status(&self) -> Result<Status, RigError> {
        match self.request(Command::Status).await? {
            OkBody::Status(s) => {
                if s.homed {
                    self.lock().angle = Some(s.angle);
                }
                Ok(s)
            }
            other => Err(RigError::Protocol {
                cmd: "STAT",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    pub(super) async fn stop(&self) -> Result<(), RigError> {
        let (done, rx) = oneshot::channel();
        self.stops.send(done).await.map_err(|_| RigError::Closed)?;
        rx.await.map_err(|_| RigError::Closed)?
    }

    pub(super) async fn trigger(&self, ms: u16) -> Result<u32, RigError> {
        if ms == 0 || ms > firmware_protocol::TRIGGER_MS_MAX {
            return Err(RigError::Argument {
                field: "ms",
                problem: format!("{ms} is not in 1..=1000"),
            });
        }
        match self.request(Command::Trigger { ms }).await? {
            OkBody::Trigger { count } => Ok(count),
            other => Err(RigError::Protocol {
                cmd: "TRIG",
                detail: format!("answered with OK {}", other.verb()),
            }),
        }
    }

    fn caps(&self) -> Option<Capabilities> {
        self.lock().caps
    }

    pub(super) async fn home(&self) -> Result<(), RigError> {
        let rx = self.events.subscribe();
        self.request(Command::Home).await?;
        let ms = self.caps().map_or(60_000, |c| c.home_timeout_ms());
        self.wait_motion(rx, Motion::Home, Millideg::ZERO, ms)
            .await
            .map(|_| ())
    }

    pub(super) async fn move_to(&self, deg: f64) -> Result<Millideg, RigError> {
        let angle = Millideg::from_degrees_f64(deg).ok_or_else(|| RigError::Argument {
            field: "angle",
            problem: format!("{deg} is not a finite angle in range"),
        })?;
        let from = self.lock().angle;
        let ms = match (self.caps(), from) {
            (Some(c), Some(from)) => c.move_timeout_ms(from, angle),
            (Some(c), None) => c.home_timeout_ms(),
            (None, _) => 60_000,
        };
        let rx = self.events.subscribe();
        self.request(Command::Move { angle }).await?;
        self.wait_motion(rx, Motion::Move, angle, ms).await
    }

    /// Waits for the motion's DONE; on a lost event, a lag or the timeout it asks STAT.
    async fn wait_motion(
        &self,
        mut rx: broadcast::Receiver<RigEvent>,
        motion: Motion,
        target: Millideg,
        ms: u32,
    ) -> Result<Millideg, RigError> {
        let what = match motion {
            Motion::Home => "HOME",
            Motion::Move => "MOVE",
        };
        let res = self.caps().map_or(10, |c| c.res_mdeg.max(1));
        let deadline = Instant::now() + Duration::from_millis(u64::from(ms));
        loop {
            let check = match tokio::time::timeout_at(deadline, rx.recv()).await {
                Err(_) => {
                    let s = self.status().await?;
                    if let Some(r) = self.settled(&s, target, res, what) {
                        return r;
                    }
                    tracing::warn!(
                        what,
                        ms,
                        "motion did not complete in time; stopping the rig"
                    );
                    let _ = self.stop().await;
                    return Err(RigError::NotCompleted {
                        what,
                        ms,
                        state: describe(&s),
                    });
                }
                Ok(received) => match wake(received, what)? {
                    Wake::Device(kind) => match kind {
                        EventKind::Done { motion: m, angle } if m == motion => {
                            self.lock().angle = Some(angle);
                            return Ok(angle);
                        }
                        EventKind::Limit { side, angle } => {
                            return Err(RigError::Limit {
                                side: side_name(side),
                                angle,
                                what,
                            })
                        }
                        EventKind::Fault { fault } => return Err(fault_error(fault, what)),
                        _ => false,
                    },
                    Wake::Lost => true,
                    Wake::Nothing => false,
                },
            };
            if check {
                let s = self.status().await?;
                if let Some(r) = self.settled(&s, target, res, what) {
                    return r;
                }
            }
        }
    }

    /// The outcome a STAT implies for a motion, or `None` while it still runs.
    fn settled(
        &self,
        s: &Status,
        target: Millideg,
        res: u32,
        what: &'static str,
    ) -> Option<Result<Millideg, RigError>> {
        if s.moving {
            return None;
        }
        if let Some(f) = s.fault {
            return Some(Err(fault_error(f, what)));
        }
        if s.estop {
            return Some(Err(RigError::Stopped { what }));
        }
        let close = (i64::from(s.angle.0) - i64::from(target.0)).unsigned_abs() <= u64::from(res);
        if s.homed && close {
            self.lock().angle = Some(s.angle);
            return Some(Ok(s.angle));
        }
        Some(Err(RigError::NotCompleted {
            what,
            ms: 0,
            state: format!("stopped short: {}", describe(s)),
        }))
    }

    pub(super) async fn lamp(&self, height: u8, on: bool) -> Result<(), RigError> {
        if height >= firmware_protocol::LAMPS {
            return Err(RigError::Argument {
                field: "height",
                problem: format!("{height} is not in 0..=5"),
            });
        }
        let mut rx = self.events.subscribe();
        self.request(Command::Lamp { height, on }).await?;
        if !on {
            return Ok(());
        }
        let ms = self
            .caps()
            .map_or(firmware_protocol::DEFAULT_WARMUP_MS, |c| c.warmup_ms)
            .saturating_add(1000);
        let deadline = Instant::now() + Duration::from_millis(u64::from(ms));
        loop {
            let check = match tokio::time::timeout_at(deadline, rx.recv()).await {
                Err(_) => {
                    let s = self.status().await?;
                    if s.lamp == Some(height) && s.ready {
                        return Ok(());
                    }
                    if s.estop {
                        // Stopped (by another handle, the rig's button): say so, not "timeout".
                        return Err(RigError::Stopped {
                            what: "LAMP warm-up",
                        });
                    }
                    return Err(RigError::NotCompleted {
                        what: "LAMP warm-up",
                        ms,
                        state: describe(&s),
                    });
                }
                Ok(received) => match wake(received, "LAMP")? {
                    Wake::Device(EventKind::LampReady { height: h }) if h == height => {
                        return Ok(())
                    }
                    Wake::Device(EventKind::LampFail { height: h }) if h == height => {
                        return Err(RigError::LampFailed { height })
                    }
                    Wake::Lost => true,
                    Wake::Device(_) | Wake::Nothing => false,
                },
            };
            if check {
                let s = self.status().await?;
                if s.lamp == Some(height) && s.ready {
                    return Ok(());
                }
                if s.lamp != Some(height) {
                    return Err(RigError::LampFailed { height });
                }
            }
        }
    }

    /// After a lost link: HELLO, lamps off, wait for motion to end, HOME.
    pub(super) async fn recover(&self) -> Result<bool, RigError> {
        self.lock().angle = None;
        let caps = self.hello().await?;
        let s = self.status().await?;
        if let Some(h) = s.lamp {
            self.request(Command::Lamp {
                height: h,
                on: false,
            })
            .await?;
        }
        if s.moving {
            let until = Instant::now() + Duration::from_millis(u64::from(caps.home_timeout_ms()));
            loop {
                tokio::time::sleep(Duration::from_millis(20)).await;
                if !self.status().await?.moving {
                    break;
                }
                if Instant::now() > until {
                    return Err(RigError::NotCompleted {
                        what: "motion after reconnect",
                        ms: caps.home_timeout_ms(),
                        state: "moving=1".into(),
                    });
                }
            }
        }
        if s.estop || s.fault.is_some() {
            tracing::warn!(state = %describe(&s), "rig reconnected in estop/fault; not homing");
            return Ok(false);
        }
        self.home().await?;
        Ok(true)
    }
}

/// What a wait makes of one item from the event channel.
enum Wake {
    /// A device event, for the wait to judge.
    Device(EventKind),
    /// Events may have been missed (lost or lagged): ask STAT.
    Lost,
    /// Nothing for this wait (a reconnect's own event).
    Nothing,
}

/// The rules every wait shares: a STOP, a disconnect or a closed channel ends it (`what` names
/// the waiting command), a lost or lagged event means asking STAT.
fn wake(
    received: Result<RigEvent, broadcast::error::RecvError>,
    what: &'static str,
) -> Result<Wake, RigError> {
    match received {
        Ok(RigEvent::Device(ev)) => Ok(Wake::Device(ev.kind)),
        Ok(RigEvent::Stopped) => Err(RigError::Stopped { what }),
        Ok(RigEvent::Disconnected(reason)) => Err(RigError::Disconnected { reason }),
        Ok(RigEvent::EventLost) | Err(broadcast::error::RecvError::Lagged(_)) => Ok(Wake::Lost),
        Ok(RigEvent::Reconnected { .. }) => Ok(Wake::Nothing),
        Err(broadcast::error::RecvError::Closed) => Err(RigError::Closed),
    }
}
