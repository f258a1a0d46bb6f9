//! `piggyback view --store S --robot R`: one robot live in Foxglove. It subscribes to the robot's
//! fleet keys (through its store router, or the daemon's own listen endpoint) and serves them
//! through Foxglove's WebSocket protocol (the Foxglove SDK's server, loopback by default). Open
//! Foxglove, connect to `ws://127.0.0.1:8765`, and the 3D panel shows the robot:
//!
//! | channel | from | schema |
//! |---|---|---|
//! | `/foxglove/pose` | `…/pose` | `foxglove.PoseInFrame` (frame `odom`) |
//! | `/tf` | `…/pose` | `foxglove.FrameTransform` `odom` → `base_link` |
//! | `/foxglove/trajectory`, `/foxglove/trajectory_refined` | `…/trajectory` | `foxglove.PosesInFrame` |
//! | `/foxglove/map` | `…/map` | `foxglove.SceneUpdate`: a labelled sphere per item |
//!
//! The same mirrors as the recorder's (`piggyback_proto::mirror`), so the live view and a
//! recording opened in Foxglove look the same. Pictures are not on the fleet keys (a robot's
//! captures stay on its disk and in its recording).

use std::sync::atomic::{AtomicBool, Ordering};

use foxglove::messages::{FrameTransform, PoseInFrame, PosesInFrame, SceneUpdate};
use piggyback_proto::names::{self, foxglove as fx};
use piggyback_proto::{mirror, pb};
use prost::Message;
use zenoh::Wait;

/// Serves `store`/`robot` on `listen` until `stop` is set.
pub fn view(
    session: &zenoh::Session,
    store: &str,
    robot: &str,
    listen: std::net::SocketAddr,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    let server = foxglove::WebSocketServer::new()
        .name(format!("piggyback {store}/{robot}"))
        .bind(listen.ip().to_string(), listen.port())
        .start_blocking()
        .map_err(|e| anyhow::anyhow!("view: cannot serve on {listen}: {e}"))?;
    let pose = foxglove::Channel::<PoseInFrame>::new(fx::POSE);
    let tf = foxglove::Channel::<FrameTransform>::new(fx::TF);
    let traj = foxglove::Channel::<PosesInFrame>::new(fx::TRAJECTORY);
    let refined = foxglove::Channel::<PosesInFrame>::new(fx::TRAJECTORY_REFINED);
    let map = foxglove::Channel::<SceneUpdate>::new(fx::MAP);
    names::check_key_chunk("store", store)?;
    names::check_key_chunk("robot", robot)?;
    let prefix = format!("{}/{store}/{robot}", names::FLEET_ROOT);
    let topic = |t: &names::Stream| t.fleet.unwrap_or("");
    let (pose_t, traj_t, map_t) =
        (topic(&names::POSE), topic(&names::TRAJECTORY), topic(&names::MAP));
    let show = std::sync::Arc::new(move |key: &str, bytes: &[u8]| {
        let Some(t) = key.rsplit('/').next() else { return };
        if t == pose_t {
            if let Ok(p) = pb::Pose2D::decode(bytes) {
                pose.log_with_time(&mirror::pose_in_frame(&p), p.t_ns);
                tf.log_with_time(&mirror::frame_transform(&p, "base_link"), p.t_ns);
            }
        } else if t == traj_t {
            if let Ok(tr) = pb::Trajectory::decode(bytes) {
                let t_ns = tr.poses.last().map_or(0, |p| p.t_ns);
                let ch = if tr.refined { &refined } else { &traj };
                ch.log_with_time(&mirror::poses_in_frame(&tr, t_ns), t_ns);
            }
        } else if t == map_t
            && let Ok(m) = pb::ObjectMap::decode(bytes)
        {
            let t_ns = m.t_ns;
            map.log_with_time(&mirror::scene_update(&m, t_ns), t_ns);
        }
    });
    let live = show.clone();
    let sub = session
        .declare_subscriber(format!("{prefix}/**"))
        .callback(move |s| live(s.key_expr().as_ref(), &s.payload().to_bytes()))
        .wait()
        .map_err(|e| anyhow::anyhow!("view: cannot subscribe to {prefix}/**: {e}"))?;
    // what the robot (or a router's store) has already: its latest trajectory and map
    for t in [traj_t, map_t] {
        if let Ok(replies) =
            session.get(format!("{prefix}/{t}")).timeout(std::time::Duration::from_secs(3)).wait()
        {
            while let Ok(r) = replies.recv() {
                if let Ok(s) = r.result() {
                    show(s.key_expr().as_ref(), &s.payload().to_bytes());
                }
            }
        }
    }
    tracing::info!(%listen, robot = %prefix, "Foxglove live view: connect Foxglove to ws://{listen}");
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    drop(sub);
    let _ = server.stop();
    Ok(())
}
