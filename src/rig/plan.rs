//! The capture plan: which (lamp height, rotation angle) positions a session visits, in which
//! order, where each light is in the rig and object frames, and which positions are skipped
//! because the bulb would come between the camera and the object. Pure: no I/O.
//!
//! Order: heights in `plan.heights` order (then heights only named by `force_include`,
//! ascending); within a height the angles ascend, or with `order = "serpentine"` (the default)
//! alternate ascending / descending so that the arm never rewinds between heights (changing
//! height only switches lamps: a rewind of a 170° sweep costs ~6 s at 30 deg/s per height).
//!
//! Occlusion, in the object frame (lights mapped by the calibration in force, eq 17): the view
//! cone of the object has its apex at the camera centre `e`, its axis towards the object's
//! bounding-sphere centre `c` at distance `D = |c - e|`, and half-angle `α = asin(R / D)`. A
//! bulb, a sphere of radius `r = bulb_radius + margin` at `b`, is seen from `e` within the cone
//! of half-angle `β = asin(r / |b - e|)` around `b - e`; the two cones share rays exactly when
//! the angle `φ` between their axes is below `α + β`. The bulb occludes when it shares rays with
//! the view cone and is in front of the object: its distance along the view axis,
//! `(b - e) · (c - e) / D`, is less than `D`. A camera inside the bulb sphere always occludes.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::{Config, GeometryConfig, PlanOrder, PositionRef, ValidationError};

/// Angles closer than this (degrees) name the same position in override lists.
pub const ANGLE_TOLERANCE_DEG: f64 = 1e-6;

/// Why a plan could not be made.
#[derive(Debug, Error)]
pub enum PlanError {
    /// The configuration is invalid.
    #[error("invalid config: {0}")]
    Config(#[from] ValidationError),
    /// A `force_skip` entry names no position of the angle grid (likely a typo).
    #[error(
        "plan.force_skip[{entry}] (height {height}, angle {angle_deg}°) matches no planned position"
    )]
    UnmatchedSkip {
        /// Index in `plan.force_skip`.
        entry: usize,
        /// Its height index.
        height: usize,
        /// Its angle.
        angle_deg: f64,
    },
    /// The same position is both forced in and forced out.
    #[error(
        "plan.force_include[{include}] and plan.force_skip[{skip}] both name height {height}, angle {angle_deg}°"
    )]
    Conflict {
        /// Index in `plan.force_include`.
        include: usize,
        /// Index in `plan.force_skip`.
        skip: usize,
        /// The height index.
        height: usize,
        /// The angle.
        angle_deg: f64,
    },
    /// Every position was skipped.
    #[error("the plan has no positions: all {skipped} candidate positions are skipped")]
    Empty {
        /// How many were skipped.
        skipped: usize,
    },
}

/// One position to capture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Position {
    /// Capture order, 0-based and contiguous.
    pub index: usize,
    /// Lamp height index 0..5.
    pub height: usize,
    /// Rotation angle commanded, degrees.
    pub angle_deg: f64,
    /// Nominal bulb centre in the rig frame (mm).
    pub light_rig: [f64; 3],
    /// The same light in the object frame via the calibration in force (eq 17).
    pub light_object: [f64; 3],
    /// Listed in `plan.force_include` (captured whatever the occlusion test says).
    pub forced: bool,
}

/// Why a grid position is not captured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SkipReason {
    /// The bulb would come between the camera and the object.
    Occludes {
        /// Angle between the camera→bulb direction and the camera→object axis.
        angle_off_axis_deg: f64,
        /// Half-angle of the object's view cone, asin(R / D).
        cone_half_angle_deg: f64,
        /// Half-angle under which the bulb (with margin) is seen from the camera.
        bulb_half_angle_deg: f64,
    },
    /// Listed in `plan.force_skip`.
    Forced,
}

/// A grid position that is not captured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    /// Lamp height index.
    pub height: usize,
    /// Rotation angle, degrees.
    pub angle_deg: f64,
    /// Bulb centre in the rig frame.
    pub light_rig: [f64; 3],
    /// Bulb centre in the object frame.
    pub light_object: [f64; 3],
    /// Why it is skipped.
    pub reason: SkipReason,
}

/// The full plan: positions in capture order and the skipped ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Positions to capture, in order.
    pub positions: Vec<Position>,
    /// Grid positions not captured, in grid order.
    pub skipped: Vec<Skipped>,
    /// Visiting order used.
    pub order: PlanOrder,
    /// Camera centre used for the occlusion test (object frame).
    pub camera_eye_mm: [f64; 3],
    /// Half-angle of the object's view cone.
    pub cone_half_angle_deg: f64,
}

/// The result of testing one bulb against the camera's view cone of the object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occlusion {
    /// Whether the bulb comes between the camera and the object.
    pub occludes: bool,
    /// φ: angle between the camera→bulb direction and the view axis.
    pub angle_off_axis_deg: f64,
    /// α = asin(R / D).
    pub cone_half_angle_deg: f64,
    /// β = asin(r / |b - e|) (90° when the camera is inside the bulb sphere).
    pub bulb_half_angle_deg: f64,
    /// Distance of the bulb centre along the view axis from the camera.
    pub axial_mm: f64,
}

/// Nominal bulb centre (rig frame) at lamp height `z_mm` and rotation `angle_deg`:
/// `axis + radius (cos a, sin a)`, z.
pub fn lamp_position(geometry: &GeometryConfig, z_mm: f64, angle_deg: f64) -> Vector3<f64> {
    let a = angle_deg.to_radians();
    Vector3::new(
        geometry.axis_mm[0] + geometry.radius_mm * a.cos(),
        geometry.axis_mm[1] + geometry.radius_mm * a.sin(),
        z_mm,
    )
}

/// Test a bulb sphere (centre `bulb`, radius `bulb_radius`) against the view cone from `eye` to
/// the sphere (`centre`, `radius`); see the module comment. Requires `|centre - eye| > radius`.
pub fn occlusion(
    eye: Vector3<f64>,
    centre: Vector3<f64>,
    radius: f64,
    bulb: Vector3<f64>,
    bulb_radius: f64,
) -> Occlusion {
    let to_object = centre - eye;
    let dist = to_object.norm();
    let axis = to_object / dist;
    let alpha = (radius / dist).clamp(-1.0, 1.0).asin();
    let d = bulb - eye;
    let d_len = d.norm();
    let axial = d.dot(&axis);
    let phi = d.cross(&axis).norm().atan2(axial);
    let inside = d_len <= bulb_radius;
    let beta = if inside {
        std::f64::consts::FRAC_PI_2
    } else {
        (bulb_radius / d_len).asin()
    };
    let occludes = inside || (phi < alpha + beta && axial < dist);
    Occlusion {
        occludes,
        angle_off_axis_deg: phi.to_degrees(),
        cone_half_angle_deg: alpha.to_degrees(),
        bulb_half_angle_deg: beta.to_degrees(),
        axial_mm: axial,
    }
}

fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= ANGLE_TOLERANCE_DEG
}

fn matches(r: &PositionRef, height: usize, angle: f64) -> bool {
    r.height == height && same(r.angle_deg, angle)
}

impl Plan {
    /// Enumerate, test and order the positions of `config` (validated first).
    pub fn from_config(config: &Config) -> Result<Plan, PlanError> {
        config.validate()?;
        let p = &config.plan;
        for (i, inc) in p.force_include.iter().enumerate() {
            if let Some(j) = p
                .force_skip
                .iter()
                .position(|s| matches(s, inc.height, inc.angle_deg))
            {
                return Err(PlanError::Conflict {
                    include: i,
                    skip: j,
                    height: inc.height,
                    angle_deg: inc.angle_deg,
                });
            }
        }
        let grid = p.angles();
        for (i, s) in p.force_skip.iter().enumerate() {
            let on_grid =
                p.heights.contains(&s.height) && grid.iter().any(|&a| same(a, s.angle_deg));
            if !on_grid {
                return Err(PlanError::UnmatchedSkip {
                    entry: i,
                    height: s.height,
                    angle_deg: s.angle_deg,
                });
            }
        }

        let calibration = config.calibration();
        let eye = config.camera.eye();
        let centre = Vector3::from(config.object.centre_mm);
        let radius = config.object.radius_mm;
        let bulb_r = config.rig.geometry.bulb_radius_mm + p.occlusion_margin_mm;
        let cone_half_angle_deg = (radius / (centre - eye).norm()).asin().to_degrees();

        // Heights in capture order: the plan's, then any only named by force_include.
        let mut heights = p.heights.clone();
        let mut extra: Vec<usize> = p
            .force_include
            .iter()
            .map(|f| f.height)
            .filter(|h| !heights.contains(h))
            .collect();
        extra.sort_unstable();
        extra.dedup();
        heights.extend(extra);

        let mut positions = Vec::new();
        let mut skipped = Vec::new();
        for (k, &h) in heights.iter().enumerate() {
            // lamp_heights_mm has HEIGHTS entries and h < HEIGHTS: both validated.
            let z = config.rig.geometry.lamp_heights_mm[h];
            let mut angles: Vec<(f64, bool)> = if p.heights.contains(&h) {
                grid.iter().map(|&a| (a, false)).collect()
            } else {
                Vec::new()
            };
            for f in p.force_include.iter().filter(|f| f.height == h) {
                match angles.iter_mut().find(|(a, _)| same(*a, f.angle_deg)) {
                    Some(entry) => entry.1 = true,
                    None => angles.push((f.angle_deg, true)),
                }
            }
            angles.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut row = Vec::new();
            for (angle, forced) in angles {
                let rig = lamp_position(&config.rig.geometry, z, angle);
                let obj = calibration.apply(rig);
                let light_rig: [f64; 3] = rig.into();
                let light_object: [f64; 3] = obj.into();
                let reason = if p.force_skip.iter().any(|s| matches(s, h, angle)) {
                    Some(SkipReason::Forced)
                } else {
                    let o = occlusion(eye, centre, radius, obj, bulb_r);
                    (o.occludes && !forced).then_some(SkipReason::Occludes {
                        angle_off_axis_deg: o.angle_off_axis_deg,
                        cone_half_angle_deg: o.cone_half_angle_deg,
                        bulb_half_angle_deg: o.bulb_half_angle_deg,
                    })
                };
                match reason {
                    Some(reason) => skipped.push(Skipped {
                        height: h,
                        angle_deg: angle,
                        light_rig,
                        light_object,
                        reason,
                    }),
                    None => row.push(Position {
                        index: 0,
                        height: h,
                        angle_deg: angle,
                        light_rig,
                        light_object,
                        forced,
                    }),
                }
            }
            if p.order == PlanOrder::Serpentine && k % 2 == 1 {
                row.reverse();
            }
            positions.extend(row);
        }
        if positions.is_empty() {
            return Err(PlanError::Empty {
                skipped: skipped.len(),
            });
        }
        for (i, pos) in positions.iter_mut().enumerate() {
            pos.index = i;
        }
        Ok(Plan {
            positions,
            skipped,
            order: p.order,
            camera_eye_mm: eye.into(),
            cone_half_angle_deg,
        })
    }

    /// Total rotation travel (degrees) of visiting the positions in order, from the first one.
    pub fn rotation_travel_deg(&self) -> f64 {
        self.positions
            .windows(2)
            .map(|w| (w[1].angle_deg - w[0].angle_deg).abs())
            .sum()
    }

    /// A human-readable table of the positions.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:>5} {:>6} {:>8} {:>8}  {:>27}  {:>27}\n",
            "index", "height", "z mm", "angle", "light rig x y z (mm)", "light object x y z (mm)"
        );
        for p in &self.positions {
            s.push_str(&format!(
                "{:>5} {:>6} {:>8.1} {:>8.2}  {:>8.1} {:>8.1} {:>9.1}  {:>8.1} {:>8.1} {:>9.1}{}\n",
                p.index,
                p.height,
                p.light_rig[2],
                p.angle_deg,
                p.light_rig[0],
                p.light_rig[1],
                p.light_rig[2],
                p.light_object[0],
                p.light_object[1],
                p.light_object[2],
                if p.forced { "  (forced)" } else { "" }
            ));
        }
        s
    }

    /// One line: how many positions, how many skipped and which.
    pub fn summary(&self) -> String {
        let forced = self.positions.iter().filter(|p| p.forced).count();
        let mut heights: Vec<usize> = self.positions.iter().map(|p| p.height).collect();
        heights.dedup();
        let heights: Vec<String> = heights.iter().map(|h| h.to_string()).collect();
        let which: Vec<String> = self
            .skipped
            .iter()
            .map(|s| {
                let why = match s.reason {
                    SkipReason::Occludes { .. } => "occludes",
                    SkipReason::Forced => "force_skip",
                };
                format!("h{} {}° ({why})", s.height, s.angle_deg)
            })
            .collect();
        let mut line = format!(
            "{} positions on heights [{}] ({} forced in), {} skipped",
            self.positions.len(),
            heights.join(", "),
            forced,
            self.skipped.len()
        );
        if !which.is_empty() {
            line.push_str(": ");
            line.push_str(&which.join(", "));
        }
        line.push_str(&format!(
            "; {:.0}° of rotation ({:?} order)",
            self.rotation_travel_deg(),
            self.order
        ));
        line.to_lowercase()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Calibration;
    use std::collections::BTreeSet;

    /// The paper's rig: six heights, full turn in 5° steps, camera at the object's height.
    fn paper_rig() -> Config {
        let mut c = Config::default();
        c.plan.heights = vec![0, 1, 2, 3, 4, 5];
        c.plan.start_deg = -180.0;
        c.plan.stop_deg = 175.0;
        c.plan.step_deg = 5.0;
        c.plan.order = PlanOrder::Ascending;
        c.rig.geometry.bulb_radius_mm = 30.0;
        c.plan.occlusion_margin_mm = 10.0;
        c
    }

    /// Key of a position for set comparison: (height, angle in hundredths of a degree).
    fn key(h: usize, angle: f64) -> (usize, i64) {
        (h, (angle * 100.0).round() as i64)
    }

    /// Independent ground truth: sample the bulb sphere's surface (Fibonacci lattice) and cast
    /// the ray from the eye through each sample against the object sphere. The bulb occludes
    /// when any sample's ray hits the object and the bulb's centre is nearer along the view axis
    /// than the object's centre.
    fn sampled_occludes(
        eye: Vector3<f64>,
        c: Vector3<f64>,
        r_obj: f64,
        b: Vector3<f64>,
        r: f64,
    ) -> bool {
        let axis = (c - eye).normalize();
        if (b - eye).dot(&axis) >= (c - eye).norm() {
            return false;
        }
        let n = 4000;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n).any(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rho = (1.0 - z * z).sqrt();
            let th = golden * i as f64;
            let p = b + r * Vector3::new(rho * th.cos(), rho * th.sin(), z);
            ray_hits_sphere(eye, p - eye, c, r_obj)
        })
    }

    fn ray_hits_sphere(o: Vector3<f64>, dir: Vector3<f64>, c: Vector3<f64>, r: f64) -> bool {
        let u = dir.normalize();
        let oc = o - c;
        let b = u.dot(&oc);
        let disc = b * b - (oc.norm_squared() - r * r);
        disc >= 0.0 && (-b + disc.sqrt()) > 0.0
    }

    fn expected_skips(c: &Config) -> BTreeSet<(usize, i64)> {
        let eye = c.camera.eye();
        let centre = Vector3::from(c.object.centre_mm);
        let r = c.rig.geometry.bulb_radius_mm + c.plan.occlusion_margin_mm;
        let cal = c.calibration();
        let mut out = BTreeSet::new();
        for &h in &c.plan.heights {
            for a in c.plan.angles() {
                let z = c.rig.geometry.lamp_heights_mm[h];
                let t = a.to_radians();
                let rad = c.rig.geometry.radius_mm;
                let rig = Vector3::new(rad * t.cos(), rad * t.sin(), z);
                let b = cal.apply(rig);
                if sampled_occludes(eye, centre, c.object.radius_mm, b, r) {
                    out.insert(key(h, a));
                }
            }
        }
        out
    }

    fn skipped_set(plan: &Plan) -> BTreeSet<(usize, i64)> {
        plan.skipped
            .iter()
            .map(|s| key(s.height, s.angle_deg))
            .collect()
    }

    #[test]
    fn paper_rig_skips_exactly_the_geometrically_occluding_positions() {
        let c = paper_rig();
        let plan = Plan::from_config(&c).expect("plan");
        let expected = expected_skips(&c);
        assert_eq!(skipped_set(&plan), expected);
        // Near the camera direction only, on the camera-height lamp only: here |angle| <= 10°.
        assert!(!expected.is_empty());
        assert!(
            expected.iter().all(|&(h, a)| h == 1 && a.abs() <= 1000),
            "{expected:?}"
        );
        // Bulbs behind the object (angle 180) are on the view axis but not in front: captured.
        assert!(plan
            .positions
            .iter()
            .any(|p| p.height == 1 && (p.angle_deg + 180.0).abs() < 1e-9));
        assert_eq!(plan.positions.len() + plan.skipped.len(), 6 * 72);
    }

    #[test]
    fn off_axis_camera_and_big_bulb_match_sampling() {
        let mut c = paper_rig();
        // Camera at 30° around the rig, slightly above the object; a large bulb.
        let a = 30f64.to_radians();
        c.camera.eye_mm = [1000.0 * a.cos(), 1000.0 * a.sin(), 60.0];
        c.rig.geometry.bulb_radius_mm = 60.0;
        c.plan.occlusion_margin_mm = 15.0;
        let plan = Plan::from_config(&c).expect("plan");
        let expected = expected_skips(&c);
        assert_eq!(skipped_set(&plan), expected);
        assert!(expected.len() >= 5, "{expected:?}");
        assert!(
            expected.iter().all(|&(_, a)| (a - 3000).abs() <= 2500),
            "{expected:?}"
        );
    }

    #[test]
    fn skipped_bulbs_are_inside_the_view_cone_and_high_lamps_never_skip() {
        let c = paper_rig();
        let plan = Plan::from_config(&c).expect("plan");
        let eye = c.camera.eye();
        let centre = Vector3::from(c.object.centre_mm);
        let r = c.rig.geometry.bulb_radius_mm + c.plan.occlusion_margin_mm;
        for s in &plan.skipped {
            let b = Vector3::from(s.light_object);
            // The point of the bulb sphere nearest the view axis direction lies in the cone.
            let d = b - eye;
            let axis = (centre - eye).normalize();
            let perp = d - axis * d.dot(&axis);
            let nearest = if perp.norm() < 1e-9 {
                b
            } else {
                b - perp.normalize() * r.min(perp.norm())
            };
            assert!(
                ray_hits_sphere(eye, nearest - eye, centre, c.object.radius_mm),
                "skipped bulb at h{} {}° does not reach the view cone",
                s.height,
                s.angle_deg
            );
            let SkipReason::Occludes {
                angle_off_axis_deg,
                cone_half_angle_deg,
                ..
            } = s.reason
            else {
                panic!("unexpected reason {:?}", s.reason);
            };
            assert!((cone_half_angle_deg - 0.1f64.asin().to_degrees()).abs() < 1e-9);
            assert!(angle_off_axis_deg < 15.0);
        }
        // Heights 3..5 (500, 750, 1000 mm above a camera at z = 0) are never skipped.
        for h in 3..6 {
            let n = plan.positions.iter().filter(|p| p.height == h).count();
            assert_eq!(n, 72, "height {h}");
        }
    }

    #[test]
    fn default_plan_is_paper_sized_and_serpentine() {
        let c = Config::embedded_default().expect("default");
        let plan = Plan::from_config(&c).expect("plan");
        assert_eq!(plan.positions.len(), 102);
        let skipped: Vec<(usize, i64)> = plan
            .skipped
            .iter()
            .map(|s| key(s.height, s.angle_deg))
            .collect();
        assert_eq!(skipped, vec![(1, -500), (1, 0), (1, 500)]);
        assert!(plan
            .positions
            .iter()
            .enumerate()
            .all(|(i, p)| p.index == i && !p.forced));
        // Serpentine: height 1 ascends, 2 descends, 3 ascends; no rewind between heights.
        let first: Vec<f64> = plan
            .positions
            .iter()
            .filter(|p| p.height == 2)
            .map(|p| p.angle_deg)
            .collect();
        assert!(first.windows(2).all(|w| w[1] < w[0]));
        assert!((plan.rotation_travel_deg() - 3.0 * 170.0).abs() < 1e-9);
        let mut asc = c.clone();
        asc.plan.order = PlanOrder::Ascending;
        let asc = Plan::from_config(&asc).expect("plan");
        assert!((asc.rotation_travel_deg() - 5.0 * 170.0).abs() < 1e-9);
        // Light positions: radius 500 about the axis at the lamp's height.
        for p in &plan.positions {
            let t = p.angle_deg.to_radians();
            let z = c.rig.geometry.lamp_heights_mm[p.height];
            let want = [500.0 * t.cos(), 500.0 * t.sin(), z];
            assert!(
                (0..3).all(|i| (p.light_rig[i] - want[i]).abs() < 1e-9),
                "{p:?}"
            );
        }
    }

    #[test]
    fn calibration_maps_lights_into_the_object_frame() {
        let c = Config::embedded_default().expect("default");
        let plan = Plan::from_config(&c).expect("plan");
        assert!(plan.positions.iter().all(|p| p.light_object == p.light_rig));
        let mut c2 = c.clone();
        let cal = Calibration {
            q: [0.99, 0.02, -0.03, 0.05],
            t: [12.0, -7.5, 20.0],
            eta: [1.0; 6],
            ..Calibration::IDENTITY
        };
        c2.calibration = cal.into();
        let plan2 = Plan::from_config(&c2).expect("plan");
        assert!(!plan2.positions.is_empty());
        for p in &plan2.positions {
            let want = cal.apply(Vector3::from(p.light_rig));
            assert!(
                (Vector3::from(p.light_object) - want).norm() < 1e-9,
                "{p:?}"
            );
            assert!((Vector3::from(p.light_object) - Vector3::from(p.light_rig)).norm() > 1.0);
        }
        // The occlusion test uses the calibrated positions: compare with sampling again.
        let mut c3 = paper_rig();
        c3.calibration = cal.into();
        let plan3 = Plan::from_config(&c3).expect("plan");
        assert_eq!(skipped_set(&plan3), expected_skips(&c3));
    }

    #[test]
    fn overrides_are_applied_and_flagged() {
        let mut c = Config::embedded_default().expect("default");
        c.plan.force_include = vec![
            PositionRef {
                height: 1,
                angle_deg: 0.0,
            },
            PositionRef {
                height: 4,
                angle_deg: 2.5,
            },
        ];
        c.plan.force_skip = vec![PositionRef {
            height: 3,
            angle_deg: 85.0,
        }];
        let plan = Plan::from_config(&c).expect("plan");
        assert_eq!(plan.positions.len(), 102 + 1 + 1 - 1);
        let forced: Vec<(usize, i64)> = plan
            .positions
            .iter()
            .filter(|p| p.forced)
            .map(|p| key(p.height, p.angle_deg))
            .collect();
        assert_eq!(forced, vec![(1, 0), (4, 250)]);
        assert!(plan
            .skipped
            .iter()
            .any(|s| s.height == 3 && s.angle_deg == 85.0 && s.reason == SkipReason::Forced));
        assert_eq!(plan.positions.last().map(|p| p.height), Some(4));

        let mut bad = c.clone();
        bad.plan.force_skip = vec![PositionRef {
            height: 1,
            angle_deg: 2.0,
        }];
        let e = Plan::from_config(&bad).expect_err("unmatched").to_string();
        assert!(
            e.contains("plan.force_skip[0]") && e.contains("matches no planned position"),
            "{e}"
        );
        let mut bad = c.clone();
        bad.plan.force_skip = vec![PositionRef {
            height: 1,
            angle_deg: 0.0,
        }];
        let e = Plan::from_config(&bad).expect_err("conflict").to_string();
        assert!(
            e.contains("plan.force_include[0] and plan.force_skip[0]"),
            "{e}"
        );
    }

    #[test]
    fn plan_serialises_to_json_and_back() {
        let plan = Plan::from_config(&Config::default()).expect("plan");
        let json = serde_json::to_string(&plan).expect("json");
        assert!(json.contains("\"kind\":\"occludes\""));
        let back: Plan = serde_json::from_str(&json).expect("parse");
        // serde_json may round the last bit of a float: compare to 1e-9.
        assert_eq!(back.positions.len(), plan.positions.len());
        assert_eq!(back.skipped.len(), plan.skipped.len());
        for (a, b) in back.positions.iter().zip(&plan.positions) {
            assert_eq!((a.index, a.height, a.forced), (b.index, b.height, b.forced));
            assert!((a.angle_deg - b.angle_deg).abs() < 1e-9);
            let d = Vector3::from(a.light_object) - Vector3::from(b.light_object);
            assert!(d.norm() < 1e-9);
        }
        assert!(matches!(
            back.skipped[0].reason,
            SkipReason::Occludes { .. }
        ));
        let summary = plan.summary();
        assert!(summary.starts_with("102 positions"), "{summary}");
        assert!(
            summary.contains("3 skipped: h1 -5° (occludes), h1 0° (occludes), h1 5° (occludes)"),
            "{summary}"
        );
        assert_eq!(plan.table().lines().count(), 103);
    }

    #[test]
    fn invalid_config_is_an_error_not_a_panic() {
        let mut c = Config::default();
        c.rig.geometry.lamp_heights_mm.pop();
        let e = Plan::from_config(&c).expect_err("invalid").to_string();
        assert!(
            e.contains("rig.geometry.lamp_heights_mm must have 6 entries"),
            "{e}"
        );
    }
}
