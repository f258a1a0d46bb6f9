//! Foxglove well-known mirrors of our messages, so a recording opens in Foxglove with a 3D view
//! and no plug-in. REP-103: planar poses lie in the z = 0 plane, yaw about +z.

use foxglove::messages::{
    FrameTransform, Pose, PoseInFrame, PosesInFrame, Quaternion, Timestamp, Vector3,
};

use crate::geometry::yaw_quaternion_xyzw;
use crate::pb;

fn stamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

fn yaw_quat(yaw: f64) -> Quaternion {
    let [x, y, z, w] = yaw_quaternion_xyzw(yaw);
    Quaternion { x, y, z, w }
}

/// `Pose2D` → `foxglove.PoseInFrame`.
pub fn pose_in_frame(p: &pb::Pose2D) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(stamp(p.t_ns)),
        frame_id: if p.frame_id.is_empty() { "world".into() } else { p.frame_id.clone() },
        pose: Some(Pose {
            position: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
            orientation: Some(yaw_quat(p.yaw)),
        }),
    }
}

/// `Pose2D` → `foxglove.FrameTransform` parent (`world`) → `child`.
pub fn frame_transform(p: &pb::Pose2D, child: &str) -> FrameTransform {
    FrameTransform {
        timestamp: Some(stamp(p.t_ns)),
        parent_frame_id: if p.frame_id.is_empty() { "world".into() } else { p.frame_id.clone() },
        child_frame_id: child.to_string(),
        translation: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
        rotation: Some(yaw_quat(p.yaw)),
    }
}

/// `Trajectory` → `foxglove.PosesInFrame` stamped `t_ns`, in its poses' frame (`odom` live,
/// `map` refined).
pub fn poses_in_frame(t: &pb::Trajectory, t_ns: u64) -> PosesInFrame {
    let frame = t.poses.first().map(|p| p.frame_id.as_str()).filter(|f| !f.is_empty());
    PosesInFrame {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.unwrap_or(if t.refined { "map" } else { "odom" }).to_string(),
        poses: t
            .poses
            .iter()
            .map(|p| Pose {
                position: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
                orientation: Some(yaw_quat(p.yaw)),
            })
            .collect(),
    }
}
