//! The fit's options: what a user asks for ([`FitOptions`], from the CLI or as JSON from the
//! HTTP server, with [`Estimate`]), the minimisers' settings ([`Options`]) and the names of
//! the methods that run ([`Method`]). Plain data; `validate` names the bad field.

use serde::{Deserialize, Serialize};

use super::linear::MAX_BASES;
use super::FitError;
use crate::geometry::Falloff;
use crate::model::{DiffuseLaw, LobeKind};

/// A method that ran, as report.json's `solver` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Reflectance: variable projection (weights eliminated by eq 7, LM on θ).
    Varpro,
    /// Reflectance: the paper's alternation (LM on θ with the weights fixed, then eq 7).
    Alternation,
    /// Reflectance and rig calibration with the shape held: variable projection + LM on
    /// `(θ, q, t, eta)`.
    CalibrationLm,
    /// Reflectance, shape and rig calibration: variable projection + LM whose step is solved
    /// by preconditioned conjugate gradients on the sparse node system.
    LmPcg,
    /// The paper's block-diagonal preconditioned nonlinear CG over every parameter (eq 16).
    Bdcg,
}

impl Method {
    /// Its name in the CLI and report.
    pub fn name(self) -> &'static str {
        match self {
            Method::Varpro => "varpro",
            Method::Alternation => "alternation",
            Method::CalibrationLm => "calibration-lm",
            Method::LmPcg => "lm-pcg",
            Method::Bdcg => "bdcg",
        }
    }
}

/// The reflectance fit's minimiser (the user's choice; the later stages of a fit have one
/// method each).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SolverKind {
    /// Variable projection (weights eliminated, LM on θ).
    #[default]
    VarPro,
    /// The paper's alternation (LM on θ, then eq 7).
    Alternation,
}

impl SolverKind {
    /// The method it runs.
    pub fn method(self) -> Method {
        match self {
            SolverKind::VarPro => Method::Varpro,
            SolverKind::Alternation => Method::Alternation,
        }
    }

    /// Its name in the CLI and report.
    pub fn name(self) -> &'static str {
        self.method().name()
    }
}

/// A minimiser's settings; check with [`Options::validate`].
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// The reflectance minimiser.
    pub solver: SolverKind,
    /// Iterations at most (for a whole fit: one budget over all its stages).
    pub max_iterations: usize,
    /// Stop when an iteration lowers E (or is predicted to) by less than this fraction.
    pub function_tolerance: f64,
    /// Alternation: LM steps on θ per outer iteration.
    pub inner_iterations: usize,
    /// Initial LM damping (relative to the floored diagonal of `JᵀJ`).
    pub initial_damping: f64,
    /// Also stop when the next iteration's decrease, extrapolated from the last two, is below
    /// the tolerance: for stages whose tail the next stage redoes (set by the fit's strategy,
    /// not by users).
    pub extrapolated_stop: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            solver: SolverKind::VarPro,
            max_iterations: 100,
            function_tolerance: 1e-6,
            inner_iterations: 3,
            initial_damping: 1e-3,
            extrapolated_stop: false,
        }
    }
}

impl Options {
    /// Every field in range; the bad field named otherwise.
    pub fn validate(&self) -> Result<(), FitError> {
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be > 0");
        }
        if !(self.function_tolerance.is_finite() && self.function_tolerance >= 0.0) {
            return bad("function_tolerance", "must be finite and >= 0");
        }
        if self.inner_iterations == 0 {
            return bad("inner_iterations", "must be > 0");
        }
        if !(self.initial_damping.is_finite() && self.initial_damping > 0.0) {
            return bad("initial_damping", "must be finite and > 0");
        }
        Ok(())
    }

    /// The same settings with at most `n` iterations.
    pub fn with_max_iterations(&self, n: usize) -> Options {
        Options {
            max_iterations: n,
            ..self.clone()
        }
    }

    /// The shared LM loop's settings.
    pub fn lm(&self) -> super::minimize::lm::Settings {
        super::minimize::lm::Settings {
            max_iterations: self.max_iterations,
            function_tolerance: self.function_tolerance,
            initial_damping: self.initial_damping,
            extrapolate: self.extrapolated_stop,
        }
    }
}

fn bad(field: &str, why: &str) -> Result<(), FitError> {
    Err(FitError::Options {
        field: field.into(),
        why: why.into(),
    })
}

/// Which parameter groups to estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Estimate {
    /// Reflection parameters and weights (shape, lights, eta as recorded).
    Reflectance,
    /// Also the shape (distances along rays, from the range map) and the rig calibration:
    /// light positions (eq 17) and intensities per height (eq 18); see `fit::strategy`.
    Full,
    /// `full`: its shape starts from the range map or, for a session without one, from the
    /// images (`fit::start`). The default for the CLI and for a scan's fit over HTTP, so that
    /// every session's refined calibration becomes the rig's for the next one.
    #[default]
    Auto,
    /// The rig calibration with the shape held as recorded (an object of exactly known shape,
    /// e.g. a calibration target); on a noisy range map the lights absorb the shape's errors.
    Calibration,
}

/// Options of a fit, as the CLI and the HTTP server (JSON) give them.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FitOptions {
    /// Parameter groups.
    pub estimate: Estimate,
    /// The reflectance minimiser.
    pub solver: SolverKind,
    /// Iterations at most, over all stages of the fit.
    pub max_iterations: usize,
    /// Stop a stage when an iteration lowers E (or is predicted to) by less than this fraction.
    pub function_tolerance: f64,
    /// Specular bases besides the three diffuse ones (the paper's 4.2 uses 1).
    pub specular_bases: usize,
    /// The specular bases' lobes, in order: empty (the default) is eq 2's Gaussian for all, one
    /// kind is that kind for all, otherwise one per basis (a basis past the list's end takes
    /// its last entry, so `auto`'s candidates with more bases are defined too).
    pub lobes: Vec<LobeKind>,
    /// Schlick's reflectance at normal incidence of the microfacet lobes, one for all or one
    /// per basis like `lobes` (empty: 0.04, a dielectric of index 1.5, glaze or plastic; 1: no
    /// Fresnel factor).
    pub fresnel_f0: Vec<f64>,
    /// The diffuse bases' law: eq 2's Lambert, or a diffuse body under a dielectric coat
    /// (Fresnel transmittance on the light's way in).
    pub diffuse: DiffuseLaw,
    /// Plan indices of the frames to reconstruct in images (empty: three spread over the session).
    pub frames: Vec<usize>,
    /// Write the images (report.json and weights.npy are always written).
    pub images: bool,
    /// Frames held out of the fit, spread over heights and angles ([`crate::fit::holdout`]),
    /// to compare the fitted model with under their lamps (0: none).
    pub holdout: usize,
    /// The lamps' fall-off model; `None`: the one of the session's calibration in force
    /// (inverse-square unless the session says otherwise).
    pub falloff: Option<Falloff>,
    /// Exclude observations in a cast shadow of the current shape ([`crate::fit::shadows`]),
    /// re-selected after every shape round.
    pub shadows: bool,
    /// The loss of a `full` fit: least squares (`none`) or a robust loss by IRLS, one
    /// reweighting per selection round ([`crate::fit::robust`]).
    pub robust: super::robust::Loss,
    /// What a saturated sample becomes: excluded (the paper's rule) or a lower bound, a
    /// one-sided residual ([`crate::fit::censor`]).
    pub saturation: super::censor::Saturation,
    /// Whether the specular weights get their noise-scaled prior ([`crate::fit::weight_prior`]),
    /// from a fit's second round on.
    pub weight_prior: super::weight_prior::PriorUse,
    /// Instead of a count: hold out every k-th of the usable frames (`floor(N / k)` frames,
    /// spread the same way; 0: none). The calibration loop's default (`[calibration_acceptance]
    /// holdout_every`), so that a refined calibration is judged on frames the fit never saw.
    pub holdout_every: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        let solver = Options::default();
        FitOptions {
            estimate: Estimate::default(),
            solver: solver.solver,
            max_iterations: solver.max_iterations,
            function_tolerance: solver.function_tolerance,
            specular_bases: 1,
            lobes: Vec::new(),
            fresnel_f0: Vec::new(),
            diffuse: DiffuseLaw::Lambert,
            frames: Vec::new(),
            images: true,
            holdout: 0,
            falloff: None,
            shadows: true,
            robust: super::robust::Loss::None,
            saturation: super::censor::Saturation::Auto,
            weight_prior: super::weight_prior::PriorUse::On,
            holdout_every: 0,
        }
    }
}

impl FitOptions {
    /// The generic bases (section 2.2.1) with `specular` specular bases and the options' lobes.
    pub fn basis_set(&self, specular: usize) -> crate::fit::problem::BasisSet {
        crate::fit::problem::BasisSet::generic(specular)
            .with_lobes(&self.lobes, &self.fresnel_f0)
            .with_diffuse_law(self.diffuse)
    }

    /// Which frames to hold out.
    pub fn held_out(&self) -> super::holdout::HoldOut {
        use super::holdout::HoldOut;
        if self.holdout_every > 0 {
            HoldOut::Every(self.holdout_every)
        } else {
            HoldOut::Frames(self.holdout)
        }
    }

    /// The minimisers' settings.
    pub fn solver_options(&self) -> Options {
        Options {
            solver: self.solver,
            max_iterations: self.max_iterations,
            function_tolerance: self.function_tolerance,
            ..Options::default()
        }
    }

    /// A per-basis list (`field`, `len` entries) gives one value for all or one per specular
    /// basis; `auto`'s candidates have their own counts, so any length goes there.
    fn one_or_per_basis(&self, field: &str, len: usize) -> Result<(), FitError> {
        if len > 1 && self.estimate != Estimate::Auto && len != self.specular_bases {
            let why = format!(
                "names {len} values for {} specular bases: give one for all, or one per basis",
                self.specular_bases
            );
            return bad(field, &why);
        }
        Ok(())
    }

    /// Every field in range; the bad field named otherwise.
    pub fn validate(&self) -> Result<(), FitError> {
        self.solver_options().validate()?;
        if !(0..=MAX_BASES - 3).contains(&self.specular_bases) {
            return Err(FitError::Options {
                field: "specular_bases".into(),
                why: format!("must be 0..={}", MAX_BASES - 3),
            });
        }
        self.one_or_per_basis("lobes", self.lobes.len())?;
        self.one_or_per_basis("fresnel_f0", self.fresnel_f0.len())?;
        for &f0 in &self.fresnel_f0 {
            if let Err(why) = LobeKind::Ggx.with_f0(f0).validate() {
                return bad("fresnel_f0", &why);
            }
        }
        if self.holdout_every == 1 {
            return bad(
                "holdout_every",
                "must be 0 (none) or at least 2: the fit keeps at least half of the frames",
            );
        }
        if self.holdout > 0 && self.holdout_every > 0 {
            return bad(
                "holdout_every",
                "and holdout are both set: give a count (holdout) or a rate (holdout_every)",
            );
        }
        Ok(())
    }
}
