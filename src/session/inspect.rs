//! Checking a recorded session offline: the manifest, every frame's checksum, the journal.

use std::path::Path;

use serde::Serialize;

use super::journal::{self, Record};
use super::store::verify_file;
use super::{Manifest, SessionError};

/// What [`inspect`] found.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub name: String,
    /// The manifest says the capture finished and every planned position has a frame.
    pub complete: bool,
    /// The manifest's `complete` flag as written (a hand-made session defaults to true).
    pub marked_complete: bool,
    pub planned: usize,
    pub frames: usize,
    /// Image files listed: one per frame, more for bracketed frames (docs/session-format.md).
    pub images: usize,
    /// Images checked against a sha256 in the manifest.
    pub verified: usize,
    /// The exposures every position was taken with (s), the reference first; empty when the
    /// manifest records none.
    pub exposures_s: Vec<f64>,
    /// Planned positions with no frame.
    pub missing: usize,
    /// Frames per lamp height index.
    pub frames_per_height: [usize; crate::geometry::calibration::HEIGHTS],
    /// Frames with flags (occlusion), by file.
    pub flagged: Vec<(String, Vec<String>)>,
    /// Frames that are missing or fail their checksum: (file, why).
    pub bad_frames: Vec<(String, String)>,
    pub width: u32,
    pub height: u32,
    pub has_range: bool,
    pub has_truth: bool,
    /// Journal lines, lifecycle events (created, resumed, interrupted, ...), torn lines.
    pub journal_lines: usize,
    pub lifecycle: Vec<String>,
    pub torn_lines: usize,
}

impl std::fmt::Display for Inspection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let state = if self.complete {
            "complete".to_string()
        } else if self.marked_complete {
            // A manifest may say complete while planned positions have no frame (a session
            // assembled by hand from part of a plan): say so rather than call it complete.
            format!(
                "INCOMPLETE: marked complete, but {} planned position(s) have no frame",
                self.missing
            )
        } else {
            "INCOMPLETE: resume it with btfrig capture --resume".to_string()
        };
        let counted = if self.planned == 0 {
            format!("{} frames (session.json lists no plan)", self.frames)
        } else {
            format!(
                "{} of {} planned frames ({state})",
                self.frames, self.planned
            )
        };
        writeln!(
            f,
            "session {}: {counted}, {}x{} pixels, frames per height {:?}",
            self.name, self.width, self.height, self.frames_per_height
        )?;
        writeln!(
            f,
            "range data: {}; ground truth: {}; journal: {} lines ({}), {} torn",
            if self.has_range { "yes" } else { "no" },
            if self.has_truth { "yes" } else { "no" },
            self.journal_lines,
            self.lifecycle.join(" → "),
            self.torn_lines
        )?;
        if !self.exposures_s.is_empty() {
            writeln!(f, "{}", exposures_line(&self.exposures_s))?;
        }
        for (file, flags) in &self.flagged {
            writeln!(f, "flagged {file}: {}", flags.join(", "))?;
        }
        for (file, why) in &self.bad_frames {
            writeln!(f, "BAD {file}: {why}")?;
        }
        if self.bad_frames.is_empty() {
            let unchecked = self.images - self.verified;
            let what = if self.images == self.frames {
                "frame"
            } else {
                "image"
            };
            match (self.verified, unchecked) {
                (0, 0) => write!(f, "no frames")?,
                (v, 0) => write!(f, "all {v} {what} checksums verified")?,
                (0, u) => write!(
                    f,
                    "no frame has a checksum (sha256) in session.json: {u} frame file(s) present \
                     and readable, none verified"
                )?,
                (v, u) => write!(
                    f,
                    "{v} frame checksum(s) verified; {u} frame(s) have no sha256 in session.json \
                     (present and readable, not verified)"
                )?,
            }
        }
        Ok(())
    }
}

/// `exposures: 1 s (reference, the frames the fit reads), 0.25 s, 4 s` (or `exposure: 1 s`).
pub fn exposures_line(exposures_s: &[f64]) -> String {
    match exposures_s {
        [one] => format!("exposure: {one} s"),
        [reference, rest @ ..] => format!(
            "exposures: {reference} s (reference, the frames the fit reads){}",
            rest.iter().map(|e| format!(", {e} s")).collect::<String>()
        ),
        [] => "exposure: not recorded".into(),
    }
}

/// The exposures a manifest records: `camera.exposures_s`, else `camera.exposure_s`.
pub fn exposures_of(m: &Manifest) -> Vec<f64> {
    match (&m.camera.exposures_s, m.camera.exposure_s) {
        (Some(list), _) => list.clone(),
        (None, Some(e)) => vec![e],
        (None, None) => Vec::new(),
    }
}

/// Loads and validates the manifest of `dir`, verifies every frame, reads the journal.
pub fn inspect(dir: &Path) -> Result<Inspection, SessionError> {
    let m = Manifest::load(dir)?;
    let mut per_height = [0; crate::geometry::calibration::HEIGHTS];
    let mut flagged = Vec::new();
    let mut bad = Vec::new();
    let mut verified = 0;
    let mut images = 0;
    for frame in &m.frames {
        per_height[frame.height] += 1;
        if !frame.flags.is_empty() {
            flagged.push((frame.file.clone(), frame.flags.clone()));
        }
        for image in frame.exposures() {
            images += 1;
            match verify_file(dir, image) {
                Ok(()) if image.sha256.is_some() => verified += 1,
                Ok(()) => {}
                Err(why) => bad.push((image.file.to_string(), why)),
            }
        }
    }
    let (entries, torn_lines) = journal::read(dir).unwrap_or_default();
    let lifecycle = entries
        .iter()
        .filter_map(|e| match &e.record {
            Record::Session(l) => Some(l.what().to_string()),
            _ => None,
        })
        .collect();
    // Without a plan (a hand-made session) the frames are all there is.
    let taken: std::collections::HashSet<usize> = m.frames.iter().map(|f| f.index).collect();
    let missing = m.plan.iter().filter(|p| !taken.contains(&p.index)).count();
    Ok(Inspection {
        name: m.name.clone(),
        complete: m.complete && missing == 0,
        marked_complete: m.complete,
        planned: m.plan.len(),
        frames: m.frames.len(),
        images,
        verified,
        exposures_s: exposures_of(&m),
        missing,
        frames_per_height: per_height,
        flagged,
        bad_frames: bad,
        width: m.camera.width,
        height: m.camera.height,
        has_range: m.range.is_some(),
        has_truth: m.truth.is_some(),
        journal_lines: entries.len(),
        lifecycle,
        torn_lines,
    })
}
