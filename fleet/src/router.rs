//! `piggyback router --config FILE`: a store's or the fleet's zenoh router (zenoh's own router
//! mode, as `zenohd` runs it), with mutual TLS and access control made from the fleet's key
//! space (`piggyback/<store>/<robot>/<topic>`, `piggyback_proto::names`). `--print` writes the
//! zenoh config it makes, for `zenohd -c` instead.
//!
//! Who is who is the certificate's common name (`deploy/certs/make-certs.sh`):
//!
//! | common name | who | may |
//! |---|---|---|
//! | `<robot>.<store>.robot.piggyback` | a robot's daemon | put, delete and answer queries under its own `piggyback/<store>/<robot>/**`; subscribe to its own `cmd/**` and `ingest/**` only |
//! | `<robot>.<store>.phone.piggyback` | the robot's phone | put into its robot's `ingest/**` only |
//! | `<name>.monitor.piggyback` | an operator's monitor | subscribe to and query everything; put nothing but `…/cmd/**` |
//! | `<store>.router.piggyback` | a store's router (on the fleet router) | carry its store's data (`piggyback/<store>/**`) up and queries and commands down |
//! | `fleet.router.piggyback` | the fleet router (on a store router) | the same link, seen from the store |
//!
//! Everything else is denied (`default_permission = "deny"`); a client without a certificate of
//! the fleet's CA cannot connect at all (mutual TLS). Declarations and queries may name any key
//! under `piggyback/**` (a monitor asks `piggyback/*/*/map`); what flows back is limited by the
//! data rules: puts, deletes and replies only on the keys above.

use std::path::PathBuf;

use redb::ReadableTable;
use serde::Deserialize;
use serde_json::{Value, json};

use piggyback_proto::names::{self, FLEET_ROOT, KeyError};

/// The router's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// A store's router: the store's robots and monitors connect; it connects to the fleet router.
    Store,
    /// The fleet's router: the store routers and monitors connect.
    Fleet,
}

/// `deploy/router/*.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterConfig {
    pub role: Role,
    /// Role store: the store id.
    #[serde(default)]
    pub store: Option<String>,
    /// Role store: its robots (their certificates: `<robot>.<store>.robot.piggyback`).
    #[serde(default)]
    pub robots: Vec<String>,
    /// Role fleet: the stores whose routers connect.
    #[serde(default)]
    pub stores: Vec<String>,
    /// Monitors allowed (`<name>.monitor.piggyback`).
    #[serde(default)]
    pub monitors: Vec<String>,
    /// zenoh endpoints to listen on (`tls/0.0.0.0:7447`).
    pub listen: Vec<String>,
    /// Role store: the fleet router (`tls/fleet-router.example:7447`).
    #[serde(default)]
    pub connect: Vec<String>,
    /// The fleet's CA, this router's certificate and key (PEM).
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    /// The store of each robot's last map, trajectory and run events (a redb file); none:
    /// nothing is kept.
    #[serde(default)]
    pub storage: Option<PathBuf>,
    /// Role store: the store's shared map, merged from all its robots' runs, in this redb file
    /// (`crate::shared`); none: each robot's daemon keeps its own only.
    #[serde(default)]
    pub store_map: Option<PathBuf>,
    /// Role store, with `store_map`: the store's product catalog (CSV `sku,name,aliases`).
    #[serde(default)]
    pub catalog: Option<PathBuf>,
    /// Role store, with `store_map`: the store's aisles (CSV
    /// `aisle,front_x,front_y,back_x,back_y`), so the shared map says each item's aisle.
    #[serde(default)]
    pub aisles: Option<PathBuf>,
}

/// Common name of a robot's certificate.
pub fn robot_cn(store: &str, robot: &str) -> String {
    format!("{robot}.{store}.robot.piggyback")
}

/// Common name of the certificate of a robot's phone (it streams into the robot's ingest keys).
pub fn phone_cn(store: &str, robot: &str) -> String {
    format!("{robot}.{store}.phone.piggyback")
}

/// Common name of a monitor's certificate.
pub fn monitor_cn(name: &str) -> String {
    format!("{name}.monitor.piggyback")
}

/// Common name of a store router's certificate.
pub fn store_router_cn(store: &str) -> String {
    format!("{store}.router.piggyback")
}

/// Common name of the fleet router's certificate.
pub const FLEET_ROUTER_CN: &str = "fleet.router.piggyback";

/// The messages that carry data.
const DATA: [&str; 3] = ["put", "delete", "reply"];

fn rule(id: &str, flows: &[&str], messages: &[&str], keys: &[String]) -> Value {
    json!({ "id": id, "flows": flows, "messages": messages, "permission": "allow", "key_exprs": keys })
}

/// The zenoh config (JSON) of `cfg`.
pub fn zenoh_config(cfg: &RouterConfig) -> anyhow::Result<Value> {
    let all = format!("{FLEET_ROOT}/**");
    let mut rules = Vec::new();
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    // Everyone known is told of the fleet's declarations (they carry no data); what each may
    // declare itself is its own rule.
    rules.push(rule(
        "declare-any",
        &["egress"],
        &["declare_subscriber", "declare_queryable"],
        std::slice::from_ref(&all),
    ));
    let mut known = Vec::new();
    if !cfg.monitors.is_empty() {
        for m in &cfg.monitors {
            names::check_key_chunk("monitor", m)?;
        }
        subjects.push(json!({ "id": "monitors", "cert_common_names": cfg.monitors.iter().map(|m| monitor_cn(m)).collect::<Vec<_>>() }));
        rules.push(rule(
            "monitor-read",
            &["ingress"],
            &["declare_subscriber", "query"],
            std::slice::from_ref(&all),
        ));
        rules.push(rule(
            "monitor-cmd",
            &["ingress"],
            &["put"],
            &[format!("{FLEET_ROOT}/*/*/{}", "cmd/**")],
        ));
        rules.push(rule("monitor-receive", &["egress"], &DATA, std::slice::from_ref(&all)));
        policies.push(json!({ "rules": ["declare-any", "monitor-read", "monitor-cmd", "monitor-receive"], "subjects": ["monitors"] }));
        known.push("monitors".to_string());
    }
    match cfg.role {
        Role::Store => {
            let store = cfg
                .store
                .as_deref()
                .ok_or_else(|| anyhow::anyhow!("role = \"store\" needs `store`"))?;
            names::check_key_chunk("store", store)?;
            if !cfg.stores.is_empty() {
                anyhow::bail!("`stores` is for role = \"fleet\"; a store router has `store`");
            }
            if cfg.store_map.is_some()
                && cfg.robots.iter().any(|r| r == crate::shared::ROUTER_CHUNK)
            {
                anyhow::bail!(
                    "a robot may not be named {:?} where the router keeps the store's map (`store_map`): its key is the shared map's",
                    crate::shared::ROUTER_CHUNK
                );
            }
            for r in &cfg.robots {
                names::check_key_chunk("robot", r)?;
                // key expressions under the robot's own prefix (wildcards: not fleet keys)
                let own = |tail: &str| format!("{FLEET_ROOT}/{store}/{r}/{tail}");
                let mine = own("**");
                let (cmd, ingest) = (own("cmd/**"), own("ingest/**"));
                let id = format!("robot-{r}");
                subjects.push(json!({ "id": id, "cert_common_names": [robot_cn(store, r)] }));
                rules.push(rule(
                    &format!("{id}-publish"),
                    &["ingress"],
                    &["put", "delete", "declare_queryable", "reply"],
                    std::slice::from_ref(&mine),
                ));
                rules.push(rule(
                    &format!("{id}-subscribe"),
                    &["ingress"],
                    &["declare_subscriber"],
                    &[cmd.clone(), ingest.clone()],
                ));
                rules.push(rule(
                    &format!("{id}-receive"),
                    &["egress"],
                    &["put", "delete"],
                    &[cmd, ingest],
                ));
                // a query reaches only the queryables it matches: the robot's own
                rules.push(rule(
                    &format!("{id}-queried"),
                    &["egress"],
                    &["query"],
                    std::slice::from_ref(&all),
                ));
                policies.push(json!({
                    "rules": ["declare-any", format!("{id}-publish"), format!("{id}-subscribe"), format!("{id}-receive"), format!("{id}-queried")],
                    "subjects": [id],
                }));
                // the robot's phone: puts into the robot's ingest keys, nothing else
                let phone = format!("phone-{r}");
                subjects.push(json!({ "id": phone, "cert_common_names": [phone_cn(store, r)] }));
                rules.push(rule(
                    &format!("{phone}-stream"),
                    &["ingress"],
                    &["put"],
                    std::slice::from_ref(&own("ingest/**")),
                ));
                policies.push(json!({ "rules": ["declare-any", format!("{phone}-stream")], "subjects": [phone] }));
                known.push(format!("robot {r}"));
            }
            // the link to the fleet router: this store's data up, queries and commands down
            subjects.push(json!({ "id": "fleet-router", "cert_common_names": [FLEET_ROUTER_CN] }));
            push_link(&mut rules, &mut policies, "fleet-router", store)?;
        }
        Role::Fleet => {
            if cfg.store.is_some() || !cfg.robots.is_empty() {
                anyhow::bail!(
                    "`store` and `robots` are for role = \"store\"; the fleet router lists `stores`"
                );
            }
            if cfg.store_map.is_some() || cfg.catalog.is_some() || cfg.aisles.is_some() {
                anyhow::bail!(
                    "`store_map`, `catalog` and `aisles` are for role = \"store\": a store's router keeps its store's map"
                );
            }
            for s in &cfg.stores {
                names::check_key_chunk("store", s)?;
                let id = format!("router-{s}");
                subjects.push(json!({ "id": id, "cert_common_names": [store_router_cn(s)] }));
                push_link(&mut rules, &mut policies, &id, s)?;
                known.push(format!("store {s}"));
            }
        }
    }
    let tls = json!({
        "root_ca_certificate": cfg.ca,
        "listen_certificate": cfg.cert,
        "listen_private_key": cfg.key,
        "connect_certificate": cfg.cert,
        "connect_private_key": cfg.key,
        "enable_mtls": true,
        "verify_name_on_connect": true,
    });
    tracing::debug!(?known, "access control");
    Ok(json!({
        "mode": "router",
        "listen": { "endpoints": cfg.listen },
        "connect": { "endpoints": cfg.connect },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": { "tls": tls } },
        "access_control": {
            "enabled": true,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }))
}

/// A router-to-router link for `store`: its data both ways, queries on anything.
fn push_link(
    rules: &mut Vec<Value>,
    policies: &mut Vec<Value>,
    subject: &str,
    store: &str,
) -> Result<(), KeyError> {
    names::check_key_chunk("store", store)?;
    let data = format!("{FLEET_ROOT}/{store}/**");
    let all = format!("{FLEET_ROOT}/**");
    let id = format!("{subject}-link");
    rules.push(rule(&format!("{id}-data"), &["ingress", "egress"], &DATA, &[data]));
    rules.push(rule(
        &format!("{id}-query"),
        &["ingress", "egress"],
        &["query"],
        std::slice::from_ref(&all),
    ));
    // a router declares what its side subscribes to and answers, for the whole fleet
    rules.push(rule(
        &format!("{id}-declare"),
        &["ingress"],
        &["declare_subscriber", "declare_queryable"],
        &[all],
    ));
    policies.push(json!({ "rules": ["declare-any", format!("{id}-data"), format!("{id}-query"), format!("{id}-declare")], "subjects": [subject] }));
    Ok(())
}

/// Reads `path`.
pub fn load(path: &std::path::Path) -> anyhow::Result<RouterConfig> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| anyhow::anyhow!("{}: cannot read the router config: {e}", path.display()))?;
    let de = toml::Deserializer::parse(&text)
        .map_err(|e| anyhow::anyhow!("{}: not TOML: {e}", path.display()))?;
    let cfg: RouterConfig = serde_path_to_error::deserialize(de)
        .map_err(|e| anyhow::anyhow!("{}: {}: {}", path.display(), e.path(), e.inner()))?;
    for p in [&cfg.ca, &cfg.cert, &cfg.key] {
        if !p.is_file() {
            anyhow::bail!(
                "{}: {}: no such file (make the certificates with deploy/certs/make-certs.sh)",
                path.display(),
                p.display()
            );
        }
    }
    Ok(cfg)
}

/// The zenoh config of `cfg`, as zenoh reads it (so `--print` refuses what `run` would).
pub fn checked(cfg: &RouterConfig) -> anyhow::Result<zenoh::Config> {
    let json = zenoh_config(cfg)?;
    zenoh::Config::from_json5(&json.to_string())
        .map_err(|e| anyhow::anyhow!("router: the zenoh config it made is refused: {e}"))
}

/// Runs the router until `stop` is set.
pub fn run(cfg: &RouterConfig, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
    use zenoh::Wait;
    let z = checked(cfg)?;
    let session = zenoh::open(z)
        .wait()
        .map_err(|e| anyhow::anyhow!("router: cannot start on {:?}: {e}", cfg.listen))?;
    let _store = match &cfg.storage {
        Some(p) => Some(serve_store(&session, std::sync::Arc::new(Store::open(p)?))?),
        None => None,
    };
    let _shared = match (&cfg.store_map, &cfg.store) {
        (Some(path), Some(store)) => Some(crate::shared::serve(
            &session,
            &crate::shared::SharedConfig {
                store: store.clone(),
                path: path.clone(),
                catalog: cfg.catalog.clone(),
                aisles: cfg.aisles.clone(),
            },
        )?),
        _ => None,
    };
    tracing::info!(role = ?cfg.role, store = ?cfg.store, listen = ?cfg.listen, connect = ?cfg.connect, storage = ?cfg.storage, zid = %session.zid(), "router up");
    let mut notifier = piggyback_sdk::notify::Notifier::from_env();
    notifier.ready();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        notifier.alive();
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    notifier.stopping();
    tracing::info!("router stopping");
    session.close().wait().map_err(|e| anyhow::anyhow!("router: closing: {e}"))?;
    Ok(())
}

/// The attachment a router's stored reply carries (the robot's own replies carry none).
pub const STORED: &[u8] = b"piggyback-stored";
/// Run events kept per robot.
const EVENTS_KEPT: u64 = 64;

const LATEST: redb::TableDefinition<&str, &[u8]> = redb::TableDefinition::new("latest");

/// The topics a router keeps (the last of each per robot; the last 64 run events).
fn kept(key: &str) -> Option<&'static str> {
    let chunks: Vec<&str> = key.split('/').collect();
    let [root, _, _, topic] = chunks.as_slice() else { return None };
    if *root != FLEET_ROOT {
        return None;
    }
    KEPT.into_iter().flatten().find(|t| t == topic)
}

/// The fleet topics a router keeps.
const KEPT: [Option<&str>; 6] = [
    names::MAP.fleet,
    names::TRAJECTORY.fleet,
    names::CLOSURE.fleet,
    names::CONTROL.fleet,
    // the store map and what each run changed (the store-map stage): the last of each robot's
    names::STORE_MAP.fleet,
    names::STORE_CHANGES.fleet,
];

/// The router's store (`storage = "FILE"` in its config): every robot's last map, trajectory,
/// closure report, store map and store changes, and its last 64 run events, in a redb file, so a monitor can ask for the map of a
/// robot that is offline, after the router restarted too. Stored replies carry the
/// [`STORED`] attachment; `piggyback query` and `monitor` prefer a robot's own answer.
pub struct Store {
    db: redb::Database,
}

impl Store {
    pub fn open(path: &std::path::Path) -> anyhow::Result<Self> {
        let db = redb::Database::create(path).map_err(|e| {
            anyhow::anyhow!("{}: cannot open the router's store: {e}", path.display())
        })?;
        let w = db.begin_write()?;
        w.open_table(LATEST)?;
        w.commit()?;
        Ok(Self { db })
    }

    /// Keeps `bytes` put on `key` if it is a kept topic (a delete removes the kept value).
    pub fn put(&self, key: &str, bytes: &[u8], delete: bool) -> anyhow::Result<()> {
        let Some(topic) = kept(key) else { return Ok(()) };
        let w = self.db.begin_write()?;
        {
            let mut t = w.open_table(LATEST)?;
            if Some(topic) == names::CONTROL.fleet {
                // the last EVENTS_KEPT events under keys that sort in arrival order
                let count_key = format!("{key}#count");
                let n = t
                    .get(count_key.as_str())?
                    .and_then(|v| v.value().try_into().ok().map(u64::from_le_bytes))
                    .unwrap_or(0);
                if !delete {
                    t.insert(format!("{key}#{n:020}").as_str(), bytes)?;
                    t.insert(count_key.as_str(), (n + 1).to_le_bytes().as_slice())?;
                    if n >= EVENTS_KEPT {
                        t.remove(format!("{key}#{:020}", n - EVENTS_KEPT).as_str())?;
                    }
                }
            } else if delete {
                t.remove(key)?;
            } else {
                t.insert(key, bytes)?;
            }
        }
        w.commit()?;
        Ok(())
    }

    /// Every kept value of `topic` whose key matches `selector_key` (a key expression), as
    /// (key, bytes), events oldest first.
    pub fn get(
        &self,
        selector_key: &zenoh::key_expr::KeyExpr<'_>,
        topic: &str,
    ) -> anyhow::Result<Vec<(String, Vec<u8>)>> {
        let r = self.db.begin_read()?;
        let t = r.open_table(LATEST)?;
        let mut out = Vec::new();
        for item in t.iter()? {
            let (k, v) = item?;
            let k = k.value();
            if k.ends_with("#count") {
                continue;
            }
            let key = k.split('#').next().unwrap_or(k);
            if kept(key) != Some(topic) {
                continue;
            }
            let Ok(ke) = zenoh::key_expr::KeyExpr::try_from(key) else { continue };
            if selector_key.intersects(&ke) {
                out.push((key.to_string(), v.value().to_vec()));
            }
        }
        Ok(out)
    }
}

/// A kept map or store map (`bytes`, of `topic`) with only the items matching `item`, as the
/// robots' queryables answer `?item=NAME`; any other topic as it is.
fn matching(topic: &str, bytes: Vec<u8>, item: &str) -> Vec<u8> {
    use piggyback_proto::pb;
    use prost::Message;
    if Some(topic) == names::MAP.fleet
        && let Ok(m) = pb::ObjectMap::decode(bytes.as_slice())
    {
        return piggyback_mapping::map::matching(&m, item).encode_to_vec();
    }
    if Some(topic) == names::STORE_MAP.fleet
        && let Ok(m) = pb::StoreMap::decode(bytes.as_slice())
    {
        return piggyback_store_map::stage::matching(&m, item).encode_to_vec();
    }
    bytes
}

/// Subscribes the router's own session to the kept topics and answers queries for them from
/// the store. Returns the handles that keep both alive.
pub fn serve_store(
    session: &zenoh::Session,
    store: std::sync::Arc<Store>,
) -> anyhow::Result<Box<dyn Send>> {
    use zenoh::Wait;
    let mut subs = Vec::new();
    for topic in KEPT.into_iter().flatten() {
        let s = store.clone();
        // only what is kept: a subscription on the fleet router pulls it up from every store
        let sub = session
            .declare_subscriber(format!("{FLEET_ROOT}/*/*/{topic}"))
            .callback(move |m| {
                let key = m.key_expr().to_string();
                let delete = m.kind() == zenoh::sample::SampleKind::Delete;
                if let Err(e) = s.put(&key, &m.payload().to_bytes(), delete) {
                    tracing::warn!(%key, "router store: cannot keep it: {e:#}");
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("router store: cannot subscribe: {e}"))?;
        subs.push(sub);
    }
    let mut queryables = Vec::new();
    for topic in KEPT.into_iter().flatten() {
        let s = store.clone();
        let q = session
            .declare_queryable(format!("{FLEET_ROOT}/*/*/{topic}"))
            .callback(move |q| {
                let item = q.parameters().get("item").map(str::to_string);
                let found = match s.get(q.key_expr(), topic) {
                    Ok(f) => f,
                    Err(e) => {
                        tracing::warn!("router store: {e:#}");
                        return;
                    }
                };
                for (key, mut bytes) in found {
                    if let Some(item) = &item {
                        bytes = matching(topic, bytes, item);
                    }
                    if let Err(e) = q.reply(key, bytes).attachment(STORED).wait() {
                        tracing::warn!(error = %e, "router store: reply failed");
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("router store: cannot declare a queryable: {e}"))?;
        queryables.push(q);
    }
    Ok(Box::new((subs, queryables)))
}
