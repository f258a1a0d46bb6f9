//! Cross-check of the alignment + RMSE against the PyPI `evo` package: `golden.json` holds
//! the RMSE of `evo_ape tum gt.tum est.tum -as` on the committed pair (regenerate with
//! `tests/fixtures/evo/make_golden.py`, see its docstring).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::Path;

use piggyback_eval::{EvalConfig, ape_similarity, evaluate, read_tum};

#[test]
fn ape_with_scale_matches_evo() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/evo");
    let gt = read_tum(&dir.join("gt.tum")).unwrap();
    let est = read_tum(&dir.join("est.tum")).unwrap();
    let golden: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).unwrap()).unwrap();
    let evo_rmse = golden["rmse"].as_f64().unwrap();
    let (rmse, matched) = ape_similarity(&est, &gt, 0.01).unwrap();
    assert_eq!(matched as u64, golden["poses"].as_u64().unwrap());
    println!("piggyback APE RMSE {rmse:.9} m, evo {evo_rmse:.9} m");
    assert!((rmse - evo_rmse).abs() < 1e-6, "ours {rmse}, evo {evo_rmse}");
    // the grid metric on the same pair is finite and in the same range
    let m = evaluate(&est, &gt, &EvalConfig::default()).unwrap();
    assert!(m.iter().all(|g| g.rte_m < 0.2 && g.coverage == 1.0), "{m:?}");
}
