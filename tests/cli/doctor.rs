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
