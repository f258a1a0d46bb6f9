//! # piggyback-stage-example — the template for a third-party stage
//!
//! A stage written on the SDK ([`piggyback_sdk`]) and the schemas ([`piggyback_proto`])
//! alone, with no daemon code: copy this crate to start your own. It shows the whole contract:
//!
//! * a [`Stage`] that declares its inputs (here the odometry's [`names::POSE`] stream), its
//!   own output stream ([`SPEED`], a [`Stream`] defined here, not in `piggyback-proto`: the
//!   daemon's recorder and fleet bridge route what a stage declares), and a tick period;
//! * its configuration, the `[stages.config]` table of the daemon config, parsed with serde
//!   (`deny_unknown_fields`) and checked, every error naming its key ([`build`]);
//! * an executable (`src/main.rs`) that the daemon's supervisor starts as its own process
//!   (`[[stages]] kind = "external"`): logs, then [`piggyback_sdk::runner::stage_main`];
//! * tests that drive the same stage in process under the SDK's replay engine
//!   ([`piggyback_sdk::replay::Pipeline`]), with the same clock and ticks as live.
//!
//! The stage, `speedometer`: it keeps the poses of the current window and, at each tick of the
//! run clock (every `window_s`, on the grid of multiples of `window_s`), publishes the ground
//! speed along the path, a `piggyback.v1.Velocity2D` in `base_link` with `vx` the path length
//! over the window divided by the time it covers and `vy = 0`.
//!
//! ```
//! use piggyback_sdk::input::Input;
//! use piggyback_sdk::replay::{Pipeline, RunSpec};
//! use piggyback_proto::{names, pb};
//! use piggyback_stage_example::{SPEED, SpeedometerConfig, SpeedometerStage};
//! use prost::Message;
//!
//! // A robot driving at 0.5 m/s along x, a pose every 100 ms for 3 s.
//! let poses = (0..=30u64).map(|k| {
//!     let t_ns = 100_000_000 * k;
//!     let pose = pb::Pose2D { t_ns, x: 0.05 * k as f64, ..Default::default() };
//!     Input::Output { stream: &names::POSE, t_ns, seq: 0, data: pose.encode_to_vec() }
//! });
//! let stage = SpeedometerStage::new(SpeedometerConfig::default())?; // window_s = 1.0
//! let mut pipeline = Pipeline::new(vec![("speedometer".into(), Box::new(stage) as _)])?;
//! let out = pipeline.run_inputs(&RunSpec::new("doc"), poses)?;
//! let speeds: Vec<pb::Velocity2D> = out.decoded(&SPEED)?;
//! assert_eq!(speeds.iter().map(|v| v.t_ns).collect::<Vec<_>>(), [1_000_000_000, 2_000_000_000, 3_000_000_000]);
//! assert!(speeds.iter().all(|v| (v.vx - 0.5).abs() < 1e-9 && v.frame_id == "base_link"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::time::Duration;

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_sdk::{BoxError, Event, Inputs, OutputDecl, Outputs, Stage, StageError};
use prost::Message;
use serde::Deserialize;

/// The stage's name in logs and in the daemon's stage list.
pub const NAME: &str = "speedometer";

/// The stage's own output stream: the ground speed, once per window.
pub const SPEED: Stream = Stream {
    name: "speed",
    bus: "piggyback/example/speed",
    mcap: "/example/speed",
    fleet: Some("speed"),
    schema: "piggyback.v1.Velocity2D",
    // A `Velocity2D` is a few dozen bytes: a bounded stream's publisher keeps one fixed
    // shared-memory segment (`names::Size`).
    size: names::Size::Bounded(1024),
    // At most once a window (1 s by default; a shorter window publishes more often).
    rate_hz: 10,
};

/// The `[stages.config]` table of the stage.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeedometerConfig {
    /// The window and tick period, s: finite, > 0 (1 ns to 584 years).
    pub window_s: f64,
}

impl Default for SpeedometerConfig {
    fn default() -> Self {
        Self { window_s: 1.0 }
    }
}

impl SpeedometerConfig {
    /// From the stage's config table, checked.
    pub fn from_toml(table: &toml::Table) -> Result<Self, ConfigError> {
        let config = Self::deserialize(toml::Value::Table(table.clone())).map_err(|e| {
            // The key path of a type error is only in the multi-line `Display` (its `keys` are
            // private): one line of it, `invalid type: ..., expected f64 in `window_s``.
            ConfigError::Toml { message: e.to_string().trim_end().replace('\n', " ") }
        })?;
        config.window()?;
        Ok(config)
    }

    /// `window_s` as the tick period; an error naming the key when it is not a usable duration.
    pub fn window(&self) -> Result<Duration, ConfigError> {
        let bad = ConfigError::WindowS(self.window_s);
        if !(self.window_s.is_finite() && self.window_s > 0.0) {
            return Err(bad);
        }
        match Duration::try_from_secs_f64(self.window_s) {
            Ok(d) if d.as_nanos() >= 1 && u64::try_from(d.as_nanos()).is_ok() => Ok(d),
            _ => Err(bad),
        }
    }
}

/// Why the stage's configuration was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// Not a table of known keys of the right types (the message names the key).
    #[error("[stages.config] of {NAME}: {message}")]
    Toml { message: String },
    #[error("window_s = {0}: must be a finite number of seconds > 0 (1 ns to 584 years)")]
    WindowS(f64),
}

/// Why a pose was rejected (the stage goes on with the next one).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PoseError {
    #[error("pose at {t_ns} ns: not a piggyback.v1.Pose2D")]
    Decode {
        t_ns: u64,
        #[source]
        source: prost::DecodeError,
    },
    #[error("pose at {t_ns} ns: x = {x}, y = {y} is not finite")]
    NotFinite { t_ns: u64, x: f64, y: f64 },
    #[error("pose at {t_ns} ns: older than the previous pose at {previous_ns} ns")]
    Older { t_ns: u64, previous_ns: u64 },
}

/// One pose of the window: run-clock time, position in the odometry frame, m.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    t_ns: u64,
    x: f64,
    y: f64,
}

/// The speedometer (see the crate docs).
#[derive(Debug)]
pub struct SpeedometerStage {
    window: Duration,
    /// The last pose of the previous window (where this window's path starts), then the poses
    /// received since its tick.
    poses: Vec<Sample>,
    /// Whether a run is open: ticks between runs publish nothing.
    in_run: bool,
}

impl SpeedometerStage {
    /// A speedometer with `config`, checked.
    pub fn new(config: SpeedometerConfig) -> Result<Self, ConfigError> {
        Ok(Self { window: config.window()?, poses: Vec::new(), in_run: false })
    }

    fn pose(&mut self, t_ns: u64, data: &[u8]) -> Result<(), PoseError> {
        let pose = pb::Pose2D::decode(data).map_err(|source| PoseError::Decode { t_ns, source })?;
        let (x, y) = (pose.x, pose.y);
        if !(x.is_finite() && y.is_finite()) {
            return Err(PoseError::NotFinite { t_ns, x, y });
        }
        if let Some(previous) = self.poses.last()
            && t_ns < previous.t_ns
        {
            return Err(PoseError::Older { t_ns, previous_ns: previous.t_ns });
        }
        self.poses.push(Sample { t_ns, x, y });
        Ok(())
    }

    /// The ground speed over the window ending at `t_ns`, m/s; starts the next window.
    ///
    /// The path length is divided by the time the window's poses cover (from the last pose
    /// of the previous window to the newest), which is the window for a steady pose stream and
    /// less for the first window of a run, which rarely starts on the tick grid.
    fn speed(&mut self) -> f64 {
        let path_m: f64 =
            self.poses.windows(2).map(|w| (w[1].x - w[0].x).hypot(w[1].y - w[0].y)).sum();
        let covered_ns = match (self.poses.first(), self.poses.last()) {
            (Some(a), Some(b)) => b.t_ns - a.t_ns,
            _ => 0,
        };
        let last = self.poses.last().copied();
        self.poses.clear();
        self.poses.extend(last);
        if covered_ns == 0 { 0.0 } else { path_m / (covered_ns as f64 * 1e-9) }
    }
}

impl Stage for SpeedometerStage {
    fn inputs(&self) -> Inputs {
        Inputs { streams: vec![&names::POSE], ..Inputs::default() }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(&SPEED)]
    }

    fn tick(&self) -> Option<Duration> {
        Some(self.window)
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Output { stream, header, data } if stream.name == names::POSE.name => {
                self.pose(header.t_ns, data).map_err(StageError::sample)
            }
            Event::Tick { t_ns } if self.in_run => {
                let v = pb::Velocity2D {
                    t_ns: *t_ns,
                    vx: self.speed(),
                    vy: 0.0,
                    covariance: Vec::new(),
                    frame_id: "base_link".to_string(),
                };
                out.publish(&SPEED, *t_ns, &v)
            }
            Event::Run(run) => {
                // A window never spans two runs.
                self.poses.clear();
                self.in_run = !run.kind.is_end();
                tracing::debug!(run = run.run_id, kind = run.kind.as_str(), "window cleared");
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// The stage from its `[stages.config]` table: what [`piggyback_sdk::runner::stage_main`]
/// calls in the executable, and what a daemon's stage registry could call in process.
pub fn build(table: &toml::Table) -> Result<Box<dyn Stage>, BoxError> {
    let config = SpeedometerConfig::from_toml(table)?;
    Ok(Box::new(SpeedometerStage::new(config)?))
}
