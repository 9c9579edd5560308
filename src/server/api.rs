//! The routes: `fn app(ctx) -> Router`. Every mutating request needs the bearer token, and so
//! does every read of scans, frames, reports and archives unless `[server] public_read` (by
//! default: only on a loopback address). Always open: the emergency stop (`POST /api/rig/stop`,
//! never refused, logged with the client's address), the rig's state and events, the dashboard
//! page, health and the OpenAPI document.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde_json::{json, Value};

use super::auth::Auth;
use super::error::ApiError;
use super::events::{self, Event, Filter};
use super::files;
use super::json::{StrictJson, BODY_LIMIT};
use super::model::{
    is_valid_id, merged_plan, new_id, now_rfc3339, parse_time, Scan, ScanRequest, ScanState,
    MAX_NAME_CHARS,
};
use super::worker;
use super::{Ctx, StopReason};
use crate::rig::plan::Plan;

/// The OpenAPI 3.1 description of these routes.
pub const OPENAPI: &str = include_str!("openapi.json");

/// The dashboard page.
pub const DASHBOARD: &str = include_str!("dashboard.html");

/// Every route of the service.
pub fn app(ctx: Arc<Ctx>) -> Router {
    let api = Router::new()
        .route("/openapi.json", get(openapi))
        .route("/health", get(|| async { Json(json!({"ok": true})) }))
        .route("/scans", post(create_scan).get(list_scans))
        .route("/scans/{id}", get(get_scan))
        .route("/scans/{id}/cancel", post(cancel_scan))
        .route("/scans/{id}/events", get(scan_events))
        .route("/scans/{id}/report", get(report))
        .route("/scans/{id}/images", get(list_images))
        .route("/scans/{id}/images/{name}", get(image))
        .route("/scans/{id}/frames/{index}", get(frame))
        .route("/scans/{id}/session.tar", get(session_tar))
        .route("/rig", get(rig_status))
        .route("/rig/stop", post(rig_stop))
        .route("/rig/reset", post(rig_reset))
        .route("/rig/events", get(rig_events))
        .route("/calibration", get(calibration))
        .route("/calibration/history", get(calibration_history))
        .route("/events", get(all_events))
        .fallback(|| async { ApiError::NotFound("no such endpoint".into()) });
    Router::new()
        .route("/", get(dashboard))
        .nest("/api", api)
        .layer(middleware::from_fn_with_state(ctx.clone(), require_token))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .with_state(ctx)
}

/// The dashboard with the current queue and rig state embedded (the queue only when reads are
/// public: the page itself needs no token). `<` is escaped in the JSON so that no scan name can
/// close the script element.
async fn dashboard(State(ctx): State<Arc<Ctx>>) -> Html<String> {
    let scans = if ctx.public_read {
        json!(ctx.store.list())
    } else {
        Value::Null
    };
    let initial =
        json!({"scans": scans, "rig": rig_snapshot(&ctx), "reads_need_token": !ctx.public_read})
            .to_string()
            .replace('<', "\\u003c");
    Html(DASHBOARD.replacen("/*INITIAL*/null", &initial, 1))
}

/// Requests that need no token whatever the config: the emergency stop, the rig's state, the
/// page, health and the API description.
fn is_open(method: &Method, path: &str) -> bool {
    match *method {
        Method::POST => path == "/api/rig/stop",
        Method::GET | Method::HEAD => matches!(
            path,
            "/" | "/api/health" | "/api/openapi.json" | "/api/rig" | "/api/rig/events"
        ),
        _ => false,
    }
}

/// Mutating requests need `Authorization: Bearer <token>`; reads too unless they are public
/// (the dashboard's cookie counts for reads).
async fn require_token(State(ctx): State<Arc<Ctx>>, req: Request, next: Next) -> Response {
    let reads = [Method::GET, Method::HEAD, Method::OPTIONS];
    let auth = if is_open(req.method(), req.uri().path()) {
        Auth::Ok
    } else if reads.contains(req.method()) {
        if ctx.public_read {
            Auth::Ok
        } else {
            ctx.token.check_read(req.headers())
        }
    } else {
        ctx.token.check(req.headers())
    };
    match auth {
        Auth::Ok => {}
        Auth::Missing => return ApiError::Unauthorized("missing bearer token").into_response(),
        Auth::Wrong => return ApiError::Unauthorized("wrong bearer token").into_response(),
    }
    let method = req.method().clone();
    let path = req.uri().path().to_string();
    let started = std::time::Instant::now();
    let response = next.run(req).await;
    tracing::debug!(%method, %path, status = response.status().as_u16(), ms = started.elapsed().as_secs_f64() * 1e3, "request");
    response
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

fn unprocessable(field: &str, message: impl Into<String>) -> ApiError {
    ApiError::Unprocessable {
        field: field.into(),
        message: message.into(),
    }
}

/// Checks beyond the schema, each naming its field.
fn validate_request(ctx: &Ctx, req: &ScanRequest) -> Result<(), ApiError> {
    let name = req.name.trim();
    if name.is_empty() {
        return Err(unprocessable("name", "must not be empty"));
    }
    if req.name.chars().count() > MAX_NAME_CHARS {
        return Err(unprocessable(
            "name",
            format!("longer than {MAX_NAME_CHARS} characters"),
        ));
    }
    if req.name.chars().any(char::is_control) {
        return Err(unprocessable("name", "contains control characters"));
    }
    if let Some(t) = &req.not_before {
        if parse_time(t).is_none() {
            return Err(unprocessable(
                "not_before",
                "is not an RFC 3339 time such as 2026-12-15T18:00:00Z",
            ));
        }
    }
    if let Some(overrides) = &req.plan {
        let mut config = ctx.config.clone();
        config.plan = merged_plan(&ctx.config.plan, overrides)
            .map_err(|(field, message)| ApiError::Unprocessable { field, message })?;
        config
            .validate()
            .map_err(|e| unprocessable(&e.field, e.problem))?;
        let positions =
            Plan::from_config(&config).map_err(|e| unprocessable("plan", e.to_string()))?;
        if positions.positions.is_empty() {
            return Err(unprocessable("plan", "selects no position"));
        }
    }
    if let Some(fit) = &req.fit {
        ctx.pipeline
            .check_fit_options(&Value::Object(fit.clone()))
            .map_err(|message| {
                let field = message
                    .split_once(':')
                    .map(|(f, _)| f.trim())
                    .filter(|f| f.starts_with("fit"))
                    .unwrap_or("fit")
                    .to_string();
                ApiError::Unprocessable { field, message }
            })?;
    }
    Ok(())
}

async fn create_scan(
    State(ctx): State<Arc<Ctx>>,
    StrictJson(req): StrictJson<ScanRequest>,
) -> Result<Response, ApiError> {
    validate_request(&ctx, &req)?;
    let id = new_id().map_err(ApiError::internal)?;
    let scan = ctx
        .store
        .insert(id, req, now_rfc3339())
        .map_err(ApiError::internal)?;
    tracing::info!(scan = %scan.id, name = %scan.name, "scan queued");
    ctx.publish(Event::Scan(Box::new(scan.clone())));
    ctx.wake.notify_one();
    let location = format!("/api/scans/{}", scan.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(scan),
    )
        .into_response())
}

async fn list_scans(State(ctx): State<Arc<Ctx>>) -> Json<Vec<Scan>> {
    Json(ctx.store.list())
}

/// The scan of a path id: 400 for a malformed id (it never reaches the file system), 404 for an
/// unknown one.
fn scan_of(ctx: &Ctx, id: &str) -> Result<Scan, ApiError> {
    if !is_valid_id(id) {
        return Err(ApiError::BadRequest {
            field: Some("id".into()),
            message: "scan id must be 16 lowercase hex digits".into(),
        });
    }
    ctx.store
        .get(id)
        .ok_or_else(|| ApiError::NotFound(format!("no scan {id}")))
}

async fn get_scan(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Json<Scan>, ApiError> {
    Ok(Json(scan_of(&ctx, &id)?))
}

async fn cancel_scan(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let scan = scan_of(&ctx, &id)?;
    // Atomic against the workers: a scan picked up in the meantime is stopped instead.
    let cancelled = ctx
        .store
        .transition(&id, &[ScanState::Queued, ScanState::Fitting], |s| {
            s.state = ScanState::Cancelled;
            s.finished = Some(now_rfc3339());
        })
        .map_err(ApiError::internal)?;
    if let Some(updated) = cancelled {
        // A running fit stops at its next check (within about one evaluation pass).
        worker::cancel_fit(&ctx, &id);
        ctx.publish(Event::Scan(Box::new(updated.clone())));
        return Ok((StatusCode::OK, Json(updated)).into_response());
    }
    let scan = ctx.store.get(&id).unwrap_or(scan);
    match scan.state {
        ScanState::Capturing => {
            // The capture stops at its next cancel check with the rig safe; the state follows.
            if worker::request_stop(&ctx, StopReason::Cancel, Some(&id)).as_deref()
                == Some(id.as_str())
            {
                return Ok((StatusCode::ACCEPTED, Json(scan)).into_response());
            }
            // Its capture ended just now: it is (about to be) fitting; cancel that instead.
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            let updated = ctx
                .store
                .transition(&id, &[ScanState::Fitting], |s| {
                    s.state = ScanState::Cancelled;
                    s.finished = Some(now_rfc3339());
                })
                .map_err(ApiError::internal)?
                .ok_or_else(|| {
                    ApiError::Conflict(format!(
                        "scan {id} finished its capture while being cancelled"
                    ))
                })?;
            worker::cancel_fit(&ctx, &id);
            ctx.publish(Event::Scan(Box::new(updated.clone())));
            Ok((StatusCode::OK, Json(updated)).into_response())
        }
        state => Err(ApiError::Conflict(format!(
            "scan {id} is already {}",
            state.as_str()
        ))),
    }
}

async fn scan_events(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let scan = scan_of(&ctx, &id)?;
    Ok(events::sse(&ctx, vec![Event::Scan(Box::new(scan))], Filter::Scan(id)).into_response())
}

async fn all_events(State(ctx): State<Arc<Ctx>>) -> Response {
    let mut initial: Vec<Event> = vec![Event::Rig(rig_snapshot(&ctx))];
    initial.extend(
        ctx.store
            .list()
            .into_iter()
            .filter(|s| !s.state.is_terminal())
            .map(|s| Event::Scan(Box::new(s))),
    );
    events::sse(&ctx, initial, Filter::All).into_response()
}

async fn rig_events(State(ctx): State<Arc<Ctx>>) -> Response {
    events::sse(&ctx, vec![Event::Rig(rig_snapshot(&ctx))], Filter::Rig).into_response()
}

async fn serve_file(path: std::path::PathBuf, name: &str) -> Result<Response, ApiError> {
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|_| ApiError::NotFound(format!("no file {name}")))?;
    Ok(([(header::CONTENT_TYPE, files::content_type(name))], bytes).into_response())
}

async fn report(State(ctx): State<Arc<Ctx>>, Path(id): Path<String>) -> Result<Response, ApiError> {
    let scan = scan_of(&ctx, &id)?;
    if scan.state != ScanState::Done {
        return Err(ApiError::Conflict(format!(
            "scan {id} is {}: the report exists once it is done",
            scan.state.as_str()
        )));
    }
    let path = files::regular_file_in(&ctx.fit_dir(&id), "report.json")
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no report.json")))?;
    serve_file(path, "report.json").await
}

async fn list_images(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Json<Value>, ApiError> {
    scan_of(&ctx, &id)?;
    let names = files::images_in(&ctx.images_dir(&id));
    let images: Vec<Value> = names
        .iter()
        .map(|n| json!({"name": n, "url": format!("/api/scans/{id}/images/{n}")}))
        .collect();
    Ok(Json(json!({ "images": images })))
}

async fn image(
    State(ctx): State<Arc<Ctx>>,
    Path((id, name)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    scan_of(&ctx, &id)?;
    if !files::is_safe_name(&name) {
        return Err(ApiError::BadRequest {
            field: Some("name".into()),
            message: "image name must be a plain file name".into(),
        });
    }
    let dir = ctx.images_dir(&id);
    if !files::images_in(&dir).contains(&name) {
        return Err(ApiError::NotFound(format!("scan {id} has no image {name}")));
    }
    let path = files::regular_file_in(&dir, &name)
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no image {name}")))?;
    serve_file(path, &name).await
}

async fn frame(
    State(ctx): State<Arc<Ctx>>,
    Path((id, index)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    scan_of(&ctx, &id)?;
    let index: usize = index.parse().map_err(|_| ApiError::BadRequest {
        field: Some("index".into()),
        message: "frame index must be a non-negative integer".into(),
    })?;
    let dir = ctx.session_dir(&id);
    let manifest: Value = tokio::fs::read(dir.join("session.json"))
        .await
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no session yet")))?;
    let file = manifest["frames"]
        .as_array()
        .and_then(|frames| {
            frames
                .iter()
                .find(|f| f["index"].as_u64() == Some(index as u64))
        })
        .and_then(|f| f["file"].as_str())
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no frame {index}")))?;
    let path = files::regular_file_in(&dir, file)
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} frame {index}: file not servable")))?;
    let name = file.to_string();
    serve_file(path, &name).await
}

/// Forwards archive bytes from the blocking tar writer to the response body.
struct ChannelWriter {
    tx: tokio::sync::mpsc::Sender<Result<Vec<u8>, std::io::Error>>,
    buf: Vec<u8>,
}

impl ChannelWriter {
    const CHUNK: usize = 64 * 1024;

    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(Self::CHUNK));
        self.tx
            .blocking_send(Ok(chunk))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client went away"))
    }
}

impl std::io::Write for ChannelWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= Self::CHUNK {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

async fn session_tar(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let scan = scan_of(&ctx, &id)?;
    if matches!(scan.state, ScanState::Queued | ScanState::Capturing) {
        return Err(ApiError::Conflict(format!(
            "scan {id} is {}: the session is complete once captured",
            scan.state.as_str()
        )));
    }
    let dir = ctx.session_dir(&id);
    if !std::fs::symlink_metadata(&dir).is_ok_and(|m| m.is_dir()) {
        return Err(ApiError::NotFound(format!("scan {id} has no session")));
    }
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let prefix = format!("{id}-session");
    tokio::task::spawn_blocking(move || {
        let mut out = ChannelWriter {
            tx: tx.clone(),
            buf: Vec::with_capacity(ChannelWriter::CHUNK),
        };
        if let Err(e) = super::tar::write_tree(&dir, &prefix, &mut out) {
            tracing::warn!(error = %e, "session archive aborted");
            let _ = tx.blocking_send(Err(e));
        }
    });
    let stream =
        futures_util::stream::unfold(rx, |mut rx| async move { rx.recv().await.map(|c| (c, rx)) });
    let disposition = format!("attachment; filename=\"{id}-session.tar\"");
    Ok((
        [
            (header::CONTENT_TYPE, "application/x-tar".to_string()),
            (header::CONTENT_DISPOSITION, disposition),
        ],
        Body::from_stream(stream),
    )
        .into_response())
}

fn rig_snapshot(ctx: &Ctx) -> super::RigStatus {
    ctx.rig.lock().unwrap_or_else(|p| p.into_inner()).clone()
}

async fn rig_status(State(ctx): State<Arc<Ctx>>) -> Json<super::RigStatus> {
    Json(rig_snapshot(&ctx))
}

/// Who sent `req`: the peer address (and a proxy's `X-Forwarded-For`, as given).
fn client_of(req: &Request) -> String {
    let peer = req
        .extensions()
        .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
        .map_or_else(|| "unknown".to_string(), |c| c.0.to_string());
    match req
        .headers()
        .get("x-forwarded-for")
        .and_then(|v| v.to_str().ok())
    {
        Some(f) => format!(
            "http {peer} (forwarded for {})",
            f.chars().take(100).collect::<String>()
        ),
        None => format!("http {peer}"),
    }
}

/// Journals an operator action in `STATE_DIR/operator.jsonl` (a failure to write it is logged,
/// never a reason to refuse a stop).
fn journal(ctx: &Ctx, action: &str, by: String, result: &Result<(), String>, scan: Option<String>) {
    let mut entry = crate::rig::oplog::OperatorEntry::now(action, by, &ctx.config.rig.port, result);
    entry.scan = scan;
    if let Err(e) = crate::rig::oplog::append(&ctx.state_dir, &entry) {
        tracing::error!(error = %e, action, "cannot write the operator log");
    }
}

/// The emergency stop: no token, never refused (always 200; what failed is in the body).
async fn rig_stop(State(ctx): State<Arc<Ctx>>, req: Request) -> Json<Value> {
    let client = client_of(&req);
    // Rig safe first (STOP straight to the rig), then the capture's cancel, then the latch.
    let hardware = match tokio::time::timeout(
        std::time::Duration::from_secs(5),
        ctx.pipeline.emergency_stop(&ctx.config.rig),
    )
    .await
    {
        Ok(r) => r,
        Err(_) => Err("the rig did not acknowledge STOP within 5 s".to_string()),
    };
    let stopped = worker::request_stop(&ctx, StopReason::EmergencyStop, None);
    let latched = worker::set_estop(&ctx, true).map_err(|e| e.to_string());
    tracing::warn!(%client, scan = ?stopped, rig = ?hardware, "emergency stop");
    if let Err(e) = &hardware {
        tracing::error!(error = %e, "emergency stop on the rig failed");
    }
    journal(&ctx, "stop", client, &hardware, stopped.clone());
    Json(json!({
        "rig": rig_snapshot(&ctx),
        "stopped_scan": stopped,
        "rig_stop_error": hardware.err(),
        "latch_error": latched.err(),
    }))
}

/// RESET: an operator's decision (token checked by the middleware), journalled. Refused while a
/// capture runs; the service's latch is cleared only once the rig acknowledged.
async fn rig_reset(
    State(ctx): State<Arc<Ctx>>,
    req: Request,
) -> Result<Json<super::RigStatus>, ApiError> {
    let client = client_of(&req);
    if let Some(id) = rig_snapshot(&ctx).scan {
        return Err(ApiError::Conflict(format!(
            "scan {id} is capturing on the rig: stop it first (POST /api/rig/stop or cancel it)"
        )));
    }
    let result = ctx.pipeline.reset(&ctx.config.rig).await;
    journal(&ctx, "reset", client.clone(), &result, None);
    match result {
        Ok(()) => {
            worker::set_estop(&ctx, false).map_err(ApiError::internal)?;
            tracing::warn!(%client, "rig reset by the operator; emergency stop cleared");
            Ok(Json(rig_snapshot(&ctx)))
        }
        Err(e) => {
            tracing::error!(%client, error = %e, "rig reset failed; the stop stays latched");
            Err(ApiError::Unavailable(format!(
                "the rig did not reset ({e}); the emergency stop stays latched"
            )))
        }
    }
}

async fn calibration(State(ctx): State<Arc<Ctx>>) -> Result<Json<Value>, ApiError> {
    let (cal, scan) = ctx.calibration_in_force().map_err(ApiError::internal)?;
    let source = if scan.is_some() { "fit" } else { "config" };
    Ok(Json(
        json!({"calibration": cal, "source": source, "scan": scan}),
    ))
}

async fn calibration_history(State(ctx): State<Arc<Ctx>>) -> Result<Json<Value>, ApiError> {
    let history = ctx.store.calibrations().map_err(ApiError::internal)?;
    Ok(Json(json!({ "history": history })))
}
