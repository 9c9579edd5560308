//! A minimal ustar writer for session downloads: regular files and directories only (symlinks
//! and anything else are skipped, so an archive never reaches outside the tree it was given).

use std::io::{self, Read as _, Write};
use std::path::Path;

const BLOCK: usize = 512;

/// Write `root`'s tree as a tar archive whose entries start with `prefix/`.
pub fn write_tree(root: &Path, prefix: &str, out: &mut impl Write) -> io::Result<()> {
    header(out, &format!("{prefix}/"), 0, b'5', 0o755)?;
    walk(root, prefix, out)?;
    out.write_all(&[0u8; 2 * BLOCK])?;
    out.flush()
}

fn walk(dir: &Path, name: &str, out: &mut impl Write) -> io::Result<()> {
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
            header(out, &format!("{entry_name}/"), 0, b'5', 0o755)?;
            walk(&path, &entry_name, out)?;
        } else if kind.is_file() {
            let mut file = std::fs::File::open(&path)?;
            let size = file.metadata()?.len();
            header(out, &entry_name, size, b'0', 0o644)?;
            let copied = io::copy(&mut (&mut file).take(size), out)?;
            if copied != size {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    format!("{} shrank while archiving", path.display()),
                ));
            }
            let pad = (BLOCK - (size as usize % BLOCK)) % BLOCK;
            out.write_all(&vec![0u8; pad])?;
        }
    }
    Ok(())
}

fn octal(field: &mut [u8], value: u64) {
    let digits = field.len() - 1;
    let text = format!("{value:0digits$o}");
    field[..digits].copy_from_slice(&text.as_bytes()[text.len() - digits..]);
    field[digits] = 0;
}

fn header(out: &mut impl Write, name: &str, size: u64, kind: u8, mode: u64) -> io::Result<()> {
    let mut h = [0u8; BLOCK];
    let bytes = name.as_bytes();
    // ustar: names over 100 bytes are split at a '/' into prefix (155) and name (100).
    let (pre, base) = if bytes.len() <= 100 {
        (&[][..], bytes)
    } else {
        let split = bytes
            .iter()
            .enumerate()
            .rev()
            .find(|&(i, &b)| b == b'/' && i <= 155 && bytes.len() - i - 1 <= 100)
            .map(|(i, _)| i)
            .ok_or_else(|| {
                io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!("path too long for tar: {name}"),
                )
            })?;
        (&bytes[..split], &bytes[split + 1..])
    };
    h[..base.len()].copy_from_slice(base);
    octal(&mut h[100..108], mode);
    octal(&mut h[108..116], 0);
    octal(&mut h[116..124], 0);
    if size >= 8u64.pow(11) {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{name} is too large for tar"),
        ));
    }
    octal(&mut h[124..136], size);
    octal(&mut h[136..148], 0);
    h[156] = kind;
    h[257..263].copy_from_slice(b"ustar\0");
    h[263..265].copy_from_slice(b"00");
    h[345..345 + pre.len()].copy_from_slice(pre);
    h[148..156].copy_from_slice(b"        ");
    let sum: u64 = h.iter().map(|&b| u64::from(b)).sum();
    let text = format!("{sum:06o}\0 ");
    h[148..156].copy_from_slice(text.as_bytes());
    out.write_all(&h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn system_tar_reads_what_we_write() {
        let dir = tempfile::tempdir().expect("tempdir");
        let root = dir.path().join("s");
        let deep = root.join("frames").join("a".repeat(90));
        std::fs::create_dir_all(&deep).expect("mkdir");
        std::fs::write(root.join("session.json"), b"{}\n").expect("write");
        std::fs::write(deep.join("0000.png"), vec![7u8; 1000]).expect("write");
        #[cfg(unix)]
        std::os::unix::fs::symlink("/etc/passwd", root.join("link")).expect("symlink");
        let archive = dir.path().join("out.tar");
        let mut file = std::fs::File::create(&archive).expect("create");
        write_tree(&root, "scan", &mut file).expect("tar");
        let Ok(listing) = std::process::Command::new("tar")
            .arg("-tvf")
            .arg(&archive)
            .output()
        else {
            eprintln!("skipping: no system tar");
            return;
        };
        assert!(
            listing.status.success(),
            "{}",
            String::from_utf8_lossy(&listing.stderr)
        );
        let text = String::from_utf8_lossy(&listing.stdout);
        assert!(text.contains("scan/session.json"), "{text}");
        assert!(
            text.contains(&format!("{}/0000.png", "a".repeat(90))),
            "{text}"
        );
        assert!(text.contains(" 1000 "), "{text}");
        assert!(!text.contains("link"), "{text}");
    }
}
