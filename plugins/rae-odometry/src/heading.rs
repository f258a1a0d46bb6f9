//! The rectilinear-store heading prior (`[heading_prior]`, off by default): stores are built on
//! a grid and robot vacuums clean in lanes, so while the robot drives straight it most likely
//! drives along one of the store's two axes. The orientation filter's heading drifts (a gyro
//! bias integrates); the prior estimates the store's axes from the straight stretches driven so
//! far and pulls the heading toward the nearest one while the robot drives straight near it —
//! and stays quiet when the stretches' headings are not concentrated on one pair of axes (a
//! random-bounce robot, a round store, aisles at two angles).
//!
//! Causal and per run (reset at each run's start, so a restarted stage rebuilds it from the
//! run's recording exactly):
//!
//! * **straight**: over the last `straight_s` the heading changed by less than `straight_deg`
//!   and the speed stayed above `min_speed_mps`. The direction of travel is the velocity's (not
//!   the phone's axis: the phone's mount yaw does not enter, and reversing is the same axis);
//! * **the axes**: each finished straight stretch adds its mean direction θ to the circular
//!   statistics of 4θ (axes are 90° apart), weighted by its length × e^{−t/axis_tau_s} (t since
//!   the run's start): the heading drifts with the time since the dock, so the early stretches
//!   say best where the axes lie in `odom` — and later ones, already corrected, must not drag
//!   the axes along with what is left of the drift. The axis angle is
//!   α = arg(Σ w e^{4iθ}) / 4 and the concentration R = |Σ w e^{4iθ}| / Σ w ∈ [0, 1] (1: every
//!   stretch on the axes);
//! * **the measurement**: the correction δ (added to the heading and the velocity's direction)
//!   is the odometry filter's heading state ([`crate::kalman`]: a random walk from 0 at the dock,
//!   with the residual gyro bias). Every `update_every_s` of straight driving, once
//!   `min_segments` stretches are in and R ≥ `concentration`, the current direction's offset e
//!   from the nearest axis, when within `gate_deg`, gives the measurement δ − e with standard
//!   deviation `sigma_deg / R`.

use std::collections::VecDeque;

use nalgebra::Vector2;
use piggyback_proto::geometry::wrap_angle;
use serde::{Deserialize, Serialize};

/// `[heading_prior]` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeadingPriorConfig {
    /// Apply the prior. Default false (see the README's table for when it helps).
    pub enabled: bool,
    /// A stretch is straight after this long without turning, s.
    pub straight_s: f64,
    /// Largest heading change within `straight_s`, deg.
    pub straight_deg: f64,
    /// Slowest speed that counts as driving, m/s.
    pub min_speed_mps: f64,
    /// Smallest concentration R of the stretches' headings (mod 90°) to trust the axes.
    pub concentration: f64,
    /// Straight stretches needed before the first correction.
    pub min_segments: usize,
    /// Time constant of the weight of a stretch in the axis statistics, by its time since the
    /// run's start, s (early stretches have drifted least).
    pub axis_tau_s: f64,
    /// Largest offset from the nearest axis that is taken as driving along it, deg.
    pub gate_deg: f64,
    /// Measurement noise of one correction at R = 1, deg.
    pub sigma_deg: f64,
    /// One correction per this much straight driving, s.
    pub update_every_s: f64,
}

impl Default for HeadingPriorConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            straight_s: 3.0,
            straight_deg: 2.0,
            min_speed_mps: 0.1,
            concentration: 0.7,
            min_segments: 8,
            axis_tau_s: 120.0,
            gate_deg: 8.0,
            sigma_deg: 3.0,
            update_every_s: 1.0,
        }
    }
}

impl HeadingPriorConfig {
    /// The first invalid value: (field, value).
    pub fn invalid(&self) -> Option<(&'static str, f64)> {
        [
            ("heading_prior.straight_s", self.straight_s),
            ("heading_prior.straight_deg", self.straight_deg),
            ("heading_prior.min_speed_mps", self.min_speed_mps),
            ("heading_prior.concentration", self.concentration),
            ("heading_prior.axis_tau_s", self.axis_tau_s),
            ("heading_prior.gate_deg", self.gate_deg),
            ("heading_prior.sigma_deg", self.sigma_deg),
            ("heading_prior.update_every_s", self.update_every_s),
        ]
        .into_iter()
        .find(|(_, v)| !(v.is_finite() && *v > 0.0))
        .or_else(|| {
            (self.concentration > 1.0)
                .then_some(("heading_prior.concentration", self.concentration))
        })
    }
}

/// What the prior did in a run (the stage's log at the run's end).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PriorReport {
    pub segments: usize,
    pub corrections: usize,
    /// Concentration of the stretches' headings (mod 90°) and the axis angle, rad.
    pub concentration: f64,
    pub axis_rad: f64,
    /// The correction at the last measurement, rad.
    pub correction_rad: f64,
}

/// The prior's state (see the module docs).
#[derive(Debug, Clone)]
pub struct HeadingPrior {
    cfg: HeadingPriorConfig,
    last_t: Option<u64>,
    /// Recent (t, heading before the correction) for the straightness test.
    recent: VecDeque<(u64, f64)>,
    /// The straight stretch in progress: since, sum of unit directions, length.
    stretch: Option<(u64, Vector2<f64>, f64)>,
    last_update: u64,
    stats: Vector2<f64>,
    weight: f64,
    /// The run's first step.
    start_t: Option<u64>,
    report: PriorReport,
}

impl HeadingPrior {
    pub fn new(cfg: HeadingPriorConfig) -> Self {
        Self {
            cfg,
            last_t: None,
            recent: VecDeque::new(),
            stretch: None,
            last_update: 0,
            stats: Vector2::zeros(),
            weight: 0.0,
            start_t: None,
            report: PriorReport::default(),
        }
    }

    /// Whether the prior is switched on.
    pub fn enabled(&self) -> bool {
        self.cfg.enabled
    }

    /// Forgets the run (a new run starts at the dock: no correction).
    pub fn reset(&mut self) {
        *self = Self::new(self.cfg.clone());
    }

    /// The run's report so far.
    pub fn report(&self) -> PriorReport {
        self.report
    }

    fn add_stretch(&mut self, t_ns: u64) {
        // (a stretch is straight from its first step: the straightness test looked back
        // `straight_s` already)
        let Some((_, dir, len)) = self.stretch.take() else { return };
        if len <= 0.0 {
            return;
        }
        let theta = dir.y.atan2(dir.x);
        let age_s = t_ns.saturating_sub(self.start_t.unwrap_or(t_ns)) as f64 * 1e-9;
        let w = len * (-age_s / self.cfg.axis_tau_s).exp();
        self.stats += Vector2::new((4.0 * theta).cos(), (4.0 * theta).sin()) * w;
        self.weight += w;
        self.report.segments += 1;
    }

    /// One odometry step at `t_ns`: the heading (before the correction), the velocity in the
    /// same frame (`None` when the step had none) and the filter's correction `delta` now.
    /// Returns a measurement of the correction and its standard deviation, rad, when there is
    /// one.
    pub fn step(
        &mut self,
        t_ns: u64,
        yaw: f64,
        velocity: Option<Vector2<f64>>,
        delta: f64,
    ) -> Option<(f64, f64)> {
        if !self.cfg.enabled {
            return None;
        }
        let dt = self.last_t.map_or(0.0, |t| t_ns.saturating_sub(t) as f64 * 1e-9);
        self.last_t = Some(t_ns);
        self.start_t.get_or_insert(t_ns);
        self.recent.push_back((t_ns, yaw));
        let window_ns = (self.cfg.straight_s * 1e9) as u64;
        while self.recent.front().is_some_and(|&(t, _)| t + window_ns < t_ns) {
            self.recent.pop_front();
        }
        let spans = self.recent.front().is_some_and(|&(t, _)| t + window_ns <= t_ns + 100_000_000);
        let turned =
            self.recent.iter().map(|&(_, y)| wrap_angle(y - yaw).abs()).fold(0.0, f64::max);
        let moving = velocity.filter(|v| v.norm() >= self.cfg.min_speed_mps);
        let straight = spans && turned < self.cfg.straight_deg.to_radians() && moving.is_some();
        let Some(v) = moving.filter(|_| straight) else {
            self.add_stretch(t_ns);
            return None;
        };
        // the direction of travel, corrected; reversing is the same axis (4θ)
        let theta = wrap_angle(v.y.atan2(v.x) + delta);
        let unit = Vector2::new(theta.cos(), theta.sin());
        let len = v.norm() * dt;
        let s = self.stretch.get_or_insert((t_ns, Vector2::zeros(), 0.0));
        // directions averaged as axes: fold the reverse onto the forward half-plane
        let unit = if s.1.dot(&unit) < 0.0 { -unit } else { unit };
        s.1 += unit;
        s.2 += len;
        let dir = s.1;
        let every_ns = (self.cfg.update_every_s * 1e9) as u64;
        if self.report.segments < self.cfg.min_segments
            || self.weight <= 0.0
            || t_ns.saturating_sub(self.last_update) < every_ns
        {
            return None;
        }
        let r = self.stats.norm() / self.weight;
        let axis = self.stats.y.atan2(self.stats.x) / 4.0;
        self.report.concentration = r;
        self.report.axis_rad = axis;
        if r < self.cfg.concentration {
            return None;
        }
        let now = dir.y.atan2(dir.x);
        // offset from the nearest axis, in [-45°, 45°)
        let q = std::f64::consts::FRAC_PI_2;
        let e = wrap_angle(4.0 * (now - axis)) / 4.0;
        let e = if e.abs() > q / 2.0 { e - q * e.signum() } else { e };
        if e.abs() > self.cfg.gate_deg.to_radians() {
            return None;
        }
        self.last_update = t_ns;
        self.report.corrections += 1;
        self.report.correction_rad = delta;
        Some((wrap_angle(delta - e), self.cfg.sigma_deg.to_radians() / r))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::kalman::{Kalman, KalmanConfig};

    fn on() -> HeadingPriorConfig {
        HeadingPriorConfig { enabled: true, ..Default::default() }
    }

    /// Drives `legs` (heading, seconds) at 0.3 m/s with the heading estimate off by
    /// `bias_deg_per_min` × time; returns the heading errors (corrected estimate − truth) at
    /// the end of each leg, deg.
    /// (through the odometry filter's heading state, which the prior's measurements update)
    fn drive(prior: &mut HeadingPrior, legs: &[(f64, f64)], bias_deg_per_min: f64) -> Vec<f64> {
        let cfg = KalmanConfig { heading_state: true, ..Default::default() };
        let mut kalman = Kalman::new(cfg).unwrap();
        let mut t = 0u64;
        let mut out = Vec::new();
        for &(heading_deg, secs) in legs {
            for _ in 0..(secs * 10.0) as usize {
                t += 100_000_000;
                kalman.predict_to(t).unwrap();
                let err = bias_deg_per_min.to_radians() * t as f64 * 1e-9 / 60.0;
                let est = wrap_angle(heading_deg.to_radians() + err);
                let v = Vector2::new(est.cos(), est.sin()) * 0.3;
                kalman.update_velocity(v, nalgebra::Matrix2::identity() * 0.01).unwrap();
                let delta = kalman.state().heading_correction();
                if let Some((z, sigma)) = prior.step(t, est, Some(v), delta) {
                    kalman.update_heading_correction(z, sigma).unwrap();
                }
            }
            let err = bias_deg_per_min.to_radians() * t as f64 * 1e-9 / 60.0;
            out.push(wrap_angle(err + kalman.state().heading_correction()).to_degrees());
        }
        out
    }

    #[test]
    fn lanes_with_a_gyro_bias_ramp_are_corrected_to_under_a_degree() {
        // boustrophedon lanes along the store's x axis (with cross moves along y), 20 min,
        // heading drifting 0.5°/min (10° by the end)
        let mut legs = Vec::new();
        for k in 0..60 {
            legs.push((if k % 2 == 0 { 0.0 } else { 180.0 }, 15.0));
            legs.push((90.0, 5.0));
        }
        let mut p = HeadingPrior::new(on());
        let errs = drive(&mut p, &legs, 0.5);
        let last = errs.last().unwrap().abs();
        let mut off = HeadingPrior::new(HeadingPriorConfig::default());
        let raw = drive(&mut off, &legs, 0.5).last().unwrap().abs();
        assert!(raw > 9.0, "{raw}");
        assert!(last < 1.0, "corrected to {last}° (uncorrected {raw}°), {:?}", p.report());
    }

    #[test]
    fn random_bounce_headings_trigger_no_correction() {
        // straight stretches in pseudo-random directions
        let legs: Vec<(f64, f64)> =
            (0..80u64).map(|k| ((k as f64 * 137.508) % 360.0, 10.0)).collect();
        let mut p = HeadingPrior::new(on());
        drive(&mut p, &legs, 0.5);
        let r = p.report();
        assert!(r.segments >= 60, "{r:?}");
        assert_eq!(r.corrections, 0, "{r:?}");
    }

    #[test]
    fn off_by_default_and_invalid_values_are_named() {
        let mut p = HeadingPrior::new(HeadingPriorConfig::default());
        let errs = drive(&mut p, &[(0.0, 100.0)], 1.0);
        assert!((errs[0] - 100.0 / 60.0).abs() < 1e-9, "{errs:?}");
        assert_eq!(p.report().corrections, 0);
        let c = HeadingPriorConfig { gate_deg: -1.0, ..Default::default() };
        assert_eq!(c.invalid(), Some(("heading_prior.gate_deg", -1.0)));
    }
}
