//! A fit read back from its output directory: the bases and calibrations of `report.json`,
//! `weights.npy`, `distance.npy` (or, for a fit that held the shape, the session's range
//! map), and from the fitted session its camera, mask and frames. This is what `btfrig render`
//! and `btfrig export` start from; [`read`] is the only I/O, the rest is pure.
//!
//! The fit's own geometry is reproduced exactly: pixels with their surface points and eq 11
//! normals come from [`crate::fit::observations::pixel_geometry`] over the same mask and
//! distances, and a frame's lamp is the fit's (its commanded rig position through the fitted
//! calibration, eq 17, with the `eta` of its height, eq 18).
//!
//! Architecture Invariant: reads a fit and its session, never writes into either.

pub mod read;

use std::path::PathBuf;

use nalgebra::Vector3;

use crate::fit::observations::{pixel_geometry, Pixel, ShapeMaps};
use crate::geometry::{Calibration, Camera};
use crate::model::{Basis, Light};
use crate::session::{FrameRecord, Manifest};

pub use read::open;

/// Why a fit directory could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FittedError {
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error(transparent)]
    Session(#[from] crate::session::SessionError),
    #[error(transparent)]
    Fit(#[from] crate::fit::FitError),
    #[error("{0}")]
    Data(String),
}

/// Per-pixel weights `[height, width, n]` as `weights.npy` holds them (NaN: no fitted pixel).
#[derive(Debug, Clone, PartialEq)]
pub struct WeightGrid {
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Bases per pixel.
    pub n: usize,
    /// Row-major, `n` per pixel.
    pub data: Vec<f32>,
}

impl WeightGrid {
    /// The weights of pixel `(u, v)`; `None` outside the image or where the fit has none.
    pub fn at(&self, u: u32, v: u32) -> Option<&[f32]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let k = (v as usize * self.width as usize + u as usize) * self.n;
        let w = &self.data[k..k + self.n];
        w.iter().all(|x| x.is_finite()).then_some(w)
    }

    /// Whether pixel `(u, v)` has weights.
    pub fn has(&self, u: u32, v: u32) -> bool {
        self.at(u, v).is_some()
    }
}

/// A fit as read back.
#[derive(Debug, Clone)]
pub struct Fitted {
    /// The fit directory.
    pub dir: PathBuf,
    /// The session it fitted.
    pub session_dir: PathBuf,
    /// The session's manifest (frames, camera record).
    pub manifest: Manifest,
    /// The camera of eq 12.
    pub camera: Camera,
    /// The fitted bases (eq 2), in the fit's gauge: the weights go with them.
    pub bases: Vec<Basis>,
    /// The calibration the fit ends with (eq 17, 18).
    pub calibration: Calibration,
    /// The calibration in force at capture (recovers a frame's commanded rig position).
    pub calibration_in_force: Calibration,
    /// The object mask.
    pub mask: Vec<bool>,
    /// Distance along each pixel's ray (mm): the fitted shape, NaN where unknown.
    pub distance: Vec<f32>,
    /// Whether [`Fitted::distance`] is the fitted shape (`distance.npy`) rather than the
    /// session's range map (a fit that held the shape).
    pub shape_fitted: bool,
    /// The fitted weights.
    pub weights: WeightGrid,
}

impl Fitted {
    /// Mask and distances as the fit's shape maps.
    pub fn maps(&self) -> ShapeMaps {
        ShapeMaps {
            camera: self.camera.clone(),
            mask: self.mask.clone(),
            range: self.distance.clone(),
        }
    }

    /// The fitted surface: every pixel with weights, with the fit's surface point and normal.
    pub fn surface(&self) -> Vec<Pixel> {
        let (pixels, _) = pixel_geometry(&self.maps());
        pixels
            .into_iter()
            .filter(|p| self.weights.has(p.u, p.v))
            .collect()
    }

    /// The session frame with plan index `index`.
    pub fn frame(&self, index: usize) -> Result<&FrameRecord, FittedError> {
        self.manifest
            .frames
            .iter()
            .find(|f| f.index == index)
            .ok_or_else(|| {
                let have: Vec<String> = self
                    .manifest
                    .frames
                    .iter()
                    .map(|f| f.index.to_string())
                    .collect();
                FittedError::Data(format!(
                    "frame {index}: not in the session (its frames are {})",
                    have.join(", ")
                ))
            })
    }

    /// The lamp of `frame` as the fit sees it: the commanded rig position through the fitted
    /// calibration (eq 17) and its height's `eta` (eq 18).
    pub fn lamp_of(&self, frame: &FrameRecord) -> Result<Light, FittedError> {
        let rig = Vector3::from(frame.light_rig(&self.calibration_in_force));
        if !rig.iter().all(|x| x.is_finite()) {
            return Err(FittedError::Data(format!(
                "{}: its rig position cannot be recovered (calibration_in_force.q is singular)",
                frame.file
            )));
        }
        Light::from_calibration(&self.calibration, rig, frame.height).ok_or_else(|| {
            FittedError::Data(format!(
                "{}: height {} is not a lamp height",
                frame.file, frame.height
            ))
        })
    }
}
