//! The scan records the service keeps and the JSON it speaks (the DTOs live here, in `server`
//! only): states, the request body of `POST /api/scans`, ids and timestamps.

use std::time::SystemTime;

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::pipeline::Progress;
use crate::config::PlanConfig;

/// Where a scan is in its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScanRequest {
    /// A label for people (1..=100 characters, no control characters).
    pub name: String,
    /// Overrides of the daemon's `[plan]`: any subset of its fields (see [`merged_plan`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan: Option<Map<String, Value>>,
    /// Fit options, checked by the pipeline.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<Map<String, Value>>,
    /// Do not start before this RFC 3339 time (UTC, e.g. `2026-12-15T18:00:00Z`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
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
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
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
