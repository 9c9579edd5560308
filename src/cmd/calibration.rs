//! `btfrig calibration show|history|revert`: the calibration loop's history in a state
//! directory (the same one `btfrig serve` uses), see `btfrig::server::calibration`.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use btfrig::config::{CalibrationConfig, Config};
use btfrig::server::calibration::{
    history, in_force, open_existing_store, open_store, record_fit, revert, HistoryRow, Recorded,
};
use btfrig::server::plausibility::Bounds;

/// Arguments of `btfrig calibration`.
#[derive(Debug, clap::Args)]
pub struct CalibrationArgs {
    /// What to do.
    #[command(subcommand)]
    pub action: CalibrationAction,
    /// State directory holding the history (queue.sqlite3, as `btfrig serve` uses).
    #[arg(long, value_name = "DIR", global = true)]
    pub state_dir: Option<PathBuf>,
    /// Config file whose `[calibration]` applies before any history (embedded default if absent).
    #[arg(long, value_name = "FILE", global = true)]
    pub config: Option<PathBuf>,
    /// JSON instead of text.
    #[arg(long, global = true)]
    pub json: bool,
}

/// `btfrig calibration` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum CalibrationAction {
    /// The calibration in force and where it comes from.
    Show,
    /// Every stored calibration with session, date, RMS and the value it replaced; those the
    /// loop rejected are marked REJECTED with their reasons.
    History,
    /// Undo the latest entry still in effect (recorded as a new entry); a second revert goes
    /// one entry further back.
    Revert,
}

fn config_calibration(path: Option<&Path>) -> anyhow::Result<CalibrationConfig> {
    Ok(load_config(path)?.calibration)
}

/// The config file, or the embedded default.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    Ok(match path {
        Some(p) => Config::load(p)?,
        None => Config::embedded_default()?,
    })
}

fn row_text(r: &HistoryRow) -> String {
    let rms = r.rms.map_or("-".to_string(), |v| format!("{v:.4}"));
    let note = r
        .note
        .as_deref()
        .map(|n| format!(" ({n})"))
        .unwrap_or_default();
    let evidence = r.evidence.as_ref().map_or(String::new(), |e| {
        let num = |k: &str| e[k].as_f64().map_or("-".into(), |v| format!("{v:.4}"));
        format!(
            "  held-out rms {} as commanded, {} refined; lamp standard error {} mm\n",
            num("heldout_rms_as_commanded"),
            num("heldout_rms_refined"),
            num("light_se_mm_max")
        )
    });
    let (head, was) = if r.rejected() {
        ("REJECTED, not in force", "in force")
    } else {
        ("accepted", "previous")
    };
    let reasons: String = r.reasons.iter().map(|w| format!("  - {w}\n")).collect();
    format!(
        "#{} {} session {} rms {rms}{note}: {head}\n{reasons}{evidence}  \
         now      q {:?} t {:?} eta {:?}\n  {was:<8} q {:?} t {:?} eta {:?}\n",
        r.seq,
        r.created,
        r.session,
        r.calibration.q,
        r.calibration.t,
        r.calibration.eta,
        r.previous.q,
        r.previous.t,
        r.previous.eta
    )
}

/// Run `btfrig calibration`. Nothing here creates the state directory or its database: a
/// directory without one has no history.
pub fn run(args: CalibrationArgs) -> anyhow::Result<String> {
    let dir = args.state_dir.context("give --state-dir DIR")?;
    let config = config_calibration(args.config.as_deref())?;
    anyhow::ensure!(
        dir.is_dir(),
        "state directory {} does not exist (it is made by `btfrig serve`, `fit --state-dir` or \
         `capture --state-dir`)",
        dir.display()
    );
    let Some(store) = open_existing_store(&dir)? else {
        let none = format!(
            "{} has no calibration history (no queue.sqlite3)",
            dir.display()
        );
        return Ok(match args.action {
            CalibrationAction::Revert => anyhow::bail!("nothing to revert: {none}"),
            CalibrationAction::History if args.json => to_json(&Vec::<HistoryRow>::new())?,
            CalibrationAction::History => format!("no calibration history: {none}\n"),
            CalibrationAction::Show if args.json => {
                to_json(&serde_json::json!({"calibration": config, "entry": null}))?
            }
            CalibrationAction::Show => format!(
                "in force: the config's [calibration] ({none})\n  q {:?} t {:?} eta {:?}\n",
                config.q, config.t, config.eta
            ),
        });
    };
    Ok(match args.action {
        CalibrationAction::Show => {
            let (cal, row) = in_force(&store, &config)?;
            if args.json {
                to_json(&serde_json::json!({"calibration": cal, "entry": row}))?
            } else {
                let why = if history(&store, &config)?.is_empty() {
                    "no history"
                } else {
                    "no accepted entry in the history"
                };
                match row {
                    Some(r) => format!("in force: history entry\n{}", row_text(&r)),
                    None => format!(
                        "in force: the config's [calibration] ({why})\n  q {:?} t {:?} eta {:?}\n",
                        cal.q, cal.t, cal.eta
                    ),
                }
            }
        }
        CalibrationAction::History => {
            let rows = history(&store, &config)?;
            if args.json {
                to_json(&rows)?
            } else if rows.is_empty() {
                "no calibration history\n".into()
            } else {
                rows.iter().map(row_text).collect()
            }
        }
        CalibrationAction::Revert => {
            let r = revert(&store, &config)?;
            if args.json {
                to_json(&r)?
            } else {
                format!("reverted; in force now:\n{}", row_text(&r))
            }
        }
    })
}

/// `btfrig fit --state-dir`: append a fit's refined calibration to the history, accepted or
/// rejected under `bounds`.
pub fn record(
    state_dir: &Path,
    session: &Path,
    out: &Path,
    bounds: &Bounds,
) -> anyhow::Result<Option<Recorded>> {
    let path = out.join("report.json");
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    let report: serde_json::Value =
        serde_json::from_str(&text).with_context(|| path.display().to_string())?;
    let store = open_store(state_dir)?;
    Ok(record_fit(
        &store,
        &session.display().to_string(),
        &report,
        bounds,
    )?)
}

/// `btfrig capture --state-dir`: the calibration in force from the history.
pub fn apply_in_force(config: &mut Config, state_dir: &Path) -> anyhow::Result<Option<i64>> {
    let store = open_store(state_dir)?;
    Ok(btfrig::server::calibration::apply_in_force(config, &store)?.map(|r| r.seq))
}

/// Pretty JSON text with a newline.
fn to_json<T: serde::Serialize>(v: &T) -> anyhow::Result<String> {
    Ok(serde_json::to_string_pretty(v)? + "\n")
}
