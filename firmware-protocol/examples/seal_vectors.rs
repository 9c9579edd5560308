//! Authoring aid: replaces every `*??` (CRC-8) or `*????` (CRC-16) placeholder at the end of a
//! vector line with the real checksum of the line's wire text, in place.
//!
//! `cargo run -p firmware-protocol --example seal_vectors -- firmware-protocol/vectors/*.txt`
//!
//! A line's wire text is what follows its tag (`> `, `< `, `! `, `~ `, `= `, `raw: `,
//! `reply: `). Lines with `\` escapes are left alone (their bytes differ from their text).

use std::process::ExitCode;

const TAGS: [&str; 7] = ["> ", "< ", "! ", "~ ", "= ", "raw: ", "reply: "];

fn seal(line: &str) -> String {
    let (body, checksum) = match (line.strip_suffix(" *????"), line.strip_suffix(" *??")) {
        (Some(body), _) => (body, firmware_protocol::Checksum::Crc16),
        (None, Some(body)) => (body, firmware_protocol::Checksum::Crc8),
        (None, None) => return line.to_string(),
    };
    let Some(tag) = TAGS.iter().find(|t| body.starts_with(**t)) else {
        return line.to_string();
    };
    let content = &body[tag.len()..];
    if content.contains('\\') {
        return line.to_string();
    }
    let mut buf = vec![0u8; content.len() + 8];
    let n = firmware_protocol::seal_as(content.as_bytes(), &mut buf, checksum)
        .expect("the buffer fits the checksum");
    format!(
        "{}{}",
        &body[..tag.len()],
        String::from_utf8_lossy(&buf[..n - 1])
    )
}

fn main() -> ExitCode {
    let mut status = ExitCode::SUCCESS;
    for path in std::env::args().skip(1) {
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("cannot read {path}: {e}");
                status = ExitCode::FAILURE;
                continue;
            }
        };
        let mut out: String = text.lines().map(seal).collect::<Vec<_>>().join("\n");
        out.push('\n');
        if let Err(e) = std::fs::write(&path, out) {
            eprintln!("cannot write {path}: {e}");
            status = ExitCode::FAILURE;
        }
    }
    status
}
