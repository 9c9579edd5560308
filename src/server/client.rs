//! The HTTP client behind `btfrig scan ...` and the tests, on `reqwest` (rustls for `https://`
//! behind a reverse proxy, plain `http://` otherwise): whole responses, and an incremental
//! reader for server-sent events.
//!
//! Connections are not pooled: each request opens its own, as a command-line client makes few,
//! and a pooled connection would outlive the tokio runtime of the test that opened it.

use std::sync::OnceLock;

/// A client failure.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The URL is not `http[s]://host:port[/prefix]`.
    #[error("server url {0:?}: expected http://HOST:PORT or https://HOST[:PORT]")]
    Url(String),
    /// The request could not be built (a bad method or header).
    #[error("request: {0}")]
    Request(String),
    /// Network or protocol failure.
    #[error("{addr}: {source}")]
    Http {
        /// The server.
        addr: String,
        /// What failed (with its causes, see [`std::error::Error::source`]).
        #[source]
        source: reqwest::Error,
    },
}

/// Where the server is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Server {
    /// `host:port`.
    pub authority: String,
    /// Path prefix (no trailing `/`), usually empty.
    pub prefix: String,
    /// `https://` (a TLS reverse proxy in front of `btfrig serve`).
    pub https: bool,
}

impl Server {
    /// Parse `http://host:port[/prefix]` or `https://host[:port][/prefix]` (`http://` may be
    /// omitted).
    pub fn parse(url: &str) -> Result<Server, ClientError> {
        let (https, rest) = match url.strip_prefix("https://") {
            Some(rest) => (true, rest),
            None => (false, url.strip_prefix("http://").unwrap_or(url)),
        };
        if rest.contains("://") || rest.is_empty() {
            return Err(ClientError::Url(url.into()));
        }
        let (authority, prefix) = rest.split_once('/').map_or((rest, ""), |(a, p)| (a, p));
        if authority.is_empty() || authority.contains(['@', ' ', '?', '#']) {
            return Err(ClientError::Url(url.into()));
        }
        let prefix = prefix.trim_end_matches('/');
        let server = Server {
            authority: authority.to_string(),
            prefix: if prefix.is_empty() {
                String::new()
            } else {
                format!("/{prefix}")
            },
            https,
        };
        // What reqwest will be given must parse as a URL with this host.
        reqwest::Url::parse(&server.url("/")).map_err(|_| ClientError::Url(url.into()))?;
        Ok(server)
    }

    /// The URL of `path` (path and query, after the prefix).
    pub fn url(&self, path: &str) -> String {
        let scheme = if self.https { "https" } else { "http" };
        format!("{scheme}://{}{}{path}", self.authority, self.prefix)
    }
}

/// A complete response.
#[derive(Debug, Clone)]
pub struct Response {
    /// Status code.
    pub status: u16,
    /// Headers, names lowercased.
    pub headers: Vec<(String, String)>,
    /// The decoded body.
    pub body: Vec<u8>,
}

impl Response {
    /// A header's value.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }

    /// The body as JSON.
    pub fn json(&self) -> Result<serde_json::Value, serde_json::Error> {
        serde_json::from_slice(&self.body)
    }

    /// The body as text (lossy).
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// A request to send.
#[derive(Debug, Clone, Default)]
pub struct Request<'a> {
    /// `GET`, `POST`, ...
    pub method: &'a str,
    /// Path and query, after the server's prefix.
    pub path: &'a str,
    /// Bearer token.
    pub token: Option<&'a str>,
    /// JSON body.
    pub json: Option<&'a [u8]>,
    /// Extra raw header lines (`Name: value`).
    pub headers: &'a [&'a str],
}

/// A response whose body is still arriving (SSE).
pub struct Streaming {
    addr: String,
    response: reqwest::Response,
    /// Status code.
    pub status: u16,
    /// Headers, names lowercased.
    pub headers: Vec<(String, String)>,
    line: Vec<u8>,
}

/// The one client: rustls with the ring provider for `https://`, no proxy (the old client
/// used none, and `HTTP_PROXY` must not reroute a loopback service), no connection pool.
fn client() -> Result<&'static reqwest::Client, ClientError> {
    static CLIENT: OnceLock<Result<reqwest::Client, String>> = OnceLock::new();
    CLIENT
        .get_or_init(|| {
            // ring, not reqwest's default aws-lc-rs (a long C build, see Cargo.toml). rustls
            // deprecates ring's provider for lacking post-quantum key exchange; classical
            // X25519 to a lab's reverse proxy is acceptable here. Another part of the process
            // may have installed a provider first; either is fine.
            #[allow(deprecated)]
            let _ = rustls::crypto::ring::default_provider().install_default();
            reqwest::Client::builder()
                .no_proxy()
                .pool_max_idle_per_host(0)
                .connect_timeout(std::time::Duration::from_secs(10))
                .user_agent(concat!("btfrig/", env!("CARGO_PKG_VERSION")))
                .build()
                .map_err(|e| format!("building the HTTP client: {e}"))
        })
        .as_ref()
        .map_err(|e| ClientError::Request(e.clone()))
}

fn headers_of(response: &reqwest::Response) -> Vec<(String, String)> {
    response
        .headers()
        .iter()
        .map(|(n, v)| {
            (
                n.as_str().to_string(),
                String::from_utf8_lossy(v.as_bytes()).into_owned(),
            )
        })
        .collect()
}

async fn open(server: &Server, req: &Request<'_>) -> Result<Streaming, ClientError> {
    let addr = server.authority.clone();
    let http = |source| ClientError::Http {
        addr: addr.clone(),
        source,
    };
    let method = reqwest::Method::from_bytes(req.method.as_bytes())
        .map_err(|_| ClientError::Request(format!("method {:?}", req.method)))?;
    let mut builder = client()?.request(method, server.url(req.path));
    if let Some(t) = req.token {
        builder = builder.bearer_auth(t);
    }
    for h in req.headers {
        let (name, value) = h
            .split_once(':')
            .ok_or_else(|| ClientError::Request(format!("header {h:?}: expected Name: value")))?;
        builder = builder.header(name.trim(), value.trim());
    }
    if let Some(body) = req.json {
        builder = builder
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(body.to_vec());
    } else if !matches!(req.method, "GET" | "HEAD") {
        // An empty POST still says how long it is (some servers insist).
        builder = builder.header(reqwest::header::CONTENT_LENGTH, "0");
    }
    let response = builder.send().await.map_err(http)?;
    Ok(Streaming {
        status: response.status().as_u16(),
        headers: headers_of(&response),
        addr: addr.clone(),
        response,
        line: Vec::new(),
    })
}

/// Send a request and read the whole response.
pub async fn send(server: &Server, req: &Request<'_>) -> Result<Response, ClientError> {
    let s = open(server, req).await?;
    let addr = s.addr;
    let body = s
        .response
        .bytes()
        .await
        .map_err(|source| ClientError::Http { addr, source })?;
    Ok(Response {
        status: s.status,
        headers: s.headers,
        body: body.to_vec(),
    })
}

/// Send a request and return before reading the body.
pub async fn stream(server: &Server, req: &Request<'_>) -> Result<Streaming, ClientError> {
    open(server, req).await
}

impl Streaming {
    /// The next piece of the body; `None` at its end.
    pub async fn next_chunk(&mut self) -> Result<Option<Vec<u8>>, ClientError> {
        match self.response.chunk().await {
            Ok(chunk) => Ok(chunk.map(|c| c.to_vec())),
            Err(source) => Err(ClientError::Http {
                addr: self.addr.clone(),
                source,
            }),
        }
    }

    /// The next server-sent event as `(event, data)`; `None` when the stream ends.
    pub async fn next_event(&mut self) -> Result<Option<(String, String)>, ClientError> {
        let mut event = String::new();
        let mut data = String::new();
        loop {
            while let Some(pos) = self.line.iter().position(|&b| b == b'\n') {
                let raw: Vec<u8> = self.line.drain(..=pos).collect();
                let l = String::from_utf8_lossy(&raw);
                let l = l.trim_end_matches(['\r', '\n']);
                if l.is_empty() {
                    if !data.is_empty() || !event.is_empty() {
                        return Ok(Some((event, data)));
                    }
                } else if let Some(v) = l.strip_prefix("event:") {
                    event = v.trim_start().to_string();
                } else if let Some(v) = l.strip_prefix("data:") {
                    if !data.is_empty() {
                        data.push('\n');
                    }
                    data.push_str(v.strip_prefix(' ').unwrap_or(v));
                }
            }
            match self.next_chunk().await? {
                Some(chunk) => self.line.extend_from_slice(&chunk),
                None => return Ok(None),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls() {
        let s = Server::parse("http://127.0.0.1:8080").expect("plain");
        assert_eq!(
            (s.authority.as_str(), s.prefix.as_str(), s.https),
            ("127.0.0.1:8080", "", false)
        );
        let s = Server::parse("localhost:1/btf/").expect("prefix");
        assert_eq!(s.prefix, "/btf");
        assert_eq!(
            s.url("/api/scans?limit=2"),
            "http://localhost:1/btf/api/scans?limit=2"
        );
        let s = Server::parse("https://lab.example:8443").expect("tls");
        assert_eq!(s.url("/api"), "https://lab.example:8443/api");
        for bad in [
            "ftp://x:1",
            "http://",
            "http://a b:1",
            "http://u@h:1",
            "http://h:x",
        ] {
            assert!(Server::parse(bad).is_err(), "{bad}");
        }
    }
}
