//! The paper's pose metric (section IV-C), and evo-style APE.
//!
//! Why this way: the paper scores pictures, not every IMU sample — the images taken every
//! 0.5 m / 1.0 m of travel and every 90° of turning. So [`evaluate`]:
//!
//! 1. **grid-samples** the estimated trajectory with the capture rule: the first pose, then
//!    each pose where the distance travelled since the last sample reaches `grid_m` or the
//!    accumulated absolute yaw change reaches 90°, whichever comes first
//!    ([`SampleOn::Truth`] applies the rule to the ground truth instead, which gives every
//!    method the same picture set);
//! 2. takes the ground-truth pose at the same timestamps (linear interpolation between the
//!    bracketing truth poses, shortest-arc for yaw; a sample more than
//!    [`EvalConfig::max_gap_s`] from any truth pose has no partner);
//! 3. aligns estimate to truth by least squares in 2D ([`piggyback_proto::geometry::umeyama`], with
//!    scale, reflection guarded) and reports
//!    * **RTE** — RMSE of the aligned positions, m;
//!    * **RTE-metric** — the same with the scale fixed to 1 (rigid alignment), m;
//!    * **RRE** — mean absolute yaw difference after the alignment's rotation, rad;
//!    * **coverage** — grid samples that got a pose pair / grid samples.
//!
//! The paper removes outliers before aligning; we do not (every sample counts), which can
//! only make our numbers worse. Fewer than two pairs give NaN metrics (not an error); an
//! estimate that never moved is aligned onto the truth's centroid. Caveat of sampling on the
//! estimate (the default, as the paper's capture rule does on line): each method is scored on
//! its own picture set, and a method that barely moves gets few samples;
//! [`SampleOn::Truth`] scores every method on the same set. [`ape_similarity`] is the plain
//! evo-style APE (every pose matched by timestamp, Sim(2) alignment) used to cross-check
//! against `evo_ape tum GT EST -as` (`tests/eval_evo.rs`).

use nalgebra::Vector2;
use piggyback_proto::geometry::{AlignError, Pose, Similarity2, interpolate, umeyama, wrap_angle};
use serde::{Deserialize, Serialize};

/// Which trajectory the capture rule runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SampleOn {
    /// The estimate (the paper: pictures are taken where the estimate says).
    #[default]
    Estimate,
    /// The ground truth (the same picture set for every method).
    Truth,
}

/// `[eval]` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Grid spacings in m. Default `[0.5, 1.0]` (the paper's two columns).
    pub grids_m: Vec<f64>,
    /// Turn that also triggers a sample, degrees. Default 90.
    pub turn_deg: f64,
    /// Largest distance in time from a sample to a pose of the other trajectory, s. Default 0.25.
    pub max_gap_s: f64,
    /// Default `estimate`.
    pub sample_on: SampleOn,
    /// Also write each recording's truth and every row's estimate as TUM files under
    /// `<dump_dir>/<recording stem>/` (`truth.tum`, `<row>.tum`). Default none.
    pub dump_dir: Option<std::path::PathBuf>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            grids_m: vec![0.5, 1.0],
            turn_deg: 90.0,
            max_gap_s: 0.25,
            sample_on: SampleOn::Estimate,
            dump_dir: None,
        }
    }
}

/// The four numbers of one grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GridMetrics {
    /// Grid spacing, m.
    pub grid_m: f64,
    /// RMSE after Sim(2) alignment, m.
    pub rte_m: f64,
    /// RMSE after SE(2) alignment, m.
    pub rte_metric_m: f64,
    /// Mean absolute yaw error after alignment, rad.
    pub rre_rad: f64,
    /// Paired samples / grid samples.
    pub coverage: f64,
    /// Grid samples.
    pub samples: usize,
    /// Scale of the similarity alignment.
    pub scale: f64,
}

/// Why a trajectory could not be scored.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// Too few paired samples, or all at one point.
    #[error("eval: {what}: {source}")]
    Align {
        /// Which alignment.
        what: String,
        /// Why.
        #[source]
        source: AlignError,
    },
    /// An empty trajectory.
    #[error("eval: the {0} trajectory is empty")]
    Empty(&'static str),
    /// A bad setting.
    #[error("eval config: {field} = {value}: expected a finite number > 0")]
    Config {
        /// Field.
        field: &'static str,
        /// Value.
        value: f64,
    },
}

/// Indices of `traj` picked by the capture rule (first pose; then every `grid_m` of travel or
/// `turn_rad` of accumulated turning since the last pick).
pub fn grid_sample(traj: &[Pose], grid_m: f64, turn_rad: f64) -> Vec<usize> {
    let mut out = Vec::new();
    if traj.is_empty() {
        return out;
    }
    out.push(0);
    let (mut dist, mut turn) = (0.0, 0.0);
    for i in 1..traj.len() {
        dist += (traj[i].xy() - traj[i - 1].xy()).norm();
        turn += wrap_angle(traj[i].yaw - traj[i - 1].yaw).abs();
        if dist >= grid_m || turn >= turn_rad {
            out.push(i);
            dist = 0.0;
            turn = 0.0;
        }
    }
    out
}

/// Metrics of pose pairs `(estimate, truth)`.
fn score_pairs(
    pairs: &[(Pose, Pose)],
    what: &str,
) -> Result<(f64, f64, f64, Similarity2), EvalError> {
    let est: Vec<_> = pairs.iter().map(|(e, _)| e.xy()).collect();
    let gt: Vec<_> = pairs.iter().map(|(_, g)| g.xy()).collect();
    let n = est.len().max(1) as f64;
    let mu_s = est.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let mu_t = gt.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let align = |scale| match umeyama(&est, &gt, scale) {
        // every estimate at one point (a method that never moved): the least-squares answer
        // maps it onto the truth's centroid (scale 0), or, rigidly, centroid onto centroid
        Err(AlignError::Degenerate(k)) if k >= 2 => Ok(if scale {
            Similarity2 { rotation: 0.0, translation: mu_t, scale: 0.0 }
        } else {
            Similarity2 { rotation: 0.0, translation: mu_t - mu_s, scale: 1.0 }
        }),
        r => r.map_err(|source| EvalError::Align { what: what.to_string(), source }),
    };
    let sim = align(true)?;
    let rigid = align(false)?;
    let rmse = |t: &Similarity2| {
        (est.iter().zip(&gt).map(|(e, g)| (t.apply(e) - g).norm_squared()).sum::<f64>()
            / est.len() as f64)
            .sqrt()
    };
    let rre =
        pairs.iter().map(|(e, g)| wrap_angle(e.yaw + sim.rotation - g.yaw).abs()).sum::<f64>()
            / pairs.len() as f64;
    Ok((rmse(&sim), rmse(&rigid), rre, sim))
}

/// Section IV-C metrics of `estimate` against `truth`, one entry per grid.
pub fn evaluate(
    estimate: &[Pose],
    truth: &[Pose],
    config: &EvalConfig,
) -> Result<Vec<GridMetrics>, EvalError> {
    for (field, value) in [("turn_deg", config.turn_deg), ("max_gap_s", config.max_gap_s)]
        .into_iter()
        .chain(config.grids_m.iter().map(|g| ("grids_m", *g)))
    {
        if !(value.is_finite() && value > 0.0) {
            return Err(EvalError::Config { field, value });
        }
    }
    if estimate.is_empty() {
        return Err(EvalError::Empty("estimated"));
    }
    if truth.is_empty() {
        return Err(EvalError::Empty("ground-truth"));
    }
    let max_gap_ns = (config.max_gap_s * 1e9) as u64;
    let turn = config.turn_deg.to_radians();
    let mut out = Vec::new();
    for &grid in &config.grids_m {
        let (sampled, pairs): (usize, Vec<(Pose, Pose)>) = match config.sample_on {
            SampleOn::Estimate => {
                let idx = grid_sample(estimate, grid, turn);
                let pairs = idx
                    .iter()
                    .filter_map(|&i| {
                        let e = estimate[i];
                        interpolate(truth, e.t_ns, max_gap_ns).map(|g| (e, g))
                    })
                    .collect();
                (idx.len(), pairs)
            }
            SampleOn::Truth => {
                let idx = grid_sample(truth, grid, turn);
                let pairs = idx
                    .iter()
                    .filter_map(|&i| {
                        let g = truth[i];
                        interpolate(estimate, g.t_ns, max_gap_ns).map(|e| (e, g))
                    })
                    .collect();
                (idx.len(), pairs)
            }
        };
        let pairs: Vec<_> = pairs
            .into_iter()
            .filter(|(e, _)| e.x.is_finite() && e.y.is_finite() && e.yaw.is_finite())
            .collect();
        // fewer than two pairs: nothing to align; the row shows NaN and its coverage
        let (rte, rte_metric, rre, sim) = if pairs.len() < 2 {
            (
                f64::NAN,
                f64::NAN,
                f64::NAN,
                Similarity2 { scale: f64::NAN, ..Similarity2::identity() },
            )
        } else {
            score_pairs(&pairs, &format!("grid {grid} m"))?
        };
        out.push(GridMetrics {
            grid_m: grid,
            rte_m: rte,
            rte_metric_m: rte_metric,
            rre_rad: rre,
            coverage: pairs.len() as f64 / sampled as f64,
            samples: sampled,
            scale: sim.scale,
        });
    }
    Ok(out)
}

/// evo-style APE: every estimated pose matched to the truth pose with the nearest timestamp
/// within `max_diff_s` (evo's `--t_max_diff`, default 0.01 s), Sim(2) alignment, RMSE of the
/// position error. Returns `(rmse_m, matched poses)`.
pub fn ape_similarity(
    estimate: &[Pose],
    truth: &[Pose],
    max_diff_s: f64,
) -> Result<(f64, usize), EvalError> {
    let max = (max_diff_s * 1e9) as u64;
    let pairs: Vec<(Pose, Pose)> = estimate
        .iter()
        .filter_map(|e| {
            piggyback_proto::time::nearest_index(truth, e.t_ns, max, |g| g.t_ns)
                .map(|j| (*e, truth[j]))
        })
        .collect();
    let (rmse, _, _, _) = score_pairs(&pairs, "APE")?;
    Ok((rmse, pairs.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lanes() -> Vec<Pose> {
        // 10 Hz, 0.3 m/s, lanes of 6 m with 180° turns
        let mut out = Vec::new();
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        for i in 0..2000u64 {
            let phase = (i / 40) % 6;
            let w = if phase == 5 { std::f64::consts::PI / 4.0 } else { 0.0 };
            out.push(Pose { t_ns: 1_000_000_000 + i * 100_000_000, x, y, yaw: wrap_angle(yaw) });
            x += 0.03 * yaw.cos();
            y += 0.03 * yaw.sin();
            yaw += w * 0.1;
        }
        out
    }

    #[test]
    fn identical_and_similar_trajectories_score_zero() {
        let gt = lanes();
        let m = evaluate(&gt, &gt, &EvalConfig::default()).unwrap();
        assert_eq!(m.len(), 2);
        for g in &m {
            assert!(g.rte_m < 1e-9 && g.rte_metric_m < 1e-9 && g.rre_rad < 1e-9, "{g:?}");
            assert_eq!(g.coverage, 1.0);
        }
        assert!(m[0].samples > m[1].samples, "0.5 m grid has more samples");
        // a similarity of the truth: RTE 0, RTE-metric not, RRE 0
        let t = Similarity2 { rotation: 0.7, translation: Vector2::new(3.0, -1.0), scale: 0.8 };
        let est: Vec<Pose> = gt
            .iter()
            .map(|p| {
                let q = t.apply(&p.xy());
                Pose { x: q.x, y: q.y, yaw: wrap_angle(p.yaw + 0.7), ..*p }
            })
            .collect();
        let m = evaluate(&est, &gt, &EvalConfig::default()).unwrap();
        assert!(m[1].rte_m < 1e-9, "{:?}", m[1]);
        assert!(m[1].rte_metric_m > 0.1);
        assert!(m[1].rre_rad < 1e-9);
        assert!((m[1].scale - 1.25).abs() < 1e-9);
    }

    #[test]
    fn capture_rule_and_coverage() {
        let gt = lanes();
        // straight at 0.03 m per pose: a 1 m grid picks every 34th pose on straights
        let idx = grid_sample(&gt[..40], 1.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(idx, vec![0, 34]);
        // turning on the spot triggers on the 90° rule
        let spin: Vec<Pose> = (0..20)
            .map(|i| Pose { t_ns: i, x: 0.0, y: 0.0, yaw: wrap_angle(i as f64 * 0.2) })
            .collect();
        let idx = grid_sample(&spin, 1.0, std::f64::consts::FRAC_PI_2);
        assert_eq!(idx, vec![0, 8, 16]);
        // an estimate that stops half way: sampling on the truth shows it as coverage
        let half = &gt[..1000];
        let cfg = EvalConfig { sample_on: SampleOn::Truth, ..EvalConfig::default() };
        let m = evaluate(half, &gt, &cfg).unwrap();
        assert!(m[1].coverage > 0.4 && m[1].coverage < 0.6, "{:?}", m[1]);
        assert!(evaluate(&[], &gt, &cfg).is_err());
        // an estimate that never moves: finite, bad numbers, not an error
        let still: Vec<Pose> = gt.iter().map(|p| Pose { x: 0.0, y: 0.0, yaw: 0.0, ..*p }).collect();
        let m = evaluate(&still, &gt, &cfg).unwrap();
        assert!(m[1].rte_m > 1.0 && m[1].rte_m.is_finite() && m[1].scale == 0.0, "{:?}", m[1]);
        let m = evaluate(&still, &gt, &EvalConfig::default()).unwrap();
        assert!(m[1].rte_m.is_nan() && m[1].samples == 1, "{:?}", m[1]);
        let bad = EvalConfig { grids_m: vec![0.0], ..EvalConfig::default() };
        assert!(evaluate(&gt, &gt, &bad).unwrap_err().to_string().contains("grids_m"));
    }
}

/// Heading error of an estimate against the truth: RMS and maximum of the yaw difference after
/// the best constant offset (their circular mean: the phone's mount yaw and the frames' heading
/// offset are constant), at every estimated pose the truth covers (within 0.1 s), deg.
/// `None` without a paired pose.
pub fn heading_error_deg(estimate: &[Pose], truth: &[Pose]) -> Option<(f64, f64)> {
    let diffs: Vec<f64> = estimate
        .iter()
        .filter_map(|e| {
            let t = interpolate(truth, e.t_ns, 100_000_000)?;
            Some(wrap_angle(e.yaw - t.yaw))
        })
        .collect();
    if diffs.is_empty() {
        return None;
    }
    let (s, c) = diffs.iter().fold((0.0, 0.0), |(s, c), d| (s + d.sin(), c + d.cos()));
    let offset = s.atan2(c);
    let errs: Vec<f64> = diffs.iter().map(|d| wrap_angle(d - offset).abs()).collect();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    let max = errs.iter().copied().fold(0.0, f64::max);
    Some((rms.to_degrees(), max.to_degrees()))
}

#[cfg(test)]
mod heading_tests {
    use super::*;

    #[test]
    fn a_constant_offset_is_no_error_and_a_ramp_is_its_rms() {
        let truth: Vec<Pose> = (0..101u64)
            .map(|i| Pose { t_ns: i * 100_000_000, x: 0.0, y: 0.0, yaw: 0.01 * i as f64 })
            .collect();
        let offset: Vec<Pose> = truth.iter().map(|p| Pose { yaw: p.yaw + 0.3, ..*p }).collect();
        let (rms, max) = heading_error_deg(&offset, &truth).unwrap_or((1.0, 1.0));
        assert!(rms < 1e-9 && max < 1e-9, "{rms} {max}");
        // a ramp 0..1° about its mean: max 0.5°, RMS 1/sqrt(12)°
        let ramp: Vec<Pose> = truth
            .iter()
            .enumerate()
            .map(|(i, p)| Pose { yaw: p.yaw + (i as f64 / 100.0).to_radians(), ..*p })
            .collect();
        let (rms, max) = heading_error_deg(&ramp, &truth).unwrap_or((0.0, 0.0));
        assert!((max - 0.5).abs() < 1e-3, "{max}");
        assert!((rms - 1.0 / 12f64.sqrt()).abs() < 5e-3, "{rms}");
    }
}
