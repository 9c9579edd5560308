//! What a `[rig]` config's `port` means, decided in one place: `"sim"` is the simulated firmware
//! in this process behind a real pseudo-terminal (the same bytes and serial code as a real rig),
//! anything else a serial device. Tests also get the simulator on an in-memory cable. The driver
//! knows none of this: it is handed a [`Connect`] and keeps the simulator alive as an
//! attachment, which [`Rig::sim`] finds again.
//!
//! [`Connect`]: crate::rig::transport::Connect

use std::sync::Arc;

use crate::config::RigConfig;
use crate::rig::driver::{Rig, RigError, RigOptions};
use crate::rig::sim::{SimError, SimHandle, SimOptions, Simulator};
use crate::rig::transport::Connector;

/// Opens the rig `config` names (`port = "sim"`: the simulated firmware of `[rig.sim]` on a
/// pseudo-terminal) and says HELLO.
pub async fn open(config: &RigConfig) -> Result<Rig, RigError> {
    let options = RigOptions::from_config(config);
    if config.is_simulated() {
        open_sim(SimOptions::from_config(&config.sim), options).await
    } else {
        Rig::open(Connector::new(&config.port, options.baud), options).await
    }
}

/// Starts the simulated firmware in-process on a real pty and connects to it through the
/// serial port, exactly like a real rig.
pub async fn open_sim(sim: SimOptions, options: RigOptions) -> Result<Rig, RigError> {
    let sim = tokio::task::spawn_blocking(move || Simulator::start(sim))
        .await
        .map_err(|e| RigError::Sim(e.to_string()))??;
    let connector = Connector::new(sim.path(), options.baud);
    Rig::open_with(Arc::new(connector), options, Some(Box::new(sim))).await
}

/// Starts the simulated firmware on an in-memory cable (a task on this runtime) and connects to
/// it: no pty, no thread, and on a paused tokio clock every timeout and motion is virtual.
pub async fn open_sim_in_memory(sim: SimOptions, options: RigOptions) -> Result<Rig, RigError> {
    let (sim, connector) = Simulator::start_in_memory(sim)?;
    Rig::open_with(Arc::new(connector), options, Some(Box::new(sim))).await
}

impl Rig {
    /// The in-process simulator behind this rig (`--port sim`, tests), if any.
    pub fn sim(&self) -> Option<SimHandle> {
        self.attached::<Simulator>().map(Simulator::handle)
    }
}

impl From<SimError> for RigError {
    fn from(e: SimError) -> Self {
        RigError::Sim(e.to_string())
    }
}
