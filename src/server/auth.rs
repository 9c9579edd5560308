//! The API token: where it comes from (environment, config, the state directory, or generated
//! once) and the constant-time check of `Authorization: Bearer ...` on mutating requests.
//! The token is never logged; only its source is.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use axum::http::{header, HeaderMap};
use sha2::{Digest, Sha256};

use super::model::{hex, random_bytes};

/// Environment variable that overrides the config's token.
pub const TOKEN_ENV: &str = "BTFRIG_TOKEN";

/// Name of the generated token's file in the state directory.
pub const TOKEN_FILE: &str = "token";

/// Where the token came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenSource {
    /// `BTFRIG_TOKEN`.
    Env,
    /// `[server] token`.
    Config,
    /// Generated on an earlier start and read from this file.
    File(PathBuf),
    /// Generated now and stored in this file (show it once).
    Generated(PathBuf),
}

/// A token could not be read or stored.
#[derive(Debug, thiserror::Error)]
#[error("api token file {}: {source}", path.display())]
pub struct TokenError {
    /// The token file.
    pub path: PathBuf,
    /// The operating system's reason.
    pub source: std::io::Error,
}

/// The token in force: env, then config, then `<state_dir>/token`, else a new one written there
/// with mode 0600.
pub fn resolve_token(
    env: Option<String>,
    config: Option<&str>,
    state_dir: &Path,
) -> Result<(String, TokenSource), TokenError> {
    if let Some(t) = env.filter(|t| !t.trim().is_empty()) {
        return Ok((t.trim().to_string(), TokenSource::Env));
    }
    if let Some(t) = config {
        return Ok((t.to_string(), TokenSource::Config));
    }
    let path = state_dir.join(TOKEN_FILE);
    let err = |source| TokenError {
        path: path.clone(),
        source,
    };
    match std::fs::read_to_string(&path) {
        Ok(text) if !text.trim().is_empty() => {
            return Ok((text.trim().to_string(), TokenSource::File(path)))
        }
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(err(e)),
    }
    let token = hex(&random_bytes(32).map_err(err)?);
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.mode(0o600);
    }
    let mut file = options.open(&path).map_err(err)?;
    file.write_all(format!("{token}\n").as_bytes())
        .and_then(|()| file.sync_all())
        .map_err(err)?;
    Ok((token, TokenSource::Generated(path)))
}

/// A token kept only as its digest, compared in constant time.
#[derive(Clone)]
pub struct TokenCheck {
    digest: [u8; 32],
}

impl std::fmt::Debug for TokenCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TokenCheck(..)")
    }
}

/// Outcome of checking a request's credentials.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Auth {
    /// The right token.
    Ok,
    /// No `Authorization: Bearer` header.
    Missing,
    /// A bearer token that is not ours.
    Wrong,
}

impl TokenCheck {
    /// Keep the digest of `token`.
    pub fn new(token: &str) -> TokenCheck {
        TokenCheck {
            digest: Sha256::digest(token.as_bytes()).into(),
        }
    }

    /// Check the `Authorization` header. Digests have equal length whatever was sent, so the
    /// comparison time says nothing about the token.
    pub fn check(&self, headers: &HeaderMap) -> Auth {
        let Some(given) = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
        else {
            return Auth::Missing;
        };
        let digest: [u8; 32] = Sha256::digest(given.trim().as_bytes()).into();
        let diff = digest
            .iter()
            .zip(self.digest.iter())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b));
        if diff == 0 {
            Auth::Ok
        } else {
            Auth::Wrong
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_sources_and_file_mode() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (t, s) = resolve_token(Some("e".into()), Some("c"), dir.path()).expect("env");
        assert_eq!((t.as_str(), s), ("e", TokenSource::Env));
        let (t, s) = resolve_token(None, Some("c"), dir.path()).expect("config");
        assert_eq!((t.as_str(), s), ("c", TokenSource::Config));
        let (t1, s1) = resolve_token(None, None, dir.path()).expect("generate");
        assert!(matches!(s1, TokenSource::Generated(_)));
        assert_eq!(t1.len(), 64);
        let (t2, s2) = resolve_token(None, None, dir.path()).expect("reread");
        assert_eq!(t1, t2);
        assert!(matches!(s2, TokenSource::File(_)));
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(dir.path().join(TOKEN_FILE))
                .expect("meta")
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600);
        }
    }

    #[test]
    fn bearer_check() {
        let check = TokenCheck::new("secret");
        let mut h = HeaderMap::new();
        assert_eq!(check.check(&h), Auth::Missing);
        h.insert(header::AUTHORIZATION, "Bearer nope".parse().expect("hv"));
        assert_eq!(check.check(&h), Auth::Wrong);
        h.insert(header::AUTHORIZATION, "Bearer secret".parse().expect("hv"));
        assert_eq!(check.check(&h), Auth::Ok);
        h.insert(header::AUTHORIZATION, "Basic secret".parse().expect("hv"));
        assert_eq!(check.check(&h), Auth::Missing);
    }
}
