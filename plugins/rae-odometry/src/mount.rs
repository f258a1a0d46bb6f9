//! The mount yaw (`[mount]`): the angle from the robot's forward axis (`base_link` x, REP-103)
//! to the phone's heading reference axis (the HACF's x), positive counter-clockwise. A
//! differential-drive robot moves along its forward axis, so while it drives straight the
//! velocity network's direction in the phone's heading frame is −(mount yaw), or π − (mount
//! yaw) when it reverses.
//!
//! Estimated online over every run since the stage started (the phone stays on its mount):
//!
//! * a step counts while the robot drives straight: speed at least `min_speed_mps` and the
//!   heading turning slower than `max_turn_deg_s` (turning in place has no speed; a curve turns);
//! * each such step adds `dt · e^{−2iθ}` (θ the direction of the velocity in the phone's heading
//!   frame): the doubled angle makes reversing count the same as driving forward;
//! * the estimate is arg(Σ)/2, turned by π when the robot mostly drove along its reverse
//!   (`Σ dt·e^{iθ}` points backward: the phone's reference axis faces the robot's rear);
//! * its standard deviation is the doubled angle's circular spread √(−2 ln R)/2 over √(seconds
//!   counted) (R = |Σ|/Σ dt; the network's errors are correlated over about a second).
//!
//! Until `min_s` seconds of straight driving are in, the configured `yaw_deg` is used (0 unless
//! the mount is known); with `estimate = false` always.

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

/// `[mount]` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MountConfig {
    /// The mount yaw when it is known (or until it is estimated), deg. Default 0.
    pub yaw_deg: f64,
    /// Estimate it online. Default true.
    pub estimate: bool,
    /// Slowest speed that counts as driving, m/s. Default 0.15.
    pub min_speed_mps: f64,
    /// Fastest heading change that counts as straight, °/s. Default 3.
    pub max_turn_deg_s: f64,
    /// Straight driving before the estimate replaces `yaw_deg`, s. Default 20.
    pub min_s: f64,
}

impl Default for MountConfig {
    fn default() -> Self {
        Self { yaw_deg: 0.0, estimate: true, min_speed_mps: 0.15, max_turn_deg_s: 3.0, min_s: 20.0 }
    }
}

impl MountConfig {
    /// The first invalid value: (key, value).
    pub fn invalid(&self) -> Option<(&'static str, f64)> {
        if !(self.yaw_deg.is_finite() && self.yaw_deg.abs() <= 180.0) {
            return Some(("mount.yaw_deg", self.yaw_deg));
        }
        [
            ("mount.min_speed_mps", self.min_speed_mps),
            ("mount.max_turn_deg_s", self.max_turn_deg_s),
            ("mount.min_s", self.min_s),
        ]
        .into_iter()
        .find(|(_, v)| !(v.is_finite() && *v > 0.0))
    }
}

/// The mount yaw in use.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MountEstimate {
    /// rad.
    pub yaw_rad: f64,
    /// Standard deviation, rad (`None` while the configured value is used).
    pub sigma_rad: Option<f64>,
    /// Straight driving counted, s.
    pub straight_s: f64,
}

/// The online estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct MountEstimator {
    cfg: MountConfig,
    doubled: Vector2<f64>,
    direction: Vector2<f64>,
    seconds: f64,
}

impl MountEstimator {
    pub fn new(cfg: MountConfig) -> Self {
        Self { cfg, doubled: Vector2::zeros(), direction: Vector2::zeros(), seconds: 0.0 }
    }

    /// Forgets what was counted (a new mount).
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg.clone());
    }

    /// One odometry step of `dt` s: the velocity in the phone's heading frame and the heading's
    /// rate, rad/s.
    pub fn step(&mut self, velocity: Vector2<f64>, heading_rate: f64, dt: f64) {
        if !self.cfg.estimate
            || !(dt > 0.0 && dt < 1.0)
            || velocity.norm() < self.cfg.min_speed_mps
            || !(heading_rate.abs() < self.cfg.max_turn_deg_s.to_radians())
        {
            return;
        }
        let theta = velocity.y.atan2(velocity.x);
        self.doubled += Vector2::new((2.0 * theta).cos(), -(2.0 * theta).sin()) * dt;
        self.direction += Vector2::new(theta.cos(), theta.sin()) * dt;
        self.seconds += dt;
    }

    /// The mount yaw in use now.
    pub fn estimate(&self) -> MountEstimate {
        let configured = MountEstimate {
            yaw_rad: self.cfg.yaw_deg.to_radians(),
            sigma_rad: None,
            straight_s: self.seconds,
        };
        if !self.cfg.estimate || self.seconds < self.cfg.min_s {
            return configured;
        }
        let mut yaw = self.doubled.y.atan2(self.doubled.x) / 2.0;
        // forward is θ = −yaw: if the robot mostly moved the other way, the axis faces back
        if self.direction.dot(&Vector2::new((-yaw).cos(), (-yaw).sin())) < 0.0 {
            yaw = piggyback_proto::geometry::wrap_angle(yaw + std::f64::consts::PI);
        }
        let r = (self.doubled.norm() / self.seconds).clamp(1e-12, 1.0);
        let sigma = (-2.0 * r.ln()).sqrt() / 2.0 / self.seconds.sqrt();
        MountEstimate { yaw_rad: yaw, sigma_rad: Some(sigma), straight_s: self.seconds }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn dir(deg: f64, speed: f64) -> Vector2<f64> {
        Vector2::new(deg.to_radians().cos(), deg.to_radians().sin()) * speed
    }

    #[test]
    fn straight_driving_forward_and_back_gives_the_mount_and_turns_do_not_bias_it() {
        for mount in [-20.0, -7.5, 0.0, 12.0, 20.0, 170.0] {
            let mut m = MountEstimator::new(MountConfig::default());
            assert_eq!(m.estimate().yaw_rad, 0.0);
            for i in 0..3000 {
                let wobble = ((i as f64) * 0.37).sin() * 3.0;
                // forward 70 %, reversing 30 %
                let d = if i % 10 < 7 { -mount + wobble } else { 180.0 - mount + wobble };
                m.step(dir(d, 0.3), 0.0, 0.1);
                // turning in place: a small velocity in any direction, a high rate
                m.step(dir(i as f64 * 13.0, 0.05), 0.5, 0.1);
                // a curve: fast enough, but turning
                m.step(dir(i as f64 * 7.0, 0.3), 0.2, 0.1);
            }
            let e = m.estimate();
            let err = piggyback_proto::geometry::wrap_angle(e.yaw_rad - f64::to_radians(mount));
            assert!(err.abs() < 0.2f64.to_radians(), "mount {mount}: {:?}", e);
            assert!((e.straight_s - 300.0).abs() < 1e-6, "{e:?}");
            let s = e.sigma_rad.unwrap();
            assert!(s > 0.0 && s < 0.5f64.to_radians(), "{s}");
        }
    }

    #[test]
    fn the_configured_yaw_until_enough_straight_driving_and_when_not_estimating() {
        let cfg = MountConfig { yaw_deg: 5.0, ..Default::default() };
        let mut m = MountEstimator::new(cfg.clone());
        for _ in 0..100 {
            m.step(dir(10.0, 0.3), 0.0, 0.1);
        }
        assert_eq!(m.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(m.estimate().sigma_rad, None);
        let mut off = MountEstimator::new(MountConfig { estimate: false, ..cfg });
        for _ in 0..1000 {
            off.step(dir(10.0, 0.3), 0.0, 0.1);
        }
        assert_eq!(off.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(
            MountConfig { min_s: 0.0, ..Default::default() }.invalid().unwrap().0,
            "mount.min_s"
        );
    }
}
