//! `piggyback query ITEM [--store S] [--connect ENDPOINT] [--json]`: "where is the oat milk?" —
//! asks every robot's map queryable (`piggyback/<store>/<robot>/map?item=ITEM`, which answers
//! with the matching items of its latest map, fuzzy and best first) and prints each match with
//! its store, robot, position and how sure the map is (observations, spread, whether the map
//! was loop-closed, where its names and depth came from).

use std::time::Duration;

use anyhow::Context;
use piggyback_proto::names;
use piggyback_proto::pb;
use prost::Message;
use serde::Serialize;
use zenoh::Wait;

use crate::config::{FleetSection, ZenohMode};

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
}

/// Asks (see the module docs); matches best first.
pub fn query(
    item: &str,
    store: Option<&str>,
    connect: &[String],
    zenoh_config: Option<&std::path::Path>,
    timeout: Duration,
) -> anyhow::Result<Vec<Match>> {
    let fleet = FleetSection {
        enabled: true,
        mode: ZenohMode::Client,
        listen: vec![],
        connect: connect.to_vec(),
        multicast_scouting: false,
        zenoh_config: zenoh_config.map(std::path::Path::to_path_buf),
    };
    let session = zenoh::open(crate::bridge::zenoh_config(&fleet)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("query: cannot connect to {connect:?}: {e}"))?;
    let topic = names::MAP.fleet.unwrap_or("map");
    let key = format!("{}/{}/*/{topic}", names::FLEET_ROOT, store.unwrap_or("*"));
    let selector = format!("{key}?item={item}");
    let replies = session
        .get(&selector)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("query {selector}: {e}"))?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue }; // a robot without a map yet
        let parts: Vec<&str> = sample.key_expr().as_str().split('/').collect();
        let (store, robot) = match parts.as_slice() {
            [_, s, r, ..] => (s.to_string(), r.to_string()),
            _ => continue,
        };
        let map = pb::ObjectMap::decode(sample.payload().to_bytes().as_ref())
            .with_context(|| format!("query: {}: not an ObjectMap", sample.key_expr()))?;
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
                score: piggyback_mapping::names::similarity(item, &it.name),
            });
        }
    }
    let _ = session.close().wait();
    out.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(b.observations.cmp(&a.observations))
            .then(a.store.cmp(&b.store))
    });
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
            if m.refined { "loop-closed" } else { "live" },
            m.score
        ));
    }
    s
}
