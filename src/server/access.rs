//! The access log: one line per request with its method, path, status and latency, at info
//! level under the target `btfrig::access` (`RUST_LOG=info,btfrig::access=warn` silences it).
//!
//! Only the path is logged: never a header (the bearer token travels in one) and never the
//! query string (a client may put anything there). A 5xx is logged as a warning. An event
//! stream is logged when its headers go out, so its latency is the time to the first byte.

use axum::extract::Request;
use axum::middleware::Next;
use axum::response::Response;

/// The middleware (`axum::middleware::from_fn(access::log)`), outermost so that it sees the
/// answers of the auth and body-limit layers too.
pub async fn log(req: Request, next: Next) -> Response {
    let method = req.method().clone();
    let path = req.uri().path().to_owned();
    let started = std::time::Instant::now();
    let response = next.run(req).await;
    let status = response.status().as_u16();
    let latency_ms = (started.elapsed().as_secs_f64() * 1e4).round() / 10.0;
    if status >= 500 {
        tracing::warn!(target: "btfrig::access", method = %method, path, status, latency_ms, "request");
    } else {
        tracing::info!(target: "btfrig::access", method = %method, path, status, latency_ms, "request");
    }
    response
}
