//! The typed TOML configuration: rig port and simulated firmware, rig geometry, capture plan,
//! camera, object bounds, calibration in force, the calibration loop's acceptance rule and HTTP
//! server. Loading rejects typos (unknown
//! fields), wrong types and bad values with an error naming the file, the field path and what is
//! wrong; every omitted field takes the default documented in `config/default.toml`.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::geometry::Calibration;

mod acceptance;
mod calibration;
mod camera;
mod object;
mod parse_error;
mod plan;
mod rig;
mod server;
mod validate;

#[cfg(test)]
mod tests;

pub use acceptance::CalibrationAcceptanceConfig;
pub use calibration::CalibrationConfig;
pub use camera::{
    CalibrationError, CameraBackend, CameraConfig, CommandCameraConfig, RangeNoiseKind, Response,
    SceneKind, SyntheticCameraConfig, WatchCameraConfig, EXPOSURE_PLACEHOLDERS, MAX_EXPOSURES,
};
pub use object::ObjectConfig;
pub use plan::{PlanConfig, PlanOrder, PositionRef};
pub use rig::{GeometryConfig, RigConfig, SimConfig};
pub use server::ServerConfig;

use parse_error::{parse_error, render_parse};
use validate::check_projection_conflict;

/// Number of lamp heights on the rig (the length of the calibration's per-height intensities).
pub const HEIGHTS: usize = Calibration::IDENTITY.eta.len();

/// The documented default configuration, embedded in the binary.
pub const DEFAULT_TOML: &str = include_str!("../../config/default.toml");

/// Largest number of angles per height a plan may enumerate (guards against a tiny step).
pub const MAX_ANGLES_PER_HEIGHT: usize = 100_000;

/// Why a configuration could not be loaded.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file could not be read at all.
    #[error("cannot read config file {}: {source}", path.display())]
    Read {
        /// The file asked for.
        path: PathBuf,
        /// The operating system's reason.
        source: std::io::Error,
    },
    /// The text is not TOML, or does not match the schema (unknown field, wrong type).
    #[error("{}", render_parse(origin, *location, field.as_deref(), message, excerpt.as_deref()))]
    Parse {
        /// The file name, or `<embedded default>` / `<string>`.
        origin: String,
        /// 1-based line and column of the offending text, when toml reports a span.
        location: Option<(usize, usize)>,
        /// Dotted path of the offending field (`rig.geometry.radius_mm`), when it can be found.
        field: Option<String>,
        /// What toml or serde said was wrong.
        message: String,
        /// The offending source line with a caret marker under the span.
        excerpt: Option<String>,
    },
    /// Well-formed, but a value is out of range or inconsistent.
    #[error("{origin}: {invalid}")]
    Invalid {
        /// The file name, or `<embedded default>` / `<string>`.
        origin: String,
        /// The first bad field found.
        invalid: ValidationError,
    },
}

/// One bad value: the dotted field path and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("{field} {problem}")]
pub struct ValidationError {
    /// Dotted path, e.g. `rig.geometry.lamp_heights_mm`.
    pub field: String,
    /// Lowercase description, e.g. `must have 6 entries`.
    pub problem: String,
}

impl ValidationError {
    /// A validation error for `field`.
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// The whole configuration file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// The rig connection, the simulated firmware and the rig's geometry.
    pub rig: RigConfig,
    /// Which positions a capture visits.
    pub plan: PlanConfig,
    /// How frames are taken and the camera's intrinsics and pose.
    pub camera: CameraConfig,
    /// Where the object is, for occlusion tests and framing.
    pub object: ObjectConfig,
    /// The rig-to-object calibration in force (eq 17, 18).
    pub calibration: CalibrationConfig,
    /// When the calibration loop puts a refined calibration in force.
    pub calibration_acceptance: CalibrationAcceptanceConfig,
    /// The HTTP service.
    pub server: ServerConfig,
}

impl Config {
    /// Read, parse and validate a config file.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parse and validate TOML text (errors name the origin `<string>`).
    pub fn from_toml_str(s: &str) -> Result<Config, ConfigError> {
        Self::parse(s, "<string>")
    }

    /// The documented default: simulated rig, synthetic camera, a paper-sized plan.
    pub fn embedded_default() -> Result<Config, ConfigError> {
        Self::parse(DEFAULT_TOML, "<embedded default>")
    }

    /// Parse and validate `s`, naming `origin` in errors.
    pub fn parse(s: &str, origin: &str) -> Result<Config, ConfigError> {
        let config: Config = toml::from_str(s).map_err(|e| parse_error(s, origin, &e))?;
        check_projection_conflict(s).map_err(|invalid| ConfigError::Invalid {
            origin: origin.to_string(),
            invalid,
        })?;
        config.validate().map_err(|invalid| ConfigError::Invalid {
            origin: origin.to_string(),
            invalid,
        })?;
        Ok(config)
    }

    /// This config with its secrets removed (`server.token`): what a session keeps, what a
    /// report or an archive may show.
    pub fn without_secrets(&self) -> Config {
        let mut c = self.clone();
        c.server.token = None;
        c
    }

    /// The dotted keys whose values differ between `self` and `other`, sorted: tables compared
    /// key by key, arrays and plain values whole (`camera.exposures_s`, `plan.heights`).
    pub fn differing_keys(&self, other: &Config) -> Vec<String> {
        fn walk(
            prefix: &str,
            a: Option<&toml::Value>,
            b: Option<&toml::Value>,
            out: &mut Vec<String>,
        ) {
            match (a, b) {
                (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                    let keys: std::collections::BTreeSet<&String> =
                        x.keys().chain(y.keys()).collect();
                    for k in keys {
                        let path = if prefix.is_empty() {
                            k.clone()
                        } else {
                            format!("{prefix}.{k}")
                        };
                        walk(&path, x.get(k), y.get(k), out);
                    }
                }
                (a, b) if a != b => out.push(prefix.to_string()),
                _ => {}
            }
        }
        let (a, b) = (
            toml::Value::try_from(self).ok(),
            toml::Value::try_from(other).ok(),
        );
        let mut out = Vec::new();
        walk("", a.as_ref(), b.as_ref(), &mut out);
        out
    }

    /// The calibration in force.
    pub fn calibration(&self) -> Calibration {
        self.calibration.calibration()
    }

    /// Lamp z (rig frame) of height index `h`, if it exists.
    pub fn lamp_height_mm(&self, h: usize) -> Option<f64> {
        self.rig.geometry.lamp_heights_mm.get(h).copied()
    }
}
