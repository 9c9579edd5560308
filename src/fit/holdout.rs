//! Which frames `--holdout K` keeps out of the fit: `K` spread over the lamp heights and the
//! angles, deterministically. The usable frames are ordered by (height, commanded angle, plan
//! index) and the `K` taken at the centres of `K` equal slices of that order: the `i`-th is
//! at position `floor((i + 1/2) N / K)`. So every height gets a share in proportion to its
//! frames, and within a height the held-out angles are evenly spaced and away from the ends
//! of the sweep. The fit keeps at least half of the frames ([`max_holdout`]). "Every k-th
//! frame" ([`HoldOut::Every`]) is `K = floor(N / k)` chosen that way: in that order, one frame
//! at the centre of each of `K` equal runs of about `k` frames. Pure.

use super::FitError;

/// A frame as the choice sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Plan index.
    pub index: usize,
    /// Lamp height index.
    pub height: usize,
    /// Commanded rig angle (degrees; NaN when the session does not record it).
    pub angle_deg: f64,
}

/// How many frames to hold out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldOut {
    /// Exactly this many (`--holdout K`; 0: none).
    Frames(usize),
    /// One in every `k` of the usable frames (`--holdout-every k`; 0: none).
    Every(usize),
}

impl HoldOut {
    /// The number of frames held out of `usable`.
    pub fn count(self, usable: usize) -> usize {
        match self {
            HoldOut::Frames(k) => k,
            HoldOut::Every(0) => 0,
            HoldOut::Every(k) => usable / k,
        }
    }
}

/// The most frames that may be held out of `usable`: the fit keeps at least half.
pub fn max_holdout(usable: usize) -> usize {
    usable / 2
}

/// Positions (into `frames`) of the `k` frames held out, in increasing order; an error naming
/// `holdout` when `k` exceeds [`max_holdout`].
pub fn choose(frames: &[Candidate], k: usize) -> Result<Vec<usize>, FitError> {
    if k == 0 {
        return Ok(Vec::new());
    }
    let n = frames.len();
    if k > max_holdout(n) {
        return Err(FitError::Options {
            field: "holdout".into(),
            why: format!(
                "{k} frames: the session has {n} usable frames and the fit keeps at least half \
                 of them, so at most {} can be held out",
                max_holdout(n)
            ),
        });
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| {
        let (fa, fb) = (&frames[a], &frames[b]);
        fa.height
            .cmp(&fb.height)
            .then(fa.angle_deg.total_cmp(&fb.angle_deg))
            .then(fa.index.cmp(&fb.index))
    });
    let mut picked: Vec<usize> = (0..k).map(|i| order[(2 * i + 1) * n / (2 * k)]).collect();
    picked.sort_unstable();
    Ok(picked)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three heights of 34 angles each, listed in capture order (angle sweeps alternate).
    fn rig() -> Vec<Candidate> {
        let mut out = Vec::new();
        for h in 0..3 {
            for a in 0..34 {
                let a = if h % 2 == 0 { a } else { 33 - a };
                out.push(Candidate {
                    index: out.len(),
                    height: h,
                    angle_deg: -165.0 + 10.0 * f64::from(a),
                });
            }
        }
        out
    }

    #[test]
    fn held_out_frames_spread_over_heights_and_angles() {
        let frames = rig();
        let one = choose(&frames, 3).expect("3");
        // One per height, each in the middle of its sweep.
        let heights: Vec<usize> = one.iter().map(|&p| frames[p].height).collect();
        assert_eq!(heights, vec![0, 1, 2]);
        assert!(one.iter().all(|&p| frames[p].angle_deg.abs() <= 10.0));
        let six = choose(&frames, 6).expect("6");
        for h in 0..3 {
            let mut angles: Vec<f64> = six
                .iter()
                .filter(|&&p| frames[p].height == h)
                .map(|&p| frames[p].angle_deg)
                .collect();
            angles.sort_by(f64::total_cmp);
            assert_eq!(angles.len(), 2, "height {h}: {angles:?}");
            assert!(angles[0] < -50.0 && angles[1] > 50.0, "{angles:?}");
        }
        // Deterministic, and no frame twice.
        assert_eq!(choose(&frames, 6).expect("6"), six);
        let mut all = choose(&frames, 51).expect("51");
        all.dedup();
        assert_eq!(all.len(), 51);
    }

    #[test]
    fn every_kth_frame_is_one_per_run_of_k_in_height_and_angle_order() {
        let frames = rig();
        assert_eq!(HoldOut::Every(8).count(frames.len()), 12);
        assert_eq!(HoldOut::Every(8).count(7), 0);
        assert_eq!(HoldOut::Every(0).count(102), 0);
        assert_eq!(HoldOut::Frames(5).count(102), 5);
        let picked = choose(&frames, HoldOut::Every(8).count(frames.len())).expect("12");
        // Sorted by (height, angle) the rig's frames are heights 0..3 with rising angles:
        // position p of that order is frame (h, a) with p = 34 h + a.
        let order = |p: usize| {
            let f = &frames[p];
            34 * f.height + ((f.angle_deg + 165.0) / 10.0).round() as usize
        };
        let mut at: Vec<usize> = picked.iter().map(|&p| order(p)).collect();
        at.sort_unstable();
        for (i, &o) in at.iter().enumerate() {
            let run = (i * 102 / 12)..((i + 1) * 102 / 12);
            assert!(run.contains(&o), "{i}: {o} outside {run:?} ({at:?})");
        }
    }

    #[test]
    fn at_most_half_can_be_held_out() {
        let frames = rig();
        assert!(choose(&frames, 0).expect("none").is_empty());
        let e = choose(&frames, 52).unwrap_err().to_string();
        assert!(
            e.contains("holdout") && e.contains("102 usable") && e.contains("at most 51"),
            "{e}"
        );
    }
}
