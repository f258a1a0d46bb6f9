//! The classical alternative: a pose graph closed at the dock.
//!
//! **Nodes** `x_k = (x, y, ψ)` at the (decimated, `rate_hz`) poses; the first node is the
//! dock and stays fixed (it is the gauge: the map's origin is where the run began).
//!
//! **Odometry edges** between consecutive nodes `i → j`: the measured relative pose
//! `z = (R(ψ_i)ᵀ(p_j − p_i), wrap(ψ_j − ψ_i))` of the input, residual
//! `e = (R(ψ̂_i)ᵀ(p̂_j − p̂_i) − z_p, wrap(ψ̂_j − ψ̂_i − z_ψ))`. Its information is block
//! diagonal:
//!
//! * position: the growth of the filter's position covariance between the two poses,
//!   `P_j − P_i` (each `pb::Pose2D.covariance` is the row-major 3×3 of `(x, y, ψ)`; a missing,
//!   malformed or non-finite one counts as unknown), rotated into node `i`'s body frame, its
//!   eigenvalues floored by `pos_floor_m_per_sqrt_m² · distance + pos_floor_m_per_sqrt_s² · dt`
//!   (the growth of a filter fed only velocities is positive, but a smoothed trajectory's need
//!   not be, and an unknown one is taken as the floor alone);
//! * heading: a random walk of density `yaw_rw_deg_per_sqrt_s`, variance `q_ψ · dt`. The
//!   covariance's own yaw entry is not used: the odometry writes a constant there (VQF reports
//!   no heading uncertainty), not a growing variance.
//!
//! **The dock edge** from the last node to the first: relative pose `(0, 0, 0)`, σ
//! `dock_sigma_m` in position and `dock_yaw_sigma_deg` in heading (heading only with
//! `dock_yaw = true`: the robot docks facing the way it left).
//!
//! **Factors.** The graph is a list of [`Factor`]s, each a relative-pose measurement between
//! two nodes (and the calibration node, below) with its information and its kind (odometry,
//! dock, landmark, gauge, prior); the normal matrix's block pattern is made from the factors,
//! so a factor between any nodes has its place.
//!
//! **The calibration node** (with landmarks; [`crate::landmarks`]'s `speed_scale_sigma`,
//! `camera_yaw_sigma_deg` and `depth_scale_sigma`): one more node `(s, δ, k)` that every
//! odometry and landmark factor depends on. `s` is the run's speed scale: an odometry factor
//! measures `s · z_p` (the network's speed is off by a factor per run, 0.7–1.2 on the held-out
//! runs), and a landmark factor's part carried by the odometry likewise; `δ` is the camera's yaw
//! on the robot beyond its extrinsic: the sighting's point is turned by `R(δ)` (about
//! `base_link`'s origin: the camera's offset from it turns by the same few tenths of a degree,
//! millimetres); `k` is the depth's scale over the run: the sighting's point is scaled by `k`
//! (monocular metric depth is biased per scene). The landmarks observe only the ratio `s / k`
//! (a product seen from two places measures the distance between them in the depth's metres), so
//! the priors decide how the run's one scale is shared between the odometry and the depth: they
//! hold the states at `(1, 0, 1)` with those σ (not robust), and the node is in a graph only
//! with landmarks. Its marginal σ comes from the factor at the solution (the node is
//! eliminated last: the inverse of its diagonal block's `L Lᵀ`). The poses between nodes follow
//! with their offsets scaled by `s`; the mapping places the products with `δ` and `k`
//! (`Trajectory.camera_yaw_rad`, `Trajectory.depth_scale`).
//!
//! **Robust loss** (`robust`, `robust_scale`): every factor's squared Mahalanobis residual `s`
//! goes through a kernel `ρ(s)` — Cauchy `c² ln(1 + s/c²)` (the default) or Huber (`s` up to
//! `c²`, then `2c√s − c²`), `c = robust_scale` σ — minimised by iteratively reweighted least
//! squares inside Levenberg–Marquardt (each factor weighted by `ρ'(s)` at the current state):
//! one wrong constraint that the dock tests let through is down-weighted instead of bending the
//! run. The report counts the factors whose final weight is below ½.
//!
//! **Solver.** Levenberg–Marquardt (Marquardt's scaling: `H + λ diag(H)`), the state updated
//! additively (headings unwrapped, residuals wrapped). The normal matrix is assembled into a
//! `nalgebra-sparse` CSC pattern made once from the factors, factored symbolically once, and
//! each iteration refactors the values and solves. With the first node fixed the odometry chain
//! and the dock factor give a block-tridiagonal matrix, whose Cholesky factor has no fill-in;
//! with landmarks the nodes are eliminated in time order, each landmark after the last pose
//! that sees it, the calibration node last (`elimination_order`). Iterations stop when the
//! relative cost decrease falls below 1e-10, the step below 1e-9, or after `max_iterations`.
//!
//! **Between nodes** a pose follows its two neighbouring nodes rigidly: its offset from each
//! node (in the input) is carried by that node's refined pose, and the two results are blended
//! linearly in time; at a node this is the node.

use nalgebra::{DMatrix, Matrix2, Matrix3, Vector3};
use nalgebra_sparse::CscMatrix;
use nalgebra_sparse::factorization::CscCholesky;

use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::pb;

use crate::config::{LoopClosureError, PoseGraphConfig, Robust};
use crate::dock::{floored, position_covariance};
use crate::{P3, segments};

/// Smallest variances an edge may have (keeps the system well conditioned for repeated poses).
const MIN_POS_VAR_M2: f64 = 1e-8;
const MIN_YAW_VAR_RAD2: f64 = 1e-10;

/// What a factor stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FactorKind {
    /// Consecutive nodes: the odometry's relative pose.
    Odometry,
    /// The last node back on the first: the dock return.
    Dock,
    /// A pose node's sighting of a landmark node ([`crate::landmarks`]): the product's position
    /// in the pose's frame; the heading carries no information.
    Landmark,
    /// A landmark node's orientation, which nothing observes, held at 0 (its gauge).
    LandmarkGauge,
    /// The calibration node's prior: speed scale 1, camera yaw 0 (not robust).
    Calibration,
}

/// How a factor's position measurement depends on the calibration node `(s, δ, k)`: it is
/// `s · odo + k · R(δ) · cam` — the part the odometry carried scaled by the run's speed scale,
/// the part the camera measured rotated by its yaw on the robot and scaled by the depth's scale
/// (at `s = 1, δ = 0, k = 1`, `z`'s position).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cal {
    pub odo: nalgebra::Vector2<f64>,
    pub cam: nalgebra::Vector2<f64>,
}

/// The run's calibration as the landmarks observe it, with its marginal σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// True distance over the odometry's (1: the odometry's speeds are right).
    pub speed_scale: f64,
    pub speed_scale_sigma: f64,
    /// The camera's yaw on the robot beyond its configured extrinsic, rad (positive: the
    /// camera looks left of where it was thought to).
    pub camera_yaw_rad: f64,
    pub camera_yaw_sigma_rad: f64,
    /// True range over the depth's (1: the depth is metric).
    pub depth_scale: f64,
    pub depth_scale_sigma: f64,
}

/// One relative-pose factor `i → j`: measurement, information, kind.
pub(crate) struct Factor {
    pub kind: FactorKind,
    pub i: usize,
    pub j: usize,
    pub z: Vector3<f64>,
    pub info: Matrix3<f64>,
    /// The measurement's dependence on the calibration (when the graph has that node).
    pub cal: Option<Cal>,
}

/// The pose graph's result, before the protobuf wrapping.
pub(crate) struct GraphResult {
    pub poses: Vec<P3>,
    pub iterations: usize,
    /// Robust cost at the input and at the solution.
    pub cost_before: f64,
    pub cost: f64,
    /// Factors whose final robust weight is below ½.
    pub down_weighted: usize,
    /// The dock factor at the solution: residual (m, rad) and robust weight.
    pub dock_residual: Option<(f64, f64, f64)>,
    /// The landmarks' positions at the solution (frame of the first node's map).
    pub landmarks: Vec<[f64; 2]>,
    /// Landmark factors whose final robust weight is below ½.
    pub landmark_outliers: usize,
    /// The speed scale and camera yaw, when estimated.
    pub calibration: Option<Calibration>,
}

/// The landmarks a graph is built with: the run's sightings and their association.
pub(crate) struct LandmarkInput<'a> {
    pub sightings: &'a [crate::landmarks::Sighting],
    pub landmarks: &'a [crate::landmarks::Landmark],
    pub cfg: &'a crate::landmarks::LandmarkConfig,
}

/// The landmark nodes (numbered from `first`) and their factors, on the input poses: each
/// sighting from the pose node nearest its frame's time, carried to that node by the odometry.
fn landmark_factors(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    first: usize,
    lm: &LandmarkInput<'_>,
) -> (Vec<[f64; 3]>, Vec<Factor>) {
    let mut init = Vec::new();
    let mut factors = Vec::new();
    let node_t: Vec<u64> = nodes.iter().map(|&i| pb_poses[i].t_ns).collect();
    let x0 = input[nodes[0]];
    for l in lm.landmarks {
        let id = first + init.len();
        let mut sum = nalgebra::Vector2::zeros();
        let mut used = 0usize;
        for &k in &l.sightings {
            let s = &lm.sightings[k];
            let Some(f) = crate::landmarks::pose_at(pb_poses, s.t_ns) else { continue };
            let w = nalgebra::Vector2::new(f.x, f.y) + rot_t(f.yaw).transpose() * s.point;
            // the nearest node in time
            let at = node_t.partition_point(|&t| t < s.t_ns);
            let kn = match (at.checked_sub(1), node_t.get(at)) {
                (Some(a), Some(&tb)) if s.t_ns - node_t[a] <= tb - s.t_ns => a,
                (_, Some(_)) => at,
                (Some(a), None) => a,
                (None, None) => continue,
            };
            let pn = input[nodes[kn]];
            let rn = rot_t(pn.yaw);
            let r_nf = rn * rot_t(f.yaw).transpose();
            // the odometry's part (node to frame) and the camera's (frame to product)
            let odo = rn * (nalgebra::Vector2::new(f.x - pn.x, f.y - pn.y));
            let cam = r_nf * s.point;
            let z = odo + cam;
            let cov = r_nf * lm.cfg.covariance(&s.point) * r_nf.transpose();
            let Some(ip) = cov.try_inverse() else { continue };
            let mut info = Matrix3::zeros();
            info.fixed_view_mut::<2, 2>(0, 0).copy_from(&ip);
            factors.push(Factor {
                kind: FactorKind::Landmark,
                i: kn,
                j: id,
                z: Vector3::new(z.x, z.y, 0.0),
                info,
                cal: Some(Cal { odo, cam }),
            });
            sum += w;
            used += 1;
        }
        let mean = sum / used.max(1) as f64;
        factors.push(Factor {
            kind: FactorKind::LandmarkGauge,
            i: 0,
            j: id,
            z: Vector3::new(0.0, 0.0, -x0.yaw),
            info: Matrix3::from_diagonal(&Vector3::new(0.0, 0.0, 1.0)),
            cal: None,
        });
        init.push([mean.x, mean.y, 0.0]);
    }
    (init, factors)
}

/// `R(yaw)ᵀ`: a vector of the odometry frame in a pose's body frame.
pub(crate) fn rot_t(yaw: f64) -> Matrix2<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix2::new(c, s, -s, c)
}

/// The odometry factors between consecutive nodes.
fn odometry_factors(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    cfg: &PoseGraphConfig,
) -> Vec<Factor> {
    let yaw_q = cfg.yaw_rw_deg_per_sqrt_s.to_radians().powi(2);
    let mut factors = Vec::with_capacity(nodes.len());
    for k in 1..nodes.len() {
        let (a, b) = (nodes[k - 1], nodes[k]);
        let (pa, pb_) = (input[a], input[b]);
        let dt = (pb_poses[b].t_ns - pb_poses[a].t_ns) as f64 * 1e-9;
        let d = nalgebra::Vector2::new(pb_.x - pa.x, pb_.y - pa.y);
        let rt = rot_t(pa.yaw);
        let zp = rt * d;
        let floor = (cfg.pos_floor_m_per_sqrt_m.powi(2) * d.norm()
            + cfg.pos_floor_m_per_sqrt_s.powi(2) * dt)
            .max(MIN_POS_VAR_M2);
        let growth = match (position_covariance(&pb_poses[a]), position_covariance(&pb_poses[b])) {
            (Some(ca), Some(cb)) => Some(rt * (cb - ca) * rt.transpose()),
            _ => None,
        };
        let ip =
            floored(growth, floor).try_inverse().unwrap_or_else(|| Matrix2::identity() / floor);
        let mut info = Matrix3::zeros();
        info.fixed_view_mut::<2, 2>(0, 0).copy_from(&ip);
        info[(2, 2)] = 1.0 / (yaw_q * dt).max(MIN_YAW_VAR_RAD2);
        factors.push(Factor {
            kind: FactorKind::Odometry,
            i: k - 1,
            j: k,
            z: Vector3::new(zp.x, zp.y, wrap_angle(pb_.yaw - pa.yaw)),
            info,
            cal: Some(Cal { odo: zp, cam: nalgebra::Vector2::zeros() }),
        });
    }
    factors
}

/// The dock factor from the last node to the first: `(0, 0, 0)`, heading only with
/// `with_heading`.
fn dock_factor(n: usize, cfg: &PoseGraphConfig, with_heading: bool) -> Factor {
    let ip = 1.0 / cfg.dock_sigma_m.powi(2);
    let iy = if with_heading { 1.0 / cfg.dock_yaw_sigma_deg.to_radians().powi(2) } else { 0.0 };
    Factor {
        kind: FactorKind::Dock,
        i: 0,
        j: n - 1,
        z: Vector3::zeros(),
        info: Matrix3::from_diagonal(&Vector3::new(ip, ip, iy)),
        cal: None,
    }
}

/// The calibration node `c`'s prior: `(1, 0, 1)` with σ `speed_scale_sigma`,
/// `camera_yaw_sigma_deg` and `depth_scale_sigma`; a state whose σ is 0 is not estimated (held,
/// see [`Graph::free`]).
fn calibration_prior(c: usize, cfg: &crate::landmarks::LandmarkConfig) -> Factor {
    let info = |sigma: f64| if sigma > 0.0 { 1.0 / (sigma * sigma) } else { 1.0 };
    Factor {
        kind: FactorKind::Calibration,
        i: 0,
        j: c,
        z: Vector3::new(1.0, 0.0, 1.0),
        info: Matrix3::from_diagonal(&Vector3::new(
            info(cfg.speed_scale_sigma),
            info(cfg.camera_yaw_sigma_deg.to_radians()),
            info(cfg.depth_scale_sigma),
        )),
        cal: None,
    }
}

/// Residual and Jacobians (w.r.t. node `i`, node `j`) of a relative-pose edge.
fn residual(
    xi: &[f64; 3],
    xj: &[f64; 3],
    z: &Vector3<f64>,
) -> (Vector3<f64>, Matrix3<f64>, Matrix3<f64>) {
    let (s, c) = xi[2].sin_cos();
    let dx = xj[0] - xi[0];
    let dy = xj[1] - xi[1];
    let e = Vector3::new(
        c * dx + s * dy - z[0],
        -s * dx + c * dy - z[1],
        wrap_angle(xj[2] - xi[2] - z[2]),
    );
    #[rustfmt::skip]
    let ja = Matrix3::new(
        -c, -s, -s * dx + c * dy,
        s, -c, -c * dx - s * dy,
        0.0, 0.0, -1.0,
    );
    #[rustfmt::skip]
    let jb = Matrix3::new(
        c, s, 0.0,
        -s, c, 0.0,
        0.0, 0.0, 1.0,
    );
    (e, ja, jb)
}

/// A factor's residual at `x` and its Jacobians w.r.t. its nodes ([`Graph::nodes`]: `i`, `j`,
/// and the calibration node `cal` with the factor's [`Cal`]); `free` masks the calibration's
/// states that are not estimated.
fn linearize(
    f: &Factor,
    x: &[[f64; 3]],
    cal: Option<usize>,
    free: [bool; 3],
) -> (Vector3<f64>, [Matrix3<f64>; 3]) {
    if f.kind == FactorKind::Calibration {
        let e = Vector3::from(x[f.j]) - f.z;
        return (e, [Matrix3::zeros(), Matrix3::identity(), Matrix3::zeros()]);
    }
    let (z, jc) = match (f.cal, cal) {
        (Some(p), Some(c)) => {
            let [s, d, k] = x[c];
            let rc = rot_t(d).transpose() * p.cam;
            let zp = p.odo * s + rc * k;
            // ∂e/∂s = −odo, ∂e/∂δ = −k·R'(δ)·cam (R(δ)·cam turned a quarter), ∂e/∂k = −R(δ)·cam
            let dr = nalgebra::Vector2::new(-rc.y, rc.x) * k;
            let mut jc = Matrix3::zeros();
            if free[0] {
                jc[(0, 0)] = -p.odo.x;
                jc[(1, 0)] = -p.odo.y;
            }
            if free[1] {
                jc[(0, 1)] = -dr.x;
                jc[(1, 1)] = -dr.y;
            }
            if free[2] {
                jc[(0, 2)] = -rc.x;
                jc[(1, 2)] = -rc.y;
            }
            (Vector3::new(zp.x, zp.y, f.z[2]), jc)
        }
        _ => (f.z, Matrix3::zeros()),
    };
    let (mut e, mut ja, mut jb) = residual(&x[f.i], &x[f.j], &z);
    let mut jc = jc;
    if let (Some(_), Some(c)) = (f.cal, cal) {
        // the position residual in the odometry's metres (divided by s): a solution shrunk
        // with its scales as one would otherwise shrink every residual with it, a pull towards
        // scale 0 that only the priors resist (and that biases s low, as regression to the
        // mean does); so the global scale is the priors' to share, the ratios the data's
        let inv = 1.0 / x[c][0];
        for r in 0..2 {
            for col in 0..3 {
                ja[(r, col)] *= inv;
                jb[(r, col)] *= inv;
                jc[(r, col)] *= inv;
            }
            e[r] *= inv;
            if free[0] {
                jc[(r, 0)] -= e[r] * inv;
            }
        }
    }
    (e, [ja, jb, jc])
}

impl Robust {
    /// `(ρ(s), ρ'(s))` of a squared Mahalanobis residual `s`, scale `c` σ.
    fn kernel(self, s: f64, c: f64) -> (f64, f64) {
        let c2 = c * c;
        match self {
            Robust::None => (s, 1.0),
            Robust::Cauchy => (c2 * (s / c2).ln_1p(), 1.0 / (1.0 + s / c2)),
            Robust::Huber if s <= c2 => (s, 1.0),
            Robust::Huber => (2.0 * c * s.sqrt() - c2, c / s.sqrt()),
        }
    }
}

/// The block pattern of the free nodes `1..n` (index `k − 1`, node 0 fixed): per block
/// column, its row blocks in order; and per factor the places of its blocks.
struct Pattern {
    /// Row blocks of each block column, ascending (the diagonal included).
    rows: Vec<Vec<usize>>,
    /// Each node's place among the free nodes (`None`: node 0, fixed): the elimination order.
    at: Vec<Option<usize>>,
    /// Per factor, for each pair `(p, q)` of its nodes ([`Graph::nodes`]) both free: the place
    /// of row block `q` in column `p`.
    places: Vec<[[Option<usize>; 3]; 3]>,
}

impl Pattern {
    /// Over the free nodes `1..=m` in the order `order` (a permutation of them: the order the
    /// sparse Cholesky eliminates them in, which decides its fill-in).
    fn new(order: &[usize], factors: &[Factor], cal: Option<usize>) -> Self {
        let m = order.len();
        let mut at = vec![None; m + 1];
        for (k, &node) in order.iter().enumerate() {
            at[node] = Some(k);
        }
        let free = |f: &Factor| Graph::nodes(f, cal).map(|n| n.and_then(|n| at[n]));
        let mut rows: Vec<Vec<usize>> = (0..m).map(|k| vec![k]).collect();
        for f in factors {
            let nodes = free(f);
            for a in nodes.iter().flatten() {
                for b in nodes.iter().flatten() {
                    if a != b {
                        rows[*a].push(*b);
                    }
                }
            }
        }
        for r in &mut rows {
            r.sort_unstable();
            r.dedup();
        }
        let places = factors
            .iter()
            .map(|f| {
                let nodes = free(f);
                let mut pl = [[None; 3]; 3];
                for (p, a) in nodes.iter().enumerate() {
                    for (q, b) in nodes.iter().enumerate() {
                        if let (Some(a), Some(b)) = (a, b) {
                            pl[p][q] = rows[*a].binary_search(b).ok();
                        }
                    }
                }
                pl
            })
            .collect();
        Self { rows, at, places }
    }

    /// The CSC offsets and row indices of the full symmetric matrix.
    fn csc(&self) -> (Vec<usize>, Vec<usize>) {
        let mut offsets = vec![0];
        let mut idx = Vec::new();
        for col in &self.rows {
            for _a in 0..3 {
                for &r in col {
                    idx.extend(3 * r..3 * r + 3);
                }
                offsets.push(idx.len());
            }
        }
        (offsets, idx)
    }
}

/// The damped normal equations: blocks `H[row][col]` per column in [`Pattern::rows`] order,
/// and the gradient.
struct Normal {
    blocks: Vec<Vec<Matrix3<f64>>>,
    g: Vec<Vector3<f64>>,
}

struct Graph<'a> {
    factors: &'a [Factor],
    robust: Robust,
    scale: f64,
    /// The calibration node, when the graph has one, and which of its states are estimated.
    cal: Option<usize>,
    free: [bool; 3],
}

impl Graph<'_> {
    /// A factor's nodes: `i`, `j`, and the calibration node when the factor depends on it.
    fn nodes(f: &Factor, cal: Option<usize>) -> [Option<usize>; 3] {
        [Some(f.i), Some(f.j), cal.filter(|_| f.cal.is_some())]
    }

    /// `(ρ(s), ρ'(s))` of a factor at residual `r`: the calibration's prior is not robust.
    fn kernel(&self, f: &Factor, r: &Vector3<f64>) -> (f64, f64) {
        let s = (r.transpose() * f.info * r)[0];
        match f.kind {
            FactorKind::Calibration => (s, 1.0),
            _ => self.robust.kernel(s, self.scale),
        }
    }

    /// `(ρ(s), ρ'(s))` of each factor at `x`.
    fn kernels(&self, x: &[[f64; 3]]) -> impl Iterator<Item = (f64, f64)> {
        self.factors.iter().map(move |f| {
            let (r, _) = linearize(f, x, self.cal, self.free);
            self.kernel(f, &r)
        })
    }

    /// The robust cost `Σ ρ(s)`.
    fn cost(&self, x: &[[f64; 3]]) -> f64 {
        self.kernels(x).map(|k| k.0).sum()
    }

    /// Each factor's robust weight `ρ'(s)`.
    fn weights(&self, x: &[[f64; 3]]) -> Vec<f64> {
        self.kernels(x).map(|k| k.1).collect()
    }

    /// The reweighted normal equations at `x` (node 0 fixed).
    fn normal(&self, x: &[[f64; 3]], pattern: &Pattern) -> Normal {
        let m = pattern.rows.len();
        let mut blocks: Vec<Vec<Matrix3<f64>>> =
            pattern.rows.iter().map(|r| vec![Matrix3::zeros(); r.len()]).collect();
        let mut g = vec![Vector3::zeros(); m];
        for (f, pl) in self.factors.iter().zip(&pattern.places) {
            let (r, jac) = linearize(f, x, self.cal, self.free);
            let info = f.info * self.kernel(f, &r).1;
            let nodes = Self::nodes(f, self.cal).map(|n| n.and_then(|n| pattern.at[n]));
            let or = info * r;
            for (p, col) in nodes.iter().enumerate() {
                let Some(col) = *col else { continue };
                g[col] += jac[p].transpose() * or;
                let ojp = info * jac[p];
                for q in 0..3 {
                    // column of node p, row of node q: H_qp = J_qᵀ Ω J_p
                    if let Some(place) = pl[p][q] {
                        blocks[col][place] += jac[q].transpose() * ojp;
                    }
                }
            }
        }
        Normal { blocks, g }
    }
}

/// The values of the damped matrix, in the order of [`Pattern::csc`].
fn values(pattern: &Pattern, blocks: &[Vec<Matrix3<f64>>], lambda: f64, out: &mut Vec<f64>) {
    out.clear();
    for (col, (rows, bl)) in pattern.rows.iter().zip(blocks).enumerate() {
        for a in 0..3 {
            for (&row, h) in rows.iter().zip(bl) {
                for r in 0..3 {
                    let mut v = h[(r, a)];
                    if row == col && r == a {
                        v += lambda * v.max(1e-9);
                    }
                    out.push(v);
                }
            }
        }
    }
}

/// The order the free nodes are eliminated in: the pose nodes `1..n` in time, each landmark
/// right after the last pose node that sees it. A landmark seen again minutes later then
/// couples only the nodes between its sightings with the few landmarks alive across them (seen
/// before and after), where landmarks after every pose (or first) would make the factor dense
/// (a 40-minute run of the held-out set: 79 s for 20 iterations, against a fraction of a second).
/// The calibration node `cal`, which every odometry and landmark factor touches, comes last: it
/// fills only its own rows.
fn elimination_order(n: usize, total: usize, factors: &[Factor], cal: Option<usize>) -> Vec<usize> {
    let mut last = vec![0usize; total];
    for f in factors.iter().filter(|f| f.kind == FactorKind::Landmark) {
        last[f.j] = last[f.j].max(f.i);
    }
    let mut after: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (l, &k) in last.iter().enumerate().skip(n) {
        after[k.min(n - 1)].push(l);
    }
    let mut order = Vec::with_capacity(total.saturating_sub(1));
    order.extend(after[0].iter().copied());
    for (k, lms) in after.iter().enumerate().skip(1) {
        order.push(k);
        order.extend(lms.iter().copied());
    }
    order.extend(cal);
    order
}

/// Builds and solves the graph on the `nodes` of `input`, and carries every pose along: the
/// dock factor when `dock` is `Some` (constraining the heading with `Some(true)`), the
/// landmarks' when given.
pub(crate) fn refine_nodes(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    cfg: &PoseGraphConfig,
    dock: Option<bool>,
    landmarks: Option<&LandmarkInput<'_>>,
) -> Result<GraphResult, LoopClosureError> {
    let n = nodes.len();
    let mut factors = odometry_factors(pb_poses, input, nodes, cfg);
    if let Some(heading) = dock {
        factors.push(dock_factor(n, cfg, heading));
    }
    let mut x: Vec<[f64; 3]> =
        nodes.iter().map(|&i| [input[i].x, input[i].y, input[i].yaw]).collect();
    let mut cal = None;
    let mut free = [false; 3];
    if let Some(lm) = landmarks {
        let (init, lf) = landmark_factors(pb_poses, input, nodes, n, lm);
        x.extend(init);
        factors.extend(lf);
        free = [
            lm.cfg.speed_scale_sigma > 0.0,
            lm.cfg.camera_yaw_sigma_deg > 0.0,
            lm.cfg.depth_scale_sigma > 0.0,
        ];
        if free.iter().any(|f| *f) {
            cal = Some(x.len());
            factors.push(calibration_prior(x.len(), lm.cfg));
            x.push([1.0, 0.0, 1.0]);
        }
    }
    let n_landmarks = x.len() - n - usize::from(cal.is_some());
    let graph = Graph { factors: &factors, robust: cfg.robust, scale: cfg.robust_scale, cal, free };
    let m = x.len() - 1;
    let order = elimination_order(n, n + n_landmarks, &factors, cal);
    let pattern = Pattern::new(&order, &factors, cal);
    let (offsets, rows) = pattern.csc();
    let mut vals = Vec::with_capacity(rows.len());
    let cost_before = graph.cost(&x);
    let mut cost = cost_before;
    let mut lambda = 1e-6;
    let mut chol: Option<CscCholesky<f64>> = None;
    let mut iterations = 0;
    let mut rhs = DMatrix::<f64>::zeros(3 * m, 1);
    let mut trial = x.clone();
    'outer: for it in 0..cfg.max_iterations {
        iterations = it + 1;
        let Normal { blocks, g } = graph.normal(&x, &pattern);
        let mut accepted = false;
        for _retry in 0..12 {
            values(&pattern, &blocks, lambda, &mut vals);
            let factored = match chol.as_mut() {
                Some(c) => c.refactor(&vals).is_ok(),
                None => {
                    let mat = CscMatrix::try_from_csc_data(
                        3 * m,
                        3 * m,
                        offsets.clone(),
                        rows.clone(),
                        vals.clone(),
                    )
                    .map_err(|_| LoopClosureError::Indefinite { iteration: it, damping: lambda })?;
                    match CscCholesky::factor(&mat) {
                        Ok(c) => {
                            chol = Some(c);
                            true
                        }
                        Err(_) => false,
                    }
                }
            };
            if !factored {
                lambda *= 10.0;
                continue;
            }
            let Some(c) = chol.as_ref() else { continue };
            for (k, gk) in g.iter().enumerate() {
                for a in 0..3 {
                    rhs[(3 * k + a, 0)] = -gk[a];
                }
            }
            c.solve_mut(&mut rhs);
            let mut step_max = 0.0f64;
            trial[0] = x[0];
            for k in 1..x.len() {
                let Some(c) = pattern.at[k] else { continue };
                for a in 0..3 {
                    let s = rhs[(3 * c + a, 0)];
                    step_max = step_max.max(s.abs());
                    trial[k][a] = x[k][a] + s;
                }
            }
            let new_cost = graph.cost(&trial);
            if !new_cost.is_finite() {
                return Err(LoopClosureError::Diverged { method: "pose-graph", step: it });
            }
            if new_cost <= cost {
                std::mem::swap(&mut x, &mut trial);
                let decrease = cost - new_cost;
                cost = new_cost;
                lambda = (lambda * 0.1).max(1e-12);
                accepted = true;
                tracing::debug!(iteration = it, cost, lambda, step_max, "loop closure pose graph");
                if decrease <= 1e-10 * cost.max(1e-300) || step_max < 1e-9 {
                    break 'outer;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            if chol.is_none() {
                return Err(LoopClosureError::Indefinite { iteration: it, damping: lambda });
            }
            // no damping improves the cost: a minimum
            break;
        }
    }
    let calibration = cal.map(|c| {
        // the marginal σ: the calibration block is eliminated last, so its covariance is the
        // inverse of L_cc L_ccᵀ (the Schur complement) of the undamped matrix at the solution
        let Normal { blocks, .. } = graph.normal(&x, &pattern);
        values(&pattern, &blocks, 0.0, &mut vals);
        let cov = chol.as_mut().and_then(|ch| {
            ch.refactor(&vals).ok()?;
            last_block_covariance(ch.l(), 3 * m)
        });
        let sd = |k: usize| match cov {
            Some(cv) if free[k] => cv[(k, k)].max(0.0).sqrt(),
            _ => 0.0,
        };
        Calibration {
            speed_scale: x[c][0],
            speed_scale_sigma: sd(0),
            camera_yaw_rad: x[c][1],
            camera_yaw_sigma_rad: sd(1),
            depth_scale: x[c][2],
            depth_scale_sigma: sd(2),
        }
    });
    let weights = graph.weights(&x);
    let down_weighted = weights.iter().filter(|w| **w < 0.5).count();
    let dock_residual =
        factors.iter().zip(&weights).find(|(f, _)| f.kind == FactorKind::Dock).map(|(f, w)| {
            let (r, _) = linearize(f, &x, cal, free);
            (r[0].hypot(r[1]), r[2], *w)
        });
    let landmark_outliers = factors
        .iter()
        .zip(&weights)
        .filter(|(f, w)| f.kind == FactorKind::Landmark && **w < 0.5)
        .count();
    let landmarks_at: Vec<[f64; 2]> = x[n..n + n_landmarks].iter().map(|l| [l[0], l[1]]).collect();
    // carry every pose: rigidly with each neighbouring node (its offset scaled by the speed
    // scale), blended in time
    let speed = cal.map_or(1.0, |c| x[c][0]);
    let corr: Vec<(f64, f64, f64)> =
        nodes.iter().zip(&x).map(|(&i, s)| (s[0], s[1], s[2] - input[i].yaw)).collect();
    let carry = |k: usize, p: &P3| {
        let base = input[nodes[k]];
        let (cx, cy, dyaw) = corr[k];
        let (s, c) = dyaw.sin_cos();
        let (dx, dy) = (speed * (p.x - base.x), speed * (p.y - base.y));
        (cx + c * dx - s * dy, cy + s * dx + c * dy)
    };
    let mut poses = Vec::with_capacity(input.len());
    for (i, (k, alpha)) in segments(pb_poses, nodes).into_iter().enumerate() {
        let p = &input[i];
        if i == 0 {
            poses.push(P3 { x: corr[0].0, y: corr[0].1, yaw: p.yaw + corr[0].2 });
            continue;
        }
        let a = carry(k, p);
        let b = carry(k + 1, p);
        poses.push(P3 {
            x: a.0 + alpha * (b.0 - a.0),
            y: a.1 + alpha * (b.1 - a.1),
            yaw: p.yaw + corr[k].2 + alpha * (corr[k + 1].2 - corr[k].2),
        });
    }
    Ok(GraphResult {
        poses,
        iterations,
        cost_before,
        cost,
        down_weighted,
        dock_residual,
        landmarks: landmarks_at,
        landmark_outliers,
        calibration,
    })
}

/// `(L_cc L_ccᵀ)⁻¹` of the last 3×3 block of a lower Cholesky factor of order `dim`.
fn last_block_covariance(l: &CscMatrix<f64>, dim: usize) -> Option<Matrix3<f64>> {
    let first = dim.checked_sub(3)?;
    let mut lcc = Matrix3::zeros();
    for col in first..dim {
        let c = l.col(col);
        for (&row, &v) in c.row_indices().iter().zip(c.values()) {
            if row >= first {
                lcc[(row - first, col - first)] = v;
            }
        }
    }
    (lcc * lcc.transpose()).try_inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobians_match_central_differences() {
        let xi = [0.3, -0.2, 0.7];
        let xj = [1.1, 0.4, 1.5];
        let z = Vector3::new(0.5, 0.1, 0.2);
        let (_, ja, jb) = residual(&xi, &xj, &z);
        let h = 1e-6;
        for a in 0..3 {
            let (mut p, mut m) = (xi, xi);
            p[a] += h;
            m[a] -= h;
            let fd = (residual(&p, &xj, &z).0 - residual(&m, &xj, &z).0) / (2.0 * h);
            assert!((fd - ja.column(a)).norm() < 1e-8, "ja col {a}: {fd} vs {}", ja.column(a));
            let (mut p, mut m) = (xj, xj);
            p[a] += h;
            m[a] -= h;
            let fd = (residual(&xi, &p, &z).0 - residual(&xi, &m, &z).0) / (2.0 * h);
            assert!((fd - jb.column(a)).norm() < 1e-8, "jb col {a}");
        }
    }

    fn factor(kind: FactorKind, i: usize, j: usize) -> Factor {
        Factor {
            kind,
            i,
            j,
            z: Vector3::new(0.3, -0.1, 0.2),
            info: Matrix3::identity() * 2.0,
            cal: None,
        }
    }

    fn with_cal(mut f: Factor) -> Factor {
        let odo = nalgebra::Vector2::new(0.2, -0.3);
        f.cal = Some(Cal { odo, cam: f.z.xy() - odo });
        f
    }

    /// The Jacobians w.r.t. the speed scale and the camera yaw, and that a state not estimated
    /// has none.
    #[test]
    fn calibration_jacobians_match_central_differences() {
        let f = with_cal(factor(FactorKind::Landmark, 0, 1));
        let x = vec![[0.3, -0.2, 0.7], [1.1, 0.4, 0.0], [0.9, 0.05, 1.08]];
        let all = [true, true, true];
        let (e0, jac) = linearize(&f, &x, Some(2), all);
        // at s = 1, δ = 0 the measurement is z
        let (e1, _, _) = residual(&x[0], &x[1], &f.z);
        let (e_ref, _) = linearize(&f, &[x[0], x[1], [1.0, 0.0, 1.0]], Some(2), all);
        assert!((e_ref - e1).norm() < 1e-12);
        assert!(e0.norm() > 0.0);
        let h = 1e-6;
        for (node, a) in [(0, 0), (0, 2), (1, 1), (2, 0), (2, 1), (2, 2)] {
            let (mut p, mut m) = (x.clone(), x.clone());
            p[node][a] += h;
            m[node][a] -= h;
            let fd =
                (linearize(&f, &p, Some(2), all).0 - linearize(&f, &m, Some(2), all).0) / (2.0 * h);
            assert!((fd - jac[node].column(a)).norm() < 1e-8, "node {node} col {a}: {fd}");
        }
        let (_, held) = linearize(&f, &x, Some(2), [true, false, false]);
        assert_eq!(held[2].column(1).norm(), 0.0);
        assert!(held[2].column(0).norm() > 0.0);
    }

    /// The sparse normal matrix equals the dense `Σ wJᵀΩJ` of every factor, for a chain with a
    /// dock factor, a factor across the chain (as a landmark's), and a calibration node that
    /// some factors depend on, with its prior.
    #[test]
    fn normal_matrix_matches_dense_assembly() {
        let factors = vec![
            with_cal(factor(FactorKind::Odometry, 0, 1)),
            with_cal(factor(FactorKind::Odometry, 1, 2)),
            factor(FactorKind::Odometry, 2, 3),
            factor(FactorKind::Dock, 0, 3),
            with_cal(factor(FactorKind::Landmark, 1, 3)),
            Factor { z: Vector3::new(1.0, 0.0, 1.0), ..factor(FactorKind::Calibration, 0, 4) },
        ];
        let x = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.2, 0.3],
            [1.5, 1.0, 1.2],
            [0.4, 0.9, 2.5],
            [1.1, 0.03, 0.95],
        ];
        let (cal, free) = (Some(4), [true, true, true]);
        let graph = Graph { factors: &factors, robust: Robust::Cauchy, scale: 1.0, cal, free };
        let pattern = Pattern::new(&[1, 2, 3, 4], &factors, cal);
        let (off, rows) = pattern.csc();
        let nm = graph.normal(&x, &pattern);
        let mut v = Vec::new();
        values(&pattern, &nm.blocks, 0.0, &mut v);
        let sparse = DMatrix::from(&CscMatrix::try_from_csc_data(12, 12, off, rows, v).unwrap());
        let mut dense = DMatrix::<f64>::zeros(15, 15);
        let mut grad = DMatrix::<f64>::zeros(15, 1);
        for f in &factors {
            let (r, jac) = linearize(f, &x, cal, free);
            let w = graph.kernel(f, &r).1;
            let mut j = DMatrix::<f64>::zeros(3, 15);
            for (p, node) in Graph::nodes(f, cal).iter().enumerate() {
                if let Some(node) = node {
                    let mut v = j.view_mut((0, 3 * node), (3, 3));
                    v += jac[p];
                }
            }
            let info = DMatrix::from_iterator(3, 3, f.info.iter().copied()) * w;
            dense += j.transpose() * &info * &j;
            grad += j.transpose() * &info * DMatrix::from_column_slice(3, 1, r.as_slice());
        }
        let free_part = dense.view((3, 3), (12, 12)).clone_owned();
        assert!((&sparse - &free_part).abs().max() < 1e-12, "{sparse} vs {free_part}");
        assert!((&sparse - sparse.transpose()).abs().max() < 1e-12);
        for k in 0..4 {
            for a in 0..3 {
                assert!((nm.g[k][a] - grad[(3 * (k + 1) + a, 0)]).abs() < 1e-12);
            }
        }
    }

    /// The marginal covariance of the last block from the sparse factor equals the dense
    /// inverse's block.
    #[test]
    fn last_block_covariance_is_the_inverse_s_block() {
        let a = DMatrix::<f64>::from_fn(7, 7, |i, j| ((i * 7 + j) as f64 * 0.37).sin());
        let h = &a * a.transpose() + DMatrix::<f64>::identity(7, 7);
        let csc = CscMatrix::from(&h);
        let chol = CscCholesky::factor(&csc).unwrap();
        let cov = last_block_covariance(chol.l(), 7).unwrap();
        let inv = h.try_inverse().unwrap();
        let want = inv.view((4, 4), (3, 3));
        assert!((cov - want).abs().max() < 1e-10, "{cov} vs {want}");
    }

    #[test]
    fn kernels_and_their_derivatives() {
        for robust in [Robust::None, Robust::Cauchy, Robust::Huber] {
            for s in [0.1, 2.0, 30.0] {
                let h = 1e-6;
                let fd = (robust.kernel(s + h, 3.0).0 - robust.kernel(s - h, 3.0).0) / (2.0 * h);
                assert!((fd - robust.kernel(s, 3.0).1).abs() < 1e-6, "{robust:?} at {s}");
            }
        }
        // a residual of 10σ weighs less than a tenth under Cauchy with c = 3
        assert!(Robust::Cauchy.kernel(100.0, 3.0).1 < 0.1);
    }
}
