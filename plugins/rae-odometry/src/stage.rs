//! The odometry stage (`kind = "rae-odometry"`): raw IMU in; `velocity` and `pose` at the
//! window stride inside each run, `trajectory` and `trajectory_smoothed` at each run's end.
//! Between runs (the robot on its dock) the samples only keep the orientation filter and the
//! window warm; a run's start sets the `odom` origin and heading there. The work is the
//! [`OdometryCore`]'s (`crate::core`); this is its `piggyback_sdk::Stage` face: run events
//! reset and close the run, errors map to the SDK's policy (a rejected sample is counted, a
//! wrong sample rate parks the stage).

use std::path::Path;

use piggyback_proto::names;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, RunKind, Stage, StageError};

use crate::config::{OdometryConfig, OdometryError};
use crate::core::OdometryCore;

/// The daemon stage (`kind = "rae-odometry"`): IMU in; `velocity`, `pose` at the stride and
/// `trajectory` at each run end out.
pub struct OdometryStage {
    core: OdometryCore,
    /// `recorded_misses` when the last run ended (a run's own are the difference).
    misses_before_run: u64,
}

impl OdometryStage {
    /// Builds the stage (loads the model once).
    pub fn new(config: OdometryConfig) -> Result<Self, OdometryError> {
        Ok(Self { core: OdometryCore::new(config)?, misses_before_run: 0 })
    }

    /// From the daemon's TOML table; relative `model` and `velocities` paths are resolved
    /// against `base_dir`.
    pub fn from_toml(table: &toml::Table, base_dir: Option<&Path>) -> Result<Self, OdometryError> {
        let mut config = OdometryConfig::from_toml(table)?;
        for path in [config.model.as_mut(), config.velocities.as_mut()].into_iter().flatten() {
            if let Some(base) = base_dir
                && path.is_relative()
            {
                *path = base.join(&*path);
            }
        }
        Self::new(config)
    }

    /// Wraps an existing core (tests with in-memory models).
    pub fn from_core(core: OdometryCore) -> Self {
        Self { core, misses_before_run: 0 }
    }

    /// The core.
    pub fn core(&self) -> &OdometryCore {
        &self.core
    }
}

fn to_stage_error(e: OdometryError) -> StageError {
    match e {
        e @ OdometryError::Preprocess(_) => StageError::sample(e),
        other => StageError::fatal(other),
    }
}

impl Stage for OdometryStage {
    fn inputs(&self) -> Inputs {
        Inputs {
            imu: true,
            imu_rate_hz: Some(self.core.config().preprocess.orientation.sample_rate_hz),
            ..Inputs::default()
        }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![
            OutputDecl::record_only(&names::VELOCITY),
            OutputDecl::new(&names::POSE),
            OutputDecl::new(&names::TRAJECTORY),
            OutputDecl::record_only(&names::TRAJECTORY_SMOOTHED),
        ]
    }

    fn start(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        // Poses only inside runs; between them the samples keep the orientation filter warm.
        self.core.idle();
        Ok(())
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Imu(s) => {
                let Some(e) = self.core.push(s).map_err(to_stage_error)? else { return Ok(()) };
                let frame = &self.core.config().frame_id;
                if let Some(v) = e.velocity_msg(frame) {
                    out.publish(&names::VELOCITY, e.t_ns, &v)?;
                }
                out.publish(&names::POSE, e.t_ns, &e.pose_msg(frame))
            }
            Event::Run(r) if r.kind == RunKind::Started => {
                self.core.start_run().map_err(to_stage_error)
            }
            Event::Run(r) => {
                if self.core.config().heading_prior.enabled {
                    let p = self.core.prior_report();
                    tracing::info!(
                        run = r.run_id,
                        segments = p.segments,
                        corrections = p.corrections,
                        support = p.support,
                        visits = p.visits,
                        direction_deg = p.direction_rad.to_degrees(),
                        correction_deg = p.correction_rad.to_degrees(),
                        "odometry: heading prior"
                    );
                }
                let (traj, smoothed) = self.core.finish_run(r.run_id).map_err(to_stage_error)?;
                let m = self.core.mount_yaw();
                let total = self.core.counters().recorded_misses;
                let missed = total - std::mem::replace(&mut self.misses_before_run, total);
                if self.core.method() == crate::config::Method::Recorded
                    && missed * 10 > traj.poses.len() as u64
                {
                    // a file made for another recording, or for a part of this one
                    tracing::warn!(
                        run = r.run_id,
                        missed,
                        poses = traj.poses.len(),
                        "odometry: the velocity file had no line for more than a tenth of the run's poses: those steps were predict-only"
                    );
                }
                tracing::info!(
                    run = r.run_id,
                    end = r.kind.as_str(),
                    poses = traj.poses.len(),
                    mount_yaw_deg = m.yaw_rad.to_degrees(),
                    mount_yaw_estimate_deg =
                        self.core.mount_estimate().map(|e| e.yaw_rad.to_degrees()),
                    mount_yaw_sigma_deg = m.sigma_rad.map(f64::to_degrees),
                    "odometry: run trajectory published"
                );
                out.publish(&names::TRAJECTORY, r.t_ns, &traj)?;
                if let Some(s) = smoothed {
                    out.publish(&names::TRAJECTORY_SMOOTHED, r.t_ns, &s)?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// The mount yaw in use, its estimate with the standard deviation, and the filter's heading
    /// correction.
    fn health(&self) -> Health {
        let m = self.core.mount_yaw();
        let mut figures = vec![
            ("mount_yaw_deg".to_string(), m.yaw_rad.to_degrees()),
            ("mount_counted_s".to_string(), m.straight_s),
        ];
        // the estimate and its standard deviation, also while not yet good enough to be used
        if let Some(e) = self.core.mount_estimate() {
            figures.push(("mount_yaw_estimate_deg".into(), e.yaw_rad.to_degrees()));
            if let Some(s) = e.sigma_rad {
                figures.push(("mount_yaw_sigma_deg".into(), s.to_degrees()));
            }
        }
        if self.core.method() == crate::config::Method::Recorded {
            // emissions the velocity file had no line for (predict-only)
            figures.push(("velocities_missed".into(), self.core.counters().recorded_misses as f64));
        }
        if self.core.config().heading_state() {
            let st = self.core.kalman().state();
            figures.push(("heading_correction_deg".into(), st.heading_correction().to_degrees()));
            figures.push(("yaw_rate_bias_deg_s".into(), st.yaw_rate_bias().to_degrees()));
        }
        Health { last_error: None, figures }
    }
}
