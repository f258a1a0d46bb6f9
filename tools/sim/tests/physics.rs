//! Physics checks of the simulator: the IMU at rest, the turn terms, and dead reckoning of the
//! noise-free IMU against the ground truth.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use nalgebra::{UnitQuaternion, Vector3};
use piggyback_sim::imu::{INTERNAL_RATE_HZ, ImuOutput, ImuParams};
use piggyback_sim::kinematics::{BodyState, ImuReading, PhoneState};
use piggyback_sim::sim::{CameraConfig, RobotTruth};
use piggyback_sim::{SimConfig, SimError, Simulation, Sink, store};

#[derive(Default)]
struct Collect {
    internal: Vec<(f64, PhoneState, ImuReading, BodyState)>,
    imu: Vec<ImuOutput>,
    stop_after_s: f64,
}

impl Sink for Collect {
    fn internal(&mut self, t: f64, body: &BodyState, phone: &PhoneState, ideal: &ImuReading) {
        if t <= self.stop_after_s {
            self.internal.push((t, *phone, *ideal, *body));
        }
    }
    fn imu(&mut self, s: &ImuOutput) -> Result<(), SimError> {
        if s.true_time_s <= self.stop_after_s {
            self.imu.push(*s);
        }
        Ok(())
    }
    fn truth(&mut self, _t: u64, _r: &RobotTruth, _p: &PhoneState) -> Result<(), SimError> {
        Ok(())
    }
}

fn config(seed: u64, minutes: f64) -> SimConfig {
    let mut c = SimConfig::new(store::builtin("small-shop").unwrap(), seed);
    c.minutes = Some(minutes);
    c.camera = CameraConfig { fps: 0, ..CameraConfig::default() };
    c
}

/// At rest on the dock (motors off): the mean reading is M·(Rᵀ g) + turn-on bias for the
/// accelerometer and the turn-on bias for the gyro, within what noise and bias drift allow.
#[test]
fn at_rest_reads_gravity_and_bias() {
    for seed in [1u64, 2, 3] {
        let sim = Simulation::new(config(seed, 1.5)).unwrap();
        let rest = sim.params.rest_start_s - 0.5;
        let mut sink = Collect { stop_after_s: rest, ..Default::default() };
        sim.run(&mut sink, &mut |_| {}).unwrap();
        let p: &ImuParams = &sim.params.imu;
        let n = sink.imu.len() as f64;
        assert!(n > 4.0 * 50.0 * 0.9, "seed {seed}: {n} samples in {rest} s");
        // Skip the first 0.2 s (filter start-up).
        let tail: Vec<&ImuOutput> = sink.imu.iter().filter(|s| s.true_time_s > 0.2).collect();
        let m = tail.len() as f64;
        let mean_a = tail.iter().fold(Vector3::zeros(), |a, s| a + s.acc) / m;
        let mean_g = tail.iter().fold(Vector3::zeros(), |a, s| a + s.gyr) / m;
        // Ideal reading at rest: gravity "up" in the phone frame (the chassis stands slightly
        // tilted on the floor's texture, so take the true phone attitude).
        let (_, phone, _, _) = sink.internal.last().unwrap();
        let up = phone.rotation.inverse() * Vector3::new(0.0, 0.0, sim.params.gravity_mps2);
        let ma = scale_matrix(&p.acc.scale, &p.acc.cross_axis);
        let mg = scale_matrix(&p.gyro.scale, &p.gyro.cross_axis);
        let expect_a = ma * up + Vector3::from(p.acc.turn_on_bias);
        let expect_g = mg * (up * p.gyro_g_sensitivity) + Vector3::from(p.gyro.turn_on_bias);
        let t = m / 50.0;
        let tol_a = 4.0 * p.acc.noise_density / t.sqrt() + 3.0 * p.acc.bias_instability + 1e-4;
        let tol_g = 4.0 * p.gyro.noise_density / t.sqrt() + 3.0 * p.gyro.bias_instability + 1e-6;
        assert!(
            (mean_a - expect_a).amax() < tol_a,
            "seed {seed}: acc {mean_a} vs {expect_a} (tol {tol_a})"
        );
        assert!(
            (mean_g - expect_g).amax() < tol_g,
            "seed {seed}: gyr {mean_g} vs {expect_g} (tol {tol_g})"
        );
        // And it really is gravity: |acc| ≈ g within scale errors.
        assert!((mean_a.norm() - 9.80665).abs() < 0.35, "{}", mean_a.norm());
    }
}

fn scale_matrix(scale: &[f64; 3], cross: &[f64; 9]) -> nalgebra::Matrix3<f64> {
    let mut m = nalgebra::Matrix3::identity();
    for r in 0..3 {
        for c in 0..3 {
            m[(r, c)] += if r == c { scale[r] } else { cross[r * 3 + c] };
        }
    }
    m
}

/// The ideal specific force is the phone's true acceleration minus gravity, and the ideal rate
/// its true angular velocity: checked against finite differences of the recorded truth over a
/// driving run (turns, lever arm, chassis motion included).
#[test]
fn ideal_imu_matches_differentiated_truth() {
    let sim = Simulation::new(config(4, 2.0)).unwrap();
    let mut sink = Collect { stop_after_s: 80.0, ..Default::default() };
    sim.run(&mut sink, &mut |_| {}).unwrap();
    let v = &sink.internal;
    let dt = 1.0 / INTERNAL_RATE_HZ;
    let g = Vector3::new(0.0, 0.0, sim.params.gravity_mps2);
    let mut worst_w: f64 = 0.0;
    let mut turning = 0;
    for k in (1..v.len() - 1).step_by(7) {
        let (_, p0, _, _) = &v[k - 1];
        let (_, p1, ideal, body) = &v[k];
        let (_, p2, _, _) = &v[k + 1];
        // Velocity from central differences of positions, vs the analytic one.
        let vel = (p2.position - p0.position) / (2.0 * dt);
        assert!((vel - p1.velocity).norm() < 2e-4, "k {k}: {vel} vs {}", p1.velocity);
        // Rate from the orientation change.
        let dr = p0.rotation.inverse() * p2.rotation;
        let w_fd = dr.scaled_axis() / (2.0 * dt);
        worst_w = worst_w.max((w_fd - ideal.angular_rate).norm());
        // Specific force: R^T (a - g_vec) with a the analytic acceleration.
        let f = p1.rotation.inverse() * (p1.acceleration + g);
        assert!((f - ideal.specific_force).norm() < 1e-9);
        if body.omega.z.abs() > 0.5 {
            turning += 1;
        }
    }
    assert!(turning > 50, "the run should include turns in place");
    assert!(worst_w < 5e-3, "rate vs differentiated orientation: {worst_w}");
}

/// Dead reckoning of the noise-free IMU (400 Hz ideal readings) from the initial pose and
/// velocity reproduces the true phone trajectory to millimetres over a minute of cleaning.
#[test]
fn integrating_ideal_imu_reproduces_truth() {
    for (seed, rigid) in [(5u64, true), (6, false)] {
        let mut cfg = config(seed, 3.0);
        cfg.rigid_chassis = rigid;
        cfg.perfect_imu = true;
        let sim = Simulation::new(cfg).unwrap();
        let start = sim.params.rest_start_s - 1.0;
        let mut sink = Collect { stop_after_s: start + 61.0, ..Default::default() };
        sim.run(&mut sink, &mut |_| {}).unwrap();
        let v: Vec<_> = sink.internal.iter().filter(|x| x.0 >= start).collect();
        let dt = 1.0 / INTERNAL_RATE_HZ;
        let g = Vector3::new(0.0, 0.0, sim.params.gravity_mps2);
        let (_, p0, _, _) = v[0];
        let mut q = UnitQuaternion::from_rotation_matrix(&p0.rotation);
        let mut pos = p0.position;
        let mut vel = p0.velocity;
        let mut a_prev = q * v[0].2.specific_force - g;
        let mut a_prev2 = a_prev;
        let mut w_prev = v[0].2.angular_rate;
        let mut worst: f64 = 0.0;
        let mut worst_att: f64 = 0.0;
        let mut pos_t = pos;
        let mut vel_t = vel;
        let mut worst_t: f64 = 0.0;
        let mut travelled = 0.0;
        for k in 1..v.len() {
            let (_, truth, ideal, _) = v[k];
            let w = ideal.angular_rate;
            // Orientation: trapezoidal rotation vector with the coning correction.
            let dtheta = (w_prev + w) * 0.5 * dt + w_prev.cross(&w) * (dt * dt / 12.0);
            q *= UnitQuaternion::from_scaled_axis(dtheta);
            let a = q * ideal.specific_force - g;
            // Third-order (Adams–Moulton) velocity and position updates.
            let dv = if k >= 2 {
                (a * 5.0 + a_prev * 8.0 - a_prev2) * (dt / 12.0)
            } else {
                (a + a_prev) * 0.5 * dt
            };
            let v_new = vel + dv;
            pos += (vel + v_new) * 0.5 * dt - (a - a_prev) * (dt * dt / 12.0);
            vel = v_new;
            a_prev2 = a_prev;
            a_prev = a;
            w_prev = w;
            // Same with the true attitude (separates attitude from acceleration integration).
            let at = truth.rotation * ideal.specific_force - g;
            let ap = v[k - 1].1.rotation * v[k - 1].2.specific_force - g;
            let vt = vel_t + (at + ap) * 0.5 * dt;
            pos_t += (vel_t + vt) * 0.5 * dt - (at - ap) * (dt * dt / 12.0);
            vel_t = vt;
            worst_t = worst_t.max((pos_t - truth.position).norm());
            worst_att =
                worst_att.max(q.angle_to(&UnitQuaternion::from_rotation_matrix(&truth.rotation)));
            travelled += (truth.position - v[k - 1].1.position).norm();
            worst = worst.max((pos - truth.position).norm());
        }
        eprintln!(
            "seed {seed}: worst {worst:.4} m, with true attitude {worst_t:.5} m, attitude {worst_att:.2e} rad"
        );
        assert!(travelled > 5.0, "seed {seed}: only {travelled} m driven");
        assert!(
            worst < 5e-3,
            "seed {seed} (rigid {rigid}): dead-reckoning error {worst} m over {travelled:.1} m"
        );
        let ang = q.angle_to(&UnitQuaternion::from_rotation_matrix(&v.last().unwrap().1.rotation));
        assert!(ang < 1e-5, "seed {seed}: attitude error {ang}");
        eprintln!("seed {seed} rigid {rigid}: {travelled:.1} m, worst {:.3} mm", worst * 1e3);
    }
}
