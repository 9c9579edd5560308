//! Validation of a parsed [`Config`]: every value in range, the first bad field named.

use std::net::SocketAddr;

use nalgebra::{Matrix3, Vector3};

use super::camera::{EXPOSURE_PLACEHOLDERS, MAX_EXPOSURES, POSE_KEYS};
use super::*;

impl Config {
    /// Check every value; the first bad field otherwise.
    pub fn validate(&self) -> Result<(), ValidationError> {
        self.validate_rig()?;
        self.validate_plan()?;
        self.validate_camera()?;
        self.validate_object()?;
        self.calibration()
            .validate()
            .map_err(|msg| split_calibration_message(&msg))?;
        if let Some(c) = &self.camera.synthetic.rig_calibration {
            c.calibration()
                .validate()
                .map_err(|msg| ValidationError::new("camera.synthetic.rig_calibration", msg))?;
        }
        self.validate_acceptance()?;
        self.validate_server()
    }

    fn validate_rig(&self) -> Result<(), ValidationError> {
        let rig = &self.rig;
        if rig.port.trim().is_empty() {
            return Err(ValidationError::new(
                "rig.port",
                "must be \"sim\" or a serial device path",
            ));
        }
        positive_int("rig.baud", rig.baud as u64)?;
        positive_int("rig.reply_timeout_ms", rig.reply_timeout_ms)?;
        positive("rig.reconnect_s", rig.reconnect_s)?;
        if rig.reconnect_s > 86_400.0 {
            return Err(ValidationError::new(
                "rig.reconnect_s",
                format!("({}) must be at most a day (86400)", rig.reconnect_s),
            ));
        }
        let sim = &rig.sim;
        positive("rig.sim.speedup", sim.speedup)?;
        positive("rig.sim.rotation_speed_deg_s", sim.rotation_speed_deg_s)?;
        positive("rig.sim.accel_deg_s2", sim.accel_deg_s2)?;
        finite_all("rig.sim.travel_limits_deg", &sim.travel_limits_deg)?;
        if sim.travel_limits_deg[0] >= sim.travel_limits_deg[1] {
            return Err(ValidationError::new(
                "rig.sim.travel_limits_deg",
                "must be [lowest, highest] with lowest < highest",
            ));
        }
        for (i, spec) in sim.faults.iter().enumerate() {
            if let Err(e) = spec.parse::<crate::rig::sim::faults::Fault>() {
                return Err(ValidationError::new(
                    format!("rig.sim.faults[{i}]"),
                    e.to_string(),
                ));
            }
        }
        let g = &rig.geometry;
        if g.lamp_heights_mm.len() != HEIGHTS {
            return Err(ValidationError::new(
                "rig.geometry.lamp_heights_mm",
                format!(
                    "must have {HEIGHTS} entries (one z per lamp height), found {}",
                    g.lamp_heights_mm.len()
                ),
            ));
        }
        finite_all("rig.geometry.lamp_heights_mm", &g.lamp_heights_mm)?;
        positive("rig.geometry.radius_mm", g.radius_mm)?;
        finite_all("rig.geometry.axis_mm", &g.axis_mm)?;
        non_negative("rig.geometry.bulb_radius_mm", g.bulb_radius_mm)?;
        Ok(())
    }

    fn validate_plan(&self) -> Result<(), ValidationError> {
        let p = &self.plan;
        if p.heights.is_empty() {
            return Err(ValidationError::new(
                "plan.heights",
                "must list at least one lamp height index",
            ));
        }
        for (i, &h) in p.heights.iter().enumerate() {
            height_index(&format!("plan.heights[{i}]"), h)?;
            if p.heights[..i].contains(&h) {
                return Err(ValidationError::new(
                    format!("plan.heights[{i}]"),
                    format!("repeats height {h}"),
                ));
            }
        }
        finite("plan.start_deg", p.start_deg)?;
        finite("plan.stop_deg", p.stop_deg)?;
        positive("plan.step_deg", p.step_deg)?;
        if p.stop_deg < p.start_deg {
            return Err(ValidationError::new(
                "plan.stop_deg",
                format!("must be >= plan.start_deg ({})", p.start_deg),
            ));
        }
        if (p.stop_deg - p.start_deg) / p.step_deg > MAX_ANGLES_PER_HEIGHT as f64 {
            return Err(ValidationError::new(
                "plan.step_deg",
                format!("gives more than {MAX_ANGLES_PER_HEIGHT} angles per height"),
            ));
        }
        let max = crate::session::format::MAX_FRAMES;
        let positions = p.heights.len().saturating_mul(p.angles().len());
        if positions > max {
            return Err(ValidationError::new(
                "plan.step_deg",
                format!(
                    "gives {positions} positions ({} heights x {} angles); a session holds at \
                     most {max}",
                    p.heights.len(),
                    p.angles().len()
                ),
            ));
        }
        non_negative("plan.occlusion_margin_mm", p.occlusion_margin_mm)?;
        for (list, entries) in [
            ("plan.force_include", &p.force_include),
            ("plan.force_skip", &p.force_skip),
        ] {
            for (i, e) in entries.iter().enumerate() {
                height_index(&format!("{list}[{i}].height"), e.height)?;
                finite(&format!("{list}[{i}].angle_deg"), e.angle_deg)?;
            }
        }
        if self.rig.is_simulated() {
            let [lo, hi] = self.rig.sim.travel_limits_deg;
            let check = |field: String, a: f64| {
                if a < lo - 1e-9 || a > hi + 1e-9 {
                    Err(ValidationError::new(
                        field,
                        format!("({a}) is outside rig.sim.travel_limits_deg [{lo}, {hi}]"),
                    ))
                } else {
                    Ok(())
                }
            };
            if let Some(&last) = p.angles().last() {
                check("plan.start_deg".into(), p.start_deg)?;
                check("plan.stop_deg".into(), last)?;
            }
            for (i, e) in p.force_include.iter().enumerate() {
                check(format!("plan.force_include[{i}].angle_deg"), e.angle_deg)?;
            }
        }
        Ok(())
    }

    fn validate_camera(&self) -> Result<(), ValidationError> {
        let c = &self.camera;
        match c.backend {
            CameraBackend::Synthetic => {}
            CameraBackend::Command => {
                if c.command.template.split_whitespace().next().is_none() {
                    return Err(ValidationError::new(
                        "camera.command.template",
                        "is empty: give the capture program and its arguments",
                    ));
                }
                if !c.command.template.contains("{path}") {
                    return Err(ValidationError::new(
                        "camera.command.template",
                        "must contain {path} (where the program writes the frame)",
                    ));
                }
            }
            CameraBackend::Watch => {
                if c.watch.dir.as_os_str().is_empty() {
                    return Err(ValidationError::new(
                        "camera.watch.dir",
                        "must name a directory",
                    ));
                }
            }
        }
        positive("camera.command.timeout_s", c.command.timeout_s)?;
        positive("camera.watch.timeout_s", c.watch.timeout_s)?;
        if !matches!(c.bit_depth, 8 | 16) {
            return Err(ValidationError::new(
                "camera.bit_depth",
                format!("must be 8 or 16, found {}", c.bit_depth),
            ));
        }
        let max = (1u32 << c.bit_depth) - 1;
        if c.saturation_level == 0 || c.saturation_level > max {
            return Err(ValidationError::new(
                "camera.saturation_level",
                format!(
                    "must be in 1..={max} for {}-bit frames, found {}",
                    c.bit_depth, c.saturation_level
                ),
            ));
        }
        check_exposures(c)?;
        positive("camera.read_noise", c.read_noise)?;
        if !(c.shot_noise.is_finite() && c.shot_noise >= 0.0) {
            return Err(ValidationError::new(
                "camera.shot_noise",
                format!("must be finite and >= 0, found {}", c.shot_noise),
            ));
        }
        positive_int("camera.width", c.width as u64)?;
        positive_int("camera.height", c.height as u64)?;
        crate::session::format::check_image_size(c.width, c.height)
            .map_err(|(field, why)| ValidationError::new(field, why))?;
        if let Some(p) = &c.projection {
            for (r, row) in p.iter().enumerate() {
                finite_all(&format!("camera.projection[{r}]"), row)?;
            }
            let m = Matrix3::from_fn(|r, col| p[r][col]);
            let scale = m.norm().max(f64::MIN_POSITIVE);
            if m.determinant().abs() <= 1e-12 * scale.powi(3) {
                return Err(ValidationError::new(
                    "camera.projection",
                    "has a singular left 3x3 (no camera centre)",
                ));
            }
            return Ok(());
        }
        positive("camera.fx", c.fx)?;
        positive("camera.fy", c.fy)?;
        finite("camera.cx", c.cx)?;
        finite("camera.cy", c.cy)?;
        if !(-0.5..=c.width as f64 - 0.5).contains(&c.cx) {
            return Err(ValidationError::new(
                "camera.cx",
                format!(
                    "({}) must lie inside the image (-0.5..={})",
                    c.cx,
                    c.width as f64 - 0.5
                ),
            ));
        }
        if !(-0.5..=c.height as f64 - 0.5).contains(&c.cy) {
            return Err(ValidationError::new(
                "camera.cy",
                format!(
                    "({}) must lie inside the image (-0.5..={})",
                    c.cy,
                    c.height as f64 - 0.5
                ),
            ));
        }
        finite_all("camera.eye_mm", &c.eye_mm)?;
        finite_all("camera.target_mm", &c.target_mm)?;
        finite_all("camera.up", &c.up)?;
        let forward = Vector3::from(c.target_mm) - Vector3::from(c.eye_mm);
        if forward.norm() < 1e-9 {
            return Err(ValidationError::new(
                "camera.target_mm",
                "must differ from camera.eye_mm",
            ));
        }
        let up = Vector3::from(c.up);
        if up.norm() < 1e-12 || forward.normalize().cross(&up.normalize()).norm() < 1e-6 {
            return Err(ValidationError::new(
                "camera.up",
                "must be non-zero and not parallel to the viewing direction",
            ));
        }
        Ok(())
    }

    fn validate_object(&self) -> Result<(), ValidationError> {
        let o = &self.object;
        finite_all("object.centre_mm", &o.centre_mm)?;
        positive("object.radius_mm", o.radius_mm)?;
        let eye = self.camera.eye();
        let d = (Vector3::from(o.centre_mm) - eye).norm();
        if d.is_finite() && d <= o.radius_mm {
            return Err(ValidationError::new(
                "object.radius_mm",
                format!(
                    "({}) puts the camera centre inside the object's bounding sphere \
                     (camera is {d:.1} mm from object.centre_mm)",
                    o.radius_mm
                ),
            ));
        }
        Ok(())
    }

    fn validate_acceptance(&self) -> Result<(), ValidationError> {
        let a = &self.calibration_acceptance;
        let field = |f: &str| format!("calibration_acceptance.{f}");
        if !(2..=1000).contains(&a.holdout_every) {
            return Err(ValidationError::new(
                field("holdout_every"),
                format!(
                    "({}) must be 2..=1000: the loop needs held-out frames, and the fit keeps \
                     at least half",
                    a.holdout_every
                ),
            ));
        }
        positive(&field("max_scale_change"), a.max_scale_change)?;
        positive(&field("max_rotation_deg"), a.max_rotation_deg)?;
        if a.max_rotation_deg > 180.0 {
            return Err(ValidationError::new(
                field("max_rotation_deg"),
                format!("({}) must be at most 180", a.max_rotation_deg),
            ));
        }
        positive(&field("max_translation_mm"), a.max_translation_mm)?;
        finite(&field("max_eta_factor"), a.max_eta_factor)?;
        if a.max_eta_factor < 1.0 {
            return Err(ValidationError::new(
                field("max_eta_factor"),
                format!(
                    "({}) must be >= 1 (each eta may change by this factor either way)",
                    a.max_eta_factor
                ),
            ));
        }
        positive(&field("max_light_se_mm"), a.max_light_se_mm)?;
        if !(1..=HEIGHTS).contains(&a.min_heights) {
            return Err(ValidationError::new(
                field("min_heights"),
                format!("({}) must be 1..={HEIGHTS}", a.min_heights),
            ));
        }
        positive_int(&field("min_frames"), a.min_frames as u64)?;
        Ok(())
    }

    fn validate_server(&self) -> Result<(), ValidationError> {
        let s = &self.server;
        if s.listen.parse::<SocketAddr>().is_err() {
            return Err(ValidationError::new(
                "server.listen",
                format!(
                    "({:?}) must be an address:port such as 127.0.0.1:8080",
                    s.listen
                ),
            ));
        }
        if matches!(&s.token, Some(t) if t.is_empty()) {
            return Err(ValidationError::new(
                "server.token",
                "is empty: omit it to have one generated",
            ));
        }
        if let Some(file) = &s.token_file {
            if file.as_os_str().is_empty() {
                return Err(ValidationError::new(
                    "server.token_file",
                    "must name a file (mode 0600) holding the token",
                ));
            }
            if s.token.is_some() {
                return Err(ValidationError::new(
                    "server.token_file",
                    "and server.token are both set: keep only token_file",
                ));
            }
        }
        if s.state_dir.as_os_str().is_empty() {
            return Err(ValidationError::new(
                "server.state_dir",
                "must name a directory",
            ));
        }
        Ok(())
    }
}

pub(super) fn finite(field: &str, v: f64) -> Result<(), ValidationError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ValidationError::new(
            field,
            format!("must be a finite number, found {v}"),
        ))
    }
}

pub(super) fn finite_all(field: &str, vs: &[f64]) -> Result<(), ValidationError> {
    for (i, &v) in vs.iter().enumerate() {
        finite(&format!("{field}[{i}]"), v)?;
    }
    Ok(())
}

pub(super) fn positive(field: &str, v: f64) -> Result<(), ValidationError> {
    finite(field, v)?;
    if v > 0.0 {
        Ok(())
    } else {
        Err(ValidationError::new(
            field,
            format!("must be > 0, found {v}"),
        ))
    }
}

pub(super) fn non_negative(field: &str, v: f64) -> Result<(), ValidationError> {
    finite(field, v)?;
    if v >= 0.0 {
        Ok(())
    } else {
        Err(ValidationError::new(
            field,
            format!("must be >= 0, found {v}"),
        ))
    }
}

pub(super) fn positive_int(field: &str, v: u64) -> Result<(), ValidationError> {
    if v > 0 {
        Ok(())
    } else {
        Err(ValidationError::new(field, "must be > 0"))
    }
}

pub(super) fn height_index(field: &str, h: usize) -> Result<(), ValidationError> {
    if h < HEIGHTS {
        Ok(())
    } else {
        Err(ValidationError::new(
            field,
            format!(
                "({h}) is out of range: the rig has {HEIGHTS} lamp heights, 0..={}",
                HEIGHTS - 1
            ),
        ))
    }
}

/// `Calibration::validate` says e.g. `calibration.q[0] is not finite`: split off the field.
pub(super) fn split_calibration_message(msg: &str) -> ValidationError {
    match msg.split_once(' ') {
        Some((field, problem)) if field.starts_with("calibration") => {
            ValidationError::new(field, problem)
        }
        _ => ValidationError::new("calibration", msg),
    }
}

/// `projection` replaces the intrinsics and the pose: both given is ambiguous.
/// `camera.exposures_s`: 1 to [`MAX_EXPOSURES`] finite times > 0, none twice (any order: the
/// order they are taken in, which a self-bracketing camera's files follow); a command camera
/// taking more than one must be told each exposure by a placeholder in its template.
fn check_exposures(c: &CameraConfig) -> Result<(), ValidationError> {
    let field = "camera.exposures_s";
    let n = c.exposures_s.len();
    if n == 0 || n > MAX_EXPOSURES {
        return Err(ValidationError::new(
            field,
            format!("must list 1 to {MAX_EXPOSURES} exposure times, found {n}"),
        ));
    }
    for (i, &e) in c.exposures_s.iter().enumerate() {
        if !(e.is_finite() && e > 0.0) {
            return Err(ValidationError::new(
                format!("{field}[{i}]"),
                format!("must be a finite time > 0 s, found {e}"),
            ));
        }
        if let Some(j) = c.exposures_s[..i].iter().position(|&x| x == e) {
            return Err(ValidationError::new(
                format!("{field}[{i}]"),
                format!("({e} s) repeats {field}[{j}]: list each exposure once"),
            ));
        }
    }
    if n > 1 && c.backend == CameraBackend::Command {
        let told = c
            .command
            .template
            .split_whitespace()
            .any(|a| EXPOSURE_PLACEHOLDERS.iter().any(|p| a.contains(p)));
        if !told {
            return Err(ValidationError::new(
                "camera.command.template",
                format!(
                    "has neither {{exposure_s}} nor {{shutter}}, so the command cannot set the \
                     {n} exposures of camera.exposures_s"
                ),
            ));
        }
    }
    Ok(())
}

pub(super) fn check_projection_conflict(s: &str) -> Result<(), ValidationError> {
    let Ok(table) = s.parse::<toml::Table>() else {
        return Ok(());
    };
    let Some(camera) = table.get("camera").and_then(|c| c.as_table()) else {
        return Ok(());
    };
    if camera.contains_key("projection") {
        if let Some(key) = POSE_KEYS.iter().find(|k| camera.contains_key(**k)) {
            return Err(ValidationError::new(
                "camera.projection",
                format!(
                    "conflicts with camera.{key}: give either the projection or \
                     fx, fy, cx, cy, eye_mm, target_mm, up"
                ),
            ));
        }
    }
    Ok(())
}
