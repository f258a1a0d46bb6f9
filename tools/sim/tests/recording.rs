//! The recording itself: bit-for-bit determinism, every stream present at its rate, and the
//! camera side channels (depth, product boxes) consistent with the true poses and intrinsics.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::collections::BTreeMap;

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::Reader;
use piggyback_sim::cli::{SimulateArgs, run, run_batch, run_one};
use piggyback_sim::sim::CameraConfig;
use piggyback_sim::{SimConfig, store};

fn short(seed: u64) -> SimConfig {
    let mut c = SimConfig::new(store::builtin("small-shop").unwrap(), seed);
    c.minutes = Some(1.0);
    c.camera = CameraConfig {
        fps: 10,
        long_side_px: 160,
        jpeg_quality: 70,
        depth_every: 2,
        depth_downsample: 4,
    };
    c
}

#[test]
fn same_seed_same_bytes_other_seed_other_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) =
        (dir.path().join("a.mcap"), dir.path().join("b.mcap"), dir.path().join("c.mcap"));
    run_one(&short(3), &a, &mut |_| {}).unwrap();
    run_one(&short(3), &b, &mut |_| {}).unwrap();
    run_one(&short(4), &c, &mut |_| {}).unwrap();
    let (ba, bb, bc) =
        (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), std::fs::read(&c).unwrap());
    assert!(ba == bb, "same seed must give identical files");
    assert!(ba != bc);
}

#[test]
fn streams_rates_and_camera_consistency() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.mcap");
    let cfg = short(8);
    let summary = run_one(&cfg, &p, &mut |_| {}).unwrap();
    let r = Reader::open(&p).unwrap();
    assert!(r.is_complete());
    let meta = r.metadata().unwrap();
    let sim = &meta["piggyback.sim"];
    let params: serde_json::Value = serde_json::from_str(&sim["params"]).unwrap();
    assert_eq!(params["seed"], 8);
    assert!(params["imu"]["acc"]["noise_density"].as_f64().unwrap() > 0.0);
    let mut by_topic: BTreeMap<String, Vec<piggyback_recording::RecordedMessage>> = BTreeMap::new();
    for m in r.messages().unwrap() {
        let m = m.unwrap();
        by_topic.entry(m.topic.to_string()).or_default().push(m);
    }
    let n = |t: &str| by_topic.get(t).map_or(0, Vec::len);
    let dur = summary.duration_s;
    assert!((dur - 60.0).abs() < 10.0, "duration {dur}");
    // IMU at 50 Hz minus rare drops; truth at 50 Hz; frames at 10 Hz.
    assert!((n(names::IMU.mcap) as f64 / dur - 50.0).abs() < 0.5, "{}", n(names::IMU.mcap));
    assert!((n(names::TRUTH_ROBOT_POSE.mcap) as f64 / dur - 50.0).abs() < 0.1);
    assert_eq!(n(names::TRUTH_PHONE_POSE.mcap), n(names::TRUTH_ROBOT_POSE.mcap));
    assert_eq!(n(names::foxglove::TRUTH_POSE), n(names::TRUTH_ROBOT_POSE.mcap));
    assert!((n(names::FRAME.mcap) as f64 / dur - 10.0).abs() < 0.1);
    assert_eq!(n(names::CAMERA_INFO.mcap), n(names::FRAME.mcap));
    assert_eq!(n(names::PRODUCTS_SEEN.mcap), n(names::FRAME.mcap));
    assert_eq!(n(names::DEPTH.mcap), n(names::FRAME.mcap).div_ceil(2));
    assert_eq!(n(names::TRUTH_DOCK.mcap), 1);
    assert_eq!(n(names::TRUTH_PRODUCTS.mcap), 1);

    // IMU: strictly increasing timestamps, seq gaps only for drops.
    let imu: Vec<pb::ImuSample> =
        by_topic[names::IMU.mcap].iter().map(|m| m.decode(r.path()).unwrap()).collect();
    for w in imu.windows(2) {
        assert!(w[1].t_ns > w[0].t_ns);
        assert!(w[1].seq > w[0].seq && w[1].seq - w[0].seq <= 3);
        let dt = (w[1].t_ns - w[0].t_ns) as f64 * 1e-9 / (w[1].seq - w[0].seq) as f64;
        assert!((dt - 0.02).abs() < 0.003, "{dt}");
    }
    // Truth starts at the world origin (the dock) and ends near it.
    let poses: Vec<pb::Pose2D> = by_topic[names::TRUTH_ROBOT_POSE.mcap]
        .iter()
        .map(|m| m.decode(r.path()).unwrap())
        .collect();
    assert!(poses[0].x.abs() < 1e-6 && poses[0].y.abs() < 1e-6 && poses[0].yaw.abs() < 1e-6);
    let last = poses.last().unwrap();
    assert!(last.x.hypot(last.y) < 0.05, "ends {:.3}, {:.3} from the dock", last.x, last.y);
    assert!(
        poses.iter().map(|p| p.x.hypot(p.y)).fold(0.0, f64::max) > 1.0,
        "the robot should leave the dock"
    );

    // Camera: project each listed product's centre with the true phone pose; it should fall in
    // (or next to) its box, and the depth map should agree with the product's optical depth.
    let products: pb::ProductList =
        by_topic[names::TRUTH_PRODUCTS.mcap][0].decode(r.path()).unwrap();
    let pos_of: BTreeMap<&str, Vector3<f64>> = products
        .products
        .iter()
        .map(|p| {
            let v = p.position.as_ref().unwrap();
            (p.name.as_str(), Vector3::new(v.x, v.y, v.z))
        })
        .collect();
    let normal_of: BTreeMap<&str, Vector3<f64>> = products
        .products
        .iter()
        .map(|p| {
            let v = p.face_normal.as_ref().unwrap();
            (p.name.as_str(), Vector3::new(v.x, v.y, v.z))
        })
        .collect();
    let phone: Vec<pb::Pose3D> = by_topic[names::TRUTH_PHONE_POSE.mcap]
        .iter()
        .map(|m| m.decode(r.path()).unwrap())
        .collect();
    let info: pb::CameraInfo = by_topic[names::CAMERA_INFO.mcap][0].decode(r.path()).unwrap();
    let seen: Vec<pb::VisibleProducts> =
        by_topic[names::PRODUCTS_SEEN.mcap].iter().map(|m| m.decode(r.path()).unwrap()).collect();
    let depth: BTreeMap<u64, pb::DepthImage> = by_topic[names::DEPTH.mcap]
        .iter()
        .map(|m| {
            let d: pb::DepthImage = m.decode(r.path()).unwrap();
            (d.frame_seq, d)
        })
        .collect();
    let orientation = params["mount"]["orientation"].as_str().unwrap().to_string();
    let cam_in_phone = match orientation.as_str() {
        "portrait" => piggyback_sim::kinematics::PhoneOrientation::Portrait,
        "landscape-left" => piggyback_sim::kinematics::PhoneOrientation::LandscapeLeft,
        _ => piggyback_sim::kinematics::PhoneOrientation::LandscapeRight,
    }
    .camera();
    assert!(params["t0_ns"].as_u64().unwrap() >= 1_767_225_600_000_000_000);
    let (mut boxes, mut inside, mut depth_ok, mut depth_n) = (0, 0, 0, 0);
    for vp in &seen {
        // Truth poses are on the true clock; frames on the phone clock (ppm apart): match by
        // true time, which the frame index gives exactly (frames every 0.1 s of true time).
        let k = ((vp.frame_seq + 1) * 5) as usize - 1;
        let Some(ph) = phone.get(k) else { continue };
        let q = ph.orientation.as_ref().unwrap();
        let rot = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z))
            .to_rotation_matrix()
            * cam_in_phone;
        let pp = ph.position.as_ref().unwrap();
        let cpos = Vector3::new(pp.x, pp.y, pp.z);
        for b in &vp.products {
            boxes += 1;
            let c = rot.inverse() * (pos_of[b.name.as_str()] - cpos);
            assert!(c.z > 0.0, "{} behind the camera", b.name);
            let u = info.fx * c.x / c.z + info.cx;
            let v = info.fy * c.y / c.z + info.cy;
            let m = 3.0;
            if u >= f64::from(b.x_min) - m
                && u <= f64::from(b.x_max) + m
                && v >= f64::from(b.y_min) - m
                && v <= f64::from(b.y_max) + m
            {
                inside += 1;
            }
            assert!((b.distance_m - c.norm()).abs() < 1e-6);
            if let Some(d) = depth.get(&vp.frame_seq) {
                let du = (d.fx * c.x / c.z + d.cx).round();
                let dv = (d.fy * c.y / c.z + d.cy).round();
                if du >= 0.0 && dv >= 0.0 && (du as u32) < d.width && (dv as u32) < d.height {
                    let idx = (dv as usize * d.width as usize + du as usize) * 4;
                    let z = f32::from_le_bytes(d.depth_m_f32le[idx..idx + 4].try_into().unwrap());
                    depth_n += 1;
                    // The product sits on the face: depth at its centre equals its optical z
                    // unless something nearer covers that pixel.
                    // The ray of that depth pixel meets the product's face plane at optical
                    // depth `zp`; the map must say the same unless something nearer covers it.
                    let n = rot.inverse() * normal_of[b.name.as_str()];
                    let ray = Vector3::new((du - d.cx) / d.fx, (dv - d.cy) / d.fy, 1.0);
                    let zp = c.dot(&n) / ray.dot(&n);
                    if (f64::from(z) - zp).abs() < 0.01 {
                        depth_ok += 1;
                    }
                }
            }
        }
    }
    assert!(boxes > 20, "only {boxes} product boxes in a minute");
    assert!(
        inside as f64 >= 0.9 * boxes as f64,
        "{inside} of {boxes} product centres project into their boxes"
    );
    assert!(depth_ok as f64 >= 0.85 * depth_n as f64, "{depth_ok} of {depth_n} depths agree");
}

#[test]
fn cli_single_run_with_plot_and_batch() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = SimulateArgs::defaults();
    a.store = Some("l-shape".into());
    a.seed = 2;
    a.minutes = Some(0.5);
    a.fps = 0;
    a.output = Some(dir.path().join("one.mcap"));
    a.plot = Some(dir.path().join("one.png"));
    run(&a).unwrap();
    let img = image::open(dir.path().join("one.png")).unwrap();
    assert!(img.width() > 500 && img.height() > 300);
    assert!(Reader::open(dir.path().join("one.mcap")).unwrap().is_complete());

    let mut b = SimulateArgs::defaults();
    b.batch = true;
    b.count = 3;
    b.minutes = Some(0.4);
    b.fps = 0;
    b.jobs = Some(2);
    b.split = piggyback_proto::split::Split::Val;
    b.out_dir = Some(dir.path().join("val"));
    let entries = run_batch(&b).unwrap();
    assert_eq!(entries.len(), 3);
    for (i, e) in entries.iter().enumerate() {
        assert_eq!(e.index, i as u64);
        assert_eq!(
            piggyback_proto::split::seed_split(e.seed),
            Some(piggyback_proto::split::Split::Val)
        );
        assert!(dir.path().join("val").join(&e.file).exists());
    }
    assert!(dir.path().join("val/manifest.json").exists());

    // Errors name what is wrong.
    let mut bad = SimulateArgs::defaults();
    bad.store = Some("no-such-store".into());
    bad.output = Some(dir.path().join("x.mcap"));
    let e = run(&bad).unwrap_err().to_string();
    assert!(e.contains("no-such-store") && e.contains("small-shop"), "{e}");
}

/// `--perception realistic` changes what the models would answer — the names and boxes, the
/// depth — and nothing else: the IMU, the truth and the pictures are the ideal run's, byte for
/// byte; the drawn perception is in the metadata.
#[test]
fn realistic_perception_changes_only_the_names_and_the_depth() {
    let dir = tempfile::tempdir().unwrap();
    let (ideal, real) = (dir.path().join("ideal.mcap"), dir.path().join("real.mcap"));
    run_one(&short(6), &ideal, &mut |_| {}).unwrap();
    let mut cfg = short(6);
    cfg.perception = piggyback_sim::perceive::PerceptionSpec::Realistic;
    run_one(&cfg, &real, &mut |_| {}).unwrap();
    let topic = |p: &std::path::Path, t: &str| -> Vec<Vec<u8>> {
        let r = Reader::open(p).unwrap();
        r.messages()
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| &*m.topic == t)
            .map(|m| m.data)
            .collect()
    };
    for t in
        [names::IMU.mcap, names::FRAME.mcap, names::TRUTH_ROBOT_POSE.mcap, names::CAMERA_INFO.mcap]
    {
        assert!(topic(&ideal, t) == topic(&real, t), "{t} differs");
    }
    for t in [names::PRODUCTS_SEEN.mcap, names::DEPTH.mcap] {
        let (a, b) = (topic(&ideal, t), topic(&real, t));
        assert_eq!(a.len(), b.len(), "{t}: one message per frame, as ideal");
        assert!(a != b, "{t} is the truth");
    }
    let r = Reader::open(&real).unwrap();
    let params: serde_json::Value =
        serde_json::from_str(&r.metadata().unwrap()["piggyback.sim"]["params"]).unwrap();
    let miss = params["perception"]["miss"].as_f64().unwrap();
    assert!((0.05..0.25).contains(&miss), "{params}");
    let r = Reader::open(&ideal).unwrap();
    let params: serde_json::Value =
        serde_json::from_str(&r.metadata().unwrap()["piggyback.sim"]["params"]).unwrap();
    assert!(params.get("perception").is_none(), "ideal runs' metadata stays as it was");
}
