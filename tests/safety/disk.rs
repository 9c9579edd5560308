//! A full disk during a capture (point 7 of issue 15), on a real small tmpfs: the capture stops
//! saying so, no frame is half-committed, and `--resume` completes once space is freed. Needs
//! the right to mount (root, as on CI); without it the test says so and skips, and the store's
//! injected-ENOSPC unit test (`session::store`) still covers the logic.

use std::path::{Path, PathBuf};
use std::process::Command;

use btfrig::capture::run::capture;
use btfrig::session::store::verify_frame;

use crate::*;

/// A tmpfs mounted for the test, unmounted on drop.
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, bytes: u64) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(dir).map_err(|e| e.to_string())?;
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir)
            .output()
            .map_err(|e| format!("running mount: {e}"))?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).trim().to_string());
        }
        Ok(Tmpfs(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Bytes `dir`'s files take on a tmpfs (whole 4 KiB pages), split into (frames, the rest).
fn footprint(dir: &Path) -> (u64, u64) {
    let page = |n: usize| (n as u64).div_ceil(4096) * 4096;
    let (mut frames, mut rest) = (0, 0);
    for (name, bytes) in snapshot(dir) {
        if name.starts_with("frames/") {
            frames += page(bytes.len());
        } else {
            rest += page(bytes.len());
        }
    }
    (frames, rest)
}

#[test]
fn a_full_disk_stops_the_capture_cleanly_and_resume_completes_once_space_is_freed() {
    let _serial = serial();
    let root = temp_dir("disk");
    let sim = start_sim(200.0, vec![]);
    let config = config_on(sim.path());
    let reference = synth_reference(&config, &root.join("ref"));
    let (frames, rest) = footprint(&root.join("ref"));
    // Room for the session's own files, its journal and about half of its frames.
    let slack = 64 * 4096;
    let size = rest + frames + 4 * slack;
    let mount = root.join("disk");
    let _tmpfs = match Tmpfs::mount(&mount, size) {
        Ok(t) => t,
        Err(e) => {
            eprintln!(
                "SKIPPED a_full_disk_stops_the_capture...: cannot mount a tmpfs ({e}); \
                 session::store's injected-ENOSPC test covers the logic"
            );
            return;
        }
    };
    let ballast = mount.join("ballast");
    std::fs::write(&ballast, vec![0u8; (frames / 2 + 3 * slack) as usize]).expect("ballast");
    let session = mount.join("session");
    let rt = runtime();
    let err = rt
        .block_on(capture(&config, &session, false, &|_| {}, no_cancel()))
        .expect_err("the disk fills up");
    let text = err.to_string();
    assert!(err.disk_full(), "{text}");
    assert!(
        text.contains("No space left on device") && text.contains("disk is full"),
        "{text}"
    );
    assert!(text.contains("btfrig capture --resume"), "{text}");
    // What is listed is whole; nothing half-written is left in frames/.
    let m = Manifest::load(&session).expect("manifest still loads");
    assert!(
        !m.frames.is_empty() && m.frames.len() < m.plan.len(),
        "{}",
        m.frames.len()
    );
    for f in &m.frames {
        verify_frame(&session, f).expect("listed frame intact");
    }
    let stray: Vec<String> = snapshot(&session)
        .into_keys()
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(stray.is_empty(), "{stray:?}");

    std::fs::remove_file(&ballast).expect("free space");
    let summary = rt
        .block_on(capture(&config, &session, true, &|_| {}, no_cancel()))
        .expect("resume after space is freed");
    assert!(summary.complete, "{summary}");
    assert_eq!(checksums(&session), reference);
    drop(_tmpfs);
    let _ = std::fs::remove_dir_all(&root);
}
