//! `StrictJson<T>`: a JSON body extractor that enforces the size limit, the content type, and
//! answers schema errors with 422 naming the offending field's path (`plan.step_deg`).

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, StatusCode};
use serde::de::DeserializeOwned;

use super::error::ApiError;

/// Largest accepted request body.
pub const BODY_LIMIT: usize = 16 * 1024;

/// A strictly parsed JSON body.
pub struct StrictJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for StrictJson<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let is_json = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| {
                v.split(';')
                    .next()
                    .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
            });
        if !is_json {
            return Err(ApiError::UnsupportedMediaType);
        }
        let bytes = Bytes::from_request(req, state).await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::TooLarge(BODY_LIMIT)
            } else {
                ApiError::BadRequest {
                    field: None,
                    message: format!("cannot read the body: {e}"),
                }
            }
        })?;
        parse(&bytes).map(StrictJson)
    }
}

/// Parse `bytes` as `T`, naming the field of the first error. The body must be a JSON object
/// (serde would otherwise accept a struct written as an array).
pub fn parse<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') => {}
        Some(b'[' | b'"' | b'0'..=b'9' | b'-' | b't' | b'f' | b'n') => {
            return Err(ApiError::Unprocessable {
                field: "(body)".into(),
                message: "must be a JSON object".into(),
            })
        }
        _ => {
            return Err(ApiError::BadRequest {
                field: None,
                message: "malformed JSON: expected an object".into(),
            })
        }
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let message = inner.to_string();
        if inner.is_syntax() || inner.is_eof() {
            return ApiError::BadRequest {
                field: None,
                message: format!("malformed JSON: {message}"),
            };
        }
        ApiError::Unprocessable {
            field: field_of(&path, &message),
            message,
        }
    })?;
    de.end().map_err(|e| ApiError::BadRequest {
        field: None,
        message: format!("malformed JSON: {e}"),
    })?;
    Ok(value)
}

/// The dotted path of the field an error is about: serde names unknown and missing fields in
/// the message (``unknown field `x` ``) with the path of their parent.
pub(crate) fn field_of(path: &str, message: &str) -> String {
    let named = ["unknown field `", "missing field `"]
        .iter()
        .find_map(|p| message.strip_prefix(p))
        .and_then(|rest| rest.split('`').next());
    let parent = if path == "." { "" } else { path };
    match named {
        // serde_path_to_error already ends the path with an unknown field's name.
        Some(name) if parent == name || parent.ends_with(&format!(".{name}")) => parent.to_string(),
        Some(name) if parent.is_empty() => name.to_string(),
        Some(name) => format!("{parent}.{name}"),
        None if parent.is_empty() => "(body)".to_string(),
        None => parent.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::model::ScanRequest;

    fn field(body: &str) -> String {
        match parse::<ScanRequest>(body.as_bytes()) {
            Err(ApiError::Unprocessable { field, .. }) => field,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn errors_name_the_field() {
        assert_eq!(field(r#"{"name": "a", "colour": 1}"#), "colour");
        assert_eq!(field(r#"{}"#), "name");
        assert_eq!(field(r#"{"name": 5}"#), "name");
        assert_eq!(field(r#"{"name": "a", "plan": 1}"#), "plan");
        assert_eq!(field(r#"[1, 2]"#), "(body)");
        assert!(matches!(
            parse::<ScanRequest>(b"{\"name\": "),
            Err(ApiError::BadRequest { .. })
        ));
        assert!(matches!(
            parse::<ScanRequest>(b"{\"name\": \"a\"} x"),
            Err(ApiError::BadRequest { .. })
        ));
        assert!(parse::<ScanRequest>(br#"{"name": "a"}"#).is_ok());
    }
}
