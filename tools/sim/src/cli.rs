//! `piggyback simulate`: one run into an MCAP file, or `--batch` many runs in parallel for
//! training, with seeds that keep the train / val / test splits disjoint.
//!
//! **Seed space** ([`piggyback_proto::split`]): a run's seed is `split_code << 56 | index`
//! (train 0, val 1, test 2), so the three splits can never share a run however many are made;
//! a single run's `--seed` below 2^56 is a train-split seed. Each run draws its own store (in batch mode, unless `--store`
//! is given), mount, robot and IMU parameters from that seed.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use indicatif::{ProgressBar, ProgressStyle};
use piggyback_proto::split::{Split, split_seed};
use piggyback_recording::Writer;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::planner::Pattern;
use crate::sim::{
    CameraConfig, DockYawOffset, EndingSpec, Pause, PauseTruth, RunTruth, SimConfig, SimSummary,
    Simulation,
};
use crate::store::{BUILTIN_NAMES, Store};
use crate::{McapSink, SimError, deterministic_writer_options, plot};

/// Arguments of `piggyback simulate`.
#[derive(Debug, Clone, clap::Args)]
pub struct SimulateArgs {
    /// Store: a built-in layout (small-shop, parallel-aisles, l-shape, open-floor, and
    /// diagonal-aisles, which --batch never draws by itself), `random`
    /// (procedural, drawn from the seed) or the path of a TOML store file. Default: small-shop,
    /// or in --batch mode one drawn per run.
    #[arg(long, value_name = "NAME|FILE")]
    pub store: Option<String>,
    /// Seed of the run; the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The store on day K: the same store and products, with K days of seeded changes
    /// (products moved, removed, added; drawn from the store's name and the day alone, in the
    /// metadata's `store_day`). With --batch, run i is on day K + i (a week of one store: --store
    /// NAME --count 7 --day 0). Default: the store as built, no `store_day`.
    #[arg(long, value_name = "K")]
    pub day: Option<u32>,
    /// Which of the store's robots: 1, docked at the store's own dock; 2, a second robot of the
    /// same store, docked at the place by a wall farthest from it (its runs' frames are its
    /// own dock's; `store_robot` and `world_in_map` in the metadata).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=2))]
    pub robot: u32,
    /// --batch: the store's robots taking turns, 1 or 2: run i is robot 1 + i mod N, and with
    /// --day K on day K + i div N (a week of one store for two robots: --count 14 --robots 2).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=2))]
    pub robots: u32,
    /// Length of the run in minutes (the robot is back on its dock at the end). Default: one
    /// full coverage pass. With --runs N > 1, M is per run (the first counted from the start,
    /// later ones from leaving the dock; the rests between runs come on top, so the recording is
    /// about N·M minutes plus (N−1) rests); a --pause lengthens its run by its duration.
    #[arg(long, value_name = "M")]
    pub minutes: Option<f64>,
    /// Cleaning runs back to back, a day of cleaning: after docking, the robot rests on the dock
    /// (--dock-rest-between) and leaves again (undock, edge pass, lanes turned 90° per run).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub runs: u32,
    /// Rest on the dock between runs, seconds.
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    pub dock_rest_between: f64,
    /// Stop mid-run for DURATION seconds, at the first moment AT seconds or later after the start
    /// of the recording when the robot is cleaning at least 1 m from the dock (stuck, or stopped
    /// by an operator: motors off, wheels still); its run's time limit grows by DURATION.
    /// Repeatable.
    #[arg(long = "pause", value_name = "AT:DURATION")]
    pub pauses: Vec<Pause>,
    /// Coverage pattern: `lanes` (edge pass, then boustrophedon lanes) or `bounce` (straight
    /// until the bumper meets a wall or an obstacle, a turn on the spot to a random heading
    /// away from it, straight again; undock and the way home as with lanes). Default lanes,
    /// in --batch mode too.
    #[arg(long, value_name = "lanes|bounce", default_value_t = Pattern::Lanes)]
    pub pattern: Pattern,
    /// Turn the store's dock in place by D degrees (counter-clockwise), so that the recording's
    /// `world` (and an odometry's `odom`) is rotated by D against the store's axes; `random`
    /// draws D uniform in ±45° from the seed. The turned dock must still face 0.6 m of free
    /// floor. Default: the store's own dock.
    #[arg(long, value_name = "D|random", allow_hyphen_values = true)]
    pub dock_yaw_offset_deg: Option<DockYawOffset>,
    /// Mount the phone turned by D degrees (counter-clockwise from the robot's forward axis,
    /// within ±45°) instead of the drawn yaw (±20°); everything else is drawn as before.
    #[arg(long, value_name = "D", allow_hyphen_values = true)]
    pub mount_yaw_deg: Option<f64>,
    /// IMU rate delivered, Hz: 50 (the phone's usual), 100, 200 or 400 (the sensor's internal
    /// rate). Every rate is the same draw: the 50 Hz samples are exactly every 8th sample of the
    /// 400 Hz run, so a resampler can be checked against the 50 Hz run of the same seed.
    #[arg(long, value_name = "HZ", default_value_t = 50)]
    pub imu_rate_hz: u32,
    /// A gyro bias that grows after the start to D degrees per minute of yaw rate (sign and a
    /// time constant of 2–10 min drawn; `imu.gyro_warmup` in the metadata): the heading drift of
    /// a phone warming up, which the dock's rest cannot see (1.75: 12–29° in 20 minutes on six
    /// seated runs, as runs recorded by other means drift 20–30°; tools/sim/README.md). Default none;
    /// everything else is drawn as without it.
    #[arg(long, value_name = "D")]
    pub gyro_warmup_deg_per_min: Option<f64>,
    /// How the (last) run ends: seated (on the dock, with the drawn docking error), parked
    /// (at rest 0.3–1.5 m from the dock, facing any way), end-command (stopped mid-store by an
    /// end command), retry (a docking that needs two tries), or mixed (drawn per run: 40 / 25
    /// / 15 / 20 %). Default seated, mixed with --batch.
    #[arg(long, value_name = "KIND")]
    pub end: Option<EndingSpec>,
    /// The recording to write (.mcap).
    #[arg(short = 'o', long, value_name = "PATH")]
    pub output: Option<PathBuf>,
    /// Also write the store's product catalog (CSV `sku,name,aliases`, the store-map stage's
    /// `catalog`): every product stocked from day 0 through the last day simulated (--day K, and
    /// with --batch K + count − 1). Alone (no -o, no --batch): only the catalog.
    #[arg(long, value_name = "FILE")]
    pub catalog: Option<PathBuf>,
    /// Also write the store's aisles (CSV `aisle,front_x,front_y,back_x,back_y`, the store-map
    /// stage's `aisles`), in the frame of the runs' maps (the store's own dock's): two faces with
    /// products (on any day simulated) facing each other across at most 3 m are one numbered
    /// aisle, a face alone its own; each aisle's front is its end nearer the dock. Alone (no -o,
    /// no --batch): only the aisles.
    #[arg(long, value_name = "FILE")]
    pub aisles: Option<PathBuf>,
    /// Also draw the floor plan, products and path into this PNG.
    #[arg(long, value_name = "PATH.png")]
    pub plot: Option<PathBuf>,
    /// Camera frame rate (a divisor of 400; 0 = no camera).
    #[arg(long, default_value_t = 10)]
    pub fps: u32,
    /// Pixels along the image's long side (the other side is 3/4 of it).
    #[arg(long, default_value_t = 320)]
    pub image_size: u32,
    /// JPEG quality 1..100.
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg_quality: u8,
    /// Write a depth map with every N-th frame (0 = none).
    #[arg(long, default_value_t = 1)]
    pub depth_every: u32,
    /// Downsampling factor of the depth map.
    #[arg(long, default_value_t = 4)]
    pub depth_downsample: u32,
    /// The names and depth written: `ideal` (the truth) or `realistic` (a multimodal LLM's misses,
    /// variants, wrong names and box jitter; monocular depth's per-picture scale error and
    /// noise; drawn per run, in the metadata's `perception`).
    #[arg(long, default_value = "ideal", value_name = "ideal|realistic")]
    pub perception: crate::perceive::PerceptionSpec,
    /// Leave out the Foxglove PoseInFrame mirror of the truth.
    #[arg(long)]
    pub no_foxglove: bool,
    /// Write many runs for training instead of one.
    #[arg(long)]
    pub batch: bool,
    /// --batch: number of runs.
    #[arg(long, default_value_t = 10)]
    pub count: u64,
    /// --batch: the split, train, val or test (decides the seed range).
    #[arg(long, value_name = "train|val|test", default_value_t = Split::Train, value_parser = clap::value_parser!(Split))]
    pub split: Split,
    /// --batch: index of the first run within the split.
    #[arg(long, default_value_t = 0)]
    pub first_index: u64,
    /// --batch: output folder (runs are SPLIT-INDEX.mcap, plus manifest.json).
    #[arg(long, value_name = "DIR")]
    pub out_dir: Option<PathBuf>,
    /// --batch: parallel runs (default: available cores).
    #[arg(long, value_name = "J")]
    pub jobs: Option<usize>,
}

impl SimulateArgs {
    /// The default arguments (as if no flag was given).
    pub fn defaults() -> Self {
        Self {
            store: None,
            seed: 0,
            day: None,
            robot: 1,
            robots: 1,
            catalog: None,
            aisles: None,
            minutes: None,
            runs: 1,
            dock_rest_between: 60.0,
            pauses: Vec::new(),
            pattern: Pattern::Lanes,
            dock_yaw_offset_deg: None,
            mount_yaw_deg: None,
            imu_rate_hz: 50,
            gyro_warmup_deg_per_min: None,
            end: None,
            output: None,
            plot: None,
            fps: 10,
            image_size: 320,
            jpeg_quality: 80,
            depth_every: 1,
            depth_downsample: 4,
            no_foxglove: false,
            perception: crate::perceive::PerceptionSpec::Ideal,
            batch: false,
            count: 10,
            split: Split::Train,
            first_index: 0,
            out_dir: None,
            jobs: None,
        }
    }

    /// The robot and the day of the `k`-th run of a batch (`--robots`, `--day`).
    fn robot_and_day(&self, k: u64) -> (u32, Option<u32>) {
        let n = u64::from(self.robots.max(1));
        let robot = if n > 1 { 1 + (k % n) as u32 } else { self.robot };
        (robot, self.day.map(|d| d + (k / n) as u32))
    }

    fn camera(&self) -> CameraConfig {
        CameraConfig {
            fps: self.fps,
            long_side_px: self.image_size,
            jpeg_quality: self.jpeg_quality,
            depth_every: self.depth_every,
            depth_downsample: self.depth_downsample,
        }
    }

    fn config(&self, store: Store, seed: u64) -> SimConfig {
        let mut c = SimConfig::new(store, seed);
        c.minutes = self.minutes;
        c.runs = self.runs;
        c.dock_rest_between_s = self.dock_rest_between;
        c.pauses = self.pauses.clone();
        c.camera = self.camera();
        c.foxglove_truth = !self.no_foxglove;
        c.pattern = self.pattern;
        c.dock_yaw_offset = self.dock_yaw_offset_deg;
        c.mount_yaw_deg = self.mount_yaw_deg;
        c.imu_rate_hz = self.imu_rate_hz;
        c.gyro_warmup_deg_per_min = self.gyro_warmup_deg_per_min;
        c.perception = self.perception;
        c.ending =
            self.end.unwrap_or(if self.batch { EndingSpec::Mixed } else { EndingSpec::default() });
        c
    }
}

/// Runs `piggyback simulate`.
pub fn run(args: &SimulateArgs) -> Result<(), SimError> {
    if args.robots > 1 && !args.batch {
        return Err(SimError::Args(
            "--robots N takes turns over the runs of --batch; for one run of the second robot: --robot 2".into(),
        ));
    }
    if args.robots > 1 && args.robot > 1 {
        return Err(SimError::Args(
            "--robot and --robots: --robots 2 makes every other run the second robot's; leave out --robot".into(),
        ));
    }
    if args.catalog.is_some() || args.aisles.is_some() {
        // the store's files: of the one store every run of this command simulates
        let spec = args.store.as_deref().unwrap_or("small-shop");
        if args.batch && (spec == "any" || spec == crate::store::PROCEDURAL_NAME) {
            return Err(SimError::Args(format!(
                "--catalog and --aisles need one --store for every run (not {spec}, which --batch draws per run)"
            )));
        }
        if args.aisles.is_some() && args.dock_yaw_offset_deg.is_some() {
            return Err(SimError::Args(
                "--aisles are in the store's own dock's frame: leave out --dock-yaw-offset-deg"
                    .into(),
            ));
        }
        let store = Store::resolve(spec, args.seed)?;
        let last = if args.batch {
            args.robot_and_day(args.count.max(1) - 1).1.unwrap_or(0)
        } else {
            args.day.unwrap_or(0)
        };
        for path in args.catalog.iter().chain(&args.aisles) {
            create_parent(path, "create the folder of the store's files")?;
        }
        if let Some(path) = &args.catalog {
            write_catalog(&store, last, path)?;
        }
        if let Some(path) = &args.aisles {
            write_aisles(&store, last, path)?;
        }
        if !args.batch && args.output.is_none() {
            return Ok(());
        }
    }
    if args.batch {
        return run_batch(args).map(|_| ());
    }
    let out = args.output.as_ref().ok_or_else(|| {
        SimError::Args("-o/--output PATH is required (or use --batch --out-dir DIR)".into())
    })?;
    let spec = args.store.as_deref().unwrap_or("small-shop");
    let mut store = Store::resolve(spec, args.seed)?;
    let day = args.day.map(|k| store.apply_days(k));
    let mut cfg = args.config(store, args.seed);
    cfg.store_day = day;
    cfg.store_robot = args.robot;
    let bar = progress_bar(1000);
    let summary = run_one(&cfg, out, &mut |f| {
        if let Some(b) = &bar {
            b.set_position((f * 1000.0) as u64);
        }
    })?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(p) = &args.plot {
        plot::plot_run(&crate::sim::robot_store(&cfg.store, cfg.store_robot)?, &summary.trace, p)?;
    }
    tracing::info!(
        output = %out.display(),
        store = %cfg.store.name,
        seed = args.seed,
        minutes = format!("{:.2}", summary.duration_s / 60.0),
        imu_samples = summary.imu_samples,
        frames = summary.frames,
        bumps = summary.bumps,
        path_m = format!("{:.1}", summary.path_length_m),
        runs = summary.runs.len(),
        pauses = summary.pauses.len(),
        "simulated"
    );
    for (i, r) in summary.runs.iter().enumerate() {
        tracing::info!(
            run = i,
            start_s = format!("{:.2}", r.start_s),
            end_s = format!("{:.2}", r.end_s),
            "run"
        );
    }
    for pz in &summary.pauses {
        tracing::info!(
            start_s = format!("{:.2}", pz.start_s),
            end_s = format!("{:.2}", pz.end_s),
            "pause"
        );
    }
    Ok(())
}

/// Creates the folder `path` is to be written in, if it has one; `action` names it in the error.
fn create_parent(path: &Path, action: &'static str) -> Result<(), SimError> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
            path: dir.to_path_buf(),
            action,
            source,
        }),
        None => Ok(()),
    }
}

/// Simulates `cfg` into the file `out`.
pub fn run_one(
    cfg: &SimConfig,
    out: &Path,
    progress: &mut dyn FnMut(f64),
) -> Result<SimSummary, SimError> {
    create_parent(out, "create the output folder")?;
    let sim = Simulation::new(cfg.clone())?;
    let mut writer = Writer::create(out, deterministic_writer_options())?;
    let summary = {
        let mut sink = McapSink::new(&mut writer, cfg.foxglove_truth);
        sim.run(&mut sink, progress)?
    };
    writer.finish()?;
    Ok(summary)
}

fn progress_bar(len: u64) -> Option<ProgressBar> {
    if !std::io::stderr().is_terminal() {
        return None;
    }
    let b = ProgressBar::new(len);
    let style = ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {wide_bar} {percent}% ETA {eta}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    b.set_style(style);
    Some(b)
}

/// One line of a batch's `manifest.json`.
#[derive(Debug, Clone, Serialize)]
pub struct BatchEntry {
    pub index: u64,
    pub seed: u64,
    pub split: Split,
    pub store: String,
    /// The store's robot (`--robots`; left out for robot 1).
    #[serde(skip_serializing_if = "is_robot_one")]
    pub robot: u32,
    pub file: String,
    pub duration_s: f64,
    pub imu_samples: u64,
    pub frames: u64,
    /// The cleaning runs as they happened.
    pub runs: Vec<RunTruth>,
    /// The pauses as applied (left out when none).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pauses: Vec<PauseTruth>,
}

fn is_robot_one(r: &u32) -> bool {
    *r == 1
}

/// The store of batch run `seed` when none is given: a built-in one or a procedural one.
pub fn batch_store(seed: u64) -> Store {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(9);
    let k = r.random_range(0..BUILTIN_NAMES.len() * 2);
    match BUILTIN_NAMES.get(k).and_then(|n| crate::store::builtin(n)) {
        Some(s) => s,
        None => Store::procedural(seed),
    }
}

/// Runs `--batch`, returning the manifest entries (sorted by index).
pub fn run_batch(args: &SimulateArgs) -> Result<Vec<BatchEntry>, SimError> {
    let dir = args
        .out_dir
        .as_ref()
        .ok_or_else(|| SimError::Args("--batch needs --out-dir DIR".into()))?;
    std::fs::create_dir_all(dir).map_err(|source| SimError::Io {
        path: dir.clone(),
        action: "create the output folder",
        source,
    })?;
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .clamp(1, 256);
    let next = AtomicU64::new(0);
    let results: Mutex<Vec<Result<BatchEntry, SimError>>> = Mutex::new(Vec::new());
    let bar = progress_bar(args.count);
    std::thread::scope(|s| {
        for _ in 0..jobs.min(args.count.max(1) as usize) {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= args.count {
                        break;
                    }
                    let index = args.first_index + i;
                    let seed = split_seed(args.split, index);
                    let r = batch_one(args, dir, index, seed);
                    if let Some(b) = &bar {
                        b.inc(1);
                    }
                    if let Ok(mut v) = results.lock() {
                        v.push(r);
                    }
                }
            });
        }
    });
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let results =
        results.into_inner().map_err(|_| SimError::Args("a batch worker panicked".into()))?;
    let mut entries = Vec::new();
    let mut failures: Vec<SimError> = Vec::new();
    for r in results {
        match r {
            Ok(e) => entries.push(e),
            Err(e) => {
                tracing::warn!(error = %e, "batch run failed");
                failures.push(e);
            }
        }
    }
    entries.sort_by_key(|e| e.index);
    // The manifest lists the runs that were written, even when some failed.
    let manifest =
        serde_json::to_string_pretty(&entries).map_err(|e| SimError::Args(e.to_string()))?;
    let mpath = dir.join("manifest.json");
    std::fs::write(&mpath, manifest).map_err(|source| SimError::Io {
        path: mpath.clone(),
        action: "write the manifest",
        source,
    })?;
    tracing::info!(runs = entries.len(), failed = failures.len(), split = args.split.as_str(), dir = %dir.display(), "batch written");
    failures.sort_by_key(|e| match e {
        SimError::Batch { index, .. } => *index,
        _ => u64::MAX,
    });
    match failures.into_iter().next() {
        Some(e) => Err(e),
        None => Ok(entries),
    }
}

/// Every product `store` stocks on days 0 through `last`, day by day (a product stocked on
/// several days once per day).
fn stocked_through(store: &Store, last: u32) -> impl Iterator<Item = crate::store::Product> + '_ {
    (0..=last).flat_map(move |d| {
        let mut s = store.clone();
        s.apply_days(d);
        s.products
    })
}

/// The catalog of `store`'s products stocked on days 0 through `last` (see `--catalog`): SKU a
/// hash of the name (the same product, the same SKU, in every catalog of the store).
fn write_catalog(store: &Store, last: u32, path: &Path) -> Result<(), SimError> {
    let mut names: Vec<String> = Vec::new();
    for p in stocked_through(store, last) {
        if !names.contains(&p.name) {
            names.push(p.name);
        }
    }
    let io = |source: std::io::Error| SimError::Io {
        path: path.to_path_buf(),
        action: "write the catalog",
        source,
    };
    let mut w = csv::Writer::from_path(path).map_err(|e| io(e.into()))?;
    w.write_record(["sku", "name", "aliases"]).map_err(|e| io(e.into()))?;
    for n in &names {
        let sku = format!("SKU-{:08X}", crate::store::fnv1a(n.as_bytes()) as u32);
        w.write_record([sku.as_str(), n, ""]).map_err(|e| io(e.into()))?;
    }
    w.flush().map_err(io)?;
    tracing::info!(catalog = %path.display(), products = names.len(), last_day = last, "catalog written");
    Ok(())
}

/// The widest floor between two facing shelf faces that is one aisle (`--aisles`), m.
const AISLE_MAX_WIDTH_M: f64 = 3.0;

/// How far out from a shelf face with no face across it its aisle's line is (`--aisles`), m:
/// the middle of where a shopper stands to look at it.
const AISLE_OFFSET_M: f64 = 0.5;

/// The aisles of `store` (see `--aisles`), in the dock's frame (the frame a run's map and the
/// store map are in: x forward from the dock, y to its left). Two faces with products that face
/// each other across at most [`AISLE_MAX_WIDTH_M`] of floor, along a stretch of both, are one
/// aisle, its line midway between them over the two faces' length: `1`, `2`, …, numbered from
/// the dock. A face with none across it is an aisle of its own, its line
/// [`AISLE_OFFSET_M`] out: `<kind> <index> <face>` ("shelf 3 north", "counter 9 west"). Each
/// aisle's front is its end nearer the dock. A face has products if it has them on any of
/// days 0 through `last`.
fn write_aisles(store: &Store, last: u32, path: &Path) -> Result<(), SimError> {
    use crate::store::Face;
    use nalgebra::{Point2, Vector2};
    let (c, s) = (store.dock.yaw.cos(), store.dock.yaw.sin());
    let in_dock = |p: Point2<f64>| {
        let (dx, dy) = (p.x - store.dock.x, p.y - store.dock.y);
        (c * dx + s * dy, -s * dx + c * dy)
    };
    // the faces with products: obstacle, face, the face's line (a, b), its outward normal
    type FaceLine = (usize, Face, Point2<f64>, Point2<f64>, Vector2<f64>);
    let mut faces: Vec<FaceLine> = Vec::new();
    let stocked: Vec<(usize, Face)> =
        stocked_through(store, last).map(|p| (p.obstacle, p.face)).collect();
    for (i, o) in store.obstacles.iter().enumerate() {
        for face in Face::ALL {
            if stocked.contains(&(i, face)) {
                let (a, d, len) = o.face_line(face);
                faces.push((i, face, a, a + d * len, face.normal()));
            }
        }
    }
    // name (none: a numbered aisle), front, back
    type AisleLine = (Option<String>, (f64, f64), (f64, f64));
    let mut out: Vec<AisleLine> = Vec::new();
    let mut paired = vec![false; faces.len()];
    for i in 0..faces.len() {
        if paired[i] {
            continue;
        }
        let (_, _, a, b, n) = faces[i];
        // the nearest face across: opposite normal, in front of this one, overlapping along it
        let across = (i + 1..faces.len())
            .filter(|&j| !paired[j] && faces[j].4.dot(&n) < -0.99)
            .filter_map(|j| {
                let (_, _, c2, d2, _) = faces[j];
                let gap = (c2 - a).dot(&n);
                let t = b - a;
                let (lo, hi) = ((c2 - a).dot(&t), (d2 - a).dot(&t));
                let overlap = hi.max(lo).min(t.norm_squared()) - hi.min(lo).max(0.0);
                (gap > 0.0 && gap <= AISLE_MAX_WIDTH_M && overlap > 0.0).then_some((gap, j))
            })
            .min_by(|x, y| x.0.total_cmp(&y.0));
        let (name, p, q) = match across {
            Some((gap, j)) => {
                paired[j] = true;
                // midway, over both faces' extent along the aisle
                let t = (b - a).normalize();
                let (c2, d2) = (faces[j].2, faces[j].3);
                let along = [0.0, (b - a).norm(), (c2 - a).dot(&t), (d2 - a).dot(&t)];
                let lo = along.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = along.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let mid = a + n * (gap / 2.0);
                (None, mid + t * lo, mid + t * hi)
            }
            None => {
                let (o, face) = (faces[i].0, faces[i].1);
                let kind = format!("{:?}", store.obstacles[o].kind).to_lowercase();
                let name = format!("{kind} {} {}", o + 1, format!("{face:?}").to_lowercase());
                (Some(name), a + n * AISLE_OFFSET_M, b + n * AISLE_OFFSET_M)
            }
        };
        let (mut front, mut back) = (in_dock(p), in_dock(q));
        if front.0.hypot(front.1) > back.0.hypot(back.1) {
            std::mem::swap(&mut front, &mut back);
        }
        out.push((name, front, back));
    }
    // the numbered aisles from the dock out (by their front end)
    out.sort_by(|x, y| {
        (x.0.is_some(), x.1.0.hypot(x.1.1))
            .partial_cmp(&(y.0.is_some(), y.1.0.hypot(y.1.1)))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let io = |source: std::io::Error| SimError::Io {
        path: path.to_path_buf(),
        action: "write the aisles",
        source,
    };
    let mut w = csv::Writer::from_path(path).map_err(|e| io(e.into()))?;
    w.write_record(["aisle", "front_x", "front_y", "back_x", "back_y"])
        .map_err(|e| io(e.into()))?;
    let f = |v: f64| format!("{v:.3}");
    for (k, (name, front, back)) in out.iter().enumerate() {
        let name = name.clone().unwrap_or_else(|| (k + 1).to_string());
        w.write_record([name, f(front.0), f(front.1), f(back.0), f(back.1)])
            .map_err(|e| io(e.into()))?;
    }
    w.flush().map_err(io)?;
    tracing::info!(aisles = %path.display(), count = out.len(), "aisles written");
    Ok(())
}

fn batch_one(
    args: &SimulateArgs,
    dir: &Path,
    index: u64,
    seed: u64,
) -> Result<BatchEntry, SimError> {
    let store = match args.store.as_deref() {
        Some(spec) if spec != "any" => Store::resolve(spec, seed)?,
        _ => batch_store(seed),
    };
    let mut store = store;
    let (robot, day) = args.robot_and_day(index - args.first_index);
    let day = day.map(|k| store.apply_days(k));
    let name = store.name.clone();
    let file = format!("{}-{index:06}.mcap", args.split.as_str());
    let mut cfg = args.config(store, seed);
    cfg.store_day = day;
    cfg.store_robot = robot;
    let wrap =
        |e: SimError| SimError::Batch { index, seed, store: name.clone(), source: Box::new(e) };
    let summary = run_one(&cfg, &dir.join(&file), &mut |_| {}).map_err(wrap)?;
    tracing::debug!(index, seed, store = %name, "batch run done");
    Ok(BatchEntry {
        index,
        seed,
        split: args.split,
        store: name,
        robot,
        file,
        duration_s: summary.duration_s,
        imu_samples: summary.imu_samples,
        frames: summary.frames,
        runs: summary.runs,
        pauses: summary.pauses,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(flatten)]
        args: SimulateArgs,
    }

    /// `--robots 2`: the store's two robots take turns, each day one run of each; --robots
    /// without --batch, or beside --robot, is refused with the fix.
    #[test]
    fn two_robots_take_turns_over_a_batchs_days() {
        let c = Cli::try_parse_from([
            "simulate",
            "--batch",
            "--robots",
            "2",
            "--day",
            "3",
            "--count",
            "5",
            "--out-dir",
            "x",
        ])
        .unwrap();
        let got: Vec<(u32, Option<u32>)> = (0..5).map(|k| c.args.robot_and_day(k)).collect();
        assert_eq!(got, [(1, Some(3)), (2, Some(3)), (1, Some(4)), (2, Some(4)), (1, Some(5))]);
        let one =
            Cli::try_parse_from(["simulate", "--batch", "--robot", "2", "--out-dir", "x"]).unwrap();
        assert_eq!(one.args.robot_and_day(4), (2, None));
        let e =
            run(&Cli::try_parse_from(["simulate", "--robots", "2", "-o", "x.mcap"]).unwrap().args)
                .unwrap_err()
                .to_string();
        assert!(e.contains("--robot 2"), "{e}");
        let e = run(&Cli::try_parse_from(["simulate", "--batch", "--robots", "2", "--robot", "2"])
            .unwrap()
            .args)
        .unwrap_err()
        .to_string();
        assert!(e.contains("leave out --robot"), "{e}");
        assert!(Cli::try_parse_from(["simulate", "--robot", "3"]).is_err());
    }

    /// `--aisles`: every product is near an aisle's line in the dock's frame (where the runs'
    /// maps put it) — midway across a numbered aisle between two faces, or 0.5 m out from a
    /// face alone —, the front is the end nearer the dock, and facing shelves share an aisle.
    #[test]
    fn the_aisles_run_between_the_faces_with_products_in_the_docks_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("aisles.csv");
        assert!(Cli::try_parse_from(["simulate", "--aisles"]).is_err(), "--aisles needs a file");
        for store_name in ["small-shop", "parallel-aisles"] {
            let c = Cli::try_parse_from([
                "simulate",
                "--store",
                store_name,
                "--aisles",
                path.to_str().unwrap(),
            ])
            .unwrap();
            run(&c.args).unwrap();
            let mut r = csv::Reader::from_path(&path).unwrap();
            assert_eq!(
                r.headers().unwrap(),
                vec!["aisle", "front_x", "front_y", "back_x", "back_y"]
            );
            let rows: Vec<(String, [f64; 4])> = r
                .records()
                .map(|rec| {
                    let rec = rec.unwrap();
                    let v = |k: usize| rec[k].parse::<f64>().unwrap();
                    (rec[0].to_string(), [v(1), v(2), v(3), v(4)])
                })
                .collect();
            assert!(rows.iter().any(|r| r.0 == "1"), "{store_name}: facing shelves share an aisle");
            let store = Store::resolve(store_name, 0).unwrap();
            let (co, si) = (store.dock.yaw.cos(), store.dock.yaw.sin());
            for (name, [fx, fy, bx, by]) in &rows {
                assert!(
                    fx.hypot(*fy) <= bx.hypot(*by) + 1e-9,
                    "{name}: its front is nearer the dock"
                );
            }
            for p in &store.products {
                let (dx, dy) = (p.position.x - store.dock.x, p.position.y - store.dock.y);
                let q = nalgebra::Vector2::new(co * dx + si * dy, -si * dx + co * dy);
                let off = rows
                    .iter()
                    .map(|(_, [fx, fy, bx, by])| {
                        let (f, b) =
                            (nalgebra::Vector2::new(*fx, *fy), nalgebra::Vector2::new(*bx, *by));
                        let d = b - f;
                        let t = ((q - f).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
                        (f + d * t - q).norm()
                    })
                    .fold(f64::INFINITY, f64::min);
                // products stand a few millimetres proud of their face
                let most = (AISLE_MAX_WIDTH_M / 2.0).max(AISLE_OFFSET_M) + 0.01;
                assert!(off <= most, "{store_name}: {} is {off} m from every aisle", p.name);
            }
        }
    }

    #[test]
    fn split_flag_parses_through_the_one_split() {
        let c = Cli::try_parse_from(["simulate", "--batch", "--split", "val"]).unwrap();
        assert_eq!(c.args.split, Split::Val);
        let c = Cli::try_parse_from(["simulate"]).unwrap();
        assert_eq!(c.args.split, SimulateArgs::defaults().split);
        let e = Cli::try_parse_from(["simulate", "--split", "dev"]).unwrap_err().to_string();
        assert!(e.contains("expected train, val or test"), "{e}");
    }

    #[test]
    fn run_schedule_flags_reach_the_config() {
        let c = Cli::try_parse_from([
            "simulate",
            "--runs",
            "3",
            "--dock-rest-between",
            "45",
            "--pause",
            "40:60",
            "--pause",
            "200.5:12",
        ])
        .unwrap();
        let store = crate::store::builtin("small-shop").unwrap();
        let cfg = c.args.config(store.clone(), 1);
        assert_eq!(cfg.runs, 3);
        assert_eq!(cfg.dock_rest_between_s, 45.0);
        assert_eq!(
            cfg.pauses,
            vec![Pause { at_s: 40.0, duration_s: 60.0 }, Pause { at_s: 200.5, duration_s: 12.0 }]
        );
        // The defaults are the classic single run without pauses.
        let d = Cli::try_parse_from(["simulate"]).unwrap().args;
        let dc = d.config(store, 1);
        assert_eq!((dc.runs, dc.dock_rest_between_s, dc.pauses.len()), (1, 60.0, 0));
        let sd = SimulateArgs::defaults();
        assert_eq!((sd.runs, sd.dock_rest_between, sd.pauses.len()), (1, 60.0, 0));
        for bad in [["--runs", "0"], ["--pause", "40"], ["--pause", "40:-1"], ["--pause", "x:5"]] {
            let e = Cli::try_parse_from(["simulate", bad[0], bad[1]]);
            assert!(e.is_err(), "{bad:?} should be refused");
        }
        let e = Cli::try_parse_from(["simulate", "--pause", "40"]).unwrap_err().to_string();
        assert!(e.contains("AT:DURATION"), "{e}");
    }

    #[test]
    fn pattern_and_dock_yaw_flags_reach_the_config() {
        let store = crate::store::builtin("small-shop").unwrap();
        let d = Cli::try_parse_from(["simulate"]).unwrap().args;
        let dc = d.config(store.clone(), 1);
        assert_eq!((dc.pattern, dc.dock_yaw_offset), (Pattern::Lanes, None));
        let sd = SimulateArgs::defaults();
        assert_eq!((sd.pattern, sd.dock_yaw_offset_deg), (Pattern::Lanes, None));
        let c = Cli::try_parse_from([
            "simulate",
            "--pattern",
            "bounce",
            "--dock-yaw-offset-deg",
            "-30",
        ])
        .unwrap();
        let cfg = c.args.config(store.clone(), 1);
        assert_eq!(cfg.pattern, Pattern::Bounce);
        assert_eq!(cfg.dock_yaw_offset, Some(DockYawOffset::Deg(-30.0)));
        let c = Cli::try_parse_from(["simulate", "--dock-yaw-offset-deg", "random"]).unwrap();
        assert_eq!(c.args.config(store, 1).dock_yaw_offset, Some(DockYawOffset::Random));
        for bad in [["--pattern", "spiral"], ["--dock-yaw-offset-deg", "east"]] {
            assert!(Cli::try_parse_from(["simulate", bad[0], bad[1]]).is_err(), "{bad:?}");
        }
    }
}
