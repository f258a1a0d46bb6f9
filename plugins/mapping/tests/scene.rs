//! A synthetic store scene, end to end: five products at known `map` positions, a forward
//! camera 0.3 m up on a robot at known poses, a depth map rendered by hand at a quarter of the
//! frame's resolution (each product a flat face square to the camera in front of a back wall),
//! detection boxes from projecting the faces by hand; then box depth, back-projection, the
//! capture pose, clustering and the map query must put every product within 2 cm of the truth.

use nalgebra::{Isometry3, Point3};
use piggyback_mapping::cluster::cluster;
use piggyback_mapping::geometry::{base_in_map, optical_in_base};
use piggyback_mapping::names::normalize;
use piggyback_mapping::{
    ClusterParams, DepthMap, GeometryError, Intrinsics, ObjectMap, Observation,
};

const FRAME: Intrinsics =
    Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };
/// Optical z of the wall behind the shelves, metres.
const WALL_M: f32 = 6.0;
/// Half width and half height of a product's face, metres.
const HALF_W: f64 = 0.06;
const HALF_H: f64 = 0.08;

fn products() -> Vec<(&'static str, Point3<f64>)> {
    vec![
        ("Oat Milk", Point3::new(4.0, 0.8, 0.45)),
        ("Cookies", Point3::new(4.0, 0.0, 0.30)),
        ("Swiss Cheese", Point3::new(4.0, -0.7, 0.55)),
        ("Coffee Beans", Point3::new(4.2, 1.6, 0.20)),
        ("Dish Soap", Point3::new(3.8, -1.5, 0.35)),
    ]
}

/// (x, y, yaw) of base_link in map: metres, radians.
const POSES: [(f64, f64, f64); 4] =
    [(0.0, 0.0, 0.0), (0.5, 0.3, 0.08), (1.0, -0.2, -0.1), (1.5, 0.1, 0.05)];

fn camera_in_map(pose: (f64, f64, f64)) -> Isometry3<f64> {
    // Forward-looking: optical z along base_link x, 0.1 m ahead of the base origin, 0.3 m up.
    base_in_map(pose.0, pose.1, pose.2) * optical_in_base(0.1, 0.0, 0.3, 0.0, 0.0)
}

/// A product seen in one capture: its face centre in the optical frame and its box in frame
/// pixels (half-open `x_min..x_max`, `y_min..y_max`: the pixels whose centres are on the face).
struct Sighting {
    name: &'static str,
    truth: Point3<f64>,
    optical: Point3<f64>,
    bbox: (u32, u32, u32, u32),
}

fn sightings(camera: &Isometry3<f64>) -> Vec<Sighting> {
    let to_optical = camera.inverse();
    let mut out = Vec::new();
    for (name, truth) in products() {
        let p = to_optical * truth;
        if p.z <= 0.5 {
            continue;
        }
        // Projected by hand: u = fx x / z + cx, v = fy y / z + cy.
        let u_lo = FRAME.fx * (p.x - HALF_W) / p.z + FRAME.cx;
        let u_hi = FRAME.fx * (p.x + HALF_W) / p.z + FRAME.cx;
        let v_lo = FRAME.fy * (p.y - HALF_H) / p.z + FRAME.cy;
        let v_hi = FRAME.fy * (p.y + HALF_H) / p.z + FRAME.cy;
        if u_lo < 0.0 || v_lo < 0.0 || u_hi > 639.0 || v_hi > 479.0 {
            continue; // not wholly in the frame
        }
        let bbox = (
            u_lo.ceil() as u32,
            v_lo.ceil() as u32,
            u_hi.floor() as u32 + 1,
            v_hi.floor() as u32 + 1,
        );
        out.push(Sighting { name, truth, optical: p, bbox });
    }
    out
}

/// The exact depth of the scene at the depth map's resolution: each face is square to the
/// camera at its centre's optical z; the nearest surface wins; the wall behind everything.
fn render(depth_k: &Intrinsics, seen: &[Sighting]) -> Result<DepthMap, GeometryError> {
    let mut data = vec![WALL_M; depth_k.width as usize * depth_k.height as usize];
    for j in 0..depth_k.height {
        for i in 0..depth_k.width {
            let k = j as usize * depth_k.width as usize + i as usize;
            for s in seen {
                let z = s.optical.z;
                let q = depth_k.back_project(f64::from(i), f64::from(j), z);
                let on_face =
                    (q.x - s.optical.x).abs() <= HALF_W && (q.y - s.optical.y).abs() <= HALF_H;
                if on_face && (z as f32) < data[k] {
                    data[k] = z as f32;
                }
            }
        }
    }
    // A few missing returns, as real depth has.
    for k in (0..data.len()).step_by(97) {
        data[k] = if k % 2 == 0 { 0.0 } else { f32::NAN };
    }
    DepthMap::new(*depth_k, data)
}

#[test]
fn five_products_are_placed_within_2_cm() {
    let depth_k = FRAME.scaled(160, 120);
    let mut observations = Vec::new();
    let mut seen_count = std::collections::BTreeMap::<&str, u32>::new();
    for (capture, &pose) in POSES.iter().enumerate() {
        let camera = camera_in_map(pose);
        let seen = sightings(&camera);
        let depth = render(&depth_k, &seen).unwrap();
        for s in &seen {
            let (x0, y0, x1, y1) = s.bbox;
            let bd = depth.box_depth(&FRAME, x0, y0, x1, y1).unwrap();
            assert!(
                (bd.z_m - s.optical.z).abs() < 1e-5,
                "{}: depth {} vs {}",
                s.name,
                bd.z_m,
                s.optical.z
            );
            let point = camera * FRAME.back_project(bd.u, bd.v, bd.z_m);
            let err = (point - s.truth).norm();
            assert!(err < 0.02, "{} from pose {pose:?}: {err} m off", s.name);

            // A loose box (20 % wider and taller each side, with wall showing around the face)
            // reads the same depth: the middle half is still on the face.
            let (pw, ph) = ((x1 - x0) / 5, (y1 - y0) / 5);
            let loose = depth
                .box_depth(&FRAME, x0.saturating_sub(pw), y0.saturating_sub(ph), x1 + pw, y1 + ph)
                .unwrap();
            assert!((loose.z_m - s.optical.z).abs() < 1e-5, "{}: loose box", s.name);

            *seen_count.entry(s.name).or_default() += 1;
            observations.push(Observation {
                name: normalize(s.name),
                point,
                capture: capture as u64,
                weight: 1.0,
            });
        }
    }
    assert_eq!(seen_count.len(), 5, "every product seen: {seen_count:?}");
    assert!(seen_count.values().all(|&n| n >= 2), "{seen_count:?}");

    let clusters = cluster(&observations, &ClusterParams::default());
    assert_eq!(clusters.len(), 5);
    let map = ObjectMap::from_clusters("store-rae-1", 42, clusters, "recorded", "recorded");
    let map = ObjectMap::from_json(&map.to_json()).unwrap();
    for (name, truth) in products() {
        let hits = map.query(name, 0.7);
        assert!(!hits.is_empty(), "{name} not found");
        let e = hits[0].1;
        assert_eq!(e.name, normalize(name));
        assert_eq!(e.observations, seen_count[name]);
        let err = (Point3::new(e.x, e.y, e.z) - truth).norm();
        assert!(err < 0.02, "{name}: map entry {err} m off");
        assert!(e.spread_m < 0.02, "{name}: spread {}", e.spread_m);
    }
    // A typo finds the right product first.
    assert_eq!(map.query("swis chese", 0.5)[0].1.name, "swiss cheese");
}

#[test]
fn image_points_of_the_scene_land_on_the_faces_or_the_wall() {
    let depth_k = FRAME.scaled(160, 120);
    let camera = camera_in_map(POSES[0]);
    let seen = sightings(&camera);
    let depth = render(&depth_k, &seen).unwrap();
    let points = depth.image_points(4);
    assert!(!points.is_empty());
    for p in &points {
        let on_wall = (p.z - f64::from(WALL_M)).abs() < 1e-5;
        let on_face = seen.iter().any(|s| {
            (p.z - s.optical.z).abs() < 1e-5
                && (p.x - s.optical.x).abs() <= HALF_W + 1e-6
                && (p.y - s.optical.y).abs() <= HALF_H + 1e-6
        });
        assert!(on_wall || on_face, "{p}");
    }
}

/// The same scene through the mapping *stage*, as the daemon hosts it: the recording's
/// camera_info (intrinsics and extrinsic), per capture its recorded names with boxes and its
/// depth, the captures with live poses 0.5 m off, then the run's end (a live map, off by the
/// pose error) and the loop-closed trajectory with the true poses (a refined map within 2 cm).
#[test]
fn the_stage_maps_live_then_refines_with_the_loop_closed_poses() {
    use piggyback_mapping::stage::MappingStage;
    use piggyback_proto::names;
    use piggyback_proto::pb;
    use piggyback_sdk::RunKind;
    use piggyback_sdk::harness::Harness;

    let stage = MappingStage::new(Default::default()).unwrap();
    let mut h = Harness::new(Box::new(stage)).unwrap();
    h.run_event("r1", RunKind::Started, 0).unwrap();
    let ext = optical_in_base(0.1, 0.0, 0.3, 0.0, 0.0);
    let info = piggyback_mapping::geometry::camera_info(1, &FRAME, Some(&ext));
    h.output(&names::CAMERA_INFO, 1, &info).unwrap();
    let depth_k = FRAME.scaled(160, 120);
    let mut truth_poses = Vec::new();
    for (k, &pose) in POSES.iter().enumerate() {
        let frame_t = 1_000_000_000 * (k as u64 + 1);
        let seen = sightings(&camera_in_map(pose));
        let depth = render(&depth_k, &seen).unwrap();
        let products = seen
            .iter()
            .map(|s| pb::ProductBox {
                name: s.name.into(),
                x_min: s.bbox.0,
                y_min: s.bbox.1,
                x_max: s.bbox.2,
                y_max: s.bbox.3,
                distance_m: 0.0,
            })
            .collect();
        let vis = pb::VisibleProducts {
            t_ns: frame_t,
            frame_seq: k as u64,
            products,
            ..Default::default()
        };
        h.output(&names::PRODUCTS_SEEN, frame_t, &vis).unwrap();
        let d = pb::DepthImage {
            t_ns: frame_t,
            frame_seq: k as u64,
            width: depth_k.width,
            height: depth_k.height,
            depth_m_f32le: depth.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            fx: depth_k.fx,
            fy: depth_k.fy,
            cx: depth_k.cx,
            cy: depth_k.cy,
            ..Default::default()
        };
        h.output(&names::DEPTH, frame_t, &d).unwrap();
        let live = pb::Pose2D {
            t_ns: frame_t,
            x: pose.0 + 0.5,
            y: pose.1,
            yaw: pose.2,
            frame_id: "odom".into(),
            ..Default::default()
        };
        let cap = pb::Capture {
            id: frame_t,
            t_ns: frame_t + 1,
            pose: Some(live),
            frame_t_ns: frame_t,
            frame_seq: k as u64,
            run_id: "r1".into(),
            ..Default::default()
        };
        assert!(h.output(&names::CAPTURE, frame_t + 1, &cap).unwrap().is_empty());
        truth_poses.push(pb::Pose2D {
            t_ns: frame_t,
            x: pose.0,
            y: pose.1,
            yaw: pose.2,
            frame_id: "map".into(),
            ..Default::default()
        });
    }
    let live = h.run_event("r1", RunKind::Docked, 9_000_000_000).unwrap();
    assert_eq!(live.len(), 1);
    let live: pb::ObjectMap = live[0].decode().unwrap();
    assert!(!live.refined);
    assert_eq!(live.frame_id, "odom");
    assert_eq!((live.captures, live.captures_mapped), (4, 4));
    assert_eq!(live.items.len(), 5);
    let refined = pb::Trajectory {
        run_id: "r1".into(),
        poses: truth_poses,
        refined: true,
        ..Default::default()
    };
    let out = h.output(&names::TRAJECTORY_REFINED, 9_100_000_000, &refined).unwrap();
    assert_eq!(out.len(), 1);
    let map: pb::ObjectMap = out[0].decode().unwrap();
    assert!(map.refined);
    assert_eq!(map.frame_id, "map");
    for (name, truth) in products() {
        let e = map.items.iter().find(|i| i.name == normalize(name)).unwrap();
        let err = (Point3::new(e.x, e.y, e.z) - truth).norm();
        assert!(err < 0.02, "{name}: refined map entry {err} m off");
        assert!(!e.captures.is_empty());
        assert_eq!(e.name_source, "recorded:/camera/products");
        assert_eq!(e.depth_source, "recorded:/camera/depth");
        // the live map was placed by the live poses: about 0.5 m off
        let l = live.items.iter().find(|i| i.name == e.name).unwrap();
        let off = (Point3::new(l.x, l.y, l.z) - truth).norm();
        assert!(off > 0.3, "{name}: live entry only {off} m off");
    }
    // a refinement that found the camera 0.1 rad left of its extrinsic, and each heading 0.1 rad
    // right of where the map says (what the two trade): the products are placed with both
    let turned: Vec<pb::Pose2D> =
        refined.poses.iter().map(|p| pb::Pose2D { yaw: p.yaw - 0.1, ..p.clone() }).collect();
    for (camera_yaw_rad, within) in [(0.1, true), (0.0, false)] {
        let t = pb::Trajectory { poses: turned.clone(), camera_yaw_rad, ..refined.clone() };
        let out = h.output(&names::TRAJECTORY_REFINED, 9_200_000_000, &t).unwrap();
        let map: pb::ObjectMap = out[0].decode().unwrap();
        for (name, truth) in products() {
            let e = map.items.iter().find(|i| i.name == normalize(name)).unwrap();
            let err = (Point3::new(e.x, e.y, e.z) - truth).norm();
            assert_eq!(err < 0.02, within, "{name}: camera yaw {camera_yaw_rad}: {err} m off");
        }
    }
}

/// A namer whose answers come late (the perception stage let an outage go): the stage publishes the
/// run's map again once they are in.
#[test]
fn late_answers_after_the_run_end_republish_the_map() {
    use piggyback_mapping::config::MappingConfig;
    use piggyback_mapping::perception::{
        Answer, CaptureInput, NamedItem, Namer, Provenance, RecordedDepth,
    };
    use piggyback_mapping::stage::MappingStage;
    use piggyback_proto::names;
    use piggyback_proto::pb;
    use piggyback_sdk::RunKind;
    use piggyback_sdk::harness::Harness;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    struct Late {
        open: Arc<AtomicBool>,
        asked: Vec<u64>,
    }
    impl Namer for Late {
        fn source(&self) -> String {
            "late".into()
        }
        fn submit(&mut self, batch: &[CaptureInput<'_>]) {
            self.asked.extend(batch.iter().map(|c| c.capture.id));
        }
        fn poll(&mut self) -> Vec<Answer<Vec<NamedItem>>> {
            if !self.open.load(Ordering::SeqCst) {
                return Vec::new();
            }
            self.asked
                .drain(..)
                .map(|capture| Answer {
                    capture,
                    result: Ok(vec![NamedItem {
                        name: "Oat Milk".into(),
                        bbox: Some([300, 220, 340, 260]),
                    }]),
                    provenance: Provenance { provider: "late".into(), detail: String::new() },
                })
                .collect()
        }
        fn pending(&self) -> usize {
            if self.open.load(Ordering::SeqCst) { 0 } else { self.asked.len() }
        }
    }
    let open = Arc::new(AtomicBool::new(false));
    let cfg = MappingConfig::default();
    let stage = MappingStage::with_providers(
        cfg,
        Box::new(Late { open: open.clone(), asked: Vec::new() }),
        Box::new(RecordedDepth::default()),
    );
    let mut h = Harness::new(Box::new(stage)).unwrap();
    h.run_event("r1", RunKind::Started, 0).unwrap();
    let ext = optical_in_base(0.1, 0.0, 0.3, 0.0, 0.0);
    let info = piggyback_mapping::geometry::camera_info(1, &FRAME, Some(&ext));
    h.output(&names::CAMERA_INFO, 1, &info).unwrap();
    for k in 0..3u64 {
        let frame_t = 1_000_000_000 * (k + 1);
        let depth_k = FRAME.scaled(160, 120);
        let d = pb::DepthImage {
            t_ns: frame_t,
            frame_seq: k,
            width: 160,
            height: 120,
            depth_m_f32le: (0..160 * 120).flat_map(|_| 2.0f32.to_le_bytes()).collect(),
            fx: depth_k.fx,
            fy: depth_k.fy,
            cx: depth_k.cx,
            cy: depth_k.cy,
            ..Default::default()
        };
        h.output(&names::DEPTH, frame_t, &d).unwrap();
        let cap = pb::Capture {
            id: frame_t,
            pose: Some(pb::Pose2D { t_ns: frame_t, x: 0.01 * k as f64, ..Default::default() }),
            frame_t_ns: frame_t,
            run_id: "r1".into(),
            ..Default::default()
        };
        h.output(&names::CAPTURE, frame_t + 1, &cap).unwrap();
    }
    let end = h.run_event("r1", RunKind::Ended, 5_000_000_000).unwrap();
    let m: pb::ObjectMap = end[0].decode().unwrap();
    assert!(m.items.is_empty(), "no names yet: {m:?}");
    assert_eq!(m.captures_mapped, 0);
    // the uplink is back: the next event takes the answers and publishes the map again
    open.store(true, Ordering::SeqCst);
    let again = h.output(&names::CAMERA_INFO, 6_000_000_000, &info).unwrap();
    assert_eq!(again.len(), 1);
    let m: pb::ObjectMap = again[0].decode().unwrap();
    assert_eq!(m.captures_mapped, 3);
    assert_eq!(m.items.len(), 1);
    assert_eq!(m.items[0].name, "oat milk");
    assert_eq!(m.items[0].name_source, "late");
    // nothing more to say
    assert!(h.output(&names::CAMERA_INFO, 7_000_000_000, &info).unwrap().is_empty());
}
