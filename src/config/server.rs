//! `[server]`: the HTTP service's address, token and state directory.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[server]`: the HTTP service (data only for now).
#[derive(Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address and port to listen on.
    pub listen: String,
    /// Bearer token written into the config itself (kept for old configs; prefer `token_file`
    /// or `BTFRIG_TOKEN`). `BTFRIG_TOKEN` overrides it; none at all: one is generated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// A file holding the token (mode 0600: refused when group or others can read it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token_file: Option<PathBuf>,
    /// Whether reads (scans, frames, reports, archives) are open without the token. Unset: open
    /// on a loopback address only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub public_read: Option<bool>,
    /// Where the scan queue and results are kept.
    pub state_dir: PathBuf,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            token: None,
            token_file: None,
            public_read: None,
            state_dir: PathBuf::from("btfrig-state"),
        }
    }
}

impl ServerConfig {
    /// Whether reads need no token on `listening` (the address actually bound).
    pub fn reads_are_public(&self, listening: std::net::IpAddr) -> bool {
        self.public_read.unwrap_or(listening.is_loopback())
    }
}

/// Never prints the token, whatever logs a config.
impl std::fmt::Debug for ServerConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerConfig")
            .field("listen", &self.listen)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("token_file", &self.token_file)
            .field("public_read", &self.public_read)
            .field("state_dir", &self.state_dir)
            .finish()
    }
}
