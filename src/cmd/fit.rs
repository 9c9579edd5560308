//! `btfrig fit` and the fit half of `btfrig demo`.

use std::path::Path;

/// Fits the demo's session; returns the summary lines.
pub fn demo_fit(session: &Path, out: &Path) -> anyhow::Result<String> {
    let manifest = btfrig::session::Manifest::load(session)?;
    let _ = out;
    Ok(format!(
        "fit: not available in this build yet; the session ({} frames) validates",
        manifest.frames.len()
    ))
}
