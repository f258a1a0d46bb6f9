//! Overlapping Allan deviation, for checking the IMU error model against its parameters.

/// Overlapping Allan deviation of the rate samples `y` (sample period `dt`) at cluster sizes
/// `m` (τ = m·dt). Returns (τ, σ) for each `m` with at least a few clusters.
pub fn overlapping_adev(y: &[f64], dt: f64, ms: &[usize]) -> Vec<(f64, f64)> {
    let n = y.len();
    // θ_k = Σ_{i<k} y_i dt
    let mut theta = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    theta.push(0.0);
    for v in y {
        acc += v * dt;
        theta.push(acc);
    }
    let mut out = Vec::new();
    for &m in ms {
        if m == 0 || 2 * m + 1 > n {
            continue;
        }
        let tau = m as f64 * dt;
        let cnt = n + 1 - 2 * m;
        let mut s = 0.0;
        for k in 0..cnt {
            let d = theta[k + 2 * m] - 2.0 * theta[k + m] + theta[k];
            s += d * d;
        }
        out.push((tau, (s / (2.0 * tau * tau * cnt as f64)).sqrt()));
    }
    out
}

/// Cluster sizes spaced logarithmically (`per_decade` per decade) from 1 to `max`.
pub fn log_cluster_sizes(max: usize, per_decade: usize) -> Vec<usize> {
    let mut v: Vec<usize> = Vec::new();
    let mut x = 1.0f64;
    let f = 10f64.powf(1.0 / per_decade as f64);
    while x <= max as f64 {
        let m = x.round() as usize;
        if v.last() != Some(&m) {
            v.push(m);
        }
        x *= f;
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn white_noise_falls_as_one_over_root_tau() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let dt: f64 = 0.01;
        let n_density = 0.02;
        let sigma = n_density / dt.sqrt();
        let y: Vec<f64> = (0..200_000)
            .map(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                sigma * z
            })
            .collect();
        for (tau, a) in overlapping_adev(&y, dt, &[1, 10, 100]) {
            let expect = n_density / tau.sqrt();
            assert!((a / expect - 1.0).abs() < 0.05, "tau {tau}: {a} vs {expect}");
        }
    }
}
