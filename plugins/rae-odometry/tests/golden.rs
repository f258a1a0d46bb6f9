//! Golden tests: our [`OrientationFilter`] against the reference PyPI `vqf` package, sample by
//! sample, on the fixtures written by `golden/vqf_reference.py fixtures` (format in
//! `golden/README.md`). Targets (issue 4): orientation within 0.05° at every sample, bias within
//! 1e-4 rad/s, rest flags equal.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use piggyback_rae_odometry::orientation::{OrientationFilter, VqfParams};
use serde::Deserialize;

const MAX_ANGLE_DEG: f64 = 0.05;
const MAX_BIAS_RAD_S: f64 = 1e-4;
const MAGIC: &[u8; 8] = b"PBGOLD01";
const RECORD: usize = 13 * 4 + 1;

#[derive(Deserialize)]
struct Manifest {
    format_version: u32,
    generator: String,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    name: String,
    file: String,
    sample_rate_hz: f64,
    samples: usize,
    params: serde_json::Value,
}

struct Sample {
    gyr: Vector3<f64>,
    acc: Vector3<f64>,
    quat: UnitQuaternion<f64>,
    bias: Vector3<f64>,
    rest: bool,
}

/// The reference's defaults overridden by a case's parameters (the fixtures were made with
/// PyPI `vqf`, whose defaults are [`VqfParams::reference`], not piggyback's rest thresholds).
fn reference_with(params: &serde_json::Value) -> Result<VqfParams, serde_json::Error> {
    let mut merged = serde_json::to_value(VqfParams::reference())?;
    if let (Some(m), Some(p)) = (merged.as_object_mut(), params.as_object()) {
        m.extend(p.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    serde_json::from_value(merged)
}

fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("golden/fixtures")
}

fn f32_at(b: &[u8], i: usize) -> f64 {
    f64::from(f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]))
}

fn read_fixture(path: &Path, expected: usize) -> Vec<Sample> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.len() >= 16 && &bytes[..8] == MAGIC, "{}: bad magic", path.display());
    let n = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    assert_eq!(n, expected, "{}: sample count differs from manifest", path.display());
    assert_eq!(bytes.len(), 16 + n * RECORD, "{}: truncated", path.display());
    bytes[16..]
        .chunks_exact(RECORD)
        .map(|r| {
            let v = |i| Vector3::new(f32_at(r, i), f32_at(r, i + 1), f32_at(r, i + 2));
            Sample {
                gyr: v(0),
                acc: v(3),
                quat: UnitQuaternion::from_quaternion(Quaternion::new(
                    f32_at(r, 6),
                    f32_at(r, 7),
                    f32_at(r, 8),
                    f32_at(r, 9),
                )),
                bias: v(10),
                rest: r[52] != 0,
            }
        })
        .collect()
}

#[test]
fn matches_reference_vqf_sample_by_sample() {
    let dir = fixtures_dir();
    let text =
        std::fs::read_to_string(dir.join("manifest.json")).expect("golden/fixtures/manifest.json");
    let manifest: Manifest = serde_json::from_str(&text).expect("manifest.json");
    assert_eq!(manifest.format_version, 1);
    assert!(manifest.cases.len() >= 5, "fixture cases missing");
    println!("reference: {}", manifest.generator);
    println!(
        "{:<26} {:>7} {:>14} {:>16} {:>10}",
        "case", "samples", "max angle [°]", "max bias [rad/s]", "rest diffs"
    );
    let mut failures = Vec::new();
    for case in &manifest.cases {
        let mut params: VqfParams =
            reference_with(&case.params).unwrap_or_else(|e| panic!("{}: params: {e}", case.name));
        params.sample_rate_hz = case.sample_rate_hz;
        let samples = read_fixture(&dir.join(&case.file), case.samples);
        let mut f = OrientationFilter::new(params).expect("valid params");
        let (mut max_angle, mut max_bias, mut rest_diffs) = (0.0f64, 0.0f64, 0usize);
        let mut worst = 0;
        for (i, s) in samples.iter().enumerate() {
            let o = f.update(s.acc, s.gyr).expect("finite fixture input");
            let angle = o.quat.angle_to(&s.quat).to_degrees();
            if angle > max_angle {
                max_angle = angle;
                worst = i;
            }
            max_bias = max_bias.max((o.bias - s.bias).amax());
            rest_diffs += usize::from(o.rest != s.rest);
        }
        println!(
            "{:<26} {:>7} {:>14.2e} {:>16.2e} {:>10}",
            case.name,
            samples.len(),
            max_angle,
            max_bias,
            rest_diffs
        );
        if max_angle > MAX_ANGLE_DEG || max_bias > MAX_BIAS_RAD_S || rest_diffs > 0 {
            failures.push(format!(
                "{}: max angle {max_angle}° (sample {worst}), max bias {max_bias} rad/s, {rest_diffs} rest flags differ",
                case.name
            ));
        }
    }
    assert!(failures.is_empty(), "golden mismatch:\n{}", failures.join("\n"));
}

#[test]
fn long_rest_case_really_rests_and_fast_case_really_turns() {
    // Guards against a regenerated fixture silently losing what it is there to test.
    let dir = fixtures_dir();
    let text = std::fs::read_to_string(dir.join("manifest.json")).expect("manifest.json");
    let manifest: Manifest = serde_json::from_str(&text).expect("manifest.json");
    let case = |name: &str| {
        let c =
            manifest.cases.iter().find(|c| c.name == name).unwrap_or_else(|| panic!("case {name}"));
        read_fixture(&dir.join(&c.file), c.samples)
    };
    let rest = case("synth_long_rest");
    let at_rest = rest.iter().filter(|s| s.rest).count();
    assert!(at_rest as f64 > 0.5 * rest.len() as f64, "only {at_rest} rest samples");
    let fast = case("synth_fast_turns");
    let peak = fast.iter().map(|s| s.gyr.norm()).fold(0.0, f64::max);
    assert!(peak > 3.5, "peak rate {peak} rad/s");
}

#[test]
fn preprocessor_matches_reference_orientation_turned_into_the_hacf() {
    // End to end: Preprocessor output vs. the reference quaternion put through the HACF
    // definition independently (ψ0 from the reference's first orientation).
    use piggyback_rae_odometry::hacf::{HacfConfig, PreprocessConfig, Preprocessor};
    let dir = fixtures_dir();
    let text = std::fs::read_to_string(dir.join("manifest.json")).expect("manifest.json");
    let manifest: Manifest = serde_json::from_str(&text).expect("manifest.json");
    for case in &manifest.cases {
        let mut orientation: VqfParams = reference_with(&case.params).expect("params");
        orientation.sample_rate_hz = case.sample_rate_hz;
        let mut pre =
            Preprocessor::new(PreprocessConfig { orientation, ..PreprocessConfig::default() })
                .expect("config");
        let samples = read_fixture(&dir.join(&case.file), case.samples);
        let (psi0, _) = HacfConfig::default().initial_heading(&samples[0].quat);
        let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -psi0);
        let period_ns = (1e9 / case.sample_rate_hz).round() as u64;
        let mut max_angle = 0.0f64;
        let mut max_acc = 0.0f64;
        for (i, s) in samples.iter().enumerate() {
            let out = pre.push(i as u64 * period_ns, s.acc, s.gyr).expect("finite");
            let q_ref = rz * s.quat;
            max_angle = max_angle.max(out.quat.angle_to(&q_ref).to_degrees());
            max_acc = max_acc.max((out.acc - q_ref * s.acc).amax());
            assert_eq!(out.rest, s.rest, "{} sample {i}: rest", case.name);
        }
        println!(
            "{:<26} HACF orientation max {max_angle:.2e}°, acc max {max_acc:.2e} m/s²",
            case.name
        );
        assert!(max_angle < MAX_ANGLE_DEG, "{}: {max_angle}°", case.name);
        // 0.05° of rotation moves a 10 m/s² vector by about 0.009 m/s²
        assert!(max_acc < 0.01, "{}: {max_acc} m/s²", case.name);
    }
}
