//! Shared planar math, in one place: z rotations of 2D/3D vectors, angle wrapping, yaw-only
//! quaternions, the Umeyama least-squares alignment (similarity or rigid) in 2D, and the
//! timestamped planar [`Pose`] with its interpolation.
//!
//! Why here, in the schema crate every other crate already depends on: the simulator (truth
//! yaws), the Foxglove mirrors, the ensemble (rotating windows and answers), the Kalman filter,
//! the baseline, the evaluation and the dataset exporter all rotate about z and compare yaws;
//! a second copy of any of this would be a second place to get a sign wrong. REP-103: x
//! forward, y left, z up, angles counter-clockwise about +z.

use std::f64::consts::PI;

use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::pb;

/// The 2x2 rotation by `theta` rad (counter-clockwise, REP-103: about +z).
pub fn rot2(theta: f64) -> Matrix2<f64> {
    let (s, c) = theta.sin_cos();
    Matrix2::new(c, -s, s, c)
}

/// `Z(v | theta)` for a 2D vector.
pub fn rotate2(v: &Vector2<f64>, theta: f64) -> Vector2<f64> {
    rot2(theta) * v
}

/// `Z(v | theta)` for a 3D vector: x and y turn about z, z is kept.
pub fn rotate3_z(v: &Vector3<f64>, theta: f64) -> Vector3<f64> {
    let xy = rotate2(&v.xy(), theta);
    Vector3::new(xy.x, xy.y, v.z)
}

/// `angle` wrapped into [-π, π).
pub fn wrap_angle(angle: f64) -> f64 {
    let a = (angle + PI).rem_euclid(2.0 * PI) - PI;
    // rem_euclid may return exactly 2π for tiny negative inputs after rounding
    if a >= PI { a - 2.0 * PI } else { a }
}

/// Yaw (rotation about +z) of the horizontal projection of `q · axis`, rad; `None` when that
/// projection is shorter than 1e-6 (the axis is vertical).
pub fn heading_of_axis(q: &UnitQuaternion<f64>, axis: &Vector3<f64>) -> Option<f64> {
    let a = q * axis;
    (a.xy().norm() > 1e-6).then(|| a.y.atan2(a.x))
}

/// Yaw (z-y-x Euler) of a quaternion, rad.
pub fn yaw_of(q: &UnitQuaternion<f64>) -> f64 {
    q.euler_angles().2
}

/// The yaw-only quaternion `(qx, qy, qz, qw)` of `yaw` (TUM/ROS order, w last).
pub fn yaw_quaternion_xyzw(yaw: f64) -> [f64; 4] {
    let (s, c) = (0.5 * yaw).sin_cos();
    [0.0, 0.0, s, c]
}

/// A 2D similarity `p ↦ s · R · p + t` (rigid when `scale == 1`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity2 {
    /// Rotation angle, rad.
    pub rotation: f64,
    /// Translation, m.
    pub translation: Vector2<f64>,
    /// Scale (1 for a rigid alignment).
    pub scale: f64,
}

impl Similarity2 {
    /// The identity.
    pub fn identity() -> Self {
        Self { rotation: 0.0, translation: Vector2::zeros(), scale: 1.0 }
    }

    /// Applies the transform to a point.
    pub fn apply(&self, p: &Vector2<f64>) -> Vector2<f64> {
        self.scale * rotate2(p, self.rotation) + self.translation
    }
}

/// Why an alignment could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    /// The two point sets differ in length.
    #[error("alignment: {source_len} source points but {target_len} target points")]
    LengthMismatch {
        /// Points to be moved.
        source_len: usize,
        /// Points to align to.
        target_len: usize,
    },
    /// Fewer than two points, or all source points identical (no rotation or scale defined).
    #[error("alignment: needs at least two distinct points, got {0}")]
    Degenerate(usize),
    /// A point with a NaN or infinite coordinate.
    #[error("alignment: point {0} is not finite")]
    NonFinite(usize),
}

/// Least-squares alignment of `source` onto `target` (Umeyama 1991): the similarity (or, with
/// `with_scale = false`, the rigid transform) minimising `Σ |target_i − T(source_i)|²`.
///
/// The rotation is guarded against reflections: when the cross-covariance has a negative
/// determinant the smaller singular direction is flipped (Umeyama's `S` matrix), so the
/// result is always a proper rotation.
pub fn umeyama(
    source: &[Vector2<f64>],
    target: &[Vector2<f64>],
    with_scale: bool,
) -> Result<Similarity2, AlignError> {
    if source.len() != target.len() {
        return Err(AlignError::LengthMismatch {
            source_len: source.len(),
            target_len: target.len(),
        });
    }
    let n = source.len();
    for (i, (a, b)) in source.iter().zip(target).enumerate() {
        if !(a.iter().chain(b.iter()).all(|v| v.is_finite())) {
            return Err(AlignError::NonFinite(i));
        }
    }
    if n < 2 {
        return Err(AlignError::Degenerate(n));
    }
    let nf = n as f64;
    let mu_s = source.iter().fold(Vector2::zeros(), |acc, p| acc + p) / nf;
    let mu_t = target.iter().fold(Vector2::zeros(), |acc, p| acc + p) / nf;
    let mut sigma = Matrix2::zeros();
    let mut var_s = 0.0;
    for (s, t) in source.iter().zip(target) {
        let ds = s - mu_s;
        let dt = t - mu_t;
        sigma += dt * ds.transpose();
        var_s += ds.norm_squared();
    }
    sigma /= nf;
    var_s /= nf;
    if var_s <= 1e-18 {
        return Err(AlignError::Degenerate(n));
    }
    let svd = sigma.svd(true, true);
    let (Some(u), Some(v_t)) = (svd.u, svd.v_t) else {
        return Err(AlignError::Degenerate(n));
    };
    let mut d = Matrix2::identity();
    if (u.determinant() * v_t.determinant()) < 0.0 {
        d[(1, 1)] = -1.0;
    }
    let r = u * d * v_t;
    let scale = if with_scale {
        (svd.singular_values.component_mul(&d.diagonal())).sum() / var_s
    } else {
        1.0
    };
    let rotation = r[(1, 0)].atan2(r[(0, 0)]);
    let translation = mu_t - scale * (r * mu_s);
    Ok(Similarity2 { rotation, translation, scale })
}

/// A planar pose with a timestamp (base_link in its world frame, or an estimate of it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// ns since the Unix epoch.
    pub t_ns: u64,
    /// m.
    pub x: f64,
    /// m.
    pub y: f64,
    /// rad.
    pub yaw: f64,
}

impl Pose {
    /// Position.
    pub fn xy(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

impl From<&pb::Pose2D> for Pose {
    fn from(p: &pb::Pose2D) -> Self {
        Pose { t_ns: p.t_ns, x: p.x, y: p.y, yaw: p.yaw }
    }
}

/// Interpolates `traj` (sorted by time) at `t_ns`: linear in position, shortest arc in yaw.
/// `None` outside or across a hole longer than `max_gap_ns` on either side; a time just
/// outside the trajectory (within `max_gap_ns` of its end) takes the end pose.
pub fn interpolate(traj: &[Pose], t_ns: u64, max_gap_ns: u64) -> Option<Pose> {
    let i = traj.partition_point(|p| p.t_ns < t_ns);
    if i < traj.len() && traj[i].t_ns == t_ns {
        return Some(traj[i]);
    }
    if i == 0 || i == traj.len() {
        let near = if i == 0 { traj.first()? } else { traj.last()? };
        return (near.t_ns.abs_diff(t_ns) <= max_gap_ns).then_some(Pose { t_ns, ..*near });
    }
    let (a, b) = (&traj[i - 1], &traj[i]);
    if t_ns - a.t_ns > max_gap_ns || b.t_ns - t_ns > max_gap_ns {
        return None;
    }
    let f = (t_ns - a.t_ns) as f64 / (b.t_ns - a.t_ns) as f64;
    Some(Pose {
        t_ns,
        x: a.x + f * (b.x - a.x),
        y: a.y + f * (b.y - a.y),
        yaw: wrap_angle(a.yaw + f * wrap_angle(b.yaw - a.yaw)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap() {
        assert!((wrap_angle(3.0 * PI) + PI).abs() < 1e-12);
        assert!((wrap_angle(-PI) + PI).abs() < 1e-12);
        assert!((wrap_angle(PI) + PI).abs() < 1e-12);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-15);
        assert!((wrap_angle(-7.0) - (-7.0 + 2.0 * PI)).abs() < 1e-12);
        for i in -100..100 {
            let a = wrap_angle(i as f64 * 0.37);
            assert!((-PI..PI).contains(&a));
        }
    }

    #[test]
    fn rotations() {
        let v = rotate2(&Vector2::new(1.0, 0.0), PI / 2.0);
        assert!((v - Vector2::new(0.0, 1.0)).norm() < 1e-12);
        let w = rotate3_z(&Vector3::new(1.0, 2.0, 3.0), 0.7);
        assert!((w.z - 3.0).abs() < 1e-15);
        assert!((rotate2(&w.xy(), -0.7) - Vector2::new(1.0, 2.0)).norm() < 1e-12);
        let q = yaw_quaternion_xyzw(1.2);
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        assert!((yaw_of(&uq) - 1.2).abs() < 1e-12);
        assert!((heading_of_axis(&uq, &Vector3::x()).unwrap() - 1.2).abs() < 1e-12);
        assert!(heading_of_axis(&uq, &Vector3::z()).is_none());
    }

    fn cloud() -> Vec<Vector2<f64>> {
        (0..20).map(|i| Vector2::new((i as f64 * 0.9).sin() * 3.0, i as f64 * 0.2)).collect()
    }

    #[test]
    fn umeyama_recovers_a_similarity() {
        let src = cloud();
        let truth = Similarity2 { rotation: 2.5, translation: Vector2::new(1.0, -4.0), scale: 1.7 };
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let t = umeyama(&src, &dst, true).unwrap();
        assert!((t.rotation - 2.5).abs() < 1e-9, "{t:?}");
        assert!((t.scale - 1.7).abs() < 1e-9);
        assert!((t.translation - truth.translation).norm() < 1e-9);
        let r = umeyama(&src, &dst, false).unwrap();
        assert_eq!(r.scale, 1.0);
        assert!((r.rotation - 2.5).abs() < 1e-9);
    }

    #[test]
    fn umeyama_never_reflects() {
        // target is the mirror image of the source: the best proper rotation, not a reflection
        let src = cloud();
        let dst: Vec<_> = src.iter().map(|p| Vector2::new(p.x, -p.y)).collect();
        let t = umeyama(&src, &dst, true).unwrap();
        assert!(t.scale.is_finite());
        let r = rot2(t.rotation);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        assert!(matches!(umeyama(&src[..1], &dst[..1], true), Err(AlignError::Degenerate(1))));
        assert!(matches!(umeyama(&src, &dst[..3], true), Err(AlignError::LengthMismatch { .. })));
        let same = vec![Vector2::new(1.0, 1.0); 5];
        assert!(matches!(umeyama(&same, &same, true), Err(AlignError::Degenerate(5))));
    }

    #[test]
    fn pose_interpolation() {
        let traj = [
            Pose { t_ns: 100, x: 0.0, y: 0.0, yaw: 3.0 },
            Pose { t_ns: 200, x: 1.0, y: -2.0, yaw: -3.0 },
            Pose { t_ns: 1000, x: 5.0, y: 5.0, yaw: 0.0 },
        ];
        let p = interpolate(&traj, 150, 100).unwrap();
        assert!((p.x - 0.5).abs() < 1e-12 && (p.y + 1.0).abs() < 1e-12);
        // shortest arc through ±π, not through 0
        assert!(wrap_angle(p.yaw - PI).abs() < 1e-12, "{p:?}");
        assert_eq!(interpolate(&traj, 200, 0), Some(traj[1]));
        assert_eq!(interpolate(&traj, 500, 100), None, "hole of 800 ns");
        assert_eq!(interpolate(&traj, 50, 60), Some(Pose { t_ns: 50, ..traj[0] }));
        assert_eq!(interpolate(&traj, 50, 40), None);
        assert_eq!(interpolate(&traj, 1050, 60).map(|p| p.x), Some(5.0));
        assert_eq!(interpolate(&[], 1, u64::MAX), None);
        let pb = pb::Pose2D { t_ns: 7, x: 1.0, y: 2.0, yaw: 0.5, ..Default::default() };
        assert_eq!(Pose::from(&pb), Pose { t_ns: 7, x: 1.0, y: 2.0, yaw: 0.5 });
        assert_eq!(Pose::from(&pb).xy(), Vector2::new(1.0, 2.0));
    }
}
