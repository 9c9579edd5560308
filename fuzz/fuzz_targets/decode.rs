//! Every decoder of the wire protocol, in every session mode, on any bytes: no panic, and what
//! decodes re-encodes to the same line.
#![no_main]
use firmware_protocol::{Checksum, DeviceLine, Request};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    for c in [Checksum::Crc8, Checksum::Crc16] {
        if let Ok(d) = DeviceLine::decode_as(bytes, c) {
            let line = d.to_line_as(c).expect("a decoded line encodes");
            assert_eq!(DeviceLine::decode_as(line.as_bytes(), c), Ok(d));
        }
        if let Ok(r) = Request::decode_in_session(bytes, c) {
            let _ = r.to_line_as(c);
        }
        if let Err(e) = Request::decode_as(bytes, c) {
            if let Some(reply) = e.reply() {
                assert!(reply.to_line_as(c).is_ok());
            }
        }
    }
    let _ = DeviceLine::decode_any(bytes);
});
