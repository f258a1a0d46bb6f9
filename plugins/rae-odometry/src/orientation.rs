//! 6D orientation (accelerometer + gyroscope, no magnetometer) with VQF.
//!
//! Why VQF: the paper (section III-B, "Implementation Details") estimates the phone's orientation
//! with VQF (D. Laidig and T. Seel, "VQF: Highly Accurate IMU Orientation Estimation with Bias
//! Estimation and Magnetic Disturbance Rejection", Information Fusion 91, 2023). Everything the
//! network later sees is rotated with this orientation, so it has to match the authors'
//! implementation, not merely resemble it.
//!
//! Why a wrapper around `vqf-rs`: the crate is a line-by-line port of the authors' C++ code and
//! matches the reference PyPI `vqf` package sample by sample (the golden tests in
//! `tests/golden.rs` hold it to 0.05° and 1e-4 rad/s; the measured differences are at the level
//! of float rounding). Its API, though, is array based, panics on bad sample times and accepts
//! NaN silently (which would poison the filter state for good). This module adds:
//!
//! * [`VqfParams`]: every parameter the 6D filter uses, with the reference defaults, as a
//!   serde config (`deny_unknown_fields`) that is validated before it reaches the filter;
//! * [`OrientationFilter`]: a streaming filter over nalgebra types, one sample at a time, no
//!   look-ahead; a sample with a NaN or infinite component is rejected with
//!   [`OrientationError::NonFinite`] and leaves the state untouched;
//! * [`OrientationFilter::update_batch`]: the same over slices, for offline use.
//!
//! Conventions: `acc` is the specific force in the phone frame in m/s² (about +9.81 along the
//! axis that points up when at rest), `gyr` the angular rate in the phone frame in rad/s. The
//! output quaternion rotates phone-frame vectors into the filter's 6D earth frame: z up, heading
//! arbitrary but fixed by the first sample (it drifts only with the residual gyro error). Like
//! the reference, an all-zero accelerometer sample is treated as "no accelerometer reading":
//! only the gyroscope step runs.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Which input signal a problem refers to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Signal {
    /// Accelerometer (specific force, m/s²).
    Acc,
    /// Gyroscope (angular rate, rad/s).
    Gyr,
}

impl std::fmt::Display for Signal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Signal::Acc => "acc",
            Signal::Gyr => "gyr",
        })
    }
}

/// Parameters of the 6D VQF, named after the reference's (`tauAcc` → `tau_acc`, …), with the
/// reference's defaults ([`VqfParams::reference`]) except the two rest thresholds, which are
/// tighter for a phone on a robot: `rest_th_gyr` 0.5 °/s (reference 2.0) and `rest_th_acc`
/// 0.1 m/s² (reference 0.5). Why: the reference's thresholds are made for a body that is never
/// quite still (a hand, a human body). A robot driving straight or curving slowly at under 2 °/s
/// passes them, and the filter then takes the robot's turning for gyro bias — at rest its bias
/// estimate follows the gyro within seconds (`bias_sigma_rest`). On the held-out simulated runs
/// of the README's Table I this alone cut the heading error from 32° to 6° RMS (RTE-metric@1m
/// 3.29 → 1.20 m). A phone on a docked robot is far quieter than the new thresholds (noise
/// about 0.02 m/s² and 0.05 °/s). The magnetometer parameters are not exposed: they do not
/// affect the 6D output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VqfParams {
    /// Sampling rate of the (uniformly sampled) IMU stream in Hz. Default 50 Hz (the paper's).
    pub sample_rate_hz: f64,
    /// `tauAcc`: time constant of the accelerometer low-pass filter in s. Small values trust the
    /// accelerometer, large values the gyroscope. Default 3.0 s.
    pub tau_acc: f64,
    /// `motionBiasEstEnabled`: estimate the gyro bias while moving. Default true.
    pub motion_bias_est_enabled: bool,
    /// `restBiasEstEnabled`: detect rest and estimate the gyro bias at rest. Default true.
    /// When off, rest is never reported.
    pub rest_bias_est_enabled: bool,
    /// `biasSigmaInit`: initial bias uncertainty in °/s. Default 0.5.
    pub bias_sigma_init: f64,
    /// `biasForgettingTime`: time in s in which the bias uncertainty grows from 0 to 0.1 °/s.
    /// Default 100 s.
    pub bias_forgetting_time: f64,
    /// `biasClip`: bound on the bias estimate and on the disagreement used to update it, in °/s.
    /// Default 2.0.
    pub bias_clip: f64,
    /// `biasSigmaMotion`: standard deviation of the bias measurement in motion, in °/s.
    /// Default 0.1.
    pub bias_sigma_motion: f64,
    /// `biasVerticalForgettingFactor`: forgetting of the vertical bias component in motion
    /// (which the accelerometer cannot observe), relative to `bias_sigma_motion`. Default 1e-4.
    pub bias_vertical_forgetting_factor: f64,
    /// `biasSigmaRest`: standard deviation of the bias measurement at rest, in °/s. Default 0.03.
    pub bias_sigma_rest: f64,
    /// `restMinT`: time in s the thresholds must hold before rest is reported. Default 1.5 s.
    pub rest_min_t: f64,
    /// `restFilterTau`: time constant of the rest detection low-pass filters in s. Default 0.5 s.
    pub rest_filter_tau: f64,
    /// `restThGyr`: gyro deviation threshold for rest, in °/s. Default 0.5 (reference 2.0).
    pub rest_th_gyr: f64,
    /// `restThAcc`: accelerometer deviation threshold for rest, in m/s². Default 0.1 (reference
    /// 0.5).
    pub rest_th_acc: f64,
}

impl Default for VqfParams {
    fn default() -> Self {
        Self { rest_th_gyr: 0.5, rest_th_acc: 0.1, ..Self::reference() }
    }
}

impl VqfParams {
    /// The reference implementation's defaults (the golden tests' and the BROAD trials').
    pub fn reference() -> Self {
        Self {
            sample_rate_hz: 50.0,
            tau_acc: 3.0,
            motion_bias_est_enabled: true,
            rest_bias_est_enabled: true,
            bias_sigma_init: 0.5,
            bias_forgetting_time: 100.0,
            bias_clip: 2.0,
            bias_sigma_motion: 0.1,
            bias_vertical_forgetting_factor: 0.0001,
            bias_sigma_rest: 0.03,
            rest_min_t: 1.5,
            rest_filter_tau: 0.5,
            rest_th_gyr: 2.0,
            rest_th_acc: 0.5,
        }
    }
}

/// One invalid parameter value.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamProblem {
    /// Config field name (as in the TOML file).
    pub field: &'static str,
    /// The rejected value.
    pub value: f64,
    /// What would have been accepted.
    pub expected: &'static str,
}

impl std::fmt::Display for ParamProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} = {}: expected {}", self.field, self.value, self.expected)
    }
}

/// A configuration that cannot be used; lists every problem, not just the first.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("invalid orientation config: {}", .problems.iter().map(ToString::to_string).collect::<Vec<_>>().join("; "))]
pub struct ConfigError {
    /// All problems found.
    pub problems: Vec<ParamProblem>,
}

impl VqfParams {
    /// Sample period in seconds.
    pub fn sample_period_s(&self) -> f64 {
        1.0 / self.sample_rate_hz
    }

    /// Checks every value; the filter would panic or silently misbehave on these.
    pub fn validate(&self) -> Result<(), ConfigError> {
        const POSITIVE: &str = "a finite number > 0";
        let mut problems = Vec::new();
        let mut check = |field: &'static str, value: f64, ok: bool, expected: &'static str| {
            if !ok {
                problems.push(ParamProblem { field, value, expected });
            }
        };
        let pos = |v: f64| v.is_finite() && v > 0.0;
        check("sample_rate_hz", self.sample_rate_hz, pos(self.sample_rate_hz), POSITIVE);
        check("tau_acc", self.tau_acc, pos(self.tau_acc), POSITIVE);
        check("bias_sigma_init", self.bias_sigma_init, pos(self.bias_sigma_init), POSITIVE);
        check(
            "bias_forgetting_time",
            self.bias_forgetting_time,
            pos(self.bias_forgetting_time),
            POSITIVE,
        );
        check("bias_clip", self.bias_clip, pos(self.bias_clip), POSITIVE);
        check("bias_sigma_motion", self.bias_sigma_motion, pos(self.bias_sigma_motion), POSITIVE);
        check(
            "bias_vertical_forgetting_factor",
            self.bias_vertical_forgetting_factor,
            pos(self.bias_vertical_forgetting_factor),
            POSITIVE,
        );
        check("bias_sigma_rest", self.bias_sigma_rest, pos(self.bias_sigma_rest), POSITIVE);
        check(
            "rest_min_t",
            self.rest_min_t,
            self.rest_min_t.is_finite() && self.rest_min_t >= 0.0,
            "a finite number >= 0",
        );
        check("rest_filter_tau", self.rest_filter_tau, pos(self.rest_filter_tau), POSITIVE);
        check("rest_th_gyr", self.rest_th_gyr, pos(self.rest_th_gyr), POSITIVE);
        check("rest_th_acc", self.rest_th_acc, pos(self.rest_th_acc), POSITIVE);
        if problems.is_empty() { Ok(()) } else { Err(ConfigError { problems }) }
    }

    fn to_vqf(&self) -> vqf_rs::Params {
        vqf_rs::Params {
            tau_acc: self.tau_acc,
            motion_bias_est_enabled: self.motion_bias_est_enabled,
            rest_bias_est_enabled: self.rest_bias_est_enabled,
            bias_sigma_init: self.bias_sigma_init,
            bias_forgetting_time: self.bias_forgetting_time,
            bias_clip: self.bias_clip,
            bias_sigma_motion: self.bias_sigma_motion,
            bias_vertical_forgetting_factor: self.bias_vertical_forgetting_factor,
            bias_sigma_rest: self.bias_sigma_rest,
            rest_min_t: self.rest_min_t,
            rest_filter_tau: self.rest_filter_tau,
            rest_th_gyr: self.rest_th_gyr,
            rest_th_acc: self.rest_th_acc,
            // magnetometer parameters: reference defaults, unused in 6D
            ..vqf_rs::Params::default()
        }
    }
}

/// Rejected input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum OrientationError {
    /// A component is NaN or infinite. The sample was not applied; the filter state is as before.
    #[error("non-finite {signal} sample {value:?}: sample rejected, filter state unchanged")]
    NonFinite {
        /// The offending signal.
        signal: Signal,
        /// The rejected vector.
        value: [f64; 3],
    },
    /// Batch input: the slices differ in length. Nothing was applied.
    #[error("batch input: acc has {acc} samples but gyr has {gyr}")]
    LengthMismatch {
        /// Accelerometer samples given.
        acc: usize,
        /// Gyroscope samples given.
        gyr: usize,
    },
    /// Batch input: sample `index` was rejected; samples before it were applied.
    #[error("batch sample {index}: {source}")]
    InBatch {
        /// Index into the batch slices.
        index: usize,
        /// Why it was rejected.
        #[source]
        source: Box<OrientationError>,
    },
}

/// The filter's estimate after one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrientationOutput {
    /// 6D orientation: rotates phone-frame vectors into the 6D earth frame (z up).
    pub quat: UnitQuaternion<f64>,
    /// Gyro bias estimate in the phone frame, rad/s (subtract it from `gyr`).
    pub bias: Vector3<f64>,
    /// Rest detected (always false when rest bias estimation is off).
    pub rest: bool,
}

/// Streaming 6D VQF. Feed samples in time order at the configured rate.
pub struct OrientationFilter {
    params: VqfParams,
    vqf: vqf_rs::VQF,
    samples: u64,
}

impl std::fmt::Debug for OrientationFilter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OrientationFilter")
            .field("params", &self.params)
            .field("samples", &self.samples)
            .finish_non_exhaustive()
    }
}

fn check_finite(signal: Signal, v: &Vector3<f64>) -> Result<(), OrientationError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(OrientationError::NonFinite { signal, value: [v.x, v.y, v.z] })
    }
}

impl OrientationFilter {
    /// A filter in its initial state (identity orientation, zero bias).
    pub fn new(params: VqfParams) -> Result<Self, ConfigError> {
        params.validate()?;
        let vqf = vqf_rs::VQF::new(params.sample_period_s(), None, None, Some(params.to_vqf()));
        tracing::debug!(?params, "orientation filter created");
        Ok(Self { params, vqf, samples: 0 })
    }

    /// The parameters in use.
    pub fn params(&self) -> &VqfParams {
        &self.params
    }

    /// Samples accepted since creation or the last [`reset`](Self::reset).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// Back to the initial state (identity orientation, zero bias, no rest).
    pub fn reset(&mut self) {
        self.vqf.reset_state();
        self.samples = 0;
    }

    /// Applies one sample: `acc` in m/s², `gyr` in rad/s, both in the phone frame.
    ///
    /// A sample with a non-finite component is rejected and the state is left unchanged.
    pub fn update(
        &mut self,
        acc: Vector3<f64>,
        gyr: Vector3<f64>,
    ) -> Result<OrientationOutput, OrientationError> {
        check_finite(Signal::Acc, &acc)?;
        check_finite(Signal::Gyr, &gyr)?;
        self.vqf.update([gyr.x, gyr.y, gyr.z], [acc.x, acc.y, acc.z], None);
        self.samples += 1;
        Ok(self.output())
    }

    /// The current estimate (identity and zero bias before the first sample).
    pub fn output(&self) -> OrientationOutput {
        let q = self.vqf.quat_6d();
        let (bias, _sigma) = self.vqf.bias_estimate();
        OrientationOutput {
            quat: UnitQuaternion::from_quaternion(Quaternion::new(q.0, q.1, q.2, q.3)),
            bias: Vector3::new(bias[0], bias[1], bias[2]),
            rest: self.vqf.rest_detected(),
        }
    }

    /// The current gyro bias estimate's uncertainty (standard deviation, rad/s, worst direction).
    pub fn bias_sigma(&self) -> f64 {
        self.vqf.bias_estimate().1
    }

    /// Applies a batch of samples in order, one output per sample. The state carries over from
    /// earlier calls, so a batch can continue a stream. Stops at the first rejected sample with
    /// [`OrientationError::InBatch`]; the samples before it stay applied.
    pub fn update_batch(
        &mut self,
        acc: &[Vector3<f64>],
        gyr: &[Vector3<f64>],
    ) -> Result<Vec<OrientationOutput>, OrientationError> {
        if acc.len() != gyr.len() {
            return Err(OrientationError::LengthMismatch { acc: acc.len(), gyr: gyr.len() });
        }
        let mut out = Vec::with_capacity(acc.len());
        for (index, (a, g)) in acc.iter().zip(gyr).enumerate() {
            let o = self
                .update(*a, *g)
                .map_err(|e| OrientationError::InBatch { index, source: Box::new(e) })?;
            out.push(o);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reference_is_the_reference_defaults_and_the_default_differs_in_the_rest_thresholds() {
        let d = VqfParams::default();
        assert_eq!((d.rest_th_gyr, d.rest_th_acc), (0.5, 0.1));
        assert_eq!(VqfParams { rest_th_gyr: 2.0, rest_th_acc: 0.5, ..d }, VqfParams::reference());
        let p = VqfParams::reference();
        let r = vqf_rs::Params::default();
        assert_eq!(p.tau_acc, r.tau_acc);
        assert_eq!(p.motion_bias_est_enabled, r.motion_bias_est_enabled);
        assert_eq!(p.rest_bias_est_enabled, r.rest_bias_est_enabled);
        assert_eq!(p.bias_sigma_init, r.bias_sigma_init);
        assert_eq!(p.bias_forgetting_time, r.bias_forgetting_time);
        assert_eq!(p.bias_clip, r.bias_clip);
        assert_eq!(p.bias_sigma_motion, r.bias_sigma_motion);
        assert_eq!(p.bias_vertical_forgetting_factor, r.bias_vertical_forgetting_factor);
        assert_eq!(p.bias_sigma_rest, r.bias_sigma_rest);
        assert_eq!(p.rest_min_t, r.rest_min_t);
        assert_eq!(p.rest_filter_tau, r.rest_filter_tau);
        assert_eq!(p.rest_th_gyr, r.rest_th_gyr);
        assert_eq!(p.rest_th_acc, r.rest_th_acc);
        assert_eq!(p.sample_rate_hz, 50.0);
    }

    #[test]
    fn config_rejects_unknown_fields_and_lists_every_problem() {
        let err = serde_json::from_str::<VqfParams>(r#"{"tau_acc": 3.0, "tauAcc": 3.0}"#);
        assert!(err.is_err(), "unknown field accepted");
        let p: VqfParams = serde_json::from_str(r#"{"tau_acc": 1.5}"#).expect("partial config");
        assert_eq!(p.tau_acc, 1.5);
        assert_eq!(p.rest_th_acc, 0.1); // the missing keys: the defaults, not the reference

        let bad = VqfParams { sample_rate_hz: 0.0, tau_acc: f64::NAN, rest_th_gyr: -1.0, ..p };
        let e = OrientationFilter::new(bad).expect_err("invalid config accepted");
        let fields: Vec<_> = e.problems.iter().map(|p| p.field).collect();
        assert_eq!(fields, ["sample_rate_hz", "tau_acc", "rest_th_gyr"]);
        assert!(e.to_string().contains("tau_acc = NaN"), "{e}");
    }

    #[test]
    fn nan_sample_is_rejected_and_state_is_kept() {
        let mut f = OrientationFilter::new(VqfParams::default()).expect("config");
        let acc = Vector3::new(0.3, -0.2, 9.8);
        let gyr = Vector3::new(0.01, 0.02, 0.3);
        for _ in 0..100 {
            f.update(acc, gyr).expect("finite sample");
        }
        let before = f.output();
        let mut twin = OrientationFilter::new(VqfParams::default()).expect("config");
        for _ in 0..100 {
            twin.update(acc, gyr).expect("finite sample");
        }

        let e = f.update(Vector3::new(f64::NAN, 0.0, 9.8), gyr).expect_err("NaN accepted");
        assert!(matches!(e, OrientationError::NonFinite { signal: Signal::Acc, .. }));
        let e = f.update(acc, Vector3::new(0.0, f64::INFINITY, 0.0)).expect_err("inf accepted");
        assert!(matches!(e, OrientationError::NonFinite { signal: Signal::Gyr, .. }));
        assert_eq!(f.output(), before);
        assert_eq!(f.samples(), 100);

        // and the next good sample gives exactly what a filter that never saw the bad ones gives
        assert_eq!(f.update(acc, gyr).expect("finite"), twin.update(acc, gyr).expect("finite"));
    }

    #[test]
    fn batch_equals_streaming_and_reports_the_bad_index() {
        let n = 500;
        let acc: Vec<_> = (0..n)
            .map(|i| Vector3::new((i as f64 * 0.05).sin(), 0.2, 9.7 + 0.1 * (i as f64 * 0.1).cos()))
            .collect();
        let gyr: Vec<_> =
            (0..n).map(|i| Vector3::new(0.01, -0.02, (i as f64 * 0.02).sin())).collect();
        let mut a = OrientationFilter::new(VqfParams::default()).expect("config");
        let mut b = OrientationFilter::new(VqfParams::default()).expect("config");
        let batch = a.update_batch(&acc, &gyr).expect("batch");
        for (i, o) in batch.iter().enumerate() {
            assert_eq!(*o, b.update(acc[i], gyr[i]).expect("sample"));
        }

        let mut bad = acc.clone();
        bad[7].z = f64::NAN;
        let mut c = OrientationFilter::new(VqfParams::default()).expect("config");
        match c.update_batch(&bad, &gyr) {
            Err(OrientationError::InBatch { index: 7, .. }) => {}
            other => panic!("unexpected {other:?}"),
        }
        assert_eq!(c.samples(), 7);
        assert!(matches!(
            c.update_batch(&acc[..3], &gyr[..2]),
            Err(OrientationError::LengthMismatch { acc: 3, gyr: 2 })
        ));
    }

    #[test]
    fn at_rest_the_estimate_is_level_and_rest_is_detected() {
        let mut f = OrientationFilter::new(VqfParams::default()).expect("config");
        // phone tilted: gravity seen along a mixed axis
        let acc = Vector3::new(2.0, -3.0, 9.0).normalize() * 9.81;
        let bias = Vector3::new(0.01, -0.005, 0.008);
        let mut last = f.output();
        for _ in 0..(50 * 20) {
            last = f.update(acc, bias).expect("sample");
        }
        let up = last.quat * acc.normalize();
        assert!((up - Vector3::z()).norm() < 5e-4, "{up:?}");
        assert!(last.rest);
        assert!((last.bias - bias).norm() < 1e-4, "{:?}", last.bias);
    }
}
