//! A rendering of the fitted object under one frame's lamp against that frame as measured.
//! The RMS is the fit's own definition restricted to one frame: over the fitted pixels whose
//! observation is usable under the lamp and unsaturated in the frame, `sqrt(sum r^2 / (3 n))`
//! of the unrounded prediction minus the linear measured value, in 8-bit units. For a frame
//! the fit did not use (held out) it measures how well the material predicts new light. The
//! callers leave out the pixels in the fitted shape's cast shadows ([`lit`]): the fit drops
//! such observations rather than model them dark, so neither side predicts them.

use image::{Rgb, RgbImage};
use nalgebra::Vector3;

use super::render::{shade, to_rgb};
use super::texture::Texture;
use crate::fit::linear::MAX_BASES;
use crate::fit::observations::{Encoding, Pixel, RawPixels};
use crate::fit::shadows::ShadowTest;
use crate::model::{Basis, Light};

/// The pixels of `pixels` that `lamp` lights past `test`'s shape (`None`: no shape, all).
pub fn lit(pixels: &[Pixel], test: Option<&ShadowTest<'_>>, lamp: &Light) -> Vec<Pixel> {
    let Some(test) = test else {
        return pixels.to_vec();
    };
    pixels
        .iter()
        .filter(|p| !test.shadowed(&p.point.x, &lamp.position))
        .copied()
        .collect()
}

/// A comparison with a measured frame.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// RMS residual (8-bit units) over the compared observations.
    pub rms: f64,
    /// Observations compared (pixels usable under the lamp and unsaturated).
    pub observations: usize,
    /// The measured frame, linear 8-bit.
    pub measured: RgbImage,
    /// The rendering, black where it is not compared.
    pub rendered: RgbImage,
    /// `128 + 4 (rendered - measured)` per channel where compared, black elsewhere.
    pub difference: RgbImage,
}

/// A sample as the fit reads it: linear 8-bit RGB, or `None` when a channel is saturated.
fn sample(raw: &RawPixels<'_>, encoding: &Encoding, k: usize) -> Option<Vector3<f64>> {
    let get = |i: usize| match raw {
        RawPixels::U8(d) => f64::from(d[i]),
        RawPixels::U16(d) => f64::from(d[i]),
        RawPixels::F32(d) => f64::from(d[i]),
    };
    let vals = [get(k), get(k + 1), get(k + 2)];
    if vals
        .iter()
        .any(|&x| !x.is_finite() || x >= encoding.saturation)
    {
        return None;
    }
    Some(Vector3::from_fn(|c, _| encoding.linear(vals[c])))
}

/// A measured frame: row-major RGB samples and how they map to linear 8-bit units.
#[derive(Debug, Clone, Copy)]
pub struct Measured<'a> {
    /// The samples.
    pub raw: RawPixels<'a>,
    /// Their encoding (full scale, saturation, response).
    pub encoding: &'a Encoding,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
}

/// Compare the rendering of `pixels` with `texture` under `lamp` with `frame`.
pub fn compare(
    bases: &[Basis],
    pixels: &[Pixel],
    texture: &Texture<'_>,
    lamp: &Light,
    frame: &Measured<'_>,
) -> Comparison {
    let Measured {
        raw,
        encoding,
        width,
        height,
    } = *frame;
    let n = bases.len();
    assert!(n <= MAX_BASES, "at most {MAX_BASES} bases");
    assert_eq!(texture.bases(), n, "one weight per basis");
    let measured = crate::fit::images::input_image(raw, encoding, width, height);
    let mut rendered = RgbImage::new(width, height);
    let mut difference = RgbImage::new(width, height);
    let (mut sum, mut count) = (0.0, 0usize);
    let mut w = [0.0; MAX_BASES];
    for px in pixels {
        if !texture.weights(px.u, px.v, &mut w[..n]) {
            continue;
        }
        let Some(pred) = shade(bases, &w[..n], &px.point, std::slice::from_ref(lamp)) else {
            continue;
        };
        let k = 3 * (px.v as usize * width as usize + px.u as usize);
        let Some(meas) = sample(&raw, encoding, k) else {
            continue;
        };
        let r = pred - meas;
        sum += r.norm_squared();
        count += 1;
        rendered.put_pixel(px.u, px.v, to_rgb(pred));
        let d = r.map(|x| (128.0 + 4.0 * x).round().clamp(0.0, 255.0) as u8);
        difference.put_pixel(px.u, px.v, Rgb([d[0], d[1], d[2]]));
    }
    Comparison {
        rms: if count > 0 {
            (sum / (3 * count) as f64).sqrt()
        } else {
            f64::NAN
        },
        observations: count,
        measured,
        rendered,
        difference,
    }
}

/// One model in a paired comparison: bases, its pixels (aligned with the other model's: the
/// same `(u, v)` at the same position), its texture and the frame's lamp as it sees it.
#[derive(Clone, Copy)]
pub struct Model<'a> {
    /// Bases (eq 2).
    pub bases: &'a [Basis],
    /// Pixels with this model's geometry.
    pub pixels: &'a [Pixel],
    /// Its weights.
    pub texture: &'a Texture<'a>,
    /// The frame's lamp under this model's calibration.
    pub lamp: &'a Light,
}

/// Two models against one measured frame over the same observations: the pixels both fitted,
/// usable under both models' lamps and unsaturated. Squared residual sums `(a, b)` and the
/// observations compared.
pub fn compare_paired(a: &Model<'_>, b: &Model<'_>, frame: &Measured<'_>) -> (f64, f64, usize) {
    assert_eq!(a.pixels.len(), b.pixels.len(), "aligned pixel lists");
    let (na, nb) = (a.bases.len(), b.bases.len());
    assert!(
        na <= MAX_BASES && nb <= MAX_BASES,
        "at most {MAX_BASES} bases"
    );
    let (mut wa, mut wb) = ([0.0; MAX_BASES], [0.0; MAX_BASES]);
    let (mut sa, mut sb, mut count) = (0.0, 0.0, 0usize);
    for (pa, pb) in a.pixels.iter().zip(b.pixels) {
        debug_assert_eq!((pa.u, pa.v), (pb.u, pb.v));
        if !(a.texture.weights(pa.u, pa.v, &mut wa[..na])
            && b.texture.weights(pb.u, pb.v, &mut wb[..nb]))
        {
            continue;
        }
        let lamp_a = std::slice::from_ref(a.lamp);
        let lamp_b = std::slice::from_ref(b.lamp);
        let (Some(ya), Some(yb)) = (
            shade(a.bases, &wa[..na], &pa.point, lamp_a),
            shade(b.bases, &wb[..nb], &pb.point, lamp_b),
        ) else {
            continue;
        };
        let k = 3 * (pa.v as usize * frame.width as usize + pa.u as usize);
        let Some(meas) = sample(&frame.raw, frame.encoding, k) else {
            continue;
        };
        sa += (ya - meas).norm_squared();
        sb += (yb - meas).norm_squared();
        count += 1;
    }
    (sa, sb, count)
}
