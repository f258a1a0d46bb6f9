//! The shipped velocity models (`models/*.onnx`) run in tract give torch's answers: each model's
//! cases (`models/cases/<model>/`, written by `training/check_onnx.py --dump` from the same
//! checkpoint, random IMU-like windows at batch sizes 1, 3, 5 and 32) are run through
//! [`VelocityNet`] at their batch size and compared with the torch output saved beside them.
//! Also checks the frame each model declares.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use std::path::{Path, PathBuf};

use piggyback_rae_odometry::network::{CHANNELS, ModelFrame, VelocityNet, WINDOW, Window};

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models")
}

/// A little-endian float32, C-order `.npy` file: (shape, values).
fn read_npy_f32(path: &Path) -> (Vec<usize>, Vec<f32>) {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&b[..6], b"\x93NUMPY", "{}: not a .npy file", path.display());
    let (hlen, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        _ => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
    };
    let header = std::str::from_utf8(&b[start..start + hlen]).unwrap();
    assert!(header.contains("'descr': '<f4'"), "{}: {header}", path.display());
    assert!(header.contains("'fortran_order': False"), "{}: {header}", path.display());
    let shape_txt = header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap();
    let shape: Vec<usize> = shape_txt
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().unwrap())
        .collect();
    let data: Vec<f32> = b[start + hlen..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(data.len(), shape.iter().product::<usize>(), "{}", path.display());
    (shape, data)
}

fn check(model: &str, frame: ModelFrame) {
    let path = models_dir().join(model);
    let cases_dir = models_dir().join("cases").join(model.trim_end_matches(".onnx"));
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(cases_dir.join("cases.json"))
            .unwrap_or_else(|e| panic!("{}: {e}", cases_dir.display())),
    )
    .unwrap();
    let tol = meta["tolerance"].as_f64().unwrap().max(1e-5);
    let cases = meta["cases"].as_array().unwrap();
    assert!(cases.len() >= 3, "{model}: at least three cases");
    let mut worst = 0f64;
    for c in cases {
        let batch = c["batch"].as_u64().unwrap() as usize;
        let (shape, input) = read_npy_f32(&cases_dir.join(c["input"].as_str().unwrap()));
        assert_eq!(shape, [batch, CHANNELS, WINDOW]);
        let (oshape, expected) = read_npy_f32(&cases_dir.join(c["output"].as_str().unwrap()));
        assert_eq!(oshape, [batch, 2]);
        let windows: Vec<Window> = (0..batch)
            .map(|k| {
                let mut w = Window::default();
                for ch in 0..CHANNELS {
                    let o = (k * CHANNELS + ch) * WINDOW;
                    w.0[ch].copy_from_slice(&input[o..o + WINDOW]);
                }
                w
            })
            .collect();
        let net = VelocityNet::load(&path, batch).unwrap();
        assert_eq!(net.frame(), frame, "{model}");
        let got = net.predict(&windows).unwrap();
        for (k, v) in got.iter().enumerate() {
            for (j, want) in [expected[2 * k], expected[2 * k + 1]].iter().enumerate() {
                let d = (v[j] - *want as f64).abs();
                worst = worst.max(d);
                assert!(
                    d <= tol,
                    "{model} batch {batch} window {k}[{j}]: tract {} torch {want}",
                    v[j]
                );
            }
        }
    }
    println!(
        "{model}: {} cases, largest |tract - torch| = {worst:.2e} (tolerance {tol:.0e})",
        cases.len()
    );
}

#[test]
fn hacf_model_matches_torch() {
    check("velocity-hacf.onnx", ModelFrame::Hacf);
}

#[test]
fn heading_model_matches_torch() {
    check("velocity-heading.onnx", ModelFrame::Heading);
}

/// RIO's network has GroupNorm where the others have BatchNorm (exported as
/// InstanceNormalization between reshapes): tract runs that too.
#[test]
fn rio_model_matches_torch() {
    check("velocity-rio.onnx", ModelFrame::Hacf);
}
