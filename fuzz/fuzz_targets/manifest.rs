//! The session manifest loader on any text: a manifest that saves and loads again, or an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|text: &str| {
    let path = Path::new("fuzz/session.json");
    if let Ok(m) = btfrig::session::Manifest::from_json(text, path) {
        let again = serde_json::to_string(&m).expect("serialises");
        assert!(btfrig::session::Manifest::from_json(&again, path).is_ok());
    }
});
