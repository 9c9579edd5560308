//! Observations from a recorded session directory (docs/session-format.md): the manifest, the
//! mask, the range map (the initial shape; without one, the start from the images of
//! [`crate::fit::start`]), and every frame checked (present, checksum, size, bit
//! depth, finite samples) before its usable unsaturated samples are taken.
//!
//! The light of each frame is its COMMANDED position in the object frame (`light_object`, or
//! `light_rig` through the calibration in force) with the `eta` of its height from that
//! calibration: the reflectance fit takes the rig as recorded; refining it is the joint fit's job.
//! Frames with an occlusion flag are skipped (the bulb or the arm is in the object region):
//! see [`is_occlusion_flag`].
//!
//! Exposures: every exposure of a frame (its `file` and its `bracket`) is put on the scale of
//! the session's reference exposure `camera.exposure_s` (linear samples multiplied by
//! [`exposure_gain`]), and the unsaturated ones are fused into one observation weighted by
//! their noise ([`fuse`], [`Noise`]): its precision goes to `Observations::precision`.
//! Saturation is judged per exposure on the stored values, before the scaling.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3x4, Vector3};
use rayon::prelude::*;

use crate::fit::censor::Saturation;
use crate::fit::holdout::{choose, Candidate, HoldOut};
use crate::fit::observations::{
    sample_frame, sample_frame_censored, Encoding, FrameInfo, FrameSamples, NonFinite,
    Observations, RawPixels, Selection, ShapeMaps,
};
use crate::fit::FitError;
use crate::geometry::{Calibration, Camera, Falloff};
use crate::model::Light;
use crate::session::format::{FrameRecord, Manifest};
use crate::session::npy::Array;
use crate::session::store::verify_frame;

/// A loaded session, ready for [`super::problem::ShadingTable::new`].
#[derive(Debug, Clone)]
pub struct Loaded {
    /// The session directory.
    pub dir: PathBuf,
    /// The validated manifest.
    pub manifest: Manifest,
    /// Mask and range (the shape the fit holds fixed).
    pub maps: ShapeMaps,
    /// The observations.
    pub observations: Observations,
    /// How the frames' samples map to linear 8-bit units.
    pub encoding: Encoding,
    /// Frames skipped because an occlusion flag marks them ([`is_occlusion_flag`]).
    pub skipped_frames: Vec<SkippedFrame>,
    /// The start from the images when the session has no range map (then `maps.range` is
    /// its distances).
    pub start: Option<crate::fit::start::Start>,
    /// Frames held out of the fit (`--holdout`), in session order.
    pub held_out: Vec<FrameRecord>,
}

/// A frame the fit skipped, and why: report.json's `skipped_frames`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct SkippedFrame {
    /// Plan index.
    pub index: usize,
    /// The frame's file in the session.
    pub file: String,
    /// Its occlusion flags (`occluded`, `occluded:bulb`, `occluded:arm`, ...).
    pub flags: Vec<String>,
}

/// A decoded frame: row-major RGB samples.
#[derive(Debug, Clone)]
pub enum Decoded {
    /// 8-bit.
    U8(Vec<u8>),
    /// 16-bit.
    U16(Vec<u16>),
    /// 32-bit float (TIFF), full scale 1.0.
    F32(Vec<f32>),
}

impl Decoded {
    /// The samples as [`RawPixels`].
    pub fn raw(&self) -> RawPixels<'_> {
        match self {
            Decoded::U8(d) => RawPixels::U8(d),
            Decoded::U16(d) => RawPixels::U16(d),
            Decoded::F32(d) => RawPixels::F32(d),
        }
    }

    /// Bits per sample (8, 16 or 32 for float).
    pub fn bit_depth(&self) -> u8 {
        match self {
            Decoded::U8(_) => 8,
            Decoded::U16(_) => 16,
            Decoded::F32(_) => 32,
        }
    }
}

/// Load `dir`: manifest, mask, range and every frame (in parallel); `frame_done` is called once
/// per frame read (for progress).
pub fn load_session(dir: &Path, frame_done: &(dyn Fn() + Sync)) -> Result<Loaded, FitError> {
    load_session_with(dir, &LoadOptions::default(), frame_done)
}

/// What [`load_session_with`] changes from the session as recorded.
#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    /// The frames kept out of the observations (`fit --holdout`).
    pub holdout: HoldOut,
    /// If given, replaces the fall-off model of the session's calibration in force
    /// (`fit --falloff`), for the start from the images too.
    pub falloff: Option<Falloff>,
    /// What a saturated sample becomes (`fit --saturation`): only `Censored` keeps the
    /// bounds (`Auto` is the caller's to resolve; here it excludes).
    pub saturation: Saturation,
}

impl Default for LoadOptions {
    fn default() -> LoadOptions {
        LoadOptions {
            holdout: HoldOut::Frames(0),
            falloff: None,
            saturation: Saturation::Exclude,
        }
    }
}

/// [`load_session`] as `options` say: the frames `options.holdout` says are kept out of the
/// observations (and out of the start from the images), chosen by
/// [`crate::fit::holdout::choose`] among the frames not flagged occluded, are in
/// [`Loaded::held_out`].
pub fn load_session_with(
    dir: &Path,
    options: &LoadOptions,
    frame_done: &(dyn Fn() + Sync),
) -> Result<Loaded, FitError> {
    let mut manifest = Manifest::load(dir)?;
    if let Some(f) = options.falloff {
        manifest.calibration.falloff = f;
    }
    let cam = &manifest.camera;
    let p = Matrix3x4::from_fn(|r, c| cam.projection[r][c]);
    let camera = Camera::new(p, cam.width, cam.height).map_err(|e| FitError::File {
        path: dir.join(crate::session::format::MANIFEST),
        why: format!("camera.projection: {e}"),
    })?;
    let mask = read_mask(&dir.join(&manifest.mask), cam.width, cam.height)?;
    let calibration = manifest.calibration;
    let mut records: Vec<&FrameRecord> = Vec::new();
    let mut skipped_frames = Vec::new();
    for f in &manifest.frames {
        let flags: Vec<String> = f
            .flags
            .iter()
            .filter(|x| is_occlusion_flag(x))
            .cloned()
            .collect();
        if flags.is_empty() {
            records.push(f);
        } else {
            skipped_frames.push(SkippedFrame {
                index: f.index,
                file: f.file.clone(),
                flags,
            });
        }
    }
    if records.is_empty() {
        return Err(FitError::Data(format!(
            "{}: the session lists no usable frame",
            dir.display()
        )));
    }
    let candidates: Vec<Candidate> = records
        .iter()
        .map(|f| Candidate {
            index: f.index,
            height: f.height,
            angle_deg: f.angle_deg.unwrap_or(f64::NAN),
        })
        .collect();
    let held = choose(&candidates, options.holdout.count(candidates.len()))?;
    let held_out: Vec<FrameRecord> = held.iter().map(|&p| records[p].clone()).collect();
    let records: Vec<&FrameRecord> = (0..records.len())
        .filter(|p| held.binary_search(p).is_err())
        .map(|p| records[p])
        .collect();
    let mut maps = ShapeMaps {
        camera,
        mask,
        range: Vec::new(),
    };
    // Without a range map the shape starts from the images (photometric stereo).
    let start = match &manifest.range {
        Some(rel) => {
            maps.range = read_range(&dir.join(rel), cam.width, cam.height)?;
            None
        }
        None => {
            let start = super::photometric::start_from_images(dir, &manifest, &maps, &records)?;
            maps.range = start.range.clone();
            Some(start)
        }
    };

    let frames: Vec<FrameInfo> = records
        .iter()
        .map(|f| frame_info(f, &calibration))
        .collect();
    let selection = Selection::new(&maps, frames);

    // Decode and check every frame; all must share one bit depth (the manifest's if given).
    let noise = Noise::of(&manifest);
    // Noise weights only where they can differ from 1: a bracket, a frame taken at another
    // exposure than the reference, or photon noise.
    let weighed = noise.shot > 0.0
        || records
            .iter()
            .any(|r| !r.bracket.is_empty() || exposure_gain(&manifest, r) != 1.0);
    type Taken = (usize, u8, FrameSamples, Option<Vec<f32>>, Vec<u8>);
    let decoded: Vec<Taken> = records
        .par_iter()
        .enumerate()
        .map(|(f, record)| {
            let frame = read_frame(dir, record, cam.width, cam.height)?;
            let depth = frame.bit_depth();
            if let Some(want) = cam.bit_depth {
                if depth != 32 && depth != want {
                    return Err(FitError::Frame {
                        file: dir.join(&record.file),
                        why: format!("is {depth}-bit, session.json says camera.bit_depth {want}"),
                    });
                }
            }
            let encoding = encoding_for(&manifest, depth);
            let take = |frame: &Decoded, file: &str, gain: f64| -> Result<Exposure, FitError> {
                let bad = |nf: NonFinite| FitError::FramePixel {
                    file: dir.join(file),
                    u: nf.u,
                    v: nf.v,
                    why: "sample is NaN or infinite".into(),
                };
                let (mut samples, censored) = match options.saturation {
                    Saturation::Exclude | Saturation::Auto => (
                        sample_frame(&selection, f, frame.raw(), &encoding).map_err(bad)?,
                        Vec::new(),
                    ),
                    Saturation::Censored => {
                        sample_frame_censored(&selection, f, frame.raw(), &encoding).map_err(bad)?
                    }
                };
                scale(&mut samples, gain);
                if let Some(x) = samples.iter().flatten().flatten().find(|x| !x.is_finite()) {
                    return Err(FitError::Frame {
                        file: dir.join(file),
                        why: format!(
                            "its exposure puts a sample at {x} on the reference exposure's scale \
                             (gain {gain:e} = camera.exposure_s / its exposure_s): check the \
                             recorded exposures"
                        ),
                    });
                }
                Ok(Exposure {
                    samples,
                    censored,
                    gain,
                })
            };
            let mut exposures = vec![take(
                &frame,
                &record.file,
                exposure_gain(&manifest, record),
            )?];
            for b in &record.bracket {
                let rec = FrameRecord {
                    file: b.file.clone(),
                    sha256: b.sha256.clone(),
                    exposure_s: Some(b.exposure_s),
                    bracket: Vec::new(),
                    ..(*record).clone()
                };
                let frame = read_frame(dir, &rec, cam.width, cam.height)?;
                if frame.bit_depth() != depth {
                    return Err(FitError::Frame {
                        file: dir.join(&b.file),
                        why: format!(
                            "is {}-bit, its frame's {} is {depth}-bit",
                            frame.bit_depth(),
                            record.file
                        ),
                    });
                }
                exposures.push(take(&frame, &b.file, exposure_gain(&manifest, &rec))?);
            }
            let (samples, precision, censored) = if weighed {
                let (s, p, c) = fuse(&exposures, &noise);
                (s, Some(p), c)
            } else {
                let e = exposures.swap_remove(0);
                (e.samples, None, e.censored)
            };
            frame_done();
            Ok((f, depth, samples, precision, censored))
        })
        .collect::<Result<_, FitError>>()?;
    let depth = decoded[0].1;
    if let Some((f, d, ..)) = decoded.iter().find(|(_, d, ..)| *d != depth) {
        return Err(FitError::Frame {
            file: dir.join(&records[*f].file),
            why: format!(
                "is {d}-bit, {} is {depth}-bit: all frames must share one bit depth",
                records[0].file
            ),
        });
    }
    let encoding = encoding_for(&manifest, depth);
    let mut samples = Vec::with_capacity(decoded.len());
    let mut precision = Vec::with_capacity(decoded.len());
    let mut censored = Vec::with_capacity(decoded.len());
    for (_, _, s, p, c) in decoded {
        samples.push(s);
        precision.extend(p);
        censored.push(c);
    }
    let precision = weighed.then_some(precision);
    let censored = (options.saturation == Saturation::Censored).then_some(censored);
    let observations = selection.assemble_with(samples, precision, censored);
    if observations.is_empty() {
        return Err(FitError::Data(format!(
            "{}: no usable observation: {}",
            dir.display(),
            no_observation_cause(&observations.counts)
        )));
    }
    Ok(Loaded {
        dir: dir.to_path_buf(),
        manifest,
        maps,
        observations,
        encoding,
        skipped_frames,
        start,
        held_out,
    })
}

/// Multiply every unsaturated sample by `gain` (onto the reference exposure's scale).
fn scale(samples: &mut FrameSamples, gain: f64) {
    if gain != 1.0 {
        for rgb in samples.iter_mut().flatten() {
            *rgb = rgb.map(|x| (f64::from(x) * gain) as f32);
        }
    }
}

/// The camera's noise model (`camera.read_noise`, `camera.shot_noise`): a raw value `v` (8-bit
/// units of its own exposure) has variance `read² + shot v`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    /// Read noise, standard deviation.
    pub read: f64,
    /// Variance per unit of raw signal.
    pub shot: f64,
}

impl Noise {
    /// As the session records it (read noise only when it does not).
    pub fn of(manifest: &Manifest) -> Noise {
        let cam = &manifest.camera;
        Noise {
            read: cam.read_noise.filter(|r| *r > 0.0).unwrap_or(1.0),
            shot: cam.shot_noise.filter(|s| *s >= 0.0).unwrap_or(0.0),
        }
    }
}

/// One exposure of a frame, on the reference exposure's scale.
#[derive(Debug, Clone)]
pub struct Exposure {
    /// Its samples (`None`: saturated, excluded).
    pub samples: FrameSamples,
    /// Each sample's censored channels ([`Observations::censored`]); empty: none.
    pub censored: Vec<u8>,
    /// The factor onto the reference scale ([`exposure_gain`]).
    pub gain: f64,
}

/// One observation per pixel from a frame's exposures: the inverse-variance mean of its
/// unsaturated exposures, its precision relative to one reference exposure with read noise
/// only, and its censored channels. A sample `x = g v` of raw value `v` has variance
/// `g² (read² + shot v)`, so weight `read² / (g² (read² + shot v))`: a short exposure (`g > 1`)
/// counts for less, a long one for more, and the fused residual's weighted square is, up to a
/// constant, the sum of the exposures' own. Saturated in every exposure: the shortest
/// exposure's censored sample when they are kept (its bound is the highest), else `None`
/// (excluded, as a single exposure's).
pub fn fuse(exposures: &[Exposure], noise: &Noise) -> (FrameSamples, Vec<f32>, Vec<u8>) {
    let n = exposures.first().map_or(0, |e| e.samples.len());
    let keeps_bounds = exposures.iter().any(|e| !e.censored.is_empty());
    let r2 = noise.read * noise.read;
    let weight = |x: &[f32; 3], g: f64| {
        let raw = x.iter().map(|&c| f64::from(c)).sum::<f64>() / (3.0 * g);
        r2 / (g * g * (r2 + noise.shot * raw.max(0.0)))
    };
    let mut censored = Vec::with_capacity(if keeps_bounds { n } else { 0 });
    let (samples, precision) = (0..n)
        .map(|i| {
            let (mut sum, mut total) = ([0.0f64; 3], 0.0f64);
            let mut bound: Option<(&Exposure, [f32; 3])> = None;
            for e in exposures {
                let Some(x) = e.samples[i] else { continue };
                if e.censored.get(i).is_some_and(|&m| m != 0) {
                    if bound.is_none_or(|(b, _)| e.gain > b.gain) {
                        bound = Some((e, x));
                    }
                    continue;
                }
                let w = weight(&x, e.gain);
                for (acc, &c) in sum.iter_mut().zip(&x) {
                    *acc += w * f64::from(c);
                }
                total += w;
            }
            let (sample, precision, mask) = match bound {
                _ if total > 0.0 => (Some(sum.map(|v| (v / total) as f32)), total as f32, 0),
                Some((e, x)) => (Some(x), weight(&x, e.gain) as f32, e.censored[i]),
                None => (None, 0.0, 0),
            };
            if keeps_bounds {
                censored.push(mask);
            }
            (sample, precision)
        })
        .unzip();
    (samples, precision, censored)
}

/// The factor that puts frame `f`'s linear samples on the scale of the session's reference
/// exposure: `camera.exposure_s / frames[].exposure_s` (radiance is proportional to the value
/// over the exposure time); 1 when either is not recorded.
pub fn exposure_gain(manifest: &Manifest, f: &FrameRecord) -> f64 {
    match (manifest.camera.exposure_s, f.exposure_s) {
        (Some(reference), Some(own)) => reference / own,
        _ => 1.0,
    }
}

/// The fit's view of a frame record under `calibration`.
pub fn frame_info(f: &FrameRecord, calibration: &Calibration) -> FrameInfo {
    let position = Vector3::from(f.light_object(calibration));
    let rig = Vector3::from(f.light_rig(calibration));
    let d_position_dq = if rig.iter().all(|x| x.is_finite()) {
        calibration.apply_jacobian_q(rig)
    } else {
        Matrix3x4::zeros()
    };
    FrameInfo {
        index: f.index,
        file: f.file.clone(),
        height: f.height,
        light: Light {
            position,
            d_position_dq,
            // Manifest validation keeps `height` below the number of heights.
            eta: calibration.eta[f.height],
            falloff: calibration.falloff,
        },
    }
}

/// The encoding of frames of `depth` bits under the manifest's camera record.
pub fn encoding_for(manifest: &Manifest, depth: u8) -> Encoding {
    let cam = &manifest.camera;
    let (full_scale, default_saturation) = match depth {
        8 => (255.0, 255.0),
        16 => (65535.0, 65535.0),
        // Float frames: full scale 1.0; values at or above it are clipped by the sensor.
        _ => (1.0, 1.0),
    };
    let saturation = match (depth, cam.saturation) {
        (8 | 16, Some(s)) => f64::from(s),
        _ => default_saturation,
    };
    Encoding {
        full_scale,
        saturation,
        response: cam.response,
    }
}

/// Read, verify (checksum when recorded) and decode one frame; check its size and that every
/// float sample is finite. Errors name the file (and the pixel).
pub fn read_frame(
    dir: &Path,
    record: &FrameRecord,
    width: u32,
    height: u32,
) -> Result<Decoded, FitError> {
    let path = dir.join(&record.file);
    let bad = |why: String| FitError::Frame {
        file: path.clone(),
        why,
    };
    let bytes = std::fs::read(&path).map_err(|e| bad(format!("cannot read: {e}")))?;
    if record.sha256.is_some() {
        // verify_frame re-reads the file; cheap next to decoding, and one rule for resume and fit.
        verify_frame(dir, record).map_err(|why| {
            bad(why
                .strip_prefix(&format!("{}: ", record.file))
                .unwrap_or(&why)
                .to_string())
        })?;
    }
    let image =
        image::load_from_memory(&bytes).map_err(|e| bad(format!("does not decode: {e}")))?;
    if (image.width(), image.height()) != (width, height) {
        return Err(bad(format!(
            "is {}x{}, session.json says the camera is {width}x{height}",
            image.width(),
            image.height()
        )));
    }
    use image::ColorType as C;
    let decoded = match image.color() {
        C::Rgb8 | C::Rgba8 | C::L8 | C::La8 => Decoded::U8(image.to_rgb8().into_raw()),
        C::Rgb16 | C::Rgba16 | C::L16 | C::La16 => Decoded::U16(image.to_rgb16().into_raw()),
        C::Rgb32F | C::Rgba32F => Decoded::F32(image.to_rgb32f().into_raw()),
        other => return Err(bad(format!("colour type {other:?} is not supported"))),
    };
    if let Decoded::F32(d) = &decoded {
        if let Some(k) = d.iter().position(|x| !x.is_finite()) {
            let px = (k / 3) as u32;
            return Err(FitError::FramePixel {
                file: path.clone(),
                u: px % width,
                v: px / width,
                why: format!("sample is {} (channel {})", d[k], k % 3),
            });
        }
    }
    Ok(decoded)
}

/// The object mask: 8-bit greyscale (any image is converted), non-zero = object.
pub fn read_mask(path: &Path, width: u32, height: u32) -> Result<Vec<bool>, FitError> {
    let bad = |why: String| FitError::File {
        path: path.to_path_buf(),
        why,
    };
    let bytes = std::fs::read(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let image =
        image::load_from_memory(&bytes).map_err(|e| bad(format!("does not decode: {e}")))?;
    if (image.width(), image.height()) != (width, height) {
        return Err(bad(format!(
            "mask is {}x{}, the frames are {width}x{height}",
            image.width(),
            image.height()
        )));
    }
    Ok(image.to_luma8().into_raw().iter().map(|&x| x > 0).collect())
}

/// The range map: float32 `[height, width]`, NaN where unknown; infinite values are an error
/// naming the pixel.
pub fn read_range(path: &Path, width: u32, height: u32) -> Result<Vec<f32>, FitError> {
    let bad = |why: String| FitError::File {
        path: path.to_path_buf(),
        why,
    };
    let array = Array::read(path).map_err(|e| bad(e.to_string()))?;
    if array.shape != [height as usize, width as usize] {
        return Err(bad(format!(
            "shape {:?}, want [{height}, {width}] (height, width)",
            array.shape
        )));
    }
    if let Some(k) = array.data.iter().position(|x| x.is_infinite()) {
        return Err(FitError::FramePixel {
            file: path.to_path_buf(),
            u: k as u32 % width,
            v: k as u32 / width,
            why: format!(
                "range is {} (NaN marks no data; infinity is invalid)",
                array.data[k]
            ),
        });
    }
    Ok(array.data)
}

/// Whether a frame flag says the frame must not be fitted: `occluded` (a hand-made session) or
/// `occluded:<what>` (capture writes `occluded:bulb` and `occluded:arm`; docs/session-format.md).
pub fn is_occlusion_flag(flag: &str) -> bool {
    flag == "occluded" || flag.starts_with("occluded:")
}

/// Why a session gave no usable observation, from its counts (the first cause that explains
/// it all).
pub fn no_observation_cause(c: &crate::fit::observations::Counts) -> String {
    let excluded = c.excluded_no_range + c.excluded_no_normal + c.excluded_no_observations;
    if c.mask_pixels == 0 {
        "the mask has no object pixel (mask.png is all zero)".into()
    } else if c.excluded_no_range == c.mask_pixels {
        format!(
            "range.npy has no finite positive distance at any of the {} mask pixels",
            c.mask_pixels
        )
    } else if c.excluded_no_range + c.excluded_no_normal == c.mask_pixels {
        format!(
            "no mask pixel has a normal from range.npy ({} without a distance, {} whose \
             neighbours have none)",
            c.excluded_no_range, c.excluded_no_normal
        )
    } else if c.saturated_observations > 0 {
        format!(
            "every lit observation is saturated ({} saturated; {} more unlit or grazing under \
             the range normals)",
            c.saturated_observations, c.unusable_observations
        )
    } else if c.unusable_observations > 0 {
        format!(
            "every observation of the {} pixels with a normal is unlit or grazing under the \
             range normals ({} observations)",
            c.mask_pixels - excluded.min(c.mask_pixels),
            c.unusable_observations
        )
    } else {
        format!("the {} mask pixels have no observation", c.mask_pixels)
    }
}

#[cfg(test)]
mod fuse_tests {
    use super::*;

    /// Read noise only: each exposure weighs `1 / g²`; the fused value is their weighted mean;
    /// a saturated exposure drops out; saturated in all, the observation is gone.
    fn plain(samples: FrameSamples, gain: f64) -> Exposure {
        Exposure {
            samples,
            censored: Vec::new(),
            gain,
        }
    }

    /// Kept as bounds, a sample saturated in the reference exposure is fused from the
    /// exposures that are not; one saturated in every exposure is the shortest exposure's
    /// bound, with its censored channels and its precision.
    #[test]
    fn a_sample_saturated_in_every_exposure_is_the_shortest_ones_bound() {
        let noise = Noise {
            read: 2.0,
            shot: 0.0,
        };
        let reference = Exposure {
            samples: vec![Some([255.0, 80.0, 80.0]), Some([255.0, 255.0, 90.0])],
            censored: vec![0b001, 0b011],
            gain: 1.0,
        };
        let short = Exposure {
            samples: vec![Some([400.0, 84.0, 84.0]), Some([1020.0, 1020.0, 92.0])],
            censored: vec![0, 0b011],
            gain: 4.0,
        };
        let (fused, precision, censored) = fuse(&[reference, short], &noise);
        assert_eq!(censored, vec![0, 0b011]);
        assert_eq!(fused[0], Some([400.0, 84.0, 84.0]));
        assert!((f64::from(precision[0]) - 1.0 / 16.0).abs() < 1e-6);
        assert_eq!(fused[1], Some([1020.0, 1020.0, 92.0]));
        assert!((f64::from(precision[1]) - 1.0 / 16.0).abs() < 1e-6);
    }

    #[test]
    fn exposures_fuse_by_inverse_variance() {
        let noise = Noise {
            read: 2.0,
            shot: 0.0,
        };
        let reference = vec![Some([100.0f32; 3]), None, None];
        let short = vec![Some([104.0f32; 3]), Some([300.0f32; 3]), None];
        let (fused, precision, censored) =
            fuse(&[plain(reference, 1.0), plain(short, 4.0)], &noise);
        assert!(censored.is_empty());
        let w = 1.0 / 16.0;
        let mean = (100.0 + w * 104.0) / (1.0 + w);
        assert!((f64::from(fused[0].expect("fused")[0]) - mean).abs() < 1e-4);
        assert!((f64::from(precision[0]) - (1.0 + w)).abs() < 1e-6);
        assert_eq!(fused[1], Some([300.0; 3]));
        assert!((f64::from(precision[1]) - w).abs() < 1e-6);
        assert_eq!((fused[2], precision[2]), (None, 0.0));
    }

    /// Photon noise weighs a bright sample less than a dark one of the same exposure.
    #[test]
    fn shot_noise_weighs_bright_samples_less() {
        let noise = Noise {
            read: 2.0,
            shot: 1.0,
        };
        let (_, p, _) = fuse(
            &[plain(vec![Some([10.0f32; 3]), Some([200.0f32; 3])], 1.0)],
            &noise,
        );
        assert!((f64::from(p[0]) - 4.0 / 14.0).abs() < 1e-6, "{p:?}");
        assert!((f64::from(p[1]) - 4.0 / 204.0).abs() < 1e-6, "{p:?}");
    }
}
