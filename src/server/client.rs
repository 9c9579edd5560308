//! A small HTTP/1.1 client for `btfrig scan ...` and the tests: plain `http://`, one request
//! per connection, `Content-Length` or chunked bodies, and an incremental reader for SSE.

use tokio::io::{AsyncBufReadExt as _, AsyncReadExt as _, AsyncWriteExt as _, BufReader};
use tokio::net::TcpStream;

/// A client failure.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// The URL is not `http://host:port[/prefix]`.
    #[error("server url {0:?}: expected http://HOST:PORT")]
    Url(String),
    /// Network failure.
    #[error("{addr}: {source}")]
    Io {
        /// The server.
        addr: String,
        /// What failed.
        source: std::io::Error,
    },
    /// The server's answer is not HTTP as we know it.
    #[error("{addr}: malformed response: {problem}")]
    Protocol {
        /// The server.
        addr: String,
        /// What is wrong.
        problem: String,
    },
}

/// Where the server is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Server {
    /// `host:port`.
    pub authority: String,
    /// Path prefix (no trailing `/`), usually empty.
    pub prefix: String,
}

impl Server {
    /// Parse `http://host:port[/prefix]` (`http://` may be omitted).
    pub fn parse(url: &str) -> Result<Server, ClientError> {
        let rest = url.strip_prefix("http://").unwrap_or(url);
        if rest.contains("://") || rest.is_empty() {
            return Err(ClientError::Url(url.into()));
        }
        let (authority, prefix) = rest.split_once('/').map_or((rest, ""), |(a, p)| (a, p));
        if authority.is_empty() || authority.contains(['@', ' ']) {
            return Err(ClientError::Url(url.into()));
        }
        let prefix = prefix.trim_end_matches('/');
        Ok(Server {
            authority: authority.to_string(),
            prefix: if prefix.is_empty() {
                String::new()
            } else {
                format!("/{prefix}")
            },
        })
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
    reader: BufReader<TcpStream>,
    chunked: bool,
    chunk_left: u64,
    /// Status code.
    pub status: u16,
    /// Headers, names lowercased.
    pub headers: Vec<(String, String)>,
    line: Vec<u8>,
}

fn io_err(addr: &str) -> impl Fn(std::io::Error) -> ClientError + '_ {
    move |source| ClientError::Io {
        addr: addr.to_string(),
        source,
    }
}

fn protocol(addr: &str, problem: impl Into<String>) -> ClientError {
    ClientError::Protocol {
        addr: addr.to_string(),
        problem: problem.into(),
    }
}

async fn open(server: &Server, req: &Request<'_>) -> Result<Streaming, ClientError> {
    let addr = server.authority.clone();
    let stream = TcpStream::connect(&addr).await.map_err(io_err(&addr))?;
    let _ = stream.set_nodelay(true);
    let mut head = format!(
        "{} {}{} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\nAccept: */*\r\n",
        req.method, server.prefix, req.path, server.authority
    );
    if let Some(t) = req.token {
        head.push_str(&format!("Authorization: Bearer {t}\r\n"));
    }
    for h in req.headers {
        head.push_str(h);
        head.push_str("\r\n");
    }
    let body = req.json.unwrap_or(&[]);
    if req.json.is_some() {
        head.push_str("Content-Type: application/json\r\n");
    }
    if req.json.is_some() || !matches!(req.method, "GET" | "HEAD") {
        head.push_str(&format!("Content-Length: {}\r\n", body.len()));
    }
    head.push_str("\r\n");
    let mut reader = BufReader::new(stream);
    let w = reader.get_mut();
    w.write_all(head.as_bytes()).await.map_err(io_err(&addr))?;
    // A server may answer (413) before reading all of a large body; keep what it said.
    if let Err(e) = w.write_all(body).await {
        if e.kind() != std::io::ErrorKind::BrokenPipe
            && e.kind() != std::io::ErrorKind::ConnectionReset
        {
            return Err(io_err(&addr)(e));
        }
    }
    let mut line = String::new();
    reader.read_line(&mut line).await.map_err(io_err(&addr))?;
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| protocol(&addr, format!("status line {line:?}")))?;
    let mut headers = Vec::new();
    loop {
        line.clear();
        if reader.read_line(&mut line).await.map_err(io_err(&addr))? == 0 {
            return Err(protocol(&addr, "headers cut short"));
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        let (n, v) = l
            .split_once(':')
            .ok_or_else(|| protocol(&addr, format!("header {l:?}")))?;
        headers.push((n.trim().to_ascii_lowercase(), v.trim().to_string()));
    }
    let chunked = headers
        .iter()
        .any(|(n, v)| n == "transfer-encoding" && v.eq_ignore_ascii_case("chunked"));
    Ok(Streaming {
        addr,
        reader,
        chunked,
        chunk_left: 0,
        status,
        headers,
        line: Vec::new(),
    })
}

/// Send a request and read the whole response.
pub async fn send(server: &Server, req: &Request<'_>) -> Result<Response, ClientError> {
    let mut s = open(server, req).await?;
    let mut body = Vec::new();
    if s.chunked {
        while let Some(chunk) = s.next_chunk().await? {
            body.extend_from_slice(&chunk);
        }
    } else if let Some(len) = s
        .headers
        .iter()
        .find(|(n, _)| n == "content-length")
        .and_then(|(_, v)| v.parse::<u64>().ok())
    {
        body.resize(
            usize::try_from(len).map_err(|_| protocol(&s.addr, "huge body"))?,
            0,
        );
        s.reader
            .read_exact(&mut body)
            .await
            .map_err(io_err(&s.addr))?;
    } else {
        s.reader
            .read_to_end(&mut body)
            .await
            .map_err(io_err(&s.addr))?;
    }
    Ok(Response {
        status: s.status,
        headers: s.headers,
        body,
    })
}

/// Send a request and return before reading the body.
pub async fn stream(server: &Server, req: &Request<'_>) -> Result<Streaming, ClientError> {
    open(server, req).await
}

impl Streaming {
    /// The next piece of the body; `None` at its end.
    pub async fn next_chunk(&mut self) -> Result<Option<Vec<u8>>, ClientError> {
        if !self.chunked {
            let mut buf = vec![0u8; 8192];
            let n = self
                .reader
                .read(&mut buf)
                .await
                .map_err(io_err(&self.addr))?;
            buf.truncate(n);
            return Ok((n > 0).then_some(buf));
        }
        if self.chunk_left == 0 {
            let mut line = String::new();
            if self
                .reader
                .read_line(&mut line)
                .await
                .map_err(io_err(&self.addr))?
                == 0
            {
                return Ok(None);
            }
            let size = line.trim().split(';').next().unwrap_or("");
            let size = u64::from_str_radix(size, 16)
                .map_err(|_| protocol(&self.addr, format!("chunk size {line:?}")))?;
            if size == 0 {
                return Ok(None);
            }
            self.chunk_left = size;
        }
        let want = usize::try_from(self.chunk_left.min(65536)).unwrap_or(65536);
        let mut buf = vec![0u8; want];
        let n = self
            .reader
            .read(&mut buf)
            .await
            .map_err(io_err(&self.addr))?;
        if n == 0 {
            return Err(protocol(&self.addr, "chunk cut short"));
        }
        buf.truncate(n);
        self.chunk_left -= n as u64;
        if self.chunk_left == 0 {
            let mut crlf = [0u8; 2];
            self.reader
                .read_exact(&mut crlf)
                .await
                .map_err(io_err(&self.addr))?;
        }
        Ok(Some(buf))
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
            (s.authority.as_str(), s.prefix.as_str()),
            ("127.0.0.1:8080", "")
        );
        let s = Server::parse("localhost:1/btf/").expect("prefix");
        assert_eq!(s.prefix, "/btf");
        assert!(Server::parse("https://x:1").is_err());
        assert!(Server::parse("http://").is_err());
    }
}
