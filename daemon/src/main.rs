//! `piggyback` — the edge daemon and its tools: the command line over the `piggyback` library
//! (`src/lib.rs`, its rooms). See the README for the commands and `docs/exit-codes.md` for
//! what each exit status means.

use fleet::{query, router, view};
use piggyback::{calibrate, config, daemon, fleet, replay, sources, stages};
use sources::{import, ingest, progress, stream};

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use piggyback_sdk::runner;

use piggyback::config::{Config, ConfigError, LogFormat, Rate, SourceKind};

/// Exit statuses (also in docs/exit-codes.md).
mod exit {
    pub const OK: u8 = 0;
    /// A runtime failure (I/O, bus, zenoh, a stage that cannot start).
    pub const FAILURE: u8 = 1;
    /// A command-line usage error (clap's own, and the checks clap cannot make).
    pub const USAGE: u8 = 2;
    /// The configuration is invalid (`config check`, or any command given a bad config).
    pub const BAD_CONFIG: u8 = 3;
    /// An input file was refused (import of a malformed CSV, play of a non-MCAP file).
    pub const BAD_INPUT: u8 = 4;
}

#[derive(Parser)]
#[command(
    name = "piggyback",
    version,
    about = "Neural-inertial store mapping on a robot vacuum: edge daemon and tools"
)]
struct Cli {
    /// Log format on stderr.
    #[arg(long, global = true, env = "PIGGYBACK_LOG_FORMAT")]
    log_format: Option<LogFormatArg>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum LogFormatArg {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the daemon: source, stages, recorder and fleet bridge, until the run ends or SIGTERM.
    Run(RunArgs),
    /// Play a recording (or a CSV IMU log) as the live source (the daemon with `source.path` = FILE).
    Play {
        /// The recording (.mcap) or IMU log (.csv, header t,ax,ay,az,gx,gy,gz).
        file: PathBuf,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Import a CSV IMU log (header t,ax,ay,az,gx,gy,gz; s, m/s², rad/s, phone frame), or a
    /// Sensor Logger zip export (its accelerometer, gyroscope and camera files, resampled as
    /// its HTTP push is), to MCAP.
    Import {
        /// The CSV log, or the Sensor Logger export (.zip).
        imu_csv: PathBuf,
        /// .zip: the phone's axis and unit convention (default: from the export's
        /// Metadata.csv; `ios` = an iPhone without "Standardise Units & Frames").
        #[arg(long, value_name = "android|ios")]
        platform: Option<String>,
        /// Frame index, header `t,file` (seconds; JPEG paths relative to this CSV).
        #[arg(long)]
        frames: Option<PathBuf>,
        /// Ground truth: the phone's pose as a TUM file `t x y z qx qy qz qw` (z up, same clock
        /// as the IMU), e.g. from `training/ronin_convert.py`; makes the recording usable by
        /// `dataset export` and `eval`.
        #[arg(long, value_name = "FILE.tum")]
        truth: Option<PathBuf>,
        /// The recording to write (.mcap).
        #[arg(short, long)]
        output: PathBuf,
        /// IMU gaps longer than this are kept but reported, and recorded on /log.
        #[arg(long, default_value_t = 1.0, value_parser = seconds)]
        max_gap_s: f64,
        /// CSV: the unit of column t (s, ms, us, ns).
        #[arg(long, default_value = "s")]
        time_unit: piggyback_proto::time::TimeUnit,
        /// CSV: the unit of ax, ay, az (m/s2, g).
        #[arg(long, default_value = "m/s2", value_parser = ["m/s2", "g"])]
        acc_unit: String,
        /// CSV: the unit of gx, gy, gz (rad/s, deg/s).
        #[arg(long, default_value = "rad/s", value_parser = ["rad/s", "deg/s"])]
        gyro_unit: String,
    },
    /// Run one configured stage as its own process (the supervisor starts these).
    Stage {
        /// The stage's `name` in the config.
        name: Option<String>,
        /// The daemon config that holds the stage (the supervisor passes its effective config).
        #[arg(long)]
        config: Option<PathBuf>,
        /// List the built-in stage kinds.
        #[arg(long)]
        list: bool,
    },
    /// The configured pipeline, offline, on a recording (.mcap) or IMU CSV, as fast as the CPU
    /// allows: writes DIR/outputs.mcap, DIR/trajectory.tum, DIR/trajectory_smoothed.tum and
    /// DIR/summary.json.
    Replay {
        /// `.mcap` recording or `.csv` with header t,ax,ay,az,gx,gy,gz (s, m/s², rad/s, phone frame).
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// A daemon config: its enabled stages are run. Without it, the built-in defaults
        /// (config/default.toml: the shipped model).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Ensemble size K (uniform angles over [-π, π)); 1 is the RoNIN baseline.
        #[arg(long)]
        ensemble: Option<usize>,
        /// Leave the loop-closure stages out (the summary says so per run).
        #[arg(long)]
        no_loop_closure: bool,
        /// Also draw each run as a PNG (`plot.png`): the estimated (loop-closed) and, when the
        /// recording has it, the true path, the captures and the mapped items.
        #[arg(long)]
        plot: bool,
    },
    /// The paper's Table I (RTE, RTE-metric, RRE, coverage per grid) over recordings with truth.
    #[cfg(feature = "tools")]
    Eval {
        /// Simulated recordings with ground truth (held out from training).
        runs: Vec<PathBuf>,
        /// Grid spacings in metres.
        #[arg(long, value_delimiter = ',', default_value = "0.5,1.0")]
        grid: Vec<f64>,
        /// A daemon config whose `rae-odometry` stage names the model.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Only the baseline row (no model needed).
        #[arg(long)]
        baseline_only: bool,
        /// The velocity model of the network rows (replaces the config's `model`).
        #[arg(long, value_name = "FILE")]
        model: Option<PathBuf>,
        /// Also a row for this heading-frame model (K = 1), e.g. `models/velocity-heading.onnx`.
        #[arg(long, value_name = "FILE")]
        heading_model: Option<PathBuf>,
        /// Also write every run's metrics and the table as JSON here.
        #[arg(long, value_name = "FILE")]
        json: Option<PathBuf>,
        /// Leave out the loop-closed rows.
        #[arg(long)]
        no_loop_closure: bool,
        /// Also the heading-frame network's rows with the rectilinear-store heading prior.
        #[arg(long)]
        heading_prior: bool,
        /// Only the heading-frame network's rows (with --heading-model).
        #[arg(long)]
        heading_only: bool,
        /// Also RIO's rows (K = 3, 5) with this HACF model trained with RIO's
        /// rotation-equivariance loss (`training/train.py --equivariance-weight`).
        #[arg(long, value_name = "FILE")]
        rio_model: Option<PathBuf>,
        /// Also a row of velocities computed elsewhere (repeatable): DIR holds one
        /// `<recording stem>.velocities.csv` per recording (CSV t_ns,vx,vy,cov_xx,cov_xy,cov_yy,
        /// HACF frame; `training/rio_ttt.py --velocities` writes them), run through the same
        /// filter in place of the network. The row is "Velocities: <DIR's name>".
        #[arg(long = "velocities", value_name = "DIR")]
        velocities: Vec<PathBuf>,
        /// Only this open row and its closed rows (repeatable; the label as Table I prints
        /// it, e.g. "RAE (K=5)"): what training's trajectory-level validation runs.
        #[arg(long = "row", value_name = "LABEL", conflicts_with_all = ["mapping", "store_map"])]
        rows: Vec<String>,
        /// Also the heading-frame network's row with the products as landmarks of the pose
        /// graph (with --heading-model; recordings with a camera, captured by the config's
        /// capture stage; on one without, the row is the pose graph's).
        #[arg(long, conflicts_with = "no_loop_closure")]
        landmarks: bool,
        /// Also write each recording's truth and every row's trajectory as TUM files under
        /// DIR/<recording stem>/ (truth.tum, <row>.tum).
        #[arg(long, value_name = "DIR")]
        dump: Option<PathBuf>,
        /// The paper's Table II instead: the item position error of the object map with the
        /// poses of the baseline, RAE-LC (K=5), the heading-frame network + pose graph (with
        /// --heading-model) and the ground truth, from the recordings' names and depth
        /// (recordings with a camera: `simulate --fps 10`).
        #[arg(long)]
        mapping: bool,
        /// With --mapping: each recording's and row's picture (path, captures, mapped items
        /// and their true places) as DIR/<recording>.<row>.png.
        #[arg(long, value_name = "DIR")]
        plot: Option<PathBuf>,
        /// The store map instead, over the recordings as one store's runs in the order given
        /// (`simulate --batch --store NAME --day 0`): after each run, its map's and the store
        /// map's item error and the changes reported against the simulator's (with
        /// --heading-model: the default config's odometry; the config's store-map settings).
        #[arg(long, conflicts_with = "mapping")]
        store_map: bool,
        /// With --store-map: keep each run's maps (what the store-map stage takes of it) as
        /// DIR/<recording>.maps.mcap, and take them from there when present — the store map's
        /// settings evaluated again in seconds (delete the files when the stages before it
        /// change).
        #[arg(long, value_name = "DIR", requires = "store_map")]
        maps: Option<PathBuf>,
    },
    /// Training data sets.
    #[command(subcommand)]
    Dataset(DatasetCmd),
    /// Simulate a robot vacuum in a store: IMU, camera, ground truth, as an MCAP recording.
    #[cfg(feature = "tools")]
    Simulate(piggyback_sim::cli::SimulateArgs),
    /// Configuration tools.
    #[command(subcommand)]
    Config(ConfigCmd),
    /// Every robot of the fleet (or of one store): run, distance, last pose, captures, map
    /// size, stages, problems, last seen; refreshed every second, or once.
    Monitor {
        #[command(flatten)]
        fleet: FleetClientArgs,
        /// One look, then exit.
        #[arg(long)]
        once: bool,
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// How long to wait for the robots' answers, ms.
        #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(1..=MAX_TIMEOUT_MS))]
        timeout_ms: u64,
    },
    /// The reference publisher of the zenoh ingest: streams a recording or CSV IMU log as a
    /// phone app would (`ImuBatch` on `piggyback/<store>/<robot>/ingest/imu`, frames as
    /// `foxglove.CompressedImage` on `…/ingest/camera`), paced at real time, then a last batch.
    Stream {
        /// The recording (.mcap) or IMU log (.csv, header t,ax,ay,az,gx,gy,gz), at any rate.
        file: PathBuf,
        /// The robot's store.
        #[arg(long, default_value = "demo-store")]
        store: String,
        /// The robot.
        #[arg(long, default_value = "robot-1")]
        robot: String,
        /// zenoh endpoint(s) to connect to (the daemon's listen endpoint, or a store router).
        #[arg(long, default_value = "tcp/127.0.0.1:7447")]
        connect: Vec<String>,
        /// A native zenoh json5 config (TLS) applied first.
        #[arg(long, value_name = "FILE")]
        zenoh_config: Option<PathBuf>,
        /// Pace: factor of real time, or "max".
        #[arg(long, default_value = "1")]
        rate: config::Rate,
        /// One IMU batch per this many ms of samples.
        #[arg(long, default_value_t = 100)]
        batch_ms: u64,
        /// How long to wait for the daemon's subscription, s.
        #[arg(long, default_value_t = 30.0, value_parser = seconds)]
        wait_s: f64,
        /// Print what was sent as JSON.
        #[arg(long)]
        json: bool,
        /// Move the file's times so that its first sample is now, as a phone on NTP time
        /// stamps them (the daemon's probe stage then measures the end-to-end latency).
        #[arg(long)]
        restamp: bool,
        /// Stream the file this many times back to back, each repetition following the one
        /// before (with --restamp: each restamped to its own start), then the last batch.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100_000))]
        repeat: u64,
        /// A fault on purpose: set the phone's clock by BY seconds once AT seconds of the
        /// stream are sent (`AT:BY`, e.g. `10:3600`; repeatable). The daemon's ingest takes
        /// the step out (docs/ingest.md).
        #[arg(long, value_name = "AT:BY")]
        clock_step: Vec<stream::ClockStep>,
    },
    /// A store's or the fleet's zenoh router with mutual TLS and access control made from the
    /// fleet's key space (`deploy/router/*.toml`, `deploy/README.md`); until SIGTERM.
    Router {
        /// The router's config (role, store, robots, monitors, endpoints, certificates).
        #[arg(long)]
        config: PathBuf,
        /// Print the zenoh config it makes (JSON, for `zenohd -c`) and exit.
        #[arg(long)]
        print: bool,
    },
    /// One robot live in Foxglove: its pose, trajectory and map from the fleet, served through
    /// Foxglove's WebSocket protocol (connect Foxglove to ws://LISTEN); until SIGTERM.
    View {
        /// The robot's store (the fleet key's second chunk).
        #[arg(long)]
        store: String,
        /// The robot (the fleet key's third chunk).
        #[arg(long)]
        robot: String,
        /// zenoh endpoint(s) to connect to (a store or fleet router, or the daemon itself).
        #[arg(long, default_value = "tcp/127.0.0.1:7447")]
        connect: Vec<String>,
        /// A native zenoh json5 config (TLS with a monitor's certificate) applied first.
        #[arg(long, value_name = "FILE")]
        zenoh_config: Option<PathBuf>,
        /// Where the Foxglove WebSocket server listens (loopback by default).
        #[arg(long, default_value = "127.0.0.1:8765")]
        listen: std::net::SocketAddr,
    },
    /// The store map (the `store-map` stage's): exports.
    #[command(subcommand)]
    StoreMap(StoreMapCmd),
    /// The phone camera's calibration for the mapping stage (`[stages.config.camera]`): the
    /// intrinsics from its field of view, the rotation on the robot from the IMU's gravity and
    /// the odometry's mount estimate on RECORDING (a run recorded on the robot, camera on), the
    /// position as measured. Prints the TOML; `--write` puts it into `--config`'s mapping stage.
    Calibrate {
        /// A recording made with the phone on its mount (the daemon's own, or an import).
        recording: PathBuf,
        /// The camera's horizontal field of view, degrees (the phone's spec, or
        /// 2·atan(18 / f35) from its 35 mm equivalent focal length f35 in mm).
        #[arg(long)]
        hfov_deg: f64,
        /// The camera's position in base_link, m: forward, left, up (from the floor midway
        /// between the wheels), as measured with a tape.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
        position_m: Vec<f64>,
        /// Which phone axis is up in the pictures (auto: the one most up, as a camera app saves
        /// an upright picture).
        #[arg(long, value_enum, default_value = "auto")]
        image_up: calibrate::ImageUp,
        /// The daemon config whose odometry measures the mount and, with --write, that gets
        /// the calibration (the built-in defaults without it).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Write the calibration into --config's mapping stage (comments and order kept).
        #[arg(long, requires = "config")]
        write: bool,
        /// Print the measured figures as JSON too.
        #[arg(long)]
        json: bool,
    },
    /// Where is ITEM? Asks every robot's store map and map
    /// (`piggyback/<store>/<robot>/store-map?item=ITEM`, `…/map?item=ITEM`) and prints the
    /// matches, best first, with store, robot, position and how sure the map is.
    Query {
        /// The item's name (fuzzy: case, plurals, a typo).
        item: String,
        #[command(flatten)]
        fleet: FleetClientArgs,
        /// How long to wait for the robots' answers, ms.
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..=MAX_TIMEOUT_MS))]
        timeout_ms: u64,
        /// JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum StoreMapCmd {
    /// Writes a store map as DIR/<store>.geojson and DIR/<store>.csv (and DIR/<store>.png, the
    /// floor with its items coloured by status, in the full build): from the redb file a
    /// daemon's store-map stage keeps it in (`--file`, the stage's `path`), or else from the
    /// fleet (each robot's, or its store router's copy: DIR/<store>.<robot>.*).
    Export {
        /// The store-map stage's file (its `path`).
        #[arg(long, value_name = "FILE")]
        file: Option<PathBuf>,
        /// The store's aisles (a CSV aisle,front_x,front_y,back_x,back_y): each item in its
        /// aisle, so far from the front (a store map from a stage with `aisles` has them already).
        #[arg(long, value_name = "FILE")]
        aisles: Option<PathBuf>,
        #[command(flatten)]
        fleet: FleetClientArgs,
        /// How long to wait for the fleet's answers, ms (without --file).
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..=MAX_TIMEOUT_MS))]
        timeout_ms: u64,
        /// The folder to write (created if need be).
        #[arg(short, long, value_name = "DIR")]
        out: PathBuf,
    },
}

/// Where a fleet client (`monitor`, `query`) connects, and which store it asks.
#[derive(Args)]
struct FleetClientArgs {
    /// Only this store.
    #[arg(long)]
    store: Option<String>,
    /// zenoh endpoint(s) to connect to (a daemon's listen endpoint, a store or fleet router).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    connect: Vec<String>,
    /// A native zenoh json5 config (TLS) applied first.
    #[arg(long, value_name = "FILE")]
    zenoh_config: Option<PathBuf>,
}

#[derive(Subcommand)]
enum DatasetCmd {
    /// Network windows and velocity targets from recordings with ground truth, through the
    /// stage's own preprocessing (format: plugins/rae-odometry/README.md).
    Export {
        runs: Vec<PathBuf>,
        /// The data set folder to write (windows, targets, manifest).
        #[arg(short, long)]
        output: PathBuf,
        /// Samples between window starts.
        #[arg(long, default_value_t = 10)]
        stride: usize,
        /// Split for recordings whose metadata names none: train, val or test.
        #[arg(long)]
        split: Option<piggyback_proto::split::Split>,
        /// A daemon config whose `rae-odometry` stage sets the preprocessing.
        #[arg(long)]
        config: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ConfigCmd {
    /// Check a config file; print every problem with its key path. Exit 3 if any.
    Check { file: PathBuf },
    /// Print the built-in defaults as TOML.
    Defaults,
}

/// Flags that override the config file (which overrides the built-in defaults).
#[derive(Args, Clone, Default)]
struct RunArgs {
    /// Config file (TOML). Without it, the built-in defaults.
    #[arg(long, env = "PIGGYBACK_CONFIG")]
    config: Option<PathBuf>,
    /// Store id (fleet key chunk).
    #[arg(long, env = "PIGGYBACK_STORE")]
    store: Option<String>,
    /// Robot id (fleet key chunk).
    #[arg(long, env = "PIGGYBACK_ROBOT")]
    robot: Option<String>,
    /// Recording to play as the source.
    #[arg(long)]
    source: Option<PathBuf>,
    /// Playback rate: a factor of real time, or `max`.
    #[arg(long)]
    rate: Option<Rate>,
    /// Write the recording to exactly this file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Do not record.
    #[arg(long)]
    no_record: bool,
    /// Do not start the fleet bridge.
    #[arg(long)]
    no_fleet: bool,
    /// zenoh endpoint(s) to listen on (replaces fleet.listen).
    #[arg(long)]
    listen: Vec<String>,
    /// iceoryx2 prefix of this daemon's bus (isolates instances).
    #[arg(long, env = "PIGGYBACK_BUS_PREFIX")]
    bus_prefix: Option<String>,
    /// Keep running after the source ends (until SIGTERM).
    #[arg(long)]
    stay: bool,
}

/// The longest `--timeout-ms` a fleet tool waits for answers: an hour.
const MAX_TIMEOUT_MS: u64 = 3_600_000;

/// A flag in seconds: a finite number, zero or more, at most a day.
fn seconds(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=86_400.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a number of seconds from 0 to 86400")),
    }
}

use piggyback::config::init_logging;

/// The fleet tools' log filter: zenoh's crates at errors only.
const TOOL_LOG: &str = "info,zenoh=error,zenoh_transport=error,zenoh_link=error,zenoh_link_commons=error,zenoh_link_tcp=error,zenoh_link_tls=error,zenoh_config=error,zenoh_runtime=error";

/// Logging of the fleet tools (`query`, `monitor`, `view`): their answer is on stdout, and
/// zenoh's own warnings (a link retried, a scouting note) are not the user's business there;
/// `RUST_LOG` still decides when set.
fn init_tool_logging() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(TOOL_LOG));
    let _ =
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// The config file, or the built-in defaults (`config/default.toml`, compiled in).
fn load_config(path: Option<&Path>) -> Result<Config, ConfigError> {
    match path {
        Some(p) => config::load(p),
        None => config::builtin(),
    }
}

/// The one exit-status table (`docs/exit-codes.md`) for every command: what the error chain
/// holds decides — a config problem 3, a refused input 4, anything else 1 (clap: 2).
fn exit_code(e: &anyhow::Error) -> u8 {
    use piggyback_recording::RecordingError;
    use piggyback_sdk::input::InputError;
    for c in e.chain() {
        if c.is::<ConfigError>()
            || c.is::<piggyback::stages::StageBuildError>()
            || c.is::<daemon::BusInUse>()
        {
            return exit::BAD_CONFIG;
        }
        if let Some(o) = c.downcast_ref::<piggyback_rae_odometry::config::OdometryError>() {
            return match o {
                piggyback_rae_odometry::config::OdometryError::SampleRate { .. } => exit::BAD_INPUT,
                piggyback_rae_odometry::config::OdometryError::Network(_) => exit::FAILURE,
                _ => exit::BAD_CONFIG,
            };
        }
        // (the replay engine's input errors are transparent: look inside them too)
        let input = c.downcast_ref::<InputError>().or(match c.downcast_ref() {
            Some(piggyback_sdk::replay::ReplayError::Input(i)) => Some(i),
            _ => None,
        });
        if input.is_some_and(InputError::is_bad_input) {
            return exit::BAD_INPUT;
        }
        if c.is::<query::FleetClientError>() {
            return exit::BAD_INPUT;
        }
        if c.is::<piggyback_sdk::input::CsvError>()
            || c.is::<piggyback::replay::NoPose>()
            || c.is::<import::ImportError>()
            || matches!(c.downcast_ref::<RecordingError>(), Some(RecordingError::NotMcap { .. }))
        {
            return exit::BAD_INPUT;
        }
    }
    exit::FAILURE
}

fn apply(mut cfg: Config, a: &RunArgs) -> Config {
    if let Some(s) = &a.store {
        cfg.daemon.store = s.clone();
    }
    if let Some(r) = &a.robot {
        cfg.daemon.robot = r.clone();
    }
    if let Some(s) = &a.source {
        cfg.source.kind = SourceKind::Mcap;
        cfg.source.path = s.clone();
    }
    if let Some(r) = a.rate {
        cfg.source.rate = r;
    }
    if let Some(p) = &a.record {
        cfg.recorder.enabled = true;
        cfg.recorder.path = Some(p.clone());
    }
    if a.no_record {
        cfg.recorder.enabled = false;
    }
    if a.no_fleet {
        cfg.fleet.enabled = false;
    }
    if !a.listen.is_empty() {
        cfg.fleet.listen = a.listen.clone();
    }
    if let Some(p) = &a.bus_prefix {
        cfg.bus.prefix = p.clone();
    }
    if a.stay {
        cfg.daemon.exit_at_end = false;
    }
    cfg
}

fn cmd_run(mut cfg: Config) -> anyhow::Result<u8> {
    cfg.resolve_bus_prefix();
    for w in config::warnings(&cfg) {
        tracing::warn!("config: {w}");
    }
    let problems = config::validate(&cfg);
    if !problems.is_empty() {
        for p in &problems {
            eprintln!("config: {p}");
        }
        return Ok(exit::BAD_CONFIG);
    }
    if cfg.source.kind == SourceKind::Mcap {
        // The input's verdict before anything starts: the same reader `replay` uses.
        piggyback_sdk::input::FileKind::of(&cfg.source.path)?;
        if !cfg.source.path.exists() {
            return Err(piggyback_sdk::input::InputError::Missing(cfg.source.path.clone()).into());
        }
        if piggyback_sdk::input::FileKind::of(&cfg.source.path)?
            == piggyback_sdk::input::FileKind::Csv
        {
            piggyback_sdk::input::read_imu_csv(&cfg.source.path)?;
        } else {
            piggyback_recording::Reader::open(&cfg.source.path)?;
        }
    }
    // The stage processes read the effective config (file + flags) from a private file.
    let effective =
        std::env::temp_dir().join(format!("piggyback-{}-config.toml", std::process::id()));
    std::fs::write(&effective, toml::to_string(&cfg)?)
        .with_context(|| format!("writing the effective config to {}", effective.display()))?;
    let r = daemon::run(&cfg, &effective);
    let _ = std::fs::remove_file(&effective);
    r.map(|_| exit::OK)
}

fn cmd_stage(name: Option<String>, config: Option<PathBuf>, list: bool) -> anyhow::Result<u8> {
    if list {
        for k in stages::KINDS {
            println!("{:<20} {}", k.name, k.about);
        }
        return Ok(exit::OK);
    }
    Ok(stages::process_main(name, config)? as u8)
}

/// The `rae-odometry` stage settings of a daemon config (the built-in defaults without one).
fn odometry_config(
    path: Option<&Path>,
) -> anyhow::Result<piggyback_rae_odometry::config::OdometryConfig> {
    let cfg = load_config(path)?;
    let name = path.map_or(config::BUILTIN_NAME.to_string(), |p| p.display().to_string());
    let Some(section) = cfg.stages.iter().find(|s| s.kind == stages::ODOMETRY) else {
        anyhow::bail!("{name}: no [[stages]] of kind \"{}\"", stages::ODOMETRY);
    };
    // a relative `model` is relative to the working directory, like every path of the config
    piggyback_rae_odometry::config::OdometryConfig::from_toml(&section.config)
        .with_context(|| format!("{name}: stages.{}.config", section.name))
}

/// The config's capture-trigger and mapping settings (their defaults where it has none).
#[cfg(feature = "tools")]
fn mapping_configs(
    cfg: &config::Config,
    path: Option<&Path>,
) -> anyhow::Result<(
    piggyback_capture_trigger::CaptureConfig,
    piggyback_mapping::config::MappingConfig,
)> {
    let name = path.map_or(config::BUILTIN_NAME.to_string(), |p| p.display().to_string());
    let section = |kind: &str| cfg.stages.iter().find(|s| s.kind == kind);
    let capture = match section(stages::CAPTURE_TRIGGER) {
        Some(s) => piggyback_capture_trigger::CaptureConfig::from_toml(&s.config)
            .with_context(|| format!("{name}: stages.{}.config", s.name))?,
        None => Default::default(),
    };
    let mapping = match section(stages::MAPPING) {
        Some(s) => piggyback_mapping::config::MappingConfig::from_toml(&s.config)
            .with_context(|| format!("{name}: stages.{}.config", s.name))?,
        None => Default::default(),
    };
    Ok((capture, mapping))
}

/// The config's loop-closure stage settings (the built-in defaults without one).
#[cfg(feature = "tools")]
fn loop_closure_config(
    cfg: &config::Config,
    path: Option<&Path>,
) -> anyhow::Result<piggyback_loop_closure::LoopClosureConfig> {
    let name = path.map_or(config::BUILTIN_NAME.to_string(), |p| p.display().to_string());
    match cfg.stages.iter().find(|s| s.kind == stages::LOOP_CLOSURE) {
        Some(s) => piggyback_loop_closure::LoopClosureConfig::from_toml(&s.config)
            .with_context(|| format!("{name}: stages.{}.config", s.name)),
        None => Ok(Default::default()),
    }
}

/// `eval --json FILE`: the report, pretty-printed.
#[cfg(feature = "tools")]
fn write_json(path: Option<&Path>, report: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(path) = path {
        let text = serde_json::to_string_pretty(report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn counter(label: &str) -> impl FnMut(u64, u64) {
    let bar = progress::bar(0, label);
    move |done, total| {
        if let Some(b) = &bar {
            if b.length() != Some(total) && total > 0 {
                b.set_length(total);
            }
            b.set_position(done);
        }
    }
}

fn real_main(cli: Cli) -> anyhow::Result<u8> {
    let log_format = |file: LogFormat| match cli.log_format {
        Some(LogFormatArg::Json) => LogFormat::Json,
        Some(LogFormatArg::Text) => LogFormat::Text,
        None => file,
    };
    match cli.cmd {
        Cmd::Run(ref a) | Cmd::Play { run: ref a, .. } => {
            let cfg = match load_config(a.config.as_deref()) {
                Ok(c) => c,
                Err(e) => {
                    init_logging(log_format(LogFormat::Text));
                    return Err(e.into());
                }
            };
            let mut a = a.clone();
            if let Cmd::Play { file, .. } = &cli.cmd {
                a.source = Some(file.clone());
            }
            let cfg = apply(cfg, &a);
            init_logging(log_format(cfg.daemon.log_format));
            cmd_run(cfg)
        }
        Cmd::Import { ref imu_csv, ref frames, ref truth, ref output, ref platform, .. }
            if imu_csv.extension().is_some_and(|e| e.eq_ignore_ascii_case("zip")) =>
        {
            init_logging(log_format(LogFormat::Text));
            if frames.is_some() || truth.is_some() {
                anyhow::bail!(
                    "--frames and --truth are for a CSV log; a Sensor Logger export carries its own camera files"
                );
            }
            let platform = match platform.as_deref() {
                None => None,
                Some("android") => Some(config::PhonePlatform::Android),
                Some("ios") => Some(config::PhonePlatform::Ios),
                Some(other) => anyhow::bail!("--platform {other:?}: use android or ios"),
            };
            let rate = piggyback_rae_odometry::config::OdometryConfig::default()
                .preprocess
                .orientation
                .sample_rate_hz;
            let r = import::import_sensor_logger(imu_csv, output, platform, rate)
                .with_context(|| format!("import refused ({} not written)", output.display()))?;
            tracing::info!(imu = r.imu, dropped = r.input.dropped(), frames = r.frames, output = %output.display(), "imported");
            Ok(exit::OK)
        }
        Cmd::Import {
            ref imu_csv,
            ref frames,
            ref truth,
            ref output,
            max_gap_s,
            ref platform,
            time_unit,
            ref acc_unit,
            ref gyro_unit,
        } => {
            init_logging(log_format(LogFormat::Text));
            if platform.is_some() {
                anyhow::bail!("--platform is for a Sensor Logger export (.zip), not a CSV log");
            }
            let units = piggyback_sdk::input::CsvUnits {
                time: time_unit,
                acc_scale: if acc_unit == "g" { ingest::sensorlogger::G } else { 1.0 },
                gyr_scale: if gyro_unit == "deg/s" { std::f64::consts::PI / 180.0 } else { 1.0 },
            };
            let extras = import::ImportExtras {
                frames_csv: frames.as_deref(),
                truth_tum: truth.as_deref(),
                units,
            };
            let r = import::import(imu_csv, &extras, output, max_gap_s)
                .with_context(|| format!("import refused ({} not written)", output.display()))?;
            tracing::info!(imu = r.imu, dropped = r.input.dropped(), frames = r.frames, truth = r.truth, gaps = r.gaps.len(), output = %output.display(), "imported");
            Ok(exit::OK)
        }
        Cmd::Stage { ref name, ref config, list } => {
            init_logging(log_format(LogFormat::Text));
            cmd_stage(name.clone(), config.clone(), list)
        }
        Cmd::Replay { ref input, ref out, ref config, ensemble, no_loop_closure, plot } => {
            if plot && !replay::CAN_PLOT {
                eprintln!("error: {}", replay::NO_PLOTTER);
                return Ok(exit::USAGE);
            }
            let cfg = load_config(config.as_deref());
            init_logging(log_format(cfg.as_ref().map_or(LogFormat::Text, |c| c.daemon.log_format)));
            let opts = replay::Options { ensemble, loop_closure: !no_loop_closure, plot };
            let s = replay::run(&cfg?, input, out, &opts)
                .with_context(|| format!("replaying {}", input.display()))?;
            tracing::info!(out = %out.display(), poses = s.poses, distance_m = s.distance_m, dropped = s.validation.dropped(), "replay written");
            Ok(exit::OK)
        }
        #[cfg(feature = "tools")]
        Cmd::Eval {
            ref runs,
            ref grid,
            ref config,
            baseline_only,
            ref model,
            ref heading_model,
            ref json,
            no_loop_closure,
            heading_prior,
            heading_only,
            ref rio_model,
            ref velocities,
            ref rows,
            landmarks,
            ref dump,
            mapping,
            ref plot,
            store_map,
            ref maps,
        } => {
            init_logging(log_format(LogFormat::Text));
            let mut cfg = odometry_config(config.as_deref())?;
            if model.is_some() {
                cfg.model.clone_from(model);
            }
            if store_map {
                let Some(h) = heading_model else {
                    anyhow::bail!(
                        "eval --store-map needs --heading-model FILE (the default config's odometry, e.g. models/velocity-heading.onnx)"
                    );
                };
                let daemon = load_config(config.as_deref())?;
                let (capture, map_cfg) = mapping_configs(&daemon, config.as_deref())?;
                let lc = loop_closure_config(&daemon, config.as_deref())?;
                let name = config
                    .as_deref()
                    .map_or(config::BUILTIN_NAME.to_string(), |p| p.display().to_string());
                let sm = match daemon.stages.iter().find(|s| s.kind == stages::STORE_MAP) {
                    Some(s) => piggyback_store_map::stage::StoreMapConfig::from_toml(&s.config)
                        .with_context(|| format!("{name}: stages.{}.config", s.name))?,
                    None => {
                        piggyback_store_map::stage::StoreMapConfig::from_toml(&Default::default())?
                    }
                };
                let mut p = counter("eval --store-map");
                let mut prog = |i: usize, n: usize| p(i as u64, n as u64);
                let setup = piggyback_eval::mapping::MappingSetup {
                    base: &cfg,
                    capture: &capture,
                    mapping: &map_cfg,
                    segmentation: &daemon.runs,
                    plot_dir: None,
                };
                let report = piggyback_eval::store_map::eval_store_map(
                    runs,
                    h.clone(),
                    &lc,
                    &sm,
                    &setup,
                    maps.as_deref(),
                    &mut prog,
                )?;
                write_json(json.as_deref(), &report)?;
                print!("{}", report.table_text());
                return Ok(exit::OK);
            }
            if mapping {
                let daemon = load_config(config.as_deref())?;
                let (capture, map_cfg) = mapping_configs(&daemon, config.as_deref())?;
                let lc = loop_closure_config(&daemon, config.as_deref())?;
                let rows = piggyback_eval::mapping::table_ii_rows(heading_model.clone(), &lc);
                let mut p = counter("eval --mapping");
                let mut prog = |i: usize, n: usize| p(i as u64, n as u64);
                let setup = piggyback_eval::mapping::MappingSetup {
                    base: &cfg,
                    capture: &capture,
                    mapping: &map_cfg,
                    segmentation: &daemon.runs,
                    plot_dir: plot.as_deref(),
                };
                let report = piggyback_eval::mapping::eval_mapping(runs, &rows, &setup, &mut prog)?;
                write_json(json.as_deref(), &report)?;
                print!("{}", report.table_text());
                return Ok(exit::OK);
            }
            let mut methods = piggyback_eval::paper_methods();
            if baseline_only {
                methods.truncate(1);
            }
            if heading_only {
                methods.clear();
            }
            if let Some(h) = heading_model {
                methods.push(piggyback_eval::EvalMethod::heading_frame(h.clone()));
                if heading_prior {
                    let m = piggyback_eval::EvalMethod::heading_frame(h.clone());
                    methods.push(m.with_heading_prior());
                }
            }
            if let Some(r) = rio_model {
                methods.extend([3, 5].map(|k| piggyback_eval::EvalMethod::rio(r.clone(), k)));
            }
            methods.extend(velocities.iter().cloned().map(piggyback_eval::EvalMethod::recorded));
            let mut methods = piggyback_eval::select_rows(methods, rows)?;
            let daemon = load_config(config.as_deref())?;
            if !no_loop_closure {
                // the closure rows with the config's loop-closure settings (dock tests, robust
                // loss), each with its row's method
                let lc = loop_closure_config(&daemon, config.as_deref())?;
                methods = methods.into_iter().map(|m| m.with_closures_from(&lc)).collect();
                if landmarks {
                    let (capture, _) = mapping_configs(&daemon, config.as_deref())?;
                    methods =
                        methods.into_iter().map(|m| m.with_landmarks(&lc, &capture)).collect();
                }
            }
            // The runs as the daemon with this config (or the built-in one) segments them.
            let segmentation = daemon.runs;
            let ec = piggyback_eval::EvalConfig {
                grids_m: grid.clone(),
                dump_dir: dump.clone(),
                ..Default::default()
            };
            let mut p = counter("eval");
            let mut prog = |i: usize, n: usize| p(i as u64, n as u64);
            let report =
                piggyback_eval::eval_runs(runs, &cfg, &methods, &ec, &segmentation, &mut prog)?;
            write_json(json.as_deref(), &report)?;
            print!("{}", report.table_text());
            Ok(exit::OK)
        }
        Cmd::Dataset(DatasetCmd::Export {
            ref runs,
            ref output,
            stride,
            ref split,
            ref config,
        }) => {
            init_logging(log_format(LogFormat::Text));
            let cfg = odometry_config(config.as_deref())?;
            let split = *split;
            let ec = piggyback_rae_odometry::dataset::ExportConfig {
                stride,
                split,
                preprocess: cfg.preprocess.clone(),
                max_window_gap_periods: cfg.max_window_gap_periods,
                ..Default::default()
            };
            let mut p = counter("export");
            let mut prog = |i: usize, n: usize| p(i as u64, n as u64);
            let m = piggyback_rae_odometry::dataset::export(runs, output, &ec, &mut prog)?;
            tracing::info!(runs = m.runs.len(), output = %output.display(), "data set written");
            Ok(exit::OK)
        }
        #[cfg(feature = "tools")]
        Cmd::Simulate(ref args) => {
            init_logging(log_format(LogFormat::Text));
            match piggyback_sim::cli::run(args) {
                Ok(()) => Ok(exit::OK),
                // a missing or contradictory option: a usage error, as clap's own
                Err(e @ piggyback_sim::SimError::Args(_)) => {
                    eprintln!("simulate: {e}");
                    Ok(exit::USAGE)
                }
                Err(
                    e @ (piggyback_sim::SimError::StoreIo { .. }
                    | piggyback_sim::SimError::StoreParse { .. }
                    | piggyback_sim::SimError::StoreInvalid { .. }
                    | piggyback_sim::SimError::UnknownStore { .. }),
                ) => {
                    eprintln!("simulate: {e}");
                    Ok(exit::BAD_INPUT)
                }
                Err(e) => Err(e.into()),
            }
        }
        Cmd::Monitor { ref fleet, once, json, timeout_ms } => {
            init_tool_logging();
            let session = if once {
                query::client(&fleet.connect, fleet.zenoh_config.as_deref())
            } else {
                let never = std::sync::atomic::AtomicBool::new(false);
                query::client_waiting(&fleet.connect, fleet.zenoh_config.as_deref(), &never)
            }
            .context("monitor")?;
            let timeout = std::time::Duration::from_millis(timeout_ms);
            loop {
                let robots = match query::monitor(&session, fleet.store.as_deref(), timeout) {
                    Ok(r) => r,
                    // refreshing: nobody there yet is a state to show, not an end
                    Err(e) if !once && e.is::<query::FleetClientError>() => {
                        if !json {
                            print!("\x1b[2J\x1b[H");
                        }
                        eprintln!("monitor: {e:#}; asking again");
                        std::thread::sleep(std::time::Duration::from_secs(1));
                        continue;
                    }
                    Err(e) => {
                        return Err(e.context(format!("monitor at {}", fleet.connect.join(", "))));
                    }
                };
                if json {
                    println!("{}", serde_json::to_string(&robots)?);
                } else {
                    if !once {
                        print!("\x1b[2J\x1b[H"); // a fresh screen per refresh
                    }
                    print!("{}", query::monitor_table(&robots));
                }
                if once {
                    break;
                }
                std::thread::sleep(std::time::Duration::from_secs(1));
            }
            Ok(exit::OK)
        }
        Cmd::Stream {
            ref file,
            ref store,
            ref robot,
            ref connect,
            ref zenoh_config,
            rate,
            batch_ms,
            wait_s,
            json,
            restamp,
            repeat,
            ref clock_step,
        } => {
            init_logging(log_format(LogFormat::Text));
            // The daemon may still be starting: try to connect until `wait_s` has passed.
            let until = std::time::Instant::now() + piggyback_sdk::duration_s(wait_s);
            let session = loop {
                match query::client(connect, zenoh_config.as_deref()) {
                    Ok(s) => break s,
                    Err(e) if std::time::Instant::now() < until => {
                        tracing::debug!("{e:#}; retrying");
                        std::thread::sleep(std::time::Duration::from_millis(250));
                    }
                    Err(e) => return Err(e.context("stream")),
                }
            };
            let rep = stream::stream(
                &session,
                file,
                (store, robot),
                stream::StreamOptions { rate, batch_ms, wait_s, restamp, repeat },
                clock_step,
            )
            .with_context(|| format!("streaming {}", file.display()))?;
            // let the last puts leave before the session closes
            std::thread::sleep(std::time::Duration::from_millis(300));
            let _ = zenoh::Wait::wait(session.close());
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                println!(
                    "{}: {} IMU samples in {} batches, {} frames, {:.1} s of data in {:.1} s",
                    file.display(),
                    rep.samples,
                    rep.batches,
                    rep.frames,
                    rep.span_s,
                    rep.wall_s
                );
            }
            Ok(exit::OK)
        }
        Cmd::View { ref store, ref robot, ref connect, ref zenoh_config, listen } => {
            init_tool_logging();
            let stop = runner::stop_on_signals().context("installing signal handlers")?;
            let session =
                query::client_waiting(connect, zenoh_config.as_deref(), &stop).context("view")?;
            view::view(&session, store, robot, listen, &stop)?;
            let _ = zenoh::Wait::wait(session.close());
            Ok(exit::OK)
        }
        Cmd::Router { ref config, print } => {
            init_logging(log_format(LogFormat::Text));
            let cfg = router::load(config)?;
            if print {
                router::checked(&cfg)?;
                println!("{}", serde_json::to_string_pretty(&router::zenoh_config(&cfg)?)?);
                return Ok(exit::OK);
            }
            let stop = runner::stop_on_signals().context("installing signal handlers")?;
            router::run(&cfg, &stop)?;
            Ok(exit::OK)
        }
        Cmd::Query { ref item, ref fleet, timeout_ms, json } => {
            init_tool_logging();
            let session =
                query::client(&fleet.connect, fleet.zenoh_config.as_deref()).context("query")?;
            let timeout = std::time::Duration::from_millis(timeout_ms);
            let matches = query::query(&session, item, fleet.store.as_deref(), timeout)
                .with_context(|| format!("query {item:?} at {}", fleet.connect.join(", ")))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&matches)?);
            } else if matches.is_empty() {
                println!("no robot's map has {item:?}");
            } else {
                print!("{}", query::table(&matches));
            }
            // nothing matched: 1, as grep; no robot answered at all: 4 (the error above)
            Ok(if matches.is_empty() { exit::FAILURE } else { exit::OK })
        }
        Cmd::StoreMap(StoreMapCmd::Export {
            ref file,
            ref aisles,
            ref fleet,
            timeout_ms,
            ref out,
        }) => {
            init_tool_logging();
            let aisles = match aisles {
                Some(a) => match piggyback_store_map::aisles::Aisles::from_csv(a) {
                    Ok(a) => Some(a),
                    Err(e) => {
                        eprintln!("store-map export: {e}");
                        return Ok(exit::BAD_INPUT);
                    }
                },
                None => None,
            };
            let mut maps: Vec<(String, piggyback_proto::pb::StoreMap)> = match file {
                Some(f) => {
                    if !f.exists() {
                        eprintln!(
                            "store-map export: {}: no such file (the store-map stage's `path` in the daemon's config)",
                            f.display()
                        );
                        return Ok(exit::BAD_INPUT);
                    }
                    let kept = piggyback_store_map::persist::Maps::open(f)?;
                    let stores = match &fleet.store {
                        Some(s) => vec![s.clone()],
                        None => kept.stores()?,
                    };
                    let mut v = Vec::new();
                    for s in stores {
                        match kept.get(&s)? {
                            Some(m) => v.push((s, piggyback_store_map::stage::map_pb(&m))),
                            None => {
                                eprintln!(
                                    "store-map export: {}: no store map of store {s:?} (it has: {})",
                                    f.display(),
                                    kept.stores()?.join(", ")
                                );
                                return Ok(exit::BAD_INPUT);
                            }
                        }
                    }
                    v
                }
                None => {
                    let session = query::client(&fleet.connect, fleet.zenoh_config.as_deref())
                        .context("store-map export")?;
                    let timeout = std::time::Duration::from_millis(timeout_ms);
                    query::store_maps(&session, fleet.store.as_deref(), timeout)
                        .with_context(|| {
                            format!("store-map export from {}", fleet.connect.join(", "))
                        })?
                        .into_iter()
                        .map(|(store, robot, m)| (format!("{store}.{robot}"), m))
                        .collect()
                }
            };
            if let Some(a) = &aisles {
                for (_, m) in &mut maps {
                    piggyback_store_map::stage::locate_items(m, a);
                }
            }
            std::fs::create_dir_all(out)
                .with_context(|| format!("store-map export: cannot create {}", out.display()))?;
            for (stem, m) in &maps {
                let write = |ext: &str, text: String| -> anyhow::Result<PathBuf> {
                    let p = out.join(format!("{stem}.{ext}"));
                    std::fs::write(&p, text).with_context(|| {
                        format!("store-map export: cannot write {}", p.display())
                    })?;
                    Ok(p)
                };
                let geo = serde_json::to_string_pretty(&piggyback_store_map::export::geojson(m))?;
                let g = write("geojson", geo)?;
                let c = write("csv", piggyback_store_map::export::csv(m)?)?;
                #[cfg(feature = "tools")]
                {
                    let png = out.join(format!("{stem}.png"));
                    if m.items.is_empty() {
                        tracing::warn!("{stem}: no items to draw, no PNG");
                    } else {
                        piggyback_eval::plot::plot_store_map(&png, m, &[])?;
                    }
                }
                eprintln!(
                    "{stem}: {} items, {} runs: {} and {}",
                    m.items.len(),
                    m.runs,
                    g.display(),
                    c.display()
                );
            }
            Ok(exit::OK)
        }
        Cmd::Calibrate {
            ref recording,
            hfov_deg,
            ref position_m,
            image_up,
            ref config,
            write,
            json,
        } => {
            init_logging(log_format(LogFormat::Text));
            let &[x, y, z] = position_m.as_slice() else {
                eprintln!(
                    "calibrate: --position-m takes three numbers, x,y,z in metres (forward, left, up)"
                );
                return Ok(exit::USAGE);
            };
            let cfg = load_config(config.as_deref())?;
            let p = [x, y, z];
            let c = calibrate::calibrate(&cfg, recording, hfov_deg, p, image_up)
                .with_context(|| format!("calibrate {}", recording.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&c)?);
            }
            let table = calibrate::camera_toml(&c);
            match config {
                Some(file) if write => {
                    let text = std::fs::read_to_string(file)
                        .with_context(|| format!("reading {}", file.display()))?;
                    let out = calibrate::write_into(&text, file, table)?;
                    // checked before it replaces the file, and replaced whole (a rename)
                    config::parse(file, &out)?;
                    let tmp = file.with_extension("toml.calibrate");
                    std::fs::write(&tmp, &out)
                        .and_then(|()| std::fs::rename(&tmp, file))
                        .with_context(|| format!("writing {}", file.display()))?;
                    eprintln!("{}: the mapping stage's camera is calibrated", file.display());
                }
                _ if json => {}
                _ => {
                    let mut doc = toml_edit::DocumentMut::new();
                    doc.insert("camera", toml_edit::Item::Table(table));
                    println!(
                        "# into the mapping stage's [stages.config] (or run with --config FILE --write)\n[stages.config.camera]{}",
                        doc.to_string()
                            .split_once("[camera]")
                            .map_or(String::new(), |(_, t)| t.to_string())
                    );
                }
            }
            Ok(exit::OK)
        }
        Cmd::Config(ConfigCmd::Check { ref file }) => match config::load(file) {
            Ok(cfg) => {
                let warnings = config::warnings(&cfg);
                for w in &warnings {
                    println!("{}: warning: {w}", file.display());
                }
                println!(
                    "{}: ok{}",
                    file.display(),
                    if warnings.is_empty() {
                        String::new()
                    } else {
                        format!(" ({} warning(s))", warnings.len())
                    }
                );
                Ok(exit::OK)
            }
            Err(ConfigError::Invalid { path, problems }) => {
                for p in &problems {
                    println!("{}: {p}", path.display());
                }
                Ok(exit::BAD_CONFIG)
            }
            Err(e) => {
                println!("{e}");
                Ok(exit::BAD_CONFIG)
            }
        },
        Cmd::Config(ConfigCmd::Defaults) => {
            print!("{}", config::BUILTIN);
            Ok(exit::OK)
        }
    }
}

/// glibc's malloc keeps an arena per thread that allocates (up to eight per core), each with
/// its own free memory: with zenoh's runtimes, 8 MB of the daemon's resident memory on the demo
/// (README, *The memory budget*). Two arenas are plenty for the daemon's few busy threads.
/// `MALLOC_ARENA_MAX` in the environment still decides when it is set.
fn limit_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only sets a tunable of glibc's allocator; called first thing in
        // main, before any other thread exists.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
}

fn main() -> ExitCode {
    limit_malloc_arenas();
    let cli = Cli::parse();
    match real_main(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            // One line: each layer once (a message that embeds its cause is not repeated).
            let text = piggyback_sdk::error_chain(e.as_ref());
            tracing::debug!("{text}");
            eprintln!("error: {text}");
            ExitCode::from(exit_code(&e))
        }
    }
}
