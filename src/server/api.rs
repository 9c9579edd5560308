//! The routes: `fn app(ctx) -> Router`. Every mutating request needs the bearer token, and so
//! does every read of scans, frames, reports and archives unless `[server] public_read` (by
//! default: only on a loopback address). Always open: the emergency stop (`POST /api/rig/stop`,
//! never refused, logged with the client's address), the rig's state and events, the dashboard
//! page, health and the OpenAPI document.
//!
//! Every route is registered through `utoipa_axum`'s `routes!`, so the OpenAPI document
//! (`GET /api/openapi.json`, [`openapi_document`]) is generated from the handlers' annotations
//! and the DTOs' types and cannot leave a route out.

use std::sync::Arc;

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, Path, Query, Request, State};
use axum::http::{header, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::{Json, Router};
use serde_json::{json, Value};
use utoipa::OpenApi as _;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::auth::Auth;
use super::error::ApiError;
use super::events::{self, Event, Filter};
use super::files;
use super::json::{StrictJson, BODY_LIMIT};
use super::model::{
    is_valid_id, merged_plan, new_id, now_rfc3339, parse_time, CalibrationHistory,
    CalibrationInForce, ErrorBody, Health, ImageList, ImageRef, Scan, ScanQuery, ScanRequest,
    ScanState, SessionSummary, StopAnswer, MAX_NAME_CHARS,
};
use super::worker;
use super::{Ctx, StopReason};
use crate::rig::plan::Plan;

/// The dashboard page.
pub const DASHBOARD: &str = include_str!("dashboard.html");

/// The document's frame: title, tags, the bearer scheme; the paths come from the handlers.
#[derive(utoipa::OpenApi)]
#[openapi(
    info(
        title = "btfrig scan service",
        description = "Queue scans on the lighting rig, follow them, download their results. \
            Every POST needs `Authorization: Bearer TOKEN`, and so does every read of scans, \
            frames, reports, images, archives, calibrations and events unless [server] \
            public_read (default: only on a loopback address); a `btfrig_token` cookie counts \
            for reads. Always open: POST /api/rig/stop (the emergency stop, never refused), \
            GET /api/rig, /api/rig/events, /api/health, /api/openapi.json and the dashboard \
            (see docs/server.md). Errors answer `{error, field}` naming the field or parameter.",
        version = env!("CARGO_PKG_VERSION"),
    ),
    modifiers(&BearerScheme),
    tags(
        (name = "scans", description = "The queue: submit, list, follow, cancel"),
        (name = "results", description = "A scan's report, images, frames and session"),
        (name = "rig", description = "The rig's state and the emergency stop"),
        (name = "calibration", description = "The rig calibration in force and its history"),
        (name = "service", description = "The service itself"),
    )
)]
struct ApiDoc;

/// Adds the `bearer` security scheme the mutating operations name.
struct BearerScheme;

impl utoipa::Modify for BearerScheme {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
        doc.components
            .get_or_insert_with(Default::default)
            .add_security_scheme(
                "bearer",
                SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)),
            );
    }
}

/// Every route, each with its part of the document.
fn routes() -> OpenApiRouter<Arc<Ctx>> {
    let api = OpenApiRouter::new()
        .routes(routes!(openapi_json))
        .routes(routes!(health))
        .routes(routes!(create_scan, list_scans))
        .routes(routes!(get_scan))
        .routes(routes!(cancel_scan))
        .routes(routes!(scan_events))
        .routes(routes!(report))
        .routes(routes!(list_images))
        .routes(routes!(image))
        .routes(routes!(frame))
        .routes(routes!(session_summary))
        .routes(routes!(session_tar))
        .routes(routes!(rig_status))
        .routes(routes!(rig_stop))
        .routes(routes!(rig_reset))
        .routes(routes!(rig_events))
        .routes(routes!(calibration))
        .routes(routes!(calibration_history))
        .routes(routes!(all_events))
        .fallback(|| async { ApiError::NotFound("no such endpoint".into()) });
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(dashboard))
        .nest("/api", api)
}

/// The OpenAPI 3.1 document of every route.
pub fn openapi_document() -> utoipa::openapi::OpenApi {
    routes().into_openapi()
}

/// Every route of the service.
pub fn app(ctx: Arc<Ctx>) -> Router {
    let (router, _) = routes().split_for_parts();
    router
        .layer(middleware::from_fn_with_state(ctx.clone(), require_token))
        .layer(DefaultBodyLimit::max(BODY_LIMIT))
        .layer(middleware::from_fn(super::access::log))
        .with_state(ctx)
}

/// Scans on the dashboard's first page (it asks for the same page size).
const DASHBOARD_PAGE: usize = 20;

/// The dashboard with its first page embedded: the newest scans, how many there are, the scans
/// still running, the newest finished one and the rig state; only the rig state when reads need
/// the token (the page itself needs none, and then asks for it). `<` is escaped in the JSON so
/// that no scan name can close the script element.
#[utoipa::path(get, path = "/", tag = "service",
    responses((status = 200, description = "The dashboard page (HTML, with its first page of scans embedded when reads are public)", content_type = "text/html")))]
async fn dashboard(State(ctx): State<Arc<Ctx>>) -> Html<String> {
    if !ctx.public_read {
        let initial = json!({"scans": null, "rig": rig_snapshot(&ctx), "reads_need_token": true})
            .to_string()
            .replace('<', "\\u003c");
        return Html(DASHBOARD.replacen("/*INITIAL*/null", &initial, 1));
    }
    let scans = ctx.store.list();
    let first = ScanQuery {
        limit: Some(DASHBOARD_PAGE),
        ..ScanQuery::default()
    };
    let (page, total) = first.select(&scans);
    let live: Vec<&Scan> = scans.iter().filter(|s| !s.state.is_terminal()).collect();
    let latest_done = scans.iter().rev().find(|s| s.state == ScanState::Done);
    // Its images are listed too, so that the page builds the figures before its load event
    // (a screenshot then shows them).
    let latest_images = latest_done.map(|s| files::images_in_all(&ctx.image_dirs(&s.id)));
    // And its speed-against-error curve: the report's solver and (iteration, seconds, rms).
    let latest_curve = latest_done.and_then(|s| curve_of(&ctx.fit_dir(&s.id)));
    // And what its session holds (the exposures of each position).
    let latest_session = latest_done.and_then(|s| session_summary_of(&ctx.session_dir(&s.id)));
    // The rig panel names the scans it mentions, which may be on no page shown.
    let rig = rig_snapshot(&ctx);
    let names: serde_json::Map<String, Value> = scans
        .iter()
        .filter(|s| Some(&s.id) == rig.scan.as_ref() || Some(&s.id) == rig.last_scan.as_ref())
        .map(|s| (s.id.clone(), Value::String(s.name.clone())))
        .collect();
    // The calibration panel: the history (a fit's refined calibration, accepted or rejected).
    let calibrations = calibration_history_of(&ctx).ok();
    let initial = json!({
        "calibrations": calibrations,
        "names": names,
        "scans": page,
        "total": total,
        "live": live,
        "latest_done": latest_done,
        "latest_images": latest_images,
        "latest_curve": latest_curve,
        "latest_session": latest_session,
        "rig": rig,
        "reads_need_token": false,
    })
    .to_string()
    .replace('<', "\\u003c");
    Html(DASHBOARD.replacen("/*INITIAL*/null", &initial, 1))
}

/// The part of a fit's report.json the dashboard draws: the speed-against-error curve's
/// `solver`, `history` and `note`, the held-out comparisons' `holdout` and `--estimate auto`'s
/// `model_selection`; `None` when the
/// report is missing or unreadable (the page then asks for it).
fn curve_of(fit_dir: &std::path::Path) -> Option<Value> {
    let path = files::regular_file_in(fit_dir, "report.json")?;
    let report: Value = serde_json::from_slice(&std::fs::read(path).ok()?).ok()?;
    Some(json!({
        "solver": report.get("solver"),
        "history": report.get("history"),
        "note": report.get("note"),
        "holdout": report.get("holdout"),
        "model_selection": report.get("model_selection"),
    }))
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
    next.run(req).await
}

#[utoipa::path(get, path = "/openapi.json", tag = "service",
    responses((status = 200, description = "This document (OpenAPI 3.1)", content_type = "application/json")))]
async fn openapi_json() -> Response {
    static DOC: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let doc = DOC.get_or_init(|| {
        openapi_document()
            .to_pretty_json()
            .unwrap_or_else(|e| format!("{{\"error\": \"openapi: {e}\"}}"))
    });
    ([(header::CONTENT_TYPE, "application/json")], doc.as_str()).into_response()
}

#[utoipa::path(get, path = "/health", tag = "service",
    responses((status = 200, description = "The service answers", body = Health)))]
async fn health() -> Json<Health> {
    Json(Health { ok: true })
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
                // "fit.<field>: why" names its field; the error repeats it in front.
                match message.split_once(':') {
                    Some((f, why)) if f.trim().starts_with("fit") => ApiError::Unprocessable {
                        field: f.trim().to_string(),
                        message: why.trim().to_string(),
                    },
                    _ => ApiError::Unprocessable {
                        field: "fit".into(),
                        message,
                    },
                }
            })?;
    }
    Ok(())
}

#[utoipa::path(post, path = "/scans", tag = "scans", request_body = ScanRequest,
    security(("bearer" = [])),
    responses(
        (status = 201, description = "Queued; `Location` names it", body = Scan,
            headers(("location" = String, description = "/api/scans/{id}"))),
        (status = 400, description = "Malformed JSON", body = ErrorBody),
        (status = 401, description = "Missing or wrong bearer token", body = ErrorBody),
        (status = 413, description = "Body over 16 KiB", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
        (status = 422, description = "A field is wrong; `field` names it", body = ErrorBody),
    ))]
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

/// Header of `GET /api/scans`: how many scans match the filters (the page may hold fewer).
pub const TOTAL_COUNT: &str = "x-total-count";

#[utoipa::path(get, path = "/scans", tag = "scans",
    params(
        ("state" = Option<String>, Query, description = "Only these states, comma-separated (`failed,cancelled`)"),
        ("name" = Option<String>, Query, description = "Only names containing this, ignoring case"),
        ("from" = Option<String>, Query, description = "Submitted on or after this day (`2026-12-15`, UTC) or RFC 3339 time"),
        ("to" = Option<String>, Query, description = "Submitted on or before this day (UTC), or before this RFC 3339 time"),
        ("limit" = Option<usize>, Query, description = "At most this many (1..=1000; all when absent)"),
        ("offset" = Option<usize>, Query, description = "Skip this many of the newest matches"),
    ),
    responses(
        (status = 200, description = "The matching scans, newest first", body = Vec<Scan>,
            headers(("x-total-count" = usize, description = "How many scans match in all"))),
        (status = 400, description = "A bad parameter; `field` names it", body = ErrorBody),
    ))]
async fn list_scans(
    State(ctx): State<Arc<Ctx>>,
    Query(pairs): Query<Vec<(String, String)>>,
) -> Result<Response, ApiError> {
    let query = ScanQuery::parse(&pairs).map_err(|(field, message)| ApiError::BadRequest {
        message: format!("{field}: {message}"),
        field: Some(field),
    })?;
    let (page, total) = query.select(&ctx.store.list());
    Ok(([(TOTAL_COUNT, total.to_string())], Json(page)).into_response())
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

#[utoipa::path(get, path = "/scans/{id}", tag = "scans",
    params(("id" = String, Path, description = "Scan id: 16 lowercase hex digits")),
    responses(
        (status = 200, description = "The scan", body = Scan),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan", body = ErrorBody),
    ))]
async fn get_scan(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Json<Scan>, ApiError> {
    Ok(Json(scan_of(&ctx, &id)?))
}

#[utoipa::path(post, path = "/scans/{id}/cancel", tag = "scans",
    security(("bearer" = [])),
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "Cancelled (it was queued or fitting)", body = Scan),
        (status = 202, description = "Capturing: it stops at its next cancel check, rig safe", body = Scan),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 401, description = "Missing or wrong bearer token", body = ErrorBody),
        (status = 404, description = "No such scan", body = ErrorBody),
        (status = 409, description = "Already done, failed or cancelled", body = ErrorBody),
    ))]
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

#[utoipa::path(get, path = "/scans/{id}/events", tag = "scans",
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "Server-sent events `scan` (data: a Scan) from its current state until it ends", content_type = "text/event-stream", body = String),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan", body = ErrorBody),
    ))]
async fn scan_events(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let scan = scan_of(&ctx, &id)?;
    Ok(events::sse(&ctx, vec![Event::Scan(Box::new(scan))], Filter::Scan(id)).into_response())
}

#[utoipa::path(get, path = "/events", tag = "scans",
    responses((status = 200, description = "Server-sent events: `rig` (data: RigStatus), then `scan` (data: a Scan) for every scan not yet ended and every change after", content_type = "text/event-stream", body = String)))]
async fn all_events(State(ctx): State<Arc<Ctx>>) -> Response {
    let mut initial: Vec<Event> = vec![Event::Rig(Box::new(rig_snapshot(&ctx)))];
    initial.extend(
        ctx.store
            .list()
            .into_iter()
            .filter(|s| !s.state.is_terminal())
            .map(|s| Event::Scan(Box::new(s))),
    );
    events::sse(&ctx, initial, Filter::All).into_response()
}

#[utoipa::path(get, path = "/rig/events", tag = "rig",
    responses((status = 200, description = "Server-sent events `rig` (data: RigStatus)", content_type = "text/event-stream", body = String)))]
async fn rig_events(State(ctx): State<Arc<Ctx>>) -> Response {
    events::sse(
        &ctx,
        vec![Event::Rig(Box::new(rig_snapshot(&ctx)))],
        Filter::Rig,
    )
    .into_response()
}

async fn serve_file(path: std::path::PathBuf, name: &str) -> Result<Response, ApiError> {
    let bytes = tokio::fs::read(&path)
        .await
        .map_err(|_| ApiError::NotFound(format!("no file {name}")))?;
    Ok(([(header::CONTENT_TYPE, files::content_type(name))], bytes).into_response())
}

#[utoipa::path(get, path = "/scans/{id}/report", tag = "results",
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "The fit's report.json (docs/session-format.md, DESIGN.md's keys)", content_type = "application/json", body = Object),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan, or no report", body = ErrorBody),
        (status = 409, description = "Not done yet", body = ErrorBody),
    ))]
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

#[utoipa::path(get, path = "/scans/{id}/images", tag = "results",
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "The images the fit wrote (images/ and, with `holdout`, the held-out comparisons of holdout/)", body = ImageList),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan", body = ErrorBody),
    ))]
async fn list_images(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Json<ImageList>, ApiError> {
    scan_of(&ctx, &id)?;
    let images = files::images_in_all(&ctx.image_dirs(&id))
        .into_iter()
        .map(|name| ImageRef {
            url: format!("/api/scans/{id}/images/{name}"),
            name,
        })
        .collect();
    Ok(Json(ImageList { images }))
}

#[utoipa::path(get, path = "/scans/{id}/images/{name}", tag = "results",
    params(("id" = String, Path, description = "Scan id"), ("name" = String, Path, description = "A plain file name from the image list")),
    responses(
        (status = 200, description = "The image", content_type = "image/png", body = Vec<u8>),
        (status = 400, description = "Malformed id or name", body = ErrorBody),
        (status = 404, description = "No such scan or image", body = ErrorBody),
    ))]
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
    let path = files::image_in_all(&ctx.image_dirs(&id), &name)
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no image {name}")))?;
    serve_file(path, &name).await
}

#[utoipa::path(get, path = "/scans/{id}/frames/{index}", tag = "results",
    params(("id" = String, Path, description = "Scan id"), ("index" = usize, Path, description = "Plan index of the frame"),
        ("exposure" = Option<usize>, Query, description = "Which exposure of a bracketed frame: the K-th of the session's `camera.exposures_s` (0, the default, is the reference)")),
    responses(
        (status = 200, description = "The captured frame as recorded (PNG or TIFF), live during the capture",
            content((Vec<u8> = "image/png"), (Vec<u8> = "image/tiff"))),
        (status = 400, description = "Malformed id, index or exposure", body = ErrorBody),
        (status = 404, description = "No such scan, frame or exposure", body = ErrorBody),
    ))]
async fn frame(
    State(ctx): State<Arc<Ctx>>,
    Path((id, index)): Path<(String, String)>,
    Query(pairs): Query<Vec<(String, String)>>,
) -> Result<Response, ApiError> {
    scan_of(&ctx, &id)?;
    let index: usize = index.parse().map_err(|_| ApiError::BadRequest {
        field: Some("index".into()),
        message: "frame index must be a non-negative integer".into(),
    })?;
    let mut exposure = 0usize;
    for (key, value) in &pairs {
        match key.as_str() {
            "exposure" => {
                exposure = value.parse().map_err(|_| ApiError::BadRequest {
                    field: Some("exposure".into()),
                    message: "exposure must be a non-negative integer (0 is the reference)".into(),
                })?
            }
            other => {
                return Err(ApiError::BadRequest {
                    field: Some(other.to_string()),
                    message: format!("unknown parameter {other:?} (only exposure)"),
                })
            }
        }
    }
    let dir = ctx.session_dir(&id);
    let manifest: Value = tokio::fs::read(dir.join("session.json"))
        .await
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no session yet")))?;
    let record = manifest["frames"]
        .as_array()
        .and_then(|frames| {
            frames
                .iter()
                .find(|f| f["index"].as_u64() == Some(index as u64))
        })
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no frame {index}")))?;
    let file = match exposure {
        0 => record["file"].as_str(),
        k => record["bracket"]
            .as_array()
            .and_then(|b| b.get(k - 1))
            .and_then(|b| b["file"].as_str()),
    }
    .ok_or_else(|| {
        ApiError::NotFound(format!(
            "scan {id} frame {index} has no exposure {exposure}"
        ))
    })?;
    let path = files::regular_file_in(&dir, file)
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} frame {index}: file not servable")))?;
    let name = file.to_string();
    serve_file(path, &name).await
}

#[utoipa::path(get, path = "/scans/{id}/session", tag = "results",
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "What the scan's session holds: frames, plan, the exposures of every position", body = SessionSummary),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan, or no session yet", body = ErrorBody),
    ))]
async fn session_summary(
    State(ctx): State<Arc<Ctx>>,
    Path(id): Path<String>,
) -> Result<Json<SessionSummary>, ApiError> {
    scan_of(&ctx, &id)?;
    let dir = ctx.session_dir(&id);
    tokio::task::spawn_blocking(move || session_summary_of(&dir))
        .await
        .ok()
        .flatten()
        .map(Json)
        .ok_or_else(|| ApiError::NotFound(format!("scan {id} has no session yet")))
}

/// The summary of the session in `dir`; `None` when it has no readable manifest (yet).
fn session_summary_of(dir: &std::path::Path) -> Option<SessionSummary> {
    let m = crate::session::Manifest::load(dir).ok()?;
    let taken: std::collections::HashSet<usize> = m.frames.iter().map(|f| f.index).collect();
    Some(SessionSummary {
        frames: m.frames.len(),
        planned: m.plan.len(),
        complete: m.complete && m.plan.iter().all(|p| taken.contains(&p.index)),
        images: m.frames.iter().map(|f| 1 + f.bracket.len()).sum(),
        exposures_s: crate::session::inspect::exposures_of(&m),
        format_version: m.format_version,
    })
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

#[utoipa::path(get, path = "/scans/{id}/session.tar", tag = "results",
    params(("id" = String, Path, description = "Scan id")),
    responses(
        (status = 200, description = "The recorded session as a tar archive (regular files only)", content_type = "application/x-tar", body = Vec<u8>),
        (status = 400, description = "Malformed id", body = ErrorBody),
        (status = 404, description = "No such scan or session", body = ErrorBody),
        (status = 409, description = "Still queued or capturing", body = ErrorBody),
    ))]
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

#[utoipa::path(get, path = "/rig", tag = "rig",
    responses((status = 200, description = "What the rig is doing, the emergency-stop latch, the last position", body = super::RigStatus)))]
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
#[utoipa::path(post, path = "/rig/stop", tag = "rig",
    security(()),
    responses(
        (status = 200, description = "Always: STOP was sent to the rig at once, the capture stopped, the latch set; what failed, if anything, is in the body", body = StopAnswer),
    ))]
async fn rig_stop(State(ctx): State<Arc<Ctx>>, req: Request) -> Json<StopAnswer> {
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
    tracing::warn!(
        %client,
        scan = stopped.as_deref().unwrap_or(""),
        rig = hardware.as_ref().err().map_or("stopped", String::as_str),
        "emergency stop"
    );
    if let Err(e) = &hardware {
        tracing::error!(error = %e, "emergency stop on the rig failed");
    }
    journal(&ctx, "stop", client, &hardware, stopped.clone());
    Json(StopAnswer {
        rig: rig_snapshot(&ctx),
        stopped_scan: stopped,
        rig_stop_error: hardware.err(),
        latch_error: latched.err(),
    })
}

/// RESET: an operator's decision (token checked by the middleware), journalled. Refused while a
/// capture runs; the service's latch is cleared only once the rig acknowledged.
#[utoipa::path(post, path = "/rig/reset", tag = "rig",
    security(("bearer" = [])),
    responses(
        (status = 200, description = "The rig was RESET (it must home again) and the emergency-stop latch cleared", body = super::RigStatus),
        (status = 401, description = "Missing or wrong bearer token", body = ErrorBody),
        (status = 409, description = "A capture is running on the rig", body = ErrorBody),
        (status = 503, description = "The rig did not reset; the stop stays latched", body = ErrorBody),
    ))]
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

#[utoipa::path(get, path = "/calibration", tag = "calibration",
    responses((status = 200, description = "The calibration in force: the latest a fit refined, else the config's", body = CalibrationInForce)))]
async fn calibration(State(ctx): State<Arc<Ctx>>) -> Result<Json<CalibrationInForce>, ApiError> {
    let (calibration, scan) = ctx.calibration_in_force().map_err(ApiError::internal)?;
    let source = if scan.is_some() { "fit" } else { "config" };
    Ok(Json(CalibrationInForce {
        calibration,
        source: source.into(),
        scan,
    }))
}

#[utoipa::path(get, path = "/calibration/history", tag = "calibration",
    responses((status = 200, description = "Every stored calibration, oldest first, accepted or rejected (with its reasons), and the entry in force", body = CalibrationHistory)))]
async fn calibration_history(
    State(ctx): State<Arc<Ctx>>,
) -> Result<Json<CalibrationHistory>, ApiError> {
    Ok(Json(calibration_history_of(&ctx)?))
}

/// The history and the entry in force.
fn calibration_history_of(ctx: &Ctx) -> Result<CalibrationHistory, ApiError> {
    let history = ctx.store.calibrations().map_err(ApiError::internal)?;
    let (_, row) = super::calibration::in_force(&ctx.store, &ctx.config.calibration)
        .map_err(ApiError::internal)?;
    Ok(CalibrationHistory {
        history,
        in_force: row.map(|r| r.seq),
    })
}
