//! `btfrig bench`: speed against error. Each solver (ours, the paper's BDCG and its
//! alternation, [`run`]) on synthetic scenes of several sizes ([`grid`]), scored at every
//! iteration against the ground truth ([`curve`]); the growth of the time to 1% with the
//! problem's size ([`scaling`]); `bench.json`, a table and PNG + SVG plots ([`plot`]).
//! docs/bench.md says what each figure means.
//!
//! Architecture Invariant: the bench only calls the estimator's and `synth`'s public entry
//! points (it changes no numerics); the only files it writes are in its output directory,
//! and the sessions it renders there are removed once measured.

pub mod curve;
pub mod grid;
pub mod plot;
pub mod run;
pub mod scaling;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

pub use grid::{Grid, SceneSpec};
pub use run::{RunReport, SceneReport, Solver, SOLVERS};
pub use scaling::PowerLaw;

/// Version of `bench.json`.
pub const BENCH_VERSION: u32 = 1;

/// Why the bench could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// The embedded config could not be read.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// A scene's config is invalid.
    #[error("invalid scene config: {0}")]
    Invalid(#[from] crate::config::ValidationError),
    /// A scene could not be rendered.
    #[error(transparent)]
    Synth(#[from] crate::synth::SynthError),
    /// A solver could not start.
    #[error(transparent)]
    Fit(#[from] crate::fit::FitError),
    /// A file or directory could not be written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The reason.
        source: std::io::Error,
    },
    /// A plot could not be drawn.
    #[error("{}: {why}", path.display())]
    Plot {
        /// The plot's file.
        path: PathBuf,
        /// The drawing backend's reason.
        why: String,
    },
}

/// One solver's growth of the time to 1% with pixels x frames.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scaling {
    /// [`Solver::name`].
    pub solver: &'static str,
    /// The fit (`exponent`: t ∝ (pixels x frames)^exponent).
    #[serde(flatten)]
    pub law: PowerLaw,
}

/// `bench.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// [`BENCH_VERSION`].
    pub format_version: u32,
    /// The grid (`full`, `quick`, `tiny`) with its scenes and time limit.
    pub grid: Grid,
    /// Rayon threads.
    pub threads: usize,
    /// The scenes as made.
    pub scenes: Vec<SceneReport>,
    /// One per solver x scene, scene by scene in [`SOLVERS`] order.
    pub runs: Vec<RunReport>,
    /// Per solver: the log-log fit of the time to 1% against pixels x frames.
    pub scaling: Vec<Scaling>,
    /// The plots written, relative to the output directory.
    pub plots: Vec<String>,
    /// Wall time of the whole bench.
    pub wall_seconds: f64,
}

impl BenchReport {
    /// The runs of one scene.
    pub fn runs_of<'a>(&'a self, scene: &'a str) -> impl Iterator<Item = &'a RunReport> + 'a {
        self.runs.iter().filter(move |r| r.scene == scene)
    }

    /// The table `btfrig bench` prints.
    pub fn table(&self) -> String {
        let mut t = String::new();
        let _ = writeln!(
            t,
            "{:<22} {:<12} {:>7} {:>6} {:>9} {:>8} {:>8} {:>6} {:>7} {:>7} {:>8} {:>8} {:>8}  stop",
            "scene",
            "solver",
            "pixels",
            "frames",
            "obs",
            "params",
            "wall s",
            "passes",
            "rms0",
            "rms",
            "to 1% s",
            "normal°",
            "light mm"
        );
        for r in &self.runs {
            let _ = writeln!(
                t,
                "{:<22} {:<12} {:>7} {:>6} {:>9} {:>8} {:>8.2} {:>6} {:>7.3} {:>7.3} {:>8.2} {:>8.3} {:>8.2}  {:?}",
                r.scene,
                r.solver,
                r.pixels,
                r.frames,
                r.observations,
                r.parameters,
                r.wall_seconds,
                r.passes,
                r.rms_initial,
                r.rms,
                r.seconds_to_1pct,
                r.normal_error_deg_median,
                r.light_error_mm_max,
                r.termination
            );
        }
        for s in &self.scaling {
            let _ = writeln!(
                t,
                "{}: time to 1% ∝ (pixels x frames)^{:.2} over {} scenes",
                s.solver,
                s.law.exponent,
                s.law.points.len()
            );
        }
        let _ = writeln!(
            t,
            "slow solvers cut at {}x ours, {}-{} s; bench {:.1} s on {} threads",
            self.grid.time_limit.factor,
            self.grid.time_limit.min_seconds,
            self.grid.time_limit.max_seconds,
            self.wall_seconds,
            self.threads
        );
        t
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BenchError + '_ {
    move |source| BenchError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Run `grid` into `out`: each scene rendered into `out/scenes/NAME` (removed once
/// measured), `out/bench.json` and the plots; `progress` hears what is running.
pub fn run_bench(
    grid: &Grid,
    out: &Path,
    progress: &dyn Fn(&str),
) -> Result<BenchReport, BenchError> {
    let started = Instant::now();
    let scenes_dir = out.join("scenes");
    std::fs::create_dir_all(&scenes_dir).map_err(io_err(&scenes_dir))?;
    let mut scenes = Vec::new();
    let mut runs = Vec::new();
    for spec in &grid.scenes {
        let dir = scenes_dir.join(&spec.name);
        let (scene, scene_runs) = run::run_scene(spec, &dir, &grid.time_limit, progress)?;
        std::fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        scenes.push(scene);
        runs.extend(scene_runs);
    }
    // Empty now, unless someone put something there.
    let _ = std::fs::remove_dir(&scenes_dir);
    let scaling = SOLVERS
        .iter()
        .map(|s| Scaling {
            solver: s.name(),
            law: PowerLaw::fit(
                &runs
                    .iter()
                    .filter(|r| r.solver == s.name())
                    .map(|r| ((r.pixels * r.frames) as f64, r.seconds_to_1pct))
                    .collect::<Vec<_>>(),
            ),
        })
        .collect();
    let mut report = BenchReport {
        format_version: BENCH_VERSION,
        grid: grid.clone(),
        threads: rayon::current_num_threads(),
        scenes,
        runs,
        scaling,
        plots: Vec::new(),
        wall_seconds: 0.0,
    };
    progress("drawing the plots");
    report.plots = plot::draw_all(&report, out)?;
    report.wall_seconds = started.elapsed().as_secs_f64();
    let path = out.join("bench.json");
    let mut text = serde_json::to_string_pretty(&report).map_err(|e| BenchError::Io {
        path: path.clone(),
        source: e.into(),
    })?;
    text.push('\n');
    crate::session::atomic::write_atomic(&path, text.as_bytes()).map_err(io_err(&path))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::Value;

    fn finite(v: &Value, key: &str) -> f64 {
        let x = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} is not a number: {v}"));
        assert!(x.is_finite() && x >= 0.0, "{key} = {x}");
        x
    }

    /// The whole bench on two tiny scenes: bench.json has every solver x scene with finite
    /// figures and curves, the solvers behave as they must against the truth, the exponents
    /// are the log-log fits of the runs, and every plot is a valid, non-blank PNG or SVG.
    #[test]
    fn the_tiny_grid_writes_every_run_and_plot() {
        let dir = tempfile::tempdir().expect("tempdir");
        let grid = Grid::tiny();
        let report = run_bench(&grid, dir.path(), &|_| {}).expect("bench");
        assert!(
            !dir.path().join("scenes").exists(),
            "the rendered sessions are removed"
        );
        let text = std::fs::read_to_string(dir.path().join("bench.json")).expect("bench.json");
        let json: Value = serde_json::from_str(&text).expect("json");
        assert_eq!(json["format_version"], BENCH_VERSION);
        let runs = json["runs"].as_array().expect("runs");
        assert_eq!(runs.len(), grid.scenes.len() * SOLVERS.len(), "{text}");
        for spec in &grid.scenes {
            let of = |s: Solver| {
                let mut it = runs
                    .iter()
                    .filter(|r| r["scene"] == spec.name.as_str() && r["solver"] == s.name());
                let r = it
                    .next()
                    .unwrap_or_else(|| panic!("{} {}", spec.name, s.name()));
                assert!(
                    it.next().is_none(),
                    "one run of {} on {}",
                    s.name(),
                    spec.name
                );
                r
            };
            for s in SOLVERS {
                let r = of(s);
                for key in [
                    "pixels",
                    "frames",
                    "observations",
                    "parameters",
                    "passes",
                    "iterations",
                    "wall_seconds",
                    "rms_initial",
                    "rms",
                    "seconds_to_1pct",
                    "normal_error_deg_median",
                    "light_error_mm_max",
                ] {
                    finite(r, key);
                }
                assert!(
                    finite(r, "pixels") > 500.0 && finite(r, "passes") > 0.0,
                    "{r}"
                );
                assert!(finite(r, "rms") < finite(r, "rms_initial"), "{r}");
                let curve = r["curve"].as_array().expect("curve");
                assert!(curve.len() >= 2, "{r}");
                for p in curve {
                    for key in [
                        "seconds",
                        "passes",
                        "rms",
                        "normal_error_deg",
                        "light_error_mm",
                    ] {
                        finite(p, key);
                    }
                }
                let last = curve.last().expect("a point");
                assert_eq!(last["normal_error_deg"], r["normal_error_deg_median"]);
                assert!(
                    finite(r, "seconds_to_1pct") <= finite(last, "seconds") + 1e-12,
                    "{r}"
                );
            }
            let (ours, bdcg, alt) = (of(Solver::Ours), of(Solver::Bdcg), of(Solver::Alternation));
            // The joint fit moves the shape and the lamps towards the truth; the alternation
            // holds them where the start has them, and fits worse for it.
            assert!(finite(ours, "rms") < finite(alt, "rms"), "{ours}\n{alt}");
            let start = &alt["curve"][0];
            assert!(
                finite(ours, "normal_error_deg_median") < 0.5 * finite(start, "normal_error_deg"),
                "{ours}\n{start}"
            );
            assert!(
                finite(ours, "light_error_mm_max") < 0.5 * finite(start, "light_error_mm"),
                "{ours}\n{start}"
            );
            assert_eq!(
                alt["normal_error_deg_median"], start["normal_error_deg"],
                "the alternation does not move the shape"
            );
            // BDCG runs under its limit.
            let limit = finite(bdcg, "time_limit_seconds");
            assert!(finite(bdcg, "wall_seconds") < limit + 1.0, "{bdcg}");
        }
        let scaling = json["scaling"].as_array().expect("scaling");
        assert_eq!(scaling.len(), SOLVERS.len());
        for s in &report.scaling {
            let points: Vec<(f64, f64)> = report
                .runs
                .iter()
                .filter(|r| r.solver == s.solver)
                .map(|r| ((r.pixels * r.frames) as f64, r.seconds_to_1pct))
                .collect();
            assert_eq!(s.law, PowerLaw::fit(&points));
            assert_eq!(s.law.points.len(), grid.scenes.len(), "{s:?}");
            assert!(s.law.exponent.is_finite(), "{s:?}");
        }
        assert_eq!(report.plots.len(), 10, "{:?}", report.plots);
        for name in &report.plots {
            let path = dir.path().join(name);
            let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
            if name.ends_with(".png") {
                let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Png)
                    .unwrap_or_else(|e| panic!("{name}: {e}"))
                    .to_rgb8();
                let inked = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
                let share = inked as f64 / f64::from(img.width() * img.height());
                assert!(img.width() >= 500 && share > 0.01, "{name}: {share}");
            } else {
                let svg = String::from_utf8(bytes).expect("utf-8");
                assert!(
                    svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
                    "{name}"
                );
                assert!(svg.contains("<polyline") || svg.contains("<path"), "{name}");
                assert!(svg.contains("ours (VarPro + LM-PCG"), "{name}: legend");
            }
        }
        assert!(report.table().contains("alternation"));
    }
}
