//! Whole-or-nothing file writes: a temporary file beside the target, fsync, rename, fsync of the
//! directory. A crash leaves either the old file, the new file, or a stray `*.tmp` that readers
//! ignore and writers remove.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// Suffix of in-flight temporary files; a resumed session deletes any it finds.
pub const TMP_SUFFIX: &str = ".tmp";

/// Writes `bytes` to `path` atomically (temporary file, fsync, rename, directory fsync).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |file| file.write_all(bytes))
}

/// [`write_atomic`] with the temporary file's content written by `fill`. A failure (a full disk:
/// ENOSPC) removes the partial temporary file at once, so it neither holds space nor survives.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut File) -> io::Result<()>,
) -> io::Result<()> {
    let tmp = tmp_path(path);
    let written = File::create(&tmp).and_then(|mut file| {
        fill(&mut file)?;
        file.sync_all()
    });
    if let Err(e) = written {
        let _ = fs::remove_file(&tmp);
        return Err(e);
    }
    fs::rename(&tmp, path)?;
    sync_dir(path)
}

/// Whether an I/O error says the disk (or the user's quota) is full.
pub fn is_disk_full(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::StorageFull
        || matches!(e.raw_os_error(), Some(libc::ENOSPC | libc::EDQUOT))
}

/// [`is_disk_full`] for an error that reached us as text: an I/O error's message (ENOSPC,
/// EDQUOT) or SQLite's "database or disk is full". The server's 507 and the soak's log check
/// use it, so that every layer agrees on what a full disk looks like.
pub fn says_disk_full(text: &str) -> bool {
    [
        "No space left on device",
        "Disk quota exceeded",
        "disk is full",
    ]
    .iter()
    .any(|s| text.contains(s))
}

/// The temporary path used while `path` is being written.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(TMP_SUFFIX);
    path.with_file_name(name)
}

/// Fsyncs the directory holding `path`, so that a rename survives a power cut.
pub fn sync_dir(path: &Path) -> io::Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => File::open(dir)?.sync_all(),
        _ => File::open(".")?.sync_all(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_file_and_leaves_no_tmp() {
        let dir = std::env::temp_dir().join(format!("btfrig-atomic-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.json");
        write_atomic(&path, b"first").unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"second");
        assert!(!tmp_path(&path).exists());
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_full_disk_reads_the_same_as_an_error_and_as_text() {
        for errno in [libc::ENOSPC, libc::EDQUOT] {
            let e = io::Error::from_raw_os_error(errno);
            assert!(is_disk_full(&e) && says_disk_full(&e.to_string()), "{e}");
        }
        assert!(says_disk_full("scan database: database or disk is full"));
        let other = io::Error::from_raw_os_error(libc::EACCES);
        assert!(!is_disk_full(&other) && !says_disk_full(&other.to_string()));
    }
}
