//! The dock return as a hypothesis, tested before any constraint is applied.
//!
//! A run the segmenter calls `docked` ended at rest near its start *by the live estimate*;
//! whether the robot is seated on its dock facing as it left, parked beside it, or stopped
//! after a failed docking, the estimate alone cannot say for sure. The closure's constraints
//! (end position = start, end heading = start heading) are therefore tested against the run's
//! own uncertainty first, each on its own, with a χ² gate ([`test_dock_return`]):
//!
//! * **the drift model.** Under the hypothesis "seated", the odometry's end pose differs from
//!   its start pose only by what it drifted: a heading error `δ` that grows linearly over the
//!   run (a residual yaw-rate bias, what the odometry's heading does on held-out runs), of σ
//!   `σ_δ = heading_drift_deg_per_min × T`, which turned every step of the path with it — taken
//!   out again, the path closes: `e(δ) = Σ_k R(−δ w_k) d_k ≈ 0` for the path's steps `d_k` at the
//!   run's time fractions `w_k` —, plus a position error that is not the heading's, of
//!   covariance `Σ_p = P_end − P_start` (the filter's position covariance grown over the run,
//!   floored as the pose graph floors it) `+ (position_sigma_m² + (position_sigma_per_m · L)²) I`
//!   (the odometry of the docking manoeuvre itself, and the network's speed and direction
//!   errors over the path's length `L`); and a docking error in heading of σ
//!   `σ_dock = pose_graph.dock_yaw_sigma_deg`;
//! * **the position test** (χ², 2 degrees of freedom): the end gap after the heading drift
//!   that explains it best, `min_δ e(δ)ᵀ Σ_p⁻¹ e(δ) + δ² / σ_δ²` (in the linear case exactly
//!   the end gap's Mahalanobis distance under `Σ_p + σ_δ² a aᵀ`, `a = ∂e/∂δ`). Failed: the
//!   robot is not back at the dock; no closure;
//! * **the heading test** (χ², 1 degree of freedom): the end heading against the start
//!   heading, `wrap(ψ_T − ψ_0)² / (σ_δ² + σ_dock²)`;
//! * **the consistency test** (χ², 1 degree of freedom): two estimates of the same drift, the
//!   end heading's `wrap(ψ_T − ψ_0)` and the end position's alone
//!   `δ̂ = argmin e(δ)ᵀ Σ_p⁻¹ e(δ)` over `|δ| ≤ 5σ_δ` (of variance `1 / (aᵀ Σ_p⁻¹ a)`; no prior,
//!   it is common to both), against each other. A seated robot's end heading is explained by the same drift
//!   that moved its end position; a robot parked facing another way shows a heading the
//!   position does not explain. This test, not the heading test alone, is what catches a
//!   robot parked a few tens of degrees off, within what the heading may have drifted; where
//!   the path cannot tell (its steps' time-weighted sum `a` near zero) it passes.
//!
//! **The drift the rests saw** (`rest_bias`, default on). The orientation filter re-estimates
//! the gyro bias whenever the robot rests, so its bias about the vertical at the run's first
//! pose (the start rest on the dock) and at its last (the end rest) is known
//! (`Pose2D.yaw_rate_bias`), though nothing observes it while the robot drives. Their
//! difference `Δb` is what the heading drifted by: however the bias went from one to the
//! other (monotonically: a phone warming up, a slow wander), the drift lies between 0 and
//! `Δb·T`. With the bias on the poses, the drift's prior is the middle of that range with the
//! σ of a uniform spread over it, `Δb·T/2 ± |Δb|·T/√12`, plus what the rests cannot
//! explain — `unexplained_drift_deg_per_min × T` (a bias only the motors' vibration makes, the
//! gyro's scale error) and the bias's random walk between the rests, `q·√(T³/12)` — in place
//! of `heading_drift_deg_per_min × T`; every test takes it as its drift. A run whose heading
//! drifted far (a warm-up: 20–30° in 20 minutes) passes because the rests explain it, and a
//! robot parked a few tens of degrees off fails where the rests say the heading did not drift
//! that way ([`predicted_drift`]).
//!
//! A failed heading or consistency test means the robot does not face the way it left: it
//! is not seated on its dock (a seated robot faces the dock's way), so by default
//! (`on_heading_rejected = "open"`) nothing is applied — closing only the position of such
//! runs measured worse than the open trajectory (the README's Table I per end kind);
//! `"position-only"` applies the position constraint alone.

use nalgebra::{Matrix2, Rotation2, Vector2};
use serde::{Deserialize, Serialize};

use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::pb;

use crate::config::PoseGraphConfig;

/// What to do when the heading (or consistency) test fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum OnHeadingRejected {
    /// Nothing applied: the run keeps its open trajectory (the default).
    #[default]
    #[serde(rename = "open")]
    Open,
    /// The position constraint alone.
    #[serde(rename = "position-only")]
    PositionOnly,
}

/// `[stages.config.dock_test]`: the tests a dock return must pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DockTestConfig {
    /// Test at all. Default true; false applies every constraint untested (as before).
    pub enabled: bool,
    /// Gate of the position test, χ² with 2 degrees of freedom. Default 11.83 (99.73 %, the
    /// two-dimensional "3σ").
    pub position_gate: f64,
    /// Gate of the heading and consistency tests, χ² with 1 degree of freedom. Default 9
    /// (3σ).
    pub heading_gate: f64,
    /// σ of the odometry's heading drift per minute of the run, degrees (it grows linearly:
    /// a residual yaw-rate bias). Default 1.0: 20 minutes, 20° (measured on held-out simulated
    /// runs: up to 1.3°/min).
    pub heading_drift_deg_per_min: f64,
    /// σ of a seated robot's estimated end position that is neither the filter's covariance
    /// nor the heading drift's, m: mostly the odometry of the docking manoeuvre itself (slow,
    /// reversing, turning on the spot), off by 0.2–1.3 m over the last 20 s of the held-out
    /// simulated runs. Default 1.5.
    pub position_sigma_m: f64,
    /// σ of the end position's error that grows with the path driven, as a fraction of it:
    /// the network's speed and direction errors, which the filter's covariance does not carry
    /// (a 47-minute held-out run ended 15 m from its start by the estimate). Default 0.02.
    pub position_sigma_per_m: f64,
    /// `"open"` (default: nothing applied) or `"position-only"`.
    pub on_heading_rejected: OnHeadingRejected,
    /// Predict the heading drift from the orientation filter's gyro-bias change between the
    /// run's first and last pose (`Pose2D.yaw_rate_bias`: the filter sees the gyro at the start
    /// and end rests). Default true; poses without the bias use `heading_drift_deg_per_min`.
    /// Where the odometry corrects its heading during the run (`[heading_prior]`, off by
    /// default), the pose's drift is less than the bias change made: a fully corrected run
    /// lies at the range's end (0), 1.7σ from the prediction, inside the gate.
    pub rest_bias: bool,
    /// With `rest_bias`: σ of the heading drift the bias change does not explain that grows
    /// with the run, degrees per minute (a bias the rests do not see, such as one the motors'
    /// vibration makes; the gyro's scale error on the run's turning). Default 0.5, half the
    /// drift model's.
    pub unexplained_drift_deg_per_min: f64,
    /// With `rest_bias`: the gyro bias's random walk between the rests, °/s per √s: its
    /// integral, pinned at both rests, has σ `q·√(T³/12)` (a Brownian bridge). Default 0.0005,
    /// the odometry filter's phone-gyro figure (`[kalman] yaw_bias_walk_deg_s_per_sqrt_s`).
    pub bias_walk_deg_s_per_sqrt_s: f64,
}

impl Default for DockTestConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            position_gate: 11.83,
            heading_gate: 9.0,
            heading_drift_deg_per_min: 1.0,
            position_sigma_m: 1.5,
            position_sigma_per_m: 0.02,
            on_heading_rejected: OnHeadingRejected::Open,
            rest_bias: true,
            unexplained_drift_deg_per_min: 0.5,
            bias_walk_deg_s_per_sqrt_s: 0.0005,
        }
    }
}

/// One test's numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DockTest {
    /// `"position"`, `"heading"` or `"consistency"`.
    pub name: &'static str,
    /// The offset tested: m (position, after the best heading drift) or rad.
    pub value: f64,
    /// Its σ under the hypothesis, same unit (position: along the offset).
    pub sigma: f64,
    /// Its χ².
    pub chi2: f64,
    /// The gate.
    pub gate: f64,
    /// `chi2 <= gate`.
    pub passed: bool,
}

impl DockTest {
    /// A one-dimensional test: `value` of σ `sigma` against `gate` (χ², 1 degree of freedom).
    fn scalar(name: &'static str, value: f64, sigma: f64, gate: f64) -> Self {
        let chi2 = (value / sigma).powi(2);
        Self { name, value, sigma, chi2, gate, passed: chi2 <= gate }
    }

    /// `heading test: 171.0° off, 3σ = 14.2°: passed` (the value and the gate in the value's
    /// unit: the gate is `√gate · σ`).
    pub fn sentence(&self) -> String {
        let k = self.gate.sqrt();
        let verdict = if self.passed { "passed" } else { "failed" };
        match self.name {
            "position" => format!(
                "position test: end {:.2} m from the start after the heading drift, {k:.1}σ = {:.2} m: {verdict}",
                self.value,
                k * self.sigma
            ),
            name => format!(
                "{name} test: {:.1}° off, {k:.1}σ = {:.1}°: {verdict}",
                self.value.to_degrees(),
                (k * self.sigma).to_degrees()
            ),
        }
    }
}

/// What the tests decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decision {
    /// Position and heading applied.
    Closed,
    /// The position alone (the heading failed, `on_heading_rejected = "position-only"`, or
    /// `pose_graph.dock_yaw = false`).
    PositionOnly,
    /// Nothing applied: the open trajectory stands.
    NotClosed,
}

impl Decision {
    /// `closed`, `position-only` or `not-closed`.
    pub fn as_str(self) -> &'static str {
        match self {
            Decision::Closed => "closed",
            Decision::PositionOnly => "position-only",
            Decision::NotClosed => "not-closed",
        }
    }
}

/// The tests' outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// Position, heading, consistency (empty when the tests are off).
    pub tests: Vec<DockTest>,
    /// What may be applied.
    pub decision: Decision,
    /// The heading drift that best explains the end position alone, rad (the consistency
    /// test's `δ̂`).
    pub drift_rad: f64,
    /// The drift predicted from the rests' gyro-bias change and its σ, rad (`None`: the poses
    /// carry no bias, or `rest_bias = false`; the prediction is then 0 ± the drift model's).
    pub predicted_drift_rad: Option<(f64, f64)>,
    /// One sentence: what was decided and why, with the numbers.
    pub reason: String,
}

/// Steps of the path: `(time fraction at the step's middle, displacement)`, on the poses at
/// `nodes`.
fn steps(poses: &[pb::Pose2D], nodes: &[usize]) -> Vec<(f64, Vector2<f64>)> {
    let t0 = poses[0].t_ns;
    let span = (poses[poses.len() - 1].t_ns - t0).max(1) as f64;
    nodes
        .windows(2)
        .map(|w| {
            let (a, b) = (&poses[w[0]], &poses[w[1]]);
            let mid = 0.5 * ((a.t_ns - t0) as f64 + (b.t_ns - t0) as f64) / span;
            (mid, Vector2::new(b.x - a.x, b.y - a.y))
        })
        .collect()
}

/// The end gap of the path with a heading drift `δ w` taken out of each step,
/// `e(δ) = Σ R(−δ w) d`, and `∂e/∂δ = −Σ w J R(−δ w) d`.
fn dedrifted_gap(steps: &[(f64, Vector2<f64>)], delta: f64) -> (Vector2<f64>, Vector2<f64>) {
    let mut e = Vector2::zeros();
    let mut de = Vector2::zeros();
    for (w, d) in steps {
        let r = Rotation2::new(-delta * w) * d;
        e += r;
        de -= Vector2::new(-r.y, r.x) * *w;
    }
    (e, de)
}

/// The minimum of `cost` over `[−range, range]` (at most ±π): a grid of 361 points, then a
/// golden-section search around the best of them.
fn minimise(cost: impl Fn(f64) -> f64, range: f64) -> f64 {
    let r = range.min(std::f64::consts::PI);
    let step = r / 180.0;
    let best = (0..=360)
        .map(|i| {
            let d = -r + step * f64::from(i);
            (d, cost(d))
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0.0, |(d, _)| d);
    // golden section: one new evaluation per step, the other point carried over
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut lo, mut hi) = (best - step, best + step);
    let (mut a, mut b) = (hi - g * (hi - lo), lo + g * (hi - lo));
    let (mut fa, mut fb) = (cost(a), cost(b));
    for _ in 0..40 {
        if fa < fb {
            (hi, b, fb) = (b, a, fa);
            a = hi - g * (hi - lo);
            fa = cost(a);
        } else {
            (lo, a, fa) = (a, b, fb);
            b = lo + g * (hi - lo);
            fb = cost(b);
        }
    }
    0.5 * (lo + hi)
}

/// The 2×2 position block of a `Pose2D` covariance (symmetrised), if it is well formed.
pub(crate) fn position_covariance(p: &pb::Pose2D) -> Option<Matrix2<f64>> {
    let c = &p.covariance;
    (c.len() == 9 && c.iter().all(|v| v.is_finite()))
        .then(|| Matrix2::new(c[0], 0.5 * (c[1] + c[3]), 0.5 * (c[1] + c[3]), c[4]))
}

/// `cov` with its eigenvalues floored at `floor` (`floor · I` when unknown).
pub(crate) fn floored(cov: Option<Matrix2<f64>>, floor: f64) -> Matrix2<f64> {
    let Some(c) = cov else { return Matrix2::identity() * floor };
    let eig = c.symmetric_eigen();
    let v = eig.eigenvectors;
    let l = eig.eigenvalues.map(|l| l.max(floor));
    v * Matrix2::from_diagonal(&l) * v.transpose()
}

/// Tests the dock return of `poses` (a run's trajectory, at least 3 poses, checked by the
/// caller) under `cfg` (see the module docs). `graph` gives the dock's heading σ and the
/// position floors; `want_heading` is false when the method closes the position only
/// (`pose_graph.dock_yaw = false`, the paper's MLP loss): every test still gates it, since a
/// robot that does not face the way it left is not on its dock.
pub fn test_dock_return(
    poses: &[pb::Pose2D],
    cfg: &DockTestConfig,
    graph: &PoseGraphConfig,
    want_heading: bool,
) -> Verdict {
    let full = if want_heading { Decision::Closed } else { Decision::PositionOnly };
    if !cfg.enabled {
        return Verdict {
            tests: Vec::new(),
            decision: full,
            drift_rad: 0.0,
            predicted_drift_rad: None,
            reason: "dock tests off (dock_test.enabled = false): every constraint applied".into(),
        };
    }
    let n = poses.len();
    let (first, last) = (&poses[0], &poses[n - 1]);
    let t_s = (last.t_ns - first.t_ns) as f64 * 1e-9;
    let nodes = crate::select_nodes(poses, 2.0);
    let steps = steps(poses, &nodes);
    let path_m: f64 = steps.iter().map(|(_, d)| d.norm()).sum();
    // the position error that is not the heading's, and the seated robot's own spread
    let floor = (graph.pos_floor_m_per_sqrt_m.powi(2) * path_m
        + graph.pos_floor_m_per_sqrt_s.powi(2) * t_s)
        .max(1e-8);
    let growth = match (position_covariance(first), position_covariance(last)) {
        (Some(a), Some(b)) => Some(b - a),
        _ => None,
    };
    let sigma_p = floored(growth, floor)
        + Matrix2::identity()
            * (cfg.position_sigma_m.powi(2) + (cfg.position_sigma_per_m * path_m).powi(2));
    let info_p = sigma_p.try_inverse().unwrap_or_else(|| Matrix2::identity() / floor);
    // the heading drift under the hypothesis: from the bias change the rests saw when the
    // poses carry it, else 0 ± the drift model's σ
    let predicted = match (first.yaw_rate_bias, last.yaw_rate_bias) {
        (Some(a), Some(b)) if cfg.rest_bias && (b - a).is_finite() => {
            Some(predicted_drift(b - a, t_s, cfg))
        }
        _ => None,
    };
    let (mu, sd) = predicted
        .unwrap_or((0.0, (cfg.heading_drift_deg_per_min.to_radians() * t_s / 60.0).max(1e-6)));
    let mahalanobis = |e: Vector2<f64>| (e.transpose() * info_p * e)[0];
    // the position test: the end gap after the drift that explains it best, with the drift's
    // own prior (its χ² is the end gap's against Σ_p + the drift's effect)
    let pi = std::f64::consts::PI;
    let prior = |d: f64| ((d - mu) / sd).powi(2);
    let with_prior = minimise(|d| mahalanobis(dedrifted_gap(&steps, d).0) + prior(d), pi);
    let (resid, _) = dedrifted_gap(&steps, with_prior);
    let chi2_p = mahalanobis(resid) + prior(with_prior);
    let along = if resid.norm() > 1e-12 { resid / resid.norm() } else { Vector2::x() };
    let position = DockTest {
        name: "position",
        value: resid.norm(),
        sigma: (along.transpose() * sigma_p * along)[0].sqrt(),
        chi2: chi2_p,
        gate: cfg.position_gate,
        passed: chi2_p <= cfg.position_gate,
    };
    let sdock = graph.dock_yaw_sigma_deg.to_radians();
    let rh = wrap_angle(last.yaw - first.yaw);
    let sh = (sd * sd + sdock * sdock).sqrt();
    let heading = DockTest::scalar("heading", wrap_angle(rh - mu), sh, cfg.heading_gate);
    // the consistency test: two estimates of the same drift, the end heading's and the end
    // position's alone (no prior: it is common to both), searched within 5σ of the drift —
    // beyond, a turn of the whole path that happens to close it is no drift, and where the
    // position says little such a turn can win
    let drift = mu + minimise(|e| mahalanobis(dedrifted_gap(&steps, mu + e).0), 5.0 * sd);
    let (_, de) = dedrifted_gap(&steps, drift);
    let var_drift = 1.0 / mahalanobis(de).max(1e-12);
    let c = wrap_angle(rh - drift);
    let sc = (var_drift + sdock * sdock).sqrt();
    let consistency = DockTest::scalar("consistency", c, sc, cfg.heading_gate);
    let tests = vec![position, heading, consistency];
    let failed: Vec<String> = tests.iter().filter(|t| !t.passed).map(DockTest::sentence).collect();
    let (decision, reason) = if !tests[0].passed {
        (Decision::NotClosed, format!("{}: not docked, no closure", tests[0].sentence()))
    } else if failed.is_empty() {
        let all = tests.iter().map(DockTest::sentence).collect::<Vec<_>>().join("; ");
        if want_heading {
            (Decision::Closed, all)
        } else {
            (Decision::PositionOnly, format!("{all}; the method closes the position only"))
        }
    } else {
        match cfg.on_heading_rejected {
            OnHeadingRejected::Open => (
                Decision::NotClosed,
                format!(
                    "{}: not applied (not facing the way it left: not seated), no closure",
                    failed.join("; ")
                ),
            ),
            OnHeadingRejected::PositionOnly => (
                Decision::PositionOnly,
                format!("{}: heading not applied, position only", failed.join("; ")),
            ),
        }
    };
    let reason = match predicted {
        Some((m, s)) => format!(
            "{reason} (the drift the rests' gyro-bias change predicts, taken out of every test: \
             {:.1}° ± {:.1}°)",
            m.to_degrees(),
            s.to_degrees()
        ),
        None => reason,
    };
    Verdict { tests, decision, drift_rad: drift, predicted_drift_rad: predicted, reason }
}

/// The heading drift a gyro-bias change `delta_b` (rad/s) between a run's start and end rests
/// makes over `t_s` seconds, and its σ, rad. How the bias went from one to the other is not
/// observed; any monotone way gives a drift between 0 and `delta_b · T`, so the prediction is
/// its middle with the σ of a uniform spread over that range (`|delta_b| T / √12`); on top, what
/// the bias change does not explain: `unexplained_drift_deg_per_min · T` and the bias's random
/// walk between the rests, `q √(T³/12)`.
pub fn predicted_drift(delta_b: f64, t_s: f64, cfg: &DockTestConfig) -> (f64, f64) {
    let span = delta_b * t_s;
    let unexplained = cfg.unexplained_drift_deg_per_min.to_radians() * t_s / 60.0;
    let walk = cfg.bias_walk_deg_s_per_sqrt_s.to_radians() * (t_s.powi(3) / 12.0).sqrt();
    let var = span * span / 12.0 + unexplained * unexplained + walk * walk;
    (0.5 * span, var.sqrt().max(1e-6))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lawnmower loop at 0.3 m/s, 10 Hz, back to its start; the heading error grows linearly
    /// to `drift` rad; the end is then turned by `end_turn` rad and moved by `end_offset` m
    /// (a robot that parked). Position σ grows as 0.02 m/√s.
    pub(crate) fn run(drift: f64, end_turn: f64, end_offset: [f64; 2]) -> Vec<pb::Pose2D> {
        let mut truth = Vec::new();
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        let legs: Vec<(f64, f64)> = (0..8)
            .flat_map(|i| {
                let turn = if i % 2 == 0 { 1.0 } else { -1.0 };
                [
                    (8.0, 0.0),
                    (0.0, turn * std::f64::consts::FRAC_PI_2),
                    (0.5, 0.0),
                    (0.0, turn * std::f64::consts::FRAC_PI_2),
                ]
            })
            .collect();
        for (dist, turn) in legs {
            if dist > 0.0 {
                for _ in 0..(dist / 0.03) as usize {
                    truth.push((x, y, yaw));
                    x += 0.03 * yaw.cos();
                    y += 0.03 * yaw.sin();
                }
            } else {
                for i in 0..20 {
                    truth.push((x, y, yaw + turn * f64::from(i) / 20.0));
                }
                yaw += turn;
            }
        }
        // home along x = 0 then y back to the start
        while y.abs() > 0.03 {
            truth.push((x, y, -y.signum() * std::f64::consts::FRAC_PI_2));
            y -= 0.03 * y.signum();
        }
        while x.abs() > 0.03 {
            truth.push((x, y, std::f64::consts::PI));
            x -= 0.03 * x.signum();
        }
        truth.push((end_offset[0], end_offset[1], end_turn));
        let n = truth.len();
        // the odometry: truth with a linear heading error carried through the path
        let mut out = Vec::with_capacity(n);
        let (mut ex, mut ey) = (0.0, 0.0);
        for i in 0..n {
            let w = i as f64 / (n - 1) as f64;
            if i > 0 {
                let (dx, dy) = (truth[i].0 - truth[i - 1].0, truth[i].1 - truth[i - 1].1);
                let (s, c) = (drift * w).sin_cos();
                ex += c * dx - s * dy;
                ey += s * dx + c * dy;
            }
            let var = 0.02f64.powi(2) * i as f64 * 0.1;
            out.push(pb::Pose2D {
                t_ns: i as u64 * 100_000_000,
                x: ex,
                y: ey,
                yaw: truth[i].2 + drift * w,
                covariance: vec![var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 0.0025],
                frame_id: "odom".into(),
                yaw_rate_bias: None,
            });
        }
        out
    }

    /// The defaults, with a docking manoeuvre whose odometry is known to 0.1 m (the synthetic
    /// runs' is exact).
    fn tight() -> DockTestConfig {
        DockTestConfig {
            position_sigma_m: 0.1,
            position_sigma_per_m: 0.0,
            ..DockTestConfig::default()
        }
    }

    fn verdict(p: &[pb::Pose2D]) -> Verdict {
        test_dock_return(p, &tight(), &PoseGraphConfig::default(), true)
    }

    #[test]
    fn a_seated_run_passes_every_test_and_the_drift_is_found() {
        let p = run(12f64.to_radians(), 0.0, [0.0, 0.0]);
        let v = verdict(&p);
        assert_eq!(v.decision, Decision::Closed, "{}", v.reason);
        assert!((v.drift_rad.to_degrees() - 12.0).abs() < 1.0, "{}", v.drift_rad.to_degrees());
    }

    #[test]
    fn a_robot_facing_the_other_way_fails_the_heading_test() {
        let p = run(5f64.to_radians(), 171f64.to_radians(), [0.0, 0.0]);
        let v = verdict(&p);
        assert_eq!(v.decision, Decision::NotClosed);
        assert!(!v.tests[1].passed);
        assert!(v.reason.contains("heading test: 176.0° off"), "{}", v.reason);
    }

    #[test]
    fn a_turn_within_the_drift_fails_the_consistency_test() {
        // 20° off: within the heading's 3σ (27° for this 4-minute run at 2°/min), but not
        // what the end position says the heading drifted
        let p = run(3f64.to_radians(), 20f64.to_radians(), [0.0, 0.0]);
        let loose = DockTestConfig { heading_drift_deg_per_min: 2.0, ..tight() };
        let v = test_dock_return(&p, &loose, &PoseGraphConfig::default(), true);
        assert!(v.tests[1].passed, "{}", v.reason);
        assert!(!v.tests[2].passed, "{}", v.reason);
        assert_eq!(v.decision, Decision::NotClosed);
        let cfg = DockTestConfig { on_heading_rejected: OnHeadingRejected::PositionOnly, ..loose };
        let v = test_dock_return(&p, &cfg, &PoseGraphConfig::default(), true);
        assert_eq!(v.decision, Decision::PositionOnly);
    }

    #[test]
    fn a_robot_parked_away_fails_the_position_test() {
        let p = run(3f64.to_radians(), 0.0, [1.5, 0.0]);
        let v = verdict(&p);
        assert!(!v.tests[0].passed, "{}", v.reason);
        assert_eq!(v.decision, Decision::NotClosed);
        assert!(v.reason.contains("not docked"), "{}", v.reason);
    }

    #[test]
    fn off_applies_everything() {
        let p = run(0.0, 3.0, [5.0, 0.0]);
        let cfg = DockTestConfig { enabled: false, ..DockTestConfig::default() };
        let v = test_dock_return(&p, &cfg, &PoseGraphConfig::default(), true);
        assert_eq!(v.decision, Decision::Closed);
        assert!(v.tests.is_empty());
    }

    /// `p` with the orientation filter's bias `a` at its first pose and `b` at its last (rad/s).
    fn with_bias(mut p: Vec<pb::Pose2D>, a: f64, b: f64) -> Vec<pb::Pose2D> {
        let n = p.len();
        p[0].yaw_rate_bias = Some(a);
        p[n - 1].yaw_rate_bias = Some(b);
        p
    }

    #[test]
    fn the_rests_bias_change_predicts_a_drift_the_drift_model_would_reject() {
        // 25° in about 4.4 minutes: far beyond 1°/min, as a phone warming up drifts
        let drift = 25f64.to_radians();
        let p = run(drift, 0.0, [0.0, 0.0]);
        let t_s = (p[p.len() - 1].t_ns - p[0].t_ns) as f64 * 1e-9;
        let v = verdict(&p);
        assert!(!v.tests[1].passed, "{}", v.reason);
        assert_eq!(v.predicted_drift_rad, None);
        // the bias rose steadily by 2·drift/T: the drift is its integral, (Δb T) / 2
        let p = with_bias(p, 0.01, 0.01 + 2.0 * drift / t_s);
        let v = verdict(&p);
        assert_eq!(v.decision, Decision::Closed, "{}", v.reason);
        let (mu, sd) = v.predicted_drift_rad.unwrap();
        assert!((mu - drift).abs() < 1e-9, "{mu}");
        // the spread of any monotone way between the rests, 0.5°/min unexplained and the walk
        let walk = 0.0005f64.to_radians() * (t_s.powi(3) / 12.0).sqrt();
        let linear = 0.5f64.to_radians() * t_s / 60.0;
        let want = ((2.0 * drift).powi(2) / 12.0 + linear * linear + walk * walk).sqrt();
        assert!((sd - want).abs() < 1e-9, "{sd} {want}");
        assert!(
            v.reason
                .contains("the rests' gyro-bias change predicts, taken out of every test: 25.0°"),
            "{}",
            v.reason
        );
        let off = DockTestConfig { rest_bias: false, ..tight() };
        let v = test_dock_return(&p, &off, &PoseGraphConfig::default(), true);
        assert!(!v.tests[1].passed && v.predicted_drift_rad.is_none(), "{}", v.reason);
    }

    #[test]
    fn a_turn_the_rests_bias_change_does_not_explain_fails_the_heading_test() {
        // parked 12° off, the gyro bias the same at both rests: within the drift model's 3σ
        // (13°), not within what the unchanged bias leaves (3σ 8°: 0.5°/min, the walk, the
        // dock's 2°)
        let p = run(0.0, 12f64.to_radians(), [0.0, 0.0]);
        assert!(verdict(&p).tests[1].passed);
        let v = verdict(&with_bias(p, 0.002, 0.002));
        assert!(!v.tests[1].passed, "{}", v.reason);
        assert_eq!(v.decision, Decision::NotClosed);
        assert!(v.reason.contains("heading test: 12.0° off"), "{}", v.reason);
    }
}
