//! The daemon's configuration: one TOML file (`config/default.toml` documents every key).
//!
//! Layers, lowest first: built-in defaults < the file < environment (`PIGGYBACK_*`, through the
//! CLI flags' `env`) < command-line flags. Every table denies unknown keys, so a typo is an
//! error, not a silently ignored setting. [`check`] collects every problem it can find — each
//! table is parsed on its own so one bad table does not hide the others' problems — and names
//! each by its key path.

use std::path::{Path, PathBuf};
use std::time::Duration;

use piggyback_sdk::bus::{BusOptions, millis};
use piggyback_sdk::runner::Mode;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub daemon: DaemonSection,
    pub source: SourceSection,
    pub bus: BusOptions,
    pub recorder: RecorderSection,
    pub fleet: FleetSection,
    pub supervisor: SupervisorSection,
    /// Run segmentation: when a run starts and ends (`piggyback_sdk::runs`).
    pub runs: piggyback_sdk::runs::SegmenterConfig,
    pub stages: Vec<StageSection>,
}

impl Config {
    /// `bus.prefix` when none is given: `piggyback_<store>_<robot>_`, the ids' other characters
    /// as `_`. Called once the command line's `--store`/`--robot` are applied, before the daemon
    /// starts (its stages get the effective config, so they use it too).
    pub fn resolve_bus_prefix(&mut self) {
        if self.bus.prefix.is_empty() {
            self.bus.prefix = derived_bus_prefix(&self.daemon.store, &self.daemon.robot);
        }
    }
}

/// See [`Config::resolve_bus_prefix`].
pub fn derived_bus_prefix(store: &str, robot: &str) -> String {
    let clean = |s: &str| -> String {
        s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect()
    };
    format!("piggyback_{}_{}_", clean(store), clean(robot))
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonSection {
    /// Store id: the second chunk of every fleet key.
    pub store: String,
    /// Robot id: the third chunk of every fleet key.
    pub robot: String,
    /// `text` or `json` (for journald / log shippers).
    pub log_format: LogFormat,
    /// How long an orderly shutdown may take before the remaining stages are killed.
    #[serde(with = "millis")]
    pub shutdown_timeout: Duration,
    /// Exit once the source has ended and every stage has handled the run's end.
    pub exit_at_end: bool,
}

impl Default for DaemonSection {
    fn default() -> Self {
        Self {
            store: "demo-store".into(),
            robot: "robot-1".into(),
            log_format: LogFormat::Text,
            shutdown_timeout: Duration::from_secs(5),
            exit_at_end: true,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    Text,
    Json,
}

/// Logs to stderr in `format`, filtered by `RUST_LOG` (default: info, zenoh's crates at warn):
/// the daemon, its tools and its stage processes alike.
pub fn init_logging(format: LogFormat) {
    piggyback_stages::init_logging(
        format == LogFormat::Json,
        "info,zenoh=warn,zenoh_transport=warn",
    );
}

/// The `[source]` table and its parts are the sources room's (`sources/`).
pub use piggyback_sources::{
    ClockMode, HttpSection, IioSection, PhonePlatform, Rate, SourceKind, SourceSection,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecorderSection {
    pub enabled: bool,
    /// Folder of the recordings; each run writes `<dir>/<store>-<robot>-<start>.mcap`.
    pub dir: PathBuf,
    /// Exact file to write instead (overrides `dir`).
    pub path: Option<PathBuf>,
    /// Close and flush a chunk after this many payload bytes.
    pub chunk_bytes: u64,
    /// ... or after this long, whichever first: a crash loses at most this much.
    #[serde(with = "millis")]
    pub flush_interval: Duration,
    /// Also record the IMU samples and frames seen on the bus (the source's input).
    pub record_inputs: bool,
}

impl Default for RecorderSection {
    fn default() -> Self {
        Self {
            enabled: true,
            dir: PathBuf::from("out/recordings"),
            path: None,
            chunk_bytes: 1 << 20,
            flush_interval: Duration::from_secs(1),
            record_inputs: true,
        }
    }
}

pub use piggyback_fleet::{FleetSection, ZenohMode};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorSection {
    /// First restart delay after a crash; doubles per consecutive crash.
    #[serde(with = "millis")]
    pub backoff_initial: Duration,
    #[serde(with = "millis")]
    pub backoff_max: Duration,
    /// A stage process silent (no heartbeat) this long, or working without progress this long,
    /// is hung: it is killed and restarted.
    #[serde(with = "millis")]
    pub hang_timeout: Duration,
    /// Heartbeat period of each stage.
    #[serde(with = "millis")]
    pub heartbeat: Duration,
    /// How long a stopping stage may take before it is killed.
    #[serde(with = "millis")]
    pub stop_grace: Duration,
}

impl Default for SupervisorSection {
    fn default() -> Self {
        Self {
            backoff_initial: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
            hang_timeout: Duration::from_secs(3),
            heartbeat: Duration::from_millis(100),
            stop_grace: Duration::from_secs(3),
        }
    }
}

pub use piggyback_stages::StageSection;

/// A problem found in a config file, with its key path.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub key: String,
    pub message: String,
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

/// Errors of loading a config.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: cannot read the config: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {} problem(s):\n{}", problems.len(), problems.iter().map(|p| format!("  - {p}")).collect::<Vec<_>>().join("\n"))]
    Invalid { path: PathBuf, problems: Vec<Problem> },
}

/// Deserializes `value` as `T`, collecting every bad key: after each error the offending
/// top-level key is set aside and the rest tried again, so one typo does not hide the next.
fn collect<T: for<'de> Deserialize<'de>>(
    value: &toml::Value,
    prefix: &str,
    problems: &mut Vec<Problem>,
) -> Option<T> {
    let mut v = value.clone();
    loop {
        match serde_path_to_error::deserialize::<_, T>(v.clone()) {
            Ok(t) => return Some(t),
            Err(e) => {
                let path = e.path().to_string();
                let first = path.split(['.', '[']).next().unwrap_or("").to_string();
                let key = if path == "." || path.is_empty() {
                    prefix.to_string()
                } else {
                    format!("{prefix}.{path}")
                };
                let message = e.into_inner().message().to_string();
                // An unknown key's error names the key in its message, not in its path.
                let unknown = message
                    .strip_prefix("unknown field `")
                    .and_then(|m| m.split('`').next())
                    .map(str::to_string);
                problems.push(Problem {
                    key: match &unknown {
                        Some(u) => format!("{prefix}.{u}"),
                        None => key,
                    },
                    message,
                });
                let drop_key = unknown.unwrap_or(first);
                // Nothing left to set aside: the error is about the value as a whole.
                v.as_table_mut().and_then(|t| t.remove(&drop_key))?;
            }
        }
    }
}

fn section<T: for<'de> Deserialize<'de> + Default>(
    table: &toml::Table,
    key: &str,
    problems: &mut Vec<Problem>,
) -> T {
    match table.get(key) {
        None => T::default(),
        Some(v) => collect(v, key, problems).unwrap_or_default(),
    }
}

/// Parses `text` (from `path`, for messages) and returns the config or every problem found.
pub fn parse(path: &Path, text: &str) -> Result<Config, ConfigError> {
    let invalid = |problems| ConfigError::Invalid { path: path.to_path_buf(), problems };
    let table: toml::Table = match text.parse() {
        Ok(t) => t,
        Err(e) => {
            let key = e.span().map_or("(file)".to_string(), |s| {
                let line = text[..s.start.min(text.len())].lines().count().max(1);
                format!("line {line}")
            });
            return Err(invalid(vec![Problem { key, message: e.message().to_string() }]));
        }
    };
    let mut problems = Vec::new();
    const KNOWN: [&str; 8] =
        ["daemon", "source", "bus", "recorder", "fleet", "supervisor", "runs", "stages"];
    for k in table.keys() {
        if !KNOWN.contains(&k.as_str()) {
            problems.push(Problem {
                key: k.clone(),
                message: format!("unknown table; expected one of {}", KNOWN.join(", ")),
            });
        }
    }
    let mut cfg = Config {
        daemon: section(&table, "daemon", &mut problems),
        source: section(&table, "source", &mut problems),
        bus: section(&table, "bus", &mut problems),
        recorder: section(&table, "recorder", &mut problems),
        fleet: section(&table, "fleet", &mut problems),
        supervisor: section(&table, "supervisor", &mut problems),
        runs: section(&table, "runs", &mut problems),
        stages: Vec::new(),
    };
    // no bus.prefix given (or ""): derived from the store and robot when the daemon starts
    // (`Config::resolve_bus_prefix`), so two daemons of two robots never share a bus
    if table.get("bus").and_then(|b| b.get("prefix")).is_none() {
        cfg.bus.prefix.clear();
    }
    match table.get("stages") {
        None => {}
        Some(toml::Value::Array(items)) => {
            for (i, item) in items.iter().enumerate() {
                if let Some(s) =
                    collect::<StageSection>(item, &format!("stages[{i}]"), &mut problems)
                {
                    cfg.stages.push(s);
                }
            }
        }
        Some(_) => problems.push(Problem {
            key: "stages".into(),
            message: "must be an array of tables ([[stages]])".into(),
        }),
    }
    problems.extend(validate(&cfg));
    if problems.is_empty() { Ok(cfg) } else { Err(invalid(problems)) }
}

/// Semantic checks beyond the types.
/// What is valid but will not give what a user expects: a mapping stage on a live source with
/// no camera calibration (a phone pushes no `camera_info`, so every capture would be
/// unplaceable: "no map"); a loop closure's landmarks that would see no products or other ones
/// than the map ([`landmark_warnings`]). `config check` prints these as warnings (exit 0); the daemon logs
/// them at its start.
pub fn warnings(cfg: &Config) -> Vec<Problem> {
    let live = matches!(cfg.source.kind, SourceKind::Http | SourceKind::Zenoh | SourceKind::Iio);
    let mut out = Vec::new();
    for (i, st) in cfg.stages.iter().enumerate() {
        if !live || !st.enabled || st.kind != piggyback_stages::MAPPING {
            continue;
        }
        let cam = st.config.get("camera").and_then(toml::Value::as_table);
        let has = |k: &str| cam.is_some_and(|c| c.contains_key(k));
        let missing: Vec<&str> = ["base_t_optical_m", "base_q_optical_xyzw", "intrinsics"]
            .into_iter()
            .filter(|k| !has(k))
            .collect();
        if !missing.is_empty() {
            out.push(Problem {
                key: format!("stages[{i}].config.camera"),
                message: format!(
                    "the mapping stage {:?} has no {} and a {} source sends no camera_info: no capture can be placed, no map. Calibrate the phone's camera: `piggyback calibrate RECORDING --hfov-deg D --position-m X,Y,Z --config FILE --write` (README, \"A phone's camera\")",
                    st.name,
                    missing.join(", "),
                    match cfg.source.kind {
                        SourceKind::Http => "http",
                        SourceKind::Zenoh => "zenoh",
                        _ => "iio",
                    }
                ),
            });
        }
    }
    out.extend(landmark_warnings(cfg));
    out
}

/// A loop closure with the products as landmarks that would see none of them, or other names
/// and depth than the map: no capture stage; its `landmarks.names` or `depth` unlike the mapping
/// stage's (a live source has no recorded ones, and a replay would correct the path with other
/// answers than the map is built from); `"perceived"` with no perception stage to answer.
fn landmark_warnings(cfg: &Config) -> Vec<Problem> {
    use toml::Value;
    fn on<'a>(
        cfg: &'a Config,
        kind: &'a str,
    ) -> impl Iterator<Item = (usize, &'a StageSection)> + 'a {
        cfg.stages.iter().enumerate().filter(move |(_, s)| s.enabled && s.kind == kind)
    }
    let text = |t: Option<&toml::Table>, k: &str| {
        t.and_then(|t| t.get(k)).and_then(Value::as_str).unwrap_or("recorded").to_string()
    };
    let mut out = Vec::new();
    for (i, lc) in on(cfg, piggyback_stages::LOOP_CLOSURE) {
        let lm = lc.config.get("landmarks").and_then(Value::as_table);
        if !lm.and_then(|t| t.get("enabled")).and_then(Value::as_bool).unwrap_or(false) {
            continue;
        }
        if on(cfg, piggyback_stages::CAPTURE_TRIGGER).next().is_none() {
            out.push(Problem {
                key: format!("stages[{i}].config.landmarks.enabled"),
                message: format!(
                    "the loop closure {:?} has the products as landmarks but no capture-trigger stage is enabled: no capture, no landmark (enable one, or set enabled = false)",
                    lc.name
                ),
            });
            continue;
        }
        for key in ["names", "depth"] {
            let mine = text(lm, key);
            for (j, m) in on(cfg, piggyback_stages::MAPPING) {
                let theirs = text(Some(&m.config), key);
                if theirs != mine {
                    out.push(Problem {
                        key: format!("stages[{i}].config.landmarks.{key}"),
                        message: format!(
                            "= {mine:?}, but the mapping stage {:?} reads {theirs:?} (stages[{j}].config.{key}): the loop closure would correct the path with other {key} than the map is built from, or with none (a live source records none); set both alike",
                            m.name
                        ),
                    });
                }
            }
            if mine == "perceived" && on(cfg, piggyback_stages::PERCEPTION).next().is_none() {
                out.push(Problem {
                    key: format!("stages[{i}].config.landmarks.{key}"),
                    message:
                        "= \"perceived\", but no perception stage is enabled to answer: the loop closure would see no products (add the perception stage, or read \"recorded\")"
                        .into(),
                });
            }
        }
    }
    out
}

pub fn validate(cfg: &Config) -> Vec<Problem> {
    let mut p = Vec::new();
    let mut bad = |key: &str, message: String| p.push(Problem { key: key.to_string(), message });
    for (key, v) in [("daemon.store", &cfg.daemon.store), ("daemon.robot", &cfg.daemon.robot)] {
        if let Err(e) = piggyback_proto::names::check_key_chunk(
            if key.ends_with("store") { "store" } else { "robot" },
            v,
        ) {
            bad(key, e.to_string());
        }
    }
    if !cfg.bus.prefix.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
        bad(
            "bus.prefix",
            format!(
                "{:?}: use letters, digits, '_' or '-' (or leave it out: derived from the store and robot)",
                cfg.bus.prefix
            ),
        );
    }
    for (key, v) in [
        ("bus.imu_buffer", cfg.bus.imu_buffer),
        ("bus.frame_buffer", cfg.bus.frame_buffer),
        ("bus.output_buffer", cfg.bus.output_buffer),
        ("bus.frame_max_bytes", cfg.bus.frame_max_bytes),
        ("bus.output_max_bytes", cfg.bus.output_max_bytes),
        ("bus.max_subscribers", cfg.bus.max_subscribers),
    ] {
        if v == 0 {
            bad(key, "must be at least 1".into());
        }
    }
    if cfg.source.kind == SourceKind::Mcap && cfg.source.path.as_os_str().is_empty() {
        bad("source.path", "is empty; give the recording to play".into());
    }
    if cfg.source.kind == SourceKind::Zenoh && !cfg.fleet.enabled {
        bad(
            "source.kind",
            "is \"zenoh\" but fleet.enabled is false: the zenoh source uses the fleet's session (enable [fleet])".into(),
        );
    }
    if cfg.source.kind == SourceKind::Iio && !(1..=2).contains(&cfg.source.iio.devices.len()) {
        bad(
            "source.iio.devices",
            "give one IIO device folder with accelerometer and gyroscope, or two (one each), e.g. [\"/sys/bus/iio/devices/iio:device0\"]".into(),
        );
    }
    if cfg.source.kind == SourceKind::Http {
        let h = &cfg.source.http;
        match h.listen.parse::<std::net::SocketAddr>() {
            Err(e) => bad(
                "source.http.listen",
                format!("{:?}: {e} (give ADDRESS:PORT, e.g. 127.0.0.1:8090)", h.listen),
            ),
            Ok(a) if !a.ip().is_loopback() && h.token_file.as_os_str().is_empty() => bad(
                "source.http.token_file",
                format!(
                    "is empty but source.http.listen {a} is not loopback: give each robot a token file"
                ),
            ),
            Ok(_) => {}
        }
        if !h.token_file.as_os_str().is_empty() && !h.token_file.is_file() {
            bad("source.http.token_file", format!("{}: no such file", h.token_file.display()));
        }
        if h.max_body_bytes == 0 {
            bad("source.http.max_body_bytes", "must be at least 1".into());
        }
    }
    if cfg.recorder.chunk_bytes == 0 {
        bad("recorder.chunk_bytes", "must be at least 1".into());
    }
    if cfg.fleet.enabled && cfg.fleet.listen.is_empty() && cfg.fleet.connect.is_empty() {
        bad(
            "fleet.listen",
            "fleet is enabled but neither fleet.listen nor fleet.connect is set".into(),
        );
    }
    for (name, list) in [("listen", &cfg.fleet.listen), ("connect", &cfg.fleet.connect)] {
        for (i, e) in list.iter().enumerate() {
            if !e.contains('/') {
                bad(
                    &format!("fleet.{name}[{i}]"),
                    format!("{e:?} is not a zenoh endpoint like tcp/127.0.0.1:7447"),
                );
            }
        }
    }
    for e in cfg.runs.problems() {
        bad(&format!("runs.{}", e.key), format!("= {}: {}", e.value, e.expected));
    }
    if cfg.supervisor.hang_timeout <= cfg.supervisor.heartbeat * 2 {
        bad("supervisor.hang_timeout", "must exceed two heartbeats (supervisor.heartbeat)".into());
    }
    let mut seen = std::collections::BTreeSet::new();
    for (i, s) in cfg.stages.iter().enumerate() {
        if !seen.insert(s.name.as_str()) {
            bad(&format!("stages[{i}].name"), format!("{:?} is used twice", s.name));
        }
        if s.name.is_empty()
            || !s.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            bad(
                &format!("stages[{i}].name"),
                format!("{:?}: use letters, digits, '-' or '_'", s.name),
            );
        }
        let external = s.kind == piggyback_stages::EXTERNAL;
        if piggyback_stages::kind(&s.kind).is_none() {
            bad(
                &format!("stages[{i}].kind"),
                format!(
                    "unknown stage kind {:?}; known: {}",
                    s.kind,
                    piggyback_stages::KINDS.iter().map(|k| k.name).collect::<Vec<_>>().join(", ")
                ),
            );
        } else if let Err(e) = piggyback_stages::check(&s.kind, &s.config) {
            bad(&format!("stages[{i}].config"), piggyback_sdk::error_chain(e.as_ref()));
        }
        match (&s.command, external) {
            (None, true) => bad(
                &format!("stages[{i}].command"),
                "kind = \"external\" needs the stage executable, e.g. command = \"target/debug/piggyback-stage-example\"".into(),
            ),
            (Some(c), true) if !c.exists() => bad(
                &format!("stages[{i}].command"),
                format!("{} does not exist (relative to the working directory)", c.display()),
            ),
            (Some(_), false) => bad(
                &format!("stages[{i}].command"),
                format!("only kind = \"external\" stages have a command; {:?} is built in", s.kind),
            ),
            _ => {}
        }
        if external && s.mode == Mode::Thread {
            bad(
                &format!("stages[{i}].mode"),
                "an external stage is its own process; use mode = \"process\"".into(),
            );
        }
    }
    p
}

/// The built-in defaults: `config/default.toml`, compiled in. `run`, `play` and `replay`
/// without `--config` run exactly this (the shipped pipeline and model).
pub const BUILTIN: &str = include_str!("../default.toml");

/// The name the built-in defaults are reported under.
pub const BUILTIN_NAME: &str = "config/default.toml (built in)";

/// The built-in defaults, parsed (a test proves they parse).
pub fn builtin() -> Result<Config, ConfigError> {
    parse(Path::new(BUILTIN_NAME), BUILTIN)
}

/// Reads and parses `path`.
pub fn load(path: &Path) -> Result<Config, ConfigError> {
    let text = std::fs::read_to_string(path)
        .map_err(|source| ConfigError::Read { path: path.to_path_buf(), source })?;
    parse(path, &text)
}

#[cfg(test)]
mod tests {

    #[test]
    fn no_bus_prefix_is_derived_from_the_store_and_robot() {
        let t = Path::new("t.toml");
        let mut c = parse(t, "[daemon]\nstore = \"store-12\"\nrobot = \"vac.3\"\n").unwrap();
        assert_eq!(c.bus.prefix, "");
        c.resolve_bus_prefix();
        assert_eq!(c.bus.prefix, "piggyback_store-12_vac_3_");
        assert!(validate(&c).iter().all(|p| p.key != "bus.prefix"), "{:?}", validate(&c));
        // one given is kept
        let mut c = parse(t, "[bus]\nprefix = \"mine_\"\n").unwrap();
        c.resolve_bus_prefix();
        assert_eq!(c.bus.prefix, "mine_");
    }
    use super::*;

    #[test]
    fn default_file_is_valid() {
        // its paths are relative to the repository root (the working directory of the README's
        // commands); tests run in daemon/, so the model path is made absolute in a copy
        let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
        let text = std::fs::read_to_string(root.join("config/default.toml")).unwrap();
        let models = root.join("models/");
        let text = text.replace("model = \"models/", &format!("model = \"{}", models.display()));
        assert!(text.contains(&*models.to_string_lossy()), "the default config names a model");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("default.toml");
        std::fs::write(&p, text).unwrap();
        let cfg = load(&p).unwrap();
        assert_eq!(cfg.fleet.listen, vec!["tcp/127.0.0.1:7447".to_string()]);
        assert!(!cfg.fleet.multicast_scouting);
    }

    #[test]
    fn landmarks_that_would_see_other_products_than_the_map_or_none_are_warned() {
        let root = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
        let text = std::fs::read_to_string(root.join("config/default.toml")).unwrap();
        let models = root.join("models/");
        let text = text.replace("model = \"models/", &format!("model = \"{}", models.display()));
        let mut cfg = parse(Path::new("default.toml"), &text).unwrap();
        assert_eq!(landmark_warnings(&cfg), [], "the shipped config");
        let at = |cfg: &Config, kind: &str| cfg.stages.iter().position(|s| s.kind == kind).unwrap();
        let (m, lc) = (at(&cfg, "mapping"), at(&cfg, "loop-closure"));
        cfg.stages[m].config.insert("names".into(), "perceived".into());
        let w = landmark_warnings(&cfg);
        assert_eq!(w.len(), 1, "{w:?}");
        assert_eq!(w[0].key, format!("stages[{lc}].config.landmarks.names"));
        assert!(w[0].message.contains("reads \"perceived\""), "{}", w[0].message);
        // both perceived, but nothing perceives
        let lm = cfg.stages[lc].config.get_mut("landmarks").and_then(|v| v.as_table_mut()).unwrap();
        lm.insert("names".into(), "perceived".into());
        let w = landmark_warnings(&cfg);
        assert!(w.len() == 1 && w[0].message.contains("no perception stage"), "{w:?}");
        // no captures at all
        let c = at(&cfg, "capture-trigger");
        cfg.stages[c].enabled = false;
        let w = warnings(&cfg);
        assert!(w.iter().any(|p| p.message.contains("no capture-trigger stage")), "{w:?}");
    }

    #[test]
    fn every_problem_is_listed_with_its_key() {
        let text = r#"
            [daemon]
            store = "a/b"
            colour = "red"
            [bus]
            imu_buffer = 0
            [recorder]
            chunk_bytes = "big"
            flush_interval = -5
            [fleet]
            listen = ["localhost"]
            [wat]
            x = 1
            [[stages]]
            name = "x"
            kind = "nope"
        "#;
        let err = parse(Path::new("bad.toml"), text).unwrap_err();
        let ConfigError::Invalid { problems, .. } = &err else { panic!("{err}") };
        let keys: Vec<_> = problems.iter().map(|p| p.key.as_str()).collect();
        for k in [
            "wat",
            "daemon.colour",
            "daemon.store",
            "recorder.chunk_bytes",
            "recorder.flush_interval",
            "bus.imu_buffer",
            "fleet.listen[0]",
            "stages[0].kind",
        ] {
            assert!(keys.contains(&k), "{k} missing from {keys:?}");
        }
        let text = err.to_string();
        assert!(text.contains("bad.toml"), "{text}");
        assert!(text.contains("colour"), "{text}");
    }

    #[test]
    fn rate_parses() {
        assert_eq!("max".parse::<Rate>().unwrap(), Rate::Max);
        assert_eq!("2.5".parse::<Rate>().unwrap(), Rate::Factor(2.5));
        for bad in ["0", "-1", "1e-300", "1e300", "inf", "NaN", "fast"] {
            assert!(bad.parse::<Rate>().is_err(), "{bad}");
        }
    }
}
