//! Session downloads as tar archives, written by the `tar` crate. Only regular files and
//! directories go in: symlinks and anything else are skipped, so an archive never reaches
//! outside the tree it was given.

use std::io::{self, Read, Write};
use std::path::Path;

/// Write `root`'s tree as a tar archive whose entries start with `prefix/`, then the end
/// marker. Entries are in name order, with the files' modification times.
pub fn write_tree(root: &Path, prefix: &str, out: &mut impl Write) -> io::Result<()> {
    let mut builder = tar::Builder::new(out);
    append_dir(&mut builder, prefix, &std::fs::metadata(root)?)?;
    walk(&mut builder, root, prefix)?;
    builder.into_inner()?.flush()
}

fn header(kind: tar::EntryType, size: u64, mode: u32, meta: &std::fs::Metadata) -> tar::Header {
    let mut h = tar::Header::new_ustar();
    h.set_entry_type(kind);
    h.set_size(size);
    h.set_mode(mode);
    let mtime = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    h.set_mtime(mtime);
    h
}

fn append_dir(
    builder: &mut tar::Builder<impl Write>,
    name: &str,
    meta: &std::fs::Metadata,
) -> io::Result<()> {
    let mut h = header(tar::EntryType::Directory, 0, 0o755, meta);
    builder.append_data(&mut h, format!("{name}/"), io::empty())
}

fn walk(builder: &mut tar::Builder<impl Write>, dir: &Path, name: &str) -> io::Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)?.collect::<Result<_, _>>()?;
    entries.sort_by_key(|e| e.file_name());
    for entry in entries {
        let file_name = entry.file_name();
        let Some(file_name) = file_name.to_str() else {
            continue; // not representable in a portable archive
        };
        let kind = entry.file_type()?; // does not follow symlinks
        let path = entry.path();
        let entry_name = format!("{name}/{file_name}");
        if kind.is_dir() {
            append_dir(builder, &entry_name, &entry.metadata()?)?;
            walk(builder, &path, &entry_name)?;
        } else if kind.is_file() {
            let file = std::fs::File::open(&path)?;
            let meta = file.metadata()?;
            let size = meta.len();
            let mut h = header(tar::EntryType::Regular, size, 0o644, &meta);
            let exact = Exact {
                inner: file.take(size),
                left: size,
                path: &path,
            };
            builder.append_data(&mut h, &entry_name, exact)?;
        }
    }
    Ok(())
}

/// Reads exactly the size the header announced: a file that shrank while being archived is an
/// error, not a silently corrupt archive (the `tar` crate pads whatever it was given).
struct Exact<'a, R> {
    inner: R,
    left: u64,
    path: &'a Path,
}

impl<R: Read> Read for Exact<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = self.inner.read(buf)?;
        if n == 0 && self.left > 0 && !buf.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!("{} shrank while archiving", self.path.display()),
            ));
        }
        self.left -= n as u64;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn system_tar_and_the_tar_crate_read_what_we_write() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().join("s");
        let deep = root.join("frames").join("a".repeat(90));
        std::fs::create_dir_all(&deep).expect("mkdir");
        std::fs::write(root.join("session.json"), b"{}\n").expect("write");
        std::fs::write(deep.join("0000.png"), vec![7u8; 1000]).expect("write");
        #[cfg(unix)]
        std::os::unix::fs::symlink("/etc/passwd", root.join("link")).expect("symlink");
        let mut bytes = Vec::new();
        write_tree(&root, "scan", &mut bytes).expect("tar");

        let mut archive = tar::Archive::new(bytes.as_slice());
        let mut found = Vec::new();
        for entry in archive.entries().expect("entries") {
            let mut entry = entry.expect("entry");
            let path = entry.path().expect("path").display().to_string();
            let mut content = Vec::new();
            entry.read_to_end(&mut content).expect("read");
            found.push((path, content.len()));
        }
        let long = format!("scan/frames/{}/0000.png", "a".repeat(90));
        assert!(
            found.contains(&("scan/session.json".into(), 3)),
            "{found:?}"
        );
        assert!(found.contains(&(long, 1000)), "{found:?}");
        assert!(!found.iter().any(|(p, _)| p.contains("link")), "{found:?}");

        let archive_path = dir.path().join("out.tar");
        std::fs::write(&archive_path, &bytes).expect("write");
        let Ok(listing) = std::process::Command::new("tar")
            .arg("-tvf")
            .arg(&archive_path)
            .output()
        else {
            eprintln!("skipping the system tar half: no system tar");
            return;
        };
        assert!(
            listing.status.success(),
            "{}",
            String::from_utf8_lossy(&listing.stderr)
        );
        let text = String::from_utf8_lossy(&listing.stdout);
        assert!(text.contains("scan/session.json"), "{text}");
        assert!(text.contains(" 1000 "), "{text}");
    }

    #[test]
    fn a_file_that_shrinks_is_an_error() {
        let mut r = Exact {
            inner: (&b"abc"[..]).take(10),
            left: 10,
            path: Path::new("f"),
        };
        let mut buf = Vec::new();
        let e = r.read_to_end(&mut buf).expect_err("short");
        assert!(e.to_string().contains("shrank"), "{e}");
    }
}
