//! The odometry through the SDK's replay engine on a synthetic recording and on the same data
//! as CSV: the same poses, to the bit, as the stage driven through the harness.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use piggyback_proto::geometry::Pose;
use piggyback_proto::{names, pb};
use piggyback_rae_odometry::config::{Method, OdometryConfig};
use piggyback_rae_odometry::replay::run_odometry;
use piggyback_rae_odometry::stage::OdometryStage;
use piggyback_recording::{Writer, WriterOptions};
use piggyback_sdk::RunKind;
use piggyback_sdk::harness::Harness;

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
            yaw_rate_bias: None,
        };
        w.write(names::TRUTH_ROBOT_POSE.mcap, t.t_ns, &p).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn the_replay_engine_gives_the_harness_poses_bit_for_bit_from_mcap_and_csv() {
    let dir = tempfile::tempdir().unwrap();
    let (imu, truth) = common::synth(3.0, 40.0, 50.0, 0.3);
    let rec = dir.path().join("run.mcap");
    write_recording(&rec, &imu, &truth);
    let (read, report) = piggyback_sdk::input::read_imu(&rec).unwrap();
    assert_eq!(read, imu);
    assert_eq!(report.imu.accepted, imu.len() as u64);
    assert_eq!(piggyback_recording::read_truth(&rec).unwrap().len(), truth.len());

    let cfg = OdometryConfig { method: Method::Baseline, ..OdometryConfig::default() };
    let mut calls = 0;
    let run = run_odometry(&rec, &cfg, "r1", &mut |_| calls += 1).unwrap();
    assert!(calls >= 1);
    assert_eq!(run.poses.len(), imu.len() / 5);
    assert_eq!(run.output.input.imu.accepted, imu.len() as u64);

    // exactly what the stage publishes under the harness
    let mut h = Harness::new(Box::new(OdometryStage::new(cfg.clone()).unwrap())).unwrap();
    h.run_event("r1", RunKind::Started, imu[0].t_ns).unwrap();
    let mut stage_poses = Vec::new();
    for s in &imu {
        for p in h.imu(*s).unwrap() {
            if p.stream.name == "pose" {
                stage_poses.push(Pose::from(&p.decode::<pb::Pose2D>().unwrap()));
            }
        }
    }
    assert_eq!(run.poses, stage_poses);

    // the smoothed trajectory exists and stays within a metre of the truth, like the online one
    let smoothed = run.smoothed.clone().unwrap();
    assert_eq!(smoothed.len(), run.poses.len());
    let rms = |poses: &[Pose]| {
        let e: Vec<f64> = poses
            .iter()
            .filter_map(|p| {
                truth.iter().find(|t| t.t_ns == p.t_ns).map(|t| (p.x - t.x).hypot(p.y - t.y))
            })
            .collect();
        (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
    };
    assert!(
        rms(&run.poses) < 1.0 && rms(&smoothed) < 1.0,
        "{} {}",
        rms(&run.poses),
        rms(&smoothed)
    );

    // CSV input: same samples, same poses to the bit
    let csv = dir.path().join("run.csv");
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
    let run2 = run_odometry(&csv, &cfg, "r1", &mut |_| {}).unwrap();
    assert_eq!(run2.poses, run.poses);

    // bad inputs name the file
    let e = run_odometry(&dir.path().join("x.bin"), &cfg, "r1", &mut |_| {}).unwrap_err();
    let e = piggyback_sdk::error_chain(&e);
    assert!(e.contains("x.bin") && e.contains(".mcap"), "{e}");
}
