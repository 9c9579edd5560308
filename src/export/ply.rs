//! Coloured points with normals as binary little-endian PLY (what MeshLab, CloudCompare and
//! Blender read): per fitted pixel its eq 12 point and eq 11 normal in the object frame (mm,
//! z up) and its base colour as sRGB bytes. Pure: it returns bytes.

use nalgebra::Vector3;

use super::maps::{byte, linear_to_srgb, MaterialMaps};
use crate::fit::observations::Pixel;

/// The PLY file of `surface` coloured from `maps`; `comment` goes into the header (one line).
pub fn ply(surface: &[Pixel], maps: &MaterialMaps, comment: &str) -> Vec<u8> {
    let points: Vec<(&Pixel, Vector3<f64>)> = surface
        .iter()
        .filter_map(|p| maps.at(p.u, p.v).map(|t| (p, t.pbr.base)))
        .collect();
    let comment = comment.replace(['\n', '\r'], " ");
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        points.len()
    )
    .into_bytes();
    for (p, base) in points {
        for v in p.point.x.iter().chain(p.point.n.iter()) {
            out.extend_from_slice(&(*v as f32).to_le_bytes());
        }
        out.extend(base.iter().map(|&c| byte(linear_to_srgb(c))));
    }
    out
}
