//! The fitted material as physically based maps, per fitted pixel (docs/export.md derives
//! the mapping):
//!
//! - base colour `= sum_m w_m d_m / 255` (linear): the diffuse response under a unit lamp
//!   head-on, in 8-bit units, over 255. A Lambertian surface of albedo `a` under irradiance
//!   `E` has radiance `a E cos beta / pi`; eq 2's diffuse term is `w d cos beta`, so the
//!   mapping fixes the lamp's irradiance at `E = 255 pi`.
//! - roughness: eq 2's lobe `w s exp(rho alpha^2) / cos gamma` and a GGX lobe of width
//!   `a^2 = -1 / rho` with the `F0` below have the same peak and the same integral (the
//!   reflected energy): glTF roughness `sqrt(a) = (-1 / rho)^(1/4)`. Several specular bases:
//!   `a^2` is their mean weighted by each lobe's `F0` (its share of the energy).
//! - specular `F0 = 4 a^2 w s / 255` (RGB): GGX's peak radiance `F0 E / (4 pi a^2 cos gamma)`
//!   equals eq 2's `w s / cos gamma` under the same `E = 255 pi`.
//! - normal: the fit's eq 11 normal, object frame.

use nalgebra::Vector3;

use crate::fit::observations::Pixel;
use crate::fitted::WeightGrid;
use crate::model::Basis;

/// The physically based parameters of one texel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pbr {
    /// Base colour, linear, 0..1.
    pub base: Vector3<f64>,
    /// Specular reflectance at normal incidence, linear, 0..1.
    pub f0: Vector3<f64>,
    /// glTF roughness (`sqrt` of the GGX `alpha`), 0..1; 1 where there is no specular.
    pub roughness: f64,
}

/// The mapping of the module docs for one pixel's weights `w` over `bases`.
pub fn pbr(bases: &[Basis], w: &[f64]) -> Pbr {
    let mut diffuse = Vector3::zeros();
    let mut f0 = Vector3::zeros();
    let (mut energy, mut energy_a2) = (0.0, 0.0);
    for (b, &wm) in bases.iter().zip(w) {
        diffuse += b.diffuse * wm;
        if b.specular != Vector3::zeros() {
            let a2 = -1.0 / b.rho;
            let f = b.specular * (4.0 * a2 * wm / 255.0);
            f0 += f;
            let e = f.mean().max(0.0);
            energy += e;
            energy_a2 += e * a2;
        }
    }
    let roughness = if energy > 0.0 {
        (energy_a2 / energy).sqrt().sqrt().clamp(0.0, 1.0)
    } else {
        1.0
    };
    Pbr {
        base: (diffuse / 255.0).map(|x| x.clamp(0.0, 1.0)),
        f0: f0.map(|x| x.clamp(0.0, 1.0)),
        roughness,
    }
}

/// One texel of the maps: its material and its fitted normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texel {
    /// The material.
    pub pbr: Pbr,
    /// Unit normal, object frame.
    pub normal: Vector3<f64>,
}

/// The maps in the fit's image layout (texel = pixel), `None` off the fitted surface.
#[derive(Debug, Clone, PartialEq)]
pub struct MaterialMaps {
    /// Width (the camera's).
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Row-major.
    pub texels: Vec<Option<Texel>>,
}

impl MaterialMaps {
    /// The maps of `surface` (pixels with weights in `weights`).
    pub fn new(bases: &[Basis], surface: &[Pixel], weights: &WeightGrid) -> MaterialMaps {
        let (w, h) = (weights.width, weights.height);
        let mut texels = vec![None; w as usize * h as usize];
        for px in surface {
            if let Some(ws) = weights.at(px.u, px.v) {
                let ws: Vec<f64> = ws.iter().map(|&x| f64::from(x)).collect();
                texels[px.v as usize * w as usize + px.u as usize] = Some(Texel {
                    pbr: pbr(bases, &ws),
                    normal: px.point.n,
                });
            }
        }
        MaterialMaps {
            width: w,
            height: h,
            texels,
        }
    }

    /// The texel of pixel `(u, v)`.
    pub fn at(&self, u: u32, v: u32) -> Option<&Texel> {
        self.texels[v as usize * self.width as usize + u as usize].as_ref()
    }

    /// The largest `F0` channel over the maps (at least 1e-6): the specular maps store
    /// `F0 / scale` to use their whole range.
    pub fn specular_scale(&self) -> f64 {
        self.texels
            .iter()
            .flatten()
            .map(|t| t.pbr.f0.max())
            .fold(1e-6, f64::max)
    }
}

/// Linear 0..1 to the sRGB transfer function (what glTF's colour textures hold).
pub fn linear_to_srgb(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

/// 0..1 to a byte.
pub fn byte(x: f64) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// An RGBA image of `f(texel)` (RGB bytes) with alpha 255 on the surface and 0 off it; with
/// `pad`, the colours of the first `pad` rings around the surface are its neighbours' mean
/// (so that a viewer's filtering at the rim does not bleed in black).
pub fn image(maps: &MaterialMaps, pad: usize, f: impl Fn(&Texel) -> [u8; 3]) -> image::RgbaImage {
    let (w, h) = (maps.width as usize, maps.height as usize);
    let mut rgb: Vec<Option<[f64; 3]>> = maps
        .texels
        .iter()
        .map(|t| t.as_ref().map(|t| f(t).map(f64::from)))
        .collect();
    let inside: Vec<bool> = rgb.iter().map(Option::is_some).collect();
    for _ in 0..pad {
        let before = rgb.clone();
        for v in 0..h {
            for u in 0..w {
                if before[v * w + u].is_some() {
                    continue;
                }
                let mut sum = [0.0; 3];
                let mut count = 0.0;
                let near = [
                    (u.wrapping_sub(1), v),
                    (u + 1, v),
                    (u, v.wrapping_sub(1)),
                    (u, v + 1),
                ];
                for (a, b) in near {
                    if let Some(c) = (a < w && b < h).then(|| before[b * w + a]).flatten() {
                        for i in 0..3 {
                            sum[i] += c[i];
                        }
                        count += 1.0;
                    }
                }
                if count > 0.0 {
                    rgb[v * w + u] = Some(sum.map(|s| s / count));
                }
            }
        }
    }
    image::RgbaImage::from_fn(maps.width, maps.height, |u, v| {
        let k = v as usize * w + u as usize;
        let c = rgb[k]
            .unwrap_or([0.0; 3])
            .map(|x| x.round().clamp(0.0, 255.0) as u8);
        image::Rgba([c[0], c[1], c[2], if inside[k] { 255 } else { 0 }])
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mapping_matches_peak_and_energy_of_the_fitted_lobe() {
        let bases = [
            Basis::diffuse(Vector3::x()),
            Basis::diffuse(Vector3::y()),
            Basis::diffuse(Vector3::z()),
            Basis::specular(Vector3::new(1.0, 0.9, 0.8), -10.0),
        ];
        let p = pbr(&bases, &[102.0, 51.0, 25.5, 40.0]);
        assert!((p.base - Vector3::new(0.4, 0.2, 0.1)).amax() < 1e-12);
        // a^2 = 0.1: roughness 0.1^(1/4); F0 = 4 * 0.1 * 40 * s / 255.
        assert!((p.roughness - 0.1f64.powf(0.25)).abs() < 1e-12);
        assert!((p.f0.x - 16.0 / 255.0).abs() < 1e-12);
        assert!((p.f0.z - 0.8 * 16.0 / 255.0).abs() < 1e-12);
        // The GGX lobe with that alpha integrates to what eq 2's lobe reflects: the peak
        // radiance F0 E / (4 pi a^2) with E = 255 pi over the lobe's solid angle pi a^2
        // equals the fitted peak w s times its lobe's solid angle pi / -rho.
        let (a2, e) = (0.1, 255.0 * std::f64::consts::PI);
        let ggx = p.f0.x * e / (4.0 * std::f64::consts::PI * a2) * std::f64::consts::PI * a2;
        let fitted = 40.0 * 1.0 * std::f64::consts::PI / 10.0;
        assert!((ggx - fitted).abs() < 1e-9, "{ggx} {fitted}");

        // No specular weight: roughness 1, F0 0; negative weights never give negative maps.
        let q = pbr(&bases, &[-3.0, 10.0, 10.0, -5.0]);
        assert_eq!(q.roughness, 1.0);
        assert_eq!(q.f0, Vector3::zeros());
        assert_eq!(q.base.x, 0.0);

        // Two lobes: roughness between theirs, nearer the one reflecting more.
        let two = [
            Basis::specular(Vector3::repeat(1.0), -10.0),
            Basis::specular(Vector3::repeat(1.0), -160.0),
        ];
        let r = pbr(&two, &[10.0, 10.0]).roughness;
        assert!(r < 0.1f64.powf(0.25) && r > (1.0f64 / 160.0).powf(0.25));
        assert!(
            r > 0.5 * (0.1f64.powf(0.25) + (1.0f64 / 160.0).powf(0.25)),
            "{r}"
        );
    }

    #[test]
    fn srgb_round_trips_and_padding_spreads_rim_colours() {
        for x in [0.0, 0.002, 0.2, 0.5, 1.0] {
            let s = linear_to_srgb(x);
            assert!((crate::fit::observations::srgb_to_linear(s) - x).abs() < 1e-9);
        }
        let texel = |b: f64| Texel {
            pbr: Pbr {
                base: Vector3::repeat(b),
                f0: Vector3::zeros(),
                roughness: 1.0,
            },
            normal: Vector3::z(),
        };
        let mut texels = vec![None; 5 * 3];
        texels[5 + 1] = Some(texel(0.2));
        texels[5 + 2] = Some(texel(0.6));
        let maps = MaterialMaps {
            width: 5,
            height: 3,
            texels,
        };
        let img = image(&maps, 2, |t| [byte(t.pbr.base.x), 0, 0]);
        assert_eq!(img.get_pixel(1, 1).0, [51, 0, 0, 255]);
        assert_eq!(img.get_pixel(3, 1).0, [153, 0, 0, 0]); // first ring: copied
        assert_eq!(img.get_pixel(4, 1).0, [153, 0, 0, 0]); // second ring
        assert_eq!(img.get_pixel(1, 0).0, [51, 0, 0, 0]);
        assert_eq!(img.get_pixel(4, 0).0, [0, 0, 0, 0]); // three rings away
        let bare = image(&maps, 0, |t| [byte(t.pbr.base.x), 0, 0]);
        assert_eq!(bare.get_pixel(3, 1).0, [0, 0, 0, 0]);
    }
}
