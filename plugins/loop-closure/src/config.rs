//! `[[stages]] kind = "loop-closure"` settings ([`LoopClosureConfig`]) and every way a
//! refinement can fail ([`LoopClosureError`]). Every field is optional; unknown keys are
//! rejected with their path.

use serde::{Deserialize, Serialize};

pub use crate::dock::{DockTestConfig, OnHeadingRejected};

/// Which refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Method {
    /// The paper's: a small MLP predicts per-frame corrections, trained by Adam on the
    /// closure loss ([`crate::mlp`]).
    #[serde(rename = "mlp")]
    Mlp,
    /// A classical pose graph with a dock-return edge, solved by Levenberg–Marquardt
    /// ([`crate::graph`]). The default: it measured better than the paper's MLP on every row of
    /// the README's Table I (held-out simulated runs), and the MLP made the default
    /// heading-frame row worse.
    #[default]
    #[serde(rename = "pose-graph")]
    PoseGraph,
}

impl Method {
    /// `"mlp"` or `"pose-graph"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Mlp => "mlp",
            Method::PoseGraph => "pose-graph",
        }
    }
}

/// Which odometry stream the stage refines.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Input {
    /// `trajectory`: the filter's online poses.
    #[default]
    #[serde(rename = "trajectory")]
    Trajectory,
    /// `trajectory_smoothed`: the Rauch–Tung–Striebel-smoothed poses.
    #[serde(rename = "trajectory_smoothed")]
    TrajectorySmoothed,
}

impl Input {
    /// The stream.
    pub fn stream(self) -> &'static piggyback_proto::names::Stream {
        match self {
            Input::Trajectory => &piggyback_proto::names::TRAJECTORY,
            Input::TrajectorySmoothed => &piggyback_proto::names::TRAJECTORY_SMOOTHED,
        }
    }
}

/// `[stages.config.mlp]`: the paper's refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    /// Adam steps (one epoch = one full-batch step). Default 100 (the paper).
    pub epochs: usize,
    /// Adam learning rate. Default 0.01 (the paper).
    pub lr: f64,
    /// Units in each of the two hidden layers. Default 64 (the paper).
    pub hidden: usize,
    /// Frame rate of the refinement, Hz: the trajectory is decimated to this rate, the MLP
    /// optimised on the decimated frames and its corrections interpolated to every pose.
    /// 0 = every pose. Default 2.
    pub rate_hz: f64,
    /// Seed of the weight initialisation. Default 0.
    pub seed: u64,
    /// Ours, not the paper's: weight of `wrap(yaw'_T − yaw'_1)²` in the loss (the robot docks
    /// facing the way it left). Default 0 (off: the paper's loss).
    pub yaw_closure_weight: f64,
    /// Arithmetic of the MLP's forward and backward passes: `"f32"` (default; twice as fast)
    /// or `"f64"`. The trajectory part of the loss is always f64.
    pub precision: Precision,
}

impl Default for MlpConfig {
    fn default() -> Self {
        Self {
            epochs: 100,
            lr: 0.01,
            hidden: 64,
            rate_hz: 2.0,
            seed: 0,
            yaw_closure_weight: 0.0,
            precision: Precision::F32,
        }
    }
}

/// Floating-point type of the MLP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    F64,
}

/// The robust loss on the pose graph's factors ([`crate::graph`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Robust {
    /// Plain least squares.
    None,
    /// Cauchy: `c² ln(1 + s/c²)` (the default).
    #[default]
    Cauchy,
    /// Huber: quadratic up to `c` σ, linear beyond.
    Huber,
}

/// `[stages.config.pose_graph]`: the classical alternative.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PoseGraphConfig {
    /// Node rate, Hz: one node per `1 / rate_hz` of the trajectory, the poses between two
    /// nodes follow them rigidly. 0 = a node at every pose. Default 0.
    pub rate_hz: f64,
    /// σ of the dock-return factor's position, m. Default 3: the robot is back within
    /// centimetres, but the odometry of its docking manoeuvre (slow, reversing, on the spot)
    /// is off by up to 1.3 m in its last 20 s and the rest of an end gap is not the heading's
    /// — pulled onto the start at 0.05 m (the earlier default) the run's other errors are bent
    /// into the path: on the README's held-out runs 6 of 12 seated runs came out worse than the
    /// open trajectory by more than 5 % (at most +27 %), none with today's defaults (at most
    /// +2 %; the mean RTE@1 m 0.87 m against 0.86 m).
    pub dock_sigma_m: f64,
    /// σ of the dock-return factor's heading, degrees: how well a robot docks facing the way
    /// it left (the dock tests use it too). Default 2.
    pub dock_yaw_sigma_deg: f64,
    /// Constrain the heading at the dock too (the robot docks facing the way it left).
    /// Default true.
    pub dock_yaw: bool,
    /// Heading random-walk density of the odometry edges, °/√s. Default 0: from the dock
    /// tests' drift model, so that the walk's σ over the run is the drift's,
    /// `dock_test.heading_drift_deg_per_min × T` (a density of `rate · √T`: 0.48°/√s for a
    /// 14-minute run, 0.88°/√s for 47 minutes). A fixed density does not grow as a drift does:
    /// 1.0 (the earlier default) let the solver bend a short run's heading to close position
    /// gaps that are not the heading's, 0.3 made the robust loss drop a long run's true 78°
    /// drift.
    pub yaw_rw_deg_per_sqrt_s: f64,
    /// Floor of the position-increment σ per √metre travelled, m/√m. Default 0.01.
    pub pos_floor_m_per_sqrt_m: f64,
    /// Floor of the position-increment σ per √second, m/√s. Default 0.01.
    pub pos_floor_m_per_sqrt_s: f64,
    /// Levenberg–Marquardt iterations at most. Default 20.
    pub max_iterations: usize,
    /// Robust loss on every factor: `"cauchy"` (default), `"huber"` or `"none"`.
    pub robust: Robust,
    /// Scale of the robust loss, σ (a factor's residual beyond it weighs less). Default 3.
    pub robust_scale: f64,
}

impl Default for PoseGraphConfig {
    fn default() -> Self {
        Self {
            rate_hz: 0.0,
            dock_sigma_m: 3.0,
            dock_yaw_sigma_deg: 2.0,
            dock_yaw: true,
            yaw_rw_deg_per_sqrt_s: 0.0,
            pos_floor_m_per_sqrt_m: 0.01,
            pos_floor_m_per_sqrt_s: 0.01,
            max_iterations: 20,
            robust: Robust::Cauchy,
            robust_scale: 3.0,
        }
    }
}

/// `[[stages]] kind = "loop-closure"` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopClosureConfig {
    /// `"pose-graph"` (default) or `"mlp"` (the paper's).
    pub method: Method,
    /// `"trajectory"` (default) or `"trajectory_smoothed"`: the odometry stream to refine.
    pub input: Input,
    /// `frame_id` of the refined poses. Default `"map"` (REP-105: loop-closed poses).
    pub frame_id: String,
    /// The paper's MLP.
    pub mlp: MlpConfig,
    /// The pose graph.
    pub pose_graph: PoseGraphConfig,
    /// The tests the dock return must pass before either method applies it
    /// ([`crate::dock`]).
    pub dock_test: DockTestConfig,
    /// Products as landmarks of the pose graph ([`crate::landmarks`]).
    pub landmarks: crate::landmarks::LandmarkConfig,
}

impl Default for LoopClosureConfig {
    fn default() -> Self {
        Self {
            method: Method::PoseGraph,
            input: Input::Trajectory,
            frame_id: "map".into(),
            mlp: MlpConfig::default(),
            pose_graph: PoseGraphConfig::default(),
            dock_test: DockTestConfig::default(),
            landmarks: crate::landmarks::LandmarkConfig::default(),
        }
    }
}

/// Why a configuration was rejected or a refinement failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum LoopClosureError {
    /// The TOML table does not match [`LoopClosureConfig`] (unknown key, wrong type).
    #[error(
        "loop-closure config: {path}: {message} (keys: method, input, frame_id, [mlp], [pose_graph], [dock_test], [landmarks]; see the crate docs)"
    )]
    Toml {
        /// Key path (`mlp.epochs`), `.` for the table itself.
        path: String,
        /// What serde said.
        message: String,
    },
    /// A number out of its range.
    #[error("loop-closure config: {field} = {value}: expected {expected}")]
    Number {
        /// Key path.
        field: &'static str,
        /// Rejected value.
        value: f64,
        /// The valid range, as a fix.
        expected: &'static str,
    },
    /// Fewer than three poses.
    #[error(
        "loop closure needs at least 3 poses, got {got}: the run is too short to refine (publish the odometry as is)"
    )]
    TooFewPoses {
        /// Poses handed in.
        got: usize,
    },
    /// A pose with a non-finite position or yaw.
    #[error(
        "pose {index} (t_ns {t_ns}) has a non-finite x, y or yaw: drop it before refining (the odometry should not publish it)"
    )]
    NonFinite {
        /// Index in the input.
        index: usize,
        /// Its time.
        t_ns: u64,
    },
    /// Time going backwards.
    #[error(
        "pose {index} (t_ns {t_ns}) is before the pose before it (t_ns {prev_t_ns}): sort the trajectory by time"
    )]
    Backwards {
        /// Index in the input.
        index: usize,
        /// Its time.
        t_ns: u64,
        /// The previous pose's time.
        prev_t_ns: u64,
    },
    /// The optimisation produced a non-finite value.
    #[error(
        "{method}: the optimisation diverged (non-finite loss at step {step}): lower mlp.lr or check the input"
    )]
    Diverged {
        /// `"mlp"` or `"pose-graph"`.
        method: &'static str,
        /// Epoch or iteration.
        step: usize,
    },
    /// The pose graph's normal equations stayed indefinite whatever the damping.
    #[error(
        "pose-graph: the normal equations are not positive definite at iteration {iteration} even with damping {damping:e}: check the input covariances"
    )]
    Indefinite {
        /// Iteration.
        iteration: usize,
        /// Last damping tried.
        damping: f64,
    },
}

impl LoopClosureConfig {
    /// Parses a `toml::Table` (the daemon's `[stages.config]`), then [`Self::validate`]s it.
    pub fn from_toml(table: &toml::Table) -> Result<Self, LoopClosureError> {
        let cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| LoopClosureError::Toml {
                path: e.path().to_string(),
                message: e.inner().message().to_string(),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every number.
    pub fn validate(&self) -> Result<(), LoopClosureError> {
        self.landmarks.validate()?;
        let m = &self.mlp;
        let g = &self.pose_graph;
        let positive = "a finite number > 0";
        let non_negative = "a finite number >= 0 (0 = every pose)";
        let d = &self.dock_test;
        let checks: [(&'static str, f64, bool, &'static str); 19] = [
            (
                "pose_graph.robust_scale",
                g.robust_scale,
                fin_pos(g.robust_scale),
                "a finite number > 0 (σ; default 3)",
            ),
            (
                "dock_test.position_gate",
                d.position_gate,
                fin_pos(d.position_gate),
                "a χ² > 0 (11.83: 99.73 % with 2 degrees of freedom)",
            ),
            ("dock_test.heading_gate", d.heading_gate, fin_pos(d.heading_gate), "a χ² > 0 (9: 3σ)"),
            (
                "dock_test.position_sigma_m",
                d.position_sigma_m,
                fin_pos(d.position_sigma_m),
                "a finite number > 0 (m; default 1.5)",
            ),
            (
                "dock_test.position_sigma_per_m",
                d.position_sigma_per_m,
                d.position_sigma_per_m.is_finite() && d.position_sigma_per_m >= 0.0,
                "a finite number >= 0 (a fraction of the path; default 0.02)",
            ),
            (
                "dock_test.heading_drift_deg_per_min",
                d.heading_drift_deg_per_min,
                fin_pos(d.heading_drift_deg_per_min),
                "a finite number > 0 (degrees per minute; default 1)",
            ),
            (
                "dock_test.unexplained_drift_deg_per_min",
                d.unexplained_drift_deg_per_min,
                fin_pos(d.unexplained_drift_deg_per_min),
                "a finite number > 0 (degrees per minute; default 0.5)",
            ),
            (
                "dock_test.bias_walk_deg_s_per_sqrt_s",
                d.bias_walk_deg_s_per_sqrt_s,
                d.bias_walk_deg_s_per_sqrt_s.is_finite() && d.bias_walk_deg_s_per_sqrt_s >= 0.0,
                "a finite number >= 0 (°/s per √s; default 0.0005)",
            ),
            ("mlp.lr", m.lr, m.lr.is_finite() && m.lr > 0.0, positive),
            ("mlp.rate_hz", m.rate_hz, m.rate_hz.is_finite() && m.rate_hz >= 0.0, non_negative),
            (
                "mlp.yaw_closure_weight",
                m.yaw_closure_weight,
                m.yaw_closure_weight.is_finite() && m.yaw_closure_weight >= 0.0,
                "a finite number >= 0 (0 = off, the paper's loss)",
            ),
            ("mlp.epochs", m.epochs as f64, m.epochs >= 1, "at least 1 (the paper: 100)"),
            (
                "mlp.hidden",
                m.hidden as f64,
                (1..=4096).contains(&m.hidden),
                "between 1 and 4096 (the paper: 64)",
            ),
            (
                "pose_graph.rate_hz",
                g.rate_hz,
                g.rate_hz.is_finite() && g.rate_hz >= 0.0,
                non_negative,
            ),
            ("pose_graph.dock_sigma_m", g.dock_sigma_m, fin_pos(g.dock_sigma_m), positive),
            (
                "pose_graph.dock_yaw_sigma_deg",
                g.dock_yaw_sigma_deg,
                fin_pos(g.dock_yaw_sigma_deg),
                positive,
            ),
            (
                "pose_graph.yaw_rw_deg_per_sqrt_s",
                g.yaw_rw_deg_per_sqrt_s,
                g.yaw_rw_deg_per_sqrt_s.is_finite() && g.yaw_rw_deg_per_sqrt_s >= 0.0,
                "a finite number >= 0 (0 = from dock_test.heading_drift_deg_per_min)",
            ),
            (
                "pose_graph.pos_floor_m_per_sqrt_m",
                g.pos_floor_m_per_sqrt_m,
                g.pos_floor_m_per_sqrt_m.is_finite() && g.pos_floor_m_per_sqrt_m >= 0.0,
                "a finite number >= 0",
            ),
            (
                "pose_graph.pos_floor_m_per_sqrt_s",
                g.pos_floor_m_per_sqrt_s,
                g.pos_floor_m_per_sqrt_s.is_finite() && g.pos_floor_m_per_sqrt_s >= 0.0,
                "a finite number >= 0",
            ),
        ];
        for (field, value, ok, expected) in checks {
            if !ok {
                return Err(LoopClosureError::Number { field, value, expected });
            }
        }
        if g.max_iterations == 0 {
            return Err(LoopClosureError::Number {
                field: "pose_graph.max_iterations",
                value: 0.0,
                expected: "at least 1 (default 20)",
            });
        }
        Ok(())
    }
}

fn fin_pos(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<LoopClosureConfig, LoopClosureError> {
        LoopClosureConfig::from_toml(&s.parse::<toml::Table>().unwrap())
    }

    #[test]
    fn empty_table_is_the_default() {
        assert_eq!(parse("").unwrap(), LoopClosureConfig::default());
    }

    #[test]
    fn the_crate_docs_list_the_defaults() {
        let block = piggyback_sdk::harness::doc_toml_block(include_str!("lib.rs")).unwrap();
        let doc: toml::Table = block.parse().unwrap();
        let table = doc["stages"]["config"].as_table().unwrap();
        assert_eq!(LoopClosureConfig::from_toml(table).unwrap(), LoopClosureConfig::default());
    }

    #[test]
    fn the_documented_example_parses() {
        let c = parse(
            r#"
            method = "pose-graph"
            input = "trajectory_smoothed"
            [mlp]
            epochs = 100
            lr = 0.01
            hidden = 64
            rate_hz = 2.0
            seed = 0
            [pose_graph]
            dock_sigma_m = 0.05
            dock_yaw = false
            "#,
        )
        .unwrap();
        assert_eq!(c.method, Method::PoseGraph);
        assert_eq!(c.input, Input::TrajectorySmoothed);
        assert!(!c.pose_graph.dock_yaw);
    }

    #[test]
    fn unknown_keys_name_their_path() {
        let e = parse("[mlp]\nepoch = 3\n").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("mlp.epoch") && text.contains("unknown field"), "{text}");
        let e = parse("method = \"graph\"\n").unwrap_err();
        assert!(e.to_string().contains("method") && e.to_string().contains("pose-graph"), "{e}");
    }

    #[test]
    fn bad_numbers_name_the_field() {
        let e = parse("[mlp]\nlr = -1.0\n").unwrap_err();
        assert!(matches!(e, LoopClosureError::Number { field: "mlp.lr", .. }), "{e}");
        let e = parse("[pose_graph]\ndock_sigma_m = 0.0\n").unwrap_err();
        assert!(e.to_string().contains("pose_graph.dock_sigma_m"), "{e}");
    }
}
