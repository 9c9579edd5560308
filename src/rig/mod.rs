//! The lighting rig: the capture plan (heights x angles, occluding positions skipped), the serial
//! transport, the async driver that speaks the firmware protocol, and the simulated firmware on
//! a pseudo-terminal.

pub mod driver;
pub mod lock;
pub mod oplog;
pub mod plan;
pub mod pty;
pub mod sim;
pub mod transport;
