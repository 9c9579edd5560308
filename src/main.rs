//! The `btfrig` command line: parses arguments, installs tracing and calls the library.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};

mod cmd;

use cmd::rig::{parse_fault, rig_command, rig_sim, RigCli, RIG_SIM_HELP};
use cmd::server::{scan, serve, ScanCli, SERVE_HELP};

use btfrig::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use btfrig::rig::plan::Plan;
use btfrig::rig::sim::faults::{Fault, FAULT_HELP};
use btfrig::synth::{Scene, Size};

/// Lighting-rig control and BTF acquisition-and-fit.
#[derive(Debug, Parser)]
#[command(name = "btfrig", version, about)]
struct Cli {
    /// Log format on stderr: text for people (coloured on a terminal unless NO_COLOR is set),
    /// or one JSON object per line.
    #[arg(long, global = true, value_enum, default_value = "text")]
    log_format: cmd::logging::LogFormat,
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
    /// Fit a recorded session (reflectance, shape and rig calibration by default): report.json,
    /// weights.npy, distance.npy and images in --out.
    Fit(cmd::fit::FitArgs),
    /// The rig calibration in force and its history in a state directory (show, history,
    /// revert); `fit --estimate full --state-dir` appends to it, `capture --state-dir` uses it.
    Calibration(cmd::calibration::CalibrationArgs),
    /// Render a fit under new lamps, on the object or another shape (texture transfer).
    Render(cmd::render::RenderArgs),
    /// Export a fit: glTF 2.0 (mesh and PBR textures), PLY points, or PNG maps.
    Export(cmd::render::ExportArgs),
    /// Speed against error: each solver (ours, the paper's BDCG and alternation) on synthetic
    /// scenes of several sizes; bench.json, a table and PNG + SVG plots in --out.
    #[command(long_about = cmd::bench::BENCH_HELP)]
    Bench(cmd::bench::BenchArgs),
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
    /// Run the scan service on the simulated rig under random faults (link noise, unplugs, a
    /// failing camera, kill -9, a full disk), then check that nothing was lost.
    Soak(cmd::soak::SoakArgs),
    /// Check what this machine needs: serial port access, the camera command, the state
    /// directory, free disk for a session, chromium for the dashboard test. One line per
    /// check, with the fix; exits non-zero when one fails.
    Doctor {
        /// Config file (TOML); the embedded default when omitted.
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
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
        /// The newest protocol the firmware speaks (1 acts as a protocol-1 firmware).
        #[arg(long, default_value_t = firmware_protocol::PROTO_VERSION)]
        protocol: u16,
    },
}

const CAPTURE_HELP: &str = "\
Capture the plan on the rig with the configured camera into a session directory.

For each plan position: move, lamp on, settle, trigger the camera, take the frame, lamp off.
Each frame is written atomically and journalled (log.jsonl, fsynced) before the next position,
so an interrupted capture (Ctrl-C, SIGTERM, a crash, a power cut) continues with --resume DIR,
which verifies every frame's checksum and retakes what is missing or damaged.

A resume uses the session's own capture.toml: only the port (--port, when the rig's device name
changed or a simulator was restarted) and the simulator's speed-up (--speedup) may be overridden;
a --config that differs in anything else is refused with the differing keys. Resuming a complete
session does nothing (no rig, no write). One capture at a time per session (capture.lock) and
per port: a second one is refused with the holder's pid.

A capture never clears an emergency stop or a motor fault: it refuses and says so; an operator
runs `btfrig rig reset --port PORT` after checking the rig. Ctrl-C: lamps off, the current
motion finished, session resumable; Ctrl-C again (or SIGUSR1, which `btfrig rig stop --port`
sends) is an emergency stop.

Examples:
    btfrig capture --config config/default.toml --out sessions/pot1
    btfrig capture --resume sessions/pot1
    btfrig capture --resume sessions/pot1 --port /dev/ttyUSB1
    btfrig capture --config lab.toml --port /dev/ttyUSB0 --out sessions/pot2";

#[derive(Debug, Args)]
struct CaptureArgs {
    /// Config file (TOML); the embedded default when omitted. With --resume the session's own
    /// capture.toml is used: a --config must not differ from it (but for port and speed-up).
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
    /// Serial device or `sim` (overrides rig.port; with --resume: the rig's port now).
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
    /// Re-fit the session into this directory, with the options below (those of `btfrig fit`).
    #[arg(long, value_name = "DIR", conflicts_with = "rig")]
    out: Option<PathBuf>,
    #[command(flatten)]
    fit: cmd::fit::FitOptionArgs,
}

#[derive(Debug, Args)]
struct DemoArgs {
    /// Output directory: DIR/session (the recorded session) and DIR/fit (report and images).
    /// Default: ./btfrig-demo (or btfrig-demo-N if that is taken).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Scene size.
    #[arg(long, value_enum, default_value = "paper")]
    size: SizeArg,
    /// Simulated rig's time compression.
    #[arg(long, value_name = "K", default_value_t = 50.0)]
    speedup: f64,
    /// Bracket every position: exposures of 1 s (the reference, whose scale the fit works in),
    /// 0.25 s and 4 s, taken with the lamp lit in one settle (`[camera] exposures_s`); the fit
    /// fuses every unsaturated one, weighted by its noise.
    #[arg(long)]
    hdr: bool,
}

/// `demo --hdr`'s bracket: the reference first, then two stops under and over.
const DEMO_BRACKET_S: [f64; 3] = [1.0, 0.25, 4.0];

/// Arguments of `btfrig synth`; omitted options take `[camera.synthetic]` of the config.
#[derive(Debug, clap::Args)]
struct SynthArgs {
    /// The scene.
    #[arg(long, value_enum)]
    scene: SceneArg,
    /// Session directory to create (must not exist or be empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Image size and object fill.
    #[arg(long, value_enum, default_value = "paper")]
    size: SizeArg,
    /// True calibration: the one in force (none) or an offset from it.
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
    /// Render cast shadows (the default, `[camera.synthetic] cast_shadows`): an observation
    /// whose lamp the object itself hides is dark, and `fit` drops it.
    #[arg(long, overrides_with = "no_cast_shadows")]
    cast_shadows: bool,
    /// Render no cast shadows: the scenes made before shadows were the default, which btfrig's
    /// forward model matches exactly at the truth.
    #[arg(long, overrides_with = "cast_shadows")]
    no_cast_shadows: bool,
    /// How the lamps' light falls off with distance: `inverse-square` (default: the config's
    /// `[calibration] falloff`) or `none` (the paper's eq 18, the scenes before fall-off).
    /// Recorded in session.json's calibration, so `fit` models what was rendered.
    #[arg(long, value_enum)]
    falloff: Option<cmd::fit::FalloffArg>,
    /// The glazes' specular lobe (`[camera.synthetic] lobe`): `gaussian` (eq 2, default) or a
    /// microfacet `ggx` or `beckmann` lobe with a dielectric's Fresnel; recorded in
    /// truth/truth.json, so `fit --lobe` can be checked against it.
    #[arg(long, value_enum)]
    lobe: Option<cmd::fit::LobeArg>,
    /// The diffuse law (`[camera.synthetic] diffuse_law`): `lambert` (eq 2, default) or
    /// `fresnel` (a diffuse body under a dielectric coat, see `fit --diffuse`).
    #[arg(long, value_enum)]
    diffuse: Option<cmd::fit::DiffuseArg>,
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
    /// Benchmark the joint fit instead (shape free: LM + PCG against the paper's BDCG, from the
    /// same start): the scene gets the paper's calibration error and range noise.
    #[arg(long)]
    joint: bool,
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
    /// 0.4 times the config's camera (256x192 by default; the vase on ~5,600 pixels).
    Small,
    /// The config's camera (640x480 by default; the vase on ~35,000 pixels).
    Paper,
    /// The config's image size, focal length x1.7: the object fills more of the frame (the
    /// vase on ~100,000 pixels).
    Large,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum LevelArg {
    /// Exact.
    None,
    /// The paper's: lamps ~25 mm off; range error ~1 mm smooth + 0.3 mm white (initial
    /// normals ~10 deg off).
    Paper,
    /// A harder start: lamps ~37 mm off; twice the paper's range error (normals ~20 deg off).
    Hard,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    cmd::logging::install(cli.log_format);
    match cli.command {
        Command::Plan { config, json } => plan(config, json),
        Command::Rig(rig) => rig_command(rig),
        Command::RigSim {
            config,
            speedup,
            faults,
            seed,
            protocol,
        } => rig_sim(config, speedup, faults, seed, protocol),
        Command::Synth(args) => synth(args),
        Command::Serve {
            config,
            listen,
            state_dir,
        } => serve(config, listen, state_dir),
        Command::Scan(cli) => scan(cli),
        Command::Soak(args) => cmd::soak::soak(args),
        Command::Capture(args) => capture(args),
        Command::Demo(args) => demo(args),
        Command::Replay(args) => replay(args),
        Command::Fit(args) => cmd::fit::fit(args),
        Command::Calibration(args) => write_stdout(&cmd::calibration::run(args)?),
        Command::Render(args) => cmd::render::render(args),
        Command::Export(args) => cmd::render::export(args),
        Command::FitBench(args) => fit_bench(args),
        Command::Bench(args) => cmd::bench::bench(args),
        Command::Doctor { config } => doctor(config),
    }
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")
}

/// The config at `path`, or the embedded default.
fn load_config(path: Option<PathBuf>) -> anyhow::Result<Config> {
    let config = match &path {
        Some(path) => Config::load(path)?,
        None => Config::embedded_default()?,
    };
    if let Some(path) = &path {
        tracing::debug!(config = %path.display(), "config loaded");
    }
    Ok(config)
}

/// `btfrig doctor`: one line per check; an error (exit status 1) when one fails.
fn doctor(config: Option<PathBuf>) -> anyhow::Result<()> {
    use btfrig::doctor::{config_failed, run, Status};
    let origin = config.as_ref().map_or_else(
        || "<embedded default>".to_string(),
        |p| p.display().to_string(),
    );
    let loaded = match &config {
        Some(path) => Config::load(path),
        None => Config::embedded_default(),
    };
    let checks = match loaded {
        Ok(config) => run(&config, &origin),
        Err(e) => vec![config_failed(&origin, &e.to_string())],
    };
    let text: String = checks.iter().map(|c| format!("{c}\n")).collect();
    write_stdout(&text)?;
    let failed = checks.iter().filter(|c| c.status == Status::Fail).count();
    anyhow::ensure!(failed == 0, "{failed} check(s) failed");
    Ok(())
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
                calibration_error: Some(if args.joint {
                    LevelArg::Paper
                } else {
                    LevelArg::None
                }),
                range_noise: Some(if args.joint {
                    LevelArg::Paper
                } else {
                    LevelArg::None
                }),
                seed: Some(args.seed),
                range_holes: false,
                range_spikes: false,
                cast_shadows: false,
                no_cast_shadows: true,
                falloff: None,
                lobe: None,
                diffuse: None,
                config: None,
            })?;
            (dir, true)
        }
    };
    fn json(r: &impl serde::Serialize) -> Result<String, btfrig::fit::FitError> {
        serde_json::to_string_pretty(r).map_err(|e| btfrig::fit::FitError::Data(e.to_string()))
    }
    let result = if args.joint {
        btfrig::fit::bench_joint::bench_joint(&dir, args.max_iterations).and_then(|r| json(&r))
    } else {
        btfrig::fit::bench::bench_session(&dir, args.max_iterations, args.repeat)
            .and_then(|r| json(&r))
    };
    if temporary {
        std::fs::remove_dir_all(&dir)
            .with_context(|| format!("removing the temporary session {}", dir.display()))?;
    }
    let report = result.context("benchmarking the fit")?;
    write_stdout(&format!("{report}\n"))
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
            LevelArg::Hard => CalibrationError::Hard,
        };
    }
    if let Some(level) = args.range_noise {
        spec.range_noise = match level {
            LevelArg::None => RangeNoiseKind::None,
            LevelArg::Paper => RangeNoiseKind::Paper,
            LevelArg::Hard => RangeNoiseKind::Hard,
        };
    }
    if let Some(seed) = args.seed {
        spec.seed = seed;
    }
    spec.range_holes |= args.range_holes;
    spec.range_spikes |= args.range_spikes;
    if args.cast_shadows {
        spec.cast_shadows = true;
    }
    if args.no_cast_shadows {
        spec.cast_shadows = false;
    }
    if let Some(lobe) = args.lobe {
        spec.lobe = lobe.kind();
    }
    if let Some(law) = args.diffuse {
        spec.diffuse_law = law.law();
    }
    if let Some(f) = args.falloff {
        let f = f.model();
        config.calibration.falloff = f;
        if let Some(rig) = &mut config.camera.synthetic.rig_calibration {
            rig.falloff = f;
        }
    }
    match args.size {
        SizeArg::Small => Size::Small.apply(&mut config.camera),
        SizeArg::Paper => Size::Paper.apply(&mut config.camera),
        SizeArg::Large => Size::Large.apply(&mut config.camera),
    }
    let scene = Scene::from_config(&config);
    let summary = btfrig::synth::write_session(&scene, &config, &args.out)
        .with_context(|| format!("writing the synthetic session {}", args.out.display()))?;
    write_stdout(&format!("{summary}\n"))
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
    if args.hdr {
        config.camera.exposures_s = DEMO_BRACKET_S.to_vec();
    }
    match args.size {
        SizeArg::Small => Size::Small.apply(&mut config.camera),
        SizeArg::Paper => Size::Paper.apply(&mut config.camera),
        SizeArg::Large => Size::Large.apply(&mut config.camera),
    }
    let session = out.join("session");
    let summary = runtime()?.block_on(cmd::capture::run(&config, &session, false))?;
    let capture_s = started.elapsed().as_secs_f64();
    let fit_dir = out.join("fit");
    let fit = cmd::fit::demo_fit(&session, &fit_dir)?;
    let bracket = match summary.exposures_s.len() {
        0 | 1 => String::new(),
        n => format!(
            "{n} per position, {}\n",
            btfrig::session::inspect::exposures_line(&summary.exposures_s)
        ),
    };
    write_stdout(&format!(
        "captured {} frames through the simulated rig in {capture_s:.1} s ({})\n{bracket}{fit}\n\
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
        text.push_str(&cmd::fit::fit_with(
            &args.dir,
            &out,
            &args.fit.to_options(),
        )?);
        text.push('\n');
    }
    write_stdout(&text)
}
