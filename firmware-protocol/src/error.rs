//! Typed codec errors, and the reply a device owes for each request decode error.

use core::fmt;

use crate::message::{ErrorCode, ErrorReply, Reply};

/// Why a line did not decode. Variants after `BadChecksum` carry the seq (the checksum held).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// The line is empty (after dropping a trailing CR). A device ignores it silently.
    Empty,
    /// Longer than the direction's maximum (checksum included).
    TooLong {
        /// Length of the line.
        len: usize,
    },
    /// A byte outside printable ASCII (0x20..=0x7E).
    NotAscii {
        /// Index of the first such byte.
        at: usize,
    },
    /// The line does not end in ` *CC` and has no `*` at all.
    MissingChecksum,
    /// There is a `*` but not ` *` followed by exactly two UPPERCASE hex digits at the end.
    MalformedChecksum,
    /// The checksum does not match the content.
    BadChecksum {
        /// The checksum computed over the content (CRC-8 or CRC-16).
        expected: u16,
        /// The value written on the line.
        found: u16,
    },
    /// The checksum held, but the seq is missing, not canonical decimal, or out of range.
    BadSeq,
    /// Wrong spacing or token count.
    Syntax {
        /// Seq of the line.
        seq: u16,
    },
    /// A verb, reply verb, event name or error name this protocol version does not know.
    UnknownVerb {
        /// Seq of the line.
        seq: u16,
    },
    /// A value that does not parse or is out of range.
    BadArgument {
        /// Seq of the line.
        seq: u16,
        /// The argument or key.
        field: &'static str,
    },
    /// A required `key=value` is missing or given twice (device lines).
    MissingField {
        /// Seq of the line.
        seq: u16,
        /// The key.
        field: &'static str,
    },
}

impl DecodeError {
    /// The line's seq, when the checksum held and the seq parsed.
    pub fn seq(&self) -> Option<u16> {
        match *self {
            DecodeError::Syntax { seq }
            | DecodeError::UnknownVerb { seq }
            | DecodeError::BadArgument { seq, .. }
            | DecodeError::MissingField { seq, .. } => Some(seq),
            _ => None,
        }
    }

    /// The error code a device answers with; `None` for an empty line (no answer).
    pub fn error_code(&self) -> Option<ErrorCode> {
        Some(match self {
            DecodeError::Empty => return None,
            DecodeError::TooLong { .. }
            | DecodeError::NotAscii { .. }
            | DecodeError::MissingChecksum
            | DecodeError::MalformedChecksum
            | DecodeError::BadChecksum { .. } => ErrorCode::Checksum,
            DecodeError::BadSeq | DecodeError::Syntax { .. } => ErrorCode::Syntax,
            DecodeError::UnknownVerb { .. } => ErrorCode::Unknown,
            DecodeError::BadArgument { .. } | DecodeError::MissingField { .. } => {
                ErrorCode::Argument
            }
        })
    }

    /// The complete reply a device sends for a request that failed to decode (`None`: stay
    /// silent). Unverifiable lines get seq 0; a verified line with a bad seq gets
    /// `0 ERR 2 SYNTAX seq`; the rest echo the seq, `ARGUMENT` naming the field.
    pub fn reply(&self) -> Option<Reply> {
        let code = self.error_code()?;
        let err = match self {
            DecodeError::BadSeq => ErrorReply::with_detail(code, "seq"),
            DecodeError::BadArgument { field, .. } | DecodeError::MissingField { field, .. } => {
                ErrorReply::with_detail(code, field)
            }
            _ => ErrorReply::new(code),
        };
        Some(Reply {
            seq: self.seq().unwrap_or(0),
            result: Err(err),
        })
    }

    /// A stable snake_case name of the variant (used by the vector files).
    pub fn kind_name(&self) -> &'static str {
        match self {
            DecodeError::Empty => "empty",
            DecodeError::TooLong { .. } => "too_long",
            DecodeError::NotAscii { .. } => "not_ascii",
            DecodeError::MissingChecksum => "missing_checksum",
            DecodeError::MalformedChecksum => "malformed_checksum",
            DecodeError::BadChecksum { .. } => "bad_checksum",
            DecodeError::BadSeq => "bad_seq",
            DecodeError::Syntax { .. } => "syntax",
            DecodeError::UnknownVerb { .. } => "unknown_verb",
            DecodeError::BadArgument { .. } => "bad_argument",
            DecodeError::MissingField { .. } => "missing_field",
        }
    }

    /// The field named by `BadArgument` / `MissingField`.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            DecodeError::BadArgument { field, .. } | DecodeError::MissingField { field, .. } => {
                Some(field)
            }
            _ => None,
        }
    }
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Empty => f.write_str("empty line"),
            DecodeError::TooLong { len } => write!(f, "line of {len} bytes is too long"),
            DecodeError::NotAscii { at } => {
                write!(f, "byte {at} of the line is not printable ascii")
            }
            DecodeError::MissingChecksum => f.write_str("line has no ' *CC' checksum"),
            DecodeError::MalformedChecksum => {
                f.write_str("line checksum is not ' *' and two uppercase hex digits at the end")
            }
            DecodeError::BadChecksum { expected, found } => write!(
                f,
                "line checksum is {found:02X} but its content gives {expected:02X}"
            ),
            DecodeError::BadSeq => f.write_str("line seq is missing or out of range"),
            DecodeError::Syntax { seq } => write!(f, "line {seq}: bad spacing or token count"),
            DecodeError::UnknownVerb { seq } => write!(f, "line {seq}: unknown verb or name"),
            DecodeError::BadArgument { seq, field } => {
                write!(f, "line {seq}: bad value for {field}")
            }
            DecodeError::MissingField { seq, field } => {
                write!(f, "line {seq}: field {field} missing or repeated")
            }
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for DecodeError {}

/// Why a message could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    /// The caller's buffer is too small (`MAX_DEVICE_LINE + 1` always suffices).
    BufferTooSmall,
    /// The encoded line would exceed the direction's maximum length.
    TooLong {
        /// Length the line would have had (checksum included, LF excluded).
        len: usize,
    },
    /// A field holds a value the wire cannot carry (seq 0, lamp 6, TRIG 0, `/` in a name…).
    InvalidField {
        /// The field.
        field: &'static str,
    },
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EncodeError::BufferTooSmall => f.write_str("buffer too small for the line"),
            EncodeError::TooLong { len } => write!(f, "encoded line of {len} bytes is too long"),
            EncodeError::InvalidField { field } => write!(f, "field {field} cannot be encoded"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for EncodeError {}
