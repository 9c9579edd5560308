//! Safe file access under a scan's directories: names from requests are checked against a
//! strict alphabet, paths from session manifests must be plain relative paths, and every file
//! served is a regular file (no symlinks) resolving inside its directory.

use std::path::{Component, Path, PathBuf};

/// Whether `name` is a plain file name we serve: `[A-Za-z0-9][A-Za-z0-9._-]*`, at most 128.
pub fn is_safe_name(name: &str) -> bool {
    let bytes = name.as_bytes();
    !bytes.is_empty()
        && bytes.len() <= 128
        && bytes[0].is_ascii_alphanumeric()
        && bytes
            .iter()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
        && !name.contains("..")
}

/// `dir/rel` if `rel` is a relative path of normal components naming a regular file (not a
/// symlink) that resolves inside `dir`.
pub fn regular_file_in(dir: &Path, rel: &str) -> Option<PathBuf> {
    let rel = Path::new(rel);
    if rel.as_os_str().is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return None;
    }
    let path = dir.join(rel);
    let meta = std::fs::symlink_metadata(&path).ok()?;
    (meta.is_file() && super::is_within(dir, &path)).then_some(path)
}

/// Extensions listed as images of a fit.
pub const IMAGE_EXTENSIONS: [&str; 5] = ["png", "tif", "tiff", "jpg", "svg"];

/// Content type by extension.
pub fn content_type(name: &str) -> &'static str {
    match name
        .rsplit('.')
        .next()
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => "image/png",
        Some("tif" | "tiff") => "image/tiff",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("svg") => "image/svg+xml",
        Some("json") => "application/json",
        _ => "application/octet-stream",
    }
}

/// Image files directly in any of `dirs`, sorted, each name once (the first directory's file).
pub fn images_in_all(dirs: &[PathBuf]) -> Vec<String> {
    let mut names: Vec<String> = dirs.iter().flat_map(|d| images_in(d)).collect();
    names.sort();
    names.dedup();
    names
}

/// The first of `dirs` holding the listed image `name`, as a regular file inside it.
pub fn image_in_all(dirs: &[PathBuf], name: &str) -> Option<PathBuf> {
    dirs.iter()
        .filter(|d| images_in(d).iter().any(|n| n == name))
        .find_map(|d| regular_file_in(d, name))
}

/// Image files directly in `dir`, sorted.
pub fn images_in(dir: &Path) -> Vec<String> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut names: Vec<String> = entries
        .filter_map(Result::ok)
        .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| is_safe_name(n))
        .filter(|n| {
            n.rsplit('.')
                .next()
                .is_some_and(|ext| IMAGE_EXTENSIONS.contains(&ext.to_ascii_lowercase().as_str()))
        })
        .collect();
    names.sort();
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_paths() {
        for bad in [
            "", "..", "../x", ".hidden", "a/b", "a\\b", "a..b", "x%2f", "é.png",
        ] {
            assert!(!is_safe_name(bad), "{bad}");
        }
        assert!(is_safe_name("normals.png"));
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::create_dir(dir.path().join("frames")).expect("mkdir");
        std::fs::write(dir.path().join("frames/0000.png"), b"x").expect("write");
        assert!(regular_file_in(dir.path(), "frames/0000.png").is_some());
        for bad in ["/etc/passwd", "../x", "frames/../../x", "frames", ""] {
            assert!(regular_file_in(dir.path(), bad).is_none(), "{bad}");
        }
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink("/etc/passwd", dir.path().join("frames/p.png")).expect("ln");
            assert!(regular_file_in(dir.path(), "frames/p.png").is_none());
        }
    }
}
