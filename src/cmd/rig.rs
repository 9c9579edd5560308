//! `btfrig rig ...` and `btfrig rig-sim`: drive a rig (or the simulated one) by hand.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Subcommand};

use btfrig::rig::driver::Rig;
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::{SimOptions, Simulator};

use crate::{load_config, runtime, write_stdout};

pub const RIG_SIM_HELP: &str = "\
Run the simulated rig firmware (protocols 1 and 2, see firmware-protocol/PROTOCOL.md) on a
pseudo-terminal. The first line on stdout is the device path to open (a symlink that survives a
simulated unplug); it runs until Ctrl-C.

Talk to it by hand, e.g.:
    picocom -b 115200 --nolock --echo --omap crlf PATH
(--nolock: the simulator holds the pty itself). Every line needs its checksum; get it with
    btfrig rig crc \"1 HELLO 1\"      ->  1 HELLO 1 *1E
then type `1 HELLO 1 *1E` and Enter, `2 HOME *17`, `3 STAT *..`, ... (protocol 1; for
protocol 2 say `1 HELLO 2 *17` and seal the rest with `btfrig rig crc --proto 2 LINE`).
Or point the driver at it:
    btfrig rig status --port PATH

Fault specs (--fault SPEC, repeatable) are listed after the options.";

#[derive(Debug, Args)]
pub struct RigCli {
    /// Serial device, or `sim` for the in-process simulated firmware (default: rig.port).
    #[arg(long, global = true, value_name = "PATH|sim")]
    port: Option<String>,
    /// Config file (TOML); the embedded default when omitted.
    #[arg(long, global = true, value_name = "FILE")]
    config: Option<PathBuf>,
    #[command(subcommand)]
    action: RigAction,
}

#[derive(Debug, Subcommand)]
pub enum RigAction {
    /// Handshake and print the rig's capabilities and STAT.
    Status,
    /// Home the rig (seek the home switch).
    Home,
    /// Move to an absolute angle (homing first if the rig is not homed).
    Move {
        /// Target angle in degrees.
        #[arg(long, allow_hyphen_values = true)]
        angle: f64,
    },
    /// Switch a lamp on (waits for warm-up) or off.
    Lamp {
        /// Lamp height index 0..5.
        #[arg(long)]
        height: u8,
        /// Switch it on.
        #[arg(long, conflicts_with = "off", required_unless_present = "off")]
        on: bool,
        /// Switch it off.
        #[arg(long)]
        off: bool,
    },
    /// Emergency stop.
    Stop,
    /// Measure the round-trip time of STAT commands.
    Bench {
        /// How many STATs.
        #[arg(long, default_value_t = 1000)]
        count: usize,
    },
    /// Print a protocol line with its checksum appended, ready to type into a terminal.
    Crc {
        /// The line without checksum, e.g. "1 HELLO 1".
        line: String,
        /// The protocol whose checksum to use: 1 (CRC-8, also every HELLO) or 2 (CRC-16).
        #[arg(long, default_value_t = 1)]
        proto: u16,
    },
}

pub fn parse_fault(s: &str) -> Result<Fault, String> {
    s.parse::<Fault>().map_err(|e| e.to_string())
}

pub fn rig_sim(
    config: Option<PathBuf>,
    speedup: Option<f64>,
    faults: Vec<Fault>,
    seed: u64,
    protocol: u16,
) -> anyhow::Result<()> {
    let config = load_config(config)?;
    let mut options = SimOptions::from_config(&config.rig.sim);
    if let Some(k) = speedup {
        options.speedup = k;
    }
    options.faults = faults;
    options.seed = seed;
    options.protocol = protocol;
    let sim = Simulator::start(options).context("starting the simulated rig")?;
    write_stdout(&format!("{}\n", sim.path().display()))?;
    tracing::info!(path = %sim.path().display(), caps = ?sim.handle().capabilities(), "simulated rig running; Ctrl-C to stop");
    runtime()?
        .block_on(tokio::signal::ctrl_c())
        .context("waiting for Ctrl-C")?;
    drop(sim);
    Ok(())
}

pub fn rig_command(cli: RigCli) -> anyhow::Result<()> {
    if let RigAction::Crc { line, proto } = &cli.action {
        anyhow::ensure!(
            (1..=firmware_protocol::PROTO_VERSION).contains(proto),
            "--proto must be 1 or 2"
        );
        let checksum = firmware_protocol::Checksum::for_proto(*proto);
        return write_stdout(&format!(
            "{}\n",
            firmware_protocol::seal_line_as(line, checksum)
        ));
    }
    let config = load_config(cli.config)?;
    let mut rig_config = config.rig.clone();
    if let Some(port) = cli.port {
        rig_config.port = port;
    }
    let port = rig_config.port.clone();
    runtime()?.block_on(async move {
        let rig = btfrig::rig::open(&rig_config)
            .await
            .with_context(|| format!("opening the rig on {port}"))?;
        let text = rig_action(&rig, cli.action).await?;
        let stats = rig.stats();
        tracing::debug!(?stats, "rig link statistics");
        write_stdout(&text)
    })
}

pub async fn rig_action(rig: &Rig, action: RigAction) -> anyhow::Result<String> {
    Ok(match action {
        RigAction::Status => {
            let caps = rig.capabilities().context("no capabilities after HELLO")?;
            let s = rig.status().await?;
            format!(
                "firmware  {}/{} (protocol {})\nlimits    {} .. {} deg, res {} mdeg\n\
                 motion    {} deg/s, {} deg/s^2, settle {} ms, warm-up {} ms\n\
                 angle     {} deg (homed={})\nmoving    {}\nlamp      {} (ready={})\n\
                 estop     {}\nfault     {}\ntriggers  {}\n",
                caps.firmware.as_str(),
                caps.version.as_str(),
                caps.proto,
                caps.min,
                caps.max,
                caps.res_mdeg,
                f64::from(caps.speed) / 1000.0,
                f64::from(caps.accel) / 1000.0,
                caps.settle_ms,
                caps.warmup_ms,
                s.angle,
                s.homed,
                s.moving,
                s.lamp.map_or("-".to_string(), |h| h.to_string()),
                s.ready,
                s.estop,
                s.fault.map_or("none", |f| f.name()),
                s.trig
            )
        }
        RigAction::Home => {
            rig.home().await?;
            "homed\n".to_string()
        }
        RigAction::Move { angle } => {
            if !rig.status().await?.homed {
                tracing::info!("rig is not homed; homing first");
                rig.home().await?;
            }
            let at = rig.move_to(angle).await?;
            format!("at {at} deg\n")
        }
        RigAction::Lamp { height, on, off } => {
            let on = on && !off;
            rig.lamp(height, on).await?;
            format!("lamp {height} {}\n", if on { "on (warm)" } else { "off" })
        }
        RigAction::Stop => {
            rig.stop().await?;
            "stopped (estop latched; RESET and HOME to continue)\n".to_string()
        }
        RigAction::Bench { count } => bench(rig, count).await?,
        RigAction::Crc { .. } => String::new(),
    })
}

/// Round-trip times of `count` STAT commands: median, p99, mean, min, max.
pub async fn bench(rig: &Rig, count: usize) -> anyhow::Result<String> {
    anyhow::ensure!(count > 0, "--count must be > 0");
    let mut rtt = Vec::with_capacity(count);
    let started = Instant::now();
    for _ in 0..count {
        let t = Instant::now();
        rig.status().await?;
        rtt.push(t.elapsed());
    }
    let wall = started.elapsed();
    rtt.sort();
    let pct = |p: f64| rtt[((rtt.len() - 1) as f64 * p).round() as usize];
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    let mean = rtt.iter().map(|d| us(*d)).sum::<f64>() / rtt.len() as f64;
    let stats = rig.stats();
    Ok(format!(
        "STAT round trip over {count} commands: median {:.0} us, p99 {:.0} us, mean {:.0} us, \
         min {:.0} us, max {:.0} us ({:.0} commands/s); resends {}, timeouts {}\n",
        us(pct(0.5)),
        us(pct(0.99)),
        mean,
        us(rtt[0]),
        us(rtt[rtt.len() - 1]),
        count as f64 / wall.as_secs_f64(),
        stats.resends,
        stats.timeouts
    ))
}
