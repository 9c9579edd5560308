//! `btfrig fit` and the fit half of `btfrig demo`.

use std::path::{Path, PathBuf};

use anyhow::Context as _;

use super::progress::Progress;

/// Fits a session with the default options (the demo); returns the summary.
pub fn demo_fit(session: &Path, out: &Path) -> anyhow::Result<String> {
    use btfrig::fit::run::{Estimate, FitOptions};
    // `auto`: the model selection (`fit::select`): what the session's held-out frames support.
    let options = FitOptions {
        estimate: Estimate::Auto,
        ..FitOptions::default()
    };
    fit_with(session, out, &options)
}

/// Fits a session with `options`, a progress bar on stderr; returns the summary.
pub fn fit_with(
    session: &Path,
    out: &Path,
    options: &btfrig::fit::FitOptions,
) -> anyhow::Result<String> {
    let report = run_fit(session, out, options)?;
    Ok(summary(&report, out))
}

/// Run `fit_session` with a progress bar; Ctrl-C stops it cleanly (its report says so).
fn run_fit(
    session: &Path,
    out: &Path,
    options: &btfrig::fit::FitOptions,
) -> anyhow::Result<btfrig::fit::report::Report> {
    use btfrig::fit::run::FitProgress;
    use btfrig::fit::FitError;
    use btfrig::relight::holdout::fit_with_holdout;
    use btfrig::relight::RelightError;
    let max = options.max_iterations as u64;
    let bar = Progress::new("fit", max);
    let progress = |p: &FitProgress| {
        let message = format!(
            "iteration {}/{max}, rms {:.4}, {:.1} s",
            p.iteration, p.rms, p.seconds
        );
        bar.update((p.iteration as u64).min(max), max, &message, None)
    };
    let cancel = super::signals::cancel_on_signal();
    let result = fit_with_holdout(session, out, options, &progress, &cancel);
    bar.finish();
    let report = result
        .map_err(|e| match e {
            // Name the flag, not the library's field.
            RelightError::Fit(FitError::Options { field, why }) if field == "holdout" => {
                anyhow::anyhow!("--holdout {why}")
            }
            e => anyhow::Error::new(e),
        })
        .with_context(|| format!("fitting {}", session.display()))?;
    if report.termination == btfrig::fit::Termination::Cancelled {
        anyhow::bail!(
            "fit cancelled after {} iterations (rms {:.3}); {} holds the last accepted iterate",
            report.iterations,
            report.rms,
            out.join("report.json").display()
        );
    }
    Ok(report)
}

/// `--estimate auto`'s candidates as a table, and its choice.
fn selection_table(m: &btfrig::fit::select::ModelSelection) -> String {
    let mut text = format!(
        "model selection ({} frames held out of the candidates, tolerance {:.0}%, {:.1} s):\n  \
         #  stage   {:<36} spec  {:<50} held-out   params     rms    secs\n",
        m.held_out_frames.len(),
        m.tolerance * 100.0,
        m.seconds,
        "groups",
        "terms"
    );
    for (i, c) in m.candidates.iter().enumerate() {
        let groups: Vec<&str> = c
            .groups
            .iter()
            .copied()
            .filter(|g| !matches!(*g, "reflection" | "weights"))
            .collect();
        let groups = if groups.is_empty() {
            "reflectance".to_string()
        } else {
            groups.join(",")
        };
        let mark = if m.chosen.index == Some(i) { '*' } else { ' ' };
        text.push_str(&format!(
            "{mark}{i:>2}  {:<7} {:<36} {:>4}  {:<50} {:>8} {:>8} {:>7.3} {:>7.1}\n",
            c.stage,
            groups,
            c.specular_bases,
            c.terms.join(","),
            c.heldout_rms.map_or("-".into(), |r| format!("{r:.3}")),
            c.parameters,
            c.rms,
            c.seconds
        ));
    }
    text.push_str(&format!("chosen: {}\n", m.chosen.why));
    text
}

/// The lines `btfrig fit` and `btfrig demo` print about a report.
fn summary(report: &btfrig::fit::report::Report, out: &Path) -> String {
    let mut text = format!(
        "fit ({}): {} frames, {} pixels, {} parameters, {} residuals; rms {:.3} -> {:.3} in {} \
         iterations, {:.1} s\n",
        report.solver,
        report.frames,
        report.counts.pixels,
        report.parameters,
        report.residuals,
        report.rms_initial,
        report.rms,
        report.iterations,
        report.wall_seconds
    );
    if let Some(m) = &report.model_selection {
        text.push_str(&selection_table(m));
    }
    let lobes: Vec<String> = report
        .bases
        .iter()
        .enumerate()
        .filter(|(_, b)| b.s != [0.0; 3])
        .map(|(m, b)| {
            format!(
                "basis {m}: {} rho {:.2} (roughness a {:.3}), s [{:.2}, {:.2}, {:.2}]",
                b.lobe.name(),
                b.rho,
                (-1.0 / b.rho).sqrt(),
                b.s[0],
                b.s[1],
                b.s[2]
            )
        })
        .collect();
    if !lobes.is_empty() {
        let law = report
            .bases
            .iter()
            .find(|b| b.d != [0.0; 3])
            .map_or("none", |b| b.diffuse_law.name());
        text.push_str(&format!(
            "specular lobes: {}; diffuse law: {law}\n",
            lobes.join("; ")
        ));
    }
    if let Some(before) = report.rms_reflectance_only {
        let c = &report.calibration;
        text.push_str(&format!(
            "rig calibration fitted: rms {before:.3} with the lights as commanded -> {:.3}; \
             q {:?} t {:?} eta {:?}\n",
            report.rms, c.q, c.t, c.eta
        ));
    }
    if let Some(t) = &report.truth {
        text.push_str(&format!(
            "vs truth: worst light {:.3} mm, worst eta {:.5}, median normal {:.3} deg\n",
            t.light_position_error_mm_max, t.eta_error_max, t.normal_error_deg_median
        ));
        if let Some(s) = &t.shape {
            text.push_str(&format!(
                "vs truth: shape: median normal error {:.3} -> {:.3} deg (p90 {:.3}), median \
                 distance error {:.3} -> {:.3} mm, rim {:.3} -> {:.3} mm ({} rim nodes)\n",
                s.normal_error_deg_median_initial,
                s.normal_error_deg_median,
                s.normal_error_deg_p90,
                s.distance_error_mm_median_initial,
                s.distance_error_mm_median,
                s.rim_distance_error_mm_median_initial,
                s.rim_distance_error_mm_median,
                s.rim_nodes
            ));
        }
        text.push_str(&format!(
            "vs truth: rms at truth {:.3} (final/truth {:.4}), rho error {:?}, s error {:?}, \
             median albedo error {:.4}, specular image error {:.3} of its rms\n",
            t.rms_at_truth,
            t.rms_ratio,
            t.rho_relative_error,
            t.s_relative_error,
            t.albedo_relative_error_median,
            t.specular_image_relative_error
        ));
    }
    if let Some(p) = &report.weight_prior {
        let bases: Vec<String> = p
            .bases
            .iter()
            .map(|b| {
                format!(
                    "basis {}: mean {:.3}, spread {:.3}, {} pixels",
                    b.basis, b.mean, b.spread, b.binding
                )
            })
            .collect();
        text.push_str(&format!(
            "specular weights' prior (noise {:.3}): binds at {} of {} pixels ({}); report.json \
             weight_prior lists them\n",
            p.sigma,
            p.binding_pixels,
            report.counts.pixels,
            bases.join("; ")
        ));
    }
    let outliers = &report.weight_outliers;
    if outliers.count > 0 {
        text.push_str(&format!(
            "{} pixels flagged ({}); report.json weight_outliers lists them\n",
            outliers.count, outliers.rule
        ));
    }
    if let Some(h) = &report.holdout {
        let rms = |r: Option<f64>| r.map_or("-".to_string(), |x| format!("{x:.3}"));
        let frames: Vec<String> = h
            .frames
            .iter()
            .map(|f| format!("{} {}", f.index, rms(f.rms)))
            .collect();
        text.push_str(&format!(
            "held out {} frames: rms {} over {} observations (frame rms: {}); comparisons in {}\n",
            h.frames.len(),
            rms(h.rms),
            h.observations,
            frames.join(", "),
            out.join("holdout").display()
        ));
        if h.rms_refined.is_some() {
            text.push_str(&format!(
                "held-out rms with the lights as commanded {} -> as refined {} (over the same \
                 {} observations)\n",
                rms(h.rms_as_commanded),
                rms(h.rms_refined),
                h.paired_observations
            ));
        }
    }
    if let Some(se) = &report.calibration_standard_error {
        match (se.light_position_mm_max, &se.undetermined) {
            (Some(max), _) => text.push_str(&format!(
                "lamp positions' standard error: up to {max:.3} mm (median {:.3} mm)\n",
                se.light_position_mm_median.unwrap_or(f64::NAN)
            )),
            (None, Some(why)) => text.push_str(&format!("lamp positions: {why}\n")),
            (None, None) => {}
        }
    }
    if !report.skipped_frames.is_empty() {
        text.push_str(&format!(
            "skipped {} frames flagged as occluded (see the warnings)\n",
            report.skipped_frames.len()
        ));
    }
    for w in &report.warnings {
        text.push_str(&format!("warning: {w}\n"));
    }
    text.push_str(&format!("wrote {}", out.join("report.json").display()));
    if !report.images.is_empty() {
        text.push_str(&format!(
            " and {} images in {}",
            report.images.len(),
            out.join("images").display()
        ));
    }
    text
}

/// Arguments of `btfrig fit`.
#[derive(Debug, clap::Args)]
pub struct FitArgs {
    /// The session directory (docs/session-format.md).
    pub session: PathBuf,
    /// Output directory (created if needed).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    #[command(flatten)]
    pub options: FitOptionArgs,
    /// Append the fit's refined calibration to this state directory's history (the calibration
    /// the next `capture --state-dir` / `serve` uses; see `btfrig calibration`): in force only
    /// when it predicts the held-out frames better than the lights as commanded and stays
    /// within the plausibility bounds, else stored as rejected. Without --holdout or
    /// --holdout-every, every k-th frame is held out (`[calibration_acceptance] holdout_every`).
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// With --state-dir: the config whose `[calibration_acceptance]` judges the calibration
    /// (the embedded default if absent).
    #[arg(long, value_name = "FILE", requires = "state_dir")]
    pub config: Option<PathBuf>,
}

/// The fit's options, shared by `btfrig fit` and `btfrig replay --out`.
#[derive(Debug, clap::Args)]
pub struct FitOptionArgs {
    /// Parameter groups: `full` fits reflectance, shape (a distance along every pixel's ray,
    /// starting from the range map) and the rig calibration (q, t, eta) together; `reflectance`
    /// holds shape and lights as recorded; `calibration` fits the rig calibration with the
    /// shape held (for an object of exactly known shape); `auto` (the default) chooses the
    /// parameter groups, the number of specular bases (0 to 3; `--specular-bases` is then
    /// ignored), the fall-off law (unless `--falloff` names one) and the saturation rule by
    /// fitting candidates without every fifth frame and keeping the simplest that predicts
    /// those frames within 1% of the best, then fits it on every frame; report.json
    /// `model_selection` lists the candidates (docs/estimator.md, "Model selection"). The
    /// shape starts from the session's range map or, without `range.npy`, from the images
    /// (photometric stereo; docs/session-format.md).
    #[arg(long, value_enum, default_value = "auto")]
    pub estimate: EstimateArg,
    /// The minimiser.
    #[arg(long, value_enum, default_value = "varpro")]
    pub solver: SolverArg,
    /// Iterations at most, over all stages of the fit (the reflectance start and every
    /// selection round share one budget).
    #[arg(long, value_name = "N")]
    pub max_iterations: Option<usize>,
    /// Stop when an iteration lowers the objective by less than this fraction (predicted or
    /// achieved). Smaller is more exact and slower; 1e-6 reaches the noise floor on the
    /// scenes in docs/estimator.md.
    #[arg(long, value_name = "F")]
    pub function_tolerance: Option<f64>,
    /// Specular bases besides the three diffuse ones.
    #[arg(long, default_value_t = 1)]
    pub specular_bases: usize,
    /// The specular lobe: `gaussian` is the paper's eq 2, `s exp(rho alpha^2) / cos gamma`;
    /// `ggx` and `beckmann` are Cook-Torrance microfacet lobes (that distribution, Schlick's
    /// Fresnel, Smith masking) with roughness `a^2 = -1/rho`, normalised so that `s` is still
    /// the highlight's peak colour. One kind for every specular basis, or a comma-separated
    /// kind per basis (`--lobe ggx,gaussian`). docs/estimator.md, "Microfacet lobes".
    #[arg(long, value_enum, value_delimiter = ',', default_value = "gaussian")]
    pub lobe: Vec<LobeArg>,
    /// Schlick's reflectance at normal incidence of the microfacet lobes: 0.04 for a
    /// dielectric of index 1.5 (glaze, plastic), 0.5-0.95 for a metal, 1 for no Fresnel
    /// factor. One for all, or one per specular basis like `--lobe` (`--fresnel-f0 0.04,0.6`).
    #[arg(long, value_name = "F0", value_delimiter = ',', default_value = "0.04")]
    pub fresnel_f0: Vec<f64>,
    /// The diffuse term: `lambert` is the paper's eq 2, `d cos beta`; `fresnel` is a diffuse
    /// body under a dielectric coat (a glaze, a varnish, plastic), whose light enters through
    /// the coat's Fresnel transmittance, `d cos beta (1 - (1 - cos beta)^5)` (Schlick's): a
    /// third darker at grazing light, where Lambert would pull the lamps to explain it.
    #[arg(long, value_enum, default_value = "lambert")]
    pub diffuse: DiffuseArg,
    /// Skip the images.
    #[arg(long)]
    pub no_images: bool,
    /// Hold K frames out of the fit, spread over the lamp heights and angles, and compare the
    /// fitted model with each under its lamp: `holdout/frame-NNN.png` (measured | rendered |
    /// difference) and report.json's `holdout` (at most half of the frames).
    #[arg(long, value_name = "K", conflicts_with = "holdout_every")]
    pub holdout: Option<usize>,
    /// Hold every K-th frame out instead (floor(N / K) frames, spread the same way); a fit
    /// that estimates the calibration also compares the lights as commanded and as refined on
    /// them (report.json `holdout.rms_as_commanded`, `holdout.rms_refined`).
    #[arg(long, value_name = "K")]
    pub holdout_every: Option<usize>,
    /// How the lamps' light falls off with distance: `inverse-square` (a point lamp, as real
    /// bulbs are) or `none` (the paper's eq 18: constant over the sweep). Default: the model
    /// of the session's calibration in force, which is inverse-square unless the session was
    /// made with `synth --falloff none`.
    #[arg(long, value_enum)]
    pub falloff: Option<FalloffArg>,
    /// Keep observations whose lamp the object itself hides (by default they are excluded,
    /// re-tested on the fitted shape after every round).
    #[arg(long)]
    pub no_shadows: bool,
    /// A robust loss against what the model still lacks (inter-reflection, the soft edges of
    /// shadows, lobes the bases do not contain), by IRLS: each selection round after the first
    /// weighs every observation by its residual at the last round's end, at a scale estimated
    /// from the data. `huber` grows linearly past 2.8 sigma; `cauchy` lets far outliers count
    /// for almost nothing. Costs one to three more shape rounds. `estimate full` only.
    #[arg(long, value_enum, default_value = "none")]
    pub robust: RobustArg,
    /// What a saturated sample becomes. `exclude` leaves it out (the paper's rule: on a glossy
    /// object the highlights then come out too dark); `censored` keeps it as a lower bound, a
    /// one-sided residual that counts only while the model is below the saturation level
    /// (re-selected after every round). A bracketed capture (`[camera] exposures_s`) needs
    /// neither for the samples one of its exposures has unsaturated. `auto` (the default):
    /// under `--estimate auto`, whichever of the two predicts the held-out frames better;
    /// `exclude` under any other estimate.
    #[arg(long, value_enum, default_value = "auto")]
    pub saturation: SaturationArg,
    /// A prior on the specular weights, scaled by the fit's own noise: where a pixel's samples
    /// say less about its specular weight than the object's best-determined pixels do, the
    /// weight is pulled towards their median instead of fitting noise or floating above the
    /// bounds of a clipped highlight (report.json `weight_prior` counts and lists those
    /// pixels). Built from each round's end for the next, so a one-round fit (`--estimate
    /// reflectance` without censored samples) has none. `off`: eq 7 alone, as in the paper.
    #[arg(long, value_enum, default_value = "on")]
    pub weight_prior: WeightPriorArg,
}

impl FitOptionArgs {
    /// The library's options.
    pub fn to_options(&self) -> btfrig::fit::run::FitOptions {
        use btfrig::fit::run::{Estimate, FitOptions};
        use btfrig::fit::SolverKind;
        let mut options = FitOptions {
            estimate: match self.estimate {
                EstimateArg::Reflectance => Estimate::Reflectance,
                EstimateArg::Full => Estimate::Full,
                EstimateArg::Auto => Estimate::Auto,
                EstimateArg::Calibration => Estimate::Calibration,
            },
            solver: match self.solver {
                SolverArg::Varpro => SolverKind::VarPro,
                SolverArg::Alternation => SolverKind::Alternation,
            },
            specular_bases: self.specular_bases,
            lobes: self.lobe.iter().map(|l| l.kind()).collect(),
            fresnel_f0: self.fresnel_f0.clone(),
            diffuse: self.diffuse.law(),
            images: !self.no_images,
            holdout: self.holdout.unwrap_or(0),
            holdout_every: self.holdout_every.unwrap_or(0),
            falloff: self.falloff.map(FalloffArg::model),
            shadows: !self.no_shadows,
            robust: match self.robust {
                RobustArg::None => btfrig::fit::robust::Loss::None,
                RobustArg::Huber => btfrig::fit::robust::Loss::Huber,
                RobustArg::Cauchy => btfrig::fit::robust::Loss::Cauchy,
            },
            saturation: match self.saturation {
                SaturationArg::Auto => btfrig::fit::censor::Saturation::Auto,
                SaturationArg::Exclude => btfrig::fit::censor::Saturation::Exclude,
                SaturationArg::Censored => btfrig::fit::censor::Saturation::Censored,
            },
            weight_prior: match self.weight_prior {
                WeightPriorArg::On => btfrig::fit::weight_prior::PriorUse::On,
                WeightPriorArg::Off => btfrig::fit::weight_prior::PriorUse::Off,
            },
            ..FitOptions::default()
        };
        if let Some(n) = self.max_iterations {
            options.max_iterations = n;
        }
        if let Some(f) = self.function_tolerance {
            options.function_tolerance = f;
        }
        options
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum EstimateArg {
    Reflectance,
    Full,
    Auto,
    Calibration,
}

/// `--lobe`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum LobeArg {
    Gaussian,
    Beckmann,
    Ggx,
}

impl LobeArg {
    /// The library's kind.
    pub fn kind(self) -> btfrig::model::LobeKind {
        use btfrig::model::LobeKind;
        match self {
            LobeArg::Gaussian => LobeKind::Gaussian,
            LobeArg::Beckmann => LobeKind::Beckmann,
            LobeArg::Ggx => LobeKind::Ggx,
        }
    }
}

/// `--diffuse`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum DiffuseArg {
    Lambert,
    Fresnel,
}

impl DiffuseArg {
    /// The library's law.
    pub fn law(self) -> btfrig::model::DiffuseLaw {
        match self {
            DiffuseArg::Lambert => btfrig::model::DiffuseLaw::Lambert,
            DiffuseArg::Fresnel => btfrig::model::DiffuseLaw::Fresnel,
        }
    }
}

/// `--robust`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum RobustArg {
    None,
    Huber,
    Cauchy,
}

/// `--saturation`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SaturationArg {
    Auto,
    Exclude,
    Censored,
}

/// `--weight-prior`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum WeightPriorArg {
    On,
    Off,
}

/// `--falloff`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FalloffArg {
    InverseSquare,
    None,
}

impl FalloffArg {
    /// The model it names.
    pub fn model(self) -> btfrig::geometry::Falloff {
        match self {
            FalloffArg::InverseSquare => btfrig::geometry::Falloff::InverseSquare,
            FalloffArg::None => btfrig::geometry::Falloff::None,
        }
    }
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SolverArg {
    Varpro,
    Alternation,
}

/// `btfrig fit`: fit, print a summary, progress on stderr.
pub fn fit(args: FitArgs) -> anyhow::Result<()> {
    let mut options = args.options.to_options();
    let acceptance = match &args.state_dir {
        Some(_) => {
            Some(super::calibration::load_config(args.config.as_deref())?.calibration_acceptance)
        }
        None => None,
    };
    // The calibration loop judges a refined calibration on frames the fit never saw.
    let asked = args.options.holdout.is_some() || args.options.holdout_every.is_some();
    if let (Some(a), false) = (&acceptance, asked) {
        if options.estimate != btfrig::fit::Estimate::Reflectance {
            options.holdout_every = a.holdout_every;
        }
    }
    let report = run_fit(&args.session, &args.out, &options)?;
    let mut text = summary(&report, &args.out);
    if let (Some(state), Some(a)) = (&args.state_dir, &acceptance) {
        let bounds = a.into();
        match super::calibration::record(state, &args.session, &args.out, &bounds)? {
            Some(r) if r.accepted() => {
                text.push_str(&format!("\ncalibration history entry #{} in force", r.seq))
            }
            // The fit's outputs are written; only its calibration is refused.
            Some(r) => text.push_str(&format!(
                "\ncalibration history entry #{} REJECTED, the calibration in force is \
                 unchanged:\n{}",
                r.seq,
                r.reasons
                    .iter()
                    .map(|w| format!("  - {w}"))
                    .collect::<Vec<_>>()
                    .join("\n")
            )),
            None => text.push_str("\ncalibration unchanged (the fit held the lights)"),
        }
    }
    crate::write_stdout(&format!("{text}\n"))
}
