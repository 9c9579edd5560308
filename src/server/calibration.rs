//! The calibration loop: the rig calibration in force is the latest accepted entry of the
//! state directory's calibration history (the `calibrations` table of `queue.sqlite3`, see
//! [`super::store`]), else the config's `[calibration]`. A fit that estimated the lamps
//! appends its fitted `{q, t, eta}` with the session, date and RMS, accepted or rejected by
//! [`super::acceptance::judge`] (held-out frames and plausibility bounds); a rejected entry is
//! kept with its reasons and is never in force. `revert` undoes the latest accepted entry not
//! yet reverted, appending the value in force before it (history is append-only, so a revert
//! is itself recorded). Reverts step back one entry each, like an undo: a second revert goes
//! one further back, it does not re-apply what the first one removed.
//! The server (`btfrig serve`) and the CLI (`btfrig calibration`, `btfrig fit --state-dir`,
//! `btfrig capture --state-dir`) go through these functions, so they tell one story.
//!
//! Architecture Invariant: no HTTP; SQL only through [`Store`].

use std::path::Path;

use serde::Serialize;

use super::model::now_rfc3339;
use super::plausibility::Bounds;
use super::store::{CalibrationEntry, CalibrationStatus, NewCalibration, Store, StoreError};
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
    /// `revert` with no accepted entry in the history.
    #[error("no calibration in the history was put in force: nothing to revert")]
    Empty,
    /// `revert` when every entry has been reverted already.
    #[error(
        "every calibration in the history has been reverted: the config's [calibration] is in \
         force, nothing left to revert"
    )]
    NothingToRevert,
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
    /// `accepted` (put in force) or `rejected` by the loop.
    pub status: CalibrationStatus,
    /// Why it was rejected.
    pub reasons: Vec<String>,
    /// The figures it was judged on (see [`CalibrationEntry::evidence`]).
    pub evidence: Option<serde_json::Value>,
    /// The value stored.
    pub calibration: CalibrationConfig,
    /// The value in force before it (the previous accepted entry, or the config's); for a
    /// rejected entry the value it would have replaced.
    pub previous: CalibrationConfig,
}

impl HistoryRow {
    /// Whether the loop rejected it.
    pub fn rejected(&self) -> bool {
        self.status == CalibrationStatus::Rejected
    }
}

/// What [`record_fit`] stored.
#[derive(Debug, Clone, PartialEq)]
pub struct Recorded {
    /// The new entry's `seq`.
    pub seq: i64,
    /// Why it is not in force (empty: it is).
    pub reasons: Vec<String>,
}

impl Recorded {
    /// Whether it went into force.
    pub fn accepted(&self) -> bool {
        self.reasons.is_empty()
    }
}

/// Open the store of `state_dir` (creating the directory and database if needed).
pub fn open_store(state_dir: &Path) -> Result<Store, CalibrationLoopError> {
    std::fs::create_dir_all(state_dir).map_err(|source| CalibrationLoopError::Io {
        path: state_dir.to_path_buf(),
        source,
    })?;
    Ok(Store::open(&state_dir.join("queue.sqlite3"))?)
}

/// The store of `state_dir` if it has one (`queue.sqlite3`); creates nothing otherwise, so
/// that looking at the calibration does not leave a state directory behind.
pub fn open_existing_store(state_dir: &Path) -> Result<Option<Store>, CalibrationLoopError> {
    let path = state_dir.join("queue.sqlite3");
    if !path.is_file() {
        return Ok(None);
    }
    Ok(Some(Store::open(&path)?))
}

/// The note a revert entry carries, naming the entry it undid.
fn revert_note(seq: i64) -> String {
    format!("revert of #{seq}")
}

/// The entry a revert undid, from its note.
fn reverted_seq(row: &HistoryRow) -> Option<i64> {
    row.note
        .as_deref()?
        .strip_prefix("revert of #")?
        .parse()
        .ok()
}

/// The entries still in effect, oldest first: every accepted entry, less those a later revert
/// undid (and the reverts themselves). A revert whose entry is not in effect (written by an
/// older btfrig, whose second revert re-applied a value) counts as an entry of its own.
fn in_effect(rows: &[HistoryRow]) -> Vec<&HistoryRow> {
    let mut stack: Vec<&HistoryRow> = Vec::new();
    for row in rows.iter().filter(|r| !r.rejected()) {
        match reverted_seq(row).and_then(|n| stack.iter().position(|r| r.seq == n)) {
            Some(at) => {
                stack.remove(at);
            }
            None => stack.push(row),
        }
    }
    stack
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

/// The history, oldest first, each row with the value it replaced (a rejected row: the value
/// it would have replaced; it replaces nothing).
pub fn history(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<Vec<HistoryRow>, CalibrationLoopError> {
    let mut previous = config.clone();
    let mut out = Vec::new();
    for e in store.calibrations()? {
        let calibration = parse(&e)?;
        let before = if e.status == CalibrationStatus::Rejected {
            previous.clone()
        } else {
            std::mem::replace(&mut previous, calibration.clone())
        };
        out.push(HistoryRow {
            seq: e.seq,
            session: e.scan_id,
            created: e.created,
            rms: e.rms,
            note: e.note,
            status: e.status,
            reasons: e.reasons,
            evidence: e.evidence,
            calibration,
            previous: before,
        });
    }
    Ok(out)
}

/// The calibration in force and the history row it comes from (`None`: the config's): the
/// latest accepted row.
pub fn in_force(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<(CalibrationConfig, Option<HistoryRow>), CalibrationLoopError> {
    let latest = history(store, config)?
        .into_iter()
        .rev()
        .find(|r| !r.rejected());
    Ok(match latest {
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
/// one in force and is not recorded (`None`). The entry is accepted (in force from now on) or
/// rejected with its reasons, as [`super::acceptance::judge`] decides under `bounds`; either
/// way it is in the history. A report whose calibration does not parse is an error and
/// stores nothing.
pub fn record_fit(
    store: &Store,
    session: &str,
    report: &serde_json::Value,
    bounds: &Bounds,
) -> Result<Option<Recorded>, CalibrationLoopError> {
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
    let verdict = super::acceptance::judge(report, &parsed, bounds);
    let status = if verdict.accepted() {
        CalibrationStatus::Accepted
    } else {
        CalibrationStatus::Rejected
    };
    let seq = store.add_calibration_entry(&NewCalibration {
        scan_id: session,
        created: &now_rfc3339(),
        calibration: cal,
        rms: report["rms"].as_f64(),
        note: None,
        status,
        reasons: &verdict.reasons,
        evidence: Some(&verdict.evidence),
    })?;
    Ok(Some(Recorded {
        seq,
        reasons: verdict.reasons,
    }))
}

/// Undo the latest entry still in effect: append the value in force before it (the entry
/// below it, or the config's `[calibration]`), noted `revert of #N`.
pub fn revert(
    store: &Store,
    config: &CalibrationConfig,
) -> Result<HistoryRow, CalibrationLoopError> {
    let rows = history(store, config)?;
    if rows.iter().all(HistoryRow::rejected) {
        return Err(CalibrationLoopError::Empty);
    }
    let mut effective = in_effect(&rows);
    let undone = effective
        .pop()
        .ok_or(CalibrationLoopError::NothingToRevert)?;
    let back_to = effective.last().map_or(config, |r| &r.calibration);
    let value = serde_json::to_value(back_to).map_err(StoreError::from)?;
    store.add_calibration_entry(&NewCalibration {
        scan_id: &undone.session,
        created: &now_rfc3339(),
        calibration: &value,
        rms: None,
        note: Some(&revert_note(undone.seq)),
        status: CalibrationStatus::Accepted,
        reasons: &[],
        evidence: None,
    })?;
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

    const FULL: [&str; 4] = ["reflection", "weights", "light_position", "light_intensity"];

    /// A report of a fit starting from `from` that ended at `c`, with evidence for it: held-out
    /// frames predicted better, lamps to 0.05 mm, three heights.
    fn report(
        estimate: &[&str],
        c: &CalibrationConfig,
        from: &CalibrationConfig,
    ) -> serde_json::Value {
        json!({
            "estimate": estimate, "calibration": c, "calibration_in_force": from,
            "rms": 2.1, "rms_reflectance_only": 4.0,
            "frames_per_height": [0, 30, 30, 30, 0, 0],
            "calibration_standard_error": {"light_position_mm_max": 0.05},
            "holdout": {"frames": [{}, {}], "rms_as_commanded": 4.1, "rms_refined": 2.2,
                        "paired_observations": 5000},
        })
    }

    fn record(store: &Store, s: &str, r: &serde_json::Value) -> Option<Recorded> {
        record_fit(store, s, r, &Bounds::default()).expect("record")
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
            let r = report(&["reflection", "weights"], &cal(9.0), &config);
            assert_eq!(record(&store, "s0", &r), None);
            let a = record(&store, "s1", &report(&FULL, &cal(1.0), &cal(0.0))).expect("a");
            let b = record(&store, "s2", &report(&FULL, &cal(2.0), &cal(1.0))).expect("b");
            assert!(a.accepted() && b.accepted() && b.seq > a.seq);
            let e = record_fit(
                &store,
                "s3",
                &json!({"estimate": FULL, "calibration": {"q": 1}}),
                &Bounds::default(),
            )
            .expect_err("bad calibration");
            assert!(e.to_string().contains("report.json calibration"), "{e}");
            // A fit that predicts the held-out frames worse is stored, rejected, not in force.
            let mut worse = report(&FULL, &cal(7.0), &cal(2.0));
            worse["holdout"]["rms_refined"] = json!(4.3);
            let w = record(&store, "s4", &worse).expect("stored");
            assert!(
                !w.accepted() && w.reasons[0].contains("held-out RMS 4.3000"),
                "{w:?}"
            );
            assert_eq!(in_force(&store, &config).expect("in force").0, cal(2.0));
            // A fit from two frames at one height, 117 mm off, is rejected too.
            let mut few = report(&FULL, &cal(117.0), &cal(0.0));
            few["frames_per_height"] = json!([0, 2, 0, 0, 0, 0]);
            let f = record(&store, "s5", &few).expect("stored");
            let text = f.reasons.join("; ");
            for part in ["1 lamp height", "2 frames", "translates by 117.0 mm"] {
                assert!(text.contains(part), "{text}");
            }
        }
        // Reopened: the history persists, with the previous values, RMS and verdicts.
        let store = open_store(&dir).expect("reopen");
        let h = history(&store, &config).expect("history");
        assert_eq!(h.len(), 4);
        assert_eq!((h[0].session.as_str(), h[0].rms), ("s1", Some(2.1)));
        assert_eq!(h[0].previous, config);
        assert_eq!(h[1].previous, cal(1.0));
        assert!(!h[1].rejected() && h[2].rejected() && h[3].rejected());
        assert_eq!(h[2].previous, cal(2.0), "a rejected row replaced nothing");
        assert_eq!(h[3].previous, cal(2.0));
        assert_eq!(
            h[2].evidence.as_ref().expect("evidence")["heldout_rms_refined"],
            4.3
        );
        assert!(
            h[3].reasons.iter().any(|r| r.contains("2 frames")),
            "{:?}",
            h[3]
        );
        assert_eq!(in_force(&store, &config).expect("in force").0, cal(2.0));
        // Revert steps back like an undo over the accepted entries: to s1's value, then to
        // the config's, then there is nothing left; it never re-applies what a revert removed
        // and never goes to a rejected value.
        let r = revert(&store, &config).expect("revert");
        assert_eq!(r.calibration, cal(1.0));
        assert_eq!(
            r.note.as_deref(),
            Some(format!("revert of #{}", h[1].seq).as_str())
        );
        assert_eq!(in_force(&store, &config).expect("in force").0, cal(1.0));
        let r = revert(&store, &config).expect("second revert");
        assert_eq!(
            r.calibration, config,
            "the second revert goes one further back"
        );
        assert_eq!(
            r.note.as_deref(),
            Some(format!("revert of #{}", h[0].seq).as_str())
        );
        assert_eq!(in_force(&store, &config).expect("in force").0, config);
        let e = revert(&store, &config).expect_err("nothing left");
        assert!(matches!(e, CalibrationLoopError::NothingToRevert), "{e}");
        // A new fit after the reverts is in force, and reverting it goes back to the config.
        record(&store, "s6", &report(&FULL, &cal(5.0), &config));
        assert_eq!(in_force(&store, &config).expect("in force").0, cal(5.0));
        assert_eq!(
            revert(&store, &config).expect("revert s6").calibration,
            config
        );
        assert!(
            open_existing_store(&dir.join("nowhere"))
                .expect("no store")
                .is_none()
                && !dir.join("nowhere").exists(),
            "looking creates nothing"
        );
        // A history of rejected entries only has nothing to revert.
        let only = open_store(&dir.join("only-rejected")).expect("store");
        let mut worse = report(&FULL, &cal(3.0), &config);
        worse["holdout"] = serde_json::Value::Null;
        assert!(!record(&only, "r1", &worse).expect("stored").accepted());
        assert_eq!(
            in_force(&only, &config).expect("in force"),
            (config.clone(), None)
        );
        assert!(matches!(
            revert(&only, &config),
            Err(CalibrationLoopError::Empty)
        ));
        let empty = open_store(&dir.join("empty")).expect("empty store");
        assert!(matches!(
            revert(&empty, &config),
            Err(CalibrationLoopError::Empty)
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
