//! Comparison with the ground truth of a synthetic session (`truth/`, see src/synth/session.rs):
//! the RMS the model reaches at the truth (true shape, lights, bases and weights over the fit's
//! own observations), and the errors of the estimate.
//!
//! Bases are compared in the solver's gauge ([`crate::fit::gauge::colour`]): the truth is rescaled by
//! the same rule before `s` and the weights are compared. Specular bases are matched in order.

use std::path::Path;

use nalgebra::Vector3;
use serde::Serialize;

use crate::fit::linear::SolveStatus;
use crate::fit::observations::Observations;
use crate::fit::problem::{BasisSet, Free, Mode, ReflectanceProblem, ShadingTable};
use crate::fit::FitError;
use crate::fit::{censor, gauge};
use crate::geometry::Camera;
use crate::model::{predict, shading, Basis, SurfacePoint};
use crate::session::npy::Array;
use crate::synth::TruthManifest;

/// The truth arrays of a session.
#[derive(Debug, Clone)]
pub struct Truth {
    /// `truth.json`.
    pub manifest: TruthManifest,
    /// True distance along each ray, `[H, W]`.
    pub distance: Array,
    /// True weights, `[H, W, N]`.
    pub weights: Array,
    /// True (stencil) normals, `[H, W, 3]`.
    pub normals: Array,
}

/// `report.json`'s `truth` block.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TruthReport {
    /// RMS (8-bit) of the true model over the fit's observations.
    pub rms_at_truth: f64,
    /// What the synthesis expects there (`sqrt(sigma^2 + 1/12)`).
    pub expected_rms_at_truth: f64,
    /// `rms / rms_at_truth`.
    pub rms_ratio: f64,
    /// Median angle between the fit's normals and the true ones (degrees).
    pub normal_error_deg_median: f64,
    /// Largest distance between a frame's light used by the fit and its true light (mm).
    pub light_position_error_mm_max: f64,
    /// Largest `|k eta_used - eta_true|` over the frames, `k` putting the estimate in the
    /// truth's intensity scale at the reference height (the gauge of `fit::joint`).
    pub eta_error_max: f64,
    /// Per specular basis, paired with the truth's by lobe width (sharpest first):
    /// `|rho - rho_true| / |rho_true|`.
    pub rho_relative_error: Vec<f64>,
    /// Per specular basis (paired as `rho_relative_error`): the largest channel's `|s / k - s_true| / s_true` (in the colour
    /// gauge, `k` as for `eta_error_max`).
    pub s_relative_error: Vec<f64>,
    /// Median over pixels and RGB of `|w / k - w_true| / w_true` of the diffuse (albedo)
    /// weights (`k` as for `eta_error_max`).
    pub albedo_relative_error_median: f64,
    /// The RMS of the specular-only image against the truth's over the fitted pixels under
    /// every frame that lights them, saturated samples included (8-bit units per channel).
    pub specular_image_rms: f64,
    /// That RMS over the true specular image's own RMS (the same samples): the highlights'
    /// relative error.
    pub specular_image_relative_error: f64,
    /// Pixels compared.
    pub pixels: usize,
    /// `estimate full`: the shape's errors before and after the fit.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shape: Option<ShapeTruth>,
}

/// The shape fit against the true distances and normals.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ShapeTruth {
    /// Median normal error (degrees) of the range map's eq 11 normals over the fitted pixels.
    pub normal_error_deg_median_initial: f64,
    /// The same after the fit (= `normal_error_deg_median`).
    pub normal_error_deg_median: f64,
    /// 90th percentile of the normal error after the fit.
    pub normal_error_deg_p90: f64,
    /// Median `|lambda - lambda_true|` (mm) over the fitted pixels: range map, then fit.
    pub distance_error_mm_median_initial: f64,
    pub distance_error_mm_median: f64,
    /// The same over the rim nodes (one-sided pixels at the silhouette and mask edges, set by
    /// their interior neighbours), and how many there are.
    pub rim_distance_error_mm_median_initial: f64,
    pub rim_distance_error_mm_median: f64,
    pub rim_nodes: usize,
}

/// Median and 90th percentile normal error (degrees) of `obs`'s pixels against the truth.
pub fn normal_errors(truth: &Truth, obs: &Observations) -> (f64, f64) {
    let w = obs.width as usize;
    let mut angles: Vec<f64> = obs
        .pixels
        .iter()
        .filter_map(|px| {
            let k = px.v as usize * w + px.u as usize;
            let n = Vector3::from_fn(|c, _| f64::from(truth.normals.data[3 * k + c]));
            let cos = px.point.n.dot(&n).clamp(-1.0, 1.0);
            cos.is_finite().then(|| cos.acos().to_degrees())
        })
        .collect();
    angles.sort_by(f64::total_cmp);
    let q = |f: f64| {
        angles
            .get(((angles.len().max(1) - 1) as f64 * f).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    (q(0.5), q(0.9))
}

/// The shape errors of a full fit: `before` are the pixels with the range map's normals,
/// `after` the fitted ones; `nodes` every fitted distance's pixel; `initial`/`fitted` the range
/// maps (row-major, mm).
pub fn shape_errors(
    truth: &Truth,
    before: &Observations,
    after: &Observations,
    nodes: &[(u32, u32)],
    initial: &[f32],
    fitted: &[f32],
) -> ShapeTruth {
    let w = after.width as usize;
    let fitted_pixel: std::collections::HashSet<(u32, u32)> =
        after.pixels.iter().map(|px| (px.u, px.v)).collect();
    let err = |map: &[f32], rim: bool| -> f64 {
        median(
            nodes
                .iter()
                .filter(|uv| fitted_pixel.contains(uv) != rim)
                .filter_map(|&(u, v)| {
                    let k = v as usize * w + u as usize;
                    let e = (f64::from(map[k]) - f64::from(truth.distance.data[k])).abs();
                    e.is_finite().then_some(e)
                })
                .collect(),
        )
    };
    let (median_after, p90) = normal_errors(truth, after);
    ShapeTruth {
        normal_error_deg_median_initial: normal_errors(truth, before).0,
        normal_error_deg_median: median_after,
        normal_error_deg_p90: p90,
        distance_error_mm_median_initial: err(initial, false),
        distance_error_mm_median: err(fitted, false),
        rim_distance_error_mm_median_initial: err(initial, true),
        rim_distance_error_mm_median: err(fitted, true),
        rim_nodes: nodes.iter().filter(|uv| !fitted_pixel.contains(uv)).count(),
    }
}

fn file_err(path: &Path, why: impl std::fmt::Display) -> FitError {
    FitError::File {
        path: path.to_path_buf(),
        why: why.to_string(),
    }
}

fn read_array(path: &Path, shape: &[usize]) -> Result<Array, FitError> {
    let a = Array::read(path).map_err(|e| file_err(path, e))?;
    if a.shape != shape {
        return Err(file_err(
            path,
            format!("shape {:?}, want {shape:?}", a.shape),
        ));
    }
    Ok(a)
}

/// Read `truth.json` (path relative to the session `dir`) and its arrays.
pub fn read_truth(dir: &Path, rel: &str, width: u32, height: u32) -> Result<Truth, FitError> {
    let path = dir.join(rel);
    let manifest = TruthManifest::read(&path).map_err(|e| file_err(&path, e))?;
    let base = path.parent().unwrap_or(dir);
    let (w, h) = (width as usize, height as usize);
    let n = manifest.bases.len();
    Ok(Truth {
        distance: read_array(&base.join(&manifest.distance), &[h, w])?,
        weights: read_array(&base.join(&manifest.weights), &[h, w, n])?,
        normals: read_array(&base.join(&manifest.normals), &[h, w, 3])?,
        manifest,
    })
}

impl Truth {
    /// The true bases, free flags as the generic layout (diffuse fixed, specular free).
    pub fn basis_set(&self) -> BasisSet {
        let bases: Vec<Basis> = self
            .manifest
            .bases
            .iter()
            .map(|b| Basis {
                diffuse: Vector3::from(b.d),
                specular: Vector3::from(b.s),
                rho: b.rho,
                lobe: b.lobe,
                diffuse_law: b.diffuse_law,
            })
            .collect();
        let free = bases
            .iter()
            .map(|b| Free {
                diffuse: false,
                specular: b.specular != Vector3::zeros(),
                rho: b.specular != Vector3::zeros(),
                anchor: None,
            })
            .collect();
        BasisSet { bases, free }
    }

    /// True weights of the fit's pixels (`P x N_true`) in the fit's 8-bit units (truth.json's
    /// weights are on a 0..1 scale times `intensity_scale`); NaN becomes 0.
    pub fn pixel_weights(&self, obs: &Observations) -> Vec<f64> {
        let n = self.manifest.bases.len();
        let scale = self.manifest.intensity_scale;
        let w = obs.width as usize;
        obs.pixels
            .iter()
            .flat_map(|px| {
                let k = px.v as usize * w + px.u as usize;
                (0..n).map(move |m| {
                    let x = f64::from(self.weights.data[k * n + m]) * scale;
                    if x.is_finite() {
                        x
                    } else {
                        0.0
                    }
                })
            })
            .collect()
    }

    /// The fit's observations with the TRUE geometry and lights (samples unchanged).
    pub fn true_observations(&self, obs: &Observations, camera: &Camera) -> Observations {
        let mut out = obs.clone();
        let w = obs.width as usize;
        let centre = camera.centre();
        for px in &mut out.pixels {
            let k = px.v as usize * w + px.u as usize;
            let lambda = f64::from(self.distance.data[k]);
            let n = Vector3::from_fn(|c, _| f64::from(self.normals.data[3 * k + c]));
            if lambda.is_finite() && n.iter().all(|x| x.is_finite()) {
                px.point = SurfacePoint {
                    x: camera.point(f64::from(px.u), f64::from(px.v), lambda),
                    n,
                    camera: centre,
                };
            }
        }
        for f in &mut out.frames {
            if let Some(l) = self.manifest.lights.iter().find(|l| l.index == f.index) {
                f.light.position = Vector3::from(l.light_object);
                f.light.eta = l.eta;
            }
        }
        out
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Compare the estimate (`set`, `weights` in the solver's gauge, over `obs`) with `truth`.
pub fn compare(
    truth: &Truth,
    obs: &Observations,
    camera: &Camera,
    set: &BasisSet,
    weights: &[f64],
    rms: f64,
) -> TruthReport {
    let mut true_obs = truth.true_observations(obs, camera);
    let mut tset = truth.basis_set();
    let nt = tset.len();
    let mut tw = truth.pixel_weights(obs);
    // Censored channels count as the truth meets them.
    censor::retarget_by(&mut true_obs, &tset, &tw);
    let shading = ShadingTable::new(&true_obs);
    let problem = ReflectanceProblem {
        obs: &true_obs,
        shading: &shading,
    };
    let np = obs.pixel_count();
    let mut scratch = vec![0.0; tw.len()];
    let mut status = vec![SolveStatus::default(); np];
    let cost = problem
        .pass(&tset, Mode::CostFixed, &tw, &mut scratch, &mut status)
        .cost;
    let rms_at_truth = (cost / obs.residuals().max(1) as f64).sqrt();
    let energy = problem.basis_energy(&tset);
    gauge::colour(&mut tset, &mut tw, &energy);

    // The intensity gauge (see `fit::gauge`): only eta ratios are measured, so the estimate is
    // put in the truth's scale at the reference height (eta times k, weights divided by k).
    let heights: Vec<usize> = obs.frames.iter().map(|f| f.height).collect();
    let k = gauge::intensity_reference(&heights)
        .and_then(|(h, _)| {
            let f = obs.frames.iter().position(|f| f.height == h)?;
            Some(true_obs.frames[f].light.eta / obs.frames[f].light.eta)
        })
        .filter(|k| k.is_finite() && *k > 0.0)
        .unwrap_or(1.0);
    let mut light_err = 0.0f64;
    let mut eta_err = 0.0f64;
    for (f, t) in obs.frames.iter().zip(&true_obs.frames) {
        light_err = light_err.max((f.light.position - t.light.position).norm());
        eta_err = eta_err.max((k * f.light.eta - t.light.eta).abs());
    }
    let spec = |s: &BasisSet| -> Vec<usize> {
        (0..s.len())
            .filter(|&m| s.bases[m].specular != Vector3::zeros())
            .collect()
    };
    // Paired by lobe width, sharpest first: a fit's bases come in no particular order.
    let by_rho = |s: &BasisSet, mut m: Vec<usize>| {
        m.sort_by(|&a, &b| s.bases[a].rho.total_cmp(&s.bases[b].rho));
        m
    };
    let (fs, ts) = (by_rho(set, spec(set)), by_rho(&tset, spec(&tset)));
    let mut rho_err = Vec::new();
    let mut s_err = Vec::new();
    for (&m, &mt) in fs.iter().zip(&ts) {
        let (b, t) = (&set.bases[m], &tset.bases[mt]);
        rho_err.push((b.rho - t.rho).abs() / t.rho.abs());
        s_err.push(
            (0..3)
                .map(|c| (b.specular[c] / k - t.specular[c]).abs() / t.specular[c].abs())
                .fold(0.0, f64::max),
        );
    }
    let n = set.len();
    let mut albedo = Vec::new();
    for p in 0..np {
        for c in 0..3.min(n).min(nt) {
            let want = tw[p * nt + c];
            if want > 1.0 {
                albedo.push((weights[p * n + c] / k - want).abs() / want);
            }
        }
    }
    let specular = specular_image_rms(&true_obs, &tset, &tw, obs, set, weights);
    TruthReport {
        rms_at_truth,
        expected_rms_at_truth: truth.manifest.expected_rms_at_truth,
        rms_ratio: rms / rms_at_truth,
        normal_error_deg_median: normal_errors(truth, obs).0,
        light_position_error_mm_max: light_err,
        eta_error_max: eta_err,
        rho_relative_error: rho_err,
        s_relative_error: s_err,
        albedo_relative_error_median: median(albedo),
        specular_image_rms: specular.0,
        specular_image_relative_error: specular.0 / specular.1,
        pixels: np,
        shape: None,
    }
}

/// The RMS (8-bit units per channel) of the estimate's specular-only image (its specular
/// bases under its lights and geometry) against the truth's (`true_obs`, `tset`, `tw`), over
/// every frame that lights a pixel of `obs` under the truth, so saturated samples count whether
/// the fit kept them or not: how well the highlights came out. Second, the RMS of the true
/// specular image over the same samples.
/// The product of a weight and its basis colour is gauge-invariant, so both sides are in the
/// data's units.
fn specular_image_rms(
    true_obs: &Observations,
    tset: &BasisSet,
    tw: &[f64],
    obs: &Observations,
    set: &BasisSet,
    weights: &[f64],
) -> (f64, f64) {
    let specular_only = |s: &BasisSet| -> Vec<Basis> {
        s.bases
            .iter()
            .map(|b| Basis {
                diffuse: Vector3::zeros(),
                ..*b
            })
            .collect()
    };
    let (fb, tb) = (specular_only(set), specular_only(tset));
    let (n, nt) = (set.len(), tset.len());
    let (mut sum, mut truth_sum, mut count) = (0.0, 0.0, 0usize);
    for p in 0..obs.pixel_count() {
        let (w, wt) = (&weights[p * n..(p + 1) * n], &tw[p * nt..(p + 1) * nt]);
        let (pt, tpt) = (&obs.pixels[p].point, &true_obs.pixels[p].point);
        for (frame, true_frame) in obs.frames.iter().zip(&true_obs.frames) {
            let (l, tl) = (&frame.light, &true_frame.light);
            if !shading(&tpt.n, &tpt.x, &tpt.camera, &tl.position).usable() {
                continue;
            }
            let fitted = predict(pt, l, &fb, w).rgb;
            let truth = predict(tpt, tl, &tb, wt).rgb;
            sum += (fitted - truth).norm_squared();
            truth_sum += truth.norm_squared();
            count += 3;
        }
    }
    let n = count.max(1) as f64;
    ((sum / n).sqrt(), (truth_sum / n).sqrt())
}
