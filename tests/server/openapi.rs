//! The OpenAPI document is generated from the handlers (`utoipa`): it lists exactly the routes
//! the service has, each one is routed, and what the service answers (and what a client
//! sends) validates against its schemas.

use serde_json::{json, Value};

use crate::common::*;
use btfrig::server::client::Server;

/// Every operation of the service, as a client sees them.
pub const OPERATIONS: &[(&str, &str)] = &[
    ("get", "/"),
    ("get", "/api/openapi.json"),
    ("get", "/api/health"),
    ("get", "/api/scans"),
    ("post", "/api/scans"),
    ("get", "/api/scans/{id}"),
    ("post", "/api/scans/{id}/cancel"),
    ("get", "/api/scans/{id}/events"),
    ("get", "/api/scans/{id}/report"),
    ("get", "/api/scans/{id}/images"),
    ("get", "/api/scans/{id}/images/{name}"),
    ("get", "/api/scans/{id}/frames/{index}"),
    ("get", "/api/scans/{id}/session"),
    ("get", "/api/scans/{id}/session.tar"),
    ("get", "/api/rig"),
    ("post", "/api/rig/stop"),
    ("post", "/api/rig/reset"),
    ("get", "/api/rig/events"),
    ("get", "/api/calibration"),
    ("get", "/api/calibration/history"),
    ("get", "/api/events"),
];

/// The served document with a validator per schema.
pub struct Doc {
    doc: Value,
}

impl Doc {
    pub async fn fetch(s: &Server) -> Doc {
        let r = get(s, "/api/openapi.json").await;
        assert_eq!(r.status, 200);
        assert_eq!(r.header("content-type"), Some("application/json"));
        Doc {
            doc: r.json().expect("openapi json"),
        }
    }

    /// `(method, path)` of every operation in the document.
    pub fn operations(&self) -> Vec<(String, String)> {
        let mut ops = Vec::new();
        for (path, item) in self.doc["paths"].as_object().expect("paths") {
            for method in item.as_object().expect("path item").keys() {
                ops.push((method.clone(), path.clone()));
            }
        }
        ops.sort();
        ops
    }

    fn operation(&self, method: &str, path: &str) -> &Value {
        let op = &self.doc["paths"][path][method];
        assert!(op.is_object(), "the document lacks {method} {path}");
        op
    }

    /// A validator for `schema`, its `$ref`s resolved against the document's components.
    fn validator(&self, schema: &Value) -> jsonschema::Validator {
        let root = json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "components": self.doc["components"],
            "allOf": [schema],
        });
        jsonschema::validator_for(&root).unwrap_or_else(|e| panic!("schema {schema}: {e}"))
    }

    fn check(&self, what: &str, schema: &Value, body: &Value) {
        let v = self.validator(schema);
        let errors: Vec<String> = v
            .iter_errors(body)
            .map(|e| format!("{} at {}", e, e.instance_path()))
            .collect();
        assert!(
            errors.is_empty(),
            "{what} does not validate: {errors:?}\n{body}"
        );
    }

    /// Whether a JSON body of this status is documented (its schema), else panics.
    pub fn response_schema(&self, method: &str, path: &str, status: u16) -> Value {
        let responses = &self.operation(method, path)["responses"];
        let r = &responses[status.to_string()];
        assert!(
            r.is_object(),
            "{method} {path}: status {status} is not documented (documented: {:?})",
            responses.as_object().map(|o| o.keys().collect::<Vec<_>>())
        );
        r["content"]["application/json"]["schema"].clone()
    }

    /// `body` is a documented JSON answer of `method path` with `status`.
    pub fn validate_response(&self, method: &str, path: &str, status: u16, body: &Value) {
        let schema = self.response_schema(method, path, status);
        assert!(
            !schema.is_null(),
            "{method} {path} {status}: no JSON schema documented"
        );
        self.check(&format!("{method} {path} {status}"), &schema, body);
    }

    /// The request body schema of `method path`.
    fn request_schema(&self, method: &str, path: &str) -> Value {
        self.operation(method, path)["requestBody"]["content"]["application/json"]["schema"].clone()
    }

    /// Whether `body` is a valid request body of `method path`.
    pub fn request_is_valid(&self, method: &str, path: &str, body: &Value) -> bool {
        self.validator(&self.request_schema(method, path))
            .is_valid(body)
    }

    /// A component schema by name.
    pub fn component(&self, name: &str) -> Value {
        json!({"$ref": format!("#/components/schemas/{name}")})
    }

    pub fn validate_component(&self, name: &str, body: &Value) {
        self.check(name, &self.component(name), body);
    }
}

/// Fill a path template with real values.
fn concrete(path: &str, id: &str, image: &str) -> String {
    path.replace("{id}", id)
        .replace("{name}", image)
        .replace("{index}", "0")
}

/// On a server with the done scan `id`: the document lists exactly [`OPERATIONS`]; every one is
/// routed (no fallback 404, no 405) and its JSON answers validate; SSE data validates; the
/// request bodies the service accepts validate and one it refuses does not. Ends with the
/// emergency stop latched and cleared again.
pub async fn check_document(s: &Server, id: &str) {
    let doc = Doc::fetch(s).await;
    assert_eq!(doc.doc["openapi"], "3.1.0");
    let mut want: Vec<(String, String)> = OPERATIONS
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    want.sort();
    assert_eq!(doc.operations(), want, "the document's operations");

    let images = get(s, &format!("/api/scans/{id}/images")).await;
    let image = images.json().expect("json")["images"][0]["name"]
        .as_str()
        .expect("an image")
        .to_string();
    let streams = ["/events"];
    for (method, path) in OPERATIONS.iter().filter(|(m, _)| *m == "get") {
        let url = concrete(path, id, &image);
        if streams.iter().any(|e| path.ends_with(e)) {
            continue; // below, event by event
        }
        let r = get(s, &url).await;
        assert_ne!(r.status, 405, "{method} {url}: not routed");
        assert!(
            !(r.status == 404 && r.text().contains("no such endpoint")),
            "{method} {url}: not routed"
        );
        let json_body = r
            .header("content-type")
            .is_some_and(|t| t.starts_with("application/json"));
        if json_body && *path != "/api/openapi.json" {
            doc.validate_response(method, path, r.status, &r.json().expect("json"));
        } else {
            // Not JSON: the status is documented with the content type served.
            let served = r.header("content-type").unwrap_or("").to_string();
            let media = served.split(';').next().unwrap_or("").trim().to_string();
            let documented = &doc.operation(method, path)["responses"][r.status.to_string()];
            assert!(
                documented["content"][&media].is_object(),
                "{method} {path} {}: {media} not documented: {documented}",
                r.status
            );
        }
    }
    // Event streams: the first event's data is a documented schema.
    for (path, event, schema) in [
        ("/api/events".to_string(), "rig", "RigStatus"),
        ("/api/rig/events".to_string(), "rig", "RigStatus"),
        (format!("/api/scans/{id}/events"), "scan", "Scan"),
    ] {
        let mut st = btfrig::server::client::stream(
            s,
            &btfrig::server::client::Request {
                method: "GET",
                path: &path,
                ..Default::default()
            },
        )
        .await
        .expect("sse");
        assert_eq!(st.status, 200, "{path}");
        let (name, data) = st.next_event().await.expect("event").expect("an event");
        assert_eq!(name, event, "{path}");
        doc.validate_component(schema, &serde_json::from_str(&data).expect("event json"));
    }
    // Filters and errors of the listing.
    let r = get(s, "/api/scans?state=done&limit=1").await;
    assert_eq!(r.header("x-total-count").map(str::is_empty), Some(false));
    doc.validate_response("get", "/api/scans", 200, &r.json().expect("json"));
    let r = get(s, "/api/scans?limit=zero").await;
    assert_eq!(r.status, 400);
    let e = r.json().expect("json");
    assert_eq!(e["field"], "limit", "{e}");
    doc.validate_response("get", "/api/scans", 400, &e);

    // Requests: what the service accepts validates; an unknown field is refused by both.
    for body in [
        json!({"name": "a"}),
        json!({"name": "b", "plan": {"step_deg": 40.0}, "fit": {"estimate": "reflectance"}}),
        json!({"name": "c", "not_before": "2999-01-01T00:00:00Z"}),
    ] {
        assert!(
            doc.request_is_valid("post", "/api/scans", &body),
            "{body} does not validate"
        );
        let r = post(s, "/api/scans", Some(&body.to_string()), Some(TOKEN)).await;
        assert_eq!(r.status, 201, "{}", r.text());
        let created = r.json().expect("json");
        doc.validate_response("post", "/api/scans", 201, &created);
        let cancel = format!("/api/scans/{}/cancel", created["id"].as_str().expect("id"));
        let r = post(s, &cancel, None, Some(TOKEN)).await;
        doc.validate_response(
            "post",
            "/api/scans/{id}/cancel",
            r.status,
            &r.json().expect("json"),
        );
    }
    let unknown = json!({"name": "d", "colour": "red"});
    assert!(!doc.request_is_valid("post", "/api/scans", &unknown));
    let r = post(s, "/api/scans", Some(&unknown.to_string()), Some(TOKEN)).await;
    assert_eq!(r.status, 422);
    doc.validate_response("post", "/api/scans", 422, &r.json().expect("json"));
    let r = post(s, "/api/scans", Some(r#"{"name": "e"}"#), None).await;
    doc.validate_response("post", "/api/scans", 401, &r.json().expect("json"));
    let r = post(s, &format!("/api/scans/{id}/cancel"), None, Some(TOKEN)).await;
    assert_eq!(r.status, 409);
    doc.validate_response(
        "post",
        "/api/scans/{id}/cancel",
        409,
        &r.json().expect("json"),
    );

    // The rig's two mutating operations, last: stop latches, reset clears.
    // The stop needs no token, in the document and in fact; the reset needs the bearer token.
    let security = |path: &str| doc.doc["paths"][path]["post"]["security"].clone();
    assert_eq!(security("/api/rig/stop"), json!([{}]), "stop: no security");
    assert_eq!(security("/api/rig/reset"), json!([{"bearer": []}]));
    let r = post(s, "/api/rig/stop", None, None).await;
    assert_eq!(r.status, 200, "{}", r.text());
    doc.validate_response("post", "/api/rig/stop", 200, &r.json().expect("json"));
    // A reset is refused (409) while a capture still winds down after the stop.
    let start = std::time::Instant::now();
    loop {
        let r = post(s, "/api/rig/reset", None, Some(TOKEN)).await;
        doc.validate_response("post", "/api/rig/reset", r.status, &r.json().expect("json"));
        if r.status == 200 {
            break;
        }
        assert_eq!(r.status, 409, "{}", r.text());
        assert!(
            start.elapsed() < std::time::Duration::from_secs(20),
            "the stopped capture never ended: {}",
            r.text()
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}
