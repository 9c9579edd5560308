//! `btfrig rig ...` and `btfrig rig-sim`: drive a rig (or the simulated one) by hand.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Subcommand};

use btfrig::rig::driver::Rig;
use btfrig::rig::oplog::{self, OperatorEntry};
use btfrig::rig::sim::faults::Fault;
use btfrig::rig::sim::{SimOptions, Simulator};

use crate::{load_config, runtime, write_stdout};

pub const RIG_SIM_HELP: &str = "\
Run the simulated rig firmware (protocols 1 and 2, see firmware-protocol/PROTOCOL.md) on a
pseudo-terminal. The first line on stdout is the device path to open (a symlink that survives a
simulated unplug); it runs until Ctrl-C.

Talk to it by hand, e.g.:
    picocom -b 115200 --echo --omap crlf PATH
(while picocom holds the port, btfrig reports it in use by pid N (picocom): one owner per
port). Every line needs its checksum; get it with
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
    /// Send `stop` or `reset` to a running `btfrig serve` (the port's owner) instead.
    #[arg(long, global = true, value_name = "URL", conflicts_with = "port")]
    server: Option<String>,
    /// API token for `reset --server` (default: the BTFRIG_TOKEN environment variable); `stop`
    /// needs none.
    #[arg(long, global = true, value_name = "TOKEN")]
    token: Option<String>,
    /// State directory whose operator.jsonl journals `stop` and `reset` on a port (default:
    /// server.state_dir of the config, the scan service's).
    #[arg(long, global = true, value_name = "DIR")]
    state_dir: Option<PathBuf>,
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
    /// Emergency stop: motion halted, lamps off, latched on the rig until `reset`. Needs no
    /// token. When a `btfrig capture` holds the port, it is asked to send the STOP itself.
    Stop,
    /// Clear a latched emergency stop, motor fault or failed lamp: an operator's decision, after
    /// checking the rig (it must be homed again). Journalled.
    Reset,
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
    if let Some(url) = &cli.server {
        let token = cli
            .token
            .clone()
            .or_else(|| std::env::var(btfrig::server::auth::TOKEN_ENV).ok());
        return runtime()?.block_on(server_action(url, token.as_deref(), &cli.action));
    }
    let config = load_config(cli.config)?;
    let mut rig_config = config.rig.clone();
    if let Some(port) = cli.port {
        rig_config.port = port;
    }
    let port = rig_config.port.clone();
    let state_dir = cli
        .state_dir
        .unwrap_or_else(|| config.server.state_dir.clone());
    if matches!(cli.action, RigAction::Stop) {
        if let Some(text) = stop_through_holder(&port)? {
            journal(&state_dir, "stop", &port, &Ok(()));
            return write_stdout(&text);
        }
    }
    runtime()?.block_on(async move {
        let rig = btfrig::rig::open(&rig_config)
            .await
            .with_context(|| format!("opening the rig on {port}"))?;
        let action = match cli.action {
            RigAction::Stop => Some("stop"),
            RigAction::Reset => Some("reset"),
            _ => None,
        };
        let result = rig_action(&rig, cli.action).await;
        if let Some(action) = action {
            let outcome = result.as_ref().map(|_| ()).map_err(|e| format!("{e:#}"));
            journal(&state_dir, action, &port, &outcome);
        }
        let stats = rig.stats();
        tracing::debug!(?stats, "rig link statistics");
        write_stdout(&result?)
    })
}

/// Appends to the operator log; a failure to write it is a warning, never a reason to fail a
/// stop that happened.
fn journal(state_dir: &Path, action: &str, port: &str, result: &Result<(), String>) {
    let entry = OperatorEntry::now(action, oplog::cli_operator(), port, result);
    match oplog::append(state_dir, &entry) {
        Ok(()) => tracing::info!(log = %oplog::path(state_dir).display(), action, "journalled"),
        Err(e) => {
            tracing::warn!(error = %e, log = %oplog::path(state_dir).display(), "cannot write the operator log")
        }
    }
}

/// `stop` and `reset` sent to a running scan service.
async fn server_action(url: &str, token: Option<&str>, action: &RigAction) -> anyhow::Result<()> {
    use btfrig::server::client::{self, Request, Server};
    let path = match action {
        RigAction::Stop => "/api/rig/stop",
        RigAction::Reset => "/api/rig/reset",
        _ => anyhow::bail!(
            "--server takes only `rig stop` and `rig reset`; the other actions need --port"
        ),
    };
    let server = Server::parse(url)?;
    let response = client::send(
        &server,
        &Request {
            method: "POST",
            path,
            token: if matches!(action, RigAction::Reset) {
                token
            } else {
                None
            },
            json: None,
            headers: &[],
        },
    )
    .await
    .with_context(|| format!("POST {url}{path}"))?;
    let body = response.json().unwrap_or(serde_json::Value::Null);
    if !(200..300).contains(&response.status) {
        let msg = body["error"]
            .as_str()
            .map_or_else(|| response.text(), str::to_string);
        anyhow::bail!("POST {path}: {} {msg}", response.status);
    }
    match action {
        RigAction::Stop => {
            let scan = body["stopped_scan"]
                .as_str()
                .map_or_else(String::new, |s| format!(", scan {s} stopped"));
            if let Some(e) = body["rig_stop_error"].as_str() {
                write_stdout(&format!("emergency stop latched by the service{scan}\n"))?;
                anyhow::bail!(
                    "the rig did not confirm the STOP: {e}; use the rig's own stop button"
                );
            }
            write_stdout(&format!(
                "stopped (estop latched{scan}; clear it with `btfrig rig reset --server {url}`)\n"
            ))
        }
        _ => write_stdout(
            "rig reset: emergency stop cleared (the rig homes again before the next capture)\n",
        ),
    }
}

/// When another process holds `port`: a `btfrig capture` gets SIGUSR1 (it sends STOP through its
/// own link and ends its capture); anyone else is an error that says what to do instead.
/// `None`: nobody else holds it.
fn stop_through_holder(port: &str) -> anyhow::Result<Option<String>> {
    if port == "sim" {
        return Ok(None);
    }
    let Some(holder) = btfrig::rig::lock::holder(Path::new(port)) else {
        return Ok(None);
    };
    if holder.pid == std::process::id() {
        return Ok(None);
    }
    let args: Vec<String> = std::fs::read(format!("/proc/{}/cmdline", holder.pid))
        .map(|b| {
            b.split(|&c| c == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect()
        })
        .unwrap_or_default();
    let btfrig = std::fs::read_link(format!("/proc/{}/exe", holder.pid))
        .ok()
        .and_then(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().starts_with("btfrig"))
        })
        .unwrap_or(false);
    let sub = args.get(1).map(String::as_str);
    match (btfrig, sub) {
        (true, Some("capture" | "demo")) => {
            // SAFETY: kill(2) with a pid and a signal number; no memory is involved.
            let rc = unsafe { libc::kill(holder.pid as libc::pid_t, libc::SIGUSR1) };
            anyhow::ensure!(
                rc == 0,
                "port {port} is held by btfrig capture ({holder}) but it cannot be signalled: {}; \
                 use the rig's own stop button",
                std::io::Error::last_os_error()
            );
            Ok(Some(format!(
                "port {port} is held by `btfrig {}` ({holder}): sent it the emergency stop \
                 (SIGUSR1); it sends STOP through its link and ends its capture. Clear the stop \
                 with `btfrig rig reset --port {port}` once it has exited.\n",
                sub.unwrap_or("capture")
            )))
        }
        (true, Some("serve")) => anyhow::bail!(
            "port {port} is held by the scan service ({holder}): use `btfrig rig stop --server URL` \
             or the dashboard's EMERGENCY STOP"
        ),
        _ => anyhow::bail!(
            "port {port} in use by {holder}: btfrig cannot send STOP through it; use the rig's own \
             stop button (or stop that program)"
        ),
    }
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
            "stopped (estop latched; once the rig is checked: `btfrig rig reset`, then it homes \
             again)\n"
                .to_string()
        }
        RigAction::Reset => {
            let before = rig.status().await?;
            rig.reset().await?;
            let after = rig.status().await?;
            format!(
                "rig reset (was estop={} fault={}; now estop={} fault={}, un-homed: a capture or \
                 `btfrig rig home` homes it)\n",
                u8::from(before.estop),
                before.fault.map_or("none", |f| f.name()),
                u8::from(after.estop),
                after.fault.map_or("none", |f| f.name()),
            )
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
