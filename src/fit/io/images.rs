//! The fit's pictures (the paper's figures 5 and 6): per chosen frame the input, the
//! reconstruction, its diffuse-only and specular-only parts and a strip of the four side by side;
//! per basis a weight map; a residual heat map. Rendering is pure ([`render_frame`],
//! [`weight_map`], [`residual_map`]); [`write_png`] is the only I/O.
//!
//! Pixel values are linear 8-bit units clamped to 0..255, like the input frames; pixels outside
//! the fit (background, excluded) are black, and so are pixels the frame's light does not reach
//! usably (the model is not fitted there).

use std::path::Path;

use image::{Rgb, RgbImage};
use nalgebra::Vector3;

use crate::fit::observations::{Encoding, Observations};
use crate::fit::problem::BasisSet;
use crate::fit::FitError;
use crate::model::{lobe_value, shading};

/// The reconstruction of one frame and its two parts.
#[derive(Debug, Clone)]
pub struct FrameRender {
    /// Diffuse plus specular.
    pub reconstruction: RgbImage,
    /// `sum_m w_m d_m eta cos beta`.
    pub diffuse: RgbImage,
    /// `sum_m w_m s_m eta exp(rho alpha^2) / cos gamma`.
    pub specular: RgbImage,
}

fn to_rgb(v: Vector3<f64>) -> Rgb<u8> {
    Rgb([0, 1, 2].map(|c| v[c].round().clamp(0.0, 255.0) as u8))
}

/// Render frame `f` (index into `obs.frames`) with `set` and `weights` (`P x N`).
pub fn render_frame(obs: &Observations, set: &BasisSet, weights: &[f64], f: usize) -> FrameRender {
    let (w, h) = (obs.width, obs.height);
    let mut out = FrameRender {
        reconstruction: RgbImage::new(w, h),
        diffuse: RgbImage::new(w, h),
        specular: RgbImage::new(w, h),
    };
    let n = set.len();
    let light = &obs.frames[f].light;
    for (p, px) in obs.pixels.iter().enumerate() {
        let pt = &px.point;
        let s = shading(&pt.n, &pt.x, &pt.camera, &light.position);
        if !s.usable() {
            continue;
        }
        let e = light.irradiance_at(&pt.x);
        let b = e / s.cos_gamma;
        let mut diffuse = Vector3::zeros();
        let mut specular = Vector3::zeros();
        for (bm, wm) in set.bases.iter().zip(&weights[p * n..(p + 1) * n]) {
            diffuse += bm.diffuse * (e * bm.diffuse_law.value(s.cos_beta) * wm);
            if bm.specular != Vector3::zeros() {
                specular += bm.specular * (lobe_value(bm.lobe, bm.rho, &s) * b * wm);
            }
        }
        out.reconstruction
            .put_pixel(px.u, px.v, to_rgb(diffuse + specular));
        out.diffuse.put_pixel(px.u, px.v, to_rgb(diffuse));
        out.specular.put_pixel(px.u, px.v, to_rgb(specular));
    }
    out
}

/// A decoded frame as a linear 8-bit image (the strip's input panel).
pub fn input_image(
    raw: crate::fit::observations::RawPixels<'_>,
    encoding: &Encoding,
    w: u32,
    h: u32,
) -> RgbImage {
    let get = |k: usize| -> f64 {
        match raw {
            crate::fit::observations::RawPixels::U8(d) => f64::from(d[k]),
            crate::fit::observations::RawPixels::U16(d) => f64::from(d[k]),
            crate::fit::observations::RawPixels::F32(d) => f64::from(d[k]),
        }
    };
    RgbImage::from_fn(w, h, |u, v| {
        let k = 3 * (v as usize * w as usize + u as usize);
        to_rgb(Vector3::from_fn(|c, _| encoding.linear(get(k + c))))
    })
}

/// The fit's pixels' bounding box grown by `margin` within the image: `(x, y, width, height)`
/// (the whole image when there is no pixel).
pub fn bounding_box(obs: &Observations, margin: u32) -> (u32, u32, u32, u32) {
    if obs.pixels.is_empty() {
        return (0, 0, obs.width, obs.height);
    }
    let (mut u0, mut v0, mut u1, mut v1) = (u32::MAX, u32::MAX, 0, 0);
    for px in &obs.pixels {
        (u0, v0, u1, v1) = (u0.min(px.u), v0.min(px.v), u1.max(px.u), v1.max(px.v));
    }
    let (x, y) = (u0.saturating_sub(margin), v0.saturating_sub(margin));
    let (x1, y1) = (
        (u1 + margin).min(obs.width - 1),
        (v1 + margin).min(obs.height - 1),
    );
    (x, y, x1 - x + 1, y1 - y + 1)
}

/// Images side by side, in order.
pub fn strip(panels: &[&RgbImage]) -> RgbImage {
    let h = panels.iter().map(|p| p.height()).max().unwrap_or(0);
    let w: u32 = panels.iter().map(|p| p.width()).sum();
    let mut out = RgbImage::new(w, h);
    let mut x0 = 0;
    for p in panels {
        for (x, y, px) in p.enumerate_pixels() {
            out.put_pixel(x0 + x, y, *px);
        }
        x0 += p.width();
    }
    out
}

/// The `q`-quantile of finite values (0 when there is none).
fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

/// Basis `m`'s weights as a grey image, scaled so that the 99th percentile is white; also the
/// scale (weight at white). The diffuse bases together are better seen as [`albedo_map`].
pub fn weight_map(obs: &Observations, n: usize, weights: &[f64], m: usize) -> (RgbImage, f64) {
    let wm: Vec<f64> = (0..obs.pixel_count()).map(|p| weights[p * n + m]).collect();
    let top = quantile(wm.clone(), 0.99).max(1e-12);
    let mut img = RgbImage::new(obs.width, obs.height);
    for (px, w) in obs.pixels.iter().zip(&wm) {
        let g = (255.0 * w / top).round().clamp(0.0, 255.0) as u8;
        img.put_pixel(px.u, px.v, Rgb([g, g, g]));
    }
    (img, top)
}

/// Where the specular weights' prior binds ([`crate::fit::weight_prior`]): white where it binds
/// for some basis, grey at the other fitted pixels, black off the object.
pub fn prior_map(obs: &Observations, prior: &crate::fit::weight_prior::WeightPrior) -> RgbImage {
    let mut img = RgbImage::new(obs.width, obs.height);
    for (p, px) in obs.pixels.iter().enumerate() {
        let g = if prior.binds(obs, p) { 255 } else { 96 };
        img.put_pixel(px.u, px.v, Rgb([g, g, g]));
    }
    img
}

/// The first three (diffuse R, G, B) weights as an RGB image in 8-bit units: the albedo seen
/// under a unit-intensity head-on light.
pub fn albedo_map(obs: &Observations, n: usize, weights: &[f64]) -> RgbImage {
    let mut img = RgbImage::new(obs.width, obs.height);
    for (p, px) in obs.pixels.iter().enumerate() {
        let v = Vector3::from_fn(|c, _| if c < n { weights[p * n + c] } else { 0.0 });
        img.put_pixel(px.u, px.v, to_rgb(v));
    }
    img
}

/// Per pixel RMS residual over its observations as a heat map (black, red, yellow, white at the
/// returned scale: four times the median, at least 1, so that noise is dark red and structure
/// such as misplaced highlights stands out).
pub fn residual_map(
    obs: &Observations,
    set: &BasisSet,
    weights: &[f64],
    lit: &[crate::fit::problem::Lit],
) -> (RgbImage, f64) {
    let n = set.len();
    let rms: Vec<f64> = (0..obs.pixel_count())
        .map(|p| {
            let r = obs.range(p);
            let count = r.len().max(1) as f64;
            let e: f64 = r
                .map(|k| {
                    let pred = crate::fit::problem::predict_fast(
                        &set.bases,
                        &weights[p * n..(p + 1) * n],
                        &lit[k],
                    );
                    let i = obs.rgb[k];
                    (pred - Vector3::new(f64::from(i[0]), f64::from(i[1]), f64::from(i[2])))
                        .norm_squared()
                })
                .sum();
            (e / (3.0 * count)).sqrt()
        })
        .collect();
    let top = (4.0 * quantile(rms.clone(), 0.5)).max(1.0);
    let mut img = RgbImage::new(obs.width, obs.height);
    for (px, r) in obs.pixels.iter().zip(&rms) {
        img.put_pixel(px.u, px.v, heat(r / top));
    }
    (img, top)
}

/// The heat colour of `t` in 0..1 (black, red, yellow, white).
fn heat(t: f64) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0) * 3.0;
    let c = [
        t.min(1.0),
        (t - 1.0).clamp(0.0, 1.0),
        (t - 2.0).clamp(0.0, 1.0),
    ];
    Rgb(c.map(|x| (255.0 * x).round() as u8))
}

/// A normal map like the paper's figure 9: `(n + 1) / 2` as RGB per pixel (`n` in the object
/// frame), black outside the fit.
pub fn normal_map(obs: &Observations) -> RgbImage {
    let mut img = RgbImage::new(obs.width, obs.height);
    for px in &obs.pixels {
        let n = px.point.n;
        img.put_pixel(px.u, px.v, to_rgb((n + Vector3::repeat(1.0)) * 127.5));
    }
    img
}

/// A normal map from an `[H, W, 3]` array (the truth's), black where it is not finite or the
/// pixel is not in `obs`.
pub fn normal_map_of(obs: &Observations, normals: &[f32]) -> RgbImage {
    let mut img = RgbImage::new(obs.width, obs.height);
    let w = obs.width as usize;
    for px in &obs.pixels {
        let k = 3 * (px.v as usize * w + px.u as usize);
        let n = Vector3::from_fn(|c, _| f64::from(normals[k + c]));
        if n.iter().all(|x| x.is_finite()) {
            img.put_pixel(px.u, px.v, to_rgb((n + Vector3::repeat(1.0)) * 127.5));
        }
    }
    img
}

/// The angle between each pixel's normal and the `[H, W, 3]` reference, as a heat map from 0
/// to `top` degrees.
pub fn normal_error_map(obs: &Observations, normals: &[f32], top: f64) -> RgbImage {
    let mut img = RgbImage::new(obs.width, obs.height);
    let w = obs.width as usize;
    for px in &obs.pixels {
        let k = 3 * (px.v as usize * w + px.u as usize);
        let n = Vector3::from_fn(|c, _| f64::from(normals[k + c]));
        let angle = px.point.n.dot(&n).clamp(-1.0, 1.0).acos().to_degrees();
        if angle.is_finite() {
            img.put_pixel(px.u, px.v, heat(angle / top));
        }
    }
    img
}

/// Write `image` as PNG at `path`.
pub fn write_png(image: &RgbImage, path: &Path) -> Result<(), FitError> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| FitError::File {
            path: path.to_path_buf(),
            why: e.to_string(),
        })?;
    crate::session::atomic::write_atomic(path, &bytes).map_err(|source| FitError::Io {
        path: path.to_path_buf(),
        source,
    })
}
