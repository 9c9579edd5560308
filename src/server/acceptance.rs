//! The calibration loop's verdict on a fit's refined calibration, from its report.json: put
//! in force only when
//! - (a) it predicts frames held out of the fit better than the lights as commanded
//!   (`holdout.rms_refined < holdout.rms_as_commanded`, the same observations; a fit with no
//!   held-out frames has no such evidence and is rejected), and
//! - (b) it stays within the plausibility bounds of the calibration in force
//!   ([`super::plausibility`]), including the standard error of the fitted lamps
//!   (`calibration_standard_error`).
//!
//! A training RMS above the reflectance-only one (a diverged fit) is rejected too. A lower
//! training RMS alone is no evidence: a fit whose model lacks the lamps' fall-off lowers it
//! by moving the lamps where they are not. Pure: no I/O.

use serde_json::{json, Value};

use super::plausibility::{check, Bounds};
use crate::config::CalibrationConfig;

/// What the loop decided and on which figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// Why the calibration is rejected (empty: accepted).
    pub reasons: Vec<String>,
    /// The figures judged (stored with the entry): held-out RMS both ways, their
    /// observations, the lamps' largest standard error.
    pub evidence: Value,
}

impl Verdict {
    /// Whether the calibration goes into force.
    pub fn accepted(&self) -> bool {
        self.reasons.is_empty()
    }
}

/// Judge the refined calibration `fitted` of `report` (report.json's content) against the
/// calibration the fit started from (`calibration_in_force`).
pub fn judge(report: &Value, fitted: &CalibrationConfig, bounds: &Bounds) -> Verdict {
    let mut reasons = Vec::new();
    let holdout = &report["holdout"];
    let (as_commanded, refined) = (
        holdout["rms_as_commanded"].as_f64(),
        holdout["rms_refined"].as_f64(),
    );
    let held = holdout["frames"].as_array().map_or(0, Vec::len);
    let paired = holdout["paired_observations"].as_u64().unwrap_or(0);
    match (as_commanded, refined) {
        _ if held == 0 => reasons.push(format!(
            "no frame was held out of the fit ({} fitted): nothing shows that the refined \
             lamps predict new frames better (hold frames out with --holdout-every K)",
            report["frames"].as_u64().unwrap_or(0)
        )),
        (Some(c), Some(r)) if r < c => {}
        (Some(c), Some(r)) => reasons.push(format!(
            "held-out RMS {r:.4} with the lamps as refined is not below {c:.4} with the lamps \
             as commanded ({held} frames, {paired} observations)"
        )),
        _ => reasons.push(format!(
            "the {held} held-out frames were not compared with the lamps both as commanded and \
             as refined (no observation both models predict)"
        )),
    }
    let rms = report["rms"].as_f64();
    if let Some(before) = report["rms_reflectance_only"].as_f64() {
        match rms {
            Some(r) if r <= before => {}
            _ => reasons.push(format!(
                "the fit's RMS {} is above {before:.4} with the lamps as commanded",
                rms.map_or("(none)".into(), |r| format!("{r:.4}"))
            )),
        }
    }
    let se = &report["calibration_standard_error"];
    let se_max = se["light_position_mm_max"].as_f64();
    match (se_max, se["undetermined"].as_str()) {
        (Some(s), _) if s <= bounds.max_light_se_mm => {}
        (Some(s), _) => reasons.push(format!(
            "standard error of the fitted lamps up to {s:.2} mm (at most {:.2} mm)",
            bounds.max_light_se_mm
        )),
        (None, Some(why)) => reasons.push(format!("the lamps' standard error: {why}")),
        (None, None) => reasons.push("the report gives no standard error of the lamps".into()),
    }
    match serde_json::from_value::<CalibrationConfig>(report["calibration_in_force"].clone()) {
        Ok(in_force) => {
            let per_height: Vec<usize> = report["frames_per_height"]
                .as_array()
                .map(|a| a.iter().map(|n| n.as_u64().unwrap_or(0) as usize).collect())
                .unwrap_or_default();
            reasons.extend(check(
                &fitted.calibration(),
                &in_force.calibration(),
                &per_height,
                bounds,
            ));
        }
        Err(e) => reasons.push(format!("report.json calibration_in_force: {e}")),
    }
    Verdict {
        reasons,
        evidence: json!({
            "heldout_rms_as_commanded": as_commanded,
            "heldout_rms_refined": refined,
            "heldout_frames": held,
            "heldout_observations": paired,
            "light_se_mm_max": se_max,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A report of a plausible fit with held-out evidence for it.
    fn good() -> Value {
        json!({
            "rms": 2.0, "rms_reflectance_only": 5.7,
            "calibration_in_force": CalibrationConfig::default(),
            "frames_per_height": [0, 30, 30, 30, 0, 0],
            "calibration_standard_error": {"light_position_mm_max": 0.05},
            "holdout": {"frames": [{}, {}, {}], "rms_as_commanded": 5.9, "rms_refined": 2.05,
                        "paired_observations": 9000},
        })
    }

    fn moved(t: f64) -> CalibrationConfig {
        CalibrationConfig {
            t: [t, 0.0, 0.0],
            ..CalibrationConfig::default()
        }
    }

    #[test]
    fn a_plausible_fit_that_predicts_held_out_frames_better_is_accepted() {
        let v = judge(&good(), &moved(20.0), &Bounds::default());
        assert!(v.accepted(), "{:?}", v.reasons);
        assert_eq!(v.evidence["heldout_rms_refined"], 2.05);
        assert_eq!(v.evidence["heldout_frames"], 3);
    }

    #[test]
    fn each_missing_piece_of_evidence_is_a_reason() {
        let b = Bounds::default();
        let with = |f: &dyn Fn(&mut Value)| {
            let mut r = good();
            f(&mut r);
            judge(&r, &moved(20.0), &b).reasons
        };
        let worse = with(&|r| r["holdout"]["rms_refined"] = json!(5.95));
        assert!(
            worse.len() == 1
                && worse[0].contains("held-out RMS 5.9500")
                && worse[0].contains("3 frames"),
            "{worse:?}"
        );
        let equal = with(&|r| r["holdout"]["rms_refined"] = json!(5.9));
        assert_eq!(equal.len(), 1, "not lower is not better: {equal:?}");
        let none = with(&|r| r["holdout"] = Value::Null);
        assert!(
            none.len() == 1 && none[0].contains("no frame was held out"),
            "{none:?}"
        );
        let uncompared = with(&|r| r["holdout"]["rms_refined"] = Value::Null);
        assert!(
            uncompared[0].contains("were not compared"),
            "{uncompared:?}"
        );
        let diverged = with(&|r| r["rms"] = json!(6.0));
        assert!(diverged[0].contains("above 5.7000"), "{diverged:?}");
        let loose =
            with(&|r| r["calibration_standard_error"]["light_position_mm_max"] = json!(7.5));
        assert!(
            loose[0].contains("up to 7.50 mm (at most 5.00 mm)"),
            "{loose:?}"
        );
        let singular = with(
            &|r| r["calibration_standard_error"] = json!({"light_position_mm_max": null, "undetermined": "the data do not determine the calibration"}),
        );
        assert!(singular[0].contains("do not determine"), "{singular:?}");
        let far = judge(&good(), &moved(117.0), &b).reasons;
        assert!(
            far.len() == 1 && far[0].contains("translates by 117.0 mm"),
            "{far:?}"
        );
    }
}
