//! The `btfrig` command line: parses arguments, installs tracing and calls the library.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

use btfrig::config::{CalibrationError, Config, RangeNoiseKind, SceneKind};
use btfrig::rig::plan::Plan;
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
    /// Write a synthetic session with full ground truth (frames for every plan position).
    Synth(SynthArgs),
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
        Command::Synth(args) => synth(args),
    }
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
