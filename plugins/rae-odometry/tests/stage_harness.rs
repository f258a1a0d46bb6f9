//! The odometry stage driven through the SDK's test harness: cadence, messages, trajectory,
//! accuracy of the baseline on a synthetic run, and the RAE wiring with an in-memory model.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use piggyback_proto::{names, pb};
use piggyback_rae_odometry::config::{Method, OdometryConfig};
use piggyback_rae_odometry::core::OdometryCore;
use piggyback_rae_odometry::network::{VelocityNet, toy};
use piggyback_rae_odometry::rae::{EnsembleConfig, Rae};
use piggyback_rae_odometry::stage::OdometryStage;
use piggyback_sdk::RunKind;
use piggyback_sdk::harness::Harness;

fn run(
    stage: OdometryStage,
    imu: &[piggyback_proto::shm::ImuSample],
) -> (Vec<pb::Pose2D>, Vec<pb::Velocity2D>, pb::Trajectory) {
    let mut h = Harness::new(Box::new(stage)).unwrap();
    h.run_event("r1", RunKind::Started, imu[0].t_ns).unwrap();
    let (mut poses, mut vels) = (Vec::new(), Vec::new());
    for s in imu {
        for p in h.imu(*s).unwrap() {
            match p.stream.name {
                "pose" => poses.push(p.decode::<pb::Pose2D>().unwrap()),
                "velocity" => vels.push(p.decode::<pb::Velocity2D>().unwrap()),
                other => panic!("unexpected stream {other}"),
            }
        }
    }
    let end = h.run_event("r1", RunKind::Docked, imu[imu.len() - 1].t_ns).unwrap();
    assert_eq!(end.len(), 2, "the trajectory and the smoothed trajectory");
    assert_eq!(end[0].stream.name, names::TRAJECTORY.name);
    assert_eq!(end[1].stream.name, names::TRAJECTORY_SMOOTHED.name);
    (poses, vels, end[0].decode::<pb::Trajectory>().unwrap())
}

#[test]
fn baseline_stage_publishes_at_10_hz_and_tracks_the_synthetic_run() {
    let (imu, truth) = common::synth(3.0, 60.0, 50.0, 0.3);
    let cfg = OdometryConfig { method: Method::Baseline, ..OdometryConfig::default() };
    let stage = OdometryStage::new(cfg).unwrap();
    let (poses, vels, traj) = run(stage, &imu);
    assert_eq!(poses.len(), imu.len() / 5);
    assert_eq!(vels.len(), poses.len(), "the baseline fuses a velocity at every stride");
    assert_eq!(traj.run_id, "r1");
    assert!(!traj.refined);
    assert_eq!(traj.poses, poses);
    // 10 Hz: consecutive poses 100 ms apart
    assert_eq!(poses[1].t_ns - poses[0].t_ns, 100_000_000);
    assert_eq!(poses[0].covariance.len(), 9);
    assert_eq!(vels[0].covariance.len(), 4);
    assert_eq!(poses[0].frame_id, "odom", "REP-105: live odometry is in odom");
    // the heading is the gyro's: matches the truth closely; the position within a metre
    let last = poses.last().unwrap();
    let tr = truth.iter().find(|t| t.t_ns == last.t_ns).unwrap();
    let dyaw = piggyback_proto::geometry::wrap_angle(last.yaw - tr.yaw);
    assert!(dyaw.abs() < 0.05, "yaw error {dyaw}");
    let err = ((last.x - tr.x).powi(2) + (last.y - tr.y).powi(2)).sqrt();
    assert!(err < 1.0, "final position error {err} m after 18 m");
    // at rest at the start: VQF needs rest_min_t = 1.5 s to report rest, so the baseline
    // drifts at its nominal speed until then (at most 0.45 m), then stands still
    let (a, b) = (&poses[22], &poses[29]); // 2.3 s and 3.0 s: rest reported, still docked
    assert!(a.x.abs() < 0.6, "{a:?}");
    assert!(((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt() < 0.02, "{a:?} {b:?}");
}

#[test]
fn rae_stage_runs_the_ensemble_and_rejects_configs_by_field() {
    let (imu, _) = common::synth(2.0, 10.0, 50.0, 0.3);
    let bytes = toy::equivariant(0.5, 0.0, 0.0, 0.0);
    let ens = EnsembleConfig::with_k(5);
    let rae = Rae::new(VelocityNet::from_bytes(&bytes, 5).unwrap(), &ens).unwrap();
    let cfg = OdometryConfig { ensemble: ens, ..OdometryConfig::default() };
    let core = OdometryCore::with_rae(cfg, rae).unwrap();
    assert_eq!(core.k(), 5);
    assert_eq!(core.method(), Method::Rae);
    let (poses, vels, traj) = run(OdometryStage::from_core(core), &imu);
    assert_eq!(poses.len(), imu.len() / 5);
    // the first window is full after 64 samples: the 12 strides before are predict-only
    assert_eq!(vels.len(), poses.len() - 12);
    assert_eq!(traj.poses.len(), poses.len());
    assert!(vels.iter().all(|v| v.vx.is_finite() && v.vy.is_finite()));

    // TOML: documented fields parse, unknown ones and bad values are refused by name
    let t: toml::Table = toml::from_str("method = \"baseline\"\nstride = 10\n[ensemble]\nk = 5\nfunction = \"mean\"\n[baseline]\nspeed_mps = 0.5\n").unwrap();
    let s = OdometryStage::from_toml(&t, None).unwrap();
    assert_eq!(s.core().method(), Method::Baseline);
    let t: toml::Table = toml::from_str("strid = 10").unwrap();
    let e = OdometryStage::from_toml(&t, None).err().unwrap().to_string();
    assert!(e.contains("strid"), "{e}");
    let t: toml::Table = toml::from_str("window = 32").unwrap();
    let e = OdometryStage::from_toml(&t, None).err().unwrap().to_string();
    assert!(e.contains("window = 32"), "{e}");
    let t: toml::Table = toml::from_str("model = \"no-such-model.onnx\"").unwrap();
    let e = OdometryStage::from_toml(&t, Some(std::path::Path::new("cfgdir")))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cfgdir/no-such-model.onnx"), "{e}");
    // no model and method = rae: the baseline
    let s = OdometryStage::from_toml(&toml::Table::new(), None).unwrap();
    assert_eq!(s.core().method(), Method::Baseline);
}
