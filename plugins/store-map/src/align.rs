//! A run's map against the store's: which rigid motion of the floor (yaw, translation) puts the
//! run's products where the store map has them.
//!
//! The candidates are the pairs of a run item and a store item whose names are alike
//! ([`AlignConfig::min_similarity`], the mapping's normalised similarity). A rigid motion keeps
//! distances, so two candidates can come from one motion only if the two run items are as far
//! apart as the two store items ([`AlignConfig::inlier_m`] twice, at least
//! [`AlignConfig::min_baseline_m`] apart); each such pair of candidates gives a hypothesis, every
//! one of them is scored by the run items it puts within `inlier_m` of a store item of their
//! name (RANSAC, exhaustive up to [`AlignConfig::max_hypotheses`], beyond that a seeded sample,
//! so the answer never depends on anything but the maps), and the best is refined by least
//! squares over its inliers (2-D Kabsch). It is accepted only when enough run items agree
//! ([`AlignConfig::min_inliers`], and [`AlignConfig::min_inlier_share`] of the run items that
//! have a candidate): a run of another store, or of a robot carried away, agrees on a few
//! names by chance and is kept apart.

use serde::{Deserialize, Serialize};

/// A rigid motion of the floor: `p ↦ R(yaw) p + t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rigid2 {
    /// rad.
    pub yaw: f64,
    /// m.
    pub tx: f64,
    /// m.
    pub ty: f64,
}

impl Rigid2 {
    /// No motion.
    pub const IDENTITY: Self = Self { yaw: 0.0, tx: 0.0, ty: 0.0 };

    /// `p` moved.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (c * x - s * y + self.tx, s * x + c * y + self.ty)
    }

    /// `self ∘ other`: `other` first.
    pub fn compose(&self, other: &Self) -> Self {
        let (tx, ty) = self.apply(other.tx, other.ty);
        Self { yaw: wrap(self.yaw + other.yaw), tx, ty }
    }

    /// The motion back.
    pub fn inverse(&self) -> Self {
        let (s, c) = self.yaw.sin_cos();
        Self { yaw: -self.yaw, tx: -(c * self.tx + s * self.ty), ty: -(-s * self.tx + c * self.ty) }
    }

    /// The mean of `motions` (their yaws' circular mean, their translations' mean).
    pub fn mean(motions: &[Self]) -> Option<Self> {
        Self::mean_weighted(motions, &vec![1.0; motions.len()])
    }

    /// [`Rigid2::mean`] with a weight per motion (≥ 0; `None` also when they sum to 0).
    pub fn mean_weighted(motions: &[Self], w: &[f64]) -> Option<Self> {
        let sw: f64 = w.iter().take(motions.len()).sum();
        if motions.is_empty() || sw.is_nan() || sw <= 0.0 {
            return None;
        }
        let (mut s, mut c, mut tx, mut ty) = (0.0, 0.0, 0.0, 0.0);
        for (m, w) in motions.iter().zip(w) {
            (s, c) = (s + w * m.yaw.sin(), c + w * m.yaw.cos());
            (tx, ty) = (tx + w * m.tx, ty + w * m.ty);
        }
        Some(Self { yaw: s.atan2(c), tx: tx / sw, ty: ty / sw })
    }

    /// A robust [`Rigid2::mean_weighted`]: from the weighted medians of the yaws (about their
    /// circular mean) and of the translations, a few rounds of Cauchy-reweighted means, the
    /// scales 1.4826 × the median absolute deviations (at least 0.5° and 5 cm). One motion far
    /// from the others — a run whose heading at the start was off — moves it little.
    pub fn robust_mean(motions: &[Self], w: &[f64]) -> Option<Self> {
        let mut m = Self::mean_weighted(motions, w)?;
        let n = motions.len().min(w.len());
        if n < 3 {
            return Some(m);
        }
        let (motions, w) = (&motions[..n], &w[..n]);
        let yaw_of = |a: &Self, about: f64| wrap(a.yaw - about);
        let about = m.yaw;
        let yaws: Vec<f64> = motions.iter().map(|a| yaw_of(a, about)).collect();
        m = Self {
            yaw: wrap(about + weighted_median(&yaws, w)),
            tx: weighted_median(&motions.iter().map(|a| a.tx).collect::<Vec<_>>(), w),
            ty: weighted_median(&motions.iter().map(|a| a.ty).collect::<Vec<_>>(), w),
        };
        let mad = |v: Vec<f64>| {
            let mut v = v;
            v.sort_by(f64::total_cmp);
            1.4826 * v[v.len() / 2]
        };
        let s_yaw =
            mad(motions.iter().map(|a| yaw_of(a, m.yaw).abs()).collect()).max(0.5f64.to_radians());
        let s_t = mad(motions.iter().map(|a| (a.tx - m.tx).hypot(a.ty - m.ty)).collect()).max(0.05);
        for _ in 0..5 {
            // Cauchy at 2.385 scales: 95 % of the mean's efficiency where the motions scatter
            // normally
            let rw: Vec<f64> = motions
                .iter()
                .zip(w)
                .map(|(a, w)| {
                    let e = (yaw_of(a, m.yaw) / (2.385 * s_yaw)).powi(2)
                        + ((a.tx - m.tx).hypot(a.ty - m.ty) / (2.385 * s_t)).powi(2);
                    w / (1.0 + e)
                })
                .collect();
            m = Self::mean_weighted(motions, &rw)?;
        }
        Some(m)
    }

    /// The least-squares motion taking `from[k]` onto `to[k]` (2-D Kabsch; `None` for fewer
    /// than two points or all of them at one place).
    pub fn fit(from: &[(f64, f64)], to: &[(f64, f64)]) -> Option<Self> {
        Self::fit_weighted(from, to, &vec![1.0; from.len().min(to.len())])
    }

    /// [`Rigid2::fit`] with a weight per pair (≥ 0; `None` also when they sum to 0).
    pub fn fit_weighted(from: &[(f64, f64)], to: &[(f64, f64)], w: &[f64]) -> Option<Self> {
        let n = from.len().min(to.len()).min(w.len());
        let sw: f64 = w[..n].iter().sum();
        if n < 2 || sw.is_nan() || sw <= 0.0 {
            return None;
        }
        let mean = |v: &[(f64, f64)]| {
            let (sx, sy) =
                v[..n].iter().zip(w).fold((0.0, 0.0), |(a, b), (p, w)| (a + w * p.0, b + w * p.1));
            (sx / sw, sy / sw)
        };
        let (fa, ta) = (mean(from), mean(to));
        let (mut sxx, mut sxy) = (0.0, 0.0);
        for ((f, t), w) in from[..n].iter().zip(&to[..n]).zip(w) {
            let (ax, ay, bx, by) = (f.0 - fa.0, f.1 - fa.1, t.0 - ta.0, t.1 - ta.1);
            sxx += w * (ax * bx + ay * by);
            sxy += w * (ax * by - ay * bx);
        }
        if sxx.abs() + sxy.abs() < 1e-12 {
            return None;
        }
        let yaw = sxy.atan2(sxx);
        let (s, c) = yaw.sin_cos();
        Some(Self { yaw, tx: ta.0 - (c * fa.0 - s * fa.1), ty: ta.1 - (s * fa.0 + c * fa.1) })
    }
}

/// The weighted median of `v` (weights ≥ 0; `v` not empty).
fn weighted_median(v: &[f64], w: &[f64]) -> f64 {
    let mut p: Vec<(f64, f64)> = v.iter().copied().zip(w.iter().copied()).collect();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = p.iter().map(|q| q.1).sum::<f64>() / 2.0;
    let mut acc = 0.0;
    for q in &p {
        acc += q.1;
        if acc >= half {
            return q.0;
        }
    }
    p.last().map_or(0.0, |q| q.0)
}

fn wrap(a: f64) -> f64 {
    let t = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU);
    t - std::f64::consts::PI
}

/// A named point on the floor, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Named<'a> {
    pub name: &'a str,
    pub x: f64,
    pub y: f64,
}

/// How a run is aligned.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlignConfig {
    /// Names at least this alike (normalised) may be one product. Default 0.85 (the landmarks').
    pub min_similarity: f64,
    /// A run item this close to a store item of its name after the motion agrees with it, m.
    /// Default 0.75 (a run's map is off by its pose error: 0.5 m on the held-out runs).
    pub inlier_m: f64,
    /// Two candidates closer than this give no hypothesis (their direction is noise), m.
    /// Default 1.
    pub min_baseline_m: f64,
    /// At least this many run items must agree. Default 6.
    pub min_inliers: usize,
    /// And at least this share of the run items that have a candidate. Default 0.3.
    pub min_inlier_share: f64,
    /// Hypotheses tried at most (all of them below, a seeded sample above). Default 20000.
    pub max_hypotheses: usize,
}

impl Default for AlignConfig {
    fn default() -> Self {
        Self {
            min_similarity: 0.85,
            inlier_m: 0.75,
            min_baseline_m: 1.0,
            min_inliers: 6,
            min_inlier_share: 0.3,
            max_hypotheses: 20_000,
        }
    }
}

/// An accepted alignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    /// Run frame → store frame.
    pub motion: Rigid2,
    /// Run items with a candidate of their name in the store.
    pub candidates: usize,
    /// Run items that agree with the motion (index into the run, index into the store).
    pub inliers: Vec<(usize, usize)>,
    /// RMS distance of the inliers after the motion, m.
    pub rms_m: f64,
}

/// Why a run was not aligned (kept apart).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotAligned {
    #[error(
        "{candidates} of the run's {items} items have a name in the store map: too few to align (at least {min})"
    )]
    TooFewNames { items: usize, candidates: usize, min: usize },
    #[error(
        "the best motion puts {inliers} of {candidates} named items on their store item (needs {min} and {share:.0} %): not this store, or not this store as it was mapped"
    )]
    NoConsensus { candidates: usize, inliers: usize, min: usize, share: f64 },
}

/// A motion, its inliers (run index, store index) and their squared residuals' sum.
type Scored = (Rigid2, Vec<(usize, usize)>, f64);

/// Aligns `run` to `store` (see the module docs).
pub fn align(
    run: &[Named<'_>],
    store: &[Named<'_>],
    cfg: &AlignConfig,
) -> Result<Alignment, NotAligned> {
    // candidates of each run item
    let cand: Vec<Vec<usize>> = run
        .iter()
        .map(|r| {
            (0..store.len())
                .filter(|&j| {
                    store[j].name == r.name
                        || piggyback_mapping::names::similarity(r.name, store[j].name)
                            >= cfg.min_similarity
                })
                .collect()
        })
        .collect();
    let pairs: Vec<(usize, usize)> =
        cand.iter().enumerate().flat_map(|(i, c)| c.iter().map(move |&j| (i, j))).collect();
    let candidates = cand.iter().filter(|c| !c.is_empty()).count();
    if candidates < cfg.min_inliers.max(2) {
        return Err(NotAligned::TooFewNames {
            items: run.len(),
            candidates,
            min: cfg.min_inliers.max(2),
        });
    }
    let d = |a: &Named<'_>, b: &Named<'_>| (a.x - b.x).hypot(a.y - b.y);
    // the hypotheses: pairs of candidates a rigid motion can explain
    let mut hyps = Vec::new();
    for (k, &(i1, j1)) in pairs.iter().enumerate() {
        for &(i2, j2) in &pairs[k + 1..] {
            if i1 == i2 || j1 == j2 {
                continue;
            }
            let (dr, ds) = (d(&run[i1], &run[i2]), d(&store[j1], &store[j2]));
            if dr >= cfg.min_baseline_m && (dr - ds).abs() <= 2.0 * cfg.inlier_m {
                hyps.push([(i1, j1), (i2, j2)]);
            }
        }
    }
    if hyps.len() > cfg.max_hypotheses {
        // a seeded sample (splitmix64): the same maps give the same answer
        let mut state = 0x9e37_79b9_7f4a_7c15u64 ^ hyps.len() as u64;
        let mut next = || {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^ (z >> 31)
        };
        for k in 0..cfg.max_hypotheses {
            let pick = k + (next() % (hyps.len() - k) as u64) as usize;
            hyps.swap(k, pick);
        }
        hyps.truncate(cfg.max_hypotheses);
    }
    let score = |m: &Rigid2| {
        let mut inl = Vec::new();
        let mut sq = 0.0;
        for (i, c) in cand.iter().enumerate() {
            let (x, y) = m.apply(run[i].x, run[i].y);
            let best = c
                .iter()
                .map(|&j| (j, (store[j].x - x).hypot(store[j].y - y)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((j, e)) = best.filter(|b| b.1 <= cfg.inlier_m) {
                inl.push((i, j));
                sq += e * e;
            }
        }
        (inl, sq)
    };
    let mut best: Option<Scored> = None;
    for h in &hyps {
        let from: Vec<(f64, f64)> = h.iter().map(|&(i, _)| (run[i].x, run[i].y)).collect();
        let to: Vec<(f64, f64)> = h.iter().map(|&(_, j)| (store[j].x, store[j].y)).collect();
        let Some(m) = Rigid2::fit(&from, &to) else { continue };
        let (inl, sq) = score(&m);
        let better = match &best {
            None => true,
            Some((_, b, bsq)) => inl.len() > b.len() || (inl.len() == b.len() && sq < *bsq),
        };
        if better {
            best = Some((m, inl, sq));
        }
    }
    // refined over the inliers, twice (the inliers may change once)
    let (mut motion, mut inliers, mut sq) = best.unwrap_or((Rigid2::IDENTITY, Vec::new(), 0.0));
    for _ in 0..2 {
        let from: Vec<(f64, f64)> = inliers.iter().map(|&(i, _)| (run[i].x, run[i].y)).collect();
        let to: Vec<(f64, f64)> = inliers.iter().map(|&(_, j)| (store[j].x, store[j].y)).collect();
        let Some(m) = Rigid2::fit(&from, &to) else { break };
        let (inl, s) = score(&m);
        if inl.len() < inliers.len() {
            break;
        }
        (motion, inliers, sq) = (m, inl, s);
    }
    let need = cfg.min_inliers.max((cfg.min_inlier_share * candidates as f64).ceil() as usize);
    if inliers.len() < need {
        return Err(NotAligned::NoConsensus {
            candidates,
            inliers: inliers.len(),
            min: cfg.min_inliers,
            share: 100.0 * cfg.min_inlier_share,
        });
    }
    let rms_m = (sq / inliers.len() as f64).sqrt();
    Ok(Alignment { motion, candidates, inliers, rms_m })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fit_recovers_a_motion() {
        let m = Rigid2 { yaw: 0.3, tx: 1.0, ty: -2.0 };
        let from = [(0.0, 0.0), (3.0, 1.0), (-1.0, 4.0)];
        let to: Vec<(f64, f64)> = from.iter().map(|p| m.apply(p.0, p.1)).collect();
        let f = Rigid2::fit(&from, &to).unwrap();
        assert!((f.yaw - 0.3).abs() < 1e-12 && (f.tx - 1.0).abs() < 1e-12, "{f:?}");
        assert!((f.ty + 2.0).abs() < 1e-12);
        assert_eq!(Rigid2::fit(&from[..1], &to[..1]), None);
        // composition and inverse
        let back = m.inverse().compose(&m);
        assert!(back.yaw.abs() < 1e-12 && back.tx.abs() < 1e-12 && back.ty.abs() < 1e-12);
        let n = Rigid2 { yaw: -0.1, tx: 0.5, ty: 0.0 };
        let (x, y) = m.compose(&n).apply(2.0, 3.0);
        let (a, b) = n.apply(2.0, 3.0);
        let (ex, ey) = m.apply(a, b);
        assert!((x - ex).abs() < 1e-12 && (y - ey).abs() < 1e-12);
        let mean = Rigid2::mean(&[m, n]).unwrap();
        assert!((mean.yaw - 0.1).abs() < 1e-12 && (mean.tx - 0.75).abs() < 1e-12);
        assert_eq!(Rigid2::fit(&[(1.0, 1.0); 3], &[(2.0, 2.0); 3]), None);
    }
}
