//! `piggyback query ITEM [--store S] [--connect ENDPOINT] [--json]`: "where is the oat milk?" —
//! asks every robot's store map and map queryables (`piggyback/<store>/<robot>/store-map?item=ITEM`
//! and `…/map?item=ITEM`, which answer with the matching items, fuzzy and best first) and prints
//! each match with its store, robot, position and how sure the map is: for the store map, in
//! how many runs it was seen, what the last run said of it (confirmed, moved, new, missing) and
//! when it was last seen; for a run's map, its observations, spread, whether the map was
//! loop-closed, where its names and depth came from. At equal scores the store map's answer
//! comes first: it is the one that every run made better.
//!
//! `piggyback monitor [--store S] [--connect ENDPOINT] [--once] [--json]`: every robot's state
//! from its `status`, `trajectory` and `map` queryables, refreshed every second (or once).

use std::time::Duration;

use anyhow::Context;
use piggyback_proto::names;
use piggyback_proto::pb;
use prost::Message;
use serde::Serialize;
use zenoh::Wait;

use crate::{FleetSection, ZenohMode};

/// One match.
#[derive(Debug, Clone, Serialize)]
pub struct Match {
    pub store: String,
    pub robot: String,
    pub run_id: String,
    pub item: String,
    /// Position in the map's frame (the robot's dock is the origin), m.
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub frame_id: String,
    pub observations: u32,
    pub spread_m: f64,
    pub refined: bool,
    pub name_source: String,
    pub depth_source: String,
    /// How well the name matches the query, 0 to 1.
    pub score: f64,
    /// From a router's store: the robot itself did not answer (offline).
    pub stored: bool,
    /// From the store map (`None`: from a run's map).
    pub store_map: Option<StoreMapFacts>,
    /// Its SKU in the store's catalog (a store map with a catalog; else empty).
    pub sku: String,
}

/// What the store map says of a match.
#[derive(Debug, Clone, Serialize)]
pub struct StoreMapFacts {
    /// Runs that saw it at its place, and runs the store map has taken.
    pub runs_seen: u32,
    pub runs: u32,
    /// confirmed, moved, new or missing.
    pub status: String,
    /// Unconfirmed: one run saw it there, in `pictures` pictures (too few to be sure it is
    /// not a misnamed box).
    pub tentative: bool,
    pub pictures: u32,
    /// The run clock's ns when it was last seen.
    pub last_seen_ns: u64,
    /// Its aisle (the store's aisles file) and its distance from the aisle's front, m; empty:
    /// no aisles, or near none.
    pub aisle: String,
    pub aisle_m: f64,
}

impl StoreMapFacts {
    /// "confirmed, aisle 3, 1.2 m from the front, seen in 5 of 7 runs, last
    /// 2026-12-24T03:10:00Z" (the aisle where the store has an aisles file; "aisle" before a
    /// number, a name of its own as it is).
    pub fn text(&self) -> String {
        // an aisle named by its number is "aisle 3"; one with a name of its own ("frozen",
        // "shelf 3 north") is said by that name
        let aisle = match self.aisle.as_str() {
            "" => String::new(),
            a if a.chars().all(|c| c.is_ascii_digit()) => {
                format!("aisle {a}, {:.1} m from the front, ", self.aisle_m)
            }
            a => format!("{a}, {:.1} m from the front, ", self.aisle_m),
        };
        let unconfirmed = if self.tentative {
            format!(" (unconfirmed: one run saw it there, in {} pictures)", self.pictures)
        } else {
            String::new()
        };
        format!(
            "store map: {}{unconfirmed}, {aisle}seen in {} of {} runs, last {}",
            self.status,
            self.runs_seen,
            self.runs,
            time_text(self.last_seen_ns)
        )
    }
}

/// A run-clock time: UTC where it is a date (after 2001), else seconds of the run clock.
fn time_text(t_ns: u64) -> String {
    if t_ns >= 1_000_000_000 * 1_000_000_000 {
        let t = std::time::UNIX_EPOCH + Duration::from_nanos(t_ns);
        humantime::format_rfc3339_seconds(t).to_string()
    } else {
        format!("t = {:.0} s", t_ns as f64 * 1e-9)
    }
}

/// Why a fleet client got nothing to show: exit status 4 (`docs/exit-codes.md`), as a refused
/// input, for `query` and `monitor --once` alike.
#[derive(Debug, thiserror::Error)]
pub enum FleetClientError {
    #[error("cannot connect to {endpoints}: {why}{hint}")]
    Unreachable { endpoints: String, why: String, hint: &'static str },
    #[error(
        "no robot answered on {selector} within {timeout_ms} ms: no daemon, nor a router with robots, is there (is the daemon running with [fleet] enabled, is --store right?)"
    )]
    NoAnswer { selector: String, timeout_ms: u128 },
}

/// What a TLS endpoint without a zenoh config needs.
const TLS_HINT: &str = " (a tls/ endpoint needs --zenoh-config with the CA and this client's certificate: deploy/README.md, step 5)";

/// Asks (see the module docs); matches best first. [`FleetClientError::NoAnswer`] when no
/// robot (nor a router's store) answered at all.
pub fn query(
    session: &zenoh::Session,
    item: &str,
    store: Option<&str>,
    timeout: Duration,
) -> anyhow::Result<Vec<Match>> {
    let topic = names::MAP.fleet.unwrap_or("map");
    let store_topic = names::STORE_MAP.fleet.unwrap_or("store-map");
    let mut out = Vec::new();
    let params = format!("?item={item}");
    // both at once: a robot without a store map must not make the query wait twice
    let (asked, asked_store) = std::thread::scope(|s| {
        let maps = s.spawn(|| ask(session, store, topic, &params, timeout));
        let stores = ask(session, store, store_topic, &params, timeout);
        (
            maps.join().unwrap_or_else(|_| Err(anyhow::anyhow!("query: the map query panicked"))),
            stores,
        )
    });
    let (asked, asked_store) = (asked?, asked_store?);
    if asked.answers == 0 && asked_store.answers == 0 {
        return Err(no_answer(&asked.selector, timeout).into());
    }
    for (key, bytes, stored) in asked_store.replies {
        let Some((store, robot)) = robot_of(&key) else { continue };
        let map = pb::StoreMap::decode(bytes.as_slice())
            .with_context(|| format!("query: {key}: not a StoreMap"))?;
        for it in &map.items {
            out.push(Match {
                store: store.clone(),
                robot: robot.clone(),
                run_id: it.last_run.clone(),
                item: it.name.clone(),
                x: it.x,
                y: it.y,
                z: 0.0,
                frame_id: map.frame_id.clone(),
                observations: it.pictures,
                spread_m: it.spread_m,
                refined: true,
                name_source: String::new(),
                depth_source: String::new(),
                score: if !it.sku.is_empty() && it.sku.eq_ignore_ascii_case(item.trim()) {
                    1.0
                } else {
                    piggyback_mapping::names::query_score(item, &it.name)
                },
                stored,
                sku: it.sku.clone(),
                store_map: Some(StoreMapFacts {
                    runs_seen: it.runs_seen,
                    runs: map.runs,
                    status: it.status.clone(),
                    tentative: it.tentative,
                    pictures: it.pictures,
                    last_seen_ns: it.last_seen_ns,
                    aisle: it.aisle.clone(),
                    aisle_m: it.aisle_m,
                }),
            });
        }
    }
    for (key, bytes, stored) in asked.replies {
        let Some((store, robot)) = robot_of(&key) else { continue };
        let map = pb::ObjectMap::decode(bytes.as_slice())
            .with_context(|| format!("query: {key}: not an ObjectMap"))?;
        for it in &map.items {
            out.push(Match {
                store: store.clone(),
                robot: robot.clone(),
                run_id: map.run_id.clone(),
                item: it.name.clone(),
                x: it.x,
                y: it.y,
                z: it.z,
                frame_id: map.frame_id.clone(),
                observations: it.observations,
                spread_m: it.spread_m,
                refined: map.refined,
                name_source: it.name_source.clone(),
                depth_source: it.depth_source.clone(),
                score: piggyback_mapping::names::query_score(item, &it.name),
                stored,
                store_map: None,
                sku: String::new(),
            });
        }
    }
    out.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(b.store_map.is_some().cmp(&a.store_map.is_some()))
            .then(b.observations.cmp(&a.observations))
            .then(a.store.cmp(&b.store))
    });
    Ok(out)
}

/// Every robot's store map (`piggyback/<store>/<robot>/store-map`; a robot's own answer before
/// its router's copy), as (store, robot, map). [`FleetClientError::NoAnswer`] when nothing
/// answered.
pub fn store_maps(
    session: &zenoh::Session,
    store: Option<&str>,
    timeout: Duration,
) -> anyhow::Result<Vec<(String, String, pb::StoreMap)>> {
    let asked = ask(session, store, names::STORE_MAP.fleet.unwrap_or("store-map"), "", timeout)?;
    if asked.replies.is_empty() {
        return Err(no_answer(&asked.selector, timeout).into());
    }
    let mut out = Vec::new();
    for (key, bytes, _) in asked.replies {
        let Some((store, robot)) = robot_of(&key) else { continue };
        let m = pb::StoreMap::decode(bytes.as_slice())
            .with_context(|| format!("{key}: not a StoreMap"))?;
        out.push((store, robot, m));
    }
    Ok(out)
}

/// The matches as a table.
pub fn table(matches: &[Match]) -> String {
    let mut s = String::from(
        "| store | robot | item | x [m] | y [m] | z [m] | observations | spread [m] | map | score |\n|---|---|---|---:|---:|---:|---:|---:|---|---:|\n",
    );
    for m in matches {
        s.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {} | {:.2} | {} | {:.2} |\n",
            m.store,
            m.robot,
            m.item,
            m.x,
            m.y,
            m.z,
            m.observations,
            m.spread_m,
            match (&m.store_map, m.refined, m.stored) {
                (Some(f), _, false) => f.text(),
                (Some(f), _, true) => format!("{}, stored (robot offline)", f.text()),
                (None, true, false) => "loop-closed".into(),
                (None, false, false) => "live".into(),
                (None, true, true) => "loop-closed, stored (robot offline)".into(),
                (None, false, true) => "stored (robot offline)".into(),
            },
            m.score
        ));
    }
    s
}

/// One robot as `piggyback monitor` shows it.
#[derive(Debug, Clone, Serialize, Default)]
pub struct RobotView {
    pub store: String,
    pub robot: String,
    /// The robot's current or last run (empty: none yet).
    pub run_id: String,
    /// `run_id` is open: the robot is out cleaning.
    pub run_open: bool,
    /// Path length of the run so far, m: live from the robot's status during a run, else of
    /// the run's latest trajectory (loop-closed when it was).
    pub distance_m: f64,
    /// The newest pose (x, y in m, yaw in rad), as `distance_m`; and whether it is loop-closed.
    pub last_pose: Option<[f64; 3]>,
    pub trajectory_refined: bool,
    /// Captures of the capture stage (its status figure).
    pub captures: Option<u64>,
    /// Items of the latest map.
    pub map_items: Option<usize>,
    /// The store map: items, runs merged (`…/store-map`), and what its last run changed
    /// ("run-7: aligned, 3 moved, 1 missing, 4 new", from `…/changes`).
    pub store_map_items: Option<usize>,
    pub store_map_runs: Option<u32>,
    pub store_changes: String,
    /// Stages: running / all; the first problem (a parked or failed stage, the last error).
    pub stages_running: usize,
    pub stages: usize,
    pub problem: String,
    /// Seconds since the robot's status was made (wall clock).
    pub last_seen_s: f64,
    /// The trajectory or map came from a router's store: the robot is offline.
    pub stored: bool,
    /// A live source's health: transport, rate, and what it refused or reordered (empty while
    /// playing a file).
    pub source: String,
    /// The last run's loop closure: its run, decision and why (`run-3 not-closed: heading
    /// test: …`); empty before a run has ended.
    pub closure: String,
    /// What waits, per stage: how far its data time is behind the source's newest sample, s,
    /// and, for the stages that read the IMU, the samples published and not yet handled (its
    /// queue's depth). A live source's reorder buffer (samples) and frame queue (bytes).
    pub behind_s: std::collections::BTreeMap<String, f64>,
    pub imu_queued: std::collections::BTreeMap<String, u64>,
    pub ingest_held: Option<u64>,
    pub ingest_queued_bytes: Option<u64>,
}

/// The answers to one question of [`ask`].
struct Asked {
    selector: String,
    /// (key, payload, stored) per key.
    replies: Vec<(String, Vec<u8>, bool)>,
    /// Replies of any kind, errors ("no map yet") included: 0 means nobody is there.
    answers: usize,
}

fn no_answer(selector: &str, timeout: Duration) -> FleetClientError {
    FleetClientError::NoAnswer { selector: selector.to_string(), timeout_ms: timeout.as_millis() }
}

/// Every robot's answer on `piggyback/<store or *>/*/<topic><params>` (a robot that answers
/// with an error, no map yet, is counted but left out); one answer per key, the robot's own
/// before a router's stored one (`stored` true: the robot did not answer, the router's store
/// did).
fn ask(
    session: &zenoh::Session,
    store: Option<&str>,
    topic: &str,
    params: &str,
    timeout: Duration,
) -> anyhow::Result<Asked> {
    let selector = format!("{}/{}/*/{topic}{params}", names::FLEET_ROOT, store.unwrap_or("*"));
    let replies = session
        .get(&selector)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("asking {selector}: {e}"))?;
    let mut by_key: std::collections::BTreeMap<String, (Vec<u8>, bool)> = Default::default();
    let mut answers = 0;
    while let Ok(r) = replies.recv() {
        answers += 1;
        if let Ok(sample) = r.result() {
            let stored =
                sample.attachment().is_some_and(|a| a.to_bytes().as_ref() == crate::router::STORED);
            let key = sample.key_expr().to_string();
            let bytes = sample.payload().to_bytes().to_vec();
            match by_key.get(&key) {
                Some((_, false)) => {}
                Some((_, true)) if stored => {}
                _ => {
                    by_key.insert(key, (bytes, stored));
                }
            }
        }
    }
    Ok(Asked {
        selector,
        replies: by_key.into_iter().map(|(k, (b, s))| (k, b, s)).collect(),
        answers,
    })
}

fn robot_of(key: &str) -> Option<(String, String)> {
    let parts: Vec<&str> = key.split('/').collect();
    match parts.as_slice() {
        [_, s, r, ..] => Some((s.to_string(), r.to_string())),
        _ => None,
    }
}

/// Every robot's status, latest trajectory and map (see `piggyback monitor`).
pub fn monitor(
    session: &zenoh::Session,
    store: Option<&str>,
    timeout: Duration,
) -> anyhow::Result<Vec<RobotView>> {
    use std::collections::BTreeMap;
    let get = |topic: &str| ask(session, store, topic, "", timeout).map(|a| a.replies);
    let mut robots: BTreeMap<(String, String), RobotView> = BTreeMap::new();
    let now_ns = piggyback_sdk::wall_ns();
    let status = ask(session, store, names::STATUS.fleet.unwrap_or("status"), "", timeout)?;
    let (status_selector, status_answers) = (status.selector.clone(), status.answers);
    for (key, bytes, _) in status.replies {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(st) = pb::DaemonStatus::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        v.run_id = st.run_id.clone();
        v.run_open = st.run_open;
        if let Some(p) = &st.pose {
            v.distance_m = st.run_distance_m;
            v.last_pose = Some([p.x, p.y, p.yaw]);
        }
        v.stages = st.stages.len();
        v.stages_running =
            st.stages.iter().filter(|s| s.state() == pb::stage_status::State::Running).count();
        v.problem = st
            .stages
            .iter()
            .find(|s| {
                matches!(
                    s.state(),
                    pb::stage_status::State::Parked | pb::stage_status::State::Failed
                )
            })
            .map(|s| format!("{}: {}", s.name, s.last_error))
            .or_else(|| (!st.last_error.is_empty()).then(|| st.last_error.clone()))
            // a running stage's trouble (the captioner's server down, being retried)
            .or_else(|| {
                st.stages
                    .iter()
                    .find(|s| !s.last_error.is_empty())
                    .map(|s| format!("{}: {}", s.name, s.last_error))
            })
            .unwrap_or_default();
        v.captures =
            st.stages.iter().find_map(|s| s.figures.get("captures").copied()).map(|c| c as u64);
        v.last_seen_s = now_ns.saturating_sub(st.wall_ns) as f64 * 1e-9;
        for s in &st.stages {
            if s.t_ns > 0 && st.t_ns > 0 {
                v.behind_s.insert(s.name.clone(), st.t_ns.saturating_sub(s.t_ns) as f64 * 1e-9);
            }
            if s.last_imu_seq > 0 {
                // sequence numbers count from 0
                let queued = st.imu_published.saturating_sub(s.last_imu_seq + 1);
                v.imu_queued.insert(s.name.clone(), queued);
            }
        }
        if let Some(i) = &st.ingest {
            v.ingest_held = Some(i.held_samples);
            v.ingest_queued_bytes = Some(i.queued_frame_bytes);
            let gaps = st.input.map_or(0, |s| s.gaps);
            let rate = if (i.sender_rate_hz - i.measured_rate_hz).abs() > 0.5 {
                format!(
                    "{:.0} Hz sent, {:.0} Hz {}",
                    i.sender_rate_hz, i.measured_rate_hz, i.rate_mode
                )
            } else {
                format!("{:.0} Hz {}", i.measured_rate_hz, i.rate_mode)
            };
            v.source = format!(
                "{} {rate}, {gaps} gaps, {} late, {} rejected, clock {:+.1} s",
                i.transport, i.late, i.rejected, i.clock_offset_s
            );
        }
    }
    for (key, bytes, stored) in get(names::TRAJECTORY.fleet.unwrap_or("trajectory"))? {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(t) = pb::Trajectory::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        // the run's trajectory once it has ended (loop-closed, maybe); live figures before
        if v.last_pose.is_none() || (!v.run_open && t.run_id == v.run_id) {
            v.distance_m =
                t.poses.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum();
            v.last_pose = t.poses.last().map(|p| [p.x, p.y, p.yaw]);
            v.trajectory_refined = t.refined;
        }
        v.stored |= stored;
    }
    for (key, bytes, stored) in get(names::CLOSURE.fleet.unwrap_or("closure"))? {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(c) = pb::ClosureReport::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        v.closure = format!("{} {}: {}", c.run_id, c.decision, c.reason);
        v.stored |= stored;
    }
    for (key, bytes, stored) in get(names::MAP.fleet.unwrap_or("map"))? {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(m) = pb::ObjectMap::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        v.map_items = Some(m.items.len());
        v.stored |= stored;
    }
    for (key, bytes, stored) in get(names::STORE_MAP.fleet.unwrap_or("store-map"))? {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(m) = pb::StoreMap::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        (v.store_map_items, v.store_map_runs) = (Some(m.items.len()), Some(m.runs));
        v.stored |= stored;
    }
    for (key, bytes, stored) in get(names::STORE_CHANGES.fleet.unwrap_or("changes"))? {
        let Some(id) = robot_of(&key) else { continue };
        let Ok(c) = pb::StoreChanges::decode(bytes.as_slice()) else { continue };
        let v = robots.entry(id.clone()).or_default();
        (v.store, v.robot) = id;
        v.store_changes = changes_text(&c);
        v.stored |= stored;
    }
    if robots.is_empty() && status_answers == 0 {
        return Err(no_answer(&status_selector, timeout).into());
    }
    Ok(robots.into_values().collect())
}

/// A fleet tool's session (`monitor`, `query`, `view`, `stream`): a zenoh **client** of
/// `connect` — a store or fleet router, or a daemon's own peer endpoint (the embedded
/// default), which serves clients too. Not the robot's leaf peer of the daemon's bridge: a router
/// routes subscriptions and queries to its clients, while a peer behind a TLS router with gossip
/// off learns none (the issue-30 finding), and a tool has no run to keep while the router is
/// down: it fails at once with [`FleetClientError::Unreachable`].
pub fn client(
    connect: &[String],
    zenoh_config: Option<&std::path::Path>,
) -> anyhow::Result<zenoh::Session> {
    let fleet = FleetSection {
        enabled: true,
        mode: ZenohMode::Peer,
        listen: vec![],
        connect: connect.to_vec(),
        multicast_scouting: false,
        zenoh_config: zenoh_config.map(std::path::Path::to_path_buf),
    };
    let mut z = crate::zenoh_config(&fleet)?;
    z.insert_json5("mode", "\"client\"")
        .map_err(|e| anyhow::anyhow!("fleet client: zenoh config mode: {e}"))?;
    zenoh::open(z).wait().map_err(|e| {
        let tls = connect.iter().any(|c| c.starts_with("tls/"));
        FleetClientError::Unreachable {
            endpoints: connect.join(", "),
            why: e.to_string(),
            hint: if tls && zenoh_config.is_none() {
                TLS_HINT
            } else {
                " (is the daemon or router running there, and the endpoint right?)"
            },
        }
        .into()
    })
}

/// [`client`] for the tools that stay up (`view`, `monitor` refreshing): while the endpoint
/// cannot be reached (a router still starting, a link down), tries again every second until
/// it can or `stop` is set; a TLS endpoint without a zenoh config fails at once (no retry
/// mends it).
pub fn client_waiting(
    connect: &[String],
    zenoh_config: Option<&std::path::Path>,
    stop: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<zenoh::Session> {
    let mut said = false;
    loop {
        match client(connect, zenoh_config) {
            Ok(s) => return Ok(s),
            Err(e)
                if !stop.load(std::sync::atomic::Ordering::Relaxed)
                    && matches!(
                        e.downcast_ref::<FleetClientError>(),
                        Some(FleetClientError::Unreachable { hint, .. }) if *hint != TLS_HINT
                    ) =>
            {
                if !said {
                    tracing::warn!("{e:#}; trying again every second");
                    said = true;
                }
                std::thread::sleep(Duration::from_secs(1));
            }
            Err(e) => return Err(e),
        }
    }
}

/// What one run changed in its store map, in a few words: "run-7: aligned, 3 moved, 1
/// missing, 4 new" (or "run-7: kept apart").
pub fn changes_text(c: &pb::StoreChanges) -> String {
    if !c.aligned {
        return format!("{}: kept apart", c.run_id);
    }
    let count = |k: &str| c.changes.iter().filter(|x| x.kind == k).count();
    let mut parts = vec![format!("{}: aligned", c.run_id)];
    for k in ["moved", "missing", "new"] {
        let n = count(k);
        if n > 0 {
            parts.push(format!("{n} {k}"));
        }
    }
    parts.join(", ")
}

/// The robots as a table.
pub fn monitor_table(robots: &[RobotView]) -> String {
    let mut s = String::from(
        "| store | robot | run | distance [m] | last pose (x, y, yaw°) | captures | map items | store map | stages | source | loop closure | problem | last seen [s] |\n|---|---|---|---:|---|---:|---:|---|---|---|---|---|---:|\n",
    );
    for r in robots {
        let pose = r.last_pose.map_or("—".to_string(), |p| {
            format!(
                "{:.1}, {:.1}, {:.0}{}",
                p[0],
                p[1],
                p[2].to_degrees(),
                if r.trajectory_refined { " (loop-closed)" } else { "" }
            )
        });
        let opt = |v: Option<String>| v.unwrap_or_else(|| "—".into());
        s.push_str(&format!(
            "| {} | {} | {} | {:.1} | {} | {} | {} | {} | {}/{} | {} | {} | {} | {:.1} |\n",
            r.store,
            r.robot,
            match (r.run_id.is_empty(), r.run_open) {
                (true, _) => "—".to_string(),
                (false, true) => format!("{} (open)", r.run_id),
                (false, false) => format!("{} (ended)", r.run_id),
            },
            r.distance_m,
            pose,
            opt(r.captures.map(|c| c.to_string())),
            opt(r.map_items.map(|c| c.to_string())),
            match (r.store_map_items, r.store_map_runs) {
                (Some(n), Some(k)) if r.store_changes.is_empty() => format!("{n} items, {k} runs"),
                (Some(n), Some(k)) => format!("{n} items, {k} runs; {}", r.store_changes),
                _ => "—".into(),
            },
            r.stages_running,
            r.stages,
            if r.source.is_empty() { "—" } else { &r.source },
            if r.closure.is_empty() { "—" } else { &r.closure },
            match (r.problem.is_empty(), r.stored && r.stages == 0) {
                (_, true) => "offline: map and trajectory from the router's store",
                (true, false) => "—",
                (false, false) => &r.problem,
            },
            r.last_seen_s
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_store_maps_answer_says_the_aisle_where_the_store_has_aisles() {
        let mut f = StoreMapFacts {
            runs_seen: 5,
            runs: 7,
            status: "confirmed".into(),
            tentative: false,
            pictures: 14,
            last_seen_ns: 1_798_000_000_000_000_000,
            aisle: "3".into(),
            aisle_m: 1.234,
        };
        assert_eq!(
            f.text(),
            "store map: confirmed, aisle 3, 1.2 m from the front, seen in 5 of 7 runs, last 2026-12-23T04:26:40Z"
        );
        f.aisle = "frozen".into();
        assert!(f.text().starts_with("store map: confirmed, frozen, 1.2 m from the front, "));
        f.aisle.clear();
        assert_eq!(
            f.text(),
            "store map: confirmed, seen in 5 of 7 runs, last 2026-12-23T04:26:40Z"
        );
        (f.status, f.tentative, f.pictures, f.runs_seen) = ("new".into(), true, 2, 1);
        assert_eq!(
            f.text(),
            "store map: new (unconfirmed: one run saw it there, in 2 pictures), seen in 1 of 7 runs, last 2026-12-23T04:26:40Z"
        );
    }
}
