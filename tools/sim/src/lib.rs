//! # piggyback-sim
//!
//! A deterministic simulator of a smartphone riding a commercial robot vacuum through a store:
//! floor plans ([`store`]), a coverage planner ([`planner`]), a differential-drive robot with a
//! sprung chassis ([`robot`]), rigid-body kinematics of the phone ([`kinematics`]), a phone-class
//! MEMS IMU error model ([`imu`]), a ray-cast camera with depth and product boxes ([`camera`]),
//! and the run itself ([`sim`]), written as an MCAP recording in the project's own schemas.
//!
//! Every model and every drawn parameter range is documented in the crate's `README.md`.
//!
//! ```no_run
//! use piggyback_recording::{Writer, WriterOptions};
//! use piggyback_sim::{SimConfig, store};
//!
//! let store = store::builtin("small-shop").expect("a built-in store");
//! let mut cfg = SimConfig::new(store, 1);
//! cfg.minutes = Some(3.0);
//! let mut writer = Writer::create("run.mcap", piggyback_sim::deterministic_writer_options())?;
//! let summary = piggyback_sim::simulate(&cfg, &mut writer, &mut |_| {})?;
//! writer.finish()?;
//! println!("{} IMU samples", summary.imu_samples);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::PathBuf;
use std::time::Duration;

pub mod allan;
pub mod camera;
pub mod cli;
pub mod imu;
pub mod kinematics;
pub mod perceive;
pub mod planner;
pub mod plot;
pub mod robot;
pub mod sim;
pub mod store;

pub use planner::Pattern;
pub use sim::{
    CameraConfig, DockYawOffset, EndParams, EndingSpec, McapSink, Pause, PauseTruth, RunEnding,
    RunParams, RunTruth, SimConfig, SimSummary, Simulation, Sink, simulate,
};
pub use store::Store;

/// Errors of the simulator. Every variant names what it is about (file, key, store).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    #[error("{path}: cannot read the store file: {source}")]
    StoreIo {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a valid store file: {message}")]
    StoreParse { path: String, message: String },
    #[error("{path}: `{key}` {why}")]
    StoreInvalid { path: String, key: String, why: String },
    #[error("unknown store {name:?}: use one of {known}, or the path of a .toml store file")]
    UnknownStore { name: String, known: String },
    #[error("store {store:?}: planning failed: {why}")]
    Plan { store: String, why: String },
    #[error(transparent)]
    Recording(#[from] piggyback_recording::RecordingError),
    #[error("cannot encode a camera frame: {0}")]
    Image(#[from] image::ImageError),
    #[error("{path}: cannot draw the plot: {why}")]
    Plot { path: PathBuf, why: String },
    #[error("{path}: cannot {action}: {source}")]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid argument: {0}")]
    Args(String),
    #[error("batch run {index} (seed {seed}, store {store}) failed: {source}")]
    Batch {
        index: u64,
        seed: u64,
        store: String,
        #[source]
        source: Box<SimError>,
    },
}

/// Writer options that make the file a pure function of its content: chunks close by size
/// only, never by wall time (the default's `flush_interval` would make chunking, and so the
/// bytes, depend on how fast the machine ran).
pub fn deterministic_writer_options() -> piggyback_recording::WriterOptions {
    piggyback_recording::WriterOptions { flush_interval: Duration::MAX, ..Default::default() }
}
