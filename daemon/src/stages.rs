//! The stage kinds the daemon can host (`[[stages]] kind = ...`).
//!
//! One table: name, what it does, how to check its config *without side effects* (no model is
//! loaded, no file written: `config check` and `run`'s start-up validation call only this),
//! how to build it. A built-in stage runs the same whether `mode = "thread"` or
//! `mode = "process"` (see `piggyback_sdk::runner`); kind `external` is a third-party
//! executable the supervisor starts (`command`, `args`), speaking the same bus.

use std::io::Read;
use std::path::{Path, PathBuf};

use piggyback_sdk::probe::ProbeStage;
use piggyback_sdk::{BoxError, Stage};
use serde::Deserialize;

/// Builds a stage from its config table.
type BuildFn = fn(&toml::Table, &Tune) -> Result<Box<dyn Stage>, BoxError>;

/// What a host changes of a stage's configured settings, on the stage's own typed config (never
/// by editing its TOML by key name): `replay --ensemble K`, and the folder replay's pictures go
/// to (the capture trigger stores there; the mapping's captioner and depth model read there).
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
    /// Checks the config table (types, ranges, that files exist) without building the stage.
    check: fn(&toml::Table) -> Result<(), BoxError>,
    /// Builds it (`None`: not built in process — an external executable).
    build: Option<BuildFn>,
    /// Only meaningful on the live bus (the replay engine skips it).
    pub live_only: bool,
    /// The IMU rate the stage's config asks of a live source (which resamples onto it, as the
    /// replay engine does from the built stage's `Inputs::imu_rate_hz`), read without building
    /// the stage (no model is loaded).
    imu_rate_hz: fn(&toml::Table) -> Option<f64>,
}

fn no_rate(_: &toml::Table) -> Option<f64> {
    None
}

/// The kind of third-party stage executables.
pub const EXTERNAL: &str = "external";

/// The loop-closure kind (`replay --no-loop-closure` leaves it out).
pub const LOOP_CLOSURE: &str = "loop-closure";

/// The capture-trigger kind (`replay` points its image store into the output folder).
pub const CAPTURE_TRIGGER: &str = "capture-trigger";

/// Every kind.
pub const KINDS: &[Kind] = &[
    Kind {
        name: "probe",
        about: "checks bus delivery (IMU order, zero-copy frames) and writes a JSON report (live only)",
        check: |t| probe_config(t).map(|_| ()),
        build: Some(build_probe),
        live_only: true,
        imu_rate_hz: no_rate,
    },
    Kind {
        name: "rae-odometry",
        about: "VQF + HACF + velocity network with the rotation-augmented ensemble (or the constant-speed baseline) + Kalman filter: velocity and pose",
        check: check_odometry,
        build: Some(build_odometry),
        live_only: false,
        imu_rate_hz: |t| {
            piggyback_rae_odometry::config::OdometryConfig::from_toml(t)
                .ok()
                .map(|c| c.preprocess.orientation.sample_rate_hz)
        },
    },
    Kind {
        name: LOOP_CLOSURE,
        about: "refines each run that ends back on the dock (the paper's MLP, or a pose graph): the refined trajectory in frame map",
        check: |t| {
            piggyback_loop_closure::LoopClosureConfig::from_toml(t)?;
            Ok(())
        },
        build: Some(|t, _| {
            Ok(Box::new(piggyback_loop_closure::stage::LoopClosureStage::from_toml(t)?))
        }),
        live_only: false,
        imu_rate_hz: no_rate,
    },
    Kind {
        name: CAPTURE_TRIGGER,
        about: "keeps one camera frame every metre and quarter turn of estimated motion: stores it content-addressed under the run's folder and publishes a capture",
        check: |t| {
            piggyback_capture_trigger::CaptureConfig::from_toml(t)?;
            Ok(())
        },
        build: Some(|t, tune| {
            let mut c = piggyback_capture_trigger::CaptureConfig::from_toml(t)?;
            if let Some(p) = &tune.pictures {
                c.dir.clone_from(p);
            }
            Ok(Box::new(piggyback_capture_trigger::CaptureStage::new(c)?))
        }),
        live_only: false,
        imu_rate_hz: no_rate,
    },
    Kind {
        name: "mapping",
        about: "names and depth of each capture, back-projected by the capture's pose and clustered per name: the run's object map (live, then loop-closed)",
        check: |t| {
            let c = piggyback_mapping::config::MappingConfig::from_toml(t)?;
            if let Some(d) = &c.depth_anything
                && c.depth == piggyback_mapping::config::DepthFrom::DepthAnything
            {
                check_onnx(&d.model)?;
            }
            Ok(())
        },
        build: Some(|t, tune| {
            let mut c = piggyback_mapping::config::MappingConfig::from_toml(t)?;
            if let Some(p) = &tune.pictures {
                if let Some(d) = c.depth_anything.as_mut() {
                    d.images_dir.clone_from(p);
                }
                if let Some(k) = c.captioner.as_mut() {
                    k.images_dir.clone_from(p);
                }
            }
            Ok(Box::new(piggyback_mapping::stage::MappingStage::new(c)?))
        }),
        live_only: false,
        imu_rate_hz: no_rate,
    },
    Kind {
        name: EXTERNAL,
        about: "a third-party stage executable on the SDK (`command`, `args`), started by the supervisor",
        check: |_| Ok(()),
        build: None,
        live_only: false,
        imu_rate_hz: no_rate,
    },
];

/// The kind named `name`.
pub fn kind(name: &str) -> Option<&'static Kind> {
    KINDS.iter().find(|k| k.name == name)
}

fn check_odometry(cfg: &toml::Table) -> Result<(), BoxError> {
    let c = piggyback_rae_odometry::config::OdometryConfig::from_toml(cfg)?;
    c.validate()?;
    if let Some(m) = &c.model {
        check_onnx(m)?;
    }
    Ok(())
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

fn build_odometry(cfg: &toml::Table, tune: &Tune) -> Result<Box<dyn Stage>, BoxError> {
    // Relative model paths are relative to the working directory, like every path of the config.
    let mut c = piggyback_rae_odometry::config::OdometryConfig::from_toml(cfg)?;
    if let Some(k) = tune.ensemble_k {
        c.ensemble = piggyback_rae_odometry::rae::EnsembleConfig {
            k: Some(k),
            angles_deg: None,
            ..c.ensemble
        };
    }
    Ok(Box::new(piggyback_rae_odometry::stage::OdometryStage::new(c)?))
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

fn build_probe(cfg: &toml::Table, _: &Tune) -> Result<Box<dyn Stage>, BoxError> {
    Ok(Box::new(ProbeStage::new(probe_config(cfg)?.report)))
}

/// The one entry point of a built-in stage run as its own process, behind both `piggyback stage
/// NAME` and the lean `piggyback-stage NAME` the supervisor starts: the stage `name` (else
/// [`env::NAME`]) of the daemon config `config` (else [`env::CONFIG`]), run by the SDK's
/// [`runner::launch_main`] with its exit statuses (those of a third-party stage). An error only
/// when neither names the stage or the config (run by hand); a config that names no such stage
/// parks the stage with the reason, as any bad config does.
///
/// [`env::NAME`]: piggyback_sdk::runner::env::NAME
/// [`env::CONFIG`]: piggyback_sdk::runner::env::CONFIG
/// [`runner::launch_main`]: piggyback_sdk::runner::launch_main
pub fn process_main(name: Option<String>, config: Option<PathBuf>) -> anyhow::Result<i32> {
    use anyhow::Context;
    use piggyback_sdk::runner::{self, Launch, Mode, env};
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
    // the kind, from the same config; why not, when it cannot say (the stage parks with it)
    let kind = crate::config::load(&path).map_err(|e| format!("{e:#}")).and_then(|cfg| {
        cfg.stages
            .into_iter()
            .find(|s| s.name == name)
            .map(|s| s.kind)
            .ok_or_else(|| format!("{}: no [[stages]] named {name:?}", path.display()))
    });
    Ok(runner::launch_main(launch, |table| match &kind {
        Ok(k) => build(k, table),
        Err(why) => Err(why.clone().into()),
    }))
}

/// Checks a stage's config without building it.
pub fn check(kind_name: &str, cfg: &toml::Table) -> Result<(), BoxError> {
    let k = kind(kind_name).ok_or_else(|| format!("unknown stage kind {kind_name:?}"))?;
    (k.check)(cfg)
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
    let k = kind(kind_name).ok_or_else(|| format!("unknown stage kind {kind_name:?}"))?;
    let b = k.build.ok_or_else(|| {
        format!("stage kind {kind_name:?} is an external executable; the supervisor starts it")
    })?;
    b(cfg, tune)
}

/// The IMU rate the configured stages need (the odometry's
/// `preprocess.orientation.sample_rate_hz`), which every live source resamples onto, as the
/// replay engine does from the stages' declared [`piggyback_sdk::Inputs::imu_rate_hz`].
/// `None` when no enabled stage names one (or its config does not parse: `config check` has
/// refused that already).
pub fn imu_rate_hz(stages: &[crate::config::StageSection]) -> Option<f64> {
    stages
        .iter()
        .filter(|s| s.enabled)
        .find_map(|s| kind(&s.kind).and_then(|k| (k.imu_rate_hz)(&s.config)))
}
