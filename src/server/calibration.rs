//! The calibration loop: the rig calibration in force is the latest entry of the state
//! directory's calibration history (the `calibrations` table of `queue.sqlite3`, see
//! [`super::store`]), else the config's `[calibration]`. A `full` fit appends its fitted
//! `{q, t, eta}` with the session, date and RMS; `revert` appends the value in force before the
//! latest entry (history is append-only, so a revert is itself recorded and can be reverted).
//! The server (`btfrig serve`) and the CLI (`btfrig calibration`, `btfrig fit --state-dir`,
//! `btfrig capture --state-dir`) go through these functions, so they tell one story.
//!
//! Architecture Invariant: no HTTP; SQL only through [`Store`].

use std::path::Path;

use serde::Serialize;

use super::model::now_rfc3339;
use super::store::{CalibrationEntry, Store, StoreError};
use crate::config::{CalibrationConfig, Config};

/// Why the calibration history could not be read or changed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationLoopError {
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// A stored calibration does not parse or is invalid.
    #[error("calibration history entry {seq}: {why}")]
    Entry {
        /// Its sequence number.
        seq: i64,
        /// What is wrong.
        why: String,
    },
    /// `revert` with an empty history.
    #[error("calibration history is empty: nothing to revert")]
    Empty,
    /// A fit whose RMS ended above the RMS with the lights as commanded (a failed or diverged
    /// fit): its calibration would make the next session worse.
    #[error(
        "the fit's RMS {rms} is above {as_commanded} (the lights as commanded): its \
         calibration is not kept"
    )]
    NotImproved {
        /// The joint fit's RMS.
        rms: f64,
        /// The reflectance-only RMS with the calibration in force.
        as_commanded: f64,
    },
    /// The refined calibration moves the rig further than a drift would, or the data cannot
    /// support it (see [`super::plausibility`]).
    #[error("the fit's calibration is implausible, not kept: {}", reasons.join("; "))]
    Implausible {
        /// Each bound it breaks.
        reasons: Vec<String>,
    },
    /// The state directory could not be created.
    #[error("{path}: {source}")]
    Io {
        /// The directory.
        path: std::path::PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// One history row as `btfrig calibration history` shows it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HistoryRow {
    /// Order of production.
    pub seq: i64,
    /// The session (scan id or session directory) whose fit produced it.
    pub session: String,
    /// When it was stored (RFC 3339).
    pub created: String,
    /// The fit's final RMS (8-bit).
    pub rms: Option<f64>,
    /// A note (reverts).
    pub note: Option<String>,
    /// The value stored.
    pub calibration: CalibrationConfig,
    /// The value in force before it (the previous entry, or the config's for the first).
    pub previous: CalibrationConfig,
}

/// Open the store of `state_dir` (creating the directory and database if needed).
pub fn open_store(state_dir: &Path) -> Result<Store, CalibrationLoopError> {
    std::fs::create_dir_all(state_dir).map_err(|source| CalibrationLoopError::Io {
        path: state_dir.to_path_buf(),
        source,
    })?;
    Ok(Store::open(&state_dir.join("queue.sqlite3"))?)
}

fn parse(entry: &CalibrationEntry) -> Result<CalibrationConfig, CalibrationLoopError> {
    let cal: CalibrationConfig =
        serde_json::from_value(entry.calibration.clone()).map_err(|e| {
            CalibrationLoopError::Entry {
                seq: entry.seq,
                why: e.to_string(),
            }
        })?;
    cal.calibration()
        .validate()
        .map_err(|why| CalibrationLoopError::Entry {
            seq: entry.seq,
            why,
        })?;
    Ok(cal)
}

/// The history, oldest first, each row with the value it replaced.
pub fn history(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<Vec<HistoryRow>, CalibrationLoopError> {
    let mut previous = config.clone();
    let mut out = Vec::new();
    for e in store.calibrations()? {
        let calibration = parse(&e)?;
        out.push(HistoryRow {
            seq: e.seq,
            session: e.scan_id,
            created: e.created,
            rms: e.rms,
            note: e.note,
            calibration: calibration.clone(),
            previous: std::mem::replace(&mut previous, calibration),
        });
    }
    Ok(out)
}

/// The calibration in force and the history row it comes from (`None`: the config's).
pub fn in_force(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<(CalibrationConfig, Option<HistoryRow>), CalibrationLoopError> {
    Ok(match history(store, config)?.pop() {
        Some(row) => (row.calibration.clone(), Some(row)),
        None => (config.clone(), None),
    })
}

/// Make the calibration in force (from the history) `config`'s `[calibration]`, the one the
/// next capture commands its lights with. A synthetic camera's rig keeps its own calibration
/// (`camera.synthetic.rig_calibration`, set to the config's original when absent), so the
/// simulated rig does not move with the estimate. Returns the history row used.
pub fn apply_in_force(
    config: &mut Config,
    store: &Store,
) -> Result<Option<HistoryRow>, CalibrationLoopError> {
    let (cal, row) = in_force(store, &config.calibration)?;
    let spec = &mut config.camera.synthetic;
    if spec.rig_calibration.is_none() {
        spec.rig_calibration = Some(config.calibration.clone());
    }
    config.calibration = cal;
    Ok(row)
}

/// Append the calibration of a fit's `report` (report.json's content) if the fit estimated the
/// rig calibration (`estimate` lists `light_position`); a reflectance fit's calibration is the
/// one in force and is not recorded. Returns the new entry's `seq`. A fit whose RMS is above
/// its own reflectance-only RMS (`rms_reflectance_only`, the lights as commanded) is
/// refused with [`CalibrationLoopError::NotImproved`], since scans over HTTP record every
/// `auto` fit.
pub fn record_fit(
    store: &Store,
    session: &str,
    report: &serde_json::Value,
) -> Result<Option<i64>, CalibrationLoopError> {
    let estimated = report["estimate"]
        .as_array()
        .is_some_and(|a| a.iter().any(|g| g == "light_position"));
    let Some(cal) = report.get("calibration").filter(|_| estimated) else {
        return Ok(None);
    };
    let parsed: CalibrationConfig =
        serde_json::from_value(cal.clone()).map_err(|e| CalibrationLoopError::Entry {
            seq: 0,
            why: format!("report.json calibration: {e}"),
        })?;
    parsed
        .calibration()
        .validate()
        .map_err(|why| CalibrationLoopError::Entry { seq: 0, why })?;
    if let Some(in_force) = report.get("calibration_in_force") {
        let in_force: CalibrationConfig =
            serde_json::from_value(in_force.clone()).map_err(|e| CalibrationLoopError::Entry {
                seq: 0,
                why: format!("report.json calibration_in_force: {e}"),
            })?;
        // Reports from before `frames_per_height` count as spread over heights.
        let per_height: Vec<usize> = match report["frames_per_height"].as_array() {
            Some(a) => a.iter().map(|n| n.as_u64().unwrap_or(0) as usize).collect(),
            None => vec![usize::MAX / 8; 2],
        };
        let reasons = super::plausibility::check(
            &parsed.calibration(),
            &in_force.calibration(),
            &per_height,
            &super::plausibility::Bounds::default(),
        );
        if !reasons.is_empty() {
            return Err(CalibrationLoopError::Implausible { reasons });
        }
    }
    let rms = report["rms"].as_f64();
    if let Some(as_commanded) = report["rms_reflectance_only"].as_f64() {
        let r = rms.unwrap_or(f64::NAN);
        // A fit without a finite RMS is refused too.
        if r.is_nan() || r > as_commanded {
            return Err(CalibrationLoopError::NotImproved {
                rms: r,
                as_commanded,
            });
        }
    }
    Ok(Some(store.add_calibration_entry(
        session,
        &now_rfc3339(),
        cal,
        rms,
        None,
    )?))
}

/// Put back the value in force before the latest entry (appended as a new entry).
pub fn revert(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<HistoryRow, CalibrationLoopError> {
    let last = history(store, config)?
        .pop()
        .ok_or(CalibrationLoopError::Empty)?;
    let value = serde_json::to_value(&last.previous).map_err(StoreError::from)?;
    let note = format!("revert of #{}", last.seq);
    store.add_calibration_entry(&last.session, &now_rfc3339(), &value, None, Some(&note))?;
    history(store, config)?
        .pop()
        .ok_or(CalibrationLoopError::Empty)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn cal(tx: f64) -> CalibrationConfig {
        CalibrationConfig {
            t: [tx, 0.0, 0.0],
            ..CalibrationConfig::default()
        }
    }

    fn report(estimate: &[&str], c: &CalibrationConfig, rms: f64) -> serde_json::Value {
        json!({"estimate": estimate, "calibration": c, "rms": rms})
    }

    #[test]
    fn full_fits_are_recorded_and_revert_restores_the_previous_value() {
        let dir = std::env::temp_dir().join(format!("btfrig-calloop-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config = cal(0.0);
        {
            let store = open_store(&dir).expect("store");
            assert_eq!(
                in_force(&store, &config).expect("in force"),
                (config.clone(), None)
            );
            // A reflectance fit does not change the calibration.
            let r = report(&["reflection", "weights"], &cal(9.0), 5.0);
            assert_eq!(record_fit(&store, "s0", &r).expect("record"), None);
            let full = ["reflection", "weights", "light_position", "light_intensity"];
            let a = record_fit(&store, "s1", &report(&full, &cal(1.0), 2.5)).expect("a");
            let b = record_fit(&store, "s2", &report(&full, &cal(2.0), 2.1)).expect("b");
            assert!(a.is_some() && b > a);
            let e = record_fit(
                &store,
                "s3",
                &json!({"estimate": full, "calibration": {"q": 1}}),
            )
            .expect_err("bad calibration");
            assert!(e.to_string().contains("report.json calibration"), "{e}");
            // A fit that ended above the RMS with the lights as commanded is not kept.
            let mut worse = report(&full, &cal(7.0), 3.0);
            worse["rms_reflectance_only"] = json!(2.9);
            let e = record_fit(&store, "s4", &worse).expect_err("not improved");
            assert!(matches!(e, CalibrationLoopError::NotImproved { .. }), "{e}");
            assert!(e.to_string().contains("not kept"), "{e}");
            // A fit from two frames at one height, 117 mm off, is not kept either.
            let mut few = report(&full, &cal(117.0), 1.0);
            few["calibration_in_force"] = json!(cal(0.0));
            few["frames_per_height"] = json!([0, 2, 0, 0, 0, 0]);
            let e = record_fit(&store, "s5", &few).expect_err("implausible");
            let text = e.to_string();
            assert!(matches!(e, CalibrationLoopError::Implausible { .. }), "{e}");
            for part in [
                "1 lamp height",
                "2 frames",
                "translates by 117.0 mm",
                "not kept",
            ] {
                assert!(text.contains(part), "{text}");
            }
        }
        // Reopened: the history persists, with the previous values and RMS.
        let store = open_store(&dir).expect("reopen");
        let h = history(&store, &config).expect("history");
        assert_eq!(h.len(), 2);
        assert_eq!((h[0].session.as_str(), h[0].rms), ("s1", Some(2.5)));
        assert_eq!(h[0].previous, config);
        assert_eq!(h[1].previous, cal(1.0));
        assert_eq!(in_force(&store, &config).expect("in force").0, cal(2.0));
        // Revert twice: back to s1's value, then (reverting the revert) to s2's.
        let r = revert(&store, &config).expect("revert");
        assert_eq!(r.calibration, cal(1.0));
        assert_eq!(
            r.note.as_deref(),
            Some(format!("revert of #{}", h[1].seq).as_str())
        );
        assert_eq!(in_force(&store, &config).expect("in force").0, cal(1.0));
        assert_eq!(
            revert(&store, &config).expect("revert").calibration,
            cal(2.0)
        );
        let empty = open_store(&dir.join("empty")).expect("empty store");
        assert!(matches!(
            revert(&empty, &config),
            Err(CalibrationLoopError::Empty)
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
