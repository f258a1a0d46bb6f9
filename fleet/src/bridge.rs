//! The fleet bridge: stage outputs from the bus onto zenoh, and the daemon's queryables.
//!
//! Every stage output stream a stage declares with `publish = true` (its heartbeats carry the
//! declarations) is put on `piggyback/<store>/<robot>/<topic>` as protobuf (`application/protobuf`, the message name as the encoding's schema). Queryables:
//! * `…/status` — the daemon's health (`DaemonStatus`);
//! * `…/map` (`?item=NAME`: the items whose name matches, fuzzy, best first) and `…/trajectory` — the latest result;
//! * `…/store-map` (`?item=NAME` likewise) and `…/changes` — the store map and what the last run
//!   changed in it (with a `store-map` stage);
//! * `…/pose` — the last pose, for a monitor that joins late;
//! * `…/schema` — the `piggyback.v1` FileDescriptorSet, so any client can decode the rest.
//!
//! Resilience (client mode: a zenoh peer that connects to its store router only, so it opens
//! and runs while the router is down): the link is watched every 250 ms. While the router is
//! gone the run goes on and is recorded; the run events, trajectories, maps and captures put
//! meanwhile (and in the 12 s before the loss was seen: zenoh's 10 s lease closes a link that
//! died silently) are kept, in order (at most 20 000 messages or 64 MB, the oldest dropped
//! first), and put again, 200 per turn of the loop and before anything newer of those streams,
//! from 1.5 s after the router is back. Those streams' puts wait for room rather than drop. A
//! subscriber may so see a message twice (at least once); the ids in them (run id, capture id)
//! tell.
//!
//! Commands: a put on `…/cmd/end` (any payload; a UTF-8 payload is logged as the operator's
//! note) ends the open run at the source's next sample (`piggyback_sdk::runs`).
//!
//! The bridge is the daemon's one way out onto zenoh. Its embedded default is peer
//! mode listening on `tcp/127.0.0.1:7447` with multicast scouting off: a local client connects
//! with no router and nothing leaves the machine.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_sdk::bus::{Bus, BusOptions, OutputSubscriber};
use prost::Message;
use zenoh::Wait;
use zenoh::bytes::Encoding;

use piggyback_sdk::board::Board;

use crate::{FleetSection, ZenohMode, zenoh_config};

fn encoding(schema: &str) -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(schema)
}

fn lock(l: &Mutex<Latest>) -> std::sync::MutexGuard<'_, Latest> {
    match l.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    }
}

/// Latest results kept for the queryables.
#[derive(Default)]
struct Latest {
    map: Option<pb::ObjectMap>,
    trajectory: Option<Vec<u8>>,
    pose: Option<Vec<u8>>,
    /// The last run report of the loop closure.
    closure: Option<Vec<u8>>,
    /// The store map (the store-map stage's latest) and the last run's changes to it.
    store_map: Option<pb::StoreMap>,
    changes: Option<Vec<u8>>,
}

/// The streams the fleet must not lose: put again after the robot's router comes back.
const KEEP: [&Stream; 6] = [
    &names::CONTROL,
    &names::TRAJECTORY,
    &names::TRAJECTORY_REFINED,
    &names::CLOSURE,
    &names::MAP,
    &names::CAPTURE,
];
/// How far back a put counts as possibly lost when the router is seen gone: a link that dies
/// silently (Wi-Fi) is closed by zenoh's lease (10 s), then seen at the next check.
const RECENT: Duration = Duration::from_secs(12);
/// Messages re-put per turn of the bridge loop (the bus is read between turns).
const RESEND_PER_TURN: usize = 200;
/// Messages (and bytes) kept for re-publishing at most; the oldest go first.
const MISSED_MAX: usize = 20_000;
const MISSED_MAX_BYTES: usize = 64 << 20;

/// What was put while the router was away, in order, to put again when it is back.
#[derive(Default)]
struct Resend {
    recent: std::collections::VecDeque<(std::time::Instant, &'static str, Vec<u8>)>,
    missed: std::collections::VecDeque<(&'static str, Vec<u8>)>,
    missed_bytes: usize,
    connected: bool,
}

impl Resend {
    /// Whether a message of `stream` goes out now; if not it is kept, in order, for later (the
    /// router is gone, or what it missed is still being put again).
    fn put(&mut self, stream: &'static str, bytes: &[u8]) -> bool {
        if !KEEP.iter().any(|s| s.name == stream) {
            return true;
        }
        if self.connected && self.missed.is_empty() {
            self.sent(stream, bytes.to_vec());
            true
        } else {
            self.keep(stream, bytes.to_vec());
            false
        }
    }

    /// Remembers a message put, in case the link turns out to have been gone already.
    fn sent(&mut self, stream: &'static str, bytes: Vec<u8>) {
        let now = std::time::Instant::now();
        self.recent.push_back((now, stream, bytes));
        while self.recent.front().is_some_and(|r| now.duration_since(r.0) > RECENT) {
            self.recent.pop_front();
        }
    }

    fn keep(&mut self, stream: &'static str, bytes: Vec<u8>) {
        self.missed_bytes += bytes.len();
        self.missed.push_back((stream, bytes));
        while self.missed.len() > MISSED_MAX || self.missed_bytes > MISSED_MAX_BYTES {
            let Some((_, b)) = self.missed.pop_front() else { break };
            self.missed_bytes -= b.len();
        }
    }

    /// The router went away: the last few seconds' puts may be lost too.
    fn lost(&mut self) {
        self.connected = false;
        for (_, s, b) in std::mem::take(&mut self.recent) {
            self.keep(s, b);
        }
    }
}

pub struct Bridge {
    bus: Bus,
    subs: Vec<(&'static Stream, OutputSubscriber)>,
    session: zenoh::Session,
    mode: ZenohMode,
    store: String,
    robot: String,
}

impl Bridge {
    pub fn new(
        cfg: &FleetSection,
        store: &str,
        robot: &str,
        bus_opts: &BusOptions,
    ) -> anyhow::Result<Self> {
        let bus = Bus::open("bridge", bus_opts)?;
        // The streams the stages declare with `publish = true` are followed in `run`.
        let subs = Vec::new();
        let session = zenoh::open(zenoh_config(cfg)?).wait().map_err(|e| {
            anyhow::anyhow!("fleet: cannot open the zenoh session on {:?}: {e}", cfg.listen)
        })?;
        tracing::info!(listen = ?cfg.listen, connect = ?cfg.connect, mode = ?cfg.mode, "fleet bridge up");
        Ok(Self { bus, subs, session, mode: cfg.mode, store: store.into(), robot: robot.into() })
    }

    /// The fleet session (shared: the zenoh live source subscribes on it).
    pub fn session(&self) -> zenoh::Session {
        self.session.clone()
    }

    fn key(&self, topic: &str) -> anyhow::Result<String> {
        Ok(names::fleet_key(&self.store, &self.robot, topic)?)
    }

    /// A queryable on `stream`'s fleet key that answers what `get` finds of the latest message,
    /// given the query's `?item=` (where the stream has items: only those matching it).
    fn latest_queryable(
        &self,
        stream: &'static Stream,
        latest: &Arc<Mutex<Latest>>,
        get: fn(&Latest, Option<&str>) -> Option<Vec<u8>>,
    ) -> anyhow::Result<zenoh::query::Queryable<()>> {
        let l = latest.clone();
        let key = self.key(stream.fleet.unwrap_or(stream.name))?;
        let reply_key = key.clone();
        self.session
            .declare_queryable(&key)
            .callback(move |q| {
                let item = q.parameters().get("item").map(str::to_string);
                let Some(bytes) = get(&lock(&l), item.as_deref()) else {
                    let _ = q
                        .reply_err(format!("no {} yet: the run has not produced one", stream.name))
                        .wait();
                    return;
                };
                // this robot's own key (a query may name many robots with a wildcard)
                if let Err(e) =
                    q.reply(reply_key.clone(), bytes).encoding(encoding(stream.schema)).wait()
                {
                    tracing::warn!(error = %e, "{} reply failed", stream.name);
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: cannot declare {key}: {e}"))
    }

    /// Bridges until `stop` is set and the queues are empty.
    pub fn run(mut self, board: Arc<Board>, stop: Arc<AtomicBool>) -> anyhow::Result<()> {
        let latest = Arc::new(Mutex::new(Latest::default()));
        // Queryables live as long as these handles.
        let b = board.clone();
        let status_key = self.key(names::STATUS.fleet.unwrap_or("status"))?;
        // Status is also published once a second, for dashboards that subscribe.
        let status_pub = self
            .session
            .declare_publisher(status_key.clone())
            .encoding(encoding(names::STATUS.schema))
            .wait()
            .map_err(|e| {
                anyhow::anyhow!("fleet: cannot declare a publisher on {status_key}: {e}")
            })?;
        let mut last_status = std::time::Instant::now();
        let status_reply_key = status_key.clone();
        let _status = self
            .session
            .declare_queryable(&status_key)
            .callback(move |q| {
                let st = b.snapshot();
                // this robot's own key: a query may name many robots with a wildcard
                let key = status_reply_key.clone();
                if let Err(e) =
                    q.reply(key, st.encode_to_vec()).encoding(encoding(names::STATUS.schema)).wait()
                {
                    tracing::warn!(error = %e, "status reply failed");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: cannot declare {status_key}: {e}"))?;
        let schema_key = self.key(names::FLEET_SCHEMA)?;
        let schema_reply_key = schema_key.clone();
        let _schema = self
            .session
            .declare_queryable(&schema_key)
            .callback(move |q| {
                let key = schema_reply_key.clone();
                let enc =
                    Encoding::APPLICATION_PROTOBUF.with_schema("google.protobuf.FileDescriptorSet");
                if let Err(e) =
                    q.reply(key, piggyback_proto::FILE_DESCRIPTOR_SET.to_vec()).encoding(enc).wait()
                {
                    tracing::warn!(error = %e, "schema reply failed");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: cannot declare {schema_key}: {e}"))?;
        // fuzzy and ranked: case, plurals, punctuation and a typo do not matter
        let _map = self.latest_queryable(&names::MAP, &latest, |l, item| {
            let m = l.map.as_ref()?;
            Some(match item {
                Some(i) => piggyback_mapping::map::matching(m, i).encode_to_vec(),
                None => m.encode_to_vec(),
            })
        })?;
        let _store_map = self.latest_queryable(&names::STORE_MAP, &latest, |l, item| {
            let m = l.store_map.as_ref()?;
            Some(match item {
                Some(i) => piggyback_store_map::stage::matching(m, i).encode_to_vec(),
                None => m.encode_to_vec(),
            })
        })?;
        let l = latest.clone();
        let pose_key = self.key(names::POSE.fleet.unwrap_or("pose"))?;
        let pose_reply_key = pose_key.clone();
        // a monitor that joins late asks for the robot's last pose
        let _pose = self
            .session
            .declare_queryable(&pose_key)
            .callback(move |q| {
                let Some(p) = lock(&l).pose.clone() else {
                    let _ = q.reply_err("no pose yet").wait();
                    return;
                };
                if let Err(e) =
                    q.reply(pose_reply_key.clone(), p).encoding(encoding(names::POSE.schema)).wait()
                {
                    tracing::warn!(error = %e, "pose reply failed");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: cannot declare {pose_key}: {e}"))?;
        let _traj =
            self.latest_queryable(&names::TRAJECTORY, &latest, |l, _| l.trajectory.clone())?;
        let _closure = self.latest_queryable(&names::CLOSURE, &latest, |l, _| l.closure.clone())?;
        let _changes =
            self.latest_queryable(&names::STORE_CHANGES, &latest, |l, _| l.changes.clone())?;
        let b = board.clone();
        let end_key = self.key(names::CMD_END)?;
        let _end = self
            .session
            .declare_subscriber(&end_key)
            .callback(move |sample| {
                let note = String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned();
                tracing::info!(key = %sample.key_expr(), note = %note, "end command received");
                b.request_end();
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: cannot subscribe to {end_key}: {e}"))?;
        let mut publishers = BTreeMap::new();
        let mut declarations_seen = 0;
        let waiter = self.bus.waiter()?;
        // A client's link to its router is watched; a peer has no router to lose.
        let watch = self.mode == ZenohMode::Client;
        let mut resend = Resend { connected: true, ..Default::default() };
        let mut last_watch = std::time::Instant::now();
        let mut back_since: Option<std::time::Instant> = None;
        loop {
            let stopping = stop.load(Ordering::Relaxed);
            if watch && last_watch.elapsed() >= Duration::from_millis(250) {
                last_watch = std::time::Instant::now();
                let up = self.session.info().routers_zid().wait().next().is_some();
                if !up {
                    back_since = None;
                }
                if !up && resend.connected {
                    tracing::warn!(
                        "fleet: the router is gone; the run goes on and is recorded, and what the fleet misses is put again when it is back"
                    );
                    board.error("fleet: the router is unreachable".to_string());
                    resend.lost();
                    back_since = None;
                } else if up && !resend.connected {
                    back_since.get_or_insert_with(std::time::Instant::now);
                }
                // back: once its subscriptions have had a moment to arrive, put again
                if up
                    && !resend.connected
                    && back_since.is_some_and(|t| t.elapsed() >= Duration::from_millis(1500))
                {
                    resend.connected = true;
                    tracing::info!(
                        messages = resend.missed.len(),
                        "fleet: the router is back; putting again what it missed"
                    );
                }
            }
            // What the router missed goes out in order, a bounded part per turn, before
            // anything newer of those streams.
            if resend.connected {
                for _ in 0..RESEND_PER_TURN {
                    let Some((stream, bytes)) = resend.missed.pop_front() else { break };
                    resend.missed_bytes -= bytes.len();
                    if let Some(p) = publishers.get(stream) {
                        let p: &zenoh::pubsub::Publisher<'_> = p;
                        if let Err(e) = p.put(bytes.clone()).wait() {
                            tracing::warn!(topic = stream, error = %e, "fleet re-put failed");
                        }
                    }
                    resend.sent(stream, bytes);
                }
            }
            // Streams the stages declared for the fleet (ours and third-party ones).
            if let Some((version, decls)) = board.declarations(declarations_seen) {
                declarations_seen = version;
                for d in decls {
                    if !d.publish || self.subs.iter().any(|(s, _)| s.name == d.stream.name) {
                        continue;
                    }
                    let s = d.stream;
                    let Some(topic) = s.fleet else { continue };
                    let key = self.key(topic)?;
                    // what the fleet must not lose waits for room rather than being dropped
                    let cc = if KEEP.iter().any(|k| k.name == s.name) {
                        zenoh::qos::CongestionControl::Block
                    } else {
                        zenoh::qos::CongestionControl::Drop
                    };
                    let p = self
                        .session
                        .declare_publisher(key.clone())
                        .encoding(encoding(s.schema))
                        .congestion_control(cc)
                        .wait()
                        .map_err(|e| {
                            anyhow::anyhow!("fleet: cannot declare a publisher on {key}: {e}")
                        })?;
                    publishers.insert(s.name, p);
                    self.subs.push((s, self.bus.stream_subscriber(s)?));
                    board.follows("bridge", s.name);
                }
            }
            let mut n = 0;
            for (s, sub) in &mut self.subs {
                while let Some(m) = sub.try_recv()? {
                    n += 1;
                    let bytes = m.payload().to_vec();
                    let now = resend.put(s.name, &bytes);
                    if s.name == names::POSE.name {
                        if let Ok(p) = pb::Pose2D::decode(bytes.as_slice()) {
                            board.live_pose(p);
                        }
                        lock(&latest).pose = Some(bytes.clone());
                    }
                    if s.name == names::MAP.name {
                        match pb::ObjectMap::decode(bytes.as_slice()) {
                            Ok(map) => lock(&latest).map = Some(map),
                            Err(e) => tracing::warn!(error = %e, "undecodable map"),
                        }
                    } else if s.name == names::TRAJECTORY.name
                        || s.name == names::TRAJECTORY_REFINED.name
                    {
                        lock(&latest).trajectory = Some(bytes.clone());
                    } else if s.name == names::CLOSURE.name {
                        lock(&latest).closure = Some(bytes.clone());
                    } else if s.name == names::STORE_MAP.name {
                        match pb::StoreMap::decode(bytes.as_slice()) {
                            Ok(m) => lock(&latest).store_map = Some(m),
                            Err(e) => tracing::warn!(error = %e, "undecodable store map"),
                        }
                    } else if s.name == names::STORE_CHANGES.name {
                        lock(&latest).changes = Some(bytes.clone());
                    }
                    if now
                        && let Some(p) = publishers.get(s.name)
                        && let Err(e) = p.put(bytes).wait()
                    {
                        tracing::warn!(topic = s.name, error = %e, "fleet put failed");
                        board.error(format!("fleet put on {}: {e}", s.name));
                    }
                }
            }
            if last_status.elapsed() >= Duration::from_secs(1) {
                last_status = std::time::Instant::now();
                if let Err(e) = status_pub.put(board.snapshot().encode_to_vec()).wait() {
                    tracing::warn!(error = %e, "fleet status put failed");
                }
            }
            if stopping && n == 0 {
                break;
            }
            if n == 0 {
                waiter.wait(Duration::from_millis(100))?;
            }
        }
        drop(publishers);
        drop(status_pub);
        self.session
            .close()
            .wait()
            .map_err(|e| anyhow::anyhow!("fleet: closing the session: {e}"))?;
        Ok(())
    }
}
