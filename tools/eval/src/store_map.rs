//! `piggyback eval --store-map RUNS...`: the store map over a sequence of runs of one store (in
//! the order given: `simulate --batch --store NAME --day 0 --count 7` makes a week). Each run
//! goes through the default config's stages — the heading-frame network's odometry, the loop
//! closure with the products as landmarks, the capture trigger, the mapping stage — and the
//! store-map stage, whose map is kept in a redb file across the runs (as the daemon keeps it
//! across nights). After each run: the run's own map's item error and the store map's, against
//! that day's truth (`/truth/products`, names with one place), and the changes it reported
//! against the simulator's (`store_day` of the `piggyback.sim` metadata): *moved* reported for
//! products moved since the run before (precision, recall over the moved products the run's map
//! has), and each removed product reported *missing* within two runs.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use piggyback_proto::names;
use piggyback_proto::names::Stream;
use piggyback_proto::pb;
use piggyback_sdk::harness::Harness;
use piggyback_sdk::replay::{Pipeline, ReplayError, RunSpec};
use piggyback_store_map::stage::{StoreMapConfig, StoreMapStage};
use prost::Message;
use serde::{Deserialize, Serialize};

use crate::mapping::{
    MappingRow, MappingSetup, PoseSource, replay_error, row_stages, unique_truth,
};
use crate::runs::{EvalMethod, EvalRunError};

/// One run of the sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoreMapRun {
    pub recording: String,
    /// The simulator's day (`None`: no `store_day` in the metadata).
    pub day: Option<u32>,
    pub aligned: bool,
    pub reason: String,
    /// Mean item error of the run's own map and of the store map after it, m (items whose name
    /// has one true place that day).
    pub run_error_m: f64,
    pub store_error_m: f64,
    /// The same over the store map's confirmed items (not tentative: the map stands behind
    /// their places), and how many there are.
    #[serde(default)]
    pub store_error_confirmed_m: f64,
    #[serde(default)]
    pub store_confirmed: usize,
    pub store_items: usize,
    /// Moved: reported, of them truly moved since the run before, and the truly moved ones the
    /// run's map has.
    pub moved_reported: usize,
    pub moved_right: usize,
    pub moved_truth: usize,
    /// Reported missing, and of them truly removed.
    pub missing_reported: usize,
    pub missing_right: usize,
    /// Products removed since the day before, and those reported missing by the run after.
    pub removed: usize,
    /// Items the run's map has (the false alarms' denominator).
    pub run_items: usize,
    /// Items the store map dropped after this run (seen by one run only, misnamed most likely).
    #[serde(default)]
    pub dropped: usize,
    /// How far the run's items are off the store map's after the refit, m.
    #[serde(default)]
    pub run_sigma_m: f64,
    /// The scale that takes the run's map best onto the true places (Umeyama with scale over
    /// the items of one true place; > 1: the map is too small, the odometry's metres short).
    #[serde(default)]
    pub run_scale: f64,
    /// The same of the store map after the run, and its mean item error after that best
    /// similarity fit: the error that is left when the store's frame and scale are taken out,
    /// m. Fusion takes out what differs from run to run; a scale all runs share stays.
    #[serde(default)]
    pub store_scale: f64,
    #[serde(default)]
    pub store_error_similar_m: f64,
    /// With the store's aisles (the config's store-map `aisles`): of the store map's items with
    /// one true place in an aisle, those whose aisle is their true place's, and all of them.
    #[serde(default)]
    pub aisle_right: (usize, usize),
}

/// The whole sequence.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StoreMapReport {
    pub runs: Vec<StoreMapRun>,
    /// Removed products reported missing within two runs, of those removed (not counting the
    /// last run's, which had no second run).
    pub missing_within_two: (usize, usize),
}

impl StoreMapReport {
    /// The per-run table and the totals, Markdown.
    pub fn table_text(&self) -> String {
        let mut s = String::from(
            "| run | day | aligned | run σ [m] | run map error [m] | run map scale | store map error [m] | store map error, confirmed items [m] | store map scale, error after the best similarity fit [m] | items in their aisle | store items (confirmed) | dropped | moved: right / reported / truly moved | missing: right / reported | removed |\n|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for r in &self.runs {
            s += &format!(
                "| {} | {} | {} | {:.2} | {:.2} | {:.3} | {:.2} | {:.2} | {:.3}, {:.2} | {} | {} ({}) | {} | {} / {} / {} | {} / {} | {} |\n",
                r.recording,
                r.day.map_or("–".into(), |d| d.to_string()),
                if r.aligned { "yes" } else { "kept apart" },
                r.run_sigma_m,
                r.run_error_m,
                r.run_scale,
                r.store_error_m,
                r.store_error_confirmed_m,
                r.store_scale,
                r.store_error_similar_m,
                if r.aisle_right.1 == 0 {
                    "–".to_string()
                } else {
                    format!("{} / {}", r.aisle_right.0, r.aisle_right.1)
                },
                r.store_items,
                r.store_confirmed,
                r.dropped,
                r.moved_right,
                r.moved_reported,
                r.moved_truth,
                r.missing_right,
                r.missing_reported,
                r.removed,
            );
        }
        let sum = |f: fn(&StoreMapRun) -> usize| self.runs.iter().skip(1).map(f).sum::<usize>();
        let (right, reported, truth) =
            (sum(|r| r.moved_right), sum(|r| r.moved_reported), sum(|r| r.moved_truth));
        let items = sum(|r| r.run_items).max(1);
        s += &format!(
            "\nmoved (runs 2–): recall {right}/{truth}, precision {right}/{reported}, false alarms {:.1} % of the items a run saw; removed reported missing within two runs: {}/{}\n",
            100.0 * (reported - right) as f64 / items as f64,
            self.missing_within_two.0,
            self.missing_within_two.1
        );
        s
    }
}

/// True places by normalised name.
type Products = Vec<(String, [f64; 2])>;

/// A change of the simulator's: normalised name, kind, day.
type DayChange = (String, String, u32);

/// The JSON value `key` of a simulated recording's `piggyback.sim` metadata (`None`: not a
/// simulated recording, or no such key).
fn sim_metadata(path: &Path, key: &str) -> Option<serde_json::Value> {
    let meta = piggyback_recording::Reader::open(path).and_then(|r| r.metadata()).ok()?;
    serde_json::from_str(meta.get("piggyback.sim")?.get(key)?).ok()
}

/// The store map's items it stands behind: present (not missing) and not tentative.
fn confirmed(m: &pb::StoreMap) -> impl Iterator<Item = &pb::StoreMapItem> {
    m.items.iter().filter(|i| i.status != "missing" && !i.tentative)
}

/// The simulator's day and its changes from the metadata.
fn store_day(path: &Path) -> Option<(u32, Vec<DayChange>)> {
    let v = sim_metadata(path, "params")?;
    let d = v.get("store_day")?;
    let day = d["day"].as_u64()? as u32;
    let changes = d["changes"]
        .as_array()?
        .iter()
        .filter_map(|c| {
            Some((
                piggyback_mapping::names::normalize(c["name"].as_str()?),
                c["kind"].as_str()?.to_string(),
                c["day"].as_u64()? as u32,
            ))
        })
        .collect();
    Some((day, changes))
}

/// The products moved since the day before, waiting for their *moved* through the runs of
/// their day: with two robots the day's second run reports what the first did not see. Each
/// is counted once as truly moved (when a run first sees it) and once as found (when a run
/// reports it); a new day's first run starts afresh.
#[derive(Debug, Default)]
struct PendingMoved(std::collections::BTreeMap<String, bool>);

impl PendingMoved {
    /// A new day: its moved products wait, the day before's are let go.
    fn new_day(&mut self, moved: &BTreeSet<String>) {
        self.0 = moved.iter().map(|n| (n.clone(), false)).collect();
    }

    /// The waiting products a run saw for the first time: how many.
    fn seen(&mut self, run_names: &BTreeSet<String>) -> usize {
        let mut n = 0;
        for (name, seen) in &mut self.0 {
            if !*seen && run_names.contains(name) {
                *seen = true;
                n += 1;
            }
        }
        n
    }

    /// The run's *moved* reports of waiting products: how many (they wait no more).
    fn reported(&mut self, moved: &BTreeSet<String>) -> usize {
        moved.iter().filter(|n| self.0.remove(*n).is_some()).count()
    }
}

/// A simulated recording's dock in its store's plan (`world_in_map` of its `piggyback.sim`
/// metadata); the identity for a recording without it.
fn world_in_map(path: &Path) -> nalgebra::Isometry2<f64> {
    let dock = || -> Option<nalgebra::Isometry2<f64>> {
        let v = sim_metadata(path, "world_in_map")?;
        let f = |k: &str| v.get(k).and_then(serde_json::Value::as_f64);
        Some(nalgebra::Isometry2::new(nalgebra::Vector2::new(f("x")?, f("y")?), f("yaw")?))
    };
    dock().unwrap_or_else(nalgebra::Isometry2::identity)
}

/// Places in the frame of a run docked at `dock` moved into the frame of one docked at `first`
/// (both docks in the store's plan).
fn into_frame_of(
    first: &nalgebra::Isometry2<f64>,
    dock: &nalgebra::Isometry2<f64>,
    v: Vec<(String, [f64; 2])>,
) -> Vec<(String, [f64; 2])> {
    let m = first.inverse() * dock;
    v.into_iter()
        .map(|(n, p)| {
            let q = m * nalgebra::Point2::new(p[0], p[1]);
            (n, [q.x, q.y])
        })
        .collect()
}

/// `items` (name, x, y) whose name has one true place, each with that place.
fn with_truth<'a>(
    items: impl Iterator<Item = (&'a str, f64, f64)>,
    truth: &[(String, [f64; 2])],
) -> (Vec<nalgebra::Vector2<f64>>, Vec<nalgebra::Vector2<f64>>) {
    items
        .filter_map(|(n, x, y)| {
            let t = truth.iter().find(|t| t.0 == n)?;
            Some((nalgebra::Vector2::new(x, y), nalgebra::Vector2::new(t.1[0], t.1[1])))
        })
        .unzip()
}

/// Mean distance of `items` (name, x, y) from their one true place.
fn mean_error<'a>(
    items: impl Iterator<Item = (&'a str, f64, f64)>,
    truth: &[(String, [f64; 2])],
) -> f64 {
    let (est, tru) = with_truth(items, truth);
    let e = est.iter().zip(&tru).map(|(p, t)| (p - t).norm()).sum::<f64>();
    if est.is_empty() { f64::NAN } else { e / est.len() as f64 }
}

/// The similarity (rotation, translation, scale) that takes `items` (name, x, y) best onto
/// their one true place (Umeyama, `piggyback_proto::geometry`): its scale, and the items' mean
/// distance from their places after it, m. NaN with fewer than three items matched.
fn similar_fit<'a>(
    items: impl Iterator<Item = (&'a str, f64, f64)>,
    truth: &[(String, [f64; 2])],
) -> (f64, f64) {
    let (est, tru) = with_truth(items, truth);
    if est.len() < 3 {
        return (f64::NAN, f64::NAN);
    }
    let Ok(sim) = piggyback_proto::geometry::umeyama(&est, &tru, true) else {
        return (f64::NAN, f64::NAN);
    };
    let e = est.iter().zip(&tru).map(|(p, t)| (sim.apply(p) - t).norm()).sum::<f64>();
    (sim.scale, e / est.len() as f64)
}

/// Of `m`'s items (not missing) whose name has one true place that is in an aisle: those the
/// store map puts in that aisle, and all of them.
fn aisle_share(
    m: &pb::StoreMap,
    truth: &[(String, [f64; 2])],
    aisles: &piggyback_store_map::aisles::Aisles,
) -> (usize, usize) {
    let mut n = (0, 0);
    for i in m.items.iter().filter(|i| i.status != "missing") {
        let Some(t) = truth.iter().find(|t| t.0 == i.name) else { continue };
        let Some(true_aisle) = aisles.locate(t.1[0], t.1[1]) else { continue };
        n.1 += 1;
        n.0 += usize::from(i.aisle == true_aisle.aisle);
    }
    n
}

/// The store-map stage's inputs of one run, in the order its pipeline published them: stream,
/// time (ns), encoded message.
type StageInputs = Vec<(&'static Stream, u64, Vec<u8>)>;

/// The streams the store-map stage reads (as its `inputs`).
const STAGE_INPUTS: [&Stream; 3] = [&names::CAPTURE, &names::TRAJECTORY_REFINED, &names::MAP];

/// The messages of `stream` among `msgs` (stream, encoded), decoded.
fn decode_all<'a, M: Message + Default>(
    msgs: impl Iterator<Item = (&'a Stream, &'a [u8])>,
    stream: &Stream,
) -> Result<Vec<M>, prost::DecodeError> {
    msgs.filter(|(s, _)| s.name == stream.name).map(|(_, d)| M::decode(d)).collect()
}

/// Where `recording`'s store-map inputs are kept in `dir`.
fn maps_file(dir: &Path, recording: &Path) -> PathBuf {
    let stem = recording.file_stem().map_or_else(|| "run".into(), |s| s.to_string_lossy());
    dir.join(format!("{stem}.maps.mcap"))
}

/// One run through the default config's stages up to the mapping: what the store-map stage
/// takes of it. With `dir`, taken from `dir/<recording>.maps.mcap` when that file is there, else
/// computed and written to it.
fn run_maps(
    path: &Path,
    row: &MappingRow,
    setup: &MappingSetup<'_>,
    dir: Option<&Path>,
) -> Result<StageInputs, EvalRunError> {
    let err = |e: piggyback_sdk::BoxError| replay_error(path, &row.label, e);
    let kept = dir.map(|d| maps_file(d, path));
    if let Some(f) = kept.as_deref().filter(|f| f.exists()) {
        let r = piggyback_recording::Reader::open(f).map_err(|e| err(e.into()))?;
        let mut inputs = Vec::new();
        for m in r.messages().map_err(|e| err(e.into()))? {
            let m = m.map_err(|e| err(e.into()))?;
            if let Some(s) = STAGE_INPUTS.iter().find(|s| *s.mcap == *m.topic) {
                inputs.push((*s, m.log_time_ns, m.data));
            }
        }
        tracing::info!(recording = %path.display(), maps = %f.display(), "eval --store-map: the run's maps taken from the file");
        return Ok(inputs);
    }
    let stages = row_stages(path, row, setup.base, setup.capture, setup.mapping)?;
    let mut p = Pipeline::new(stages).map_err(|e: ReplayError| err(e.into()))?;
    let spec = RunSpec::segmented("eval", "store-map", setup.segmentation.clone());
    let out = p.run_file(path, &spec, &mut |_| {}).map_err(|e| err(e.into()))?;
    let inputs: StageInputs = out
        .published
        .into_iter()
        .filter_map(|c| {
            let s = STAGE_INPUTS.iter().find(|s| s.name == c.message.stream.name)?;
            Some((*s, c.message.t_ns, c.message.data))
        })
        .collect();
    if let Some(f) = kept {
        let write = || -> Result<(), piggyback_recording::RecordingError> {
            let mut w = piggyback_recording::Writer::create(&f, Default::default())?;
            for (seq, (s, t, data)) in inputs.iter().enumerate() {
                w.write_encoded(s.mcap, s.schema, *t, seq as u32, data)?;
            }
            w.finish().map(|_| ())
        };
        write().map_err(|e| EvalRunError::Dump { path: f.clone(), why: e.to_string() })?;
    }
    Ok(inputs)
}

/// Runs the sequence (see the module docs); `progress(done, total)`. With `maps_dir`, each run's
/// maps (the store-map stage's inputs) are kept there and taken from there when present: a
/// week's store map is evaluated again in seconds after its `[merge]` settings change (delete
/// the files when the stages before it change).
pub fn eval_store_map(
    recordings: &[PathBuf],
    heading_model: PathBuf,
    closure: &piggyback_loop_closure::LoopClosureConfig,
    store: &StoreMapConfig,
    setup: &MappingSetup<'_>,
    maps_dir: Option<&Path>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<StoreMapReport, EvalRunError> {
    let method = EvalMethod::heading_frame(heading_model);
    let row = MappingRow {
        label: format!("{} + pose graph + landmarks (the default config)", method.label),
        poses: PoseSource::Odometry {
            method: Box::new(method),
            closure: Some(Box::new(crate::mapping::landmark_closure(closure))),
        },
        live: false,
    };
    let dir = tempfile::tempdir().map_err(|e| EvalRunError::Dump {
        path: std::env::temp_dir(),
        why: format!("a folder for the store map: {e}"),
    })?;
    // with `maps_dir`, the store map is kept there (and drawn there at the end, with the last
    // day's true places): `piggyback store-map export --file DIR/store-map.redb` opens it
    let file = match maps_dir {
        Some(d) => {
            let f = d.join("store-map.redb");
            std::fs::create_dir_all(d)
                .and_then(|()| if f.exists() { std::fs::remove_file(&f) } else { Ok(()) })
                .map_err(|e| EvalRunError::Dump { path: f.clone(), why: e.to_string() })?;
            f
        }
        None => dir.path().join("store-map.redb"),
    };
    let store = StoreMapConfig { path: file, ..store.clone() };
    // the store's aisles, to score the aisle the store map says each item is in
    let aisles = (!store.aisles.as_os_str().is_empty())
        .then(|| piggyback_store_map::aisles::Aisles::from_csv(&store.aisles))
        .transpose()
        .map_err(|e| EvalRunError::Dump { path: store.aisles.clone(), why: e.to_string() })?;
    // the last store map and its day's true places
    let mut last: Option<(pb::StoreMap, Products)> = None;
    let mut report = StoreMapReport::default();
    let mut prev_day: Option<u32> = None;
    // removed products waiting to be reported missing: (name, runs left)
    let mut waiting: Vec<(String, u32)> = Vec::new();
    // moved products not yet reported moved, and whether a run has seen them (see below)
    let mut pending_moved = PendingMoved::default();
    // the first run's dock in the store's plan (the store map's frame)
    let mut first_dock: Option<nalgebra::Isometry2<f64>> = None;
    for (k, path) in recordings.iter().enumerate() {
        progress(k, recordings.len());
        let err = |e: piggyback_sdk::BoxError| replay_error(path, &row.label, e);
        let inputs = run_maps(path, &row, setup, maps_dir)?;
        // the store-map stage opened afresh for each run, its map read back from the file (as
        // the daemon's stage after a night's restart)
        let sm = StoreMapStage::new(store.clone()).map_err(|e| err(e.into()))?;
        let mut h = Harness::new(Box::new(sm)).map_err(|e| err(e.into()))?;
        let mut published = Vec::new();
        for (stream, t_ns, data) in &inputs {
            published.extend(h.output_encoded(stream, *t_ns, data).map_err(|e| err(e.into()))?);
        }
        published.extend(h.stop().map_err(|e| err(e.into()))?);
        let decode_err = |e: prost::DecodeError| err(e.into());
        let ins = || inputs.iter().map(|i| (i.0, i.2.as_slice()));
        let outs = || published.iter().map(|p| (p.stream, p.data.as_slice()));
        let maps_of_run: Vec<pb::ObjectMap> = decode_all(ins(), &names::MAP).map_err(decode_err)?;
        let changes: Vec<pb::StoreChanges> =
            decode_all(outs(), &names::STORE_CHANGES).map_err(decode_err)?;
        let smaps: Vec<pb::StoreMap> = decode_all(outs(), &names::STORE_MAP).map_err(decode_err)?;
        let truth = unique_truth(path)?;
        // the store map is in the first run's dock frame: a second robot's run (its own dock)
        // has its truth moved there, by the two docks' places in the store's plan
        let dock = world_in_map(path);
        let first_dock = *first_dock.get_or_insert(dock);
        let into_store = |v| into_frame_of(&first_dock, &dock, v);
        let store_truth = into_store(truth.clone());
        // every name stocked that day (a name stocked twice has no one place, but is there)
        let present: BTreeSet<String> =
            crate::mapping::true_products(path)?.into_iter().map(|(n, _)| n).collect();
        let day = store_day(path);
        let since = |d: u32| prev_day.is_none_or(|p| d > p);
        let (moved_truth, removed): (BTreeSet<String>, BTreeSet<String>) = match &day {
            Some((_, ch)) if k > 0 => (
                ch.iter().filter(|c| c.1 == "moved" && since(c.2)).map(|c| c.0.clone()).collect(),
                ch.iter().filter(|c| c.1 == "removed" && since(c.2)).map(|c| c.0.clone()).collect(),
            ),
            _ => Default::default(),
        };
        let run_map = maps_of_run.iter().rev().find(|m| m.refined);
        let run_names: BTreeSet<String> =
            run_map.map(|m| m.items.iter().map(|i| i.name.clone()).collect()).unwrap_or_default();
        if day.as_ref().is_some_and(|d| since(d.0)) {
            pending_moved.new_day(&moved_truth);
        }
        let moved_seen = pending_moved.seen(&run_names);
        let c = changes.last();
        let reported = |kind: &str| -> BTreeSet<String> {
            c.map(|c| c.changes.iter().filter(|x| x.kind == kind).map(|x| x.name.clone()).collect())
                .unwrap_or_default()
        };
        let (moved, missing) = (reported("moved"), reported("missing"));
        let moved_right = pending_moved.reported(&moved);
        // the removed products of the days before this run wait two runs for their missing
        for (name, left) in &mut waiting {
            if missing.contains(name) {
                *left = u32::MAX;
            } else {
                *left = left.saturating_sub(1);
            }
        }
        let done: Vec<(String, u32)> =
            waiting.iter().filter(|w| w.1 == 0 || w.1 == u32::MAX).cloned().collect();
        report.missing_within_two.0 += done.iter().filter(|w| w.1 == u32::MAX).count();
        report.missing_within_two.1 += done.len();
        waiting.retain(|w| w.1 != 0 && w.1 != u32::MAX);
        for name in &removed {
            if missing.contains(name) {
                report.missing_within_two.0 += 1;
                report.missing_within_two.1 += 1;
            } else {
                waiting.push((name.clone(), 1));
            }
        }
        let last_store = smaps.last();
        if let Some(m) = last_store {
            last = Some((m.clone(), into_store(crate::mapping::true_products(path)?)));
        }
        let aisle_right = match (&aisles, last_store) {
            (Some(a), Some(m)) => aisle_share(m, &store_truth, a),
            _ => (0, 0),
        };
        let store_fit = last_store.map_or((f64::NAN, f64::NAN), |m| {
            let present = m.items.iter().filter(|i| i.status != "missing");
            similar_fit(present.map(|i| (i.name.as_str(), i.x, i.y)), &store_truth)
        });
        report.runs.push(StoreMapRun {
            recording: path
                .file_name()
                .map_or_else(|| path.display().to_string(), |f| f.to_string_lossy().into_owned()),
            day: day.as_ref().map(|d| d.0),
            aligned: c.is_some_and(|c| c.aligned),
            reason: c.map_or_else(|| "no loop-closed map".into(), |c| c.reason.clone()),
            run_error_m: run_map.map_or(f64::NAN, |m| {
                mean_error(m.items.iter().map(|i| (i.name.as_str(), i.x, i.y)), &truth)
            }),
            store_error_m: last_store.map_or(f64::NAN, |m| {
                mean_error(
                    m.items
                        .iter()
                        .filter(|i| i.status != "missing")
                        .map(|i| (i.name.as_str(), i.x, i.y)),
                    &store_truth,
                )
            }),
            run_scale: run_map.map_or(f64::NAN, |m| {
                similar_fit(m.items.iter().map(|i| (i.name.as_str(), i.x, i.y)), &truth).0
            }),
            store_error_confirmed_m: last_store.map_or(f64::NAN, |m| {
                mean_error(confirmed(m).map(|i| (i.name.as_str(), i.x, i.y)), &store_truth)
            }),
            store_confirmed: last_store.map_or(0, |m| confirmed(m).count()),
            store_scale: store_fit.0,
            store_error_similar_m: store_fit.1,
            aisle_right,
            store_items: last_store.map_or(0, |m| m.items.len()),
            moved_reported: moved.len(),
            moved_right,
            moved_truth: moved_seen,
            missing_reported: missing.len(),
            missing_right: missing.iter().filter(|n| !present.contains(*n)).count(),
            removed: removed.len(),
            run_items: run_names.len(),
            dropped: c.map_or(0, |c| c.dropped as usize),
            run_sigma_m: c.map_or(0.0, |c| c.sigma_m),
        });
        if let Some((d, _)) = day {
            prev_day = Some(d);
        }
    }
    progress(recordings.len(), recordings.len());
    if let (Some(d), Some((m, truth))) = (maps_dir, &last) {
        crate::plot::plot_store_map(&d.join("store-map.png"), m, truth).map_err(|e| {
            EvalRunError::Dump { path: d.join("store-map.png"), why: e.to_string() }
        })?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A day with two robots: the first run sees two of three moved products and reports one,
    /// the second run reports the other it saw and the one the first did not see, and a false
    /// one; each product counts once as truly moved and once as found. The next day starts
    /// afresh: a product of the day before reported then is not found.
    #[test]
    fn a_moved_product_is_found_by_any_run_of_its_day() {
        let set = |v: &[&str]| -> BTreeSet<String> { v.iter().map(|s| s.to_string()).collect() };
        let mut p = PendingMoved::default();
        p.new_day(&set(&["a", "b", "c"]));
        assert_eq!(p.seen(&set(&["a", "b", "x"])), 2);
        assert_eq!(p.reported(&set(&["a"])), 1);
        assert_eq!(p.seen(&set(&["a", "b", "c"])), 1, "c only: a and b were seen");
        assert_eq!(p.reported(&set(&["b", "c", "x"])), 2, "x is not waiting");
        assert_eq!(p.reported(&set(&["a"])), 0, "found once");
        p.new_day(&set(&["d"]));
        assert_eq!(p.seen(&set(&["d", "b"])), 1);
        assert_eq!(p.reported(&set(&["b"])), 0, "the day before's");
    }

    /// A second robot's truth, in its own dock's frame, moved into the first robot's: by hand,
    /// the first docked at (9, 0.3) facing +y, the second at (7.7, 5.25) facing −x; a product
    /// 1 m ahead of the second dock is at (6.7, 5.25) in the plan, (4.95, 2.3) from the first.
    /// The docks come from the recordings' `world_in_map`; a recording without one is docked
    /// at the plan's origin.
    #[test]
    fn a_second_robots_truth_is_moved_into_the_first_robots_frame() {
        let dir = tempfile::tempdir().unwrap();
        let rec = |name: &str, dock: Option<&str>| {
            let path = dir.path().join(name);
            let mut w = piggyback_recording::Writer::create(
                &path,
                piggyback_recording::WriterOptions::default(),
            )
            .unwrap();
            if let Some(d) = dock {
                let meta = [("world_in_map".to_string(), d.to_string())].into_iter().collect();
                w.write_metadata("piggyback.sim", meta).unwrap();
            }
            w.finish().unwrap();
            path
        };
        let first =
            world_in_map(&rec("a.mcap", Some(r#"{"x":9,"y":0.3,"yaw":1.5707963267948966}"#)));
        let second =
            world_in_map(&rec("b.mcap", Some(r#"{"x":7.7,"y":5.25,"yaw":3.141592653589793}"#)));
        let moved = into_frame_of(&first, &second, vec![("p".into(), [1.0, 0.0])]);
        assert!(
            (moved[0].1[0] - 4.95).abs() < 1e-9 && (moved[0].1[1] - 2.3).abs() < 1e-9,
            "{moved:?}"
        );
        let same = into_frame_of(&first, &first, vec![("p".into(), [1.0, 2.0])]);
        assert!((same[0].1[0] - 1.0).abs() < 1e-12 && (same[0].1[1] - 2.0).abs() < 1e-12);
        assert_eq!(world_in_map(&rec("c.mcap", None)), nalgebra::Isometry2::identity());
    }

    /// A map 10 % too small, turned and shifted, is the truth after its best similarity: the
    /// scale that takes it there is 1/0.9, and nothing is left; a name with no true place and
    /// too few matches give nothing.
    #[test]
    fn the_best_similarity_fit_finds_the_scale_a_map_lacks() {
        let truth: Products = (0..12)
            .map(|i| (format!("p{i}"), [f64::from(i % 4) * 3.0, f64::from(i / 4) * 2.5]))
            .collect();
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let names: Vec<String> = truth.iter().map(|t| t.0.clone()).collect();
        let map: Vec<(&str, f64, f64)> = truth
            .iter()
            .zip(&names)
            .map(|((_, [x, y]), n)| {
                let (x, y) = (0.9 * x, 0.9 * y);
                (n.as_str(), c * x - s * y + 1.0, s * x + c * y - 2.0)
            })
            .chain([("not stocked", 50.0, 50.0)])
            .collect();
        let (scale, err) = similar_fit(map.iter().copied(), &truth);
        assert!((scale - 1.0 / 0.9).abs() < 1e-9, "{scale}");
        assert!(err < 1e-9, "{err}");
        // the rigid error of the same map is not nothing
        assert!(mean_error(map.iter().copied(), &truth) > 0.5);
        let (scale, err) = similar_fit(map[..2].iter().copied(), &truth);
        assert!(scale.is_nan() && err.is_nan());
    }
}
