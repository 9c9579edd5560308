//! `btfrig doctor`: what a new machine needs, checked one item at a time, each with the fix.
//!
//! The checks look and do not touch: no serial port is opened (opening one toggles DTR, which
//! resets many microcontroller boards), no camera is triggered (a `gphoto2` camera is only
//! listed), and no directory is created (a missing state directory is fine when its parent is
//! writable).
//!
//! Architecture Invariant: reads the machine's state only; the one write is a probe file in an
//! existing state directory, removed at once.

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::config::{CameraBackend, Config};
use crate::rig::plan::Plan;

/// How a check came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Ready.
    Ok,
    /// Works, but something is worth knowing (only the tests need it, little margin, ...).
    Warn,
    /// Will not work until fixed.
    Fail,
}

impl Status {
    /// The word printed in front of the line.
    pub fn label(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::Warn => "warn",
            Status::Fail => "FAIL",
        }
    }
}

/// One line of the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    /// What was checked (`serial port`, `camera`, ...).
    pub name: &'static str,
    /// The outcome.
    pub status: Status,
    /// What was found.
    pub detail: String,
    /// What to do about it (none when it is ready).
    pub fix: Option<String>,
}

impl Check {
    fn ok(name: &'static str, detail: impl Into<String>) -> Check {
        Check {
            name,
            status: Status::Ok,
            detail: detail.into(),
            fix: None,
        }
    }

    fn bad(
        name: &'static str,
        status: Status,
        detail: impl Into<String>,
        fix: impl Into<String>,
    ) -> Check {
        Check {
            name,
            status,
            detail: detail.into(),
            fix: Some(fix.into()),
        }
    }
}

impl std::fmt::Display for Check {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:<4}  {:<12}  {}",
            self.status.label(),
            self.name,
            self.detail
        )?;
        if let Some(fix) = &self.fix {
            write!(f, "; fix: {fix}")?;
        }
        Ok(())
    }
}

/// Every check for `config` (`origin` names it in the first line).
pub fn run(config: &Config, origin: &str) -> Vec<Check> {
    vec![
        Check::ok("config", format!("{origin} loads and validates")),
        serial_port(&config.rig.port),
        camera(config),
        state_dir(&config.server.state_dir),
        disk_space(config),
        chromium(),
    ]
}

/// A `config` line for a configuration that does not load (the other checks need one).
pub fn config_failed(origin: &str, error: &str) -> Check {
    Check::bad(
        "config",
        Status::Fail,
        format!("{origin}: {error}"),
        "correct the field named above (config/default.toml documents every field)",
    )
}

fn serial_port(port: &str) -> Check {
    const NAME: &str = "serial port";
    if port == "sim" {
        return match crate::rig::pty::open_pair() {
            Ok(_) => Check::ok(
                NAME,
                "rig.port = \"sim\": the simulated rig on a pseudo-terminal (no hardware)",
            ),
            Err(e) => Check::bad(
                NAME,
                Status::Fail,
                format!("rig.port = \"sim\" needs a pseudo-terminal: {e}"),
                "mount devpts (/dev/pts) or run where pseudo-terminals are available",
            ),
        };
    }
    let path = Path::new(port);
    let others = || {
        let found: Vec<String> = serialport::available_ports()
            .unwrap_or_default()
            .into_iter()
            .map(|p| p.port_name)
            .collect();
        if found.is_empty() {
            "no serial port is present".to_string()
        } else {
            format!("ports present: {}", found.join(", "))
        }
    };
    let meta =
        match std::fs::metadata(path) {
            Ok(m) => m,
            Err(e) => return Check::bad(
                NAME,
                Status::Fail,
                format!("{port}: {e} ({})", others()),
                "plug the rig's USB-serial cable in, or set rig.port to the device it appears as \
                 (`dmesg | tail` names it)",
            ),
        };
    if !is_char_device(&meta) {
        return Check::bad(
            NAME,
            Status::Fail,
            format!("{port} is not a character device ({})", others()),
            "set rig.port to the serial device (e.g. /dev/ttyUSB0 or /dev/ttyACM0)",
        );
    }
    match accessible(path, libc::R_OK | libc::W_OK) {
        Ok(()) => Check::ok(
            NAME,
            format!("{port}: a serial device you can read and write"),
        ),
        Err(e) => {
            let group = group_of(&meta).unwrap_or_else(|| "dialout".into());
            Check::bad(
                NAME,
                Status::Fail,
                format!("{port}: {e} (owned by group {group})"),
                format!("sudo usermod -aG {group} $USER, then log out and in again"),
            )
        }
    }
}

#[cfg(unix)]
fn is_char_device(meta: &std::fs::Metadata) -> bool {
    use std::os::unix::fs::FileTypeExt as _;
    meta.file_type().is_char_device()
}

/// `access(2)` for the real user: what opening would allow, without opening.
fn accessible(path: &Path, mode: libc::c_int) -> Result<(), std::io::Error> {
    use std::os::unix::ffi::OsStrExt as _;
    let c = CString::new(path.as_os_str().as_bytes())
        .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    // SAFETY: `c` is a valid NUL-terminated string that outlives the call.
    if unsafe { libc::access(c.as_ptr(), mode) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// The name of the file's group, from /etc/group.
fn group_of(meta: &std::fs::Metadata) -> Option<String> {
    use std::os::unix::fs::MetadataExt as _;
    let gid = meta.gid().to_string();
    std::fs::read_to_string("/etc/group")
        .ok()?
        .lines()
        .map(|l| l.split(':').collect::<Vec<_>>())
        .find(|f| f.len() > 2 && f[2] == gid)
        .map(|f| f[0].to_string())
}

/// The program on PATH (or at a path) that `name` runs.
pub fn find_program(name: &str) -> Option<PathBuf> {
    let is_exe = |p: &Path| accessible(p, libc::X_OK).is_ok() && p.is_file();
    if name.contains('/') {
        let p = PathBuf::from(name);
        return is_exe(&p).then_some(p);
    }
    std::env::var_os("PATH")
        .map(|paths| std::env::split_paths(&paths).collect::<Vec<_>>())
        .unwrap_or_default()
        .into_iter()
        .map(|d| d.join(name))
        .find(|p| is_exe(p))
}

/// Run `program args`, killed after `limit`: `(exit status success, stdout)` or why not.
fn probe(program: &Path, args: &[&str], limit: Duration) -> Result<(bool, String), String> {
    let mut child = Command::new(program)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .map_err(|e| e.to_string())?;
    let out = child.stdout.take();
    let reader = std::thread::spawn(move || out.map(std::io::read_to_string));
    let start = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(status)) => {
                let text = reader
                    .join()
                    .ok()
                    .flatten()
                    .and_then(Result::ok)
                    .unwrap_or_default();
                return Ok((status.success(), text));
            }
            Ok(None) if start.elapsed() > limit => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(format!("no answer within {} s", limit.as_secs()));
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(e.to_string()),
        }
    }
}

fn camera(config: &Config) -> Check {
    const NAME: &str = "camera";
    match config.camera.backend {
        CameraBackend::Synthetic => Check::ok(
            NAME,
            "camera.backend = \"synthetic\": frames are rendered (no camera)",
        ),
        CameraBackend::Watch => {
            let dir = &config.camera.watch.dir;
            match std::fs::read_dir(dir) {
                Ok(_) => Check::ok(
                    NAME,
                    format!("camera.watch.dir {} exists and is readable", dir.display()),
                ),
                Err(e) => Check::bad(
                    NAME,
                    Status::Fail,
                    format!("camera.watch.dir {}: {e}", dir.display()),
                    "create the directory your tethering tool saves into, or set camera.watch.dir",
                ),
            }
        }
        CameraBackend::Command => {
            let template = &config.camera.command.template;
            let Some(program) = template.split_whitespace().next() else {
                return Check::bad(
                    NAME,
                    Status::Fail,
                    "camera.command.template is empty",
                    "set camera.command.template, e.g. \"gphoto2 --capture-image-and-download \
                     --force-overwrite --filename {path}\"",
                );
            };
            let Some(path) = find_program(program) else {
                let install = if program == "gphoto2" {
                    "apt-get install -y gphoto2"
                } else {
                    "install it"
                };
                return Check::bad(
                    NAME,
                    Status::Fail,
                    format!("camera.command.template runs {program}, which is not on PATH"),
                    format!("{install}, or set camera.command.template to a program that exists"),
                );
            };
            command_answers(&path, program)
        }
    }
}

/// Whether the camera command answers: `gphoto2` must list a camera; another program must
/// answer `--version` (it is never asked to capture).
fn command_answers(path: &Path, program: &str) -> Check {
    const NAME: &str = "camera";
    let limit = Duration::from_secs(10);
    if Path::new(program).file_name().and_then(|n| n.to_str()) == Some("gphoto2") {
        return match probe(path, &["--auto-detect"], limit) {
            Ok((true, text)) => {
                // `gphoto2 --auto-detect`: a header, a dashed line, then one line per camera.
                let cameras: Vec<&str> = text
                    .lines()
                    .skip_while(|l| !l.starts_with("---"))
                    .skip(1)
                    .filter(|l| !l.trim().is_empty())
                    .collect();
                match cameras.first() {
                    Some(first) => Check::ok(
                        NAME,
                        format!(
                            "{} answers and sees {} camera(s): {}",
                            path.display(),
                            cameras.len(),
                            first.trim()
                        ),
                    ),
                    None => Check::bad(
                        NAME,
                        Status::Fail,
                        format!("{} answers but sees no camera", path.display()),
                        "connect the camera over USB and switch it on; close programs that hold \
                         it (e.g. `pkill -f gvfs-gphoto2-volume-monitor`)",
                    ),
                }
            }
            Ok((false, _)) => Check::bad(
                NAME,
                Status::Fail,
                format!("{} --auto-detect failed", path.display()),
                "run `gphoto2 --auto-detect` by hand to see why",
            ),
            Err(e) => Check::bad(
                NAME,
                Status::Fail,
                format!("{} --auto-detect: {e}", path.display()),
                "unplug and replug the camera; run `gphoto2 --auto-detect` by hand",
            ),
        };
    }
    match probe(path, &["--version"], limit) {
        Ok((answered, _)) => Check::ok(
            NAME,
            format!(
                "{} found and runs (`--version` {}; it was not asked to capture)",
                path.display(),
                if answered {
                    "answered"
                } else {
                    "exited with a failure status"
                }
            ),
        ),
        Err(e) => Check::bad(
            NAME,
            Status::Fail,
            format!("{} --version: {e}", path.display()),
            "run the camera command by hand to see why it hangs or fails",
        ),
    }
}

/// The directory itself, or the nearest ancestor that exists.
fn existing_ancestor(dir: &Path) -> Option<PathBuf> {
    let absolute = if dir.is_absolute() {
        dir.to_path_buf()
    } else {
        std::env::current_dir().ok()?.join(dir)
    };
    absolute
        .ancestors()
        .find(|a| a.exists())
        .map(Path::to_path_buf)
}

fn state_dir(dir: &Path) -> Check {
    const NAME: &str = "state dir";
    let shown = dir.display();
    if dir.exists() {
        if !dir.is_dir() {
            return Check::bad(
                NAME,
                Status::Fail,
                format!("server.state_dir {shown} is not a directory"),
                "set server.state_dir (or --state-dir) to a directory",
            );
        }
        let probe = dir.join(format!(".btfrig-doctor-{}", std::process::id()));
        return match std::fs::write(&probe, b"probe") {
            Ok(()) => {
                let _ = std::fs::remove_file(&probe);
                Check::ok(NAME, format!("server.state_dir {shown} is writable"))
            }
            Err(e) => Check::bad(
                NAME,
                Status::Fail,
                format!("server.state_dir {shown} is not writable: {e}"),
                format!("sudo chown -R $USER {shown}, or set server.state_dir (or --state-dir)"),
            ),
        };
    }
    match existing_ancestor(dir) {
        Some(parent) if parent.is_dir() && accessible(&parent, libc::W_OK).is_ok() => Check::ok(
            NAME,
            format!(
                "server.state_dir {shown} does not exist yet; `btfrig serve` creates it in {}",
                parent.display()
            ),
        ),
        Some(parent) => Check::bad(
            NAME,
            Status::Fail,
            format!(
                "server.state_dir {shown} does not exist and {} is not a writable directory",
                parent.display()
            ),
            format!("sudo mkdir -p {shown} && sudo chown $USER {shown}, or set server.state_dir"),
        ),
        None => Check::bad(
            NAME,
            Status::Fail,
            format!("server.state_dir {shown}: no part of the path exists"),
            "set server.state_dir (or --state-dir) to a directory on a mounted file system",
        ),
    }
}

/// Bytes free for an unprivileged user on the file system holding `path`.
fn free_bytes(path: &Path) -> Result<u64, std::io::Error> {
    use std::os::unix::ffi::OsStrExt as _;
    let c = CString::new(path.as_os_str().as_bytes())
        .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
    // SAFETY: an all-zero statvfs is a valid value to be overwritten; `c` outlives the call.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: both pointers are valid for the duration of the call.
    if unsafe { libc::statvfs(c.as_ptr(), &mut s) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    #[allow(clippy::unnecessary_cast)] // the field types differ between platforms
    Ok(s.f_bavail as u64 * s.f_frsize as u64)
}

/// The disk a session of `config`'s plan needs: every frame uncompressed (a PNG is smaller, a
/// camera's TIFF is not) plus a fit's output (weights and images, about a fifth more).
pub fn session_bytes(config: &Config, frames: usize) -> u64 {
    let c = &config.camera;
    let frame = u64::from(c.width) * u64::from(c.height) * 3 * u64::from(c.bit_depth.div_ceil(8));
    let session = frame * frames as u64;
    session + session / 5
}

/// `n` bytes in MB or GB, for people.
fn human(n: u64) -> String {
    if n >= 1 << 30 {
        format!("{:.1} GB", n as f64 / f64::from(1u32 << 30))
    } else {
        format!("{:.0} MB", (n as f64 / f64::from(1u32 << 20)).ceil())
    }
}

fn disk_space(config: &Config) -> Check {
    const NAME: &str = "disk space";
    let frames = match Plan::from_config(config) {
        Ok(plan) => plan.positions.len(),
        Err(e) => {
            return Check::bad(
                NAME,
                Status::Fail,
                format!("the plan does not enumerate: {e}"),
                "fix [plan] (`btfrig plan --config FILE` shows it)",
            )
        }
    };
    let need = session_bytes(config, frames);
    let dir = &config.server.state_dir;
    let Some(fs) = existing_ancestor(dir) else {
        return Check::bad(
            NAME,
            Status::Fail,
            format!("no file system for {}", dir.display()),
            "set server.state_dir to a directory on a mounted file system",
        );
    };
    match free_bytes(&fs) {
        Ok(free) if free >= need => Check::ok(
            NAME,
            format!(
                "{} free at {}; a session of {frames} frames ({}x{}, {}-bit) and its fit need \
                 about {}",
                human(free),
                fs.display(),
                config.camera.width,
                config.camera.height,
                config.camera.bit_depth,
                human(need)
            ),
        ),
        Ok(free) => Check::bad(
            NAME,
            Status::Fail,
            format!(
                "{} free at {}, but a session of {frames} frames and its fit need about {}",
                human(free),
                fs.display(),
                human(need)
            ),
            "free some space, or set server.state_dir (and capture --out) on a larger disk",
        ),
        Err(e) => Check::bad(
            NAME,
            Status::Warn,
            format!("cannot read the free space of {}: {e}", fs.display()),
            "check with `df -h`",
        ),
    }
}

/// The browser the dashboard test drives, by the names Debian and others use.
pub fn chromium_path() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|n| find_program(n))
}

fn chromium() -> Check {
    const NAME: &str = "chromium";
    match chromium_path() {
        Some(p) => Check::ok(NAME, format!("{} (for the dashboard test)", p.display())),
        None => Check::bad(
            NAME,
            Status::Warn,
            "not on PATH: only the dashboard test needs it (it skips without)",
            "apt-get install -y chromium",
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(toml: &str) -> Config {
        Config::from_toml_str(toml).expect("config")
    }

    #[test]
    fn a_missing_port_and_camera_fail_with_their_fixes() {
        let dir = tempfile::tempdir().expect("tempdir");
        let c = config(&format!(
            "[rig]\nport = \"{0}/ttyNOPE0\"\n[camera]\nbackend = \"command\"\n\
             [camera.command]\ntemplate = \"no-such-camera-tool-xyz {{path}}\"\n\
             [server]\nstate_dir = \"{0}/state\"\n",
            dir.path().display()
        ));
        let checks = run(&c, "lab.toml");
        let by = |n: &str| checks.iter().find(|c| c.name == n).expect(n).clone();
        let port = by("serial port");
        assert_eq!(port.status, Status::Fail, "{port}");
        assert!(port.detail.contains("ttyNOPE0"), "{port}");
        assert!(
            port.fix.as_deref().unwrap_or("").contains("rig.port"),
            "{port}"
        );
        let cam = by("camera");
        assert_eq!(cam.status, Status::Fail, "{cam}");
        assert!(
            cam.detail.contains("no-such-camera-tool-xyz") && cam.detail.contains("not on PATH"),
            "{cam}"
        );
        // A state directory that does not exist yet is fine (its parent is writable), and
        // the check did not create it.
        let state = by("state dir");
        assert_eq!(state.status, Status::Ok, "{state}");
        assert!(!dir.path().join("state").exists());
        assert_eq!(by("disk space").status, Status::Ok);
    }

    #[test]
    fn a_file_in_place_of_the_port_or_state_dir_is_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let file = dir.path().join("plain");
        std::fs::write(&file, b"x").expect("write");
        let c = config(&format!(
            "[rig]\nport = \"{0}\"\n[server]\nstate_dir = \"{0}\"\n",
            file.display()
        ));
        let checks = run(&c, "x.toml");
        let port = &checks[1];
        assert!(
            port.status == Status::Fail && port.detail.contains("not a character device"),
            "{port}"
        );
        let state = &checks[3];
        assert!(
            state.status == Status::Fail && state.detail.contains("not a directory"),
            "{state}"
        );
        let line = state.to_string();
        assert!(line.starts_with("FAIL  state dir"), "{line}");
        assert!(line.contains("; fix: "), "{line}");
    }

    #[test]
    fn the_simulated_rig_and_a_program_that_answers_pass() {
        let c = config(
            "[camera]\nbackend = \"command\"\n[camera.command]\ntemplate = \"sh -c true {path}\"\n",
        );
        let checks = run(&c, "<embedded default>");
        assert_eq!(checks[1].status, Status::Ok, "{}", checks[1]);
        assert_eq!(checks[2].status, Status::Ok, "{}", checks[2]);
        assert!(checks[2].detail.contains("not asked to capture"));
    }

    #[test]
    fn session_size_follows_plan_and_pixels() {
        let c =
            config("[camera]\nwidth = 100\nheight = 50\ncx = 49.5\ncy = 24.5\nbit_depth = 16\n");
        assert_eq!(session_bytes(&c, 10), 100 * 50 * 3 * 2 * 10 * 6 / 5);
        assert_eq!(human(3 << 30), "3.0 GB");
        assert_eq!(human(1), "1 MB");
    }
}
