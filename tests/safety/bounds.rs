//! Bounds on what a session may hold (defect 7 of issue 15): a session with more frames than
//! the fit can number is a validation error naming the field, not an assertion.

use btfrig::fit::run::{fit_session, FitOptions};
use serde_json::json;

use crate::*;

/// A 4x3 grey PNG.
fn tiny_png(value: u8) -> Vec<u8> {
    let img = image::GrayImage::from_pixel(4, 3, image::Luma([value]));
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .expect("png");
    bytes
}

#[test]
fn a_session_of_65536_frames_is_a_validation_error_naming_frames() {
    let root = temp_dir("bounds");
    let session = root.join("session");
    let frames = session.join("frames");
    std::fs::create_dir_all(&frames).expect("frames dir");
    std::fs::write(session.join("mask.png"), tiny_png(255)).expect("mask");
    let range = btfrig::session::npy::Array::filled(&[3, 4], 500.0);
    std::fs::write(session.join("range.npy"), range.to_bytes()).expect("range");
    // Real files for every frame (hard links: a link count per inode stays below ext4's limit).
    let n = 65_536usize;
    let sources: Vec<_> = (0..4u8)
        .map(|k| {
            let p = root.join(format!("src{k}.png"));
            std::fs::write(&p, tiny_png(60 + 40 * k)).expect("png");
            p
        })
        .collect();
    let mut plan = Vec::with_capacity(n);
    let mut records = Vec::with_capacity(n);
    for i in 0..n {
        let file = format!("frames/{i:05}.png");
        let target = session.join(&file);
        if std::fs::hard_link(&sources[i % 4], &target).is_err() {
            std::fs::copy(&sources[i % 4], &target).expect("copy");
        }
        let angle = (i % 360) as f64 - 180.0;
        let light = [
            500.0 * angle.to_radians().cos(),
            500.0 * angle.to_radians().sin(),
            100.0,
        ];
        plan.push(json!({"index": i, "height": 2, "angle_deg": angle,
                         "light_rig": light, "light_object": light}));
        records.push(
            json!({"index": i, "file": file, "height": 2, "angle_deg": angle,
                            "light_object": light}),
        );
    }
    let manifest = json!({
        "format_version": 1,
        "camera": {"width": 4, "height": 3, "bit_depth": 8,
                   "projection": [[100, 0, 2, 0], [0, 100, 1.5, 0], [0, 0, 1, 500]]},
        "mask": "mask.png",
        "range": "range.npy",
        "plan": plan,
        "frames": records,
    });
    std::fs::write(
        session.join("session.json"),
        serde_json::to_vec(&manifest).expect("json"),
    )
    .expect("manifest");
    let result = std::panic::catch_unwind(|| {
        fit_session(
            &session,
            &root.join("fit"),
            &FitOptions::default(),
            &|_| {},
            &btfrig::fit::Cancel::new(),
        )
    });
    let err = match result {
        Ok(Ok(_)) => panic!("a 65,536-frame session was fitted"),
        Ok(Err(e)) => e.to_string(),
        Err(_) => panic!("the fit panicked instead of refusing the session"),
    };
    assert!(err.contains("frames") && err.contains("65535"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}
