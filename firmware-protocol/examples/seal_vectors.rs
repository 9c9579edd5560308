//! Authoring aid: replaces every `*??` placeholder at the end of a vector line with the real
//! checksum of the line's wire text, in place.
//!
//! `cargo run -p firmware-protocol --example seal_vectors -- firmware-protocol/vectors/*.txt`
//!
//! A line's wire text is what follows its tag (`> `, `< `, `! `, `~ `, `= `, `raw: `,
//! `reply: `). Lines with `\` escapes are left alone (their bytes differ from their text).

use std::process::ExitCode;

const TAGS: [&str; 7] = ["> ", "< ", "! ", "~ ", "= ", "raw: ", "reply: "];

fn seal(line: &str) -> String {
    let Some(body) = line.strip_suffix(" *??") else {
        return line.to_string();
    };
    let Some(tag) = TAGS.iter().find(|t| body.starts_with(**t)) else {
        return line.to_string();
    };
    let content = &body[tag.len()..];
    if content.contains('\\') {
        return line.to_string();
    }
    format!(
        "{body} *{:02X}",
        firmware_protocol::crc8(content.as_bytes())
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
