//! `btfrig fit` as a library call: load a session, solve, compare with the truth when there is
//! one, write `report.json`, the weights and the images. Blocking (the server runs it on a
//! blocking thread); progress goes to a callback after every solver iteration.

use std::borrow::Cow;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::full::{estimate_calibration, estimate_full};
use super::images;
use super::load::{load_session, read_frame, Loaded};
use super::observations::{retain_usable, smoothed, with_geometry, Observations, ShapeMaps};
use super::problem::{BasisSet, Problem, ShadingTable};
use super::report::{bases_of, Report};
use super::shape::interior;
use super::solver::{solve, IterationRecord, Options, Solution, SolverKind};
use super::truth::{compare, read_truth, shape_errors, Truth};
use super::FitError;
use crate::session::npy::Array;

/// Which parameter groups to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimate {
    /// Reflection parameters and weights (shape, lights, eta as recorded).
    Reflectance,
    /// Also the shape (distances along rays, from the range map) and the rig calibration:
    /// light positions (eq 17) and intensities per height (eq 18); see `fit::full`.
    Full,
    /// Choose by the data: `full` where a range map is present, which every session that loads
    /// has. The default for the CLI and for a scan's fit over HTTP, so that every session's
    /// refined calibration becomes the rig's for the next one.
    #[default]
    Auto,
    /// The rig calibration with the shape held as recorded (an object of exactly known shape,
    /// e.g. a calibration target); on a noisy range map the lights absorb the shape's errors.
    Calibration,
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
    /// Stop when an iteration decreases E by less than this fraction (a shape fit stops at
    /// `shape_lm::STALL_TOLERANCE`, 1e-6, if this is smaller).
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
            estimate: Estimate::default(),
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

/// Passes of [`smoothed`] over the range map before a shape fit starts from it.
pub const SMOOTHING_PASSES: usize = 3;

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
    // `auto` is `full`: every session that loads has a range map to start the shape from.
    let joint = matches!(options.estimate, Estimate::Full | Estimate::Auto);
    let calibrate = options.estimate == Estimate::Calibration;
    for f in &loaded.skipped_frames {
        warnings.push(format!("{f}: skipped (flagged occluded)"));
    }
    let in_force = loaded.manifest.calibration;
    // The shape fit fits interior pixels only (see `fit::shape`: a one-sided rim pixel is a
    // node whose distance its neighbours set); every figure of a full fit is over that set.
    let interior_obs;
    let start_maps = smoothed(&loaded.maps, SMOOTHING_PASSES);
    let obs = if joint {
        // The selection was made under the raw range normals (10-20 degrees off); the
        // observations unusable under the smoothed ones (mostly clamped past the terminator)
        // would pull the first round away (paper vase, seed 1: without this selection the fit
        // took 30.4 s instead of 24.3, worst eta 0.00032 instead of 0.00024, lights 0.67 vs
        // 0.68 mm; under the old 1e-6 ridge it was lights 11.6 -> 4.4 mm).
        interior_obs =
            retain_usable(&with_geometry(&interior(&loaded.observations), &start_maps)).0;
        &interior_obs
    } else {
        &loaded.observations
    };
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
    let mut shape_fit = None;
    let (obs, shading) = if calibrate {
        rms_reflectance_only = Some(summary.rms);
        let (sol, sum, calib, reference, relit) = estimate_calibration(
            obs,
            &in_force,
            solution,
            summary,
            &options.solver_options(),
            progress,
            &cancel,
        )?;
        solution = sol;
        summary = sum;
        calibration = calib;
        eta_reference_height = Some(reference);
        let shading = ShadingTable::new(&relit);
        (Cow::Owned(relit), shading)
    } else if joint {
        rms_reflectance_only = Some(summary.rms);
        let full = estimate_full(
            obs,
            &start_maps,
            &loaded.maps,
            &in_force,
            solution,
            summary,
            &options.solver_options(),
            progress,
            &cancel,
        )?;
        solution = full.solution;
        summary = full.summary;
        calibration = full.calibration;
        eta_reference_height = Some(full.reference_height);
        let shading = ShadingTable::new(&full.observations);
        shape_fit = Some(ShapeOut {
            before: interior(&loaded.observations),
            nodes: full.nodes,
            initial: full.initial,
            fitted: full.distance,
        });
        (Cow::Owned(full.observations), shading)
    } else {
        (Cow::Borrowed(obs), shading)
    };
    let obs: &Observations = &obs;

    let mut truth_arrays = None;
    let truth = match &loaded.manifest.truth {
        Some(rel) => match read_truth(session, rel, obs.width, obs.height) {
            Ok(t) => {
                let mut report = compare(
                    &t,
                    obs,
                    &loaded.maps.camera,
                    &solution.set,
                    &solution.weights,
                    summary.rms,
                );
                if let Some(s) = &shape_fit {
                    report.shape = Some(shape_errors(
                        &t,
                        &s.before,
                        obs,
                        &s.nodes,
                        &s.initial.range,
                        &s.fitted.range,
                    ));
                }
                truth_arrays = Some(t);
                Some(report)
            }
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
    write_weights(obs, &solution, out)?;
    if let Some(s) = &shape_fit {
        write_distance(&s.fitted, out)?;
    }
    let image_files = if options.images {
        let mut files = write_images(&loaded, obs, &solution, &shading, options, out)?;
        if let Some(s) = &shape_fit {
            files.extend(write_normal_maps(
                &s.before,
                obs,
                truth_arrays.as_ref(),
                out,
            )?);
        }
        files
    } else {
        Vec::new()
    };
    let report = Report {
        session: session.display().to_string(),
        solver: summary.solver.name(),
        estimate: if joint {
            vec![
                "reflection",
                "weights",
                "shape",
                "light_position",
                "light_intensity",
            ]
        } else if calibrate {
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

/// What a shape fit adds to the outputs.
struct ShapeOut {
    /// The fitted pixels with the range map's normals (the "before" of figure 9).
    before: Observations,
    /// Pixels whose distance was fitted.
    nodes: Vec<(u32, u32)>,
    /// Mask and range as recorded.
    initial: ShapeMaps,
    /// The same with the fitted distances.
    fitted: ShapeMaps,
}

/// `distance.npy`: the fitted shape, float32 `[H, W]` mm along each ray (the range map where
/// the fit had no node, NaN outside the mask) — a range map the next fit can start from.
fn write_distance(fitted: &ShapeMaps, out: &Path) -> Result<(), FitError> {
    let (w, h) = (
        fitted.camera.width() as usize,
        fitted.camera.height() as usize,
    );
    let mut a = Array::filled(&[h, w], f32::NAN);
    for (k, (&m, &l)) in fitted.mask.iter().zip(&fitted.range).enumerate() {
        if m {
            a.data[k] = l;
        }
    }
    let path = out.join("distance.npy");
    crate::session::atomic::write_atomic(&path, &a.to_bytes())
        .map_err(|source| FitError::Io { path, source })
}

/// Figure 9: the normal maps before (range map) and after the shape fit, with the truth and
/// error maps (0 to 10 degrees) on synthetic sessions, and a strip of them.
fn write_normal_maps(
    before: &Observations,
    after: &Observations,
    truth: Option<&Truth>,
    out: &Path,
) -> Result<Vec<String>, FitError> {
    let dir = out.join("images");
    let mut files = Vec::new();
    let mut put = |name: &str, img: &image::RgbImage| -> Result<(), FitError> {
        images::write_png(img, &dir.join(name))?;
        files.push(format!("images/{name}"));
        Ok(())
    };
    let bbox = images::bounding_box(after, 8);
    let crop = |img: &image::RgbImage| {
        let (x, y, w, h) = bbox;
        image::imageops::crop_imm(img, x, y, w, h).to_image()
    };
    let (b, a) = (images::normal_map(before), images::normal_map(after));
    put("normals_before.png", &b)?;
    put("normals_after.png", &a)?;
    let mut panels = vec![crop(&b), crop(&a)];
    if let Some(t) = truth {
        let n = &t.normals.data;
        let truth_map = images::normal_map_of(after, n);
        put("normals_truth.png", &truth_map)?;
        let eb = images::normal_error_map(before, n, 10.0);
        let ea = images::normal_error_map(after, n, 10.0);
        put("normal_error_before.png", &eb)?;
        put("normal_error_after.png", &ea)?;
        panels.extend([crop(&truth_map), crop(&eb), crop(&ea)]);
    }
    put(
        "normals_before_after.png",
        &images::strip(&panels.iter().collect::<Vec<_>>()),
    )?;
    Ok(files)
}

/// `weights.npy`: float32 `[H, W, N]`, NaN where the fit has no pixel.
fn write_weights(obs: &Observations, solution: &Solution, out: &Path) -> Result<(), FitError> {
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
