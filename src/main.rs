//! The `btfrig` command line: parses arguments, installs tracing and calls the library.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use tracing_subscriber::EnvFilter;

mod cmd;

use btfrig::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use btfrig::rig::driver::{Rig, RigOptions};
use btfrig::rig::plan::Plan;
use btfrig::rig::sim::faults::{Fault, FAULT_HELP};
use btfrig::rig::sim::{SimOptions, Simulator};
use btfrig::rig::transport::Connector;
use btfrig::synth::{Scene, Size};

/// Lighting-rig control and BTF acquisition-and-fit.
#[derive(Debug, Parser)]
#[command(name = "btfrig", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the capture plan: every (height, angle) position, and the skipped ones.
    Plan {
        /// Config file (TOML); the embedded default when omitted.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Print the plan as JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Capture the plan on the rig with the configured camera into a session directory.
    #[command(long_about = CAPTURE_HELP)]
    Capture(CaptureArgs),
    /// The main job on the embedded default: capture a synthetic scene through the simulated
    /// rig on a pseudo-terminal, then fit it.
    Demo(DemoArgs),
    /// Check a recorded session offline (manifest, checksums, journal) and re-fit it, or replay
    /// its command journal against a rig (--rig), reporting every difference.
    Replay(ReplayArgs),
    /// Write a synthetic session with full ground truth (frames for every plan position).
    Synth(SynthArgs),
    /// Fit the reflectance of a recorded session: report.json, weights.npy and images in --out.
    Fit(cmd::fit::FitArgs),
    /// The rig calibration in force and its history in a state directory (show, history,
    /// revert); `fit --estimate full --state-dir` appends to it, `capture --state-dir` uses it.
    Calibration(cmd::calibration::CalibrationArgs),
    /// Benchmark both reflectance solvers on a synthetic scene (or a given session).
    #[command(hide = true)]
    FitBench(FitBenchArgs),
    /// Talk to the rig's firmware (or the simulated one with --port sim).
    Rig(RigCli),
    /// Run the HTTP scan service (queue, capture, fit, results, dashboard at /).
    #[command(long_about = SERVE_HELP)]
    Serve {
        /// Config file (TOML); the embedded default when omitted.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Address and port (overrides server.listen); port 0 picks a free one.
        #[arg(long, value_name = "ADDR:PORT")]
        listen: Option<String>,
        /// State directory: queue database, sessions, results (overrides server.state_dir).
        #[arg(long, value_name = "DIR")]
        state_dir: Option<PathBuf>,
    },
    /// Talk to a running `btfrig serve`: submit, list, watch or cancel scans.
    Scan(ScanCli),
    /// Run the simulated rig firmware on a pseudo-terminal and print its device path.
    #[command(long_about = RIG_SIM_HELP, after_long_help = FAULT_HELP)]
    RigSim {
        /// Config file (TOML) for `[rig.sim]`; the embedded default when omitted.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
        /// Time compression (overrides rig.sim.speedup): K simulated seconds per real second.
        #[arg(long, value_name = "K")]
        speedup: Option<f64>,
        /// Inject a fault (repeatable); see the forms below.
        #[arg(long = "fault", value_name = "SPEC", value_parser = parse_fault)]
        faults: Vec<Fault>,
        /// Seed of the fault dice and of the arm's power-on angle.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
}

const SERVE_HELP: &str = "\
Run the HTTP scan service: a persistent queue of scans (SQLite in the state directory), one
capture at a time on the rig, each finished capture fitted beside the next one, results to
download, live progress as server-sent events, and a dashboard at /. The API is described at
/api/openapi.json.

The first line on stdout is `listening on http://ADDR:PORT`. Mutating requests need
`Authorization: Bearer TOKEN`: the token is BTFRIG_TOKEN, else server.token of the config, else
the one stored in STATE_DIR/token; when there is none, one is generated, stored there (mode
0600) and shown once on stderr. SIGTERM or Ctrl-C stops the capture with the rig safe and
leaves the scan queued to resume on the next start.";

const RIG_SIM_HELP: &str = "\
Run the simulated rig firmware (protocol 1, see firmware-protocol/PROTOCOL.md) on a
pseudo-terminal. The first line on stdout is the device path to open (a symlink that survives a
simulated unplug); it runs until Ctrl-C.

Talk to it by hand, e.g.:
    picocom -b 115200 --nolock --echo --omap crlf PATH
(--nolock: the simulator holds the pty itself). Every line needs its checksum; get it with
    btfrig rig crc \"1 HELLO 1\"      ->  1 HELLO 1 *1E
then type `1 HELLO 1 *1E` and Enter, `2 HOME *17`, `3 STAT *..`, ... Or point the driver at it:
    btfrig rig status --port PATH

Fault specs (--fault SPEC, repeatable) are listed after the options.";

const CAPTURE_HELP: &str = "\
Capture the plan on the rig with the configured camera into a session directory.

For each plan position: move, lamp on, settle, trigger the camera, take the frame, lamp off.
Each frame is written atomically and journalled (log.jsonl, fsynced) before the next position,
so an interrupted capture (Ctrl-C, SIGTERM, a crash, a power cut) continues with --resume DIR,
which verifies every frame's checksum and retakes what is missing or damaged.

Examples:
    btfrig capture --config config/default.toml --out sessions/pot1
    btfrig capture --resume sessions/pot1
    btfrig capture --config lab.toml --port /dev/ttyUSB0 --out sessions/pot2";

#[derive(Debug, Args)]
struct CaptureArgs {
    /// Config file (TOML); the embedded default when omitted (with --resume: the config saved
    /// in the session).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// New session directory (must not exist or be empty).
    #[arg(
        long,
        value_name = "DIR",
        required_unless_present = "resume",
        conflicts_with = "resume"
    )]
    out: Option<PathBuf>,
    /// Continue the interrupted session in DIR.
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Serial device or `sim` (overrides rig.port).
    #[arg(long, value_name = "PATH|sim")]
    port: Option<String>,
    /// Simulated rig's time compression (overrides rig.sim.speedup).
    #[arg(long, value_name = "K")]
    speedup: Option<f64>,
    /// Use the calibration in force of this state directory's history (`btfrig calibration`)
    /// instead of the config's `[calibration]` (new sessions only).
    #[arg(long, value_name = "DIR", conflicts_with = "resume")]
    state_dir: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct ReplayArgs {
    /// The recorded session directory.
    dir: PathBuf,
    /// Replay the journal's commands against this rig (`sim`: the simulated rig of the
    /// session's saved config) instead of re-fitting.
    #[arg(long, value_name = "sim|PORT", num_args = 0..=1, default_missing_value = "sim")]
    rig: Option<String>,
    /// Write the differences as JSON to stdout instead of text.
    #[arg(long)]
    json: bool,
    /// Re-fit the session into this directory (the options of `btfrig fit`).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct DemoArgs {
    /// Output directory: DIR/session (the recorded session) and DIR/fit (report and images).
    /// Default: ./btfrig-demo (or btfrig-demo-N if that is taken).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Scene size: paper (640x480, ~35,000 object pixels) or small (256x192).
    #[arg(long, value_enum, default_value = "paper")]
    size: SizeArg,
    /// Simulated rig's time compression.
    #[arg(long, value_name = "K", default_value_t = 50.0)]
    speedup: f64,
}

#[derive(Debug, Args)]
struct RigCli {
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
enum RigAction {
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
    },
}

#[derive(Debug, Args)]
struct ScanCli {
    /// The service's URL.
    #[arg(
        long,
        global = true,
        value_name = "URL",
        default_value = "http://127.0.0.1:8080"
    )]
    server: String,
    /// API token for submit and cancel (default: the BTFRIG_TOKEN environment variable).
    #[arg(long, global = true, value_name = "TOKEN")]
    token: Option<String>,
    #[command(subcommand)]
    action: ScanAction,
}

#[derive(Debug, Subcommand)]
enum ScanAction {
    /// Queue a scan; prints its id.
    Submit {
        /// A name for people.
        #[arg(long)]
        name: String,
        /// Plan overrides as JSON, e.g. '{"heights": [2, 3], "step_deg": 10}'.
        #[arg(long, value_name = "JSON")]
        plan: Option<String>,
        /// Fit options as JSON.
        #[arg(long, value_name = "JSON")]
        fit: Option<String>,
        /// Do not start before this RFC 3339 time (e.g. 2026-12-15T18:00:00Z).
        #[arg(long, value_name = "TIME")]
        not_before: Option<String>,
        /// Then follow it until it ends (as `watch`).
        #[arg(long)]
        watch: bool,
    },
    /// List every scan.
    List,
    /// Follow a scan's progress until it ends; exits non-zero unless it is done.
    Watch {
        /// Scan id.
        id: String,
    },
    /// Cancel a scan.
    Cancel {
        /// Scan id.
        id: String,
    },
}

fn parse_fault(s: &str) -> Result<Fault, String> {
    s.parse::<Fault>().map_err(|e| e.to_string())
}

/// Arguments of `btfrig synth`; omitted options take `[camera.synthetic]` of the config.
#[derive(Debug, clap::Args)]
struct SynthArgs {
    /// The scene.
    #[arg(long, value_enum)]
    scene: SceneArg,
    /// Session directory to create (must not exist or be empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Image size: the config's camera (paper, 640x480 by default) or 0.4 times it (small).
    #[arg(long, value_enum, default_value = "paper")]
    size: SizeArg,
    /// True calibration: the one in force (none) or a paper-like offset from it.
    #[arg(long, value_enum)]
    calibration_error: Option<LevelArg>,
    /// Range finder error of range.npy.
    #[arg(long, value_enum)]
    range_noise: Option<LevelArg>,
    /// Seed of textures, calibration offset, range noise and image noise.
    #[arg(long)]
    seed: Option<u64>,
    /// Punch NaN holes into range.npy.
    #[arg(long)]
    range_holes: bool,
    /// Add outliers to range.npy.
    #[arg(long)]
    range_spikes: bool,
    /// Render cast shadows (the model has none).
    #[arg(long)]
    cast_shadows: bool,
    /// Config file (TOML); the embedded default when omitted.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

/// Arguments of `btfrig fit-bench`.
#[derive(Debug, clap::Args)]
struct FitBenchArgs {
    /// The scene synthesised (lights and shape exact) when no --session is given.
    #[arg(long, value_enum, default_value = "vase")]
    scene: SceneArg,
    /// Image size of the synthesised scene.
    #[arg(long, value_enum, default_value = "paper")]
    size: SizeArg,
    /// Seed of the synthesised scene.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Benchmark this session instead of synthesising one.
    #[arg(long, value_name = "DIR")]
    session: Option<PathBuf>,
    /// Outer iterations at most, per solver.
    #[arg(long, default_value_t = 200)]
    max_iterations: usize,
    /// Runs of each solver (medians are reported).
    #[arg(long, default_value_t = 3)]
    repeat: usize,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum SceneArg {
    Sphere,
    Vase,
    Tile,
    TwoGlaze,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum SizeArg {
    Small,
    Paper,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LevelArg {
    None,
    Paper,
}

fn main() -> anyhow::Result<()> {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Plan { config, json } => plan(config, json),
        Command::Rig(rig) => rig_command(rig),
        Command::RigSim {
            config,
            speedup,
            faults,
            seed,
        } => rig_sim(config, speedup, faults, seed),
        Command::Synth(args) => synth(args),
        Command::Serve {
            config,
            listen,
            state_dir,
        } => serve(config, listen, state_dir),
        Command::Scan(cli) => scan(cli),
        Command::Capture(args) => capture(args),
        Command::Demo(args) => demo(args),
        Command::Replay(args) => replay(args),
        Command::Fit(args) => cmd::fit::fit(args),
        Command::Calibration(args) => write_stdout(&cmd::calibration::run(args)?),
        Command::FitBench(args) => fit_bench(args),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

fn rig_sim(
    config: Option<PathBuf>,
    speedup: Option<f64>,
    faults: Vec<Fault>,
    seed: u64,
) -> anyhow::Result<()> {
    let config = load_config(config)?;
    let mut options = SimOptions::from_config(&config.rig.sim);
    if let Some(k) = speedup {
        options.speedup = k;
    }
    options.faults = faults;
    options.seed = seed;
    let sim = Simulator::start(options).context("starting the simulated rig")?;
    write_stdout(&format!("{}\n", sim.path().display()))?;
    tracing::info!(path = %sim.path().display(), caps = ?sim.handle().capabilities(), "simulated rig running; Ctrl-C to stop");
    runtime()?
        .block_on(tokio::signal::ctrl_c())
        .context("waiting for Ctrl-C")?;
    drop(sim);
    Ok(())
}

fn rig_command(cli: RigCli) -> anyhow::Result<()> {
    if let RigAction::Crc { line } = &cli.action {
        return write_stdout(&format!("{}\n", firmware_protocol::seal_line(line)));
    }
    let config = load_config(cli.config)?;
    let port = cli.port.unwrap_or_else(|| config.rig.port.clone());
    let options = RigOptions::from_config(&config.rig);
    runtime()?.block_on(async move {
        let rig = if port == "sim" {
            Rig::open_sim(SimOptions::from_config(&config.rig.sim), options).await
        } else {
            Rig::open(Connector::new(&port, options.baud), options).await
        }
        .with_context(|| format!("opening the rig on {port}"))?;
        let text = rig_action(&rig, cli.action).await?;
        let stats = rig.stats();
        tracing::debug!(?stats, "rig link statistics");
        write_stdout(&text)
    })
}

async fn rig_action(rig: &Rig, action: RigAction) -> anyhow::Result<String> {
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
async fn bench(rig: &Rig, count: usize) -> anyhow::Result<String> {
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

/// The config at `path`, or the embedded default.
fn load_config(path: Option<PathBuf>) -> anyhow::Result<Config> {
    let config = match &path {
        Some(path) => Config::load(path)?,
        None => Config::embedded_default()?,
    };
    tracing::debug!(config = ?path, "config loaded");
    Ok(config)
}

fn plan(config: Option<PathBuf>, json: bool) -> anyhow::Result<()> {
    let config = load_config(config)?;
    let plan = Plan::from_config(&config)?;
    let text = if json {
        let mut text = serde_json::to_string_pretty(&plan).context("serialising the plan")?;
        text.push('\n');
        text
    } else {
        format!("{}{}\n", plan.table(), plan.summary())
    };
    write_stdout(&text)
}

/// Print to stdout; a closed pipe (`btfrig plan | head`) is not an error.
fn write_stdout(text: &str) -> anyhow::Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => other.context("writing to stdout"),
    }
}

fn fit_bench(args: FitBenchArgs) -> anyhow::Result<()> {
    let (dir, temporary) = match args.session {
        Some(dir) => (dir, false),
        None => {
            let dir = std::env::temp_dir().join(format!("btfrig-fit-bench-{}", std::process::id()));
            synth(SynthArgs {
                scene: args.scene,
                out: dir.clone(),
                size: args.size,
                calibration_error: Some(LevelArg::None),
                range_noise: Some(LevelArg::None),
                seed: Some(args.seed),
                range_holes: false,
                range_spikes: false,
                cast_shadows: false,
                config: None,
            })?;
            (dir, true)
        }
    };
    let result = btfrig::fit::bench::bench_session(&dir, args.max_iterations, args.repeat);
    if temporary {
        std::fs::remove_dir_all(&dir)
            .with_context(|| format!("removing the temporary session {}", dir.display()))?;
    }
    let report = result.context("benchmarking the fit")?;
    write_stdout(&format!("{}\n", serde_json::to_string_pretty(&report)?))
}

fn synth(args: SynthArgs) -> anyhow::Result<()> {
    let mut config = load_config(args.config)?;
    let spec = &mut config.camera.synthetic;
    spec.scene = match args.scene {
        SceneArg::Sphere => SceneKind::Sphere,
        SceneArg::Vase => SceneKind::Vase,
        SceneArg::Tile => SceneKind::Tile,
        SceneArg::TwoGlaze => SceneKind::TwoGlaze,
    };
    if let Some(level) = args.calibration_error {
        spec.calibration_error = match level {
            LevelArg::None => CalibrationError::None,
            LevelArg::Paper => CalibrationError::Paper,
        };
    }
    if let Some(level) = args.range_noise {
        spec.range_noise = match level {
            LevelArg::None => RangeNoiseKind::None,
            LevelArg::Paper => RangeNoiseKind::Paper,
        };
    }
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    spec.range_holes |= args.range_holes;
    spec.range_spikes |= args.range_spikes;
    spec.cast_shadows |= args.cast_shadows;
    match args.size {
        SizeArg::Small => Size::Small.apply(&mut config.camera),
        SizeArg::Paper => Size::Paper.apply(&mut config.camera),
    }
    let scene = Scene::from_config(&config);
    let summary = btfrig::synth::write_session(&scene, &config, &args.out)
        .with_context(|| format!("writing the synthetic session {}", args.out.display()))?;
    write_stdout(&format!("{summary}\n"))
}

fn serve(
    config: Option<PathBuf>,
    listen: Option<String>,
    state_dir: Option<PathBuf>,
) -> anyhow::Result<()> {
    use btfrig::server::auth::{resolve_token, TokenSource, TOKEN_ENV};
    let mut config = load_config(config)?;
    if let Some(listen) = listen {
        config.server.listen = listen;
    }
    if let Some(dir) = state_dir {
        config.server.state_dir = dir;
    }
    let addr: std::net::SocketAddr = config.server.listen.parse().with_context(|| {
        format!(
            "--listen / server.listen {:?}: expected ADDR:PORT",
            config.server.listen
        )
    })?;
    let state_dir = config.server.state_dir.clone();
    std::fs::create_dir_all(&state_dir)
        .with_context(|| format!("creating the state directory {}", state_dir.display()))?;
    let (token, source) = resolve_token(
        std::env::var(TOKEN_ENV).ok(),
        config.server.token.as_deref(),
        &state_dir,
    )?;
    match &source {
        TokenSource::Generated(path) => eprintln!(
            "generated an API token, stored in {} (shown only this once):\n  {token}",
            path.display()
        ),
        TokenSource::File(path) => {
            tracing::info!(file = %path.display(), "API token read from the state directory")
        }
        TokenSource::Env => tracing::info!("API token from {TOKEN_ENV}"),
        TokenSource::Config => tracing::info!("API token from server.token"),
    }
    let rt = runtime()?;
    let result = rt.block_on(async move {
        let listener = btfrig::server::bind(addr).with_context(|| format!("listening on {addr}"))?;
        let local = listener.local_addr().context("reading the bound address")?;
        if !local.ip().is_loopback() {
            tracing::warn!(%local, "listening beyond loopback: the API is reachable from the network");
        }
        write_stdout(&format!("listening on http://{local}\n"))?;
        tracing::info!(%local, state_dir = %state_dir.display(), "scan service running");
        let options = btfrig::server::ServeOptions {
            config,
            state_dir,
            token,
            pipeline: btfrig::server::pipeline::default_pipeline(),
        };
        btfrig::server::serve(listener, options, shutdown_signal()).await?;
        anyhow::Ok(())
    });
    // `serve` has stopped the capture and closed the queue; a fit thread cannot be interrupted,
    // so do not wait for it (its scan is still `fitting` and is refitted on the next start).
    rt.shutdown_background();
    result
}

/// Resolves on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if let Err(e) = tokio::signal::ctrl_c().await {
            tracing::error!(error = %e, "cannot wait for Ctrl-C");
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot wait for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => tracing::info!("Ctrl-C"),
        () = term => tracing::info!("SIGTERM"),
    }
}

fn scan(cli: ScanCli) -> anyhow::Result<()> {
    use btfrig::server::client::{self, Request, Server};
    let server = Server::parse(&cli.server)?;
    let token = cli
        .token
        .or_else(|| std::env::var(btfrig::server::auth::TOKEN_ENV).ok());
    let rt = runtime()?;
    rt.block_on(async move {
        let call = |method: &'static str, path: String, body: Option<Vec<u8>>| {
            let server = server.clone();
            let token = token.clone();
            async move {
                let response = client::send(
                    &server,
                    &Request {
                        method,
                        path: &path,
                        token: token.as_deref(),
                        json: body.as_deref(),
                        headers: &[],
                    },
                )
                .await?;
                let value = response.json().unwrap_or(serde_json::Value::Null);
                if !(200..300).contains(&response.status) {
                    let msg = value["error"]
                        .as_str()
                        .map_or_else(|| response.text(), str::to_string);
                    anyhow::bail!("{method} {path}: {} {msg}", response.status);
                }
                anyhow::Ok(value)
            }
        };
        match cli.action {
            ScanAction::Submit {
                name,
                plan,
                fit,
                not_before,
                watch,
            } => {
                let mut body = serde_json::json!({ "name": name });
                if let Some(plan) = plan {
                    body["plan"] = serde_json::from_str(&plan).context("--plan is not JSON")?;
                }
                if let Some(fit) = fit {
                    body["fit"] = serde_json::from_str(&fit).context("--fit is not JSON")?;
                }
                if let Some(t) = not_before {
                    body["not_before"] = serde_json::Value::String(t);
                }
                let scan = call(
                    "POST",
                    "/api/scans".into(),
                    Some(body.to_string().into_bytes()),
                )
                .await?;
                let id = scan["id"].as_str().unwrap_or_default().to_string();
                write_stdout(&format!("{id}\n"))?;
                if watch {
                    watch_scan(&server, &id).await?;
                }
            }
            ScanAction::List => {
                let scans = call("GET", "/api/scans".into(), None).await?;
                let mut text = format!(
                    "{:<16}  {:<9}  {:<16}  {}\n",
                    "id", "state", "progress", "name"
                );
                for s in scans.as_array().into_iter().flatten() {
                    text.push_str(&format!(
                        "{:<16}  {:<9}  {:<16}  {}\n",
                        s["id"].as_str().unwrap_or("?"),
                        s["state"].as_str().unwrap_or("?"),
                        progress_text(&s["progress"]),
                        s["name"].as_str().unwrap_or("")
                    ));
                }
                write_stdout(&text)?;
            }
            ScanAction::Watch { id } => watch_scan(&server, &id).await?,
            ScanAction::Cancel { id } => {
                let scan =
                    call("POST", format!("/api/scans/{id}/cancel"), Some(Vec::new())).await?;
                write_stdout(&format!("{id} {}\n", scan["state"].as_str().unwrap_or("?")))?;
            }
        }
        anyhow::Ok(())
    })
}

fn progress_text(p: &serde_json::Value) -> String {
    match (p["stage"].as_str(), p["done"].as_u64(), p["total"].as_u64()) {
        (Some(stage), Some(done), Some(total)) if total > 0 => format!("{stage} {done}/{total}"),
        (Some(stage), _, _) => stage.to_string(),
        _ => "-".to_string(),
    }
}

/// Print a scan's events until it ends; an error unless it ends done.
async fn watch_scan(server: &btfrig::server::client::Server, id: &str) -> anyhow::Result<()> {
    use btfrig::server::client::{self, Request};
    let path = format!("/api/scans/{id}/events");
    let mut stream = client::stream(
        server,
        &Request {
            method: "GET",
            path: &path,
            ..Request::default()
        },
    )
    .await?;
    anyhow::ensure!(stream.status == 200, "GET {path}: status {}", stream.status);
    let mut last = String::new();
    let mut state = String::new();
    while let Some((event, data)) = stream.next_event().await? {
        if event != "scan" {
            continue;
        }
        let scan: serde_json::Value = serde_json::from_str(&data).context("event is not JSON")?;
        state = scan["state"].as_str().unwrap_or("?").to_string();
        let line = format!("{id} {state} {}", progress_text(&scan["progress"]));
        if line != last {
            write_stdout(&format!("{line}\n"))?;
            last = line;
        }
        if let Some(e) = scan["error"].as_str() {
            anyhow::bail!("scan {id} {state}: {e}");
        }
    }
    anyhow::ensure!(state == "done", "scan {id} ended {state}");
    Ok(())
}

fn capture(args: CaptureArgs) -> anyhow::Result<()> {
    let (dir, resume) = match (&args.resume, &args.out) {
        (Some(dir), _) => (dir.clone(), true),
        (None, Some(dir)) => (dir.clone(), false),
        (None, None) => anyhow::bail!("give --out DIR or --resume DIR"),
    };
    let mut config = match (&args.config, resume) {
        (Some(path), _) => Config::load(path)?,
        (None, true) => match btfrig::capture::run::saved_config(&dir)? {
            Some(config) => config,
            None => Config::embedded_default()?,
        },
        (None, false) => Config::embedded_default()?,
    };
    if let Some(port) = args.port {
        config.rig.port = port;
    }
    if let Some(k) = args.speedup {
        config.rig.sim.speedup = k;
    }
    if let Some(state) = &args.state_dir {
        let seq = cmd::calibration::apply_in_force(&mut config, state)?;
        match seq {
            Some(seq) => eprintln!("calibration in force: history entry #{seq}"),
            None => eprintln!("calibration in force: the config's (no history)"),
        }
    }
    let summary = runtime()?.block_on(cmd::capture::run(&config, &dir, resume))?;
    write_stdout(&format!("{summary}\n"))
}

/// The first free one of `btfrig-demo`, `btfrig-demo-2`, ...
fn default_demo_dir() -> PathBuf {
    let free = |p: &PathBuf| std::fs::read_dir(p).map_or(true, |mut d| d.next().is_none());
    let first = PathBuf::from("btfrig-demo");
    if free(&first) {
        return first;
    }
    (2..)
        .map(|n| PathBuf::from(format!("btfrig-demo-{n}")))
        .find(free)
        .unwrap_or(first)
}

fn demo(args: DemoArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let out = args.out.unwrap_or_else(default_demo_dir);
    let mut config = Config::embedded_default()?;
    config.rig.port = "sim".into();
    config.rig.sim.speedup = args.speedup;
    if let SizeArg::Small = args.size {
        Size::Small.apply(&mut config.camera);
    }
    let session = out.join("session");
    let summary = runtime()?.block_on(cmd::capture::run(&config, &session, false))?;
    let capture_s = started.elapsed().as_secs_f64();
    let fit_dir = out.join("fit");
    let fit = cmd::fit::demo_fit(&session, &fit_dir)?;
    write_stdout(&format!(
        "captured {} frames through the simulated rig in {capture_s:.1} s ({})\n{fit}\n\
         total {:.1} s; session in {}, report and images in {}\n",
        summary.frames,
        session.display(),
        started.elapsed().as_secs_f64(),
        session.display(),
        fit_dir.display()
    ))
}

fn replay(args: ReplayArgs) -> anyhow::Result<()> {
    let inspection = btfrig::session::inspect::inspect(&args.dir)
        .with_context(|| format!("reading the session {}", args.dir.display()))?;
    if let Some(port) = args.rig {
        let config = match btfrig::capture::run::saved_config(&args.dir)? {
            Some(config) => config,
            None => Config::embedded_default()?,
        };
        let report = runtime()?.block_on(btfrig::capture::replay::replay_journal(
            &args.dir, &config, &port,
        ))?;
        let text = if args.json {
            format!("{}\n", serde_json::to_string_pretty(&report)?)
        } else {
            report.to_string()
        };
        return write_stdout(&text);
    }
    let mut text = format!("{inspection}\n");
    if !inspection.bad_frames.is_empty() {
        write_stdout(&text)?;
        anyhow::bail!(
            "{} frame(s) of {} are missing or damaged",
            inspection.bad_frames.len(),
            args.dir.display()
        );
    }
    if let Some(out) = args.out {
        text.push_str(&cmd::fit::demo_fit(&args.dir, &out)?);
        text.push('\n');
    }
    write_stdout(&text)
}
