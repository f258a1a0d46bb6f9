//! `eval_runs` over synthetic recordings with truth: every Table I row, the table text.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

// the odometry tests' IMU synthesiser, one copy
#[path = "../../../plugins/rae-odometry/tests/common/mod.rs"]
mod common;

use piggyback_eval::{EvalConfig, EvalRunError, eval_runs, paper_methods};
use piggyback_proto::{names, pb};
use piggyback_rae_odometry::config::OdometryConfig;
use piggyback_rae_odometry::network::toy;
use piggyback_recording::{Writer, WriterOptions};
use piggyback_sdk::runs::SegmenterConfig;

#[test]
fn eval_runs_prints_table_i_rows_for_every_method() {
    let dir = std::env::temp_dir().join(format!("piggyback-evalruns-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut recs = Vec::new();
    for (i, speed) in [0.3, 0.25].into_iter().enumerate() {
        let (imu, truth) = common::synth(3.0, 30.0, 50.0, speed);
        let p = dir.join(format!("run{i}.mcap"));
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for (s, t) in imu.iter().zip(&truth) {
            w.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s)).unwrap();
            let pose =
                pb::Pose2D { t_ns: t.t_ns, x: t.x, y: t.y, yaw: t.yaw, ..Default::default() };
            w.write(names::TRUTH_ROBOT_POSE.mcap, t.t_ns, &pose).unwrap();
        }
        w.finish().unwrap();
        recs.push(p);
    }
    let model = dir.join("toy.onnx");
    std::fs::write(&model, toy::equivariant(0.5, 0.0, 0.0, 0.0)).unwrap();

    // without a model the network rows are not run, and named with the reason
    let r = eval_runs(
        &recs,
        &OdometryConfig::default(),
        &paper_methods(),
        &EvalConfig::default(),
        &SegmenterConfig::default(),
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(r.table.len(), 1, "only the baseline runs");
    let skipped: Vec<&str> = r.skipped.iter().map(|(l, _)| l.as_str()).collect();
    assert_eq!(skipped, ["RoNIN (K=1)", "RAE (K=3)", "RAE (K=5)"]);
    assert!(r.skipped[0].1.contains("needs a velocity model"), "{:?}", r.skipped);
    assert!(r.table_text().contains("not run: RoNIN (K=1)"), "{}", r.table_text());

    let cfg = OdometryConfig { model: Some(model), ..OdometryConfig::default() };
    let mut seen = Vec::new();
    let report = eval_runs(
        &recs,
        &cfg,
        &paper_methods(),
        &EvalConfig::default(),
        &SegmenterConfig::default(),
        &mut |i, n| seen.push((i, n)),
    )
    .unwrap();
    assert_eq!(seen.last(), Some(&(2, 2)));
    assert_eq!(report.runs.len(), 2 * 4);
    assert_eq!(report.table.len(), 4);
    let text = report.table_text();
    println!("{text}");
    for m in paper_methods() {
        assert!(text.contains(&format!("| {} |", m.label)), "{text}");
    }
    // the baseline tracks this synthetic run well; the toy network does not (it is no model)
    let base = &report.table[0].grids[1];
    assert!(base.rte_metric_m < 1.0 && base.coverage == 1.0, "{base:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_recording_without_truth_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("no-truth.mcap");
    let (imu, _) = common::synth(1.0, 2.0, 50.0, 0.3);
    let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
    for s in &imu {
        w.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s)).unwrap();
    }
    w.finish().unwrap();
    let methods = &paper_methods()[..1];
    let e = eval_runs(
        &[p],
        &OdometryConfig::default(),
        methods,
        &EvalConfig::default(),
        &SegmenterConfig::default(),
        &mut |_, _| {},
    )
    .unwrap_err();
    assert!(matches!(e, EvalRunError::NoTruth(_)), "{e}");
    assert!(e.to_string().contains("no-truth.mcap"), "{e}");
}
