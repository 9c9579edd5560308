//! `btfrig fit` as a library call: load a session, solve, compare with the truth when there is
//! one, write `report.json`, the weights and the images. Blocking (the server runs it on a
//! blocking thread); progress goes to a callback after every solver iteration.

use std::borrow::Cow;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::images;
use super::joint::{solve_joint, JointProblem};
use super::load::{load_session, read_frame, Loaded};
use super::observations::Observations;
use super::problem::{BasisSet, Problem, ShadingTable};
use super::report::{bases_of, Report};
use super::solver::{solve, IterationRecord, Options, Solution, SolverKind, Summary};
use super::truth::{compare, read_truth};
use super::FitError;
use crate::session::npy::Array;

/// Which parameter groups to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimate {
    /// Reflection parameters and weights (shape, lights, eta as recorded).
    #[default]
    Reflectance,
    /// Also the rig calibration: light positions (eq 17) and intensities per height (eq 18).
    /// Shape (distances along rays) is not estimated yet: it stays as recorded, with a warning.
    Full,
    /// Choose by the data: `reflectance` until the shape fit exists (the calibration fitted
    /// against an inaccurate range map absorbs the shape's errors, see ARCHITECTURE.md).
    Auto,
}

/// Options of a fit, as the CLI and the HTTP server (JSON) give them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// Parameter groups.
    pub estimate: Estimate,
    /// The minimiser.
    pub solver: SolverKind,
    /// Outer iterations at most.
    pub max_iterations: usize,
    /// Stop when an iteration decreases E by less than this fraction.
    pub function_tolerance: f64,
    /// Specular bases besides the three diffuse ones (the paper's 4.2 uses 1).
    pub specular_bases: usize,
    /// Plan indices of the frames to reconstruct in images (empty: three spread over the session).
    pub frames: Vec<usize>,
    /// Write the images (report.json and weights.npy are always written).
    pub images: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        let solver = Options::default();
        FitOptions {
            estimate: Estimate::Reflectance,
            solver: solver.solver,
            max_iterations: solver.max_iterations,
            function_tolerance: solver.function_tolerance,
            specular_bases: 1,
            frames: Vec::new(),
            images: true,
        }
    }
}

impl FitOptions {
    /// The solver's options.
    pub fn solver_options(&self) -> Options {
        Options {
            solver: self.solver,
            max_iterations: self.max_iterations,
            function_tolerance: self.function_tolerance,
            ..Options::default()
        }
    }

    /// Every field in range; the bad field named otherwise.
    pub fn validate(&self) -> Result<(), FitError> {
        self.solver_options().validate()?;
        if !(1..=super::linear::MAX_BASES - 3).contains(&self.specular_bases) {
            return Err(FitError::Options {
                field: "specular_bases".into(),
                why: format!("must be 1..={}", super::linear::MAX_BASES - 3),
            });
        }
        Ok(())
    }
}

/// One progress report (after the initial evaluation and every iteration).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FitProgress {
    /// Iteration (0: the start).
    pub iteration: usize,
    /// Seconds since the solve began.
    pub seconds: f64,
    /// RMS residual (8-bit units).
    pub rms: f64,
}

/// Fit `session`, write `out/report.json`, `out/weights.npy` and the images; return the report.
pub fn fit_session(
    session: &Path,
    out: &Path,
    options: &FitOptions,
    progress: &(dyn Fn(&FitProgress) + Sync),
) -> Result<Report, FitError> {
    let start = Instant::now();
    options.validate()?;
    let loaded = load_session(session, &|| {})?;
    let load_seconds = start.elapsed().as_secs_f64();
    let mut warnings = Vec::new();
    let joint = options.estimate == Estimate::Full;
    let w = match options.estimate {
        Estimate::Full => Some(
            "estimate full: shape (distances along rays) is not estimated yet; it stays as \
             recorded and the rig calibration (q, t, eta) is fitted against it, so range-map \
             errors go into the lights",
        ),
        Estimate::Auto => Some(
            "estimate auto: fitted the reflectance only (the joint fit needs the shape fit, \
             which is not built yet)",
        ),
        Estimate::Reflectance => None,
    };
    if let Some(w) = w {
        tracing::warn!("{w}");
        warnings.push(w.to_string());
    }
    for f in &loaded.skipped_frames {
        warnings.push(format!("{f}: skipped (flagged occluded)"));
    }
    let in_force = loaded.manifest.calibration;
    let obs = &loaded.observations;
    let shading = ShadingTable::new(obs);
    let problem = Problem {
        obs,
        shading: &shading,
    };
    let cancel = AtomicBool::new(false);
    // The reflectance fit with the lights as commanded: the whole fit for `reflectance`, the
    // start (and the "before" RMS of the paper's 18.2 -> 7.7) for `full`.
    let mut observer = |r: &IterationRecord| {
        progress(&FitProgress {
            iteration: r.iteration,
            seconds: r.seconds,
            rms: r.rms,
        })
    };
    let (mut solution, mut summary) = solve(
        &problem,
        &BasisSet::generic(options.specular_bases),
        &options.solver_options(),
        &mut observer,
        &cancel,
    )?;
    let mut calibration = in_force;
    let mut rms_reflectance_only = None;
    let mut eta_reference_height = None;
    let (obs, shading) = if joint {
        rms_reflectance_only = Some(summary.rms);
        // Round 1 on the observations selected with the commanded lights; round 2 (if the
        // fitted lights make some of them unusable: unlit or grazing, where the renderer or
        // the camera clamps and the smooth model would be biased) on the re-selected ones.
        let mut current: Option<Observations> = None;
        let mut round = 0;
        let relit = loop {
            round += 1;
            let cur = current.as_ref().unwrap_or(obs);
            let jp = JointProblem::new(cur, &in_force)?;
            eta_reference_height = Some(jp.reference());
            // The joint records continue the previous numbering and clock.
            let offset = summary.iterations + 1;
            let solve_seconds = summary.wall_seconds;
            let mut observer = |r: &IterationRecord| {
                progress(&FitProgress {
                    iteration: r.iteration + offset,
                    seconds: r.seconds + solve_seconds,
                    rms: r.rms,
                })
            };
            let (js, jsum) = solve_joint(
                &jp,
                &solution.set,
                &calibration,
                &options.solver_options(),
                &mut observer,
                &cancel,
            )?;
            calibration = js.calibration;
            let mut history = summary.history.clone();
            history.extend(jsum.history.iter().map(|r| IterationRecord {
                iteration: r.iteration + offset,
                seconds: r.seconds + solve_seconds,
                rms: r.rms,
            }));
            summary = Summary {
                iterations: summary.iterations + jsum.iterations + 1,
                passes: summary.passes + jsum.passes,
                rms_initial: summary.rms_initial,
                wall_seconds: solve_seconds + jsum.wall_seconds,
                history,
                ..jsum
            };
            solution = Solution {
                set: js.set,
                weights: js.weights,
                status: js.status,
            };
            let (next, dropped) = jp.reselect(&calibration);
            tracing::info!(
                round,
                dropped,
                "observations re-selected under the fitted lights"
            );
            if dropped == 0 || round == 2 {
                break jp.relit(&calibration);
            }
            current = Some(next);
        };
        let shading = ShadingTable::new(&relit);
        (Cow::Owned(relit), shading)
    } else {
        (Cow::Borrowed(obs), shading)
    };
    let obs: &Observations = &obs;

    let truth = match &loaded.manifest.truth {
        Some(rel) => match read_truth(session, rel, obs.width, obs.height) {
            Ok(t) => Some(compare(
                &t,
                obs,
                &loaded.maps.camera,
                &solution.set,
                &solution.weights,
                summary.rms,
            )),
            Err(e) => {
                warnings.push(format!("ground truth not compared: {e}"));
                None
            }
        },
        None => None,
    };

    std::fs::create_dir_all(out).map_err(|source| FitError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    write_weights(&loaded, &solution, out)?;
    let image_files = if options.images {
        write_images(&loaded, obs, &solution, &shading, options, out)?
    } else {
        Vec::new()
    };
    let report = Report {
        session: session.display().to_string(),
        solver: summary.solver.name(),
        estimate: if joint {
            vec!["reflection", "weights", "light_position", "light_intensity"]
        } else {
            vec!["reflection", "weights"]
        },
        estimate_requested: options.estimate,
        warnings,
        termination: summary.termination,
        parameters: summary.parameters,
        residuals: summary.residuals,
        rms_initial: summary.rms_initial,
        rms: summary.rms,
        rms_reflectance_only,
        wall_seconds: start.elapsed().as_secs_f64(),
        load_seconds,
        solve_seconds: summary.wall_seconds,
        iterations: summary.iterations,
        passes: summary.passes,
        history: summary.history.clone(),
        bases: bases_of(&solution.set),
        calibration,
        calibration_in_force: in_force,
        eta_reference_height,
        frames: obs.frames.len(),
        counts: obs.counts,
        held_pixels: summary.held_pixels,
        regularised_pixels: summary.regularised_pixels,
        images: image_files,
        truth,
    };
    super::report::write(&report, out)?;
    Ok(report)
}

/// `weights.npy`: float32 `[H, W, N]`, NaN where the fit has no pixel.
fn write_weights(loaded: &Loaded, solution: &Solution, out: &Path) -> Result<(), FitError> {
    let obs = &loaded.observations;
    let n = solution.set.len();
    let (w, h) = (obs.width as usize, obs.height as usize);
    let mut a = Array::filled(&[h, w, n], f32::NAN);
    for (p, px) in obs.pixels.iter().enumerate() {
        let k = px.v as usize * w + px.u as usize;
        for m in 0..n {
            a.data[k * n + m] = solution.weights[p * n + m] as f32;
        }
    }
    let path = out.join("weights.npy");
    crate::session::atomic::write_atomic(&path, &a.to_bytes())
        .map_err(|source| FitError::Io { path, source })
}

/// The frames to picture: the requested plan indices that exist, else three spread evenly.
fn chosen_frames(loaded: &Loaded, requested: &[usize]) -> Vec<usize> {
    let frames = &loaded.observations.frames;
    let picked: Vec<usize> = requested
        .iter()
        .filter_map(|&i| frames.iter().position(|f| f.index == i))
        .collect();
    if !picked.is_empty() {
        return picked;
    }
    let n = frames.len();
    let mut out: Vec<usize> = [1, 3, 5].iter().map(|k| k * n / 6).collect();
    out.dedup();
    out
}

fn write_images(
    loaded: &Loaded,
    obs: &Observations,
    solution: &Solution,
    shading: &ShadingTable,
    options: &FitOptions,
    out: &Path,
) -> Result<Vec<String>, FitError> {
    let dir = out.join("images");
    std::fs::create_dir_all(&dir).map_err(|source| FitError::Io {
        path: dir.clone(),
        source,
    })?;
    let mut files = Vec::new();
    let mut put = |name: String, img: &image::RgbImage| -> Result<(), FitError> {
        images::write_png(img, &dir.join(&name))?;
        files.push(format!("images/{name}"));
        Ok(())
    };
    let cam = &loaded.manifest.camera;
    let bbox = images::bounding_box(obs, 8);
    let crop = |img: &image::RgbImage, (x, y, w, h): (u32, u32, u32, u32)| {
        image::imageops::crop_imm(img, x, y, w, h).to_image()
    };
    for f in chosen_frames(loaded, &options.frames) {
        let info = &obs.frames[f];
        let record = loaded
            .manifest
            .frames
            .iter()
            .find(|r| r.index == info.index)
            .ok_or_else(|| FitError::Data(format!("frame {} not in the manifest", info.index)))?;
        let decoded = read_frame(&loaded.dir, record, cam.width, cam.height)?;
        let input = images::input_image(decoded.raw(), &loaded.encoding, cam.width, cam.height);
        let r = images::render_frame(obs, &solution.set, &solution.weights, f);
        let tag = format!("{:04}", info.index);
        put(format!("reconstruction_{tag}.png"), &r.reconstruction)?;
        put(format!("diffuse_{tag}.png"), &r.diffuse)?;
        put(format!("specular_{tag}.png"), &r.specular)?;
        let panels = [&input, &r.reconstruction, &r.diffuse, &r.specular].map(|p| crop(p, bbox));
        let s = images::strip(&panels.iter().collect::<Vec<_>>());
        put(format!("strip_{tag}.png"), &s)?;
    }
    let n = solution.set.len();
    put(
        "albedo.png".into(),
        &images::albedo_map(obs, n, &solution.weights),
    )?;
    for m in 0..n {
        let (img, _) = images::weight_map(obs, n, &solution.weights, m);
        put(format!("weights_{m}.png"), &img)?;
    }
    let (heat, _) = images::residual_map(obs, &solution.set, &solution.weights, &shading.abq);
    put("residuals.png".into(), &heat)?;
    Ok(files)
}
