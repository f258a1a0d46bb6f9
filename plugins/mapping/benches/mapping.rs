//! Mapping a 15-minute run's captures, on one core: the mapping stage fed what the daemon feeds
//! it — per capture the recorded names with boxes and the recorded depth (80×60, the
//! simulator's default), the capture itself — then the run's end (the live map) and the
//! loop-closed trajectory (every capture re-posed, the refined map). Issue target: under 5 s.
//!
//! The run: 0.3 m/s for 15 min with a capture every metre (270 captures) along 40 m lanes 3 m
//! apart, the camera looking left at a shelf face 1.5 m away with a product every 0.25 m: each
//! capture names about 7 products with their boxes, each product is seen about twice.
//!
//! Run: `cargo bench -p piggyback-mapping --bench mapping` (release). Prints a table; no
//! assertions. Best of 3 trials.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

use std::time::Instant;

use piggyback_mapping::geometry::optical_in_base;
use piggyback_mapping::stage::MappingStage;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::RunKind;
use piggyback_sdk::harness::Harness;

const TRIALS: usize = 3;
const W: u32 = 320;
const H: u32 = 240;
const DEPTH_K: u32 = 4;

struct Input {
    info: pb::CameraInfo,
    frames: Vec<(pb::VisibleProducts, pb::DepthImage, pb::Capture)>,
    refined: pb::Trajectory,
}

fn input() -> Input {
    // the camera looks left of the robot at a shelf face 1.5 m away (a flat face: its depth is
    // 1.5 m across the image)
    let ext = optical_in_base(0.1, 0.0, 0.3, std::f64::consts::FRAC_PI_2, 0.0);
    let f = 250.0;
    let (cx, cy) = (f64::from(W) / 2.0 - 0.5, f64::from(H) / 2.0 - 0.5);
    let frame = piggyback_mapping::Intrinsics { width: W, height: H, fx: f, fy: f, cx, cy };
    let info = piggyback_mapping::geometry::camera_info(0, &frame, Some(&ext));
    let (dw, dh) = (W / DEPTH_K, H / DEPTH_K);
    let depth: Vec<u8> = (0..dw * dh).flat_map(|_| 1.5f32.to_le_bytes()).collect();
    let mut frames = Vec::new();
    let mut poses = Vec::new();
    let n = (15.0 * 60.0 * 0.3) as u64; // one capture per metre
    const LANE_M: u64 = 40;
    for k in 0..n {
        let t_ns = 1_000_000_000 + k * 3_333_333_333;
        // lanes along x, 3 m apart, driven east then west; the shelf is on the robot's left
        let lane = k / LANE_M;
        let along = (k % LANE_M) as f64;
        let east = lane.is_multiple_of(2);
        let (x, yaw) =
            if east { (along, 0.0) } else { (LANE_M as f64 - along, std::f64::consts::PI) };
        let y = lane as f64 * 3.0;
        let pose = pb::Pose2D { t_ns, x, y, yaw, frame_id: "odom".into(), ..Default::default() };
        // products every 0.25 m along the shelf, 0.3 m up (at the camera's height: v = cy)
        let mut products = Vec::new();
        for j in 0..=(4 * LANE_M) {
            let px = j as f64 * 0.25;
            // the image's right is +x looking north (east-bound), −x looking south
            let dx = if east { px - x } else { x - px };
            let u = cx + f * dx / 1.5;
            if !(15.0..f64::from(W) - 15.0).contains(&u) {
                continue;
            }
            let u = u as u32;
            products.push(pb::ProductBox {
                name: format!("product {lane}-{j} 500g"),
                x_min: u - 12,
                y_min: cy as u32 - 12,
                x_max: u + 12,
                y_max: cy as u32 + 12,
                distance_m: 1.5,
            });
        }
        frames.push((
            pb::VisibleProducts { t_ns, frame_seq: k, products, ..Default::default() },
            pb::DepthImage {
                t_ns,
                frame_seq: k,
                width: dw,
                height: dh,
                depth_m_f32le: depth.clone(),
                fx: f / f64::from(DEPTH_K),
                fy: f / f64::from(DEPTH_K),
                cx: (cx + 0.5) / f64::from(DEPTH_K) - 0.5,
                cy: (cy + 0.5) / f64::from(DEPTH_K) - 0.5,
                ..Default::default()
            },
            pb::Capture {
                id: t_ns,
                t_ns: t_ns + 1,
                pose: Some(pose.clone()),
                frame_t_ns: t_ns,
                frame_seq: k,
                run_id: "bench".into(),
                ..Default::default()
            },
        ));
        poses.push(pb::Pose2D { y: pose.y + 0.2, frame_id: "map".into(), ..pose });
    }
    let refined =
        pb::Trajectory { run_id: "bench".into(), poses, refined: true, ..Default::default() };
    Input { info, frames, refined }
}

fn main() {
    let input = input();
    println!(
        "| captures | observations | items (live map) | items (refined map) | best s (all of it) |"
    );
    println!("|---:|---:|---:|---:|---:|");
    let mut best = f64::INFINITY;
    let mut items = (0, 0);
    for _ in 0..TRIALS {
        let mut h = Harness::new(Box::new(MappingStage::new(Default::default()).unwrap())).unwrap();
        let t0 = Instant::now();
        h.run_event("bench", RunKind::Started, 0).unwrap();
        h.output(&names::CAMERA_INFO, 0, &input.info).unwrap();
        for (vis, depth, cap) in &input.frames {
            h.output(&names::PRODUCTS_SEEN, vis.t_ns, vis).unwrap();
            h.output(&names::DEPTH, depth.t_ns, depth).unwrap();
            h.output(&names::CAPTURE, cap.t_ns, cap).unwrap();
        }
        let end = input.frames.last().unwrap().2.t_ns + 1;
        let live = h.run_event("bench", RunKind::Docked, end).unwrap();
        let refined = h.output(&names::TRAJECTORY_REFINED, end + 1, &input.refined).unwrap();
        best = best.min(t0.elapsed().as_secs_f64());
        let count = |p: &[piggyback_sdk::stage::Published]| {
            p.last().map_or(0, |m| m.decode::<pb::ObjectMap>().unwrap().items.len())
        };
        items = (count(&live), count(&refined));
    }
    let obs: usize = input.frames.iter().map(|f| f.0.products.len()).sum();
    println!("| {} | {obs} | {} | {} | {best:.3} |", input.frames.len(), items.0, items.1);
}
