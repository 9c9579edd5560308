//! The config parser on any text: a config that validates, or an error naming its origin.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    match btfrig::config::Config::from_toml_str(text) {
        Ok(c) => assert!(c.validate().is_ok()),
        Err(e) => assert!(e.to_string().contains("<string>")),
    }
});
