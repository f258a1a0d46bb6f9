//! On a simulator recording (its format, not its code): run the odometry (baseline and a toy
//! network), score it against the recorded truth, export training windows. The recording is
//! the bundled `data/demo.mcap` (so CI runs it), or `PIGGYBACK_SIM_RECORDING` for another one
//! (e.g. `piggyback simulate --minutes 3 --fps 0 -o run.mcap`).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::PathBuf;

use piggyback_eval::{EvalConfig, EvalMethod, eval_runs};
use piggyback_proto::split::Split;
use piggyback_rae_odometry::config::{Method, OdometryConfig};
use piggyback_rae_odometry::dataset::{ExportConfig, export};
use piggyback_rae_odometry::rae::EnsembleConfig;
use piggyback_rae_odometry::replay::run_odometry;
use piggyback_recording::read_truth;
use piggyback_sdk::runs::SegmenterConfig;

#[test]
fn baseline_replay_eval_and_export_on_a_simulator_recording() {
    let rec = std::env::var_os("PIGGYBACK_SIM_RECORDING").map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/demo.mcap")),
        PathBuf::from,
    );
    assert!(rec.exists(), "{} missing", rec.display());
    let dir = tempfile::tempdir().unwrap();
    let cfg = OdometryConfig { method: Method::Baseline, ..OdometryConfig::default() };
    let base = run_odometry(&rec, &cfg, "sim", &mut |_| {}).unwrap();
    println!("baseline: {} poses, input {:?}", base.poses.len(), base.output.input.imu);
    assert_eq!(base.output.input.imu.dropped(), 0);
    assert!(!base.poses.is_empty());
    assert!(!read_truth(&rec).unwrap().is_empty());
    let methods = vec![EvalMethod {
        label: "Baseline".into(),
        method: Method::Baseline,
        k: 0,
        model: None,
        closures: Vec::new(),
        heading_prior: false,
        velocities: None,
    }];
    let report = eval_runs(
        std::slice::from_ref(&rec),
        &cfg,
        &methods,
        &EvalConfig::default(),
        &SegmenterConfig::default(),
        &mut |_, _| {},
    )
    .unwrap();
    println!("{}", report.table_text());
    assert!(report.table[0].grids.iter().all(|g| g.coverage > 0.9));
    // the demo's robot ends seated on its dock (the simulator's `ending` in its metadata)
    if std::env::var_os("PIGGYBACK_SIM_RECORDING").is_none() {
        assert_eq!(report.end_kinds, vec![(rec.display().to_string(), "seated".to_string())]);
    }
    // the network path on the same data (a toy model: checks windows and gaps, not accuracy)
    let model = dir.path().join("toy.onnx");
    std::fs::write(&model, piggyback_rae_odometry::network::toy::equivariant(0.5, 0.0, 0.0, 0.0))
        .unwrap();
    let rae = OdometryConfig {
        model: Some(model),
        ensemble: EnsembleConfig::with_k(5),
        ..OdometryConfig::default()
    };
    let r = run_odometry(&rec, &rae, "sim", &mut |_| {}).unwrap();
    println!("RAE K=5 (toy): {} poses, stage errors {:?}", r.poses.len(), r.output.stage_errors);
    assert!(!r.poses.is_empty());
    let ex = ExportConfig { split: Some(Split::Train), ..ExportConfig::default() };
    // PIGGYBACK_SIM_EXPORT_DIR keeps the exported windows (e.g. to check them with training/)
    let win_dir = std::env::var_os("PIGGYBACK_SIM_EXPORT_DIR")
        .map_or(dir.path().join("windows"), PathBuf::from);
    let m = export(std::slice::from_ref(&rec), &win_dir, &ex, &mut |_, _| {}).unwrap();
    println!("{} windows, split {:?}", m.runs[0].windows, m.runs[0].split);
    assert!(m.runs[0].windows > 0);
}
