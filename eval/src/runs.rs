//! `piggyback eval RUNS... [--grid 0.5,1.0]`: every row of Table I on every recording with
//! ground truth.
//!
//! Each method runs through the odometry stage's own replay
//! ([`piggyback_rae_odometry::replay::run_odometry`]: the SDK's input layer and driver, as live),
//! and its published poses are scored with [`evaluate`] against the recording's
//! `/truth/robot_pose` ([`read_truth`]). A row's numbers are the mean over recordings
//! ([`mean_rows`]).

use std::path::{Path, PathBuf};

use piggyback_proto::recording::{RecordingError, read_truth};
use piggyback_rae_odometry::config::{Method, OdometryConfig, OdometryError};
use piggyback_rae_odometry::rae::EnsembleConfig;
use piggyback_rae_odometry::replay::{OdometryReplayError, run_odometry};
use piggyback_rae_odometry::stage::OdometryStage;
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
}

impl EvalMethod {
    /// The heading-frame network as its own row (K = 1: such a model cannot be ensembled).
    pub fn heading_frame(model: PathBuf) -> Self {
        EvalMethod {
            label: "Heading-frame network (K=1)".into(),
            method: Method::Rae,
            k: 1,
            model: Some(model),
        }
    }
}

/// The rows of the paper's Table I that exist here: the constant-speed baseline, RoNIN
/// (K = 1), RAE K = 3 and RAE K = 5. The network rows need `odometry.model`.
pub fn paper_methods() -> Vec<EvalMethod> {
    let m = |label: &str, method, k| EvalMethod { label: label.into(), method, k, model: None };
    vec![
        m("Baseline (constant speed, gyro heading)", Method::Baseline, 0),
        m("RoNIN (K=1)", Method::Rae, 1),
        m("RAE (K=3)", Method::Rae, 3),
        m("RAE (K=5)", Method::Rae, 5),
    ]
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
}

impl EvalReport {
    /// Table I as Markdown ([`table_i`]).
    pub fn table_text(&self) -> String {
        let mut t = table_i(&self.table);
        for (label, why) in &self.skipped {
            t.push_str(&format!("not run: {label}: {why}\n"));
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
fn row_config(base: &OdometryConfig, m: &EvalMethod) -> Result<OdometryConfig, EvalRunError> {
    let mut c = base.clone();
    c.method = m.method;
    if m.model.is_some() {
        c.model.clone_from(&m.model);
    }
    if m.method == Method::Rae {
        if c.model.is_none() {
            return Err(EvalRunError::NoModel { label: m.label.clone() });
        }
        c.ensemble = EnsembleConfig { k: Some(m.k), angles_deg: None, ..c.ensemble };
    }
    Ok(c)
}

fn run_id(path: &Path) -> String {
    path.file_stem().map_or_else(|| "eval".into(), |s| s.to_string_lossy().into_owned())
}

/// Runs every method on every recording through the odometry stage and scores it against
/// `/truth/robot_pose` (see the module docs). Every row's configuration is checked (its model
/// loaded) before the first recording is read. `progress(run index, run count)`.
pub fn eval_runs(
    recordings: &[PathBuf],
    base: &OdometryConfig,
    methods: &[EvalMethod],
    config: &EvalConfig,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, EvalRunError> {
    // Rows the config cannot run (no model for a network row; a heading-frame model asked for
    // K > 1) are named and skipped, not fatal: a first eval prints what the config can run.
    let mut configs = Vec::with_capacity(methods.len());
    let mut kept = Vec::with_capacity(methods.len());
    let mut skipped = Vec::new();
    for m in methods {
        let checked = row_config(base, m).and_then(|c| {
            OdometryStage::new(c.clone())
                .map(|_| c)
                .map_err(|source| EvalRunError::Config { label: m.label.clone(), source })
        });
        match checked {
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
    let mut runs = Vec::new();
    let mut per_method: Vec<Vec<Vec<GridMetrics>>> = vec![Vec::new(); methods.len()];
    for (i, path) in recordings.iter().enumerate() {
        progress(i, recordings.len());
        let truth = read_truth(path)?;
        if truth.is_empty() {
            return Err(EvalRunError::NoTruth(path.clone()));
        }
        for (j, (m, c)) in methods.iter().zip(&configs).enumerate() {
            let est = run_odometry(path, c, &run_id(path), &mut |_| {})
                .map_err(|source| EvalRunError::Odometry {
                    path: path.clone(),
                    label: m.label.clone(),
                    source: Box::new(source),
                })?
                .poses;
            let metrics = evaluate(&est, &truth, config).map_err(|source| EvalRunError::Score {
                path: path.clone(),
                label: m.label.clone(),
                source,
            })?;
            tracing::debug!(recording = %path.display(), method = %m.label, poses = est.len(), "scored");
            per_method[j].push(metrics.clone());
            runs.push((path.display().to_string(), m.label.clone(), metrics));
        }
    }
    progress(recordings.len(), recordings.len());
    let table =
        methods.iter().zip(&per_method).filter_map(|(m, r)| mean_rows(&m.label, r)).collect();
    Ok(EvalReport { runs, table, skipped })
}
