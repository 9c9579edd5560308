//! `[server]`: the HTTP service's address, token and state directory.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// `[server]`: the HTTP service (data only for now).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address and port to listen on.
    pub listen: String,
    /// Bearer token required by the API; `BTFRIG_TOKEN` overrides it; none: one is generated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub token: Option<String>,
    /// Where the scan queue and results are kept.
    pub state_dir: PathBuf,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            token: None,
            state_dir: PathBuf::from("btfrig-state"),
        }
    }
}
