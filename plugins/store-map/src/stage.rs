//! The store-map stage (`kind = "store-map"`): each run's loop-closed object map (a `map` with
//! `refined`) in, aligned to its store's map, fused and compared ([`crate::store`]); the store's
//! map out on `store_map` and what the run changed (or why it was kept apart) on
//! `store_changes` — both on the fleet (`…/store-map`, `…/changes`). The run's captures, placed
//! by its loop-closed trajectory, say which places its pictures covered (for *missing*).
//!
//! The map is kept in a redb file (`path`) after every run and read back at the start, so it
//! survives a restart; a run already taken (a map republished, or replayed to a restarted
//! stage) is not merged twice. A write that fails is logged and shown in the stage's health;
//! the map goes on in memory.
//!
//! # Configuration (every key optional; the defaults)
//!
//! ```toml
//! store = "store"            # the store's id (one map per store; the daemon's [daemon] store)
//! path = ""                  # the redb file that keeps it ("": not kept, in memory only)
//! catalog = ""               # the store's products, a CSV sku,name,aliases ("": none)
//! catalog_min_score = 0.8    # a name this alike to a catalog entry's takes its name and SKU
//! aisles = ""                # the store's aisles, a CSV aisle,front_x,front_y,back_x,back_y ("": none)
//! [merge]
//! moved_m = 1.0              # farther from its place: moved
//! moved_sigmas = 2.5         # ...and farther than this many σ of the two places' difference
//! coverage_m = 2.5           # a capture this close covered an item's place
//! missing_after = 2          # covered and not seen this many runs in a row: missing
//! min_pictures = 3           # in this many pictures of one run, an item can go missing
//! run_sigma_m = 0.15         # the least a run's items are taken to be off (the refit's σ)
//! same_dock_m = 2.0          # a run aligned within this (and same_dock_deg) is from the map's dock:
//! same_dock_deg = 15.0       # the store's frame is the robust mean of those runs' dock frames
//! [merge.align]
//! min_similarity = 0.85
//! inlier_m = 0.75
//! min_baseline_m = 1.0
//! min_inliers = 6
//! min_inlier_share = 0.3
//! max_hypotheses = 20000
//! ```

use std::collections::VecDeque;
use std::path::PathBuf;

use piggyback_proto::geometry::{Pose, interpolate};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, Stage, StageError};
use prost::Message;
use serde::{Deserialize, Serialize};

use crate::persist::Maps;
use crate::store::{RunInput, RunItem, Shot, StoreConfig, StoreMap, Update};

/// `[[stages]] kind = "store-map"` settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StoreMapConfig {
    /// The store's id. Default `"store"`.
    pub store: String,
    /// The redb file that keeps the map; empty: in memory only.
    pub path: PathBuf,
    /// The store's product catalog, a CSV ([`crate::catalog`]); empty: none.
    pub catalog: PathBuf,
    /// A name at least this alike to a catalog entry's takes its name and SKU. Default 0.8.
    pub catalog_min_score: f64,
    /// The store's aisles, a CSV ([`crate::aisles`]): each item is said to be in its aisle, so
    /// far from the front; empty: none.
    pub aisles: PathBuf,
    pub merge: StoreConfig,
}

impl Default for StoreMapConfig {
    fn default() -> Self {
        Self {
            store: String::new(),
            path: PathBuf::new(),
            catalog: PathBuf::new(),
            catalog_min_score: 0.8,
            aisles: PathBuf::new(),
            merge: StoreConfig::default(),
        }
    }
}

/// Why the config was rejected.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreMapError {
    #[error(
        "store-map config: {path}: {message} (keys: store, path, catalog, catalog_min_score, aisles, [merge], [merge.align]; see plugins/store-map/src/stage.rs)"
    )]
    Toml { path: String, message: String },
    #[error("store-map config: {field} = {value}: expected {expected}")]
    Number { field: &'static str, value: f64, expected: &'static str },
    #[error(transparent)]
    Persist(#[from] crate::persist::PersistError),
    #[error(transparent)]
    Catalog(#[from] crate::catalog::CatalogError),
    #[error(transparent)]
    Aisles(#[from] crate::aisles::AislesError),
}

impl StoreMapConfig {
    /// From the daemon's `[stages.config]` table, checked.
    pub fn from_toml(table: &toml::Table) -> Result<Self, StoreMapError> {
        let mut cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| StoreMapError::Toml {
                path: e.path().to_string(),
                message: e.inner().message().to_string(),
            })?;
        if cfg.store.is_empty() {
            cfg.store = "store".into();
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every number.
    pub fn validate(&self) -> Result<(), StoreMapError> {
        let m = &self.merge;
        let a = &m.align;
        let positive = "a finite number > 0";
        let checks: [(&'static str, f64, bool, &'static str); 9] = [
            (
                "catalog_min_score",
                self.catalog_min_score,
                (0.0..=1.0).contains(&self.catalog_min_score),
                "between 0 and 1",
            ),
            ("merge.moved_m", m.moved_m, m.moved_m > 0.0, positive),
            ("merge.moved_sigmas", m.moved_sigmas, m.moved_sigmas >= 0.0, "a number >= 0"),
            ("merge.coverage_m", m.coverage_m, m.coverage_m > 0.0, positive),
            ("merge.run_sigma_m", m.run_sigma_m, m.run_sigma_m > 0.0, positive),
            ("merge.align.inlier_m", a.inlier_m, a.inlier_m > 0.0, positive),
            ("merge.align.min_baseline_m", a.min_baseline_m, a.min_baseline_m > 0.0, positive),
            (
                "merge.align.min_similarity",
                a.min_similarity,
                (0.0..=1.0).contains(&a.min_similarity),
                "between 0 and 1",
            ),
            (
                "merge.align.min_inlier_share",
                a.min_inlier_share,
                (0.0..=1.0).contains(&a.min_inlier_share),
                "between 0 and 1",
            ),
        ];
        for (field, value, ok, expected) in checks {
            if !(ok && value.is_finite()) {
                return Err(StoreMapError::Number { field, value, expected });
            }
        }
        for (field, v) in [
            ("merge.missing_after", m.missing_after as f64),
            ("merge.align.min_inliers", a.min_inliers as f64),
            ("merge.align.max_hypotheses", a.max_hypotheses as f64),
        ] {
            if v < 1.0 {
                return Err(StoreMapError::Number { field, value: v, expected: "at least 1" });
            }
        }
        Ok(())
    }
}

/// Runs whose captures and trajectory are kept until their map comes.
const RUNS_KEPT: usize = 4;

struct RunData {
    run_id: String,
    /// The capture's id, its frame's time and its (odometry) pose.
    captures: Vec<(u64, u64, Pose)>,
    refined: Option<Vec<Pose>>,
}

/// The stage.
pub struct StoreMapStage {
    config: StoreMapConfig,
    catalog: Option<crate::catalog::Catalog>,
    aisles: Option<crate::aisles::Aisles>,
    map: StoreMap,
    maps: Option<Maps>,
    runs: VecDeque<RunData>,
    last_error: Option<String>,
}

impl StoreMapStage {
    /// Opens (or creates) the store's map at `config.path`.
    pub fn new(config: StoreMapConfig) -> Result<Self, StoreMapError> {
        config.validate()?;
        let maps =
            (!config.path.as_os_str().is_empty()).then(|| Maps::open(&config.path)).transpose()?;
        let catalog = (!config.catalog.as_os_str().is_empty())
            .then(|| crate::catalog::Catalog::from_csv(&config.catalog))
            .transpose()?;
        let aisles = (!config.aisles.as_os_str().is_empty())
            .then(|| crate::aisles::Aisles::from_csv(&config.aisles))
            .transpose()?;
        let map = match &maps {
            Some(m) => m.get(&config.store)?.unwrap_or_else(|| StoreMap::new(&config.store)),
            None => StoreMap::new(&config.store),
        };
        tracing::info!(
            store = config.store,
            items = map.items.len(),
            runs = map.runs,
            kept = !config.path.as_os_str().is_empty(),
            "store map loaded"
        );
        Ok(Self { config, catalog, aisles, map, maps, runs: VecDeque::new(), last_error: None })
    }

    /// From the daemon's `[stages.config]` table.
    pub fn from_toml(table: &toml::Table) -> Result<Self, StoreMapError> {
        Self::new(StoreMapConfig::from_toml(table)?)
    }

    /// The store's map now.
    pub fn map(&self) -> &StoreMap {
        &self.map
    }

    /// The store's map now, as its message (each item in its aisle, with the store's aisles).
    pub fn message(&self) -> pb::StoreMap {
        let mut m = map_pb(&self.map);
        if let Some(a) = &self.aisles {
            locate_items(&mut m, a);
        }
        m
    }

    fn run(&mut self, run_id: &str) -> &mut RunData {
        if let Some(i) = self.runs.iter().position(|r| r.run_id == run_id) {
            return &mut self.runs[i];
        }
        if self.runs.len() >= RUNS_KEPT {
            self.runs.pop_front();
        }
        self.runs.push_back(RunData {
            run_id: run_id.to_string(),
            captures: Vec::new(),
            refined: None,
        });
        let last = self.runs.len() - 1;
        &mut self.runs[last]
    }

    fn on_map(&mut self, m: &pb::ObjectMap, out: &mut Outputs) -> Result<(), StageError> {
        if !m.refined || self.map.has_seen(&m.run_id) {
            return Ok(());
        }
        let data = self.run(&m.run_id);
        let captures: Vec<Shot> = data
            .captures
            .iter()
            .map(|(_, t, p)| {
                let q = data.refined.as_deref().and_then(|r| interpolate(r, *t, 1_000_000_000));
                let q = q.unwrap_or(*p);
                Shot { x: q.x, y: q.y, yaw: q.yaw }
            })
            .collect();
        let shot_of: std::collections::HashMap<u64, usize> =
            data.captures.iter().enumerate().map(|(k, c)| (c.0, k)).collect();
        let items: Vec<RunItem> = m
            .items
            .iter()
            .map(|i| {
                let (name, sku) = match &self.catalog {
                    Some(c) => {
                        let g = c.ground(&i.name, self.config.catalog_min_score);
                        (g.name, g.sku)
                    }
                    None => (piggyback_mapping::names::normalize(&i.name), String::new()),
                };
                RunItem {
                    name,
                    x: i.x,
                    y: i.y,
                    spread_m: i.spread_m,
                    pictures: i.observations,
                    sku,
                    shots: i.captures.iter().filter_map(|c| shot_of.get(c).copied()).collect(),
                }
            })
            .collect();
        // a catalog makes a captioner's variants of one product one name: one item where they
        // are within the move gate of each other
        let items = if self.catalog.is_some() {
            merge_alike(items, self.config.merge.moved_m)
        } else {
            items
        };
        let run = RunInput {
            run_id: &m.run_id,
            t_ns: m.t_ns,
            items: &items,
            captures: &captures,
            aisles: self.aisles.as_ref(),
        };
        self.map.catalog = self.catalog.is_some();
        let u = self.map.update(&run, &self.config.merge);
        tracing::info!(
            store = self.config.store,
            run = m.run_id,
            aligned = u.alignment.is_some(),
            items = self.map.items.len(),
            changes = u.changes.iter().filter(|c| c.kind != crate::Status::Confirmed).count(),
            "store map: {}",
            u.reason
        );
        if let Some(maps) = &self.maps
            && let Err(e) = maps.put(&self.map)
        {
            tracing::error!(store = self.config.store, "store map not kept: {e}");
            self.last_error = Some(e.to_string());
        }
        out.publish(&names::STORE_CHANGES, m.t_ns, &changes_pb(&self.config.store, m.t_ns, &u))?;
        out.publish(&names::STORE_MAP, m.t_ns, &self.message())
    }
}

/// Items of one name within `within_m` of each other made one (the place weighted by their
/// pictures, the spread the widest, the pictures summed).
fn merge_alike(items: Vec<RunItem>, within_m: f64) -> Vec<RunItem> {
    let mut out: Vec<RunItem> = Vec::with_capacity(items.len());
    for i in items {
        let near =
            out.iter_mut().find(|o| o.name == i.name && (o.x - i.x).hypot(o.y - i.y) <= within_m);
        match near {
            Some(o) => {
                let (a, b) = (f64::from(o.pictures.max(1)), f64::from(i.pictures.max(1)));
                o.x = (a * o.x + b * i.x) / (a + b);
                o.y = (a * o.y + b * i.y) / (a + b);
                o.spread_m = o.spread_m.max(i.spread_m);
                o.pictures += i.pictures;
                o.shots.extend(i.shots);
            }
            None => out.push(i),
        }
    }
    out
}

/// The store map as its message.
pub fn map_pb(m: &StoreMap) -> pb::StoreMap {
    pb::StoreMap {
        store: m.store.clone(),
        t_ns: m.t_ns,
        frame_id: "map".into(),
        items: m
            .items
            .iter()
            .map(|i| pb::StoreMapItem {
                name: i.name.clone(),
                x: i.x,
                y: i.y,
                spread_m: i.spread_m(),
                runs_seen: i.runs_seen,
                status: i.status.as_str().into(),
                first_seen_ns: i.first_seen_ns,
                last_seen_ns: i.last_seen_ns,
                last_run: i.last_run.clone(),
                missed: i.missed,
                pictures: i.pictures,
                sku: i.sku.clone(),
                aisle: String::new(),
                aisle_m: 0.0,
                tentative: i.tentative,
            })
            .collect(),
        runs: m.runs,
        kept_apart: m.kept_apart,
        catalog: m.catalog,
    }
}

/// Each item of `m` in its aisle of `aisles`, with its distance from the aisle's front (none
/// where it is near no aisle).
pub fn locate_items(m: &mut pb::StoreMap, aisles: &crate::aisles::Aisles) {
    for i in &mut m.items {
        let at = aisles.locate(i.x, i.y);
        i.aisle = at.as_ref().map_or_else(String::new, |l| l.aisle.clone());
        i.aisle_m = at.map_or(0.0, |l| l.from_front_m);
    }
}

/// `m` with only the items matching `item` — the item of that SKU, else those whose name
/// matches, best first (the mapping's fuzzy ranking, `QUERY_MIN_SCORE`): what the fleet's
/// store-map queryable answers for `?item=NAME` (or `?item=SKU`).
pub fn matching(m: &pb::StoreMap, item: &str) -> pb::StoreMap {
    // a SKU names one product: its item alone
    let by_sku: Vec<pb::StoreMapItem> = m
        .items
        .iter()
        .filter(|i| !i.sku.is_empty() && i.sku.eq_ignore_ascii_case(item.trim()))
        .cloned()
        .collect();
    if !by_sku.is_empty() {
        return pb::StoreMap { items: by_sku, ..m.clone() };
    }
    let items = piggyback_mapping::names::rank(
        item,
        &m.items,
        |i| i.name.as_str(),
        piggyback_mapping::map::QUERY_MIN_SCORE,
    )
    .into_iter()
    .map(|(_, i)| i.clone())
    .collect();
    pb::StoreMap { items, ..m.clone() }
}

/// A run's update as its message.
pub fn changes_pb(store: &str, t_ns: u64, u: &Update) -> pb::StoreChanges {
    let a = u.alignment.as_ref();
    pb::StoreChanges {
        store: store.to_string(),
        run_id: u.run_id.clone(),
        t_ns,
        aligned: a.is_some(),
        reason: u.reason.clone(),
        candidates: a.map_or(0, |a| a.candidates as u32),
        inliers: a.map_or(0, |a| a.inliers.len() as u32),
        rms_m: a.map_or(0.0, |a| a.rms_m),
        yaw_rad: a.map_or(0.0, |a| a.motion.yaw),
        tx: a.map_or(0.0, |a| a.motion.tx),
        ty: a.map_or(0.0, |a| a.motion.ty),
        dropped: u.dropped as u32,
        sigma_m: u.sigma_m,
        changes: u
            .changes
            .iter()
            .map(|c| pb::StoreChange {
                name: c.name.clone(),
                kind: c.kind.as_str().into(),
                x: c.x,
                y: c.y,
                has_from: c.from.is_some(),
                from_x: c.from.map_or(0.0, |f| f.0),
                from_y: c.from.map_or(0.0, |f| f.1),
                distance_m: c.distance_m,
            })
            .collect(),
    }
}

impl Stage for StoreMapStage {
    fn inputs(&self) -> Inputs {
        Inputs {
            streams: vec![&names::CAPTURE, &names::TRAJECTORY_REFINED, &names::MAP],
            ..Inputs::default()
        }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(&names::STORE_MAP), OutputDecl::new(&names::STORE_CHANGES)]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        let Event::Output { stream, data, .. } = event else { return Ok(()) };
        if stream.name == names::CAPTURE.name {
            let c = pb::Capture::decode(*data).map_err(StageError::sample)?;
            if let Some(p) = &c.pose {
                let pose = Pose { t_ns: c.frame_t_ns, ..Pose::from(p) };
                self.run(&c.run_id).captures.push((c.id, c.frame_t_ns, pose));
            }
        } else if stream.name == names::TRAJECTORY_REFINED.name {
            let t = pb::Trajectory::decode(*data).map_err(StageError::sample)?;
            self.run(&t.run_id).refined = Some(t.poses.iter().map(Pose::from).collect());
        } else if stream.name == names::MAP.name {
            let m = pb::ObjectMap::decode(*data).map_err(StageError::sample)?;
            self.on_map(&m, out)?;
        }
        Ok(())
    }

    fn health(&self) -> Health {
        Health {
            last_error: self.last_error.clone(),
            figures: vec![
                ("items".into(), self.map.items.len() as f64),
                ("runs".into(), f64::from(self.map.runs)),
                ("kept_apart".into(), f64::from(self.map.kept_apart)),
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_docs_list_the_defaults() {
        let block = piggyback_sdk::harness::doc_toml_block(include_str!("stage.rs")).unwrap();
        let doc: toml::Table = block.parse().unwrap();
        let empty = StoreMapConfig::from_toml(&toml::Table::new()).unwrap();
        assert_eq!(StoreMapConfig::from_toml(&doc).unwrap(), empty);
    }
}
