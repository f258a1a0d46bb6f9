//! Real-data check on the six BROAD trials (real IMU, optical motion-capture orientation truth):
//! our filter's inclination and heading RMSE next to the reference PyPI `vqf` package's.
//!
//! The Rust side does not read HDF5: `golden/vqf_reference.py broad` exports each trial's arrays
//! and the reference's scores into a cache folder (format in `golden/README.md`).
//!
//! Where the data lives:
//! * `PIGGYBACK_SHARED_DATA` (default `../shared/data` beside the workspace): the BROAD
//!   `*.hdf5` files are looked for in its `broad/` folder, to know which trials must be there;
//! * `PIGGYBACK_BROAD_CACHE` (default `target/piggyback-broad-cache` in the workspace): the
//!   exported cache.
//!
//! Without the data the test prints why and passes (a user's clone); with
//! `PIGGYBACK_REQUIRE_SHARED_DATA=1` (CI) anything missing fails it.
//!
//! Print the README table: `cargo test -p piggyback-rae-odometry --test broad -- --nocapture`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use piggyback_proto::geometry::wrap_angle;
use piggyback_rae_odometry::orientation::{OrientationFilter, VqfParams};
use serde::Deserialize;

const MAGIC: &[u8; 8] = b"PBBROAD1";
const RECORD: usize = 10 * 8 + 1;
const HEADER: usize = 24;
/// Issue 4: inclination RMSE within 0.1° of the reference's.
const MAX_RMSE_DIFF_DEG: f64 = 0.1;

#[derive(Deserialize)]
struct Summary {
    format_version: u32,
    trials: Vec<TrialRef>,
}

#[derive(Deserialize)]
struct TrialRef {
    trial: String,
    file: String,
    samples: usize,
    scored_samples: usize,
    sample_rate_hz: f64,
    reference_inclination_rmse_deg: f64,
    reference_heading_rmse_deg: f64,
}

struct Trial {
    gyr: Vec<Vector3<f64>>,
    acc: Vec<Vector3<f64>>,
    opt: Vec<[f64; 4]>,
    movement: Vec<bool>,
    rate_hz: f64,
}

fn workspace_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn env_path(var: &str, default: PathBuf) -> PathBuf {
    std::env::var_os(var).map(PathBuf::from).unwrap_or(default)
}

fn require() -> bool {
    std::env::var("PIGGYBACK_REQUIRE_SHARED_DATA").is_ok_and(|v| v == "1")
}

/// Skips (prints, returns true) or, when data is required, fails.
fn missing(what: &str) -> bool {
    if require() {
        panic!("PIGGYBACK_REQUIRE_SHARED_DATA=1 but {what}");
    }
    println!("SKIPPED: {what}");
    true
}

fn f64_at(b: &[u8], i: usize) -> f64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[8 * i..8 * i + 8]);
    f64::from_le_bytes(a)
}

fn read_trial(path: &Path, expected: usize) -> Trial {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.len() >= HEADER && &bytes[..8] == MAGIC, "{}: bad magic", path.display());
    let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    assert_eq!(n, expected, "{}: sample count differs from broad_reference.json", path.display());
    assert_eq!(bytes.len(), HEADER + n * RECORD, "{}: truncated", path.display());
    let rate_hz = f64_at(&bytes[16..24], 0);
    let mut t = Trial { gyr: vec![], acc: vec![], opt: vec![], movement: vec![], rate_hz };
    for r in bytes[HEADER..].chunks_exact(RECORD) {
        t.gyr.push(Vector3::new(f64_at(r, 0), f64_at(r, 1), f64_at(r, 2)));
        t.acc.push(Vector3::new(f64_at(r, 3), f64_at(r, 4), f64_at(r, 5)));
        t.opt.push([f64_at(r, 6), f64_at(r, 7), f64_at(r, 8), f64_at(r, 9)]);
        t.movement.push(r[80] != 0);
    }
    t
}

/// BROAD scoring, the same definition as `broad_errors` in `golden/vqf_reference.py`: error
/// quaternion e = q_imu ⊗ q_opt⁻¹ in the earth frame, inclination error 2·acos(√(w²+z²)) (angle
/// between the z axes), heading error 2·atan2(z, w) with its circular mean removed; RMSE in
/// degrees over `movement` samples with a finite optical quaternion. Returns (incl, heading, n).
fn score(imu: &[UnitQuaternion<f64>], opt: &[[f64; 4]], movement: &[bool]) -> (f64, f64, usize) {
    let mut incl = Vec::new();
    let mut head = Vec::new();
    for ((q, o), m) in imu.iter().zip(opt).zip(movement) {
        if !*m || !o.iter().all(|x| x.is_finite()) {
            continue;
        }
        let qo = UnitQuaternion::from_quaternion(Quaternion::new(o[0], o[1], o[2], o[3]));
        let e = q * qo.inverse();
        let (w, z) = (e.w, e.k);
        incl.push(2.0 * (w * w + z * z).sqrt().clamp(0.0, 1.0).acos());
        head.push(2.0 * z.atan2(w));
    }
    let n = incl.len();
    let (s, c) = head.iter().fold((0.0, 0.0), |(s, c), h| (s + h.sin(), c + h.cos()));
    let offset = s.atan2(c);
    let rms = |v: &mut dyn Iterator<Item = f64>| {
        (v.map(|x| x * x).sum::<f64>() / n as f64).sqrt().to_degrees()
    };
    (rms(&mut incl.iter().copied()), rms(&mut head.iter().map(|h| wrap_angle(h - offset))), n)
}

#[test]
fn scoring_definition() {
    let tilt = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 1f64.to_radians());
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.7);
    let truth = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.3);
    let o = [truth.w, truth.i, truth.j, truth.k];
    // a 1° tilt on one of two samples: sqrt(1/2)° inclination RMSE, no heading error
    let (i, h, n) = score(&[tilt * truth, truth], &[o, o], &[true, true]);
    assert_eq!(n, 2);
    assert!((i - (0.5f64).sqrt()).abs() < 1e-9, "{i}");
    assert!(h < 1e-9, "{h}");
    // a constant heading offset is free; NaN truth and non-movement samples are not scored
    let (_, _, n) = score(&[truth; 3], &[o, o, o], &[true, false, true]);
    assert_eq!(n, 2);
    let (i, h, _) = score(&[yaw * truth; 3], &[o, o, [f64::NAN; 4]], &[true, true, true]);
    assert!(i < 1e-9 && h < 1e-9, "{i} {h}");
}

#[test]
fn broad_rmse_matches_reference() {
    let shared = env_path("PIGGYBACK_SHARED_DATA", workspace_dir().join("../shared/data"));
    let broad_dir = shared.join("broad");
    let cache =
        env_path("PIGGYBACK_BROAD_CACHE", workspace_dir().join("target/piggyback-broad-cache"));
    let mut hdf5: Vec<String> = match std::fs::read_dir(&broad_dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .filter_map(|e| {
                e.file_name().to_str().and_then(|n| n.strip_suffix(".hdf5")).map(str::to_owned)
            })
            .collect(),
        Err(e) => {
            missing(&format!(
                "BROAD folder {} unreadable ({e}); set PIGGYBACK_SHARED_DATA",
                broad_dir.display()
            ));
            return;
        }
    };
    hdf5.sort();
    if hdf5.is_empty() && missing(&format!("no *.hdf5 trials in {}", broad_dir.display())) {
        return;
    }
    let summary_path = cache.join("broad_reference.json");
    let text = match std::fs::read_to_string(&summary_path) {
        Ok(t) => t,
        Err(e) => {
            missing(&format!(
                "BROAD cache {} missing ({e}); create it with `python plugins/rae-odometry/golden/vqf_reference.py \
                 broad --broad-dir {} --out {}`",
                summary_path.display(),
                broad_dir.display(),
                cache.display()
            ));
            return;
        }
    };
    let summary: Summary =
        serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", summary_path.display()));
    assert_eq!(summary.format_version, 1, "{}: format_version", summary_path.display());
    for name in &hdf5 {
        assert!(
            summary.trials.iter().any(|t| &t.trial == name),
            "trial {name} in {} is not in the cache {}: re-run the export",
            broad_dir.display(),
            cache.display()
        );
    }

    println!(
        "| trial | samples scored | inclination RMSE ours [°] | reference [°] | heading RMSE ours [°] | reference [°] | max abs. difference [°] |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|");
    let mut failures = Vec::new();
    for tr in &summary.trials {
        let t = read_trial(&cache.join(&tr.file), tr.samples);
        assert_eq!(t.rate_hz, tr.sample_rate_hz, "{}: rate", tr.trial);
        let params = VqfParams { sample_rate_hz: t.rate_hz, ..VqfParams::reference() };
        let mut f = OrientationFilter::new(params).expect("default params");
        let quats: Vec<_> = f
            .update_batch(&t.acc, &t.gyr)
            .unwrap_or_else(|e| panic!("{}: {e}", tr.trial))
            .iter()
            .map(|o| o.quat)
            .collect();
        let (incl, head, n) = score(&quats, &t.opt, &t.movement);
        assert_eq!(n, tr.scored_samples, "{}: scored samples", tr.trial);
        let (di, dh) = (
            (incl - tr.reference_inclination_rmse_deg).abs(),
            (head - tr.reference_heading_rmse_deg).abs(),
        );
        println!(
            "| {} | {n} | {incl:.3} | {:.3} | {head:.3} | {:.3} | {:.1e} |",
            tr.trial,
            tr.reference_inclination_rmse_deg,
            tr.reference_heading_rmse_deg,
            di.max(dh)
        );
        if di > MAX_RMSE_DIFF_DEG || dh > MAX_RMSE_DIFF_DEG {
            failures.push(format!("{}: inclination differs by {di}°, heading by {dh}°", tr.trial));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
