//! Line framing apart from transport: bytes in arbitrary chunks, whole lines out, no heap.
//!
//! ```
//! use firmware_protocol::{Frame, LineAccumulator, MAX_REQUEST_LINE};
//! let mut acc = LineAccumulator::<MAX_REQUEST_LINE>::new();
//! let mut lines = 0;
//! for chunk in [&b"1 HEL"[..], b"LO 1 *XX\r\n2 ST", b"AT *YY\n"] {
//!     let mut input = chunk;
//!     loop {
//!         match acc.next_frame(&mut input) {
//!             Frame::Incomplete => break, // this chunk is used up; wait for more bytes
//!             Frame::Line(_line) => lines += 1, // decode and answer it
//!             Frame::Overlong => {}           // answer `0 ERR 1 CHECKSUM`
//!         }
//!     }
//! }
//! assert_eq!(lines, 2);
//! ```

/// What the accumulator has after taking some bytes.
#[derive(Debug, PartialEq, Eq)]
pub enum Frame<'a> {
    /// No complete line yet: all input was taken; feed more bytes. A state, not an error.
    Incomplete,
    /// One line, without its LF and without a CR just before the LF. May be empty.
    Line(&'a [u8]),
    /// A line longer than the capacity ended; its bytes were discarded. Reported once, at its LF.
    Overlong,
}

/// Collects bytes into lines of at most `N` bytes (terminator excluded).
#[derive(Debug, Clone)]
pub struct LineAccumulator<const N: usize> {
    /// The line so far.
    buf: [u8; N],
    /// Bytes of `buf` in use.
    len: usize,
    /// A CR arrived and is held back until we know whether LF follows.
    pending_cr: bool,
    /// The current line overflowed; discard until LF.
    discarding: bool,
    /// The previous call returned a line; clear it before taking more input.
    emitted: bool,
}

impl<const N: usize> Default for LineAccumulator<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> LineAccumulator<N> {
    /// An empty accumulator.
    pub const fn new() -> Self {
        LineAccumulator {
            buf: [0; N],
            len: 0,
            pending_cr: false,
            discarding: false,
            emitted: false,
        }
    }

    /// Forgets any partial line (after a reconnect, say).
    pub fn clear(&mut self) {
        self.len = 0;
        self.pending_cr = false;
        self.discarding = false;
        self.emitted = false;
    }

    /// Whether a partial line is buffered.
    pub fn has_partial(&self) -> bool {
        self.len > 0 || self.pending_cr || self.discarding
    }

    fn push(&mut self, b: u8) {
        if self.discarding {
            return;
        }
        if self.len < N {
            self.buf[self.len] = b;
            self.len += 1;
        } else {
            self.discarding = true;
        }
    }

    /// Takes bytes from the front of `input` up to and including the next LF and returns the
    /// line, or takes them all and returns `Incomplete`. Call again with the same `input` until
    /// `Incomplete`.
    pub fn next_frame(&mut self, input: &mut &[u8]) -> Frame<'_> {
        if self.emitted {
            self.len = 0;
            self.emitted = false;
        }
        while let Some((&b, rest)) = input.split_first() {
            *input = rest;
            if b == b'\n' {
                // A CR right before LF is dropped.
                self.pending_cr = false;
                if self.discarding {
                    self.discarding = false;
                    self.len = 0;
                    return Frame::Overlong;
                }
                self.emitted = true;
                return Frame::Line(&self.buf[..self.len]);
            }
            if self.pending_cr {
                self.pending_cr = false;
                self.push(b'\r');
            }
            if b == b'\r' {
                self.pending_cr = true;
            } else {
                self.push(b);
            }
        }
        Frame::Incomplete
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::vec::Vec;
    use proptest::prelude::*;

    #[derive(Debug, PartialEq, Eq, Clone)]
    enum Got {
        Line(Vec<u8>),
        Overlong,
    }

    fn run<const N: usize>(acc: &mut LineAccumulator<N>, chunks: &[&[u8]]) -> Vec<Got> {
        let mut out = Vec::new();
        for chunk in chunks {
            let mut input = *chunk;
            loop {
                match acc.next_frame(&mut input) {
                    Frame::Incomplete => break,
                    Frame::Line(l) => out.push(Got::Line(l.to_vec())),
                    Frame::Overlong => out.push(Got::Overlong),
                }
            }
            assert!(input.is_empty());
        }
        out
    }

    #[test]
    fn lines_cr_and_empty() {
        let mut acc = LineAccumulator::<8>::new();
        let got = run(&mut acc, &[b"ab\r\n\ncd\re\n", b"x"]);
        assert_eq!(
            got,
            [
                Got::Line(b"ab".to_vec()),
                Got::Line(Vec::new()),
                Got::Line(b"cd\re".to_vec()),
            ]
        );
        assert!(acc.has_partial());
        assert_eq!(run(&mut acc, &[b"\n"]), [Got::Line(b"x".to_vec())]);
        assert!(!acc.has_partial());
    }

    #[test]
    fn exactly_capacity_fits_even_with_crlf() {
        let mut acc = LineAccumulator::<4>::new();
        assert_eq!(
            run(&mut acc, &[b"abcd\r\nabcde\nab\n"]),
            [
                Got::Line(b"abcd".to_vec()),
                Got::Overlong,
                Got::Line(b"ab".to_vec())
            ]
        );
        // A CR that is not before LF counts as a byte.
        assert_eq!(run(&mut acc, &[b"abcd\rx\n"]), [Got::Overlong]);
    }

    #[test]
    fn overlong_reported_once_across_chunks() {
        let mut acc = LineAccumulator::<4>::new();
        let got = run(&mut acc, &[b"0123", b"4567", b"89", b"\nok\n"]);
        assert_eq!(got, [Got::Overlong, Got::Line(b"ok".to_vec())]);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]
        /// Any byte stream, split anywhere, frames the same as when fed whole.
        #[test]
        fn split_anywhere_same_frames(
            bytes in proptest::collection::vec(prop_oneof![Just(b'\n'), Just(b'\r'), any::<u8>()], 0..60),
            cut1 in 0usize..60, cut2 in 0usize..60,
        ) {
            let whole = run(&mut LineAccumulator::<8>::new(), &[&bytes]);
            let (a, b) = (cut1.min(bytes.len()), cut2.min(bytes.len()));
            let (a, b) = (a.min(b), a.max(b));
            let split = run(&mut LineAccumulator::<8>::new(), &[&bytes[..a], &bytes[a..b], &bytes[b..]]);
            prop_assert_eq!(whole, split);
        }
    }
}
