//! The rectilinear-store heading prior (`[heading_prior]`): stores are built on a grid and robot
//! vacuums clean in lanes, so while the robot drives straight it most likely drives along one of
//! a few directions it has driven many times before — the walls it follows on its edge pass, the
//! lanes it cleans in. The orientation filter's heading drifts (a gyro bias integrates); the
//! prior learns those directions from the straight stretches driven so far and, while the robot
//! drives straight within a few degrees of one, pulls the heading onto it. It stays quiet where
//! straight stretches do not pile up on a few directions (a random-bounce robot, a round store).
//!
//! Causal and per run (reset at each run's start, so a restarted stage rebuilds it from the
//! run's recording exactly):
//!
//! * **straight**: over the last `straight_s` the heading changed by less than `straight_deg`
//!   and the speed stayed above `min_speed_mps`. The direction of travel is the velocity's (not
//!   the phone's axis: the phone's mount yaw does not enter, and reversing is the same line),
//!   turned by the filter's current heading correction;
//! * **the directions**: each finished straight stretch is kept as its mean direction modulo 90°
//!   (a store's walls meet at right angles; a lane and its way back are one line) and its
//!   length. Why several directions and not one pair of axes (the first design): a vacuum's
//!   lanes need not run along the walls — in the simulator they are often 2–6° off them, or at
//!   any angle, and a store can have diagonal aisles — and one axis fitted to all of them lies
//!   between them, so that every correction was wrong by a few degrees. The stretches are kept
//!   in the corrected frame, where the directions stay put once the prior corrects. A stretch
//!   that starts within `revisit_s` of the last one's end, in its direction and with the
//!   heading within 2·`straight_deg` of where it ended, is the same visit (a lane broken by a
//!   wobble of the heading) and is merged into it; after a U-turn it is a new one;
//! * **a direction** near the current one is found by mean shift over the kept stretches (first
//!   within `gate_deg` of the current direction, then within `mode_width_deg` of the estimate).
//!   It counts when the visits within `mode_width_deg` of it are too many to be chance — were
//!   the n visits' directions spread uniformly (a random-bounce robot), the number within
//!   `mode_width_deg` of a given direction would be Poisson with mean
//!   λ = n·2·`mode_width_deg`/90°, and the chance of at least the count seen must be below
//!   `max_chance` — and their length is at least `min_support` of all straight length so far.
//!   Since a correction moves a stretch by at most `gate_deg`, the prior cannot pull enough
//!   stretches together to make a direction of its own. Once `settle_visits` visits are near
//!   it, a direction's angle is fixed: re-estimated from every visit it crept after a drifting
//!   heading, since each stretch is kept a little behind the heading;
//! * **the measurement**: the correction δ (added to the heading and the velocity's direction)
//!   is the odometry filter's heading state ([`crate::kalman`]: a random walk from 0 at the dock;
//!   with `track_bias` the filter's residual yaw-rate bias too).
//!   Every `update_every_s` of straight driving, once `min_segments` stretches are in, the
//!   direction driven over that interval, when within `gate_deg` of a direction that counts,
//!   is offset from it by e, and the prior measures δ − e with standard deviation `sigma_deg`
//!   (intervals do not overlap, so the measurements' errors are nearly independent).

use std::collections::VecDeque;

use nalgebra::Vector2;
use piggyback_proto::geometry::wrap_angle;
use serde::{Deserialize, Serialize};

/// `[heading_prior]` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HeadingPriorConfig {
    /// Apply the prior.
    pub enabled: bool,
    /// A stretch is straight after this long without turning, s.
    pub straight_s: f64,
    /// Largest heading change within `straight_s`, deg.
    pub straight_deg: f64,
    /// Slowest speed that counts as driving, m/s.
    pub min_speed_mps: f64,
    /// Straight stretches needed before the first correction.
    pub min_segments: usize,
    /// Half-width of a direction driven again and again, deg.
    pub mode_width_deg: f64,
    /// Largest chance that uniformly spread directions put as many visits near a direction,
    /// for it to count, in (0, 1).
    pub max_chance: f64,
    /// A stretch starting within this of the last one's end, in its direction and with the
    /// heading where it was, is the same visit, s.
    pub revisit_s: f64,
    /// Share of all straight length so far within `mode_width_deg` of a direction for it to
    /// count, in (0, 1].
    pub min_support: f64,
    /// Visits after which a direction's angle is fixed, no longer re-estimated.
    pub settle_visits: usize,
    /// Largest offset of the current direction from a direction that counts, deg.
    pub gate_deg: f64,
    /// Measurement noise of one correction, deg.
    pub sigma_deg: f64,
    /// One correction per this much straight driving, s.
    pub update_every_s: f64,
    /// Let the corrections also estimate the orientation filter's residual yaw-rate bias (the
    /// filter's `b`, see `[kalman] yaw_bias_tau_s`), so that a drifting heading is followed
    /// between straight stretches too.
    pub track_bias: bool,
}

impl Default for HeadingPriorConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            straight_s: 3.0,
            straight_deg: 2.0,
            min_speed_mps: 0.1,
            min_segments: 4,
            mode_width_deg: 1.5,
            max_chance: 1e-4,
            revisit_s: 10.0,
            min_support: 0.1,
            settle_visits: 5,
            gate_deg: 5.0,
            sigma_deg: 2.0,
            update_every_s: 1.0,
            track_bias: false,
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
            ("heading_prior.mode_width_deg", self.mode_width_deg),
            ("heading_prior.min_support", self.min_support),
            ("heading_prior.max_chance", self.max_chance),
            ("heading_prior.revisit_s", self.revisit_s),
            ("heading_prior.gate_deg", self.gate_deg),
            ("heading_prior.sigma_deg", self.sigma_deg),
            ("heading_prior.update_every_s", self.update_every_s),
        ]
        .into_iter()
        .find(|(_, v)| !(v.is_finite() && *v > 0.0))
        .or_else(|| {
            (self.min_support > 1.0).then_some(("heading_prior.min_support", self.min_support))
        })
        .or_else(|| {
            (self.max_chance >= 1.0).then_some(("heading_prior.max_chance", self.max_chance))
        })
        .or_else(|| {
            (self.mode_width_deg >= 45.0)
                .then_some(("heading_prior.mode_width_deg", self.mode_width_deg))
        })
        .or_else(|| (self.gate_deg >= 45.0).then_some(("heading_prior.gate_deg", self.gate_deg)))
    }
}

/// What the prior did in a run (the stage's log at the run's end).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PriorReport {
    /// Straight stretches finished.
    pub segments: usize,
    /// Measurements fed to the filter.
    pub corrections: usize,
    /// At the last measurement: the direction it pulled toward (modulo 90°, in the corrected
    /// frame), rad, and that direction's share of the straight length.
    pub direction_rad: f64,
    pub support: f64,
    /// Visits (straight stretches, merged when they continue one another).
    pub visits: usize,
    /// The correction at the last measurement, rad.
    pub correction_rad: f64,
}

/// P(X ≥ k) for X Poisson with mean `lambda`.
fn poisson_tail(k: usize, lambda: f64) -> f64 {
    let (mut term, mut below) = ((-lambda).exp(), 0.0);
    for j in 0..k {
        below += term;
        term *= lambda / (j + 1) as f64;
    }
    (1.0 - below).max(0.0)
}

/// Signed offset of `a` from `b` modulo 90°, in [−45°, 45°), rad.
fn offset90(a: f64, b: f64) -> f64 {
    wrap_angle(4.0 * (a - b)) / 4.0
}

/// The straight stretch in progress.
#[derive(Debug, Clone, Copy)]
struct Stretch {
    /// Σ of the corrected displacements, folded onto the stretch's direction, m.
    sum: Vector2<f64>,
    /// ... and over the current measurement interval, since `since`.
    interval: Vector2<f64>,
    since: u64,
    /// Its first step's time and heading (before the correction), and its last step's heading.
    start: (u64, f64),
    end_yaw: f64,
}

/// The prior's state (see the module docs).
#[derive(Debug, Clone)]
pub struct HeadingPrior {
    cfg: HeadingPriorConfig,
    last_t: Option<u64>,
    /// Recent (t, heading before the correction) for the straightness test.
    recent: VecDeque<(u64, f64)>,
    stretch: Option<Stretch>,
    /// The last visit's corrected displacements folded modulo 90°, summed as vectors at 4θ, m
    /// (a stretch may be merged only into the last visit).
    last_visit: Vector2<f64>,
    /// The last stretch's end: time, ns, and heading (before the correction), rad.
    last_end: Option<(u64, f64)>,
    /// Each visit's direction modulo 90° (corrected frame), rad, and length, m.
    directions: Vec<(f64, f64)>,
    /// Directions settled (`settle_visits`), rad modulo 90°.
    settled: Vec<f64>,
    /// Σ of the kept lengths.
    length: f64,
    report: PriorReport,
}

impl HeadingPrior {
    pub fn new(cfg: HeadingPriorConfig) -> Self {
        Self {
            cfg,
            last_t: None,
            recent: VecDeque::new(),
            stretch: None,
            last_visit: Vector2::zeros(),
            last_end: None,
            directions: Vec::new(),
            settled: Vec::new(),
            length: 0.0,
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

    fn finish_stretch(&mut self, t_ns: u64) {
        let Some(s) = self.stretch.take() else { return };
        let len = s.sum.norm();
        if len <= 0.0 {
            return;
        }
        self.report.segments += 1;
        self.length += len;
        // as a vector at 4θ, so that directions 90° apart add up
        let theta = s.sum.y.atan2(s.sum.x);
        let v4 = Vector2::new((4.0 * theta).cos(), (4.0 * theta).sin()) * len;
        let width = self.cfg.mode_width_deg.to_radians();
        let revisit_ns = (self.cfg.revisit_s * 1e9) as u64;
        // the same visit: soon after the last stretch, with the heading where it was (a U-turn
        // between two lanes is a new visit, though modulo 90° the lanes are one direction)
        let (start_t, start_yaw) = s.start;
        let same_visit = self.last_end.is_some_and(|(end, end_yaw)| {
            start_t.saturating_sub(end) <= revisit_ns
                && wrap_angle(start_yaw - end_yaw).abs() <= 2.0 * self.cfg.straight_deg.to_radians()
        }) && wrap_angle(self.last_visit.y.atan2(self.last_visit.x) - 4.0 * theta)
            .abs()
            <= 4.0 * width;
        self.last_end = Some((t_ns, s.end_yaw));
        if same_visit {
            self.last_visit += v4;
            let v = self.last_visit;
            if let Some(d) = self.directions.last_mut() {
                *d = (v.y.atan2(v.x).rem_euclid(std::f64::consts::TAU) / 4.0, d.1 + len);
            }
        } else {
            self.last_visit = v4;
            self.directions.push((theta.rem_euclid(std::f64::consts::FRAC_PI_2), len));
        }
        self.report.visits = self.directions.len();
    }

    /// The direction driven again and again nearest to `phi` (see the module docs): its angle
    /// and its share of the straight length, when it counts.
    fn direction_near(&mut self, phi: f64) -> Option<(f64, f64)> {
        let gate = self.cfg.gate_deg.to_radians();
        let width = self.cfg.mode_width_deg.to_radians();
        let mean_shift = |centre: f64, window: f64| {
            let (mut sw, mut sd, mut n) = (0.0, 0.0, 0usize);
            for &(theta, len) in &self.directions {
                let d = offset90(theta, centre);
                if d.abs() <= window {
                    sw += len;
                    sd += len * d;
                    n += 1;
                }
            }
            (sw > 0.0).then(|| (centre + sd / sw, sw, n))
        };
        let (mut mode, _, _) = mean_shift(phi, gate)?;
        for _ in 0..3 {
            mode = mean_shift(mode, width)?.0;
        }
        let (_, support, near) = mean_shift(mode, width)?;
        let share = support / self.length;
        let lambda = self.directions.len() as f64 * 2.0 * width / std::f64::consts::FRAC_PI_2;
        if !(poisson_tail(near, lambda) < self.cfg.max_chance && share >= self.cfg.min_support) {
            return None;
        }
        // a settled direction stays where it settled: re-estimated from every visit, a direction
        // creeps after the heading — while the heading drifts (a gyro bias), each stretch is
        // kept a little behind it — and the corrections then follow the creep
        let mode = match self.settled.iter().find(|&&d| offset90(d, mode).abs() <= width) {
            Some(&d) => d,
            None => {
                if near >= self.cfg.settle_visits {
                    self.settled.push(mode.rem_euclid(std::f64::consts::FRAC_PI_2));
                }
                mode
            }
        };
        (offset90(phi, mode).abs() <= gate).then_some((mode, share))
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
        self.recent.push_back((t_ns, yaw));
        let window_ns = (self.cfg.straight_s * 1e9) as u64;
        // (one step at or before the window's start is kept: the steps' spacing jitters, and a
        // test on "the oldest step is within a step of the start" failed on every late step)
        while self.recent.get(1).is_some_and(|&(t, _)| t + window_ns <= t_ns) {
            self.recent.pop_front();
        }
        let spans = self.recent.front().is_some_and(|&(t, _)| t + window_ns <= t_ns);
        let turned =
            self.recent.iter().map(|&(_, y)| wrap_angle(y - yaw).abs()).fold(0.0, f64::max);
        let moving = velocity.filter(|v| v.norm() >= self.cfg.min_speed_mps);
        let straight = spans && turned < self.cfg.straight_deg.to_radians() && moving.is_some();
        let Some(v) = moving.filter(|_| straight) else {
            self.finish_stretch(t_ns);
            return None;
        };
        // the displacement, corrected; reversing is the same line (folded onto the stretch)
        let step = nalgebra::Rotation2::new(delta) * v * dt;
        let s = self.stretch.get_or_insert(Stretch {
            sum: Vector2::zeros(),
            interval: Vector2::zeros(),
            since: t_ns,
            start: (t_ns, yaw),
            end_yaw: yaw,
        });
        s.end_yaw = yaw;
        let step = if s.sum.dot(&step) < 0.0 { -step } else { step };
        s.sum += step;
        s.interval += step;
        let every_ns = (self.cfg.update_every_s * 1e9) as u64;
        if t_ns.saturating_sub(s.since) < every_ns {
            return None;
        }
        let interval = std::mem::replace(&mut s.interval, Vector2::zeros());
        s.since = t_ns;
        if self.report.segments < self.cfg.min_segments || interval.norm() <= 0.0 {
            return None;
        }
        let phi = interval.y.atan2(interval.x);
        let (mode, share) = self.direction_near(phi)?;
        let e = offset90(phi, mode);
        self.report.corrections += 1;
        self.report.direction_rad = mode.rem_euclid(std::f64::consts::FRAC_PI_2);
        self.report.support = share;
        self.report.correction_rad = delta;
        Some((wrap_angle(delta - e), self.cfg.sigma_deg.to_radians()))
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
            for i in 0..(secs * 10.0) as usize {
                t += 100_000_000;
                kalman.predict_to(t).unwrap();
                let err = bias_deg_per_min.to_radians() * t as f64 * 1e-9 / 60.0;
                // a NaN heading: turning on the spot, 45°/s
                let (est, v) = if heading_deg.is_nan() {
                    (wrap_angle(i as f64 * 4.5f64.to_radians()), None)
                } else {
                    let est = wrap_angle(heading_deg.to_radians() + err);
                    (est, Some(Vector2::new(est.cos(), est.sin()) * 0.3))
                };
                if let Some(v) = v {
                    kalman.update_velocity(v, nalgebra::Matrix2::identity() * 0.01).unwrap();
                }
                let delta = kalman.state().heading_correction();
                if let Some((z, sigma)) = prior.step(t, est, v, delta) {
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
        // straight stretches in pseudo-random directions (the golden angle), turning on the
        // spot between them
        let legs: Vec<(f64, f64)> = (0..240u64)
            .flat_map(|k| [((k as f64 * 137.508) % 360.0, 10.0), (f64::NAN, 2.0)])
            .collect();
        let mut p = HeadingPrior::new(on());
        drive(&mut p, &legs, 0.5);
        let r = p.report();
        assert!(r.visits >= 200, "{r:?}");
        assert_eq!(r.corrections, 0, "{r:?}");
    }

    #[test]
    fn lanes_at_an_angle_to_the_walls_are_two_directions_and_both_are_corrected() {
        // an edge pass along the walls (0°, 90°, 180°, 270°), then lanes at 30° to them with
        // short cross moves; the heading drifts 0.5°/min
        let mut legs = Vec::new();
        for _ in 0..3 {
            for h in [0.0, 90.0, 180.0, 270.0] {
                legs.push((h, 20.0));
                legs.push((f64::NAN, 2.0));
            }
        }
        for k in 0..60 {
            legs.push((if k % 2 == 0 { 30.0 } else { 210.0 }, 15.0));
            legs.push((f64::NAN, 2.0));
            legs.push((120.0, 2.0));
            legs.push((f64::NAN, 2.0));
        }
        let mut p = HeadingPrior::new(on());
        let errs = drive(&mut p, &legs, 0.5);
        // the lanes count only once enough of them are driven, and until then the heading
        // drifts on uncorrected: they are learned about a degree off, and held there
        let late = &errs[errs.len() / 2..];
        let worst_late = late.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        let spread = late.iter().fold(f64::MIN, |m, e| m.max(*e))
            - late.iter().fold(f64::MAX, |m, e| m.min(*e));
        let mut off = HeadingPrior::new(HeadingPriorConfig::default());
        let raw = drive(&mut off, &legs, 0.5).last().unwrap().abs();
        assert!(raw > 10.0, "{raw}");
        assert!(worst_late < 1.5 && spread < 0.3, "{worst_late}°, {spread}°, {:?}", p.report());
        // the last corrections pulled toward the lanes' direction (30° modulo 90°)
        let r = p.report();
        assert!((r.direction_rad.to_degrees() - 30.0).abs() < 1.5, "{r:?}");
    }

    #[test]
    fn a_lane_broken_by_a_wobble_is_one_visit() {
        let mut p = HeadingPrior::new(on());
        // 20 s straight at 0°, 1 s of a 3° wobble that breaks the straight test, 20 s on
        drive(&mut p, &[(0.0, 20.0), (3.0, 1.0), (0.0, 20.0), (f64::NAN, 2.0), (90.0, 20.0)], 0.0);
        let r = p.report();
        assert_eq!(r.visits + 1, r.segments, "{r:?}");
    }

    #[test]
    fn the_poisson_tail_matches_its_closed_form() {
        for lambda in [0.1, 1.0, 4.0] {
            let e = f64::exp(-lambda);
            assert!((poisson_tail(0, lambda) - 1.0).abs() < 1e-12);
            assert!((poisson_tail(1, lambda) - (1.0 - e)).abs() < 1e-12);
            assert!(
                (poisson_tail(3, lambda) - (1.0 - e * (1.0 + lambda + lambda * lambda / 2.0)))
                    .abs()
                    < 1e-12
            );
        }
        // far in the tail it stays a probability
        assert!((0.0..1e-30).contains(&poisson_tail(60, 1.0)));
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
