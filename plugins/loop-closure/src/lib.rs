//! Offline loop closure at the dock (the paper's section "Offline Pose Refinement through Loop
//! Closure"): a robot vacuum starts and ends its run on its charging dock, so the run's last
//! pose must coincide with its first; the drift the odometry accumulated shows as the gap
//! between them, and spreading its correction over the run refines every pose.
//!
//! Two methods, chosen by `method` in the stage's config ([`LoopClosureConfig`]):
//!
//! * **`mlp`** ([`mlp`], the paper's): a three-layer MLP maps the normalised frame
//!   index to per-frame corrections — a rotation increment `r_t` and a displacement `l_t` —
//!   trained by Adam (lr 0.01, 100 full-batch epochs) on
//!   `‖p'_T − p_1‖² + ‖Σ r_t‖² + max_t |p'_t − p'_{t−1} − v_t|`. See the module docs for how
//!   `r_t` is read (cumulatively), how the outputs are scaled and what the loss does and does
//!   not constrain.
//! * **`pose-graph`** ([`graph`], the classical alternative, the default — it measured better
//!   than the paper's MLP on every row of the README's Table I): nodes at the poses, odometry
//!   factors weighted by the filter's covariance growth and a heading random walk, and one
//!   dock-return factor from the last node to the first, each under a robust loss;
//!   Levenberg–Marquardt with the first node (the dock) fixed, each step one sparse Cholesky
//!   solve (`nalgebra-sparse`).
//!
//! Both run on a decimated copy of the trajectory (`rate_hz`) when asked to and interpolate
//! their corrections back to every input pose, so the output has the input's poses, times and
//! covariances, in frame `map` (REP-105: loop-closed poses are `map`, the odometry's `odom`).
//!
//! # Configuration (`[[stages]] kind = "loop-closure"`, every key optional; the defaults)
//!
//! ```toml
//! [stages.config]
//! method = "pose-graph"        # or "mlp" (the paper's)
//! input = "trajectory"         # or "trajectory_smoothed"
//! frame_id = "map"
//! [stages.config.mlp]
//! epochs = 100                 # Adam steps, full batch (the paper)
//! lr = 0.01                    # (the paper)
//! hidden = 64                  # units per hidden layer (the paper)
//! rate_hz = 2.0                # refinement frame rate; 0 = every pose
//! seed = 0
//! yaw_closure_weight = 0.0     # ours: w · wrap(ψ'_T − ψ'_1)²; 0 = the paper's loss
//! precision = "f32"            # or "f64"
//! [stages.config.pose_graph]
//! rate_hz = 0.0                # node rate; 0 = a node at every pose
//! dock_sigma_m = 3.0           # the end position: as well as a docking manoeuvre's odometry
//! dock_yaw_sigma_deg = 2.0
//! dock_yaw = true
//! yaw_rw_deg_per_sqrt_s = 0.0     # 0: the drift model's (dock_test.heading_drift_deg_per_min)
//! pos_floor_m_per_sqrt_m = 0.01
//! pos_floor_m_per_sqrt_s = 0.01
//! max_iterations = 20
//! robust = "cauchy"            # or "huber", "none": the loss on every factor
//! robust_scale = 3.0           # σ
//! [stages.config.dock_test]    # the tests before either method applies anything
//! enabled = true
//! position_gate = 11.83        # χ², 2 degrees of freedom (99.73 %)
//! heading_gate = 9.0           # χ², 1 degree of freedom (3σ)
//! heading_drift_deg_per_min = 1.0
//! rest_bias = true             # the drift predicted from the start and end rests' gyro bias
//! unexplained_drift_deg_per_min = 0.5
//! bias_walk_deg_s_per_sqrt_s = 0.0005
//! position_sigma_m = 1.5
//! position_sigma_per_m = 0.02  # of the path driven
//! on_heading_rejected = "open" # or "position-only"
//! [stages.config.landmarks]    # products as landmarks of the pose graph ([`landmarks`])
//! enabled = false
//! bearing_sigma_deg = 3.0      # a box centre's bearing
//! range_sigma_rel = 0.15       # of the range (monocular depth's per-picture scale)
//! range_sigma_min_m = 0.05
//! gate = 13.8                  # χ², 2 degrees of freedom (99.9 %)
//! min_similarity = 0.85        # of the normalised names
//! min_captures = 2             # seen in fewer captures: no constraint
//! names = "recorded"          # the captures' names: "recorded" or "perceived" (as the mapping stage's)
//! depth = "recorded"
//! max_depth_m = 6.0
//! node_rate_hz = 1.0           # graph nodes with landmarks (fill-in), Hz
//! live_every_captures = 0      # the live solve after every N captures; 0 = at the end only
//! live_interval_of_run = 0.1   # and at least this share of the run so far after the last
//! ```
//!
//! # The dock return is a hypothesis ([`dock`])
//!
//! A run the segmenter calls docked ended at rest near its start by the live estimate; the
//! robot may be seated on its dock, or parked beside it facing another way. Before either
//! method applies anything, the end position is tested against the start (the filter's
//! position covariance grown over the run, after the heading drift that explains it), the end
//! heading against the start heading (the heading drift), and the two against each other
//! (the heading drift the end position implies), each with a χ² gate. What fails is not
//! applied, and the run report ([`Report::to_pb`], published on `closure`) says which test
//! failed with its numbers.
//!
//! # Products as landmarks ([`landmarks`]; off in [`LoopClosureConfig::default`], on in the shipped config)
//!
//! With `[landmarks] enabled` the stage also reads the run's captures and their names and depth,
//! and the pose graph gets a node per product seen in at least two captures and a factor per
//! sighting (range–bearing, under the same robust loss), associated by name and a Mahalanobis
//! gate on the odometry, then once more on the corrected path. They refine a docked run with
//! the dock's constraints, alone where the dock tests reject the return (a robot parked facing
//! another way), and alone a run that ended away from its dock ([`refine_away`]). With them
//! the graph also estimates the run's speed scale and the depth's scale (and, off by default,
//! the camera's yaw): [`graph`]'s calibration node, reported in the closure report. On the
//! synthetic 10-minute run below with a product every few metres, seen to 1 cm
//! (`tests/landmarks.rs`): RMS 0.94 m open, 0.042 m with the dock, 0.039 m with the dock and
//! the landmarks; cut before it returns (no dock), 0.95 m open and 0.055 m with the landmarks
//! alone; with the odometry's distances 15 % short too, 0.20 m without the speed scale and
//! 0.034 m with it (found 1.178 for 1.176). The graph's nodes are thinned to `node_rate_hz`
//! and eliminated in time order, each landmark after the last node that sees it (fill-in), the
//! calibration node last: the full solve of a 30-minute run takes 0.84 s, of an hour 4.4 s
//! (release, `cargo bench -p piggyback-loop-closure --bench landmarks`).
//!
//! **Live** ([`live`], `live_every_captures`; 10 in the shipped config): during a run the stage
//! solves the run so far with its landmarks alone after every few captures (and at least a tenth
//! of the run after the last solve), on the captures' poses, and publishes the corrected run on
//! `trajectory_live` and `map → odom` on `map_odom` (the mapping stage maps the captures it
//! covered with it; the recorder mirrors it on `/tf`). What a solve sees depends on the data
//! alone, so live and replay publish the same bytes (`tests/pipeline.rs`). On the synthetic run
//! the last live solve, 90 % into the run, is 0.054 m RMS at the captures against 0.90 m open;
//! the live solves of a 30-minute run take 0.33 % of a core, of an hour 1.05 % (the longest
//! single solve 0.83 s and 4.9 s: the stage is busy that long; same bench).
//!
//! # What they achieve (tests/synthetic.rs, benches/refine.rs)
//!
//! On a 10-minute lawnmower run (0.3 m/s, 10 Hz poses) whose odometry has a heading drift
//! growing linearly to 15° (end gap 2.04 m, RMS error 0.94 m):
//!
//! | method | gap after | RMS vs truth | heading RMS |
//! |---|---:|---:|---:|
//! | input | 2.04 m | 0.94 m | 8.7° |
//! | `pose-graph` (defaults) | — | 0.04 m | 0.36° |
//! | `pose-graph`, `dock_sigma_m = 0.05`, `yaw_rw_deg_per_sqrt_s = 1` (the earlier defaults) | 0.00 m | 0.013 m | 0.08° |
//! | `pose-graph`, `dock_yaw = false`, `dock_sigma_m = 0.05` | 0.00 m | 0.82 m | |
//! | `mlp` (the paper's loss) | 0.04 m | 1.66 m | 8.8° |
//! | `mlp`, `yaw_closure_weight = 10` | 0.006 m | 0.21 m | 1.2° |
//!
//! A pure heading drift is what the earlier defaults suit best; on the held-out simulated
//! runs, whose end gaps are mostly not the heading's (the docking manoeuvre's own odometry,
//! the network's speed and direction), they bent 6 of 12 seated runs more than 5 % worse than
//! the open trajectory, the defaults none (see [`PoseGraphConfig::dock_sigma_m`]).
//!
//! The paper's loss closes the gap but spreads it as a translation; on a heading drift that is
//! not the truth (see [`mlp`]). Time on one core (`benches/refine.rs`, dev profile, this crate
//! at `opt-level = 2`): 15 min of poses (9000) — `mlp` 0.40 s, `pose-graph` with the dock
//! tests 0.09 s; one hour (36000) — `mlp` 1.7 s, `pose-graph` 0.52 s.
//!
//! [`refine`] is the library entry; [`stage::LoopClosureStage`] the daemon stage
//! (`kind = "loop-closure"`), which tests and refines a run's `trajectory` when the run ends
//! `Docked`, publishes the refined trajectory on `trajectory_refined` when a constraint was
//! applied, and a run report on `closure` for every run that ended (with the live solve, also
//! `trajectory_live` and `map_odom` during the run).
//!
//! Solver choice: ours, extended (factors of any kind between any two nodes, a robust kernel by
//! reweighting), not a general crate: the problem is a chain of 3-DoF poses with one loop
//! factor, whose normal matrix our block pattern factors without fill-in. Measured by
//! `tools/solver-comparison/` on the 15 held-out runs our dock tests close (about 8 300 nodes
//! each, release): factrs 0.3 and tiny-solver 0.18 reach our solution to within 1e-6 m, in
//! 2.56 s and 12.6 s in all against our 0.77 s, and either adds about 2 minutes of clean build
//! (faer) and a second nalgebra; apex-solver was not tried. Landmark factors across the chain
//! are where the libraries' fill-reducing orderings could win: measure again there.
//!
//! Crate choices: nalgebra (the workspace's one math crate; its dynamic `gemm` calls the
//! `matrixmultiply` kernels for f32/f64) for the MLP's batched matrix products; gradients are
//! written out by hand (reverse mode through the MLP, the cumulative sums, the rotations and
//! the max) rather than taken from an autodiff crate — the network is three matrices and the
//! loss a dozen lines, and a finite-difference test checks every layer. `nalgebra-sparse`
//! (dimforge's sparse companion of nalgebra) provides the CSC matrix and the sparse Cholesky of
//! the pose graph; with the first node fixed the system is block-tridiagonal, so the Cholesky
//! factor has no fill-in and needs no reordering. No random-number crate: the MLP's
//! initialisation uses a splitmix64 generator seeded from the config.

pub mod config;
pub mod dock;
pub mod graph;
pub mod landmarks;
pub mod live;
pub mod mlp;
pub mod stage;

use std::time::Instant;

use piggyback_proto::pb;

pub use config::{
    Input, LoopClosureConfig, LoopClosureError, Method, MlpConfig, PoseGraphConfig, Precision,
    Robust,
};
pub use dock::{Decision, DockTest, DockTestConfig, OnHeadingRejected, Verdict};
pub use graph::Calibration;
pub use stage::LoopClosureStage;

/// What a refinement did.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    /// The method used.
    pub method: Method,
    /// The dock tests and what they allowed ([`dock`]).
    pub verdict: Verdict,
    /// Frames (MLP) or nodes (pose graph) optimised, after decimation (0: nothing applied).
    pub frames: usize,
    /// Adam epochs or Levenberg–Marquardt iterations run.
    pub iterations: usize,
    /// Distance from the last input pose to the first, m.
    pub gap_before_m: f64,
    /// Distance from the last refined pose to the first, m.
    pub gap_after_m: f64,
    /// Pose graph: the robust cost Σ ρ(eᵀΩe) at the input (MLP: 0, not kept).
    pub cost_before: f64,
    /// The final loss (MLP: the paper's loss; pose graph: the robust cost).
    pub final_loss: f64,
    /// Pose graph: factors whose final robust weight is below ½.
    pub down_weighted: usize,
    /// Pose graph: the dock factor's residual at the solution (m, rad) and its robust weight.
    pub dock_residual: Option<(f64, f64, f64)>,
    /// Wall time of the refinement, s (the only non-deterministic field).
    pub elapsed_s: f64,
    /// Products as landmarks: landmarks in the graph, sightings tied to them, and those
    /// down-weighted by the robust loss at the solution.
    pub landmarks: usize,
    pub landmark_sightings: usize,
    pub landmark_outliers: usize,
    /// With landmarks: the run's speed scale, the camera's yaw on the robot and the depth's
    /// scale, estimated in the graph (`landmarks.speed_scale_sigma`, `camera_yaw_sigma_deg`,
    /// `depth_scale_sigma`): the speed scale applied to the refined poses, the others handed to
    /// the mapping with them.
    pub calibration: Option<Calibration>,
}

impl Report {
    /// True when a constraint was applied (the poses are refined): the dock's, or landmarks'.
    pub fn applied(&self) -> bool {
        self.verdict.decision != Decision::NotClosed || self.landmarks > 0
    }

    /// The run report as published on `closure`.
    pub fn to_pb(
        &self,
        run_id: &str,
        t_ns: u64,
        end_kind: &str,
        poses: usize,
    ) -> pb::ClosureReport {
        let (dock_m, dock_rad, dock_w) = self.dock_residual.unwrap_or((0.0, 0.0, 0.0));
        pb::ClosureReport {
            run_id: run_id.to_string(),
            t_ns,
            end_kind: end_kind.to_string(),
            method: self.method.as_str().to_string(),
            decision: self.verdict.decision.as_str().to_string(),
            reason: self.verdict.reason.clone(),
            tests: self
                .verdict
                .tests
                .iter()
                .map(|t| pb::ClosureTest {
                    name: t.name.to_string(),
                    value: t.value,
                    sigma: t.sigma,
                    chi2: t.chi2,
                    gate: t.gate,
                    passed: t.passed,
                })
                .collect(),
            gap_before_m: self.gap_before_m,
            gap_after_m: self.gap_after_m,
            iterations: u32::try_from(self.iterations).unwrap_or(u32::MAX),
            cost_before: self.cost_before,
            cost_after: self.final_loss,
            down_weighted: u32::try_from(self.down_weighted).unwrap_or(u32::MAX),
            dock_residual_m: dock_m,
            dock_residual_rad: dock_rad,
            dock_weight: dock_w,
            drift_rad: self.verdict.drift_rad,
            poses: u32::try_from(poses).unwrap_or(u32::MAX),
            landmarks: u32::try_from(self.landmarks).unwrap_or(u32::MAX),
            landmark_sightings: u32::try_from(self.landmark_sightings).unwrap_or(u32::MAX),
            landmark_outliers: u32::try_from(self.landmark_outliers).unwrap_or(u32::MAX),
            speed_scale: self.calibration.map_or(0.0, |c| c.speed_scale),
            speed_scale_sigma: self.calibration.map_or(0.0, |c| c.speed_scale_sigma),
            camera_yaw_rad: self.calibration.map_or(0.0, |c| c.camera_yaw_rad),
            camera_yaw_sigma_rad: self.calibration.map_or(0.0, |c| c.camera_yaw_sigma_rad),
            depth_scale: self.calibration.map_or(0.0, |c| c.depth_scale),
            depth_scale_sigma: self.calibration.map_or(0.0, |c| c.depth_scale_sigma),
        }
    }
}

/// The report of a run that was not refined at all (`decision = "skipped"`): it did not end
/// at rest near its start, or its refinement failed (`reason`).
pub fn skipped_report(
    run_id: &str,
    t_ns: u64,
    end_kind: &str,
    method: Method,
    reason: String,
) -> pb::ClosureReport {
    pb::ClosureReport {
        run_id: run_id.to_string(),
        t_ns,
        end_kind: end_kind.to_string(),
        method: method.as_str().to_string(),
        decision: "skipped".into(),
        reason,
        ..pb::ClosureReport::default()
    }
}

/// Levenberg–Marquardt iterations of the solve whose result the landmarks are associated
/// again on (the final solve runs `pose_graph.max_iterations`).
const ASSOCIATION_ITERATIONS: usize = 5;

/// A refined trajectory.
#[derive(Debug, Clone, PartialEq)]
pub struct Refined {
    /// One pose per input pose: same `t_ns`, covariance copied. Refined (frame `map` from the
    /// config) when [`Report::applied`], else the input poses unchanged.
    pub poses: Vec<pb::Pose2D>,
    /// What was done.
    pub report: Report,
    /// The landmarks of the graph at the solution (frame `map`): name, position, sightings.
    pub landmarks: Vec<(String, [f64; 2], usize)>,
}

/// A planar pose, the unit both methods work in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct P3 {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Refines a run that ended at rest near its start: the dock return is tested first
/// ([`dock::test_dock_return`]); what passes is applied — the last pose pulled onto the first
/// and the correction spread over the run by `cfg.method` —, and when nothing passes the
/// input is handed back unchanged with the report saying why.
///
/// Errors: fewer than 3 poses, a non-finite position or yaw, time going backwards, an invalid
/// config, or an optimisation that diverged. A non-finite or malformed covariance is treated as
/// unknown.
pub fn refine(poses: &[pb::Pose2D], cfg: &LoopClosureConfig) -> Result<Refined, LoopClosureError> {
    refine_with(poses, &[], cfg)
}

/// [`refine`] with the run's product sightings (in time order, grouped by capture): with
/// `cfg.landmarks.enabled` and the pose graph, the products seen in several captures are
/// landmarks of the graph ([`landmarks`]) — with the dock's constraints where the dock tests let
/// them through, alone where they do not.
pub fn refine_with(
    poses: &[pb::Pose2D],
    sightings: &[landmarks::Sighting],
    cfg: &LoopClosureConfig,
) -> Result<Refined, LoopClosureError> {
    refine_run(poses, sightings, cfg, None)
}

/// A run that did not end on its dock (`end_kind`: the segmenter's `ended` or `aborted`): no
/// dock return to test or apply; with `cfg.landmarks.enabled` and sightings, [`refine_with`]'s
/// landmarks alone correct it, else it is handed back unchanged (decision `not-closed`).
pub fn refine_away(
    poses: &[pb::Pose2D],
    sightings: &[landmarks::Sighting],
    cfg: &LoopClosureConfig,
    end_kind: &str,
) -> Result<Refined, LoopClosureError> {
    refine_run(poses, sightings, cfg, Some(end_kind))
}

/// A run still under way (the live solve, [`live`]): as [`refine_away`], its landmarks alone.
pub fn refine_live(
    poses: &[pb::Pose2D],
    sightings: &[landmarks::Sighting],
    cfg: &LoopClosureConfig,
) -> Result<Refined, LoopClosureError> {
    refine_run(poses, sightings, cfg, Some("is under way"))
}

/// [`refine_with`], or [`refine_away`] for a run that ended `away` (its end kind).
fn refine_run(
    poses: &[pb::Pose2D],
    sightings: &[landmarks::Sighting],
    cfg: &LoopClosureConfig,
    away: Option<&str>,
) -> Result<Refined, LoopClosureError> {
    let started = Instant::now();
    cfg.validate()?;
    check_input(poses)?;
    let input: Vec<P3> = poses.iter().map(|p| P3 { x: p.x, y: p.y, yaw: p.yaw }).collect();
    let want_heading = match cfg.method {
        Method::Mlp => cfg.mlp.yaw_closure_weight > 0.0,
        Method::PoseGraph => cfg.pose_graph.dock_yaw,
    };
    let verdict = match away {
        None => dock::test_dock_return(poses, &cfg.dock_test, &cfg.pose_graph, want_heading),
        Some(kind) => Verdict {
            tests: Vec::new(),
            decision: Decision::NotClosed,
            drift_rad: 0.0,
            predicted_drift_rad: None,
            reason: format!("the run {kind}, not on its dock: no dock return to test"),
        },
    };
    let gap = |a: &P3, b: &P3| (a.x - b.x).hypot(a.y - b.y);
    let n = input.len();
    let mut report = Report {
        method: cfg.method,
        verdict,
        frames: 0,
        iterations: 0,
        gap_before_m: gap(&input[n - 1], &input[0]),
        gap_after_m: gap(&input[n - 1], &input[0]),
        cost_before: 0.0,
        final_loss: 0.0,
        down_weighted: 0,
        dock_residual: None,
        elapsed_s: 0.0,
        landmarks: 0,
        landmark_sightings: 0,
        landmark_outliers: 0,
        calibration: None,
    };
    let use_landmarks =
        cfg.landmarks.enabled && cfg.method == Method::PoseGraph && !sightings.is_empty();
    let heading = report.verdict.decision == Decision::Closed;
    let mut placed = Vec::new();
    let out = match (report.verdict.decision, cfg.method) {
        (Decision::NotClosed, _) if !use_landmarks => {
            report.elapsed_s = started.elapsed().as_secs_f64();
            return Ok(Refined { poses: poses.to_vec(), report, landmarks: Vec::new() });
        }
        (_, Method::Mlp) => {
            let nodes = select_nodes(poses, cfg.mlp.rate_hz);
            let mut mlp_cfg = cfg.mlp.clone();
            if !heading {
                mlp_cfg.yaw_closure_weight = 0.0;
            }
            let r = mlp::refine_nodes(poses, &input, &nodes, &mlp_cfg)?;
            (report.frames, report.iterations, report.final_loss) =
                (nodes.len(), r.epochs, r.final_loss);
            r.poses
        }
        (decision, Method::PoseGraph) => {
            // with landmarks the nodes are thinned (at most landmarks.node_rate_hz; see there)
            let rate = match (use_landmarks, cfg.pose_graph.rate_hz) {
                (true, r) if r == 0.0 || r > cfg.landmarks.node_rate_hz => {
                    cfg.landmarks.node_rate_hz
                }
                (_, r) => r,
            };
            let nodes = select_nodes(poses, rate);
            let mut graph_cfg = cfg.pose_graph.clone();
            if graph_cfg.yaw_rw_deg_per_sqrt_s == 0.0 {
                // the walk whose σ over the run is the drift model's
                let t_s = (poses[n - 1].t_ns - poses[0].t_ns) as f64 * 1e-9;
                graph_cfg.yaw_rw_deg_per_sqrt_s =
                    (cfg.dock_test.heading_drift_deg_per_min / 60.0 * t_s.sqrt()).max(1e-3);
            }
            let dock = (decision != Decision::NotClosed).then_some(heading);
            let rw = graph_cfg.yaw_rw_deg_per_sqrt_s.to_radians();
            let similarity = &piggyback_mapping::names::similarity;
            let associate = |on: &[pb::Pose2D]| {
                if use_landmarks {
                    landmarks::associate(sightings, on, &cfg.landmarks, rw, similarity)
                } else {
                    Vec::new()
                }
            };
            let solve = |lms: &[landmarks::Landmark], max_iterations: usize| {
                let graph_cfg = PoseGraphConfig { max_iterations, ..graph_cfg.clone() };
                let input_lm =
                    graph::LandmarkInput { sightings, landmarks: lms, cfg: &cfg.landmarks };
                graph::refine_nodes(
                    poses,
                    &input,
                    &nodes,
                    &graph_cfg,
                    dock,
                    (!lms.is_empty()).then_some(&input_lm),
                )
            };
            let mut lms = associate(poses);
            if dock.is_none() && lms.is_empty() {
                report.elapsed_s = started.elapsed().as_secs_f64();
                return Ok(Refined { poses: poses.to_vec(), report, landmarks: Vec::new() });
            }
            // a first solve for the second association need not converge
            let first = if use_landmarks { ASSOCIATION_ITERATIONS } else { usize::MAX };
            let mut r = solve(&lms, graph_cfg.max_iterations.min(first))?;
            if use_landmarks {
                // once more on the corrected path: the sightings of a product that the drift
                // had put past the gate join their landmark now
                let corrected: Vec<pb::Pose2D> = poses
                    .iter()
                    .zip(&r.poses)
                    .map(|(p, q)| pb::Pose2D { x: q.x, y: q.y, yaw: q.yaw, ..p.clone() })
                    .collect();
                let again = associate(&corrected);
                if !(dock.is_none() && again.is_empty()) {
                    lms = again;
                    r = solve(&lms, graph_cfg.max_iterations)?;
                }
            }
            placed = lms
                .iter()
                .zip(&r.landmarks)
                .map(|(l, p)| (l.name.clone(), *p, l.sightings.len()))
                .collect();
            report.landmarks = lms.len();
            report.landmark_sightings = lms.iter().map(|l| l.sightings.len()).sum();
            report.landmark_outliers = r.landmark_outliers;
            report.calibration = r.calibration;
            report.frames = nodes.len();
            report.iterations = r.iterations;
            report.cost_before = r.cost_before;
            report.final_loss = r.cost;
            report.down_weighted = r.down_weighted;
            report.dock_residual = r.dock_residual;
            r.poses
        }
    };
    if let Some(i) =
        out.iter().position(|p| !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite()))
    {
        tracing::warn!(pose = i, "loop closure produced a non-finite pose");
        return Err(LoopClosureError::Diverged {
            method: cfg.method.as_str(),
            step: report.iterations,
        });
    }
    report.gap_after_m = gap(&out[n - 1], &out[0]);
    report.elapsed_s = started.elapsed().as_secs_f64();
    let poses = poses
        .iter()
        .zip(&out)
        .map(|(p, q)| pb::Pose2D {
            t_ns: p.t_ns,
            x: q.x,
            y: q.y,
            yaw: piggyback_proto::geometry::wrap_angle(q.yaw),
            covariance: p.covariance.clone(),
            frame_id: cfg.frame_id.clone(),
            yaw_rate_bias: p.yaw_rate_bias,
        })
        .collect();
    Ok(Refined { poses, report, landmarks: placed })
}

fn check_input(poses: &[pb::Pose2D]) -> Result<(), LoopClosureError> {
    if poses.len() < 3 {
        return Err(LoopClosureError::TooFewPoses { got: poses.len() });
    }
    let mut prev: Option<u64> = None;
    for (index, p) in poses.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite()) {
            return Err(LoopClosureError::NonFinite { index, t_ns: p.t_ns });
        }
        if let Some(prev_t_ns) = prev
            && p.t_ns < prev_t_ns
        {
            return Err(LoopClosureError::Backwards { index, t_ns: p.t_ns, prev_t_ns });
        }
        prev = Some(p.t_ns);
    }
    Ok(())
}

/// Indices of the poses the optimisation runs on: the first, then the first pose at least
/// `1 / rate_hz` after the previous one chosen, and the last. Every pose when `rate_hz` is 0 or
/// when fewer than 3 would be chosen.
pub(crate) fn select_nodes(poses: &[pb::Pose2D], rate_hz: f64) -> Vec<usize> {
    let n = poses.len();
    if rate_hz <= 0.0 || n < 3 {
        return (0..n).collect();
    }
    let period_ns = (1e9 / rate_hz).round().max(1.0) as u64;
    let mut nodes = vec![0];
    let mut next = poses[0].t_ns.saturating_add(period_ns);
    for (i, p) in poses.iter().enumerate().take(n - 1).skip(1) {
        if p.t_ns >= next {
            nodes.push(i);
            next = p.t_ns.saturating_add(period_ns);
        }
    }
    nodes.push(n - 1);
    if nodes.len() < 3 { (0..n).collect() } else { nodes }
}

/// For pose `i`, the node segment `(k, α)` it lies in: nodes `k` and `k + 1`, weight `α` of node
/// `k + 1` by time (by index when the two nodes share a time). Nodes themselves get `α = 1`
/// of their own segment, except the first (`k = 0, α = 0`).
pub(crate) fn segments(poses: &[pb::Pose2D], nodes: &[usize]) -> Vec<(usize, f64)> {
    let mut out = Vec::with_capacity(poses.len());
    out.push((0, 0.0));
    for k in 0..nodes.len().saturating_sub(1) {
        let (a, b) = (nodes[k], nodes[k + 1]);
        let (ta, tb) = (poses[a].t_ns, poses[b].t_ns);
        for (i, p) in poses.iter().enumerate().take(b + 1).skip(a + 1) {
            let alpha = if tb > ta {
                (p.t_ns - ta) as f64 / (tb - ta) as f64
            } else {
                (i - a) as f64 / (b - a) as f64
            };
            out.push((k, alpha));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn poses(n: usize, dt_ns: u64) -> Vec<pb::Pose2D> {
        (0..n)
            .map(|i| pb::Pose2D { t_ns: i as u64 * dt_ns, x: i as f64, ..Default::default() })
            .collect()
    }

    #[test]
    fn decimation_keeps_first_and_last() {
        let p = poses(101, 100_000_000); // 10 s at 10 Hz
        let n = select_nodes(&p, 2.0);
        assert_eq!(n.first(), Some(&0));
        assert_eq!(n.last(), Some(&100));
        assert_eq!(n.len(), 21);
        assert!(n.windows(2).all(|w| w[1] - w[0] == 5));
        assert_eq!(select_nodes(&p, 0.0).len(), 101);
        // a rate below the run's length still leaves three nodes (all poses)
        assert_eq!(select_nodes(&poses(5, 100_000_000), 0.01).len(), 5);
    }

    #[test]
    fn segments_cover_every_pose() {
        let p = poses(11, 100_000_000);
        let nodes = vec![0, 4, 10];
        let s = segments(&p, &nodes);
        assert_eq!(s.len(), 11);
        assert_eq!(s[4], (0, 1.0));
        assert_eq!(s[5].0, 1);
        assert!((s[7].1 - 0.5).abs() < 1e-12);
    }

    #[test]
    fn bad_input_is_a_typed_error() {
        let cfg = LoopClosureConfig::default();
        assert_eq!(
            refine(&poses(2, 1), &cfg).unwrap_err(),
            LoopClosureError::TooFewPoses { got: 2 }
        );
        let mut p = poses(5, 1);
        p[3].y = f64::NAN;
        assert!(matches!(refine(&p, &cfg), Err(LoopClosureError::NonFinite { index: 3, .. })));
        let mut p = poses(5, 10);
        p[2].t_ns = 1;
        assert!(matches!(refine(&p, &cfg), Err(LoopClosureError::Backwards { index: 2, .. })));
    }
}
