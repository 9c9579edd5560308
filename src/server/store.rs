//! The persistent scan queue: one SQLite file in the state directory, written through on every
//! state change, with an in-memory copy that answers reads (status polls never touch SQLite).
//!
//! Architecture Invariant: the only module that runs SQL; it decides nothing about scheduling.

use std::path::Path;
use std::sync::{Mutex, RwLock};
use std::time::{Duration, Instant};

use rusqlite::{params, Connection, OptionalExtension};

use super::model::{Scan, ScanRequest, ScanState};
use super::pipeline::Progress;

/// Schema version in `PRAGMA user_version` (2: calibrations gained `status`, `reasons` and
/// `evidence`).
const SCHEMA_VERSION: i64 = 2;

/// Progress is persisted at most this often (state changes always are).
const PROGRESS_PERSIST_EVERY: Duration = Duration::from_millis(500);

/// A queue database fault.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite failed.
    #[error("scan database: {0}")]
    Sql(#[from] rusqlite::Error),
    /// A stored row does not parse.
    #[error("scan database: row {id}: {problem}")]
    Corrupt {
        /// The scan id.
        id: String,
        /// What is wrong.
        problem: String,
    },
    /// Serialising a record failed.
    #[error("scan database: {0}")]
    Json(#[from] serde_json::Error),
}

/// Whether a stored calibration was put in force.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationStatus {
    /// Put in force (every entry stored before the calibration loop could reject one).
    #[default]
    Accepted,
    /// Refused by the calibration loop (`reasons` says why): stored for the record, never in
    /// force, never reverted to.
    Rejected,
}

impl CalibrationStatus {
    /// Its name in the database and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            CalibrationStatus::Accepted => "accepted",
            CalibrationStatus::Rejected => "rejected",
        }
    }
}

/// A calibration to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewCalibration<'a> {
    /// The scan (or session) whose fit produced it.
    pub scan_id: &'a str,
    /// When (RFC 3339).
    pub created: &'a str,
    /// `{q, t, eta}`.
    pub calibration: &'a serde_json::Value,
    /// The fit's final RMS.
    pub rms: Option<f64>,
    /// Why it was stored when not by a fit (`revert of #3`).
    pub note: Option<&'a str>,
    /// Accepted or rejected.
    pub status: CalibrationStatus,
    /// Why it was rejected (empty when accepted).
    pub reasons: &'a [String],
    /// The figures it was judged on (held-out RMS, standard error), a JSON object.
    pub evidence: Option<&'a serde_json::Value>,
}

/// A stored calibration: the refined one a fit produced.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct CalibrationEntry {
    /// Order of production.
    pub seq: i64,
    /// The scan whose fit produced it.
    pub scan_id: String,
    /// When it was stored.
    pub created: String,
    /// `{q, t, eta}` as in report.json.
    #[schema(value_type = crate::config::CalibrationConfig)]
    pub calibration: serde_json::Value,
    /// The fit's final RMS (8-bit), when a fit produced it.
    pub rms: Option<f64>,
    /// Why it was stored when not by a fit (e.g. `revert of #3`).
    pub note: Option<String>,
    /// `accepted` (put in force) or `rejected` by the calibration loop.
    pub status: CalibrationStatus,
    /// Why it was rejected (empty when accepted).
    pub reasons: Vec<String>,
    /// The figures it was judged on: `heldout_rms_as_commanded`, `heldout_rms_refined`,
    /// `heldout_observations`, `light_se_mm_max` (absent on older entries and reverts).
    #[schema(value_type = Option<Object>)]
    pub evidence: Option<serde_json::Value>,
}

/// The queue.
pub struct Store {
    db: Mutex<Connection>,
    cache: RwLock<Vec<Scan>>,
    last_progress_write: Mutex<Option<Instant>>,
}

impl Store {
    /// Open (creating if needed) the database at `path` and load every scan.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let conn = Connection::open(path)?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.busy_timeout(Duration::from_secs(5))?;
        conn.execute_batch(
            "CREATE TABLE IF NOT EXISTS scans (
                id TEXT PRIMARY KEY, seq INTEGER NOT NULL, record TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS calibrations (
                seq INTEGER PRIMARY KEY AUTOINCREMENT, scan_id TEXT NOT NULL,
                created TEXT NOT NULL, calibration TEXT NOT NULL);
             CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);",
        )?;
        // Columns added with the calibration loop; older files gain them empty.
        let has_rms: bool = conn.query_row(
            "SELECT COUNT(*) FROM pragma_table_info('calibrations') WHERE name = 'rms'",
            [],
            |r| r.get::<_, i64>(0).map(|n| n > 0),
        )?;
        if !has_rms {
            conn.execute_batch(
                "ALTER TABLE calibrations ADD COLUMN rms REAL;
                 ALTER TABLE calibrations ADD COLUMN note TEXT;",
            )?;
        }
        // Schema 2: the loop's verdict; older rows were all put in force (status NULL reads
        // as accepted).
        let has_status: bool = conn.query_row(
            "SELECT COUNT(*) FROM pragma_table_info('calibrations') WHERE name = 'status'",
            [],
            |r| r.get::<_, i64>(0).map(|n| n > 0),
        )?;
        if !has_status {
            conn.execute_batch(
                "ALTER TABLE calibrations ADD COLUMN status TEXT;
                 ALTER TABLE calibrations ADD COLUMN reasons TEXT;
                 ALTER TABLE calibrations ADD COLUMN evidence TEXT;",
            )?;
        }
        conn.pragma_update(None, "user_version", SCHEMA_VERSION)?;
        let scans = {
            let mut stmt = conn.prepare("SELECT id, record FROM scans ORDER BY seq")?;
            let rows =
                stmt.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)))?;
            let mut scans = Vec::new();
            for row in rows {
                let (id, record) = row?;
                let scan: Scan =
                    serde_json::from_str(&record).map_err(|e| StoreError::Corrupt {
                        id: id.clone(),
                        problem: e.to_string(),
                    })?;
                scans.push(scan);
            }
            scans
        };
        Ok(Store {
            db: Mutex::new(conn),
            cache: RwLock::new(scans),
            last_progress_write: Mutex::new(None),
        })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn write(&self, scan: &Scan) -> Result<(), StoreError> {
        let record = serde_json::to_string(scan)?;
        self.db().execute(
            "INSERT INTO scans (id, seq, record) VALUES (?1, ?2, ?3)
             ON CONFLICT(id) DO UPDATE SET record = excluded.record",
            params![scan.id, scan.seq, record],
        )?;
        Ok(())
    }

    /// Add a queued scan.
    pub fn insert(
        &self,
        id: String,
        request: ScanRequest,
        created: String,
    ) -> Result<Scan, StoreError> {
        let mut cache = self.cache.write().unwrap_or_else(|p| p.into_inner());
        let seq = cache.last().map_or(1, |s| s.seq + 1);
        let scan = Scan {
            id,
            seq,
            name: request.name.clone(),
            state: ScanState::Queued,
            progress: None,
            error: None,
            note: None,
            attempts: 0,
            created,
            started: None,
            finished: None,
            request,
        };
        self.write(&scan)?;
        cache.push(scan.clone());
        Ok(scan)
    }

    /// Every scan in queue order.
    pub fn list(&self) -> Vec<Scan> {
        self.cache.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// One scan.
    pub fn get(&self, id: &str) -> Option<Scan> {
        self.cache
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .find(|s| s.id == id)
            .cloned()
    }

    /// Change a scan with `f` and persist it; `None` if there is no such scan.
    pub fn update(&self, id: &str, f: impl FnOnce(&mut Scan)) -> Result<Option<Scan>, StoreError> {
        self.transition(id, &[], f)
    }

    /// Change a scan only if it is in one of `from` (any state when empty), atomically with
    /// respect to other changes: a cancel and a worker cannot both win. `None` if there is no
    /// such scan or it is in another state.
    pub fn transition(
        &self,
        id: &str,
        from: &[ScanState],
        f: impl FnOnce(&mut Scan),
    ) -> Result<Option<Scan>, StoreError> {
        let mut cache = self.cache.write().unwrap_or_else(|p| p.into_inner());
        let Some(scan) = cache
            .iter_mut()
            .find(|s| s.id == id && (from.is_empty() || from.contains(&s.state)))
        else {
            return Ok(None);
        };
        let mut changed = scan.clone();
        f(&mut changed);
        self.write(&changed)?;
        *scan = changed.clone();
        Ok(Some(changed))
    }

    /// Record progress of a live scan: always in memory, in SQLite at most every 500 ms. A
    /// scan that ended (a fit finishing in the background after a cancel) keeps the progress
    /// it ended with: `None`.
    pub fn progress(&self, id: &str, progress: Progress) -> Result<Option<Scan>, StoreError> {
        const LIVE: [ScanState; 3] = [ScanState::Queued, ScanState::Capturing, ScanState::Fitting];
        let due = {
            let mut last = self
                .last_progress_write
                .lock()
                .unwrap_or_else(|p| p.into_inner());
            let due = last.is_none_or(|t| t.elapsed() >= PROGRESS_PERSIST_EVERY);
            if due {
                *last = Some(Instant::now());
            }
            due
        };
        if due {
            return self.transition(id, &LIVE, |s| s.progress = Some(progress));
        }
        let mut cache = self.cache.write().unwrap_or_else(|p| p.into_inner());
        Ok(cache
            .iter_mut()
            .find(|s| s.id == id && LIVE.contains(&s.state))
            .map(|s| {
                s.progress = Some(progress);
                s.clone()
            }))
    }

    /// Store a refined calibration, accepted.
    pub fn add_calibration(
        &self,
        scan_id: &str,
        created: &str,
        calibration: &serde_json::Value,
    ) -> Result<(), StoreError> {
        self.add_calibration_entry(&NewCalibration {
            scan_id,
            created,
            calibration,
            rms: None,
            note: None,
            status: CalibrationStatus::Accepted,
            reasons: &[],
            evidence: None,
        })
        .map(|_| ())
    }

    /// Store a calibration; returns its `seq`.
    pub fn add_calibration_entry(&self, e: &NewCalibration<'_>) -> Result<i64, StoreError> {
        let reasons = (!e.reasons.is_empty())
            .then(|| serde_json::to_string(e.reasons))
            .transpose()?;
        let db = self.db();
        db.execute(
            "INSERT INTO calibrations
                (scan_id, created, calibration, rms, note, status, reasons, evidence)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
            params![
                e.scan_id,
                e.created,
                e.calibration.to_string(),
                e.rms,
                e.note,
                e.status.as_str(),
                reasons,
                e.evidence.map(|v| v.to_string()),
            ],
        )?;
        Ok(db.last_insert_rowid())
    }

    /// Every stored calibration, oldest first.
    pub fn calibrations(&self) -> Result<Vec<CalibrationEntry>, StoreError> {
        let db = self.db();
        let mut stmt = db.prepare(
            "SELECT seq, scan_id, created, calibration, rms, note, status, reasons, evidence
             FROM calibrations ORDER BY seq",
        )?;
        let rows = stmt.query_map([], |r| {
            Ok((
                (
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                    r.get::<_, String>(3)?,
                ),
                (r.get::<_, Option<f64>>(4)?, r.get::<_, Option<String>>(5)?),
                (
                    r.get::<_, Option<String>>(6)?,
                    r.get::<_, Option<String>>(7)?,
                    r.get::<_, Option<String>>(8)?,
                ),
            ))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let ((seq, scan_id, created, text), (rms, note), (status, reasons, evidence)) = row?;
            let corrupt = |what: &str, e: &dyn std::fmt::Display| StoreError::Corrupt {
                id: scan_id.clone(),
                problem: format!("calibration {seq}: {what}{e}"),
            };
            let calibration = serde_json::from_str(&text).map_err(|e| corrupt("", &e))?;
            let status = match status.as_deref() {
                None | Some("accepted") => CalibrationStatus::Accepted,
                Some("rejected") => CalibrationStatus::Rejected,
                Some(other) => return Err(corrupt("status ", &format!("{other:?}"))),
            };
            let reasons = match reasons {
                Some(t) => serde_json::from_str(&t).map_err(|e| corrupt("reasons: ", &e))?,
                None => Vec::new(),
            };
            let evidence = evidence
                .map(|t| serde_json::from_str(&t))
                .transpose()
                .map_err(|e| corrupt("evidence: ", &e))?;
            out.push(CalibrationEntry {
                seq,
                scan_id,
                created,
                calibration,
                rms,
                note,
                status,
                reasons,
                evidence,
            });
        }
        Ok(out)
    }

    /// A persisted flag (the emergency-stop latch).
    pub fn meta(&self, key: &str) -> Result<Option<String>, StoreError> {
        Ok(self
            .db()
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()?)
    }

    /// Set a persisted flag.
    pub fn set_meta(&self, key: &str, value: &str) -> Result<(), StoreError> {
        self.db().execute(
            "INSERT INTO meta (key, value) VALUES (?1, ?2)
             ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            params![key, value],
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(name: &str) -> ScanRequest {
        ScanRequest {
            name: name.into(),
            plan: None,
            fit: None,
            not_before: None,
        }
    }

    #[test]
    fn an_ended_scan_keeps_the_progress_it_ended_with() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&dir.path().join("q.sqlite3")).expect("open");
        let a = store
            .insert("a".repeat(16), request("a"), "t0".into())
            .expect("insert");
        let fit = |done, message: &str| Progress {
            stage: "fit".into(),
            done,
            total: 10,
            message: Some(message.into()),
            ..Progress::default()
        };
        store
            .progress(&a.id, fit(3, "iteration 3"))
            .expect("progress");
        store
            .update(&a.id, |s| s.state = ScanState::Cancelled)
            .expect("cancel");
        // The fit goes on in the background after the cancel and reports its end.
        for _ in 0..2 {
            let r = store.progress(&a.id, fit(10, "fitted")).expect("progress");
            assert!(r.is_none(), "no progress recorded on a cancelled scan");
        }
        let scan = store.get(&a.id).expect("scan");
        assert_eq!(
            scan.progress.map(|p| p.done),
            Some(3),
            "as it was at the cancel"
        );
        let reopened = Store::open(&dir.path().join("q.sqlite3")).expect("reopen");
        assert_eq!(
            reopened.get(&a.id).expect("scan").state,
            ScanState::Cancelled
        );
    }

    /// A database written by an older btfrig (schema 1: no verdict columns) opens, its
    /// calibrations reading as accepted, and then stores rejected ones beside them.
    #[test]
    fn a_schema_1_database_gains_the_verdict_columns() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("q.sqlite3");
        {
            let old = Connection::open(&path).expect("sqlite");
            old.execute_batch(
                "CREATE TABLE scans (id TEXT PRIMARY KEY, seq INTEGER NOT NULL, record TEXT NOT NULL);
                 CREATE TABLE calibrations (seq INTEGER PRIMARY KEY AUTOINCREMENT,
                    scan_id TEXT NOT NULL, created TEXT NOT NULL, calibration TEXT NOT NULL,
                    rms REAL, note TEXT);
                 CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
                 INSERT INTO calibrations (scan_id, created, calibration, rms)
                    VALUES ('old', 't0', '{\"q\": [1, 0, 0, 0]}', 2.5);
                 PRAGMA user_version = 1;",
            )
            .expect("schema 1");
        }
        let store = Store::open(&path).expect("open");
        let old = store.calibrations().expect("calibrations");
        assert_eq!(old.len(), 1);
        assert_eq!(
            (old[0].status, old[0].reasons.is_empty(), old[0].rms),
            (CalibrationStatus::Accepted, true, Some(2.5))
        );
        let reasons = vec!["translates by 117.0 mm (at most 50.0 mm)".to_string()];
        let evidence = serde_json::json!({"heldout_rms_refined": 3.0});
        store
            .add_calibration_entry(&NewCalibration {
                scan_id: "new",
                created: "t1",
                calibration: &serde_json::json!({"q": [1, 0, 0, 0]}),
                rms: Some(1.0),
                note: None,
                status: CalibrationStatus::Rejected,
                reasons: &reasons,
                evidence: Some(&evidence),
            })
            .expect("add");
        drop(store);
        let store = Store::open(&path).expect("reopen");
        let all = store.calibrations().expect("calibrations");
        assert_eq!(all.len(), 2);
        assert_eq!(all[1].status, CalibrationStatus::Rejected);
        assert_eq!(all[1].reasons, reasons);
        assert_eq!(all[1].evidence, Some(evidence));
        let version: i64 = store
            .db()
            .query_row("PRAGMA user_version", [], |r| r.get(0))
            .expect("version");
        assert_eq!(version, SCHEMA_VERSION);
    }

    #[test]
    fn scans_survive_reopening_in_order() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("q.sqlite3");
        {
            let store = Store::open(&path).expect("open");
            let a = store
                .insert("a".repeat(16), request("a"), "t0".into())
                .expect("insert");
            let b = store
                .insert("b".repeat(16), request("b"), "t1".into())
                .expect("insert");
            assert_eq!((a.seq, b.seq), (1, 2));
            store
                .update(&a.id, |s| s.state = ScanState::Capturing)
                .expect("update");
            let p = Progress {
                stage: "capture".into(),
                done: 3,
                total: 9,
                ..Progress::default()
            };
            store.progress(&a.id, p).expect("progress");
            store.set_meta("estop", "1").expect("meta");
            store
                .add_calibration(&a.id, "t2", &serde_json::json!({"q": [1, 0, 0, 0]}))
                .expect("calibration");
            assert!(store.update("nope", |_| {}).expect("update").is_none());
        }
        let store = Store::open(&path).expect("reopen");
        let scans = store.list();
        assert_eq!(scans.len(), 2);
        assert_eq!(scans[0].state, ScanState::Capturing);
        assert_eq!(scans[0].progress.as_ref().map(|p| p.done), Some(3));
        assert_eq!(scans[1].name, "b");
        assert_eq!(store.meta("estop").expect("meta").as_deref(), Some("1"));
        assert_eq!(store.calibrations().expect("calibrations").len(), 1);
        let c = store
            .insert("c".repeat(16), request("c"), "t3".into())
            .expect("insert");
        assert_eq!(c.seq, 3, "sequence continues after a restart");
    }
}
