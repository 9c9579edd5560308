//! The rendering kernel: for each target pixel, the sum over lamps of eq 1's prediction with
//! eq 2's bases and eq 18's intensity — [`crate::fit::problem::predict_fast`] on the shading
//! `(eta cos beta, eta / cos gamma, alpha^2)` of [`crate::model::shading`], exactly what the
//! fit evaluates. A lamp counts at a pixel where the observation would be usable
//! ([`crate::model::usable`]): lit, and not grazing for the camera (where the model was never
//! fitted and `1 / cos gamma` diverges).

use image::{Rgb, RgbImage};
use nalgebra::Vector3;
use rayon::prelude::*;

use super::texture::Texture;
use crate::fit::linear::MAX_BASES;
use crate::fit::observations::Pixel;
use crate::fit::problem::predict_fast;
use crate::model::{shading, Basis, Light, SurfacePoint};

/// A rendered image in linear 8-bit units, row-major; `None` where no surface is lit usably.
#[derive(Debug, Clone, PartialEq)]
pub struct Radiance {
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// One value per pixel.
    pub rgb: Vec<Option<Vector3<f64>>>,
}

impl Radiance {
    /// The value of pixel `(u, v)`.
    pub fn at(&self, u: u32, v: u32) -> Option<Vector3<f64>> {
        self.rgb[v as usize * self.width as usize + u as usize]
    }

    /// As an 8-bit image (rounded, clamped to 0..255; black where there is nothing).
    pub fn to_image(&self) -> RgbImage {
        RgbImage::from_fn(self.width, self.height, |u, v| {
            self.at(u, v).map_or(Rgb([0, 0, 0]), to_rgb)
        })
    }
}

/// A linear 8-bit value as a pixel (rounded, clamped).
pub fn to_rgb(v: Vector3<f64>) -> Rgb<u8> {
    Rgb([0, 1, 2].map(|c| v[c].round().clamp(0.0, 255.0) as u8))
}

/// The prediction at one surface point with weights `w` under `lamps`; `None` if no lamp is
/// usable there.
pub fn shade(
    bases: &[Basis],
    w: &[f64],
    point: &SurfacePoint,
    lamps: &[Light],
) -> Option<Vector3<f64>> {
    let mut sum = Vector3::zeros();
    let mut lit = false;
    for lamp in lamps {
        let s = shading(&point.n, &point.x, &point.camera, &lamp.position);
        if !s.usable() {
            continue;
        }
        let abq = [lamp.eta * s.cos_beta, lamp.eta / s.cos_gamma, s.alpha2];
        sum += predict_fast(bases, w, &abq);
        lit = true;
    }
    lit.then_some(sum)
}

/// Render `pixels` (a target shape's surface in a `width x height` image) textured by
/// `texture` under `lamps`.
pub fn render(
    bases: &[Basis],
    pixels: &[Pixel],
    texture: &Texture<'_>,
    lamps: &[Light],
    width: u32,
    height: u32,
) -> Radiance {
    let n = bases.len();
    assert!(n <= MAX_BASES, "at most {MAX_BASES} bases");
    let values: Vec<(usize, Option<Vector3<f64>>)> = pixels
        .par_iter()
        .map(|px| {
            let mut w = [0.0; MAX_BASES];
            let k = px.v as usize * width as usize + px.u as usize;
            if !texture.weights(px.u, px.v, &mut w[..n]) {
                return (k, None);
            }
            (k, shade(bases, &w[..n], &px.point, lamps))
        })
        .collect();
    let mut rgb = vec![None; width as usize * height as usize];
    for (k, v) in values {
        rgb[k] = v;
    }
    Radiance { width, height, rgb }
}
