//! The paper's pose metric (section IV-C) and its Table I layout; TUM trajectory files.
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
//! 3. aligns estimate to truth by least squares in 2D ([`crate::geometry::umeyama`], with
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
//! [`SampleOn::Truth`] scores every method on the same set. [`ape_similarity`] is the plain evo-style APE (every pose
//! matched by timestamp, Sim(2) alignment) used to cross-check against `evo_ape tum GT EST
//! -as` (`tests/eval_evo.rs`).

use std::fmt::Write as _;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::geometry::{AlignError, Similarity2, umeyama, wrap_angle, yaw_quaternion_xyzw};

/// A planar pose with a timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// ns since the Unix epoch.
    pub t_ns: u64,
    /// m.
    pub x: f64,
    /// m.
    pub y: f64,
    /// rad.
    pub yaw: f64,
}

impl Pose {
    /// Position.
    pub fn xy(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

impl From<&piggyback_proto::pb::Pose2D> for Pose {
    fn from(p: &piggyback_proto::pb::Pose2D) -> Self {
        Pose { t_ns: p.t_ns, x: p.x, y: p.y, yaw: p.yaw }
    }
}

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
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            grids_m: vec![0.5, 1.0],
            turn_deg: 90.0,
            max_gap_s: 0.25,
            sample_on: SampleOn::Estimate,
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

/// Why a trajectory could not be scored or read.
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
    /// File I/O.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A TUM line that does not parse.
    #[error("{path}:{line}: not a TUM pose line `t x y z qx qy qz qw`: {why}")]
    Tum {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        why: String,
    },
}

/// Interpolates `traj` (sorted by time) at `t_ns`; `None` outside or across a hole longer than
/// `max_gap_ns` on either side.
pub fn interpolate(traj: &[Pose], t_ns: u64, max_gap_ns: u64) -> Option<Pose> {
    let i = traj.partition_point(|p| p.t_ns < t_ns);
    if i < traj.len() && traj[i].t_ns == t_ns {
        return Some(traj[i]);
    }
    if i == 0 || i == traj.len() {
        let near = if i == 0 { traj.first()? } else { traj.last()? };
        return (near.t_ns.abs_diff(t_ns) <= max_gap_ns).then_some(Pose { t_ns, ..*near });
    }
    let (a, b) = (&traj[i - 1], &traj[i]);
    if t_ns - a.t_ns > max_gap_ns || b.t_ns - t_ns > max_gap_ns {
        return None;
    }
    let f = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
    Some(Pose {
        t_ns,
        x: a.x + f * (b.x - a.x),
        y: a.y + f * (b.y - a.y),
        yaw: wrap_angle(a.yaw + f * wrap_angle(b.yaw - a.yaw)),
    })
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
            let i = truth.partition_point(|g| g.t_ns < e.t_ns);
            let cands = [i.checked_sub(1), (i < truth.len()).then_some(i)];
            cands
                .into_iter()
                .flatten()
                .map(|j| truth[j])
                .min_by_key(|g| g.t_ns.abs_diff(e.t_ns))
                .filter(|g| g.t_ns.abs_diff(e.t_ns) <= max)
                .map(|g| (*e, g))
        })
        .collect();
    let (rmse, _, _, _) = score_pairs(&pairs, "APE")?;
    Ok((rmse, pairs.len()))
}

/// One row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableRow {
    /// e.g. `RAE (K=3)`.
    pub method: String,
    /// One entry per grid, in the grid order of the table.
    pub grids: Vec<GridMetrics>,
}

/// Table I as Markdown: a column group per grid (RTE, RTE-metric, RRE, coverage).
pub fn table_i(rows: &[TableRow]) -> String {
    let grids: Vec<f64> =
        rows.first().map(|r| r.grids.iter().map(|g| g.grid_m).collect()).unwrap_or_default();
    let mut s = String::from("| Method |");
    for g in &grids {
        let _ = write!(
            s,
            " RTE@{g:.1} m [m] | RTE-metric@{g:.1} m [m] | RRE@{g:.1} m [rad] | Coverage@{g:.1} m |"
        );
    }
    s.push('\n');
    s.push_str("|---|");
    for _ in &grids {
        s.push_str("---:|---:|---:|---:|");
    }
    s.push('\n');
    for r in rows {
        let _ = write!(s, "| {} |", r.method);
        for g in &r.grids {
            let _ = write!(
                s,
                " {:.2} | {:.2} | {:.2} | {:.2} |",
                g.rte_m, g.rte_metric_m, g.rre_rad, g.coverage
            );
        }
        s.push('\n');
    }
    s
}

/// Averages per-run rows of the same method (mean of each number over runs).
pub fn mean_rows(method: &str, runs: &[Vec<GridMetrics>]) -> Option<TableRow> {
    let first = runs.first()?;
    let n = runs.len() as f64;
    let grids = (0..first.len())
        .map(|j| {
            let mean = |f: fn(&GridMetrics) -> f64| runs.iter().map(|r| f(&r[j])).sum::<f64>() / n;
            GridMetrics {
                grid_m: first[j].grid_m,
                rte_m: mean(|g| g.rte_m),
                rte_metric_m: mean(|g| g.rte_metric_m),
                rre_rad: mean(|g| g.rre_rad),
                coverage: mean(|g| g.coverage),
                samples: runs.iter().map(|r| r[j].samples).sum(),
                scale: mean(|g| g.scale),
            }
        })
        .collect();
    Some(TableRow { method: method.to_string(), grids })
}

/// Writes poses as TUM (`t x y z qx qy qz qw`, t in s with ns precision, z = 0, yaw-only
/// quaternion), one line per pose.
pub fn write_tum(path: &Path, poses: &[Pose]) -> Result<(), EvalError> {
    let io = |action, source| EvalError::Io { path: path.to_path_buf(), action, source };
    let f = std::fs::File::create(path).map_err(|e| io("create the TUM file", e))?;
    let mut w = std::io::BufWriter::new(f);
    for p in poses {
        let q = yaw_quaternion_xyzw(p.yaw);
        writeln!(
            w,
            "{}.{:09} {:.6} {:.6} 0 {} {} {:.9} {:.9}",
            p.t_ns / 1_000_000_000,
            p.t_ns % 1_000_000_000,
            p.x,
            p.y,
            q[0],
            q[1],
            q[2],
            q[3]
        )
        .map_err(|e| io("write the TUM file", e))?;
    }
    w.flush().map_err(|e| io("write the TUM file", e))
}

/// One line of a TUM file: `t x y z qx qy qz qw`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumPose {
    /// ns (the seconds column read exactly by [`parse_seconds_ns`]).
    pub t_ns: u64,
    /// m.
    pub position: nalgebra::Vector3<f64>,
    /// Normalised.
    pub orientation: nalgebra::UnitQuaternion<f64>,
}

/// Reads a TUM file in full 3D (comments `#` and blank lines skipped). Refuses a line without
/// 8 numbers, a non-finite value, a zero quaternion and a timestamp not after the previous one.
pub fn read_tum_3d(path: &Path) -> Result<Vec<TumPose>, EvalError> {
    let f = std::fs::File::open(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        action: "open the TUM file",
        source,
    })?;
    let mut out: Vec<TumPose> = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            action: "read the TUM file",
            source,
        })?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: String| EvalError::Tum { path: path.to_path_buf(), line: i + 1, why };
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 8 {
            return Err(bad(format!("{} fields, expected 8", f.len())));
        }
        let v: Vec<f64> = f[1..]
            .iter()
            .map(|s| match s.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(x),
                Ok(x) => Err(bad(format!("{s:?} is {x}; every value must be finite"))),
                Err(e) => Err(bad(format!("{s:?}: {e}"))),
            })
            .collect::<Result<_, _>>()?;
        let t_ns = parse_seconds_ns(f[0])
            .ok_or_else(|| bad(format!("timestamp {:?} is not seconds", f[0])))?;
        if let Some(prev) = out.last()
            && t_ns <= prev.t_ns
        {
            return Err(bad(format!(
                "timestamp {} is not after the previous line's; sort the file by time",
                f[0]
            )));
        }
        let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
        if q.norm() < 1e-9 {
            return Err(bad("quaternion (qx qy qz qw) is zero".into()));
        }
        out.push(TumPose {
            t_ns,
            position: nalgebra::Vector3::new(v[0], v[1], v[2]),
            orientation: nalgebra::UnitQuaternion::from_quaternion(q),
        });
    }
    Ok(out)
}

/// Reads a TUM file as planar poses ([`read_tum_3d`]); yaw from the quaternion (z-y-x).
pub fn read_tum(path: &Path) -> Result<Vec<Pose>, EvalError> {
    Ok(read_tum_3d(path)?
        .into_iter()
        .map(|p| Pose {
            t_ns: p.t_ns,
            x: p.position.x,
            y: p.position.y,
            yaw: crate::geometry::yaw_of(&p.orientation),
        })
        .collect())
}

/// `"123.456"` seconds → ns, exactly (no float rounding for up to 9 decimals).
pub fn parse_seconds_ns(s: &str) -> Option<u64> {
    let exact = || {
        let (int, frac) = s.split_once('.').unwrap_or((s, ""));
        if frac.len() > 9 || !frac.chars().all(|c| c.is_ascii_digit()) {
            return None;
        }
        let int: u64 = int.parse().ok()?;
        let frac_ns: u64 = if frac.is_empty() { 0 } else { format!("{frac:0<9}").parse().ok()? };
        int.checked_mul(1_000_000_000)?.checked_add(frac_ns)
    };
    exact().or_else(|| {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && *v >= 0.0 && *v < 1.8e10)
            .map(|v| (v * 1e9).round() as u64)
    })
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

    #[test]
    fn tum_round_trip_and_table() {
        let gt = lanes();
        let dir = std::env::temp_dir().join(format!("piggyback-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.tum");
        write_tum(&p, &gt).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back.len(), gt.len());
        for (a, b) in back.iter().zip(&gt) {
            assert_eq!(a.t_ns, b.t_ns);
            assert!((a.x - b.x).abs() < 1e-6 && wrap_angle(a.yaw - b.yaw).abs() < 1e-8);
        }
        std::fs::write(&p, "1.0 2 3\n").unwrap();
        let e = read_tum(&p).unwrap_err().to_string();
        assert!(e.contains("t.tum:1"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(parse_seconds_ns("1700000000.000000001"), Some(1_700_000_000_000_000_001));
        assert_eq!(parse_seconds_ns("2.5"), Some(2_500_000_000));
        let m = evaluate(&gt, &gt, &EvalConfig::default()).unwrap();
        let row = mean_rows("RAE (K=3)", &[m.clone(), m]).unwrap();
        let t = table_i(&[row]);
        assert!(t.starts_with("| Method | RTE@0.5 m [m] |"), "{t}");
        assert!(t.contains("| RAE (K=3) | 0.00 | 0.00 | 0.00 | 1.00 |"), "{t}");
    }
}

/// One row of the evaluation: a label and how to run it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMethod {
    /// Row label, e.g. `RAE (K=3)`.
    pub label: String,
    /// Velocity source.
    pub method: crate::stage::Method,
    /// Ensemble size (ignored for the baseline).
    pub k: usize,
    /// A model for this row only (e.g. the heading-frame variant); `None`: the config's.
    pub model: Option<PathBuf>,
}

impl EvalMethod {
    /// The heading-frame network as its own row (K = 1: such a model cannot be ensembled).
    pub fn heading_frame(model: PathBuf) -> Self {
        EvalMethod {
            label: "Heading-frame network (K=1)".into(),
            method: crate::stage::Method::Rae,
            k: 1,
            model: Some(model),
        }
    }
}

/// The rows of the paper's Table I that exist here: the constant-speed baseline, RoNIN
/// (K = 1), RAE K = 3 and RAE K = 5. The network rows need `odometry.model`.
pub fn paper_methods() -> Vec<EvalMethod> {
    use crate::stage::Method;
    let m = |label: &str, method, k| EvalMethod { label: label.into(), method, k, model: None };
    vec![
        m("Baseline (constant speed, gyro heading)", Method::Baseline, 0),
        m("RoNIN (K=1)", Method::Rae, 1),
        m("RAE (K=3)", Method::Rae, 3),
        m("RAE (K=5)", Method::Rae, 5),
    ]
}

/// Per-run, per-method metrics and the averaged table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// `(recording, method label, metrics per grid)`.
    pub runs: Vec<(String, String, Vec<GridMetrics>)>,
    /// Mean over runs, one row per method, in method order.
    pub table: Vec<TableRow>,
}

impl EvalReport {
    /// Table I as Markdown ([`table_i`]).
    pub fn table_text(&self) -> String {
        table_i(&self.table)
    }
}

/// Why an evaluation over recordings failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalRunError {
    /// A network row without a model.
    #[error(
        "eval: row {label:?} needs a velocity model: set odometry.model in the config (or pass --model FILE)"
    )]
    NoModel {
        /// Row label.
        label: String,
    },
    /// A recording without `/truth/robot_pose`.
    #[error(
        "{0}: no ground truth (topic /truth/robot_pose); eval needs simulator recordings or recordings with truth"
    )]
    NoTruth(PathBuf),
    /// Reading or running a recording.
    #[error(transparent)]
    Replay(#[from] crate::replay::ReplayError),
    /// The odometry refused.
    #[error("{path}: {label}: {source}")]
    Odometry {
        /// Recording.
        path: PathBuf,
        /// Row.
        label: String,
        /// Why.
        #[source]
        source: crate::stage::OdometryError,
    },
    /// Scoring failed.
    #[error("{path}: {label}: {source}")]
    Score {
        /// Recording.
        path: PathBuf,
        /// Row.
        label: String,
        /// Why.
        #[source]
        source: EvalError,
    },
}

/// `piggyback eval RUNS... [--grid 0.5,1.0]`: runs every method on every recording through the
/// stage's core and scores it against `/truth/robot_pose`. `progress(run index, run count)`.
pub fn eval_runs(
    recordings: &[PathBuf],
    base: &crate::stage::OdometryConfig,
    methods: &[EvalMethod],
    config: &EvalConfig,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, EvalRunError> {
    use crate::stage::{Method, OdometryCore};
    let mut cores = Vec::new();
    for m in methods {
        let mut c = base.clone();
        c.method = m.method;
        if m.model.is_some() {
            c.model.clone_from(&m.model);
        }
        if m.method == Method::Rae {
            if c.model.is_none() {
                return Err(EvalRunError::NoModel { label: m.label.clone() });
            }
            c.ensemble =
                crate::rae::EnsembleConfig { k: Some(m.k), angles_deg: None, ..c.ensemble };
        }
        let core = OdometryCore::new(c).map_err(|source| EvalRunError::Odometry {
            path: PathBuf::from("<config>"),
            label: m.label.clone(),
            source,
        })?;
        cores.push(core);
    }
    let mut runs = Vec::new();
    let mut per_method: Vec<Vec<Vec<GridMetrics>>> = vec![Vec::new(); methods.len()];
    for (i, path) in recordings.iter().enumerate() {
        progress(i, recordings.len());
        let truth = crate::replay::read_truth(path)?;
        if truth.is_empty() {
            return Err(EvalRunError::NoTruth(path.clone()));
        }
        let imu = crate::replay::read_imu(path)?;
        for (j, (m, core)) in methods.iter().zip(cores.iter_mut()).enumerate() {
            let err = |source| EvalRunError::Odometry {
                path: path.clone(),
                label: m.label.clone(),
                source,
            };
            core.reset_run().map_err(err)?;
            let est = crate::replay::run_core(core, &imu, &mut |_, _| {}).map_err(err)?;
            let metrics = evaluate(&est, &truth, config).map_err(|source| EvalRunError::Score {
                path: path.clone(),
                label: m.label.clone(),
                source,
            })?;
            per_method[j].push(metrics.clone());
            runs.push((path.display().to_string(), m.label.clone(), metrics));
        }
    }
    progress(recordings.len(), recordings.len());
    let table =
        methods.iter().zip(&per_method).filter_map(|(m, r)| mean_rows(&m.label, r)).collect();
    Ok(EvalReport { runs, table })
}
