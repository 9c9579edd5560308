//! The fitted surface as a triangle mesh: one vertex per fitted pixel at its eq 12 point
//! (the distance along its ray), two triangles per 2x2 block of fitted pixels (one where only
//! three are fitted), each facing the camera. Vertex normals and tangents come from the
//! surface smoothed inside the mask ([`crate::fit::observations::smoothed`]), so that the
//! fitted normals' detail lives in the tangent-space normal map ([`Mesh::detail`]), as glTF
//! expects: a viewer shading with the map reproduces the fit's eq 11 normal at every texel.
//!
//! Tangent frame (glTF's): `T` along increasing image `u` (texture `u`), `B = (N x T) w`
//! along decreasing image `v` (texture "up"), `w = +-1` the handedness.

use nalgebra::{Vector3, Vector4};

use crate::fit::observations::{pixel_geometry, smoothed, Pixel, ShapeMaps};

/// Passes of smoothing for the vertex normals and tangents.
pub const SMOOTHING_PASSES: usize = 4;

/// A mesh over the fitted pixels, object frame (mm).
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    /// Vertex `k`'s pixel.
    pub pixels: Vec<(u32, u32)>,
    /// Points (eq 12).
    pub positions: Vec<Vector3<f64>>,
    /// Unit normals of the smoothed surface.
    pub normals: Vec<Vector3<f64>>,
    /// Unit tangents orthogonal to the normals, with the handedness `w`.
    pub tangents: Vec<Vector4<f64>>,
    /// The fit's eq 11 normal in the vertex's tangent frame `(T, B, N)`.
    pub detail: Vec<Vector3<f64>>,
    /// Counter-clockwise seen from the camera.
    pub triangles: Vec<[u32; 3]>,
}

/// The mesh of `surface` (the fitted pixels) over `maps` (the fit's mask and distances).
pub fn mesh(surface: &[Pixel], maps: &ShapeMaps) -> Mesh {
    let (w, h) = (maps.camera.width() as usize, maps.camera.height() as usize);
    let smooth = smoothed(maps, SMOOTHING_PASSES);
    let mut smooth_point = vec![None; w * h];
    for p in pixel_geometry(&smooth).0 {
        smooth_point[p.v as usize * w + p.u as usize] = Some(p.point);
    }
    let camera = maps.camera.centre();
    let mut index = vec![None; w * h];
    let mut out = Mesh {
        pixels: Vec::with_capacity(surface.len()),
        positions: Vec::with_capacity(surface.len()),
        normals: Vec::with_capacity(surface.len()),
        tangents: Vec::with_capacity(surface.len()),
        detail: Vec::with_capacity(surface.len()),
        triangles: Vec::new(),
    };
    let at = |u: i64, v: i64| -> Option<Vector3<f64>> {
        if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
            return None;
        }
        smooth_point[v as usize * w + u as usize].map(|p| p.x)
    };
    for px in surface {
        let (u, v) = (i64::from(px.u), i64::from(px.v));
        let k = px.v as usize * w + px.u as usize;
        let own = smooth_point[k];
        let n = own.map_or(px.point.n, |p| p.n);
        let x = own.map_or(px.point.x, |p| p.x);
        let diff = |a: Option<Vector3<f64>>, b: Option<Vector3<f64>>| match (a, b) {
            (Some(a), Some(b)) => a - b,
            (Some(a), None) => a - x,
            (None, Some(b)) => x - b,
            (None, None) => Vector3::zeros(),
        };
        let t_u = diff(at(u + 1, v), at(u - 1, v));
        let t_up = diff(at(u, v - 1), at(u, v + 1));
        let t = tangent(&n, &t_u);
        let handed = if n.cross(&t).dot(&t_up) < 0.0 {
            -1.0
        } else {
            1.0
        };
        let b = n.cross(&t) * handed;
        let d = px.point.n;
        index[k] = Some(out.positions.len() as u32);
        out.pixels.push((px.u, px.v));
        out.positions.push(px.point.x);
        out.normals.push(n);
        out.tangents.push(Vector4::new(t.x, t.y, t.z, handed));
        out.detail
            .push(Vector3::new(d.dot(&t), d.dot(&b), d.dot(&n)));
    }
    for v in 0..h.saturating_sub(1) {
        for u in 0..w.saturating_sub(1) {
            let quad = [
                index[v * w + u],
                index[v * w + u + 1],
                index[(v + 1) * w + u],
                index[(v + 1) * w + u + 1],
            ];
            let present: Vec<u32> = quad.iter().flatten().copied().collect();
            let tris: Vec<[u32; 3]> = match present[..] {
                [a, b, c, d] => vec![[a, c, b], [b, c, d]],
                [a, b, c] => vec![[a, b, c]],
                _ => Vec::new(),
            };
            for [a, b, c] in tris {
                let [pa, pb, pc] = [a, b, c].map(|i| out.positions[i as usize]);
                let facing = (pb - pa).cross(&(pc - pa)).dot(&(camera - pa));
                out.triangles
                    .push(if facing >= 0.0 { [a, b, c] } else { [a, c, b] });
            }
        }
    }
    out
}

/// `along` made orthogonal to the unit `n` and unit; any orthogonal unit vector when `along`
/// is (nearly) parallel to `n` or zero.
fn tangent(n: &Vector3<f64>, along: &Vector3<f64>) -> Vector3<f64> {
    let t = along - n * along.dot(n);
    if t.norm() > 1e-9 * along.norm().max(1e-300) && t.norm() > 0.0 {
        return t.normalize();
    }
    let axis = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    (axis - n * axis.dot(n)).normalize()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Camera;

    /// A bumpy dome seen by a camera on +z looking down (u along +x, v along -y).
    fn dome() -> ShapeMaps {
        let cam = Camera::look_at(
            200.0,
            200.0,
            15.5,
            11.5,
            32,
            24,
            Vector3::new(0.0, 0.0, 400.0),
            Vector3::zeros(),
            Vector3::y(),
        )
        .expect("camera");
        let c = cam.centre();
        let mut mask = vec![false; 32 * 24];
        let mut range = vec![f32::NAN; 32 * 24];
        for v in 0..24 {
            for u in 0..32 {
                let ray = cam.ray(u as f64, v as f64);
                // Height field z = 5 exp(-r^2 / 400) + 0.5 sin(x / 3) over a disc.
                let mut l = c.z / -ray.z;
                for _ in 0..50 {
                    let x = c + ray * l;
                    let z =
                        5.0 * (-(x.x * x.x + x.y * x.y) / 400.0).exp() + 0.5 * (x.x / 3.0).sin();
                    l = (c.z - z) / -ray.z;
                }
                let x = c + ray * l;
                if x.x * x.x + x.y * x.y < 22.0 * 22.0 {
                    mask[v * 32 + u] = true;
                    range[v * 32 + u] = l as f32;
                }
            }
        }
        ShapeMaps {
            camera: cam,
            mask,
            range,
        }
    }

    #[test]
    fn the_tangent_frame_gives_back_the_fitted_normal_as_gltf_composes_it() {
        let maps = dome();
        let (surface, _) = pixel_geometry(&maps);
        let m = mesh(&surface, &maps);
        assert_eq!(m.positions.len(), surface.len());
        let mut detailed = 0;
        for (k, px) in surface.iter().enumerate() {
            let (n, t4, d) = (m.normals[k], m.tangents[k], m.detail[k]);
            let t = Vector3::new(t4.x, t4.y, t4.z);
            assert!((n.norm() - 1.0).abs() < 1e-9 && (t.norm() - 1.0).abs() < 1e-9);
            assert!(n.dot(&t).abs() < 1e-9);
            // glTF: B = cross(N, T) w; n = T x + B y + N z.
            let b = n.cross(&t) * t4.w;
            let back = t * d.x + b * d.y + n * d.z;
            assert!((back - px.point.n).norm() < 1e-9);
            // T follows image u (world +x here), B image "up" (world +y).
            assert!(t.x > 0.5 && b.y > 0.5, "{t:?} {b:?}");
            if d.z < 0.9999 {
                detailed += 1;
            }
        }
        // The ripple is in the map, not in the smoothed vertex normals.
        assert!(detailed > m.positions.len() / 2, "{detailed}");
    }

    #[test]
    fn triangles_cover_fitted_blocks_and_face_the_camera() {
        let mut maps = dome();
        // One hole: its four blocks lose a vertex each (one triangle left in each).
        maps.range[12 * 32 + 16] = f32::NAN;
        let (surface, _) = pixel_geometry(&maps);
        let m = mesh(&surface, &maps);
        let fitted = |u: usize, v: usize| m.pixels.contains(&(u as u32, v as u32));
        let mut want = 0;
        for v in 0..23 {
            for u in 0..31 {
                let count = [(u, v), (u + 1, v), (u, v + 1), (u + 1, v + 1)]
                    .iter()
                    .filter(|&&(a, b)| fitted(a, b))
                    .count();
                want += match count {
                    4 => 2,
                    3 => 1,
                    _ => 0,
                };
            }
        }
        assert_eq!(m.triangles.len(), want);
        let c = maps.camera.centre();
        for t in &m.triangles {
            let [a, b, d] = t.map(|i| m.positions[i as usize]);
            assert!((b - a).cross(&(d - a)).dot(&(c - a)) > 0.0);
        }
    }
}
