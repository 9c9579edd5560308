//! CRC-8/SMBUS (poly 0x07, init 0x00, no reflection, xorout 0x00) and the checksum's hex form.
//!
//! The checksum guards each line: it is computed over every byte before the single space that
//! precedes `*`, and written as two UPPERCASE hex digits.

/// Byte-at-a-time lookup table, built at compile time from the polynomial.
const TABLE: [u8; 256] = make_table();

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
        }
    }
}
