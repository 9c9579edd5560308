//! The external-command backend: runs a program (e.g. `gphoto2 --capture-image-and-download
//! --filename {path}`) that writes one frame to `{path}`, with a timeout and retries.
//! The template is split on whitespace and run without a shell, so no quoting surprises.
//! `{exposure_s}` and `{shutter}` become the exposure being taken (once per exposure of a
//! bracket), e.g. `gphoto2 --set-config-value shutterspeed={shutter} ...`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use super::{check_frame, CameraError, Frame, FrameSpec};

/// Runs the configured command once per frame.
#[derive(Debug, Clone)]
pub struct CommandCamera {
    /// Program and arguments; `{path}` in any argument is replaced by the output path,
    /// `{exposure_s}` and `{shutter}` by the exposure ([`seconds_text`], [`shutter_text`]).
    pub template: Vec<String>,
    pub timeout: Duration,
    /// Attempts after the first for transient failures (non-zero exit, timeout, no file).
    pub retries: u32,
    pub spec: FrameSpec,
    /// Directory for the command's output files (outside the session).
    pub scratch: PathBuf,
}

impl CommandCamera {
    /// Captures one frame exposed `exposure_s` seconds, retrying transient failures; `tag`
    /// names the frame in file names.
    pub async fn capture(&self, tag: &str, exposure_s: f64) -> Result<Frame, CameraError> {
        let mut attempt = 0;
        loop {
            match self.capture_once(tag, exposure_s).await {
                Ok(frame) => return Ok(frame),
                Err(e) if e.is_transient() && attempt < self.retries => {
                    attempt += 1;
                    tracing::warn!(attempt, error = %e, "camera command failed, retrying");
                    tokio::time::sleep(Duration::from_millis(200 * u64::from(attempt))).await;
                }
                Err(e) => return Err(e),
            }
        }
    }

    async fn capture_once(&self, tag: &str, exposure_s: f64) -> Result<Frame, CameraError> {
        let path = self.scratch.join(format!("{tag}.capture"));
        let _ = tokio::fs::remove_file(&path).await;
        let (seconds, shutter) = (seconds_text(exposure_s), shutter_text(exposure_s));
        let args: Vec<String> = self
            .template
            .iter()
            .map(|a| {
                a.replace("{path}", &path.to_string_lossy())
                    .replace("{exposure_s}", &seconds)
                    .replace("{shutter}", &shutter)
            })
            .collect();
        let shown = args.join(" ");
        let (program, rest) = args.split_first().ok_or_else(|| CameraError::Command {
            command: shown.clone(),
            why: "empty command template".into(),
        })?;
        let mut child = tokio::process::Command::new(program)
            .args(rest)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .map_err(|e| CameraError::Command {
                command: shown.clone(),
                why: format!("cannot start: {e}"),
            })?;
        let stderr = child.stderr.take();
        let status = match tokio::time::timeout(self.timeout, child.wait()).await {
            Ok(status) => status.map_err(|e| CameraError::Command {
                command: shown.clone(),
                why: e.to_string(),
            })?,
            Err(_) => {
                let _ = child.kill().await;
                return Err(CameraError::Timeout {
                    command: shown,
                    seconds: self.timeout.as_secs_f64(),
                });
            }
        };
        if !status.success() {
            let mut text = String::new();
            if let Some(mut err) = stderr {
                use tokio::io::AsyncReadExt;
                let _ = err.read_to_string(&mut text).await;
            }
            return Err(CameraError::Command {
                command: shown,
                why: format!("{status}: {}", text.trim()),
            });
        }
        read_frame(&path, self.spec).await
    }
}

/// `{exposure_s}`: the time in seconds, shortest form (`0.125`, `2`).
pub fn seconds_text(exposure_s: f64) -> String {
    format!("{exposure_s}")
}

/// `{shutter}`: the time as cameras (and gphoto2's `shutterspeed` choices) write it: `1/N`
/// below a second when `1/exposure_s` is a whole number (`1/8`, `1/250`), else seconds (`0.3`,
/// `2`).
pub fn shutter_text(exposure_s: f64) -> String {
    if exposure_s < 1.0 {
        let n = (1.0 / exposure_s).round();
        if n >= 2.0 && ((1.0 / exposure_s) - n).abs() < 1e-6 * n {
            return format!("1/{n}");
        }
    }
    seconds_text(exposure_s)
}

async fn read_frame(path: &Path, spec: FrameSpec) -> Result<Frame, CameraError> {
    let bytes = tokio::fs::read(path)
        .await
        .map_err(|source| CameraError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let _ = tokio::fs::remove_file(path).await;
    check_frame(bytes, spec, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("btfrig-cmd-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn camera(template: &str, scratch: PathBuf, retries: u32) -> CommandCamera {
        CommandCamera {
            template: template.split_whitespace().map(String::from).collect(),
            timeout: Duration::from_secs(5),
            retries,
            spec: FrameSpec {
                width: 8,
                height: 6,
                bit_depth: 8,
            },
            scratch,
        }
    }

    #[tokio::test]
    async fn transient_failure_is_retried_and_permanent_failure_reported() {
        let dir = scratch("retry");
        let source = dir.join("source.png");
        std::fs::write(&source, crate::camera::tests::png(8, 6)).unwrap();
        // Fails on the first call (no marker yet), succeeds on the second.
        let script = dir.join("flaky.sh");
        std::fs::write(
            &script,
            format!(
                "#!/bin/sh\nif [ -e {m} ]; then cp {s} \"$1\"; else touch {m}; echo busy >&2; exit 3; fi\n",
                m = dir.join("marker").display(),
                s = source.display()
            ),
        )
        .unwrap();
        let cam = camera(&format!("sh {} {{path}}", script.display()), dir.clone(), 2);
        let frame = cam.capture("0001", 1.0).await.unwrap();
        assert_eq!(frame.extension, "png");

        let cam = camera("false {path}", dir.clone(), 1);
        let e = cam.capture("0002", 1.0).await.unwrap_err().to_string();
        assert!(e.contains("false") && e.contains("exit"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[tokio::test]
    async fn the_exposure_reaches_the_command_line_in_both_notations() {
        let dir = scratch("exposure");
        let source = dir.join("source.png");
        std::fs::write(&source, crate::camera::tests::png(8, 6)).unwrap();
        let log = dir.join("args.log");
        let script = dir.join("shot.sh");
        std::fs::write(
            &script,
            format!(
                "#!/bin/sh\necho \"$1 $2\" >> {log}\ncp {s} \"$3\"\n",
                log = log.display(),
                s = source.display()
            ),
        )
        .unwrap();
        let cam = camera(
            &format!(
                "sh {} shutterspeed={{shutter}} t={{exposure_s}} {{path}}",
                script.display()
            ),
            dir.clone(),
            0,
        );
        for e in [0.125, 1.0 / 250.0, 0.3, 2.0] {
            cam.capture("0004", e).await.unwrap();
        }
        let text = std::fs::read_to_string(&log).unwrap();
        assert_eq!(
            text.lines().collect::<Vec<_>>(),
            [
                "shutterspeed=1/8 t=0.125",
                "shutterspeed=1/250 t=0.004",
                "shutterspeed=0.3 t=0.3",
                "shutterspeed=2 t=2"
            ]
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[tokio::test]
    async fn hung_command_times_out() {
        let dir = scratch("hang");
        let mut cam = camera("sleep 30", dir.clone(), 0);
        cam.timeout = Duration::from_millis(200);
        let e = cam.capture("0003", 1.0).await.unwrap_err();
        assert!(matches!(e, CameraError::Timeout { .. }), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
