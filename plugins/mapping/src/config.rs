//! `[[stages]] kind = "mapping"` settings ([`MappingConfig`]) and the stage's errors.

use serde::{Deserialize, Serialize};

use crate::cluster::ClusterParams;
use crate::geometry::Intrinsics;

/// Which namer names the captures' items.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum NamesFrom {
    /// The recording's `products_seen` stream (names with pixel boxes; the simulator's).
    #[default]
    #[serde(rename = "recorded")]
    Recorded,
    /// What the perception stage's namer returned (`perceived_products`, `/mapping/products`):
    /// live from the stage ([`crate::perceive`]), or from a live run's recording, replayed
    /// without asking its captioner again.
    #[serde(rename = "perceived")]
    Perceived,
}

/// Which provider measures the captures' depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum DepthFrom {
    /// The recording's `depth` stream (metric, optical z; the simulator's, a depth sensor's).
    #[default]
    #[serde(rename = "recorded")]
    Recorded,
    /// What the perception stage's depth model returned (`perceived_depth`, `/mapping/depth`),
    /// live or from a live run's recording (see [`NamesFrom::Perceived`]).
    #[serde(rename = "perceived")]
    Perceived,
}

/// `[stages.config.camera]`: the camera's calibration, when the recording's `camera_info` does
/// not carry it (or to override it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// The optical frame's origin in `base_link`, m.
    pub base_t_optical_m: Option<[f64; 3]>,
    /// The rotation `base_link ← optical` as a quaternion `[x, y, z, w]` (a forward-looking
    /// level camera is `[-0.5, 0.5, -0.5, 0.5]`).
    pub base_q_optical_xyzw: Option<[f64; 4]>,
    /// The frames' pinhole intrinsics, pixels.
    pub intrinsics: Option<Intrinsics>,
}

/// The mapping stage's configuration (crate docs list the defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    pub names: NamesFrom,
    pub depth: DepthFrom,
    /// Observations farther than this from the camera are dropped, m.
    pub max_depth_m: f64,
    /// Without pixel boxes: every n-th depth pixel (each axis) stands for the image's names.
    pub image_stride: u32,
    /// An incremental map every this many captures of a run; 0 = only at the run's end.
    pub publish_every: u32,
    /// Runs kept after their end, waiting for their loop-closed trajectory.
    pub keep_runs: usize,
    pub cluster: ClusterParams,
    pub camera: CameraConfig,
}

impl Default for MappingConfig {
    fn default() -> Self {
        Self {
            names: NamesFrom::Recorded,
            depth: DepthFrom::Recorded,
            max_depth_m: 6.0,
            image_stride: 4,
            publish_every: 20,
            keep_runs: 4,
            cluster: ClusterParams::default(),
            camera: CameraConfig::default(),
        }
    }
}

/// Why the mapping stage could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum MappingError {
    #[error("mapping config: {path}: {message}")]
    Toml { path: String, message: String },
    #[error("mapping config: {key} = {value}: expected {expected}")]
    Number { key: &'static str, value: f64, expected: &'static str },
    #[error("mapping config: camera: {0}")]
    Camera(String),
    #[error(
        "mapping config: {0} moved to the perception stage: add a [[stages]] kind = \"perception\" before the mapping stage, with names = \"captioner\" / depth = \"depth-anything\", its [captioner] / [depth_anything] tables and answer_wait_s in that stage's [stages.config], and set names / depth = \"perceived\" here (plugins/mapping/src/perceive.rs)"
    )]
    Moved(String),
}

/// The mapping settings that belong to the perception stage now ([`crate::perceive`]).
fn moved(table: &toml::Table) -> Option<String> {
    for (key, value) in [("names", "captioner"), ("depth", "depth-anything")] {
        if table.get(key).and_then(toml::Value::as_str) == Some(value) {
            return Some(format!("{key} = {value:?}"));
        }
    }
    ["captioner", "depth_anything", "answer_wait_s", "end_wait_s"]
        .into_iter()
        .find(|k| table.contains_key(*k))
        .map(str::to_string)
}

impl MappingConfig {
    /// From the daemon's `[stages.config]` table; unknown keys are rejected with their path.
    pub fn from_toml(table: &toml::Table) -> Result<Self, MappingError> {
        if let Some(key) = moved(table) {
            return Err(MappingError::Moved(key));
        }
        let cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| MappingError::Toml {
                path: e.path().to_string(),
                message: e.inner().message().to_string(),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every number.
    pub fn validate(&self) -> Result<(), MappingError> {
        if !(self.max_depth_m.is_finite() && self.max_depth_m > 0.0) {
            return Err(MappingError::Number {
                key: "max_depth_m",
                value: self.max_depth_m,
                expected: "a finite number > 0",
            });
        }
        if self.image_stride == 0 {
            return Err(MappingError::Number {
                key: "image_stride",
                value: 0.0,
                expected: "at least 1",
            });
        }
        if self.keep_runs == 0 {
            return Err(MappingError::Number {
                key: "keep_runs",
                value: 0.0,
                expected: "at least 1",
            });
        }
        self.cluster
            .validate()
            .map_err(|e| MappingError::Toml { path: "cluster".into(), message: e.to_string() })?;
        let c = &self.camera;
        if c.base_t_optical_m.is_some() != c.base_q_optical_xyzw.is_some() {
            return Err(MappingError::Camera(
                "give both base_t_optical_m and base_q_optical_xyzw, or neither (then the recording's camera_info must carry them)".into(),
            ));
        }
        if let Some(t) = c.base_t_optical_m
            && t.iter().any(|v| !v.is_finite())
        {
            return Err(MappingError::Camera(format!(
                "base_t_optical_m = {t:?}: expected finite metres"
            )));
        }
        if let Some(q) = c.base_q_optical_xyzw {
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
                return Err(MappingError::Camera(format!(
                    "base_q_optical_xyzw = {q:?}: expected a unit quaternion [x, y, z, w] (its norm is {n})"
                )));
            }
        }
        if let Some(i) = &c.intrinsics {
            i.validate().map_err(|e| MappingError::Camera(format!("intrinsics: {e}")))?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<MappingConfig, MappingError> {
        MappingConfig::from_toml(&s.parse::<toml::Table>().unwrap())
    }

    #[test]
    fn empty_table_is_the_default() {
        assert_eq!(parse("").unwrap(), MappingConfig::default());
    }

    #[test]
    fn the_crate_docs_list_the_defaults() {
        let block = piggyback_sdk::harness::doc_toml_block(include_str!("stage.rs")).unwrap();
        assert_eq!(parse(&block).unwrap(), MappingConfig::default());
    }

    #[test]
    fn bad_values_name_their_key() {
        let e = parse("max_depth_m = -1").unwrap_err().to_string();
        assert!(e.contains("max_depth_m"), "{e}");
        let e = parse("names = \"gpt\"").unwrap_err().to_string();
        assert!(e.contains("names"), "{e}");
        // the live providers are the perception stage's: the error says where they went
        for old in ["names = \"captioner\"", "depth = \"depth-anything\"", "answer_wait_s = 4.0"] {
            let e = parse(old).unwrap_err().to_string();
            assert!(e.contains("perception stage") && e.contains("perceived"), "{e}");
        }
        let e = parse("[camera]\nbase_t_optical_m = [0, 0, 0.3]").unwrap_err().to_string();
        assert!(e.contains("base_q_optical_xyzw"), "{e}");
        let e =
            parse("[camera]\nbase_t_optical_m = [0, 0, 0.3]\nbase_q_optical_xyzw = [0, 0, 0, 2]")
                .unwrap_err()
                .to_string();
        assert!(e.contains("unit quaternion"), "{e}");
    }
}
