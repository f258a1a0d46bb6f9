//! `dataset::export` on synthetic recordings with truth: the manifest format, array sizes,
//! inputs equal to the stage's windows, targets in the estimated HACF, splits.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use std::collections::BTreeMap;

use nalgebra::Vector3;
use piggyback_proto::split::Split;
use piggyback_proto::{names, pb};
use piggyback_rae_odometry::dataset::{DatasetError, ExportConfig, export, split_of, windows_of};
use piggyback_rae_odometry::hacf::{PreprocessConfig, Preprocessor};
use piggyback_rae_odometry::window::WindowBuffer;
use piggyback_recording::{Writer, WriterOptions};

fn write_run(
    path: &std::path::Path,
    yaw0: f64,
    meta: Option<(&str, &str)>,
    phone: bool,
) -> (Vec<piggyback_proto::shm::ImuSample>, Vec<common::Truth>) {
    let (imu, truth) = common::synth_with(yaw0, 3.0, 30.0, 50.0, 0.3);
    let mut w = Writer::create(path, WriterOptions::default()).unwrap();
    if let Some((k, v)) = meta {
        let mut m = BTreeMap::new();
        m.insert(k.to_string(), v.to_string());
        w.write_metadata("piggyback.sim", m).unwrap();
    }
    for (s, t) in imu.iter().zip(&truth) {
        w.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s)).unwrap();
        let pose = pb::Pose2D { t_ns: t.t_ns, x: t.x, y: t.y, yaw: t.yaw, ..Default::default() };
        w.write(names::TRUTH_ROBOT_POSE.mcap, t.t_ns, &pose).unwrap();
        if phone {
            let q = common::phone_orientation(t.yaw);
            let p3 = pb::Pose3D {
                t_ns: t.t_ns,
                position: Some(pb::Vector3 { x: t.x, y: t.y, z: 0.1 }),
                orientation: Some(pb::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
                frame_id: "world".into(),
                child_frame_id: "phone".into(),
            };
            w.write(names::TRUTH_PHONE_POSE.mcap, t.t_ns, &p3).unwrap();
        }
    }
    w.finish().unwrap();
    (imu, truth)
}

fn f32s(path: &std::path::Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn export_writes_the_documented_format() {
    let dir = std::env::temp_dir().join(format!("piggyback-dataset-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let a = dir.join("a.mcap");
    let b = dir.join("b.mcap");
    let c = dir.join("c.mcap");
    let (imu_a, truth_a) =
        write_run(&a, 0.0, Some(("seed", &((1u64 << 56) | 7).to_string())), true);
    // the robot leaves the dock at world yaw 1.2: the HACF differs from world by 1.2 rad
    let (_, truth_b) = write_run(&b, 1.2, Some(("split", "test")), true);
    write_run(&c, 0.0, None, false);
    assert_eq!(split_of(&a, None).unwrap(), Split::Val);
    assert_eq!(split_of(&b, Some(Split::Train)).unwrap(), Split::Test);
    assert!(matches!(split_of(&c, None), Err(DatasetError::NoSplit(_))));

    let out = dir.join("windows");
    let cfg = ExportConfig { split: Some(Split::Train), ..ExportConfig::default() };
    let m = export(&[a.clone(), b.clone(), c.clone()], &out, &cfg, &mut |_, _| {}).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(json["format"], "piggyback-windows");
    assert_eq!(json["version"], 1);
    assert_eq!(json["window"], 64);
    assert_eq!(
        json["channels"],
        serde_json::json!(["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"])
    );
    assert_eq!(json["frame"], "hacf");
    assert_eq!(json["sample_rate_hz"], 50.0);
    let keys: Vec<&str> = json["runs"][0].as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(keys.len(), 8, "{keys:?}");
    for k in ["name", "source", "split", "windows", "inputs", "targets", "yaw", "t_end_ns"] {
        assert!(keys.contains(&k), "{k}");
    }
    assert_eq!(json["runs"][0]["split"], "val");
    assert_eq!(json["runs"][1]["split"], "test");
    assert_eq!(json["runs"][2]["split"], "train");
    assert_eq!(json["runs"][0]["inputs"], "a.inputs.f32");

    for run in &m.runs {
        let n = run.windows;
        assert!(n > 100, "{n}");
        assert_eq!(f32s(&out.join(&run.inputs)).len(), n * 6 * 64);
        assert_eq!(f32s(&out.join(&run.targets)).len(), n * 2);
        assert_eq!(f32s(&out.join(&run.yaw)).len(), n);
        let times: Vec<u64> = std::fs::read(out.join(run.t_end_ns.as_ref().unwrap()))
            .unwrap()
            .chunks(8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        assert_eq!(times.len(), n);
        assert!(times.windows(2).all(|w| w[1] > w[0]));
    }
    // each window's time is its newest sample's, as the export computed it
    let times = std::fs::read(out.join("a.t_end_ns.u64")).unwrap();
    let expected = windows_of(&a, &cfg).unwrap().t_end_ns;
    assert_eq!(times.len(), 8 * expected.len());
    assert!(times.chunks(8).map(|b| u64::from_le_bytes(b.try_into().unwrap())).eq(expected));

    // inputs are exactly the stage's windows: the same Preprocessor and WindowBuffer
    let inputs = f32s(&out.join("a.inputs.f32"));
    let w = windows_of(&a, &cfg).unwrap();
    let mut pre = Preprocessor::new(PreprocessConfig::default()).unwrap();
    let mut buf = WindowBuffer::new(50.0, 2.5);
    let mut first = None;
    for s in &imu_a {
        let h = pre.push(s.t_ns, Vector3::from(s.acc), Vector3::from(s.gyr)).unwrap();
        buf.push(h);
        if h.t_ns == w.t_end_ns[0] {
            first = Some(buf.window());
            break;
        }
    }
    let first = first.unwrap();
    let flat: Vec<f32> = first.0.iter().flatten().copied().collect();
    assert_eq!(&inputs[..6 * 64], &flat[..]);
    // channel 2 (acc_z) is gravity in the HACF
    assert!((inputs[2 * 64] - 9.81).abs() < 0.05);

    // targets: |v| = 0.3 m/s while driving; direction = robot heading in the estimated HACF,
    // which for run b is the world heading minus 1.2 rad
    for (name, path, yaw0, truth) in [("a", &a, 0.0f64, &truth_a), ("b", &b, 1.2, &truth_b)] {
        let t = f32s(&out.join(format!("{name}.targets.f32")));
        let yaw = f32s(&out.join(format!("{name}.yaw.f32")));
        let ends = windows_of(path, &cfg).unwrap().t_end_ns;
        let n = yaw.len();
        assert_eq!(ends.len(), n);
        let mut checked = 0;
        for i in 0..n {
            let (vx, vy) = (t[2 * i] as f64, t[2 * i + 1] as f64);
            let speed = (vx * vx + vy * vy).sqrt();
            if i * 10 > 6 * 50 {
                // driving: the target points along the estimated HACF heading of the phone
                assert!((speed - 0.3).abs() < 0.01, "{name} {i} {speed}");
                let dir = vy.atan2(vx);
                // mean heading over the window lags the end heading by about half a window
                let lag = piggyback_proto::geometry::wrap_angle(yaw[i] as f64 - dir);
                assert!(lag > 0.0 && lag < 0.25, "{name} {i} lag {lag}");
                // and that heading is the world heading less the start yaw: the offset between
                // world and HACF is yaw0 (a target left in world axes would be off by 1.2 rad)
                let world = truth.iter().find(|p| p.t_ns == ends[i]).unwrap().yaw;
                let off = piggyback_proto::geometry::wrap_angle(world - yaw0 - dir);
                assert!(
                    off > -0.05 && off < 0.3,
                    "{name} {i}: world {world} - yaw0 {yaw0} - dir {dir} = {off}"
                );
                checked += 1;
            }
        }
        assert!(checked > 100);
    }

    // duplicate stems and missing truth are refused by name
    let e = export(&[a.clone(), a.clone()], &out, &cfg, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("a.mcap") && e.contains("stem"), "{e}");
    let notruth = dir.join("nt.mcap");
    let mut wr = Writer::create(&notruth, WriterOptions::default()).unwrap();
    for s in &imu_a[..100] {
        wr.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s)).unwrap();
    }
    wr.finish().unwrap();
    let e = export(&[notruth], &out, &cfg, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("nt.mcap") && e.contains("truth"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
