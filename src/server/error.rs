//! One error type for every handler: client mistakes are 4xx naming the field (not logged as
//! errors), internal faults are logged in detail and answered generically.

use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::json;

/// An API failure.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Malformed request (bad id, bad JSON syntax).
    #[error("{message}")]
    BadRequest {
        /// The offending field or parameter, when there is one.
        field: Option<String>,
        /// What is wrong.
        message: String,
    },
    /// Well-formed JSON with a bad field.
    #[error("{field}: {message}")]
    Unprocessable {
        /// Dotted path of the field.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Missing or wrong bearer token.
    #[error("{0}")]
    Unauthorized(&'static str),
    /// No such scan or file.
    #[error("{0}")]
    NotFound(String),
    /// Not possible in the scan's state.
    #[error("{0}")]
    Conflict(String),
    /// Body over the limit.
    #[error("request body exceeds {0} bytes")]
    TooLarge(usize),
    /// Not `application/json`.
    #[error("expected content-type application/json")]
    UnsupportedMediaType,
    /// The rig could not do what was asked (it did not answer, the port is held elsewhere).
    #[error("{0}")]
    Unavailable(String),
    /// The state directory's disk is full: nothing could be written (507, saying so).
    #[error("the state directory's disk is full; free space there and retry")]
    DiskFull(String),
    /// A fault on our side; the detail is logged, not sent.
    #[error("internal error")]
    Internal(String),
}

impl ApiError {
    /// An internal fault from anything displayable; a full disk (SQLite's "database or disk is
    /// full", ENOSPC) is told apart, because the operator can fix it.
    pub fn internal(e: impl std::fmt::Display) -> ApiError {
        let detail = e.to_string();
        if crate::session::atomic::says_disk_full(&detail) {
            ApiError::DiskFull(detail)
        } else {
            ApiError::Internal(detail)
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, field) = match &self {
            ApiError::BadRequest { field, .. } => (StatusCode::BAD_REQUEST, field.clone()),
            ApiError::Unprocessable { field, .. } => {
                (StatusCode::UNPROCESSABLE_ENTITY, Some(field.clone()))
            }
            ApiError::Unauthorized(_) => (StatusCode::UNAUTHORIZED, None),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, None),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, None),
            ApiError::TooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, None),
            ApiError::UnsupportedMediaType => (StatusCode::UNSUPPORTED_MEDIA_TYPE, None),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, None),
            ApiError::DiskFull(detail) => {
                tracing::error!(%detail, "disk full answering a request");
                (StatusCode::INSUFFICIENT_STORAGE, None)
            }
            ApiError::Internal(detail) => {
                tracing::error!(%detail, "internal error answering a request");
                (StatusCode::INTERNAL_SERVER_ERROR, None)
            }
        };
        let body = json!({"error": self.to_string(), "field": field});
        let mut response = (status, axum::Json(body)).into_response();
        if status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_full_disk_is_told_apart_from_other_internal_faults() {
        let full = ApiError::internal("scan database: database or disk is full");
        assert!(matches!(full, ApiError::DiskFull(_)));
        assert_eq!(
            full.into_response().status(),
            StatusCode::INSUFFICIENT_STORAGE
        );
        let other = ApiError::internal("scan database: no such table");
        assert_eq!(
            other.into_response().status(),
            StatusCode::INTERNAL_SERVER_ERROR
        );
    }
}
