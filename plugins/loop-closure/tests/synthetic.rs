//! Both methods on a synthetic run with a known heading drift, on a run that already closes,
//! and for determinism.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

mod common;

use piggyback_loop_closure::{LoopClosureConfig, Method, PoseGraphConfig, refine};
use piggyback_proto::pb;

fn drift_case() -> (Vec<pb::Pose2D>, Vec<pb::Pose2D>) {
    let t = common::truth(14, 10.0);
    let truth = common::to_pb(&t, 1e-3);
    let est = common::to_pb(&common::drifted(&t, 15.0), 1e-3);
    (truth, est)
}

fn cfg(method: Method) -> LoopClosureConfig {
    LoopClosureConfig { method, ..LoopClosureConfig::default() }
}

#[test]
fn the_synthetic_run_is_what_it_says() {
    let (truth, est) = drift_case();
    let dur = (truth.last().unwrap().t_ns - truth[0].t_ns) as f64 * 1e-9;
    assert!((570.0..600.0).contains(&dur), "{dur} s");
    let (a, b) = (&truth[0], truth.last().unwrap());
    assert!((a.x - b.x).hypot(a.y - b.y) < 1e-9 && (a.yaw - b.yaw).abs() < 1e-9);
    let (rms, max) = common::errors(&est, &truth);
    let e = est.last().unwrap();
    println!(
        "input: {} poses, gap {:.3} m, RMS {rms:.3} m, max {max:.3} m",
        est.len(),
        e.x.hypot(e.y)
    );
    assert!(e.x.hypot(e.y) > 1.0);
}

/// With the defaults (the dock position at σ 3 m: a docking manoeuvre's odometry is not trusted
/// to centimetres; the heading walk from the drift model, 0.41°/√s over these 10 minutes) the
/// drift is recovered to centimetres — measured RMS 0.04 m from 0.94 m, yaw RMS 0.36°; with the
/// earlier defaults (σ 5 cm, 1°/√s), which this pure heading drift suits, to 1.3 cm.
#[test]
fn pose_graph_recovers_a_heading_drift_to_centimetres() {
    let (truth, est) = drift_case();
    let r = refine(&est, &cfg(Method::PoseGraph)).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    let yaw = common::yaw_rms_deg(&r.poses, &truth);
    println!("pose-graph (defaults): RMS {rms:.4} m, max {max:.4} m, yaw RMS {yaw:.3}°");
    assert!(rms < 0.08 && yaw < 0.7, "RMS {rms} m, yaw RMS {yaw}°");
    let mut c = cfg(Method::PoseGraph);
    c.pose_graph.dock_sigma_m = 0.05;
    c.pose_graph.yaw_rw_deg_per_sqrt_s = 1.0;
    let r = refine(&est, &c).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    let yaw = common::yaw_rms_deg(&r.poses, &truth);
    println!(
        "pose-graph (σ 5 cm, 1°/√s): {:?}\n  RMS {rms:.4} m, max {max:.4} m, yaw RMS {yaw:.3}°",
        r.report
    );
    assert!(rms < 0.05, "RMS {rms}");
    assert!(r.report.gap_after_m < 0.05, "{:?}", r.report);
    assert_eq!(r.poses.len(), est.len());
    assert!(
        r.poses.iter().zip(&est).all(|(a, b)| a.t_ns == b.t_ns && a.covariance == b.covariance)
    );
}

#[test]
fn pose_graph_without_the_dock_heading_still_closes() {
    let (truth, est) = drift_case();
    let mut c = cfg(Method::PoseGraph);
    c.pose_graph =
        PoseGraphConfig { dock_yaw: false, dock_sigma_m: 0.05, ..PoseGraphConfig::default() };
    let r = refine(&est, &c).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    println!("pose-graph, no dock heading: {:?}\n  RMS {rms:.4} m, max {max:.4} m", r.report);
    assert!(r.report.gap_after_m < 0.05, "{:?}", r.report);
}

/// The paper's loss closes the gap but, on a pure heading drift, with a translation ramp
/// rather than a rotation: its regulariser penalises the end heading correction and nothing
/// in it asks the heading to close, so on this path the refined poses are *further* from the
/// truth than the input. Measured (f32, defaults): gap 2.040 → 0.044 m, RMS 0.937 → 1.661 m,
/// yaw RMS 8.7° → 8.85°. With our heading-closure term (`yaw_closure_weight = 10`): gap
/// 0.006 m, RMS 0.209 m, yaw RMS 1.2°.
#[test]
fn mlp_closes_the_gap_but_not_a_heading_drift() {
    let (truth, est) = drift_case();
    let (rms_in, _) = common::errors(&est, &truth);
    let r = refine(&est, &cfg(Method::Mlp)).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    let yaw = common::yaw_rms_deg(&r.poses, &truth);
    println!(
        "mlp (paper's loss): {:?}\n  RMS {rms:.4} m (input {rms_in:.4}), max {max:.4} m, yaw RMS {yaw:.3}°",
        r.report
    );
    assert!(r.report.gap_after_m < 0.1, "{:?}", r.report);
    assert!(rms < 2.0, "RMS {rms} (measured 1.66)");
    let mut c = cfg(Method::Mlp);
    c.mlp.yaw_closure_weight = 10.0;
    let ry = refine(&est, &c).unwrap();
    let (rms_y, max_y) = common::errors(&ry.poses, &truth);
    let yaw_y = common::yaw_rms_deg(&ry.poses, &truth);
    println!(
        "mlp + yaw closure (w = 10): {:?}\n  RMS {rms_y:.4} m, max {max_y:.4} m, yaw RMS {yaw_y:.3}°",
        ry.report
    );
    assert!(ry.report.gap_after_m < 0.1, "{:?}", ry.report);
    assert!(rms_y < 0.3 && rms_y < rms_in, "RMS {rms_y} (measured 0.209)");
    assert!(yaw_y < 2.0, "yaw RMS {yaw_y}° (measured 1.2)");
}

#[test]
fn a_closed_run_is_left_nearly_unchanged() {
    let t = common::truth(14, 10.0);
    let moved = |a: &[pb::Pose2D], b: &[pb::Pose2D]| {
        a.iter().zip(b).map(|(a, b)| (a.x - b.x).hypot(a.y - b.y)).fold(0.0f64, f64::max)
    };
    // exactly closed: nothing to do
    let exact = common::to_pb(&t, 1e-3);
    // a 0.1° drift: a gap of 1.4 cm
    let near = common::to_pb(&common::drifted(&t, 0.1), 1e-3);
    for method in [Method::Mlp, Method::PoseGraph] {
        let r = refine(&exact, &cfg(method)).unwrap();
        let m = moved(&r.poses, &exact);
        println!("{}: exactly closed run moved at most {m:.2e} m", method.as_str());
        assert!(m < 1e-3, "{}: {m}", method.as_str());
        let r = refine(&near, &cfg(method)).unwrap();
        let m = moved(&r.poses, &near);
        println!("{}: nearly closed run moved at most {m:.4} m; {:?}", method.as_str(), r.report);
        assert!(m < 0.02, "{}: {m}", method.as_str());
    }
}

#[test]
fn same_input_same_bits() {
    let (_, est) = drift_case();
    for method in [Method::Mlp, Method::PoseGraph] {
        let a = refine(&est, &cfg(method)).unwrap();
        let b = refine(&est, &cfg(method)).unwrap();
        let bits = |p: &[pb::Pose2D]| -> Vec<[u64; 3]> {
            p.iter().map(|q| [q.x.to_bits(), q.y.to_bits(), q.yaw.to_bits()]).collect()
        };
        assert_eq!(bits(&a.poses), bits(&b.poses), "{}", method.as_str());
        assert_eq!(a.report.final_loss.to_bits(), b.report.final_loss.to_bits());
    }
}

/// The MLP's settings against the drift case (a measurement behind the numbers in the docs,
/// not a check): `cargo test --release -p piggyback-loop-closure --test synthetic -- --ignored
/// --nocapture`.
#[test]
#[ignore = "a measurement: run in release with --ignored --nocapture"]
fn mlp_sweep() {
    let (truth, est) = drift_case();
    let (rms_in, _) = common::errors(&est, &truth);
    println!(
        "input RMS {rms_in:.3} m, gap {:.3} m",
        est.last().unwrap().x.hypot(est.last().unwrap().y)
    );
    println!("| epochs | lr | rate_hz | yaw w | gap after, m | RMS, m | max, m | yaw RMS, ° | s |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (epochs, lr, rate_hz, w) in [
        (100, 0.01, 2.0, 0.0),
        (100, 0.01, 10.0, 0.0),
        (100, 0.01, 0.5, 0.0),
        (300, 0.01, 2.0, 0.0),
        (1000, 0.01, 2.0, 0.0),
        (100, 0.03, 2.0, 0.0),
        (100, 0.01, 2.0, 1.0),
        (100, 0.01, 2.0, 10.0),
        (1000, 0.01, 2.0, 10.0),
    ] {
        let mut c = cfg(Method::Mlp);
        c.mlp.epochs = epochs;
        c.mlp.lr = lr;
        c.mlp.rate_hz = rate_hz;
        c.mlp.yaw_closure_weight = w;
        let r = refine(&est, &c).unwrap();
        let (rms, max) = common::errors(&r.poses, &truth);
        let yaw = common::yaw_rms_deg(&r.poses, &truth);
        println!(
            "| {epochs} | {lr} | {rate_hz} | {w} | {:.3} | {rms:.3} | {max:.3} | {yaw:.2} | {:.2} |",
            r.report.gap_after_m, r.report.elapsed_s
        );
    }
}

/// The drift case's truth with `extra` appended at its end: each `(dx, dyaw)` a straight of
/// `dx` m along the current heading or a turn in place by `dyaw` rad, at the common speeds.
fn ending(extra: &[(f64, f64)], drift_deg: f64, q: f64) -> (Vec<pb::Pose2D>, Vec<pb::Pose2D>) {
    let mut t = common::truth(14, 10.0);
    for &(dx, dyaw) in extra {
        let &(t0, x0, y0, yaw0) = t.last().unwrap();
        let steps = ((dx.abs() / 0.03).max(dyaw.abs() / 0.157)).ceil().max(1.0) as usize;
        for k in 1..=steps {
            let u = k as f64 / steps as f64;
            t.push((
                t0 + k as f64 / common::RATE_HZ,
                x0 + u * dx * yaw0.cos(),
                y0 + u * dx * yaw0.sin(),
                yaw0 + u * dyaw,
            ));
        }
    }
    (common::to_pb(&t, q), common::to_pb(&common::drifted(&t, drift_deg), q))
}

/// Largest distance between two trajectories' poses, m.
fn moved(a: &[pb::Pose2D], b: &[pb::Pose2D]) -> f64 {
    a.iter().zip(b).map(|(a, b)| (a.x - b.x).hypot(a.y - b.y)).fold(0.0f64, f64::max)
}

/// Heading error after the best constant offset (as the eval scores it), RMS and max, degrees.
fn heading_error_deg(est: &[pb::Pose2D], truth: &[pb::Pose2D]) -> (f64, f64) {
    use piggyback_proto::geometry::wrap_angle;
    let d: Vec<f64> = est.iter().zip(truth).map(|(a, b)| wrap_angle(a.yaw - b.yaw)).collect();
    let (s, c) = d.iter().fold((0.0, 0.0), |(s, c), e| (s + e.sin(), c + e.cos()));
    let mean = s.atan2(c);
    let e: Vec<f64> = d.iter().map(|e| wrap_angle(e - mean).to_degrees()).collect();
    let rms = (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt();
    (rms, e.iter().fold(0.0f64, |m, v| m.max(v.abs())))
}

/// The robot turned round on the spot at the end (it ends at rest where it started, facing
/// the other way): nothing applied, by either method, and the report says why.
#[test]
fn a_run_that_ends_180_degrees_off_keeps_its_open_trajectory() {
    let (_, est) = ending(&[(0.0, std::f64::consts::PI)], 5.0, 1e-3);
    for method in [Method::PoseGraph, Method::Mlp] {
        let r = refine(&est, &cfg(method)).unwrap();
        println!("{}: {}", method.as_str(), r.report.verdict.reason);
        assert!(!r.report.applied(), "{:?}", r.report.verdict);
        assert!(moved(&r.poses, &est) < 0.01);
        let heading = &r.report.verdict.tests[1];
        assert!(!heading.passed && heading.value.abs().to_degrees() > 170.0, "{heading:?}");
        assert!(
            r.report.verdict.reason.contains("heading test: -175.0° off"),
            "{}",
            r.report.verdict.reason
        );
        assert!(r.report.verdict.reason.contains("not applied"));
    }
}

/// Parked 1.5 m from the dock: facing another way (90°), nothing is applied; facing the way
/// it left, the position test tells it from seated only where the odometry of a docking is
/// known better than the offset (here `position_sigma_m = 0.2`; the default 1.5 m cannot:
/// the held-out runs' docking manoeuvres are estimated up to 1.3 m off).
#[test]
fn a_run_parked_1_5_m_from_the_dock_is_not_closed() {
    use std::f64::consts::FRAC_PI_2 as Q;
    let (_, turned) = ending(&[(0.0, -Q), (1.5, 0.0)], 5.0, 1e-4);
    let (_, same_way) = ending(&[(0.0, -Q), (1.5, 0.0), (0.0, Q)], 5.0, 1e-4);
    let mut known = cfg(Method::PoseGraph);
    known.dock_test.position_sigma_m = 0.2;
    known.dock_test.position_sigma_per_m = 0.0;
    for (est, c) in [(&turned, cfg(Method::PoseGraph)), (&same_way, known)] {
        let r = refine(est, &c).unwrap();
        println!("{}", r.report.verdict.reason);
        assert!(!r.report.applied(), "{:?}", r.report.verdict);
        assert!(moved(&r.poses, est) < 0.01);
    }
}

/// Seated with a 2° docking error (the end heading 2° off the start's) and a 15° drift: closed,
/// the heading error (after the best constant offset, as the eval scores it) under 1°.
#[test]
fn a_seated_run_with_a_2_degree_docking_error_is_closed() {
    let (truth, est) = ending(&[(0.0, 2f64.to_radians())], 15.0, 1e-3);
    let (before, _) = heading_error_deg(&est, &truth);
    let r = refine(&est, &cfg(Method::PoseGraph)).unwrap();
    let (rms, max) = heading_error_deg(&r.poses, &truth);
    println!(
        "pose-graph: {} — heading error RMS {before:.2}° → {rms:.2}°, max {max:.2}°",
        r.report.verdict.reason
    );
    assert_eq!(r.report.verdict.decision, piggyback_loop_closure::Decision::Closed);
    assert!(rms < 1.0 && max < 1.0, "RMS {rms}°, max {max}°");
}

/// The robust loss alone (the dock tests off): a dock heading 180° off its start is one wrong
/// constraint; under the default Cauchy loss it is down-weighted and the run is barely bent,
/// without one (least squares) the whole run is turned.
#[test]
fn the_robust_loss_keeps_a_wrong_constraint_from_bending_the_run() {
    let (truth, est) = ending(&[(0.0, std::f64::consts::PI)], 5.0, 1e-3);
    let (open, _) = heading_error_deg(&est, &truth);
    let mut c = cfg(Method::PoseGraph);
    c.dock_test.enabled = false;
    let robust = refine(&est, &c).unwrap();
    c.pose_graph.robust = piggyback_loop_closure::Robust::None;
    let plain = refine(&est, &c).unwrap();
    let (with, _) = heading_error_deg(&robust.poses, &truth);
    let (without, _) = heading_error_deg(&plain.poses, &truth);
    println!(
        "heading RMS: open {open:.2}°, Cauchy {with:.2}° (dock weight {:?}), least squares {without:.2}°",
        robust.report.dock_residual
    );
    assert!(with < open + 2.0, "{with}° against {open}° open");
    assert!(without > open + 10.0, "{without}°");
    let (_, _, w) = robust.report.dock_residual.unwrap();
    assert!(w < 0.1 && robust.report.down_weighted >= 1, "{:?}", robust.report);
}
