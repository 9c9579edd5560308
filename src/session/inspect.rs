//! Checking a recorded session offline: the manifest, every frame's checksum, the journal.

use std::path::Path;

use serde::Serialize;

use super::journal::{self, Record};
use super::store::verify_frame;
use super::{Manifest, SessionError};

/// What [`inspect`] found.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub name: String,
    pub complete: bool,
    pub planned: usize,
    pub frames: usize,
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
        writeln!(
            f,
            "session {}: {} of {} planned frames ({}), {}x{} pixels, frames per height {:?}",
            self.name,
            self.frames,
            self.planned,
            if self.complete {
                "complete"
            } else {
                "INCOMPLETE: resume it with btfrig capture --resume"
            },
            self.width,
            self.height,
            self.frames_per_height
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
        for (file, flags) in &self.flagged {
            writeln!(f, "flagged {file}: {}", flags.join(", "))?;
        }
        for (file, why) in &self.bad_frames {
            writeln!(f, "BAD {file}: {why}")?;
        }
        if self.bad_frames.is_empty() {
            write!(f, "all {} frame checksums verified", self.frames)?;
        }
        Ok(())
    }
}

/// Loads and validates the manifest of `dir`, verifies every frame, reads the journal.
pub fn inspect(dir: &Path) -> Result<Inspection, SessionError> {
    let m = Manifest::load(dir)?;
    let mut per_height = [0; crate::geometry::calibration::HEIGHTS];
    let mut flagged = Vec::new();
    let mut bad = Vec::new();
    for frame in &m.frames {
        per_height[frame.height] += 1;
        if !frame.flags.is_empty() {
            flagged.push((frame.file.clone(), frame.flags.clone()));
        }
        if let Err(why) = verify_frame(dir, frame) {
            bad.push((frame.file.clone(), why));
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
    Ok(Inspection {
        name: m.name.clone(),
        complete: m.complete,
        planned: m.plan.len(),
        frames: m.frames.len(),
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
