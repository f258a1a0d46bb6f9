//! `piggyback replay INPUT --out DIR`: the configured pipeline, offline, through the SDK's
//! replay engine — every enabled stage of the config (the built-in defaults without
//! `--config`), the same input layer and driver as the live daemon.
//!
//! The runs are the live daemon's: the same run segmentation (`[runs]` of the config,
//! `piggyback_sdk::runs`) finds them in the recording — one per cleaning run, several in a
//! recording of a day.
//!
//! Writes into DIR:
//! * `outputs.mcap` — every message every stage published and every run event, with its
//!   schema (the same channels and Foxglove mirrors the live recorder writes);
//! * per run (TUM `t x y z qx qy qz qw`, z = 0, yaw-only): `trajectory.tum` (the live
//!   estimate, frame `odom`), `trajectory_smoothed.tum` (when the odometry smooths) and
//!   `trajectory_refined.tum` (loop-closed, frame `map`, when the run docked and a loop-closure
//!   stage ran); when the recording holds several runs, each run's files carry its number:
//!   `trajectory.run2.tum`, …;
//! * per run, with a capture-trigger stage: `captures.tum` (each capture at its frame's time
//!   and live pose) and the pictures under `captures/<run_id>/<sha256>.jpg`; with a mapping
//!   stage: `map.json` (the run's last object map, the loop-closed one when the run refined;
//!   schema in `plugins/mapping/src/map.rs`), numbered like the trajectories;
//! * `summary.json` — [`Summary`], with every run (its id, how and why it ended, its files).
//!
//! Stages that only make sense on the live bus (the probe) and external executables are not
//! run; the summary names them. A replay whose pipeline publishes no pose is an error (exit 4:
//! the input had no usable window), never an empty success.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use piggyback_proto::geometry::Pose;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::{Writer, WriterOptions};
use piggyback_sdk::RunKind;
use piggyback_sdk::input;
use piggyback_sdk::replay::{Pipeline, RunRecord, RunSpec};
use serde::Serialize;

use piggyback_config::Config;

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub format: &'static str,
    pub input: String,
    /// The first run's id.
    pub run_id: String,
    /// Every run: id, end, times, its trajectory files and its loop closure.
    pub runs: Vec<RunSummary>,
    /// Stages run, in pipeline order.
    pub stages: Vec<StageSummary>,
    /// Enabled stages not run, with why.
    pub not_run: Vec<(String, String)>,
    /// The input layer's counts (accepted, dropped by kind, gaps).
    pub validation: input::InputSummary,
    /// The IMU rate as read and what the resampler did with it (`input::resample`).
    pub imu_rate: Option<input::RateMode>,
    pub damaged: Option<String>,
    /// Damaged chunks skipped, each with the log time it covered (replay went on after each).
    pub skipped: Vec<String>,
    pub poses: usize,
    /// Summed over the runs.
    pub duration_s: f64,
    pub distance_m: f64,
    /// Time from the first run's start to the last run's end over the replay's wall time.
    pub realtime_factor: f64,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    #[serde(flatten)]
    pub run: RunRecord,
    pub poses: usize,
    pub distance_m: f64,
    /// Distance of the live estimate's last pose from its first, m.
    pub end_gap_m: Option<f64>,
    /// `refined` (with the refined trajectory's end gap), or why not.
    pub loop_closure: String,
    pub refined_end_gap_m: Option<f64>,
    /// The loop closure's run report (`closure`): the dock tests with their numbers, the
    /// decision, the solver's figures.
    pub closure: Option<serde_json::Value>,
    /// Captures of the run (`captures.tum`: each at its frame's time and live pose).
    pub captures: usize,
    /// Items of the run's last object map (`map.json`), if a mapping stage ran.
    pub map_items: Option<usize>,
    /// That map was placed with the loop-closed trajectory.
    pub map_refined: bool,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub name: String,
    pub kind: String,
    pub published: usize,
    pub rejected: u64,
    pub last_error: String,
    /// The stage's own figures at the end (e.g. the odometry's `mount_yaw_deg`,
    /// `mount_yaw_sigma_deg`).
    pub figures: std::collections::BTreeMap<String, f64>,
}

/// The replay's error when no pose came out.
#[derive(Debug, thiserror::Error)]
#[error(
    "{input}: the pipeline published no pose ({runs} run(s) found): a run starts when the IMU leaves rest, and the odometry needs at least 64 consecutive valid samples at its rate inside it ({accepted} IMU sample(s) accepted, {dropped} dropped)"
)]
pub struct NoPose {
    pub input: String,
    pub accepted: u64,
    pub dropped: u64,
    pub runs: usize,
}

/// What `replay` does besides the pipeline.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// `--ensemble K`.
    pub ensemble: Option<usize>,
    /// Run the loop-closure stages (not `--no-loop-closure`).
    pub loop_closure: bool,
    /// `--plot`: each run's picture.
    pub plot: bool,
}

/// Runs the replay (see the module docs).
pub fn run(cfg: &Config, input: &Path, out: &Path, opts: &Options) -> anyhow::Result<Summary> {
    let (ensemble, loop_closure) = (opts.ensemble, opts.loop_closure);
    let t0 = Instant::now();
    // `--ensemble K`: K uniform angles; the pictures go with the replay's other outputs
    // (DIR/captures/<run>/<sha256>.jpg), where a depth model and a captioner read them
    let tune =
        piggyback_stages::Tune { ensemble_k: ensemble, pictures: Some(out.join("captures")) };
    let piggyback_stages::ReplayPipeline { stages, kinds, not_run } =
        piggyback_stages::replay_pipeline(&cfg.stages, &tune, loop_closure)?;
    let has_loop_closure = kinds.iter().any(|k| k == piggyback_stages::LOOP_CLOSURE);
    // each stage's kind by its name: the pipeline runs them in the order of their data
    let kind_of: Vec<(String, String)> =
        stages.iter().map(|(name, _)| name.clone()).zip(kinds).collect();
    let mut pipeline = Pipeline::new(stages)?;
    // the bar's length: the recording's IMU samples and frames (its summary), what the input
    // layer reads nearly all of; a CSV or a recording without a summary: a counting spinner
    let len = piggyback_recording::Reader::open(input)
        .ok()
        .and_then(|r| r.topic_counts())
        .map_or(0, |c| {
            [names::IMU.mcap, names::FRAME.mcap].iter().filter_map(|t| c.get(*t)).sum::<u64>()
        });
    let bar = piggyback_sources::progress::bar(len, "replay");
    let spec = RunSpec::segmented(&cfg.daemon.store, &cfg.daemon.robot, cfg.runs.clone());
    let output = pipeline.run_file(input, &spec, &mut |n| {
        if let Some(b) = &bar {
            b.set_position(n);
        }
    })?;
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    let poses: Vec<Pose> =
        output.decoded::<pb::Pose2D>(&names::POSE)?.iter().map(Pose::from).collect();
    if poses.is_empty() {
        return Err(NoPose {
            input: input.display().to_string(),
            accepted: output.input.imu.accepted,
            dropped: output.input.imu.dropped(),
            runs: output.runs.len(),
        }
        .into());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut outputs = Vec::new();
    // Every published message and run event, as the live recorder writes them.
    let mcap = out.join("outputs.mcap");
    let mut w = Writer::create(&mcap, WriterOptions::default())?;
    for c in &output.published {
        let m = &c.message;
        if m.stream.name == names::CAPTURE.name
            && let Ok(cap) = m.decode::<pb::Capture>()
            && !cap.image.is_empty()
            && let Ok(bytes) = std::fs::read(out.join("captures").join(&cap.image))
        {
            // the stored picture, so that the capture's Foxglove image mirror has it
            let format = if cap.image.ends_with(".png") { "png" } else { "jpeg" };
            w.hold_frame(cap.frame_t_ns, format, bytes);
        }
        w.write_stream(m.stream, m.t_ns, 0, &m.data)?;
    }
    w.finish()?;
    outputs.push("outputs.mcap".to_string());
    let trajectories = |stream| -> anyhow::Result<Vec<pb::Trajectory>> {
        Ok(output.decoded::<pb::Trajectory>(stream)?)
    };
    let (live, smoothed, refined) = (
        trajectories(&names::TRAJECTORY)?,
        trajectories(&names::TRAJECTORY_SMOOTHED)?,
        trajectories(&names::TRAJECTORY_REFINED)?,
    );
    let reports = output.decoded::<pb::ClosureReport>(&names::CLOSURE)?;
    let captures = output.decoded::<pb::Capture>(&names::CAPTURE)?;
    let maps = output.decoded::<pb::ObjectMap>(&names::MAP)?;
    let several = output.runs.len() > 1;
    let mut runs = Vec::new();
    for (k, run) in output.runs.iter().enumerate() {
        let named = |stem: &str, ext: &str| {
            if several { format!("{stem}.run{}.{ext}", k + 1) } else { format!("{stem}.{ext}") }
        };
        let file = |stem: &str| named(stem, "tum");
        let of = |ts: &[pb::Trajectory]| -> Option<Vec<Pose>> {
            ts.iter()
                .rev()
                .find(|t| t.run_id == run.run_id)
                .map(|t| t.poses.iter().map(Pose::from).collect())
        };
        let mut files = Vec::new();
        let mut summary = RunSummary {
            run: run.clone(),
            poses: 0,
            distance_m: 0.0,
            end_gap_m: None,
            loop_closure: String::new(),
            refined_end_gap_m: None,
            closure: None,
            captures: 0,
            map_items: None,
            map_refined: false,
            outputs: Vec::new(),
        };
        let caps: Vec<Pose> = captures
            .iter()
            .filter(|c| c.run_id == run.run_id)
            .filter_map(|c| c.pose.as_ref().map(|p| Pose { t_ns: c.frame_t_ns, ..Pose::from(p) }))
            .collect();
        summary.captures = caps.len();
        if !caps.is_empty() {
            piggyback_proto::tum::write_tum(&out.join(file("captures")), &caps)?;
            files.push(file("captures"));
        }
        // the run's last map: the loop-closed one when the run refined
        if let Some(m) = maps.iter().rev().find(|m| m.run_id == run.run_id) {
            let map = piggyback_mapping::map::ObjectMap::from_pb(m);
            let name = named("map", "json");
            let path = out.join(&name);
            std::fs::write(&path, serde_json::to_string_pretty(&map.to_json())? + "\n")
                .with_context(|| format!("writing {}", path.display()))?;
            summary.map_items = Some(m.items.len());
            summary.map_refined = m.refined;
            files.push(name);
        }
        if let Some(p) = of(&live) {
            summary.poses = p.len();
            summary.distance_m = path_length(&p);
            summary.end_gap_m = end_gap(&p);
            piggyback_proto::tum::write_tum(&out.join(file("trajectory")), &p)?;
            files.push(file("trajectory"));
        }
        if let Some(p) = of(&smoothed) {
            piggyback_proto::tum::write_tum(&out.join(file("trajectory_smoothed")), &p)?;
            files.push(file("trajectory_smoothed"));
        }
        let report = reports.iter().rev().find(|r| r.run_id == run.run_id);
        summary.closure = report.map(closure_json);
        summary.loop_closure = match (of(&refined), run.kind) {
            (Some(p), _) => {
                summary.refined_end_gap_m = end_gap(&p);
                piggyback_proto::tum::write_tum(&out.join(file("trajectory_refined")), &p)?;
                files.push(file("trajectory_refined"));
                "refined".into()
            }
            (None, _) if !loop_closure => "off (--no-loop-closure)".into(),
            (None, _) if !has_loop_closure => "no loop-closure stage in the config".into(),
            (None, RunKind::Docked) => match report {
                Some(r) => format!("{}: {}", r.decision, r.reason),
                None => "docked, but no refined trajectory (see the log)".into(),
            },
            (None, kind) => {
                format!("skipped: the run {} ({}), not back at the dock", kind.as_str(), run.reason)
            }
        };
        if opts.plot {
            let est = of(&refined).or_else(|| of(&live)).unwrap_or_default();
            // a loop-closed path is drawn over the odometry it corrected
            let open =
                if of(&refined).is_some() { of(&live).unwrap_or_default() } else { Vec::new() };
            // the captures where the drawn (loop-closed) path puts them
            let caps: Vec<Pose> = caps
                .iter()
                .map(|c| {
                    piggyback_proto::geometry::interpolate(&est, c.t_ns, 1_000_000_000)
                        .unwrap_or(*c)
                })
                .collect();
            let map = maps.iter().rev().find(|m| m.run_id == run.run_id);
            let name = named("plot", "png");
            plot_run(input, run, [&est, &open], &caps, map, &out.join(&name))?;
            files.push(name);
        }
        summary.outputs = files.clone();
        outputs.extend(files);
        runs.push(summary);
    }
    outputs.push("summary.json".into());
    // Over the runs (each run's time and path; not the time between runs nor the jumps
    // between their origins).
    let duration_s: f64 =
        output.runs.iter().map(|r| r.end_ns.saturating_sub(r.start_ns) as f64 * 1e-9).sum();
    let distance_m: f64 = runs.iter().map(|r| r.distance_m).sum();
    let span_s = match (output.runs.first(), output.runs.last()) {
        (Some(a), Some(b)) => b.end_ns.saturating_sub(a.start_ns) as f64 * 1e-9,
        _ => duration_s,
    };
    let wall = t0.elapsed().as_secs_f64();
    let summary = Summary {
        format: "piggyback-replay-summary/8",
        input: input.display().to_string(),
        run_id: output.run_id.clone(),
        runs,
        stages: pipeline
            .drivers()
            .iter()
            .map(|d| StageSummary {
                name: d.name().to_string(),
                kind: kind_of
                    .iter()
                    .find(|(name, _)| name == d.name())
                    .map(|(_, kind)| kind.clone())
                    .unwrap_or_default(),
                published: output.published.iter().filter(|c| c.stage == d.name()).count(),
                rejected: d.counters().sample_errors,
                last_error: d.counters().last_error.clone(),
                figures: d.stage().health().figures.into_iter().collect(),
            })
            .collect(),
        not_run,
        validation: output.input.imu,
        imu_rate: output.input.rate,
        damaged: output.input.damaged.clone(),
        skipped: output.input.skipped.clone(),
        poses: poses.len(),
        duration_s,
        distance_m,
        realtime_factor: if wall > 0.0 { span_s / wall } else { 0.0 },
        outputs,
    };
    let path = out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

/// The run's picture: its estimate, the recording's truth over the run's time (when it has
/// one), its captures and its map with the true places of the mapped items.
#[cfg(feature = "plot")]
fn plot_run(
    input: &Path,
    run: &RunRecord,
    [estimate, open]: [&[Pose]; 2],
    captures: &[Pose],
    map: Option<&pb::ObjectMap>,
    path: &Path,
) -> anyhow::Result<()> {
    let is_mcap = input.extension().is_some_and(|e| e.eq_ignore_ascii_case("mcap"));
    let (truth, products) = if is_mcap {
        let truth = piggyback_recording::read_truth(input)?
            .into_iter()
            .filter(|p| p.t_ns >= run.start_ns && p.t_ns <= run.end_ns)
            .collect();
        (truth, piggyback_eval::mapping::true_products(input)?)
    } else {
        (Vec::new(), Vec::new())
    };
    let pic = piggyback_eval::plot::Picture {
        title: run.run_id.clone(),
        estimate,
        open,
        truth: &truth,
        captures,
        ..Default::default()
    };
    piggyback_eval::plot::plot_with_map(path, pic, map, &products)?;
    Ok(())
}

/// The edge build has no plotter (`replay --plot` is refused before anything is replayed).
#[cfg(not(feature = "plot"))]
fn plot_run(
    _: &Path,
    _: &RunRecord,
    _: [&[Pose]; 2],
    _: &[Pose],
    _: Option<&pb::ObjectMap>,
    _: &Path,
) -> anyhow::Result<()> {
    anyhow::bail!(NO_PLOTTER)
}

/// Whether this build draws runs (`replay --plot`; the `plot` feature, which the edge build leaves out).
pub const CAN_PLOT: bool = cfg!(feature = "plot");

/// Why the edge build refuses `replay --plot`.
pub const NO_PLOTTER: &str = "--plot: this is the edge build of piggyback, without the offline tools (plotters); build it with its default features to draw runs";

fn path_length(p: &[Pose]) -> f64 {
    p.windows(2).map(|w| (w[1].xy() - w[0].xy()).norm()).sum()
}

fn end_gap(p: &[Pose]) -> Option<f64> {
    Some((p.last()?.xy() - p.first()?.xy()).norm())
}

/// A run report as `summary.json` shows it.
fn closure_json(r: &pb::ClosureReport) -> serde_json::Value {
    let tests: Vec<serde_json::Value> = r
        .tests
        .iter()
        .map(|t| {
            serde_json::json!({
                "name": t.name, "value": t.value, "sigma": t.sigma, "chi2": t.chi2,
                "gate": t.gate, "passed": t.passed,
            })
        })
        .collect();
    serde_json::json!({
        "end_kind": r.end_kind,
        "method": r.method,
        "decision": r.decision,
        "reason": r.reason,
        "tests": tests,
        "gap_before_m": r.gap_before_m,
        "gap_after_m": r.gap_after_m,
        "iterations": r.iterations,
        "cost_before": r.cost_before,
        "cost_after": r.cost_after,
        "down_weighted": r.down_weighted,
        "dock_residual_m": r.dock_residual_m,
        "dock_residual_rad": r.dock_residual_rad,
        "dock_weight": r.dock_weight,
        "drift_rad": r.drift_rad,
        "landmarks": r.landmarks,
        "landmark_sightings": r.landmark_sightings,
        "landmark_outliers": r.landmark_outliers,
        "speed_scale": r.speed_scale,
        "speed_scale_sigma": r.speed_scale_sigma,
        "camera_yaw_rad": r.camera_yaw_rad,
        "camera_yaw_sigma_rad": r.camera_yaw_sigma_rad,
        "depth_scale": r.depth_scale,
        "depth_scale_sigma": r.depth_scale_sigma,
    })
}
