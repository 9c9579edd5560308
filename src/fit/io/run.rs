//! `btfrig fit` as a library call: load a session, run the strategy, compare with the truth
//! when there is one, write `report.json`, the weights, the distances and the images. Blocking
//! (the server runs it on a blocking thread); progress goes to a callback after every
//! iteration; a raised [`Cancel`] stops it at the next check, and the report of the last
//! accepted iterate is still written, marked `Cancelled`.

use std::path::Path;
use std::time::Instant;

use super::images;
use super::load::{load_session_with, read_frame, LoadOptions, Loaded};
use super::report::{bases_of, CalibrationStandardError, HeldOutFrame, Holdout, Report};
use super::truth::{compare, read_truth, shape_errors, Truth};
use crate::fit::censor::Saturation;
use crate::fit::minimize::{Cancel, Control, IterationRecord, Recorder, Solution, Termination};
use crate::fit::observations::{Observations, ShapeMaps};
use crate::fit::problem::ShadingTable;
use crate::fit::problem::{CalibrationProblem, GlobalsNormal};
use crate::fit::select;
use crate::fit::strategy::{self, Anchor, AsCommanded, Input, ShapeFit};
use crate::fit::FitError;
use crate::session::npy::Array;

pub use crate::fit::options::{Estimate, FitOptions};

/// One progress report: the fit's iteration record.
pub type FitProgress = IterationRecord;

/// Fit `session`, write `out/report.json`, `out/weights.npy`, `out/distance.npy` (a shape fit)
/// and the images; return the report. A cancelled fit writes its report and arrays (no
/// images) for the last accepted iterate, with `termination` `Cancelled`.
pub fn fit_session(
    session: &Path,
    out: &Path,
    options: &FitOptions,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &Cancel,
) -> Result<Report, FitError> {
    fit_session_keeping_start(session, out, options, progress, cancel).map(|(r, _)| r)
}

/// [`fit_session`], also returning the reflectance-only model with the lights as commanded
/// of a fit that estimated the calibration (what `relight::holdout` compares the refined one
/// with on the held-out frames).
pub fn fit_session_keeping_start(
    session: &Path,
    out: &Path,
    options: &FitOptions,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &Cancel,
) -> Result<(Report, Option<AsCommanded>), FitError> {
    let start = Instant::now();
    options.validate()?;
    // `--estimate auto` keeps the bounds of saturated samples, so that censoring them can be
    // one of its candidates.
    let saturation = match (options.estimate, options.saturation) {
        (Estimate::Auto, Saturation::Auto) => Saturation::Censored,
        (_, s) => s,
    };
    let load = LoadOptions {
        holdout: options.held_out(),
        falloff: options.falloff,
        saturation,
    };
    let loaded = load_session_with(session, &load, &|| {})?;
    let load_seconds = start.elapsed().as_secs_f64();
    let mut warnings: Vec<String> = loaded
        .skipped_frames
        .iter()
        .map(|f| format!("{}: skipped (flagged {})", f.file, f.flags.join(", ")))
        .collect();
    if let Some(s) = &loaded.start {
        warnings.push(format!(
            "range: none; the shape starts from photometric stereo ({} of {} mask pixels, \
             nearest point at {:.1} mm from the object distance {:.1} mm)",
            s.pixels, s.mask_pixels, s.scale.nearest_mm, s.scale.object_distance_mm
        ));
    }
    let input = Input {
        observations: &loaded.observations,
        maps: &loaded.maps,
        in_force: loaded.manifest.calibration,
        anchor: match &loaded.start {
            None => Anchor::Range,
            Some(s) => Anchor::NearestPoint(s.scale.nearest_mm),
        },
        warm: None,
    };
    let mut observer = |r: &IterationRecord| progress(r);
    let control = Control::new(cancel.clone());
    let (fitted, model_selection, in_force) = if options.estimate == Estimate::Auto {
        let s = select::fit(&input, options, &mut observer, &control)?;
        (s.fitted, Some(s.selection), s.in_force)
    } else {
        let mut rec = Recorder::new(&mut observer);
        let fitted = strategy::fit(&input, options, &mut rec, &control)?;
        (fitted, None, input.in_force)
    };
    let summary = &fitted.summary;
    let obs = &fitted.observations;
    let solution = &fitted.solution;
    let cancelled = matches!(summary.termination, Termination::Cancelled);
    if summary.termination != Termination::Converged {
        warnings.push(format!("{:?}: {}", summary.termination, summary.message));
    }

    let standard_error = (fitted.groups.contains(&"light_position") && !cancelled).then(|| {
        calibration_standard_error(obs, solution, &fitted.calibration, fitted.normal.as_ref())
    });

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
                if let Some(s) = &fitted.shape {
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
    write_weights(obs, solution, out)?;
    if let Some(s) = &fitted.shape {
        write_distance(&s.fitted, out)?;
    } else if loaded.start.is_some() {
        // The shape the fit held came from the images, not from a file in the session.
        write_distance(&loaded.maps, out)?;
    }
    let image_files = if options.images && !cancelled {
        let shading = ShadingTable::new(obs);
        let mut files = write_images(&loaded, obs, solution, &shading, options, out)?;
        if let Some(s) = &fitted.shape {
            files.extend(write_normal_maps(s, obs, truth_arrays.as_ref(), out)?);
        }
        files
    } else {
        Vec::new()
    };
    // Flagged, not warned: a few weights fitted to noise where a lobe is barely seen are
    // ordinary (the paper vase: 84 of 33,812 pixels).
    let weight_outliers =
        crate::fit::sanity::weight_outliers(obs, &solution.set, &solution.weights);
    let report = Report {
        session: session.display().to_string(),
        solver: summary.method.name(),
        estimate: fitted.groups.clone(),
        estimate_requested: options.estimate,
        warnings,
        termination: summary.termination,
        termination_message: summary.message.clone(),
        parameters: summary.parameters,
        residuals: summary.residuals,
        rms_initial: summary.rms_initial,
        rms: summary.rms,
        rms_reflectance_only: fitted.rms_reflectance_only,
        wall_seconds: start.elapsed().as_secs_f64(),
        load_seconds,
        solve_seconds: summary.wall_seconds,
        iterations: summary.iterations,
        passes: summary.passes,
        history: summary.history.clone(),
        bases: bases_of(&solution.set),
        calibration: fitted.calibration,
        calibration_in_force: in_force,
        eta_reference_height: fitted.eta_reference_height,
        frames: obs.frames.len(),
        frames_per_height: std::array::from_fn(|h| {
            obs.frames.iter().filter(|f| f.height == h).count()
        }),
        counts: obs.counts,
        held_pixels: summary.held_pixels,
        regularised_pixels: summary.regularised_pixels,
        images: image_files,
        truth,
        calibration_standard_error: standard_error,
        skipped_frames: loaded.skipped_frames.clone(),
        exposures_s: crate::session::inspect::exposures_of(&loaded.manifest),
        holdout: holdout_of(&loaded, options),
        initial_shape: loaded.start.clone(),
        robust: fitted.robust,
        rms_weighted: fitted.rms_weighted,
        censoring: fitted.censoring,
        weight_outliers,
        weight_prior: obs
            .weight_prior
            .as_ref()
            .map(|p| crate::fit::weight_prior::PriorReport::of(options.weight_prior, p, obs)),
        model_selection,
    };
    super::report::write(&report, out)?;
    Ok((report, fitted.as_commanded))
}

/// The fitted calibration's standard errors over the final observations (their lights are
/// under `calibration`), given the fitted shape: from the fit's final normal matrix when it
/// left one, from a pass otherwise.
fn calibration_standard_error(
    obs: &Observations,
    solution: &Solution,
    calibration: &crate::geometry::Calibration,
    normal: Option<&GlobalsNormal>,
) -> CalibrationStandardError {
    let started = Instant::now();
    let errors = CalibrationProblem::new(obs, calibration)
        .map_err(|e| e.to_string())
        .and_then(|p| match normal {
            Some(normal) => p.standard_errors_from(&solution.set, calibration, normal),
            None => p.standard_errors(&solution.set, calibration, &solution.weights),
        });
    tracing::info!(
        seconds = started.elapsed().as_secs_f64(),
        reused = normal.is_some(),
        "calibration standard errors"
    );
    match errors {
        Ok(e) => CalibrationStandardError::of(&e),
        Err(why) => CalibrationStandardError::undetermined(why),
    }
}

/// The held-out frames, not yet compared (`None` without `--holdout`).
fn holdout_of(loaded: &Loaded, options: &FitOptions) -> Option<Holdout> {
    (!loaded.held_out.is_empty()).then(|| Holdout {
        frames: loaded
            .held_out
            .iter()
            .map(|f| HeldOutFrame {
                index: f.index,
                height: f.height,
                angle_deg: f.angle_deg,
                file: f.file.clone(),
                rms: None,
                observations: 0,
                image: None,
            })
            .collect(),
        every: (options.holdout_every > 0).then_some(options.holdout_every),
        rms: None,
        observations: 0,
        rms_as_commanded: None,
        rms_refined: None,
        paired_observations: 0,
    })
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
    shape: &ShapeFit,
    after: &Observations,
    truth: Option<&Truth>,
    out: &Path,
) -> Result<Vec<String>, FitError> {
    let before = &shape.before;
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
    if let Some(prior) = &obs.weight_prior {
        put("weight_prior.png".into(), &images::prior_map(obs, prior))?;
    }
    let (heat, _) = images::residual_map(obs, &solution.set, &solution.weights, &shading.lit);
    put("residuals.png".into(), &heat)?;
    Ok(files)
}
