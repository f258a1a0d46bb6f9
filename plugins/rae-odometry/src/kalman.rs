//! A planar constant-velocity Kalman filter that integrates velocity measurements into
//! positions (paper, section III-B, last step), with a heading-correction state that the robot's
//! motion constraints and the heading prior feed, and its offline Rauch–Tung–Striebel smoother.
//!
//! Why a filter and not a plain sum: the ensemble hands over a velocity *and* its covariance
//! (the spread of the K answers). The filter weighs each measurement by it, carries a position
//! covariance for the `Pose2D` it publishes, and bridges missing windows (a rejected sample, a
//! gap) by predicting with the last velocity while its uncertainty grows.
//!
//! State `(x, y, vx, vy, δψ, b)` in the run's `odom` frame, m, m/s, rad, rad/s:
//!
//! * `(x, y, vx, vy)`: position and velocity. Process model: constant velocity driven by white
//!   acceleration noise of spectral density `accel_sigma_mps2²`, for a step of `dt` s
//!   `F = [I dt·I; 0 I]`, `Q = q·[dt³/3·I dt²/2·I; dt²/2·I dt·I]`;
//! * `δψ`: the correction to add to the orientation filter's heading (the true heading is
//!   ψ_VQF + δψ), and `b`: the orientation filter's residual yaw-rate bias (its heading drifts at
//!   `b`, so `δψ' = −b`). `δψ` walks with `yaw_walk_deg_per_sqrt_s`, `b` with
//!   `yaw_bias_walk_deg_s_per_sqrt_s`; both start at 0 (the run starts at the dock, where the
//!   orientation filter has just estimated its bias at rest).
//!
//! The heading block is switched on by [`KalmanConfig::heading_state`] (the core does when any
//! measurement that observes it is on). Off, it stays exactly zero with zero covariance; with
//! every new measurement off the filter gives what the four-state one gave before (a golden test
//! holds it to that).
//!
//! Measurements (each a linear Kalman update, Joseph form):
//!
//! * the network's velocity `z = v` ([`Kalman::update_velocity`]), turned into `odom` by the
//!   orientation filter's heading plus the current estimate of δψ. Why not `z = R(−δψ)·v` with
//!   its Jacobian: every turn of the robot would then leak a little into δψ (a change of the
//!   measured direction is either), while the network's velocity carries no heading
//!   information at all; so δψ and b are moved only by the measurements below that observe
//!   them, and the position-velocity block is exactly the four-state filter's;
//! * zero velocity at rest `v = 0` ([`Kalman::update_zero_velocity`]);
//! * zero yaw rate at rest: the orientation filter's heading rate is then `b`
//!   ([`Kalman::update_yaw_rate_bias`]);
//! * the non-holonomic constraint: no velocity across the robot's forward axis
//!   ([`Kalman::update_no_side_slip`]);
//! * a heading measurement `δψ = z` (the heading prior: [`Kalman::update_heading_correction`]).
//!
//! The smoother ([`Kalman::smooth`]) needs the filter's history, kept when
//! [`KalmanConfig::keep_history`] is on (replay does; about 800 bytes per step, 29 MB per hour
//! at 10 Hz).

use nalgebra::{Matrix2, SMatrix, SVector, Vector2};
use serde::{Deserialize, Serialize};

/// State dimension.
pub const N: usize = 6;
/// Index of the heading correction δψ in the state.
pub const YAW: usize = 4;
/// Index of the yaw-rate bias b in the state.
pub const BIAS: usize = 5;

type Vn = SVector<f64, N>;
type Mn = SMatrix<f64, N, N>;

/// `[odometry.kalman]`: every field optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KalmanConfig {
    /// Standard deviation of the white acceleration noise, m/s² (per √s). Default 0.5: a
    /// vacuum changes speed by about 0.3 m/s within a second when it stops or turns.
    pub accel_sigma_mps2: f64,
    /// Initial velocity standard deviation, m/s. Default 0.5 (the robot leaves the dock at
    /// an unknown speed below about 0.5 m/s).
    pub initial_velocity_sigma_mps: f64,
    /// Initial position standard deviation, m. Default 0.01 (the run's origin is its start).
    pub initial_position_sigma_m: f64,
    /// Random walk of the heading correction δψ, deg/√s. Default 0.1 (the orientation filter's
    /// heading noise in motion, vibration and scale errors included).
    pub yaw_walk_deg_per_sqrt_s: f64,
    /// Random walk of the residual yaw-rate bias b, °/s per √s. Default 0.0005 (phone gyros:
    /// 1e-4–1e-3).
    pub yaw_bias_walk_deg_s_per_sqrt_s: f64,
    /// Initial standard deviation of b, °/s. Default 0.02 (after the orientation filter's
    /// estimate on the dock).
    pub initial_yaw_bias_sigma_deg_s: f64,
    /// Correlation time of b, s: with it, b is a first-order Gauss–Markov process that returns
    /// toward 0 while nothing observes it (its steady-state standard deviation is
    /// `yaw_bias_walk_deg_s_per_sqrt_s`·√(τ/2)), so that a bias learned wrong cannot turn the
    /// heading on for ever. Default 0: a random walk.
    pub yaw_bias_tau_s: f64,
    /// Carry the heading block (δψ, b). Set by the core when a measurement observes it; off, the
    /// filter is the four-state one. Not a config key.
    #[serde(skip)]
    pub heading_state: bool,
    /// Let b move (within the heading block). Set by the core only with the zero-yaw-rate
    /// measurement, the one that observes b: the heading prior's corrections alone would be
    /// read as a bias and integrated (on the held-out runs that doubled the prior's heading
    /// error). Off, b stays 0. Not a config key.
    #[serde(skip)]
    pub yaw_bias_state: bool,
    /// Keep every step for [`Kalman::smooth`]. Default false (the stage turns it on in replay).
    pub keep_history: bool,
}

impl Default for KalmanConfig {
    fn default() -> Self {
        Self {
            accel_sigma_mps2: 0.5,
            initial_velocity_sigma_mps: 0.5,
            initial_position_sigma_m: 0.01,
            yaw_walk_deg_per_sqrt_s: 0.1,
            yaw_bias_walk_deg_s_per_sqrt_s: 0.0005,
            initial_yaw_bias_sigma_deg_s: 0.02,
            yaw_bias_tau_s: 0.0,
            heading_state: false,
            yaw_bias_state: false,
            keep_history: false,
        }
    }
}

/// An unusable filter setting or measurement.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum KalmanError {
    /// A setting that is not a finite positive number.
    #[error("kalman.{field} = {value}: expected a finite number > 0")]
    Config {
        /// Field name.
        field: &'static str,
        /// Rejected value.
        value: f64,
    },
    /// A setting that is not a finite number ≥ 0.
    #[error("kalman.{field} = {value}: expected a finite number ≥ 0")]
    ConfigNonNegative {
        /// Field name.
        field: &'static str,
        /// Rejected value.
        value: f64,
    },
    /// Time went backwards.
    #[error("kalman: time t_ns {t_ns} is before the filter's time {filter_t_ns}")]
    Backwards {
        /// Requested time.
        t_ns: u64,
        /// The filter's time.
        filter_t_ns: u64,
    },
    /// A non-finite measurement or a covariance that is not symmetric positive definite.
    #[error(
        "kalman: measurement at t_ns {t_ns} is not finite or its covariance is not positive definite"
    )]
    BadMeasurement {
        /// Measurement time.
        t_ns: u64,
    },
}

impl KalmanConfig {
    /// Checks every field.
    pub fn validate(&self) -> Result<(), KalmanError> {
        for (field, value) in [
            ("accel_sigma_mps2", self.accel_sigma_mps2),
            ("initial_velocity_sigma_mps", self.initial_velocity_sigma_mps),
            ("initial_position_sigma_m", self.initial_position_sigma_m),
            ("yaw_walk_deg_per_sqrt_s", self.yaw_walk_deg_per_sqrt_s),
            ("yaw_bias_walk_deg_s_per_sqrt_s", self.yaw_bias_walk_deg_s_per_sqrt_s),
            ("initial_yaw_bias_sigma_deg_s", self.initial_yaw_bias_sigma_deg_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(KalmanError::Config { field, value });
            }
        }
        if !(self.yaw_bias_tau_s.is_finite() && self.yaw_bias_tau_s >= 0.0) {
            return Err(KalmanError::ConfigNonNegative {
                field: "yaw_bias_tau_s",
                value: self.yaw_bias_tau_s,
            });
        }
        Ok(())
    }
}

/// The filter's estimate at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanState {
    /// Time, ns.
    pub t_ns: u64,
    /// `(x, y, vx, vy, δψ, b)`.
    pub x: Vn,
    /// Its covariance.
    pub p: Mn,
}

impl KalmanState {
    /// Position, m.
    pub fn position(&self) -> Vector2<f64> {
        Vector2::new(self.x[0], self.x[1])
    }
    /// Velocity, m/s.
    pub fn velocity(&self) -> Vector2<f64> {
        Vector2::new(self.x[2], self.x[3])
    }
    /// Position covariance, m².
    pub fn position_covariance(&self) -> Matrix2<f64> {
        self.p.fixed_view::<2, 2>(0, 0).into_owned()
    }
    /// The heading correction δψ, rad.
    pub fn heading_correction(&self) -> f64 {
        self.x[YAW]
    }
    /// Its variance, rad².
    pub fn heading_variance(&self) -> f64 {
        self.p[(YAW, YAW)]
    }
    /// The residual yaw-rate bias b, rad/s.
    pub fn yaw_rate_bias(&self) -> f64 {
        self.x[BIAS]
    }
}

#[derive(Debug, Clone)]
struct Step {
    f: Mn,
    prior: KalmanState,
    post: KalmanState,
}

/// The constant-velocity filter with its heading block.
#[derive(Debug, Clone)]
pub struct Kalman {
    config: KalmanConfig,
    state: KalmanState,
    started: bool,
    history: Vec<Step>,
}

impl Kalman {
    /// A filter at the origin, at rest-ish (velocity 0 with the configured uncertainty); its
    /// clock starts at the first [`predict_to`](Self::predict_to).
    pub fn new(config: KalmanConfig) -> Result<Self, KalmanError> {
        config.validate()?;
        let mut p = Mn::zeros();
        let (sp, sv) = (config.initial_position_sigma_m, config.initial_velocity_sigma_mps);
        p[(0, 0)] = sp * sp;
        p[(1, 1)] = sp * sp;
        p[(2, 2)] = sv * sv;
        p[(3, 3)] = sv * sv;
        if config.heading_state && config.yaw_bias_state {
            p[(BIAS, BIAS)] = config.initial_yaw_bias_sigma_deg_s.to_radians().powi(2);
        }
        Ok(Self {
            config,
            state: KalmanState { t_ns: 0, x: Vn::zeros(), p },
            started: false,
            history: Vec::new(),
        })
    }

    /// The current estimate.
    pub fn state(&self) -> &KalmanState {
        &self.state
    }

    /// The configuration.
    pub fn config(&self) -> &KalmanConfig {
        &self.config
    }

    /// Steps kept for the smoother.
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// Predicts forward to `t_ns` (the first call only sets the clock).
    pub fn predict_to(&mut self, t_ns: u64) -> Result<(), KalmanError> {
        if !self.started {
            self.started = true;
            self.state.t_ns = t_ns;
            return Ok(());
        }
        if t_ns < self.state.t_ns {
            return Err(KalmanError::Backwards { t_ns, filter_t_ns: self.state.t_ns });
        }
        let dt = (t_ns - self.state.t_ns) as f64 * 1e-9;
        let mut f = Mn::identity();
        f[(0, 2)] = dt;
        f[(1, 3)] = dt;
        let q = self.config.accel_sigma_mps2.powi(2);
        let (a, b, c) = (q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt);
        let mut qm = Mn::zeros();
        for i in 0..2 {
            qm[(i, i)] = a;
            qm[(i, i + 2)] = b;
            qm[(i + 2, i)] = b;
            qm[(i + 2, i + 2)] = c;
        }
        if self.config.heading_state {
            f[(YAW, BIAS)] = -dt;
            let tau = self.config.yaw_bias_tau_s;
            if tau > 0.0 && self.config.yaw_bias_state {
                let phi = (-dt / tau).exp();
                f[(BIAS, BIAS)] = phi;
                f[(YAW, BIAS)] = -tau * (1.0 - phi);
            }
            let qy = self.config.yaw_walk_deg_per_sqrt_s.to_radians().powi(2);
            let qb = if self.config.yaw_bias_state {
                self.config.yaw_bias_walk_deg_s_per_sqrt_s.to_radians().powi(2)
            } else {
                0.0
            };
            qm[(YAW, YAW)] = qy * dt + qb * dt.powi(3) / 3.0;
            qm[(YAW, BIAS)] = -qb * dt * dt / 2.0;
            qm[(BIAS, YAW)] = qm[(YAW, BIAS)];
            qm[(BIAS, BIAS)] = qb * dt;
        }
        self.state.x = f * self.state.x;
        self.state.p = f * self.state.p * f.transpose() + qm;
        self.state.t_ns = t_ns;
        if self.config.keep_history {
            self.history.push(Step { f, prior: self.state, post: self.state });
        }
        Ok(())
    }

    /// One extended-Kalman update: `innovation` = z − h(x̂), `h` its Jacobian, `r` the
    /// measurement covariance.
    fn update<const M: usize>(
        &mut self,
        innovation: SVector<f64, M>,
        h: SMatrix<f64, M, N>,
        r: SMatrix<f64, M, M>,
    ) -> Result<(), KalmanError> {
        let t_ns = self.state.t_ns;
        if !(innovation.iter().chain(r.iter()).chain(h.iter()).all(|v| v.is_finite())) {
            return Err(KalmanError::BadMeasurement { t_ns });
        }
        let before = self.state;
        let p = self.state.p;
        let pht = p * h.transpose();
        let s = h * pht + r;
        let Some(s_inv) = s.cholesky().map(|c| c.inverse()) else {
            return Err(KalmanError::BadMeasurement { t_ns });
        };
        let k = pht * s_inv;
        self.state.x += k * innovation;
        // Joseph form for symmetry: (I - KH) P (I - KH)ᵀ + K R Kᵀ
        let i_kh = Mn::identity() - k * h;
        self.state.p = i_kh * p * i_kh.transpose() + k * r * k.transpose();
        if self.config.keep_history {
            match self.history.last_mut() {
                Some(last) if last.post.t_ns == t_ns => last.post = self.state,
                _ => self.history.push(Step { f: Mn::identity(), prior: before, post: self.state }),
            }
        }
        Ok(())
    }

    /// Fuses a velocity measurement `z` (m/s, `odom` frame, already turned by the current
    /// heading correction: see the module docs) with covariance `r` at the filter's current time
    /// (call [`predict_to`](Self::predict_to) first).
    pub fn update_velocity(&mut self, z: Vector2<f64>, r: Matrix2<f64>) -> Result<(), KalmanError> {
        let mut h = SMatrix::<f64, 2, N>::zeros();
        h[(0, 2)] = 1.0;
        h[(1, 3)] = 1.0;
        self.update(z - self.state.velocity(), h, r)
    }

    /// Zero velocity (the robot at rest), with standard deviation `sigma_mps` per axis.
    pub fn update_zero_velocity(&mut self, sigma_mps: f64) -> Result<(), KalmanError> {
        let mut h = SMatrix::<f64, 2, N>::zeros();
        h[(0, 2)] = 1.0;
        h[(1, 3)] = 1.0;
        self.update(-self.state.velocity(), h, Matrix2::identity() * sigma_mps * sigma_mps)
    }

    /// Zero yaw rate (the robot at rest): the orientation filter's heading changes at
    /// `heading_rate` rad/s, which is then its residual bias b; `sigma` rad/s. Needs the heading
    /// block (ignored without it).
    pub fn update_yaw_rate_bias(
        &mut self,
        heading_rate: f64,
        sigma: f64,
    ) -> Result<(), KalmanError> {
        if !self.config.heading_state {
            return Ok(());
        }
        let mut h = SMatrix::<f64, 1, N>::zeros();
        h[(0, BIAS)] = 1.0;
        let innovation = SVector::<f64, 1>::new(heading_rate - self.state.x[BIAS]);
        self.update(innovation, h, SMatrix::<f64, 1, 1>::new(sigma * sigma))
    }

    /// No side slip: the velocity across the robot's forward axis is 0 (standard deviation
    /// `sigma_mps`); `robot_yaw` is the robot's heading in `odom`, corrected like the velocity.
    pub fn update_no_side_slip(
        &mut self,
        robot_yaw: f64,
        sigma_mps: f64,
    ) -> Result<(), KalmanError> {
        let (s, c) = robot_yaw.sin_cos();
        let v = self.state.velocity();
        let mut h = SMatrix::<f64, 1, N>::zeros();
        h[(0, 2)] = -s;
        h[(0, 3)] = c;
        let innovation = SVector::<f64, 1>::new(s * v.x - c * v.y);
        self.update(innovation, h, SMatrix::<f64, 1, 1>::new(sigma_mps * sigma_mps))
    }

    /// A measurement of the heading correction: `δψ = z` with standard deviation `sigma` rad.
    /// Needs the heading block (ignored without it).
    pub fn update_heading_correction(&mut self, z: f64, sigma: f64) -> Result<(), KalmanError> {
        if !self.config.heading_state {
            return Ok(());
        }
        let mut h = SMatrix::<f64, 1, N>::zeros();
        h[(0, YAW)] = 1.0;
        let innovation =
            SVector::<f64, 1>::new(piggyback_proto::geometry::wrap_angle(z - self.state.x[YAW]));
        self.update(innovation, h, SMatrix::<f64, 1, 1>::new(sigma * sigma))
    }

    /// Rauch–Tung–Striebel smoothing of the kept history: one state per step, in time order.
    /// Empty when `keep_history` was off.
    pub fn smooth(&self) -> Vec<KalmanState> {
        let n = self.history.len();
        let mut out: Vec<KalmanState> = self.history.iter().map(|s| s.post).collect();
        for i in (0..n.saturating_sub(1)).rev() {
            let next = &self.history[i + 1];
            let cur = &self.history[i];
            let Some(prior_inv) = invert(&next.prior.p, &self.config) else {
                continue;
            };
            let c = cur.post.p * next.f.transpose() * prior_inv;
            let (xs, ps) = (out[i + 1].x, out[i + 1].p);
            out[i].x = cur.post.x + c * (xs - next.prior.x);
            out[i].p = cur.post.p + c * (ps - next.prior.p) * c.transpose();
        }
        out
    }
}

/// The inverse of a prior covariance over the states that move (a prefix of the state: the
/// position-velocity block, then δψ, then b); the rest is zero and stays zero.
fn invert(p: &Mn, config: &KalmanConfig) -> Option<Mn> {
    let n = match (config.heading_state, config.yaw_bias_state) {
        (false, _) => 4,
        (true, false) => 5,
        (true, true) => N,
    };
    let mut out = Mn::zeros();
    if n == 4 {
        // (the fixed-size inverse: what the four-state filter's smoother computed)
        let inv = p.fixed_view::<4, 4>(0, 0).into_owned().try_inverse()?;
        out.fixed_view_mut::<4, 4>(0, 0).copy_from(&inv);
    } else {
        let inv = p.view((0, 0), (n, n)).into_owned().try_inverse()?;
        out.view_mut((0, 0), (n, n)).copy_from(&inv);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: u64 = 100_000_000; // 10 Hz

    #[test]
    fn exact_constant_velocity_integrates_exactly() {
        let mut k = Kalman::new(KalmanConfig::default()).unwrap();
        let v = Vector2::new(0.3, -0.2);
        let r = Matrix2::identity() * 1e-14;
        let t0 = 1_000_000_000;
        for i in 0..200u64 {
            k.predict_to(t0 + i * DT).unwrap();
            k.update_velocity(v, r).unwrap();
        }
        // the first update sets v (its prior was 0 ± 0.5 m/s); 199 steps of 0.1 s follow
        let expect = v * 199.0 * 0.1;
        assert!((k.state().position() - expect).norm() < 1e-6, "{:?}", k.state().position());
        assert!((k.state().velocity() - v).norm() < 1e-9);
    }

    #[test]
    fn covariance_grows_without_measurements_and_shrinks_with_them() {
        let mut k = Kalman::new(KalmanConfig::default()).unwrap();
        k.predict_to(0).unwrap();
        let mut last = k.state().position_covariance()[(0, 0)];
        for i in 1..20 {
            k.predict_to(i * DT).unwrap();
            let p = k.state().position_covariance()[(0, 0)];
            assert!(p > last);
            last = p;
        }
        let pv = k.state().p[(2, 2)];
        k.update_velocity(Vector2::zeros(), Matrix2::identity() * 0.01).unwrap();
        assert!(k.state().p[(2, 2)] < pv.min(0.01) + 1e-12);
        // symmetric, positive definite (the heading block is off: zero)
        let p = k.state().p;
        assert!((p - p.transpose()).norm() < 1e-12);
        assert!(p.fixed_view::<4, 4>(0, 0).into_owned().cholesky().is_some());
        assert_eq!(p.fixed_view::<2, 6>(4, 0).norm(), 0.0);
        // a very uncertain measurement barely moves the estimate
        let before = k.state().velocity();
        k.update_velocity(Vector2::new(5.0, 5.0), Matrix2::identity() * 1e6).unwrap();
        assert!((k.state().velocity() - before).norm() < 1e-3);
        assert!(matches!(k.predict_to(0), Err(KalmanError::Backwards { .. })));
        assert!(k.update_velocity(Vector2::new(f64::NAN, 0.0), Matrix2::identity()).is_err());
        assert!(k.update_velocity(Vector2::zeros(), -Matrix2::identity() * 10.0).is_err());
        assert!(Kalman::new(KalmanConfig { accel_sigma_mps2: 0.0, ..Default::default() }).is_err());
    }

    #[test]
    fn the_rest_bias_integrates_into_the_heading_correction_and_a_heading_measurement_pulls_it() {
        let cfg = KalmanConfig { heading_state: true, yaw_bias_state: true, ..Default::default() };
        let mut k = Kalman::new(cfg).unwrap();
        // 60 s at rest, the orientation filter's heading drifting at 0.05 °/s
        let b0 = 0.05f64.to_radians();
        for i in 0..600u64 {
            k.predict_to(i * DT).unwrap();
            k.update_zero_velocity(0.01).unwrap();
            k.update_yaw_rate_bias(b0, 0.05f64.to_radians()).unwrap();
        }
        let st = *k.state();
        assert!((st.yaw_rate_bias() - b0).abs() < 0.1 * b0, "{}", st.yaw_rate_bias().to_degrees());
        // then 100 s without a heading measurement: δψ' = −b (closed form, b constant)
        let (d0, bias) = (st.heading_correction(), st.yaw_rate_bias());
        for i in 1..=1000u64 {
            k.predict_to(599 * DT + i * DT).unwrap();
        }
        let want = d0 - bias * 100.0;
        assert!((k.state().heading_correction() - want).abs() < 1e-9);
        // its variance grew; a heading measurement pulls δψ toward it by the gain
        let var = k.state().heading_variance();
        assert!(var > st.heading_variance());
        let before = k.state().heading_correction();
        let sigma = var.sqrt(); // equal weights: half way
        k.update_heading_correction(0.0, sigma).unwrap();
        let after = k.state().heading_correction();
        assert!((after - before / 2.0).abs() < 0.02 * before.abs(), "{before} → {after}");
        // without the heading block the heading measurements are ignored
        let mut off = Kalman::new(KalmanConfig::default()).unwrap();
        off.predict_to(0).unwrap();
        off.update_heading_correction(0.3, 0.01).unwrap();
        off.update_yaw_rate_bias(0.3, 0.01).unwrap();
        assert_eq!(off.state().heading_correction(), 0.0);
        assert_eq!(off.state().yaw_rate_bias(), 0.0);
    }

    #[test]
    fn a_gauss_markov_bias_returns_toward_zero_and_turns_the_heading_by_its_integral() {
        let tau = 120.0;
        let cfg = KalmanConfig {
            heading_state: true,
            yaw_bias_state: true,
            yaw_bias_tau_s: tau,
            ..Default::default()
        };
        let mut k = Kalman::new(cfg).unwrap();
        k.predict_to(0).unwrap();
        let b0 = 0.03f64.to_radians();
        // learn a bias at rest, then predict τ seconds with nothing observing it
        for i in 1..=100u64 {
            k.predict_to(i * DT).unwrap();
            k.update_yaw_rate_bias(b0, 1e-4f64.to_radians()).unwrap();
        }
        let st = *k.state();
        let t0 = 100 * DT;
        for i in 1..=1200u64 {
            k.predict_to(t0 + i * DT).unwrap();
        }
        // b(t) = b·e^(−t/τ), δψ(t) = δψ − b·τ·(1 − e^(−t/τ)) (closed form)
        let (b, d) = (st.yaw_rate_bias(), st.heading_correction());
        let e = (-1.0f64).exp();
        assert!((k.state().yaw_rate_bias() - b * e).abs() < 1e-12 * b.abs().max(1.0));
        assert!((k.state().heading_correction() - (d - b * tau * (1.0 - e))).abs() < 1e-9);
        // a random walk (τ = 0, the default) keeps it
        assert_eq!(KalmanConfig::default().yaw_bias_tau_s, 0.0);
        let bad = KalmanConfig { yaw_bias_tau_s: -1.0, ..Default::default() };
        assert!(matches!(
            Kalman::new(bad),
            Err(KalmanError::ConfigNonNegative { field: "yaw_bias_tau_s", .. })
        ));
    }

    #[test]
    fn no_side_slip_removes_the_velocity_across_the_robot() {
        let mut k = Kalman::new(KalmanConfig::default()).unwrap();
        let yaw = 30f64.to_radians();
        let (fwd, left) = (Vector2::new(yaw.cos(), yaw.sin()), Vector2::new(-yaw.sin(), yaw.cos()));
        for i in 0..50u64 {
            k.predict_to(i * DT).unwrap();
            // the network says 0.3 m/s forward and 0.05 m/s to the left
            k.update_velocity(fwd * 0.3 + left * 0.05, Matrix2::identity() * 0.01).unwrap();
            k.update_no_side_slip(yaw, 0.01).unwrap();
        }
        let v = k.state().velocity();
        assert!(v.dot(&left).abs() < 0.003, "{v:?}");
        assert!((v.dot(&fwd) - 0.3).abs() < 0.003, "{v:?}");
    }

    /// Deterministic standard normal samples (Box–Muller over splitmix64).
    fn normals(seed: u64, n: usize) -> Vec<f64> {
        let mut s = seed;
        let mut u = || {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n)
            .map(|_| {
                let (a, b) = (u().max(1e-300), u());
                (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
            })
            .collect()
    }

    #[test]
    fn smoother_reduces_error_on_a_noisy_track() {
        // a robot doing lanes: 0.3 m/s, turning smoothly; measurements with 0.1 m/s noise
        let n = 600;
        let truth_v = |i: usize| {
            let a = i as f64 * 0.01;
            Vector2::new(0.3 * a.cos(), 0.3 * a.sin())
        };
        let noise = normals(7, 2 * n);
        let cfg = KalmanConfig { keep_history: true, accel_sigma_mps2: 0.05, ..Default::default() };
        let mut k = Kalman::new(cfg).unwrap();
        let r = Matrix2::identity() * 0.01;
        let mut truth_p = Vector2::zeros();
        let mut truth = Vec::new();
        let mut filtered = Vec::new();
        for i in 0..n {
            if i > 0 {
                truth_p += truth_v(i - 1) * 0.1;
            }
            truth.push((truth_p, truth_v(i)));
            k.predict_to(i as u64 * DT).unwrap();
            let z = truth_v(i) + Vector2::new(noise[2 * i], noise[2 * i + 1]) * 0.1;
            k.update_velocity(z, r).unwrap();
            filtered.push(*k.state());
        }
        let smoothed = k.smooth();
        assert_eq!(smoothed.len(), n);
        let rms = |s: &[KalmanState], vel: bool| {
            (s.iter()
                .zip(&truth)
                .map(|(e, (p, v))| {
                    if vel {
                        (e.velocity() - v).norm_squared()
                    } else {
                        (e.position() - p).norm_squared()
                    }
                })
                .sum::<f64>()
                / n as f64)
                .sqrt()
        };
        let (fv, sv) = (rms(&filtered, true), rms(&smoothed, true));
        let (fp, sp) = (rms(&filtered, false), rms(&smoothed, false));
        assert!(sv < 0.7 * fv, "velocity: filtered {fv}, smoothed {sv}");
        assert!(sp < fp, "position: filtered {fp}, smoothed {sp}");
        // the last smoothed state is the last filtered one
        assert_eq!(smoothed[n - 1].x, filtered[n - 1].x);
        assert!(Kalman::new(KalmanConfig::default()).unwrap().smooth().is_empty());
    }
}
