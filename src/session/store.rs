//! A session directory being recorded: creation, committing frames (frame file first, then the
//! journal, then the manifest — each step atomic), and resuming after a crash with every frame
//! on disk verified against its checksum.
//!
//! Invariant: a frame listed in `session.json` exists whole on disk with the listed sha256; a
//! frame file not listed (a crash between the steps) or failing its checksum is moved aside,
//! never deleted, and its position is captured again.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::atomic::{self, TMP_SUFFIX};
use super::format::{ExposureFile, FrameRecord, Manifest, PlannedPosition, SessionError, MANIFEST};
use super::journal::{self, Journal, Lifecycle, Record};
use super::lock::{SessionLock, LOCK_FILE};

/// Subdirectory of the frames.
pub const FRAMES_DIR: &str = "frames";

/// Why a session could not be created, resumed or extended.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0}: a session already exists there (resume it with --resume, or choose another directory)")]
    Exists(PathBuf),
    #[error("{0}: not empty and not a session; refusing to write into it")]
    NotEmpty(PathBuf),
    #[error("position {index} is not in the session's plan")]
    UnknownPosition { index: usize },
    #[error(
        "position {index}: {images} images for {exposures} exposures (the frame and its bracket)"
    )]
    BracketMismatch {
        index: usize,
        images: usize,
        exposures: usize,
    },
}

/// One encoded image of a position, as a camera delivered it.
#[derive(Debug, Clone, Copy)]
pub struct Image<'a> {
    pub bytes: &'a [u8],
    /// `png` or `tiff`.
    pub extension: &'a str,
}

impl StoreError {
    /// Whether the disk (or quota) is full: the capture stops and says to free space.
    pub fn is_disk_full(&self) -> bool {
        match self {
            StoreError::Io { source, .. }
            | StoreError::Session(SessionError::Io { source, .. }) => atomic::is_disk_full(source),
            _ => false,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What `resume` found on disk.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct ResumeReport {
    /// Frames verified and kept.
    pub kept: usize,
    /// Frames whose file was missing or failed its checksum: (file, why); they are retaken.
    pub rejected: Vec<(String, String)>,
    /// Half-written temporary files removed.
    pub tmp_removed: Vec<String>,
    /// Complete frame files not listed in the manifest, moved aside (`.orphan`).
    pub orphans: Vec<String>,
}

/// An open session directory, held by this process alone ([`SessionLock`]).
#[derive(Debug)]
pub struct SessionStore {
    dir: PathBuf,
    manifest: Manifest,
    journal: Journal,
    /// Released when the store is dropped.
    _lock: SessionLock,
    /// Bytes frame writes may still use: a test's full disk.
    #[cfg(test)]
    space_left: Option<usize>,
}

/// Hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

impl SessionStore {
    /// Whether a new session may go into `dir`: missing, or empty but for a lock file. Call it
    /// before taking the lock, so that a foreign directory does not get a lock file either.
    pub fn check_new(dir: &Path) -> Result<(), StoreError> {
        if dir.join(MANIFEST).exists() {
            return Err(StoreError::Exists(dir.to_path_buf()));
        }
        if dir.exists() {
            let mut entries = std::fs::read_dir(dir).map_err(io_err(dir))?;
            if entries.any(|e| e.map_or(true, |e| e.file_name() != LOCK_FILE)) {
                return Err(StoreError::NotEmpty(dir.to_path_buf()));
            }
        }
        Ok(())
    }

    /// Starts a new session in `dir` (see [`SessionStore::check_new`]), holding its `lock`.
    pub fn create(
        dir: &Path,
        mut manifest: Manifest,
        lock: SessionLock,
    ) -> Result<SessionStore, StoreError> {
        Self::check_new(dir)?;
        let frames = dir.join(FRAMES_DIR);
        std::fs::create_dir_all(&frames).map_err(io_err(&frames))?;
        manifest.complete = false;
        manifest.validate(&dir.join(MANIFEST))?;
        manifest.save(dir)?;
        let mut journal = Journal::open(dir).map_err(io_err(dir))?;
        journal
            .record(Record::Session(Lifecycle::Created {
                name: manifest.name.clone(),
            }))
            .and_then(|_| journal.sync())
            .map_err(io_err(journal.path()))?;
        Ok(SessionStore {
            dir: dir.to_path_buf(),
            manifest,
            journal,
            _lock: lock,
            #[cfg(test)]
            space_left: None,
        })
    }

    /// Reopens an interrupted session, holding its `lock`: removes half-written files, verifies
    /// every listed frame's checksum, and moves aside what cannot be trusted so that it is
    /// captured again.
    pub fn resume(
        dir: &Path,
        lock: SessionLock,
    ) -> Result<(SessionStore, ResumeReport), StoreError> {
        let mut manifest = Manifest::load(dir)?;
        let mut report = ResumeReport::default();
        let frames_dir = dir.join(FRAMES_DIR);
        std::fs::create_dir_all(&frames_dir).map_err(io_err(&frames_dir))?;
        for entry in std::fs::read_dir(&frames_dir)
            .map_err(io_err(&frames_dir))?
            .flatten()
        {
            let name = entry.file_name().to_string_lossy().to_string();
            if name.ends_with(TMP_SUFFIX) {
                std::fs::remove_file(entry.path()).map_err(io_err(&entry.path()))?;
                report.tmp_removed.push(format!("{FRAMES_DIR}/{name}"));
            }
        }
        let mut kept = Vec::new();
        for frame in std::mem::take(&mut manifest.frames) {
            // A position is kept whole or retaken whole: one bad exposure rejects its bracket
            // (the others, no longer listed, are set aside as orphans below).
            let verified = frame
                .exposures()
                .try_for_each(|e| verify_file(dir, e).map_err(|why| (e.file.to_string(), why)));
            match verified {
                Ok(()) => kept.push(frame),
                Err((file, why)) => {
                    let path = dir.join(&file);
                    if path.exists() {
                        set_aside(&path, "corrupt")?;
                    }
                    report.rejected.push((file, why));
                }
            }
        }
        report.kept = kept.len();
        manifest.frames = kept;
        // Frame files the manifest does not list: a crash after the file, before the manifest
        // (or after part of a bracket).
        let listed: std::collections::HashSet<&str> = manifest
            .frames
            .iter()
            .flat_map(|f| f.exposures().map(|e| e.file))
            .collect();
        for entry in std::fs::read_dir(&frames_dir)
            .map_err(io_err(&frames_dir))?
            .flatten()
        {
            let rel = format!("{FRAMES_DIR}/{}", entry.file_name().to_string_lossy());
            let is_frame = rel.ends_with(".png") || rel.ends_with(".tiff");
            if is_frame && !listed.contains(rel.as_str()) {
                set_aside(&entry.path(), "orphan")?;
                report.orphans.push(rel);
            }
        }
        manifest.complete = false;
        manifest.save(dir)?;
        let mut journal = Journal::open(dir).map_err(io_err(dir))?;
        journal
            .record(Record::Session(Lifecycle::Resumed {
                kept: report.kept,
                rejected: report.rejected.clone(),
                tmp_removed: report.tmp_removed.clone(),
                orphans: report.orphans.clone(),
                stale_lock_taken_over: lock.taken_over().cloned(),
            }))
            .and_then(|_| journal.sync())
            .map_err(io_err(journal.path()))?;
        Ok((
            SessionStore {
                dir: dir.to_path_buf(),
                manifest,
                journal,
                _lock: lock,
                #[cfg(test)]
                space_left: None,
            },
            report,
        ))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn journal(&mut self) -> &mut Journal {
        &mut self.journal
    }

    /// Planned positions with no frame yet, in plan order.
    pub fn pending(&self) -> Vec<PlannedPosition> {
        let done: std::collections::HashSet<usize> =
            self.manifest.frames.iter().map(|f| f.index).collect();
        self.manifest
            .plan
            .iter()
            .filter(|p| !done.contains(&p.index))
            .cloned()
            .collect()
    }

    /// Writes a frame (atomically), journals it (fsynced), then lists it in the manifest
    /// (atomically). `record.file` and `record.sha256` are filled in here.
    pub fn commit_frame(
        &mut self,
        bytes: &[u8],
        extension: &str,
        record: FrameRecord,
    ) -> Result<FrameRecord, StoreError> {
        self.commit_bracket(&[Image { bytes, extension }], record)
    }

    /// [`SessionStore::commit_frame`] for a bracket: `images[0]` is the reference exposure
    /// (`frames/NNNN.ext`), `images[k]` the exposure of `record.bracket[k - 1]`
    /// (`frames/NNNN-eK.ext`). Every file is written before the position is journalled and
    /// listed, so a crash part-way leaves it unlisted: resume sets its files aside and takes
    /// the position again whole. Files and checksums are filled in here.
    pub fn commit_bracket(
        &mut self,
        images: &[Image<'_>],
        mut record: FrameRecord,
    ) -> Result<FrameRecord, StoreError> {
        if !self.manifest.plan.iter().any(|p| p.index == record.index) {
            return Err(StoreError::UnknownPosition {
                index: record.index,
            });
        }
        if images.len() != record.bracket.len() + 1 {
            return Err(StoreError::BracketMismatch {
                index: record.index,
                images: images.len(),
                exposures: record.bracket.len() + 1,
            });
        }
        for (slot, image) in images.iter().enumerate() {
            let rel = match slot {
                0 => format!("{FRAMES_DIR}/{:04}.{}", record.index, image.extension),
                k => format!("{FRAMES_DIR}/{:04}-e{k}.{}", record.index, image.extension),
            };
            let path = self.dir.join(&rel);
            if path.exists() {
                // Never overwrite: whatever is there was not listed, so keep it aside.
                set_aside(&path, "orphan")?;
            }
            // On a full disk this fails before anything is listed: no half-committed frame.
            self.write_frame(&path, image.bytes)
                .map_err(io_err(&path))?;
            let sha = Some(sha256_hex(image.bytes));
            match slot {
                0 => (record.file, record.sha256) = (rel, sha),
                k => {
                    let b = &mut record.bracket[k - 1];
                    (b.file, b.sha256) = (rel, sha);
                }
            }
        }
        self.journal
            .record(Record::Capture(record.clone()))
            .and_then(|_| self.journal.sync())
            .map_err(io_err(self.journal.path()))?;
        self.manifest.frames.retain(|f| f.index != record.index);
        self.manifest.frames.push(record.clone());
        self.manifest.frames.sort_by_key(|f| f.index);
        self.manifest.save(&self.dir)?;
        Ok(record)
    }

    fn write_frame(&mut self, path: &Path, bytes: &[u8]) -> std::io::Result<()> {
        #[cfg(test)]
        if let Some(left) = self.space_left {
            if bytes.len() > left {
                // What a full disk does: part of the file lands, then ENOSPC.
                return atomic::write_atomic_with(path, |file| {
                    std::io::Write::write_all(file, &bytes[..left])?;
                    Err(std::io::Error::from_raw_os_error(libc::ENOSPC))
                });
            }
            self.space_left = Some(left - bytes.len());
        }
        atomic::write_atomic(path, bytes)
    }

    /// Records a lifecycle event (`interrupted`, `completed`, `failed`) and fsyncs.
    pub fn note_session(&mut self, what: Lifecycle) -> Result<(), StoreError> {
        self.journal
            .record(Record::Session(what))
            .and_then(|_| self.journal.sync())
            .map_err(io_err(self.journal.path()))
    }

    /// Marks the session complete when every planned position has a frame.
    pub fn finish(&mut self) -> Result<bool, StoreError> {
        let complete = self.pending().is_empty();
        self.manifest.complete = complete;
        self.manifest.save(&self.dir)?;
        let frames = self.manifest.frames.len();
        self.note_session(if complete {
            Lifecycle::Completed { frames }
        } else {
            Lifecycle::Incomplete { frames }
        })?;
        Ok(complete)
    }

    /// Writes an auxiliary file (mask, range data, truth) atomically, relative to the session.
    pub fn write_file(&self, rel: &str, bytes: &[u8]) -> Result<(), StoreError> {
        super::format::check_relative(rel).map_err(|why| SessionError::Invalid {
            path: self.dir.join(MANIFEST),
            field: "file".into(),
            why,
        })?;
        let path = self.dir.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(io_err(parent))?;
        }
        atomic::write_atomic(&path, bytes).map_err(io_err(&path))
    }
}

/// Checks that a listed frame's (reference) file exists and matches its sha256 (when it has one).
pub fn verify_frame(dir: &Path, frame: &FrameRecord) -> Result<(), String> {
    verify_file(
        dir,
        ExposureFile {
            exposure_s: frame.exposure_s,
            file: &frame.file,
            sha256: frame.sha256.as_deref(),
        },
    )
}

/// Checks that one image of a frame exists and matches its sha256 (when it has one).
pub fn verify_file(dir: &Path, image: ExposureFile<'_>) -> Result<(), String> {
    let path = dir.join(image.file);
    let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", image.file))?;
    match image.sha256 {
        Some(expected) => {
            let found = sha256_hex(&bytes);
            if !found.eq_ignore_ascii_case(expected) {
                return Err(format!(
                    "{}: checksum mismatch (sha256 {found}, session.json says {expected})",
                    image.file
                ));
            }
            Ok(())
        }
        None => Ok(()),
    }
}

/// Renames `path` to `path.<tag>[.N]`, never replacing an existing file.
fn set_aside(path: &Path, tag: &str) -> Result<PathBuf, StoreError> {
    for n in 0.. {
        let mut name = path.file_name().unwrap_or_default().to_os_string();
        name.push(format!(".{tag}"));
        if n > 0 {
            name.push(format!(".{n}"));
        }
        let target = path.with_file_name(name);
        if !target.exists() {
            std::fs::rename(path, &target).map_err(io_err(path))?;
            tracing::warn!(from = %path.display(), to = %target.display(), "frame set aside");
            return Ok(target);
        }
    }
    unreachable!("an unbounded range always yields a free name")
}

/// The wall clock now, for frame timestamps.
pub fn now() -> String {
    journal::wall_now()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::session::format::CameraRecord;

    pub(crate) fn manifest(positions: usize) -> Manifest {
        Manifest {
            format_version: 1,
            name: "t".into(),
            created: None,
            source: Some("capture".into()),
            camera: CameraRecord {
                width: 4,
                height: 3,
                projection: [
                    [100.0, 0.0, 2.0, 0.0],
                    [0.0, 100.0, 1.5, 0.0],
                    [0.0, 0.0, 1.0, 500.0],
                ],
                bit_depth: Some(8),
                response: Default::default(),
                saturation: None,
                exposure_s: None,
                exposures_s: None,
                read_noise: None,
                shot_noise: None,
            },
            rig: None,
            object: None,
            calibration: Default::default(),
            plan: (0..positions)
                .map(|i| PlannedPosition {
                    index: i,
                    height: 1,
                    angle_deg: i as f64 * 5.0,
                    light_rig: [500.0, 0.0, 0.0],
                    light_object: [500.0, 0.0, 0.0],
                })
                .collect(),
            mask: "mask.png".into(),
            range: None,
            truth: None,
            frames: vec![],
            complete: false,
        }
    }

    fn record(index: usize) -> FrameRecord {
        FrameRecord {
            index,
            file: String::new(),
            height: 1,
            angle_deg: Some(index as f64 * 5.0),
            light_rig: Some([500.0, 0.0, 0.0]),
            light_object: Some([500.0, 0.0, 0.0]),
            started: Some(now()),
            captured: Some(now()),
            exposure_s: None,
            sha256: None,
            flags: vec![],
            bracket: vec![],
        }
    }

    fn lock(dir: &Path) -> SessionLock {
        SessionLock::acquire(dir).expect("session lock")
    }

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("btfrig-store-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn resume_keeps_good_frames_and_retakes_corrupt_torn_and_orphaned_ones() {
        let dir = tmpdir("resume");
        let mut store = SessionStore::create(&dir, manifest(5), lock(&dir)).unwrap();
        for i in 0..4 {
            store
                .commit_frame(format!("frame {i}").as_bytes(), "png", record(i))
                .unwrap();
        }
        drop(store);
        // Corrupt frame 1, leave a half-written frame 4 and an unlisted complete file 3.
        std::fs::write(dir.join("frames/0001.png"), b"frame X").unwrap();
        std::fs::write(dir.join("frames/0004.png.tmp"), b"fra").unwrap();
        let mut m = Manifest::load(&dir).unwrap();
        m.frames.retain(|f| f.index != 3);
        m.save(&dir).unwrap();

        let (store, report) = SessionStore::resume(&dir, lock(&dir)).unwrap();
        assert_eq!(report.kept, 2);
        assert_eq!(report.rejected.len(), 1);
        assert!(
            report.rejected[0].1.contains("frames/0001.png"),
            "{:?}",
            report.rejected
        );
        assert!(
            report.rejected[0].1.contains("checksum"),
            "{:?}",
            report.rejected
        );
        assert_eq!(report.tmp_removed, ["frames/0004.png.tmp"]);
        assert_eq!(report.orphans, ["frames/0003.png"]);
        let pending: Vec<usize> = store.pending().iter().map(|p| p.index).collect();
        assert_eq!(pending, [1, 3, 4]);
        // Nothing recorded was deleted: the corrupt and orphan files are kept aside.
        assert!(dir.join("frames/0001.png.corrupt").exists());
        assert!(dir.join("frames/0003.png.orphan").exists());
        let (entries, _) = journal::read(&dir).unwrap();
        assert!(entries.iter().any(|e| matches!(
            &e.record,
            Record::Session(Lifecycle::Resumed { kept: 2, .. })
        )));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn bracketed(index: usize) -> FrameRecord {
        FrameRecord {
            exposure_s: Some(1.0),
            bracket: [0.25, 4.0]
                .iter()
                .map(|&exposure_s| crate::session::format::BracketRecord {
                    exposure_s,
                    file: String::new(),
                    sha256: None,
                })
                .collect(),
            ..record(index)
        }
    }

    fn images<'a>(bytes: &'a [Vec<u8>]) -> Vec<Image<'a>> {
        bytes
            .iter()
            .map(|b| Image {
                bytes: b,
                extension: "png",
            })
            .collect()
    }

    #[test]
    fn a_bracket_is_listed_whole_or_retaken_whole() {
        let dir = tmpdir("bracket");
        let mut m = manifest(4);
        m.format_version = super::super::FORMAT_VERSION;
        let mut store = SessionStore::create(&dir, m, lock(&dir)).unwrap();
        let shots = |i: usize| -> Vec<Vec<u8>> {
            (0..3)
                .map(|k| format!("frame {i} exposure {k}").into_bytes())
                .collect()
        };
        for i in 0..3 {
            let r = store
                .commit_bracket(&images(&shots(i)), bracketed(i))
                .unwrap();
            assert_eq!(r.file, format!("frames/{i:04}.png"));
            assert_eq!(r.bracket[1].file, format!("frames/{i:04}-e2.png"));
            assert_eq!(
                r.bracket[1].sha256.as_deref(),
                Some(sha256_hex(&shots(i)[2]).as_str())
            );
        }
        let e = store
            .commit_bracket(&images(&shots(3)[..2]), bracketed(3))
            .unwrap_err();
        assert!(
            matches!(
                e,
                StoreError::BracketMismatch {
                    images: 2,
                    exposures: 3,
                    ..
                }
            ),
            "{e}"
        );
        drop(store);
        // A crash in the middle of position 3's commit: two of its files, unlisted. And a
        // damaged further exposure of position 1.
        std::fs::write(dir.join("frames/0003.png"), b"frame 3 exposure 0").unwrap();
        std::fs::write(dir.join("frames/0003-e1.png"), b"frame 3 exposure 1").unwrap();
        std::fs::write(dir.join("frames/0001-e2.png"), b"frame X").unwrap();
        let (store, report) = SessionStore::resume(&dir, lock(&dir)).unwrap();
        assert_eq!(report.kept, 2);
        assert_eq!(report.rejected.len(), 1);
        assert_eq!(report.rejected[0].0, "frames/0001-e2.png");
        let mut orphans = report.orphans.clone();
        orphans.sort();
        assert_eq!(
            orphans,
            [
                "frames/0001-e1.png",
                "frames/0001.png",
                "frames/0003-e1.png",
                "frames/0003.png"
            ]
        );
        let pending: Vec<usize> = store.pending().iter().map(|p| p.index).collect();
        assert_eq!(pending, [1, 3], "each retaken whole");
        assert!(dir.join("frames/0001-e2.png.corrupt").exists());
        assert!(dir.join("frames/0003.png.orphan").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn create_refuses_existing_session_and_foreign_directory() {
        let dir = tmpdir("exists");
        drop(SessionStore::create(&dir, manifest(1), lock(&dir)).unwrap());
        let e = SessionStore::create(&dir, manifest(1), lock(&dir)).unwrap_err();
        assert!(matches!(e, StoreError::Exists(_)), "{e}");
        let e = SessionStore::check_new(&dir).unwrap_err();
        assert!(matches!(e, StoreError::Exists(_)), "{e}");
        let other = tmpdir("foreign");
        std::fs::create_dir_all(&other).unwrap();
        std::fs::write(other.join("thesis.tex"), "precious").unwrap();
        let e = SessionStore::check_new(&other).unwrap_err();
        assert!(matches!(e, StoreError::NotEmpty(_)), "{e}");
        assert!(!other.join(LOCK_FILE).exists(), "nothing written into it");
        assert_eq!(
            std::fs::read_to_string(other.join("thesis.tex")).unwrap(),
            "precious"
        );
        std::fs::remove_dir_all(&dir).unwrap();
        std::fs::remove_dir_all(&other).unwrap();
    }

    #[test]
    fn a_full_disk_commits_no_frame_by_half_and_resume_continues_once_space_is_freed() {
        let dir = tmpdir("full");
        let mut store = SessionStore::create(&dir, manifest(4), lock(&dir)).unwrap();
        store.commit_frame(b"frame 0", "png", record(0)).unwrap();
        store.space_left = Some(10); // room for one more 7-byte frame
        store.commit_frame(b"frame 1", "png", record(1)).unwrap();
        let e = store
            .commit_frame(b"frame 2", "png", record(2))
            .unwrap_err();
        assert!(e.is_disk_full(), "{e}");
        assert!(e.to_string().contains("frames/0002.png"), "{e}");
        // Nothing of frame 2 is on disk or listed; the frames listed are whole.
        assert!(!dir.join("frames/0002.png").exists());
        assert!(!dir.join("frames/0002.png.tmp").exists());
        let m = Manifest::load(&dir).unwrap();
        let listed: Vec<usize> = m.frames.iter().map(|f| f.index).collect();
        assert_eq!(listed, [0, 1]);
        for f in &m.frames {
            verify_frame(&dir, f).unwrap();
        }
        drop(store);
        // Space freed: a resume keeps both frames and takes the rest.
        let (mut store, report) = SessionStore::resume(&dir, lock(&dir)).unwrap();
        assert_eq!(report.kept, 2);
        assert!(report.rejected.is_empty() && report.tmp_removed.is_empty());
        assert!(report.orphans.is_empty());
        for i in 2..4 {
            store
                .commit_frame(format!("frame {i}").as_bytes(), "png", record(i))
                .unwrap();
        }
        assert!(store.finish().unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn finish_marks_complete_only_when_all_positions_are_captured() {
        let dir = tmpdir("finish");
        let mut store = SessionStore::create(&dir, manifest(2), lock(&dir)).unwrap();
        store.commit_frame(b"a", "png", record(0)).unwrap();
        assert!(!store.finish().unwrap());
        store.commit_frame(b"b", "png", record(1)).unwrap();
        assert!(store.finish().unwrap());
        assert!(Manifest::load(&dir).unwrap().complete);
        assert!(store.commit_frame(b"c", "png", record(9)).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
