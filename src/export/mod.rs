//! A fit exported to the tools a lab uses (`btfrig export`): glTF 2.0 (a mesh from the
//! distances with PBR textures and a normal map), PLY (coloured points with normals) and PNG
//! maps (albedo, specular, roughness, normals). The mapping from eq 2's bases to PBR
//! parameters is [`maps`]' (derived in docs/export.md).
//!
//! | module | owns |
//! |---|---|
//! | [`maps`] | per fitted pixel: base colour, `F0`, roughness, normal; images of them |
//! | [`mesh`] | the triangle mesh over the fitted pixels, tangent frames, the tangent-space normals |
//! | [`gltf`] | the glTF document and buffer |
//! | [`ply`] | the PLY bytes |
//!
//! Architecture Invariant: the four modules above are pure (they return values and bytes);
//! only [`export`] writes files, each atomically, into the output directory alone.

pub mod gltf;
pub mod maps;
pub mod mesh;
pub mod ply;

use std::path::{Path, PathBuf};

use serde_json::json;

use crate::fitted::Fitted;
use maps::{byte, linear_to_srgb, MaterialMaps};

/// An export format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// `model.gltf` + `model.bin` + four PNG textures.
    Gltf,
    /// `model.ply`.
    Ply,
    /// `albedo.png`, `specular.png`, `roughness.png`, `normals.png`, `maps.json`.
    PngMaps,
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error("{0}")]
    Data(String),
}

/// Rings of texels around the surface that the glTF textures pad with rim colours.
const TEXTURE_PADDING: usize = 4;

/// Export `fitted` as `format` into `out` (created if missing); the files written, relative to
/// `out`.
pub fn export(fitted: &Fitted, format: Format, out: &Path) -> Result<Vec<String>, ExportError> {
    let surface = fitted.surface();
    if surface.is_empty() {
        return Err(ExportError::Data(format!(
            "{}: the fit has no pixel with weights and a normal",
            fitted.dir.display()
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| ExportError::File {
        path: out.to_path_buf(),
        why: e.to_string(),
    })?;
    let maps = MaterialMaps::new(&fitted.bases, &surface, &fitted.weights);
    let scale = maps.specular_scale();
    let source = fitted.dir.display().to_string();
    let mut files = Vec::new();
    let mut put = |name: &str, bytes: &[u8]| -> Result<(), ExportError> {
        let path = out.join(name);
        crate::session::atomic::write_atomic(&path, bytes).map_err(|e| ExportError::File {
            path: path.clone(),
            why: e.to_string(),
        })?;
        files.push(name.to_string());
        Ok(())
    };
    let srgb = |c: &nalgebra::Vector3<f64>| c.map(|x| byte(linear_to_srgb(x)));
    let base = |pad| maps::image(&maps, pad, |t| srgb(&t.pbr.base).into());
    let specular = |pad| maps::image(&maps, pad, |t| srgb(&(t.pbr.f0 / scale)).into());
    match format {
        Format::Gltf => {
            let mesh = mesh::mesh(&surface, &fitted.maps());
            let index: std::collections::HashMap<(u32, u32), usize> = mesh
                .pixels
                .iter()
                .enumerate()
                .map(|(k, &p)| (p, k))
                .collect();
            let roughness = maps::image(&maps, TEXTURE_PADDING, |t| {
                [0, byte(t.pbr.roughness), 0] // G roughness, B metallic = 0
            });
            // The tangent-space normal of each texel, from the mesh (same pixels).
            let detail = MaterialMaps {
                texels: maps
                    .texels
                    .iter()
                    .enumerate()
                    .map(|(k, t)| {
                        let u = (k % maps.width as usize) as u32;
                        let v = (k / maps.width as usize) as u32;
                        let d = mesh.detail[*index.get(&(u, v))?];
                        t.map(|t| maps::Texel { normal: d, ..t })
                    })
                    .collect(),
                ..maps.clone()
            };
            let normal = maps::image(&detail, TEXTURE_PADDING, |t| {
                t.normal.map(|x| byte(0.5 * x + 0.5)).into()
            });
            let textures = gltf::TextureFiles {
                base_colour: "basecolor.png".into(),
                metallic_roughness: "metallic_roughness.png".into(),
                normal: "normal.png".into(),
                specular: "specular.png".into(),
            };
            let (doc, bin) = gltf::document(
                &mesh,
                &gltf::DocumentInfo {
                    camera: &fitted.camera,
                    buffer: "model.bin".into(),
                    textures: textures.clone(),
                    specular_scale: scale,
                    source,
                },
            );
            put(&textures.base_colour, &png(&base(TEXTURE_PADDING))?)?;
            put(&textures.metallic_roughness, &png(&roughness)?)?;
            put(&textures.normal, &png(&normal)?)?;
            put(&textures.specular, &png(&specular(TEXTURE_PADDING))?)?;
            put("model.bin", &bin)?;
            put("model.gltf", doc.as_bytes())?;
        }
        Format::Ply => {
            let comment = format!("btfrig export of {source}: object frame, mm, z up; sRGB colour");
            put("model.ply", &ply::ply(&surface, &maps, &comment))?;
        }
        Format::PngMaps => {
            let roughness = maps::image(&maps, 0, |t| [byte(t.pbr.roughness); 3]);
            let normals = maps::image(&maps, 0, |t| t.normal.map(|x| byte(0.5 * x + 0.5)).into());
            put("albedo.png", &png(&base(0))?)?;
            put("specular.png", &png(&specular(0))?)?;
            put("roughness.png", &png(&roughness)?)?;
            put("normals.png", &png(&normals)?)?;
            let about = json!({
                "source": source,
                "width": maps.width,
                "height": maps.height,
                "layout": "the fit's camera image: texel (u, v) is pixel (u, v); alpha 0 off the fitted surface",
                "albedo": "base colour, sRGB-encoded (linear = sum_m w_m d_m / 255)",
                "specular": "F0 / specular_scale, sRGB-encoded",
                "specular_scale": scale,
                "roughness": "glTF roughness (-1 / rho)^(1/4), linear",
                "normals": "(n + 1) / 2, object frame (z up), linear",
                "mapping": "docs/export.md",
            });
            let mut text = serde_json::to_string_pretty(&about).unwrap_or_default();
            text.push('\n');
            put("maps.json", text.as_bytes())?;
        }
    }
    Ok(files)
}

/// An image as PNG bytes.
fn png(image: &image::RgbaImage) -> Result<Vec<u8>, ExportError> {
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| ExportError::Data(format!("encoding a PNG: {e}")))?;
    Ok(bytes)
}
