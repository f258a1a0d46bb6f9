//! The store's shared map, kept by its router (`store_map = "FILE"` in a store router's
//! config): every robot of the store merges its runs into one store map. The router runs the
//! store-map stage itself ([`piggyback_store_map::stage::StoreMapStage`], the daemon's own, its
//! map in FILE) on what its robots put on the fleet — their loop-closed maps (`…/map`,
//! `refined`), captures (`…/capture`) and loop-closed trajectories (`…/trajectory`, `refined`)
//! — and publishes the result as the store's: `piggyback/<store>/router/store-map` and
//! `…/router/changes`, answering queries on the first (`?item=NAME` or a SKU). Each robot's
//! own daemon still keeps its own; `piggyback query` finds both, the router's as robot
//! `router`.
//!
//! A robot's first run is aligned to the store map like any other run: by its products, so
//! two robots whose docks are far apart share one map (the first robot's dock is the store's
//! origin; only runs from that dock move the store's frame).

use std::path::PathBuf;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use piggyback_proto::names::{self, FLEET_ROOT, Stream};
use piggyback_proto::pb;
use piggyback_sdk::harness::Harness;
use piggyback_store_map::stage::{StoreMapConfig, StoreMapStage};
use prost::Message;
use zenoh::Wait;

/// The key chunk the shared map is published under, in place of a robot's.
pub const ROUTER_CHUNK: &str = "router";

/// `[store_map]`-less settings: the file, and the store's catalog and aisles (optional).
#[derive(Debug, Clone)]
pub struct SharedConfig {
    pub store: String,
    pub path: PathBuf,
    pub catalog: Option<PathBuf>,
    pub aisles: Option<PathBuf>,
}

/// Keeps the handles alive (subscribers, queryable, the merging thread).
pub struct Shared {
    _subs: Vec<zenoh::pubsub::Subscriber<()>>,
    _queryable: zenoh::query::Queryable<()>,
    _thread: std::thread::JoinHandle<()>,
}

/// The stream a fleet put on `topic` feeds the stage with (a trajectory only when loop-closed).
fn stream_of(topic: &str, bytes: &[u8]) -> Option<&'static Stream> {
    if Some(topic) == names::MAP.fleet {
        Some(&names::MAP)
    } else if Some(topic) == names::CAPTURE.fleet {
        Some(&names::CAPTURE)
    } else if Some(topic) == names::TRAJECTORY.fleet {
        pb::Trajectory::decode(bytes).ok().filter(|t| t.refined).map(|_| &names::TRAJECTORY_REFINED)
    } else {
        None
    }
}

/// Starts merging (see the module docs).
pub fn serve(session: &zenoh::Session, cfg: &SharedConfig) -> anyhow::Result<Shared> {
    let stage_cfg = StoreMapConfig {
        store: cfg.store.clone(),
        path: cfg.path.clone(),
        catalog: cfg.catalog.clone().unwrap_or_default(),
        aisles: cfg.aisles.clone().unwrap_or_default(),
        ..StoreMapConfig::default()
    };
    let stage = StoreMapStage::new(stage_cfg)
        .map_err(|e| anyhow::anyhow!("router: the store's shared map: {e}"))?;
    let latest: Arc<Mutex<Option<pb::StoreMap>>> =
        Arc::new(Mutex::new(Some(stage.message()).filter(|m| m.runs > 0)));
    let mut h = Harness::new(Box::new(stage))
        .map_err(|e| anyhow::anyhow!("router: the store's shared map: {e}"))?;
    let (tx, rx) = mpsc::channel::<(&'static Stream, u64, Vec<u8>)>();
    let mut subs = Vec::new();
    for topic in
        [names::MAP.fleet, names::CAPTURE.fleet, names::TRAJECTORY.fleet].into_iter().flatten()
    {
        let tx = tx.clone();
        let key = format!("{FLEET_ROOT}/{}/*/{topic}", cfg.store);
        let sub = session
            .declare_subscriber(&key)
            .callback(move |m| {
                // the router's own puts are not a robot's
                if m.key_expr().as_str().split('/').nth(2) == Some(ROUTER_CHUNK) {
                    return;
                }
                let bytes = m.payload().to_bytes().to_vec();
                if let Some(s) = stream_of(topic, &bytes) {
                    let t = m.timestamp().map_or(0, |t| t.get_time().as_nanos());
                    let _ = tx.send((s, t, bytes));
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("router: cannot subscribe to {key}: {e}"))?;
        subs.push(sub);
    }
    drop(tx);
    let key = |topic: &str| format!("{FLEET_ROOT}/{}/{ROUTER_CHUNK}/{topic}", cfg.store);
    let (map_key, changes_key) = (
        key(names::STORE_MAP.fleet.unwrap_or("store-map")),
        key(names::STORE_CHANGES.fleet.unwrap_or("changes")),
    );
    let l = latest.clone();
    let reply_key = map_key.clone();
    let queryable = session
        .declare_queryable(&map_key)
        .callback(move |q| {
            let item = q.parameters().get("item").map(str::to_string);
            let Some(m) = l.lock().ok().and_then(|g| g.clone()) else {
                let _ = q.reply_err("no store map yet: no run has been merged").wait();
                return;
            };
            let m = match item {
                Some(i) => piggyback_store_map::stage::matching(&m, &i),
                None => m,
            };
            let _ = q.reply(reply_key.clone(), m.encode_to_vec()).wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("router: cannot declare {map_key}: {e}"))?;
    let session = session.clone();
    let thread = std::thread::Builder::new().name("shared-store-map".into()).spawn(move || {
        for (stream, t, bytes) in rx {
            let out = match h.output_encoded(stream, t, &bytes) {
                Ok(o) => o,
                Err(e) => {
                    tracing::warn!("router: the store's shared map: {e}");
                    continue;
                }
            };
            for p in out {
                let key = if p.stream.name == names::STORE_MAP.name {
                    if let (Ok(m), Ok(mut g)) =
                        (pb::StoreMap::decode(p.data.as_slice()), latest.lock())
                    {
                        *g = Some(m);
                    }
                    &map_key
                } else {
                    &changes_key
                };
                if let Err(e) = session.put(key, p.data).wait() {
                    tracing::warn!(%key, "router: cannot put the store's shared map: {e}");
                }
            }
        }
    })?;
    Ok(Shared { _subs: subs, _queryable: queryable, _thread: thread })
}
