//! The I/O half of a start without range data ([`crate::fit::start`]): every frame read and
//! checked as the fit reads it, its mask pixels' unsaturated samples taken as grey values,
//! and the object centre from `session.json` (`object.centre_mm`; the object frame's origin
//! when the manifest has no `object`, as in the default config).

use std::path::Path;

use nalgebra::Vector3;
use rayon::prelude::*;

use super::load::{encoding_for, frame_info, read_frame};
use crate::fit::observations::ShapeMaps;
use crate::fit::start::{photometric_start, Input, Start};
use crate::fit::FitError;
use crate::session::format::{FrameRecord, Manifest, MANIFEST};

/// The start for the session in `dir` (its `records` the frames the fit uses), with `maps`'
/// camera and mask.
pub fn start_from_images(
    dir: &Path,
    manifest: &Manifest,
    maps: &ShapeMaps,
    records: &[&FrameRecord],
) -> Result<Start, FitError> {
    let cam = &manifest.camera;
    let (w, h) = (cam.width, cam.height);
    let mask_pixels: Vec<usize> = (0..maps.mask.len()).filter(|&k| maps.mask[k]).collect();
    let per_frame: Vec<Vec<Option<f32>>> = records
        .par_iter()
        .map(|record| {
            let frame = read_frame(dir, record, w, h)?;
            let encoding = encoding_for(manifest, frame.bit_depth());
            let raw = frame.raw();
            let get = |i: usize| raw.get(i);
            Ok(mask_pixels
                .iter()
                .map(|&k| {
                    let v = [get(3 * k), get(3 * k + 1), get(3 * k + 2)];
                    if v.iter()
                        .any(|&x| !x.is_finite() || x >= encoding.saturation)
                    {
                        return None;
                    }
                    Some((v.iter().map(|&x| encoding.linear(x)).sum::<f64>() / 3.0) as f32)
                })
                .collect())
        })
        .collect::<Result<_, FitError>>()?;
    let samples: Vec<Vec<(u16, f32)>> = (0..mask_pixels.len())
        .map(|i| {
            per_frame
                .iter()
                .enumerate()
                .filter_map(|(f, s)| s[i].map(|g| (f as u16, g)))
                .collect()
        })
        .collect();
    let lamps: Vec<_> = records
        .iter()
        .map(|f| frame_info(f, &manifest.calibration).light)
        .collect();
    let object_centre = manifest
        .object
        .map_or_else(Vector3::zeros, |o| Vector3::from(o.centre_mm));
    photometric_start(&Input {
        camera: &maps.camera,
        mask: &maps.mask,
        lamps: &lamps,
        samples: &samples,
        object_centre,
    })
    .map_err(|e| FitError::File {
        path: dir.join(MANIFEST),
        why: format!("range: none, and the start from the images failed: {e}"),
    })
}
