//! The phone IMU's error model, applied to the ideal readings of [`crate::kinematics`] at the
//! sensor's internal rate (400 Hz), then filtered and decimated to the 50 Hz the phone delivers.
//!
//! Per axis, in this order (every parameter drawn per run, ranges in the README):
//!
//! 1. mechanical vibration of the brush roll and the fan (tones with slow speed drift), stronger
//!    along the robot's driving axis, only while the motors run;
//! 2. scale-factor and cross-axis (misalignment) errors: y = (I + S + C) x; gyro g-sensitivity;
//! 3. white noise of the drawn density N (discrete σ = N·√f_internal, so the Allan deviation at
//!    τ is N/√τ);
//! 4. the phone's digital low-pass (2nd-order Butterworth, drawn cut-off), then decimation to
//!    50 Hz by taking every 8th sample (so residual vibration aliases, as it does on phones);
//! 5. bias = turn-on bias + bias instability + bias random walk. Bias instability is flicker
//!    noise, built as a sum of first-order Gauss–Markov processes with correlation times an
//!    octave apart (0.5 s … 1024 s), scaled so that their Allan deviation floor is 0.664·B
//!    (IEEE Std 952 convention); random walk is K·√Δt per sample;
//! 6. timestamps from the phone's clock (drawn rate error in ppm) plus Gaussian jitter, kept
//!    strictly increasing; rare dropped samples (the sequence number still counts them).

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

/// Internal sample rate of the sensor, Hz.
pub const INTERNAL_RATE_HZ: f64 = 400.0;
/// Delivered sample rate, Hz.
pub const OUTPUT_RATE_HZ: f64 = 50.0;
/// Internal samples per delivered sample.
pub const DECIMATION: u64 = 8;

/// Ratio of the Allan deviation floor to the bias-instability coefficient (IEEE 952).
pub const FLICKER_FLOOR: f64 = 0.664;

/// Error parameters of one sensor triad.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TriadErrors {
    /// White-noise density, unit/√Hz.
    pub noise_density: f64,
    /// Bias instability B (Allan floor = 0.664·B), unit.
    pub bias_instability: f64,
    /// Bias random walk K, unit·√Hz (unit/√s).
    pub bias_random_walk: f64,
    /// Turn-on bias per axis, unit.
    pub turn_on_bias: [f64; 3],
    /// Scale-factor error per axis, fraction.
    pub scale: [f64; 3],
    /// Cross-axis coupling (off-diagonal of the misalignment matrix), fraction, row-major.
    pub cross_axis: [f64; 9],
}

/// Vibration of the cleaning motors, as felt by the phone.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VibrationParams {
    /// Brush-roll fundamental, Hz (15–30) and its second harmonic.
    pub brush_hz: f64,
    /// Fan tone, Hz (110–190).
    pub fan_hz: f64,
    /// Brush acceleration amplitude along the driving axis, m/s² (0.05–0.4).
    pub brush_acc_mps2: f64,
    /// Fan acceleration amplitude, m/s² (0.05–0.5).
    pub fan_acc_mps2: f64,
    /// Amplitude ratios lateral/longitudinal (0.3–0.7) and vertical/longitudinal (0.5–1.2).
    pub lateral_ratio: f64,
    pub vertical_ratio: f64,
    /// Angular-rate vibration amplitude, rad/s (0.002–0.02).
    pub gyro_rps: f64,
    /// Relative motor-speed wander (0.005–0.03).
    pub speed_wander: f64,
}

/// Everything drawn for the IMU of one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImuParams {
    pub acc: TriadErrors,
    pub gyro: TriadErrors,
    /// Gyro g-sensitivity, rad/s per m/s² (0–2e-4).
    pub gyro_g_sensitivity: f64,
    /// Low-pass cut-off, Hz (15–25).
    pub lowpass_hz: f64,
    /// Phone clock rate error, ppm (−20–20).
    pub clock_ppm: f64,
    /// Timestamp jitter σ, s (20–300 µs).
    pub jitter_s: f64,
    /// Probability that a delivered sample is dropped (1e-4–2e-3).
    pub drop_probability: f64,
    pub vibration: VibrationParams,
    /// A yaw-rate bias that appears after the start (off unless asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gyro_warmup: Option<GyroWarmUp>,
}

/// A gyro bias that settles after the start, as a phone's does while it warms up once the
/// motors, the screen and the camera run: `yaw_rate_rps · (1 − e^(−t/τ))` about the robot's
/// vertical axis (`base_link` z), t from the start of the recording. The odometry's rest at the
/// dock sees almost none of it, nothing sees it while the robot drives, so the heading drifts
/// about linearly after the first minutes: the drift of runs recorded by other means than this
/// simulator (20–30° in 20 minutes), which the drawn turn-on bias, flicker and random walk do
/// not reach.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GyroWarmUp {
    /// The settled yaw-rate bias, rad/s (signed).
    pub yaw_rate_rps: f64,
    /// Time constant, s.
    pub tau_s: f64,
}

impl GyroWarmUp {
    /// The drawn warm-up for a settled drift of `deg_per_min` (sign drawn, τ 2–10 min).
    pub fn draw(deg_per_min: f64, rng: &mut ChaCha8Rng) -> Self {
        let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        Self {
            yaw_rate_rps: sign * (deg_per_min / 60.0).to_radians(),
            tau_s: rng.random_range(120.0..600.0),
        }
    }

    /// The yaw-rate bias at `t_s` after the start, rad/s.
    pub fn at(&self, t_s: f64) -> f64 {
        self.yaw_rate_rps * (1.0 - (-t_s.max(0.0) / self.tau_s).exp())
    }
}

fn sym(rng: &mut ChaCha8Rng, a: f64) -> f64 {
    rng.random_range(-a..a)
}

impl TriadErrors {
    fn draw(
        rng: &mut ChaCha8Rng,
        nd: (f64, f64),
        bi: (f64, f64),
        rw: (f64, f64),
        bias: f64,
        scale: f64,
        cross: f64,
    ) -> Self {
        let mut c = [0.0; 9];
        for (i, v) in c.iter_mut().enumerate() {
            if i % 4 != 0 {
                *v = sym(rng, cross);
            }
        }
        Self {
            noise_density: rng.random_range(nd.0..nd.1),
            bias_instability: rng.random_range(bi.0..bi.1),
            bias_random_walk: rng.random_range(rw.0..rw.1),
            turn_on_bias: [sym(rng, bias), sym(rng, bias), sym(rng, bias)],
            scale: [sym(rng, scale), sym(rng, scale), sym(rng, scale)],
            cross_axis: c,
        }
    }

    /// No error at all.
    pub fn perfect() -> Self {
        Self {
            noise_density: 0.0,
            bias_instability: 0.0,
            bias_random_walk: 0.0,
            turn_on_bias: [0.0; 3],
            scale: [0.0; 3],
            cross_axis: [0.0; 9],
        }
    }

    fn matrix(&self) -> Matrix3<f64> {
        let mut m = Matrix3::identity();
        for r in 0..3 {
            for c in 0..3 {
                m[(r, c)] += if r == c { self.scale[r] } else { self.cross_axis[r * 3 + c] };
            }
        }
        m
    }
}

const UG: f64 = 9.806_65e-6;
const DEG: f64 = std::f64::consts::PI / 180.0;

impl ImuParams {
    /// Draws phone-class MEMS parameters.
    pub fn draw(rng: &mut ChaCha8Rng) -> Self {
        let acc = TriadErrors::draw(
            rng,
            (150.0 * UG, 400.0 * UG),
            (20.0 * UG * 1e0 * 1.0, 100.0 * UG),
            (1e-5, 6e-5),
            0.15,
            0.01,
            0.005,
        );
        let gyro = TriadErrors::draw(
            rng,
            (0.007 * DEG, 0.014 * DEG),
            (3.0 * DEG / 3600.0, 15.0 * DEG / 3600.0),
            (5e-7, 4e-6),
            0.3 * DEG,
            0.015,
            0.005,
        );
        Self {
            acc,
            gyro,
            gyro_g_sensitivity: rng.random_range(0.0..2e-4),
            lowpass_hz: rng.random_range(15.0..25.0),
            clock_ppm: sym(rng, 20.0),
            jitter_s: rng.random_range(20e-6..300e-6),
            drop_probability: rng.random_range(1e-4..2e-3),
            gyro_warmup: None,
            vibration: VibrationParams {
                brush_hz: rng.random_range(15.0..30.0),
                fan_hz: rng.random_range(110.0..190.0),
                brush_acc_mps2: rng.random_range(0.05..0.4),
                fan_acc_mps2: rng.random_range(0.05..0.5),
                lateral_ratio: rng.random_range(0.3..0.7),
                vertical_ratio: rng.random_range(0.5..1.2),
                gyro_rps: rng.random_range(0.002..0.02),
                speed_wander: rng.random_range(0.005..0.03),
            },
        }
    }

    /// An error-free IMU: no noise, bias, scale, vibration, filter delay, jitter or drops.
    pub fn perfect() -> Self {
        Self {
            acc: TriadErrors::perfect(),
            gyro: TriadErrors::perfect(),
            gyro_g_sensitivity: 0.0,
            lowpass_hz: 0.0,
            clock_ppm: 0.0,
            jitter_s: 0.0,
            drop_probability: 0.0,
            gyro_warmup: None,
            vibration: VibrationParams {
                brush_hz: 20.0,
                fan_hz: 150.0,
                brush_acc_mps2: 0.0,
                fan_acc_mps2: 0.0,
                lateral_ratio: 0.0,
                vertical_ratio: 0.0,
                gyro_rps: 0.0,
                speed_wander: 0.0,
            },
        }
    }
}

/// Correlation times of the flicker (bias-instability) approximation, s.
pub fn flicker_taus() -> Vec<f64> {
    (0..12).map(|i| 0.5 * 2f64.powi(i)).collect()
}

/// Allan variance of a first-order Gauss–Markov process of unit variance and correlation time
/// `t_c`, at averaging time `tau`: (4 D(τ) − D(2τ)) / (2τ²), D(t) = 2 (T t − T²(1 − e^{−t/T})).
pub fn gauss_markov_avar(t_c: f64, tau: f64) -> f64 {
    let d = |t: f64| 2.0 * (t_c * t - t_c * t_c * (1.0 - (-t / t_c).exp()));
    (4.0 * d(tau) - d(2.0 * tau)) / (2.0 * tau * tau)
}

/// Variance of each Gauss–Markov term per unit B², chosen so that the sum's Allan deviation,
/// averaged (in variance) over τ = 2…256 s, equals 0.664·B.
pub fn flicker_unit_variance() -> f64 {
    let taus = flicker_taus();
    let probe: Vec<f64> = (0..=14).map(|i| 2.0 * 2f64.powf(i as f64 * 0.5)).collect();
    let mean: f64 = probe
        .iter()
        .map(|&tau| taus.iter().map(|&tc| gauss_markov_avar(tc, tau)).sum::<f64>())
        .sum::<f64>()
        / probe.len() as f64;
    FLICKER_FLOOR * FLICKER_FLOOR / mean
}

/// Theoretical Allan deviation of a triad's noise model at `tau` (white + flicker + random walk).
pub fn model_adev(e: &TriadErrors, tau: f64) -> f64 {
    let unit = flicker_unit_variance();
    let flick: f64 =
        flicker_taus().iter().map(|&tc| gauss_markov_avar(tc, tau)).sum::<f64>() * unit;
    (e.noise_density.powi(2) / tau
        + e.bias_instability.powi(2) * flick
        + e.bias_random_walk.powi(2) * tau / 3.0)
        .sqrt()
}

/// 2nd-order Butterworth low-pass (bilinear transform), direct form II transposed.
#[derive(Debug, Clone, Copy)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
    z: [f64; 2],
}

impl Biquad {
    fn lowpass(fc: f64, fs: f64) -> Self {
        let k = (std::f64::consts::PI * fc / fs).tan();
        let q = std::f64::consts::FRAC_1_SQRT_2;
        let norm = 1.0 / (1.0 + k / q + k * k);
        let b0 = k * k * norm;
        Self {
            b: [b0, 2.0 * b0, b0],
            a: [2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm],
            z: [0.0; 2],
        }
    }

    fn prime(&mut self, x: f64) {
        // Steady state for a constant input x.
        self.z[1] = self.b[2] * x - self.a[1] * x;
        self.z[0] = self.b[1] * x - self.a[0] * x + self.z[1];
    }

    fn run(&mut self, x: f64) -> f64 {
        let y = self.b[0] * x + self.z[0];
        self.z[0] = self.b[1] * x - self.a[0] * y + self.z[1];
        self.z[1] = self.b[2] * x - self.a[1] * y;
        y
    }
}

struct TriadState {
    m: Matrix3<f64>,
    sigma: f64,
    flicker: Vec<[f64; 3]>,
    flicker_coef: Vec<(f64, f64)>,
    walk: [f64; 3],
    walk_step: f64,
    turn_on: Vector3<f64>,
    lp: Option<[Biquad; 3]>,
}

impl TriadState {
    fn new(e: &TriadErrors, lowpass_hz: f64, rng: &mut ChaCha8Rng) -> Self {
        let dt = 1.0 / OUTPUT_RATE_HZ;
        let unit = flicker_unit_variance();
        let s = e.bias_instability * unit.sqrt();
        let coef: Vec<(f64, f64)> = flicker_taus()
            .iter()
            .map(|&tc| {
                let phi = (-dt / tc).exp();
                (phi, s * (1.0 - phi * phi).sqrt())
            })
            .collect();
        // Start each Gauss–Markov term in its stationary distribution.
        let flicker = (0..coef.len())
            .map(|_| {
                let mut v = [0.0; 3];
                for x in &mut v {
                    let z: f64 = StandardNormal.sample(rng);
                    *x = s * z;
                }
                v
            })
            .collect();
        let lp = (lowpass_hz > 0.0).then(|| [Biquad::lowpass(lowpass_hz, INTERNAL_RATE_HZ); 3]);
        Self {
            m: e.matrix(),
            sigma: e.noise_density * INTERNAL_RATE_HZ.sqrt(),
            flicker,
            flicker_coef: coef,
            walk: [0.0; 3],
            walk_step: e.bias_random_walk * dt.sqrt(),
            turn_on: Vector3::from(e.turn_on_bias),
            lp,
        }
    }

    fn internal(
        &mut self,
        x: Vector3<f64>,
        rng: &mut ChaCha8Rng,
        primed: &mut bool,
    ) -> Vector3<f64> {
        let mut y = self.m * x;
        if self.sigma > 0.0 {
            for i in 0..3 {
                let z: f64 = StandardNormal.sample(rng);
                y[i] += self.sigma * z;
            }
        }
        if let Some(lp) = &mut self.lp {
            if !*primed {
                for i in 0..3 {
                    lp[i].prime(y[i]);
                }
            }
            for i in 0..3 {
                y[i] = lp[i].run(y[i]);
            }
        }
        *primed = true;
        y
    }

    fn bias(&mut self, rng: &mut ChaCha8Rng) -> Vector3<f64> {
        let mut b = self.turn_on;
        for (st, &(phi, q)) in self.flicker.iter_mut().zip(&self.flicker_coef) {
            for i in 0..3 {
                let z: f64 = StandardNormal.sample(rng);
                st[i] = phi * st[i] + q * z;
                b[i] += st[i];
            }
        }
        for i in 0..3 {
            if self.walk_step > 0.0 {
                let z: f64 = StandardNormal.sample(rng);
                self.walk[i] += self.walk_step * z;
            }
            b[i] += self.walk[i];
        }
        b
    }
}

/// One delivered IMU sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuOutput {
    /// Phone-clock timestamp, ns since the Unix epoch.
    pub t_ns: u64,
    /// Sequence number (counts dropped samples too).
    pub seq: u64,
    pub acc: Vector3<f64>,
    pub gyr: Vector3<f64>,
    /// The true time of the sample, s since the start of the run.
    pub true_time_s: f64,
}

/// The running error model.
pub struct ImuModel {
    pub params: ImuParams,
    acc: TriadState,
    gyr: TriadState,
    primed_a: bool,
    primed_g: bool,
    rng: ChaCha8Rng,
    k: u64,
    seq: u64,
    t0_ns: u64,
    last_t_ns: u64,
    brush_phase: f64,
    fan_phase: f64,
    wander: f64,
    /// Vibration direction mixing: phone ← base, to shape the anisotropy in robot axes.
    base_from_phone: Rotation3<f64>,
    vib_phases: [f64; 6],
    pub dropped: u64,
    /// Internal samples per delivered sample (8 at 50 Hz; [`Self::with_rate`]).
    every: u64,
    /// The bias drawn at the last 50 Hz sample, held for the samples between.
    held_bias: Option<(Vector3<f64>, Vector3<f64>)>,
}

impl ImuModel {
    /// A model starting at `t0_ns` (phone clock at true time 0).
    pub fn new(
        params: ImuParams,
        base_from_phone: Rotation3<f64>,
        t0_ns: u64,
        mut rng: ChaCha8Rng,
    ) -> Self {
        let acc = TriadState::new(&params.acc, params.lowpass_hz, &mut rng);
        let gyr = TriadState::new(&params.gyro, params.lowpass_hz, &mut rng);
        let mut vib_phases = [0.0; 6];
        for p in &mut vib_phases {
            *p = rng.random_range(0.0..std::f64::consts::TAU);
        }
        Self {
            params,
            acc,
            gyr,
            primed_a: false,
            primed_g: false,
            rng,
            k: 0,
            seq: 0,
            t0_ns,
            last_t_ns: 0,
            brush_phase: 0.0,
            fan_phase: 0.0,
            wander: 0.0,
            base_from_phone,
            vib_phases,
            dropped: 0,
            every: DECIMATION,
            held_bias: None,
        }
    }

    /// Delivers `hz` (50, 100, 200 or 400) instead of 50 Hz. The random draws stay those of
    /// the 50 Hz model (bias, jitter and drops are drawn at every 8th internal sample only), so
    /// the 50 Hz samples of a seed are exactly every 8th sample of its 400 Hz run; the samples
    /// between carry the bias of the previous 50 Hz sample (the turn-on bias before the first),
    /// no jitter, and are never dropped.
    pub fn with_rate(mut self, hz: u32) -> Self {
        self.every = (INTERNAL_RATE_HZ as u64 / u64::from(hz.max(1))).clamp(1, DECIMATION);
        self
    }

    /// Feeds one internal-rate ideal reading (phone frame) taken at true time `t_s`; returns a
    /// delivered sample every [`DECIMATION`] calls unless it was dropped.
    pub fn push(
        &mut self,
        t_s: f64,
        f: Vector3<f64>,
        w: Vector3<f64>,
        motors_on: bool,
    ) -> Option<ImuOutput> {
        let dt = 1.0 / INTERNAL_RATE_HZ;
        let vp = &self.params.vibration;
        let (mut f, mut w) = (f, w);
        if motors_on && (vp.brush_acc_mps2 > 0.0 || vp.fan_acc_mps2 > 0.0 || vp.gyro_rps > 0.0) {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            self.wander += -self.wander * dt / 2.0 + vp.speed_wander * (dt).sqrt() * z;
            let scale = 1.0 + self.wander;
            self.brush_phase = (self.brush_phase
                + std::f64::consts::TAU * vp.brush_hz * scale * dt)
                .rem_euclid(std::f64::consts::TAU);
            self.fan_phase = (self.fan_phase + std::f64::consts::TAU * vp.fan_hz * scale * dt)
                .rem_euclid(std::f64::consts::TAU);
            let ph = &self.vib_phases;
            let (b1, b2, fan) = (self.brush_phase, 2.0 * self.brush_phase, self.fan_phase);
            let tone = |amp: f64, k: usize| {
                amp * ((b1 + ph[k]).sin() + 0.4 * (b2 + ph[(k + 1) % 6]).sin())
            };
            let ratio = [1.0, vp.lateral_ratio, vp.vertical_ratio];
            let mut acc_b = Vector3::zeros();
            let mut gyr_b = Vector3::zeros();
            for i in 0..3 {
                acc_b[i] = ratio[i]
                    * (tone(vp.brush_acc_mps2, i) + vp.fan_acc_mps2 * (fan + ph[i + 3]).sin());
                // Rocking about the lateral axis is the strongest rotational mode.
                let rr = [0.5, 1.0, 0.3][i];
                gyr_b[i] =
                    rr * vp.gyro_rps * ((b1 + ph[(i + 2) % 6]).sin() + 0.3 * (fan + ph[i]).sin());
            }
            let pb = self.base_from_phone.inverse();
            f += pb * acc_b;
            w += pb * gyr_b;
        }
        w += f * self.params.gyro_g_sensitivity;
        let fa = self.acc.internal(f, &mut self.rng, &mut self.primed_a);
        let fg = self.gyr.internal(w, &mut self.rng, &mut self.primed_g);
        self.k += 1;
        if !self.k.is_multiple_of(DECIMATION) {
            if !self.k.is_multiple_of(self.every) {
                return None;
            }
            // A sample between two 50 Hz ones (rates above 50 Hz): no draws.
            let (ba, bg) = self.held_bias.unwrap_or((self.acc.turn_on, self.gyr.turn_on));
            let seq = self.seq;
            self.seq += 1;
            let phone_s = t_s * (1.0 + self.params.clock_ppm * 1e-6);
            let mut t_ns = self.t0_ns.saturating_add_signed((phone_s * 1e9).round() as i64);
            if t_ns <= self.last_t_ns {
                t_ns = self.last_t_ns + 1;
            }
            self.last_t_ns = t_ns;
            return Some(ImuOutput { t_ns, seq, acc: fa + ba, gyr: fg + bg, true_time_s: t_s });
        }
        let ba = self.acc.bias(&mut self.rng);
        let mut bg = self.gyr.bias(&mut self.rng);
        if let Some(w) = &self.params.gyro_warmup {
            bg += self.base_from_phone.inverse() * Vector3::z() * w.at(t_s);
        }
        self.held_bias = Some((ba, bg));
        let seq = self.seq;
        self.seq += 1;
        let drop = self.params.drop_probability > 0.0
            && self.rng.random::<f64>() < self.params.drop_probability;
        let jit: f64 = if self.params.jitter_s > 0.0 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            z.clamp(-3.0, 3.0) * self.params.jitter_s
        } else {
            0.0
        };
        if drop {
            self.dropped += 1;
            return None;
        }
        let phone_s = t_s * (1.0 + self.params.clock_ppm * 1e-6) + jit;
        let mut t_ns = self.t0_ns.saturating_add_signed((phone_s * 1e9).round() as i64);
        if t_ns <= self.last_t_ns {
            t_ns = self.last_t_ns + 1;
        }
        self.last_t_ns = t_ns;
        Some(ImuOutput { t_ns, seq, acc: fa + ba, gyr: fg + bg, true_time_s: t_s })
    }

    /// The phone-clock timestamp of true time `t_s` (no jitter), ns.
    pub fn phone_time_ns(&self, t_s: f64) -> u64 {
        let phone_s = t_s * (1.0 + self.params.clock_ppm * 1e-6);
        self.t0_ns.saturating_add_signed((phone_s * 1e9).round() as i64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn lowpass_has_unit_dc_gain_and_attenuates() {
        let mut f = Biquad::lowpass(20.0, 400.0);
        let mut y = 0.0;
        for _ in 0..2000 {
            y = f.run(1.0);
        }
        assert!((y - 1.0).abs() < 1e-9);
        let mut f = Biquad::lowpass(20.0, 400.0);
        let mut peak: f64 = 0.0;
        for k in 0..4000 {
            let y = f.run((std::f64::consts::TAU * 150.0 * k as f64 / 400.0).sin());
            if k > 2000 {
                peak = peak.max(y.abs());
            }
        }
        assert!(peak < 0.03, "{peak}");
    }

    #[test]
    fn flicker_floor_is_flat() {
        let e = TriadErrors { bias_instability: 1.0, ..TriadErrors::perfect() };
        for tau in [2.0, 8.0, 32.0, 128.0, 256.0] {
            let a = model_adev(&e, tau);
            assert!((a / FLICKER_FLOOR - 1.0).abs() < 0.12, "tau {tau}: {a}");
        }
    }

    #[test]
    fn drawn_ranges() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100 {
            let p = ImuParams::draw(&mut rng);
            let ug = p.acc.noise_density / UG;
            assert!((150.0..400.0).contains(&ug));
            let g = p.gyro.noise_density / DEG;
            assert!((0.007..0.014).contains(&g));
        }
    }

    #[test]
    fn a_gyro_warm_up_turns_the_heading_by_its_integral_about_the_robots_vertical() {
        use rand::SeedableRng;
        let warm = GyroWarmUp { yaw_rate_rps: (1.2f64 / 60.0).to_radians(), tau_s: 300.0 };
        let params = ImuParams { gyro_warmup: Some(warm), ..ImuParams::perfect() };
        let base_from_phone = Rotation3::from_euler_angles(0.3, -1.2, 0.7);
        let mut m = ImuModel::new(params, base_from_phone, 0, ChaCha8Rng::seed_from_u64(1));
        let (mut yaw, mut last) = (0.0, 0.0);
        let minutes = 20.0;
        let n = (minutes * 60.0 * INTERNAL_RATE_HZ) as usize;
        for k in 1..=n {
            let t = k as f64 / INTERNAL_RATE_HZ;
            if let Some(s) = m.push(t, Vector3::zeros(), Vector3::zeros(), false) {
                yaw += (base_from_phone * s.gyr).z * (t - last);
                last = t;
            }
        }
        // ∫ b (1 − e^(−t/τ)) dt = b (T − τ (1 − e^(−T/τ))), closed form.
        let t_end = minutes * 60.0;
        let expected =
            warm.yaw_rate_rps * (t_end - warm.tau_s * (1.0 - (-t_end / warm.tau_s).exp()));
        assert!((yaw - expected).abs() < 1e-3 * expected.abs(), "{yaw} against {expected}");
        // 1.2°/min settled: about 19° in 20 minutes, the drift of runs recorded by other means.
        assert!((18.0..20.0).contains(&expected.to_degrees()), "{}", expected.to_degrees());
    }
}
