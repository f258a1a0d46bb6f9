//! A tiny deterministic IMU synthesiser for the odometry tests: a robot that rests at its dock,
//! then drives a gently curving path at a constant speed, with a phone standing upright on it
//! (portrait, rear camera looking forward). No dependency on the simulator crate.
#![allow(dead_code)]

use nalgebra::{Matrix3, Rotation3, Vector3};
use piggyback_proto::shm::ImuSample;

/// Ground truth of base_link at one sample.
#[derive(Debug, Clone, Copy)]
pub struct Truth {
    pub t_ns: u64,
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

pub const T0_NS: u64 = 1_700_000_000_000_000_000;

/// phone frame → base_link: phone -z (camera) forward, +y up, +x right.
pub fn mount() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
}

/// `rest_s` at rest, then `drive_s` of driving at `speed` m/s, yaw rate 0.15 + 0.08 sin(t/4)
/// rad/s; sampled at `rate_hz`. Small deterministic vibration on the accelerometer.
pub fn synth(rest_s: f64, drive_s: f64, rate_hz: f64, speed: f64) -> (Vec<ImuSample>, Vec<Truth>) {
    synth_with(0.0, rest_s, drive_s, rate_hz, speed)
}

/// As [`synth`], the robot starting at world yaw `yaw0`.
pub fn synth_with(
    yaw0: f64,
    rest_s: f64,
    drive_s: f64,
    rate_hz: f64,
    speed: f64,
) -> (Vec<ImuSample>, Vec<Truth>) {
    let n = ((rest_s + drive_s) * rate_hz) as usize;
    let dt = 1.0 / rate_hz;
    let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, yaw0);
    let mut imu = Vec::with_capacity(n);
    let mut truth = Vec::with_capacity(n);
    let m = mount();
    for i in 0..n {
        let t = i as f64 * dt;
        let moving = t >= rest_s;
        let td = t - rest_s;
        let (v, w) = if moving { (speed, 0.15 + 0.08 * (td / 4.0).sin()) } else { (0.0, 0.0) };
        // world-frame acceleration: centripetal v·w to the left of the heading
        let a_world = Vector3::new(-yaw.sin(), yaw.cos(), 0.0) * v * w;
        let r_world_phone = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * m;
        let vib = if moving { 0.05 * ((i as f64) * 1.7).sin() } else { 0.0 };
        let acc: Vector3<f64> = r_world_phone.inverse() * (a_world + Vector3::new(vib, 0.0, 9.81));
        let gyr: Vector3<f64> = r_world_phone.inverse() * Vector3::new(0.0, 0.0, w);
        let t_ns = T0_NS + (t * 1e9).round() as u64;
        imu.push(ImuSample { t_ns, seq: i as u64, acc: acc.into(), gyr: gyr.into() });
        truth.push(Truth { t_ns, x, y, yaw });
        // integrate to the next sample (midpoint heading)
        let mid = yaw + 0.5 * w * dt;
        x += v * mid.cos() * dt;
        y += v * mid.sin() * dt;
        yaw += w * dt;
    }
    (imu, truth)
}

/// The phone's world orientation for a robot at `yaw` (the mount of [`synth`]).
pub fn phone_orientation(yaw: f64) -> nalgebra::UnitQuaternion<f64> {
    nalgebra::UnitQuaternion::from_rotation_matrix(
        &(Rotation3::from_axis_angle(&Vector3::z_axis(), yaw) * mount()),
    )
}
