//! `btfrig render` as a library call: read the fit ([`crate::fitted::open`]), build the target
//! shape and texture, render under the lamps, write the PNG; with a session frame's lamp on
//! the object itself, also compare with that frame as measured.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use super::compare::{compare, Comparison, Measured};
use super::render::render;
use super::shapes::{target_maps, Placement, Shape};
use super::texture::{Patch, Region, Texture};
use super::RelightError;
use crate::fit::load::{encoding_for, read_frame};
use crate::fit::observations::pixel_geometry;
use crate::fit::shadows::ShadowTest;
use crate::fitted::Fitted;
use crate::geometry::Falloff;
use crate::model::Light;
use crate::session::npy::Array;

/// The target shape as asked for.
#[derive(Debug, Clone, PartialEq)]
pub enum ShapeSpec {
    Object,
    Sphere,
    Plane,
    Bumps,
    /// A `.npy` depth map (distances along the fit camera's rays).
    Depth(PathBuf),
}

impl ShapeSpec {
    /// `object`, `sphere`, `plane`, `bumps` or a path to a `.npy` file.
    pub fn parse(text: &str) -> Result<ShapeSpec, String> {
        Ok(match text {
            "object" => ShapeSpec::Object,
            "sphere" => ShapeSpec::Sphere,
            "plane" => ShapeSpec::Plane,
            "bumps" => ShapeSpec::Bumps,
            path if path.ends_with(".npy") => ShapeSpec::Depth(PathBuf::from(path)),
            other => {
                return Err(format!(
                    "{other:?}: want object, sphere, plane, bumps or a DEPTH.npy file"
                ))
            }
        })
    }
}

/// Parse a lamp `X,Y,Z` or `X,Y,Z,INTENSITY` (object frame, mm; intensity 1 by default).
pub fn parse_lamp(text: &str) -> Result<Light, String> {
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("{text:?}: want numbers X,Y,Z or X,Y,Z,INTENSITY"))?;
    let (position, eta) = match v[..] {
        [x, y, z] => (Vector3::new(x, y, z), 1.0),
        [x, y, z, i] => (Vector3::new(x, y, z), i),
        _ => return Err(format!("{text:?}: want X,Y,Z or X,Y,Z,INTENSITY")),
    };
    if !position.iter().all(|x| x.is_finite()) {
        return Err(format!("{text:?}: the position is not finite"));
    }
    if !(eta.is_finite() && eta > 0.0) {
        return Err(format!("{text:?}: the intensity must be finite and > 0"));
    }
    // Fall-off as the fit was made under is set by `render_fit`.
    Ok(Light::fixed(position, eta, Falloff::InverseSquare))
}

/// What to render.
#[derive(Debug, Clone)]
pub struct RenderRequest {
    /// The fit directory.
    pub fit: PathBuf,
    /// The fitted session, when not where the report says.
    pub session: Option<PathBuf>,
    /// Lamps given directly (object frame).
    pub lamps: Vec<Light>,
    /// A session frame (plan index) whose lamp, as fitted, is added.
    pub frame: Option<usize>,
    /// The target shape.
    pub shape: ShapeSpec,
    /// Texture transfer: the patch of the fit to tile (default on a shape other than the
    /// object: [`Region::default_for`]).
    pub region: Option<Region>,
    /// The PNG to write.
    pub out: PathBuf,
    /// With `frame` on the object: the measured | rendered | difference strip to write.
    pub compare: Option<PathBuf>,
}

/// What a rendering did.
#[derive(Debug, Clone)]
pub struct RenderOutcome {
    /// Pixels lit by at least one lamp.
    pub lit_pixels: usize,
    /// The patch tiled, if any.
    pub region: Option<Region>,
    /// Texels of the patch filled from neighbours.
    pub filled_texels: usize,
    /// The lamps used (the frame's included).
    pub lamps: Vec<Light>,
    /// The comparison with the measured frame (`frame` on the object itself).
    pub comparison: Option<FrameComparison>,
}

/// A comparison's figures.
#[derive(Debug, Clone, Copy)]
pub struct FrameComparison {
    /// The frame's plan index.
    pub frame: usize,
    /// RMS (8-bit units).
    pub rms: f64,
    /// Observations compared.
    pub observations: usize,
}

/// Render as asked and write the PNG(s).
pub fn render_fit(req: &RenderRequest) -> Result<RenderOutcome, RelightError> {
    let fitted = crate::fitted::open(&req.fit, req.session.as_deref())?;
    // The lamps fall off with distance as the fit's lamps did, so that `eta` and the weights
    // mean what they meant in the fit.
    let mut lamps: Vec<Light> = req
        .lamps
        .iter()
        .map(|l| Light {
            falloff: fitted.calibration.falloff,
            ..*l
        })
        .collect();
    let frame = match req.frame {
        Some(index) => {
            let record = fitted.frame(index)?.clone();
            lamps.push(fitted.lamp_of(&record)?);
            Some(record)
        }
        None => None,
    };
    if lamps.is_empty() {
        return Err(RelightError::input(
            "light",
            "give at least one --light or a --frame",
        ));
    }
    let (w, h) = (fitted.camera.width(), fitted.camera.height());
    let shape = read_shape(&req.shape, w, h)?;
    let surface = fitted.surface();
    let placement = Placement::of(&fitted.camera, &surface)
        .ok_or_else(|| RelightError::input("fit", "the fit has no pixel with weights"))?;
    let maps = target_maps(&shape, &fitted.maps(), &placement);
    let pixels = match shape {
        Shape::Object => surface,
        _ => pixel_geometry(&maps).0,
    };
    let region = match (req.region, &shape) {
        (Some(r), _) => Some(r),
        (None, Shape::Object) => None,
        (None, _) => Region::default_for(&fitted.weights),
    };
    let patch = region
        .map(|r| Patch::cut(&fitted.weights, r).map_err(|why| RelightError::input("region", why)))
        .transpose()?;
    let texture = match &patch {
        Some(p) => Texture::Tiled(p),
        None => Texture::Own(&fitted.weights),
    };
    // A comparison needs the fit's own rendering of one frame: checked before anything is written.
    let comparable =
        frame.is_some() && shape == Shape::Object && patch.is_none() && req.lamps.is_empty();
    if req.compare.is_some() && !comparable {
        return Err(RelightError::input(
            "compare",
            "needs --frame alone (no --light) on --shape object without --region",
        ));
    }
    let radiance = render(&fitted.bases, &pixels, &texture, &lamps, w, h);
    write_png(&radiance.to_image(), &req.out)?;

    let comparison = match &frame {
        Some(record) if comparable => {
            let c = compare_frame(&fitted, record, &pixels, &texture, &lamps[0])?;
            if let Some(path) = &req.compare {
                write_png(&comparison_strip(&c, &pixels, w, h), path)?;
            }
            Some(FrameComparison {
                frame: record.index,
                rms: c.rms,
                observations: c.observations,
            })
        }
        _ => None,
    };
    Ok(RenderOutcome {
        lit_pixels: radiance.rgb.iter().filter(|v| v.is_some()).count(),
        region,
        filled_texels: patch.map_or(0, |p| p.filled),
        lamps,
        comparison,
    })
}

/// measured | rendered | difference side by side, cropped to `pixels` (grown by 8).
pub fn comparison_strip(
    c: &Comparison,
    pixels: &[crate::fit::observations::Pixel],
    w: u32,
    h: u32,
) -> image::RgbImage {
    let (x, y, cw, ch) = bounding_box(pixels, w, h);
    let crop = |img: &image::RgbImage| image::imageops::crop_imm(img, x, y, cw, ch).to_image();
    let panels = [crop(&c.measured), crop(&c.rendered), crop(&c.difference)];
    crate::fit::images::strip(&panels.iter().collect::<Vec<_>>())
}

/// Compare with the measured `record` (read and checked as the fit reads it).
pub fn compare_frame(
    fitted: &Fitted,
    record: &crate::session::FrameRecord,
    pixels: &[crate::fit::observations::Pixel],
    texture: &Texture<'_>,
    lamp: &Light,
) -> Result<Comparison, RelightError> {
    let maps = fitted.maps();
    let pixels = super::compare::lit(pixels, ShadowTest::new(&maps).as_ref(), lamp);
    with_measured(fitted, record, |frame| {
        compare(&fitted.bases, &pixels, texture, lamp, frame)
    })
}

/// `f` of the fitted session's frame `record`, read and checked as the fit reads it.
pub fn with_measured<T>(
    fitted: &Fitted,
    record: &crate::session::FrameRecord,
    f: impl FnOnce(&Measured<'_>) -> T,
) -> Result<T, RelightError> {
    let cam = &fitted.manifest.camera;
    let decoded = read_frame(&fitted.session_dir, record, cam.width, cam.height)?;
    let encoding = encoding_for(&fitted.manifest, decoded.bit_depth());
    Ok(f(&Measured {
        raw: decoded.raw(),
        encoding: &encoding,
        width: cam.width,
        height: cam.height,
    }))
}

/// The target shape, a depth map read and checked against the image size.
fn read_shape(spec: &ShapeSpec, w: u32, h: u32) -> Result<Shape, RelightError> {
    Ok(match spec {
        ShapeSpec::Object => Shape::Object,
        ShapeSpec::Sphere => Shape::Sphere,
        ShapeSpec::Plane => Shape::Plane,
        ShapeSpec::Bumps => Shape::Bumps,
        ShapeSpec::Depth(path) => {
            let bad = |why: String| RelightError::File {
                path: path.clone(),
                why,
            };
            let a = Array::read(path).map_err(|e| bad(e.to_string()))?;
            if a.shape != [h as usize, w as usize] {
                return Err(bad(format!(
                    "shape {:?}, want [{h}, {w}] (the fit's image: distances along its camera's rays)",
                    a.shape
                )));
            }
            if let Some(k) = a.data.iter().position(|x| x.is_infinite()) {
                return Err(bad(format!(
                    "pixel (u={}, v={}): distance is infinite (NaN marks no surface)",
                    k % w as usize,
                    k / w as usize
                )));
            }
            Shape::Depth(a.data)
        }
    })
}

/// The pixels' bounding box grown by 8 within the image: `(x, y, width, height)`.
fn bounding_box(
    pixels: &[crate::fit::observations::Pixel],
    w: u32,
    h: u32,
) -> (u32, u32, u32, u32) {
    if pixels.is_empty() {
        return (0, 0, w, h);
    }
    let (mut u0, mut v0, mut u1, mut v1) = (u32::MAX, u32::MAX, 0, 0);
    for p in pixels {
        (u0, v0, u1, v1) = (u0.min(p.u), v0.min(p.v), u1.max(p.u), v1.max(p.v));
    }
    let (x, y) = (u0.saturating_sub(8), v0.saturating_sub(8));
    let (x1, y1) = ((u1 + 8).min(w - 1), (v1 + 8).min(h - 1));
    (x, y, x1 - x + 1, y1 - y + 1)
}

/// Write `image` as PNG at `path` (atomically), creating the parent directory.
pub fn write_png(image: &image::RgbImage, path: &Path) -> Result<(), RelightError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| RelightError::File {
            path: parent.to_path_buf(),
            why: e.to_string(),
        })?;
    }
    crate::fit::images::write_png(image, path)?;
    Ok(())
}
