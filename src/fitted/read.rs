//! Reading a fit directory: `report.json` (only the keys render and export need), the arrays
//! and the fitted session. Every error names the file and, for JSON, the field.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3x4, Vector3};
use serde::Deserialize;

use super::{Fitted, FittedError, WeightGrid};
use crate::fit::load::{read_mask, read_range};
use crate::geometry::{Calibration, Camera};
use crate::model::{Basis, DiffuseLaw, Lobe};
use crate::session::npy::Array;
use crate::session::Manifest;

/// The keys of `report.json` read back (the file has many more).
#[derive(Debug, Deserialize)]
struct ReportKeys {
    session: String,
    bases: Vec<BasisKeys>,
    calibration: Calibration,
    calibration_in_force: Calibration,
}

#[derive(Debug, Deserialize)]
struct BasisKeys {
    d: [f64; 3],
    s: [f64; 3],
    rho: f64,
    /// Absent in reports written before the microfacet lobes: eq 2's Gaussian.
    #[serde(default)]
    lobe: Lobe,
    /// Likewise: eq 2's Lambert.
    #[serde(default)]
    diffuse_law: DiffuseLaw,
}

/// Read the fit in `dir`. Its session is `session` when given, else the report's `session`
/// (as written: absolute, relative to the working directory, or relative to the fit
/// directory's parent, tried in that order).
pub fn open(dir: &Path, session: Option<&Path>) -> Result<Fitted, FittedError> {
    let report_path = dir.join("report.json");
    let bad = |path: &Path, why: String| FittedError::File {
        path: path.to_path_buf(),
        why,
    };
    let text = std::fs::read_to_string(&report_path).map_err(|e| {
        bad(
            &report_path,
            format!(
                "cannot read ({e}); is {} a fit output directory?",
                dir.display()
            ),
        )
    })?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let keys: ReportKeys = serde_path_to_error::deserialize(&mut de)
        .map_err(|e| bad(&report_path, format!("{}: {}", e.path(), e.inner())))?;
    let bases = keys
        .bases
        .iter()
        .map(|b| Basis {
            diffuse: Vector3::from(b.d),
            specular: Vector3::from(b.s),
            rho: b.rho,
            lobe: b.lobe,
            diffuse_law: b.diffuse_law,
        })
        .collect::<Vec<_>>();
    for (m, b) in bases.iter().enumerate() {
        b.validate()
            .map_err(|why| bad(&report_path, format!("bases[{m}]: {why}")))?;
    }
    if bases.is_empty() {
        return Err(bad(&report_path, "bases: empty".into()));
    }
    for (name, c) in [
        ("calibration", &keys.calibration),
        ("calibration_in_force", &keys.calibration_in_force),
    ] {
        c.validate()
            .map_err(|why| bad(&report_path, format!("{name}: {why}")))?;
    }

    let session_dir = match session {
        Some(s) => s.to_path_buf(),
        None => find_session(dir, &keys.session).ok_or_else(|| {
            bad(
                &report_path,
                format!(
                    "session: {:?} not found (as given, nor beside the fit); pass --session DIR",
                    keys.session
                ),
            )
        })?,
    };
    let manifest = Manifest::load(&session_dir)?;
    let cam = &manifest.camera;
    let p = Matrix3x4::from_fn(|r, c| cam.projection[r][c]);
    let camera = Camera::new(p, cam.width, cam.height).map_err(|e| FittedError::File {
        path: session_dir.join(crate::session::format::MANIFEST),
        why: format!("camera.projection: {e}"),
    })?;
    let (w, h) = (cam.width, cam.height);
    let mask = read_mask(&session_dir.join(&manifest.mask), w, h)?;

    let weights_path = dir.join("weights.npy");
    let array = Array::read(&weights_path).map_err(|e| bad(&weights_path, e.to_string()))?;
    let n = bases.len();
    if array.shape != [h as usize, w as usize, n] {
        return Err(bad(
            &weights_path,
            format!(
                "shape {:?}, want [{h}, {w}, {n}] (the session's image size, the report's {n} bases)",
                array.shape
            ),
        ));
    }
    if let Some(k) = array.data.iter().position(|x| x.is_infinite()) {
        let px = k / n;
        return Err(bad(
            &weights_path,
            format!(
                "pixel (u={}, v={}): weight is infinite (NaN marks no pixel)",
                px % w as usize,
                px / w as usize
            ),
        ));
    }
    let weights = WeightGrid {
        width: w,
        height: h,
        n,
        data: array.data,
    };

    let distance_path = dir.join("distance.npy");
    let (distance, shape_fitted) = if distance_path.is_file() {
        (read_range(&distance_path, w, h)?, true)
    } else {
        let Some(range) = &manifest.range else {
            return Err(bad(
                dir,
                "no distance.npy and the session has no range map: no shape to use".into(),
            ));
        };
        (read_range(&session_dir.join(range), w, h)?, false)
    };

    Ok(Fitted {
        dir: dir.to_path_buf(),
        session_dir,
        manifest,
        camera,
        bases,
        calibration: keys.calibration,
        calibration_in_force: keys.calibration_in_force,
        mask,
        distance,
        shape_fitted,
        weights,
    })
}

/// The report's session path resolved: as written, else relative to the fit's parent.
fn find_session(fit_dir: &Path, recorded: &str) -> Option<PathBuf> {
    let as_given = PathBuf::from(recorded);
    let has_manifest = |p: &Path| p.join(crate::session::format::MANIFEST).is_file();
    if has_manifest(&as_given) {
        return Some(as_given);
    }
    if as_given.is_relative() {
        let parent = fit_dir.parent()?;
        let beside = parent.join(&as_given);
        if has_manifest(&beside) {
            return Some(beside);
        }
        // `fit runs/s1 --out runs/f1` records "runs/s1"; from the fit's parent that is its name.
        let name = parent.join(as_given.file_name()?);
        if has_manifest(&name) {
            return Some(name);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::problem::BasisSet;
    use crate::fit::report::bases_of;
    use crate::model::LobeKind;

    /// What report.json writes of a basis reads back as the same basis: the lobe and the
    /// diffuse law included; a report from before them reads as eq 2's.
    #[test]
    fn bases_read_back_as_the_report_wrote_them() {
        let set = BasisSet::generic(2)
            .with_lobes(&[LobeKind::Ggx, LobeKind::Beckmann], &[0.04, 0.6])
            .with_diffuse_law(DiffuseLaw::Fresnel);
        let json = serde_json::to_string(&bases_of(&set)).expect("json");
        let keys: Vec<BasisKeys> = serde_json::from_str(&json).expect("reads back");
        for (k, b) in keys.iter().zip(&set.bases) {
            let read = Basis {
                diffuse: Vector3::from(k.d),
                specular: Vector3::from(k.s),
                rho: k.rho,
                lobe: k.lobe,
                diffuse_law: k.diffuse_law,
            };
            assert_eq!(&read, b);
        }
        assert_eq!(keys[4].lobe, Lobe::Beckmann { f0: 0.6 });
        let old: BasisKeys =
            serde_json::from_str(r#"{"d": [0, 0, 0], "s": [1, 1, 1], "rho": -10}"#).expect("old");
        assert_eq!(
            (old.lobe, old.diffuse_law),
            (Lobe::Gaussian, DiffuseLaw::Lambert)
        );
    }
}
