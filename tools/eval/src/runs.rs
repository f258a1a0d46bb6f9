//! `piggyback eval RUNS... [--grid 0.5,1.0]`: every row of Table I on every recording with
//! ground truth.
//!
//! Each method runs as the daemon runs it: the odometry stage, followed by a loop-closure stage
//! per closure row of the method ([`EvalMethod::closures`]) — and the capture stage when a
//! closure row uses the products as landmarks ([`EvalMethod::with_landmarks`]) —, under the SDK's replay engine
//! with the live run segmentation (`piggyback_sdk::runs`: the run starts when the robot leaves
//! its dock and ends docked or not) — the same input layer, driver and stages as live. The
//! open row scores the published poses, each closure row the refined trajectory of each run
//! that docked (a run that did not dock keeps its open poses, as in the product, and is
//! counted in [`EvalReport::closure`]). Scores are [`evaluate`] against the recording's
//! `/truth/robot_pose` ([`read_truth`]); a row's numbers are the mean over recordings
//! ([`mean_rows`]).

use std::path::{Path, PathBuf};

use piggyback_capture_trigger::CaptureConfig;
use piggyback_loop_closure::LoopClosureConfig;
use piggyback_proto::geometry::Pose;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_rae_odometry::config::{Method, OdometryConfig, OdometryError};
use piggyback_rae_odometry::rae::EnsembleConfig;
use piggyback_rae_odometry::replay::OdometryReplayError;
use piggyback_rae_odometry::stage::OdometryStage;
use piggyback_recording::{RecordingError, read_truth};
use piggyback_sdk::RunKind;
use piggyback_sdk::replay::{Pipeline, RunSpec};
use piggyback_sdk::runs::SegmenterConfig;
use piggyback_stages::StageSpec;
use serde::{Deserialize, Serialize};

use crate::metrics::{EvalConfig, EvalError, GridMetrics, evaluate};
use crate::table::{TableRow, mean_rows, table_i};

/// One row of the evaluation: a label and how to run it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalMethod {
    /// Row label, e.g. `RAE (K=3)`.
    pub label: String,
    /// Velocity source.
    pub method: Method,
    /// Ensemble size (ignored for the baseline).
    pub k: usize,
    /// A model for this row only (e.g. the heading-frame variant); `None`: the config's.
    pub model: Option<PathBuf>,
    /// Loop-closed rows of the same odometry: each its own row (label, refinement).
    #[serde(default)]
    pub closures: Vec<ClosureRow>,
    /// With the rectilinear-store heading prior (`heading_prior.enabled`).
    #[serde(default)]
    pub heading_prior: bool,
    /// `method = "recorded"`: the folder of velocity files, one per recording
    /// (`<recording stem>.velocities.csv`, `piggyback_rae_odometry::recorded`).
    #[serde(default)]
    pub velocities: Option<PathBuf>,
}

/// A loop-closed row: the odometry of its [`EvalMethod`], refined at the dock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosureRow {
    pub label: String,
    pub config: LoopClosureConfig,
    /// With landmarks: the capture stage whose captures (and the recording's names and depth)
    /// give the sightings.
    #[serde(default)]
    pub capture: Option<CaptureConfig>,
}

impl ClosureRow {
    /// This row with `base`'s settings (the config file's loop-closure stage: dock tests,
    /// robust loss, the landmarks' settings, …), its own method, and the landmarks off (the
    /// row with them is [`EvalMethod::with_landmarks`]'s).
    pub fn with_settings(mut self, base: &LoopClosureConfig) -> Self {
        let mut config = LoopClosureConfig { method: self.config.method, ..base.clone() };
        // and their live solve, which needs them
        config.landmarks.enabled = false;
        config.landmarks.live_every_captures = 0;
        self.config = config;
        self
    }

    /// The paper's MLP refinement (`method = "mlp"`, its defaults).
    pub fn mlp(label: &str) -> Self {
        let config = LoopClosureConfig {
            method: piggyback_loop_closure::Method::Mlp,
            ..LoopClosureConfig::default()
        };
        Self { label: label.into(), config, capture: None }
    }

    /// The pose-graph alternative (`method = "pose-graph"`, its defaults).
    pub fn pose_graph(label: &str) -> Self {
        let config = LoopClosureConfig {
            method: piggyback_loop_closure::Method::PoseGraph,
            ..LoopClosureConfig::default()
        };
        Self { label: label.into(), config, capture: None }
    }
}

impl EvalMethod {
    /// The heading-frame network as its own row (K = 1: such a model cannot be ensembled).
    pub fn heading_frame(model: PathBuf) -> Self {
        EvalMethod {
            label: "Heading-frame network (K=1)".into(),
            method: Method::Rae,
            k: 1,
            model: Some(model),
            closures: Vec::new(),
            heading_prior: false,
            velocities: None,
        }
    }

    /// RIO's row (Cao et al. 2022) at ensemble size `k`: a HACF network trained with RIO's
    /// rotation-equivariance loss (`training/train.py --equivariance-weight`), run as the RAE
    /// stage runs an ensemble — the window rotated `k` times, each answer rotated back, the
    /// mean. RIO's adaptive test-time training needs gradients, which tract has not: this row
    /// is RIO without it (with it: `training/rio_ttt.py --velocities` and a
    /// [`Self::recorded`] row).
    pub fn rio(model: PathBuf, k: usize) -> Self {
        EvalMethod {
            label: format!("RIO (K={k})"),
            method: Method::Rae,
            k,
            model: Some(model),
            closures: Vec::new(),
            heading_prior: false,
            velocities: None,
        }
    }

    /// A row of velocities computed elsewhere (RIO's test-time training, a model in Python):
    /// each recording's `<stem>.velocities.csv` in `dir` in place of the network, through the
    /// same filter and metric. Labelled after the folder: `Velocities: <folder name>`.
    pub fn recorded(dir: PathBuf) -> Self {
        let name = dir
            .file_name()
            .map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned());
        EvalMethod {
            label: format!("Velocities: {name}"),
            method: Method::Recorded,
            k: 0,
            model: None,
            closures: Vec::new(),
            heading_prior: false,
            velocities: Some(dir),
        }
    }

    /// The velocity file of `recording` for a [`Self::recorded`] row.
    pub fn velocity_file(&self, recording: &Path) -> Option<PathBuf> {
        self.velocities.as_ref().map(|d| d.join(format!("{}.velocities.csv", run_id(recording))))
    }

    /// The same row with the rectilinear-store heading prior on.
    pub fn with_heading_prior(mut self) -> Self {
        self.label = format!("{} + heading prior", self.label);
        self.heading_prior = true;
        self
    }

    /// [`Self::with_closures`], each closure row's settings `base` (the config file's
    /// loop-closure stage: dock tests, robust loss, …) with the row's method.
    pub fn with_closures_from(self, base: &LoopClosureConfig) -> Self {
        let mut m = self.with_closures();
        m.closures = m.closures.into_iter().map(|c| c.with_settings(base)).collect();
        m
    }

    /// With the products as landmarks of the pose graph (`base`'s settings, landmarks on), fed
    /// by `capture`'s captures: a row for the heading-frame network (the default config's
    /// odometry); other rows are unchanged. On a recording without a camera the row is the pose
    /// graph's.
    pub fn with_landmarks(mut self, base: &LoopClosureConfig, capture: &CaptureConfig) -> Self {
        if self.model.is_none() || self.k != 1 {
            return self;
        }
        let mut row = ClosureRow::pose_graph(&format!("{} + pose graph + landmarks", self.label))
            .with_settings(base);
        row.config.landmarks.enabled = true;
        row.capture = Some(CaptureConfig { store: false, ..capture.clone() });
        self.closures.push(row);
        self
    }

    /// With the loop-closed rows the README's Table I shows: the paper's MLP for the RAE rows
    /// (RAE-LC) and the heading-frame network, the pose graph beside it for RAE K = 5 and the
    /// heading-frame network.
    pub fn with_closures(mut self) -> Self {
        let (mlp, graph) = match (self.method, self.k, self.model.is_some()) {
            (Method::Rae, 3, false) => (Some("RAE-LC (K=3)".to_string()), None),
            (Method::Rae, 5, false) => {
                (Some("RAE-LC (K=5)".into()), Some("RAE (K=5) + pose graph".to_string()))
            }
            (Method::Rae, 1, true) => (
                Some(format!("{} + LC (MLP)", self.label)),
                Some(format!("{} + pose graph", self.label)),
            ),
            _ => (None, None),
        };
        self.closures.extend(mlp.map(|l| ClosureRow::mlp(&l)));
        self.closures.extend(graph.map(|l| ClosureRow::pose_graph(&l)));
        self
    }
}

/// The rows of the paper's Table I that exist here: the constant-speed baseline, RoNIN
/// (K = 1), RAE K = 3 and RAE K = 5. The network rows need `odometry.model`.
pub fn paper_methods() -> Vec<EvalMethod> {
    let m = |label: &str, method, k| EvalMethod {
        label: label.into(),
        method,
        k,
        model: None,
        closures: Vec::new(),
        heading_prior: false,
        velocities: None,
    };
    vec![
        m("Baseline (constant speed, gyro heading)", Method::Baseline, 0),
        m("RoNIN (K=1)", Method::Rae, 1),
        m("RAE (K=3)", Method::Rae, 3),
        m("RAE (K=5)", Method::Rae, 5),
    ]
}

/// Only the rows of `methods` labelled in `rows` (`eval --row`), in `methods`' order; every
/// method when `rows` is empty. A label that names no row is an error that lists the rows.
pub fn select_rows(
    methods: Vec<EvalMethod>,
    rows: &[String],
) -> Result<Vec<EvalMethod>, EvalRunError> {
    if rows.is_empty() {
        return Ok(methods);
    }
    if let Some(unknown) = rows.iter().find(|r| !methods.iter().any(|m| &m.label == *r)) {
        return Err(EvalRunError::UnknownRow {
            label: unknown.clone(),
            rows: methods.iter().map(|m| m.label.clone()).collect(),
        });
    }
    Ok(methods.into_iter().filter(|m| rows.contains(&m.label)).collect())
}

/// Per-run, per-method metrics and the averaged table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// `(recording, method label, metrics per grid)`.
    pub runs: Vec<(String, String, Vec<GridMetrics>)>,
    /// Mean over runs, one row per method, in method order.
    pub table: Vec<TableRow>,
    /// Rows the config could not run, with why.
    #[serde(default)]
    pub skipped: Vec<(String, String)>,
    /// Per closure row: runs refined (they docked), runs in all.
    #[serde(default)]
    pub closure: Vec<(String, usize, usize)>,
    /// Heading error after the best constant offset, deg: `(recording, row, RMS, max)`.
    #[serde(default)]
    pub heading: Vec<(String, String, f64, f64)>,
    /// How each recording's run ends (the simulator's `ending`: seated, parked, end-command,
    /// retry; `unknown` without simulator metadata): `(recording, kind)`.
    #[serde(default)]
    pub end_kinds: Vec<(String, String)>,
    /// Each closure row with its open row: `(closed label, open label)`.
    #[serde(default)]
    pub closure_of: Vec<(String, String)>,
    /// Every run report of every closure row: `(recording, row, decision, reason)`.
    #[serde(default)]
    pub decisions: Vec<(String, String, String, String)>,
}

/// A closed row counts as worse than its open row on a run when its error is more than this
/// fraction above the open row's.
pub const WORSE_FRACTION: f64 = 0.05;

/// The simulator's ending of a recording's last run, from its `piggyback.sim` metadata
/// (`seated` for simulator recordings made before endings were drawn; `unknown` without the
/// metadata).
pub fn end_kind(path: &Path) -> String {
    let meta = piggyback_recording::Reader::open(path).and_then(|r| r.metadata());
    let Some(params) =
        meta.ok().and_then(|m| m.get("piggyback.sim").and_then(|s| s.get("params").cloned()))
    else {
        return "unknown".into();
    };
    serde_json::from_str::<serde_json::Value>(&params)
        .ok()
        .map(|v| v["ending"]["kind"].as_str().unwrap_or("seated").to_string())
        .unwrap_or_else(|| "unknown".into())
}

impl EvalReport {
    /// Table I as Markdown ([`table_i`]).
    pub fn table_text(&self) -> String {
        let mut t = table_i(&self.table);
        for (label, why) in &self.skipped {
            t.push_str(&format!("not run: {label}: {why}\n"));
        }
        if !self.heading.is_empty() {
            t.push_str("\n| Method | heading RMS [deg] | heading max [deg] |\n|---|---:|---:|\n");
            for row in &self.table {
                let of: Vec<&(String, String, f64, f64)> =
                    self.heading.iter().filter(|h| h.1 == row.method).collect();
                if of.is_empty() {
                    continue;
                }
                let n = of.len() as f64;
                let rms = of.iter().map(|h| h.2).sum::<f64>() / n;
                let max = of.iter().map(|h| h.3).sum::<f64>() / n;
                t.push_str(&format!("| {} | {rms:.2} | {max:.2} |\n", row.method));
            }
        }
        for (label, refined, runs) in &self.closure {
            if refined < runs {
                t.push_str(&format!(
                    "{label}: {refined} of {runs} run(s) had a constraint applied; the others keep their open poses\n"
                ));
            }
        }
        t.push_str(&self.end_kind_text());
        t
    }

    /// The metrics of `label` on `recording`.
    fn metrics(&self, recording: &str, label: &str) -> Option<&Vec<GridMetrics>> {
        self.runs.iter().find(|(r, l, _)| r == recording && l == label).map(|(_, _, m)| m)
    }

    /// Table I per end kind, with the runs on which each closed row is worse than its open
    /// row by more than [`WORSE_FRACTION`] (RTE / RTE-metric at the table's last grid).
    pub fn end_kind_text(&self) -> String {
        let mut kinds: Vec<&str> = self.end_kinds.iter().map(|(_, k)| k.as_str()).collect();
        kinds.sort_unstable();
        kinds.dedup();
        if self.closure_of.is_empty() || kinds.is_empty() {
            return String::new();
        }
        let mut t = String::new();
        for kind in kinds {
            let recs: Vec<&str> =
                self.end_kinds.iter().filter(|(_, k)| k == kind).map(|(r, _)| r.as_str()).collect();
            t.push_str(&format!("\nRuns that end {kind} ({}):\n\n", recs.len()));
            let rows: Vec<TableRow> = self
                .table
                .iter()
                .filter_map(|row| {
                    let per: Vec<Vec<GridMetrics>> =
                        recs.iter().filter_map(|r| self.metrics(r, &row.method).cloned()).collect();
                    mean_rows(&row.method, &per)
                })
                .collect();
            t.push_str(&table_i(&rows));
            t.push_str(
                "\n| Closed row | worse than open by > 5 % (RTE / RTE-metric) |\n|---|---:|\n",
            );
            for (closed, open) in &self.closure_of {
                let (mut worse, mut worse_metric, mut n) = (0, 0, 0);
                for r in &recs {
                    let (Some(c), Some(o)) = (self.metrics(r, closed), self.metrics(r, open))
                    else {
                        continue;
                    };
                    let (Some(c), Some(o)) = (c.last(), o.last()) else { continue };
                    n += 1;
                    worse += usize::from(c.rte_m > o.rte_m * (1.0 + WORSE_FRACTION));
                    worse_metric +=
                        usize::from(c.rte_metric_m > o.rte_metric_m * (1.0 + WORSE_FRACTION));
                }
                t.push_str(&format!("| {closed} | {worse} / {worse_metric} of {n} |\n"));
            }
        }
        t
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
    /// Reading a recording's ground truth.
    #[error(transparent)]
    Truth(#[from] RecordingError),
    /// `--row` named a row this eval does not have.
    #[error(
        "eval --row {label:?}: no such row; the rows of this eval are {rows:?} (the network rows need --model, --heading-model or --rio-model)"
    )]
    UnknownRow {
        /// The label asked for.
        label: String,
        /// The rows there are.
        rows: Vec<String>,
    },
    /// The odometry refused a row's configuration (model, ensemble, ...).
    #[error("eval: {label}: {source}")]
    Config {
        /// Row.
        label: String,
        /// Why.
        #[source]
        source: OdometryError,
    },
    /// Reading or running a recording.
    #[error("{path}: {label}: {source}")]
    Odometry {
        /// Recording.
        path: PathBuf,
        /// Row.
        label: String,
        /// Why (boxed: the replay's error is large).
        #[source]
        source: Box<OdometryReplayError>,
    },
    /// A mapping row could not run on a recording (`eval --mapping`).
    #[error("{path}: {label}: {why}")]
    Mapping {
        /// Recording.
        path: PathBuf,
        /// Row.
        label: String,
        /// Why.
        why: piggyback_sdk::BoxError,
    },
    /// A recording without `/truth/products` (`eval --mapping`).
    #[error(
        "{0}: no product with one true location (topic /truth/products); eval --mapping needs simulator recordings with a camera (simulate --fps 10)"
    )]
    NoProducts(PathBuf),
    /// Writing a `dump_dir` file.
    #[error("eval: writing {path}: {why} (check --dump's directory)")]
    Dump {
        /// The file.
        path: PathBuf,
        /// Why.
        why: String,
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

/// The odometry config of one row: `base` with the row's method, model and ensemble size.
pub(crate) fn row_config(
    base: &OdometryConfig,
    m: &EvalMethod,
) -> Result<OdometryConfig, EvalRunError> {
    let mut c = base.clone();
    c.method = m.method;
    if m.heading_prior {
        c.heading_prior.enabled = true;
    }
    if m.model.is_some() {
        c.model.clone_from(&m.model);
    }
    // a recorded row's file is per recording ([`recording_config`]); no other row reads one
    c.velocities = None;
    if m.method == Method::Rae {
        if c.model.is_none() {
            return Err(EvalRunError::NoModel { label: m.label.clone() });
        }
        c.ensemble = EnsembleConfig { k: Some(m.k), angles_deg: None, ..c.ensemble };
    }
    Ok(c)
}

/// [`row_config`], checked by building the odometry stage from it: what a row cannot run (no
/// model for a network row; a heading-frame model asked for K > 1) fails here, before any
/// recording is read, so that Table I and Table II name and skip it.
pub(crate) fn checked_config(
    base: &OdometryConfig,
    m: &EvalMethod,
) -> Result<OdometryConfig, EvalRunError> {
    row_config(base, m).and_then(|c| {
        if m.method == Method::Recorded {
            // checked per recording, before the first is run (eval_runs)
            return Ok(c);
        }
        OdometryStage::new(c.clone())
            .map(|_| c)
            .map_err(|source| EvalRunError::Config { label: m.label.clone(), source })
    })
}

/// The row's config for one recording: a [`EvalMethod::recorded`] row reads that recording's
/// velocity file; every other row's is `c` as it is.
fn recording_config(c: &OdometryConfig, m: &EvalMethod, recording: &Path) -> OdometryConfig {
    let mut c = c.clone();
    if let Some(file) = m.velocity_file(recording) {
        c.velocities = Some(file);
    }
    c
}

fn run_id(path: &Path) -> String {
    path.file_stem().map_or_else(|| "eval".into(), |s| s.to_string_lossy().into_owned())
}

/// One method on one recording: the open poses and each closure row's poses (refined runs,
/// open poses for runs that did not dock), with the number of runs and of refined runs.
struct Scored {
    open: Vec<Pose>,
    closed: Vec<(Vec<Pose>, usize)>,
    runs: usize,
    /// Per closure row, its run reports.
    reports: Vec<Vec<pb::ClosureReport>>,
}

fn run_method(
    path: &Path,
    odometry: &OdometryConfig,
    closures: &[ClosureRow],
    runs: &SegmenterConfig,
) -> Result<Scored, OdometryReplayError> {
    let mut specs = vec![("odometry".to_string(), StageSpec::Odometry(odometry.clone()))];
    if let Some(capture) = closures.iter().find_map(|c| c.capture.as_ref()) {
        specs.push(("capture".into(), StageSpec::Capture(capture.clone())));
    }
    for (i, c) in closures.iter().enumerate() {
        specs.push((format!("closure-{i}"), StageSpec::LoopClosure(c.config.clone())));
    }
    // a closure stage that cannot be built is named by its row's label
    let stages = piggyback_stages::pipeline(specs).map_err(|e| {
        let row = e.stage.strip_prefix("closure-").and_then(|i| i.parse::<usize>().ok());
        let stage = row.and_then(|i| closures.get(i)).map_or(e.stage, |c| c.label.clone());
        OdometryReplayError::Replay(piggyback_sdk::replay::ReplayError::Stage {
            stage,
            source: piggyback_sdk::StageError::config(e.source),
        })
    })?;
    let mut p = Pipeline::new(stages)?;
    let spec = RunSpec::segmented("eval", &run_id(path), runs.clone());
    let out = p.run_file(path, &spec, &mut |_| {})?;
    let open: Vec<Pose> = out.decoded::<pb::Pose2D>(&names::POSE)?.iter().map(Pose::from).collect();
    let mut closed = Vec::new();
    let mut reports = Vec::new();
    for i in 0..closures.len() {
        let stage = format!("closure-{i}");
        let mut of_row = Vec::new();
        for c in out
            .published
            .iter()
            .filter(|c| c.stage == stage && c.message.stream.name == names::CLOSURE.name)
        {
            of_row.push(c.message.decode()?);
        }
        reports.push(of_row);
        let mut refined: Vec<pb::Trajectory> = Vec::new();
        for c in out
            .published
            .iter()
            .filter(|c| c.stage == stage && c.message.stream.name == names::TRAJECTORY_REFINED.name)
        {
            refined.push(c.message.decode()?);
        }
        // Each run: its refined poses if it was refined, else its open ones.
        let mut poses = Vec::new();
        let mut n = 0;
        for r in &out.runs {
            match refined.iter().find(|t| t.run_id == r.run_id) {
                Some(t) => {
                    n += 1;
                    poses.extend(t.poses.iter().map(Pose::from));
                }
                None => poses.extend(
                    open.iter().filter(|p| p.t_ns >= r.start_ns && p.t_ns <= r.end_ns).copied(),
                ),
            }
        }
        closed.push((poses, n));
    }
    let docked = out.runs.iter().filter(|r| r.kind == RunKind::Docked).count();
    tracing::debug!(recording = %path.display(), runs = out.runs.len(), docked, "segmented");
    Ok(Scored { open, closed, runs: out.runs.len(), reports })
}

/// Writes `poses` as `<dir>/<label as a file name>.tum` (the eval's `dump_dir`).
fn dump_tum(dir: &Path, label: &str, poses: &[Pose]) -> Result<(), EvalRunError> {
    let name: String = label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' })
        .collect();
    let path = dir.join(format!("{name}.tum"));
    std::fs::create_dir_all(dir)
        .map_err(|e| EvalRunError::Dump { path: path.clone(), why: e.to_string() })?;
    crate::tum::write_tum(&path, poses).map_err(|e| EvalRunError::Dump { path, why: e.to_string() })
}

/// Runs every method (and its closure rows) on every recording, segmented into runs by
/// `segmentation`, and scores it against `/truth/robot_pose` (see the module docs). Every row's configuration is checked (its model
/// loaded) before the first recording is read. `progress(run index, run count)`.
pub fn eval_runs(
    recordings: &[PathBuf],
    base: &OdometryConfig,
    methods: &[EvalMethod],
    config: &EvalConfig,
    segmentation: &SegmenterConfig,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, EvalRunError> {
    // Rows the config cannot run (no model for a network row; a heading-frame model asked for
    // K > 1) are named and skipped, not fatal: a first eval prints what the config can run.
    let mut configs = Vec::with_capacity(methods.len());
    let mut kept = Vec::with_capacity(methods.len());
    let mut skipped = Vec::new();
    for m in methods {
        match checked_config(base, m) {
            Ok(c) => {
                configs.push(c);
                kept.push(m.clone());
            }
            Err(e) => {
                let why = piggyback_sdk::error_chain(&e);
                tracing::warn!(row = %m.label, "row not run: {why}");
                skipped.push((m.label.clone(), why));
            }
        }
    }
    let methods = kept.as_slice();
    // A recorded row's files were asked for by name: a missing or bad one is fatal, and found
    // before the first recording is run.
    for (m, c) in methods.iter().zip(&configs) {
        if m.method != Method::Recorded {
            continue;
        }
        for path in recordings {
            OdometryStage::new(recording_config(c, m, path))
                .map_err(|source| EvalRunError::Config { label: m.label.clone(), source })?;
        }
    }
    let mut runs = Vec::new();
    // Per row (open, then its closures, method by method): metrics per recording.
    let labels: Vec<String> = methods
        .iter()
        .flat_map(|m| {
            std::iter::once(m.label.clone()).chain(m.closures.iter().map(|c| c.label.clone()))
        })
        .collect();
    let mut per_row: Vec<Vec<Vec<GridMetrics>>> = vec![Vec::new(); labels.len()];
    let mut heading = Vec::new();
    let mut end_kinds = Vec::new();
    let mut decisions = Vec::new();
    let closure_of = methods
        .iter()
        .flat_map(|m| m.closures.iter().map(|c| (c.label.clone(), m.label.clone())))
        .collect();
    let mut closure: Vec<(String, usize, usize)> =
        methods.iter().flat_map(|m| m.closures.iter().map(|c| (c.label.clone(), 0, 0))).collect();
    for (i, path) in recordings.iter().enumerate() {
        progress(i, recordings.len());
        let truth = read_truth(path)?;
        if truth.is_empty() {
            return Err(EvalRunError::NoTruth(path.clone()));
        }
        let dump = config.dump_dir.as_ref().map(|d| {
            d.join(path.file_stem().map_or_else(|| "recording".into(), |s| s.to_os_string()))
        });
        if let Some(d) = &dump {
            dump_tum(d, "truth", &truth)?;
        }
        end_kinds.push((path.display().to_string(), end_kind(path)));
        let mut row = 0;
        let mut crow = 0;
        for (m, c) in methods.iter().zip(&configs) {
            let c = &recording_config(c, m, path);
            let scored = run_method(path, c, &m.closures, segmentation).map_err(|source| {
                EvalRunError::Odometry {
                    path: path.clone(),
                    label: m.label.clone(),
                    source: Box::new(source),
                }
            })?;
            let rows = std::iter::once((&m.label, &scored.open)).chain(
                m.closures.iter().map(|c| &c.label).zip(scored.closed.iter().map(|(p, _)| p)),
            );
            for (label, est) in rows {
                let metrics = evaluate(est, &truth, config).map_err(|source| {
                    EvalRunError::Score { path: path.clone(), label: label.clone(), source }
                })?;
                tracing::debug!(recording = %path.display(), method = %label, poses = est.len(), "scored");
                if let Some(d) = &dump {
                    dump_tum(d, label, est)?;
                }
                per_row[row].push(metrics.clone());
                if let Some((rms, max)) = crate::metrics::heading_error_deg(est, &truth) {
                    heading.push((path.display().to_string(), label.clone(), rms, max));
                }
                runs.push((path.display().to_string(), label.clone(), metrics));
                row += 1;
            }
            for (c, reports) in m.closures.iter().zip(&scored.reports) {
                for r in reports {
                    decisions.push((
                        path.display().to_string(),
                        c.label.clone(),
                        r.decision.clone(),
                        r.reason.clone(),
                    ));
                }
            }
            for (_, refined) in &scored.closed {
                closure[crow].1 += refined;
                closure[crow].2 += scored.runs;
                crow += 1;
            }
        }
    }
    progress(recordings.len(), recordings.len());
    let table = labels.iter().zip(&per_row).filter_map(|(l, r)| mean_rows(l, r)).collect();
    Ok(EvalReport { runs, table, skipped, closure, heading, end_kinds, closure_of, decisions })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(rte_m: f64) -> Vec<GridMetrics> {
        vec![GridMetrics {
            grid_m: 1.0,
            rte_m,
            rte_metric_m: rte_m,
            rre_rad: 0.1,
            coverage: 1.0,
            samples: 10,
            scale: 1.0,
        }]
    }

    /// `--row` keeps the rows named, in Table I's order, and refuses a label with the rows
    /// there are.
    #[test]
    fn rows_are_selected_by_label_and_an_unknown_one_is_named() {
        let mut methods = paper_methods();
        methods.push(EvalMethod::rio(PathBuf::from("rio.onnx"), 5));
        let all = select_rows(methods.clone(), &[]).unwrap();
        assert_eq!(all, methods);
        let two =
            select_rows(methods.clone(), &["RIO (K=5)".into(), "RoNIN (K=1)".into()]).unwrap();
        let labels: Vec<&str> = two.iter().map(|m| m.label.as_str()).collect();
        assert_eq!(labels, ["RoNIN (K=1)", "RIO (K=5)"]);
        assert_eq!(two[1].k, 5);
        assert_eq!(two[1].model.as_deref(), Some(Path::new("rio.onnx")));
        let e = select_rows(methods, &["RAE (K=7)".into()]).unwrap_err().to_string();
        assert!(e.contains("\"RAE (K=7)\": no such row") && e.contains("\"RIO (K=5)\""), "{e}");
    }

    /// Two seated runs (the closed row 10 % better on one, 4 % worse on the other) and a parked
    /// one (20 % worse): the table per ending counts only the parked run as worse.
    #[test]
    fn the_table_per_ending_counts_the_runs_made_worse() {
        let (o, c) = ("open".to_string(), "open + pose graph".to_string());
        let runs = vec![
            ("a".into(), o.clone(), grid(1.0)),
            ("a".into(), c.clone(), grid(0.9)),
            ("b".into(), o.clone(), grid(1.0)),
            ("b".into(), c.clone(), grid(1.04)),
            ("p".into(), o.clone(), grid(1.0)),
            ("p".into(), c.clone(), grid(1.2)),
        ];
        let table = vec![
            mean_rows(&o, &[grid(1.0), grid(1.0), grid(1.0)]).unwrap(),
            mean_rows(&c, &[grid(0.9), grid(1.04), grid(1.2)]).unwrap(),
        ];
        let report = EvalReport {
            runs,
            table,
            skipped: vec![],
            closure: vec![],
            heading: vec![],
            end_kinds: vec![
                ("a".into(), "seated".into()),
                ("b".into(), "seated".into()),
                ("p".into(), "parked".into()),
            ],
            closure_of: vec![(c.clone(), o.clone())],
            decisions: vec![],
        };
        let text = report.end_kind_text();
        let parked = text.find("Runs that end parked (1)").unwrap();
        let seated = text.find("Runs that end seated (2)").unwrap();
        assert!(text[parked..seated].contains("| open + pose graph | 1 / 1 of 1 |"), "{text}");
        assert!(text[seated..].contains("| open + pose graph | 0 / 0 of 2 |"), "{text}");
        // the seated rows' mean: (0.9 + 1.04) / 2
        assert!(text[seated..].contains("| open + pose graph | 0.97 |"), "{text}");
    }

    #[test]
    fn a_recording_without_simulator_metadata_has_no_known_ending() {
        assert_eq!(end_kind(Path::new("no-such-recording.mcap")), "unknown");
    }
}
