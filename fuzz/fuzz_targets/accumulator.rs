//! The line accumulator on any byte stream, cut in two anywhere: the same frames either way.
#![no_main]
use firmware_protocol::{Frame, LineAccumulator, MAX_DEVICE_LINE};
use libfuzzer_sys::fuzz_target;

fn frames(chunks: &[&[u8]]) -> Vec<Option<Vec<u8>>> {
    let mut acc = LineAccumulator::<MAX_DEVICE_LINE>::new();
    let mut out = Vec::new();
    for chunk in chunks {
        let mut input = *chunk;
        loop {
            match acc.next_frame(&mut input) {
                Frame::Incomplete => break,
                Frame::Line(l) => out.push(Some(l.to_vec())),
                Frame::Overlong => out.push(None),
            }
        }
    }
    out
}

fuzz_target!(|data: (u16, &[u8])| {
    let (cut, bytes) = data;
    let cut = usize::from(cut) % (bytes.len() + 1);
    assert_eq!(frames(&[bytes]), frames(&[&bytes[..cut], &bytes[cut..]]));
});
