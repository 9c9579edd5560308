//! `btfrig fit --holdout K`: after the fit, the fitted model under each held-out frame's lamp
//! against that frame as measured, exactly as `btfrig render FIT --frame N --compare` makes
//! it (docs/render.md: the fit read back, the frame's commanded lamp through the fitted
//! calibration, the RMS over the fitted pixels usable under it and unsaturated). Writes
//! `holdout/frame-NNN.png` (measured | rendered | difference) and fills report.json's
//! `holdout`.

use std::path::Path;

use super::io::{compare_frame, comparison_strip, write_png};
use super::texture::Texture;
use super::RelightError;
use crate::fit::minimize::{Cancel, Termination};
use crate::fit::report::Report;
use crate::fit::run::{fit_session, FitOptions, FitProgress};

/// [`fit_session`], then [`compare_held_out`] unless the fit was cancelled.
pub fn fit_with_holdout(
    session: &Path,
    out: &Path,
    options: &FitOptions,
    progress: &(dyn Fn(&FitProgress) + Sync),
    cancel: &Cancel,
) -> Result<Report, RelightError> {
    let mut report = fit_session(session, out, options, progress, cancel)?;
    if report.termination != Termination::Cancelled {
        compare_held_out(session, out, &mut report)?;
    }
    Ok(report)
}

/// The file of frame `index`'s comparison, relative to the fit directory.
pub fn image_name(index: usize) -> String {
    format!("holdout/frame-{index:03}.png")
}

/// Compare the fit in `out` (of `session`) with each frame of `report.holdout`, write the
/// strips and the report again. Nothing to do without held-out frames.
pub fn compare_held_out(
    session: &Path,
    out: &Path,
    report: &mut Report,
) -> Result<(), RelightError> {
    let Some(holdout) = report.holdout.as_mut() else {
        return Ok(());
    };
    let fitted = crate::fitted::open(out, Some(session))?;
    let surface = fitted.surface();
    let texture = Texture::Own(&fitted.weights);
    let (w, h) = (fitted.camera.width(), fitted.camera.height());
    let (mut sum, mut count) = (0.0, 0usize);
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
    }
    holdout.observations = count;
    holdout.rms = (count > 0).then(|| (sum / count as f64).sqrt());
    crate::fit::report::write(report, out)?;
    Ok(())
}
