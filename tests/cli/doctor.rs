//! `btfrig doctor`: one line per check, each failing one with its fix, exit status 1.

use crate::{btfrig, text, write_config};

#[test]
fn doctor_prints_one_line_per_check_with_the_fix() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path().display();
    let config = write_config(
        dir.path(),
        &format!(
            "[rig]\nport = \"{d}/ttyUSB9\"\n[camera]\nbackend = \"command\"\n\
             [camera.command]\ntemplate = \"gphoto2-not-installed --filename {{path}}\"\n\
             [server]\nstate_dir = \"{d}/state\"\n"
        ),
    );
    let out = btfrig(&["doctor", "--config", &config], &[]);
    let stdout = text(&out.stdout);
    assert!(!out.status.success(), "a failed check fails the command");
    assert!(
        text(&out.stderr).contains("2 check(s) failed"),
        "{}",
        text(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    let names = [
        "config",
        "serial port",
        "camera",
        "state dir",
        "disk space",
        "chromium",
    ];
    assert_eq!(lines.len(), names.len(), "{stdout}");
    for (line, name) in lines.iter().zip(names) {
        assert!(line.contains(name), "{line:?} is not the {name} check");
        if line.starts_with("FAIL") {
            assert!(line.contains("; fix: "), "{line}");
        }
    }
    assert!(
        lines[1].starts_with("FAIL") && lines[1].contains("ttyUSB9"),
        "{stdout}"
    );
    assert!(
        lines[2].starts_with("FAIL") && lines[2].contains("gphoto2-not-installed"),
        "{stdout}"
    );
    assert!(lines[3].starts_with("ok"), "{stdout}");
    assert!(!dir.path().join("state").exists(), "doctor created nothing");

    // The embedded default (simulated rig, synthetic camera) needs no hardware.
    let out = btfrig(&["doctor"], &[]);
    let stdout = text(&out.stdout);
    assert!(
        stdout.lines().nth(1).is_some_and(|l| l.starts_with("ok")),
        "{stdout}"
    );
    assert!(
        stdout.lines().nth(2).is_some_and(|l| l.starts_with("ok")),
        "{stdout}"
    );

    let bad = write_config(dir.path(), "[rig]\nportt = 1\n");
    let out = btfrig(&["doctor", "--config", &bad], &[]);
    let stdout = text(&out.stdout);
    assert!(!out.status.success());
    assert!(
        stdout.starts_with("FAIL  config") && stdout.contains("portt"),
        "{stdout}"
    );
}

/// An executable shell script `dir/name` printing `stdout`.
fn script(dir: &std::path::Path, name: &str, stdout: &str) {
    use std::os::unix::fs::PermissionsExt as _;
    let path = dir.join(name);
    std::fs::write(&path, format!("#!/bin/sh\ncat <<'OUT'\n{stdout}\nOUT\n")).expect("script");
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
}

/// The line of the check `name` in doctor's output.
fn line<'a>(stdout: &'a str, name: &str) -> &'a str {
    stdout
        .lines()
        .find(|l| l.get(6..).is_some_and(|rest| rest.starts_with(name)))
        .unwrap_or_else(|| panic!("no {name} line: {stdout}"))
}

#[test]
fn doctor_looks_at_the_port_and_asks_gphoto2_for_a_camera() {
    let dir = tempfile::tempdir().expect("tempdir");
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).expect("mkdir");
    let path = format!(
        "{}:{}",
        bin.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let header = "Model                          Port\n\
                  ----------------------------------------------------------";
    let pty = btfrig::rig::pty::open_pair().expect("pty");
    let config = |port: &str| {
        write_config(
            dir.path(),
            &format!(
                "[rig]\nport = \"{port}\"\n[camera]\nbackend = \"command\"\n\
                 [camera.command]\ntemplate = \"gphoto2 --capture-image-and-download --filename {{path}}\"\n"
            ),
        )
    };

    // A serial device the user may read and write (a pseudo-terminal here), and gphoto2
    // listing one camera.
    script(
        &bin,
        "gphoto2",
        &format!("{header}\nCanon EOS 5D Mark III  usb:001,004"),
    );
    let c = config(&pty.slave_path.display().to_string());
    let out = btfrig(&["doctor", "--config", &c], &[("PATH", &path)]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    let port = line(&stdout, "serial port");
    assert!(
        port.starts_with("ok") && port.contains("a serial device you can read and write"),
        "{port}"
    );
    let camera = line(&stdout, "camera");
    assert!(
        camera.starts_with("ok") && camera.contains("sees 1 camera(s): Canon EOS 5D Mark III"),
        "{camera}"
    );

    // A regular file is no port; gphoto2 answering without a camera is a failure with a fix.
    script(&bin, "gphoto2", header);
    let file = dir.path().join("not-a-tty");
    std::fs::write(&file, b"").expect("file");
    let c = config(&file.display().to_string());
    let out = btfrig(&["doctor", "--config", &c], &[("PATH", &path)]);
    let stdout = text(&out.stdout);
    assert!(!out.status.success());
    let port = line(&stdout, "serial port");
    assert!(
        port.starts_with("FAIL")
            && port.contains("is not a character device")
            && port.contains("; fix: set rig.port"),
        "{port}"
    );
    let camera = line(&stdout, "camera");
    assert!(
        camera.starts_with("FAIL")
            && camera.contains("answers but sees no camera")
            && camera.contains("; fix: connect the camera"),
        "{camera}"
    );
}
