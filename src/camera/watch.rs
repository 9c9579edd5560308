//! The watched-directory backend: tethering software drops each frame into a directory; the
//! first new PNG/TIFF file whose size has stopped changing is taken (moved out of the
//! directory, so the next capture cannot pick it up again). A camera that brackets by itself
//! (auto exposure bracketing) drops one file per exposure after one trigger: the oldest `n`,
//! in the order written, are the exposures of `camera.exposures_s` in its order, and any other
//! count is an error ([`CameraError::WrongCount`]; the files are moved to `unmatched/`).

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{check_frame, CameraError, Frame, FrameSpec};

/// Subdirectory of the watched directory that files of a bracket with the wrong count go to.
pub const UNMATCHED_DIR: &str = "unmatched";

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
    /// The `n` files one trigger of a bracket of `n` exposures writes, in the order written.
    /// After they are complete the directory is listed once more, one poll later: a further
    /// file (the camera took more shots than `n`) fails the bracket, and so does a timeout
    /// with fewer; either way the files are moved to [`UNMATCHED_DIR`], nothing is deleted.
    pub async fn capture_bracket(&self, n: usize) -> Result<Vec<Frame>, CameraError> {
        if n <= 1 {
            return Ok(vec![self.capture().await?]);
        }
        let deadline = tokio::time::Instant::now() + self.timeout;
        let mut last: Option<Vec<(PathBuf, u64)>> = None;
        loop {
            let images = images_in(&self.dir)?;
            if images.len() >= n {
                let first = images[..n].to_vec();
                // Stable sizes over one poll interval: the writer has finished these.
                if last.as_ref() == Some(&first) && first.iter().all(|(_, size)| *size > 0) {
                    tokio::time::sleep(self.poll).await;
                    let now = images_in(&self.dir)?;
                    if now.len() > n {
                        return Err(self.unmatched(&now, n)?);
                    }
                    let mut frames = Vec::with_capacity(n);
                    for (path, _) in &first {
                        frames.push(self.take(path)?);
                    }
                    return Ok(frames);
                }
                last = Some(first);
            }
            if tokio::time::Instant::now() >= deadline {
                if images.is_empty() {
                    return Err(CameraError::WatchTimeout {
                        dir: self.dir.clone(),
                        seconds: self.timeout.as_secs_f64(),
                    });
                }
                return Err(self.unmatched(&images, n)?);
            }
            tokio::time::sleep(self.poll).await;
        }
    }

    /// Reads, removes and checks one file.
    fn take(&self, path: &Path) -> Result<Frame, CameraError> {
        let io = |source| CameraError::Io {
            path: path.to_path_buf(),
            source,
        };
        let bytes = std::fs::read(path).map_err(io)?;
        std::fs::remove_file(path).map_err(io)?;
        check_frame(bytes, self.spec, &path.display().to_string())
    }

    /// Moves `images` to [`UNMATCHED_DIR`] (never over a file there) and says why.
    fn unmatched(&self, images: &[(PathBuf, u64)], n: usize) -> Result<CameraError, CameraError> {
        let kept = self.dir.join(UNMATCHED_DIR);
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CameraError::Io { path, source }
        };
        std::fs::create_dir_all(&kept).map_err(io(&kept))?;
        for (path, _) in images {
            let name = path.file_name().unwrap_or_default().to_string_lossy();
            let target = (0..)
                .map(|k| match k {
                    0 => kept.join(&*name),
                    k => kept.join(format!("{k}-{name}")),
                })
                .find(|t| !t.exists())
                .unwrap_or_else(|| kept.join(&*name));
            std::fs::rename(path, &target).map_err(io(path))?;
        }
        Ok(CameraError::WrongCount {
            dir: self.dir.clone(),
            found: images.len(),
            expected: n,
            kept,
        })
    }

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
    Ok(images_in(dir)?.into_iter().next())
}

/// The `.png`/`.tif`/`.tiff` files directly in `dir` with their sizes, oldest first (by
/// modification time, then name).
fn images_in(dir: &Path) -> Result<Vec<(PathBuf, u64)>, CameraError> {
    let entries = std::fs::read_dir(dir).map_err(|source| CameraError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut found: Vec<(std::time::SystemTime, PathBuf, u64)> = Vec::new();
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
        if !meta.is_file() {
            continue;
        }
        let modified = meta.modified().unwrap_or(std::time::UNIX_EPOCH);
        found.push((modified, path, meta.len()));
    }
    found.sort();
    Ok(found.into_iter().map(|(_, p, s)| (p, s)).collect())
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

    /// A PNG whose first pixel's red value tells which file it was.
    fn tagged_png(tag: u8) -> Vec<u8> {
        let img = image::RgbImage::from_fn(8, 6, |x, y| image::Rgb([tag, x as u8, y as u8]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[tokio::test]
    async fn a_bracket_takes_one_file_per_exposure_in_order_and_refuses_a_wrong_count() {
        let dir = std::env::temp_dir().join(format!("btfrig-watch-aeb-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let cam = WatchCamera {
            dir: dir.clone(),
            timeout: Duration::from_millis(600),
            spec: FrameSpec {
                width: 8,
                height: 6,
                bit_depth: 8,
            },
            poll: Duration::from_millis(20),
        };
        let drop_files = |names: &[&str]| {
            for (k, name) in names.iter().enumerate() {
                std::fs::write(dir.join(name), tagged_png(k as u8)).unwrap();
                // Distinct modification times: the order written is the order of exposures.
                std::thread::sleep(Duration::from_millis(15));
            }
        };
        let first_red = |f: &Frame| image::load_from_memory(&f.bytes).unwrap().to_rgb8()[(0, 0)][0];
        // Three shots of a three-exposure bracket, named against their order written.
        drop_files(&["c.png", "b.png", "a.png"]);
        let frames = cam.capture_bracket(3).await.unwrap();
        assert_eq!(frames.iter().map(first_red).collect::<Vec<_>>(), [0, 1, 2]);
        assert!(images_in(&dir).unwrap().is_empty(), "all three taken");

        // Four shots for three exposures: refused, all four kept aside, the directory empty.
        drop_files(&["d1.png", "d2.png", "d3.png", "d4.png"]);
        let e = cam.capture_bracket(3).await.unwrap_err();
        assert!(
            matches!(
                e,
                CameraError::WrongCount {
                    found: 4,
                    expected: 3,
                    ..
                }
            ),
            "{e}"
        );
        let text = e.to_string();
        assert!(
            text.contains("camera.exposures_s") && text.contains("unmatched"),
            "{text}"
        );
        assert!(images_in(&dir).unwrap().is_empty());
        assert_eq!(images_in(&dir.join(UNMATCHED_DIR)).unwrap().len(), 4);

        // Two shots for three: refused at the timeout, the two kept aside.
        drop_files(&["e1.png", "e2.png"]);
        let e = cam.capture_bracket(3).await.unwrap_err();
        assert!(
            matches!(
                e,
                CameraError::WrongCount {
                    found: 2,
                    expected: 3,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(images_in(&dir.join(UNMATCHED_DIR)).unwrap().len(), 6);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
