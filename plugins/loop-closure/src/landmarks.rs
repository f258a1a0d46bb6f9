//! Products as landmarks in the run's pose graph (issue 25): every named box of a capture is an
//! observation of a product from the robot, tied to one landmark per stocked product, so that a
//! product seen again from the next lane or on the way back corrects the path between the two
//! sightings — not only the dock at the end.
//!
//! **A sighting** ([`Sighting`]) is the product's point in `base_link` at the frame's time (x
//! forward, y left, m), as the mapping's geometry gives it: the box centre's bearing through the
//! camera's intrinsics and extrinsic, the range from the box's robust depth. Its covariance is
//! range–bearing: σ along the ray `max(range_sigma_min_m, range_sigma_rel × range)` (monocular
//! depth is right up to a per-picture scale), σ across it `range × bearing_sigma_deg`.
//!
//! **Data association** ([`associate`]), capture by capture in time order, on the odometry's
//! poses: a sighting may join a landmark whose name is similar enough (`min_similarity`,
//! `piggyback_mapping::names::similarity` of the normalised names) and whose position it meets
//! within the χ² gate (`gate`, 2 degrees of freedom) — the sighting's covariance, the
//! landmark's, and what the odometry may have drifted since the landmark was last seen (the
//! poses' position covariance growth between the two times, and the heading's random walk over
//! the distance between them). One assignment per capture (linear assignment, [`assign`]),
//! never two boxes of one capture to one landmark, and a "new landmark" for each box at the
//! cost of the gate: so a wrongly named box starts a landmark of its own (which, seen once, is
//! dropped), and one product stocked in two places stays two landmarks.
//!
//! **In the graph** ([`crate::graph`]): a landmark seen in at least `min_captures` captures is a
//! node, each of its sightings a factor from the pose node nearest the frame's time, carried to
//! that node's time by the odometry between them, under the robust loss of every factor.

use nalgebra::{Matrix2, Vector2};
use piggyback_proto::pb;
use serde::{Deserialize, Serialize};

/// `[stages.config.landmarks]`: products as landmarks of the pose graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LandmarkConfig {
    /// Use the captures' named boxes as landmarks. Default false.
    pub enabled: bool,
    /// σ of a box centre's bearing, degrees (the box, the camera's yaw on the robot). Default 3.
    pub bearing_sigma_deg: f64,
    /// σ of a range as a fraction of it (monocular depth's per-picture scale). Default 0.15.
    pub range_sigma_rel: f64,
    /// Smallest σ of a range, m. Default 0.05.
    pub range_sigma_min_m: f64,
    /// χ² gate of an association, 2 degrees of freedom. Default 13.8 (99.9 %).
    pub gate: f64,
    /// Names at least this similar may be one product. Default 0.85.
    pub min_similarity: f64,
    /// A landmark constrains the path when seen in at least this many captures. Default 2.
    pub min_captures: usize,
    /// The names of the captures: the recording's (`"recorded"`, the simulator's) or the
    /// perception stage's (`"perceived"`), as the mapping stage's `names`.
    pub names: piggyback_mapping::config::NamesFrom,
    /// Their depth, likewise.
    pub depth: piggyback_mapping::config::DepthFrom,
    /// Products farther than this from the camera are not used, m. Default 6.
    pub max_depth_m: f64,
    /// Node rate of a graph with landmarks, Hz (at least the pose graph's `rate_hz`): a
    /// landmark seen again minutes later ties every node between its sightings in the sparse
    /// factorisation (fill-in), so the nodes are thinned; the poses between follow them.
    /// Default 1.
    pub node_rate_hz: f64,
    /// σ of the prior on the run's speed scale (true distance over the odometry's) around 1;
    /// 0: not estimated. The landmarks' ranges make it observable (a product seen from two
    /// places measures the distance between them). Default 0.2 (the network's per-run scale
    /// errors run 0.7–1.2).
    pub speed_scale_sigma: f64,
    /// σ of the prior on the camera's yaw on the robot beyond its extrinsic, degrees; 0: not
    /// estimated. Default 0: on the held-out runs it took up the network's offset between the
    /// heading and the direction of travel (4–10° on runs whose camera has none) and made the
    /// map worse (README, Table II).
    pub camera_yaw_sigma_deg: f64,
    /// σ of the prior on the depth's scale over the run (true range over the depth's) around
    /// 1; 0: not estimated (the depth is taken as metric). The landmarks measure only the ratio
    /// of the speed scale to this one; the two priors share the run's one scale between the
    /// odometry and the depth. Default 0.1 (a monocular metric depth model's bias in one scene;
    /// the simulator's realistic depth has none, and on it 0 maps 0.04 m better: README).
    pub depth_scale_sigma: f64,
    /// The live solve ([`crate::live`]): during a run, the run so far is corrected by its
    /// landmarks alone after every this many captures, and published (`trajectory_live`,
    /// `map_odom`); 0: only at the run's end. Default 0 (the shipped config: 10).
    pub live_every_captures: usize,
    /// The live solve waits at least this share of the run so far between two solves (a solve
    /// costs about the run's length, so its share of a core stays bounded however long the
    /// run). Default 0.1.
    pub live_interval_of_run: f64,
}

impl Default for LandmarkConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            bearing_sigma_deg: 3.0,
            range_sigma_rel: 0.15,
            range_sigma_min_m: 0.05,
            gate: 13.8,
            min_similarity: 0.85,
            min_captures: 2,
            names: piggyback_mapping::config::NamesFrom::Recorded,
            depth: piggyback_mapping::config::DepthFrom::Recorded,
            max_depth_m: 6.0,
            node_rate_hz: 1.0,
            speed_scale_sigma: 0.2,
            camera_yaw_sigma_deg: 0.0,
            depth_scale_sigma: 0.1,
            live_every_captures: 0,
            live_interval_of_run: 0.1,
        }
    }
}

/// A product seen in a capture, from the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct Sighting {
    /// The frame's time, ns.
    pub t_ns: u64,
    pub capture: u64,
    /// The normalised name.
    pub name: String,
    /// The product in `base_link` (x forward, y left), m.
    pub point: Vector2<f64>,
}

impl LandmarkConfig {
    /// Checks every number.
    pub fn validate(&self) -> Result<(), crate::LoopClosureError> {
        let checks: [(&'static str, f64, bool); 11] = [
            (
                "landmarks.live_interval_of_run",
                self.live_interval_of_run,
                (0.0..=1.0).contains(&self.live_interval_of_run),
            ),
            ("landmarks.max_depth_m", self.max_depth_m, self.max_depth_m > 0.0),
            ("landmarks.node_rate_hz", self.node_rate_hz, self.node_rate_hz >= 0.0),
            ("landmarks.bearing_sigma_deg", self.bearing_sigma_deg, self.bearing_sigma_deg > 0.0),
            ("landmarks.range_sigma_rel", self.range_sigma_rel, self.range_sigma_rel >= 0.0),
            ("landmarks.range_sigma_min_m", self.range_sigma_min_m, self.range_sigma_min_m > 0.0),
            ("landmarks.gate", self.gate, self.gate > 0.0),
            ("landmarks.speed_scale_sigma", self.speed_scale_sigma, self.speed_scale_sigma >= 0.0),
            ("landmarks.depth_scale_sigma", self.depth_scale_sigma, self.depth_scale_sigma >= 0.0),
            (
                "landmarks.camera_yaw_sigma_deg",
                self.camera_yaw_sigma_deg,
                self.camera_yaw_sigma_deg >= 0.0,
            ),
            (
                "landmarks.min_similarity",
                self.min_similarity,
                (0.0..=1.0).contains(&self.min_similarity),
            ),
        ];
        for (key, value, ok) in checks {
            if !(ok && value.is_finite()) {
                return Err(crate::LoopClosureError::Number {
                    field: key,
                    value,
                    expected: "a finite number in range (see plugins/loop-closure/src/landmarks.rs)",
                });
            }
        }
        if self.live_every_captures > 0 && !self.enabled {
            return Err(crate::LoopClosureError::Number {
                field: "landmarks.live_every_captures",
                value: self.live_every_captures as f64,
                expected: "0 unless landmarks.enabled = true (the live solve is the landmarks')",
            });
        }
        if self.min_captures == 0 {
            return Err(crate::LoopClosureError::Number {
                field: "landmarks.min_captures",
                value: 0.0,
                expected: "at least 1",
            });
        }
        Ok(())
    }

    /// The covariance of a sighting at `point` (`base_link`), range–bearing.
    pub fn covariance(&self, point: &Vector2<f64>) -> Matrix2<f64> {
        let r = point.norm();
        let sr = (self.range_sigma_rel * r).max(self.range_sigma_min_m);
        let sb = (r * self.bearing_sigma_deg.to_radians()).max(self.range_sigma_min_m);
        let u = rot(point.y.atan2(point.x));
        u * Matrix2::new(sr * sr, 0.0, 0.0, sb * sb) * u.transpose()
    }
}

/// A landmark: its name, and the sightings tied to it (indices into the run's sightings).
#[derive(Debug, Clone, PartialEq)]
pub struct Landmark {
    pub name: String,
    pub sightings: Vec<usize>,
    /// Distinct captures that saw it.
    pub captures: usize,
}

/// A planar pose with its position covariance, at a time.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PoseAt {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Position covariance (odometry frame), m².
    pub cov: Matrix2<f64>,
}

/// The pose of `poses` at `t_ns`, linear between the two around it (`None` outside them).
pub(crate) fn pose_at(poses: &[pb::Pose2D], t_ns: u64) -> Option<PoseAt> {
    let k = poses.partition_point(|p| p.t_ns < t_ns);
    let cov = |p: &pb::Pose2D| crate::dock::position_covariance(p).unwrap_or_else(Matrix2::zeros);
    let at = |k: usize| {
        let p = &poses[k];
        PoseAt { x: p.x, y: p.y, yaw: p.yaw, cov: cov(p) }
    };
    match (k.checked_sub(1).and_then(|i| poses.get(i)), poses.get(k)) {
        (_, Some(b)) if b.t_ns == t_ns => Some(at(k)),
        (Some(a), Some(b)) => {
            let u = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns).max(1) as f64;
            let d = piggyback_proto::geometry::wrap_angle(b.yaw - a.yaw);
            Some(PoseAt {
                x: a.x + u * (b.x - a.x),
                y: a.y + u * (b.y - a.y),
                yaw: a.yaw + u * d,
                cov: cov(a) + (cov(b) - cov(a)) * u,
            })
        }
        _ => None,
    }
}

/// `R(yaw)`: a vector of a body frame in the odometry frame.
fn rot(yaw: f64) -> Matrix2<f64> {
    crate::graph::rot_t(yaw).transpose()
}

/// The running estimate of a landmark during association.
struct Track {
    name: String,
    /// Mean position (odometry frame) and its covariance.
    mean: Vector2<f64>,
    cov: Matrix2<f64>,
    /// Where and when it was last seen from.
    last: PoseAt,
    last_t_ns: u64,
    sightings: Vec<usize>,
    captures: usize,
}

/// Ties the `sightings` (in time order, grouped by capture) to landmarks on the odometry's
/// `poses` (see the module docs); `heading_rw_rad_per_sqrt_s` is the heading's random walk
/// between two sightings. Sightings outside the poses' times are left out. `similarity` scores
/// two normalised names in [0, 1].
pub fn associate(
    sightings: &[Sighting],
    poses: &[pb::Pose2D],
    cfg: &LandmarkConfig,
    heading_rw_rad_per_sqrt_s: f64,
    similarity: &dyn Fn(&str, &str) -> f64,
) -> Vec<Landmark> {
    let mut tracks: Vec<Track> = Vec::new();
    let mut i = 0;
    while i < sightings.len() {
        let capture = sightings[i].capture;
        let j = i + sightings[i..].iter().take_while(|s| s.capture == capture).count();
        let group: Vec<usize> = (i..j).collect();
        i = j;
        let Some(pose) = pose_at(poses, sightings[group[0]].t_ns) else { continue };
        let r = rot(pose.yaw);
        let t_ns = sightings[group[0]].t_ns;
        // each box's point and covariance in the odometry frame
        let placed: Vec<(Vector2<f64>, Matrix2<f64>)> = group
            .iter()
            .map(|&k| {
                let s = &sightings[k];
                let w = Vector2::new(pose.x, pose.y) + r * s.point;
                (w, r * cfg.covariance(&s.point) * r.transpose())
            })
            .collect();
        // cost of box a to track b: the gated squared Mahalanobis distance
        let n = group.len();
        let m = tracks.len();
        let mut cost = vec![vec![f64::INFINITY; m + n]; n];
        for (a, &k) in group.iter().enumerate() {
            let (w, c) = &placed[a];
            for (b, tr) in tracks.iter().enumerate() {
                if similarity(&sightings[k].name, &tr.name) < cfg.min_similarity {
                    continue;
                }
                // a heading error grown since the last sighting turns this one about the last
                // place it was seen from: by the way between the two places and its own range
                // (the path driven in between would make every gate as wide as the store: the
                // heading error of a lane and of the lane back largely cancel)
                let dt = (t_ns.saturating_sub(tr.last_t_ns)) as f64 * 1e-9;
                let moved = Vector2::new(pose.x - tr.last.x, pose.y - tr.last.y).norm();
                let lever = moved + sightings[k].point.norm();
                let heading = heading_rw_rad_per_sqrt_s * dt.sqrt() * lever;
                let growth = pose.cov - tr.last.cov;
                let growth = if growth.determinant() >= 0.0 && growth.trace() >= 0.0 {
                    growth
                } else {
                    Matrix2::zeros()
                };
                let s = c + tr.cov + growth + Matrix2::identity() * heading * heading;
                let Some(si) = s.try_inverse() else { continue };
                let e = w - tr.mean;
                let d2 = (e.transpose() * si * e)[0];
                if d2 <= cfg.gate {
                    cost[a][b] = d2;
                }
            }
            // a new landmark: at the gate's cost
            cost[a][m + a] = cfg.gate;
        }
        let chosen = assign(&cost);
        for (a, &k) in group.iter().enumerate() {
            let (w, c) = placed[a];
            match chosen[a] {
                Some(b) if b < m => {
                    let tr = &mut tracks[b];
                    // information-weighted fusion of the track and the sighting
                    let (Some(ti), Some(ci)) = (tr.cov.try_inverse(), c.try_inverse()) else {
                        continue;
                    };
                    let Some(cov) = (ti + ci).try_inverse() else { continue };
                    tr.mean = cov * (ti * tr.mean + ci * w);
                    tr.cov = cov;
                    tr.last = pose;
                    tr.last_t_ns = t_ns;
                    tr.sightings.push(k);
                    tr.captures += 1;
                }
                _ => tracks.push(Track {
                    name: sightings[k].name.clone(),
                    mean: w,
                    cov: c,
                    last: pose,
                    last_t_ns: t_ns,
                    sightings: vec![k],
                    captures: 1,
                }),
            }
        }
    }
    tracks
        .into_iter()
        .filter(|t| t.captures >= cfg.min_captures)
        .map(|t| Landmark { name: t.name, sightings: t.sightings, captures: t.captures })
        .collect()
}

/// The assignment of rows to columns minimising the total cost (the Hungarian method,
/// Kuhn–Munkres with potentials, O(n² m)); `cost[r][c]` infinite where `r` may not take `c`.
/// Needs at least as many columns as rows; a row whose every finite choice is taken gets `None`.
pub fn assign(cost: &[Vec<f64>]) -> Vec<Option<usize>> {
    let n = cost.len();
    if n == 0 {
        return Vec::new();
    }
    let m = cost[0].len();
    // a large finite stand-in for the forbidden pairs keeps the potentials finite
    let big = cost
        .iter()
        .flatten()
        .filter(|c| c.is_finite())
        .fold(0.0f64, |a, &c| a.max(c.abs()))
        .mul_add(2.0 * (n as f64 + 1.0), 1.0);
    let c = |r: usize, k: usize| if cost[r][k].is_finite() { cost[r][k] } else { big };
    // 1-based, column 0 a sentinel
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; m + 1]);
    let (mut p, mut way) = (vec![0usize; m + 1], vec![0usize; m + 1]);
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if !used[j] {
                    let cur = c(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; n];
    for j in 1..=m {
        if p[j] > 0 && cost[p[j] - 1][j - 1].is_finite() {
            out[p[j] - 1] = Some(j - 1);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_assignment_is_the_cheapest_by_brute_force() {
        let mut seed = 7u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % 1000) as f64 / 100.0
        };
        for _ in 0..200 {
            let (n, m) = (3, 5);
            let cost: Vec<Vec<f64>> = (0..n)
                .map(|_| {
                    (0..m)
                        .map(|_| {
                            let c = next();
                            if c > 8.0 { f64::INFINITY } else { c }
                        })
                        .collect()
                })
                .collect();
            let got = assign(&cost);
            let total = |a: &[Option<usize>]| -> f64 {
                a.iter().enumerate().map(|(r, c)| c.map_or(1e9, |c| cost[r][c])).sum()
            };
            // brute force over every injective choice
            let mut best = f64::INFINITY;
            for a in 0..m {
                for b in 0..m {
                    for c in 0..m {
                        if a != b && b != c && a != c {
                            let t = cost[0][a] + cost[1][b] + cost[2][c];
                            best = best.min(t);
                        }
                    }
                }
            }
            if best.is_finite() {
                assert!((total(&got) - best).abs() < 1e-9, "{cost:?}: {got:?} vs {best}");
            }
            let mut cols: Vec<usize> = got.iter().flatten().copied().collect();
            cols.sort_unstable();
            cols.dedup();
            assert_eq!(cols.len(), got.iter().flatten().count(), "a column taken twice");
        }
    }
}
