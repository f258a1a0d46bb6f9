//! The fleet room: what a robot's data becomes on zenoh and the operators' tools on it — the
//! `[fleet]` settings and the zenoh config they make ([`FleetSection`], [`zenoh_config`]), the
//! robot's bridge from the bus and its health board onto zenoh with its queryables
//! ([`bridge`]), a store's or the fleet's zenoh router with its store of the robots' latest
//! results ([`router`]) and, at a store's router, the store's shared map ([`shared`]), the
//! clients (`query` and `monitor`, [`query`]) and the Foxglove viewer ([`view`]). The keys and schemas are `piggyback_proto::names`'.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub mod bridge;
pub mod query;
pub mod router;
pub mod shared;
pub mod view;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    Peer,
    Client,
    Router,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FleetSection {
    pub enabled: bool,
    pub mode: ZenohMode,
    /// zenoh endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// zenoh endpoints to connect to (a store router in a fleet deployment).
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
    /// A native zenoh json5 config (TLS, access control) applied before the keys above.
    pub zenoh_config: Option<PathBuf>,
}

impl Default for FleetSection {
    fn default() -> Self {
        Self {
            enabled: true,
            mode: ZenohMode::Peer,
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: vec![],
            multicast_scouting: false,
            zenoh_config: None,
        }
    }
}

/// The zenoh config of `[fleet]`: the native json5 file if given, then our keys on top.
pub fn zenoh_config(cfg: &FleetSection) -> anyhow::Result<zenoh::Config> {
    let mut z = match &cfg.zenoh_config {
        Some(p) => {
            zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => zenoh::Config::default(),
    };
    // "client" (a robot of a store router) opens as a zenoh peer that connects to its router
    // only: a zenoh client cannot open while its router is down (zenoh 1.10 fails at once), and
    // a robot that boots before its store's router must run and record all the same. It
    // listens nowhere and learns no other peers (gossip off), so it is a leaf of its router.
    let mode = match cfg.mode {
        ZenohMode::Peer | ZenohMode::Client => "peer",
        ZenohMode::Router => "router",
    };
    let set = |z: &mut zenoh::Config, k: &str, v: String| {
        z.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("fleet: zenoh config {k} = {v}: {e}"))
    };
    set(&mut z, "mode", format!("{mode:?}"))?;
    if !cfg.listen.is_empty() {
        set(&mut z, "listen/endpoints", serde_json::to_string(&cfg.listen)?)?;
    }
    if !cfg.connect.is_empty() {
        set(&mut z, "connect/endpoints", serde_json::to_string(&cfg.connect)?)?;
    }
    set(&mut z, "scouting/multicast/enabled", cfg.multicast_scouting.to_string())?;
    if cfg.mode == ZenohMode::Client {
        set(&mut z, "listen/endpoints", serde_json::to_string(&cfg.listen)?)?;
        set(&mut z, "scouting/gossip/enabled", "false".into())?;
        set(&mut z, "connect/exit_on_failure", "false".into())?;
    }
    Ok(z)
}
