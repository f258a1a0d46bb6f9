//! The heading-agnostic coordinate frame (HACF) and the preprocessing step built on it.
//!
//! Why: the velocity network (paper, section III-B) must not care how the phone is strapped to
//! the robot or where the robot was pointing when it left the dock. So both IMU signals are
//! rotated into a frame whose z axis is vertical and whose x and y axes stay fixed for the whole
//! run. Every later stage (network, RAE, Kalman filter) and the dataset exporter see only HACF
//! data; [`Preprocessor`] is the one place that produces it.
//!
//! # Definition
//!
//! Let `q_t` be the 6D VQF orientation at sample `t` (rotates phone-frame vectors into the 6D
//! earth frame, z up; see [`crate::orientation`]). The HACF is that earth frame turned about z
//! by a constant angle `-ψ0`:
//!
//! ```text
//! q_hacf,t = Rz(-ψ0) ⊗ q_t          v_hacf = q_hacf,t · v_phone
//! ```
//!
//! * **z** points up (against gravity): at rest the HACF acceleration is `(0, 0, +9.81)` m/s².
//! * **x** is the horizontal projection of the *reference phone axis* at the first sample, i.e.
//!   `ψ0 = atan2(a_y, a_x)` with `a = q_0 · axis`. The reference axis is
//!   [`HacfConfig::heading_axis`] (default `-z`, the rear camera's viewing direction, which is
//!   horizontal for a phone standing in portrait or landscape) unless its horizontal projection
//!   is shorter than [`HacfConfig::min_horizontal`] (the axis is within `acos(min_horizontal)`
//!   of vertical, e.g. a phone lying flat), in which case [`HacfConfig::fallback_axis`] is used
//!   (default `+y`, the top edge). The two axes must be perpendicular and
//!   `min_horizontal <= 1/√2`, which guarantees that at least one of them qualifies in every
//!   attitude: portrait, landscape, upside down, face up or down, tilted.
//! * **y** = z × x (right-handed; left of x).
//!
//! `ψ0` is fixed by the first sample and never changes; x and y then follow the filter's earth
//! frame, which only drifts with residual gyro error. Since a different mount changes `ψ0` by a
//! constant, two phones on the same robot give the same HACF signals up to one constant yaw
//! rotation, which is exactly what the rotation-augmented ensemble is built to absorb.
//!
//! The gyroscope is bias-corrected with VQF's estimate before rotation by default
//! ([`PreprocessConfig::subtract_gyro_bias`]).

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::orientation::{ConfigError, OrientationError, OrientationFilter, VqfParams};

/// A signed axis of the phone's own frame (Android/iOS device frame: x right, y up along the
/// screen in portrait, z out of the screen).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PhoneAxis {
    /// +x (right edge in portrait).
    #[serde(rename = "+x")]
    PosX,
    /// -x.
    #[serde(rename = "-x")]
    NegX,
    /// +y (top edge in portrait).
    #[serde(rename = "+y")]
    PosY,
    /// -y.
    #[serde(rename = "-y")]
    NegY,
    /// +z (out of the screen).
    #[serde(rename = "+z")]
    PosZ,
    /// -z (out of the back: the rear camera's viewing direction).
    #[serde(rename = "-z")]
    NegZ,
}

impl PhoneAxis {
    /// The axis as a unit vector in the phone frame.
    pub fn vector(self) -> Vector3<f64> {
        match self {
            PhoneAxis::PosX => Vector3::x(),
            PhoneAxis::NegX => -Vector3::x(),
            PhoneAxis::PosY => Vector3::y(),
            PhoneAxis::NegY => -Vector3::y(),
            PhoneAxis::PosZ => Vector3::z(),
            PhoneAxis::NegZ => -Vector3::z(),
        }
    }
}

/// How the HACF's fixed heading is chosen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HacfConfig {
    /// Phone axis whose initial horizontal direction becomes the HACF x axis. Default `-z`.
    pub heading_axis: PhoneAxis,
    /// Used instead when `heading_axis` is too close to vertical. Must be perpendicular to
    /// `heading_axis`. Default `+y`.
    pub fallback_axis: PhoneAxis,
    /// Minimum length of the reference axis' horizontal projection (0 < value <= 1/√2).
    /// Default 0.5: the heading axis is used while it is at least 30° away from vertical.
    pub min_horizontal: f64,
}

impl Default for HacfConfig {
    fn default() -> Self {
        Self { heading_axis: PhoneAxis::NegZ, fallback_axis: PhoneAxis::PosY, min_horizontal: 0.5 }
    }
}

/// An unusable HACF configuration.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum HacfConfigError {
    /// `heading_axis` and `fallback_axis` are not perpendicular.
    #[error(
        "hacf.fallback_axis {fallback:?} must be perpendicular to hacf.heading_axis {heading:?}"
    )]
    AxesNotPerpendicular {
        /// Configured heading axis.
        heading: PhoneAxis,
        /// Configured fallback axis.
        fallback: PhoneAxis,
    },
    /// `min_horizontal` outside (0, 1/√2].
    #[error("hacf.min_horizontal = {0}: expected a number in (0, 0.7071]")]
    MinHorizontal(f64),
}

impl HacfConfig {
    /// Checks the axes and the threshold.
    pub fn validate(&self) -> Result<(), HacfConfigError> {
        if self.heading_axis.vector().dot(&self.fallback_axis.vector()) != 0.0 {
            return Err(HacfConfigError::AxesNotPerpendicular {
                heading: self.heading_axis,
                fallback: self.fallback_axis,
            });
        }
        let t = self.min_horizontal;
        if !(t.is_finite() && t > 0.0 && t <= std::f64::consts::FRAC_1_SQRT_2) {
            return Err(HacfConfigError::MinHorizontal(t));
        }
        Ok(())
    }

    /// The initial heading `ψ0` (rad) for the first orientation `q0`, and the axis that defined
    /// it (see the module docs).
    pub fn initial_heading(&self, q0: &UnitQuaternion<f64>) -> (f64, PhoneAxis) {
        let primary = q0 * self.heading_axis.vector();
        if primary.xy().norm() >= self.min_horizontal {
            return (primary.y.atan2(primary.x), self.heading_axis);
        }
        let fallback = q0 * self.fallback_axis.vector();
        (fallback.y.atan2(fallback.x), self.fallback_axis)
    }
}

/// Streaming HACF transform: fixes its heading on the first orientation it sees.
#[derive(Debug, Clone)]
pub struct HacfTransform {
    config: HacfConfig,
    /// `Rz(-ψ0)` and the axis that set it, once known.
    fixed: Option<(UnitQuaternion<f64>, f64, PhoneAxis)>,
}

impl HacfTransform {
    /// A transform whose heading is not fixed yet.
    pub fn new(config: HacfConfig) -> Result<Self, HacfConfigError> {
        config.validate()?;
        Ok(Self { config, fixed: None })
    }

    /// A transform with a known initial heading `ψ0` (rad), e.g. to continue a run.
    pub fn with_heading(
        config: HacfConfig,
        psi0: f64,
        axis: PhoneAxis,
    ) -> Result<Self, HacfConfigError> {
        config.validate()?;
        Ok(Self { config, fixed: Some((yaw_removal(psi0), psi0, axis)) })
    }

    /// The configuration in use.
    pub fn config(&self) -> &HacfConfig {
        &self.config
    }

    /// `ψ0` in rad and the phone axis that defined it; `None` before the first sample.
    pub fn initial_heading(&self) -> Option<(f64, PhoneAxis)> {
        self.fixed.map(|(_, psi0, axis)| (psi0, axis))
    }

    /// Forgets the heading; the next orientation fixes a new one.
    pub fn reset(&mut self) {
        self.fixed = None;
    }

    /// The rotation phone → HACF for orientation `quat` (fixing `ψ0` if this is the first).
    pub fn rotation(&mut self, quat: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
        let rz = match self.fixed {
            Some((rz, _, _)) => rz,
            None => {
                let (psi0, axis) = self.config.initial_heading(quat);
                let rz = yaw_removal(psi0);
                tracing::debug!(psi0_rad = psi0, ?axis, "HACF heading fixed");
                self.fixed = Some((rz, psi0, axis));
                rz
            }
        };
        rz * quat
    }

    /// Rotates one phone-frame `acc` and `gyr` into the HACF; returns `(acc, gyr, q_hacf)`.
    pub fn apply(
        &mut self,
        quat: &UnitQuaternion<f64>,
        acc: &Vector3<f64>,
        gyr: &Vector3<f64>,
    ) -> (Vector3<f64>, Vector3<f64>, UnitQuaternion<f64>) {
        let q = self.rotation(quat);
        (q * acc, q * gyr, q)
    }

    /// Batch form of [`apply`](Self::apply) over slices of equal length (a length mismatch is
    /// an error and nothing is applied); returns `(acc, gyr)` per sample.
    pub fn apply_batch(
        &mut self,
        quats: &[UnitQuaternion<f64>],
        acc: &[Vector3<f64>],
        gyr: &[Vector3<f64>],
    ) -> Result<Vec<AccGyr>, PreprocessError> {
        if quats.len() != acc.len() || acc.len() != gyr.len() {
            return Err(PreprocessError::LengthMismatch {
                t_ns: quats.len(),
                acc: acc.len(),
                gyr: gyr.len(),
            });
        }
        Ok(quats
            .iter()
            .zip(acc)
            .zip(gyr)
            .map(|((q, a), g)| {
                let (a, g, _) = self.apply(q, a, g);
                (a, g)
            })
            .collect())
    }
}

/// An `(acc, gyr)` pair in the HACF.
pub type AccGyr = (Vector3<f64>, Vector3<f64>);

fn yaw_removal(psi0: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -psi0)
}

/// Orientation + HACF settings: one `[odometry.preprocess]`-style table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessConfig {
    /// The 6D VQF.
    pub orientation: VqfParams,
    /// The HACF heading choice.
    pub hacf: HacfConfig,
    /// Subtract VQF's gyro bias estimate before rotating the gyroscope. Default true.
    pub subtract_gyro_bias: bool,
    /// A gap between timestamps longer than this many sample periods is logged as a warning
    /// (VQF assumes a uniform rate; the stream is processed anyway). Default 1.5.
    pub gap_warn_periods: f64,
}

impl Default for PreprocessConfig {
    fn default() -> Self {
        Self {
            orientation: VqfParams::default(),
            hacf: HacfConfig::default(),
            subtract_gyro_bias: true,
            gap_warn_periods: 1.5,
        }
    }
}

/// Why a configuration or a sample was rejected by the [`Preprocessor`].
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PreprocessError {
    /// Invalid `orientation` settings.
    #[error(transparent)]
    Orientation(#[from] ConfigError),
    /// Invalid `hacf` settings.
    #[error(transparent)]
    Hacf(#[from] HacfConfigError),
    /// `gap_warn_periods` not a finite number >= 1.
    #[error("gap_warn_periods = {0}: expected a finite number >= 1")]
    GapWarnPeriods(f64),
    /// A sample was rejected by the orientation filter (non-finite). State unchanged.
    #[error("sample at t_ns {t_ns}: {source}")]
    Sample {
        /// Timestamp of the rejected sample.
        t_ns: u64,
        /// Why.
        #[source]
        source: OrientationError,
    },
    /// Timestamps must increase strictly. The sample was rejected, state unchanged.
    #[error(
        "sample at t_ns {t_ns} is not after the previous sample at t_ns {previous_t_ns}: rejected"
    )]
    NotIncreasing {
        /// Timestamp of the rejected sample.
        t_ns: u64,
        /// Timestamp of the last accepted sample.
        previous_t_ns: u64,
    },
    /// Batch input: slices of different length. Nothing was applied.
    #[error("batch input: {t_ns} timestamps, {acc} acc samples, {gyr} gyr samples")]
    LengthMismatch {
        /// Timestamps (or quaternions) given.
        t_ns: usize,
        /// Accelerometer samples given.
        acc: usize,
        /// Gyroscope samples given.
        gyr: usize,
    },
    /// Batch input: sample `index` was rejected; the samples before it stay applied.
    #[error("batch sample {index}: {source}")]
    InBatch {
        /// Index into the batch slices.
        index: usize,
        /// Why.
        #[source]
        source: Box<PreprocessError>,
    },
}

/// One preprocessed sample: what every later stage sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HacfSample {
    /// Timestamp, ns since the Unix epoch (as given).
    pub t_ns: u64,
    /// Specific force in the HACF, m/s² (gravity included: about +9.81 on z at rest).
    pub acc: Vector3<f64>,
    /// Angular rate in the HACF, rad/s (bias-corrected unless configured otherwise).
    pub gyr: Vector3<f64>,
    /// Phone orientation in the HACF (rotates phone-frame vectors into the HACF).
    pub quat: UnitQuaternion<f64>,
    /// VQF rest detection.
    pub rest: bool,
    /// VQF's gyro-bias estimate about the vertical (the HACF's z), rad/s: it follows the gyro
    /// at rest and stays put while the robot drives (the accelerometer cannot observe it).
    pub yaw_rate_bias: f64,
}

/// The orientation filter and the HACF transform as one streaming step. The odometry stage and
/// the dataset exporter both use this type, so training data and inference see the same
/// preprocessing.
#[derive(Debug)]
pub struct Preprocessor {
    config: PreprocessConfig,
    filter: OrientationFilter,
    hacf: HacfTransform,
    last_t_ns: Option<u64>,
    gaps: u64,
}

impl Preprocessor {
    /// A preprocessor in its initial state; checks the whole configuration.
    pub fn new(config: PreprocessConfig) -> Result<Self, PreprocessError> {
        let g = config.gap_warn_periods;
        if !(g.is_finite() && g >= 1.0) {
            return Err(PreprocessError::GapWarnPeriods(g));
        }
        let filter = OrientationFilter::new(config.orientation.clone())?;
        let hacf = HacfTransform::new(config.hacf.clone())?;
        Ok(Self { config, filter, hacf, last_t_ns: None, gaps: 0 })
    }

    /// The configuration in use.
    pub fn config(&self) -> &PreprocessConfig {
        &self.config
    }

    /// The orientation filter (for its bias estimate and sample count).
    pub fn filter(&self) -> &OrientationFilter {
        &self.filter
    }

    /// The HACF transform (for its initial heading).
    pub fn hacf(&self) -> &HacfTransform {
        &self.hacf
    }

    /// Timestamp gaps longer than `gap_warn_periods` seen so far.
    pub fn gaps(&self) -> u64 {
        self.gaps
    }

    /// Back to the initial state; the next sample fixes a new heading.
    pub fn reset(&mut self) {
        self.filter.reset();
        self.hacf.reset();
        self.last_t_ns = None;
        self.gaps = 0;
    }

    /// Processes one raw phone-frame sample (`acc` m/s², `gyr` rad/s) taken at `t_ns`.
    ///
    /// Rejected (typed error, state unchanged): a non-finite component, or a timestamp not after
    /// the previous accepted one.
    pub fn push(
        &mut self,
        t_ns: u64,
        acc: Vector3<f64>,
        gyr: Vector3<f64>,
    ) -> Result<HacfSample, PreprocessError> {
        if let Some(previous_t_ns) = self.last_t_ns {
            if t_ns <= previous_t_ns {
                return Err(PreprocessError::NotIncreasing { t_ns, previous_t_ns });
            }
            let dt_s = (t_ns - previous_t_ns) as f64 * 1e-9;
            if dt_s * self.config.orientation.sample_rate_hz > self.config.gap_warn_periods {
                self.gaps += 1;
                tracing::debug!(t_ns, previous_t_ns, dt_s, "IMU timestamp gap");
            }
        }
        let o = self
            .filter
            .update(acc, gyr)
            .map_err(|source| PreprocessError::Sample { t_ns, source })?;
        self.last_t_ns = Some(t_ns);
        let gyr = if self.config.subtract_gyro_bias { gyr - o.bias } else { gyr };
        let yaw_rate_bias = (o.quat * o.bias).z;
        let (acc, gyr, quat) = self.hacf.apply(&o.quat, &acc, &gyr);
        Ok(HacfSample { t_ns, acc, gyr, quat, rest: o.rest, yaw_rate_bias })
    }

    /// Batch form of [`push`](Self::push); continues from the current state. Stops at the first
    /// rejected sample with [`PreprocessError::InBatch`].
    pub fn process_batch(
        &mut self,
        t_ns: &[u64],
        acc: &[Vector3<f64>],
        gyr: &[Vector3<f64>],
    ) -> Result<Vec<HacfSample>, PreprocessError> {
        if t_ns.len() != acc.len() || acc.len() != gyr.len() {
            return Err(PreprocessError::LengthMismatch {
                t_ns: t_ns.len(),
                acc: acc.len(),
                gyr: gyr.len(),
            });
        }
        let mut out = Vec::with_capacity(t_ns.len());
        for (index, ((t, a), g)) in t_ns.iter().zip(acc).zip(gyr).enumerate() {
            let s = self
                .push(*t, *a, *g)
                .map_err(|e| PreprocessError::InBatch { index, source: Box::new(e) })?;
            out.push(s);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn rot(axis: Vector3<f64>, deg: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), deg.to_radians())
    }

    /// Phone orientations in the world (z up): phone frame → world.
    fn attitudes() -> Vec<(&'static str, UnitQuaternion<f64>)> {
        vec![
            ("flat face up", UnitQuaternion::identity()),
            ("flat face down", rot(Vector3::x(), 180.0)),
            ("portrait upright, camera +x", rot(Vector3::z(), -90.0) * rot(Vector3::x(), 90.0)),
            ("portrait upside down", rot(Vector3::z(), 40.0) * rot(Vector3::x(), -90.0)),
            (
                "landscape",
                rot(Vector3::z(), 120.0) * rot(Vector3::x(), 90.0) * rot(Vector3::z(), 90.0),
            ),
            ("camera forward tilted 25° down", rot(Vector3::x(), 65.0)),
            ("nearly flat", rot(Vector3::new(1.0, 1.0, 0.0), 10.0)),
            ("axis exactly at threshold", rot(Vector3::x(), 30.0)),
        ]
    }

    #[test]
    fn heading_is_well_defined_in_every_attitude() {
        let cfg = HacfConfig::default();
        for (name, q) in attitudes() {
            let mut t = HacfTransform::new(cfg.clone()).expect("config");
            let qh = t.rotation(&q);
            let (_, axis) = t.initial_heading().expect("fixed");
            let a = qh * axis.vector();
            // the reference axis lies in the HACF x-z half plane with x > 0
            assert!(a.y.abs() < 1e-12, "{name}: {a:?}");
            assert!(a.x >= cfg.min_horizontal - 1e-12, "{name}: {a:?}");
            // yaw removal never tilts: every phone axis keeps its vertical component
            for v in [Vector3::x(), Vector3::y(), Vector3::z()] {
                assert!(((qh * v).z - (q * v).z).abs() < 1e-12, "{name}");
            }
            let expect = if (q * PhoneAxis::NegZ.vector()).xy().norm() >= 0.5 {
                PhoneAxis::NegZ
            } else {
                PhoneAxis::PosY
            };
            assert_eq!(axis, expect, "{name}");
        }
    }

    #[test]
    fn heading_is_well_defined_on_a_sweep_of_attitudes() {
        // every direction of the rotation axis on a grid, every angle: the chosen reference
        // axis is never closer to vertical than min_horizontal allows
        let cfg = HacfConfig::default();
        let mut count = 0;
        for i in 0..24 {
            for j in 0..12 {
                let (az, el) = (i as f64 * PI / 12.0, (j as f64 + 0.5) * PI / 12.0 - FRAC_PI_2);
                let axis = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                for k in 0..36 {
                    let q = rot(axis, k as f64 * 10.0);
                    let (psi, used) = cfg.initial_heading(&q);
                    let a = q * used.vector();
                    assert!(a.xy().norm() >= cfg.min_horizontal - 1e-12, "{axis:?} {k}");
                    assert!((a.y.atan2(a.x) - psi).abs() < 1e-12);
                    count += 1;
                }
            }
        }
        assert_eq!(count, 24 * 12 * 36);
    }

    #[test]
    fn flat_phone_uses_the_fallback_and_upright_phone_the_camera_axis() {
        let cfg = HacfConfig::default();
        assert_eq!(cfg.initial_heading(&UnitQuaternion::identity()).1, PhoneAxis::PosY);
        let (psi, axis) = cfg.initial_heading(&rot(Vector3::x(), 90.0));
        assert_eq!(axis, PhoneAxis::NegZ);
        // phone +z rotated by +90° about x points to -y, so -z points to +y: heading +90°
        assert!((psi - FRAC_PI_2).abs() < 1e-12, "{psi}");
    }

    #[test]
    fn heading_stays_fixed_after_the_first_sample() {
        let mut t = HacfTransform::new(HacfConfig::default()).expect("config");
        let q0 = rot(Vector3::x(), 90.0);
        t.rotation(&q0);
        let q1 = rot(Vector3::z(), 70.0) * q0;
        let qh = t.rotation(&q1);
        // a turn of 70° after the start shows up as 70° in the HACF
        let a = qh * PhoneAxis::NegZ.vector();
        assert!((a.y.atan2(a.x) - 70f64.to_radians()).abs() < 1e-12);
        let fixed = HacfTransform::with_heading(HacfConfig::default(), FRAC_PI_2, PhoneAxis::NegZ)
            .expect("config");
        assert_eq!(fixed.initial_heading(), Some((FRAC_PI_2, PhoneAxis::NegZ)));
        let _ = PI;
    }

    #[test]
    fn config_validation() {
        let bad = HacfConfig { fallback_axis: PhoneAxis::PosZ, ..HacfConfig::default() };
        assert!(matches!(bad.validate(), Err(HacfConfigError::AxesNotPerpendicular { .. })));
        for t in [0.0, 0.75, f64::NAN] {
            let bad = HacfConfig { min_horizontal: t, ..HacfConfig::default() };
            assert!(matches!(bad.validate(), Err(HacfConfigError::MinHorizontal(_))), "{t}");
        }
        let toml_like = r#"{"hacf": {"heading_axis": "+x", "fallback_axis": "-z"}}"#;
        let c: PreprocessConfig = serde_json::from_str(toml_like).expect("config");
        assert_eq!(c.hacf.heading_axis, PhoneAxis::PosX);
        assert!(Preprocessor::new(c).is_ok());
        assert!(serde_json::from_str::<PreprocessConfig>(r#"{"hacf": {"axis": "+x"}}"#).is_err());
        let c = PreprocessConfig { gap_warn_periods: 0.5, ..PreprocessConfig::default() };
        assert!(matches!(Preprocessor::new(c), Err(PreprocessError::GapWarnPeriods(_))));
    }

    #[test]
    fn preprocessor_rejects_bad_samples_and_keeps_state() {
        let mut p = Preprocessor::new(PreprocessConfig::default()).expect("config");
        let acc = Vector3::new(0.0, 9.81, 0.0);
        let gyr = Vector3::new(0.0, 0.1, 0.0); // turning about the vertical phone axis
        let mut t = 1_000_000_000u64;
        for _ in 0..10 {
            p.push(t, acc, gyr).expect("sample");
            t += 20_000_000;
        }
        let e = p.push(t - 20_000_000, acc, gyr).expect_err("repeated timestamp");
        assert!(matches!(e, PreprocessError::NotIncreasing { .. }));
        let e = p.push(t, Vector3::new(f64::NAN, 0.0, 0.0), gyr).expect_err("NaN");
        assert!(matches!(e, PreprocessError::Sample { .. }), "{e}");
        assert_eq!(p.filter().samples(), 10);
        // a gap is processed but counted
        let s = p.push(t + 100_000_000, acc, gyr).expect("after gap");
        assert_eq!(p.gaps(), 1);
        // upright phone: HACF z up
        assert!((s.acc - Vector3::new(0.0, 0.0, 9.81)).norm() < 1e-3, "{:?}", s.acc);
    }

    #[test]
    fn batch_equals_streaming() {
        let n = 300;
        let t: Vec<u64> = (0..n).map(|i| 5_000 + i as u64 * 20_000_000).collect();
        let acc: Vec<_> =
            (0..n).map(|i| Vector3::new(0.5 * (i as f64 * 0.1).sin(), 9.7, 0.3)).collect();
        let gyr: Vec<_> =
            (0..n).map(|i| Vector3::new(0.0, 0.8 * (i as f64 * 0.05).cos(), 0.02)).collect();
        let mut a = Preprocessor::new(PreprocessConfig::default()).expect("config");
        let mut b = Preprocessor::new(PreprocessConfig::default()).expect("config");
        let batch = a.process_batch(&t, &acc, &gyr).expect("batch");
        for i in 0..n {
            assert_eq!(batch[i], b.push(t[i], acc[i], gyr[i]).expect("sample"));
        }
        let mut bad_t = t.clone();
        bad_t[5] = bad_t[4];
        let mut c = Preprocessor::new(PreprocessConfig::default()).expect("config");
        assert!(matches!(
            c.process_batch(&bad_t, &acc, &gyr),
            Err(PreprocessError::InBatch { index: 5, .. })
        ));
        assert!(matches!(
            c.process_batch(&t[..2], &acc[..1], &gyr[..1]),
            Err(PreprocessError::LengthMismatch { .. })
        ));
    }
}
