//! The watched-directory backend: tethering software drops each frame into a directory; the
//! first new PNG/TIFF file whose size has stopped changing is taken (moved out of the
//! directory, so the next capture cannot pick it up again).

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{check_frame, CameraError, Frame, FrameSpec};

/// Waits for frames in `dir`.
#[derive(Debug, Clone)]
pub struct WatchCamera {
    pub dir: PathBuf,
    pub timeout: Duration,
    pub spec: FrameSpec,
    /// How often the directory is listed.
    pub poll: Duration,
}

impl WatchCamera {
    /// Takes the next complete frame file from the directory.
    pub async fn capture(&self) -> Result<Frame, CameraError> {
        let deadline = tokio::time::Instant::now() + self.timeout;
        let mut last: Option<(PathBuf, u64)> = None;
        loop {
            if let Some((path, size)) = oldest_image(&self.dir)? {
                // Stable size over one poll interval means the writer has finished.
                if last.as_ref() == Some(&(path.clone(), size)) && size > 0 {
                    let bytes = std::fs::read(&path).map_err(|source| CameraError::Io {
                        path: path.clone(),
                        source,
                    })?;
                    std::fs::remove_file(&path).map_err(|source| CameraError::Io {
                        path: path.clone(),
                        source,
                    })?;
                    return check_frame(bytes, self.spec, &path.display().to_string());
                }
                last = Some((path, size));
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(CameraError::WatchTimeout {
                    dir: self.dir.clone(),
                    seconds: self.timeout.as_secs_f64(),
                });
            }
            tokio::time::sleep(self.poll).await;
        }
    }
}

/// The oldest `.png`/`.tif`/`.tiff` file in `dir` (by modification time, then name).
fn oldest_image(dir: &Path) -> Result<Option<(PathBuf, u64)>, CameraError> {
    let entries = std::fs::read_dir(dir).map_err(|source| CameraError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut best: Option<(std::time::SystemTime, PathBuf, u64)> = None;
    for entry in entries.flatten() {
        let path = entry.path();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if !matches!(ext.as_deref(), Some("png" | "tif" | "tiff")) {
            continue;
        }
        let Ok(meta) = entry.metadata() else { continue };
        let modified = meta.modified().unwrap_or(std::time::UNIX_EPOCH);
        let candidate = (modified, path, meta.len());
        if best
            .as_ref()
            .is_none_or(|b| (candidate.0, &candidate.1) < (b.0, &b.1))
        {
            best = Some(candidate);
        }
    }
    Ok(best.map(|(_, p, s)| (p, s)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn takes_a_dropped_file_once_and_times_out_when_none_comes() {
        let dir = std::env::temp_dir().join(format!("btfrig-watch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cam = WatchCamera {
            dir: dir.clone(),
            timeout: Duration::from_millis(400),
            spec: FrameSpec {
                width: 8,
                height: 6,
                bit_depth: 8,
            },
            poll: Duration::from_millis(20),
        };
        std::fs::write(dir.join("IMG_0001.png"), crate::camera::tests::png(8, 6)).unwrap();
        std::fs::write(dir.join("notes.txt"), "ignored").unwrap();
        let frame = cam.capture().await.unwrap();
        assert_eq!(frame.extension, "png");
        assert!(!dir.join("IMG_0001.png").exists());
        let e = cam.capture().await.unwrap_err();
        assert!(matches!(e, CameraError::WatchTimeout { .. }), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
