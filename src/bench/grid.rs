//! Which synthetic scenes `btfrig bench` runs: a pixel sweep at the paper's 102 frames and a
//! frame sweep at the paper's ~35,000 pixels (not the cross product: the 140k x 324 corner
//! alone would take longer than the rest of the bench and ~2.5 GB), and the time limit the
//! slow solvers get. Pure: a scene here is a recipe, [`SceneSpec::config`] the config that
//! `synth` renders.

use serde::Serialize;

use crate::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use crate::synth::Size;

/// Focal-length factor of the largest scene: the paper camera zoomed twice, so the vase fills
/// ~4 times its ~35,000 pixels (~140,000; it still fits the 640x480 image).
pub const ZOOM_140K: f64 = 2.0;

/// Image scale of [`Pixels::Tiny`] relative to [`Size::Small`] (the test grid's scenes).
const TINY_SCALE: f64 = 0.45;

/// How many object pixels a scene has (the vase through the default camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pixels {
    /// A test scene: [`Size::Small`] shrunk again (~1,100 pixels); seconds in a debug build.
    Tiny,
    /// [`Size::Small`]: ~5,600 pixels.
    Small5k,
    /// [`Size::Paper`]: ~35,000 pixels, the paper's 4.2.
    Paper35k,
    /// The paper camera zoomed by [`ZOOM_140K`]: ~140,000 pixels.
    Zoom140k,
}

/// Which lamp positions a scene has.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Frames {
    /// Heights 2 and 3 (250 and 500 mm) x 17 angles (-80..80 in 10 degree steps): 34.
    Sparse34,
    /// The default plan: heights 1, 2, 3 x 35 angles less 3 occluding: 102 (the paper's 4.2).
    Paper102,
    /// Every height 0..5 x 54 angles (-132.5..132.5 in 5 degree steps): 324, the paper's 4.3
    /// (6 heights x 54 positions), the 4 occluding ones included.
    All324,
    /// The test grid: heights 2 and 3 x 6 angles: 12.
    Tiny12,
    /// The test grid: heights 2 and 3 x 12 angles: 24.
    Tiny24,
}

/// One scene of a grid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneSpec {
    /// Its name in bench.json, the table and the plots (e.g. `35k-px-102-frames`).
    pub name: String,
    /// Object pixels.
    pub pixels: Pixels,
    /// Lamp positions.
    pub frames: Frames,
    /// Seed of textures, calibration offset, range and image noise.
    pub seed: u64,
}

impl SceneSpec {
    /// The scene named after its size and frames.
    pub fn new(pixels: Pixels, frames: Frames) -> SceneSpec {
        let px = match pixels {
            Pixels::Tiny => "1k",
            Pixels::Small5k => "5k",
            Pixels::Paper35k => "35k",
            Pixels::Zoom140k => "140k",
        };
        let n = match frames {
            Frames::Sparse34 => 34,
            Frames::Paper102 => 102,
            Frames::All324 => 324,
            Frames::Tiny12 => 12,
            Frames::Tiny24 => 24,
        };
        SceneSpec {
            name: format!("{px}-px-{n}-frames"),
            pixels,
            frames,
            seed: 1,
        }
    }

    /// The config `synth` renders the scene from: the embedded default's vase with the
    /// paper's calibration error and range noise (the joint problem every solver faces),
    /// its camera and plan changed as the spec says.
    pub fn config(&self) -> Result<Config, super::BenchError> {
        let mut config = Config::embedded_default()?;
        let spec = &mut config.camera.synthetic;
        spec.scene = SceneKind::Vase;
        spec.seed = self.seed;
        spec.calibration_error = CalibrationError::Paper;
        spec.range_noise = RangeNoiseKind::Paper;
        let camera = &mut config.camera;
        match self.pixels {
            Pixels::Tiny => {
                Size::Small.apply(camera);
                scale(camera, TINY_SCALE);
            }
            Pixels::Small5k => Size::Small.apply(camera),
            Pixels::Paper35k => Size::Paper.apply(camera),
            Pixels::Zoom140k => {
                camera.fx *= ZOOM_140K;
                camera.fy *= ZOOM_140K;
            }
        }
        let plan = &mut config.plan;
        let (heights, start, stop, step): (&[usize], f64, f64, f64) = match self.frames {
            Frames::Sparse34 => (&[2, 3], -80.0, 80.0, 10.0),
            Frames::Paper102 => (&[1, 2, 3], -85.0, 85.0, 5.0),
            Frames::All324 => (&[0, 1, 2, 3, 4, 5], -132.5, 132.5, 5.0),
            Frames::Tiny12 => (&[2, 3], -75.0, 75.0, 30.0),
            Frames::Tiny24 => (&[2, 3], -82.5, 82.5, 15.0),
        };
        plan.heights = heights.to_vec();
        (plan.start_deg, plan.stop_deg, plan.step_deg) = (start, stop, step);
        config.validate()?;
        if self.frames == Frames::All324 {
            // The paper's 6 x 54 whole: the 4 positions of height 1 whose bulb passes in front
            // of the object are taken too (a synthetic frame does not show the bulb).
            let skipped = crate::rig::plan::Plan::from_config(&config)
                .map_err(crate::synth::SynthError::from)?
                .skipped;
            config.plan.force_include = skipped
                .iter()
                .map(|s| crate::config::PositionRef {
                    height: s.height,
                    angle_deg: s.angle_deg,
                })
                .collect();
        }
        Ok(config)
    }
}

/// Scale the image and intrinsics of `camera` (no projection matrix) by `s` about the origin
/// pixel's corner, as [`Size::Small`] does.
fn scale(camera: &mut crate::config::CameraConfig, s: f64) {
    let shift = 0.5 * (s - 1.0);
    camera.width = ((f64::from(camera.width) * s).round() as u32).max(1);
    camera.height = ((f64::from(camera.height) * s).round() as u32).max(1);
    camera.fx *= s;
    camera.fy *= s;
    camera.cx = camera.cx * s + shift;
    camera.cy = camera.cy * s + shift;
}

/// How long the solvers other than ours may run on one scene: `factor` times our full fit's
/// wall time on it, at least `min_seconds`, at most `max_seconds`. The paper's BDCG is far
/// slower (`fit-bench --joint` gives it 20 times ours and it still does not get there): the
/// limit bounds the bench and the plots show where it was cut.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeLimit {
    /// Multiple of our fit's wall time.
    pub factor: f64,
    /// Floor (seconds).
    pub min_seconds: f64,
    /// Ceiling (seconds).
    pub max_seconds: f64,
}

impl TimeLimit {
    /// The limit after our fit took `ours` seconds.
    pub fn seconds(&self, ours: f64) -> f64 {
        (self.factor * ours).clamp(self.min_seconds, self.max_seconds)
    }
}

/// The scenes of one bench and the slow solvers' time limit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Grid {
    /// `full`, `quick` or `tiny`.
    pub name: &'static str,
    /// In run order.
    pub scenes: Vec<SceneSpec>,
    /// The slow solvers' limit.
    pub time_limit: TimeLimit,
}

/// The full bench's limit: 3 times ours, 5 to 150 s.
pub const FULL_LIMIT: TimeLimit = TimeLimit {
    factor: 3.0,
    min_seconds: 5.0,
    max_seconds: 150.0,
};

impl Grid {
    /// `btfrig bench`: pixels 5k, 35k, 140k at 102 frames; frames 34, 102, 324 at 35k pixels
    /// (5 scenes; ~10-15 minutes on 2 cores).
    pub fn full() -> Grid {
        use Frames::*;
        use Pixels::*;
        Grid {
            name: "full",
            scenes: [
                (Small5k, Paper102),
                (Paper35k, Sparse34),
                (Paper35k, Paper102),
                (Paper35k, All324),
                (Zoom140k, Paper102),
            ]
            .map(|(p, f)| SceneSpec::new(p, f))
            .to_vec(),
            time_limit: FULL_LIMIT,
        }
    }

    /// `btfrig bench --quick`: 5k pixels at 34 and 102 frames, 35k at 34 (under 2 minutes).
    pub fn quick() -> Grid {
        use Frames::*;
        use Pixels::*;
        Grid {
            name: "quick",
            scenes: [
                (Small5k, Sparse34),
                (Small5k, Paper102),
                (Paper35k, Sparse34),
            ]
            .map(|(p, f)| SceneSpec::new(p, f))
            .to_vec(),
            time_limit: TimeLimit {
                factor: 2.0,
                min_seconds: 2.0,
                max_seconds: 20.0,
            },
        }
    }

    /// The test grid: two tiny scenes (12 and 24 frames), the slow solvers cut at 1-3 s.
    pub fn tiny() -> Grid {
        Grid {
            name: "tiny",
            scenes: [Frames::Tiny12, Frames::Tiny24]
                .map(|f| SceneSpec::new(Pixels::Tiny, f))
                .to_vec(),
            time_limit: TimeLimit {
                factor: 1.0,
                min_seconds: 1.0,
                max_seconds: 3.0,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::plan::Plan;

    /// The frame counts the names promise are the plans' (occluding positions skipped).
    #[test]
    fn plans_have_the_promised_frames() {
        for (frames, want) in [
            (Frames::Sparse34, 34),
            (Frames::Paper102, 102),
            (Frames::All324, 324),
            (Frames::Tiny12, 12),
            (Frames::Tiny24, 24),
        ] {
            let config = SceneSpec::new(Pixels::Paper35k, frames)
                .config()
                .expect("config");
            let plan = Plan::from_config(&config).expect("plan");
            assert_eq!(plan.positions.len(), want, "{frames:?}");
        }
    }
}
