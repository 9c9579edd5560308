//! Journal lines (either version) on any text: a typed entry or nothing, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    let _ = btfrig::session::journal::parse_line(text);
});
