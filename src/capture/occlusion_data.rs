//! Feeds each captured frame to the occlusion check: the session's mask and range data, the
//! camera, and the frame's saturated pixels.

use nalgebra::Vector3;

use super::occlusion::OcclusionScene;
use crate::config::Config;
use crate::geometry::Camera;
use crate::session::npy::Array;
use crate::session::store::SessionStore;

/// What the check needs from the session, loaded once.
pub struct OcclusionData {
    camera: Camera,
    mask: Vec<bool>,
    distance: Option<Vec<f32>>,
    saturation: u16,
}

impl OcclusionData {
    /// From the session's mask and range; `None` (no check) when they cannot be read, which
    /// the fit reports on its own.
    pub fn load(store: &SessionStore, config: &Config) -> Option<OcclusionData> {
        let m = store.manifest();
        let camera = Camera::new(
            nalgebra::Matrix3x4::from_fn(|r, c| m.camera.projection[r][c]),
            m.camera.width,
            m.camera.height,
        )
        .ok()?;
        let mask_img = image::open(store.dir().join(&m.mask)).ok()?.to_luma8();
        if (mask_img.width(), mask_img.height()) != (m.camera.width, m.camera.height) {
            return None;
        }
        let mask = mask_img.pixels().map(|p| p.0[0] > 127).collect();
        let distance = m
            .range
            .as_ref()
            .and_then(|r| Array::read(&store.dir().join(r)).ok())
            .map(|a| a.data);
        let full = if config.camera.bit_depth == 16 { 65535 } else { 255 };
        Some(OcclusionData {
            camera,
            mask,
            distance,
            saturation: config.camera.saturation_level.min(full) as u16,
        })
    }

    /// The flags of one encoded frame lit from `light_object`.
    pub fn flags(&self, bytes: &[u8], light_object: [f64; 3], config: &Config) -> Vec<String> {
        let Ok(image) = image::load_from_memory(bytes) else {
            return vec!["undecodable".into()];
        };
        let rgb = image.to_rgb16();
        let scale = if config.camera.bit_depth == 16 { 1 } else { 257 };
        let sat = u32::from(self.saturation) * scale;
        let arm_top = config
            .rig
            .geometry
            .lamp_heights_mm
            .iter()
            .copied()
            .fold(f64::MIN, f64::max);
        let scene = OcclusionScene {
            camera: &self.camera,
            mask: &self.mask,
            distance: self.distance.as_deref(),
            object_centre: Vector3::from(config.object.centre_mm),
            bulb_radius_mm: config.rig.geometry.bulb_radius_mm,
            arm_top_z: arm_top,
        };
        scene
            .check(Vector3::from(light_object), |u, v| {
                rgb.get_pixel(u, v).0.iter().any(|&c| u32::from(c) >= sat)
            })
            .flags()
    }
}
