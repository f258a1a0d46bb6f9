//! `[[stages]] kind = "capture-trigger"` settings and the stage's errors.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// The capture trigger's configuration (crate docs list the defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CaptureConfig {
    /// Travel since the last capture that triggers the next, m. Default 1.0 (the paper).
    pub distance_m: f64,
    /// Turn since the last capture that triggers the next, deg. Default 90 (the paper).
    pub angle_deg: f64,
    /// The first pose of a run triggers (the view from the dock). Default true.
    pub capture_at_start: bool,
    /// Run-clock time a trigger waits for a frame at or after its time, s. Default 0.5.
    pub max_wait_s: f64,
    /// Largest time between a trigger and its frame, s. Default 0.5.
    pub max_frame_age_s: f64,
    /// Frames kept in memory behind the newest pose for the nearest-in-time choice, s. Default
    /// 1.0.
    pub buffer_s: f64,
    /// Memory for frames ahead of the poses (the odometry runs behind the camera when a
    /// recording plays faster than real time), MB. Default 64.
    pub max_buffer_mb: f64,
    /// Write the captured JPEGs. Default true.
    pub store: bool,
    /// The store's root (`<dir>/<run_id>/<sha256>.jpg`). Default `captures`.
    pub dir: PathBuf,
    /// Size limit of the store, MB (10^6 bytes). Default 2048.
    pub quota_mb: f64,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        Self {
            distance_m: 1.0,
            angle_deg: 90.0,
            capture_at_start: true,
            max_wait_s: 0.5,
            max_frame_age_s: 0.5,
            buffer_s: 1.0,
            max_buffer_mb: 64.0,
            store: true,
            dir: PathBuf::from("captures"),
            quota_mb: 2048.0,
        }
    }
}

/// Why the capture trigger could not start or store.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CaptureError {
    #[error("capture-trigger config: {path}: {message}")]
    Toml { path: String, message: String },
    #[error("capture-trigger config: {key} = {value}: expected {expected}")]
    Number { key: &'static str, value: f64, expected: &'static str },
    #[error("capture store {path}: {what}")]
    Io {
        path: PathBuf,
        what: &'static str,
        #[source]
        source: std::io::Error,
    },
}

impl CaptureConfig {
    /// From the daemon's `[stages.config]` table; unknown keys are rejected with their path.
    pub fn from_toml(table: &toml::Table) -> Result<Self, CaptureError> {
        let cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| CaptureError::Toml {
                path: e.path().to_string(),
                message: e.inner().message().to_string(),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every number.
    pub fn validate(&self) -> Result<(), CaptureError> {
        let positive = "a finite number > 0";
        let non_negative = "a finite number >= 0";
        let checks: [(&'static str, f64, bool, &'static str); 7] = [
            ("distance_m", self.distance_m, self.distance_m > 0.0, positive),
            (
                "angle_deg",
                self.angle_deg,
                self.angle_deg > 0.0 && self.angle_deg <= 180.0,
                "a number of degrees in (0, 180]",
            ),
            ("max_wait_s", self.max_wait_s, self.max_wait_s >= 0.0, non_negative),
            ("max_frame_age_s", self.max_frame_age_s, self.max_frame_age_s > 0.0, positive),
            ("buffer_s", self.buffer_s, self.buffer_s > 0.0, positive),
            ("max_buffer_mb", self.max_buffer_mb, self.max_buffer_mb > 0.0, positive),
            ("quota_mb", self.quota_mb, self.quota_mb >= 0.0, non_negative),
        ];
        for (key, value, ok, expected) in checks {
            if !value.is_finite() || !ok {
                return Err(CaptureError::Number { key, value, expected });
            }
        }
        Ok(())
    }

    /// The quota in bytes.
    pub fn quota_bytes(&self) -> u64 {
        (self.quota_mb * 1e6) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<CaptureConfig, CaptureError> {
        CaptureConfig::from_toml(&s.parse::<toml::Table>().unwrap())
    }

    #[test]
    fn empty_table_is_the_default() {
        assert_eq!(parse("").unwrap(), CaptureConfig::default());
    }

    #[test]
    fn the_crate_docs_list_the_defaults() {
        let block = piggyback_sdk::harness::doc_toml_block(include_str!("lib.rs")).unwrap();
        assert_eq!(parse(&block).unwrap(), CaptureConfig::default());
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = parse("distance_m = 0").unwrap_err().to_string();
        assert!(e.contains("distance_m = 0") && e.contains("> 0"), "{e}");
        let e = parse("angle_deg = 270").unwrap_err().to_string();
        assert!(e.contains("angle_deg"), "{e}");
        let e = parse("distanse_m = 1").unwrap_err().to_string();
        assert!(e.contains("distanse_m"), "{e}");
        let e = parse("quota_mb = \"big\"").unwrap_err().to_string();
        assert!(e.contains("quota_mb"), "{e}");
    }
}
