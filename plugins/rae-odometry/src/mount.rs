//! The mount yaw (`[mount]`): the angle from the robot's forward axis (`base_link` x, REP-103)
//! to the phone's heading reference axis (the HACF's x), positive counter-clockwise.
//!
//! A differential-drive robot cannot move sideways: while it does not turn, its horizontal
//! acceleration lies along its forward axis (speeding up, braking, bumps; the cleaning motors'
//! vibration is strongest along it too). So the principal axis of the horizontal specific force,
//! in the phone's heading frame, is the robot's forward axis, at −(mount yaw). The velocity
//! network's direction only decides which end of that axis is forward.
//!
//! Why not the network's direction alone (the first design): on the held-out simulated runs it
//! is shrunk toward 0 — mounts of ±16° came out as about ±8° — because the network learned to
//! hedge toward the mount it saw most. The acceleration's axis needs no learning.
//!
//! Estimated online over every run since the stage started (the phone stays on its mount):
//!
//! * a step counts while the robot moves and does not turn: not at rest and the heading turning
//!   slower than `max_turn_deg_s` (turning in place and curves add centripetal and lever-arm
//!   accelerations across the axis);
//! * each such step adds the step's mean horizontal specific force `a` (phone heading frame, a
//!   tenth of a second: averaging over a second blurred the braking away and doubled the error)
//!   to the second moments; the axis is the major eigenvector of their covariance (a constant
//!   offset, such as a small tilt error's gravity leak, drops out), at angle φ: the mount yaw is
//!   −φ or π − φ, whichever puts forward where the network's velocity mostly pointed (while
//!   faster than `min_speed_mps`);
//! * its standard deviation is √(λ₁λ₂)/(λ₁ − λ₂)/√(seconds counted) (the principal axis of a
//!   2-D spread, with the samples correlated over about a second).
//!
//! Until `min_s` seconds are counted, the configured `yaw_deg` is used (0 unless the mount is
//! known); with `estimate = false` always.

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
    /// Slowest speed at which the network's direction says which way is forward, m/s.
    /// Default 0.15.
    pub min_speed_mps: f64,
    /// Fastest heading change that counts as not turning, °/s. Default 3.
    pub max_turn_deg_s: f64,
    /// Driving counted before the estimate replaces `yaw_deg`, s. Default 20.
    pub min_s: f64,
    /// ... and the estimate's standard deviation below this, deg. Default 1.
    pub max_sigma_deg: f64,
}

impl Default for MountConfig {
    fn default() -> Self {
        Self {
            yaw_deg: 0.0,
            estimate: true,
            min_speed_mps: 0.15,
            max_turn_deg_s: 3.0,
            min_s: 20.0,
            max_sigma_deg: 1.0,
        }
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
            ("mount.max_sigma_deg", self.max_sigma_deg),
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
    /// Driving counted (not turning), s.
    pub straight_s: f64,
}

/// The online estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct MountEstimator {
    cfg: MountConfig,
    /// Σ dt·a, Σ dt·a·aᵀ (xx, xy, yy), Σ dt.
    sum: Vector2<f64>,
    moments: [f64; 3],
    seconds: f64,
    /// Σ dt·(unit direction of the velocity) while fast enough.
    direction: Vector2<f64>,
}

impl MountEstimator {
    pub fn new(cfg: MountConfig) -> Self {
        Self {
            cfg,
            sum: Vector2::zeros(),
            moments: [0.0; 3],
            seconds: 0.0,
            direction: Vector2::zeros(),
        }
    }

    /// Forgets what was counted (a new mount).
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg.clone());
    }

    /// One odometry step of `dt` s while the robot is not at rest: the step's mean horizontal
    /// specific force and the network's velocity (if any), both in the phone's heading frame,
    /// and the heading's rate, rad/s.
    pub fn step(
        &mut self,
        acceleration: Vector2<f64>,
        velocity: Option<Vector2<f64>>,
        heading_rate: f64,
        dt: f64,
    ) {
        let counts = self.cfg.estimate
            && dt > 0.0
            && dt < 1.0
            && acceleration.iter().all(|v| v.is_finite())
            && heading_rate.abs() < self.cfg.max_turn_deg_s.to_radians();
        if !counts {
            return;
        }
        let a = acceleration;
        self.sum += a * dt;
        self.moments[0] += a.x * a.x * dt;
        self.moments[1] += a.x * a.y * dt;
        self.moments[2] += a.y * a.y * dt;
        self.seconds += dt;
        if let Some(v) = velocity.filter(|v| v.norm() >= self.cfg.min_speed_mps) {
            self.direction += v.normalize() * dt;
        }
    }

    /// The mount yaw in use now: the estimate once it is good enough (`min_s`, `max_sigma_deg`),
    /// else the configured one.
    pub fn estimate(&self) -> MountEstimate {
        match self.estimated() {
            Some(e) if e.sigma_rad.is_some_and(|s| s < self.cfg.max_sigma_deg.to_radians()) => e,
            _ => MountEstimate {
                yaw_rad: self.cfg.yaw_deg.to_radians(),
                sigma_rad: None,
                straight_s: self.seconds,
            },
        }
    }

    /// The estimate so far, however uncertain (`None` before `min_s` or when not estimating).
    pub fn estimated(&self) -> Option<MountEstimate> {
        if !self.cfg.estimate || self.seconds < self.cfg.min_s {
            return None;
        }
        let w = self.seconds;
        let mean = self.sum / w;
        let (cxx, cxy, cyy) = (
            self.moments[0] / w - mean.x * mean.x,
            self.moments[1] / w - mean.x * mean.y,
            self.moments[2] / w - mean.y * mean.y,
        );
        let phi = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
        let mut yaw = -phi;
        // forward is at −yaw: if the network's velocity mostly pointed the other way, turn
        if self.direction.dot(&Vector2::new(phi.cos(), phi.sin())) < 0.0 {
            yaw += std::f64::consts::PI;
        }
        let half = ((cxx - cyy).powi(2) / 4.0 + cxy * cxy).sqrt();
        let (l1, l2) = ((cxx + cyy) / 2.0 + half, ((cxx + cyy) / 2.0 - half).max(0.0));
        let sigma = if l1 > l2 { (l1 * l2).sqrt() / (l1 - l2) / w.sqrt() } else { f64::INFINITY };
        Some(MountEstimate {
            yaw_rad: piggyback_proto::geometry::wrap_angle(yaw),
            sigma_rad: Some(sigma),
            straight_s: self.seconds,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn dir(deg: f64, speed: f64) -> Vector2<f64> {
        Vector2::new(deg.to_radians().cos(), deg.to_radians().sin()) * speed
    }

    /// Deterministic pseudo-random numbers in [−1, 1).
    fn noise(i: u64) -> f64 {
        let mut z = i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    #[test]
    fn the_acceleration_axis_gives_the_mount_forward_and_back_and_turns_do_not_bias_it() {
        for mount in [-20.0, -7.5, 0.0, 12.0, 20.0, 170.0] {
            let mut m = MountEstimator::new(MountConfig::default());
            assert_eq!(m.estimate().yaw_rad, 0.0);
            let fwd = -f64::to_radians(mount);
            let (f, l) = (dir(-mount, 1.0), dir(90.0 - mount, 1.0));
            for i in 0..3000u64 {
                // speeding up and braking along the axis, isotropic noise, a constant tilt leak
                let a = f * (0.3 * noise(3 * i))
                    + l * (0.05 * noise(3 * i + 1))
                    + Vector2::new(0.02, -0.01);
                // forward 70 %, reversing 30 %
                let v = if i % 10 < 7 { dir(-mount, 0.3) } else { dir(180.0 - mount, 0.3) };
                m.step(a, Some(v), 0.0, 0.1);
                // turning: a large lateral (centripetal) acceleration, not counted
                m.step(l * 0.5, Some(v), 0.5, 0.1);
            }
            let e = m.estimate();
            let err = piggyback_proto::geometry::wrap_angle(e.yaw_rad - f64::to_radians(mount));
            assert!(err.abs() < 1f64.to_radians(), "mount {mount}: {e:?} ({fwd})");
            assert!((e.straight_s - 300.0).abs() < 1e-6, "{e:?}");
            let s = e.sigma_rad.unwrap();
            assert!(s > 0.0 && s < 1f64.to_radians(), "{s}");
        }
    }

    #[test]
    fn the_configured_yaw_until_enough_straight_driving_and_when_not_estimating() {
        let cfg = MountConfig { yaw_deg: 5.0, ..Default::default() };
        let mut m = MountEstimator::new(cfg.clone());
        for _ in 0..100 {
            m.step(dir(10.0, 0.3), Some(dir(10.0, 0.3)), 0.0, 0.1);
        }
        assert_eq!(m.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(m.estimate().sigma_rad, None);
        let mut off = MountEstimator::new(MountConfig { estimate: false, ..cfg });
        for _ in 0..1000 {
            off.step(dir(10.0, 0.3), Some(dir(10.0, 0.3)), 0.0, 0.1);
        }
        assert_eq!(off.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(
            MountConfig { min_s: 0.0, ..Default::default() }.invalid().unwrap().0,
            "mount.min_s"
        );
    }
}
