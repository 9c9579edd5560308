//! The synthetic camera: owns a [`Scene`], the calibrated camera and the rig geometry, and turns
//! the lamp's TRUE physical state (height index and rig angle, as the simulated firmware reports
//! them at the trigger) into the 8-bit RGB frame. The light is placed by the rig geometry and the
//! scene's TRUE calibration (not the one in force). Pure and deterministic: the same state gives
//! the same bytes whatever was rendered before.

use image::RgbImage;
use nalgebra::{Matrix3, Vector3};

use super::render::{exposure_key, render_frame, Exposure, FrameStats, FULL_SCALE};
use super::scene::Scene;
use super::truth::GroundTruth;
use super::SynthError;
use crate::config::{CameraConfig, Config, GeometryConfig};
use crate::geometry::calibration::HEIGHTS;
use crate::geometry::Camera;
use crate::model::Light;
use crate::rig::plan::lamp_position;

/// Linear image scale of [`Size::Small`] relative to the config's camera.
pub const SMALL_SCALE: f64 = 0.4;

/// Focal-length factor of [`Size::Large`]: the same 640x480 image with the object filling
/// ~2.9 times as many pixels (the vase on ~100,000).
pub const LARGE_ZOOM: f64 = 1.7;

/// Image size of a synthetic session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// The config's camera (default 640x480, the vase on ~35,000 pixels).
    Paper,
    /// The config's camera scaled by [`SMALL_SCALE`] (default 256x192, ~5,600 vase pixels),
    /// same pose, same plan.
    Small,
    /// The config's image size with the focal length times [`LARGE_ZOOM`] about the
    /// principal point: the object fills more of the frame (the vase on ~100,000 pixels).
    Large,
}

impl Size {
    /// Scale `camera`'s image and intrinsics for this size (pixel centres stay at integers:
    /// `u' + 0.5 = s (u + 0.5)`).
    pub fn apply(self, camera: &mut CameraConfig) {
        match self {
            Size::Paper => return,
            Size::Large => return zoom(camera, LARGE_ZOOM),
            Size::Small => {}
        }
        let s = SMALL_SCALE;
        let shift = 0.5 * (s - 1.0);
        camera.width = ((f64::from(camera.width) * s).round() as u32).max(1);
        camera.height = ((f64::from(camera.height) * s).round() as u32).max(1);
        match &mut camera.projection {
            Some(p) => {
                let scale = Matrix3::new(s, 0.0, shift, 0.0, s, shift, 0.0, 0.0, 1.0);
                let m = nalgebra::Matrix3x4::from_fn(|r, c| p[r][c]);
                let scaled = scale * m;
                *p = std::array::from_fn(|r| std::array::from_fn(|c| scaled[(r, c)]));
            }
            None => {
                camera.fx *= s;
                camera.fy *= s;
                camera.cx = camera.cx * s + shift;
                camera.cy = camera.cy * s + shift;
            }
        }
    }
}

/// Multiply `camera`'s focal length by `s` about its principal point (the image centre for a
/// projection matrix), keeping the image size.
fn zoom(camera: &mut CameraConfig, s: f64) {
    match &mut camera.projection {
        Some(p) => {
            let (cx, cy) = (
                0.5 * f64::from(camera.width) - 0.5,
                0.5 * f64::from(camera.height) - 0.5,
            );
            let z = Matrix3::new(
                s,
                0.0,
                (1.0 - s) * cx,
                0.0,
                s,
                (1.0 - s) * cy,
                0.0,
                0.0,
                1.0,
            );
            let m = nalgebra::Matrix3x4::from_fn(|r, c| p[r][c]);
            let zoomed = z * m;
            *p = std::array::from_fn(|r| std::array::from_fn(|c| zoomed[(r, c)]));
        }
        None => {
            camera.fx *= s;
            camera.fy *= s;
        }
    }
}

/// The calibrated camera of a config.
pub fn camera_of(config: &CameraConfig) -> Result<Camera, SynthError> {
    Ok(Camera::new(
        config.projection_matrix(),
        config.width,
        config.height,
    )?)
}

/// A camera backend that renders a synthetic scene.
#[derive(Debug, Clone)]
pub struct SyntheticCamera {
    /// The scene and its true parameters.
    scene: Scene,
    /// The calibrated camera the frames are rendered through.
    camera: Camera,
    /// The rig geometry that places the lamps (rig frame).
    geometry: GeometryConfig,
    /// Pixel value of the model's unit intensity: `FULL_SCALE * exposure_s`.
    scale: f64,
    /// The per-pixel truth, computed once.
    truth: GroundTruth,
}

impl SyntheticCamera {
    /// Ray-cast `scene` through `camera` once; frames then cost one pass over the pixels.
    pub fn new(
        scene: Scene,
        camera: Camera,
        geometry: GeometryConfig,
        exposure_s: f64,
    ) -> Result<SyntheticCamera, SynthError> {
        if geometry.lamp_heights_mm.len() != HEIGHTS {
            return Err(crate::config::ValidationError::new(
                "rig.geometry.lamp_heights_mm",
                format!("must have {HEIGHTS} entries"),
            )
            .into());
        }
        if !(exposure_s.is_finite() && exposure_s > 0.0) {
            return Err(crate::config::ValidationError::new(
                "camera.exposures_s[0]",
                "must be > 0",
            )
            .into());
        }
        let truth = GroundTruth::compute(&scene, &camera);
        if truth.object_pixels() == 0 {
            return Err(SynthError::EmptyMask {
                width: camera.width(),
                height: camera.height(),
            });
        }
        Ok(SyntheticCamera {
            scene,
            camera,
            geometry,
            scale: FULL_SCALE * exposure_s,
            truth,
        })
    }

    /// The synthetic camera of a (validated) config: `[camera.synthetic]`, the camera, the rig.
    pub fn from_config(config: &Config) -> Result<SyntheticCamera, SynthError> {
        config.validate()?;
        SyntheticCamera::new(
            Scene::from_config(config),
            camera_of(&config.camera)?,
            config.rig.geometry.clone(),
            config.camera.reference_exposure(),
        )
    }

    /// The nominal rig-frame bulb position at `height`, `angle_deg`.
    pub fn lamp_rig(&self, height: usize, angle_deg: f64) -> Result<Vector3<f64>, SynthError> {
        if !angle_deg.is_finite() {
            return Err(SynthError::Angle { angle_deg });
        }
        let z = *self
            .geometry
            .lamp_heights_mm
            .get(height)
            .ok_or(SynthError::Height {
                height,
                max: HEIGHTS - 1,
            })?;
        Ok(lamp_position(&self.geometry, z, angle_deg))
    }

    /// The TRUE object-frame light of the lamp at `height`, rig angle `angle_deg` (eq 17 and 18
    /// with the scene's true calibration).
    pub fn true_light(&self, height: usize, angle_deg: f64) -> Result<Light, SynthError> {
        let l_rig = self.lamp_rig(height, angle_deg)?;
        Ok(Light::fixed(
            self.scene.true_light_position(l_rig),
            self.scene.calibration.eta[height],
            self.scene.calibration.falloff,
        ))
    }

    /// The frame taken with the lamp at `height`, rig angle `angle_deg`.
    pub fn frame(&self, height: usize, angle_deg: f64) -> Result<RgbImage, SynthError> {
        Ok(self.frame_with_stats(height, angle_deg)?.0)
    }

    /// [`SyntheticCamera::frame`] with counts of saturated and usable observations.
    pub fn frame_with_stats(
        &self,
        height: usize,
        angle_deg: f64,
    ) -> Result<(RgbImage, FrameStats), SynthError> {
        self.exposed_with_stats(
            height,
            angle_deg,
            Exposure {
                seconds: self.scale / FULL_SCALE,
                slot: 0,
            },
        )
    }

    /// The frame of one exposure of a bracket: radiance scaled by its time, clipped at 255,
    /// with its own noise ([`exposure_key`]; slot 0 is [`SyntheticCamera::frame_with_stats`]
    /// at that time).
    pub fn exposed_with_stats(
        &self,
        height: usize,
        angle_deg: f64,
        exposure: Exposure,
    ) -> Result<(RgbImage, FrameStats), SynthError> {
        let light = self.true_light(height, angle_deg)?;
        let key = exposure_key(self.scene.seed, height, angle_deg, exposure.slot);
        Ok(render_frame(
            &self.scene,
            &self.truth,
            &light,
            key,
            FULL_SCALE * exposure.seconds,
        ))
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The camera frames are rendered through.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The per-pixel ground truth.
    pub fn truth(&self) -> &GroundTruth {
        &self.truth
    }

    /// Pixel value of the model's unit intensity.
    pub fn intensity_scale(&self) -> f64 {
        self.scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_size_scales_both_camera_forms_alike() {
        let base = Config::default().camera;
        let mut small = base.clone();
        Size::Small.apply(&mut small);
        assert_eq!((small.width, small.height), (256, 192));
        let mut explicit = base.clone();
        let p = base.projection_matrix();
        explicit.projection = Some(std::array::from_fn(|r| std::array::from_fn(|c| p[(r, c)])));
        Size::Small.apply(&mut explicit);
        let (a, b) = (small.projection_matrix(), explicit.projection_matrix());
        assert!((a - b).norm() < 1e-9 * a.norm(), "{a} vs {b}");
        // The image centre stays the image centre.
        let cam = camera_of(&small).expect("camera");
        let (u, v) = cam.project(&Vector3::zeros());
        assert!((u - 127.5).abs() < 1e-9 && (v - 95.5).abs() < 1e-9);
        let mut paper = base.clone();
        Size::Paper.apply(&mut paper);
        assert_eq!(paper, base);
    }
}
