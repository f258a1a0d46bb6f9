//! A planar constant-velocity Kalman filter that integrates velocity measurements into
//! positions (paper, section III-B, last step), and its offline Rauch–Tung–Striebel smoother.
//!
//! Why a filter and not a plain sum: the ensemble hands over a velocity *and* its covariance
//! (the spread of the K answers). The filter weighs each measurement by it, carries a position
//! covariance for the `Pose2D` it publishes, and bridges missing windows (a rejected sample, a
//! gap) by predicting with the last velocity while its uncertainty grows.
//!
//! State `(x, y, vx, vy)` in the world frame of the run (the HACF's horizontal axes: x is the
//! phone's heading at the start), m and m/s. Process model: constant velocity driven by white
//! acceleration noise of spectral density `accel_sigma_mps2²`, i.e. for a step of `dt` s
//!
//! ```text
//! F = [I  dt·I; 0  I]      Q = q·[dt³/3·I  dt²/2·I; dt²/2·I  dt·I],  q = accel_sigma_mps2²
//! ```
//!
//! Measurement: the velocity, `H = [0 I]`, covariance as given. Yaw is not part of the state:
//! it comes from the orientation filter (see [`crate::stage`]).
//!
//! The smoother ([`Kalman::smooth`]) needs the filter's history, kept when
//! [`KalmanConfig::keep_history`] is on (replay does; about 400 bytes per step, 14 MB per hour
//! at 10 Hz).

use nalgebra::{Matrix2, Matrix4, Vector2, Vector4};
use serde::{Deserialize, Serialize};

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
    /// Keep every step for [`Kalman::smooth`]. Default false (the stage turns it on in replay).
    pub keep_history: bool,
}

impl Default for KalmanConfig {
    fn default() -> Self {
        Self {
            accel_sigma_mps2: 0.5,
            initial_velocity_sigma_mps: 0.5,
            initial_position_sigma_m: 0.01,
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
        "kalman: velocity measurement at t_ns {t_ns} is not finite or its covariance is not positive definite"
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
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(KalmanError::Config { field, value });
            }
        }
        Ok(())
    }
}

/// The filter's estimate at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KalmanState {
    /// Time, ns.
    pub t_ns: u64,
    /// `(x, y, vx, vy)`.
    pub x: Vector4<f64>,
    /// Its covariance.
    pub p: Matrix4<f64>,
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
}

#[derive(Debug, Clone)]
struct Step {
    f: Matrix4<f64>,
    prior: KalmanState,
    post: KalmanState,
}

/// The constant-velocity filter.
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
        let mut p = Matrix4::zeros();
        let (sp, sv) = (config.initial_position_sigma_m, config.initial_velocity_sigma_mps);
        p[(0, 0)] = sp * sp;
        p[(1, 1)] = sp * sp;
        p[(2, 2)] = sv * sv;
        p[(3, 3)] = sv * sv;
        Ok(Self {
            config,
            state: KalmanState { t_ns: 0, x: Vector4::zeros(), p },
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
        let mut f = Matrix4::identity();
        f[(0, 2)] = dt;
        f[(1, 3)] = dt;
        let q = self.config.accel_sigma_mps2.powi(2);
        let (a, b, c) = (q * dt.powi(3) / 3.0, q * dt * dt / 2.0, q * dt);
        let qm = Matrix4::new(a, 0.0, b, 0.0, 0.0, a, 0.0, b, b, 0.0, c, 0.0, 0.0, b, 0.0, c);
        self.state.x = f * self.state.x;
        self.state.p = f * self.state.p * f.transpose() + qm;
        self.state.t_ns = t_ns;
        if self.config.keep_history {
            self.history.push(Step { f, prior: self.state, post: self.state });
        }
        Ok(())
    }

    /// Fuses a velocity measurement `z` (m/s, world frame) with covariance `r` at the filter's
    /// current time (call [`predict_to`](Self::predict_to) first).
    pub fn update_velocity(&mut self, z: Vector2<f64>, r: Matrix2<f64>) -> Result<(), KalmanError> {
        let t_ns = self.state.t_ns;
        let before = self.state;
        if !(z.iter().chain(r.iter()).all(|v| v.is_finite())) {
            return Err(KalmanError::BadMeasurement { t_ns });
        }
        let p = self.state.p;
        let s = p.fixed_view::<2, 2>(2, 2) + r;
        let Some(s_inv) = s.cholesky().map(|c| c.inverse()) else {
            return Err(KalmanError::BadMeasurement { t_ns });
        };
        // K = P Hᵀ S⁻¹, with H = [0 I]: P Hᵀ is P's last two columns.
        let pht = p.fixed_view::<4, 2>(0, 2).into_owned();
        let k = pht * s_inv;
        let innovation = z - Vector2::new(self.state.x[2], self.state.x[3]);
        self.state.x += k * innovation;
        // Joseph form for symmetry: (I - KH) P (I - KH)ᵀ + K R Kᵀ
        let mut kh = Matrix4::zeros();
        kh.fixed_view_mut::<4, 2>(0, 2).copy_from(&k);
        let i_kh = Matrix4::identity() - kh;
        self.state.p = i_kh * p * i_kh.transpose() + k * r * k.transpose();
        if self.config.keep_history {
            match self.history.last_mut() {
                Some(last) if last.post.t_ns == t_ns => last.post = self.state,
                _ => self.history.push(Step {
                    f: Matrix4::identity(),
                    prior: before,
                    post: self.state,
                }),
            }
        }
        Ok(())
    }

    /// Rauch–Tung–Striebel smoothing of the kept history: one state per step, in time order.
    /// Empty when `keep_history` was off.
    pub fn smooth(&self) -> Vec<KalmanState> {
        let n = self.history.len();
        let mut out: Vec<KalmanState> = self.history.iter().map(|s| s.post).collect();
        for i in (0..n.saturating_sub(1)).rev() {
            let next = &self.history[i + 1];
            let cur = &self.history[i];
            let Some(prior_inv) = next.prior.p.try_inverse() else {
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
        // symmetric, positive definite
        let p = k.state().p;
        assert!((p - p.transpose()).norm() < 1e-12);
        assert!(p.cholesky().is_some());
        // a very uncertain measurement barely moves the estimate
        let before = k.state().velocity();
        k.update_velocity(Vector2::new(5.0, 5.0), Matrix2::identity() * 1e6).unwrap();
        assert!((k.state().velocity() - before).norm() < 1e-3);
        assert!(matches!(k.predict_to(0), Err(KalmanError::Backwards { .. })));
        assert!(k.update_velocity(Vector2::new(f64::NAN, 0.0), Matrix2::identity()).is_err());
        assert!(k.update_velocity(Vector2::zeros(), -Matrix2::identity() * 10.0).is_err());
        assert!(Kalman::new(KalmanConfig { accel_sigma_mps2: 0.0, ..Default::default() }).is_err());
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
