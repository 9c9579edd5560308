//! `Token<N>`: a small fixed-capacity ASCII string (no heap) for firmware names and details.

use core::fmt;

/// A non-empty run of at most `N` printable ASCII bytes other than space and `*`: one wire token.
///
/// Used for the firmware name and version in `HELLO` replies and for the detail token of `ERR`
/// replies. Valid by construction: its bytes can always be written on a line unescaped.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Token<const N: usize> {
    /// Number of bytes used in `bytes` (1..=N).
    len: usize,
    /// Storage; bytes past `len` are zero so derived equality is equality of contents.
    bytes: [u8; N],
}

/// Why a string cannot be a [`Token`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenError {
    /// Tokens are never empty.
    Empty,
    /// Longer than the token's capacity.
    TooLong {
        /// The capacity that was exceeded.
        capacity: usize,
    },
    /// A byte outside `!`..=`~`, or `*`.
    BadByte {
        /// Index of the offending byte.
        at: usize,
    },
}

impl fmt::Display for TokenError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TokenError::Empty => f.write_str("token is empty"),
            TokenError::TooLong { capacity } => {
                write!(f, "token is longer than {capacity} bytes")
            }
            TokenError::BadByte { at } => write!(
                f,
                "token byte {at} is not printable ascii other than space and '*'"
            ),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for TokenError {}

/// Whether `b` may appear inside a token.
pub(crate) fn is_token_byte(b: u8) -> bool {
    (0x21..=0x7E).contains(&b) && b != b'*'
}

impl<const N: usize> Token<N> {
    /// Capacity in bytes.
    pub const CAPACITY: usize = N;

    /// Checks and copies `s`.
    #[allow(clippy::should_implement_trait)]
    pub fn from_str(s: &str) -> Result<Self, TokenError> {
        Self::from_bytes(s.as_bytes())
    }

    /// Checks and copies `bytes`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, TokenError> {
        if bytes.is_empty() {
            return Err(TokenError::Empty);
        }
        if bytes.len() > N {
            return Err(TokenError::TooLong { capacity: N });
        }
        if let Some(at) = bytes.iter().position(|&b| !is_token_byte(b)) {
            return Err(TokenError::BadByte { at });
        }
        let mut out = [0u8; N];
        out[..bytes.len()].copy_from_slice(bytes);
        Ok(Token {
            len: bytes.len(),
            bytes: out,
        })
    }

    /// The token's bytes.
    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// The token as text.
    pub fn as_str(&self) -> &str {
        // Only printable ASCII is ever stored, so this cannot fail.
        core::str::from_utf8(self.as_bytes()).unwrap_or("")
    }
}

impl<const N: usize> fmt::Debug for Token<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl<const N: usize> fmt::Display for Token<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl<const N: usize> core::str::FromStr for Token<N> {
    type Err = TokenError;
    fn from_str(s: &str) -> Result<Self, TokenError> {
        Token::from_bytes(s.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_and_refuses() {
        let t = Token::<8>::from_str("sim-0.1").unwrap();
        assert_eq!(t.as_str(), "sim-0.1");
        assert_eq!(Token::<8>::from_str(""), Err(TokenError::Empty));
        assert_eq!(
            Token::<4>::from_str("abcde"),
            Err(TokenError::TooLong { capacity: 4 })
        );
        assert_eq!(
            Token::<8>::from_str("a b"),
            Err(TokenError::BadByte { at: 1 })
        );
        assert_eq!(
            Token::<8>::from_str("a*"),
            Err(TokenError::BadByte { at: 1 })
        );
        assert_eq!(
            Token::<8>::from_str("é"),
            Err(TokenError::BadByte { at: 0 })
        );
        // Equality is by content, whatever was stored before.
        assert_eq!(
            Token::<8>::from_str("ab").unwrap(),
            Token::<8>::from_bytes(b"ab").unwrap()
        );
    }
}
