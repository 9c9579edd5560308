//! `btfrig bench --out DIR [--quick]`: speed against error (see `btfrig::bench`). Prints the
//! table; `DIR/bench.json` and the plots are written by the library.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::Args;

use crate::write_stdout;
use btfrig::bench::{run_bench, Grid};

pub const BENCH_HELP: &str = "\
Speed against error: each solver on synthetic scenes of several sizes.

Solvers, each from the same loaded session:
  ours         `fit --estimate full`: the reflectance start (variable projection), then LM + PCG
               on shape, light positions, intensities and reflectance in selection rounds
  bdcg         the paper's block-diagonal preconditioned CG on the same joint problem, from the
               same reflectance start
  alternation  the paper's alternation on the reflectance only (shape and lights stay as the
               start has them, so its normal and light errors do not move)

Scenes: the vase with the paper's calibration error and range noise (`synth`, rendered into
DIR/scenes/NAME and removed once measured). Not the full cross product of sizes: a pixel sweep at
the paper's 102 frames and a frame sweep at its ~35,000 pixels:
  full     5k, 35k, 140k pixels at 102 frames; 34, 102, 324 frames at 35k pixels (5 scenes;
           324 = 6 heights x 54 angles, the paper's 4.3). The slow solvers stop at 3x our fit's
           wall time on the scene, within 5-150 s: about 10-15 minutes on 2 cores.
  --quick  5k pixels at 34 and 102 frames, 35k pixels at 34 (3 scenes); the slow solvers stop at
           2x ours within 2-20 s: under 2 minutes on 2 cores (release build).

Writes DIR/bench.json (every solver x scene: sizes, wall seconds, passes, RMS, time to 1% of its
own final RMS, median normal error and worst light error against the ground truth, the curve per
iteration; the log-log growth exponent of the time to 1% per solver) and, as PNG and SVG:
rms_vs_seconds, rms_vs_passes, normal_error_vs_seconds, light_error_vs_seconds and
time_to_1pct_vs_size. Prints the table. docs/bench.md explains the figures.";

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Output directory: bench.json, the plots, and the scenes while they are measured.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The short grid (3 small scenes, under 2 minutes) instead of the full one.
    #[arg(long)]
    quick: bool,
    /// The test's grid (two ~1k-pixel scenes, seconds): to try the machinery.
    #[arg(long, hide = true, conflicts_with = "quick")]
    tiny: bool,
}

pub fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let grid = if args.tiny {
        Grid::tiny()
    } else if args.quick {
        Grid::quick()
    } else {
        Grid::full()
    };
    let progress = |what: &str| tracing::info!("{what}");
    let report = run_bench(&grid, &args.out, &progress)
        .with_context(|| format!("running the bench into {}", args.out.display()))?;
    write_stdout(&format!(
        "{}bench.json and plots in {}\n",
        report.table(),
        args.out.display()
    ))
}
