//! `piggyback eval --mapping RUNS...`: the paper's Table II — how far each mapped item lies
//! from where it truly is, with the poses of each method.
//!
//! Each row runs the daemon's stages under the replay engine with the live run segmentation:
//! its pose source (the odometry of an [`EvalMethod`], optionally followed by a loop-closure
//! stage; or the recording's ground truth, republished as the pose stream by [`TruthPoses`]),
//! then the capture trigger (no images stored) and the mapping stage with the recording's
//! names and depth, so the poses are what differs between rows. The run's last map (the
//! loop-closed one when the run docked and the row closes loops) is compared with the
//! recording's `/truth/products`: for every item whose name (normalised) has exactly one true
//! location, the floor-plane (xy) distance from the truth to the map's best-observed cluster of
//! that name. A row reports the mean ± standard deviation of that error over all such items of
//! all recordings, and how many of them the map found.

use std::path::{Path, PathBuf};

use piggyback_capture_trigger::CaptureConfig;
use piggyback_mapping::config::MappingConfig;
use piggyback_mapping::names::normalize;
use piggyback_proto::geometry::{Pose, interpolate};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_rae_odometry::config::OdometryConfig;
use piggyback_recording::{read_topic, read_truth};
use piggyback_sdk::replay::{Pipeline, ReplayError, RunSpec};
use piggyback_sdk::runs::SegmenterConfig;
use piggyback_sdk::{Event, Inputs, OutputDecl, Outputs, Stage, StageError};
use piggyback_stages::{NamedStage, StageSpec};
use prost::Message;
use serde::{Deserialize, Serialize};

use crate::runs::{ClosureRow, EvalMethod, EvalRunError, checked_config, row_config};

/// Where a mapping row's poses come from.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseSource {
    /// The odometry of a Table I row, refined at the dock by `closure` when given.
    Odometry { method: Box<EvalMethod>, closure: Option<Box<ClosureRow>> },
    /// The recording's ground truth (`/truth/robot_pose`).
    Truth,
}

/// One row of Table II.
#[derive(Debug, Clone, PartialEq)]
pub struct MappingRow {
    pub label: String,
    pub poses: PoseSource,
    /// Compare the map the loop closure's live solve placed last during the run (frame `map`,
    /// not refined: the landmarks live) instead of the run's last map.
    pub live: bool,
}

/// One row's result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MappingRowResult {
    pub label: String,
    /// Items with one true location that the runs' cameras could have seen (named in some
    /// capture's recorded names).
    pub items: usize,
    /// Of those, the ones the map has.
    pub found: usize,
    /// Mean and standard deviation of the found items' xy error, m.
    pub mean_m: f64,
    pub std_m: f64,
}

/// Table II over recordings, with every item's error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct MappingReport {
    pub rows: Vec<MappingRowResult>,
    /// `(recording, row, item, xy error in m)`.
    pub items: Vec<(String, String, String, f64)>,
    /// Rows the config cannot run, and why (named, not fatal, as in Table I).
    #[serde(default)]
    pub skipped: Vec<(String, String)>,
}

impl MappingReport {
    /// Table II as Markdown.
    pub fn table_text(&self) -> String {
        let mut s = String::from(
            "| Method | Position error [m] (mean ± std) | Items found / seen |\n|---|---:|---:|\n",
        );
        for r in &self.rows {
            s.push_str(&format!(
                "| {} | {:.2} ± {:.2} | {} / {} |\n",
                r.label, r.mean_m, r.std_m, r.found, r.items
            ));
        }
        for (label, why) in &self.skipped {
            s.push_str(&format!("not run: {label}: {why}\n"));
        }
        s
    }
}

/// The recording's ground-truth robot poses as the `pose` stream (frame `world`, the robot's
/// start pose on its dock: the odometry's `odom` origin), so the capture trigger and the
/// mapping run on the truth.
#[derive(Debug, Default)]
pub struct TruthPoses;

impl Stage for TruthPoses {
    fn inputs(&self) -> Inputs {
        Inputs { streams: vec![&names::TRUTH_ROBOT_POSE], ..Inputs::default() }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::record_only(&names::POSE)]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        if let Event::Output { stream, data, .. } = event
            && stream.name == names::TRUTH_ROBOT_POSE.name
        {
            let p = pb::Pose2D::decode(*data).map_err(StageError::sample)?;
            return out.publish(&names::POSE, p.t_ns, &p);
        }
        Ok(())
    }
}

/// The rows the README's Table II shows: the baseline, the paper's RAE-LC (K = 5), the
/// heading-frame network (when `heading_model` is given) open, with the pose graph, with the
/// landmarks live (the map the live solve placed last during the run) and with the products as
/// landmarks of the graph at the run's end (the default config), and the ground truth; each closure
/// with `closure`'s settings (the config's loop-closure stage), its row's method, and the
/// landmarks on only in their row.
pub fn table_ii_rows(
    heading_model: Option<PathBuf>,
    closure: &piggyback_loop_closure::LoopClosureConfig,
) -> Vec<MappingRow> {
    let with = |row: ClosureRow| Some(Box::new(row.with_settings(closure)));
    let paper = crate::runs::paper_methods();
    let mut rows = Vec::new();
    if let Some(b) = paper.iter().find(|m| m.k == 0) {
        rows.push(MappingRow {
            label: b.label.clone(),
            poses: PoseSource::Odometry { method: Box::new(b.clone()), closure: None },
            live: false,
        });
    }
    if let Some(k5) = paper.iter().find(|m| m.k == 5) {
        rows.push(MappingRow {
            label: "RAE-LC (K=5)".into(),
            poses: PoseSource::Odometry {
                method: Box::new(k5.clone()),
                closure: with(ClosureRow::mlp("RAE-LC (K=5)")),
            },
            live: false,
        });
    }
    if let Some(m) = heading_model {
        let method = EvalMethod::heading_frame(m);
        rows.push(MappingRow {
            label: format!("{} (open, no closure)", method.label),
            poses: PoseSource::Odometry { method: Box::new(method.clone()), closure: None },
            live: false,
        });
        rows.push(MappingRow {
            label: format!("{} + pose graph", method.label),
            poses: PoseSource::Odometry {
                closure: with(ClosureRow::pose_graph("pose graph")),
                method: Box::new(method.clone()),
            },
            live: false,
        });
        // the products as landmarks of the same graph (issue 25): the shipped default
        let landmarks = landmark_closure(closure);
        // the landmarks live, during the run (the config's live solve, else every 10 captures)
        let mut live = landmarks.clone();
        live.config.landmarks.live_every_captures = match closure.landmarks.live_every_captures {
            0 => 10,
            n => n,
        };
        rows.push(MappingRow {
            label: format!("{} + landmarks live (the last map during the run)", method.label),
            poses: PoseSource::Odometry {
                closure: Some(Box::new(live)),
                method: Box::new(method.clone()),
            },
            live: true,
        });
        rows.push(MappingRow {
            label: format!("{} + pose graph + landmarks (the default config)", method.label),
            poses: PoseSource::Odometry {
                closure: Some(Box::new(landmarks)),
                method: Box::new(method),
            },
            live: false,
        });
    }
    rows.push(MappingRow {
        label: "Ground-truth poses".into(),
        poses: PoseSource::Truth,
        live: false,
    });
    rows
}

/// The loop closure of the default config's row: the pose graph with `closure`'s settings and
/// the products as landmarks, solved at the run's end.
pub fn landmark_closure(closure: &piggyback_loop_closure::LoopClosureConfig) -> ClosureRow {
    let mut row = ClosureRow::pose_graph("pose graph + landmarks").with_settings(closure);
    row.config.landmarks.enabled = true;
    row
}

pub(crate) fn replay_error(
    path: &Path,
    label: &str,
    e: impl Into<piggyback_sdk::BoxError>,
) -> EvalRunError {
    EvalRunError::Mapping { path: path.to_path_buf(), label: label.to_string(), why: e.into() }
}

/// The stages of one row: its pose source (and loop closure), the capture trigger (no images
/// stored) and the mapping stage.
pub(crate) fn row_stages(
    path: &Path,
    row: &MappingRow,
    base: &OdometryConfig,
    capture: &CaptureConfig,
    mapping: &MappingConfig,
) -> Result<Vec<NamedStage>, EvalRunError> {
    let mut specs = Vec::new();
    let mut truth = false;
    match &row.poses {
        PoseSource::Odometry { method, closure } => {
            specs.push(("odometry".to_string(), StageSpec::Odometry(row_config(base, method)?)));
            if let Some(cl) = closure {
                specs.push(("loop-closure".into(), StageSpec::LoopClosure(cl.config.clone())));
            }
        }
        PoseSource::Truth => truth = true,
    }
    let capture = CaptureConfig { store: false, ..capture.clone() };
    specs.push(("capture".into(), StageSpec::Capture(capture)));
    specs.push(("mapping".into(), StageSpec::Mapping(mapping.clone())));
    let mut stages = piggyback_stages::pipeline(specs)
        .map_err(|e| replay_error(path, &row.label, Box::new(e)))?;
    if truth {
        // the recording's true poses in the odometry's place (eval's own stage, of no kind)
        stages.insert(0, ("truth".into(), Box::new(TruthPoses)));
    }
    Ok(stages)
}

/// The last map of each run of one row on one recording.
fn run_row(
    path: &Path,
    row: &MappingRow,
    base: &OdometryConfig,
    capture: &CaptureConfig,
    mapping: &MappingConfig,
    segmentation: &SegmenterConfig,
) -> Result<Vec<RunMap>, EvalRunError> {
    let err = |e: piggyback_sdk::BoxError| replay_error(path, &row.label, e);
    let stages = row_stages(path, row, base, capture, mapping)?;
    let mut p = Pipeline::new(stages).map_err(|e: ReplayError| err(e.into()))?;
    let spec = RunSpec::segmented("eval", "mapping", segmentation.clone());
    let out = p.run_file(path, &spec, &mut |_| {}).map_err(|e| err(e.into()))?;
    let maps: Vec<pb::ObjectMap> =
        out.decoded::<pb::ObjectMap>(&names::MAP).map_err(|e| err(e.into()))?;
    let live: Vec<Pose> = out
        .decoded::<pb::Pose2D>(&names::POSE)
        .map_err(|e| err(e.into()))?
        .iter()
        .map(Pose::from)
        .collect();
    let refined: Vec<pb::Trajectory> = if row.live {
        out.decoded(&names::TRAJECTORY_LIVE).map_err(|e| err(e.into()))?
    } else {
        out.decoded(&names::TRAJECTORY_REFINED).map_err(|e| err(e.into()))?
    };
    let captures: Vec<pb::Capture> = out.decoded(&names::CAPTURE).map_err(|e| err(e.into()))?;
    Ok(out
        .runs
        .iter()
        .filter_map(|r| {
            let map = maps
                .iter()
                .rev()
                .find(|m| {
                    m.run_id == r.run_id && (!row.live || (m.frame_id == "map" && !m.refined))
                })?
                .clone();
            let odometry: Vec<Pose> = live
                .iter()
                .filter(|p| p.t_ns >= r.start_ns && p.t_ns <= r.end_ns)
                .copied()
                .collect();
            let (path, open) = match refined.iter().rev().find(|t| t.run_id == r.run_id) {
                Some(t) => (t.poses.iter().map(Pose::from).collect(), odometry),
                None => (odometry, Vec::new()),
            };
            let captures = captures
                .iter()
                .filter(|c| c.run_id == r.run_id)
                .filter_map(|c| interpolate(&path, c.frame_t_ns, 1_000_000_000))
                .collect();
            Some(RunMap { map, path, open, captures, span: (r.start_ns, r.end_ns) })
        })
        .collect())
}

/// One run's map with the path that placed it and its captures on that path.
struct RunMap {
    map: pb::ObjectMap,
    path: Vec<Pose>,
    /// The odometry before the correction, when `path` is a corrected one.
    open: Vec<Pose>,
    captures: Vec<Pose>,
    span: (u64, u64),
}

/// `<dir>/<recording stem>.<row>[.runK].png`: the run's picture ([`crate::plot`]).
fn plot_row(
    dir: &Path,
    recording: &Path,
    row: &str,
    k: Option<usize>,
    run: &RunMap,
    truth: &[Pose],
    products: &[(String, [f64; 2])],
) -> Result<(), EvalRunError> {
    let slug: String =
        row.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    let stem = recording.file_stem().map_or_else(|| "recording".into(), |s| s.to_string_lossy());
    let name = match k {
        Some(k) => format!("{stem}.{slug}.run{k}.png"),
        None => format!("{stem}.{slug}.png"),
    };
    let truth: Vec<Pose> =
        truth.iter().filter(|p| p.t_ns >= run.span.0 && p.t_ns <= run.span.1).copied().collect();
    std::fs::create_dir_all(dir)
        .map_err(|e| EvalRunError::Dump { path: dir.to_path_buf(), why: e.to_string() })?;
    let path = dir.join(name);
    let title = format!("{stem}: {row}");
    let pic = crate::plot::Picture {
        title,
        estimate: &run.path,
        open: &run.open,
        truth: &truth,
        captures: &run.captures,
        ..Default::default()
    };
    crate::plot::plot_with_map(&path, pic, Some(&run.map), products)
        .map_err(|e| EvalRunError::Dump { path, why: e.why })
}

/// The recording's true product places (`/truth/products`): normalised name → xy, m.
pub fn true_products(
    path: &Path,
) -> Result<Vec<(String, [f64; 2])>, piggyback_recording::RecordingError> {
    let lists: Vec<pb::ProductList> = read_topic(path, names::TRUTH_PRODUCTS.mcap)?;
    Ok(lists
        .iter()
        .take(1)
        .flat_map(|l| &l.products)
        .filter_map(|p| p.position.as_ref().map(|v| (normalize(&p.name), [v.x, v.y])))
        .collect())
}

/// Items with exactly one true location: normalised name → xy.
pub(crate) fn unique_truth(path: &Path) -> Result<Vec<(String, [f64; 2])>, EvalRunError> {
    let all = true_products(path)?;
    let count = |n: &str| all.iter().filter(|(m, _)| m == n).count();
    Ok(all.iter().filter(|(n, _)| count(n) == 1).cloned().collect())
}

/// Names the recording's cameras saw (normalised).
pub(crate) fn seen_names(path: &Path) -> Result<std::collections::BTreeSet<String>, EvalRunError> {
    let seen: Vec<pb::VisibleProducts> = read_topic(path, names::PRODUCTS_SEEN.mcap)?;
    Ok(seen.iter().flat_map(|v| v.products.iter().map(|p| normalize(&p.name))).collect())
}

/// What every mapping row runs with besides its poses.
#[derive(Debug, Clone, Copy)]
pub struct MappingSetup<'a> {
    /// The odometry config the rows start from (their method, model and ensemble replace its).
    pub base: &'a OdometryConfig,
    pub capture: &'a CaptureConfig,
    pub mapping: &'a MappingConfig,
    /// The run segmentation (the daemon's `[runs]`).
    pub segmentation: &'a SegmenterConfig,
    /// Write each recording's and row's picture here.
    pub plot_dir: Option<&'a Path>,
}

/// Runs every row on every recording (see the module docs). `progress(done, total)`.
pub fn eval_mapping(
    recordings: &[PathBuf],
    rows: &[MappingRow],
    setup: &MappingSetup<'_>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<MappingReport, EvalRunError> {
    let MappingSetup { base, capture, mapping, segmentation, plot_dir } = *setup;
    let mut report = MappingReport::default();
    // Rows the config cannot run are named and skipped, as Table I does.
    let mut kept = Vec::with_capacity(rows.len());
    for row in rows {
        let checked = match &row.poses {
            PoseSource::Odometry { method, .. } => checked_config(base, method).map(|_| ()),
            PoseSource::Truth => Ok(()),
        };
        match checked {
            Ok(()) => kept.push(row.clone()),
            Err(e) => {
                let why = piggyback_sdk::error_chain(&e);
                tracing::warn!(row = %row.label, "row not run: {why}");
                report.skipped.push((row.label.clone(), why));
            }
        }
    }
    let rows = kept.as_slice();
    let mut per_row: Vec<(usize, Vec<f64>)> = vec![(0, Vec::new()); rows.len()];
    let total = recordings.len() * rows.len();
    for (i, path) in recordings.iter().enumerate() {
        let truth = unique_truth(path)?;
        if truth.is_empty() {
            return Err(EvalRunError::NoProducts(path.clone()));
        }
        let seen = seen_names(path)?;
        let truth_path = if plot_dir.is_some() { read_truth(path)? } else { Vec::new() };
        let candidates: Vec<&(String, [f64; 2])> =
            truth.iter().filter(|(n, _)| seen.contains(n)).collect();
        for (j, row) in rows.iter().enumerate() {
            progress(i * rows.len() + j, total);
            let runs = run_row(path, row, base, capture, mapping, segmentation)?;
            for (k, run) in runs.iter().enumerate() {
                if let Some(dir) = plot_dir {
                    let k = (runs.len() > 1).then_some(k + 1);
                    plot_row(dir, path, &row.label, k, run, &truth_path, &truth)?;
                }
                let map = &run.map;
                per_row[j].0 += candidates.len();
                for (name, xy) in &candidates {
                    let best = map
                        .items
                        .iter()
                        .filter(|it| it.name == *name)
                        .max_by_key(|it| it.observations);
                    if let Some(it) = best {
                        let e = (it.x - xy[0]).hypot(it.y - xy[1]);
                        per_row[j].1.push(e);
                        report.items.push((
                            path.display().to_string(),
                            row.label.clone(),
                            name.clone(),
                            e,
                        ));
                    }
                }
            }
        }
    }
    progress(total, total);
    for (row, (items, errs)) in rows.iter().zip(per_row) {
        let n = errs.len() as f64;
        let mean = if errs.is_empty() { f64::NAN } else { errs.iter().sum::<f64>() / n };
        let var = if errs.len() > 1 {
            errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        report.rows.push(MappingRowResult {
            label: row.label.clone(),
            items,
            found: errs.len(),
            mean_m: mean,
            std_m: var.sqrt(),
        });
    }
    Ok(report)
}
