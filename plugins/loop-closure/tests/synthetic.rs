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

#[test]
fn pose_graph_recovers_a_heading_drift_to_centimetres() {
    let (truth, est) = drift_case();
    let r = refine(&est, &cfg(Method::PoseGraph)).unwrap();
    let (rms, max) = common::errors(&r.poses, &truth);
    let yaw = common::yaw_rms_deg(&r.poses, &truth);
    println!("pose-graph: {:?}\n  RMS {rms:.4} m, max {max:.4} m, yaw RMS {yaw:.3}°", r.report);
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
    c.pose_graph = PoseGraphConfig { dock_yaw: false, ..PoseGraphConfig::default() };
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
