//! `btfrig fit --holdout K` on the fixture's session: the held-out frames are kept out of the
//! fit (its frame and observation counts drop by theirs), each is predicted under its lamp to
//! within the image noise, and its strip is exactly what `btfrig render --frame N --compare`
//! makes of the same fit; too many is refused naming the flag.

use crate::common::*;

fn read_json(p: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("read")).expect("json")
}

#[test]
fn held_out_frames_are_not_fitted_and_are_predicted_to_the_noise() {
    let f = fixture();
    let full = report(f);
    let out = f.scratch.join("holdout-fit");
    let o = btfrig(&[
        "fit",
        path(&f.session),
        "--out",
        path(&out),
        "--no-images",
        "--holdout",
        "4",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("held out 4 frames: rms "), "{stdout}");
    let r = read_json(&out.join("report.json"));
    let h = &r["holdout"];
    let frames = h["frames"].as_array().expect("holdout.frames");
    assert_eq!(frames.len(), 4, "{h}");
    // Not fitted: the fit has 4 frames fewer than the fixture's fit of the same session (which
    // skipped only the frame flagged occluded), and fewer observations.
    let n = |v: &serde_json::Value| v.as_u64().expect("count");
    assert_eq!(n(&r["frames"]) + 4, n(&full["frames"]), "{}", r["frames"]);
    let per_height: u64 = r["frames_per_height"]
        .as_array()
        .expect("frames_per_height")
        .iter()
        .map(n)
        .sum();
    assert_eq!(per_height, n(&r["frames"]));
    assert!(n(&r["counts"]["observations"]) < n(&full["counts"]["observations"]));
    // Spread: more than one height; never the frame flagged occluded.
    let mut heights: Vec<u64> = frames.iter().map(|x| n(&x["height"])).collect();
    heights.dedup();
    assert!(heights.len() >= 2, "{h}");
    assert!(frames.iter().all(|x| n(&x["index"]) != f.held_out as u64));

    let noise = full["truth"]["rms_at_truth"]
        .as_f64()
        .expect("rms_at_truth");
    let overall = h["rms"].as_f64().expect("holdout.rms");
    println!(
        "MEASUREMENT held-out rms {overall:.3} over {} observations (noise {noise:.3}): {h}",
        h["observations"]
    );
    assert!(
        overall > 0.8 * noise && overall < 1.2 * noise,
        "held-out rms {overall} vs noise {noise}"
    );
    let mut total = 0;
    for x in frames {
        let index = n(&x["index"]);
        let rms = x["rms"].as_f64().expect("frame rms");
        let count = n(&x["observations"]);
        total += count;
        assert!(count > 100, "{x}");
        assert!(
            rms > 0.7 * noise && rms < 1.3 * noise,
            "{x} vs noise {noise}"
        );
        let image = x["image"].as_str().expect("image");
        assert_eq!(image, format!("holdout/frame-{index:03}.png"));
        // The same comparison as `btfrig render FIT --frame N --compare`.
        let strip = f.scratch.join(format!("holdout-render-{index}.png"));
        let o = btfrig(&[
            "render",
            path(&out),
            "--frame",
            &index.to_string(),
            "--out",
            path(&f.scratch.join(format!("holdout-render-{index}-relit.png"))),
            "--compare",
            path(&strip),
        ]);
        let printed = String::from_utf8_lossy(&o.stdout);
        assert!(printed.contains(&format!("{rms:.3}")), "{printed} vs {x}");
        let ours = image::open(out.join(image)).expect("holdout png").to_rgb8();
        let theirs = image::open(&strip).expect("render strip").to_rgb8();
        assert_eq!(ours.dimensions(), theirs.dimensions());
        assert!(ours == theirs, "frame {index}: the strips differ");
    }
    assert_eq!(total, n(&h["observations"]));
}

#[test]
fn holding_out_more_than_half_the_frames_is_refused_naming_the_flag() {
    let f = fixture();
    let out = f.scratch.join("holdout-too-many");
    let err = btfrig_fails(&[
        "fit",
        path(&f.session),
        "--out",
        path(&out),
        "--holdout",
        "1000",
    ]);
    assert!(
        err.contains("--holdout 1000 frames") && err.contains("at most"),
        "{err}"
    );
    assert!(!out.join("report.json").exists(), "nothing fitted");
}
