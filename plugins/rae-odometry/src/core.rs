//! The odometry core: raw IMU in, one [`Estimate`] (velocity, filtered position, yaw) per
//! window stride out. [`crate::stage::OdometryStage`] publishes what it emits.
//!
//! Why a core apart from the stage: it is plain streaming computation (sample by sample, no
//! look-ahead, no bus), which the stage wraps and the benches time. Nothing offline drives it
//! directly: replay, eval and the tests run the stage under the SDK's replay engine
//! ([`crate::replay`]), so they get exactly what the daemon publishes.
//!
//! Per raw sample: [`Preprocessor::push`] (VQF + HACF) → ring buffer of the last 64 HACF
//! samples. Every `stride` accepted samples (default 5 = 10 Hz at 50 Hz) the core emits an
//! [`Estimate`] at the time of the newest sample:
//!
//! * velocity: the rotation-augmented ensemble on the window (`method = "rae"`, K = 1 is
//!   RoNIN), the constant-speed baseline (`method = "baseline"`, or no `model` configured) or
//!   a velocity file's line for this time (`method = "recorded"`, [`crate::recorded`]), with
//!   its covariance;
//! * the Kalman filter predicts to that time and fuses the velocity, then the motion
//!   constraints that are on (`[constraints]`: no side slip; zero velocity and zero yaw rate at
//!   rest) and the heading prior's measurement (`[heading_prior]`);
//! * yaw: the robot's heading (REP-103 `base_link`, x forward) in `odom`: the HACF heading of the
//!   phone axis that defined the HACF x direction, less the mount yaw ([`crate::mount`]), plus
//!   the filter's heading correction. The mount yaw is the one known at the run's start (the
//!   estimate of earlier runs, or the configured one) for the whole run, so that a run's poses
//!   never jump when the estimate moves; `odom`'s x axis is the robot's heading at the start.
//!
//! Bad input (issue 5), each tested in `tests/stage_bad_input.rs`:
//!
//! * **a NaN or infinite sample** is rejected by the preprocessor; the stage returns
//!   [`piggyback_sdk::StageError::Sample`] (the runner counts and logs it), the core counts it, and no window
//!   containing the hole is used: until 64 good samples have followed it, the emissions are
//!   predict-only (a pose, no velocity);
//! * **a timestamp gap** longer than `max_window_gap_periods` sample periods (default 2.5: one
//!   lost sample is tolerated, the window then spans 1.3 s instead of 1.28 s) makes the windows
//!   that span it unusable in the same way; a gap longer than one window (1.28 s) empties the window
//!   buffer (logged), while the pose and the filter carry on;
//! * **a sample rate other than the configured one** (50 Hz) is measured as the median sample
//!   interval over the first second of timestamps (so a lost batch, a gap, is not a slower
//!   rate: the gap rules above take it); beyond `rate_tolerance` (default 10 %) the core refuses with
//!   [`OdometryError::SampleRate`] (a [`piggyback_sdk::StageError::Fatal`] in the daemon) naming the measured
//!   rate and the fix. Every daemon source passes the stream through the resampler
//!   (`piggyback_sdk::input::resample`) first, so this refusal is for inputs that bypass it (a
//!   foreign bus publisher, `dataset export` of an unresampled file): the VQF time constants,
//!   the 64-sample window and the trained network all assume the configured rate.

use std::time::{Duration, Instant};

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use piggyback_proto::geometry::heading_of_axis;
use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use serde::Serialize;

use crate::config::{Method, OdometryConfig, OdometryError};
use crate::hacf::{HacfSample, Preprocessor};
use crate::kalman::Kalman;
use crate::mount::{MountEstimate, MountEstimator, MountStep};
use crate::rae::Rae;
use crate::window::{Gap, WindowBuffer};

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
    /// The orientation filter's gyro-bias estimate about the vertical, rad/s
    /// ([`HacfSample::yaw_rate_bias`]).
    pub yaw_rate_bias: f64,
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
            yaw_rate_bias: Some(self.yaw_rate_bias),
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
    /// Emissions for which a velocity file (`method = "recorded"`) had no line near their time
    /// (predict-only, counted in `skipped_windows` too).
    pub recorded_misses: u64,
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
    Recorded(Box<crate::recorded::RecordedVelocities>),
}

/// Sample intervals the rate check measures at least (besides a second of samples).
const RATE_MIN_STEPS: usize = 16;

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
    /// The sample intervals measured so far (ns), until the rate is checked.
    rate_steps: Vec<u64>,
    rate_last: Option<u64>,
    counters: Counters,
    poses: Vec<pb::Pose2D>,
    profile: bool,
    timings: Timings,
    /// Inside a run: windows are estimated and poses emitted. Between runs (the robot on its
    /// dock) samples only go through the orientation filter and into the window.
    in_run: bool,
    /// The robot's heading at the run's start by the orientation filter and the mount yaw
    /// known then: the `odom` frame's x axis.
    origin_yaw: f64,
    /// The mount yaw used for `origin_yaw`.
    origin_mount: f64,
    /// The phone's heading at the previous emission (its rate gates the mount estimate and is
    /// the zero-yaw-rate measurement).
    last_heading: Option<(u64, f64)>,
    mount: MountEstimator,
    /// Σ of the specific force in the phone frame since the last emission (for the mount
    /// estimate), and the count.
    stride_acc: (Vector3<f64>, usize),
    /// Orientation of the newest accepted sample.
    last_quat: Option<nalgebra::UnitQuaternion<f64>>,
    /// The rectilinear-store heading prior (off unless configured).
    prior: crate::heading::HeadingPrior,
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
        let source = match (config.effective_method(), &config.model, &config.velocities) {
            (Method::Recorded, _, Some(path)) => {
                Source::Recorded(Box::new(crate::recorded::RecordedVelocities::load(path)?))
            }
            (Method::Rae, Some(path), _) => {
                Source::Rae(Box::new(Rae::load(path, &config.ensemble)?))
            }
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
        config.kalman.heading_state = config.heading_state();
        config.kalman.yaw_bias_state = config.constraints.zero_yaw_rate
            || (config.heading_prior.enabled && config.heading_prior.track_bias);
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
            rate_steps: Vec::new(),
            rate_last: None,
            counters: Counters::default(),
            poses: Vec::new(),
            profile: false,
            timings: Timings::default(),
            in_run: true,
            origin_yaw: 0.0,
            origin_mount: 0.0,
            last_heading: None,
            mount: MountEstimator::new(config.mount.clone()),
            stride_acc: (Vector3::zeros(), 0),
            last_quat: None,
            prior: crate::heading::HeadingPrior::new(config.heading_prior.clone()),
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
            Source::Recorded(_) => Method::Recorded,
        }
    }

    /// Ensemble size (0 for the baseline and recorded velocities).
    pub fn k(&self) -> usize {
        match &self.source {
            Source::Rae(r) => r.k(),
            Source::Baseline | Source::Recorded(_) => 0,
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

    /// Begins a run here (the robot leaves its dock): the `odom` origin is the current position
    /// and its x axis the current heading (`odom` per REP-105: the start pose at the dock). The
    /// orientation filter and the window go on undisturbed — they have been converging on the
    /// dock — so the run's first window is already usable.
    pub fn start_run(&mut self) -> Result<(), OdometryError> {
        self.kalman = Kalman::new(self.config.kalman.clone())?;
        self.poses.clear();
        self.since_emit = 0;
        self.prior.reset();
        self.origin_mount = self.mount.estimate().yaw_rad;
        self.stride_acc = (Vector3::zeros(), 0);
        self.origin_yaw = self.last_quat.as_ref().map_or(0.0, |q| {
            let axis = self.pre.hacf().initial_heading().map_or(Vector3::x(), |(_, a)| a.vector());
            heading_of_axis(q, &axis).unwrap_or(0.0)
        }) - self.origin_mount;
        self.in_run = true;
        Ok(())
    }

    /// The mount yaw in use from the next run's start ([`crate::mount`]).
    pub fn mount_yaw(&self) -> MountEstimate {
        self.mount.estimate()
    }

    /// The mount yaw's estimate so far, however uncertain.
    pub fn mount_estimate(&self) -> Option<MountEstimate> {
        self.mount.estimated()
    }

    /// What the heading prior did in this run.
    pub fn prior_report(&self) -> crate::heading::PriorReport {
        self.prior.report()
    }

    /// Whether a run is open (a core made on its own is in one; the stage waits for a start).
    pub fn in_run(&self) -> bool {
        self.in_run
    }

    /// Leaves the run without a trajectory (the stage before its first run).
    pub fn idle(&mut self) {
        self.in_run = false;
        self.poses.clear();
    }

    /// Forgets everything: new origin, new heading, empty window, the sample rate measured
    /// anew; counters kept.
    pub fn reset_run(&mut self) -> Result<(), OdometryError> {
        self.origin_yaw = 0.0;
        self.origin_mount = 0.0;
        self.last_heading = None;
        self.mount.reset();
        self.last_quat = None;
        self.pre.reset();
        self.kalman = Kalman::new(self.config.kalman.clone())?;
        self.window.clear();
        self.since_emit = 0;
        self.rate_start = None;
        self.rate_checked = false;
        self.rate_samples = 0;
        self.rate_steps.clear();
        self.rate_last = None;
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

    /// Takes the run's trajectory and, with `smooth`, its smoothed version, and leaves the run
    /// (the orientation filter goes on).
    pub fn finish_run(
        &mut self,
        run_id: &str,
    ) -> Result<(pb::Trajectory, Option<pb::Trajectory>), OdometryError> {
        let smoothed = self.smoothed_poses().map(|poses| pb::Trajectory {
            run_id: run_id.to_string(),
            poses,
            ..Default::default()
        });
        let poses = std::mem::take(&mut self.poses);
        self.kalman = Kalman::new(self.config.kalman.clone())?;
        self.in_run = false;
        Ok((pb::Trajectory { run_id: run_id.to_string(), poses, ..Default::default() }, smoothed))
    }

    fn check_rate(&mut self, t_ns: u64) -> Result<(), OdometryError> {
        if self.rate_checked {
            return Ok(());
        }
        let start = *self.rate_start.get_or_insert(t_ns);
        self.rate_samples += 1;
        if let Some(last) = self.rate_last.replace(t_ns)
            && t_ns > last
        {
            self.rate_steps.push(t_ns - last);
        }
        let span_s = t_ns.saturating_sub(start) as f64 * 1e-9;
        if span_s < 1.0 || self.rate_steps.len() < RATE_MIN_STEPS {
            return Ok(());
        }
        self.rate_checked = true;
        // the median interval, as the sources' resampler decides: a lost batch (a gap) or a
        // burst does not move it, while counting samples over the span would read a stream
        // with a 0.2 s gap at its start as 41 Hz (issue 30)
        let mut steps = std::mem::take(&mut self.rate_steps);
        let mid = steps.len() / 2;
        let median_ns = *steps.select_nth_unstable(mid).1;
        let measured_hz = 1e9 / median_ns as f64;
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
        let acc = Vector3::from(s.acc);
        let pushed = self.pre.push(s.t_ns, acc, Vector3::from(s.gyr));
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
        self.last_quat = Some(h.quat);
        // the raw sample is in the phone frame, as the mount estimate needs (see crate::mount)
        self.stride_acc.0 += acc;
        self.stride_acc.1 += 1;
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
        if !self.in_run {
            return Ok(None);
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
        // The velocity sources work in the HACF frame; the run's `odom` frame is it turned by
        // the robot's heading at the run's start.
        let heading = heading_of_axis(&h.quat, &axis).unwrap_or(0.0);
        let started = self.profile.then(Instant::now);
        let usable = self.window.usable();
        let velocity = match &self.source {
            Source::Baseline => Some(self.config.baseline.velocity(heading, h.rest)),
            Source::Rae(rae) if usable => {
                let w = self.window.window();
                let out = rae.estimate(&w, heading)?;
                Some((out.velocity, out.covariance))
            }
            Source::Rae(_) => None,
            // the file's velocity and covariance, the ensemble's floor added as to the
            // network's spread (crate::recorded)
            Source::Recorded(r) => {
                let line = r.at(h.t_ns);
                self.counters.recorded_misses += u64::from(line.is_none());
                line.map(|(v, c)| {
                    (v, c + Matrix2::identity() * self.config.ensemble.floor_mps.powi(2))
                })
            }
        };
        if let Some(t) = started {
            self.timings.velocity += t.elapsed();
        }
        let started = self.profile.then(Instant::now);
        let (dt, heading_rate) = match self.last_heading {
            Some((t, y)) if h.t_ns > t => {
                let dt = (h.t_ns - t) as f64 * 1e-9;
                (dt, piggyback_proto::geometry::wrap_angle(heading - y) / dt)
            }
            _ => (0.0, 0.0),
        };
        self.last_heading = Some((h.t_ns, heading));
        if !h.rest {
            // the mount: the step's specific force in the phone frame and the velocity in the
            // phone's heading frame
            let to_phone = nalgebra::Rotation2::new(-heading);
            let n = self.stride_acc.1.max(1) as f64;
            self.mount.step(MountStep {
                t_ns: h.t_ns,
                dt,
                acceleration: self.stride_acc.0 / n,
                reference_axis: axis,
                velocity: velocity.as_ref().map(|(v, _)| to_phone * v),
                heading_rate,
            });
        }
        self.stride_acc = (Vector3::zeros(), 0);
        let wrap = piggyback_proto::geometry::wrap_angle;
        // the robot's heading in `odom` by the orientation filter (before the correction), with
        // the mount yaw known at the run's start: a run's poses never jump when the estimate
        // moves (it applies from the next run on)
        let raw_yaw = wrap(heading - self.origin_mount - self.origin_yaw);
        let frame = |v: Vector2<f64>, c: Matrix2<f64>, by: f64| {
            let r = nalgebra::Rotation2::new(by);
            (r * v, r.matrix() * c * r.matrix().transpose())
        };
        let raw = velocity.map(|(v, c)| frame(v, c, -self.origin_yaw));
        self.kalman.predict_to(h.t_ns)?;
        let delta = self.kalman.state().heading_correction();
        let prior = self.prior.step(h.t_ns, raw_yaw, raw.map(|(v, _)| v), delta);
        if let Some((z, sigma)) = prior {
            self.kalman.update_heading_correction(z, sigma)?;
        }
        let c = &self.config.constraints;
        if h.rest && c.zero_yaw_rate && dt > 0.0 {
            let sigma = c.zero_yaw_rate_sigma_deg_s.to_radians();
            self.kalman.update_yaw_rate_bias(heading_rate, sigma)?;
        }
        // the velocity and the heading, turned by the heading correction (0 without one)
        let delta = self.kalman.state().heading_correction();
        let velocity = raw.map(|(v, c)| frame(v, c, delta));
        let yaw = wrap(raw_yaw + delta);
        if let Some((v, r)) = velocity {
            self.kalman.update_velocity(v, r)?;
        } else {
            self.counters.skipped_windows += 1;
        }
        if c.no_side_slip && heading_rate.abs() < c.side_slip_max_turn_deg_s.to_radians() {
            // the robot's forward axis with the mount yaw of the run's start, like the published
            // yaw: a mount that changed mid-run would bend the run's path
            self.kalman.update_no_side_slip(yaw, c.side_slip_sigma_mps)?;
        }
        if h.rest && c.zero_velocity {
            self.kalman.update_zero_velocity(c.zero_velocity_sigma_mps)?;
        }
        if let Some(t) = started {
            self.timings.kalman += t.elapsed();
        }
        let st = self.kalman.state();
        let mut covariance = Matrix3::zeros();
        covariance.fixed_view_mut::<2, 2>(0, 0).copy_from(&st.position_covariance());
        covariance[(2, 2)] = self.config.yaw_sigma_rad.powi(2) + st.heading_variance();
        let e = Estimate {
            t_ns: h.t_ns,
            velocity,
            position: st.position(),
            yaw,
            covariance,
            yaw_rate_bias: h.yaw_rate_bias,
        };
        self.counters.estimates += 1;
        self.poses.push(e.pose_msg(&self.config.frame_id));
        Ok(e)
    }
}
