//! Fixed-point angles (`Millideg`) and the wire's canonical number forms, without floats.
//!
//! Integers are plain decimal with no sign and no leading zeros (`0`, `7`, `65535`). Decimal
//! quantities (angles, speeds, accelerations) are written in degrees with exactly three decimals
//! (`-85.000`, `0.500`, `30.000`); `-0.000` and leading zeros are refused so that every accepted
//! number has one spelling and lines re-encode byte for byte.

use core::fmt;

/// An angle in thousandths of a degree: the wire's only angle unit.
///
/// Wire form: degrees with exactly three decimals, e.g. `Millideg(-85_000)` is `-85.000`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Millideg(pub i32);

impl Millideg {
    /// Zero degrees.
    pub const ZERO: Self = Millideg(0);

    /// Whole degrees; `None` if `deg * 1000` overflows `i32`.
    pub const fn from_degrees(deg: i32) -> Option<Self> {
        match deg.checked_mul(1000) {
            Some(v) => Some(Millideg(v)),
            None => None,
        }
    }

    /// Nearest millidegree to `deg` (halves away from zero); `None` if not finite or out of range.
    pub fn from_degrees_f64(deg: f64) -> Option<Self> {
        if !deg.is_finite() {
            return None;
        }
        let v = deg * 1000.0;
        let r = if v >= 0.0 { v + 0.5 } else { v - 0.5 };
        if r >= 2_147_483_648.0 || r <= -2_147_483_649.0 {
            return None;
        }
        // In range by the check above; `as` truncates toward zero, completing the rounding.
        Some(Millideg(r as i32))
    }

    /// The angle in degrees (for display and geometry, never for the wire).
    pub fn to_degrees_f64(self) -> f64 {
        f64::from(self.0) / 1000.0
    }

    /// Parses the canonical wire form (`-85.000`).
    pub fn parse(text: &[u8]) -> Option<Self> {
        parse_dec3(text)
            .and_then(|v| i32::try_from(v).ok())
            .map(Millideg)
    }
}

impl fmt::Display for Millideg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(dec3(i64::from(self.0)).as_str())
    }
}

/// A number rendered into a small stack buffer (right-aligned).
pub(crate) struct NumBuf {
    buf: [u8; 32],
    start: usize,
}

impl NumBuf {
    fn new() -> Self {
        NumBuf {
            buf: [0; 32],
            start: 32,
        }
    }
    fn push_front(&mut self, b: u8) {
        self.start -= 1;
        self.buf[self.start] = b;
    }
    pub(crate) fn as_bytes(&self) -> &[u8] {
        &self.buf[self.start..]
    }
    pub(crate) fn as_str(&self) -> &str {
        // Only ASCII digits, '-' and '.' are ever written.
        core::str::from_utf8(self.as_bytes()).unwrap_or("")
    }
    fn push_digits(&mut self, mut v: u64) {
        loop {
            self.push_front(b'0' + (v % 10) as u8);
            v /= 10;
            if v == 0 {
                break;
            }
        }
    }
}

/// Canonical unsigned decimal.
pub(crate) fn uint(v: u64) -> NumBuf {
    let mut b = NumBuf::new();
    b.push_digits(v);
    b
}

/// Canonical three-decimal form of `v` thousandths.
pub(crate) fn dec3(v: i64) -> NumBuf {
    let mut b = NumBuf::new();
    let m = v.unsigned_abs();
    let mut frac = m % 1000;
    for _ in 0..3 {
        b.push_front(b'0' + (frac % 10) as u8);
        frac /= 10;
    }
    b.push_front(b'.');
    b.push_digits(m / 1000);
    if v < 0 {
        b.push_front(b'-');
    }
    b
}

/// Parses a canonical unsigned decimal (no sign, no leading zeros, at most 19 digits).
pub(crate) fn parse_uint(s: &[u8]) -> Option<u64> {
    if s.is_empty() || s.len() > 19 || (s.len() > 1 && s[0] == b'0') {
        return None;
    }
    let mut v: u64 = 0;
    for &d in s {
        if !d.is_ascii_digit() {
            return None;
        }
        v = v * 10 + u64::from(d - b'0');
    }
    Some(v)
}

/// Parses a canonical three-decimal number into thousandths.
pub(crate) fn parse_dec3(s: &[u8]) -> Option<i64> {
    let (neg, rest) = match s.split_first() {
        Some((b'-', rest)) => (true, rest),
        _ => (false, s),
    };
    let dot = rest.iter().position(|&b| b == b'.')?;
    let (int, frac) = (&rest[..dot], &rest[dot + 1..]);
    if int.len() > 15 || frac.len() != 3 || !frac.iter().all(u8::is_ascii_digit) {
        return None;
    }
    let whole = parse_uint(int)?;
    let f = parse_uint_digits(frac);
    let value = i64::try_from(whole * 1000 + f).ok()?;
    if neg {
        if value == 0 {
            return None;
        }
        Some(-value)
    } else {
        Some(value)
    }
}

/// Digits already checked; leading zeros allowed (the fraction part).
fn parse_uint_digits(s: &[u8]) -> u64 {
    s.iter().fold(0, |v, &d| v * 10 + u64::from(d - b'0'))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn dec3_forms() {
        assert_eq!(dec3(-85_000).as_str(), "-85.000");
        assert_eq!(dec3(0).as_str(), "0.000");
        assert_eq!(dec3(-500).as_str(), "-0.500");
        assert_eq!(dec3(7).as_str(), "0.007");
        assert_eq!(dec3(i64::from(i32::MIN)).as_str(), "-2147483.648");
        assert_eq!(dec3(i64::from(i32::MAX)).as_str(), "2147483.647");
        assert_eq!(uint(0).as_str(), "0");
        assert_eq!(uint(u64::MAX).as_str(), "18446744073709551615");
    }

    #[test]
    fn parse_refuses_non_canonical() {
        assert_eq!(Millideg::parse(b"-85.000"), Some(Millideg(-85_000)));
        assert_eq!(Millideg::parse(b"-0.500"), Some(Millideg(-500)));
        for bad in [
            &b"-0.000"[..],
            b"085.000",
            b"85",
            b"85.0",
            b"85.0000",
            b"+85.000",
            b"85.00a",
            b".500",
            b"-",
            b"",
            b"2147483.648",
            b"-2147483.649",
            b"1 .000",
        ] {
            assert_eq!(
                Millideg::parse(bad),
                None,
                "{:?}",
                core::str::from_utf8(bad)
            );
        }
        assert_eq!(parse_uint(b"007"), None);
        assert_eq!(parse_uint(b"0"), Some(0));
        assert_eq!(parse_uint(b"-1"), None);
    }

    #[test]
    fn float_conversion_rounds_to_nearest() {
        assert_eq!(Millideg::from_degrees_f64(-85.0), Some(Millideg(-85_000)));
        assert_eq!(Millideg::from_degrees_f64(0.0004), Some(Millideg(0)));
        assert_eq!(Millideg::from_degrees_f64(0.0006), Some(Millideg(1)));
        assert_eq!(Millideg::from_degrees_f64(-0.0006), Some(Millideg(-1)));
        assert_eq!(Millideg::from_degrees_f64(f64::NAN), None);
        assert_eq!(Millideg::from_degrees_f64(1e12), None);
        assert_eq!(Millideg::from_degrees(-85), Some(Millideg(-85_000)));
        assert_eq!(Millideg::from_degrees(i32::MAX), None);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, rng_seed: proptest::test_runner::RngSeed::Fixed(11), ..ProptestConfig::default() })]
        #[test]
        fn millideg_round_trip(v in any::<i32>()) {
            let text = dec3(i64::from(v));
            prop_assert_eq!(Millideg::parse(text.as_bytes()), Some(Millideg(v)));
        }

        #[test]
        fn uint_round_trip(v in any::<u64>()) {
            prop_assert_eq!(parse_uint(uint(v).as_bytes()), if v < 10u64.pow(19) { Some(v) } else { None });
        }
    }
}
