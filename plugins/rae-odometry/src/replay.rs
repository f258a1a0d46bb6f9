//! Offline odometry of one recording through the SDK's replay engine — the daemon's own path.
//!
//! Why it exists: evaluation, the dataset tools and tests need the odometry stage's exact
//! answer on a recording. They get it by running [`OdometryStage`] under
//! [`piggyback_sdk::replay::Pipeline`], with the same input layer (CSV reader, sample
//! validator, log-time order) and the same driver as the live daemon; nothing here calls the
//! core directly. `piggyback replay` runs the whole configured pipeline the same way (in the
//! daemon, which owns the stage registry).

use std::path::Path;

use piggyback_proto::geometry::Pose;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::replay::{Pipeline, ReplayError, ReplayOutput, RunSpec};

use crate::config::{OdometryConfig, OdometryError};
use crate::stage::OdometryStage;

/// Why an odometry replay failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OdometryReplayError {
    /// The odometry refused its configuration (model, ensemble, ...).
    #[error("odometry")]
    Config(#[source] OdometryError),
    #[error(transparent)]
    Replay(#[from] ReplayError),
    /// A published message did not decode (a bug).
    #[error("decoding the replay's output")]
    Decode(#[from] prost::DecodeError),
}

/// The odometry of one recording.
#[derive(Debug, Clone)]
pub struct OdometryRun {
    /// Every published pose (`pose` stream), in order.
    pub poses: Vec<Pose>,
    /// The smoothed trajectory (`trajectory_smoothed`), when the config smooths.
    pub smoothed: Option<Vec<Pose>>,
    /// Everything the replay produced.
    pub output: ReplayOutput,
}

/// The poses of `stream` in a replay's output.
pub fn poses(output: &ReplayOutput) -> Result<Vec<Pose>, prost::DecodeError> {
    Ok(output.decoded::<pb::Pose2D>(&names::POSE)?.iter().map(Pose::from).collect())
}

/// The last trajectory published on `stream`, as poses.
pub fn trajectory(
    output: &ReplayOutput,
    stream: &names::Stream,
) -> Result<Option<Vec<Pose>>, prost::DecodeError> {
    Ok(output
        .decoded::<pb::Trajectory>(stream)?
        .pop()
        .map(|t| t.poses.iter().map(Pose::from).collect()))
}

/// Runs the odometry stage with `config` over `input` (`.mcap` or `.csv`) as run `run_id`.
pub fn run_odometry(
    input: &Path,
    config: &OdometryConfig,
    run_id: &str,
    progress: &mut dyn FnMut(u64),
) -> Result<OdometryRun, OdometryReplayError> {
    let stage = OdometryStage::new(config.clone()).map_err(OdometryReplayError::Config)?;
    let mut p = Pipeline::new(vec![("odometry".into(), Box::new(stage) as _)])?;
    let output = p.run_file(input, &RunSpec::new(run_id), progress)?;
    let poses = poses(&output)?;
    let smoothed = trajectory(&output, &names::TRAJECTORY_SMOOTHED)?;
    Ok(OdometryRun { poses, smoothed, output })
}
