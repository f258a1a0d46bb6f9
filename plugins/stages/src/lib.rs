//! The stages room: the stage kinds a daemon can host (`[[stages]] kind = ...`), the config
//! section that names one ([`StageSection`]), and `piggyback-stage`, the executable a supervisor
//! runs a stage process from (`src/bin/piggyback-stage.rs`, [`process_main`]).
//!
//! One table ([`KINDS`]): name, what it does, how to read its table into its typed settings
//! ([`StageSpec`]: every host builds a stage from it, and [`StageSpec::check`] checks it
//! *without side effects* — no model is loaded, no file written: `config check` and `run`'s
//! start-up validation call only [`check`]). A built-in stage runs the same whether
//! `mode = "thread"` or `mode = "process"` (see `piggyback_sdk::runner`); kind `external` is a
//! third-party executable the supervisor starts (`command`, `args`), speaking the same bus.
//!
//! The crate sits between the stages and the daemon: it links the stage crates and the SDK,
//! and none of the daemon, its sources, the fleet or the tools, so a stage process maps only
//! what a stage runs.

use std::io::Read;
use std::path::{Path, PathBuf};

use piggyback_sdk::probe::ProbeStage;
use piggyback_sdk::runner::Mode;
use piggyback_sdk::{BoxError, Stage};
use serde::{Deserialize, Serialize};

/// One `[[stages]]` entry of a daemon config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSection {
    /// Unique name (bus node, logs, status).
    pub name: String,
    /// Which stage implementation: see `piggyback stage --list`.
    pub kind: String,
    #[serde(default = "default_mode")]
    pub mode: Mode,
    #[serde(default = "default_true")]
    pub enabled: bool,
    /// The stage's own settings.
    #[serde(default)]
    pub config: toml::Table,
    /// `kind = "external"`: the executable (relative to the working directory) ...
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<PathBuf>,
    /// ... and its arguments. It reads the `piggyback_sdk::runner::env` variables.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub args: Vec<String>,
}

fn default_mode() -> Mode {
    Mode::Process
}

fn default_true() -> bool {
    true
}

/// The sources this build of the stages came from (`build.rs`: the stage crates, the SDK, the
/// schemas, `Cargo.lock`, the features and the profile). `piggyback-stage --source-id` prints
/// it, so a supervisor can tell a stage executable built from the same sources as itself from
/// one left by an older build.
pub const SOURCE_ID: &str = env!("PIGGYBACK_SOURCE_ID");

/// The stage executable's file name, beside the daemon's (`src/bin/piggyback-stage.rs`).
pub const STAGE_EXE: &str = "piggyback-stage";

/// Logs to stderr, JSON or text, filtered by `RUST_LOG` (else `default_filter`): the daemon,
/// its tools and its stage processes alike.
pub fn init_logging(json: bool, default_filter: &str) {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default_filter));
    let b = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = if json { b.json().try_init() } else { b.try_init() };
}

/// Reads a kind's config table into its typed settings.
type ParseFn = fn(&toml::Table) -> Result<StageSpec, BoxError>;

/// A built-in stage: its kind with its typed settings. The one way every host builds a stage
/// ([`StageSpec::build`]): the daemon's runner and `piggyback-stage` from a config table
/// ([`StageSpec::from_toml`]), `replay` from the config with its [`Tune`] applied to the typed
/// settings ([`StageSpec::tune`]), and `eval` from the typed settings of its rows
/// ([`pipeline`]).
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)]
pub enum StageSpec {
    /// `probe`: where to write its report.
    Probe(Option<PathBuf>),
    Odometry(piggyback_rae_odometry::config::OdometryConfig),
    LoopClosure(piggyback_loop_closure::LoopClosureConfig),
    Capture(piggyback_capture_trigger::CaptureConfig),
    Perception(piggyback_mapping::perceive::PerceptionConfig),
    Mapping(piggyback_mapping::config::MappingConfig),
    StoreMap(piggyback_store_map::stage::StoreMapConfig),
}

impl StageSpec {
    /// The kind `kind_name`'s settings from its config table.
    pub fn from_toml(kind_name: &str, cfg: &toml::Table) -> Result<Self, BoxError> {
        let k = kind(kind_name).ok_or_else(|| format!("unknown stage kind {kind_name:?}"))?;
        let parse = k.parse.ok_or_else(|| {
            format!("stage kind {kind_name:?} is an external executable; the supervisor starts it")
        })?;
        parse(cfg)
    }

    /// The kind's name (as in [`KINDS`]).
    pub fn kind(&self) -> &'static str {
        match self {
            StageSpec::Probe(_) => PROBE,
            StageSpec::Odometry(_) => ODOMETRY,
            StageSpec::LoopClosure(_) => LOOP_CLOSURE,
            StageSpec::Capture(_) => CAPTURE_TRIGGER,
            StageSpec::Perception(_) => PERCEPTION,
            StageSpec::Mapping(_) => MAPPING,
            StageSpec::StoreMap(_) => STORE_MAP,
        }
    }

    /// What `config check` checks beyond the types and ranges the table's reading checked,
    /// without building the stage (no model loaded, no file written): the odometry's settings
    /// together, and that the files named (a model, a catalog, the aisles) are there and read.
    pub fn check(&self) -> Result<(), BoxError> {
        match self {
            StageSpec::Odometry(c) => {
                c.validate()?;
                if let Some(m) = &c.model {
                    check_onnx(m)?;
                }
            }
            StageSpec::Perception(c) => {
                if let Some(d) = &c.depth_anything
                    && c.depth == piggyback_mapping::perceive::AskDepth::DepthAnything
                {
                    check_onnx(&d.model)?;
                }
            }
            StageSpec::StoreMap(c) => {
                // read (not kept), so a bad file is named here as at the stage's start
                if !c.catalog.as_os_str().is_empty() {
                    piggyback_store_map::catalog::Catalog::from_csv(&c.catalog)?;
                }
                if !c.aisles.as_os_str().is_empty() {
                    piggyback_store_map::aisles::Aisles::from_csv(&c.aisles)?;
                }
            }
            StageSpec::Probe(_)
            | StageSpec::LoopClosure(_)
            | StageSpec::Capture(_)
            | StageSpec::Mapping(_) => {}
        }
        Ok(())
    }

    /// The IMU rate the stage asks of a live source (which resamples onto it, as the replay
    /// engine does from the built stage's `Inputs::imu_rate_hz`), known without building it.
    pub fn imu_rate_hz(&self) -> Option<f64> {
        match self {
            StageSpec::Odometry(c) => Some(c.preprocess.orientation.sample_rate_hz),
            _ => None,
        }
    }

    /// The host's changes (see [`Tune`]), on the typed settings.
    pub fn tune(&mut self, tune: &Tune) {
        match self {
            StageSpec::Odometry(c) => {
                if let Some(k) = tune.ensemble_k {
                    c.ensemble = piggyback_rae_odometry::rae::EnsembleConfig {
                        k: Some(k),
                        angles_deg: None,
                        ..c.ensemble.clone()
                    };
                }
            }
            StageSpec::Capture(c) => {
                if let Some(p) = &tune.pictures {
                    c.dir.clone_from(p);
                }
            }
            StageSpec::Perception(c) => {
                if let Some(p) = &tune.pictures {
                    if let Some(d) = c.depth_anything.as_mut() {
                        d.images_dir.clone_from(p);
                    }
                    if let Some(k) = c.captioner.as_mut() {
                        k.images_dir.clone_from(p);
                    }
                }
            }
            StageSpec::Probe(_)
            | StageSpec::LoopClosure(_)
            | StageSpec::Mapping(_)
            | StageSpec::StoreMap(_) => {}
        }
    }

    /// The stage. Relative paths (models, folders) are relative to the working directory, like
    /// every path of the config.
    pub fn build(self) -> Result<Box<dyn Stage>, BoxError> {
        Ok(match self {
            StageSpec::Probe(report) => Box::new(ProbeStage::new(report)),
            StageSpec::Odometry(c) => {
                Box::new(piggyback_rae_odometry::stage::OdometryStage::new(c)?)
            }
            StageSpec::LoopClosure(c) => {
                Box::new(piggyback_loop_closure::stage::LoopClosureStage::new(c)?)
            }
            StageSpec::Capture(c) => Box::new(piggyback_capture_trigger::CaptureStage::new(c)?),
            StageSpec::Perception(c) => {
                Box::new(piggyback_mapping::perceive::PerceptionStage::new(c)?)
            }
            StageSpec::Mapping(c) => Box::new(piggyback_mapping::stage::MappingStage::new(c)?),
            StageSpec::StoreMap(c) => Box::new(piggyback_store_map::stage::StoreMapStage::new(c)?),
        })
    }
}

/// A stage with its name, as the replay engine takes them.
pub type NamedStage = (String, Box<dyn Stage>);

/// The stages `specs` (name, typed settings), built in the given order; the first that cannot
/// be built names itself. What an offline host hands the replay engine
/// (`piggyback_sdk::replay::Pipeline`): `replay` through [`replay_pipeline`], `eval` with its
/// rows' settings.
pub fn pipeline(
    specs: impl IntoIterator<Item = (String, StageSpec)>,
) -> Result<Vec<NamedStage>, StageBuildError> {
    specs
        .into_iter()
        .map(|(name, spec)| match spec.build() {
            Ok(stage) => Ok((name, stage)),
            Err(source) => Err(StageBuildError { stage: name, source }),
        })
        .collect()
}

/// What a host changes of a stage's configured settings, on the stage's own typed config (never
/// by editing its TOML by key name): `replay --ensemble K`, and the folder replay's pictures go
/// to (the capture trigger stores there; the perception stage's captioner and depth model read
/// there).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tune {
    /// The odometry's ensemble: K uniform angles (its function and floor kept).
    pub ensemble_k: Option<usize>,
    /// The captured pictures' folder.
    pub pictures: Option<std::path::PathBuf>,
}

/// One stage kind.
pub struct Kind {
    pub name: &'static str,
    pub about: &'static str,
    /// Reads its config table into its typed settings (`None`: not built in process — an
    /// external executable). What `config check` checks beyond that is
    /// [`StageSpec::check`]'s.
    parse: Option<ParseFn>,
    /// Only meaningful on the live bus (the replay engine skips it).
    pub live_only: bool,
}

/// The kind of third-party stage executables.
pub const EXTERNAL: &str = "external";

/// The bus probe's kind.
pub const PROBE: &str = "probe";

/// The odometry's kind.
pub const ODOMETRY: &str = "rae-odometry";

/// The mapping stage's kind.
pub const MAPPING: &str = "mapping";

/// The store map's kind.
pub const STORE_MAP: &str = "store-map";

/// The loop-closure kind (`replay --no-loop-closure` leaves it out).
pub const LOOP_CLOSURE: &str = "loop-closure";

/// The perception kind (`replay` points its providers at the pictures in the output folder).
pub const PERCEPTION: &str = "perception";

/// The capture-trigger kind (`replay` points its image store into the output folder).
pub const CAPTURE_TRIGGER: &str = "capture-trigger";

/// Every kind.
pub const KINDS: &[Kind] = &[
    Kind {
        name: PROBE,
        about: "checks bus delivery (IMU order, zero-copy frames) and writes a JSON report (live only)",
        parse: Some(|t| Ok(StageSpec::Probe(probe_config(t)?.report))),
        live_only: true,
    },
    Kind {
        name: ODOMETRY,
        about: "VQF + HACF + velocity network with the rotation-augmented ensemble (or the constant-speed baseline) + Kalman filter: velocity and pose",
        parse: Some(|t| {
            Ok(StageSpec::Odometry(piggyback_rae_odometry::config::OdometryConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: LOOP_CLOSURE,
        about: "refines each run that ends back on the dock (the paper's MLP, or a pose graph): the refined trajectory in frame map",
        parse: Some(|t| {
            Ok(StageSpec::LoopClosure(piggyback_loop_closure::LoopClosureConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: CAPTURE_TRIGGER,
        about: "keeps one camera frame every metre and quarter turn of estimated motion: stores it content-addressed under the run's folder and publishes a capture",
        parse: Some(|t| {
            Ok(StageSpec::Capture(piggyback_capture_trigger::CaptureConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: PERCEPTION,
        about: "asks a captioner (a multimodal LLM) and a depth model about each capture: their answers on the bus, keyed by the capture",
        parse: Some(|t| {
            Ok(StageSpec::Perception(piggyback_mapping::perceive::PerceptionConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: MAPPING,
        about: "names and depth of each capture (recorded, or the perception stage's answers), back-projected by the capture's pose and clustered per name: the run's object map (live, then loop-closed)",
        parse: Some(|t| {
            Ok(StageSpec::Mapping(piggyback_mapping::config::MappingConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: STORE_MAP,
        about: "aligns each run's loop-closed map to its store's map by the products, fuses it and reports what changed (confirmed, moved, missing, new); keeps the store map in redb",
        parse: Some(|t| {
            Ok(StageSpec::StoreMap(piggyback_store_map::stage::StoreMapConfig::from_toml(t)?))
        }),
        live_only: false,
    },
    Kind {
        name: EXTERNAL,
        about: "a third-party stage executable on the SDK (`command`, `args`), started by the supervisor",
        parse: None,
        live_only: false,
    },
];

/// The kind named `name`.
pub fn kind(name: &str) -> Option<&'static Kind> {
    KINDS.iter().find(|k| k.name == name)
}

/// A model path names a readable file that starts like an ONNX `ModelProto` (field 1,
/// `ir_version`, a varint: byte 0x08). The model itself is loaded only when the stage starts.
pub fn check_onnx(path: &Path) -> Result<(), BoxError> {
    let mut head = [0u8; 1];
    let mut f = std::fs::File::open(path).map_err(|e| {
        format!(
            "model = {:?}: cannot open it ({e}); paths are relative to the working directory",
            path.display().to_string()
        )
    })?;
    f.read_exact(&mut head)
        .map_err(|_| format!("model = {:?}: the file is empty", path.display().to_string()))?;
    if head[0] != 0x08 {
        return Err(format!(
            "model = {:?}: not an ONNX model (it does not start with an ONNX ModelProto header)",
            path.display().to_string()
        )
        .into());
    }
    Ok(())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProbeConfig {
    /// Where to write the report (JSON) at each run end and at stop.
    report: Option<PathBuf>,
}

fn probe_config(cfg: &toml::Table) -> Result<ProbeConfig, BoxError> {
    Ok(ProbeConfig::deserialize(toml::Value::Table(cfg.clone()))
        .map_err(|e| e.message().to_string())?)
}

/// The one entry point of a built-in stage run as its own process, behind both `piggyback stage
/// NAME` and `piggyback-stage NAME`: the stage `name` (else [`env::NAME`]) of the daemon config
/// `config` (else [`env::CONFIG`]), built by its kind and run by the SDK's
/// [`runner::launch_main`] with its exit statuses (those of a third-party stage). An error only
/// when neither names the stage or the config (run by hand); a config that names no such stage,
/// or a kind this build does not have, parks the stage with the reason, as any bad config does.
///
/// [`env::NAME`]: piggyback_sdk::runner::env::NAME
/// [`env::CONFIG`]: piggyback_sdk::runner::env::CONFIG
/// [`runner::launch_main`]: piggyback_sdk::runner::launch_main
pub fn process_main(name: Option<String>, config: Option<PathBuf>) -> anyhow::Result<i32> {
    use anyhow::Context;
    use piggyback_sdk::runner::{self, Launch, env};
    let name = name
        .or_else(|| std::env::var(env::NAME).ok())
        .context("give the stage name (or --list)")?;
    let path = config
        .or_else(|| std::env::var_os(env::CONFIG).map(PathBuf::from))
        .context("give --config FILE")?;
    let launch = Launch::from_config(&name, &path, Mode::Process).map(|mut l| {
        l.options.history = std::env::var_os(env::HISTORY).map(PathBuf::from);
        l
    });
    let kind = launch.as_ref().ok().map(|l| l.kind.clone());
    Ok(runner::launch_main(launch, |table| match kind {
        Some(k) => build(&k, table),
        None => Err("the stage's launch failed".into()),
    }))
}

/// The stages of a config an offline host runs (`piggyback replay`), built with the host's
/// changes `tune`, in config order; and the enabled ones it leaves out, each with why: a stage
/// that checks the live bus only, an external executable, the loop closure without
/// `loop_closure`. The live host runs every enabled stage (the supervisor, thread or process).
pub fn replay_pipeline(
    sections: &[StageSection],
    tune: &Tune,
    loop_closure: bool,
) -> Result<ReplayPipeline, StageBuildError> {
    let mut p = ReplayPipeline::default();
    let mut specs = Vec::new();
    for s in sections.iter().filter(|s| s.enabled) {
        let why = match kind(&s.kind) {
            None => Some(format!("unknown stage kind {:?}", s.kind)),
            Some(_) if s.kind == LOOP_CLOSURE && !loop_closure => Some("--no-loop-closure".into()),
            Some(k) if k.live_only => Some("checks the live bus only".into()),
            Some(k) if k.parse.is_none() => {
                Some("an external executable: it runs live only".into())
            }
            Some(_) => None,
        };
        if let Some(why) = why {
            p.not_run.push((s.name.clone(), why));
            continue;
        }
        let mut spec = StageSpec::from_toml(&s.kind, &s.config)
            .map_err(|source| StageBuildError { stage: s.name.clone(), source })?;
        spec.tune(tune);
        specs.push((s.name.clone(), spec));
        p.kinds.push(s.kind.clone());
    }
    p.stages = pipeline(specs)?;
    Ok(p)
}

/// What [`replay_pipeline`] builds.
#[derive(Default)]
pub struct ReplayPipeline {
    /// Name and stage, in config order.
    pub stages: Vec<NamedStage>,
    /// Each stage's kind.
    pub kinds: Vec<String>,
    /// The enabled stages left out: name, why.
    pub not_run: Vec<(String, String)>,
}

/// A configured stage that could not be built (its config, a model that does not load).
#[derive(Debug)]
pub struct StageBuildError {
    pub stage: String,
    pub source: BoxError,
}

impl std::fmt::Display for StageBuildError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stage {:?}: cannot build the stage", self.stage)
    }
}

impl std::error::Error for StageBuildError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(self.source.as_ref())
    }
}

/// Checks a stage's config without building it.
pub fn check(kind_name: &str, cfg: &toml::Table) -> Result<(), BoxError> {
    let k = kind(kind_name).ok_or_else(|| format!("unknown stage kind {kind_name:?}"))?;
    match k.parse {
        Some(parse) => parse(cfg)?.check(),
        // an external executable's settings are its own
        None => Ok(()),
    }
}

/// Builds a built-in stage of `kind` from its config table.
pub fn build(kind_name: &str, cfg: &toml::Table) -> Result<Box<dyn Stage>, BoxError> {
    build_tuned(kind_name, cfg, &Tune::default())
}

/// [`build`], with the host's changes to its typed config.
pub fn build_tuned(
    kind_name: &str,
    cfg: &toml::Table,
    tune: &Tune,
) -> Result<Box<dyn Stage>, BoxError> {
    let mut spec = StageSpec::from_toml(kind_name, cfg)?;
    spec.tune(tune);
    spec.build()
}

/// The IMU rate the configured stages need (the odometry's
/// `preprocess.orientation.sample_rate_hz`), which every live source resamples onto, as the
/// replay engine does from the stages' declared [`piggyback_sdk::Inputs::imu_rate_hz`].
/// `None` when no enabled stage names one (or its config does not parse: `config check` has
/// refused that already).
pub fn imu_rate_hz(stages: &[StageSection]) -> Option<f64> {
    stages
        .iter()
        .filter(|s| s.enabled)
        .find_map(|s| StageSpec::from_toml(&s.kind, &s.config).ok()?.imu_rate_hz())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn section(name: &str, kind: &str, config: &str) -> StageSection {
        StageSection {
            name: name.into(),
            kind: kind.into(),
            mode: Mode::Thread,
            enabled: true,
            config: config.parse().unwrap(),
            command: None,
            args: Vec::new(),
        }
    }

    /// The offline host runs what it can, in config order, and says why it leaves out the rest.
    #[test]
    fn the_replay_pipeline_runs_what_an_offline_host_can_and_says_why_not_the_rest() {
        let mut off = section("off", "probe", "");
        off.enabled = false;
        let sections = [
            section("probe", "probe", ""),
            section("odometry", "rae-odometry", "method = \"baseline\""),
            section("ext", EXTERNAL, ""),
            section("loop-closure", LOOP_CLOSURE, ""),
            off,
        ];
        let p = replay_pipeline(&sections, &Tune::default(), true).unwrap();
        let names: Vec<&str> = p.stages.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["odometry", "loop-closure"]);
        assert_eq!(p.kinds, ["rae-odometry", LOOP_CLOSURE]);
        assert_eq!(
            p.not_run,
            [
                ("probe".to_string(), "checks the live bus only".to_string()),
                ("ext".to_string(), "an external executable: it runs live only".to_string()),
            ]
        );
        let p = replay_pipeline(&sections, &Tune::default(), false).unwrap();
        assert_eq!(p.kinds, ["rae-odometry"]);
        assert!(p.not_run.contains(&("loop-closure".into(), "--no-loop-closure".into())));
    }

    /// Every built-in kind reads its table into the typed settings of that kind, and a host's
    /// changes land on those settings, never on the TOML.
    #[test]
    fn a_kind_reads_its_table_into_its_typed_settings_which_the_host_tunes() {
        for k in KINDS {
            // the one kind with nothing to do by default: asked for depth (its model is
            // loaded only when the stage is built)
            let table = if k.name == PERCEPTION {
                "depth = \"depth-anything\"\n[depth_anything]\nmodel = \"depth.onnx\""
                    .parse()
                    .unwrap()
            } else {
                toml::Table::new()
            };
            let spec = StageSpec::from_toml(k.name, &table);
            match spec {
                Ok(spec) => assert_eq!(spec.kind(), k.name),
                Err(e) if k.name == EXTERNAL => {
                    assert!(e.to_string().contains("external executable"), "{e}")
                }
                Err(e) => panic!("{}: {e}", k.name),
            }
        }
        let tune = Tune { ensemble_k: Some(3), pictures: Some("out/pictures".into()) };
        let mut capture = StageSpec::from_toml(CAPTURE_TRIGGER, &toml::Table::new()).unwrap();
        capture.tune(&tune);
        let StageSpec::Capture(c) = capture else { panic!("not the capture trigger") };
        assert_eq!(c.dir, Path::new("out/pictures"));
        let mut odometry =
            StageSpec::from_toml(ODOMETRY, &"method = \"baseline\"".parse().unwrap()).unwrap();
        odometry.tune(&tune);
        let StageSpec::Odometry(o) = odometry else { panic!("not the odometry") };
        assert_eq!((o.ensemble.k, o.ensemble.angles_deg), (Some(3), None));
    }

    /// The store map's catalog and aisles files are read by the check, so `config check`
    /// names a bad one as the stage's start would.
    #[test]
    fn the_store_maps_check_reads_its_catalog_and_aisles() {
        for key in ["catalog", "aisles"] {
            let t: toml::Table = format!("{key} = \"no-such-{key}.csv\"").parse().unwrap();
            let e = check(STORE_MAP, &t).unwrap_err().to_string();
            assert!(e.contains(&format!("no-such-{key}.csv")), "{e}");
        }
        assert!(check(STORE_MAP, &toml::Table::new()).is_ok());
    }

    /// A stage that cannot be built names itself, with its own error as the cause.
    #[test]
    fn a_stage_that_cannot_be_built_is_named_with_its_cause() {
        let bad =
            [section("odometry", "rae-odometry", "method = \"rae\"\nmodel = \"no-such.onnx\"")];
        let e = replay_pipeline(&bad, &Tune::default(), true).err().expect("an error");
        assert_eq!(e.stage, "odometry");
        let chain = piggyback_sdk::error_chain(&e);
        assert!(chain.starts_with("stage \"odometry\": cannot build the stage: "), "{chain}");
        assert!(chain.contains("no-such.onnx"), "{chain}");
    }
}
