//! The landmark graph's calibration states against the truth (issue 25): fed a simulated run's
//! true poses and its realistic namer and depth (`--perception realistic`: misses, variants,
//! wrong names, box jitter, per-picture depth scale and noise, all unbiased), the graph must
//! find the odometry's speed scale 1 — the sightings are unbiased, so a scale off 1 is the
//! estimator's. (Before the position residuals were taken in the odometry's metres, the solve
//! pulled the scale towards 0: 0.91 on 20-minute held-out runs, with true poses.)
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use piggyback_capture_trigger::{CaptureConfig, CaptureStage};
use piggyback_loop_closure::{LoopClosureConfig, LoopClosureStage};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::replay::{Pipeline, RunSpec};
use piggyback_sdk::{Event, Inputs, OutputDecl, Outputs, RunKind, Stage, StageError};
use prost::Message;

/// The recording's true poses as the odometry's: each pose as it comes, the run's trajectory
/// at its end (with a small constant position covariance, which the truth lacks).
#[derive(Default)]
struct TrueOdometry {
    poses: Vec<pb::Pose2D>,
}

impl Stage for TrueOdometry {
    fn inputs(&self) -> Inputs {
        Inputs { streams: vec![&names::TRUTH_ROBOT_POSE], ..Inputs::default() }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::record_only(&names::POSE), OutputDecl::new(&names::TRAJECTORY)]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Output { stream, data, .. } if stream.name == names::TRUTH_ROBOT_POSE.name => {
                let mut p = pb::Pose2D::decode(*data).map_err(StageError::sample)?;
                p.covariance = vec![1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 0.0025];
                self.poses.push(p.clone());
                out.publish(&names::POSE, p.t_ns, &p)
            }
            Event::Run(r) if r.kind == RunKind::Started => {
                self.poses.clear();
                Ok(())
            }
            Event::Run(r) => {
                let poses = std::mem::take(&mut self.poses);
                let t_ns = poses.last().map_or(0, |p| p.t_ns);
                let t =
                    pb::Trajectory { run_id: r.run_id.to_string(), poses, ..Default::default() };
                out.publish(&names::TRAJECTORY, t_ns, &t)
            }
            _ => Ok(()),
        }
    }
}

fn closure_report(rec: &std::path::Path, cfg: LoopClosureConfig) -> pb::ClosureReport {
    let capture = CaptureConfig { store: false, ..CaptureConfig::default() };
    let stages: Vec<(String, Box<dyn Stage>)> = vec![
        ("truth".into(), Box::new(TrueOdometry::default())),
        ("capture".into(), Box::new(CaptureStage::new(capture).unwrap())),
        ("loop-closure".into(), Box::new(LoopClosureStage::new(cfg).unwrap())),
    ];
    let mut p = Pipeline::new(stages).unwrap();
    let spec = RunSpec::segmented("test", "robot", Default::default());
    let out = p.run_file(rec, &spec, &mut |_| {}).unwrap();
    let mut reports: Vec<pb::ClosureReport> = out.decoded(&names::CLOSURE).unwrap();
    assert_eq!(reports.len(), 1, "{reports:?}");
    reports.remove(0)
}

#[test]
fn on_true_poses_the_speed_scale_is_one() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("realistic.mcap");
    let mut sim =
        piggyback_sim::SimConfig::new(piggyback_sim::store::builtin("small-shop").unwrap(), 7);
    sim.minutes = Some(6.0);
    sim.perception = piggyback_sim::perceive::PerceptionSpec::Realistic;
    sim.camera = piggyback_sim::sim::CameraConfig {
        fps: 10,
        long_side_px: 160,
        jpeg_quality: 50,
        depth_every: 1,
        depth_downsample: 8,
    };
    piggyback_sim::cli::run_one(&sim, &rec, &mut |_| {}).unwrap();
    let mut cfg = LoopClosureConfig::default();
    cfg.landmarks.enabled = true;
    cfg.landmarks.depth_scale_sigma = 0.0;
    let r = closure_report(&rec, cfg.clone());
    println!(
        "speed scale {:.4} ± {:.4}, {} landmarks, {} sightings ({} down-weighted)",
        r.speed_scale, r.speed_scale_sigma, r.landmarks, r.landmark_sightings, r.landmark_outliers
    );
    assert!(r.landmarks > 10, "{r:?}");
    // measured: 0.973 ± 0.012
    let off = (r.speed_scale - 1.0).abs();
    assert!(off < 0.04 && off < 3.0 * r.speed_scale_sigma.max(0.005), "{r:?}");
    // with the depth's scale a state too, only the ratio is the data's: still 1 (measured
    // 0.978 / 1.005; without the residuals in the odometry's metres both fell to 0.37)
    cfg.landmarks.depth_scale_sigma = 0.1;
    let r = closure_report(&rec, cfg);
    println!("speed {:.4}, depth {:.4}", r.speed_scale, r.depth_scale);
    assert!((r.speed_scale / r.depth_scale - 1.0).abs() < 0.03, "{r:?}");
}
