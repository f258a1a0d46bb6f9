//! The odometry stage: raw IMU in, `Velocity2D` and `Pose2D` out at the window stride, the
//! run's `Trajectory` at its end.
//!
//! Why one core: the daemon's stage ([`OdometryStage`]) and the offline replay
//! ([`crate::replay`]) must give the same trajectory for the same input, so both drive
//! [`OdometryCore`], sample by sample, streaming, no look-ahead.
//!
//! Per raw sample: [`Preprocessor::push`] (VQF + HACF) → ring buffer of the last 64 HACF
//! samples. Every `stride` accepted samples (default 5 = 10 Hz at 50 Hz) the core emits an
//! [`Estimate`] at the time of the newest sample:
//!
//! * velocity: the rotation-augmented ensemble on the window (`method = "rae"`, K = 1 is
//!   RoNIN) or the constant-speed baseline (`method = "baseline"`, or no `model` configured),
//!   with its covariance;
//! * the Kalman filter predicts to that time and fuses the velocity;
//! * yaw: the HACF heading of the phone axis that defined the HACF x direction (0 at the
//!   start; the phone is assumed to look forward, REP-103 x forward).
//!
//! Bad input (issue 5), each tested in `tests/stage_bad_input.rs`:
//!
//! * **a NaN or infinite sample** is rejected by the preprocessor; the stage returns
//!   [`StageError::Sample`] (the runner counts and logs it), the core counts it, and no window
//!   containing the hole is used: until 64 good samples have followed it, the emissions are
//!   predict-only (a pose, no velocity);
//! * **a timestamp gap** longer than `max_window_gap_periods` sample periods (default 2.5: one
//!   lost sample is tolerated, the window then spans 1.3 s instead of 1.28 s) makes the windows
//!   that span it unusable in the same way; a gap longer than one window (1.28 s) empties the window
//!   buffer (logged), while the pose and the filter carry on;
//! * **a sample rate other than the configured one** (50 Hz) is measured over the first second
//!   of timestamps; beyond `rate_tolerance` (default 10 %) the core refuses with
//!   [`OdometryError::SampleRate`] (a [`StageError::Fatal`] in the daemon) naming the measured
//!   rate and the fix. We refuse rather than resample: the VQF time constants, the 64-sample
//!   window and the trained network all assume the configured rate, and a silent resampler
//!   would hide a mis-configured phone app.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use piggyback_plugin::{Event, Inputs, OutputDecl, Outputs, RunKind, Stage, StageError};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use serde::{Deserialize, Serialize};

use crate::baseline::{BaselineConfig, BaselineConfigError};
use crate::hacf::{HacfSample, PreprocessConfig, PreprocessError, Preprocessor};
use crate::kalman::{Kalman, KalmanConfig, KalmanError};
use crate::network::{NetworkError, WINDOW, Window};
use crate::rae::{EnsembleConfig, EnsembleConfigError, Rae, RaeError};
use piggyback_proto::geometry::heading_of_axis;

/// Which velocity source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The network in the rotation-augmented ensemble (K = 1: RoNIN). Needs `model`.
    #[default]
    Rae,
    /// Constant speed along the gyro heading while moving ([`crate::baseline`]).
    Baseline,
}

impl Method {
    /// `"rae"` or `"baseline"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Rae => "rae",
            Method::Baseline => "baseline",
        }
    }
}

/// `[[stages]] kind = "rae-odometry"` settings: every field optional, unknown fields rejected.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// `"rae"` (default) or `"baseline"`. With `"rae"` and no `model`, the baseline is used
    /// (logged as a warning).
    pub method: Method,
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
    /// With the network: fuse a zero velocity while VQF reports rest. Default false — VQF's
    /// rest detector also fires during smooth straight driving, where a zero would be wrong.
    pub zero_velocity_at_rest: bool,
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
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            method: Method::Rae,
            model: None,
            ensemble: EnsembleConfig::default(),
            window: WINDOW,
            stride: 5,
            preprocess: PreprocessConfig::default(),
            kalman: KalmanConfig::default(),
            baseline: BaselineConfig::default(),
            rate_tolerance: 0.1,
            max_window_gap_periods: 2.5,
            zero_velocity_at_rest: false,
            yaw_sigma_rad: 0.05,
            frame_id: "odom".into(),
            smooth: true,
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
    #[error("odometry config: {field} = {value}: expected a finite number > 0")]
    Number {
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
        "IMU sample rate is {measured_hz:.2} Hz (measured over the first {span_s:.2} s, {samples} samples) \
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
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(OdometryError::Number { field, value });
            }
        }
        Preprocessor::new(self.preprocess.clone()).map_err(OdometryError::Preprocess)?;
        self.ensemble.angles()?;
        self.kalman.validate()?;
        self.baseline.validate()?;
        Ok(())
    }

    /// The method actually used: the baseline when `method = "rae"` but no model is set.
    pub fn effective_method(&self) -> Method {
        if self.model.is_none() { Method::Baseline } else { self.method }
    }
}

/// One emission of the core.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Time of the newest sample in the window, ns.
    pub t_ns: u64,
    /// The fused velocity measurement (world frame) and its covariance; `None` when the window
    /// was unusable (predict-only step).
    pub velocity: Option<(Vector2<f64>, Matrix2<f64>)>,
    /// Filtered position, m.
    pub position: Vector2<f64>,
    /// Yaw, rad.
    pub yaw: f64,
    /// Covariance of (x, y, yaw).
    pub covariance: Matrix3<f64>,
}

impl Estimate {
    /// As a `Pose2D` message.
    pub fn pose_msg(&self, frame_id: &str) -> pb::Pose2D {
        pb::Pose2D {
            t_ns: self.t_ns,
            x: self.position.x,
            y: self.position.y,
            yaw: self.yaw,
            covariance: self.covariance.transpose().iter().copied().collect(),
            frame_id: frame_id.to_string(),
        }
    }

    /// As a `Velocity2D` message (when the step fused one).
    pub fn velocity_msg(&self, frame_id: &str) -> Option<pb::Velocity2D> {
        self.velocity.map(|(v, c)| pb::Velocity2D {
            t_ns: self.t_ns,
            vx: v.x,
            vy: v.y,
            covariance: c.transpose().iter().copied().collect(),
            frame_id: frame_id.to_string(),
        })
    }
}

/// Counters of what the core saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Counters {
    /// Raw samples offered.
    pub samples: u64,
    /// Samples rejected by the preprocessor (non-finite, or timestamp not increasing).
    pub rejected: u64,
    /// Gaps longer than `max_window_gap_periods` periods.
    pub gaps: u64,
    /// Gaps longer than one window (buffer emptied).
    pub long_gaps: u64,
    /// Emissions.
    pub estimates: u64,
    /// Emissions whose window was unusable (predict-only).
    pub skipped_windows: u64,
}

/// Time spent per step, summed (only when profiling is on).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// VQF + HACF.
    pub preprocess: Duration,
    /// Window assembly + network (RAE) or baseline.
    pub velocity: Duration,
    /// Kalman filter.
    pub kalman: Duration,
}

enum Source {
    Rae(Box<Rae>),
    Baseline,
}

/// What a new sample's timestamp says about the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Gap {
    /// Within `max_gap_periods` periods of the previous sample.
    None,
    /// Longer: the windows spanning it are unusable.
    Short,
    /// Longer than a window (s given): the buffer was emptied.
    Long(f64),
}

/// The last 64 HACF samples and whether they form a usable network window: full, and no
/// rejected sample or timestamp gap inside. Shared by the stage and the dataset exporter, so
/// training windows obey the same rules as inference windows.
#[derive(Debug, Clone)]
pub struct WindowBuffer {
    ring: Vec<HacfSample>,
    head: usize,
    /// Accepted samples until the newest defect has left the window.
    defect_left: usize,
    last_t_ns: Option<u64>,
    period_s: f64,
    max_gap_periods: f64,
}

impl WindowBuffer {
    /// An empty buffer for a stream at `sample_rate_hz`.
    /// `max_gap_periods`: the longest step between samples, in sample periods, that a window
    /// may contain (2.5 tolerates one lost sample).
    pub fn new(sample_rate_hz: f64, max_gap_periods: f64) -> Self {
        Self {
            ring: Vec::with_capacity(WINDOW),
            head: 0,
            defect_left: 0,
            last_t_ns: None,
            period_s: 1.0 / sample_rate_hz,
            max_gap_periods,
        }
    }

    /// Empties the buffer.
    pub fn clear(&mut self) {
        self.ring.clear();
        self.head = 0;
        self.defect_left = 0;
        self.last_t_ns = None;
    }

    /// A sample was rejected: the windows that would contain the hole are unusable.
    pub fn reject(&mut self) {
        self.defect_left = WINDOW;
    }

    /// Appends an accepted sample.
    pub fn push(&mut self, h: HacfSample) -> Gap {
        let mut gap = Gap::None;
        if let Some(prev) = self.last_t_ns {
            let dt_s = h.t_ns.saturating_sub(prev) as f64 * 1e-9;
            if dt_s > WINDOW as f64 * self.period_s {
                self.ring.clear();
                self.head = 0;
                self.defect_left = 0;
                gap = Gap::Long(dt_s);
            } else if dt_s > self.max_gap_periods * self.period_s {
                self.defect_left = WINDOW;
                gap = Gap::Short;
            }
        }
        self.last_t_ns = Some(h.t_ns);
        if self.ring.len() < WINDOW {
            self.ring.push(h);
        } else {
            self.ring[self.head] = h;
            self.head = (self.head + 1) % WINDOW;
        }
        self.defect_left = self.defect_left.saturating_sub(1);
        gap
    }

    /// Full and free of holes and gaps.
    pub fn usable(&self) -> bool {
        self.ring.len() == WINDOW && self.defect_left == 0
    }

    /// The samples, oldest first.
    pub fn samples(&self) -> impl Iterator<Item = &HacfSample> {
        let n = self.ring.len();
        (0..n).map(move |i| &self.ring[(self.head + i) % n])
    }

    /// The oldest sample.
    pub fn oldest(&self) -> Option<&HacfSample> {
        self.samples().next()
    }

    /// The network input (channels first: acc xyz, gyr xyz); zero-padded when not full.
    pub fn window(&self) -> Window {
        let mut w = Window::default();
        for (t, s) in self.samples().enumerate() {
            for c in 0..3 {
                w.0[c][t] = s.acc[c] as f32;
                w.0[c + 3][t] = s.gyr[c] as f32;
            }
        }
        w
    }
}

/// The shared streaming core of the stage and the replay.
pub struct OdometryCore {
    config: OdometryConfig,
    pre: Preprocessor,
    source: Source,
    kalman: Kalman,
    window: WindowBuffer,
    since_emit: usize,
    rate_start: Option<u64>,
    rate_checked: bool,
    rate_samples: u64,
    counters: Counters,
    poses: Vec<pb::Pose2D>,
    profile: bool,
    timings: Timings,
}

impl std::fmt::Debug for OdometryCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OdometryCore")
            .field("method", &self.method())
            .field("k", &self.k())
            .field("counters", &self.counters)
            .finish()
    }
}

impl OdometryCore {
    /// Validates `config`, loads the model (if any) once.
    pub fn new(config: OdometryConfig) -> Result<Self, OdometryError> {
        config.validate()?;
        let source = match (config.effective_method(), &config.model) {
            (Method::Rae, Some(path)) => Source::Rae(Box::new(Rae::load(path, &config.ensemble)?)),
            _ => {
                if config.method == Method::Rae {
                    tracing::warn!(
                        "odometry: method = \"rae\" but no model configured: using the constant-speed baseline"
                    );
                }
                Source::Baseline
            }
        };
        Self::with_source(config, source)
    }

    /// Like [`new`](Self::new) with an already built ensemble (tests, benches, in-memory models).
    pub fn with_rae(mut config: OdometryConfig, rae: Rae) -> Result<Self, OdometryError> {
        config.method = Method::Rae;
        config.validate()?;
        Self::with_source(config, Source::Rae(Box::new(rae)))
    }

    fn with_source(mut config: OdometryConfig, source: Source) -> Result<Self, OdometryError> {
        config.kalman.keep_history |= config.smooth;
        let pre =
            Preprocessor::new(config.preprocess.clone()).map_err(OdometryError::Preprocess)?;
        let kalman = Kalman::new(config.kalman.clone())?;
        Ok(Self {
            pre,
            source,
            kalman,
            window: WindowBuffer::new(
                config.preprocess.orientation.sample_rate_hz,
                config.max_window_gap_periods,
            ),
            since_emit: 0,
            rate_start: None,
            rate_checked: false,
            rate_samples: 0,
            counters: Counters::default(),
            poses: Vec::new(),
            profile: false,
            timings: Timings::default(),
            config,
        })
    }

    /// Measure time per step (replay's summary). Off by default.
    pub fn set_profiling(&mut self, on: bool) {
        self.profile = on;
    }

    /// The configuration.
    pub fn config(&self) -> &OdometryConfig {
        &self.config
    }

    /// The velocity source in use.
    pub fn method(&self) -> Method {
        match self.source {
            Source::Rae(_) => Method::Rae,
            Source::Baseline => Method::Baseline,
        }
    }

    /// Ensemble size (0 for the baseline).
    pub fn k(&self) -> usize {
        match &self.source {
            Source::Rae(r) => r.k(),
            Source::Baseline => 0,
        }
    }

    /// What the core has seen.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Summed step times (zero unless profiling).
    pub fn timings(&self) -> Timings {
        self.timings
    }

    /// Every pose emitted in this run, in order.
    pub fn poses(&self) -> &[pb::Pose2D] {
        &self.poses
    }

    /// The Kalman filter (for its smoother).
    pub fn kalman(&self) -> &Kalman {
        &self.kalman
    }

    /// Forgets the run: new origin, new heading, empty window, the sample rate measured anew;
    /// counters kept.
    pub fn reset_run(&mut self) -> Result<(), OdometryError> {
        self.pre.reset();
        self.kalman = Kalman::new(self.config.kalman.clone())?;
        self.window.clear();
        self.since_emit = 0;
        self.rate_start = None;
        self.rate_checked = false;
        self.rate_samples = 0;
        self.poses.clear();
        Ok(())
    }

    /// The run's poses after the Rauch–Tung–Striebel smoother (positions smoothed, yaw and
    /// covariance as online); `None` unless the filter keeps its history.
    pub fn smoothed_poses(&self) -> Option<Vec<pb::Pose2D>> {
        if !self.config.kalman.keep_history {
            return None;
        }
        let states = self.kalman.smooth();
        let mut j = 0;
        Some(
            self.poses
                .iter()
                .map(|p| {
                    while j + 1 < states.len() && states[j].t_ns < p.t_ns {
                        j += 1;
                    }
                    match states.get(j).filter(|s| s.t_ns == p.t_ns) {
                        Some(s) => pb::Pose2D { x: s.x[0], y: s.x[1], ..p.clone() },
                        None => p.clone(),
                    }
                })
                .collect(),
        )
    }

    /// Takes the run's trajectory and, with `smooth`, its smoothed version (and resets for the
    /// next run).
    pub fn finish_run(
        &mut self,
        run_id: &str,
    ) -> Result<(pb::Trajectory, Option<pb::Trajectory>), OdometryError> {
        let smoothed = self.smoothed_poses().map(|poses| pb::Trajectory {
            run_id: run_id.to_string(),
            poses,
            refined: false,
        });
        let poses = std::mem::take(&mut self.poses);
        self.reset_run()?;
        Ok((pb::Trajectory { run_id: run_id.to_string(), poses, refined: false }, smoothed))
    }

    fn check_rate(&mut self, t_ns: u64) -> Result<(), OdometryError> {
        if self.rate_checked {
            return Ok(());
        }
        let start = *self.rate_start.get_or_insert(t_ns);
        self.rate_samples += 1;
        let span_s = t_ns.saturating_sub(start) as f64 * 1e-9;
        if span_s < 1.0 {
            return Ok(());
        }
        self.rate_checked = true;
        let measured_hz = (self.rate_samples - 1) as f64 / span_s;
        let expected_hz = self.config.preprocess.orientation.sample_rate_hz;
        if ((measured_hz - expected_hz) / expected_hz).abs() > self.config.rate_tolerance {
            return Err(OdometryError::SampleRate {
                measured_hz,
                expected_hz,
                samples: self.rate_samples,
                span_s,
            });
        }
        Ok(())
    }

    /// Processes one raw sample; `Ok(Some(_))` at each stride. A rejected sample is an
    /// `Err(OdometryError::Preprocess(..))` after which the core carries on; a sample-rate
    /// mismatch is an `Err(OdometryError::SampleRate)` after which it should not be fed.
    pub fn push(&mut self, s: &ImuSample) -> Result<Option<Estimate>, OdometryError> {
        self.counters.samples += 1;
        let started = self.profile.then(Instant::now);
        let pushed = self.pre.push(s.t_ns, Vector3::from(s.acc), Vector3::from(s.gyr));
        if let Some(t) = started {
            self.timings.preprocess += t.elapsed();
        }
        let h = match pushed {
            Ok(h) => h,
            Err(e) => {
                self.counters.rejected += 1;
                self.window.reject();
                return Err(OdometryError::Preprocess(e));
            }
        };
        self.check_rate(h.t_ns)?;
        match self.window.push(h) {
            Gap::None => {}
            Gap::Short => self.counters.gaps += 1,
            Gap::Long(gap_s) => {
                self.counters.gaps += 1;
                self.counters.long_gaps += 1;
                tracing::warn!(
                    t_ns = h.t_ns,
                    gap_s,
                    "IMU gap longer than a window: window buffer emptied, pose kept"
                );
            }
        }
        self.since_emit += 1;
        if self.since_emit < self.config.stride {
            return Ok(None);
        }
        self.since_emit = 0;
        self.emit(&h).map(Some)
    }

    fn emit(&mut self, h: &HacfSample) -> Result<Estimate, OdometryError> {
        let axis = self.pre.hacf().initial_heading().map_or(Vector3::x(), |(_, a)| a.vector());
        let yaw = heading_of_axis(&h.quat, &axis).unwrap_or(0.0);
        let started = self.profile.then(Instant::now);
        let usable = self.window.usable();
        let velocity = match &self.source {
            Source::Baseline => Some(self.config.baseline.velocity(yaw, h.rest)),
            Source::Rae(rae) if usable => {
                if self.config.zero_velocity_at_rest && h.rest {
                    let f = self.config.ensemble.floor_mps;
                    Some((Vector2::zeros(), Matrix2::identity() * f * f))
                } else {
                    let w = self.window.window();
                    let out = rae.estimate(&w, yaw)?;
                    Some((out.velocity, out.covariance))
                }
            }
            Source::Rae(_) => None,
        };
        if let Some(t) = started {
            self.timings.velocity += t.elapsed();
        }
        let started = self.profile.then(Instant::now);
        self.kalman.predict_to(h.t_ns)?;
        if let Some((v, r)) = velocity {
            self.kalman.update_velocity(v, r)?;
        } else {
            self.counters.skipped_windows += 1;
        }
        if let Some(t) = started {
            self.timings.kalman += t.elapsed();
        }
        let st = self.kalman.state();
        let mut covariance = Matrix3::zeros();
        covariance.fixed_view_mut::<2, 2>(0, 0).copy_from(&st.position_covariance());
        covariance[(2, 2)] = self.config.yaw_sigma_rad.powi(2);
        let e = Estimate { t_ns: h.t_ns, velocity, position: st.position(), yaw, covariance };
        self.counters.estimates += 1;
        self.poses.push(e.pose_msg(&self.config.frame_id));
        Ok(e)
    }
}

/// The daemon stage (`kind = "rae-odometry"`): IMU in; `velocity`, `pose` at the stride and
/// `trajectory` at each run end out.
pub struct OdometryStage {
    core: OdometryCore,
}

impl OdometryStage {
    /// Builds the stage (loads the model once).
    pub fn new(config: OdometryConfig) -> Result<Self, OdometryError> {
        Ok(Self { core: OdometryCore::new(config)? })
    }

    /// From the daemon's TOML table; relative `model` paths are resolved against `base_dir`.
    pub fn from_toml(table: &toml::Table, base_dir: Option<&Path>) -> Result<Self, OdometryError> {
        let mut config = OdometryConfig::from_toml(table)?;
        if let (Some(base), Some(m)) = (base_dir, config.model.as_mut())
            && m.is_relative()
        {
            *m = base.join(&*m);
        }
        Self::new(config)
    }

    /// Wraps an existing core (tests with in-memory models).
    pub fn from_core(core: OdometryCore) -> Self {
        Self { core }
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
        Inputs { imu: true, ..Inputs::default() }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![
            OutputDecl::record_only(&names::VELOCITY),
            OutputDecl::new(&names::POSE),
            OutputDecl::new(&names::TRAJECTORY),
            OutputDecl::record_only(&names::TRAJECTORY_SMOOTHED),
        ]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Imu(s) => {
                let Some(e) = self.core.push(s).map_err(to_stage_error)? else { return Ok(()) };
                let frame = &self.core.config.frame_id;
                if let Some(v) = e.velocity_msg(frame) {
                    out.publish(&names::VELOCITY, e.t_ns, &v)?;
                }
                out.publish(&names::POSE, e.t_ns, &e.pose_msg(frame))
            }
            Event::Run(r) if r.kind == RunKind::Started => {
                self.core.reset_run().map_err(to_stage_error)
            }
            Event::Run(r) => {
                let (traj, smoothed) = self.core.finish_run(r.run_id).map_err(to_stage_error)?;
                tracing::info!(
                    run = r.run_id,
                    end = r.kind.as_str(),
                    poses = traj.poses.len(),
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
}
