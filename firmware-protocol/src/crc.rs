//! The line checksums and their hex form: CRC-8/SMBUS (poly 0x07, init 0x00, no reflection,
//! xorout 0x00) in protocol 1, CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
//! xorout 0x0000) from protocol 2 on.
//!
//! The checksum guards each line: it is computed over every byte before the single space that
//! precedes `*`, and written as two (CRC-8) or four (CRC-16) UPPERCASE hex digits.

/// Which checksum seals a line: ` *CC` (CRC-8, protocol 1) or ` *CCCC` (CRC-16, protocol 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Checksum {
    /// CRC-8/SMBUS, two hex digits: protocol 1, and every `HELLO` request.
    Crc8,
    /// CRC-16/CCITT-FALSE, four hex digits: protocol 2.
    Crc16,
}

impl Checksum {
    /// The checksum of a session in protocol `proto` (1: CRC-8; 2 and later: CRC-16).
    pub const fn for_proto(proto: u16) -> Checksum {
        if proto >= 2 {
            Checksum::Crc16
        } else {
            Checksum::Crc8
        }
    }

    /// The checksum a line's ending claims: ` *` and 2 or 4 hex digits (any case) at its end, a
    /// trailing CR ignored. `None` when it ends in neither form.
    pub fn of_line(line: &[u8]) -> Option<Checksum> {
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        let ends_in = |digits: usize| {
            let n = line.len();
            n >= digits + 2
                && &line[n - digits - 2..n - digits] == b" *"
                && line[n - digits..].iter().all(u8::is_ascii_hexdigit)
        };
        if ends_in(4) {
            Some(Checksum::Crc16)
        } else if ends_in(2) {
            Some(Checksum::Crc8)
        } else {
            None
        }
    }

    /// Hex digits on the wire: 2 or 4.
    pub const fn digits(self) -> usize {
        match self {
            Checksum::Crc8 => 2,
            Checksum::Crc16 => 4,
        }
    }

    /// The checksum of `bytes`, widened to u16.
    pub fn compute(self, bytes: &[u8]) -> u16 {
        match self {
            Checksum::Crc8 => u16::from(crc8(bytes)),
            Checksum::Crc16 => crc16(bytes),
        }
    }

    /// The UPPERCASE hex digits of `value` (the first [`Checksum::digits`] of the result).
    pub(crate) fn hex(self, value: u16) -> [u8; 4] {
        let [hi, lo] = value.to_be_bytes();
        match self {
            Checksum::Crc8 => {
                let [a, b] = hex_upper(lo);
                [a, b, 0, 0]
            }
            Checksum::Crc16 => {
                let [a, b] = hex_upper(hi);
                let [c, d] = hex_upper(lo);
                [a, b, c, d]
            }
        }
    }

    /// Parses exactly [`Checksum::digits`] UPPERCASE hex digits.
    pub(crate) fn parse_hex(self, digits: &[u8]) -> Option<u16> {
        match (self, digits) {
            (Checksum::Crc8, [_, _]) => parse_hex_upper(digits).map(u16::from),
            (Checksum::Crc16, [a, b, c, d]) => {
                let hi = parse_hex_upper(&[*a, *b])?;
                let lo = parse_hex_upper(&[*c, *d])?;
                Some(u16::from_be_bytes([hi, lo]))
            }
            _ => None,
        }
    }
}

/// Byte-at-a-time lookup table, built at compile time from the polynomial.
const TABLE: [u8; 256] = make_table();

/// The CRC-16 table (poly 0x1021, MSB first), built at compile time.
const TABLE16: [u16; 256] = make_table16();

const fn make_table16() -> [u16; 256] {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = (i as u16) << 8;
        let mut k = 0;
        while k < 8 {
            c = if c & 0x8000 != 0 {
                (c << 1) ^ 0x1021
            } else {
                c << 1
            };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
}

/// CRC-16/CCITT-FALSE of `bytes` (check value: `crc16(b"123456789") == 0x29B1`).
pub fn crc16(bytes: &[u8]) -> u16 {
    bytes.iter().fold(0xFFFF_u16, |crc, &b| {
        (crc << 8) ^ TABLE16[usize::from((crc >> 8) as u8 ^ b)]
    })
}

const fn make_table() -> [u8; 256] {
    let mut table = [0u8; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u8;
        let mut k = 0;
        while k < 8 {
            c = if c & 0x80 != 0 {
                (c << 1) ^ 0x07
            } else {
                c << 1
            };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
}

/// CRC-8/SMBUS of `bytes` (check value: `crc8(b"123456789") == 0xF4`).
pub fn crc8(bytes: &[u8]) -> u8 {
    bytes
        .iter()
        .fold(0u8, |crc, &b| TABLE[usize::from(crc ^ b)])
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

/// The two UPPERCASE hex digits of `value`.
pub(crate) fn hex_upper(value: u8) -> [u8; 2] {
    [HEX[usize::from(value >> 4)], HEX[usize::from(value & 0x0F)]]
}

/// Parses exactly two UPPERCASE hex digits; lowercase is refused (the wire is canonical).
pub(crate) fn parse_hex_upper(digits: &[u8]) -> Option<u8> {
    fn nibble(d: u8) -> Option<u8> {
        match d {
            b'0'..=b'9' => Some(d - b'0'),
            b'A'..=b'F' => Some(d - b'A' + 10),
            _ => None,
        }
    }
    match digits {
        [hi, lo] => Some((nibble(*hi)? << 4) | nibble(*lo)?),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Bit-by-bit reference, straight from the CRC definition (no table).
    fn crc8_bitwise(bytes: &[u8]) -> u8 {
        let mut crc = 0u8;
        for &b in bytes {
            crc ^= b;
            for _ in 0..8 {
                crc = if crc & 0x80 != 0 {
                    (crc << 1) ^ 0x07
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn check_value_matches_catalogue() {
        // CRC-8/SMBUS in the CRC catalogue: check=0xF4.
        assert_eq!(crc8(b"123456789"), 0xF4);
        assert_eq!(crc8(b""), 0x00);
        // A single 0x01 byte shifts the polynomial in once: 0x07.
        assert_eq!(crc8(&[0x01]), 0x07);
    }

    /// Bit-by-bit CRC-16/CCITT-FALSE, straight from the definition.
    fn crc16_bitwise(bytes: &[u8]) -> u16 {
        let mut crc = 0xFFFF_u16;
        for &b in bytes {
            crc ^= u16::from(b) << 8;
            for _ in 0..8 {
                crc = if crc & 0x8000 != 0 {
                    (crc << 1) ^ 0x1021
                } else {
                    crc << 1
                };
            }
        }
        crc
    }

    #[test]
    fn crc16_check_value_matches_catalogue() {
        // CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740) in the CRC catalogue: check=0x29B1.
        assert_eq!(crc16(b"123456789"), 0x29B1);
        assert_eq!(crc16(b""), 0xFFFF);
        assert_eq!(crc16(b"4 HOME"), crc16_bitwise(b"4 HOME"));
    }

    #[test]
    fn checksum_forms_are_told_apart_by_their_digits() {
        assert_eq!(Checksum::of_line(b"4 HOME *E1"), Some(Checksum::Crc8));
        assert_eq!(Checksum::of_line(b"4 HOME *E1\r"), Some(Checksum::Crc8));
        assert_eq!(Checksum::of_line(b"4 HOME *1A2B"), Some(Checksum::Crc16));
        assert_eq!(Checksum::of_line(b"4 HOME *1A2"), None);
        assert_eq!(Checksum::of_line(b"4 HOME*E1"), None);
        assert_eq!(Checksum::of_line(b"*E1"), None);
        for c in [Checksum::Crc8, Checksum::Crc16] {
            for v in [0u16, 0x00FF, 0x1234, 0xFFFF] {
                let v = if c == Checksum::Crc8 { v & 0xFF } else { v };
                let hex = c.hex(v);
                assert_eq!(c.parse_hex(&hex[..c.digits()]), Some(v));
            }
        }
        assert_eq!(Checksum::Crc16.parse_hex(b"12ab"), None);
        assert_eq!(Checksum::Crc16.parse_hex(b"12A"), None);
        assert_eq!(Checksum::for_proto(1), Checksum::Crc8);
        assert_eq!(Checksum::for_proto(2), Checksum::Crc16);
    }

    #[test]
    fn hex_round_trip_and_case() {
        for v in 0..=255u8 {
            assert_eq!(parse_hex_upper(&hex_upper(v)), Some(v));
        }
        assert_eq!(hex_upper(0xF4), *b"F4");
        assert_eq!(parse_hex_upper(b"f4"), None);
        assert_eq!(parse_hex_upper(b"F"), None);
        assert_eq!(parse_hex_upper(b"F4 "), None);
        assert_eq!(parse_hex_upper(b"G0"), None);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]
        #[test]
        fn table_matches_bitwise(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            prop_assert_eq!(crc8(&bytes), crc8_bitwise(&bytes));
            prop_assert_eq!(crc16(&bytes), crc16_bitwise(&bytes));
        }
    }
}
