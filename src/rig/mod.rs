//! The lighting rig: the capture plan (heights x angles, occluding positions skipped), the
//! transports (serial port, in-memory cable), the async driver that speaks the firmware
//! protocol, the simulated firmware, and [`open`], the one place that turns a `[rig]` config
//! into a connected [`driver::Rig`].

mod connect;
pub mod driver;
pub mod lock;
pub mod oplog;
pub mod plan;
pub mod pty;
pub mod sim;
pub mod transport;

pub use connect::{open, open_sim, open_sim_in_memory};
