//! The built-in stage kinds the daemon can host (`[[stages]] kind = ...`).
//!
//! One table: name, what it does, how to check its config, how to build it. A stage runs the
//! same whether `mode = "thread"` or `mode = "process"`; see `piggyback_plugin::runner`.

use std::path::PathBuf;

use piggyback_plugin::Stage;
use piggyback_plugin::probe::ProbeStage;
use serde::Deserialize;

/// One stage kind.
pub struct Kind {
    pub name: &'static str,
    pub about: &'static str,
    build: fn(&toml::Table) -> Result<Box<dyn Stage>, String>,
}

/// Every built-in kind.
pub const KINDS: &[Kind] = &[
    Kind {
        name: "probe",
        about: "checks bus delivery (IMU order, zero-copy frames) and writes a JSON report",
        build: build_probe,
    },
    Kind {
        name: "rae-odometry",
        about: "VQF + HACF + velocity network with the rotation-augmented ensemble (or the constant-speed baseline) + Kalman filter: velocity and pose",
        build: build_odometry,
    },
];

fn build_odometry(cfg: &toml::Table) -> Result<Box<dyn Stage>, String> {
    // Relative model paths are relative to the working directory, like every path of the config.
    let s = piggyback_odometry::stage::OdometryStage::from_toml(cfg, None)
        .map_err(|e| e.to_string())?;
    Ok(Box::new(s))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProbeConfig {
    /// Where to write the report (JSON) at each run end and at stop.
    report: Option<PathBuf>,
}

fn build_probe(cfg: &toml::Table) -> Result<Box<dyn Stage>, String> {
    let c = ProbeConfig::deserialize(toml::Value::Table(cfg.clone()))
        .map_err(|e| e.message().to_string())?;
    Ok(Box::new(ProbeStage::new(c.report)))
}

/// Checks a stage's config without starting it.
pub fn check(kind: &str, cfg: &toml::Table) -> Result<(), String> {
    build(kind, cfg).map(|_| ())
}

/// Builds a stage of `kind` from its config table.
pub fn build(kind: &str, cfg: &toml::Table) -> Result<Box<dyn Stage>, String> {
    let k = KINDS
        .iter()
        .find(|k| k.name == kind)
        .ok_or_else(|| format!("unknown stage kind {kind:?}"))?;
    (k.build)(cfg)
}
