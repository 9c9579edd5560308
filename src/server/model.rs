//! The scan records the service keeps and the JSON it speaks (the DTOs live here, in `server`
//! only): states, the request body of `POST /api/scans`, ids and timestamps.

use std::time::SystemTime;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::pipeline::Progress;
use crate::config::PlanConfig;

/// Where a scan is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ScanState {
    /// Waiting for the rig (and its not-before time).
    Queued,
    /// On the rig.
    Capturing,
    /// Captured; being fitted (or waiting for the fit worker).
    Fitting,
    /// Fitted; results can be downloaded.
    Done,
    /// Stopped by an error; `error` says why.
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl ScanState {
    /// The name used in JSON and in the database.
    pub fn as_str(self) -> &'static str {
        match self {
            ScanState::Queued => "queued",
            ScanState::Capturing => "capturing",
            ScanState::Fitting => "fitting",
            ScanState::Done => "done",
            ScanState::Failed => "failed",
            ScanState::Cancelled => "cancelled",
        }
    }

    /// Parse a stored name.
    pub fn parse(s: &str) -> Option<ScanState> {
        Some(match s {
            "queued" => ScanState::Queued,
            "capturing" => ScanState::Capturing,
            "fitting" => ScanState::Fitting,
            "done" => ScanState::Done,
            "failed" => ScanState::Failed,
            "cancelled" => ScanState::Cancelled,
            _ => return None,
        })
    }

    /// No more work will happen on a scan in this state.
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            ScanState::Done | ScanState::Failed | ScanState::Cancelled
        )
    }
}

/// Body of `POST /api/scans`. Only `name` is required; the rest defaults from the config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ScanRequest {
    /// A label for people (1..=100 characters, no control characters).
    #[schema(min_length = 1, max_length = 100, example = "glazed vase")]
    pub name: String,
    /// Overrides of the daemon's `[plan]`: any subset of its fields (`heights`, `start_deg`,
    /// `stop_deg`, `step_deg`, `order`, ...; see `config/default.toml`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>, example = json!({"step_deg": 10.0}))]
    pub plan: Option<Map<String, Value>>,
    /// Fit options (`estimate`, `solver`, `max_iterations`, `function_tolerance`,
    /// `specular_bases`, `frames`, `images`), checked when the scan is submitted.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>, example = json!({"estimate": "reflectance"}))]
    pub fit: Option<Map<String, Value>>,
    /// Do not start before this RFC 3339 time (UTC, e.g. `2026-12-15T18:00:00Z`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(example = "2026-12-15T18:00:00Z")]
    pub not_before: Option<String>,
}

/// The daemon's `[plan]` with a request's overrides on top, checked field by field like the
/// config file (`deny_unknown_fields`). The error is `(field path, message)`.
pub fn merged_plan(
    base: &PlanConfig,
    overrides: &Map<String, Value>,
) -> Result<PlanConfig, (String, String)> {
    let mut merged = match serde_json::to_value(base) {
        Ok(Value::Object(m)) => m,
        _ => Map::new(),
    };
    for (k, v) in overrides {
        merged.insert(k.clone(), v.clone());
    }
    serde_path_to_error::deserialize(Value::Object(merged)).map_err(|e| {
        let path = match e.path().to_string().as_str() {
            "." => "plan".to_string(),
            p => format!("plan.{p}"),
        };
        let message = e.into_inner().to_string();
        (super::json::field_of(&path, &message), message)
    })
}

/// Longest accepted scan name.
pub const MAX_NAME_CHARS: usize = 100;

/// A scan as stored and as answered by `GET /api/scans/{id}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Scan {
    /// Generated id: 16 lowercase hex digits.
    pub id: String,
    /// Submission order (the queue order).
    pub seq: i64,
    /// The request's name.
    pub name: String,
    /// Current state.
    pub state: ScanState,
    /// Latest progress of the current or last stage.
    pub progress: Option<Progress>,
    /// Why the scan failed.
    pub error: Option<String>,
    /// Things that happened to it worth knowing (interrupted and resumed, ...).
    pub note: Option<String>,
    /// Capture attempts started (a crash mid-capture makes more than one).
    pub attempts: u32,
    /// Submission time (RFC 3339).
    pub created: String,
    /// When the first capture attempt started.
    pub started: Option<String>,
    /// When it reached a terminal state.
    pub finished: Option<String>,
    /// The request as submitted.
    pub request: ScanRequest,
}

/// `GET /api/scans`: which scans, newest first, and which page of them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ScanQuery {
    /// Any of these states (all when empty).
    pub states: Vec<ScanState>,
    /// The name contains this, ignoring case.
    pub name: Option<String>,
    /// Submitted at or after this time.
    pub from: Option<SystemTime>,
    /// Submitted before this time.
    pub to: Option<SystemTime>,
    /// At most this many (all when `None`).
    pub limit: Option<usize>,
    /// Skip this many of the newest matches first.
    pub offset: usize,
}

/// Largest page `GET /api/scans` answers.
pub const MAX_LIMIT: usize = 1000;

/// A day (`2026-12-15`, UTC) or an RFC 3339 time; `end_of_day` turns a day into the start of
/// the next one (so that `to=2026-12-15` includes the whole day).
fn parse_bound(value: &str, end_of_day: bool) -> Option<SystemTime> {
    let day = value.len() == 10 && value.as_bytes()[4] == b'-' && value.as_bytes()[7] == b'-';
    if day {
        let start = humantime::parse_rfc3339(&format!("{value}T00:00:00Z")).ok()?;
        return Some(if end_of_day {
            start + std::time::Duration::from_secs(86_400)
        } else {
            start
        });
    }
    parse_time(value)
}

impl ScanQuery {
    /// Parse the query string's pairs; the error is `(parameter, message)`.
    pub fn parse(pairs: &[(String, String)]) -> Result<ScanQuery, (String, String)> {
        let bad = |field: &str, message: String| (field.to_string(), message);
        let mut q = ScanQuery::default();
        for (key, value) in pairs {
            match key.as_str() {
                "state" => {
                    for name in value.split(',').map(str::trim).filter(|n| !n.is_empty()) {
                        let state = ScanState::parse(name).ok_or_else(|| {
                            bad(
                                "state",
                                format!(
                                    "{name:?} is not a state: queued, capturing, fitting, done, \
                                     failed or cancelled"
                                ),
                            )
                        })?;
                        q.states.push(state);
                    }
                }
                "name" => q.name = Some(value.to_lowercase()).filter(|n| !n.is_empty()),
                "from" | "to" => {
                    let t = parse_bound(value, key == "to").ok_or_else(|| {
                        bad(
                            key,
                            format!("{value:?} is not a date (2026-12-15) or an RFC 3339 time"),
                        )
                    })?;
                    if key == "from" {
                        q.from = Some(t);
                    } else {
                        q.to = Some(t);
                    }
                }
                "limit" => {
                    let n: usize = value.parse().map_err(|_| {
                        bad("limit", format!("{value:?} is not a non-negative integer"))
                    })?;
                    if n == 0 || n > MAX_LIMIT {
                        return Err(bad("limit", format!("must be 1..={MAX_LIMIT}")));
                    }
                    q.limit = Some(n);
                }
                "offset" => {
                    q.offset = value.parse().map_err(|_| {
                        bad("offset", format!("{value:?} is not a non-negative integer"))
                    })?;
                }
                other => {
                    return Err(bad(
                        other,
                        "unknown parameter (state, name, from, to, limit, offset)".into(),
                    ))
                }
            }
        }
        Ok(q)
    }

    /// Whether `scan` passes the filters.
    pub fn matches(&self, scan: &Scan) -> bool {
        if !self.states.is_empty() && !self.states.contains(&scan.state) {
            return false;
        }
        if let Some(name) = &self.name {
            if !scan.name.to_lowercase().contains(name.as_str()) {
                return false;
            }
        }
        if self.from.is_some() || self.to.is_some() {
            let Some(created) = parse_time(&scan.created) else {
                return false;
            };
            if self.from.is_some_and(|f| created < f) || self.to.is_some_and(|t| created >= t) {
                return false;
            }
        }
        true
    }

    /// The page of `scans` (in queue order) this query selects, newest first, and how many
    /// matched in all.
    pub fn select(&self, scans: &[Scan]) -> (Vec<Scan>, usize) {
        let matching: Vec<&Scan> = scans.iter().rev().filter(|s| self.matches(s)).collect();
        let total = matching.len();
        let page = matching
            .into_iter()
            .skip(self.offset)
            .take(self.limit.unwrap_or(usize::MAX))
            .cloned()
            .collect();
        (page, total)
    }
}

/// An error answer: what is wrong, and the field or parameter at fault when there is one.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ErrorBody {
    /// What is wrong, naming the field.
    pub error: String,
    /// Dotted path of the field (`plan.step_deg`), or the query parameter.
    pub field: Option<String>,
}

/// `GET /api/health`.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Health {
    /// Always true: the service answers.
    pub ok: bool,
}

/// One image a fit wrote.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ImageRef {
    /// The file name (`reconstruction_0012.png`).
    pub name: String,
    /// Where to get it.
    pub url: String,
}

/// `GET /api/scans/{id}/images`.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ImageList {
    /// Every image of the scan's fit, by name.
    pub images: Vec<ImageRef>,
}

/// `GET /api/scans/{id}/session`: what the scan's session holds (its manifest, summarised).
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SessionSummary {
    /// Frames on disk (positions captured).
    pub frames: usize,
    /// Positions in the plan.
    pub planned: usize,
    /// Every planned position has its frame.
    pub complete: bool,
    /// Image files: one per frame, one per exposure for a bracket.
    pub images: usize,
    /// The exposures (s) every position was taken with, the reference (the frames the fit
    /// reads) first; one entry for a single exposure, empty when none is recorded.
    pub exposures_s: Vec<f64>,
    /// Session format version (docs/session-format.md).
    pub format_version: u32,
}

/// `GET /api/calibration`: the calibration the next capture commands its lights with.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CalibrationInForce {
    /// `{q, t, eta}`.
    pub calibration: crate::config::CalibrationConfig,
    /// `fit` (the latest refined one) or `config` (`[calibration]` of the config).
    pub source: String,
    /// The scan whose fit produced it.
    pub scan: Option<String>,
}

/// `GET /api/calibration/history`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct CalibrationHistory {
    /// Every stored calibration, oldest first: accepted ones (put in force when stored),
    /// reverts, and those the calibration loop rejected (`status` `rejected`, with `reasons`).
    pub history: Vec<super::store::CalibrationEntry>,
    /// The `seq` of the entry in force (`null`: the config's `[calibration]`).
    pub in_force: Option<i64>,
}

/// `POST /api/rig/stop`.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct StopAnswer {
    /// The rig's state after the stop (`estop` is true).
    pub rig: super::RigStatus,
    /// The scan whose capture was stopped, if one was running.
    pub stopped_scan: Option<String>,
    /// Why making the rig safe failed, if it did (the latch is set anyway).
    pub rig_stop_error: Option<String>,
    /// Why the service's latch could not be persisted, if it could not.
    pub latch_error: Option<String>,
}

/// Length of a scan id.
pub const ID_LEN: usize = 16;

/// Whether `s` has the shape of a generated id (so it can never name another path).
pub fn is_valid_id(s: &str) -> bool {
    s.len() == ID_LEN && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'))
}

/// `n` random bytes from the kernel.
pub fn random_bytes(n: usize) -> std::io::Result<Vec<u8>> {
    use std::io::Read as _;
    let mut buf = vec![0u8; n];
    std::fs::File::open("/dev/urandom")?.read_exact(&mut buf)?;
    Ok(buf)
}

/// Lowercase hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    bytes.iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// A fresh scan id.
pub fn new_id() -> std::io::Result<String> {
    Ok(hex(&random_bytes(ID_LEN / 2)?))
}

/// Now as RFC 3339 with milliseconds.
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(SystemTime::now()).to_string()
}

/// Parse an RFC 3339 time.
pub fn parse_time(s: &str) -> Option<SystemTime> {
    humantime::parse_rfc3339_weak(s).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn merge(json: &str) -> Result<PlanConfig, (String, String)> {
        let base = PlanConfig {
            heights: vec![2, 3],
            ..PlanConfig::default()
        };
        let overrides: Map<String, Value> = serde_json::from_str(json).expect("json");
        merged_plan(&base, &overrides)
    }

    #[test]
    fn plan_overrides_keep_the_base_and_name_bad_fields() {
        let p = merge(r#"{"step_deg": 10.0}"#).expect("merge");
        assert_eq!((p.heights.as_slice(), p.step_deg), (&[2, 3][..], 10.0));
        assert_eq!(
            merge(r#"{"step": 1}"#).map_err(|e| e.0),
            Err("plan.step".into())
        );
        assert_eq!(
            merge(r#"{"heights": ["x"]}"#).map_err(|e| e.0),
            Err("plan.heights[0]".into())
        );
        assert_eq!(
            merge(r#"{"order": "zigzag"}"#).map_err(|e| e.0),
            Err("plan.order".into())
        );
    }

    fn scan(seq: i64, name: &str, state: ScanState, created: &str) -> Scan {
        Scan {
            id: format!("{seq:016x}"),
            seq,
            name: name.into(),
            state,
            progress: None,
            error: None,
            note: None,
            attempts: 0,
            created: created.into(),
            started: None,
            finished: None,
            request: ScanRequest {
                name: name.into(),
                plan: None,
                fit: None,
                not_before: None,
            },
        }
    }

    fn query(q: &str) -> Result<ScanQuery, (String, String)> {
        let pairs: Vec<(String, String)> = q
            .split('&')
            .filter(|p| !p.is_empty())
            .map(|p| {
                let (k, v) = p.split_once('=').unwrap_or((p, ""));
                (k.to_string(), v.to_string())
            })
            .collect();
        ScanQuery::parse(&pairs)
    }

    #[test]
    fn list_queries_filter_page_and_put_the_newest_first() {
        use ScanState::*;
        let scans = vec![
            scan(1, "Vase one", Done, "2026-12-14T10:00:00.000Z"),
            scan(2, "tile", Cancelled, "2026-12-15T00:00:00.000Z"),
            scan(3, "vase two", Cancelled, "2026-12-15T23:59:59.000Z"),
            scan(4, "vase three", Queued, "2026-12-16T08:00:00.000Z"),
        ];
        let seqs = |q: &str| {
            let (page, total) = query(q).expect(q).select(&scans);
            (page.iter().map(|s| s.seq).collect::<Vec<_>>(), total)
        };
        assert_eq!(seqs(""), (vec![4, 3, 2, 1], 4));
        assert_eq!(seqs("limit=2"), (vec![4, 3], 4));
        assert_eq!(seqs("limit=2&offset=2"), (vec![2, 1], 4));
        assert_eq!(seqs("offset=9"), (vec![], 4));
        assert_eq!(seqs("state=cancelled"), (vec![3, 2], 2));
        assert_eq!(seqs("state=done,queued"), (vec![4, 1], 2));
        assert_eq!(seqs("name=VASE"), (vec![4, 3, 1], 3));
        assert_eq!(seqs("from=2026-12-15&to=2026-12-15"), (vec![3, 2], 2));
        assert_eq!(seqs("to=2026-12-14"), (vec![1], 1));
        assert_eq!(seqs("from=2026-12-15T12:00:00Z"), (vec![4, 3], 2));
        for (bad, field) in [
            ("state=finished", "state"),
            ("limit=0", "limit"),
            ("limit=x", "limit"),
            ("offset=-1", "offset"),
            ("from=yesterday", "from"),
            ("to=2026-13-45", "to"),
            ("colour=red", "colour"),
        ] {
            assert_eq!(query(bad).map_err(|e| e.0), Err(field.to_string()), "{bad}");
        }
    }

    #[test]
    fn ids() {
        let id = new_id().expect("id");
        assert!(is_valid_id(&id), "{id}");
        for bad in [
            "",
            "..",
            "0123456789ABCDEF",
            "0123456789abcde",
            "0123456789abcdefa",
            "../../etc/passwd",
        ] {
            assert!(!is_valid_id(bad), "{bad}");
        }
    }
}
