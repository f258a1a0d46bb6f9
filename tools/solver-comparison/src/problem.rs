//! The loop-closure pose graph as `plugins/loop-closure/src/graph.rs` builds it with the
//! default config (`rate_hz = 0`: a node at every pose; node 0 fixed), restated here because
//! the crate keeps its factors private. `check` in main.rs compares this cost at our solution
//! with the one `refine` reports, so a drift between the two shows.

use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use piggyback_loop_closure::LoopClosureConfig;
use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::pb;

/// One relative-pose factor `i → j`: measurement `z = (x, y, ψ)` in node `i`'s frame and its
/// information matrix (same order).
pub struct Factor {
    pub i: usize,
    pub j: usize,
    pub z: Vector3<f64>,
    pub info: Matrix3<f64>,
}

pub struct Problem {
    /// Initial values: the open trajectory, `(x, y, ψ)`.
    pub x0: Vec<[f64; 3]>,
    /// The odometry factors `k − 1 → k`, then the dock factor `0 → n − 1`.
    pub factors: Vec<Factor>,
    /// Cauchy scale `c`, σ.
    pub scale: f64,
    /// Levenberg–Marquardt iterations at most (ours: 20).
    #[cfg_attr(not(any(feature = "factrs", feature = "tiny-solver")), allow(dead_code))]
    pub max_iterations: usize,
}

fn position_covariance(p: &pb::Pose2D) -> Option<Matrix2<f64>> {
    let c = &p.covariance;
    (c.len() == 9 && c.iter().all(|v| v.is_finite()))
        .then(|| Matrix2::new(c[0], 0.5 * (c[1] + c[3]), 0.5 * (c[1] + c[3]), c[4]))
}

fn floored(cov: Option<Matrix2<f64>>, floor: f64) -> Matrix2<f64> {
    let Some(c) = cov else { return Matrix2::identity() * floor };
    let eig = c.symmetric_eigen();
    let l = eig.eigenvalues.map(|l| l.max(floor));
    eig.eigenvectors * Matrix2::from_diagonal(&l) * eig.eigenvectors.transpose()
}

/// The graph `refine` solves for a run whose dock tests decided `closed` (heading included).
pub fn build(poses: &[pb::Pose2D], cfg: &LoopClosureConfig) -> Problem {
    let g = &cfg.pose_graph;
    let n = poses.len();
    // yaw_rw_deg_per_sqrt_s = 0: the density whose walk over the run is the drift model's
    let t_s = (poses[n - 1].t_ns - poses[0].t_ns) as f64 * 1e-9;
    let yaw_rw = if g.yaw_rw_deg_per_sqrt_s == 0.0 {
        (cfg.dock_test.heading_drift_deg_per_min / 60.0 * t_s.sqrt()).max(1e-3)
    } else {
        g.yaw_rw_deg_per_sqrt_s
    };
    let yaw_q = yaw_rw.to_radians().powi(2);
    let mut factors = Vec::with_capacity(n);
    for k in 1..n {
        let (a, b) = (&poses[k - 1], &poses[k]);
        let dt = (b.t_ns - a.t_ns) as f64 * 1e-9;
        let d = Vector2::new(b.x - a.x, b.y - a.y);
        let (s, c) = a.yaw.sin_cos();
        let rt = Matrix2::new(c, s, -s, c);
        let zp = rt * d;
        let floor = (g.pos_floor_m_per_sqrt_m.powi(2) * d.norm()
            + g.pos_floor_m_per_sqrt_s.powi(2) * dt)
            .max(1e-8);
        let growth = match (position_covariance(a), position_covariance(b)) {
            (Some(ca), Some(cb)) => Some(rt * (cb - ca) * rt.transpose()),
            _ => None,
        };
        let ip =
            floored(growth, floor).try_inverse().unwrap_or_else(|| Matrix2::identity() / floor);
        let mut info = Matrix3::zeros();
        info.fixed_view_mut::<2, 2>(0, 0).copy_from(&ip);
        info[(2, 2)] = 1.0 / (yaw_q * dt).max(1e-10);
        factors.push(Factor {
            i: k - 1,
            j: k,
            z: Vector3::new(zp.x, zp.y, wrap_angle(b.yaw - a.yaw)),
            info,
        });
    }
    let ip = 1.0 / g.dock_sigma_m.powi(2);
    let iy = 1.0 / g.dock_yaw_sigma_deg.to_radians().powi(2);
    factors.push(Factor {
        i: 0,
        j: n - 1,
        z: Vector3::zeros(),
        info: Matrix3::from_diagonal(&Vector3::new(ip, ip, iy)),
    });
    Problem {
        x0: poses.iter().map(|p| [p.x, p.y, p.yaw]).collect(),
        factors,
        scale: g.robust_scale,
        max_iterations: g.max_iterations,
    }
}

/// Our residual: `(R(ψ_i)ᵀ(p_j − p_i) − z_p, wrap(ψ_j − ψ_i − z_ψ))`.
pub fn residual(xi: &[f64; 3], xj: &[f64; 3], z: &Vector3<f64>) -> Vector3<f64> {
    let (s, c) = xi[2].sin_cos();
    let (dx, dy) = (xj[0] - xi[0], xj[1] - xi[1]);
    Vector3::new(c * dx + s * dy - z[0], -s * dx + c * dy - z[1], wrap_angle(xj[2] - xi[2] - z[2]))
}

impl Problem {
    /// The robust cost as graph.rs defines it: `Σ c² ln(1 + s/c²)`, `s = eᵀΩe`.
    pub fn cost(&self, x: &[[f64; 3]]) -> f64 {
        let c2 = self.scale * self.scale;
        self.factors
            .iter()
            .map(|f| {
                let e = residual(&x[f.i], &x[f.j], &f.z);
                c2 * ((e.transpose() * f.info * e)[0] / c2).ln_1p()
            })
            .sum()
    }
}
