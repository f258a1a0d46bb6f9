//! `[[stages]] kind = "rae-odometry"` settings ([`OdometryConfig`]), the velocity source
//! ([`Method`]) and why the odometry could not be set up or had to stop ([`OdometryError`]).
//! Every key is documented in the crate README (a test checks the README's block is the
//! default).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::baseline::{BaselineConfig, BaselineConfigError};
use crate::hacf::{PreprocessConfig, PreprocessError, Preprocessor};
use crate::kalman::{KalmanConfig, KalmanError};
use crate::network::{NetworkError, WINDOW};
use crate::rae::{EnsembleConfig, EnsembleConfigError, RaeError};

/// Which velocity source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The network in the rotation-augmented ensemble (K = 1: RoNIN). Needs `model`.
    #[default]
    Rae,
    /// Constant speed along the gyro heading while moving ([`crate::baseline`]).
    Baseline,
    /// Velocities computed elsewhere, read from `velocities` ([`crate::recorded`]).
    Recorded,
}

impl Method {
    /// `"rae"`, `"baseline"` or `"recorded"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Rae => "rae",
            Method::Baseline => "baseline",
            Method::Recorded => "recorded",
        }
    }
}

/// `[[stages]] kind = "rae-odometry"` settings: every field optional, unknown fields rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// `"rae"` (default), `"baseline"` or `"recorded"`. With `"rae"` and no `model`, the
    /// baseline is used (logged as a warning). `"recorded"` needs `velocities`.
    pub method: Method,
    /// With `method = "recorded"`: a file of velocities computed elsewhere, one per window
    /// ([`crate::recorded`]: CSV `t_ns,vx,vy,cov_xx,cov_xy,cov_yy`, HACF frame), used in place
    /// of the network; a relative path is resolved as `model`'s. `piggyback eval --velocities
    /// DIR` sets it per recording.
    pub velocities: Option<PathBuf>,
    /// ONNX velocity model (input `[batch, 6, 64]` f32, output `[batch, 2]`). Relative paths
    /// are resolved by the caller (the daemon: against the working directory, like every path
    /// of its config).
    pub model: Option<PathBuf>,
    /// The ensemble (K, angles, median/mean, covariance floor).
    pub ensemble: EnsembleConfig,
    /// Window length in samples; must be 64 (the network's input). Default 64.
    pub window: usize,
    /// Emit every `stride` accepted samples. Default 5 (10 Hz at 50 Hz).
    pub stride: usize,
    /// VQF + HACF.
    pub preprocess: PreprocessConfig,
    /// The position filter.
    pub kalman: KalmanConfig,
    /// The constant-speed baseline.
    pub baseline: BaselineConfig,
    /// Allowed relative deviation of the measured sample rate from
    /// `preprocess.orientation.sample_rate_hz`. Default 0.1 (10 %).
    pub rate_tolerance: f64,
    /// Longest step between two samples, in sample periods, that a network window may contain.
    /// Default 2.5: one lost sample is tolerated (phones and the simulator drop single samples);
    /// a longer gap makes the windows spanning it unusable.
    pub max_window_gap_periods: f64,
    /// Yaw standard deviation written into each `Pose2D` covariance, rad. Default 0.05 (VQF
    /// does not report a heading uncertainty).
    pub yaw_sigma_rad: f64,
    /// `frame_id` of the published poses and velocities. Default `"odom"` (REP-105: the live
    /// odometry frame, origin the start pose at the dock; loop-closed outputs are in `map`).
    pub frame_id: String,
    /// Publish the run's Rauch–Tung–Striebel-smoothed trajectory at its end
    /// (`trajectory_smoothed`; positions smoothed, yaw as online). Default true. Keeps the
    /// filter's history for the run (about 200 bytes per pose).
    pub smooth: bool,
    /// The rectilinear-store heading prior ([`crate::heading`]). Off by default.
    pub heading_prior: crate::heading::HeadingPriorConfig,
    /// The phone's mount yaw on the robot ([`crate::mount`]).
    pub mount: crate::mount::MountConfig,
    /// The robot's motion constraints as filter measurements.
    pub constraints: ConstraintsConfig,
}

/// `[constraints]`: what the robot's motion tells the filter, each switchable with its own noise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConstraintsConfig {
    /// No velocity across the robot's forward axis (a differential drive does not slip
    /// sideways; the axis from the heading and the mount yaw of the run's start). Default false.
    pub no_side_slip: bool,
    /// Its standard deviation, m/s. Default 0.05.
    pub side_slip_sigma_mps: f64,
    /// ... applied only while the heading turns slower than this, °/s: turning, the phone
    /// (off the robot's centre) moves sideways. Default 3.
    pub side_slip_max_turn_deg_s: f64,
    /// Zero velocity while the orientation filter detects rest. Default false.
    pub zero_velocity: bool,
    /// Its standard deviation, m/s. Default 0.01.
    pub zero_velocity_sigma_mps: f64,
    /// Zero yaw rate while the orientation filter detects rest: its heading rate is then the
    /// residual gyro bias, a state of the filter. Default false.
    pub zero_yaw_rate: bool,
    /// Its standard deviation, °/s. Default 0.05.
    pub zero_yaw_rate_sigma_deg_s: f64,
}

impl Default for ConstraintsConfig {
    fn default() -> Self {
        Self {
            no_side_slip: false,
            side_slip_sigma_mps: 0.05,
            side_slip_max_turn_deg_s: 3.0,
            zero_velocity: false,
            zero_velocity_sigma_mps: 0.01,
            zero_yaw_rate: false,
            zero_yaw_rate_sigma_deg_s: 0.05,
        }
    }
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            method: Method::Rae,
            velocities: None,
            model: None,
            ensemble: EnsembleConfig::default(),
            window: WINDOW,
            stride: 5,
            preprocess: PreprocessConfig::default(),
            kalman: KalmanConfig::default(),
            baseline: BaselineConfig::default(),
            rate_tolerance: 0.1,
            max_window_gap_periods: 2.5,
            yaw_sigma_rad: 0.05,
            frame_id: "odom".into(),
            smooth: true,
            heading_prior: crate::heading::HeadingPriorConfig::default(),
            mount: crate::mount::MountConfig::default(),
            constraints: ConstraintsConfig::default(),
        }
    }
}

/// Why the odometry could not be set up or had to stop.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OdometryError {
    /// The TOML table does not match [`OdometryConfig`].
    #[error("odometry config: {0}")]
    Toml(String),
    /// `window` other than 64.
    #[error(
        "odometry config: window = {0}: the velocity network takes 64 samples; set window = 64"
    )]
    Window(usize),
    /// `stride` = 0.
    #[error("odometry config: stride = 0: expected at least 1 sample (5 = 10 Hz at 50 Hz)")]
    Stride,
    /// A bad number elsewhere.
    #[error("odometry config: {field} = {value}: expected {expected}")]
    Number {
        /// What the field takes.
        expected: &'static str,
        /// Field name.
        field: &'static str,
        /// Rejected value.
        value: f64,
    },
    /// Preprocessing config.
    #[error("odometry config: preprocess: {0}")]
    Preprocess(#[source] PreprocessError),
    /// Ensemble config.
    #[error("odometry config: {0}")]
    Ensemble(#[from] EnsembleConfigError),
    /// The model could not be loaded.
    #[error("odometry: {0}")]
    Rae(#[from] RaeError),
    /// `method = "recorded"` without a file.
    #[error(
        "odometry config: method = \"recorded\" needs velocities = \"FILE\" (a velocity file: CSV t_ns,vx,vy,cov_xx,cov_xy,cov_yy)"
    )]
    NoVelocities,
    /// A velocity file with another method.
    #[error(
        "odometry config: velocities = {path:?} is read only with method = \"recorded\" (method is \"{}\"): set method = \"recorded\" or remove velocities",
        method.as_str()
    )]
    VelocitiesUnused {
        /// The file.
        path: PathBuf,
        /// The method set.
        method: Method,
    },
    /// The velocity file could not be used.
    #[error("odometry: {0}")]
    Recorded(#[from] crate::recorded::RecordedError),
    /// Kalman config or a filter failure.
    #[error("odometry: {0}")]
    Kalman(#[from] KalmanError),
    /// Baseline config.
    #[error("odometry config: {0}")]
    Baseline(#[from] BaselineConfigError),
    /// Inference failed.
    #[error("odometry: {0}")]
    Network(#[from] NetworkError),
    /// The measured sample rate is not the configured one.
    #[error(
        "IMU sample rate is {measured_hz:.2} Hz (the median interval over the first {span_s:.2} s, {samples} samples) \
         but the odometry is configured for {expected_hz} Hz (preprocess.orientation.sample_rate_hz; the network \
         was trained at 50 Hz): resample the input to {expected_hz} Hz before replaying it, or fix the phone app's IMU rate"
    )]
    SampleRate {
        /// Measured rate.
        measured_hz: f64,
        /// Configured rate.
        expected_hz: f64,
        /// Samples used.
        samples: u64,
        /// Time span used, s.
        span_s: f64,
    },
}

impl OdometryConfig {
    /// Parses a `toml::Table` (the daemon's `[[stages]]` entry minus its own keys).
    pub fn from_toml(table: &toml::Table) -> Result<Self, OdometryError> {
        Self::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| OdometryError::Toml(e.message().to_string()))
    }

    /// Checks everything that does not need the model file.
    pub fn validate(&self) -> Result<(), OdometryError> {
        if self.window != WINDOW {
            return Err(OdometryError::Window(self.window));
        }
        if self.stride == 0 {
            return Err(OdometryError::Stride);
        }
        for (field, value) in [
            ("rate_tolerance", self.rate_tolerance),
            ("yaw_sigma_rad", self.yaw_sigma_rad),
            ("max_window_gap_periods", self.max_window_gap_periods),
            ("constraints.side_slip_sigma_mps", self.constraints.side_slip_sigma_mps),
            ("constraints.side_slip_max_turn_deg_s", self.constraints.side_slip_max_turn_deg_s),
            ("constraints.zero_velocity_sigma_mps", self.constraints.zero_velocity_sigma_mps),
            ("constraints.zero_yaw_rate_sigma_deg_s", self.constraints.zero_yaw_rate_sigma_deg_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(OdometryError::Number {
                    field,
                    value,
                    expected: "a finite number > 0",
                });
            }
        }
        if let Some((field, value)) = self.heading_prior.invalid() {
            return Err(OdometryError::Number { field, value, expected: "a finite number > 0" });
        }
        if let Some((field, value, expected)) = self.mount.invalid() {
            return Err(OdometryError::Number { field, value, expected });
        }
        match (self.method, &self.velocities) {
            (Method::Recorded, None) => return Err(OdometryError::NoVelocities),
            (Method::Rae | Method::Baseline, Some(path)) => {
                return Err(OdometryError::VelocitiesUnused {
                    path: path.clone(),
                    method: self.method,
                });
            }
            _ => {}
        }
        Preprocessor::new(self.preprocess.clone()).map_err(OdometryError::Preprocess)?;
        self.ensemble.angles()?;
        self.kalman.validate()?;
        self.baseline.validate()?;
        Ok(())
    }

    /// Whether the filter needs its heading block (a measurement observes it).
    pub fn heading_state(&self) -> bool {
        self.constraints.zero_yaw_rate || self.heading_prior.enabled
    }

    /// The method actually used: the baseline when `method = "rae"` but no model is set.
    pub fn effective_method(&self) -> Method {
        match self.method {
            Method::Rae if self.model.is_none() => Method::Baseline,
            m => m,
        }
    }
}
