//! `btfrig render`: under a frame's own lamp the fitted object reproduces the measured frame
//! down to the image noise, also for a frame the fit never saw; texture transfer tiles the
//! chosen patch onto other shapes; bad input is refused naming the field.

use crate::common::*;

/// The RMS printed by `render --frame`.
fn printed_rms(stdout: &[u8]) -> (f64, usize) {
    let text = String::from_utf8_lossy(stdout);
    let line = text
        .lines()
        .find(|l| l.contains("against the measured frame"))
        .unwrap_or_else(|| panic!("no comparison line in:\n{text}"));
    let words: Vec<&str> = line.split_whitespace().collect();
    let rms = words[3].parse().expect("rms");
    let count = words[words.len() - 2].parse().expect("count");
    (rms, count)
}

#[test]
fn a_frames_lamp_reproduces_the_measured_frame_to_the_noise_also_held_out() {
    let f = fixture();
    let report = report(f);
    let noise = report["truth"]["rms_at_truth"]
        .as_f64()
        .expect("rms_at_truth");
    let fit_rms = report["rms"].as_f64().expect("rms");
    let pixels = report["counts"]["pixels"].as_u64().expect("pixels") as usize;
    assert!(
        report["warnings"]
            .to_string()
            .contains("skipped (flagged occluded)"),
        "the held-out frame was not used: {}",
        report["warnings"]
    );
    for (frame, what) in [(f.held_out, "held out"), (f.fitted_frame, "fitted")] {
        let out = f.scratch.join(format!("frame_{frame}.png"));
        let strip = f.scratch.join(format!("frame_{frame}_compare.png"));
        let o = btfrig(&[
            "render",
            path(&f.fit),
            "--frame",
            &frame.to_string(),
            "--out",
            path(&out),
            "--compare",
            path(&strip),
        ]);
        let (rms, count) = printed_rms(&o.stdout);
        println!("MEASUREMENT {what} frame {frame}: rms {rms:.3} over {count} observations (noise {noise:.3}, fit {fit_rms:.3})");
        assert!(
            count > pixels / 4,
            "{what}: only {count} of {pixels} pixels compared"
        );
        assert!(
            rms > 0.8 * noise && rms < 1.15 * noise,
            "{what} frame {frame}: rms {rms} against noise {noise}"
        );

        // The PNG itself: where the rendering has a value, it is the frame to within the
        // noise and the rounding of both (the frames are linear 8-bit).
        let rendered = image::open(&out).expect("render png").to_rgb8();
        let m = manifest(f);
        let file = m["frames"]
            .as_array()
            .expect("frames")
            .iter()
            .find(|r| r["index"].as_u64() == Some(frame as u64))
            .and_then(|r| r["file"].as_str())
            .expect("frame file")
            .to_string();
        let measured = image::open(f.session.join(file)).expect("frame").to_rgb8();
        let (mut sum, mut n) = (0.0, 0usize);
        for (r, m) in rendered.pixels().zip(measured.pixels()) {
            if r.0 != [0, 0, 0] && m.0.iter().all(|&c| c < 255) {
                for c in 0..3 {
                    sum += (f64::from(r[c]) - f64::from(m[c])).powi(2);
                    n += 1;
                }
            }
        }
        let png_rms = (sum / n as f64).sqrt();
        assert!(png_rms < 1.2 * noise + 0.5, "{what}: PNG rms {png_rms}");
        let s = image::open(&strip).expect("strip").to_rgb8();
        assert!(
            s.width() > 2 * s.height(),
            "three panels side by side: {}x{}",
            s.width(),
            s.height()
        );
    }
}

#[test]
fn texture_transfer_tiles_the_patch_onto_other_shapes() {
    let f = fixture();
    let files = fit_files(f);
    // A patch well inside the object: the fitted pixels' bounding box shrunk to its middle.
    let (u0, u1) = files.pixels.iter().fold((u32::MAX, 0), |(a, b), p| {
        (a.min(p.pixel.0), b.max(p.pixel.0))
    });
    let (v0, v1) = files.pixels.iter().fold((u32::MAX, 0), |(a, b), p| {
        (a.min(p.pixel.1), b.max(p.pixel.1))
    });
    let (cu, cv) = ((u0 + u1) / 2, (v0 + v1) / 2);
    let (x0, y0, x1, y1) = (cu - 6, cv - 5, cu + 6, cv + 5);
    let region = format!("{x0},{y0},{x1},{y1}");
    // A distant lamp 60 degrees to the side of the camera: every point of the plane (which
    // faces the camera) sees it at the same angle, and no highlight (the fitted lobe is far
    // narrower than 30 degrees), so the plane shows the patch's diffuse colours times one
    // shading factor, tile after tile.
    let d = files.centre.normalize();
    let side = nalgebra::Vector3::z().cross(&d).normalize();
    let lamp = (d * 0.5 + side * 0.75f64.sqrt()) * 1e6;
    // Under inverse-square fall-off (the fit's) a lamp 1 km away needs the intensity that
    // gives it the irradiance of one at the reference distance.
    let intensity = (lamp.norm() / btfrig::geometry::FALLOFF_REFERENCE_MM).powi(2);
    let light = format!("{},{},{},{intensity}", lamp.x, lamp.y, lamp.z);
    let out = f.scratch.join("plane.png");
    let o = btfrig(&[
        "render",
        path(&f.fit),
        "--light",
        &light,
        "--shape",
        "plane",
        "--region",
        &region,
        "--out",
        path(&out),
    ]);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains(&format!("texture: pixels {region} tiled (0 texels")),
        "{text}"
    );
    let img = image::open(&out).expect("png").to_rgb8();
    let (tw, th) = (x1 - x0, y1 - y0);

    // Every lit pixel has the diffuse colour of its texel in the patch, the fitted pixel
    // ((u - x0) mod tw + x0, (v - y0) mod th + y0), times the shading factor.
    let weights: std::collections::HashMap<(u32, u32), Vec<f64>> = files
        .pixels
        .iter()
        .map(|p| (p.pixel, p.weights.clone()))
        .collect();
    let mut pairs = Vec::new();
    for (u, v, px) in img.enumerate_pixels() {
        if px.0 == [0, 0, 0] {
            continue;
        }
        let su = x0 + (u + tw - x0 % tw) % tw;
        let sv = y0 + (v + th - y0 % th) % th;
        let w = &weights[&(su, sv)];
        pairs.extend((0..3).map(|k| (f64::from(px[k]), w[k])));
    }
    let lit = pairs.len() / 3;
    let factor = pairs.iter().map(|(r, w)| r * w).sum::<f64>()
        / pairs.iter().map(|(_, w)| w * w).sum::<f64>();
    assert!(
        (factor - 0.5).abs() < 0.03,
        "shading factor {factor} (cos 60 deg)"
    );
    let worst = pairs
        .iter()
        .map(|(r, w)| (r - factor * w).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1.5,
        "a rendered channel is {worst} off its texel's colour"
    );
    assert!(
        lit > (4 * tw * th) as usize,
        "the plane shows several tiles: {lit} pixels"
    );

    // The same patch on a sphere and on bumps, and the default patch: images with the
    // patch's colours where the shape is lit, nothing elsewhere.
    for shape in ["sphere", "bumps"] {
        let out = f.scratch.join(format!("{shape}.png"));
        let o = btfrig(&[
            "render",
            path(&f.fit),
            "--light",
            &light,
            "--shape",
            shape,
            "--out",
            path(&out),
        ]);
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(
            text.contains("texture: pixels"),
            "{shape}: the default patch is tiled: {text}"
        );
        let img = image::open(&out).expect("png").to_rgb8();
        let lit = img.pixels().filter(|p| p.0 != [0, 0, 0]).count();
        assert!(lit > files.pixels.len() / 2, "{shape}: {lit} lit pixels");
    }
}

#[test]
fn several_lamps_add_up_and_intensity_scales() {
    let f = fixture();
    let c = fit_files(f).centre;
    let (a, b) = (
        c * 2.0 + nalgebra::Vector3::new(0.0, 0.0, 800.0),
        c * 2.0 - nalgebra::Vector3::new(0.0, 900.0, 0.0),
    );
    let la = format!("{},{},{}", a.x, a.y, a.z);
    let lb = format!("{},{},{},0.5", b.x, b.y, b.z);
    let render = |lights: &[&str], name: &str| {
        let out = f.scratch.join(name);
        let mut args = vec!["render", path(&f.fit)];
        for l in lights {
            args.extend(["--light", l]);
        }
        args.extend(["--out", path(&out)]);
        btfrig(&args);
        image::open(&out).expect("png").to_rgb8()
    };
    let (ia, ib, both) = (
        render(&[&la], "a.png"),
        render(&[&lb], "b.png"),
        render(&[&la, &lb], "ab.png"),
    );
    let mut checked = 0;
    for ((pa, pb), pab) in ia.pixels().zip(ib.pixels()).zip(both.pixels()) {
        for k in 0..3 {
            let sum = u32::from(pa[k]) + u32::from(pb[k]);
            if sum < 250 && pa[k] > 0 && pb[k] > 0 {
                assert!(
                    (i64::from(pab[k]) - i64::from(sum)).abs() <= 1,
                    "{pa:?} + {pb:?} != {pab:?}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 100, "{checked} channels lit by both lamps");
}

#[test]
fn bad_input_is_refused_naming_the_field() {
    let f = fixture();
    let fit = path(&f.fit);
    let out = f.scratch.join("never.png");
    let o = path(&out);
    // OUT stands for a PNG that must not appear.
    let cases = [
        ("--light 1,2 --out OUT", "X,Y,Z"),
        ("--light 1,2,3,-1 --out OUT", "intensity"),
        ("--out OUT", "--light"),
        ("--light 0,0,900 --region 10,10,10,20 --out OUT", "region"),
        ("--light 0,0,900 --region 0,0,900,20 --out OUT", "region"),
        ("--light 0,0,900 --compare OUT --out OUT", "compare"),
        ("--frame 99999 --out OUT", "frame 99999"),
    ];
    for (line, want) in cases {
        let mut args = vec!["render", fit];
        args.extend(line.split(' ').map(|a| if a == "OUT" { o } else { a }));
        let err = btfrig_fails(&args);
        assert!(err.contains(want), "btfrig {}: {err}", args.join(" "));
    }
    assert!(!out.exists(), "nothing is written for refused input");
    let err = btfrig_fails(&["render", path(&f.session), "--light", "0,0,900", "--out", o]);
    assert!(err.contains("report.json"), "{err}");
    let bad_shape = f.scratch.join("shape.npy");
    std::fs::write(
        &bad_shape,
        btfrig::session::npy::Array::filled(&[3, 4], 1.0).to_bytes(),
    )
    .expect("npy");
    let err = btfrig_fails(&[
        "render",
        fit,
        "--light",
        "0,0,900",
        "--shape",
        path(&bad_shape),
        "--out",
        o,
    ]);
    assert!(err.contains("shape.npy") && err.contains("[3, 4]"), "{err}");
}
