//! Rigid-body kinematics of the robot and the phone mounted on it: the pure functions that turn
//! the robot's motion into what an ideal IMU in the phone reads.
//!
//! Frames (REP-103): `world` z up; `base_link` x forward, y left, z up; `phone` the phone's own
//! axes (x right across the screen, y up along it, z out of the screen); the camera's optical
//! frame x right, y down, z forward. Gravity is `(0, 0, −g)` in `world`; an accelerometer at
//! rest reads `+g` on the axis pointing up.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// Standard gravity, m/s².
pub const STANDARD_GRAVITY: f64 = 9.806_65;

/// The robot's full motion state at one instant, in `world`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    /// `base_link` origin, m.
    pub position: Vector3<f64>,
    /// `base_link` velocity, m/s.
    pub velocity: Vector3<f64>,
    /// `base_link` origin acceleration, m/s².
    pub acceleration: Vector3<f64>,
    /// Orientation `world ← base_link`.
    pub rotation: Rotation3<f64>,
    /// Angular velocity of `base_link`, expressed in `world`, rad/s.
    pub omega: Vector3<f64>,
    /// Angular acceleration, in `world`, rad/s².
    pub alpha: Vector3<f64>,
}

/// Euler angles (ZYX: yaw, pitch, roll) with their first and second derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Attitude {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
    pub yaw_rate: f64,
    pub pitch_rate: f64,
    pub roll_rate: f64,
    pub yaw_acc: f64,
    pub pitch_acc: f64,
    pub roll_acc: f64,
}

impl Attitude {
    /// `world ← base_link` = Rz(yaw) Ry(pitch) Rx(roll).
    pub fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(self.roll, self.pitch, self.yaw)
    }

    /// Angular velocity and acceleration in `world`.
    ///
    /// ω = ψ̇ ez + Rz ϑ̇ ey + Rz Ry φ̇ ex, and its time derivative, using d/dt(R v) = ω_R × (R v)
    /// for each partial rotation.
    pub fn omega_alpha(&self) -> (Vector3<f64>, Vector3<f64>) {
        let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), self.yaw);
        let rzy = rz * Rotation3::from_axis_angle(&Vector3::y_axis(), self.pitch);
        let ez = Vector3::z();
        let ey_w = rz * Vector3::y();
        let ex_w = rzy * Vector3::x();
        let w_z = ez * self.yaw_rate;
        let w_zy = w_z + ey_w * self.pitch_rate;
        let omega = w_zy + ex_w * self.roll_rate;
        let alpha = ez * self.yaw_acc
            + ey_w * self.pitch_acc
            + w_z.cross(&(ey_w * self.pitch_rate))
            + ex_w * self.roll_acc
            + w_zy.cross(&(ex_w * self.roll_rate));
        (omega, alpha)
    }
}

/// How the phone sits on the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Phone (IMU) origin in `base_link`, m.
    pub lever_arm: Vector3<f64>,
    /// `base_link ← phone`.
    pub rotation: Rotation3<f64>,
    /// `phone ← camera optical`.
    pub camera: Rotation3<f64>,
}

/// What an ideal (error-free) IMU reads, in the phone frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    /// Specific force, m/s².
    pub specific_force: Vector3<f64>,
    /// Angular rate, rad/s.
    pub angular_rate: Vector3<f64>,
}

/// The phone's pose, velocity and acceleration in `world`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhoneState {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
    /// `world ← phone`.
    pub rotation: Rotation3<f64>,
}

/// The phone's motion: a point on a rigid body, r = R·l in `world`:
/// p = p_b + r, v = v_b + ω×r, a = a_b + α×r + ω×(ω×r).
pub fn phone_state(body: &BodyState, mount: &Mount) -> PhoneState {
    let r = body.rotation * mount.lever_arm;
    let w = body.omega;
    PhoneState {
        position: body.position + r,
        velocity: body.velocity + w.cross(&r),
        acceleration: body.acceleration + body.alpha.cross(&r) + w.cross(&w.cross(&r)),
        rotation: body.rotation * mount.rotation,
    }
}

/// Ideal IMU reading of the phone: f = Rᵀ(a − g), ω_phone = Rᵀ ω, with g = (0, 0, −`gravity`).
pub fn ideal_imu(body: &BodyState, mount: &Mount, gravity: f64) -> ImuReading {
    let p = phone_state(body, mount);
    let f_world = p.acceleration + Vector3::new(0.0, 0.0, gravity);
    let rt = p.rotation.inverse();
    ImuReading { specific_force: rt * f_world, angular_rate: rt * body.omega }
}

/// `base_link ← phone` for a mount orientation with the camera facing forward, then turned by
/// `yaw` about base z, tilted by `tilt` about base y (positive looks down) and rolled by `roll`.
pub fn mount_rotation(
    orientation: PhoneOrientation,
    yaw: f64,
    tilt: f64,
    roll: f64,
) -> Rotation3<f64> {
    let nominal = orientation.nominal();
    let pert = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), tilt)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll);
    pert * nominal
}

/// How the phone stands on its mount (the rear camera always faces forward).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum PhoneOrientation {
    /// Upright: phone y up, x to the robot's right.
    Portrait,
    /// On its side, phone x up, y to the robot's left.
    LandscapeLeft,
    /// On its other side, phone x down, y to the robot's right.
    LandscapeRight,
}

impl PhoneOrientation {
    /// `base_link ← phone` with no mounting error.
    pub fn nominal(self) -> Rotation3<f64> {
        // Columns: the phone's x, y, z axes expressed in base_link.
        let m = match self {
            PhoneOrientation::Portrait => {
                Matrix3::new(0.0, 0.0, -1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
            }
            PhoneOrientation::LandscapeLeft => {
                Matrix3::new(0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0)
            }
            PhoneOrientation::LandscapeRight => {
                Matrix3::new(0.0, 0.0, -1.0, 0.0, -1.0, 0.0, -1.0, 0.0, 0.0)
            }
        };
        Rotation3::from_matrix_unchecked(m)
    }

    /// `phone ← camera optical` (x right, y down, z forward in the displayed image).
    pub fn camera(self) -> Rotation3<f64> {
        let m = match self {
            PhoneOrientation::Portrait => {
                Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)
            }
            PhoneOrientation::LandscapeLeft => {
                Matrix3::new(0.0, -1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
            }
            PhoneOrientation::LandscapeRight => {
                Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
            }
        };
        Rotation3::from_matrix_unchecked(m)
    }

    /// True when the displayed image is taller than wide.
    pub fn is_portrait(self) -> bool {
        matches!(self, PhoneOrientation::Portrait)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest(yaw: f64) -> BodyState {
        BodyState {
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            rotation: Rotation3::from_axis_angle(&Vector3::z_axis(), yaw),
            omega: Vector3::zeros(),
            alpha: Vector3::zeros(),
        }
    }

    #[test]
    fn nominal_mounts_are_rotations_with_camera_forward() {
        for o in [
            PhoneOrientation::Portrait,
            PhoneOrientation::LandscapeLeft,
            PhoneOrientation::LandscapeRight,
        ] {
            let r = o.nominal();
            assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
            assert!((r.matrix() * r.matrix().transpose() - Matrix3::identity()).norm() < 1e-12);
            let c = o.camera();
            assert!((c.matrix().determinant() - 1.0).abs() < 1e-12);
            // Optical z (forward) is base x; optical y (down) is base −z.
            let fwd = r * c * Vector3::z();
            assert!((fwd - Vector3::x()).norm() < 1e-12, "{o:?}");
            let down = r * c * Vector3::y();
            assert!((down + Vector3::z()).norm() < 1e-12, "{o:?}");
        }
        // Portrait: phone y is up; landscape-left: phone x is up.
        assert!(
            (PhoneOrientation::Portrait.nominal() * Vector3::y() - Vector3::z()).norm() < 1e-12
        );
        assert!(
            (PhoneOrientation::LandscapeLeft.nominal() * Vector3::x() - Vector3::z()).norm()
                < 1e-12
        );
    }

    #[test]
    fn at_rest_reads_gravity_up_and_no_rate() {
        let mount = Mount {
            lever_arm: Vector3::new(0.1, -0.05, 0.12),
            rotation: mount_rotation(PhoneOrientation::Portrait, 0.2, 0.05, 0.01),
            camera: PhoneOrientation::Portrait.camera(),
        };
        let r = ideal_imu(&at_rest(1.0), &mount, STANDARD_GRAVITY);
        assert!((r.specific_force.norm() - STANDARD_GRAVITY).abs() < 1e-12);
        let up_in_phone = mount.rotation.inverse() * Vector3::z();
        assert!((r.specific_force - up_in_phone * STANDARD_GRAVITY).norm() < 1e-12);
        assert!(r.angular_rate.norm() < 1e-15);
    }

    #[test]
    fn constant_turn_rate_and_centripetal_term() {
        let w = 1.3;
        let lever = Vector3::new(0.12, 0.05, 0.1);
        let mount = Mount {
            lever_arm: lever,
            rotation: PhoneOrientation::LandscapeLeft.nominal(),
            camera: PhoneOrientation::LandscapeLeft.camera(),
        };
        let mut b = at_rest(0.4);
        b.omega = Vector3::new(0.0, 0.0, w);
        let r = ideal_imu(&b, &mount, STANDARD_GRAVITY);
        // Rate: |ω| on the phone axis that points up (x in landscape-left).
        assert!((r.angular_rate - Vector3::new(w, 0.0, 0.0)).norm() < 1e-12);
        // Specific force: gravity up plus −ω² r_horizontal (towards the turn centre), in base axes.
        let horiz = Vector3::new(lever.x, lever.y, 0.0);
        let expected_base = -horiz * w * w + Vector3::new(0.0, 0.0, STANDARD_GRAVITY);
        let got_base = mount.rotation * r.specific_force;
        assert!((got_base - expected_base).norm() < 1e-12, "{got_base} vs {expected_base}");
        // Tangential term under angular acceleration: α × r.
        b.omega = Vector3::zeros();
        b.alpha = Vector3::new(0.0, 0.0, 2.0);
        let r = ideal_imu(&b, &mount, STANDARD_GRAVITY);
        let got_base = mount.rotation * r.specific_force;
        let tang = Vector3::new(-lever.y, lever.x, 0.0) * 2.0;
        assert!((got_base - tang - Vector3::new(0.0, 0.0, STANDARD_GRAVITY)).norm() < 1e-12);
    }

    #[test]
    fn euler_rates_match_finite_differences() {
        let att = |t: f64| Attitude {
            yaw: 0.3 + 0.8 * t,
            pitch: 0.01 * (20.0 * t).sin(),
            roll: 0.02 * (13.0 * t).cos(),
            yaw_rate: 0.8,
            pitch_rate: 0.2 * (20.0 * t).cos(),
            roll_rate: -0.26 * (13.0 * t).sin(),
            yaw_acc: 0.0,
            pitch_acc: -4.0 * (20.0 * t).sin(),
            roll_acc: -3.38 * (13.0 * t).cos(),
        };
        let t = 0.37;
        let h = 1e-6;
        let (w, a) = att(t).omega_alpha();
        // Rdot Rᵀ = [ω]×
        let r0 = att(t - h).rotation();
        let r1 = att(t + h).rotation();
        let rdot = (r1.matrix() - r0.matrix()) / (2.0 * h);
        let skew = rdot * att(t).rotation().matrix().transpose();
        let w_fd = Vector3::new(skew[(2, 1)], skew[(0, 2)], skew[(1, 0)]);
        assert!((w - w_fd).norm() < 1e-7, "{w} vs {w_fd}");
        let (w0, _) = att(t - h).omega_alpha();
        let (w1, _) = att(t + h).omega_alpha();
        let a_fd = (w1 - w0) / (2.0 * h);
        assert!((a - a_fd).norm() < 1e-6, "{a} vs {a_fd}");
    }
}
