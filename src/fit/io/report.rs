//! `report.json`: what a fit estimated, how well, and how fast (the keys of ../shared/DESIGN.md
//! plus counts and truth comparison). The types serialise to exactly the file's content.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::load::SkippedFrame;
use super::truth::TruthReport;
use crate::fit::minimize::{IterationRecord, Termination};
use crate::fit::observations::Counts;
use crate::fit::options::Estimate;
use crate::fit::problem::{BasisSet, CalibrationErrors};
use crate::fit::FitError;
use crate::geometry::Calibration;
use crate::model::{DiffuseLaw, Lobe};

/// One basis as reported.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BasisReport {
    /// Diffuse colour `d_m`.
    pub d: [f64; 3],
    /// Specular colour `s_m`.
    pub s: [f64; 3],
    /// Roughness `rho_m` (meaningless when `s = 0`).
    pub rho: f64,
    /// The lobe: `"gaussian"` (eq 2), or `{"beckmann": {"f0": ..}}` / `{"ggx": {"f0": ..}}`.
    pub lobe: Lobe,
    /// The diffuse term's law: `"lambert"` (eq 2) or `"fresnel"` (under a dielectric coat).
    pub diffuse_law: DiffuseLaw,
}

/// The content of `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// The session directory fitted.
    pub session: String,
    /// The method of the fit's last stage: `varpro` or `alternation` (reflectance),
    /// `calibration-lm` (calibration), `lm-pcg` (full).
    pub solver: &'static str,
    /// The parameter groups that were free.
    pub estimate: Vec<&'static str>,
    /// What was asked for (`auto` runs as `full`).
    pub estimate_requested: Estimate,
    /// Anything the user should know (fallbacks, skipped frames).
    pub warnings: Vec<String>,
    /// Why the fit stopped (`Cancelled`: the last accepted iterate, written on request).
    pub termination: Termination,
    /// The cause of the termination in words.
    pub termination_message: String,
    /// Free parameters: θ plus one weight per basis and pixel.
    pub parameters: usize,
    /// Residuals: 3 per observation.
    pub residuals: usize,
    /// RMS (8-bit) at the start: initial θ, weights by eq 7.
    pub rms_initial: f64,
    /// Final RMS, `sqrt(E / residuals)`.
    pub rms: f64,
    /// `estimate full`: the RMS of the reflectance fit with the lights as commanded (the
    /// paper's 18.2 beside its 7.7); absent for a reflectance fit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rms_reflectance_only: Option<f64>,
    /// Wall time of the whole fit (load, solve, outputs).
    pub wall_seconds: f64,
    /// Of which loading the session.
    pub load_seconds: f64,
    /// Of which the solve.
    pub solve_seconds: f64,
    /// Outer iterations.
    pub iterations: usize,
    /// Passes over all observations.
    pub passes: usize,
    /// `(iteration, seconds, rms)` per iteration, seconds since the solve began.
    pub history: Vec<IterationRecord>,
    /// The fitted bases (in the solver's gauge).
    pub bases: Vec<BasisReport>,
    /// The calibration the fit ends with: the fitted `{q, t, eta}` for `estimate full` (the
    /// value the calibration loop and the server store), else the one in force.
    pub calibration: Calibration,
    /// The calibration in force at capture (the start of the fit).
    pub calibration_in_force: Calibration,
    /// `estimate full`: the height whose `eta` is held (intensity gauge, see `fit::gauge`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub eta_reference_height: Option<usize>,
    /// Frames used.
    pub frames: usize,
    /// Frames used per lamp height (the calibration loop needs at least two heights).
    pub frames_per_height: [usize; crate::geometry::calibration::HEIGHTS],
    /// Pixels and observations kept and excluded.
    pub counts: Counts,
    /// Pixels where eq 7 held a weight (a basis with no signal there).
    pub held_pixels: usize,
    /// Pixels where eq 7 was regularised (rank-deficient or a weak basis).
    pub regularised_pixels: usize,
    /// Images written, relative to the output directory.
    pub images: Vec<String>,
    /// Comparison with the ground truth (synthetic sessions).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<TruthReport>,
    /// A fit that estimated the rig calibration: how well the data determine it (the
    /// calibration loop bounds `light_position_mm_max`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_standard_error: Option<CalibrationStandardError>,
    /// Frames not fitted because an occlusion flag marks them, each with its flags.
    pub skipped_frames: Vec<SkippedFrame>,
    /// The exposures the session recorded per position (seconds; the first is the reference
    /// exposure, whose scale the fit works in; every unsaturated one is fused); empty when the
    /// session records none.
    pub exposures_s: Vec<f64>,
    /// `--holdout K`: the frames kept out of the fit and, once compared
    /// ([`crate::relight::holdout`]), the fitted model's error under their lamps.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub holdout: Option<Holdout>,
    /// A session without a range map: how the shape was started from the images.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub initial_shape: Option<crate::fit::start::Start>,
    /// `--robust huber|cauchy`: the loss, its last scale and reweighting.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robust: Option<crate::fit::strategy::RobustFit>,
    /// A robust fit: the robust objective's RMS (`rms` is then without the IRLS weights; over
    /// fused exposures it is always noise-weighted, in one reference exposure's 8-bit units).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rms_weighted: Option<f64>,
    /// Pixels whose specular weight stands out from its neighbourhood's ([`crate::fit::sanity`]).
    pub weight_outliers: crate::fit::sanity::WeightOutliers,
    /// The specular weights' noise-scaled prior at the fit's end (`--weight-prior`,
    /// [`crate::fit::weight_prior`]): per basis its mean, spread and strength, and the pixels where it
    /// binds; absent when the fit used none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weight_prior: Option<crate::fit::weight_prior::PriorReport>,
    /// `--estimate auto`: the candidates, their held-out RMS, and which was fitted on every
    /// frame and why ([`crate::fit::select`]); `null` for any other estimate.
    pub model_selection: Option<crate::fit::select::ModelSelection>,
    /// `--saturation censored` with saturated samples: how the re-selection of the censored
    /// channels ended.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub censoring: Option<crate::fit::strategy::CensorFit>,
}

/// `report.json`'s `calibration_standard_error` (see `fit::problem::covariance`): standard
/// errors given the fitted shape, or why the data do not determine the calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationStandardError {
    /// The largest standard error of a fitted lamp position (mm); `null`: undetermined.
    pub light_position_mm_max: Option<f64>,
    /// Their median (mm).
    pub light_position_mm_median: Option<f64>,
    /// Of the translation `t`, per axis (mm).
    pub t_mm: Option<[f64; 3]>,
    /// Of each height's `eta` (`null`: held or unused).
    pub eta: Option<[Option<f64>; crate::geometry::calibration::HEIGHTS]>,
    /// The residual standard deviation per channel the errors scale with (8-bit units).
    pub sigma: Option<f64>,
    /// Why there are no standard errors (the normal matrix is singular: the data do not
    /// place the lamps).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub undetermined: Option<String>,
}

impl CalibrationStandardError {
    /// The report of `e`.
    pub fn of(e: &CalibrationErrors) -> Self {
        let mut se = e.light_se_mm.clone();
        se.sort_by(f64::total_cmp);
        Self {
            light_position_mm_max: se.last().copied(),
            light_position_mm_median: (!se.is_empty()).then(|| se[se.len() / 2]),
            t_mm: Some(e.t_se_mm),
            eta: Some(e.eta_se),
            sigma: Some(e.sigma),
            undetermined: None,
        }
    }

    /// No standard errors, because of `why`.
    pub fn undetermined(why: String) -> Self {
        Self {
            light_position_mm_max: None,
            light_position_mm_median: None,
            t_mm: None,
            eta: None,
            sigma: None,
            undetermined: Some(why),
        }
    }
}

/// `report.json`'s `holdout`: the held-out relighting error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Holdout {
    /// The frames held out, in session order.
    pub frames: Vec<HeldOutFrame>,
    /// `holdout_every`: one frame in this many was held out (absent: a count was asked for).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every: Option<usize>,
    /// RMS over all their compared observations, `sqrt(sum r^2 / (3 n))` (8-bit units);
    /// `null` until compared (a cancelled fit is not).
    pub rms: Option<f64>,
    /// Observations compared over all held-out frames.
    pub observations: usize,
    /// A fit that estimated the calibration: the held-out RMS of the reflectance-only model
    /// with the lights as commanded (`rms_reflectance_only`'s model) ...
    #[serde(default)]
    pub rms_as_commanded: Option<f64>,
    /// ... and of the final model with the lights as refined, over the same observations
    /// (`paired_observations`: fitted by both models, usable under both models' lamps,
    /// unsaturated). The calibration loop keeps a refined calibration only when this is the
    /// lower one.
    #[serde(default)]
    pub rms_refined: Option<f64>,
    /// Observations in that paired comparison.
    #[serde(default)]
    pub paired_observations: usize,
}

/// One held-out frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldOutFrame {
    /// Plan index.
    pub index: usize,
    /// Lamp height index.
    pub height: usize,
    /// Commanded rig angle (degrees), when recorded.
    pub angle_deg: Option<f64>,
    /// The frame's file in the session.
    pub file: String,
    /// RMS of the rendering under its lamp as fitted against the frame (docs/render.md);
    /// `null` until compared, or when no fitted pixel is usable under its lamp.
    pub rms: Option<f64>,
    /// Observations compared.
    pub observations: usize,
    /// measured | rendered | difference, relative to the fit directory (`holdout/frame-NNN.png`).
    pub image: Option<String>,
}

/// The bases of `set` as reported.
pub fn bases_of(set: &BasisSet) -> Vec<BasisReport> {
    set.bases
        .iter()
        .map(|b| BasisReport {
            d: b.diffuse.into(),
            s: b.specular.into(),
            rho: b.rho,
            lobe: b.lobe,
            diffuse_law: b.diffuse_law,
        })
        .collect()
}

/// Write `report` as `dir/report.json` (atomically).
pub fn write(report: &Report, dir: &Path) -> Result<(), FitError> {
    let path = dir.join("report.json");
    let mut text = serde_json::to_string_pretty(report).map_err(|e| FitError::File {
        path: path.clone(),
        why: e.to_string(),
    })?;
    text.push('\n');
    crate::session::atomic::write_atomic(&path, text.as_bytes())
        .map_err(|source| FitError::Io { path, source })
}
