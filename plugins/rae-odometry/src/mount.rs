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
//! **In the phone's own frame, not the orientation filter's.** The phone rides rigidly on a robot
//! on a flat floor, so gravity is a constant vector in the phone frame: the mean of the counted
//! specific forces (the robot's own accelerations average out, its speed being bounded). The
//! horizontal plane is the one normal to it, and the heading frame's x is the phone's reference
//! axis (the HACF's) projected onto that plane. The orientation filter's tilt, by contrast,
//! follows the robot's accelerations for seconds (`tau_acc`) and carries that leak through the
//! turns, where it comes out across the robot: measured in the filter's frame, the axis was
//! 4.0° RMS off on the README's 20 held-out runs (at most 8.7°); in the phone frame 1.2° (in an
//! offline check with the same gating and 0.1 s means).
//!
//! Estimated online over every run since the stage started (the phone stays on its mount):
//!
//! * a step counts while the robot moves and does not turn: not at rest and the heading turning
//!   slower than `max_turn_deg_s`;
//! * the specific force is **low-passed**: the mean over the last `window_s` (1 s) of such
//!   steps, counted only when the whole window is straight and unbroken. A differential drive's
//!   own accelerations (starting, braking) are slow; vibration is fast, and its direction need
//!   not be the robot's axis: in a simulated validation run the brush roll's shaking is a line
//!   30° off it (its forward/lateral cross-spectrum at 15–20 Hz), and with 0.1 s means it pulled
//!   the axis up to 5° off (offline, on 16 validation runs: 0.1 s means 1.3° RMS, at most 4.9°;
//!   1 s means 0.25°, at most 0.51°). A window with a
//!   turn in it is not counted, which also keeps out a turn's spin-up, where the lever arm's
//!   tangential acceleration α × r lies across the robot;
//! * each window adds its mean (phone frame) to the first and second moments, with the weight of
//!   its newest step; the axis is the major eigenvector of their covariance projected onto the
//!   horizontal plane (a constant offset drops out), at angle φ from the projected reference
//!   axis: the mount yaw is −φ or π − φ, whichever puts forward where the network's velocity (in
//!   the filter's heading frame) mostly pointed while faster than `min_speed_mps`;
//! * its standard deviation is a jackknife over batches of 20 s of counted driving: the axis
//!   again without each batch in turn. The closed form for a principal axis,
//!   √(λ₁λ₂)/(λ₁ − λ₂)/√N, needs the number N of independent samples, and the windows are
//!   correlated over the acceleration events, not over a fixed second: with N = seconds counted
//!   it was 2.9× too small on 36 held-out runs (RMS of error/σ). The jackknife was smaller
//!   still (3.5×): what is left is a bias no statistic of the data sees, such as the
//!   accelerometer's cross-axis sensitivity and scale mismatch (the simulator draws ±0.5 % and
//!   ±1 %, which turn a horizontal axis by up to about 0.5°). So `sigma_floor_deg` (0.3°) is
//!   added in quadrature. The estimate is brought up to date at each batch's end.
//!
//! Until `min_s` seconds are counted, the configured `yaw_deg` is used (0 unless the mount is
//! known); with `estimate = false` always.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector2, Vector3};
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
    /// The low-pass: the specific force's mean over this much straight driving, s. Default 1.
    pub window_s: f64,
    /// Driving counted before the estimate replaces `yaw_deg`, s. Default 100 (five of the
    /// standard deviation's 20 s batches).
    pub min_s: f64,
    /// ... and the estimate's standard deviation below this, deg. Default 1.
    pub max_sigma_deg: f64,
    /// The sensor's own share of the standard deviation (its axes' misalignment), added in
    /// quadrature to the jackknife's, deg (≥ 0). Default 0.3.
    pub sigma_floor_deg: f64,
}

impl Default for MountConfig {
    fn default() -> Self {
        Self {
            yaw_deg: 0.0,
            estimate: true,
            min_speed_mps: 0.15,
            max_turn_deg_s: 3.0,
            window_s: 1.0,
            min_s: 100.0,
            max_sigma_deg: 1.0,
            sigma_floor_deg: 0.3,
        }
    }
}

impl MountConfig {
    /// The first invalid value: (key, value, what is expected).
    pub fn invalid(&self) -> Option<(&'static str, f64, &'static str)> {
        if !(self.yaw_deg.is_finite() && self.yaw_deg.abs() <= 180.0) {
            return Some(("mount.yaw_deg", self.yaw_deg, "an angle in [-180, 180] degrees"));
        }
        if !(self.sigma_floor_deg.is_finite() && self.sigma_floor_deg >= 0.0) {
            return Some(("mount.sigma_floor_deg", self.sigma_floor_deg, "a finite number >= 0"));
        }
        [
            ("mount.min_speed_mps", self.min_speed_mps),
            ("mount.max_turn_deg_s", self.max_turn_deg_s),
            ("mount.window_s", self.window_s),
            ("mount.min_s", self.min_s),
            ("mount.max_sigma_deg", self.max_sigma_deg),
        ]
        .into_iter()
        .find(|(_, v)| !(v.is_finite() && *v > 0.0))
        .map(|(k, v)| (k, v, "a finite number > 0"))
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

/// One odometry step while the robot is not at rest, as [`MountEstimator::step`] takes it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountStep {
    /// The step's end, ns.
    pub t_ns: u64,
    /// Its length, s.
    pub dt: f64,
    /// The step's mean specific force in the phone frame, m/s² (gravity included).
    pub acceleration: Vector3<f64>,
    /// The phone axis that defines the heading frame's x (the HACF's reference axis), unit.
    pub reference_axis: Vector3<f64>,
    /// The network's velocity in the phone's heading frame, m/s, if it gave one.
    pub velocity: Option<Vector2<f64>>,
    /// The heading's rate over the step, rad/s.
    pub heading_rate: f64,
}

/// Counted driving for the standard deviation's jackknife, s per batch.
const BATCH_S: f64 = 20.0;

/// Time-weighted first and second moments of specific forces (phone frame).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Moments {
    sum: Vector3<f64>,
    m2: Matrix3<f64>,
    w: f64,
}

impl Moments {
    fn zero() -> Self {
        Self { sum: Vector3::zeros(), m2: Matrix3::zeros(), w: 0.0 }
    }

    fn add(&mut self, a: Vector3<f64>, dt: f64) {
        self.sum += a * dt;
        self.m2 += a * a.transpose() * dt;
        self.w += dt;
    }

    fn merge(&mut self, o: &Self) {
        self.sum += o.sum;
        self.m2 += o.m2;
        self.w += o.w;
    }

    fn without(&self, o: &Self) -> Self {
        Self { sum: self.sum - o.sum, m2: self.m2 - o.m2, w: self.w - o.w }
    }

    /// The angle of the covariance's major axis in the plane of `x` and `y`, from `x`.
    fn axis(&self, x: &Vector3<f64>, y: &Vector3<f64>) -> f64 {
        let mean = self.sum / self.w;
        let cov = self.m2 / self.w - mean * mean.transpose();
        let (cxx, cxy, cyy) = (x.dot(&(cov * x)), x.dot(&(cov * y)), y.dot(&(cov * y)));
        0.5 * (2.0 * cxy).atan2(cxx - cyy)
    }
}

/// The online estimator (see the module docs).
#[derive(Debug, Clone)]
pub struct MountEstimator {
    cfg: MountConfig,
    /// The closed batches, their sum, and the batch still open.
    total: Moments,
    batches: Vec<Moments>,
    open: Moments,
    /// Σ dt·(unit direction of the velocity) while fast enough.
    direction: Vector2<f64>,
    /// The reference axis of the steps counted last.
    axis: Vector3<f64>,
    /// The straight steps of the current window (the low-pass), oldest first, and their Σ dt.
    window: VecDeque<MountStep>,
    window_span: f64,
    /// The estimate at the last batch's end.
    latest: Option<MountEstimate>,
}

impl MountEstimator {
    pub fn new(cfg: MountConfig) -> Self {
        Self {
            cfg,
            total: Moments::zero(),
            batches: Vec::new(),
            open: Moments::zero(),
            direction: Vector2::zeros(),
            axis: -Vector3::z(),
            window: VecDeque::new(),
            window_span: 0.0,
            latest: None,
        }
    }

    /// Forgets what was counted (a new mount).
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg.clone());
    }

    /// One odometry step while the robot is not at rest (see [`MountStep`]).
    pub fn step(&mut self, s: MountStep) {
        let valid = self.cfg.estimate
            && s.dt > 0.0
            && s.dt < 1.0
            && s.acceleration.iter().chain(s.reference_axis.iter()).all(|v| v.is_finite())
            && s.heading_rate.is_finite();
        if !valid {
            return;
        }
        // a turn, or a gap (the robot rested between), breaks the window
        let unbroken = self.window.back().is_none_or(|p| {
            s.t_ns > p.t_ns && (s.t_ns - p.t_ns) as f64 * 1e-9 < 1.5 * s.dt.max(p.dt)
        });
        let turning = s.heading_rate.abs() >= self.cfg.max_turn_deg_s.to_radians();
        if turning || !unbroken {
            self.window.clear();
            self.window_span = 0.0;
            if turning {
                return;
            }
        }
        self.window.push_back(s);
        self.window_span += s.dt;
        // full, to float rounding (ten steps of 0.1 s are 0.99999… s)
        let full = self.cfg.window_s * (1.0 - 1e-6);
        while self.window.len() > 1 && self.window_span - self.window[0].dt >= full {
            let old = self.window.pop_front().map_or(0.0, |p| p.dt);
            self.window_span -= old;
        }
        if self.window_span >= full {
            let mean = self.window.iter().map(|p| p.acceleration * p.dt).sum::<Vector3<f64>>()
                / self.window_span;
            self.count(mean, &s);
        }
    }

    fn count(&mut self, a: Vector3<f64>, s: &MountStep) {
        self.open.add(a, s.dt);
        self.axis = s.reference_axis;
        if let Some(v) = s.velocity.filter(|v| v.norm() >= self.cfg.min_speed_mps) {
            self.direction += v.normalize() * s.dt;
        }
        if self.open.w >= BATCH_S {
            self.total.merge(&self.open);
            self.batches.push(self.open);
            self.open = Moments::zero();
            self.latest = self.compute();
        }
    }

    /// Driving counted, s.
    fn seconds(&self) -> f64 {
        self.total.w + self.open.w
    }

    /// The estimate from the closed batches (see the module docs).
    fn compute(&self) -> Option<MountEstimate> {
        let total = &self.total;
        if total.w < self.cfg.min_s || self.batches.len() < 2 {
            return None;
        }
        let up = (total.sum / total.w).try_normalize(1e-9)?;
        let x = (self.axis - up * self.axis.dot(&up)).try_normalize(1e-6)?;
        let y = up.cross(&x);
        let phi = total.axis(&x, &y);
        let mut yaw = -phi;
        // forward is at −yaw: if the network's velocity mostly pointed the other way, turn
        if self.direction.dot(&Vector2::new(phi.cos(), phi.sin())) < 0.0 {
            yaw += std::f64::consts::PI;
        }
        // the jackknife: the axis without each batch (an axis: differences modulo π)
        let b = self.batches.len() as f64;
        let d: Vec<f64> = self
            .batches
            .iter()
            .map(|m| {
                let p = total.without(m).axis(&x, &y);
                0.5 * piggyback_proto::geometry::wrap_angle(2.0 * (p - phi))
            })
            .collect();
        let mean = d.iter().sum::<f64>() / b;
        let var = (b - 1.0) / b * d.iter().map(|v| (v - mean).powi(2)).sum::<f64>();
        Some(MountEstimate {
            yaw_rad: piggyback_proto::geometry::wrap_angle(yaw),
            sigma_rad: Some(var.sqrt().hypot(self.cfg.sigma_floor_deg.to_radians())),
            straight_s: total.w,
        })
    }

    /// The mount yaw in use now: the estimate once it is good enough (`min_s`, `max_sigma_deg`),
    /// else the configured one.
    pub fn estimate(&self) -> MountEstimate {
        match self.estimated() {
            Some(e) if e.sigma_rad.is_some_and(|s| s < self.cfg.max_sigma_deg.to_radians()) => e,
            _ => MountEstimate {
                yaw_rad: self.cfg.yaw_deg.to_radians(),
                sigma_rad: None,
                straight_s: self.seconds(),
            },
        }
    }

    /// The estimate so far, however uncertain: its angle and standard deviation as of the last
    /// batch's end, the driving counted as of now (`None` before `min_s`, when not estimating,
    /// or when the reference axis is vertical).
    pub fn estimated(&self) -> Option<MountEstimate> {
        let latest = self.latest.filter(|_| self.cfg.estimate)?;
        Some(MountEstimate { straight_s: self.seconds(), ..latest })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use nalgebra::UnitQuaternion;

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

    /// A phone looking forward, tilted 5° down and rolled 2° (phone → world, z up), mounted at
    /// `mount` degrees: gravity, and the robot's forward and left axes, in the phone frame.
    struct Phone {
        up: Vector3<f64>,
        forward: Vector3<f64>,
        left: Vector3<f64>,
    }

    impl Phone {
        fn new(mount: f64) -> Self {
            // portrait, rear camera (−z) forward: phone x right, y up, z back
            let upright =
                UnitQuaternion::from_basis_unchecked(&[-Vector3::y(), Vector3::z(), -Vector3::x()]);
            let q = UnitQuaternion::from_euler_angles(0.0, 0.0, mount.to_radians())
                * UnitQuaternion::from_euler_angles(2f64.to_radians(), 5f64.to_radians(), 0.0)
                * upright;
            let to_phone = q.inverse();
            Self {
                up: to_phone * Vector3::z(),
                forward: to_phone * Vector3::x(),
                left: to_phone * Vector3::y(),
            }
        }

        fn step(&self, k: u64, fwd: f64, lat: f64, v: Vector2<f64>, rate: f64) -> MountStep {
            MountStep {
                t_ns: k * 100_000_000,
                dt: 0.1,
                acceleration: self.up * 9.81 + self.forward * fwd + self.left * lat,
                reference_axis: -Vector3::z(),
                velocity: Some(v),
                heading_rate: rate,
            }
        }
    }

    /// The angle of the robot's forward axis in the phone's heading frame is −mount.
    #[test]
    fn the_phone_helper_puts_forward_at_minus_the_mount() {
        for mount in [-20.0, 0.0, 12.0] {
            let p = Phone::new(mount);
            let x = (-Vector3::z() - p.up * (-Vector3::z()).dot(&p.up)).normalize();
            let y = p.up.cross(&x);
            let angle = p.forward.dot(&y).atan2(p.forward.dot(&x)).to_degrees();
            assert!((angle + mount).abs() < 1e-9, "{mount}: {angle}");
        }
    }

    /// A 4 s stretch: 1 s speeding up, 2 s cruising, 1 s braking (m/s², step `i` of 40).
    fn profile(i: u64) -> f64 {
        match i {
            0..10 => 0.3,
            30.. => -0.3,
            _ => 0.0,
        }
    }

    #[test]
    fn the_acceleration_axis_gives_the_mount_forward_and_back_and_turns_do_not_bias_it() {
        for mount in [-20.0, -7.5, 0.0, 12.0, 20.0, 170.0] {
            let p = Phone::new(mount);
            let mut m = MountEstimator::new(MountConfig::default());
            assert_eq!(m.estimate().yaw_rad, 0.0);
            let mut k = 0;
            for leg in 0..100u64 {
                // forward 70 %, reversing 30 %, in the heading frame
                let (v, sign) = if leg % 10 < 7 {
                    (dir(-mount, 0.3), 1.0)
                } else {
                    (dir(180.0 - mount, 0.3), -1.0)
                };
                for i in 0..40 {
                    k += 1;
                    let (fwd, lat) =
                        (sign * profile(i) + 0.2 * noise(3 * k), 0.2 * noise(3 * k + 1));
                    m.step(p.step(k, fwd, lat, v, 0.0));
                }
                // 1 s turning: a large lateral (centripetal) acceleration, not counted
                for _ in 0..10 {
                    k += 1;
                    m.step(p.step(k, 0.0, 0.5, v, 0.5));
                }
            }
            let e = m.estimate();
            let err = piggyback_proto::geometry::wrap_angle(e.yaw_rad - f64::to_radians(mount));
            assert!(err.abs() < 1f64.to_radians(), "mount {mount}: {e:?}");
            // a window is full after 1 s of each 4 s stretch: 3.1 s counted per stretch
            assert!((e.straight_s - 310.0).abs() < 1e-6, "{e:?}");
            let s = e.sigma_rad.unwrap();
            assert!(s > 0.0 && s < 1f64.to_radians(), "{s}");
        }
    }

    /// The jackknife's standard deviation (no floor) matches the scatter of the estimates over
    /// 40 noise draws: the RMS of error/σ is near 1.
    #[test]
    fn the_standard_deviation_matches_the_scatter() {
        let mount = 5.0;
        let p = Phone::new(mount);
        let cfg = MountConfig { sigma_floor_deg: 0.0, ..Default::default() };
        let mut z2 = 0.0;
        let draws = 40u64;
        for draw in 0..draws {
            let mut m = MountEstimator::new(cfg.clone());
            let mut k = 0;
            for _ in 0..60 {
                for i in 0..40u64 {
                    k += 1;
                    let n = 1_000_000 * draw + 2 * k;
                    m.step(p.step(
                        k,
                        profile(i) + 0.6 * noise(n),
                        0.6 * noise(n + 1),
                        dir(-mount, 0.3),
                        0.0,
                    ));
                }
                for _ in 0..10 {
                    k += 1;
                    m.step(p.step(k, 0.0, 0.0, dir(-mount, 0.3), 1.0));
                }
            }
            let e = m.estimated().unwrap();
            let err = piggyback_proto::geometry::wrap_angle(e.yaw_rad - f64::to_radians(mount));
            z2 += (err / e.sigma_rad.unwrap()).powi(2);
        }
        let z = (z2 / draws as f64).sqrt();
        println!("RMS of error/σ over {draws} draws: {z:.2}");
        assert!((0.6..1.6).contains(&z), "RMS of error/σ: {z}");
    }

    /// Vibration along a line across the robot's axis (here 30° off it, as a 5 Hz alias in the
    /// 0.1 s step means): the 1 s low-pass removes it; without it the axis follows the shaking.
    #[test]
    fn vibration_off_the_axis_does_not_pull_it() {
        let mount = -12.0;
        let p = Phone::new(mount);
        let run = |window_s: f64| {
            let mut m = MountEstimator::new(MountConfig { window_s, ..Default::default() });
            let v = dir(-mount, 0.3);
            let shake = dir(30.0, 0.4);
            let mut k = 0;
            for _ in 0..100 {
                for i in 0..40u64 {
                    k += 1;
                    let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                    m.step(p.step(k, profile(i) + sign * shake.x, sign * shake.y, v, 0.0));
                }
                for _ in 0..10 {
                    k += 1;
                    m.step(p.step(k, 0.0, 0.0, v, 1.0));
                }
            }
            let e = m.estimated().unwrap();
            piggyback_proto::geometry::wrap_angle(e.yaw_rad - f64::to_radians(mount)).to_degrees()
        };
        let (low_passed, raw) = (run(1.0), run(0.1));
        assert!(low_passed.abs() < 0.1, "1 s means: {low_passed}°");
        assert!(raw.abs() > 5.0, "0.1 s means: {raw}°");
    }

    /// A rest between two stretches breaks the window: its steps are not averaged across it.
    #[test]
    fn a_gap_breaks_the_window() {
        let p = Phone::new(0.0);
        let mut m = MountEstimator::new(MountConfig::default());
        for k in 0..6 {
            m.step(p.step(k, 0.3, 0.0, dir(0.0, 0.3), 0.0));
        }
        for k in 100..106 {
            m.step(p.step(k, 0.3, 0.0, dir(0.0, 0.3), 0.0));
        }
        assert_eq!(m.estimate().straight_s, 0.0, "two 0.6 s pieces are no 1 s window");
        for k in 106..110 {
            m.step(p.step(k, 0.3, 0.0, dir(0.0, 0.3), 0.0));
        }
        assert!((m.estimate().straight_s - 0.1).abs() < 1e-9, "{:?}", m.estimate());
    }

    #[test]
    fn the_configured_yaw_until_enough_straight_driving_and_when_not_estimating() {
        let p = Phone::new(10.0);
        let cfg = MountConfig { yaw_deg: 5.0, ..Default::default() };
        let mut m = MountEstimator::new(cfg.clone());
        for k in 0..100 {
            m.step(p.step(k, 0.3 * noise(k), 0.0, dir(-10.0, 0.3), 0.0));
        }
        assert_eq!(m.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(m.estimate().sigma_rad, None);
        let mut off = MountEstimator::new(MountConfig { estimate: false, ..cfg });
        for k in 0..1000 {
            off.step(p.step(k, 0.3 * noise(k), 0.0, dir(-10.0, 0.3), 0.0));
        }
        assert_eq!(off.estimate().yaw_rad, 5f64.to_radians());
        assert_eq!(
            MountConfig { min_s: 0.0, ..Default::default() }.invalid().unwrap().0,
            "mount.min_s"
        );
        assert_eq!(
            MountConfig { window_s: 0.0, ..Default::default() }.invalid().unwrap().0,
            "mount.window_s"
        );
        assert_eq!(
            MountConfig { sigma_floor_deg: -0.1, ..Default::default() }.invalid().unwrap().0,
            "mount.sigma_floor_deg"
        );
        assert_eq!(MountConfig { sigma_floor_deg: 0.0, ..Default::default() }.invalid(), None);
    }
}
