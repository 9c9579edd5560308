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

/// Cookie that carries the token for reads from the dashboard (set by its page, `SameSite`).
pub const READ_COOKIE: &str = "btfrig_token";

/// Where the token came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenSource {
    /// `BTFRIG_TOKEN`.
    Env,
    /// `[server] token`.
    Config,
    /// `[server] token_file`.
    TokenFile(PathBuf),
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

/// The token in force: env, then `[server] token_file` (which must exist, hold a token and be
/// mode 0600), then the config's `token`, then `<state_dir>/token`, else a new one written there
/// with mode 0600.
pub fn resolve_token(
    env: Option<String>,
    config: Option<&str>,
    token_file: Option<&Path>,
    state_dir: &Path,
) -> Result<(String, TokenSource), TokenError> {
    if let Some(t) = env.filter(|t| !t.trim().is_empty()) {
        return Ok((t.trim().to_string(), TokenSource::Env));
    }
    if let Some(file) = token_file {
        let token = read_private(file)?.ok_or_else(|| TokenError {
            path: file.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::InvalidData, "holds no token"),
        })?;
        return Ok((token, TokenSource::TokenFile(file.to_path_buf())));
    }
    if let Some(t) = config {
        return Ok((t.to_string(), TokenSource::Config));
    }
    let path = state_dir.join(TOKEN_FILE);
    let err = |source| TokenError {
        path: path.clone(),
        source,
    };
    match read_private(&path) {
        Ok(Some(token)) => return Ok((token, TokenSource::File(path))),
        Ok(None) => {}
        Err(e) if e.source.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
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

/// The trimmed token in `path` (`None` when it is empty), refusing a file that group or others
/// may read: a token is a password.
fn read_private(path: &Path) -> Result<Option<String>, TokenError> {
    let err = |source| TokenError {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(err)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(err(std::io::Error::new(
                std::io::ErrorKind::PermissionDenied,
                format!(
                    "may be read by group or others (mode {mode:04o}); chmod 600 {}",
                    path.display()
                ),
            )));
        }
    }
    #[cfg(not(unix))]
    let _ = meta;
    let text = std::fs::read_to_string(path).map_err(err)?;
    Ok(Some(text.trim().to_string()).filter(|t| !t.is_empty()))
}

/// `%XX` escapes decoded (the dashboard stores the token with `encodeURIComponent`); anything
/// malformed is kept as it is, and then simply does not match.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok())
            .and_then(|h| u8::from_str_radix(h, 16).ok());
        match (b[i], hex) {
            (b'%', Some(v)) => {
                out.push(v);
                i += 3;
            }
            (c, _) => {
                out.push(c);
                i += 1;
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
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
        self.compare(given)
    }

    /// Check a read: the `Authorization` header, or the [`READ_COOKIE`] the dashboard sets (an
    /// `<img>` or an `EventSource` cannot send a header). Never used for mutating requests.
    pub fn check_read(&self, headers: &HeaderMap) -> Auth {
        match self.check(headers) {
            Auth::Missing => {}
            other => return other,
        }
        let cookie = headers
            .get_all(header::COOKIE)
            .iter()
            .filter_map(|v| v.to_str().ok())
            .flat_map(|v| v.split(';'))
            .find_map(|c| c.trim().strip_prefix(READ_COOKIE)?.strip_prefix('='));
        match cookie {
            Some(given) => self.compare(&percent_decode(given)),
            None => Auth::Missing,
        }
    }

    fn compare(&self, given: &str) -> Auth {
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
        let (t, s) = resolve_token(Some("e".into()), Some("c"), None, dir.path()).expect("env");
        assert_eq!((t.as_str(), s), ("e", TokenSource::Env));
        let (t, s) = resolve_token(None, Some("c"), None, dir.path()).expect("config");
        assert_eq!((t.as_str(), s), ("c", TokenSource::Config));
        let (t1, s1) = resolve_token(None, None, None, dir.path()).expect("generate");
        assert!(matches!(s1, TokenSource::Generated(_)));
        assert_eq!(t1.len(), 64);
        let (t2, s2) = resolve_token(None, None, None, dir.path()).expect("reread");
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
    #[cfg(unix)]
    fn a_token_file_must_be_private() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("secret");
        std::fs::write(&file, "  s3cret\n").expect("write");
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        let (t, s) = resolve_token(None, None, Some(&file), dir.path()).expect("0600 file");
        assert_eq!(
            (t.as_str(), s),
            ("s3cret", TokenSource::TokenFile(file.clone()))
        );
        // The environment still wins.
        let (t, _) = resolve_token(Some("e".into()), None, Some(&file), dir.path()).expect("env");
        assert_eq!(t, "e");
        std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = resolve_token(None, None, Some(&file), dir.path())
            .expect_err("world-readable")
            .to_string();
        assert!(e.contains("0644") && e.contains("chmod 600"), "{e}");
        assert!(!e.contains("s3cret"), "{e}");
        let missing = dir.path().join("missing");
        let e = resolve_token(None, None, Some(&missing), dir.path()).expect_err("missing");
        assert!(e.to_string().contains("missing"), "{e}");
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
        // Reads may carry it in the dashboard's cookie; mutations may not.
        let mut c = HeaderMap::new();
        c.insert(
            header::COOKIE,
            "a=1; btfrig_token=s%65cret".parse().expect("hv"),
        );
        assert_eq!(check.check_read(&c), Auth::Ok);
        assert_eq!(check.check(&c), Auth::Missing);
        c.insert(header::COOKIE, "btfrig_token=nope".parse().expect("hv"));
        assert_eq!(check.check_read(&c), Auth::Wrong);
    }
}
