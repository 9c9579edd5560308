//! `btfrig fit --holdout K`: after the fit, the fitted model under each held-out frame's lamp
//! against that frame as measured, exactly as `btfrig render FIT --frame N --compare` makes
//! it (docs/render.md: the fit read back, the frame's commanded lamp through the fitted
//! calibration, the RMS over the fitted pixels usable under it and unsaturated). Writes
//! `holdout/frame-NNN.png` (measured | rendered | difference) and fills report.json's
//! `holdout`. For a fit that estimated the rig calibration it also compares, over the same
//! observations, the reflectance-only model with the lights as commanded against the final
//! model with the lights as refined (`holdout.rms_as_commanded`, `holdout.rms_refined`): the
//! calibration loop's evidence.

use std::path::Path;

use super::compare::{compare_paired, Measured, Model};
use super::io::{compare_frame, comparison_strip, write_png};
use super::texture::Texture;
use super::RelightError;
use crate::fit::load::{encoding_for, read_frame};
use crate::fit::minimize::{Cancel, Termination};
use crate::fit::observations::Pixel;
use crate::fit::report::Report;
use crate::fit::run::{fit_session_keeping_start, FitOptions, FitProgress};
use crate::fit::strategy::AsCommanded;
use crate::fitted::{Fitted, WeightGrid};

/// [`crate::fit::run::fit_session`], then [`compare_held_out`] unless the fit was cancelled.
pub fn fit_with_holdout(
    session: &Path,
    out: &Path,
    options: &FitOptions,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &Cancel,
) -> Result<Report, RelightError> {
    let (mut report, as_commanded) =
        fit_session_keeping_start(session, out, options, progress, cancel)?;
    if report.termination != Termination::Cancelled {
        compare_held_out(session, out, &mut report, as_commanded.as_ref())?;
    }
    Ok(report)
}

/// The file of frame `index`'s comparison, relative to the fit directory.
pub fn image_name(index: usize) -> String {
    format!("holdout/frame-{index:03}.png")
}

/// Compare the fit in `out` (of `session`) with each frame of `report.holdout`, and with
/// `as_commanded` the two models with each other; write the strips and the report again.
/// Nothing to do without held-out frames.
pub fn compare_held_out(
    session: &Path,
    out: &Path,
    report: &mut Report,
    as_commanded: Option<&AsCommanded>,
) -> Result<(), RelightError> {
    let Some(holdout) = report.holdout.as_mut() else {
        return Ok(());
    };
    let fitted = crate::fitted::open(out, Some(session))?;
    let surface = fitted.surface();
    let texture = Texture::Own(&fitted.weights);
    let commanded = as_commanded.map(|a| commanded_model(&fitted, a));
    let commanded_texture = commanded.as_ref().map(|c| Texture::Own(&c.weights));
    let paired = commanded.as_ref().map(|c| aligned(&surface, &c.surface()));
    let (w, h) = (fitted.camera.width(), fitted.camera.height());
    let (mut sum, mut count) = (0.0, 0usize);
    let (mut sum_c, mut sum_r, mut count_p) = (0.0, 0.0, 0usize);
    for frame in &mut holdout.frames {
        let record = fitted.frame(frame.index)?.clone();
        let lamp = fitted.lamp_of(&record)?;
        let c = compare_frame(&fitted, &record, &surface, &texture, &lamp)?;
        let name = image_name(frame.index);
        write_png(&comparison_strip(&c, &surface, w, h), &out.join(&name))?;
        frame.image = Some(name);
        frame.observations = c.observations;
        frame.rms = (c.observations > 0).then_some(c.rms);
        if c.observations > 0 {
            sum += c.rms * c.rms * c.observations as f64;
            count += c.observations;
        }
        if let (Some(cm), Some(ct), Some((refined_px, commanded_px))) =
            (&commanded, &commanded_texture, &paired)
        {
            let commanded_lamp = cm.lamp_of(&record)?;
            let cam = &fitted.manifest.camera;
            let decoded = read_frame(&fitted.session_dir, &record, cam.width, cam.height)?;
            let encoding = encoding_for(&fitted.manifest, decoded.bit_depth());
            let measured = Measured {
                raw: decoded.raw(),
                encoding: &encoding,
                width: cam.width,
                height: cam.height,
            };
            let (sc, sr, n) = compare_paired(
                &Model {
                    bases: &cm.bases,
                    pixels: commanded_px,
                    texture: ct,
                    lamp: &commanded_lamp,
                },
                &Model {
                    bases: &fitted.bases,
                    pixels: refined_px,
                    texture: &texture,
                    lamp: &lamp,
                },
                &measured,
            );
            (sum_c, sum_r, count_p) = (sum_c + sc, sum_r + sr, count_p + n);
        }
    }
    holdout.observations = count;
    holdout.rms = (count > 0).then(|| (sum / count as f64).sqrt());
    let rms = |s: f64| (count_p > 0).then(|| (s / (3 * count_p) as f64).sqrt());
    holdout.paired_observations = count_p;
    holdout.rms_as_commanded = rms(sum_c);
    holdout.rms_refined = rms(sum_r);
    crate::fit::report::write(report, out)?;
    Ok(())
}

/// The reflectance-only model as a fit read back: its bases and weights on the shape it held,
/// every lamp as commanded (the calibration in force).
fn commanded_model(fitted: &Fitted, a: &AsCommanded) -> Fitted {
    let (w, h) = (fitted.camera.width(), fitted.camera.height());
    let n = a.solution.set.len();
    let mut data = vec![f32::NAN; w as usize * h as usize * n];
    for (p, &(u, v)) in a.pixels.iter().enumerate() {
        let k = (v as usize * w as usize + u as usize) * n;
        for m in 0..n {
            data[k + m] = a.solution.weights[p * n + m] as f32;
        }
    }
    Fitted {
        bases: a.solution.set.bases.clone(),
        calibration: fitted.calibration_in_force,
        distance: a.maps.range.clone(),
        mask: a.maps.mask.clone(),
        shape_fitted: false,
        weights: WeightGrid {
            width: w,
            height: h,
            n,
            data,
        },
        ..fitted.clone()
    }
}

/// The pixels both surfaces have, as two lists aligned by `(u, v)` (each with its own
/// geometry), in `a`'s order.
fn aligned(a: &[Pixel], b: &[Pixel]) -> (Vec<Pixel>, Vec<Pixel>) {
    let index: std::collections::HashMap<(u32, u32), &Pixel> =
        b.iter().map(|p| ((p.u, p.v), p)).collect();
    a.iter()
        .filter_map(|p| index.get(&(p.u, p.v)).map(|&&q| (*p, q)))
        .unzip()
}
