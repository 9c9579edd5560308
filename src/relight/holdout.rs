//! `btfrig fit --holdout K`: after the fit, the fitted model under each held-out frame's lamp
//! against that frame as measured, exactly as `btfrig render FIT --frame N --compare` makes
//! it (docs/render.md: the fit read back, the frame's commanded lamp through the fitted
//! calibration, the RMS over the fitted pixels usable under it, unsaturated and outside the
//! fitted shape's cast shadows). Writes
//! `holdout/frame-NNN.png` (measured | rendered | difference) and fills report.json's
//! `holdout`. For a fit that estimated the rig calibration it also compares, over the same
//! observations, the reflectance-only model with the lights as commanded against the final
//! model with the lights as refined (`holdout.rms_as_commanded`, `holdout.rms_refined`): the
//! calibration loop's evidence.

use std::collections::HashSet;
use std::path::Path;

use super::compare::{compare, compare_paired, lit, Model};
use super::io::{comparison_strip, with_measured, write_png};
use super::texture::Texture;
use super::RelightError;
use crate::fit::minimize::{Cancel, Termination};
use crate::fit::observations::Pixel;
use crate::fit::report::Report;
use crate::fit::run::{fit_session_keeping_start, FitOptions, FitProgress};
use crate::fit::shadows::ShadowTest;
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
    let pair = as_commanded.map(|a| Pair::new(&fitted, &surface, a));
    // Each model's own shape decides its cast shadows; a pair is compared where neither is.
    let maps = fitted.maps();
    let shadows = ShadowTest::new(&maps);
    let commanded_maps = pair.as_ref().map(|p| p.model.maps());
    let commanded_shadows = commanded_maps.as_ref().and_then(ShadowTest::new);
    let (w, h) = (fitted.camera.width(), fitted.camera.height());
    let (mut sum, mut count) = (0.0, 0usize);
    let (mut sum_c, mut sum_r, mut count_p) = (0.0, 0.0, 0usize);
    for frame in &mut holdout.frames {
        let record = fitted.frame(frame.index)?.clone();
        let lamp = fitted.lamp_of(&record)?;
        let commanded_lamp = pair
            .as_ref()
            .map(|p| p.model.lamp_of(&record))
            .transpose()?;
        let lit_surface = lit(&surface, shadows.as_ref(), &lamp);
        let lit_pixels: HashSet<(u32, u32)> = lit_surface.iter().map(|p| (p.u, p.v)).collect();
        let (c, sums) = with_measured(&fitted, &record, |measured| {
            let c = compare(&fitted.bases, &lit_surface, &texture, &lamp, measured);
            let sums = pair.as_ref().zip(commanded_lamp.as_ref()).map(|(p, cl)| {
                let (refined, commanded): (Vec<Pixel>, Vec<Pixel>) = p
                    .refined
                    .iter()
                    .zip(&p.commanded)
                    .filter(|(r, c)| {
                        lit_pixels.contains(&(r.u, r.v))
                            && !commanded_shadows
                                .as_ref()
                                .is_some_and(|t| t.shadowed(&c.point.x, &cl.position))
                    })
                    .map(|(r, c)| (*r, *c))
                    .unzip();
                let as_refined = Model {
                    bases: &fitted.bases,
                    pixels: &refined,
                    texture: &texture,
                    lamp: &lamp,
                };
                let as_commanded = Model {
                    bases: &p.model.bases,
                    pixels: &commanded,
                    texture: &Texture::Own(&p.model.weights),
                    lamp: cl,
                };
                compare_paired(&as_commanded, &as_refined, measured)
            });
            (c, sums)
        })?;
        let name = image_name(frame.index);
        write_png(&comparison_strip(&c, &surface, w, h), &out.join(&name))?;
        frame.image = Some(name);
        frame.observations = c.observations;
        frame.rms = (c.observations > 0).then_some(c.rms);
        if c.observations > 0 {
            sum += c.rms * c.rms * c.observations as f64;
            count += c.observations;
        }
        if let Some((sc, sr, n)) = sums {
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

/// The reflectance-only model with the lamps as commanded, and the pixels it shares with the
/// final model as two lists aligned by `(u, v)` (each with its own model's geometry).
struct Pair {
    model: Fitted,
    refined: Vec<Pixel>,
    commanded: Vec<Pixel>,
}

impl Pair {
    fn new(fitted: &Fitted, surface: &[Pixel], a: &AsCommanded) -> Pair {
        let model = commanded_model(fitted, a);
        let theirs: std::collections::HashMap<(u32, u32), Pixel> = model
            .surface()
            .into_iter()
            .map(|p| ((p.u, p.v), p))
            .collect();
        let (refined, commanded) = surface
            .iter()
            .filter_map(|p| theirs.get(&(p.u, p.v)).map(|&q| (*p, q)))
            .unzip();
        Pair {
            model,
            refined,
            commanded,
        }
    }
}
