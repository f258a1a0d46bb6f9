//! Robust per-name clustering of item observations into map items.
//!
//! Every observation is one sighting of a named item, back-projected into `map`. Observations
//! are grouped by [`normalize`]d name; within a name, observations closer than
//! [`ClusterParams::radius_m`] on the floor plane (xy) chain together (single linkage), so one
//! product stocked on two shelves far apart gives two clusters. Small clusters are dropped as
//! outliers, and each remaining cluster is summarised by a robust centre (see [`Cluster`]).

use std::collections::{BTreeMap, HashMap};

use nalgebra::Point3;

use crate::names::normalize;

/// One sighting of a named item.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The item's name, normalised by [`normalize`] (it is normalised again, which is
    /// idempotent, so a raw name also works).
    pub name: String,
    /// Where it was seen, in the `map` frame, metres.
    pub point: Point3<f64>,
    /// The capture that saw it (`Capture.id`).
    pub capture: u64,
    /// Its weight in the cluster's centre (e.g. a detection confidence), finite and > 0;
    /// observations with another weight are ignored.
    pub weight: f64,
}

/// What is wrong with [`ClusterParams`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClusterError {
    /// A parameter is out of range.
    #[error("cluster parameters: `{field}` is {value}; {fix}")]
    Invalid {
        /// The offending field.
        field: &'static str,
        /// Its value, as written.
        value: String,
        /// What a valid value looks like.
        fix: &'static str,
    },
}

/// Clustering parameters (TOML/JSON: every field optional, unknown fields refused).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClusterParams {
    /// Observations of one item closer than this on the floor plane (xy distance in `map`,
    /// metres) chain into one cluster (single linkage). Default 1.0 m.
    pub radius_m: f64,
    /// A cluster with fewer observations is dropped as an outlier. Default 2.
    pub min_observations: u32,
    /// A cluster seen by fewer distinct captures is dropped. Default 1.
    pub min_captures: u32,
}

impl Default for ClusterParams {
    fn default() -> Self {
        Self { radius_m: 1.0, min_observations: 2, min_captures: 1 }
    }
}

impl ClusterParams {
    /// Checks that `radius_m` is finite and positive.
    pub fn validate(&self) -> Result<(), ClusterError> {
        if !(self.radius_m.is_finite() && self.radius_m > 0.0) {
            return Err(ClusterError::Invalid {
                field: "radius_m",
                value: self.radius_m.to_string(),
                fix: "give the linking distance in metres, finite and > 0 (default 1.0)",
            });
        }
        Ok(())
    }
}

/// One map item: a cluster of observations of one name.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Cluster {
    /// The normalised name.
    pub name: String,
    /// Robust centre in `map`, metres: x and y the weighted geometric median of the
    /// observations' xy (Weiszfeld's iteration with the Vardi–Zhang step at data points,
    /// started at the coordinate-wise weighted median), z the weighted median of their z. An
    /// outlier far from the others pulls the geometric median by at most its weight's share of
    /// the total, not by its distance.
    pub position: [f64; 3],
    /// How many observations the cluster holds.
    pub observations: u32,
    /// RMS xy distance of the observations from `position`, metres (unweighted).
    pub spread_m: f64,
    /// The captures that saw it, sorted, without duplicates.
    pub captures: Vec<u64>,
}

/// Clusters observations per name (see the module doc).
///
/// Observations with a non-finite point, a weight that is not finite and > 0, or an empty
/// normalised name are ignored. Components with fewer than `min_observations` observations or
/// fewer than `min_captures` distinct captures are dropped. The output is sorted by name, then
/// by most observations, then by x and y, and does not depend on the order of `obs`. Invalid
/// parameters are logged; a radius that is not positive (or NaN) links nothing.
///
/// Cost: a grid of `radius_m` cells finds the neighbours, so it is about linear in the number
/// of observations unless many of them share a cell (quadratic within a cell).
pub fn cluster(obs: &[Observation], params: &ClusterParams) -> Vec<Cluster> {
    if let Err(err) = params.validate() {
        tracing::warn!(%err, "clustering with invalid parameters");
    }
    let mut by_name: BTreeMap<String, Vec<&Observation>> = BTreeMap::new();
    let mut ignored = 0usize;
    for o in obs {
        let finite = o.point.iter().all(|c| c.is_finite());
        let name = normalize(&o.name);
        let usable = finite && o.weight.is_finite() && o.weight > 0.0 && !name.is_empty();
        if !usable {
            ignored += 1;
            continue;
        }
        by_name.entry(name).or_default().push(o);
    }
    if ignored > 0 {
        tracing::debug!(
            ignored,
            "observations without a finite point, a positive weight or a name"
        );
    }
    let mut out = Vec::new();
    let mut dropped = 0usize;
    for (name, mut members) in by_name {
        // A canonical order, so that the result is the same for any order of the input.
        members.sort_by(|a, b| canonical_order(a, b));
        for component in components(&members, params.radius_m) {
            let points: Vec<&Observation> = component.iter().map(|&k| members[k]).collect();
            let mut captures: Vec<u64> = points.iter().map(|o| o.capture).collect();
            captures.sort_unstable();
            captures.dedup();
            if points.len() < params.min_observations as usize
                || captures.len() < params.min_captures as usize
            {
                dropped += 1;
                continue;
            }
            out.push(summarise(name.clone(), &points, captures));
        }
    }
    if dropped > 0 {
        tracing::debug!(dropped, "clusters below min_observations / min_captures dropped");
    }
    out.sort_by(|a, b| {
        a.name
            .cmp(&b.name)
            .then(b.observations.cmp(&a.observations))
            .then(a.position[0].total_cmp(&b.position[0]))
            .then(a.position[1].total_cmp(&b.position[1]))
            .then(a.position[2].total_cmp(&b.position[2]))
    });
    out
}

fn canonical_order(a: &Observation, b: &Observation) -> std::cmp::Ordering {
    a.point
        .x
        .total_cmp(&b.point.x)
        .then(a.point.y.total_cmp(&b.point.y))
        .then(a.point.z.total_cmp(&b.point.z))
        .then(a.capture.cmp(&b.capture))
        .then(a.weight.total_cmp(&b.weight))
}

/// Disjoint-set forest with path halving and union by size.
struct UnionFind {
    parent: Vec<usize>,
    size: Vec<usize>,
}

impl UnionFind {
    fn new(n: usize) -> Self {
        Self { parent: (0..n).collect(), size: vec![1; n] }
    }

    fn find(&mut self, mut k: usize) -> usize {
        while self.parent[k] != k {
            self.parent[k] = self.parent[self.parent[k]];
            k = self.parent[k];
        }
        k
    }

    fn union(&mut self, a: usize, b: usize) {
        let (mut a, mut b) = (self.find(a), self.find(b));
        if a == b {
            return;
        }
        if self.size[a] < self.size[b] {
            std::mem::swap(&mut a, &mut b);
        }
        self.parent[b] = a;
        self.size[a] += self.size[b];
    }
}

/// Connected components of `points` where xy distance < `radius` links two points; each
/// component's indices ascending, components ordered by their first index.
fn components(points: &[&Observation], radius: f64) -> Vec<Vec<usize>> {
    let n = points.len();
    let mut sets = UnionFind::new(n);
    if radius > 0.0 {
        let r2 = radius * radius;
        let cell = |p: &Point3<f64>| {
            // `as` saturates (and maps an infinite radius's 0/∞ = 0 to cell 0).
            ((p.x / radius).floor() as i64, (p.y / radius).floor() as i64)
        };
        let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for (k, o) in points.iter().enumerate() {
            grid.entry(cell(&o.point)).or_default().push(k);
        }
        for (k, o) in points.iter().enumerate() {
            let (cx, cy) = cell(&o.point);
            for dx in -1i64..=1 {
                for dy in -1i64..=1 {
                    let Some(others) = grid.get(&(cx.saturating_add(dx), cy.saturating_add(dy)))
                    else {
                        continue;
                    };
                    for &m in others {
                        if m > k {
                            let d = points[m].point - o.point;
                            if d.x * d.x + d.y * d.y < r2 {
                                sets.union(k, m);
                            }
                        }
                    }
                }
            }
        }
    }
    let mut index_of_root: HashMap<usize, usize> = HashMap::new();
    let mut out: Vec<Vec<usize>> = Vec::new();
    for k in 0..n {
        let root = sets.find(k);
        let slot = *index_of_root.entry(root).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[slot].push(k);
    }
    out
}

fn summarise(name: String, points: &[&Observation], captures: Vec<u64>) -> Cluster {
    let xy: Vec<[f64; 2]> = points.iter().map(|o| [o.point.x, o.point.y]).collect();
    let weights: Vec<f64> = points.iter().map(|o| o.weight).collect();
    let [x, y] = geometric_median(&xy, &weights);
    let zs: Vec<f64> = points.iter().map(|o| o.point.z).collect();
    let z = weighted_median(&zs, &weights);
    let sum_sq: f64 = xy.iter().map(|p| (p[0] - x).powi(2) + (p[1] - y).powi(2)).sum();
    let spread_m = (sum_sq / points.len() as f64).sqrt();
    Cluster {
        name,
        position: [x, y, z],
        observations: u32::try_from(points.len()).unwrap_or(u32::MAX),
        spread_m,
        captures,
    }
}

/// The weighted median: the smallest value whose cumulative weight reaches half the total (the
/// mean of it and the next value when it reaches exactly half). Weights positive; values
/// non-empty.
fn weighted_median(values: &[f64], weights: &[f64]) -> f64 {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let half = 0.5 * weights.iter().sum::<f64>();
    let mut cumulative = 0.0;
    for (rank, &k) in order.iter().enumerate() {
        cumulative += weights[k];
        if cumulative >= half {
            if cumulative == half
                && let Some(&next) = order.get(rank + 1)
            {
                return 0.5 * (values[k] + values[next]);
            }
            return values[k];
        }
    }
    order.last().map_or(f64::NAN, |&k| values[k])
}

/// Stop when a Weiszfeld step moves the estimate less than this, metres.
const MEDIAN_TOLERANCE_M: f64 = 1e-10;
/// At most this many Weiszfeld steps.
const MEDIAN_MAX_ITERATIONS: usize = 500;

/// The weighted geometric median of 2D points (the point minimising Σ wᵢ‖pᵢ − c‖), by
/// Weiszfeld's iteration with Vardi and Zhang's step at data points, started at the
/// coordinate-wise weighted median.
fn geometric_median(points: &[[f64; 2]], weights: &[f64]) -> [f64; 2] {
    let xs: Vec<f64> = points.iter().map(|p| p[0]).collect();
    let ys: Vec<f64> = points.iter().map(|p| p[1]).collect();
    let mut c = [weighted_median(&xs, weights), weighted_median(&ys, weights)];
    for _ in 0..MEDIAN_MAX_ITERATIONS {
        let mut num = [0.0, 0.0];
        let mut den = 0.0;
        let mut pull = [0.0, 0.0];
        let mut coincident = 0.0;
        for (p, &w) in points.iter().zip(weights) {
            let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
            let d = dx.hypot(dy);
            if d <= 1e-15 {
                coincident += w;
                continue;
            }
            let k = w / d;
            num[0] += k * p[0];
            num[1] += k * p[1];
            den += k;
            pull[0] += k * dx;
            pull[1] += k * dy;
        }
        if den <= 0.0 {
            break; // every point is at c
        }
        let t = [num[0] / den, num[1] / den];
        let next = if coincident > 0.0 {
            let r = pull[0].hypot(pull[1]);
            if r <= coincident {
                break; // the data point under c is the median
            }
            let g = coincident / r;
            [(1.0 - g) * t[0] + g * c[0], (1.0 - g) * t[1] + g * c[1]]
        } else {
            t
        };
        let step = (next[0] - c[0]).hypot(next[1] - c[1]);
        c = next;
        if step < MEDIAN_TOLERANCE_M {
            break;
        }
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(name: &str, x: f64, y: f64, z: f64, capture: u64) -> Observation {
        Observation { name: name.into(), point: Point3::new(x, y, z), capture, weight: 1.0 }
    }

    /// A deterministic pseudo-random number in [−1, 1) (a small LCG; no dependency).
    fn jitter(state: &mut u64) -> f64 {
        *state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
    }

    fn group(name: &str, x: f64, y: f64, n: usize, r: f64, seed: u64) -> Vec<Observation> {
        let mut s = seed;
        (0..n)
            .map(|k| {
                let (dx, dy, dz) = (jitter(&mut s) * r, jitter(&mut s) * r, jitter(&mut s) * r);
                obs(name, x + dx, y + dy, 0.5 + dz, k as u64)
            })
            .collect()
    }

    #[test]
    fn defaults_and_validation() {
        let p = ClusterParams::default();
        assert_eq!((p.radius_m, p.min_observations, p.min_captures), (1.0, 2, 1));
        assert_eq!(p.validate(), Ok(()));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let err = ClusterParams { radius_m: bad, ..p }.validate().unwrap_err();
            assert!(err.to_string().contains("`radius_m`"), "{err}");
        }
        let parsed: ClusterParams = toml::from_str("radius_m = 0.5").unwrap();
        assert_eq!(parsed, ClusterParams { radius_m: 0.5, ..p });
        assert!(toml::from_str::<ClusterParams>("radius = 0.5").is_err());
    }

    #[test]
    fn one_name_on_two_shelves_gives_two_clusters() {
        let mut all = group("Oat Milk", 0.0, 0.0, 10, 0.05, 1);
        all.extend(group("oat milks", 5.0, 2.0, 6, 0.05, 2));
        let out = cluster(&all, &ClusterParams::default());
        assert_eq!(out.len(), 2);
        assert!(out.iter().all(|c| c.name == "oat milk"));
        assert_eq!((out[0].observations, out[1].observations), (10, 6));
        assert!(out[0].position[0].abs() < 0.05 && out[0].position[1].abs() < 0.05);
        assert!((out[1].position[0] - 5.0).abs() < 0.05 && (out[1].position[1] - 2.0).abs() < 0.05);
        assert!(out[0].spread_m < 0.08);
        assert_eq!(out[0].captures, (0..10).collect::<Vec<u64>>());
    }

    #[test]
    fn chains_link_within_the_radius_only() {
        // 0.9 m steps chain with a 1 m radius; a 1.1 m gap splits.
        let all = [
            obs("a", 0.0, 0.0, 0.0, 1),
            obs("a", 0.9, 0.0, 0.0, 2),
            obs("a", 1.8, 0.0, 0.0, 3),
            obs("a", 2.9, 0.0, 0.0, 4),
            obs("a", 3.8, 0.0, 0.0, 5),
        ];
        let p = ClusterParams { min_observations: 1, ..ClusterParams::default() };
        let out = cluster(&all, &p);
        assert_eq!(out.iter().map(|c| c.observations).collect::<Vec<_>>(), [3, 2]);
        // z does not count towards the distance.
        let stacked = [obs("b", 0.0, 0.0, 0.0, 1), obs("b", 0.0, 0.0, 3.0, 2)];
        assert_eq!(cluster(&stacked, &p).len(), 1);
    }

    #[test]
    fn a_single_far_outlier_is_dropped() {
        let mut all = group("coffee", 1.0, 1.0, 12, 0.05, 3);
        all.push(obs("coffee", 9.0, -4.0, 0.5, 99));
        let out = cluster(&all, &ClusterParams::default());
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].observations, 12);
        assert!(!out[0].captures.contains(&99));
    }

    #[test]
    fn an_outlier_within_the_radius_barely_moves_the_centre() {
        let inliers = group("tea", 2.0, 3.0, 20, 0.05, 4);
        let base = cluster(&inliers, &ClusterParams::default());
        let mut with = inliers.clone();
        with.push(obs("tea", 2.8, 3.0, 0.5, 77)); // 0.8 m off, within the 1 m radius
        let moved = cluster(&with, &ClusterParams::default());
        assert_eq!((base.len(), moved.len()), (1, 1));
        assert_eq!(moved[0].observations, 21);
        let (a, b) = (base[0].position, moved[0].position);
        let shift = (a[0] - b[0]).hypot(a[1] - b[1]);
        assert!(shift < 0.05, "centre moved {shift} m");
        // A plain mean would have moved by about 0.8 / 21 ≈ 3.8 cm; the median moves far less.
        assert!(shift < 0.02, "centre moved {shift} m");
        assert!((a[0] - 2.0).abs() < 0.05 && (a[1] - 3.0).abs() < 0.05);
    }

    #[test]
    fn min_captures_counts_distinct_captures() {
        let all =
            [obs("x", 0.0, 0.0, 0.0, 7), obs("x", 0.1, 0.0, 0.0, 7), obs("x", 0.2, 0.0, 0.0, 7)];
        let p = ClusterParams { min_captures: 2, ..ClusterParams::default() };
        assert!(cluster(&all, &p).is_empty());
        let out = cluster(&all, &ClusterParams::default());
        assert_eq!(out[0].captures, [7]);
        assert_eq!(out[0].observations, 3);
    }

    #[test]
    fn output_is_sorted_and_independent_of_input_order() {
        let mut all = group("b item", 0.0, 0.0, 5, 0.1, 5);
        all.extend(group("a item", 3.0, 0.0, 4, 0.1, 6));
        all.extend(group("b item", 10.0, 0.0, 9, 0.1, 7));
        all.extend(group("a item", -6.0, 1.0, 4, 0.1, 8));
        let reference = cluster(&all, &ClusterParams::default());
        let names: Vec<(&str, u32)> =
            reference.iter().map(|c| (c.name.as_str(), c.observations)).collect();
        assert_eq!(names, [("a item", 4), ("a item", 4), ("b item", 9), ("b item", 5)]);
        assert!(reference[0].position[0] < reference[1].position[0]);
        let mut state = 42u64;
        for _ in 0..10 {
            // Fisher–Yates with the test LCG.
            let mut shuffled = all.clone();
            for k in (1..shuffled.len()).rev() {
                let r = ((jitter(&mut state) + 1.0) / 2.0 * (k + 1) as f64) as usize;
                shuffled.swap(k, r.min(k));
            }
            assert_eq!(cluster(&shuffled, &ClusterParams::default()), reference);
        }
    }

    #[test]
    fn invalid_observations_are_ignored() {
        let mut all = group("jam", 0.0, 0.0, 3, 0.05, 9);
        all.push(obs("jam", f64::NAN, 0.0, 0.0, 50));
        all.push(Observation { weight: 0.0, ..obs("jam", 0.0, 0.0, 0.0, 51) });
        all.push(Observation { weight: f64::INFINITY, ..obs("jam", 0.0, 0.0, 0.0, 52) });
        all.push(obs("!!", 0.0, 0.0, 0.0, 53));
        let out = cluster(&all, &ClusterParams::default());
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].observations, 3);
        assert!(out[0].position.iter().all(|c| c.is_finite()));
    }

    #[test]
    fn weights_pull_the_centre() {
        let heavy = Observation { weight: 10.0, ..obs("w", 1.0, 0.0, 1.0, 1) };
        let all = [obs("w", 0.0, 0.0, 0.0, 2), heavy, obs("w", 0.2, 0.0, 0.0, 3)];
        let out = cluster(&all, &ClusterParams::default());
        assert!((out[0].position[0] - 1.0).abs() < 1e-6, "{:?}", out[0].position);
        assert_eq!(out[0].position[2], 1.0);
    }

    #[test]
    fn geometric_median_closed_forms() {
        // Square corners: the centre.
        let sq = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]];
        let c = geometric_median(&sq, &[1.0; 4]);
        assert!((c[0] - 0.5).abs() < 1e-8 && (c[1] - 0.5).abs() < 1e-8, "{c:?}");
        // Equilateral triangle plus its centroid: the centroid (a data point).
        let h = 3f64.sqrt() / 2.0;
        let tri = [[0.0, 0.0], [1.0, 0.0], [0.5, h], [0.5, h / 3.0]];
        let c = geometric_median(&tri, &[1.0; 4]);
        assert!((c[0] - 0.5).abs() < 1e-8 && (c[1] - h / 3.0).abs() < 1e-8, "{c:?}");
        // One point.
        assert_eq!(geometric_median(&[[2.0, 3.0]], &[1.0]), [2.0, 3.0]);
        // Collinear: the middle one.
        let line = [[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]];
        let c = geometric_median(&line, &[1.0; 3]);
        assert!((c[0] - 1.0).abs() < 1e-9 && c[1].abs() < 1e-12, "{c:?}");
    }

    #[test]
    fn weighted_median_cases() {
        assert_eq!(weighted_median(&[3.0, 1.0, 2.0], &[1.0; 3]), 2.0);
        assert_eq!(weighted_median(&[1.0, 2.0, 3.0, 4.0], &[1.0; 4]), 2.5);
        assert_eq!(weighted_median(&[1.0, 2.0, 3.0], &[1.0, 1.0, 5.0]), 3.0);
    }
}
