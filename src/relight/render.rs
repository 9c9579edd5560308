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
use crate::fit::problem::{predict_fast, Lit};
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
        let light = Lit {
            irradiance: lamp.irradiance_at(&point.x),
            shading: s,
        };
        sum += predict_fast(bases, w, &light);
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
    assert_eq!(texture.bases(), n, "one weight per basis");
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::observations::{pixel_geometry, ShapeMaps};
    use crate::fitted::WeightGrid;
    use crate::geometry::{Camera, Falloff};
    use crate::relight::shapes::{target_maps, Placement, Shape};
    use crate::relight::texture::{Patch, Region};

    fn bases() -> Vec<Basis> {
        vec![
            Basis::diffuse(Vector3::x()),
            Basis::diffuse(Vector3::y()),
            Basis::diffuse(Vector3::z()),
            Basis::specular(Vector3::new(90.0, 88.0, 92.0), -30.0),
        ]
    }

    /// A 64 x 48 image of a plane facing a camera on +x, with a checkerboard of two
    /// materials (4-pixel squares) as its weights.
    fn scene() -> (ShapeMaps, WeightGrid) {
        let cam = Camera::look_at(
            120.0,
            120.0,
            31.5,
            23.5,
            64,
            48,
            Vector3::new(400.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .expect("camera");
        let c = cam.centre();
        let (mut range, mut data) = (Vec::new(), Vec::new());
        for v in 0..48 {
            for u in 0..64 {
                let ray = cam.ray(f64::from(u), f64::from(v));
                range.push((-c.x / ray.x) as f32);
                data.extend_from_slice(if (u / 4 + v / 4) % 2 == 0 {
                    &[120.0f32, 40.0, 20.0, 0.5]
                } else {
                    &[20.0, 60.0, 140.0, 0.1]
                });
            }
        }
        let maps = ShapeMaps {
            camera: cam,
            mask: vec![true; 64 * 48],
            range,
        };
        let grid = WeightGrid {
            width: 64,
            height: 48,
            n: 4,
            data,
        };
        (maps, grid)
    }

    #[test]
    fn lamps_add_up_and_each_is_the_models_prediction_where_usable() {
        let (maps, grid) = scene();
        let (pixels, _) = pixel_geometry(&maps);
        let lamps = [
            Light::fixed(Vector3::new(300.0, 200.0, 150.0), 1.0, Falloff::None),
            Light::fixed(Vector3::new(200.0, -300.0, -50.0), 0.6, Falloff::None),
            // Behind the plane: never usable, adds nothing.
            Light::fixed(Vector3::new(-300.0, 0.0, 0.0), 5.0, Falloff::None),
        ];
        let img = render(&bases(), &pixels, &Texture::Own(&grid), &lamps, 64, 48);
        for px in &pixels {
            let w: Vec<f64> = grid
                .at(px.u, px.v)
                .expect("weights")
                .iter()
                .map(|&x| f64::from(x))
                .collect();
            let mut want = Vector3::zeros();
            for lamp in &lamps {
                let p = crate::model::predict(&px.point, lamp, &bases(), &w);
                if p.shading.usable() {
                    want += p.rgb;
                }
            }
            let got = img.at(px.u, px.v).expect("lit");
            assert!(
                (got - want).amax() < 1e-9 * want.amax().max(1.0),
                "{got:?} {want:?}"
            );
        }
        let dark = render(&bases(), &pixels, &Texture::Own(&grid), &lamps[2..], 64, 48);
        assert!(dark.rgb.iter().all(Option::is_none));
    }

    #[test]
    fn a_tiled_patch_keeps_each_texels_colour_on_a_sphere() {
        let (maps, grid) = scene();
        let (surface, _) = pixel_geometry(&maps);
        let placement = Placement::of(&maps.camera, &surface[..]).expect("placement");
        let sphere = target_maps(&Shape::Sphere, &maps, &placement);
        let (pixels, _) = pixel_geometry(&sphere);
        // One square of each material: the patch is 8 x 4 at (10, 10).
        let patch =
            Patch::cut(&grid, Region::parse("10,10,18,14").expect("region")).expect("patch");
        // Diffuse only (the specular basis has no colour).
        let mut diffuse = bases();
        diffuse[3].specular = Vector3::zeros();
        let diffuse = &diffuse[..];
        let lamp = [Light::fixed(
            Vector3::new(600.0, 300.0, 300.0),
            1.0,
            Falloff::None,
        )];
        let img = render(diffuse, &pixels, &Texture::Tiled(&patch), &lamp, 64, 48);
        let mut lit = 0;
        for px in &pixels {
            let Some(rgb) = img.at(px.u, px.v) else {
                continue;
            };
            lit += 1;
            // Diffuse only: the colour is the texel's weights times one shading factor.
            let w = patch.tile(px.u, px.v);
            let texel = Vector3::new(w[0], w[1], w[2]);
            let k = rgb.sum() / texel.sum();
            assert!(k > 0.0 && k <= 1.0);
            assert!((rgb - texel * k).amax() < 1e-9, "{rgb:?} vs {texel:?}");
            let i = (i64::from(px.u) - 10).rem_euclid(8) as u32;
            let j = (i64::from(px.v) - 10).rem_euclid(4) as u32;
            assert_eq!(
                w,
                grid.at(10 + i, 10 + j)
                    .expect("texel")
                    .iter()
                    .map(|&x| f64::from(x))
                    .collect::<Vec<_>>()
            );
        }
        assert!(lit > 300, "{lit}");
    }
}
