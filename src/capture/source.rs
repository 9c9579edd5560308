//! Where a capture's frames come from: the configured camera backend, plus the synthetic camera
//! that renders what the simulated rig really did at each trigger pulse.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio::sync::broadcast;

use crate::camera::command::CommandCamera;
use crate::camera::watch::WatchCamera;
use crate::camera::{CameraError, Frame, FrameSpec};
use crate::config::{CameraBackend, Config};
use crate::rig::sim::TriggerPulse;
use crate::synth::render::Exposure;
use crate::synth::session::encode_exposure;
use crate::synth::{SynthError, SyntheticCamera};

/// How long to wait for the simulator's pulse notice after `OK TRIG`.
const PULSE_WAIT: Duration = Duration::from_secs(5);

/// One camera backend, ready to deliver frames.
pub enum Source {
    /// Renders the scene. With the simulated rig it listens to its trigger pulses and renders
    /// the lamp and angle the firmware really had; otherwise the commanded ones.
    Synthetic {
        camera: Box<SyntheticCamera>,
        pulses: Option<broadcast::Receiver<TriggerPulse>>,
    },
    Command(CommandCamera),
    Watch(WatchCamera),
}

/// Where the rig stood when a frame was asked for (commanded values).
#[derive(Debug, Clone, Copy)]
pub struct Shot {
    pub index: usize,
    pub height: usize,
    pub angle_deg: f64,
    /// The pulse count `OK TRIG` returned.
    pub trigger_count: u32,
    /// Which exposure of the bracket this trigger takes.
    pub exposure: Exposure,
}

impl Source {
    /// The backend `config.camera` names; `scratch` holds a command camera's output files.
    pub fn from_config(config: &Config, scratch: &Path) -> Result<Source, SynthError> {
        let c = &config.camera;
        let spec = FrameSpec {
            width: c.width,
            height: c.height,
            bit_depth: c.bit_depth,
        };
        Ok(match c.backend {
            CameraBackend::Synthetic => Source::Synthetic {
                camera: Box::new(SyntheticCamera::from_config(config)?),
                pulses: None,
            },
            CameraBackend::Command => Source::Command(CommandCamera {
                template: c
                    .command
                    .template
                    .split_whitespace()
                    .map(str::to_string)
                    .collect(),
                timeout: Duration::from_secs_f64(c.command.timeout_s),
                retries: c.command.retries,
                spec,
                scratch: scratch.to_path_buf(),
            }),
            CameraBackend::Watch => Source::Watch(WatchCamera {
                dir: c.watch.dir.clone(),
                timeout: Duration::from_secs_f64(c.watch.timeout_s),
                spec,
                poll: Duration::from_millis(50),
            }),
        })
    }

    /// Lets the synthetic camera follow the simulated rig's trigger pulses.
    pub fn follow_pulses(&mut self, rx: broadcast::Receiver<TriggerPulse>) {
        if let Source::Synthetic { pulses, .. } = self {
            *pulses = Some(rx);
        }
    }

    /// The synthetic camera, if that is the backend.
    pub fn synthetic(&self) -> Option<&SyntheticCamera> {
        match self {
            Source::Synthetic { camera, .. } => Some(camera),
            _ => None,
        }
    }

    /// Whether one trigger delivers the whole bracket (a camera that brackets by itself drops
    /// one file per exposure into the watched directory); otherwise each exposure takes its
    /// own trigger.
    pub fn brackets_itself(&self) -> bool {
        matches!(self, Source::Watch(_))
    }

    /// The `n` frames of a bracket after its one trigger `shot` ([`Source::brackets_itself`]).
    pub async fn bracket(&mut self, shot: Shot, n: usize) -> Result<Vec<Frame>, CameraError> {
        match self {
            Source::Watch(cam) => cam.capture_bracket(n).await,
            _ => Ok(vec![self.frame(shot).await?]),
        }
    }

    /// The frame of `shot` (one exposure), after the trigger pulse was sent.
    pub async fn frame(&mut self, shot: Shot) -> Result<Frame, CameraError> {
        match self {
            Source::Command(cam) => {
                let tag = match shot.exposure.slot {
                    0 => format!("{:04}", shot.index),
                    k => format!("{:04}-e{k}", shot.index),
                };
                cam.capture(&tag, shot.exposure.seconds).await
            }
            Source::Watch(cam) => cam.capture().await,
            Source::Synthetic { camera, pulses } => {
                let (height, angle_deg) = match pulses {
                    Some(rx) => {
                        let pulse = wait_pulse(rx, shot.trigger_count).await?;
                        if pulse.camera_fails {
                            return Err(synth_err(
                                shot,
                                "the camera delivered no frame (injected fault)".into(),
                            ));
                        }
                        let lamp = pulse.state.lit_lamp.ok_or_else(|| {
                            synth_err(shot, "no lamp was lit at the trigger pulse".into())
                        })?;
                        (usize::from(lamp), pulse.state.angle_deg)
                    }
                    None => (shot.height, shot.angle_deg),
                };
                let name = PathBuf::from(format!("synthetic frame {:04}", shot.index));
                let (bytes, _) = encode_exposure(camera, height, angle_deg, shot.exposure, &name)
                    .map_err(|e| synth_err(shot, e.to_string()))?;
                Ok(Frame {
                    bytes,
                    extension: "png",
                    bit_depth: 8,
                })
            }
        }
    }
}

fn synth_err(shot: Shot, why: String) -> CameraError {
    CameraError::BadFrame {
        source_name: format!("synthetic camera, position {}", shot.index),
        why,
    }
}

/// The pulse numbered `count` (earlier ones, from retried triggers, are skipped).
async fn wait_pulse(
    rx: &mut broadcast::Receiver<TriggerPulse>,
    count: u32,
) -> Result<TriggerPulse, CameraError> {
    let timeout = |why: &str| CameraError::BadFrame {
        source_name: "synthetic camera".into(),
        why: format!("trigger pulse {count}: {why}"),
    };
    let deadline = tokio::time::Instant::now() + PULSE_WAIT;
    loop {
        match tokio::time::timeout_at(deadline, rx.recv()).await {
            Err(_) => return Err(timeout("never seen")),
            // The state is sampled as the pulse starts: its count is `count` or one less.
            Ok(Ok(p)) if p.state.trigger_count == count || p.state.trigger_count + 1 == count => {
                return Ok(p)
            }
            Ok(Ok(_)) | Ok(Err(broadcast::error::RecvError::Lagged(_))) => continue,
            Ok(Err(broadcast::error::RecvError::Closed)) => {
                return Err(timeout("the simulator stopped"))
            }
        }
    }
}
