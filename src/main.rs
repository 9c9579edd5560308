//! The `btfrig` command line: parses arguments, installs tracing and calls the library.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

use btfrig::config::Config;
use btfrig::rig::plan::Plan;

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
