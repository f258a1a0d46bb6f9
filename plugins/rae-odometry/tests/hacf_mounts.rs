//! A phone strapped to the robot in different attitudes (portrait, landscape, upside down,
//! tilted, flat, looking sideways) must give the same HACF acceleration up to one constant yaw.
//!
//! The motion is synthesized analytically: a robot that rests, then drives and turns with some
//! pitch/roll wobble; each mount rotation turns the robot's true angular rate and specific force
//! into phone-frame readings, which go through the full [`Preprocessor`] (VQF + HACF).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::f64::consts::PI;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector2, Vector3};
use piggyback_rae_odometry::hacf::{PreprocessConfig, Preprocessor};

const G: f64 = 9.81;
const RATE_HZ: f64 = 50.0;
const REST_S: f64 = 4.0;
const DURATION_S: f64 = 70.0;

/// Robot yaw, pitch, roll and their rates at time t (s).
fn robot_angles(t: f64) -> ([f64; 3], [f64; 3]) {
    let m = moving(t);
    let (tm, dm) = (t - REST_S, moving_rate(t));
    // yaw: a drive with turns of both signs, up to about 1.6 rad/s
    let yaw_f = 2.0 * (0.35 * tm).sin() + 0.8 * (1.3 * tm).sin();
    let yaw_df = 0.7 * (0.35 * tm).cos() + 1.04 * (1.3 * tm).cos();
    let yaw = m * yaw_f;
    let dyaw = dm * yaw_f + m * yaw_df;
    let pitch = m * 0.03 * (2.0 * PI * 1.7 * tm).sin();
    let dpitch = dm * 0.03 * (2.0 * PI * 1.7 * tm).sin()
        + m * 0.03 * 2.0 * PI * 1.7 * (2.0 * PI * 1.7 * tm).cos();
    let roll = m * 0.02 * (2.0 * PI * 2.3 * tm + 0.4).sin();
    let droll = dm * 0.02 * (2.0 * PI * 2.3 * tm + 0.4).sin()
        + m * 0.02 * 2.0 * PI * 2.3 * (2.0 * PI * 2.3 * tm + 0.4).cos();
    ([yaw, pitch, roll], [dyaw, dpitch, droll])
}

/// 0 at rest, ramping smoothly to 1 over one second after `REST_S`.
fn moving(t: f64) -> f64 {
    let s = ((t - REST_S) / 1.0).clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

fn moving_rate(t: f64) -> f64 {
    let s = (t - REST_S) / 1.0;
    if (0.0..=1.0).contains(&s) { 6.0 * s * (1.0 - s) } else { 0.0 }
}

fn robot_rotation(t: f64) -> Rotation3<f64> {
    let ([yaw, pitch, roll], _) = robot_angles(t);
    Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll)
}

/// Body-frame angular rate of R = Rz(yaw) Ry(pitch) Rx(roll).
fn robot_rate_body(t: f64) -> Vector3<f64> {
    let ([_, pitch, roll], [dyaw, dpitch, droll]) = robot_angles(t);
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
    let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch);
    rx.inverse() * ry.inverse() * Vector3::new(0.0, 0.0, dyaw)
        + rx.inverse() * Vector3::new(0.0, dpitch, 0.0)
        + Vector3::new(droll, 0.0, 0.0)
}

/// World linear acceleration: forward speed v(t) along the yaw heading.
fn world_acc(t: f64) -> Vector3<f64> {
    let ([yaw, _, _], [dyaw, _, _]) = robot_angles(t);
    let m = moving(t);
    let tm = t - REST_S;
    let v = m * (0.3 + 0.1 * (0.5 * tm).sin());
    let dv = moving_rate(t) * (0.3 + 0.1 * (0.5 * tm).sin()) + m * 0.05 * (0.5 * tm).cos();
    let h = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let left = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    dv * h + v * dyaw * left
}

/// Mount from the phone axes' directions in the robot frame (x forward, y left, z up).
fn mount(phone_y: [f64; 3], phone_z: [f64; 3]) -> Rotation3<f64> {
    let y = Vector3::from(phone_y).normalize();
    let z = Vector3::from(phone_z).normalize();
    let x = y.cross(&z);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

fn mounts() -> Vec<(&'static str, Rotation3<f64>)> {
    let c = (30f64).to_radians().cos();
    let s = (30f64).to_radians().sin();
    vec![
        // screen facing backwards, rear camera looking forward
        ("portrait", mount([0.0, 0.0, 1.0], [-1.0, 0.0, 0.0])),
        ("landscape", mount([0.0, 1.0, 0.0], [-1.0, 0.0, 0.0])),
        ("portrait upside down", mount([0.0, 0.0, -1.0], [-1.0, 0.0, 0.0])),
        // camera looking forward and 30° down
        ("portrait camera tilted down", mount([s, 0.0, c], [-c, 0.0, s])),
        ("flat face up", mount([1.0, 0.0, 0.0], [0.0, 0.0, 1.0])),
        // landscape, camera looking left at the shelves
        ("landscape looking left", mount([-1.0, 0.0, 0.0], [0.0, -1.0, 0.0])),
    ]
}

struct Run {
    acc: Vec<Vector3<f64>>,
}

fn run(mount: &Rotation3<f64>) -> Run {
    let dt = 1.0 / RATE_HZ;
    let n = (DURATION_S * RATE_HZ) as usize;
    let mut pre = Preprocessor::new(PreprocessConfig::default()).expect("default config");
    let mut acc = Vec::with_capacity(n);
    for k in 0..n {
        let t0 = k as f64 * dt;
        // the filter holds gyr_k over [t_k, t_k + dt) and applies acc_k at the end of it
        let gyr_phone = mount.inverse() * robot_rate_body(t0 + 0.5 * dt);
        let t1 = t0 + dt;
        let r_phone = robot_rotation(t1) * mount;
        let acc_phone = r_phone.inverse() * (world_acc(t1) + Vector3::new(0.0, 0.0, G));
        let s =
            pre.push(1_000_000_000 + k as u64 * 20_000_000, acc_phone, gyr_phone).expect("finite");
        acc.push(s.acc);
    }
    Run { acc }
}

/// The constant yaw that best maps `b` onto `a` (least squares on the horizontal components),
/// and the largest and RMS residual after applying it (3D).
fn best_yaw(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> (f64, f64, f64) {
    let (mut s, mut c) = (0.0, 0.0);
    for (p, q) in a.iter().zip(b) {
        let (p2, q2) = (Vector2::new(p.x, p.y), Vector2::new(q.x, q.y));
        c += p2.dot(&q2);
        s += q2.x * p2.y - q2.y * p2.x;
    }
    let yaw = s.atan2(c);
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let (mut max, mut sum2) = (0.0f64, 0.0);
    for (p, q) in a.iter().zip(b) {
        let e = (p - rz * q).norm();
        max = max.max(e);
        sum2 += e * e;
    }
    (yaw, max, (sum2 / a.len() as f64).sqrt())
}

#[test]
fn mounts_agree_up_to_a_constant_yaw() {
    let runs: Vec<_> = mounts().into_iter().map(|(name, m)| (name, run(&m))).collect();
    let (_, base) = &runs[0];
    // sanity: the motion is lively enough to matter
    let peak_h = base.acc.iter().map(|a| a.xy().norm()).fold(0.0, f64::max);
    assert!(peak_h > 0.4, "horizontal acceleration too small to test: {peak_h}");
    for (name, r) in &runs[1..] {
        let (yaw, max, rms) = best_yaw(&base.acc, &r.acc);
        println!("{name:<30} yaw {:>8.3}°  max {max:.2e}  rms {rms:.2e} m/s²", yaw.to_degrees());
        assert!(max < 0.02 && rms < 0.005, "{name}: after best yaw max {max} m/s², rms {rms} m/s²");
    }
}

#[test]
fn hacf_acceleration_is_the_true_specific_force_up_to_a_constant_yaw() {
    let dt = 1.0 / RATE_HZ;
    let (_, m) = &mounts()[0];
    let r = run(m);
    let truth: Vec<_> = (0..r.acc.len())
        .map(|k| world_acc((k + 1) as f64 * dt) + Vector3::new(0.0, 0.0, G))
        .collect();
    let (yaw, max, rms) = best_yaw(&truth, &r.acc);
    println!("vs truth: yaw {:.3}°, max {max:.3} m/s², rms {rms:.3} m/s²", yaw.to_degrees());
    // VQF's inclination lags under sustained acceleration (tau_acc = 3 s): about 0.4° rms here
    assert!(max < 0.2 && rms < 0.1, "max {max} rms {rms}");
    // portrait, camera forward: the HACF x axis is the robot's initial forward direction
    assert!(yaw.abs() < 0.5f64.to_radians(), "yaw {}", yaw.to_degrees());
}
