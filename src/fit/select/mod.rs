//! `--estimate auto`: fit only what the scene needs, chosen on frames the candidates never saw.
//!
//! Every [`SELECT_EVERY`]-th frame (spread over heights and angles, [`holdout::choose`]) is
//! kept out of the candidates' fits; each candidate predicts those frames' samples with its own
//! bases, weights, shape and lights, and the simplest candidate whose
//! held-out RMS is within [`TOLERANCE`] of the best wins. "Simplest": fewest parameters, then
//! fewest terms beyond the session's own (another fall-off, censored samples), then the lower
//! BIC of its own fit (`n ln(E/n) + k ln n`). Three stages, each from the previous one's
//! choice:
//!
//! 1. **Groups**: `reflectance` (shape and lights as recorded), `calibration` (light positions
//!    and intensities, shape held) and `full` (also the shape), at `--specular-bases`, the
//!    session's fall-off and exclusion. Bases screened under lights 2 cm off would choose for
//!    the calibration error, so the geometry comes first.
//! 2. **Bases** (a screen: reflectance fits with the winner's shape and lights held): 0, 1,
//!    2, ... specular bases, stopping when one more improves the held-out RMS by less than the
//!    tolerance (at most [`MAX_SPECULAR`]).
//! 3. **Terms** (the same screen): the other fall-off law (inverse-square or none), unless
//!    `--falloff` names one; with saturated samples and `--saturation auto`, censored bounds
//!    instead of exclusion. (The screen holds lights fitted under the session's law, which
//!    favours it; a law that is clearly wrong still shows.) Last, unless `--lobe` or
//!    `--diffuse` names one, the coated glaze of a physically based renderer (a GGX lobe and
//!    the coat's diffuse law, docs/estimator.md, "Where the model leaves the paper"): screened
//!    (a veto: skipped beyond [`COAT_SCREEN`]), then fitted with the winning groups from the
//!    winner's geometry, because the coat
//!    moves the lamps (with saturated samples excluded: censoring's re-targeting rounds would
//!    double its cost). When it wins, the bases are counted again, screened in its geometry:
//!    under eq 2's model extra lobes stand in for the coat.
//!
//! The winning groups with the screen's bases and terms are then fitted again on every frame,
//! a `full` fit from where its candidate ended ([`WarmStart`]). Candidates are compared on the
//! held-out samples of interior pixels (central normals: a `full` fit drops the rim) that every
//! one of them predicts with determined weights under a usable geometry and outside its cast
//! shadows; a held-out sample saturated in its frame counts as its one-sided residual
//! `min(0, m - bound)` when the session keeps bounds ([`score`]). Cast shadows and the robust
//! loss are not candidates: they follow the options (docs/estimator.md, "Model selection").
//! Pure: no I/O.

use serde::Serialize;
use std::time::Instant;

use super::censor::Saturation;
use super::holdout::{self, Candidate as Frame};
use super::minimize::{Control, Observer, Recorder, Termination};
use super::observations::{retain_usable, with_geometry, Observations, ShapeMaps};
use super::options::{Estimate, FitOptions};
use super::problem::CalibrationProblem;
use super::robust::Loss;
use super::strategy::{self, Fitted, Input, WarmStart};
use super::weight_prior::PriorUse;
use super::FitError;
use crate::geometry::{Calibration, Falloff};
use crate::model::{DiffuseLaw, LobeKind};
use score::{bic, common_rms, heldout_errors, pick, why};

/// One frame in this many is held out of the candidates' fits.
pub const SELECT_EVERY: usize = 5;
/// Sessions with fewer usable frames are fitted `full` without a selection (two held-out
/// frames are too few to tell models apart).
pub const MIN_FRAMES: usize = 2 * SELECT_EVERY;
/// A candidate within this fraction of the best held-out RMS counts as good as the best. The
/// held-out RMS of ~10^5 residuals has a sampling error near 0.3%; 1% is a difference a
/// person would see in a difference image.
pub const TOLERANCE: f64 = 0.01;
/// The relative decrease at which a candidate's fit stops (the final fit keeps the options'):
/// what a candidate is for is its held-out RMS to about 1%, and the tail of a fit buys 1e-4
/// of its RMS.
pub const CANDIDATE_TOLERANCE: f64 = 1e-4;
/// The most specular bases the screen tries.
pub const MAX_SPECULAR: usize = 3;
/// The coated glaze is fitted with the winning groups only when its screen in the winner's
/// geometry predicts the held-out frames within this factor of the best screen's RMS
/// (measured: 1.09 on the coated synthetic glaze and 1.18 on the Mitsuba vase, where the coat
/// wins fitted; 3.10 on the small vase and 2.09 on the two-glaze scene, where it loses).
pub const COAT_SCREEN: f64 = 1.5;

/// report.json `model_selection`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelSelection {
    /// The candidate fitted on every frame, and why.
    pub chosen: Chosen,
    /// [`TOLERANCE`].
    pub tolerance: f64,
    /// Plan indices of the frames held out of the candidates (not of the final fit).
    pub held_out_frames: Vec<usize>,
    /// Every candidate, in the order fitted.
    pub candidates: Vec<CandidateReport>,
    /// Wall time of the candidates (the final fit not included).
    pub seconds: f64,
}

/// The chosen candidate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Chosen {
    /// Index into `candidates` (`None`: no selection was made, see `why`).
    pub index: Option<usize>,
    /// Its free parameter groups.
    pub groups: Vec<&'static str>,
    /// The estimate they are.
    pub estimate: Estimate,
    /// Its specular bases.
    pub specular_bases: usize,
    /// Its model terms.
    pub terms: Vec<String>,
    /// Why, in a sentence.
    pub why: String,
}

/// One candidate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateReport {
    /// `groups`, `bases` or `terms` (a second `bases` stage, in the coat's geometry, when the
    /// coated glaze wins).
    pub stage: &'static str,
    /// Its free parameter groups.
    pub groups: Vec<&'static str>,
    /// Specular bases.
    pub specular_bases: usize,
    /// Model terms: `falloff:<law>`, `saturation:<rule>`, `shadows`, `robust:<loss>`.
    pub terms: Vec<String>,
    /// RMS over the held-out samples the candidates of its stage all predict (8-bit units).
    pub heldout_rms: Option<f64>,
    /// Those samples.
    pub heldout_observations: usize,
    /// Free parameters of its fit.
    pub parameters: usize,
    /// Its fit's RMS (over the frames it fitted).
    pub rms: f64,
    /// `n ln(E/n) + k ln n` of its fit (`n` residuals, `k` parameters).
    pub bic: f64,
    /// How its fit ended.
    pub termination: Termination,
    /// Wall seconds of its fit and held-out prediction.
    pub seconds: f64,
}

/// What [`fit`] hands back: the final fit, the selection and the calibration in force it
/// assumed (the session's, with the chosen fall-off).
pub struct Selected {
    /// The chosen candidate fitted on every frame.
    pub fitted: Fitted,
    /// How it was chosen.
    pub selection: ModelSelection,
    /// The calibration in force under the chosen fall-off.
    pub in_force: Calibration,
}

/// What a candidate is.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Spec {
    estimate: Estimate,
    specular_bases: usize,
    falloff: Falloff,
    censored: bool,
    /// A glaze as a physically based renderer has it: a GGX lobe and the coat's diffuse law
    /// (`--lobe ggx --diffuse fresnel`).
    coat: bool,
}

/// A fitted candidate.
struct Trial {
    spec: Spec,
    fitted: Fitted,
    /// Weighted squared residual norm of every held-out sample (NaN: its pixel not fitted).
    errors: Vec<f64>,
    /// Which held-out samples have a saturated channel (empty: none has).
    censored: std::sync::Arc<Vec<bool>>,
    seconds: f64,
}

impl Trial {
    /// Whether held-out sample `k` has a saturated channel.
    fn censored_sample(&self, k: usize) -> bool {
        self.censored.get(k).copied().unwrap_or(false)
    }
}

/// The session's data split for the selection.
struct Split<'a> {
    input: &'a Input<'a>,
    options: &'a FitOptions,
    /// The observations of the fitted frames.
    training: Observations,
    /// The held-out frames' observations.
    validation: Observations,
    /// The fall-off the session's lights were loaded with.
    falloff: Falloff,
    held_out: Vec<usize>,
    /// Which held-out samples have a saturated channel.
    censored: std::sync::Arc<Vec<bool>>,
}

/// Fit `input` as `--estimate auto` chooses (see the module docs); `observer` sees the final
/// fit's iterations and every candidate's.
pub fn fit(
    input: &Input<'_>,
    options: &FitOptions,
    observer: &mut dyn Observer,
    control: &Control,
) -> Result<Selected, FitError> {
    let started = Instant::now();
    let frames = used_frames(input.observations);
    let falloff = input.in_force.falloff;
    if frames.len() < MIN_FRAMES {
        let why = format!(
            "{} usable frames, fewer than {MIN_FRAMES}: too few to hold any out, so `full` \
             with the options as given",
            frames.len()
        );
        return final_fit(input, options, observer, control, why, started);
    }
    let positions = holdout::choose(&frames, frames.len() / SELECT_EVERY)?;
    let held: Vec<usize> = positions.iter().map(|&i| frames[i].index).collect();
    let split = Split::new(input, options, falloff, &held);
    let mut run = Run {
        split: &split,
        trials: Vec::new(),
        stages: Vec::new(),
        observer,
        control,
    };
    match run.stages() {
        Ok(chosen) => run.finish(chosen, started),
        Err(Stop::Failed(e)) => Err(e),
        Err(Stop::Cancelled) => run.cancelled(started),
    }
}

/// Why the stages ended early.
enum Stop {
    Failed(FitError),
    Cancelled,
}

impl From<FitError> for Stop {
    fn from(e: FitError) -> Stop {
        Stop::Failed(e)
    }
}

/// The candidates fitted so far.
struct Run<'s, 'a, 'o> {
    split: &'s Split<'a>,
    trials: Vec<Trial>,
    /// Each stage's name and its candidates (indices into `trials`; the first is the previous
    /// stage's choice when the stage starts from one).
    stages: Vec<(&'static str, Vec<usize>)>,
    observer: &'o mut dyn Observer,
    control: &'s Control,
}

impl Run<'_, '_, '_> {
    /// Fit `spec` on `geometry`, keep it, and return its index.
    fn trial(&mut self, spec: Spec, geometry: &Geometry) -> Result<usize, Stop> {
        let t = self
            .split
            .trial(spec, geometry, &mut *self.observer, self.control)?;
        let cancelled = t.fitted.summary.termination == Termination::Cancelled;
        self.trials.push(t);
        if cancelled {
            return Err(Stop::Cancelled);
        }
        Ok(self.trials.len() - 1)
    }

    /// The simplest of `among` that predicts as well as the best.
    fn pick(&self, among: &[usize]) -> usize {
        pick(&self.trials, among, self.split.falloff)
    }

    /// The three stages; the chosen trial.
    fn stages(&mut self) -> Result<usize, Stop> {
        let split = self.split;
        let recorded = split.recorded();
        // 1. Groups, at the options' specular bases, exclusion and the session's fall-off.
        let first = Spec {
            estimate: Estimate::Reflectance,
            specular_bases: split.options.specular_bases,
            falloff: split.falloff,
            censored: false,
            coat: false,
        };
        let mut groups = Vec::new();
        for estimate in [Estimate::Reflectance, Estimate::Calibration, Estimate::Full] {
            groups.push(self.trial(Spec { estimate, ..first }, &recorded)?);
        }
        let winner = self.pick(&groups);
        self.stages.push(("groups", groups));
        // 2. Bases, screened by reflectance fits in the winner's geometry.
        let geometry = split.geometry_of(&self.trials[winner])?;
        let screen = Spec {
            estimate: Estimate::Reflectance,
            ..first
        };
        let mut bases = Vec::new();
        for b in 0..=MAX_SPECULAR {
            bases.push(self.trial(
                Spec {
                    specular_bases: b,
                    ..screen
                },
                &geometry,
            )?);
            let rms = common_rms(&self.trials, &bases);
            if let [.., (Some(before), _), (now, _)] = rms[..] {
                if b >= 1 && now.is_none_or(|n| n > before * (1.0 - TOLERANCE)) {
                    break;
                }
            }
        }
        let mut best = self.pick(&bases);
        self.stages.push(("bases", bases));
        // 3. Terms, the same screen.
        let mut terms = vec![best];
        if split.options.falloff.is_none() {
            let other = match split.falloff {
                Falloff::InverseSquare => Falloff::None,
                Falloff::None => Falloff::InverseSquare,
            };
            let spec = Spec {
                falloff: other,
                ..self.trials[best].spec
            };
            terms.push(self.trial(spec, &geometry)?);
            best = self.pick(&terms);
        }
        if split.censorable() {
            let spec = Spec {
                censored: true,
                ..self.trials[best].spec
            };
            let t = self.trial(spec, &geometry)?;
            terms.push(t);
            best = self.pick(&[best, t]);
        }
        if split.coatable() && self.trials[best].spec.specular_bases > 0 {
            // Screened first, then, unless the screen is far behind, fitted with the winner's
            // groups from its geometry: the coat changes where the lamps go, and lamps fitted
            // under eq 2's model favour eq 2 (the Mitsuba vase: screened, the coat lost,
            // 3.277 against 2.969, and won fitted), so the screen alone cannot choose it.
            let coat = Spec {
                coat: true,
                censored: false,
                ..self.trials[best].spec
            };
            let screen = self.trial(coat, &geometry)?;
            terms.push(screen);
            let ratio = match common_rms(&self.trials, &[best, screen])[..] {
                [(Some(b), _), (Some(c), _)] if b > 0.0 => c / b,
                _ => f64::INFINITY,
            };
            tracing::info!(ratio, "the coated glaze screened in the winner's geometry");
            if ratio <= COAT_SCREEN {
                let spec = Spec {
                    estimate: self.trials[winner].spec.estimate,
                    ..coat
                };
                terms.push(self.trial(spec, &geometry)?);
            }
            // Over the stage's common samples, as the report's `why` has it: pairwise, the
            // samples only censored candidates predict come in, and there a candidate fitted
            // without the weights' prior can be wild (39.5 against 5.7 on a 26-frame session).
            best = self.pick(&terms);
        }
        self.stages.push(("terms", terms));
        // The bases were chosen under eq 2's model, where extra lobes stand in for the coat
        // (the coated synthetic glaze kept 3 for its one): when the coat wins, count them
        // again, screened in its geometry.
        let won = self.trials[best].spec;
        if won.coat && won.specular_bases > 1 {
            let geometry = split.geometry_of(&self.trials[best])?;
            let mut again = Vec::new();
            for b in 1..=won.specular_bases {
                let spec = Spec {
                    estimate: Estimate::Reflectance,
                    specular_bases: b,
                    ..won
                };
                again.push(self.trial(spec, &geometry)?);
            }
            best = self.pick(&again);
            self.stages.push(("bases", again));
        }
        Ok(best)
    }

    /// The chosen model: the winning groups' estimate with the screen's bases and terms, fitted
    /// on every frame.
    fn finish(self, chosen: usize, started: Instant) -> Result<Selected, FitError> {
        let split = self.split;
        let groups = &self.stages[0].1;
        let winner = self.pick(groups);
        let spec = Spec {
            estimate: self.trials[winner].spec.estimate,
            ..self.trials[chosen].spec
        };
        let why = why(&self.trials, &self.stages, winner, chosen, split.falloff);
        let selection = ModelSelection {
            chosen: Chosen {
                index: Some(chosen),
                groups: self.trials[winner].fitted.groups.clone(),
                estimate: spec.estimate,
                specular_bases: spec.specular_bases,
                terms: split.terms(&spec),
                why,
            },
            tolerance: TOLERANCE,
            held_out_frames: split.held_out.clone(),
            candidates: reports(split, &self.trials, &self.stages),
            seconds: started.elapsed().as_secs_f64(),
        };
        // A `full` winner's shape and lights, with the screen's bases, start the final fit:
        // its rounds then refine rather than repeat (`strategy::WarmStart`; the Mitsuba vase:
        // 7 iterations instead of 12, the same RMS). Under censoring too, since the re-targeting
        // rounds re-select both ways: the small vase 13 -> 8 iterations (the final fit 9.5 ->
        // 7.4 s, RMS 1.9770 -> 1.9768, lamps 0.06 -> 0.14 mm), the two-glaze 12 -> 9 (10.1 ->
        // 8.4 s, lamps 1.28 -> 0.61 mm). (Before, warm ended higher on the Mitsuba vase, 3.399
        // against 3.078 cold, which now chooses the coat and exclusion.)
        let warm = match &self.trials[winner].fitted.shape {
            Some(shape) if spec.estimate == Estimate::Full => Some(WarmStart {
                range: shape.fitted.range.clone(),
                calibration: Calibration {
                    falloff: spec.falloff,
                    ..self.trials[winner].fitted.calibration
                },
                bases: self.trials[chosen].fitted.solution.set.clone(),
            }),
            _ => None,
        };
        drop(self.trials);
        let (observations, in_force) = split.prepared(split.input.observations, &spec);
        let chosen_input = Input {
            observations: &observations,
            in_force,
            warm: warm.as_ref(),
            ..*split.input
        };
        let options = split.options_of(&spec);
        let mut rec = Recorder::new(self.observer);
        let fitted = strategy::fit(&chosen_input, &options, &mut rec, self.control)?;
        Ok(Selected {
            fitted,
            selection,
            in_force,
        })
    }

    /// A candidate was cancelled: its fit is the result, marked so.
    fn cancelled(mut self, started: Instant) -> Result<Selected, FitError> {
        let index = self.trials.len() - 1;
        self.stages.push(("cancelled", vec![index]));
        let candidates = reports(self.split, &self.trials, &self.stages);
        let Some(last) = self.trials.pop() else {
            unreachable!("the cancelled trial was kept")
        };
        let spec = last.spec;
        let (_, in_force) = self.split.prepared(self.split.input.observations, &spec);
        Ok(Selected {
            selection: ModelSelection {
                chosen: Chosen {
                    index: None,
                    groups: last.fitted.groups.clone(),
                    estimate: spec.estimate,
                    specular_bases: spec.specular_bases,
                    terms: self.split.terms(&spec),
                    why: "cancelled during the selection: the result is the candidate that was \
                          being fitted, on the frames it saw"
                        .into(),
                },
                tolerance: TOLERANCE,
                held_out_frames: self.split.held_out.clone(),
                candidates,
                seconds: started.elapsed().as_secs_f64(),
            },
            fitted: last.fitted,
            in_force,
        })
    }
}

/// The observations, shape and lights a candidate starts from (a screen's reflectance fits
/// hold them).
struct Geometry {
    /// The training observations under that shape and those lights, every sample kept
    /// (censored ones too) that is still usable.
    observations: Observations,
    /// The shape (its cast shadows).
    maps: ShapeMaps,
    /// The lights.
    calibration: Calibration,
}

/// No selection (too few frames): `full` with the options as given.
fn final_fit(
    input: &Input<'_>,
    options: &FitOptions,
    observer: &mut dyn Observer,
    control: &Control,
    why: String,
    started: Instant,
) -> Result<Selected, FitError> {
    let options = FitOptions {
        estimate: Estimate::Full,
        saturation: concrete(options.saturation),
        ..options.clone()
    };
    let observations = if options.saturation == Saturation::Censored {
        input.observations.clone()
    } else {
        excluding_censored(input.observations)
    };
    let plain = Input {
        observations: &observations,
        ..*input
    };
    let mut rec = Recorder::new(observer);
    let fitted = strategy::fit(&plain, &options, &mut rec, control)?;
    let terms = terms_of(&options, input.in_force.falloff);
    Ok(Selected {
        selection: ModelSelection {
            chosen: Chosen {
                index: None,
                groups: fitted.groups.clone(),
                estimate: Estimate::Full,
                specular_bases: options.specular_bases,
                terms,
                why,
            },
            tolerance: TOLERANCE,
            held_out_frames: Vec::new(),
            candidates: Vec::new(),
            seconds: started.elapsed().as_secs_f64(),
        },
        fitted,
        in_force: input.in_force,
    })
}

impl<'a> Split<'a> {
    fn new(
        input: &'a Input<'a>,
        options: &'a FitOptions,
        falloff: Falloff,
        held: &[usize],
    ) -> Split<'a> {
        let obs = input.observations;
        let out: Vec<bool> = obs.frames.iter().map(|f| held.contains(&f.index)).collect();
        let training = obs.keeping_frames(|f| !out[f]);
        let validation = obs.keeping_frames(|f| out[f]);
        let censored = std::sync::Arc::new(validation.censored.iter().map(|&m| m != 0).collect());
        Split {
            censored,
            input,
            options,
            training: counted(training),
            validation,
            falloff,
            held_out: held.to_vec(),
        }
    }

    /// Whether the session keeps saturated samples as bounds (so censoring is a candidate).
    fn censorable(&self) -> bool {
        self.options.saturation == Saturation::Auto
            && self.training.censored.iter().any(|&m| m != 0)
    }

    /// Whether the lobe and the diffuse law are the screen's to choose (the options name
    /// neither).
    fn coatable(&self) -> bool {
        self.options.lobes.iter().all(|l| l.is_gaussian())
            && self.options.diffuse == DiffuseLaw::Lambert
    }

    /// `obs` and the calibration in force as `spec` has them: its fall-off on every light,
    /// censored samples dropped unless it keeps them.
    fn prepared(&self, obs: &Observations, spec: &Spec) -> (Observations, Calibration) {
        let mut out = if spec.censored {
            obs.clone()
        } else {
            excluding_censored(obs)
        };
        for f in &mut out.frames {
            f.light.falloff = spec.falloff;
        }
        let in_force = Calibration {
            falloff: spec.falloff,
            ..self.input.in_force
        };
        (out, in_force)
    }

    /// The options of `spec`'s fit.
    fn options_of(&self, spec: &Spec) -> FitOptions {
        FitOptions {
            estimate: spec.estimate,
            specular_bases: spec.specular_bases,
            falloff: Some(spec.falloff),
            saturation: if spec.censored {
                Saturation::Censored
            } else {
                Saturation::Exclude
            },
            holdout: 0,
            holdout_every: 0,
            lobes: if spec.coat {
                vec![LobeKind::Ggx]
            } else {
                self.options.lobes.clone()
            },
            diffuse: if spec.coat {
                DiffuseLaw::Fresnel
            } else {
                self.options.diffuse
            },
            ..self.options.clone()
        }
    }

    /// `spec`'s terms as the report spells them.
    fn terms(&self, spec: &Spec) -> Vec<String> {
        terms_of(&self.options_of(spec), spec.falloff)
    }

    /// The training frames as recorded: shape and lights.
    fn recorded(&self) -> Geometry {
        Geometry {
            observations: self.training.clone(),
            maps: self.input.maps.clone(),
            calibration: self.input.in_force,
        }
    }

    /// The training frames in the shape and lights `t` fitted.
    fn geometry_of(&self, t: &Trial) -> Result<Geometry, FitError> {
        if t.spec.estimate == Estimate::Reflectance {
            return Ok(self.recorded());
        }
        let maps = t
            .fitted
            .shape
            .as_ref()
            .map_or(self.input.maps, |s| &s.fitted);
        let shaped = with_geometry(&self.training, maps);
        let relit =
            CalibrationProblem::new(&shaped, &self.input.in_force)?.relit(&t.fitted.calibration);
        // One way: the screens take the observations usable under both geometries. Those
        // near the edge are where a winner's shape error shows most: taken back, a third
        // basis of the two-glaze scene bought 1.2% (beyond the tolerance) standing in for the
        // shape error of the one-basis winner.
        let (observations, _) = retain_usable(&relit);
        Ok(Geometry {
            observations,
            maps: maps.clone(),
            calibration: t.fitted.calibration,
        })
    }

    /// The options of `spec`'s candidate fit: [`Split::options_of`] at
    /// [`CANDIDATE_TOLERANCE`], without the weights' prior: candidates are compared on their
    /// model terms alone, and the prior, which is built between rounds, would cost the
    /// multi-round candidates alone (the calibration candidate of the small vase 0.47 -> 1.26
    /// s); the chosen model's fit on every frame has it.
    fn candidate_options(&self, spec: &Spec) -> FitOptions {
        let options = self.options_of(spec);
        FitOptions {
            function_tolerance: options.function_tolerance.max(CANDIDATE_TOLERANCE),
            weight_prior: PriorUse::Off,
            ..options
        }
    }

    /// Fit `spec` on the training frames in `geometry` and predict the held-out ones.
    fn trial(
        &self,
        spec: Spec,
        geometry: &Geometry,
        observer: &mut dyn Observer,
        control: &Control,
    ) -> Result<Trial, FitError> {
        let started = Instant::now();
        let (observations, _) = self.prepared(&geometry.observations, &spec);
        let input = Input {
            observations: &observations,
            maps: &geometry.maps,
            in_force: Calibration {
                falloff: spec.falloff,
                ..geometry.calibration
            },
            anchor: self.input.anchor,
            warm: None,
        };
        let options = self.candidate_options(&spec);
        let mut rec = Recorder::new(observer);
        let fitted = strategy::fit(&input, &options, &mut rec, control)?;
        let maps = fitted.shape.as_ref().map_or(&geometry.maps, |s| &s.fitted);
        let errors = heldout_errors(&self.validation, &fitted, maps, options.shadows);
        let seconds = started.elapsed().as_secs_f64();
        tracing::info!(
            estimate = ?spec.estimate,
            specular_bases = spec.specular_bases,
            falloff = spec.falloff.name(),
            censored = spec.censored,
            coat = spec.coat,
            rms = fitted.summary.rms,
            seconds,
            "model selection: candidate fitted"
        );
        Ok(Trial {
            spec,
            fitted,
            errors,
            censored: self.censored.clone(),
            seconds,
        })
    }
}

/// `obs` with its counts brought up to date after a filter.
fn counted(mut obs: Observations) -> Observations {
    obs.counts.observations = obs.len();
    obs.counts.pixels = obs.pixel_count();
    obs
}

/// `obs` less its censored samples (the exclusion rule), counted as saturated.
fn excluding_censored(obs: &Observations) -> Observations {
    if obs.censored.is_empty() {
        return obs.clone();
    }
    let (mut out, emptied) = obs.filtered(|_| true, |_, k| obs.censored[k] == 0, true);
    let dropped = obs.len() - out.len();
    out.censored.clear();
    out.bound.clear();
    out.counts.saturated_observations += dropped;
    out.counts.censored_observations = 0;
    out.counts.excluded_no_observations += emptied;
    counted(out)
}

/// A rule that names no rule: `auto` is exclusion outside the selection.
fn concrete(s: Saturation) -> Saturation {
    match s {
        Saturation::Auto => Saturation::Exclude,
        s => s,
    }
}

/// The terms of a fit with `options` and lights of `falloff`.
fn terms_of(options: &FitOptions, falloff: Falloff) -> Vec<String> {
    let mut terms = vec![
        format!("falloff:{}", falloff.name()),
        format!("saturation:{}", concrete(options.saturation).name()),
    ];
    if options.shadows {
        terms.push("shadows".into());
    }
    if options.robust != Loss::None {
        terms.push(format!("robust:{}", options.robust.name()));
    }
    if !options.lobes.iter().all(|l| l.is_gaussian()) {
        let names: Vec<&str> = options.lobes.iter().map(|l| l.name()).collect();
        terms.push(format!("lobe:{}", names.join(",")));
    }
    if options.diffuse != DiffuseLaw::Lambert {
        terms.push(format!("diffuse:{}", options.diffuse.name()));
    }
    terms
}

/// The frames with at least one observation, as the hold-out choice sees them (the angle is
/// the commanded lamp's azimuth: it orders the frames of a height as the sweep did).
fn used_frames(obs: &Observations) -> Vec<Frame> {
    let mut used = vec![false; obs.frames.len()];
    for &f in &obs.frame_of {
        used[f as usize] = true;
    }
    obs.frames
        .iter()
        .zip(used)
        .filter(|(_, u)| *u)
        .map(|(f, _)| Frame {
            index: f.index,
            height: f.height,
            angle_deg: f.light.position.y.atan2(f.light.position.x).to_degrees(),
        })
        .collect()
}

/// Every trial as the report lists it, its held-out RMS over its stage's common samples.
fn reports(
    split: &Split<'_>,
    trials: &[Trial],
    stages: &[(&'static str, Vec<usize>)],
) -> Vec<CandidateReport> {
    let mut out: Vec<Option<CandidateReport>> = vec![None; trials.len()];
    for (stage, among) in stages {
        let rms = common_rms(trials, among);
        for (j, &i) in among.iter().enumerate() {
            if out[i].is_some() {
                continue; // a stage's start is reported with the stage that fitted it
            }
            let t = &trials[i];
            let s = &t.fitted.summary;
            out[i] = Some(CandidateReport {
                stage,
                groups: t.fitted.groups.clone(),
                specular_bases: t.spec.specular_bases,
                terms: split.terms(&t.spec),
                heldout_rms: rms[j].0,
                heldout_observations: rms[j].1,
                parameters: s.parameters,
                rms: s.rms,
                bic: bic(t),
                termination: s.termination,
                seconds: t.seconds,
            });
        }
    }
    out.into_iter().flatten().collect()
}

mod score;
#[cfg(test)]
mod tests;
