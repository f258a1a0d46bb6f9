//! The store map and what one run does to it ([`StoreMap::update`]).
//!
//! A run's items, aligned ([`crate::align`]), are associated with the store's items: same name
//! (alike, as for the alignment) and within the move gate — [`StoreConfig::moved_m`], or
//! [`StoreConfig::moved_sigmas`] σ of the two places' difference where that is wider (a young
//! store map, a run's poses that are off) — nearest first, one to one.
//!
//! * **confirmed**: associated; the run's sighting is added to the item's;
//! * **moved**: a run item not associated while a store item of its name is not associated
//!   either — seen beyond the move gate from its place: the store item takes the run's place
//!   (its earlier sightings are let go) — if the store item is *established* (below). One that
//!   is not takes the run's place as *new*: its one doubtful sighting was more likely a
//!   misnamed box (on a realistic week this halves the false *moved*, 50 → 26, and keeps the
//!   true ones, 31 of 34; `piggyback eval --store-map`);
//! * **new**: a run item whose name the store does not have (not associated otherwise);
//! * **seen as a variant**: a store item not associated whose name (or a variant of it) the run
//!   saw within its gate — the sighting taken by another store item, its duplicate — was seen
//!   (not missed). Where the two store items are within each other's gate as well, they are one
//!   product the map held twice (two clusters of one run, a variant name): merged into the one
//!   the run took, and the update says how many. Two items whose catalog SKUs differ are two
//!   products, never one another's variant;
//! * **missing**: a store item not associated whose place the run's pictures covered (a capture
//!   within [`StoreConfig::coverage_m`] of it, inside the run's [`View`], and in its aisle where
//!   the store has aisles and both are in one: [`crate::aisles`]) in
//!   [`StoreConfig::missing_after`] runs in a row — once it is *established*: seen in two runs,
//!   moved, or seen in at least [`StoreConfig::min_pictures`] pictures of its run. An item that
//!   is not (one run saw it in one or two pictures) is more likely a box the captioner misnamed
//!   than a product taken away: it is dropped from the map instead, and the update counts it.
//!   So is an item one run saw whose name this run saw at another place and not at its own.
//!
//! An item whose place rests on one run's sighting in fewer than [`StoreConfig::min_pictures`]
//! pictures is *tentative* ([`StoreItem::tentative`]): unconfirmed until another run sees it
//! there. On the realistic week such items, misnamed boxes on another product's shelf most of
//! them, made a third of the store map's item error (README, "Unconfirmed items").
//!
//! On the realistic week these take the false *missing* reports from 59 to 25 over four runs,
//! and 24 of 25 removed products are reported within two runs (25 before; README).
//!
//! The first run of a store is its map (all new). A run that cannot be aligned changes nothing:
//! the update says why.
//!
//! # Fusion: every run's sightings, refitted
//!
//! The map keeps each item's sightings, in their runs' frames, and each run's motion into the
//! store's frame ([`FusedRun`]; the last [`RUNS_REMEMBERED`] runs). After each run it refits
//! them all, a few rounds of:
//!
//! 1. each item's place: the robust mean (Cauchy-weighted, 3σ) of its sightings moved by their
//!    runs, each weighted by the inverse of its variance — its cluster's spread² plus its
//!    run's σ²;
//! 2. each run's motion: the weighted 2-D Kabsch fit of its sightings onto the places of the
//!    items other runs saw too, and its σ: 1.2 × the median distance of those sightings from
//!    their places (the RMS of a 2-D normal's distances, robust to a misnamed or moved one),
//!    at least [`StoreConfig::run_sigma_m`];
//! 3. the store's frame (below).
//!
//! So a run whose poses were off — its loop closure did not correct it — is found out by the
//! runs after it, its own first among them, and weighs less everywhere; the first run is not
//! taken as the truth. A product moved within one run's map by its error is weighed down
//! there by the robust mean.
//!
//! **The store's frame is the mean of its runs' dock frames.** Each run's map is in its own
//! dock frame (`map`: origin its dock), and what a run's poses are off is mostly a motion of the
//! whole map (the heading at the start, the speed scale) — so a store map held in its first
//! run's frame would keep that run's error however many runs followed. The runs from the same
//! dock (an alignment within [`StoreConfig::same_dock_m`] and `same_dock_deg` of no motion) each
//! say where the dock is; every refit round moves the store map into the robust mean of their
//! frames (a run whose heading at the start was off is an outlier there).
//! A second robot's runs (another dock) are aligned and merged, but do not move the frame.

use serde::{Deserialize, Serialize};

use crate::align::{AlignConfig, Alignment, Named, NotAligned, Rigid2, align};

/// `[stages.config]` of the store map (every key optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StoreConfig {
    /// The run against the store map ([`crate::align`]).
    pub align: AlignConfig,
    /// Farther than this from its place, a product seen is *moved*, m. Default 1.
    pub moved_m: f64,
    /// …and farther than this many σ of the difference between its place and the run's (each
    /// one's variance). Default 2.5 (4 % of the items a run sees where they were would be
    /// called moved if the variances were right; with a store map of a few runs the gate is
    /// `moved_m`).
    pub moved_sigmas: f64,
    /// A capture this close to an item's place covered it, m. Default 2.5 (the mapping's
    /// products are seen within 3 m).
    pub coverage_m: f64,
    /// Covered but not seen in this many runs in a row: *missing*. Default 2.
    pub missing_after: u32,
    /// Seen in at least this many pictures of one run, an item is established after that run
    /// alone (see the module docs). Default 3 (a product on a shelf the robot drives along is in
    /// three pictures or more: one a metre, seen within 3 m).
    pub min_pictures: u32,
    /// The least σ a run's items are taken to be off beyond their clusters' spread, m (what its
    /// fit says, but not less). Default 0.15.
    pub run_sigma_m: f64,
    /// A run aligned within this translation of no motion is from the store map's dock, m.
    /// Default 2.
    pub same_dock_m: f64,
    /// …and within this rotation, degrees. Default 15.
    pub same_dock_deg: f64,
}

impl Default for StoreConfig {
    fn default() -> Self {
        Self {
            align: AlignConfig::default(),
            moved_m: 1.0,
            moved_sigmas: 2.5,
            coverage_m: 2.5,
            missing_after: 2,
            min_pictures: 3,
            run_sigma_m: 0.15,
            same_dock_m: 2.0,
            same_dock_deg: 15.0,
        }
    }
}

/// What the store map says of an item.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    /// First seen in the last run that saw it.
    New,
    /// Seen again where it was.
    Confirmed,
    /// Seen away from where it was (its place is the new one).
    Moved,
    /// Not seen where the runs' pictures covered it, `missing_after` runs in a row.
    Missing,
}

impl Status {
    /// As written in messages and exports.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::New => "new",
            Self::Confirmed => "confirmed",
            Self::Moved => "moved",
            Self::Missing => "missing",
        }
    }
}

/// One product of the store map (frame: the store's, the first run's `map`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoreItem {
    /// Normalised name.
    pub name: String,
    /// m.
    pub x: f64,
    pub y: f64,
    /// Variance of the place (isotropic), m².
    pub var_m2: f64,
    /// Runs that saw it at this place.
    pub runs_seen: u32,
    /// Runs in a row that covered its place without seeing it.
    pub missed: u32,
    pub status: Status,
    /// ns.
    pub first_seen_ns: u64,
    pub last_seen_ns: u64,
    pub last_run: String,
    /// Pictures that saw it, over its runs.
    #[serde(default)]
    pub pictures: u32,
    /// Its sightings since it was first seen at its place (the last [`RUNS_REMEMBERED`] runs').
    #[serde(default)]
    pub sightings: Vec<Sighting>,
    /// Its SKU in the store's catalog (empty: no catalog, or its name matched none).
    #[serde(default)]
    pub sku: String,
    /// Unconfirmed: its place rests on one run's sighting in fewer than
    /// [`StoreConfig::min_pictures`] pictures (set by each update; see the module docs).
    #[serde(default)]
    pub tentative: bool,
}

impl StoreItem {
    /// The place's σ, m.
    pub fn spread_m(&self) -> f64 {
        self.var_m2.sqrt()
    }

    /// Whether its place rests on one run's sighting in fewer than `min_pictures` pictures.
    fn unconfirmed(&self, cfg: &StoreConfig) -> bool {
        self.runs_seen <= 1 && self.pictures < cfg.min_pictures
    }

    /// Whether it can go missing (see the module docs).
    fn established(&self, cfg: &StoreConfig) -> bool {
        self.runs_seen >= 2 || self.status == Status::Moved || self.pictures >= cfg.min_pictures
    }
}

/// One run's sighting of an item: the place in the run's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sighting {
    /// The run's [`FusedRun::serial`].
    pub run: u32,
    /// m.
    pub x: f64,
    pub y: f64,
    /// Its cluster's spread², m².
    pub var_m2: f64,
}

/// A run merged into the store map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FusedRun {
    /// Its number in the store map (the order it was merged).
    pub serial: u32,
    pub run_id: String,
    /// Its frame → the store's.
    pub motion: Rigid2,
    /// How far its items are off, beyond their clusters' spread, m (the refit's).
    pub sigma_m: f64,
    /// From the store map's dock: its motion takes part in the store's frame.
    pub same_dock: bool,
}

/// An item of one run's map (its frame: the run's `map`).
#[derive(Debug, Clone, PartialEq)]
pub struct RunItem {
    /// Normalised name.
    pub name: String,
    pub x: f64,
    pub y: f64,
    /// Its cluster's spread, m.
    pub spread_m: f64,
    /// Pictures that saw it.
    pub pictures: u32,
    /// Its SKU in the store's catalog (empty: no catalog, or its name matched none).
    pub sku: String,
    /// The run's pictures that saw it: indices into [`RunInput::captures`] (empty where not
    /// known; the run's [`View`] is learnt from these).
    pub shots: Vec<usize>,
}

/// Where one of the run's pictures was taken (its frame): m, and the robot's heading, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shot {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Which way a run's camera looked: the bearings, from the robot's heading, of the products its
/// own pictures saw — learnt per run from its sightings, so neither the phone's mount nor its
/// lens need to be known. A picture covers a place within [`StoreConfig::coverage_m`] only at
/// a bearing inside this band: a shelf behind the camera, or across the aisle from a phone
/// that looks to one side, was not in the picture, and not seeing a product there says
/// nothing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// The bearings' circular mean, rad.
    pub centre: f64,
    /// The band about it: the 0.5th and 99.5th percentiles of the bearings' differences from
    /// `centre` (the picture's edges, less a sighting given to the wrong item now and then),
    /// widened by [`View::MARGIN`], rad.
    pub lo: f64,
    pub hi: f64,
}

impl View {
    /// Sightings below this many teach nothing: the band is not learnt (every bearing covers).
    pub const MIN_SIGHTINGS: usize = 30;
    /// Added to each side of the band, rad (15°: a product's place is known to about half a
    /// metre, 14° at 2 m).
    pub const MARGIN: f64 = 0.26;

    /// The band of the bearings from each picture to what it saw; `None` below
    /// [`View::MIN_SIGHTINGS`] sightings.
    pub fn learn(sightings: impl IntoIterator<Item = (Shot, (f64, f64))>) -> Option<Self> {
        let bearings: Vec<f64> = sightings
            .into_iter()
            .map(|(s, (x, y))| wrap((y - s.y).atan2(x - s.x) - s.yaw))
            .collect();
        if bearings.len() < Self::MIN_SIGHTINGS {
            return None;
        }
        let (sin, cos) = bearings.iter().fold((0.0, 0.0), |(a, b), t| (a + t.sin(), b + t.cos()));
        let centre = sin.atan2(cos);
        let mut d: Vec<f64> = bearings.iter().map(|b| wrap(b - centre)).collect();
        d.sort_by(f64::total_cmp);
        let at = |q: f64| d[((d.len() - 1) as f64 * q).round() as usize];
        Some(Self { centre, lo: at(0.005) - Self::MARGIN, hi: at(0.995) + Self::MARGIN })
    }

    /// Whether a picture taken at `shot` had the place `(x, y)` inside the band.
    pub fn sees(&self, shot: &Shot, x: f64, y: f64) -> bool {
        let d = wrap((y - shot.y).atan2(x - shot.x) - shot.yaw - self.centre);
        (self.lo..=self.hi).contains(&d)
    }
}

/// Whether two SKUs can be one product's: the same, or one not known (no catalog, a name it
/// has no entry for). Two alike names the store's catalog tells apart ("oat milk" and "oat
/// milk 1l", two entries) are two products, never seen as one another nor merged.
fn one_sku(a: &str, b: &str) -> bool {
    a.is_empty() || b.is_empty() || a == b
}

/// An angle into (-π, π].
fn wrap(a: f64) -> f64 {
    let t = a.rem_euclid(std::f64::consts::TAU);
    if t > std::f64::consts::PI { t - std::f64::consts::TAU } else { t }
}

/// One run, as the store map takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInput<'a> {
    pub run_id: &'a str,
    /// ns.
    pub t_ns: u64,
    pub items: &'a [RunItem],
    /// Where its pictures were taken (its frame).
    pub captures: &'a [Shot],
    /// The store's aisles, if it has them: a capture covers a place only in the place's aisle
    /// (a shelf between them hides it), where both are in one.
    pub aisles: Option<&'a crate::aisles::Aisles>,
}

/// What changed, per item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Change {
    pub name: String,
    pub kind: Status,
    /// Its place now (store frame), m.
    pub x: f64,
    pub y: f64,
    /// Moved: where it was; confirmed: how far the run saw it from its place, m.
    pub from: Option<(f64, f64)>,
    pub distance_m: f64,
}

/// What one run did to the store map.
#[derive(Debug, Clone, PartialEq)]
pub struct Update {
    pub run_id: String,
    /// The run's motion into the store's frame; `None`: kept apart (see `reason`).
    pub alignment: Option<Alignment>,
    pub reason: String,
    pub changes: Vec<Change>,
    /// Items dropped: one run saw them, not established, and the runs after it covered their
    /// place without seeing them (misnamed boxes, most likely).
    pub dropped: usize,
    /// The run's [`FusedRun::sigma_m`] after the refit (0 when kept apart).
    pub sigma_m: f64,
}

/// The map of one store across its runs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StoreMap {
    pub store: String,
    pub items: Vec<StoreItem>,
    /// Runs merged.
    pub runs: u32,
    /// Runs kept apart.
    pub kept_apart: u32,
    /// The last run merged, ns.
    pub t_ns: u64,
    /// The runs merged or kept apart, the last [`RUNS_REMEMBERED`]: a run's map that comes
    /// again (republished with late answers, or replayed to a restarted stage) is not merged
    /// twice.
    #[serde(default)]
    pub seen_runs: Vec<String>,
    /// The runs merged, the last [`RUNS_REMEMBERED`], oldest first.
    #[serde(default)]
    pub fused: Vec<FusedRun>,
    /// The next run's [`FusedRun::serial`].
    #[serde(default)]
    pub next_serial: u32,
    /// Its names were matched to a catalog of the store's products (an item without a SKU is
    /// then one the catalog has no entry for).
    #[serde(default)]
    pub catalog: bool,
}

/// Runs a store map remembers it took.
pub const RUNS_REMEMBERED: usize = 64;

impl StoreMap {
    /// An empty map of `store`.
    pub fn new(store: &str) -> Self {
        Self { store: store.to_string(), ..Self::default() }
    }

    /// Whether `run_id` was taken already.
    pub fn has_seen(&self, run_id: &str) -> bool {
        self.seen_runs.iter().any(|r| r == run_id)
    }

    /// Aligns `run`, fuses it and says what changed (see the module docs).
    pub fn update(&mut self, run: &RunInput<'_>, cfg: &StoreConfig) -> Update {
        if self.seen_runs.len() >= RUNS_REMEMBERED {
            self.seen_runs.remove(0);
        }
        self.seen_runs.push(run.run_id.to_string());
        let serial = self.next_serial;
        let first = self.items.is_empty();
        // the items that could go missing before this run (see below: the run's detection rate)
        let was_established: Vec<bool> = self.items.iter().map(|i| i.established(cfg)).collect();
        let a = if first {
            Alignment { motion: Rigid2::IDENTITY, candidates: 0, inliers: Vec::new(), rms_m: 0.0 }
        } else {
            let named: Vec<Named<'_>> =
                run.items.iter().map(|i| Named { name: &i.name, x: i.x, y: i.y }).collect();
            let store: Vec<Named<'_>> =
                self.items.iter().map(|i| Named { name: &i.name, x: i.x, y: i.y }).collect();
            match align(&named, &store, &cfg.align) {
                Ok(a) => a,
                Err(e) => {
                    self.kept_apart += 1;
                    return Update {
                        run_id: run.run_id.to_string(),
                        alignment: None,
                        reason: not_aligned(&e),
                        changes: Vec::new(),
                        dropped: 0,
                        sigma_m: 0.0,
                    };
                }
            }
        };
        self.next_serial += 1;
        let m = a.motion;
        let sigma = a.rms_m.max(cfg.run_sigma_m);
        let same_dock = first
            || (m.tx.hypot(m.ty) <= cfg.same_dock_m
                && m.yaw.abs() <= cfg.same_dock_deg.to_radians());
        if self.fused.len() >= RUNS_REMEMBERED {
            let gone = self.fused.remove(0).serial;
            for it in &mut self.items {
                it.sightings.retain(|o| o.run != gone);
            }
        }
        self.fused.push(FusedRun {
            serial,
            run_id: run.run_id.to_string(),
            motion: m,
            sigma_m: sigma,
            same_dock,
        });
        let moved: Vec<RunItem> = run
            .items
            .iter()
            .map(|i| {
                let (x, y) = m.apply(i.x, i.y);
                RunItem { x, y, ..i.clone() }
            })
            .collect();
        let alike = |a: &str, b: &str| {
            a == b || piggyback_mapping::names::similarity(a, b) >= cfg.align.min_similarity
        };
        let var_of = |i: &RunItem| i.spread_m.powi(2) + sigma.powi(2);
        // the move gate between two places of these variances, m
        let gate = |var: f64| cfg.moved_m.max(cfg.moved_sigmas * var.sqrt());
        // one to one, nearest first, within the move gate
        let mut pairs = Vec::new();
        for (r, ri) in moved.iter().enumerate() {
            for (s, si) in self.items.iter().enumerate() {
                let d = (ri.x - si.x).hypot(ri.y - si.y);
                if d <= gate(var_of(ri) + si.var_m2) && alike(&ri.name, &si.name) {
                    pairs.push((d, r, s));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (mut run_of, mut store_of) = (vec![None; moved.len()], vec![None; self.items.len()]);
        for (_, r, s) in pairs {
            if run_of[r].is_none() && store_of[s].is_none() {
                run_of[r] = Some(s);
                store_of[s] = Some(r);
            }
        }
        // what the run did, by store item: its kind, where it was (moved), how far the run saw
        // it (confirmed)
        let mut did: Vec<Did> = Vec::new();
        for (r, ri) in run.items.iter().enumerate() {
            let seen = Sighting { run: serial, x: ri.x, y: ri.y, var_m2: ri.spread_m.powi(2) };
            let at = (moved[r].x, moved[r].y);
            let s = match run_of[r] {
                Some(s) => {
                    let it = &mut self.items[s];
                    let d = (at.0 - it.x).hypot(at.1 - it.y);
                    it.sightings.push(seen);
                    it.runs_seen += 1;
                    it.status = Status::Confirmed;
                    did.push((s, Status::Confirmed, None, d));
                    s
                }
                None => {
                    // a store item of its name seen nowhere this run: moved
                    let d = |s: usize| (self.items[s].x - at.0).hypot(self.items[s].y - at.1);
                    let was = (0..self.items.len())
                        .filter(|&s| store_of[s].is_none() && alike(&ri.name, &self.items[s].name))
                        .min_by(|&a, &b| d(a).total_cmp(&d(b)));
                    match was {
                        Some(s) => {
                            store_of[s] = Some(r);
                            let it = &mut self.items[s];
                            let from = (it.x, it.y);
                            // …and of the place it was: an item one run saw in few pictures was
                            // more likely a misnamed box, and this its first sure sighting: new
                            let kind =
                                if it.established(cfg) { Status::Moved } else { Status::New };
                            (it.x, it.y, it.var_m2) = (at.0, at.1, var_of(&moved[r]));
                            it.sightings = vec![seen];
                            it.runs_seen = 1;
                            it.pictures = 0;
                            it.status = kind;
                            if kind == Status::New {
                                it.first_seen_ns = run.t_ns;
                                it.name.clone_from(&ri.name);
                                did.push((s, kind, None, 0.0));
                            } else {
                                did.push((s, kind, Some(from), 0.0));
                            }
                            s
                        }
                        None => {
                            self.items.push(StoreItem {
                                name: ri.name.clone(),
                                x: at.0,
                                y: at.1,
                                var_m2: var_of(&moved[r]),
                                runs_seen: 1,
                                missed: 0,
                                status: Status::New,
                                first_seen_ns: run.t_ns,
                                last_seen_ns: run.t_ns,
                                last_run: String::new(),
                                pictures: 0,
                                sightings: vec![seen],
                                sku: ri.sku.clone(),
                                tentative: false,
                            });
                            store_of.push(Some(r));
                            did.push((self.items.len() - 1, Status::New, None, 0.0));
                            self.items.len() - 1
                        }
                    }
                }
            };
            let it = &mut self.items[s];
            it.pictures += ri.pictures;
            if it.sku.is_empty() {
                it.sku.clone_from(&ri.sku);
            }
            it.last_seen_ns = run.t_ns;
            it.last_run = run.run_id.to_string();
        }
        // A store item the run did not take, whose name (or a variant of it) the run saw within
        // its gate — taken by another store item of that name: seen there. Where those two store
        // items are within each other's gate too, they are one product the map held twice (one
        // run's clusters of it, a variant name): merged into the one the run took.
        let mut taken_by: Vec<Option<usize>> = vec![None; moved.len()];
        for (s, r) in store_of.iter().enumerate() {
            if let Some(r) = *r {
                taken_by[r] = Some(s);
            }
        }
        let mut seen_as: Vec<Option<usize>> = vec![None; self.items.len()];
        let mut merged = vec![false; self.items.len()];
        for s in 0..self.items.len() {
            if store_of[s].is_some() {
                continue;
            }
            let si = &self.items[s];
            let d = |ri: &RunItem| (ri.x - si.x).hypot(ri.y - si.y);
            let Some(r) = (0..moved.len())
                .filter(|&r| {
                    let ri = &moved[r];
                    alike(&ri.name, &si.name)
                        && one_sku(&ri.sku, &si.sku)
                        && d(ri) <= gate(var_of(ri) + si.var_m2)
                })
                .min_by(|&a, &b| d(&moved[a]).total_cmp(&d(&moved[b])))
            else {
                continue;
            };
            seen_as[s] = Some(r);
            let Some(t) = taken_by[r].filter(|&t| t != s && !merged[t]) else { continue };
            let ti = &self.items[t];
            if alike(&si.name, &ti.name)
                && one_sku(&si.sku, &ti.sku)
                && (si.x - ti.x).hypot(si.y - ti.y) <= gate(si.var_m2 + ti.var_m2)
            {
                merged[s] = true;
                let gone = std::mem::take(&mut self.items[s].sightings);
                let (runs, pictures, first, name) = {
                    let g = &self.items[s];
                    (g.runs_seen, g.pictures, g.first_seen_ns, g.name.clone())
                };
                let into = &mut self.items[t];
                // the name of the copy more runs (then more pictures) saw: the product's own
                // more likely than a variant the captioner said once
                if (runs, pictures) > (into.runs_seen, into.pictures) {
                    into.name = name;
                }
                into.sightings.extend(gone);
                into.runs_seen = into.runs_seen.max(runs);
                into.pictures += pictures;
                into.first_seen_ns = into.first_seen_ns.min(first);
            }
        }
        self.refit(cfg);
        // not seen: missed where covered (by the captures placed with the run's refitted motion)
        let refitted = self.fused.last().map_or(m, |f| f.motion);
        let caps: Vec<Shot> = run
            .captures
            .iter()
            .map(|c| {
                let (x, y) = refitted.apply(c.x, c.y);
                Shot { x, y, yaw: c.yaw + refitted.yaw }
            })
            .collect();
        // which way the run's camera looked (a motion turns the pictures and what they saw alike)
        let view = View::learn(run.items.iter().flat_map(|i| {
            i.shots.iter().filter_map(|&k| run.captures.get(k).map(|s| (*s, (i.x, i.y))))
        }));
        // with the store's aisles, a capture covers only its own aisle's places
        let aisle = |x: f64, y: f64| run.aisles.and_then(|a| a.locate(x, y)).map(|l| l.aisle);
        let cap_aisles: Vec<Option<String>> = caps.iter().map(|c| aisle(c.x, c.y)).collect();
        // the run item that saw each store item (taken by it, or seen as a variant)
        let seen_by: Vec<Option<usize>> =
            store_of.iter().zip(&seen_as).map(|(t, v)| t.or(*v)).collect();
        // each store item's place, covered: a capture of the run had it within reach, in the
        // run's view and in its aisle
        let covered: Vec<bool> = self
            .items
            .iter()
            .map(|it| {
                let item_aisle = aisle(it.x, it.y);
                caps.iter().zip(&cap_aisles).any(|(c, ca)| {
                    (c.x - it.x).hypot(c.y - it.y) <= cfg.coverage_m
                        && view.is_none_or(|v| v.sees(c, it.x, it.y))
                        && match (&item_aisle, ca) {
                            (Some(a), Some(b)) => a == b,
                            _ => true,
                        }
                })
            })
            .collect();
        // the run's detection rate, for its report: of the items established before it whose
        // place it covered, those it saw
        let (mut looked, mut saw) = (0usize, 0usize);
        for s in 0..was_established.len() {
            if was_established[s] && covered[s] && !merged[s] {
                looked += 1;
                saw += usize::from(seen_by[s].is_some());
            }
        }
        let detection = if looked == 0 { 0.0 } else { saw as f64 / looked as f64 };
        // an item one run saw, whose name this run saw at another place and not at its own:
        // the one sighting was more likely a box the captioner misnamed than a second place of
        // the product (dropped, as an item not established, rather than reported missing)
        let elsewhere: Vec<bool> = (0..self.items.len())
            .map(|s| {
                let it = &self.items[s];
                it.runs_seen == 1
                    && it.status != Status::Moved
                    && seen_by[s].is_none()
                    && (0..self.items.len()).any(|t| {
                        let o = &self.items[t];
                        t != s
                            && seen_by[t].is_some()
                            && alike(&o.name, &it.name)
                            && one_sku(&o.sku, &it.sku)
                    })
            })
            .collect();
        let mut drop = vec![false; self.items.len()];
        for (s, it) in self.items.iter_mut().enumerate() {
            if merged[s] {
                drop[s] = true;
                continue;
            }
            if seen_by[s].is_some() {
                it.missed = 0;
                continue;
            }
            if !covered[s] {
                continue;
            }
            it.missed += 1;
            if !it.established(cfg) || elsewhere[s] {
                drop[s] = it.missed >= cfg.missing_after;
            } else if it.missed == cfg.missing_after && it.status != Status::Missing {
                it.status = Status::Missing;
                did.push((s, Status::Missing, None, 0.0));
            }
        }
        let mut changes: Vec<Change> = did
            .iter()
            .map(|&(s, kind, from, d)| {
                let mut c = change(&self.items[s], kind, from);
                if kind == Status::Confirmed {
                    c.distance_m = d;
                }
                c
            })
            .collect();
        changes.sort_by_key(|c| c.kind != Status::Confirmed);
        let n_merged = merged.iter().filter(|m| **m).count();
        let dropped = drop.iter().filter(|d| **d).count() - n_merged;
        let mut keep = drop.iter().map(|d| !d);
        self.items.retain(|_| keep.next().unwrap_or(true));
        for it in &mut self.items {
            it.tentative = it.unconfirmed(cfg);
        }
        self.runs += 1;
        self.t_ns = run.t_ns;
        let f = self.fused.last().map_or(0.0, |f| f.sigma_m);
        let reason = if first {
            format!("the store map's first run: {} items", self.items.len())
        } else {
            format!(
                "aligned: {} of {} named items agree ({:.2} m RMS), turned {:.1}°, moved ({:.2}, {:.2}) m; after the refit its items are {f:.2} m off; it saw {saw} of the {looked} established items its pictures covered ({:.0} %){}{}",
                a.inliers.len(),
                a.candidates,
                a.rms_m,
                m.yaw.to_degrees(),
                m.tx,
                m.ty,
                100.0 * detection,
                if dropped > 0 {
                    format!(
                        "; {dropped} items dropped (one run saw them, the runs after it did not: misnamed, most likely)"
                    )
                } else {
                    String::new()
                },
                if n_merged > 0 {
                    format!(
                        "; {n_merged} items the map held twice merged (one product, seen as one here)"
                    )
                } else {
                    String::new()
                }
            )
        };
        Update {
            run_id: run.run_id.to_string(),
            alignment: Some(a),
            reason,
            changes,
            dropped,
            sigma_m: f,
        }
    }

    /// Refits the items' places and the runs' motions to the sightings (see the module docs).
    fn refit(&mut self, cfg: &StoreConfig) {
        const ROUNDS: usize = 4;
        let floor = cfg.run_sigma_m;
        // a sighting in the store's frame, with its variance (and its run's index)
        let placed = |runs: &[FusedRun], o: &Sighting| -> Option<(usize, Weighted)> {
            let k = runs.iter().position(|r| r.serial == o.run)?;
            let r = &runs[k];
            Some((k, (r.motion.apply(o.x, o.y), o.var_m2 + r.sigma_m.max(floor).powi(2))))
        };
        for _ in 0..ROUNDS {
            for it in &mut self.items {
                let pts: Vec<Weighted> = it
                    .sightings
                    .iter()
                    .filter_map(|o| placed(&self.fused, o).map(|p| p.1))
                    .collect();
                if let Some((x, y, var)) = robust_mean(&pts, (it.x, it.y)) {
                    (it.x, it.y, it.var_m2) = (x, y, var);
                }
            }
            // each run against the places the other runs give (its own sightings left out: a
            // run weighed much would otherwise find itself right)
            let mut fits: Vec<RunFit> = vec![RunFit::default(); self.fused.len()];
            for it in self.items.iter().filter(|i| i.sightings.len() >= 2) {
                let pts: Vec<(usize, (f64, f64), Weighted)> = it
                    .sightings
                    .iter()
                    .filter_map(|o| placed(&self.fused, o).map(|(k, w)| (k, (o.x, o.y), w)))
                    .collect();
                for (j, &(k, at, (p, var))) in pts.iter().enumerate() {
                    let others: Vec<Weighted> =
                        pts.iter().enumerate().filter(|(i, _)| *i != j).map(|(_, q)| q.2).collect();
                    let Some((x, y, var_others)) = robust_mean(&others, (it.x, it.y)) else {
                        continue;
                    };
                    let e = (p.0 - x).hypot(p.1 - y);
                    let var = var + var_others;
                    let f = &mut fits[k];
                    f.from.push(at);
                    f.to.push((x, y));
                    f.w.push(cauchy(e, var) / var);
                }
            }
            for (r, f) in self.fused.iter_mut().zip(&fits) {
                if f.from.len() < cfg.align.min_inliers {
                    continue;
                }
                let Some(fit) = Rigid2::fit_weighted(&f.from, &f.to, &f.w) else { continue };
                r.motion = fit;
                let mut e: Vec<f64> = f
                    .from
                    .iter()
                    .zip(&f.to)
                    .map(|(p, q)| {
                        let (x, y) = fit.apply(p.0, p.1);
                        (x - q.0).hypot(y - q.1)
                    })
                    .collect();
                e.sort_by(f64::total_cmp);
                r.sigma_m = 1.2 * e[e.len() / 2];
            }
            self.reanchor();
        }
    }

    /// Moves the store map into the robust mean of its same-dock runs' frames
    /// ([`Rigid2::robust_mean`]): each run's dock frame is one witness of where the dock is,
    /// and one whose heading at the start was off moves the store's frame little. (Weighing the
    /// witnesses by their runs' σ as well made the store map worse on both measured weeks: a
    /// run's σ says how its map's shape differs from the others', not where its dock is.)
    fn reanchor(&mut self) {
        let docks: Vec<Rigid2> =
            self.fused.iter().filter(|f| f.same_dock).map(|f| f.motion).collect();
        let Some(mean) = Rigid2::robust_mean(&docks, &vec![1.0; docks.len()]) else { return };
        let back = mean.inverse();
        for it in &mut self.items {
            (it.x, it.y) = back.apply(it.x, it.y);
        }
        for f in &mut self.fused {
            f.motion = back.compose(&f.motion);
        }
    }
}

/// A place in the store's frame and its variance (m, m²).
type Weighted = ((f64, f64), f64);

/// What a run did to a store item: its index, the kind, where it was (moved), how far the run
/// saw it from its place (confirmed).
type Did = (usize, Status, Option<(f64, f64)>, f64);

/// A run's sightings against the other runs' places: run frame, store frame, weight.
#[derive(Debug, Clone, Default)]
struct RunFit {
    from: Vec<(f64, f64)>,
    to: Vec<(f64, f64)>,
    w: Vec<f64>,
}

/// Cauchy's weight of a residual `e` of variance `var` (scale 3σ).
fn cauchy(e: f64, var: f64) -> f64 {
    1.0 / (1.0 + e * e / (9.0 * var))
}

/// The robust mean of weighted points (place, variance), from `start`: a few rounds of
/// Cauchy-reweighted means; with its variance. `None` for no points.
fn robust_mean(pts: &[Weighted], start: (f64, f64)) -> Option<(f64, f64, f64)> {
    if pts.is_empty() {
        return None;
    }
    let mean = |w: &dyn Fn(&Weighted) -> f64| {
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        for p in pts {
            let w = w(p);
            (sx, sy, sw) = (sx + w * p.0.0, sy + w * p.0.1, sw + w);
        }
        (sx / sw, sy / sw, sw)
    };
    // the plain weighted mean first where `start` says nothing (an item just seen)
    let (mut x, mut y, mut sw) = mean(&|p| 1.0 / p.1);
    if pts.len() > 1 && start.0.is_finite() && start.1.is_finite() {
        (x, y) = start;
    }
    for _ in 0..5 {
        (x, y, sw) = mean(&|p| cauchy((p.0.0 - x).hypot(p.0.1 - y), p.1) / p.1);
    }
    Some((x, y, 1.0 / sw))
}

fn change(it: &StoreItem, kind: Status, from: Option<(f64, f64)>) -> Change {
    let distance_m = from.map_or(0.0, |f| (f.0 - it.x).hypot(f.1 - it.y));
    Change { name: it.name.clone(), kind, x: it.x, y: it.y, from, distance_m }
}

fn not_aligned(e: &NotAligned) -> String {
    format!("kept apart, not merged: {e}")
}
