//! The btfrig rig wire protocol (version 1): typed messages and a line codec shared by the
//! daemon's rig driver, the simulated firmware and (via PROTOCOL.md) real firmware.
//!
//! `#![no_std]`, no dependencies, no floats in the codec, no panics on any input. Feature
//! `alloc` adds `to_line()`/[`seal_line`]; `std` adds `std::error::Error` impls and the
//! [`vectors`] parser for the golden files in `vectors/`.
//!
//! Every line is printable ASCII ending in ` *CC` (CRC-8/SMBUS of the bytes before the space,
//! two uppercase hex digits) and LF. Host lines ≤ [`MAX_REQUEST_LINE`], device lines ≤
//! [`MAX_DEVICE_LINE`] bytes (checksum included, CR/LF excluded).
//!
//! | host sends                | device replies (`<seq>` echoed)                             | later event(s)                   |
//! |---------------------------|-------------------------------------------------------------|----------------------------------|
//! | `<seq> HELLO <proto>`     | `OK HELLO fw=<name>/<ver> proto= heights= lamps= res= min= max= speed= accel= settle= warmup=` | |
//! | `<seq> HOME`              | `OK HOME` (accepted)                                        | `!<ev> DONE HOME angle=<deg>`    |
//! | `<seq> MOVE <deg>`        | `OK MOVE` (accepted)                                        | `!<ev> DONE MOVE angle=<deg>`    |
//! | `<seq> LAMP <h> ON\|OFF`  | `OK LAMP`                                                   | `!<ev> LAMP_READY h=<h>` (ON)    |
//! | `<seq> TRIG <ms>`         | `OK TRIG n=<count>` (after the pulse)                       |                                  |
//! | `<seq> STAT`              | `OK STAT angle= homed= moving= lamp= ready= estop= fault= trig=` |                             |
//! | `<seq> STOP`              | `OK STOP` (always accepted)                                 |                                  |
//! | `<seq> RESET`             | `OK RESET`                                                  |                                  |
//! | any                       | `ERR <code> <NAME> [detail]`                                |                                  |
//! | unverifiable line         | `0 ERR 1 CHECKSUM`                                          |                                  |
//!
//! Unsolicited events: `!<ev> LIMIT side=min|max angle=<deg>`, `!<ev> FAULT code=<n> name=<NAME>`,
//! `!<ev> LAMP_FAIL h=<h>`.
//!
//! Errors: 1 CHECKSUM, 2 SYNTAX, 3 UNKNOWN, 4 ARGUMENT, 5 NOT_HOMED, 6 BUSY, 7 ESTOP, 8 VERSION,
//! 9 LAMP_BUSY, 10 LAMP_FAILED, 11 NO_HELLO, 12 SEQ_REUSED, 13 FAULT, 14 LIMIT ([`ErrorCode`]).
//!
//! Modules: `crc` (checksum), `number` ([`Millideg`], canonical numbers), `text` ([`Token`]),
//! `message` (the types), `encode`, `decode`, `error`, `accumulator` ([`LineAccumulator`]),
//! `replay` ([`ReplayCache`], device side), `timing` (motion timeouts, host side), [`vectors`].

#![no_std]
#![forbid(unsafe_code)]
#![warn(missing_docs)]

#[cfg(any(feature = "alloc", test))]
extern crate alloc;
#[cfg(any(feature = "std", test))]
extern crate std;

mod accumulator;
mod crc;
mod decode;
mod encode;
mod error;
mod message;
mod number;
mod replay;
mod text;
mod timing;
#[cfg(any(feature = "std", test))]
pub mod vectors;

#[cfg(test)]
mod tests;

pub use accumulator::{Frame, LineAccumulator};
pub use crc::{crc16, crc8, Checksum};
pub use encode::{seal, seal_as};
#[cfg(any(feature = "alloc", test))]
pub use encode::{seal_line, seal_line_as};
pub use error::{DecodeError, EncodeError};
pub use message::*;
pub use number::Millideg;
pub use replay::{seq_after, Lookup, ReplayCache};
pub use text::{Token, TokenError};
