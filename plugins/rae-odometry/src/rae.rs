//! The Rotation-Augmented Ensemble (paper, section III-C, eqs. 1–2).
//!
//! Why: a velocity network trained on one set of robots, mounts and floors meets another at run
//! time. Rotating the HACF window about gravity by θ_k should rotate the true velocity by θ_k;
//! asking the network the same question K times in K rotated frames, rotating each answer back
//! by -θ_k and taking the per-axis median averages out the directions the network is biased
//! in, with no test-time training.
//!
//! * Angles: by default `θ_k = 2πk/K` wrapped into [-π, π) (K = 1: θ = 0; K = 3: 0, ±120°;
//!   K = 5: 0, ±72°, ±144°) — uniform over [-π, π) and always including 0. K = 1 is exactly
//!   the RoNIN baseline. An explicit list (`angles_deg`) replaces them.
//! * All K rotated windows go through the network as **one batch**.
//! * Ensemble function: `median` (per axis, the paper's; even K averages the two middle values)
//!   or `mean`.
//! * Covariance: the sample covariance of the K answers about their mean (denominator
//!   `max(K−1, 1)`) plus `floor_mps²·I`. The floor (default 0.1 m/s, the order of a good
//!   network's velocity error) keeps K = 1 — and K members that happen to agree — from
//!   claiming certainty the network does not have.

use std::f64::consts::PI;
use std::path::Path;

use nalgebra::{Matrix2, Vector2};
use piggyback_proto::geometry::{rotate2, wrap_angle};
use serde::{Deserialize, Serialize};

use crate::network::{ModelFrame, NetworkError, VelocityNet, Window};

/// How the K answers are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum EnsembleFunction {
    /// Per-axis median (the paper's).
    #[default]
    Median,
    /// Per-axis mean.
    Mean,
}

/// `[odometry.ensemble]`: every field optional.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// Ensemble size K. Default 3 (the paper's main setting); 1 = RoNIN. When `angles_deg` is
    /// given, K is its length and `k` may be left out (if given it must match).
    pub k: Option<usize>,
    /// Explicit rotation angles in degrees; replaces the uniform spread.
    pub angles_deg: Option<Vec<f64>>,
    /// `median` (default) or `mean`.
    pub function: EnsembleFunction,
    /// Standard deviation floor of the velocity covariance, m/s. Default 0.1.
    pub floor_mps: f64,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self { k: None, angles_deg: None, function: EnsembleFunction::Median, floor_mps: 0.1 }
    }
}

/// Default ensemble size.
pub const DEFAULT_K: usize = 3;

/// An unusable ensemble configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EnsembleConfigError {
    /// K = 0, or an empty angle list.
    #[error("ensemble.k = 0: the ensemble needs at least one member (k = 1 is RoNIN)")]
    Empty,
    /// `k` and `angles_deg` disagree.
    #[error(
        "ensemble.k = {k} but ensemble.angles_deg has {angles} angles: drop `k` or make them agree"
    )]
    KMismatch {
        /// Configured K.
        k: usize,
        /// Angles given.
        angles: usize,
    },
    /// A non-finite angle.
    #[error("ensemble.angles_deg[{0}] is not a finite number")]
    BadAngle(usize),
    /// A negative or non-finite floor.
    #[error("ensemble.floor_mps = {0}: expected a finite number > 0")]
    BadFloor(f64),
    /// K above 64 (a batch that size is a configuration mistake).
    #[error("ensemble.k = {0}: at most 64 members")]
    TooMany(usize),
}

impl EnsembleConfig {
    /// RoNIN: K = 1, θ = 0.
    pub fn ronin() -> Self {
        Self { k: Some(1), ..Self::default() }
    }

    /// Uniform RAE with `k` members.
    pub fn with_k(k: usize) -> Self {
        Self { k: Some(k), ..Self::default() }
    }

    /// The rotation angles θ_k in rad, checked.
    pub fn angles(&self) -> Result<Vec<f64>, EnsembleConfigError> {
        if !(self.floor_mps.is_finite() && self.floor_mps > 0.0) {
            return Err(EnsembleConfigError::BadFloor(self.floor_mps));
        }
        let angles = match &self.angles_deg {
            Some(a) => {
                if let Some(k) = self.k
                    && k != a.len()
                {
                    return Err(EnsembleConfigError::KMismatch { k, angles: a.len() });
                }
                if let Some(i) = a.iter().position(|v| !v.is_finite()) {
                    return Err(EnsembleConfigError::BadAngle(i));
                }
                a.iter().map(|d| wrap_angle(d.to_radians())).collect()
            }
            None => uniform_angles(self.k.unwrap_or(DEFAULT_K)),
        };
        if angles.is_empty() {
            return Err(EnsembleConfigError::Empty);
        }
        if angles.len() > 64 {
            return Err(EnsembleConfigError::TooMany(angles.len()));
        }
        Ok(angles)
    }

    /// K after resolving `k` and `angles_deg`.
    pub fn size(&self) -> Result<usize, EnsembleConfigError> {
        self.angles().map(|a| a.len())
    }
}

/// `θ_k = 2πk/K` wrapped into [-π, π), k = 0..K.
pub fn uniform_angles(k: usize) -> Vec<f64> {
    (0..k).map(|i| wrap_angle(2.0 * PI * i as f64 / k as f64)).collect()
}

/// `Z(W | θ)`: rotates the acc and gyr xy channels of a window about z.
pub fn rotate_window(w: &Window, theta: f64) -> Window {
    let (s, c) = theta.sin_cos();
    let mut out = *w;
    for (x, y) in [(0usize, 1usize), (3, 4)] {
        for t in 0..w.0[x].len() {
            let (a, b) = (w.0[x][t] as f64, w.0[y][t] as f64);
            out.0[x][t] = (c * a - s * b) as f32;
            out.0[y][t] = (s * a + c * b) as f32;
        }
    }
    out
}

/// Combines the members with `f`.
pub fn combine(members: &[Vector2<f64>], f: EnsembleFunction) -> Vector2<f64> {
    if members.is_empty() {
        return Vector2::new(f64::NAN, f64::NAN);
    }
    match f {
        EnsembleFunction::Mean => {
            members.iter().fold(Vector2::zeros(), |a, v| a + v) / members.len() as f64
        }
        EnsembleFunction::Median => {
            let axis = |i: usize| {
                let mut v: Vec<f64> = members.iter().map(|m| m[i]).collect();
                v.sort_by(f64::total_cmp);
                let n = v.len();
                if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
            };
            Vector2::new(axis(0), axis(1))
        }
    }
}

/// The spread covariance of `members` plus `floor²·I` (see the module docs).
pub fn spread_covariance(members: &[Vector2<f64>], floor_mps: f64) -> Matrix2<f64> {
    let n = members.len();
    let floor = Matrix2::identity() * floor_mps * floor_mps;
    if n < 2 {
        return floor;
    }
    let mean = members.iter().fold(Vector2::zeros(), |a, v| a + v) / n as f64;
    let s = members.iter().fold(Matrix2::zeros(), |a, v| a + (v - mean) * (v - mean).transpose());
    s / (n - 1) as f64 + floor
}

/// One ensemble answer.
#[derive(Debug, Clone, PartialEq)]
pub struct RaeOutput {
    /// Combined velocity, m/s, in the window's (HACF) frame.
    pub velocity: Vector2<f64>,
    /// 2×2 covariance, (m/s)².
    pub covariance: Matrix2<f64>,
    /// The K rotated-back answers, in angle order.
    pub members: Vec<Vector2<f64>>,
}

/// Why the ensemble could not be built.
#[derive(Debug, thiserror::Error)]
pub enum RaeError {
    /// Bad `[ensemble]` settings.
    #[error(transparent)]
    Config(#[from] EnsembleConfigError),
    /// The network failed to load.
    #[error(transparent)]
    Network(#[from] NetworkError),
    /// A heading-frame model asked to run an ensemble.
    #[error(
        "velocity model {path} is a heading-frame model (piggyback.frame = \"heading\"): it is not \
         rotation-equivariant, so the ensemble cannot rotate its windows; set ensemble.k = 1 \
         (or use a model trained with --frame hacf)"
    )]
    HeadingEnsemble {
        /// The model file.
        path: std::path::PathBuf,
    },
    /// The network's batch differs from K.
    #[error("velocity model loaded with batch {batch} but the ensemble has K = {k} members")]
    BatchMismatch {
        /// Network batch.
        batch: usize,
        /// Ensemble size.
        k: usize,
    },
}

/// The network wrapped in the rotation-augmented ensemble.
#[derive(Debug)]
pub struct Rae {
    net: VelocityNet,
    angles: Vec<f64>,
    function: EnsembleFunction,
    floor_mps: f64,
}

impl Rae {
    /// Loads the model at `path` with batch K and wraps it.
    /// A heading-frame model with neither `k` nor `angles_deg` configured runs alone (K = 1)
    /// instead of the default K.
    pub fn load(path: impl AsRef<Path>, config: &EnsembleConfig) -> Result<Self, RaeError> {
        let k = config.size()?;
        let net = VelocityNet::load(path.as_ref(), k)?;
        if net.frame() == ModelFrame::Heading
            && k != 1
            && config.k.is_none()
            && config.angles_deg.is_none()
        {
            let alone = EnsembleConfig { k: Some(1), ..config.clone() };
            return Self::new(VelocityNet::load(path, 1)?, &alone);
        }
        Self::new(net, config)
    }

    /// Wraps an already loaded network (its batch must be K).
    pub fn new(net: VelocityNet, config: &EnsembleConfig) -> Result<Self, RaeError> {
        let angles = config.angles()?;
        if net.batch() != angles.len() {
            return Err(RaeError::BatchMismatch { batch: net.batch(), k: angles.len() });
        }
        if net.frame() == ModelFrame::Heading && (angles.len() != 1 || angles[0] != 0.0) {
            return Err(RaeError::HeadingEnsemble { path: net.path().to_path_buf() });
        }
        Ok(Self { net, angles, function: config.function, floor_mps: config.floor_mps })
    }

    /// θ_k in rad.
    pub fn angles(&self) -> &[f64] {
        &self.angles
    }

    /// K.
    pub fn k(&self) -> usize {
        self.angles.len()
    }

    /// The network.
    pub fn network(&self) -> &VelocityNet {
        &self.net
    }

    /// Eq. 1–2: rotate, predict (one batch), rotate back, combine; plus the spread covariance.
    /// `window` is in the HACF and so is the answer; `heading` (rad) is the phone's HACF
    /// heading at the window's newest sample, used only by a [`ModelFrame::Heading`] model
    /// (its window is turned by −heading on the way in and its answer by +heading on the way
    /// out, as `training/dataset.py` builds that frame).
    pub fn estimate(&self, window: &Window, heading: f64) -> Result<RaeOutput, NetworkError> {
        let offset = match self.net.frame() {
            ModelFrame::Hacf => 0.0,
            ModelFrame::Heading => -heading,
        };
        let batch: Vec<Window> =
            self.angles.iter().map(|&th| rotate_window(window, th + offset)).collect();
        let raw = self.net.predict(&batch)?;
        let members: Vec<Vector2<f64>> =
            raw.iter().zip(&self.angles).map(|(v, &th)| rotate2(v, -(th + offset))).collect();
        Ok(RaeOutput {
            velocity: combine(&members, self.function),
            covariance: spread_covariance(&members, self.floor_mps),
            members,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network::{CHANNELS, WINDOW, toy};

    fn window(seed: f32) -> Window {
        let mut w = Window::default();
        for c in 0..CHANNELS {
            for t in 0..WINDOW {
                w.0[c][t] =
                    ((c as f32 + 1.0) * 0.3 + seed * (t as f32 * 0.1 + c as f32).sin()) * 0.5;
            }
        }
        w
    }

    fn rae(bytes: &[u8], cfg: &EnsembleConfig) -> Rae {
        let k = cfg.size().unwrap();
        Rae::new(VelocityNet::from_bytes(bytes, k).unwrap(), cfg).unwrap()
    }

    #[test]
    fn angles() {
        assert_eq!(uniform_angles(1), vec![0.0]);
        let a = uniform_angles(3);
        assert!((a[1] - 2.0 * PI / 3.0).abs() < 1e-12 && (a[2] + 2.0 * PI / 3.0).abs() < 1e-12);
        for k in 1..9 {
            assert!(uniform_angles(k).iter().all(|t| (-PI..PI).contains(t)));
        }
        let c = EnsembleConfig { angles_deg: Some(vec![0.0, 90.0, 180.0]), ..Default::default() };
        let a = c.angles().unwrap();
        assert!((a[1] - PI / 2.0).abs() < 1e-12 && (a[2] + PI).abs() < 1e-12);
        let bad = EnsembleConfig { k: Some(2), ..c.clone() };
        assert_eq!(bad.angles(), Err(EnsembleConfigError::KMismatch { k: 2, angles: 3 }));
        assert_eq!(EnsembleConfig::with_k(0).angles(), Err(EnsembleConfigError::Empty));
        assert!(matches!(
            EnsembleConfig { floor_mps: 0.0, ..Default::default() }.angles(),
            Err(EnsembleConfigError::BadFloor(_))
        ));
        assert_eq!(EnsembleConfig::default().size().unwrap(), 3);
        assert_eq!(EnsembleConfig::ronin().angles().unwrap(), vec![0.0]);
    }

    #[test]
    fn equivariant_network_gives_the_same_answer_for_every_k() {
        let bytes = toy::equivariant(0.8, 0.3, 0.2, -0.1);
        let w = window(1.0);
        let reference = rae(&bytes, &EnsembleConfig::ronin()).estimate(&w, 0.0).unwrap().velocity;
        for k in 1..=8 {
            for f in [EnsembleFunction::Median, EnsembleFunction::Mean] {
                let out = rae(&bytes, &EnsembleConfig { function: f, ..EnsembleConfig::with_k(k) })
                    .estimate(&w, 0.0)
                    .unwrap();
                assert!((out.velocity - reference).norm() < 1e-5, "K={k} {f:?}");
                for m in &out.members {
                    assert!((m - reference).norm() < 1e-5, "K={k}");
                }
                // members agree: covariance is the floor
                assert!((out.covariance - Matrix2::identity() * 0.01).norm() < 1e-8, "K={k}");
            }
        }
    }

    #[test]
    fn rotated_window_gives_rotated_velocity() {
        let bytes = toy::equivariant(0.8, 0.3, 0.2, -0.1);
        let w = window(0.7);
        for k in [1, 3, 5] {
            let r = rae(&bytes, &EnsembleConfig::with_k(k));
            let v = r.estimate(&w, 0.0).unwrap().velocity;
            for alpha in [0.4, -2.0, 3.0] {
                let vr = r.estimate(&rotate_window(&w, alpha), 0.0).unwrap().velocity;
                assert!((vr - rotate2(&v, alpha)).norm() < 1e-5, "K={k} α={alpha}");
            }
        }
    }

    #[test]
    fn plain_network_members_are_rotate_predict_rotate_back() {
        // not equivariant: members differ, each is exactly Z(N(Z(w|θ))|-θ)
        let bytes = toy::linear(
            [[1.0, 0.2], [0.0, 0.5], [0.1, 0.0], [0.3, 0.0], [0.0, 0.0], [0.0, 0.2]],
            [0.05, 0.0],
        );
        let w = window(0.3);
        let cfg = EnsembleConfig::with_k(5);
        let r = rae(&bytes, &cfg);
        let out = r.estimate(&w, 0.0).unwrap();
        let single = VelocityNet::from_bytes(&bytes, 1).unwrap();
        for (m, th) in out.members.iter().zip(r.angles()) {
            let direct = single.predict(&[rotate_window(&w, *th)]).unwrap()[0];
            assert!((m - rotate2(&direct, -th)).norm() < 1e-5);
        }
        assert!(out.covariance[(0, 0)] > 0.01 + 1e-6, "spread shows in the covariance");
        let ronin = rae(&bytes, &EnsembleConfig::ronin()).estimate(&w, 0.0).unwrap();
        assert!((ronin.velocity - single.predict(&[w]).unwrap()[0]).norm() < 1e-6);
        assert!(matches!(
            Rae::new(VelocityNet::from_bytes(&bytes, 2).unwrap(), &cfg),
            Err(RaeError::BatchMismatch { batch: 2, k: 5 })
        ));
    }

    #[test]
    fn heading_frame_model_turns_its_window_by_minus_heading_and_only_runs_alone() {
        // not rotation-equivariant, so the frame matters
        let plain = toy::linear(
            [[1.0, 0.2], [0.0, 0.5], [0.1, 0.0], [0.3, 0.0], [0.0, 0.0], [0.0, 0.2]],
            [0.05, 0.0],
        );
        let heading = toy::with_frame(&plain, "heading");
        let w = window(0.6);
        let psi = 1.1;
        let r = rae(&heading, &EnsembleConfig::ronin());
        assert_eq!(r.network().frame(), ModelFrame::Heading);
        let got = r.estimate(&w, psi).unwrap().velocity;
        let single = VelocityNet::from_bytes(&plain, 1).unwrap();
        assert_eq!(single.frame(), ModelFrame::Hacf, "no metadata: HACF");
        let direct = single.predict(&[rotate_window(&w, -psi)]).unwrap()[0];
        assert!((got - rotate2(&direct, psi)).norm() < 1e-5, "{got:?}");
        // the HACF model ignores the heading
        let h = rae(&toy::with_frame(&plain, "hacf"), &EnsembleConfig::ronin());
        assert_eq!(h.estimate(&w, psi).unwrap().velocity, h.estimate(&w, 0.0).unwrap().velocity);
        let k3 = EnsembleConfig::with_k(3);
        let err = Rae::new(VelocityNet::from_bytes(&heading, 3).unwrap(), &k3).unwrap_err();
        assert!(matches!(err, RaeError::HeadingEnsemble { .. }), "{err}");
        assert!(err.to_string().contains("ensemble.k = 1"), "{err}");
        // loaded from a file with the default ensemble (no k): it runs alone
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("heading.onnx");
        std::fs::write(&file, &heading).unwrap();
        assert_eq!(Rae::load(&file, &EnsembleConfig::default()).unwrap().k(), 1);
        let err = Rae::load(&file, &k3).unwrap_err();
        assert!(matches!(err, RaeError::HeadingEnsemble { .. }), "{err}");
        let odd = VelocityNet::from_bytes(&toy::with_frame(&plain, "body"), 1).unwrap_err();
        assert!(odd.to_string().contains("piggyback.frame = \"body\""), "{odd}");
    }

    #[test]
    fn median_ignores_one_wild_member() {
        let good = [
            Vector2::new(0.30, 0.01),
            Vector2::new(0.31, -0.01),
            Vector2::new(0.29, 0.0),
            Vector2::new(0.30, 0.02),
        ];
        let mut members = good.to_vec();
        members.push(Vector2::new(40.0, -25.0));
        let med = combine(&members, EnsembleFunction::Median);
        assert!((med - Vector2::new(0.30, 0.0)).norm() < 1e-12, "{med:?}");
        let mean = combine(&members, EnsembleFunction::Mean);
        assert!(mean.x > 5.0, "the mean does not: {mean:?}");
        assert!(spread_covariance(&members, 0.1)[(0, 0)] > 100.0);
        assert_eq!(combine(&members[..2], EnsembleFunction::Median), Vector2::new(0.305, 0.0));
    }
}
