//! Each recorded iterate of a solve against the synthetic ground truth: the median normal
//! error of the shape it had reached and the worst light position error under its
//! calibration. Computed after the solve from the iterates its recorder kept
//! (`Recorder::keeping_iterates`), so the timing is not disturbed.

use nalgebra::Vector3;
use serde::Serialize;

use crate::fit::io::load::Loaded;
use crate::fit::io::truth::{normal_errors, Truth};
use crate::fit::minimize::summary::Snapshot;
use crate::fit::observations::{with_geometry, Observations, ShapeMaps};
use crate::fit::problem::CalibrationBlock;
use crate::fit::{FitError, IterationRecord};
use crate::geometry::Calibration;

/// One point of a solver's curve.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CurvePoint {
    /// Iterations so far (0: the start).
    pub iteration: usize,
    /// Stage of the solve (the full fit: reflectance start, then selection rounds).
    pub stage: usize,
    /// Wall seconds since the solve began.
    pub seconds: f64,
    /// Evaluation passes over the observations so far (within a stage spread over its
    /// records, [`spread_passes`]).
    pub passes: usize,
    /// RMS (8-bit units) of the stage's objective.
    pub rms: f64,
    /// Median angle between the iterate's normals and the true ones (degrees).
    pub normal_error_deg: f64,
    /// Largest distance between a frame's light under the iterate's calibration and its true
    /// light (mm).
    pub light_error_mm: f64,
}

/// The truth of one scene, ready to score iterates.
pub struct TruthCurve {
    truth: Truth,
    /// The pixels scored (the shape fit's interior pixels), without samples.
    pixels: Observations,
    /// The shape every solver starts from (a snapshot's distances are written into it).
    start: ShapeMaps,
    /// Every frame's commanded rig light.
    block: CalibrationBlock,
    /// Every frame's true light, in the block's frame order.
    true_lights: Vec<Vector3<f64>>,
    in_force: Calibration,
}

impl TruthCurve {
    /// The scorer of `loaded`'s iterates against `truth`; `pixels` are the ones to score,
    /// `start` the start shape.
    pub fn new(
        loaded: &Loaded,
        truth: Truth,
        pixels: &Observations,
        start: &ShapeMaps,
    ) -> Result<TruthCurve, FitError> {
        let frames = &loaded.observations.frames;
        let in_force = loaded.manifest.calibration;
        let block = CalibrationBlock::new(frames, &in_force)?;
        let true_lights = frames
            .iter()
            .map(|f| {
                truth
                    .manifest
                    .lights
                    .iter()
                    .find(|l| l.index == f.index)
                    .map(|l| Vector3::from(l.light_object))
                    .ok_or_else(|| FitError::Data(format!("{}: no true light", f.file)))
            })
            .collect::<Result<_, _>>()?;
        // The pixels' geometry alone: no frame, observation, prior or pool.
        let pixels = Observations {
            frames: Vec::new(),
            pixels: pixels.pixels.clone(),
            offsets: vec![0; pixels.pixels.len() + 1],
            weight_prior: None,
            pool: None,
            ..pixels.emptied()
        };
        Ok(TruthCurve {
            truth,
            pixels,
            start: start.clone(),
            block,
            true_lights,
            in_force,
        })
    }

    /// Median normal error (degrees) of the shape `maps`.
    fn normal_error(&self, maps: &ShapeMaps) -> f64 {
        normal_errors(&self.truth, &with_geometry(&self.pixels, maps)).0
    }

    /// Worst light error (mm) under `calib`.
    fn light_error(&self, calib: &Calibration) -> f64 {
        self.block
            .lights(calib)
            .iter()
            .zip(&self.true_lights)
            .map(|(l, t)| (l.position - t).norm())
            .fold(0.0, f64::max)
    }

    /// The curve of a solve: one point per record of `history`, each scored at the last
    /// iterate kept at or before it (`snapshots` as `Recorder::snapshots` gives them). Before
    /// any shape or calibration is kept, the start's are scored.
    pub fn curve(
        &self,
        history: &[IterationRecord],
        snapshots: &[(usize, Snapshot)],
    ) -> Vec<CurvePoint> {
        let mut maps = self.start.clone();
        let w = maps.camera.width() as usize;
        let mut calib = self.in_force;
        let mut errors = (self.normal_error(&maps), self.light_error(&calib));
        let mut next = snapshots.iter().peekable();
        history
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let mut changed = false;
                while let Some((_, s)) = next.next_if(|(at, _)| *at <= i) {
                    if let Some(d) = &s.distances {
                        for &((u, v), l) in d {
                            maps.range[v as usize * w + u as usize] = l as f32;
                        }
                        changed = true;
                    }
                    if let Some(c) = s.calibration {
                        calib = c;
                        changed = true;
                    }
                }
                if changed {
                    errors = (self.normal_error(&maps), self.light_error(&calib));
                }
                CurvePoint {
                    iteration: r.iteration,
                    stage: r.stage,
                    seconds: r.seconds,
                    passes: r.passes,
                    rms: r.rms,
                    normal_error_deg: errors.0,
                    light_error_mm: errors.1,
                }
            })
            .collect()
    }
}

/// Spread each stage's evaluation passes over its records, in proportion to the records'
/// order: the minimisers count a stage's passes once, at its end, so a record carries the
/// count of the stages before it. `total` is the whole solve's. An approximation within a
/// stage (exact at every stage's end); counting per iteration in `fit::minimize` would make it
/// exact.
pub fn spread_passes(curve: &mut [CurvePoint], total: usize) {
    let mut a = 0;
    while a < curve.len() {
        let stage = curve[a].stage;
        let b = (a..curve.len())
            .find(|&i| curve[i].stage != stage)
            .unwrap_or(curve.len());
        let (p0, p1) = (
            curve[a].passes as f64,
            curve.get(b).map_or(total, |p| p.passes) as f64,
        );
        let n = (b - a) as f64;
        for (k, p) in curve[a..b].iter_mut().enumerate() {
            p.passes = (p0 + (p1 - p0) * (k + 1) as f64 / n).round() as usize;
        }
        a = b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(stage: usize, passes: usize) -> CurvePoint {
        CurvePoint {
            iteration: 0,
            stage,
            seconds: 0.0,
            passes,
            rms: 1.0,
            normal_error_deg: 0.0,
            light_error_mm: 0.0,
        }
    }

    #[test]
    fn spreads_each_stage_up_to_the_next_stages_count() {
        // Stage 0: 4 records, 8 passes (counted when stage 1 began); stage 1: 2 records, 6 more.
        let mut c: Vec<_> = [(0, 0), (0, 0), (0, 0), (0, 0), (1, 8), (1, 8)]
            .map(|(s, p)| point(s, p))
            .to_vec();
        spread_passes(&mut c, 14);
        let got: Vec<usize> = c.iter().map(|p| p.passes).collect();
        assert_eq!(got, [2, 4, 6, 8, 11, 14]);
    }
}
