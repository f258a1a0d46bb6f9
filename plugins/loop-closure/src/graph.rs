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
//! **Solver.** Levenberg–Marquardt (Marquardt's scaling: `H + λ diag(H)`), the state updated
//! additively (headings unwrapped, residuals wrapped). With the first node fixed the dock edge
//! touches only the last node's diagonal block, so the normal matrix is block-tridiagonal; it
//! is assembled once as a `nalgebra-sparse` CSC pattern, factored symbolically once, and each
//! iteration refactors the values and solves (a banded matrix: the Cholesky factor has no
//! fill-in, so no reordering is needed). Iterations stop when the relative cost decrease falls
//! below 1e-10, the step below 1e-9, or after `max_iterations`.
//!
//! **Between nodes** a pose follows its two neighbouring nodes rigidly: its offset from each
//! node (in the input) is carried by that node's refined pose, and the two results are blended
//! linearly in time; at a node this is the node.

use nalgebra::{DMatrix, Matrix2, Matrix3, Vector3};
use nalgebra_sparse::CscMatrix;
use nalgebra_sparse::factorization::CscCholesky;

use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::pb;

use crate::config::{LoopClosureError, PoseGraphConfig};
use crate::{P3, segments};

/// Smallest variances an edge may have (keeps the system well conditioned for repeated poses).
const MIN_POS_VAR_M2: f64 = 1e-8;
const MIN_YAW_VAR_RAD2: f64 = 1e-10;

/// One edge `i → j`: measurement and information.
struct Edge {
    i: usize,
    j: usize,
    z: Vector3<f64>,
    info: Matrix3<f64>,
}

/// The pose graph's result, before the protobuf wrapping.
pub(crate) struct GraphResult {
    pub poses: Vec<P3>,
    pub iterations: usize,
    pub chi2: f64,
}

fn cov2(p: &pb::Pose2D) -> Option<Matrix2<f64>> {
    let c = &p.covariance;
    (c.len() == 9 && c.iter().all(|v| v.is_finite()))
        .then(|| Matrix2::new(c[0], 0.5 * (c[1] + c[3]), 0.5 * (c[1] + c[3]), c[4]))
}

/// Information of a symmetric 2×2 covariance whose eigenvalues are floored at `floor`.
fn floored_info(cov: Option<Matrix2<f64>>, floor: f64) -> Matrix2<f64> {
    let Some(c) = cov else { return Matrix2::identity() / floor };
    let eig = c.symmetric_eigen();
    let l0 = eig.eigenvalues[0].max(floor);
    let l1 = eig.eigenvalues[1].max(floor);
    let v = eig.eigenvectors;
    v * Matrix2::new(1.0 / l0, 0.0, 0.0, 1.0 / l1) * v.transpose()
}

fn rot_t(yaw: f64) -> Matrix2<f64> {
    let (s, c) = yaw.sin_cos();
    Matrix2::new(c, s, -s, c)
}

fn build_edges(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    cfg: &PoseGraphConfig,
) -> Vec<Edge> {
    let yaw_q = cfg.yaw_rw_deg_per_sqrt_s.to_radians().powi(2);
    let mut edges = Vec::with_capacity(nodes.len());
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
        let growth = match (cov2(&pb_poses[a]), cov2(&pb_poses[b])) {
            (Some(ca), Some(cb)) => Some(rt * (cb - ca) * rt.transpose()),
            _ => None,
        };
        let ip = floored_info(growth, floor);
        let mut info = Matrix3::zeros();
        info.fixed_view_mut::<2, 2>(0, 0).copy_from(&ip);
        info[(2, 2)] = 1.0 / (yaw_q * dt).max(MIN_YAW_VAR_RAD2);
        edges.push(Edge {
            i: k - 1,
            j: k,
            z: Vector3::new(zp.x, zp.y, wrap_angle(pb_.yaw - pa.yaw)),
            info,
        });
    }
    edges
}

fn dock_info(cfg: &PoseGraphConfig) -> Matrix3<f64> {
    let ip = 1.0 / cfg.dock_sigma_m.powi(2);
    let iy = if cfg.dock_yaw { 1.0 / cfg.dock_yaw_sigma_deg.to_radians().powi(2) } else { 0.0 };
    Matrix3::from_diagonal(&Vector3::new(ip, ip, iy))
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

/// The normal equations of the free nodes `1..n` (index `k − 1`): diagonal blocks `d`,
/// off-diagonal blocks `b[k] = H_{k−1,k}` and the gradient `g`.
struct Normal {
    d: Vec<Matrix3<f64>>,
    b: Vec<Matrix3<f64>>,
    g: Vec<Vector3<f64>>,
}

struct Graph<'a> {
    edges: &'a [Edge],
    dock: Matrix3<f64>,
    n: usize,
}

impl Graph<'_> {
    fn chi2(&self, x: &[[f64; 3]]) -> f64 {
        let mut total = 0.0;
        for e in self.edges {
            let (r, _, _) = residual(&x[e.i], &x[e.j], &e.z);
            total += (r.transpose() * e.info * r)[0];
        }
        let (r, _, _) = residual(&x[0], &x[self.n - 1], &Vector3::zeros());
        total + (r.transpose() * self.dock * r)[0]
    }

    /// Diagonal blocks `D_k`, off-diagonal blocks `B_k = H_{k−1,k}` and gradient `g_k`, for
    /// nodes `k = 1..n` (index `k − 1`; node 0 is fixed).
    fn normal(&self, x: &[[f64; 3]]) -> Normal {
        let m = self.n - 1;
        let mut d = vec![Matrix3::zeros(); m];
        let mut b = vec![Matrix3::zeros(); m];
        let mut g = vec![Vector3::zeros(); m];
        for e in self.edges {
            let (r, ja, jb) = residual(&x[e.i], &x[e.j], &e.z);
            let oja = e.info * ja;
            let ojb = e.info * jb;
            let jdx = e.j - 1;
            d[jdx] += jb.transpose() * ojb;
            g[jdx] += jb.transpose() * (e.info * r);
            if e.i > 0 {
                let idx = e.i - 1;
                d[idx] += ja.transpose() * oja;
                g[idx] += ja.transpose() * (e.info * r);
                // H_{i,j} with i = j − 1: stored at b[j − 1]
                b[jdx] += ja.transpose() * ojb;
            }
        }
        let (r, _, jb) = residual(&x[0], &x[self.n - 1], &Vector3::zeros());
        d[m - 1] += jb.transpose() * self.dock * jb;
        g[m - 1] += jb.transpose() * (self.dock * r);
        Normal { d, b, g }
    }
}

/// The CSC pattern of the full symmetric block-tridiagonal matrix of `m` 3×3 blocks.
fn pattern(m: usize) -> (Vec<usize>, Vec<usize>) {
    let mut offsets = Vec::with_capacity(3 * m + 1);
    let mut rows = Vec::with_capacity(27 * m);
    offsets.push(0);
    for k in 0..m {
        for _a in 0..3 {
            let lo = k.saturating_sub(1);
            let hi = (k + 1).min(m - 1);
            for blk in lo..=hi {
                rows.extend(3 * blk..3 * blk + 3);
            }
            offsets.push(rows.len());
        }
    }
    (offsets, rows)
}

/// The values of the damped matrix, in the order of [`pattern`].
fn values(d: &[Matrix3<f64>], b: &[Matrix3<f64>], lambda: f64, out: &mut Vec<f64>) {
    let m = d.len();
    out.clear();
    for k in 0..m {
        for a in 0..3 {
            if k > 0 {
                // rows of node k−1, column a of node k: H_{k−1,k}[r][a] = b[k][r][a]
                for r in 0..3 {
                    out.push(b[k][(r, a)]);
                }
            }
            for r in 0..3 {
                let mut v = d[k][(r, a)];
                if r == a {
                    v += lambda * v.max(1e-9);
                }
                out.push(v);
            }
            if k + 1 < m {
                // rows of node k+1: H_{k+1,k}[r][a] = H_{k,k+1}[a][r] = b[k+1][a][r]
                for r in 0..3 {
                    out.push(b[k + 1][(a, r)]);
                }
            }
        }
    }
}

/// Builds and solves the graph on the `nodes` of `input`, and carries every pose along.
pub(crate) fn refine_nodes(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    cfg: &PoseGraphConfig,
) -> Result<GraphResult, LoopClosureError> {
    let n = nodes.len();
    let edges = build_edges(pb_poses, input, nodes, cfg);
    let graph = Graph { edges: &edges, dock: dock_info(cfg), n };
    let mut x: Vec<[f64; 3]> =
        nodes.iter().map(|&i| [input[i].x, input[i].y, input[i].yaw]).collect();
    let m = n - 1;
    let (offsets, rows) = pattern(m);
    let mut vals = Vec::with_capacity(rows.len());
    let mut cost = graph.chi2(&x);
    let mut lambda = 1e-6;
    let mut chol: Option<CscCholesky<f64>> = None;
    let mut iterations = 0;
    let mut rhs = DMatrix::<f64>::zeros(3 * m, 1);
    let mut trial = x.clone();
    'outer: for it in 0..cfg.max_iterations {
        iterations = it + 1;
        let Normal { d, b, g } = graph.normal(&x);
        let mut accepted = false;
        for _retry in 0..12 {
            values(&d, &b, lambda, &mut vals);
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
            for k in 1..n {
                for a in 0..3 {
                    let s = rhs[(3 * (k - 1) + a, 0)];
                    step_max = step_max.max(s.abs());
                    trial[k][a] = x[k][a] + s;
                }
            }
            let new_cost = graph.chi2(&trial);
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
    // carry every pose: rigidly with each neighbouring node, blended in time
    let corr: Vec<(f64, f64, f64)> =
        nodes.iter().zip(&x).map(|(&i, s)| (s[0], s[1], s[2] - input[i].yaw)).collect();
    let carry = |k: usize, p: &P3| {
        let base = input[nodes[k]];
        let (cx, cy, dyaw) = corr[k];
        let (s, c) = dyaw.sin_cos();
        let (dx, dy) = (p.x - base.x, p.y - base.y);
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
    Ok(GraphResult { poses, iterations, chi2: cost })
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

    #[test]
    fn pattern_is_symmetric_block_tridiagonal() {
        let (off, rows) = pattern(3);
        assert_eq!(off.len(), 10);
        assert_eq!(rows.len(), 3 * 6 + 3 * 9 + 3 * 6);
        let mut d = vec![Matrix3::identity() * 4.0; 3];
        d[1][(0, 1)] = 0.5;
        d[1][(1, 0)] = 0.5;
        let mut b = vec![Matrix3::zeros(); 3];
        b[1][(0, 2)] = 0.25;
        b[2][(1, 0)] = -0.125;
        let mut v = Vec::new();
        values(&d, &b, 0.0, &mut v);
        let csc = CscMatrix::try_from_csc_data(9, 9, off, rows, v).unwrap();
        let dense = DMatrix::from(&csc);
        assert_eq!(dense, dense.transpose());
        assert_eq!(dense[(0, 5)], 0.25);
        assert_eq!(dense[(4, 6)], -0.125);
        assert!(CscCholesky::factor(&csc).is_ok());
    }
}
