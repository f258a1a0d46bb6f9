//! `piggyback replay INPUT --out DIR`: the configured pipeline, offline, through the SDK's
//! replay engine — every enabled stage of the config (the built-in defaults without
//! `--config`), the same input layer and driver as the live daemon.
//!
//! Writes into DIR:
//! * `outputs.mcap` — every message every stage published, with its schema (the same
//!   channels the live recorder writes, Foxglove pose mirrors included);
//! * `trajectory.tum` — the `pose` stream (TUM `t x y z qx qy qz qw`, z = 0, yaw-only);
//! * `trajectory_smoothed.tum` — the odometry's smoothed trajectory, when it publishes one;
//! * `summary.json` — [`Summary`].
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
use piggyback_proto::recording::{Writer, WriterOptions};
use piggyback_sdk::input;
use piggyback_sdk::replay::{Pipeline, RunSpec};
use piggyback_sdk::{BoxError, Stage};
use prost::Message;
use serde::Serialize;

use crate::config::Config;

/// `summary.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub format: &'static str,
    pub input: String,
    pub run_id: String,
    /// Stages run, in pipeline order.
    pub stages: Vec<StageSummary>,
    /// Enabled stages not run, with why.
    pub not_run: Vec<(String, String)>,
    /// The input layer's counts (accepted, dropped by kind, gaps).
    pub validation: input::InputSummary,
    pub damaged: Option<String>,
    pub poses: usize,
    pub duration_s: f64,
    pub distance_m: f64,
    /// IMU time over the replay's wall time.
    pub realtime_factor: f64,
    pub loop_closure: String,
    pub outputs: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub name: String,
    pub kind: String,
    pub published: usize,
    pub rejected: u64,
    pub last_error: String,
}

/// The replay's error when no pose came out.
#[derive(Debug, thiserror::Error)]
#[error(
    "{input}: the pipeline published no pose: the odometry needs at least 64 consecutive valid samples at its rate ({accepted} IMU sample(s) accepted, {dropped} dropped)"
)]
pub struct NoPose {
    pub input: String,
    pub accepted: u64,
    pub dropped: u64,
}

/// Runs the replay (see the module docs).
pub fn run(
    cfg: &Config,
    input: &Path,
    out: &Path,
    ensemble: Option<usize>,
    loop_closure: bool,
) -> anyhow::Result<Summary> {
    let t0 = Instant::now();
    let mut stages: Vec<(String, Box<dyn Stage>)> = Vec::new();
    let mut kinds = Vec::new();
    let mut not_run = Vec::new();
    for s in cfg.stages.iter().filter(|s| s.enabled) {
        let Some(kind) = crate::stages::kind(&s.kind) else { continue };
        if kind.live_only {
            not_run.push((s.name.clone(), "checks the live bus only".to_string()));
            continue;
        }
        if s.kind == crate::stages::EXTERNAL {
            not_run.push((s.name.clone(), "an external executable: it runs live only".to_string()));
            continue;
        }
        let mut table = s.config.clone();
        if let (Some(k), "rae-odometry") = (ensemble, s.kind.as_str()) {
            // `--ensemble K`: K uniform angles; the config's function and floor are kept
            let e =
                table.entry("ensemble").or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let Some(e) = e.as_table_mut() {
                e.remove("angles_deg");
                e.insert("k".into(), toml::Value::Integer(k as i64));
            }
        }
        let stage = crate::stages::build(&s.kind, &table)
            .map_err(|e: BoxError| anyhow::Error::from(StageBuild(e)))
            .with_context(|| format!("stage {:?}", s.name))?;
        stages.push((s.name.clone(), stage));
        kinds.push(s.kind.clone());
    }
    let mut pipeline = Pipeline::new(stages)?;
    let bar = crate::progress::bar(0, "replay");
    let spec = RunSpec::from_data(&cfg.daemon.store, &cfg.daemon.robot);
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
        }
        .into());
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut outputs = Vec::new();
    // Every published message, as the live recorder writes it.
    let mcap = out.join("outputs.mcap");
    let mut w = Writer::create(&mcap, WriterOptions::default())?;
    for c in &output.published {
        let m = &c.message;
        w.write_encoded(m.stream.mcap, m.stream.schema, m.t_ns, 0, &m.data)?;
        if m.stream.name == names::POSE.name
            && let Ok(p) = pb::Pose2D::decode(m.data.as_slice())
        {
            w.write_foxglove(
                names::foxglove::POSE,
                m.t_ns,
                &piggyback_proto::mirror::pose_in_frame(&p),
            )?;
            w.write_foxglove(
                names::foxglove::TF,
                m.t_ns,
                &piggyback_proto::mirror::frame_transform(&p, "base_link"),
            )?;
        }
    }
    w.finish()?;
    outputs.push("outputs.mcap".to_string());
    piggyback_eval::write_tum(&out.join("trajectory.tum"), &poses)?;
    outputs.push("trajectory.tum".into());
    if let Some(t) = output.decoded::<pb::Trajectory>(&names::TRAJECTORY_SMOOTHED)?.pop() {
        let s: Vec<Pose> = t.poses.iter().map(Pose::from).collect();
        piggyback_eval::write_tum(&out.join("trajectory_smoothed.tum"), &s)?;
        outputs.push("trajectory_smoothed.tum".into());
    }
    outputs.push("summary.json".into());
    let duration_s = match (poses.first(), poses.last()) {
        (Some(a), Some(b)) => b.t_ns.saturating_sub(a.t_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let wall = t0.elapsed().as_secs_f64();
    let summary = Summary {
        format: "piggyback-replay-summary/2",
        input: input.display().to_string(),
        run_id: output.run_id.clone(),
        stages: pipeline
            .drivers()
            .iter()
            .zip(&kinds)
            .map(|(d, kind)| StageSummary {
                name: d.name().to_string(),
                kind: kind.clone(),
                published: output.published.iter().filter(|c| c.stage == d.name()).count(),
                rejected: d.counters().sample_errors,
                last_error: d.counters().last_error.clone(),
            })
            .collect(),
        not_run,
        validation: output.input.imu,
        damaged: output.input.damaged.clone(),
        poses: poses.len(),
        duration_s,
        distance_m: poses.windows(2).map(|w| (w[1].xy() - w[0].xy()).norm()).sum(),
        realtime_factor: if wall > 0.0 { duration_s / wall } else { 0.0 },
        loop_closure: if loop_closure {
            "requested; not available yet (no loop-closure stage)".into()
        } else {
            "off".into()
        },
        outputs,
    };
    let path = out.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(&summary)? + "\n")
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(summary)
}

/// A stage that could not be built (its error, kept typed for the exit status).
#[derive(Debug, thiserror::Error)]
#[error("cannot build the stage")]
pub struct StageBuild(#[source] pub BoxError);
