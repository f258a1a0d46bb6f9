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
//! The same mirrors as the recorder's (`piggyback_recording::mirror`), so the live view and a
//! recording opened in Foxglove look the same. Pictures are not on the fleet keys (a robot's
//! captures stay on its disk and in its recording).
//!
//! Clients: the Foxglove SDK's server speaks `foxglove.sdk.v1` (and `.v1.1`); Lichtblick and
//! older Foxglove offer only `foxglove.websocket.v1`, the same protocol under its former name
//! (the Foxglove developers' stance, 2025). So the view listens itself and hands each
//! connection to the SDK's server on a loopback port of its own, renaming that one header of the
//! handshake both ways for a client that offers only the former name; everything after the
//! handshake passes unchanged. A client that joins late (or subscribes to a channel late) gets
//! the latest trajectory, loop-closed trajectory, map and pose at once, not at the robot's next
//! one: the view keeps them and logs them to that client alone when it subscribes.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foxglove::messages::{FrameTransform, PoseInFrame, PosesInFrame, SceneUpdate};
use foxglove::websocket::{ChannelView, Client, ServerListener};
use piggyback_proto::names::{self, foxglove as fx};
use piggyback_proto::pb;
use piggyback_recording::mirror;
use prost::Message;
use zenoh::Wait;

/// The protocol's current name (the SDK's server) and its former one (Lichtblick, older
/// Foxglove).
const SDK_V1: &str = "foxglove.sdk.v1";
const WEBSOCKET_V1: &str = "foxglove.websocket.v1";
/// Longest handshake head read.
const MAX_HEAD: usize = 16 * 1024;

/// The latest of each channel, logged again to a client that subscribes late.
#[derive(Default)]
struct Latest {
    pose: Option<(pb::Pose2D, u64)>,
    trajectory: Option<(PosesInFrame, u64)>,
    refined: Option<(PosesInFrame, u64)>,
    map: Option<(SceneUpdate, u64)>,
}

/// Subscriptions to serve the latest to: (client's sink, channel topic).
#[derive(Default)]
struct Joiners(Mutex<Vec<(foxglove::SinkId, String)>>);

impl ServerListener for Joiners {
    fn on_subscribe(&self, client: Client, channel: ChannelView) {
        if let Some(sink) = client.sink_id() {
            lock(&self.0).push((sink, channel.topic().to_string()));
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    match m.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    }
}

struct Channels {
    pose: foxglove::Channel<PoseInFrame>,
    tf: foxglove::Channel<FrameTransform>,
    traj: foxglove::Channel<PosesInFrame>,
    refined: foxglove::Channel<PosesInFrame>,
    map: foxglove::Channel<SceneUpdate>,
}

impl Channels {
    /// Logs the latest of `topic` (every channel: `None`) to `sink` (every client: `None`).
    fn log(&self, l: &Latest, topic: Option<&str>, sink: Option<foxglove::SinkId>) {
        let meta = |t: u64| foxglove::PartialMetadata::with_log_time(t);
        let wants = |t: &str| topic.is_none_or(|x| x == t);
        if let Some((p, t)) = &l.pose {
            if wants(fx::POSE) {
                self.pose.log_with_meta_to_sink(&mirror::pose_in_frame(p), meta(*t), sink);
            }
            if wants(fx::TF) {
                let tf = mirror::frame_transform(p, "base_link");
                self.tf.log_with_meta_to_sink(&tf, meta(*t), sink);
            }
        }
        if let Some((m, t)) = &l.trajectory
            && wants(fx::TRAJECTORY)
        {
            self.traj.log_with_meta_to_sink(m, meta(*t), sink);
        }
        if let Some((m, t)) = &l.refined
            && wants(fx::TRAJECTORY_REFINED)
        {
            self.refined.log_with_meta_to_sink(m, meta(*t), sink);
        }
        if let Some((m, t)) = &l.map
            && wants(fx::MAP)
        {
            self.map.log_with_meta_to_sink(m, meta(*t), sink);
        }
    }
}

/// Serves `store`/`robot` on `listen` until `stop` is set.
pub fn view(
    session: &zenoh::Session,
    store: &str,
    robot: &str,
    listen: std::net::SocketAddr,
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    names::check_key_chunk("store", store)?;
    names::check_key_chunk("robot", robot)?;
    let front = TcpListener::bind(listen)
        .map_err(|e| anyhow::anyhow!("view: cannot serve on {listen}: {e}"))?;
    front.set_nonblocking(true)?;
    let joiners = Arc::new(Joiners::default());
    let server = foxglove::WebSocketServer::new()
        .name(format!("piggyback {store}/{robot}"))
        .bind("127.0.0.1", 0)
        .listener(joiners.clone())
        .start_blocking()
        .map_err(|e| anyhow::anyhow!("view: cannot start the Foxglove server: {e}"))?;
    let inner = std::net::SocketAddr::from(([127, 0, 0, 1], server.port()));
    let ch = Arc::new(Channels {
        pose: foxglove::Channel::new(fx::POSE),
        tf: foxglove::Channel::new(fx::TF),
        traj: foxglove::Channel::new(fx::TRAJECTORY),
        refined: foxglove::Channel::new(fx::TRAJECTORY_REFINED),
        map: foxglove::Channel::new(fx::MAP),
    });
    let latest = Arc::new(Mutex::new(Latest::default()));
    let prefix = format!("{}/{store}/{robot}", names::FLEET_ROOT);
    let topic = |t: &names::Stream| t.fleet.unwrap_or("");
    let (pose_t, traj_t, map_t) =
        (topic(&names::POSE), topic(&names::TRAJECTORY), topic(&names::MAP));
    let (l, c) = (latest.clone(), ch.clone());
    let show = Arc::new(move |key: &str, bytes: &[u8]| {
        let Some(t) = key.rsplit('/').next() else { return };
        let mut l = lock(&l);
        if t == pose_t {
            let Ok(p) = pb::Pose2D::decode(bytes) else { return };
            let t_ns = p.t_ns;
            l.pose = Some((p, t_ns));
            let one = Latest { pose: l.pose.clone(), ..Latest::default() };
            c.log(&one, None, None);
        } else if t == traj_t {
            let Ok(tr) = pb::Trajectory::decode(bytes) else { return };
            let t_ns = tr.poses.last().map_or(0, |p| p.t_ns);
            let m = Some((mirror::poses_in_frame(&tr, t_ns), t_ns));
            let one = if tr.refined {
                l.refined = m;
                Latest { refined: l.refined.clone(), ..Latest::default() }
            } else {
                l.trajectory = m;
                Latest { trajectory: l.trajectory.clone(), ..Latest::default() }
            };
            c.log(&one, None, None);
        } else if t == map_t {
            let Ok(m) = pb::ObjectMap::decode(bytes) else { return };
            l.map = Some((mirror::scene_update(&m, m.t_ns), m.t_ns));
            let one = Latest { map: l.map.clone(), ..Latest::default() };
            c.log(&one, None, None);
        }
    });
    let live = show.clone();
    let sub = session
        .declare_subscriber(format!("{prefix}/**"))
        .callback(move |s| live(s.key_expr().as_ref(), &s.payload().to_bytes()))
        .wait()
        .map_err(|e| anyhow::anyhow!("view: cannot subscribe to {prefix}/**: {e}"))?;
    // what the robot (or a router's store) has already: its latest pose, trajectory and map
    for t in [pose_t, traj_t, map_t] {
        if let Ok(replies) =
            session.get(format!("{prefix}/{t}")).timeout(Duration::from_secs(3)).wait()
        {
            while let Ok(r) = replies.recv() {
                if let Ok(s) = r.result() {
                    show(s.key_expr().as_ref(), &s.payload().to_bytes());
                }
            }
        }
    }
    tracing::info!(%listen, robot = %prefix, "Foxglove live view: connect Foxglove or Lichtblick to ws://{listen}");
    while !stop.load(Ordering::Relaxed) {
        match front.accept() {
            Ok((conn, peer)) => {
                let spawned =
                    std::thread::Builder::new().name("view-conn".into()).spawn(move || {
                        if let Err(e) = pass(conn, inner) {
                            tracing::debug!(%peer, "view: connection ended: {e}");
                        }
                    });
                if let Err(e) = spawned {
                    tracing::warn!("view: cannot serve a connection: {e}");
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("view: accept failed: {e}");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
        let due: Vec<_> = std::mem::take(&mut *lock(&joiners.0));
        if !due.is_empty() {
            let l = lock(&latest);
            for (sink, topic) in due {
                ch.log(&l, Some(&topic), Some(sink));
            }
        }
    }
    drop(sub);
    let _ = server.stop();
    Ok(())
}

/// Reads an HTTP head (up to the blank line) from `s`: the head and what came after it.
fn read_head(s: &mut TcpStream) -> std::io::Result<(String, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Ok((String::from_utf8_lossy(&buf).into_owned(), rest));
        }
        if buf.len() > MAX_HEAD {
            return Err(std::io::Error::other("a handshake head over 16 KiB"));
        }
        let n = s.read(&mut chunk)?;
        if n == 0 {
            return Err(std::io::Error::other("closed during the handshake"));
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// The head with every `Sec-WebSocket-Protocol` header replaced by `name: value`.
fn with_protocol(head: &str, value: &str) -> String {
    head.split("\r\n")
        .map(|line| match line.split_once(':') {
            Some((k, _)) if k.trim().eq_ignore_ascii_case("sec-websocket-protocol") => {
                format!("Sec-WebSocket-Protocol: {value}")
            }
            _ => line.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\r\n")
}

/// Whether a client's handshake offers only the protocol's former name (see the module docs).
fn offers_only_former_name(head: &str) -> bool {
    let offered: Vec<&str> = head
        .split("\r\n")
        .filter_map(|l| l.split_once(':'))
        .filter(|(k, _)| k.trim().eq_ignore_ascii_case("sec-websocket-protocol"))
        .flat_map(|(_, v)| v.split(','))
        .map(str::trim)
        .collect();
    offered.contains(&WEBSOCKET_V1) && !offered.iter().any(|p| p.starts_with(SDK_V1))
}

/// One client connection: its handshake to the SDK's server (renamed where needed), then
/// bytes both ways until either side closes.
fn pass(mut client: TcpStream, inner: std::net::SocketAddr) -> std::io::Result<()> {
    client.set_nonblocking(false)?;
    client.set_read_timeout(Some(Duration::from_secs(10)))?;
    let (head, rest) = read_head(&mut client)?;
    let former = offers_only_former_name(&head);
    let head = if former { with_protocol(&head, SDK_V1) } else { head };
    let mut server = TcpStream::connect(inner)?;
    server.set_read_timeout(Some(Duration::from_secs(10)))?;
    server.write_all(head.as_bytes())?;
    server.write_all(&rest)?;
    let (answer, rest) = read_head(&mut server)?;
    let answer = if former { with_protocol(&answer, WEBSOCKET_V1) } else { answer };
    client.write_all(answer.as_bytes())?;
    client.write_all(&rest)?;
    client.set_read_timeout(None)?;
    server.set_read_timeout(None)?;
    let (mut c2, mut s2) = (client.try_clone()?, server.try_clone()?);
    let up = std::thread::Builder::new().name("view-up".into()).spawn(move || {
        let _ = std::io::copy(&mut c2, &mut s2);
        let _ = s2.shutdown(Shutdown::Both);
        let _ = c2.shutdown(Shutdown::Both);
    })?;
    let _ = std::io::copy(&mut server, &mut client);
    let _ = client.shutdown(Shutdown::Both);
    let _ = server.shutdown(Shutdown::Both);
    let _ = up.join();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_client_without_the_current_name_is_renamed() {
        let h =
            |p: &str| format!("GET / HTTP/1.1\r\nHost: x\r\nsec-websocket-protocol: {p}\r\n\r\n");
        assert!(offers_only_former_name(&h("foxglove.websocket.v1")));
        assert!(!offers_only_former_name(&h("foxglove.websocket.v1, foxglove.sdk.v1")));
        assert!(!offers_only_former_name(&h("foxglove.sdk.v1.1")));
        assert!(!offers_only_former_name(&h("chat")));
        let renamed = with_protocol(&h("foxglove.websocket.v1"), SDK_V1);
        assert!(renamed.contains("Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n"), "{renamed}");
        assert!(renamed.starts_with("GET / HTTP/1.1\r\nHost: x\r\n"));
        assert!(renamed.ends_with("\r\n\r\n"));
    }
}
