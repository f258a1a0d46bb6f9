//! The robot: a differential drive with speed, acceleration and jerk limits that follows the
//! planner's legs (turning in place at corners), wheel slip and scrub, heading wobble, bump
//! events, and a sprung chassis that pitches, rolls and heaves over the floor's texture.
//!
//! **Exactness.** Within one physics step the wheel jerk and the yaw jerk are constant, so speed,
//! yaw rate and yaw are closed-form polynomials of time; position is integrated with 3-point
//! Gauss–Legendre quadrature (exact to degree 5), so the recorded truth and the analytic
//! accelerations the IMU reads describe one and the same continuous motion. Acceleration is
//! continuous (jerk-limited), as a real drive train's is.

use std::collections::VecDeque;

use nalgebra::{Point2, Rotation3, Vector2, Vector3};
use piggyback_proto::geometry::wrap_angle;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

use crate::kinematics::{Attitude, BodyState};
use crate::planner::{Leg, LegKind};

/// Drive and behaviour parameters, drawn per run (ranges in the README).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobotParams {
    /// Cruise speed on lanes and transits, m/s (0.2–0.5).
    pub speed_mps: f64,
    /// Edge-pass speed as a fraction of cruise (0.55–0.8).
    pub edge_speed_frac: f64,
    /// Linear acceleration limit, m/s² (0.3–0.8).
    pub accel_mps2: f64,
    /// Linear jerk limit, m/s³ (2–6).
    pub jerk_mps3: f64,
    /// Turn-in-place rate limit, rad/s (0.8–2.0).
    pub turn_rate_rps: f64,
    /// Angular acceleration limit, rad/s² (1.5–4).
    pub turn_accel_rps2: f64,
    /// Angular jerk limit, rad/s³ (10–40).
    pub turn_jerk_rps3: f64,
    /// Heading wobble (OU yaw-rate disturbance) standard deviation, rad/s (0.005–0.04).
    pub wobble_rps: f64,
    /// Heading wobble correlation time, s (0.3–1.5).
    pub wobble_tau_s: f64,
    /// Mean longitudinal slip, fraction (0.005–0.03).
    pub slip_mean: f64,
    /// Slip fluctuation amplitude, fraction (0.002–0.01).
    pub slip_fluct: f64,
    /// Offset of the turning centre ahead of `base_link`, m (−0.005–0.005): lateral scrub.
    pub scrub_offset_m: f64,
    /// Bump events per minute of edge/lane driving (0.05–0.4).
    pub bumps_per_min: f64,
    /// Back-off distance after a bump, m (0.03–0.08).
    pub backoff_m: f64,
}

impl RobotParams {
    pub fn draw(rng: &mut ChaCha8Rng) -> Self {
        Self {
            speed_mps: rng.random_range(0.2..0.5),
            edge_speed_frac: rng.random_range(0.55..0.8),
            accel_mps2: rng.random_range(0.3..0.8),
            jerk_mps3: rng.random_range(2.0..6.0),
            turn_rate_rps: rng.random_range(0.8..2.0),
            turn_accel_rps2: rng.random_range(1.5..4.0),
            turn_jerk_rps3: rng.random_range(10.0..40.0),
            wobble_rps: rng.random_range(0.005..0.04),
            wobble_tau_s: rng.random_range(0.3..1.5),
            slip_mean: rng.random_range(0.005..0.03),
            slip_fluct: rng.random_range(0.002..0.01),
            scrub_offset_m: rng.random_range(-0.005..0.005),
            bumps_per_min: rng.random_range(0.05..0.4),
            backoff_m: rng.random_range(0.03..0.08),
        }
    }
}

/// The floor's height profile as the wheels feel it (already smoothed by wheel size).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FloorParams {
    /// Tile pitch, m (0.3–0.6); grout lines run along `map` x and y.
    pub tile_m: f64,
    pub tile_offset_m: [f64; 2],
    /// Effective drop of a wheel into a grout line, m (0–0.3 mm; 0 on sheet vinyl).
    pub grout_drop_m: f64,
    /// Effective width of that dip, m (0.01–0.03).
    pub grout_width_m: f64,
    /// Standard deviation of the random roughness, m (0.02–0.15 mm).
    pub roughness_m: f64,
    pub noise_seed: u64,
}

impl FloorParams {
    pub fn draw(rng: &mut ChaCha8Rng) -> Self {
        let tiled = rng.random_bool(0.75);
        Self {
            tile_m: rng.random_range(0.3..0.6),
            tile_offset_m: [rng.random_range(0.0..0.6), rng.random_range(0.0..0.6)],
            grout_drop_m: if tiled { rng.random_range(0.05e-3..0.3e-3) } else { 0.0 },
            grout_width_m: rng.random_range(0.01..0.03),
            roughness_m: rng.random_range(0.02e-3..0.15e-3),
            noise_seed: rng.random(),
        }
    }

    /// Floor height under a wheel at (x, y), m (≤ 0 in grout, ± roughness elsewhere).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        let mut h = 0.0;
        if self.grout_drop_m > 0.0 {
            let dip = |c: f64, off: f64| {
                let f = ((c - off) / self.tile_m).rem_euclid(1.0);
                let d = f.min(1.0 - f) * self.tile_m;
                if d < self.grout_width_m {
                    -self.grout_drop_m
                        * 0.5
                        * (1.0 + (std::f64::consts::PI * d / self.grout_width_m).cos())
                } else {
                    0.0
                }
            };
            h += dip(x, self.tile_offset_m[0]).min(dip(y, self.tile_offset_m[1]));
        }
        let n = 0.8 * value_noise(self.noise_seed, x / 0.05, y / 0.05)
            + 0.6 * value_noise(self.noise_seed ^ 0xa5a5, x / 0.015, y / 0.015);
        h + self.roughness_m * n
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

fn lattice(seed: u64, i: i64, j: i64) -> f64 {
    let h = splitmix(
        seed ^ splitmix((i as u64).wrapping_mul(0x1f1f_1f1f) ^ (j as u64).rotate_left(32)),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
}

/// Smooth value noise in −1..1 on a unit lattice (deterministic in `seed`).
pub fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xf, yf) = (x.floor(), y.floor());
    let (i, j) = (xf as i64, yf as i64);
    let (fx, fy) = (x - xf, y - yf);
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = lattice(seed, i, j);
    let b = lattice(seed, i + 1, j);
    let c = lattice(seed, i, j + 1);
    let d = lattice(seed, i + 1, j + 1);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// The sprung chassis: second-order pitch, roll and heave responses to the floor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ChassisParams {
    /// Natural frequencies, Hz (pitch 6–14, roll 6–14, heave 10–20).
    pub pitch_hz: f64,
    pub roll_hz: f64,
    pub heave_hz: f64,
    /// Damping ratio (0.15–0.4).
    pub damping: f64,
    /// Static pitch/roll per m/s² of longitudinal/lateral acceleration, rad (0.001–0.004).
    pub accel_tilt_rad_per_mps2: f64,
    /// Pitch-rate kick at a bump per m/s of impact speed, rad/s (0.1–0.5).
    pub bump_kick: f64,
    /// Drive-wheel track, m.
    pub track_m: f64,
    /// Front caster ahead of the axle, m.
    pub caster_m: f64,
}

impl ChassisParams {
    pub fn draw(rng: &mut ChaCha8Rng) -> Self {
        Self {
            pitch_hz: rng.random_range(6.0..14.0),
            roll_hz: rng.random_range(6.0..14.0),
            heave_hz: rng.random_range(10.0..20.0),
            damping: rng.random_range(0.15..0.4),
            accel_tilt_rad_per_mps2: rng.random_range(0.001..0.004),
            bump_kick: rng.random_range(0.1..0.5),
            track_m: 0.23,
            caster_m: 0.12,
        }
    }
}

/// The exact one-step transition of a damped oscillator ẍ = −ω²(x − u) − 2ζω ẋ whose input
/// u ramps linearly over the step (first-order hold: the wheels roll continuously over the
/// floor, so the input, and the acceleration, are continuous).
#[derive(Debug, Clone, Copy)]
struct Disc {
    /// x_{k+1} = Φ x_k + g0 u_k + g1 (u_{k+1} − u_k)/dt, x = (position, velocity).
    phi: [f64; 4],
    g0: [f64; 2],
    g1: [f64; 2],
    wn2: f64,
    c: f64,
}

impl Disc {
    fn new(hz: f64, zeta: f64, dt: f64) -> Self {
        let wn = 2.0 * std::f64::consts::PI * hz;
        // Augmented state (x, ẋ, u, u̇) with u̇ constant over the step.
        let m = nalgebra::Matrix4::new(
            0.0,
            1.0,
            0.0,
            0.0,
            -wn * wn,
            -2.0 * zeta * wn,
            wn * wn,
            0.0,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
        );
        let e = (m * dt).exp();
        Disc {
            phi: [e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]],
            g0: [e[(0, 2)], e[(1, 2)]],
            g1: [e[(0, 3)], e[(1, 3)]],
            wn2: wn * wn,
            c: 2.0 * zeta * wn,
        }
    }

    /// Advances `s` = (x, ẋ) from input `u0` to `u1`; returns ẍ at the end.
    fn step(&self, s: &mut [f64; 2], u0: f64, u1: f64, dt: f64) -> f64 {
        let w = (u1 - u0) / dt;
        let (x, v) = (s[0], s[1]);
        s[0] = self.phi[0] * x + self.phi[1] * v + self.g0[0] * u0 + self.g1[0] * w;
        s[1] = self.phi[2] * x + self.phi[3] * v + self.g0[1] * u0 + self.g1[1] * w;
        -self.wn2 * (s[0] - u1) - self.c * s[1]
    }
}

/// One sinusoidal component of a smooth random signal.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Tone {
    amp: f64,
    w: f64,
    phase: f64,
}

#[derive(Debug, Clone, Copy)]
enum Action {
    Rest {
        until_s: f64,
    },
    Turn {
        heading: f64,
        started_s: f64,
    },
    Drive {
        a: Point2<f64>,
        b: Point2<f64>,
        reverse: bool,
        vmax: f64,
        kind: LegKind,
        started_s: f64,
    },
    Impact,
}

/// Where the run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    /// Resting on the dock before leaving (motors off).
    DockedStart,
    /// Cleaning: brushes and fan on.
    Cleaning,
    /// Back on the dock, resting (motors off).
    DockedEnd,
    Done,
}

/// The robot's continuous state and its controller.
pub struct Robot {
    pub params: RobotParams,
    pub chassis: ChassisParams,
    pub floor: FloorParams,
    // Planar state, `map` frame.
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Wheel (pre-slip) forward speed and acceleration.
    pub v: f64,
    pub a: f64,
    pub w: f64,
    pub alpha: f64,
    // Chassis.
    pub pitch: [f64; 2],
    pub roll: [f64; 2],
    pub heave: [f64; 2],
    acc_pitch: f64,
    acc_roll: f64,
    acc_heave: f64,
    slip_tones: [Tone; 3],
    wobble: f64,
    actions: VecDeque<Action>,
    pub legs: VecDeque<Leg>,
    /// A heading to turn to on the spot once every leg is driven (how the robot ends up seated
    /// on its dock, or parked beside it).
    pub final_heading: Option<f64>,
    /// Current leg kind, for the log and bump events.
    pub leg_kind: Option<LegKind>,
    pub bumps: u32,
    /// Contacts at the end of bounce runs (walls and obstacles the bumper met).
    pub contacts: u32,
    rng: ChaCha8Rng,
    disc: [Disc; 3],
    /// Chassis inputs at the end of the last step.
    chassis_u: (f64, f64, f64),
}

/// Physics step, s (400 Hz: the phone IMU's internal rate).
pub const PHYSICS_DT_S: f64 = 1.0 / 400.0;

impl Robot {
    pub fn new(
        params: RobotParams,
        chassis: ChassisParams,
        floor: FloorParams,
        start: (f64, f64, f64),
        mut rng: ChaCha8Rng,
    ) -> Self {
        let mut tone = |lo: f64, hi: f64| Tone {
            amp: 1.0,
            w: 2.0 * std::f64::consts::PI * rng.random_range(lo..hi),
            phase: rng.random_range(0.0..std::f64::consts::TAU),
        };
        let slip_tones = [tone(0.03, 0.1), tone(0.1, 0.3), tone(0.3, 0.8)];
        Self {
            params,
            chassis,
            floor,
            x: start.0,
            y: start.1,
            yaw: start.2,
            v: 0.0,
            a: 0.0,
            w: 0.0,
            alpha: 0.0,
            pitch: [0.0; 2],
            roll: [0.0; 2],
            heave: [0.0; 2],
            acc_pitch: 0.0,
            acc_roll: 0.0,
            acc_heave: 0.0,
            slip_tones,
            wobble: 0.0,
            actions: VecDeque::new(),
            legs: VecDeque::new(),
            final_heading: None,
            leg_kind: None,
            bumps: 0,
            contacts: 0,
            rng,
            disc: [
                Disc::new(chassis.pitch_hz, chassis.damping, PHYSICS_DT_S),
                Disc::new(chassis.roll_hz, chassis.damping, PHYSICS_DT_S),
                Disc::new(chassis.heave_hz, chassis.damping, PHYSICS_DT_S),
            ],
            chassis_u: (0.0, 0.0, 0.0),
        }
    }

    /// Puts the chassis at rest on the floor under it (no start-up transient).
    pub fn settle(&mut self) {
        let (up, ur, uh) = self.chassis_inputs(0.0);
        self.pitch = [up, 0.0];
        self.roll = [ur, 0.0];
        self.heave = [uh, 0.0];
        self.chassis_u = (up, ur, uh);
        self.acc_pitch = 0.0;
        self.acc_roll = 0.0;
        self.acc_heave = 0.0;
    }

    /// Slip fraction and its rate at time `t` while driving (smooth: a sum of slow tones).
    fn slip(&self, t: f64) -> (f64, f64) {
        let amp = self.params.slip_fluct / 1.8;
        let mut s = self.params.slip_mean;
        let mut ds = 0.0;
        for tn in &self.slip_tones {
            s += amp * tn.amp * (tn.w * t + tn.phase).sin();
            ds += amp * tn.amp * tn.w * (tn.w * t + tn.phase).cos();
        }
        (s, ds)
    }

    /// Queues a rest until `until_s`.
    pub fn rest_until(&mut self, until_s: f64) {
        self.actions.push_back(Action::Rest { until_s });
    }

    /// Stops now, wherever the robot is, and stands still until `until_s` (the same rest as on
    /// the dock: the wheels brake to a standstill and stay there), then carries on with what it
    /// was doing (the interrupted turn or drive restarts its timeout).
    pub fn pause_until(&mut self, until_s: f64) {
        if let Some(Action::Turn { started_s, .. } | Action::Drive { started_s, .. }) =
            self.actions.front_mut()
        {
            *started_s = f64::NAN;
        }
        self.actions.push_front(Action::Rest { until_s });
    }

    /// True when no action and no leg is left.
    pub fn idle(&self) -> bool {
        self.actions.is_empty() && self.legs.is_empty() && self.final_heading.is_none()
    }

    /// Drops everything still planned.
    pub fn clear_plan(&mut self) {
        self.actions.clear();
        self.legs.clear();
        self.final_heading = None;
    }

    /// True while no action is in progress (between legs): the moment to re-plan.
    pub fn between_legs(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn position(&self) -> Point2<f64> {
        Point2::new(self.x, self.y)
    }

    fn expand_leg(&mut self, leg: &Leg) {
        let p = &self.params;
        let vmax = match leg.kind {
            LegKind::Lane | LegKind::Transit | LegKind::Return => p.speed_mps,
            LegKind::Edge => (p.speed_mps * p.edge_speed_frac).max(0.15),
            LegKind::Hop => p.speed_mps.min(0.25),
            LegKind::Undock | LegKind::Dock => 0.15,
            // The back-off after a bounce's contact, as after a bump.
            LegKind::Bounce if leg.reverse => 0.1,
            LegKind::Bounce => p.speed_mps,
        };
        let mut heading = self.yaw;
        for w in leg.points.windows(2) {
            let d = w[1] - w[0];
            if d.norm() < 0.005 {
                continue;
            }
            let mut h = d.y.atan2(d.x);
            if leg.reverse {
                h = wrap_angle(h + std::f64::consts::PI);
            }
            if wrap_angle(h - heading).abs() > 5f64.to_radians() {
                self.actions.push_back(Action::Turn { heading: h, started_s: f64::NAN });
            }
            heading = h;
            self.actions.push_back(Action::Drive {
                a: w[0],
                b: w[1],
                reverse: leg.reverse,
                vmax,
                kind: leg.kind,
                started_s: f64::NAN,
            });
            // A bounce runs into its obstacle at speed: the bumper stops the robot.
            if leg.kind == LegKind::Bounce && !leg.reverse {
                self.actions.push_back(Action::Impact);
            }
        }
    }

    /// Advances one physics step from `t` (true time since the start of the run).
    pub fn step(&mut self, t: f64) {
        let dt = PHYSICS_DT_S;
        let p = self.params;
        // Next action.
        while self.actions.is_empty() {
            let Some(leg) = self.legs.pop_front() else {
                if let Some(heading) = self.final_heading.take() {
                    self.actions.push_back(Action::Turn { heading, started_s: f64::NAN });
                }
                break;
            };
            self.leg_kind = Some(leg.kind);
            self.expand_leg(&leg);
        }
        let (mut a_des, mut alpha_des) = (-self.v / 0.2, -self.w / 0.1);
        let mut jerk = p.jerk_mps3;
        let mut done = false;
        // Heading wobble: OU.
        let k = dt / p.wobble_tau_s;
        let z: f64 = StandardNormal.sample(&mut self.rng);
        self.wobble += -k * self.wobble + p.wobble_rps * (2.0 * k).sqrt() * z;
        if let Some(act) = self.actions.front_mut() {
            match act {
                Action::Rest { until_s } => done = t >= *until_s,
                Action::Turn { heading, started_s } => {
                    if started_s.is_nan() {
                        *started_s = t;
                    }
                    let e = wrap_angle(*heading - self.yaw);
                    // Braking profile far from the target, linear near it (no chattering).
                    let w_ref = e.signum()
                        * p.turn_rate_rps
                            .min((2.0 * 0.6 * p.turn_accel_rps2 * e.abs()).sqrt())
                            .min(2.5 * e.abs());
                    alpha_des =
                        ((w_ref - self.w) / 0.08).clamp(-p.turn_accel_rps2, p.turn_accel_rps2);
                    done = (e.abs() < 0.01 && self.w.abs() < 0.03 && self.v.abs() < 0.01)
                        || t - *started_s > 15.0;
                }
                Action::Drive { a, b, reverse, vmax, kind, started_s } => {
                    if started_s.is_nan() {
                        *started_s = t;
                    }
                    let d_ab = *b - *a;
                    let len = d_ab.norm();
                    let u = d_ab / len;
                    let rel = Point2::new(self.x, self.y) - *a;
                    let along = rel.dot(&u);
                    let cross = u.x * rel.y - u.y * rel.x;
                    let rem = len - along;
                    let sgn = if *reverse { -1.0 } else { 1.0 };
                    // A bounce does not brake for its end: the bumper's contact is there.
                    let bounce = *kind == LegKind::Bounce && !*reverse;
                    let v_ref = if bounce {
                        vmax.min(2.0 * rem.max(0.0) + 0.15)
                    } else if rem > 0.003 {
                        sgn * vmax.min((2.0 * 0.7 * p.accel_mps2 * rem).sqrt()).min(2.0 * rem)
                    } else {
                        0.0
                    };
                    a_des = ((v_ref - self.v) / 0.25).clamp(-p.accel_mps2, p.accel_mps2);
                    let mut h_ref = u.y.atan2(u.x);
                    if *reverse {
                        h_ref += std::f64::consts::PI;
                    }
                    // Steering towards the line: the same sign forwards and backwards, since
                    // backwards the velocity points opposite to the heading.
                    let psi_cmd = h_ref - (2.5 * cross).atan();
                    let w_ref =
                        (3.0 * wrap_angle(psi_cmd - self.yaw)).clamp(-0.6, 0.6) + self.wobble;
                    alpha_des =
                        ((w_ref - self.w) / 0.1).clamp(-p.turn_accel_rps2, p.turn_accel_rps2);
                    let expected = len / vmax.max(0.05) * 3.0 + 10.0;
                    done = (rem < 0.01 && (bounce || self.v.abs() < 0.01))
                        || t - *started_s > expected;
                    if bounce && rem < 0.01 {
                        self.contacts += 1;
                        self.pitch[1] += self.chassis.bump_kick * self.v;
                    }
                    // Bump: an unmapped object (chair leg, box) in the way.
                    if matches!(kind, LegKind::Lane | LegKind::Edge | LegKind::Bounce)
                        && !*reverse
                        && self.v > 0.1
                        && rem > 0.3
                        && self.rng.random::<f64>() < p.bumps_per_min / 60.0 * dt
                    {
                        let (a0, b0, vm, kd) = (*a, *b, *vmax, *kind);
                        self.bumps += 1;
                        let here = Point2::new(self.x, self.y);
                        let back = here - u * p.backoff_m;
                        let dodge = self.rng.random_range(0.2..0.5)
                            * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
                        let h = self.yaw;
                        self.actions.pop_front();
                        for act in [
                            Action::Drive {
                                a: a0,
                                b: b0,
                                reverse: false,
                                vmax: vm,
                                kind: kd,
                                started_s: t,
                            },
                            Action::Turn { heading: h, started_s: f64::NAN },
                            Action::Turn { heading: wrap_angle(h + dodge), started_s: f64::NAN },
                            Action::Drive {
                                a: here,
                                b: back,
                                reverse: true,
                                vmax: 0.1,
                                kind: LegKind::Transit,
                                started_s: t,
                            },
                            Action::Impact,
                        ] {
                            self.actions.push_front(act);
                        }
                        self.pitch[1] += self.chassis.bump_kick * self.v;
                        return self.step(t);
                    }
                }
                Action::Impact => {
                    // The bumper stops the robot within a couple of centimetres.
                    a_des = (-self.v / 0.015).clamp(-6.0, 6.0);
                    jerk = 300.0;
                    done = self.v.abs() < 0.005 && self.a.abs() < 0.1;
                }
            }
        }
        if done && let Some(a) = self.actions.pop_front() {
            tracing::trace!(t, ?a, x = self.x, y = self.y, "action done");
        }
        // Jerk-limited accelerations (constant jerk over the step).
        let a_next = self.a + (a_des - self.a).clamp(-jerk * dt, jerk * dt);
        let j_lin = (a_next - self.a) / dt;
        let jt = p.turn_jerk_rps3;
        let al_next = self.alpha + (alpha_des - self.alpha).clamp(-jt * dt, jt * dt);
        let j_ang = (al_next - self.alpha) / dt;
        self.advance(t, j_lin, j_ang);
    }

    fn advance(&mut self, t: f64, j: f64, jw: f64) {
        let dt = PHYSICS_DT_S;
        let (v0, a0, w0, al0, yaw0) = (self.v, self.a, self.w, self.alpha, self.yaw);
        let c = self.params.scrub_offset_m;
        // 3-point Gauss–Legendre on [0, dt].
        let nodes = [
            (0.5 - 0.387_298_334_620_741_7 * 0.5, 5.0 / 18.0),
            (0.5, 8.0 / 18.0),
            (0.5 + 0.387_298_334_620_741_7 * 0.5, 5.0 / 18.0),
        ];
        let (mut dx, mut dy) = (0.0, 0.0);
        for (f, wgt) in nodes {
            let tau = f * dt;
            let v = v0 + a0 * tau + 0.5 * j * tau * tau;
            let w = w0 + al0 * tau + 0.5 * jw * tau * tau;
            let psi = yaw0 + w0 * tau + 0.5 * al0 * tau * tau + jw * tau * tau * tau / 6.0;
            let (s, _) = self.slip(t + tau);
            let vx = v * (1.0 - s);
            let vy = c * w;
            let (sn, cs) = psi.sin_cos();
            dx += wgt * (cs * vx - sn * vy);
            dy += wgt * (sn * vx + cs * vy);
        }
        self.x += dx * dt;
        self.y += dy * dt;
        self.v = v0 + a0 * dt + 0.5 * j * dt * dt;
        self.a = a0 + j * dt;
        self.w = w0 + al0 * dt + 0.5 * jw * dt * dt;
        self.alpha = al0 + jw * dt;
        self.yaw = yaw0 + w0 * dt + 0.5 * al0 * dt * dt + jw * dt * dt * dt / 6.0;
        self.chassis_step(t + dt);
    }

    /// Body-frame velocity and acceleration of `base_link` at `t` (after slip and scrub).
    fn body_kinematics(&self, t: f64) -> (Vector2<f64>, Vector2<f64>) {
        let (s, ds) = self.slip(t);
        let c = self.params.scrub_offset_m;
        let vel = Vector2::new(self.v * (1.0 - s), c * self.w);
        let acc = Vector2::new(self.a * (1.0 - s) - self.v * ds, c * self.alpha);
        (vel, acc)
    }

    /// Pitch, roll and heave the chassis would settle at, given the floor under the wheels and
    /// the body's accelerations (load transfer).
    fn chassis_inputs(&self, t: f64) -> (f64, f64, f64) {
        let ch = self.chassis;
        let (sn, cs) = self.yaw.sin_cos();
        let at = |bx: f64, by: f64| (self.x + cs * bx - sn * by, self.y + sn * bx + cs * by);
        let (lx, ly) = at(0.0, ch.track_m * 0.5);
        let (rx, ry) = at(0.0, -ch.track_m * 0.5);
        let (fx, fy) = at(ch.caster_m, 0.0);
        let hl = self.floor.height(lx, ly);
        let hr = self.floor.height(rx, ry);
        let hc = self.floor.height(fx, fy);
        let (vel, acc) = self.body_kinematics(t);
        // Tangential and centripetal acceleration in body axes.
        let ax = acc.x - self.w * vel.y;
        let ay = acc.y + self.w * vel.x;
        let k = ch.accel_tilt_rad_per_mps2;
        // Nose up (negative pitch, REP-103) when the caster rides higher or when accelerating;
        // left side up (positive roll) when the left wheel rides higher or in a left turn.
        let u_pitch = -(hc - 0.5 * (hl + hr)) / ch.caster_m - k * ax;
        let u_roll = (hl - hr) / ch.track_m + k * ay;
        let u_heave = (hl + hr + hc) / 3.0;
        (u_pitch, u_roll, u_heave)
    }

    fn chassis_step(&mut self, t: f64) {
        let u = self.chassis_inputs(t);
        let dt = PHYSICS_DT_S;
        let u0 = self.chassis_u;
        self.acc_pitch = self.disc[0].step(&mut self.pitch, u0.0, u.0, dt);
        self.acc_roll = self.disc[1].step(&mut self.roll, u0.1, u.1, dt);
        self.acc_heave = self.disc[2].step(&mut self.heave, u0.2, u.2, dt);
        self.chassis_u = u;
    }

    /// The full 3D state of `base_link` at `t` (end of the last step), in `map` axes.
    pub fn body_state(&self, t: f64) -> BodyState {
        let (vel, acc) = self.body_kinematics(t);
        let (sn, cs) = self.yaw.sin_cos();
        let rot2 = |v: Vector2<f64>| Vector2::new(cs * v.x - sn * v.y, sn * v.x + cs * v.y);
        let vw = rot2(vel);
        // d/dt (R v_b) = R (a_b + ω × v_b) for a planar rotation.
        let aw = rot2(Vector2::new(acc.x - self.w * vel.y, acc.y + self.w * vel.x));
        let att = Attitude {
            yaw: self.yaw,
            pitch: self.pitch[0],
            roll: self.roll[0],
            yaw_rate: self.w,
            pitch_rate: self.pitch[1],
            roll_rate: self.roll[1],
            yaw_acc: self.alpha,
            pitch_acc: self.acc_pitch,
            roll_acc: self.acc_roll,
        };
        let (omega, alpha) = att.omega_alpha();
        BodyState {
            position: Vector3::new(self.x, self.y, self.heave[0]),
            velocity: Vector3::new(vw.x, vw.y, self.heave[1]),
            acceleration: Vector3::new(aw.x, aw.y, self.acc_heave),
            rotation: att.rotation(),
            omega,
            alpha,
        }
    }

    /// Turns chassis motion off (for tests of the pure kinematics).
    pub fn rigid(&mut self) {
        self.floor.grout_drop_m = 0.0;
        self.floor.roughness_m = 0.0;
        self.chassis.accel_tilt_rad_per_mps2 = 0.0;
        self.chassis.bump_kick = 0.0;
    }

    /// Rotation `map ← base_link` ignoring pitch and roll.
    pub fn planar_rotation(&self) -> Rotation3<f64> {
        Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw)
    }
}
