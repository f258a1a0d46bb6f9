//! Products as landmarks of the pose graph (issue 25): a synthetic store — 14 lanes of 10 m,
//! 1 m apart, 20 products on four lines between them — driven in 10 minutes with a heading
//! drift growing to 15° (the synthetic run of `tests/synthetic.rs`), a forward camera seeing
//! the products within 3 m and ±70° of its heading once a second, exact to 1 cm. One product
//! is stocked twice (one name, two places); one box is named as another product 4 m away.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

mod common;

use piggyback_loop_closure::landmarks::{LandmarkConfig, Sighting, associate};
use piggyback_loop_closure::{Decision, LoopClosureConfig, refine, refine_with};
use piggyback_proto::pb;

/// (name, x, y): 5 products on each of 4 lines; "oat milk" twice.
fn products() -> Vec<(String, f64, f64)> {
    let mut v = Vec::new();
    for (l, y) in [-0.6, 3.5, 7.5, 11.5].into_iter().enumerate() {
        for k in 0..5 {
            v.push((format!("product {}", 5 * l + k), 1.0 + 2.0 * k as f64, y));
        }
    }
    v[2].0 = "oat milk".into(); // (5, -0.6)
    v[13].0 = "oat milk".into(); // (7, 7.5)
    v
}

const ROWS: usize = 14;
const DRIFT_DEG: f64 = 15.0;

/// The drift model's heading walk over the run (the loop closure's default: 1°/min).
fn heading_rw(t: &[(f64, f64, f64, f64)]) -> f64 {
    (1.0f64 / 60.0 * t.last().unwrap().0.sqrt()).to_radians()
}

/// The sightings of the true path ([`common::sightings`]), with the index of the true product
/// of each; the box of product 6 in the first capture after 40 s that sees it is named
/// "product 4".
fn sightings(truth: &[(f64, f64, f64, f64)]) -> (Vec<Sighting>, Vec<usize>) {
    let (mut out, truth_of) = common::sightings(truth, &products());
    if let Some(k) = (0..out.len()).find(|&k| out[k].capture >= 400 && truth_of[k] == 6) {
        out[k].name = "product 4".into();
    }
    (out, truth_of)
}

/// Landmarks on, their σ those of these sightings (1 cm), their depth metric.
fn cfg() -> LoopClosureConfig {
    LoopClosureConfig {
        landmarks: LandmarkConfig {
            enabled: true,
            bearing_sigma_deg: 0.5,
            range_sigma_rel: 0.01,
            range_sigma_min_m: 0.01,
            depth_scale_sigma: 0.0,
            ..LandmarkConfig::default()
        },
        ..LoopClosureConfig::default()
    }
}

fn similarity(a: &str, b: &str) -> f64 {
    piggyback_mapping::names::similarity(a, b)
}

#[test]
fn each_landmark_is_one_product_and_a_product_stocked_twice_stays_two() {
    let t = common::truth(ROWS, 10.0);
    let est = common::to_pb(&common::drifted(&t, DRIFT_DEG), 1e-3);
    let (s, truth_of) = sightings(&t);
    let lms = associate(&s, &est, &cfg().landmarks, heading_rw(&t), &similarity);
    let wrong = (0..s.len()).find(|&k| truth_of[k] == 6 && s[k].name == "product 4").unwrap();
    for l in &lms {
        let owners: std::collections::BTreeSet<usize> =
            l.sightings.iter().map(|&k| truth_of[k]).collect();
        assert_eq!(owners.len(), 1, "{} ties sightings of products {owners:?}", l.name);
        let mut caps: Vec<u64> = l.sightings.iter().map(|&k| s[k].capture).collect();
        caps.dedup();
        assert_eq!(caps.len(), l.sightings.len(), "two boxes of one capture in {}", l.name);
        assert!(!l.sightings.contains(&wrong), "the wrongly named box joined {}", l.name);
    }
    // the two "oat milk" stay apart (on the odometry, the drift may still split a product's
    // sightings in two; refine_with associates again on the corrected path)
    let oat: std::collections::BTreeSet<usize> =
        lms.iter().filter(|l| l.name == "oat milk").map(|l| truth_of[l.sightings[0]]).collect();
    assert_eq!(oat.len(), 2, "{lms:#?}");
}

#[test]
fn landmarks_and_the_dock_recover_a_heading_drift_to_centimetres() {
    let t = common::truth(ROWS, 10.0);
    let truth = common::to_pb(&t, 1e-3);
    let est = common::to_pb(&common::drifted(&t, DRIFT_DEG), 1e-3);
    let (s, truth_of) = sightings(&t);
    let (open, _) = common::errors(&est, &truth);
    let dock_only = refine(&est, &LoopClosureConfig::default()).unwrap();
    let (dock, _) = common::errors(&dock_only.poses, &truth);
    let r = refine_with(&est, &s, &cfg()).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    println!(
        "open {open:.3} m, dock {dock:.3} m, landmarks + dock {rms:.4} m (max {max:.4}), {:?}",
        r.report
    );
    assert_eq!(r.report.verdict.decision, Decision::Closed);
    let seen: std::collections::BTreeSet<usize> = truth_of.iter().copied().collect();
    assert_eq!(r.report.landmarks, seen.len(), "one landmark per product seen: {:?}", r.landmarks);
    assert_eq!(r.report.landmark_outliers, 0);
    // measured: RMS 0.039 m, max 0.060 m, with the speed scale as a state (the dock alone
    // 0.042 m on this pure heading drift, which the dock suits best; open 0.94 m)
    assert!(rms < 0.05 && max < 0.08, "RMS {rms} m, max {max} m");
    let c = r.report.calibration.expect("estimated");
    assert!((c.speed_scale - 1.0).abs() < 3.0 * c.speed_scale_sigma.max(1e-3), "{c:?}");
    // the camera's yaw is not a state by default (see landmarks.rs)
    assert!(c.camera_yaw_rad == 0.0 && c.camera_yaw_sigma_rad == 0.0, "{c:?}");
    assert!(rms < open / 10.0 && rms < dock * 1.1, "{rms} m: open {open} m, dock {dock} m");
    // every landmark where its product is
    let prods = products();
    for (name, p, _) in &r.landmarks {
        let d = prods
            .iter()
            .enumerate()
            .filter(|(i, q)| q.0 == *name && truth_of.contains(i))
            .map(|(_, q)| (q.1 - p[0]).hypot(q.2 - p[1]))
            .fold(f64::INFINITY, f64::min);
        assert!(d < 0.08, "{name} placed {d} m off");
    }
}

/// The odometry's distances 15 % short (a per-run speed scale of the network) and the camera
/// yawed 2° left of its extrinsic, beside the heading drift: the graph estimates both and the
/// path is recovered as without them; with both states off (σ 0) it is not.
#[test]
fn landmarks_estimate_the_speed_scale_and_the_camera_yaw() {
    const SHORT: f64 = 0.85;
    const CAMERA_YAW_DEG: f64 = 2.0;
    let t = common::truth(ROWS, 10.0);
    let truth = common::to_pb(&t, 1e-3);
    let d = common::drifted(&t, DRIFT_DEG);
    let (x0, y0) = (d[0].1, d[0].2);
    let scaled: Vec<_> = d
        .iter()
        .map(|&(t, x, y, yaw)| (t, x0 + SHORT * (x - x0), y0 + SHORT * (y - y0), yaw))
        .collect();
    let est = common::to_pb(&scaled, 1e-3);
    // the camera looks 2° left of where it is thought to: a product appears 2° to the right
    let (s, _) = sightings(&t);
    let r_cam = nalgebra::Rotation2::new(-CAMERA_YAW_DEG.to_radians());
    let s: Vec<Sighting> =
        s.into_iter().map(|x| Sighting { point: r_cam * x.point, ..x }).collect();
    let mut with = cfg();
    with.landmarks.camera_yaw_sigma_deg = 2.0;
    let r = refine_with(&est, &s, &with).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    let c = r.report.calibration.expect("estimated");
    println!("with the states: {rms:.4} m (max {max:.4}), {c:?}");
    let mut off = cfg();
    off.landmarks.speed_scale_sigma = 0.0;
    off.landmarks.camera_yaw_sigma_deg = 0.0;
    let plain = refine_with(&est, &s, &off).unwrap();
    let (rms_off, _) = common::errors(&plain.poses, &truth);
    println!("without: {rms_off:.4} m, {:?}", plain.report.calibration);
    assert!(plain.report.calibration.is_none());
    assert!((c.speed_scale - 1.0 / SHORT).abs() < 0.01, "{c:?}");
    assert!(c.speed_scale_sigma > 0.0 && c.speed_scale_sigma < 0.01, "{c:?}");
    assert!((c.camera_yaw_rad.to_degrees() - CAMERA_YAW_DEG).abs() < 0.3, "{c:?}");
    assert!(c.camera_yaw_sigma_rad > 0.0, "{c:?}");
    assert!(rms < 0.06 && max < 0.12, "RMS {rms} m, max {max} m");
    assert!(rms < rms_off / 2.0, "{rms} m with the states, {rms_off} m without");
    // with the depth's scale unknown too, the landmarks measure only the ratio of the two
    // scales; the priors share it (σ 0.2 and 0.1: most of it goes to the speed)
    let mut both = with.clone();
    both.landmarks.depth_scale_sigma = 0.1;
    let r = refine_with(&est, &s, &both).unwrap();
    let c = r.report.calibration.expect("estimated");
    println!("with the depth's scale: {c:?}");
    assert!((c.speed_scale / c.depth_scale - 1.0 / SHORT).abs() < 0.01, "{c:?}");
    assert!(c.speed_scale > 1.1 && c.depth_scale < 1.0, "{c:?}");
    assert!(c.depth_scale_sigma > 0.0);
}

#[test]
fn landmarks_alone_correct_a_run_that_did_not_come_back() {
    let t = common::truth(ROWS, 10.0);
    // the run stops at the end of its last lane, 13 m from the dock: no dock return to test
    let end = t.iter().position(|p| p.2 > 12.99 && p.1 < 0.01).unwrap();
    let t = &t[..end];
    let truth = common::to_pb(t, 1e-3);
    let est = common::to_pb(&common::drifted(t, DRIFT_DEG), 1e-3);
    let (s, _) = sightings(t);
    let (open, _) = common::errors(&est, &truth);
    let r = refine_with(&est, &s, &cfg()).unwrap();
    let (rms, _) = common::errors(&r.poses, &truth);
    println!("open {open:.3} m, landmarks alone {rms:.4} m, {:?}", r.report);
    assert_eq!(r.report.verdict.decision, Decision::NotClosed);
    assert!(r.report.applied() && r.report.landmarks >= 18, "{:?}", r.report);
    assert!(rms < open / 4.0, "landmarks alone {rms} m against {open} m open");
    // without landmarks the run is handed back as it was
    let plain = refine(&est, &LoopClosureConfig::default()).unwrap();
    assert!(!plain.report.applied());
}

/// A run the segmenter says did not end docked (`ended`): even back at its start, no dock
/// constraint is tested or applied; the landmarks alone correct it.
#[test]
fn a_run_that_ended_away_is_corrected_by_the_landmarks_alone() {
    let t = common::truth(ROWS, 10.0);
    let truth = common::to_pb(&t, 1e-3);
    let est = common::to_pb(&common::drifted(&t, DRIFT_DEG), 1e-3);
    let (s, _) = sightings(&t);
    let r = piggyback_loop_closure::refine_away(&est, &s, &cfg(), "ended").unwrap();
    assert_eq!(r.report.verdict.decision, Decision::NotClosed);
    assert!(r.report.verdict.tests.is_empty() && r.report.dock_residual.is_none());
    assert!(r.report.verdict.reason.contains("ended"), "{}", r.report.verdict.reason);
    assert!(r.report.applied() && r.report.landmarks >= 18, "{:?}", r.report);
    let (open, _) = common::errors(&est, &truth);
    let (rms, _) = common::errors(&r.poses, &truth);
    assert!(rms < open / 4.0, "landmarks alone {rms} m against {open} m open");
    let plain = piggyback_loop_closure::refine_away(&est, &[], &cfg(), "ended").unwrap();
    assert!(!plain.report.applied());
    assert_eq!(plain.poses, est);
}

#[test]
fn a_pb_pose_without_covariance_still_associates() {
    let t = common::truth(2, 5.0);
    let mut est: Vec<pb::Pose2D> = common::to_pb(&t, 1e-3);
    for p in &mut est {
        p.covariance.clear();
    }
    let (s, _) = sightings(&t);
    let lms = associate(&s, &est, &cfg().landmarks, heading_rw(&t), &similarity);
    assert!(!lms.is_empty());
}

/// The live solve ([`piggyback_loop_closure::live`]) on the synthetic run, fed as the stage is:
/// a capture at every 10th pose (the sightings' captures are pose indices) with the odometry's
/// pose at its frame, with its covariance as the captures carry it.
fn live_solutions() -> Vec<piggyback_loop_closure::live::LiveSolution> {
    let t = common::truth(ROWS, 10.0);
    let est = common::to_pb(&common::drifted(&t, DRIFT_DEG), 1e-3);
    let (s, _) = sightings(&t);
    let mut cfg = cfg();
    cfg.landmarks.live_every_captures = 10;
    let mut run = piggyback_loop_closure::live::LiveRun::new("live", 0);
    let mut out = Vec::new();
    for k in (0..est.len()).step_by(10) {
        let seen: Vec<Sighting> = s.iter().filter(|x| x.capture == k as u64).cloned().collect();
        run.on_capture(est[k].t_ns, Some(&est[k]), seen, &cfg);
        while let Some(sol) = run.solve(&cfg).unwrap() {
            out.push(sol);
        }
    }
    out
}

#[test]
fn the_live_solve_corrects_the_run_while_it_drives() {
    let t = common::truth(ROWS, 10.0);
    let truth = common::to_pb(&t, 1e-3);
    let est = common::to_pb(&common::drifted(&t, DRIFT_DEG), 1e-3);
    let at = |t_ns: u64| est.iter().position(|p| p.t_ns == t_ns).unwrap();
    let live = live_solutions();
    // 600 captures; a tenth of the run at least between solves: far fewer solves than captures
    assert!((5..=30).contains(&live.len()), "{} live solves", live.len());
    let mut last_t = 0;
    for sol in &live {
        assert!(sol.t_ns > last_t);
        last_t = sol.t_ns;
        let p = &sol.trajectory.poses;
        assert_eq!(p.last().unwrap().t_ns, sol.t_ns);
        assert!(!sol.trajectory.refined);
        assert!(p.iter().all(|p| p.frame_id == "map"));
        // map → odom takes the odometry's pose at the solve onto the corrected one
        let (o, c, m) = (&est[at(sol.t_ns)], p.last().unwrap(), &sol.map_odom);
        let (sn, cs) = m.yaw.sin_cos();
        assert!((m.x + cs * o.x - sn * o.y - c.x).abs() < 1e-9, "{m:?}");
        assert!((m.y + sn * o.x + cs * o.y - c.y).abs() < 1e-9, "{m:?}");
        // every solve at least as good as the odometry at the captures so far
        let idx: Vec<usize> = p.iter().map(|q| at(q.t_ns)).collect();
        let pick = |v: &[pb::Pose2D]| idx.iter().map(|&i| v[i].clone()).collect::<Vec<_>>();
        let (open, _) = common::errors(&pick(&est), &pick(&truth));
        let (rms, _) = common::errors(p, &pick(&truth));
        assert!(
            rms <= open * 1.05 + 0.01,
            "at {} captures: live {rms:.3} m, open {open:.3} m",
            p.len()
        );
    }
    // the last covers most of the run and corrects it about as the end solve does
    let p = &live.last().unwrap().trajectory.poses;
    let idx: Vec<usize> = p.iter().map(|q| at(q.t_ns)).collect();
    assert!(*idx.last().unwrap() > est.len() * 3 / 4, "{idx:?}");
    let pick = |v: &[pb::Pose2D]| idx.iter().map(|&i| v[i].clone()).collect::<Vec<_>>();
    let (open, _) = common::errors(&pick(&est), &pick(&truth));
    let (rms, _) = common::errors(p, &pick(&truth));
    println!(
        "live: {} solves, the last at {} captures: open {open:.3} m, live {rms:.4} m",
        live.len(),
        p.len()
    );
    assert!(rms < open / 4.0, "live {rms} m against {open} m open");
}
