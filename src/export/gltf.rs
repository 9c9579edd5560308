//! The glTF 2.0 document (JSON) and its binary buffer for a [`Mesh`] with the material maps
//! as PBR textures, and a camera at the fit's camera. Pure: it returns bytes.
//!
//! glTF's frame is y up in metres; the object frame is z up in mm: a point `(x, y, z)` is
//! written `(x, z, -y) / 1000` (a rotation, so normals, tangents and winding keep their
//! meaning). Textures are the fit's image layout (texel = pixel): vertex `(u, v)` has texture
//! coordinate `((u + 0.5) / W, (v + 0.5) / H)`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde_json::{json, Value};

use super::mesh::Mesh;
use crate::geometry::Camera;

/// The object frame (mm, z up) in glTF's (m, y up).
pub fn to_gltf(p: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p.x, p.z, -p.y) / 1000.0
}

/// A direction of the object frame in glTF's.
pub fn direction_to_gltf(d: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(d.x, d.z, -d.y)
}

/// File names of the textures beside the document.
#[derive(Debug, Clone)]
pub struct TextureFiles {
    /// sRGB base colour.
    pub base_colour: String,
    /// Roughness in G, metallic (0) in B.
    pub metallic_roughness: String,
    /// Tangent-space normals.
    pub normal: String,
    /// sRGB `F0 / specular_scale` (KHR_materials_specular's specular colour).
    pub specular: String,
}

/// What the document needs besides the mesh.
#[derive(Debug, Clone)]
pub struct DocumentInfo<'a> {
    /// The camera of the fit.
    pub camera: &'a Camera,
    /// The buffer's file name.
    pub buffer: String,
    /// The textures.
    pub textures: TextureFiles,
    /// The largest `F0` (the specular texture stores `F0 / scale`).
    pub specular_scale: f64,
    /// Where the fit came from (written into `extras`).
    pub source: String,
}

/// The document (pretty JSON) and the buffer's bytes.
pub fn document(mesh: &Mesh, info: &DocumentInfo<'_>) -> (String, Vec<u8>) {
    let (w, h) = (
        f64::from(info.camera.width()),
        f64::from(info.camera.height()),
    );
    let mut bin = Vec::new();
    let mut views = Vec::new();
    let mut view = |bin: &mut Vec<u8>, bytes: Vec<u8>, target: u32| -> usize {
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
        let offset = bin.len();
        bin.extend_from_slice(&bytes);
        views.push(json!({
            "buffer": 0, "byteOffset": offset, "byteLength": bytes.len(), "target": target
        }));
        views.len() - 1
    };
    let floats = |values: &mut dyn Iterator<Item = f64>| -> Vec<u8> {
        values.flat_map(|x| (x as f32).to_le_bytes()).collect()
    };
    const ARRAY_BUFFER: u32 = 34962;
    const ELEMENT_ARRAY_BUFFER: u32 = 34963;
    let positions: Vec<Vector3<f64>> = mesh.positions.iter().map(to_gltf).collect();
    let (lo, hi) = bounds(&positions);
    let v_pos = view(
        &mut bin,
        floats(&mut positions.iter().flat_map(|p| [p.x, p.y, p.z])),
        ARRAY_BUFFER,
    );
    let v_nrm = view(
        &mut bin,
        floats(&mut mesh.normals.iter().flat_map(|n| {
            let g = direction_to_gltf(n);
            [g.x, g.y, g.z]
        })),
        ARRAY_BUFFER,
    );
    let v_tan = view(
        &mut bin,
        floats(&mut mesh.tangents.iter().flat_map(|t| {
            let g = direction_to_gltf(&Vector3::new(t.x, t.y, t.z));
            [g.x, g.y, g.z, t.w]
        })),
        ARRAY_BUFFER,
    );
    let v_uv = view(
        &mut bin,
        floats(
            &mut mesh
                .pixels
                .iter()
                .flat_map(|&(u, v)| [(f64::from(u) + 0.5) / w, (f64::from(v) + 0.5) / h]),
        ),
        ARRAY_BUFFER,
    );
    let v_idx = view(
        &mut bin,
        mesh.triangles
            .iter()
            .flatten()
            .flat_map(|i| i.to_le_bytes())
            .collect(),
        ELEMENT_ARRAY_BUFFER,
    );
    let n = mesh.positions.len();
    let accessors = json!([
        {"bufferView": v_pos, "componentType": 5126, "count": n, "type": "VEC3",
         "min": [lo.x, lo.y, lo.z], "max": [hi.x, hi.y, hi.z]},
        {"bufferView": v_nrm, "componentType": 5126, "count": n, "type": "VEC3"},
        {"bufferView": v_tan, "componentType": 5126, "count": n, "type": "VEC4"},
        {"bufferView": v_uv, "componentType": 5126, "count": n, "type": "VEC2"},
        {"bufferView": v_idx, "componentType": 5125, "count": 3 * mesh.triangles.len(),
         "type": "SCALAR"},
    ]);
    let t = &info.textures;
    let k = info.specular_scale / 0.04;
    let textures: Vec<Value> = (0..4).map(|i| json!({"source": i, "sampler": 0})).collect();
    let doc = json!({
        "asset": {"version": "2.0", "generator": concat!("btfrig ", env!("CARGO_PKG_VERSION"))},
        "extensionsUsed": ["KHR_materials_specular"],
        "scene": 0,
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [
            {"name": "fitted surface", "mesh": 0},
            camera_node(info.camera),
        ],
        "cameras": [camera_record(info.camera)],
        "meshes": [{
            "name": "fitted surface",
            "primitives": [{
                "attributes": {"POSITION": 0, "NORMAL": 1, "TANGENT": 2, "TEXCOORD_0": 3},
                "indices": 4,
                "material": 0,
                "mode": 4,
            }],
        }],
        "materials": [{
            "name": "fitted material",
            "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0},
                "metallicFactor": 1.0,
                "roughnessFactor": 1.0,
                "metallicRoughnessTexture": {"index": 1},
            },
            "normalTexture": {"index": 2, "scale": 1.0},
            "extensions": {
                "KHR_materials_specular": {
                    "specularFactor": 1.0,
                    "specularColorFactor": [k, k, k],
                    "specularColorTexture": {"index": 3},
                },
            },
        }],
        "textures": textures,
        "images": [
            {"uri": t.base_colour}, {"uri": t.metallic_roughness},
            {"uri": t.normal}, {"uri": t.specular},
        ],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "buffers": [{"uri": info.buffer, "byteLength": bin.len()}],
        "bufferViews": views,
        "accessors": accessors,
        "extras": {"btfrig": {
            "source": info.source,
            "frame": "the fit's object frame (mm, z up) as glTF's (m, y up): (x, y, z) -> (x, z, -y) / 1000",
            "specular_scale": info.specular_scale,
            "mapping": "docs/export.md",
        }},
    });
    let mut text = serde_json::to_string_pretty(&doc).unwrap_or_default();
    text.push('\n');
    (text, bin)
}

/// Componentwise min and max (zeros for no point).
fn bounds(points: &[Vector3<f64>]) -> (Vector3<f64>, Vector3<f64>) {
    if points.is_empty() {
        return (Vector3::zeros(), Vector3::zeros());
    }
    // The accessor holds f32: bound the stored values, not the f64 ones.
    let stored = |p: &Vector3<f64>| p.map(|x| f64::from(x as f32));
    points.iter().map(stored).fold(
        (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(&p), hi.sup(&p)),
    )
}

/// The camera's principal point, and the unit optical axis, image-down and focal length in
/// pixels (`fy`) there.
fn optics(camera: &Camera) -> (Vector3<f64>, Vector3<f64>, f64) {
    let c = camera.centre();
    // The optical axis: the third row of P's left block, pointing to positive depth.
    let m3 = camera.p().fixed_view::<1, 3>(2, 0).transpose().normalize();
    let axis = if camera.depth(&(c + m3)) > 0.0 {
        m3
    } else {
        -m3
    };
    let (cu, cv) = camera.project(&(c + axis));
    let below = camera.ray(cu, cv + 1.0);
    let down = (below - axis * below.dot(&axis)).normalize();
    let fy = 1.0 / below.dot(&axis).clamp(-1.0, 1.0).acos().tan();
    (axis, down, fy)
}

/// A glTF perspective camera like the fit's (square pixels, centred principal point assumed).
fn camera_record(camera: &Camera) -> Value {
    let (_, _, fy) = optics(camera);
    let (w, h) = (f64::from(camera.width()), f64::from(camera.height()));
    let depth = camera.centre().norm() / 1000.0;
    json!({
        "type": "perspective",
        "name": "fit camera",
        "perspective": {
            "yfov": 2.0 * (0.5 * h / fy).atan(),
            "aspectRatio": w / h,
            "znear": (depth * 0.01).max(1e-3),
            "zfar": depth * 100.0 + 1.0,
        },
    })
}

/// The node placing [`camera_record`] where the fit's camera is: glTF cameras look along their
/// local -z with +y up.
fn camera_node(camera: &Camera) -> Value {
    let (axis, down, _) = optics(camera);
    let back = direction_to_gltf(&-axis);
    let up = direction_to_gltf(&-down);
    let right = up.cross(&back).normalize();
    let up = back.cross(&right);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, up, back]));
    let q = UnitQuaternion::from_rotation_matrix(&r);
    let t = to_gltf(&camera.centre());
    json!({
        "name": "fit camera",
        "camera": 0,
        "rotation": [q.i, q.j, q.k, q.w],
        "translation": [t.x, t.y, t.z],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_frame_change_is_a_rotation_and_the_camera_node_looks_where_the_camera_does() {
        let (a, b) = (Vector3::new(1.0, 2.0, 3.0), Vector3::new(-2.0, 0.5, 4.0));
        let (ga, gb) = (direction_to_gltf(&a), direction_to_gltf(&b));
        assert!((ga.cross(&gb) - direction_to_gltf(&a.cross(&b))).norm() < 1e-12);
        assert_eq!(to_gltf(&Vector3::new(0.0, 0.0, 1000.0)), Vector3::y());

        let cam = Camera::look_at(
            300.0,
            300.0,
            63.5,
            47.5,
            128,
            96,
            Vector3::new(100.0, -400.0, 150.0),
            Vector3::new(0.0, 0.0, 20.0),
            Vector3::z(),
        )
        .expect("camera");
        let node = camera_node(&cam);
        let r = &node["rotation"];
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            r[3].as_f64().unwrap_or(0.0),
            r[0].as_f64().unwrap_or(0.0),
            r[1].as_f64().unwrap_or(0.0),
            r[2].as_f64().unwrap_or(0.0),
        ));
        let forward = q * -Vector3::z();
        let want = direction_to_gltf(&(Vector3::new(0.0, 0.0, 20.0) - cam.centre()).normalize());
        assert!((forward - want).norm() < 1e-9, "{forward:?} {want:?}");
        let up = q * Vector3::y();
        assert!(up.y > 0.9, "glTF +y (object +z) is up in the image: {up:?}");
        let yfov = camera_record(&cam)["perspective"]["yfov"]
            .as_f64()
            .unwrap_or(0.0);
        assert!(
            (yfov - 2.0 * (48.0f64 / 300.0).atan()).abs() < 1e-3,
            "{yfov}"
        );
    }
}
