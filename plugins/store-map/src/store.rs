//! The store map and what one run does to it ([`StoreMap::update`]).
//!
//! A run's items, aligned ([`crate::align`]), are associated with the store's items: same name
//! (alike, as for the alignment) and within the move gate — [`StoreConfig::moved_m`], or
//! [`StoreConfig::moved_sigmas`] σ of the two places' difference where that is wider (a young
//! store map, a run's poses that are off) — nearest first, one to one.
//!
//! * **confirmed**: associated; the item's place is fused with the run's (weighted by the
//!   inverse of each one's variance: the run's its cluster's spread, its alignment's residual
//!   and [`StoreConfig::run_sigma_m`] for what the run's poses are off), its spread shrinks;
//! * **moved**: a run item not associated while a store item of its name is not associated
//!   either — seen beyond the move gate from its place: the store item takes the run's place
//!   (and the run's variance);
//! * **new**: a run item whose name the store does not have (not associated otherwise);
//! * **missing**: a store item not associated whose place the run's pictures covered (a capture
//!   within [`StoreConfig::coverage_m`] of it) in [`StoreConfig::missing_after`] runs in a row —
//!   once it was seen in two runs (or moved): an item one run saw and no other is more likely a
//!   box the captioner misnamed than a product taken away.
//!
//! The first run of a store is its map (all new). A run that cannot be aligned changes nothing:
//! the update says why.
//!
//! **The store's frame is the mean of its runs' dock frames.** Each run's map is in its own
//! dock frame (`map`: origin its dock), and what a run's poses are off is mostly a motion of the
//! whole map (the heading at the start, the speed scale) — so a store map held in its first
//! run's frame would keep that run's error however many runs followed. The runs from the same
//! dock (an alignment within [`StoreConfig::same_dock_m`] and `same_dock_deg` of no motion) each
//! say where the dock is; after each one the store map is moved into the mean of their frames.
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
    /// σ of a run's item beyond its cluster's spread: what its poses are off, m. Default 0.4.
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
            run_sigma_m: 0.4,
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
}

impl StoreItem {
    /// The place's σ, m.
    pub fn spread_m(&self) -> f64 {
        self.var_m2.sqrt()
    }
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
}

/// One run, as the store map takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunInput<'a> {
    pub run_id: &'a str,
    /// ns.
    pub t_ns: u64,
    pub items: &'a [RunItem],
    /// Where its pictures were taken (its frame), m.
    pub captures: &'a [(f64, f64)],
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
    /// The dock frames of the runs from the store map's dock, in the store's frame (the last
    /// [`RUNS_REMEMBERED`]); their mean is the store's frame.
    #[serde(default)]
    pub dock_frames: Vec<Rigid2>,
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
        let run_var =
            |i: &RunItem, rms: f64| i.spread_m.powi(2) + rms.powi(2) + cfg.run_sigma_m.powi(2);
        if self.items.is_empty() {
            self.items = run.items.iter().map(|i| self.new_item(i, run_var(i, 0.0), run)).collect();
            self.runs += 1;
            self.t_ns = run.t_ns;
            self.dock_frames = vec![Rigid2::IDENTITY];
            let changes = self.items.iter().map(|s| change(s, Status::New, None)).collect();
            return Update {
                run_id: run.run_id.to_string(),
                alignment: Some(Alignment {
                    motion: Rigid2::IDENTITY,
                    candidates: 0,
                    inliers: Vec::new(),
                    rms_m: 0.0,
                }),
                reason: format!("the store map's first run: {} items", self.items.len()),
                changes,
            };
        }
        let named: Vec<Named<'_>> =
            run.items.iter().map(|i| Named { name: &i.name, x: i.x, y: i.y }).collect();
        let store: Vec<Named<'_>> =
            self.items.iter().map(|i| Named { name: &i.name, x: i.x, y: i.y }).collect();
        let a = match align(&named, &store, &cfg.align) {
            Ok(a) => a,
            Err(e) => {
                self.kept_apart += 1;
                return Update {
                    run_id: run.run_id.to_string(),
                    alignment: None,
                    reason: not_aligned(&e),
                    changes: Vec::new(),
                };
            }
        };
        let m = a.motion;
        let moved: Vec<RunItem> = run
            .items
            .iter()
            .map(|i| {
                let (x, y) = m.apply(i.x, i.y);
                RunItem { x, y, ..i.clone() }
            })
            .collect();
        let caps: Vec<(f64, f64)> = run.captures.iter().map(|c| m.apply(c.0, c.1)).collect();
        let alike = |a: &str, b: &str| {
            a == b || piggyback_mapping::names::similarity(a, b) >= cfg.align.min_similarity
        };
        // one to one, nearest first, within the move gate
        let mut pairs = Vec::new();
        for (r, ri) in moved.iter().enumerate() {
            let var = run_var(ri, a.rms_m);
            for (s, si) in self.items.iter().enumerate() {
                let d = (ri.x - si.x).hypot(ri.y - si.y);
                let gate = cfg.moved_m.max(cfg.moved_sigmas * (var + si.var_m2).sqrt());
                if d <= gate && alike(&ri.name, &si.name) {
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
        let mut changes = Vec::new();
        for (r, ri) in moved.iter().enumerate() {
            let var = run_var(ri, a.rms_m);
            match run_of[r] {
                Some(s) => {
                    let it = &mut self.items[s];
                    let d = (ri.x - it.x).hypot(ri.y - it.y);
                    let (ws, wr) = (1.0 / it.var_m2, 1.0 / var);
                    it.x = (ws * it.x + wr * ri.x) / (ws + wr);
                    it.y = (ws * it.y + wr * ri.y) / (ws + wr);
                    it.var_m2 = 1.0 / (ws + wr);
                    it.runs_seen += 1;
                    it.missed = 0;
                    it.status = Status::Confirmed;
                    it.last_seen_ns = run.t_ns;
                    it.last_run = run.run_id.to_string();
                    let mut c = change(it, Status::Confirmed, None);
                    c.distance_m = d;
                    changes.push(c);
                }
                None => {
                    // a store item of its name seen nowhere this run: moved
                    let was = (0..self.items.len())
                        .filter(|&s| store_of[s].is_none() && alike(&ri.name, &self.items[s].name))
                        .min_by(|&a, &b| {
                            let d =
                                |s: usize| (self.items[s].x - ri.x).hypot(self.items[s].y - ri.y);
                            d(a).total_cmp(&d(b))
                        });
                    match was {
                        Some(s) => {
                            store_of[s] = Some(r);
                            let from = (self.items[s].x, self.items[s].y);
                            let it = &mut self.items[s];
                            (it.x, it.y, it.var_m2) = (ri.x, ri.y, var);
                            it.runs_seen = 1;
                            it.missed = 0;
                            it.status = Status::Moved;
                            it.last_seen_ns = run.t_ns;
                            it.last_run = run.run_id.to_string();
                            changes.push(change(it, Status::Moved, Some(from)));
                        }
                        None => {
                            let it = self.new_item(ri, var, run);
                            changes.push(change(&it, Status::New, None));
                            self.items.push(it);
                            store_of.push(Some(r));
                        }
                    }
                }
            }
        }
        // not seen: missed where covered
        for (s, it) in self.items.iter_mut().enumerate() {
            if store_of[s].is_some() {
                continue;
            }
            let covered = caps.iter().any(|c| (c.0 - it.x).hypot(c.1 - it.y) <= cfg.coverage_m);
            // an item one run saw once and none again is more likely a misnamed box than a
            // product taken away: it is not called missing (it stays, unconfirmed)
            let confirmed = it.runs_seen >= 2 || it.status == Status::Moved;
            if !covered || !confirmed {
                continue;
            }
            it.missed += 1;
            if it.missed == cfg.missing_after && it.status != Status::Missing {
                it.status = Status::Missing;
                changes.push(change(it, Status::Missing, None));
            }
        }
        self.runs += 1;
        self.t_ns = run.t_ns;
        let same_dock =
            m.tx.hypot(m.ty) <= cfg.same_dock_m && m.yaw.abs() <= cfg.same_dock_deg.to_radians();
        if same_dock {
            if self.dock_frames.len() >= RUNS_REMEMBERED {
                self.dock_frames.remove(0);
            }
            self.dock_frames.push(m);
            self.reanchor(&mut changes);
        }
        let reason = format!(
            "aligned: {} of {} named items agree ({:.2} m RMS), turned {:.1}°, moved ({:.2}, {:.2}) m",
            a.inliers.len(),
            a.candidates,
            a.rms_m,
            m.yaw.to_degrees(),
            m.tx,
            m.ty
        );
        Update { run_id: run.run_id.to_string(), alignment: Some(a), reason, changes }
    }

    /// Moves the store map (and `changes`) into the mean of its dock frames.
    fn reanchor(&mut self, changes: &mut [Change]) {
        let Some(mean) = Rigid2::mean(&self.dock_frames) else { return };
        let back = mean.inverse();
        for it in &mut self.items {
            (it.x, it.y) = back.apply(it.x, it.y);
        }
        for c in changes {
            (c.x, c.y) = back.apply(c.x, c.y);
            c.from = c.from.map(|f| back.apply(f.0, f.1));
        }
        for f in &mut self.dock_frames {
            *f = back.compose(f);
        }
    }

    fn new_item(&self, i: &RunItem, var: f64, run: &RunInput<'_>) -> StoreItem {
        StoreItem {
            name: i.name.clone(),
            x: i.x,
            y: i.y,
            var_m2: var,
            runs_seen: 1,
            missed: 0,
            status: Status::New,
            first_seen_ns: run.t_ns,
            last_seen_ns: run.t_ns,
            last_run: run.run_id.to_string(),
        }
    }
}

fn change(it: &StoreItem, kind: Status, from: Option<(f64, f64)>) -> Change {
    let distance_m = from.map_or(0.0, |f| (f.0 - it.x).hypot(f.1 - it.y));
    Change { name: it.name.clone(), kind, x: it.x, y: it.y, from, distance_m }
}

fn not_aligned(e: &NotAligned) -> String {
    format!("kept apart, not merged: {e}")
}
