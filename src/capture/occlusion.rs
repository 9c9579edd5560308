//! The occlusion check against the data: does the lit bulb, or the arm that carries it, show
//! inside the object's region of a frame? The plan already skips positions whose bulb enters the
//! view cone of the object's bounding sphere; this check uses the real mask and pixels, so it
//! also catches a bounding sphere that was too small or a rig that is not where it was commanded.
//!
//! Geometry: the bulb is a sphere of `bulb_radius` at the light position; the arm a vertical
//! segment from the bulb up to `arm_top_z` at the same (x, y) (object frame, z up). Either is
//! flagged when its image overlaps mask pixels and it is nearer to the camera than the object
//! there. Data: the fraction of saturated mask pixels inside the bulb's image disk.

use nalgebra::Vector3;

use crate::geometry::Camera;

/// What the check found for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OcclusionFinding {
    /// Mask pixels covered by the bulb's image disk, with the bulb in front of the object.
    pub bulb_pixels: usize,
    /// Mask pixels crossed by the arm's image, with the arm in front of the object.
    pub arm_pixels: usize,
    /// Fraction of saturated pixels among the mask pixels inside the bulb's disk (the data's
    /// evidence that the bulb is really in view), 0 when the disk misses the mask.
    pub saturated_fraction: f64,
}

impl OcclusionFinding {
    /// The frame flags this finding warrants (`occluded:bulb`, `occluded:arm`).
    pub fn flags(&self) -> Vec<String> {
        let mut flags = Vec::new();
        if self.bulb_pixels > 0 {
            flags.push("occluded:bulb".to_string());
        }
        if self.arm_pixels > 0 {
            flags.push("occluded:arm".to_string());
        }
        flags
    }
}

/// The inputs that do not change from frame to frame.
pub struct OcclusionScene<'a> {
    pub camera: &'a Camera,
    /// Row-major, `width * height`, true on the object.
    pub mask: &'a [bool],
    /// Distance along each pixel's ray to the object (mm), NaN where unknown; `None` uses the
    /// distance to `object_centre` for every pixel.
    pub distance: Option<&'a [f32]>,
    pub object_centre: Vector3<f64>,
    pub bulb_radius_mm: f64,
    /// Top of the arm (object frame z); the arm is not checked when it is below the bulb.
    pub arm_top_z: f64,
}

impl OcclusionScene<'_> {
    /// Checks one frame lit from `light` (object frame); `saturated(u, v)` says whether the
    /// frame's pixel is at the saturation level.
    pub fn check(
        &self,
        light: Vector3<f64>,
        saturated: impl Fn(u32, u32) -> bool,
    ) -> OcclusionFinding {
        let (w, h) = (self.camera.width(), self.camera.height());
        let centre = self.camera.centre();
        let object_distance = (self.object_centre - centre).norm();
        let distance_at = |u: u32, v: u32| -> f64 {
            let i = (v * w + u) as usize;
            match self.distance {
                Some(d) if d[i].is_finite() => f64::from(d[i]),
                _ => object_distance,
            }
        };
        let mut finding = OcclusionFinding::default();
        let bulb_distance = (light - centre).norm();
        if self.camera.depth(&light) > self.bulb_radius_mm {
            let (bu, bv) = self.camera.project(&light);
            // Angular radius of the bulb, turned into pixels along the ray to its centre.
            let ray = (light - centre) / bulb_distance;
            let edge = ray
                .cross(&Vector3::z())
                .try_normalize(1e-9)
                .unwrap_or(Vector3::x());
            let (eu, ev) = self.camera.project(&(light + edge * self.bulb_radius_mm));
            let radius_px = ((eu - bu).powi(2) + (ev - bv).powi(2)).sqrt().max(0.5);
            let (mut inside, mut sat) = (0usize, 0usize);
            for_pixels_in_disk(bu, bv, radius_px, w, h, |u, v| {
                if self.mask[(v * w + u) as usize] {
                    inside += 1;
                    if saturated(u, v) {
                        sat += 1;
                    }
                    if bulb_distance - self.bulb_radius_mm < distance_at(u, v) {
                        finding.bulb_pixels += 1;
                    }
                }
            });
            if inside > 0 {
                finding.saturated_fraction = sat as f64 / inside as f64;
            }
        }
        if self.arm_top_z > light.z {
            // Sample the arm densely in the image (half-pixel steps).
            let top = Vector3::new(light.x, light.y, self.arm_top_z);
            if self.camera.depth(&top) > 0.0 && self.camera.depth(&light) > 0.0 {
                let (u0, v0) = self.camera.project(&light);
                let (u1, v1) = self.camera.project(&top);
                let steps = ((u1 - u0).abs().max((v1 - v0).abs()) * 2.0)
                    .ceil()
                    .clamp(1.0, 1e5) as usize;
                let mut last = None;
                for k in 0..=steps {
                    let s = k as f64 / steps as f64;
                    let (u, v) = (u0 + s * (u1 - u0), v0 + s * (v1 - v0));
                    if !self.camera.contains(u, v) {
                        continue;
                    }
                    let (pu, pv) = (u.round() as u32, v.round() as u32);
                    if pu >= w || pv >= h || last == Some((pu, pv)) {
                        continue;
                    }
                    last = Some((pu, pv));
                    let point = light + (top - light) * s;
                    if self.mask[(pv * w + pu) as usize]
                        && (point - centre).norm() < distance_at(pu, pv)
                    {
                        finding.arm_pixels += 1;
                    }
                }
            }
        }
        finding
    }
}

fn for_pixels_in_disk(cu: f64, cv: f64, r: f64, w: u32, h: u32, mut f: impl FnMut(u32, u32)) {
    let (u_lo, u_hi) = (
        (cu - r).floor().max(0.0),
        (cu + r).ceil().min(f64::from(w) - 1.0),
    );
    let (v_lo, v_hi) = (
        (cv - r).floor().max(0.0),
        (cv + r).ceil().min(f64::from(h) - 1.0),
    );
    if u_lo > u_hi || v_lo > v_hi {
        return;
    }
    for v in v_lo as u32..=v_hi as u32 {
        for u in u_lo as u32..=u_hi as u32 {
            if (f64::from(u) - cu).powi(2) + (f64::from(v) - cv).powi(2) <= r * r {
                f(u, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera::look_at(
            400.0,
            400.0,
            79.5,
            59.5,
            160,
            120,
            Vector3::new(1000.0, 0.0, 0.0),
            Vector3::zeros(),
            Vector3::z(),
        )
        .unwrap()
    }

    /// A disk-shaped mask: the image of a 100 mm sphere at the origin.
    fn sphere_mask(cam: &Camera) -> Vec<bool> {
        let c = cam.centre();
        let mut mask = vec![false; 160 * 120];
        for v in 0..120 {
            for u in 0..160 {
                let ray = cam.ray(f64::from(u), f64::from(v));
                let b = ray.dot(&c);
                mask[(v * 160 + u) as usize] = b * b - (c.norm_squared() - 100.0 * 100.0) >= 0.0;
            }
        }
        mask
    }

    #[test]
    fn bulb_between_camera_and_object_is_flagged_and_one_beside_or_behind_is_not() {
        let cam = camera();
        let mask = sphere_mask(&cam);
        let scene = OcclusionScene {
            camera: &cam,
            mask: &mask,
            distance: None,
            object_centre: Vector3::zeros(),
            bulb_radius_mm: 20.0,
            arm_top_z: -1e9,
        };
        let front = scene.check(Vector3::new(500.0, 0.0, 0.0), |_, _| true);
        assert!(front.bulb_pixels > 50, "{front:?}");
        assert!((front.saturated_fraction - 1.0).abs() < 1e-12);
        assert_eq!(front.flags(), ["occluded:bulb"]);
        let beside = scene.check(Vector3::new(500.0, 400.0, 0.0), |_, _| true);
        assert_eq!(beside.bulb_pixels, 0, "{beside:?}");
        let behind = scene.check(Vector3::new(-500.0, 0.0, 0.0), |_, _| false);
        assert_eq!(
            behind.bulb_pixels, 0,
            "behind the object: hidden, {behind:?}"
        );
        assert!(behind.flags().is_empty());
    }

    #[test]
    fn arm_crossing_the_object_is_flagged() {
        let cam = camera();
        let mask = sphere_mask(&cam);
        let scene = OcclusionScene {
            camera: &cam,
            mask: &mask,
            distance: None,
            object_centre: Vector3::zeros(),
            bulb_radius_mm: 20.0,
            arm_top_z: 1000.0,
        };
        // Bulb below the object's image, arm rising through it in front of the object.
        let hit = scene.check(Vector3::new(500.0, 0.0, -400.0), |_, _| false);
        assert!(hit.arm_pixels > 10 && hit.bulb_pixels == 0, "{hit:?}");
        // Arm to the side: never over the mask.
        let miss = scene.check(Vector3::new(500.0, 300.0, -400.0), |_, _| false);
        assert_eq!(miss.arm_pixels, 0, "{miss:?}");
    }
}
