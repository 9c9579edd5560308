//! `btfrig export`: the glTF opens with the `gltf` crate (which validates the document) and
//! its mesh, bounds, textures and normal map agree with the fit's files and the scene's true
//! normals; the PLY and the PNG maps likewise.

use std::collections::HashMap;

use nalgebra::{Vector3, Vector4};

use crate::common::*;

/// glTF's frame from the object frame: (x, z, -y) / 1000.
fn to_gltf(p: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(p.x, p.z, -p.y) / 1000.0
}

fn texel(img: &image::RgbaImage, uv: [f32; 2]) -> [f64; 4] {
    let u = (f64::from(uv[0]) * f64::from(img.width())).floor() as u32;
    let v = (f64::from(uv[1]) * f64::from(img.height())).floor() as u32;
    img.get_pixel(u, v).0.map(|c| f64::from(c) / 255.0)
}

#[test]
fn gltf_opens_with_the_gltf_crate_and_matches_the_fit() {
    let f = fixture();
    let files = fit_files(f);
    let report = report(f);
    let dir = export(f, "gltf", "gltf");
    let bytes = std::fs::read(dir.join("model.gltf")).expect("model.gltf");
    let doc = gltf::Gltf::from_slice(&bytes).unwrap_or_else(|e| panic!("invalid glTF: {e}"));
    let bin = std::fs::read(dir.join("model.bin")).expect("model.bin");
    let buffer = doc.buffers().next().expect("a buffer");
    assert_eq!(buffer.length(), bin.len());
    assert!(matches!(
        buffer.source(),
        gltf::buffer::Source::Uri("model.bin")
    ));

    // One mesh, one primitive, every attribute the PBR material needs.
    let mesh = doc.meshes().next().expect("a mesh");
    assert_eq!(doc.meshes().count(), 1);
    let prim = mesh.primitives().next().expect("a primitive");
    assert_eq!(prim.mode(), gltf::mesh::Mode::Triangles);
    let reader = prim.reader(|_| Some(&bin[..]));
    let positions: Vec<[f32; 3]> = reader.read_positions().expect("POSITION").collect();
    let normals: Vec<[f32; 3]> = reader.read_normals().expect("NORMAL").collect();
    let tangents: Vec<[f32; 4]> = reader.read_tangents().expect("TANGENT").collect();
    let uvs: Vec<[f32; 2]> = reader
        .read_tex_coords(0)
        .expect("TEXCOORD_0")
        .into_f32()
        .collect();
    let indices: Vec<u32> = reader.read_indices().expect("indices").into_u32().collect();

    // A vertex per fitted pixel, at its eq 12 point: the bounds are the fit's.
    assert_eq!(positions.len(), files.pixels.len());
    let want: Vec<Vector3<f64>> = files.pixels.iter().map(|p| to_gltf(&p.point)).collect();
    let lo = want
        .iter()
        .fold(Vector3::repeat(f64::INFINITY), |a, p| a.inf(p));
    let hi = want
        .iter()
        .fold(Vector3::repeat(f64::NEG_INFINITY), |a, p| a.sup(p));
    let bb = prim.bounding_box();
    for k in 0..3 {
        assert!(
            (f64::from(bb.min[k]) - lo[k]).abs() < 1e-6,
            "min[{k}] {} vs {}",
            bb.min[k],
            lo[k]
        );
        assert!(
            (f64::from(bb.max[k]) - hi[k]).abs() < 1e-6,
            "max[{k}] {} vs {}",
            bb.max[k],
            hi[k]
        );
    }
    let w = files.width as f64;
    let h = files.height as f64;
    let by_pixel: HashMap<(u32, u32), usize> = files
        .pixels
        .iter()
        .enumerate()
        .map(|(k, p)| (p.pixel, k))
        .collect();
    let vertex_pixel: Vec<(u32, u32)> = uvs
        .iter()
        .map(|uv| ((f64::from(uv[0]) * w) as u32, (f64::from(uv[1]) * h) as u32))
        .collect();
    for (k, pos) in positions.iter().enumerate() {
        let p = &files.pixels[by_pixel[&vertex_pixel[k]]];
        let g = Vector3::from_fn(|c, _| f64::from(pos[c]));
        assert!(
            (g - to_gltf(&p.point)).norm() < 1e-6,
            "vertex {k} of pixel {:?}",
            p.pixel
        );
    }

    // Triangles: valid indices, facing the camera (the camera node sits at the fit's camera).
    assert!(indices.len() % 3 == 0 && indices.len() >= 3 * files.pixels.len());
    assert!(indices.iter().all(|&i| (i as usize) < positions.len()));
    let cam_node = doc
        .nodes()
        .find(|n| n.camera().is_some())
        .expect("a camera node");
    let (t, _, _) = cam_node.transform().decomposed();
    let eye = Vector3::from_fn(|c, _| f64::from(t[c]));
    assert!((eye - to_gltf(&files.centre)).norm() < 1e-6);
    let v = |i: u32| Vector3::from_fn(|c, _| f64::from(positions[i as usize][c]));
    for tri in indices.chunks(3) {
        let (a, b, c) = (v(tri[0]), v(tri[1]), v(tri[2]));
        assert!(
            (b - a).cross(&(c - a)).dot(&(eye - a)) > 0.0,
            "a back face: {tri:?}"
        );
    }

    // The material and its textures.
    let material = prim.material();
    let pbr = material.pbr_metallic_roughness();
    let image_of = |t: gltf::texture::Texture<'_>| -> image::RgbaImage {
        let gltf::image::Source::Uri { uri, .. } = t.source().source() else {
            panic!("textures are files beside the document");
        };
        let img = image::open(dir.join(uri))
            .unwrap_or_else(|e| panic!("{uri}: {e}"))
            .to_rgba8();
        assert_eq!(
            (img.width() as usize, img.height() as usize),
            (files.width, files.height),
            "{uri}"
        );
        img
    };
    let base = image_of(
        pbr.base_color_texture()
            .expect("base colour texture")
            .texture(),
    );
    let mr = image_of(
        pbr.metallic_roughness_texture()
            .expect("metallic-roughness texture")
            .texture(),
    );
    let normal_tex = material.normal_texture().expect("normal texture");
    let normal_map = image_of(normal_tex.texture());
    assert_eq!(pbr.metallic_factor(), 1.0);
    assert!(doc.extensions_used().any(|e| e == "KHR_materials_specular"));

    // Base colour = sRGB(diffuse weights / 255); roughness = (-1/rho)^(1/4) wherever the
    // specular weight is positive; metallic 0.
    let rho = report["bases"][3]["rho"].as_f64().expect("rho");
    let roughness = (-1.0 / rho).powf(0.25);
    let mut angles = Vec::new();
    let mut checked_roughness = 0;
    for (k, uv) in uvs.iter().enumerate() {
        let p = &files.pixels[by_pixel[&vertex_pixel[k]]];
        let b = texel(&base, *uv);
        for (got, w) in b.iter().zip(&p.weights[..3]) {
            let want = srgb(w / 255.0);
            assert!(
                (got - want).abs() <= 0.5 / 255.0 + 1e-9,
                "base colour at {:?}: {got} vs {want}",
                p.pixel
            );
        }
        let m = texel(&mr, *uv);
        assert_eq!(m[2], 0.0, "metallic");
        if p.weights[3] > 0.5 {
            assert!(
                (m[1] - roughness).abs() <= 0.5 / 255.0 + 1e-9,
                "roughness {} vs {roughness}",
                m[1]
            );
            checked_roughness += 1;
        }
        // The normal map in the vertex's glTF tangent frame gives the fitted normal, which is
        // the true one to within the fit's error.
        let n = Vector3::from_fn(|c, _| f64::from(normals[k][c]));
        let t4 = Vector4::from_fn(|c, _| f64::from(tangents[k][c]));
        let t = t4.xyz();
        assert!(
            (n.norm() - 1.0).abs() < 1e-5
                && (t.norm() - 1.0).abs() < 1e-5
                && n.dot(&t).abs() < 1e-5
        );
        assert!(t4.w == 1.0 || t4.w == -1.0);
        let bitangent = n.cross(&t) * t4.w;
        let x = texel(&normal_map, *uv);
        let d = Vector3::new(2.0 * x[0] - 1.0, 2.0 * x[1] - 1.0, 2.0 * x[2] - 1.0);
        let shaded = t * d.x + bitangent * d.y + n * d.z;
        angles.push(angle_deg(&shaded, &to_gltf(&p.truth)));
    }
    assert!(
        checked_roughness > files.pixels.len() / 2,
        "{checked_roughness}"
    );
    let (med, p90) = (median(angles.clone()), {
        angles.sort_by(f64::total_cmp);
        angles[angles.len() * 9 / 10]
    });
    println!("MEASUREMENT normal map vs true normals: median {med:.2} deg, p90 {p90:.2} deg");
    assert!(
        med < 1.0 && p90 < 2.5,
        "normal map vs truth: median {med} p90 {p90} deg"
    );
}

#[test]
fn ply_has_every_fitted_point_with_its_normal_and_colour() {
    let f = fixture();
    let files = fit_files(f);
    let dir = export(f, "ply", "ply");
    let bytes = std::fs::read(dir.join("model.ply")).expect("model.ply");
    let end = b"end_header\n";
    let at = bytes
        .windows(end.len())
        .position(|w| w == end)
        .expect("end_header")
        + end.len();
    let header = String::from_utf8_lossy(&bytes[..at]);
    assert!(
        header.starts_with("ply\nformat binary_little_endian 1.0\n"),
        "{header}"
    );
    let count: usize = header
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .expect("element vertex")
        .parse()
        .expect("count");
    let props: Vec<&str> = header
        .lines()
        .filter_map(|l| l.strip_prefix("property "))
        .collect();
    assert_eq!(
        props,
        [
            "float x",
            "float y",
            "float z",
            "float nx",
            "float ny",
            "float nz",
            "uchar red",
            "uchar green",
            "uchar blue"
        ]
    );
    assert_eq!(count, files.pixels.len());
    let body = &bytes[at..];
    assert_eq!(body.len(), count * (6 * 4 + 3));
    let mut angles = Vec::new();
    for (k, rec) in body.chunks(27).enumerate() {
        let fl = |i: usize| {
            f64::from(f32::from_le_bytes(
                rec[4 * i..4 * i + 4].try_into().expect("4 bytes"),
            ))
        };
        let x = Vector3::new(fl(0), fl(1), fl(2));
        let n = Vector3::new(fl(3), fl(4), fl(5));
        // Row-major order of the fitted pixels.
        let p = &files.pixels[k];
        assert!(
            (x - p.point).norm() < 1e-3,
            "point {k}: {x:?} vs {:?}",
            p.point
        );
        assert!((n.norm() - 1.0).abs() < 1e-5);
        angles.push(angle_deg(&n, &p.truth));
        for c in 0..3 {
            let want = (srgb(p.weights[c] / 255.0) * 255.0).round();
            assert_eq!(f64::from(rec[24 + c]), want, "colour of point {k}");
        }
    }
    let med = median(angles);
    assert!(med < 1.0, "PLY normals vs truth: median {med} deg");
}

#[test]
fn png_maps_line_up_with_the_fit_image() {
    let f = fixture();
    let files = fit_files(f);
    let dir = export(f, "png-maps", "maps");
    let about: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("maps.json")).expect("maps.json"))
            .expect("json");
    let scale = about["specular_scale"].as_f64().expect("specular_scale");
    assert!(scale > 0.0 && scale <= 1.0);
    let open = |name: &str| {
        image::open(dir.join(name))
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .to_rgba8()
    };
    let (albedo, specular, roughness, normals) = (
        open("albedo.png"),
        open("specular.png"),
        open("roughness.png"),
        open("normals.png"),
    );
    let fitted: std::collections::HashSet<(u32, u32)> =
        files.pixels.iter().map(|p| p.pixel).collect();
    for img in [&albedo, &specular, &roughness, &normals] {
        assert_eq!(
            (img.width() as usize, img.height() as usize),
            (files.width, files.height)
        );
        for (u, v, px) in img.enumerate_pixels() {
            assert_eq!(
                px[3] == 255,
                fitted.contains(&(u, v)),
                "alpha marks the fitted pixels"
            );
        }
    }
    let mut angles = Vec::new();
    let mut brightest: f64 = 0.0;
    for p in &files.pixels {
        let (u, v) = p.pixel;
        let n = normals
            .get_pixel(u, v)
            .0
            .map(|c| 2.0 * f64::from(c) / 255.0 - 1.0);
        angles.push(angle_deg(&Vector3::new(n[0], n[1], n[2]), &p.truth));
        brightest = brightest.max(
            specular.get_pixel(u, v).0[..3]
                .iter()
                .copied()
                .max()
                .map_or(0.0, f64::from),
        );
    }
    assert_eq!(
        brightest, 255.0,
        "the specular map uses its range (F0 / specular_scale)"
    );
    let med = median(angles);
    assert!(med < 1.0, "normal map vs truth: median {med} deg");
}
