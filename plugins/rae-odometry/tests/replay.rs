//! `replay` on a synthetic recording and on the same data as CSV: files, summary, and the
//! same poses as the stage driven through the harness.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use piggyback_odometry::eval::{EvalConfig, Pose, evaluate, read_tum};
use piggyback_odometry::replay::{ReplayOptions, read_imu, read_truth, replay};
use piggyback_odometry::stage::{Method, OdometryConfig, OdometryStage};
use piggyback_plugin::harness::Harness;
use piggyback_proto::recording::{Writer, WriterOptions};
use piggyback_proto::{names, pb};

fn write_recording(
    path: &std::path::Path,
    imu: &[piggyback_proto::shm::ImuSample],
    truth: &[common::Truth],
) {
    let mut w = Writer::create(path, WriterOptions::default()).unwrap();
    for (s, t) in imu.iter().zip(truth) {
        w.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s)).unwrap();
        let p = pb::Pose2D {
            t_ns: t.t_ns,
            x: t.x,
            y: t.y,
            yaw: t.yaw,
            covariance: vec![],
            frame_id: "world".into(),
        };
        w.write(names::TRUTH_ROBOT_POSE.mcap, t.t_ns, &p).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn replay_writes_tum_and_summary_and_matches_the_stage() {
    let dir = std::env::temp_dir().join(format!("piggyback-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (imu, truth) = common::synth(3.0, 40.0, 50.0, 0.3);
    let rec = dir.join("run.mcap");
    write_recording(&rec, &imu, &truth);
    assert_eq!(read_imu(&rec).unwrap(), imu);
    assert_eq!(read_truth(&rec).unwrap().len(), truth.len());

    let cfg = OdometryConfig { method: Method::Baseline, ..OdometryConfig::default() };
    let out = dir.join("out");
    let mut calls = 0;
    let summary = replay(&rec, &out, &cfg, &ReplayOptions::default(), &mut |done, total| {
        calls += 1;
        assert!(done <= total);
    })
    .unwrap();
    assert!(calls >= 1);
    assert_eq!(summary.method, "baseline");
    assert_eq!(summary.samples, imu.len() as u64);
    assert_eq!(summary.poses, imu.len() / 5);
    assert!((summary.duration_s - 42.98).abs() < 1e-9, "{}", summary.duration_s);
    assert!(summary.distance_m > 11.0 && summary.distance_m < 13.5, "{}", summary.distance_m);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert!(json["timings_ms"]["preprocess"].as_f64().unwrap() > 0.0);
    assert_eq!(json["k"], 0);

    // the online TUM is exactly what the stage publishes
    let tum = read_tum(&out.join("trajectory.tum")).unwrap();
    let mut h = Harness::new(Box::new(OdometryStage::new(cfg.clone()).unwrap())).unwrap();
    let mut stage_poses = Vec::new();
    for s in &imu {
        for p in h.imu(*s).unwrap() {
            if p.stream.name == "pose" {
                stage_poses.push(p.decode::<pb::Pose2D>().unwrap());
            }
        }
    }
    assert_eq!(tum.len(), stage_poses.len());
    for (a, b) in tum.iter().zip(&stage_poses) {
        assert_eq!(a.t_ns, b.t_ns);
        assert!((a.x - b.x).abs() < 2e-6 && (a.y - b.y).abs() < 2e-6);
    }
    // the smoothed trajectory exists and scores no worse than a metre on the truth
    let smoothed = read_tum(&out.join("trajectory_smoothed.tum")).unwrap();
    assert_eq!(smoothed.len(), tum.len());
    let gt: Vec<Pose> =
        truth.iter().map(|t| Pose { t_ns: t.t_ns, x: t.x, y: t.y, yaw: t.yaw }).collect();
    let online = evaluate(&tum, &gt, &EvalConfig::default()).unwrap();
    let smooth = evaluate(&smoothed, &gt, &EvalConfig::default()).unwrap();
    assert!(online[1].rte_metric_m < 1.0 && smooth[1].rte_metric_m < 1.0, "{online:?} {smooth:?}");

    // CSV input: same samples, same trajectory
    let csv = dir.join("run.csv");
    let mut s = String::from("t,ax,ay,az,gx,gy,gz\n");
    for x in &imu {
        s.push_str(&format!(
            "{}.{:09},{},{},{},{},{},{}\n",
            x.t_ns / 1_000_000_000,
            x.t_ns % 1_000_000_000,
            x.acc[0],
            x.acc[1],
            x.acc[2],
            x.gyr[0],
            x.gyr[1],
            x.gyr[2]
        ));
    }
    std::fs::write(&csv, s).unwrap();
    let out2 = dir.join("out-csv");
    let opts = ReplayOptions { smooth: false, loop_closure: false, ..Default::default() };
    let s2 = replay(&csv, &out2, &cfg, &opts, &mut |_, _| {}).unwrap();
    assert_eq!(s2.poses, summary.poses);
    assert_eq!(s2.loop_closure, "off");
    assert!(!out2.join("trajectory_smoothed.tum").exists());
    assert_eq!(
        std::fs::read(out2.join("trajectory.tum")).unwrap(),
        std::fs::read(out.join("trajectory.tum")).unwrap()
    );

    // bad inputs name the file
    let e = replay(&dir.join("x.bin"), &out2, &cfg, &opts, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("x.bin") && e.contains(".mcap"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
