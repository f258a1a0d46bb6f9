//! The IMU noise model against its own parameters: the Allan deviation of a long static
//! recording (motors off, phone at rest) matches the drawn white-noise density and bias
//! instability.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use nalgebra::{Rotation3, Vector3};
use piggyback_sim::allan::{log_cluster_sizes, overlapping_adev};
use piggyback_sim::imu::{
    FLICKER_FLOOR, ImuModel, ImuParams, OUTPUT_RATE_HZ, TriadErrors, model_adev,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn static_record(params: &ImuParams, seconds: f64, seed: u64) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let mut m =
        ImuModel::new(params.clone(), Rotation3::identity(), 0, ChaCha8Rng::seed_from_u64(seed));
    let f = Vector3::new(0.0, 0.0, 9.80665);
    let n = (seconds * 400.0) as u64;
    let (mut a, mut g) = (Vec::new(), Vec::new());
    for k in 1..=n {
        if let Some(s) = m.push(k as f64 / 400.0, f, Vector3::zeros(), false) {
            a.push([s.acc.x, s.acc.y, s.acc.z]);
            g.push([s.gyr.x, s.gyr.y, s.gyr.z]);
        }
    }
    (a, g)
}

/// Weighted least squares of AVAR(τ) = N²/τ + P² + K²τ/3 (IEEE 952 terms); returns (N, B = P/0.664, K).
fn fit(curve: &[(f64, f64)]) -> (f64, f64, f64) {
    // Normal equations with relative weights (1/avar²).
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    for &(tau, adev) in curve {
        let y = adev * adev;
        let row = nalgebra::Vector3::new(1.0 / tau, 1.0, tau / 3.0) / y;
        ata += row * row.transpose();
        atb += row * 1.0;
    }
    let x = ata.lu().solve(&atb).unwrap_or_else(nalgebra::Vector3::zeros);
    (x[0].max(0.0).sqrt(), x[1].max(0.0).sqrt() / FLICKER_FLOOR, x[2].max(0.0).sqrt())
}

fn check_triad(name: &str, e: &TriadErrors, data: &[[f64; 3]]) {
    let dt = 1.0 / OUTPUT_RATE_HZ;
    let ms: Vec<usize> =
        log_cluster_sizes(data.len() / 40, 8).into_iter().filter(|&m| m >= 5).collect();
    for axis in 0..3 {
        // Drop dropped-sample gaps' effect: the series is treated as uniformly sampled, which
        // the rare drops (< 0.2 %) barely change.
        let y: Vec<f64> = data.iter().map(|s| s[axis]).collect();
        let curve = overlapping_adev(&y, dt, &ms);
        for &(tau, a) in &curve {
            let model = model_adev(e, tau);
            assert!(
                (a / model - 1.0).abs() < 0.2,
                "{name} axis {axis}: tau {tau:.2} s adev {a:.3e} vs model {model:.3e}"
            );
        }
        let (n, b, _k) = fit(&curve);
        assert!(
            (n / e.noise_density - 1.0).abs() < 0.2,
            "{name} axis {axis}: N {n:.3e} vs drawn {:.3e}",
            e.noise_density
        );
        assert!(
            (b / e.bias_instability - 1.0).abs() < 0.2,
            "{name} axis {axis}: B {b:.3e} vs drawn {:.3e}",
            e.bias_instability
        );
        eprintln!(
            "{name} axis {axis}: N {:.3e} (drawn {:.3e}), B {:.3e} (drawn {:.3e})",
            n, e.noise_density, b, e.bias_instability
        );
    }
}

#[test]
fn allan_deviation_matches_drawn_noise() {
    for seed in [11u64, 12] {
        let params = ImuParams::draw(&mut ChaCha8Rng::seed_from_u64(seed));
        let (a, g) = static_record(&params, 4.0 * 3600.0, seed + 100);
        check_triad("acc", &params.acc, &a);
        check_triad("gyr", &params.gyro, &g);
    }
}
