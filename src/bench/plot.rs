//! The bench's plots, each as PNG and SVG (plotters): per scene, RMS against wall seconds and
//! against evaluation passes, median normal error and worst light error against wall
//! seconds, one curve per solver; and the log-log growth of the time to 1% with pixels x
//! frames, with each solver's fitted exponent in the legend.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::curve::CurvePoint;
use super::{BenchError, BenchReport, Solver, SOLVERS};
use crate::fit::Termination;

/// One colour per solver, in [`SOLVERS`] order (distinguishable in colour-blind palettes).
const COLOURS: [RGBColor; 3] = [
    RGBColor(0, 90, 181),
    RGBColor(220, 50, 32),
    RGBColor(0, 150, 80),
];

/// Pixel size of one panel.
const PANEL: (u32, u32) = (560, 420);

/// Panels per row.
const COLUMNS: usize = 3;

const FONT: &str = "sans-serif";

/// The x axis of a curve plot.
#[derive(Debug, Clone, Copy)]
enum XAxis {
    Seconds,
    Passes,
}

/// The y axis of a curve plot (always logarithmic).
#[derive(Debug, Clone, Copy)]
enum YAxis {
    Rms,
    NormalError,
    LightError,
}

impl XAxis {
    fn of(self, p: &CurvePoint) -> f64 {
        match self {
            XAxis::Seconds => p.seconds,
            XAxis::Passes => p.passes as f64,
        }
    }

    fn label(self) -> &'static str {
        match self {
            XAxis::Seconds => "wall time (s)",
            XAxis::Passes => "evaluation passes over the observations",
        }
    }
}

impl YAxis {
    fn of(self, p: &CurvePoint) -> f64 {
        match self {
            YAxis::Rms => p.rms,
            YAxis::NormalError => p.normal_error_deg,
            YAxis::LightError => p.light_error_mm,
        }
    }

    fn label(self) -> &'static str {
        match self {
            YAxis::Rms => "RMS residual (8-bit units, log)",
            YAxis::NormalError => "median normal error (degrees, log)",
            YAxis::LightError => "worst light position error (mm, log)",
        }
    }

    fn title(self) -> &'static str {
        match self {
            YAxis::Rms => "RMS",
            YAxis::NormalError => "Median normal error",
            YAxis::LightError => "Worst light position error",
        }
    }
}

/// A figure that can be drawn on any backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String>;
}

/// Draw `fig` into `out/stem.png` and `out/stem.svg`; their names.
fn write_both(fig: &impl Figure, out: &Path, stem: &str) -> Result<Vec<String>, BenchError> {
    let png = out.join(format!("{stem}.png"));
    let svg = out.join(format!("{stem}.svg"));
    let fail = |path: &Path| {
        let path = path.to_path_buf();
        move |why: String| BenchError::Plot { path, why }
    };
    {
        let root = BitMapBackend::new(&png, fig.size()).into_drawing_area();
        draw_on(fig, &root).map_err(fail(&png))?;
    }
    {
        let root = SVGBackend::new(&svg, fig.size()).into_drawing_area();
        draw_on(fig, &root).map_err(fail(&svg))?;
    }
    Ok(vec![format!("{stem}.png"), format!("{stem}.svg")])
}

fn draw_on<DB: DrawingBackend>(
    fig: &impl Figure,
    root: &DrawingArea<DB, Shift>,
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    fig.draw(root)?;
    root.present().map_err(|e| e.to_string())
}

/// Every plot of `report` into `out`; the files' names.
pub fn draw_all(report: &BenchReport, out: &Path) -> Result<Vec<String>, BenchError> {
    let mut files = Vec::new();
    for (stem, x, y) in [
        ("rms_vs_seconds", XAxis::Seconds, YAxis::Rms),
        ("rms_vs_passes", XAxis::Passes, YAxis::Rms),
        (
            "normal_error_vs_seconds",
            XAxis::Seconds,
            YAxis::NormalError,
        ),
        ("light_error_vs_seconds", XAxis::Seconds, YAxis::LightError),
    ] {
        files.extend(write_both(&Curves { report, x, y }, out, stem)?);
    }
    files.extend(write_both(&Growth { report }, out, "time_to_1pct_vs_size")?);
    Ok(files)
}

/// Tick labels with about three significant figures.
fn short(v: f64) -> String {
    let a = v.abs();
    if a >= 100.0 || a == 0.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// A positive range around `values` for a log axis (a decade when there is nothing).
fn log_range(values: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if !lo.is_finite() {
        return (1.0, 10.0);
    }
    let (lo, hi) = if hi / lo < 1.05 {
        (lo / 1.1, hi * 1.1)
    } else {
        (lo, hi)
    };
    (lo / pad, hi * pad)
}

/// Tick values for a log axis over `[lo, hi]`: 1, 2 and 5 times the powers of ten inside it,
/// or 1, 1.5, 2, 3, 5 and 7 times them when that gives fewer than four (plotters' own log ticks label
/// only the decades, so a range under a decade had one label or none).
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let ticks = |multiples: &[f64]| -> Vec<f64> {
        let (a, b) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        (a..=b)
            .flat_map(|e| multiples.iter().map(move |m| m * 10f64.powi(e)))
            .filter(|v| *v >= lo && *v <= hi)
            .collect()
    };
    let coarse = ticks(&[1.0, 2.0, 5.0]);
    if coarse.len() >= 4 {
        coarse
    } else {
        ticks(&[1.0, 1.5, 2.0, 3.0, 5.0, 7.0])
    }
}

/// One panel per scene, one curve per solver.
struct Curves<'a> {
    report: &'a BenchReport,
    x: XAxis,
    y: YAxis,
}

impl Curves<'_> {
    fn grid(&self) -> (usize, usize) {
        let n = self.report.scenes.len().max(1);
        let cols = n.min(COLUMNS);
        (n.div_ceil(cols), cols)
    }
}

impl Figure for Curves<'_> {
    fn size(&self) -> (u32, u32) {
        let (rows, cols) = self.grid();
        (PANEL.0 * cols as u32, PANEL.1 * rows as u32 + 40)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let title = format!(
            "{} against {} (btfrig bench, {} grid, {} threads)",
            self.y.title(),
            match self.x {
                XAxis::Seconds => "wall time",
                XAxis::Passes => "evaluation passes",
            },
            self.report.grid.name,
            self.report.threads
        );
        let area = root.titled(&title, (FONT, 22)).map_err(|e| e.to_string())?;
        let panels = area.split_evenly(self.grid());
        for (scene, panel) in self.report.scenes.iter().zip(&panels) {
            let runs: Vec<_> = self.report.runs_of(&scene.name).collect();
            let points = |r: &super::RunReport| -> Vec<(f64, f64)> {
                r.curve
                    .iter()
                    .map(|p| (self.x.of(p), self.y.of(p)))
                    .filter(|(x, y)| x.is_finite() && y.is_finite() && *y > 0.0)
                    .collect()
            };
            let x_max = runs
                .iter()
                .flat_map(|&r| points(r))
                .map(|p| p.0)
                .fold(0.0f64, f64::max)
                .max(1e-3)
                * 1.04;
            let (y_lo, y_hi) = log_range(runs.iter().flat_map(|&r| points(r)).map(|p| p.1), 1.15);
            let mut chart = ChartBuilder::on(panel)
                .caption(
                    format!(
                        "{}: {} px x {} frames",
                        scene.name, scene.pixels, scene.frames
                    ),
                    (FONT, 17),
                )
                .margin(12)
                .x_label_area_size(42)
                .y_label_area_size(62)
                .build_cartesian_2d(
                    0.0..x_max,
                    (y_lo..y_hi)
                        .log_scale()
                        .with_key_points(log_ticks(y_lo, y_hi)),
                )
                .map_err(|e| e.to_string())?;
            chart
                .configure_mesh()
                .x_desc(self.x.label())
                .y_desc(self.y.label())
                .x_label_formatter(&|v| short(*v))
                .y_label_formatter(&|v| short(*v))
                .y_labels(40)
                .label_style((FONT, 13))
                .axis_desc_style((FONT, 14))
                .light_line_style(RGBColor(242, 242, 242))
                .draw()
                .map_err(|e| e.to_string())?;
            for (k, solver) in SOLVERS.iter().enumerate() {
                let Some(run) = runs.iter().find(|r| r.solver == solver.name()) else {
                    continue;
                };
                let colour = COLOURS[k];
                let pts = points(run);
                let mut label = solver.label().to_string();
                if run.termination == Termination::TimeLimit {
                    label.push_str(&format!(
                        ", cut at {:.0} s",
                        run.time_limit_seconds.unwrap_or(run.wall_seconds)
                    ));
                }
                chart
                    .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
                    .map_err(|e| e.to_string())?
                    .label(label)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(2))
                    });
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 2, colour.filled())))
                    .map_err(|e| e.to_string())?;
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(150, 150, 150))
                .label_font((FONT, 13))
                .draw()
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// Time to 1% against pixels x frames, log-log, with the fitted power laws.
struct Growth<'a> {
    report: &'a BenchReport,
}

impl Figure for Growth<'_> {
    fn size(&self) -> (u32, u32) {
        (900, 640)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<(), String> {
        let sizes = || {
            self.report
                .runs
                .iter()
                .map(|r| (r.pixels * r.frames) as f64)
        };
        let (x_lo, x_hi) = log_range(sizes(), 1.6);
        let (y_lo, y_hi) = log_range(self.report.runs.iter().map(|r| r.seconds_to_1pct), 1.6);
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!(
                    "Time to 1% of its own final RMS against problem size ({} grid)",
                    self.report.grid.name
                ),
                (FONT, 20),
            )
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(70)
            .build_cartesian_2d(
                (x_lo..x_hi)
                    .log_scale()
                    .with_key_points(log_ticks(x_lo, x_hi)),
                (y_lo..y_hi)
                    .log_scale()
                    .with_key_points(log_ticks(y_lo, y_hi)),
            )
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc("pixels x frames (log)")
            .y_desc("seconds to within 1% of the final RMS (log)")
            .x_label_formatter(&|v| format!("{v:.1e}"))
            .y_label_formatter(&|v| short(*v))
            .y_labels(40)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 15))
            .light_line_style(RGBColor(242, 242, 242))
            .draw()
            .map_err(|e| e.to_string())?;
        for (k, solver) in SOLVERS.iter().enumerate() {
            let Some(s) = self
                .report
                .scaling
                .iter()
                .find(|s| s.solver == solver.name())
            else {
                continue;
            };
            let colour = COLOURS[k];
            let pts: Vec<(f64, f64)> = s.law.points.iter().map(|p| (p[0], p[1])).collect();
            let shape = |p: (f64, f64)| -> DynElement<'static, DB, (f64, f64)> {
                match solver {
                    Solver::Ours => Circle::new(p, 5, colour.filled()).into_dyn(),
                    Solver::Bdcg => TriangleMarker::new(p, 6, colour.filled()).into_dyn(),
                    Solver::Alternation => Cross::new(p, 5, colour.stroke_width(2)).into_dyn(),
                }
            };
            let label = if s.law.exponent.is_finite() {
                format!(
                    "{}: t ∝ (pixels x frames)^{:.2}",
                    solver.label(),
                    s.law.exponent
                )
            } else {
                format!("{}: too few points for an exponent", solver.label())
            };
            chart
                .draw_series(pts.iter().map(|&p| shape(p)))
                .map_err(|e| e.to_string())?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], colour.stroke_width(2))
                });
            if s.law.exponent.is_finite() {
                let (lo, hi) = pts.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), p| {
                    (lo.min(p.0), hi.max(p.0))
                });
                let line = [(lo, s.law.at(lo)), (hi, s.law.at(hi))];
                chart
                    .draw_series(LineSeries::new(line, colour.stroke_width(2)))
                    .map_err(|e| e.to_string())?;
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(150, 150, 150))
            .label_font((FONT, 14))
            .draw()
            .map_err(|e| e.to_string())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::log_ticks;

    #[test]
    fn log_ticks_label_ranges_under_a_decade() {
        assert_eq!(log_ticks(1.5, 12.0), vec![1.5, 2.0, 3.0, 5.0, 7.0, 10.0]);
        let wide = log_ticks(0.1, 100.0);
        assert_eq!(wide.len(), 10, "{wide:?}");
        assert!(
            (wide[1] - 0.2).abs() < 1e-12 && (wide[9] - 100.0).abs() < 1e-9,
            "{wide:?}"
        );
    }
}
