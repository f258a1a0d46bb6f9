//! The replay engine: any pipeline of [`Stage`]s driven from a recording, in process, as fast
//! as the CPU allows — the same stages, the same sample validation ([`crate::input`]), the same
//! [`Driver`] (clock, ticks, error policy) as the live daemon, so `piggyback replay`, `eval`
//! and the tests run exactly what the daemon runs.
//!
//! Order of events, as live:
//!
//! 1. `Run(Started)` at the time of the first input (the run id is given: the daemon derives
//!    it from the same data);
//! 2. every input in log-time order ([`crate::input::read_inputs`]): an IMU sample or frame to
//!    each stage that reads it; a recorded stage-output message to each stage that reads that
//!    stream *unless a stage of this pipeline produces it* (then the recomputed one is used);
//!    what a stage publishes goes at once to the stages after it that read that stream;
//! 3. `Run(Ended)` (or `Aborted` when interrupted) at the time of the last input, after which
//!    each stage's `stop`.
//!
//! Every published message is captured with the name of the stage that published it.
//!
//! ```
//! use piggyback_sdk::probe::ProbeStage;
//! use piggyback_sdk::replay::{Pipeline, RunSpec};
//! use piggyback_sdk::input::Input;
//! use piggyback_proto::shm::ImuSample;
//! let mut p = Pipeline::new(vec![("probe".into(), Box::new(ProbeStage::new(None)) as _)])?;
//! let inputs = (0..3u64).map(|i| Input::Imu(ImuSample { t_ns: i * 20_000_000, ..Default::default() }));
//! let out = p.run_inputs(&RunSpec::new("r1"), inputs)?;
//! assert_eq!(out.ended, piggyback_sdk::RunKind::Ended);
//! # Ok::<(), piggyback_sdk::replay::ReplayError>(())
//! ```

use std::path::Path;

use piggyback_proto::names::Stream;
use piggyback_proto::shm::OutputHeader;

use crate::driver::Driver;
use crate::input::{self, Flow, Input, InputError, InputReport, ReadOptions};
use crate::stage::{BoxError, Outputs, Published, RunKind, Stage, StageError};

/// Why a replay failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("stage {stage:?}")]
    Stage {
        stage: String,
        #[source]
        source: StageError,
    },
}

/// A message a stage published during the replay.
#[derive(Debug, Clone, PartialEq)]
pub struct Captured {
    /// The stage that published it.
    pub stage: String,
    pub message: Published,
}

/// What a replay produced.
#[derive(Debug, Clone, Default)]
pub struct ReplayOutput {
    /// Every published message, in publication order.
    pub published: Vec<Captured>,
    /// What the input reader saw (empty for [`Pipeline::run_inputs`]).
    pub input: InputReport,
    /// How the run was closed.
    pub ended: RunKind,
    /// The run's id (empty when there was no input).
    pub run_id: String,
    /// Per stage: events rejected, and the last error.
    pub stage_errors: Vec<(String, u64, String)>,
}

impl ReplayOutput {
    /// The messages of `stream`, decoded.
    pub fn decoded<M: prost::Message + Default>(
        &self,
        stream: &Stream,
    ) -> Result<Vec<M>, prost::DecodeError> {
        self.published
            .iter()
            .filter(|c| c.message.stream.name == stream.name)
            .map(|c| c.message.decode())
            .collect()
    }
}

/// The run a replay frames its inputs with.
#[derive(Debug, Clone)]
pub struct RunSpec {
    pub run_id: RunId,
    /// Gap threshold of the validator, s.
    pub gap_s: Option<f64>,
}

/// How the replayed run is named.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RunId {
    /// This id.
    Given(String),
    /// As the live source names it, from the first input's time
    /// ([`piggyback_proto::names::run_id`]).
    FromData { store: String, robot: String },
}

impl RunSpec {
    /// A run with a fixed id.
    pub fn new(run_id: &str) -> Self {
        Self { run_id: RunId::Given(run_id.to_string()), gap_s: None }
    }

    /// A run of `store`/`robot` named from its data, as the live daemon names it.
    pub fn from_data(store: &str, robot: &str) -> Self {
        Self { run_id: RunId::FromData { store: store.into(), robot: robot.into() }, gap_s: None }
    }

    /// The run's id, given the time of its first input.
    pub fn id_at(&self, first_t_ns: u64) -> String {
        match &self.run_id {
            RunId::Given(id) => id.clone(),
            RunId::FromData { store, robot } => {
                piggyback_proto::names::run_id(store, robot, first_t_ns)
            }
        }
    }
}

/// Stages in pipeline order, each with its driver.
pub struct Pipeline {
    drivers: Vec<Driver>,
    /// Each stage's inputs, asked once (not per event).
    inputs: Vec<crate::stage::Inputs>,
    produced: Vec<&'static str>,
    seq: Vec<u64>,
}

impl Pipeline {
    /// Starts every stage (their `start`).
    pub fn new(stages: Vec<(String, Box<dyn Stage>)>) -> Result<Self, ReplayError> {
        let mut drivers = Vec::new();
        let mut produced = Vec::new();
        for (name, stage) in stages {
            let decls = stage.outputs();
            produced.extend(decls.iter().map(|d| d.stream.name));
            let out = Outputs::capture(&decls);
            let d = Driver::new(&name, stage, out)
                .map_err(|source| ReplayError::Stage { stage: name.clone(), source })?;
            drivers.push(d);
        }
        let seq = vec![0; drivers.len()];
        let inputs = drivers.iter().map(|d| d.stage().inputs()).collect();
        Ok(Self { drivers, inputs, produced, seq })
    }

    /// What the reader must deliver: frames if a stage reads them; recorded streams that a
    /// stage reads and no stage here produces.
    pub fn read_options(&self) -> ReadOptions {
        let mut o = ReadOptions::default();
        for inputs in &self.inputs {
            o.frames |= inputs.frames;
            for &s in &inputs.streams {
                if !self.produced.contains(&s.name) && !o.streams.iter().any(|x| x.name == s.name) {
                    o.streams.push(s);
                }
            }
        }
        o
    }

    fn stage_err(d: &Driver, source: StageError) -> ReplayError {
        ReplayError::Stage { stage: d.name().to_string(), source }
    }

    /// Routes what stage `from` published to the stages after it, then captures it.
    fn route(&mut self, from: usize, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        let msgs = self.drivers[from].take_captured();
        for m in msgs {
            for j in from + 1..self.drivers.len() {
                let wants = self.drivers[j]
                    .stage()
                    .inputs()
                    .streams
                    .iter()
                    .any(|s| s.name == m.stream.name);
                if wants {
                    let header = OutputHeader { t_ns: m.t_ns, seq: self.seq[from] };
                    let r = self.drivers[j].output(m.stream, &header, &m.data);
                    r.map_err(|e| Self::stage_err(&self.drivers[j], e))?;
                    self.route(j, out)?;
                }
            }
            self.seq[from] += 1;
            out.push(Captured { stage: self.drivers[from].name().to_string(), message: m });
        }
        Ok(())
    }

    fn each(
        &mut self,
        out: &mut Vec<Captured>,
        mut f: impl FnMut(&mut Driver) -> Result<(), StageError>,
        filter: impl Fn(&crate::stage::Inputs) -> bool,
    ) -> Result<(), ReplayError> {
        for i in 0..self.drivers.len() {
            if !filter(&self.inputs[i]) {
                continue;
            }
            f(&mut self.drivers[i]).map_err(|e| Self::stage_err(&self.drivers[i], e))?;
            self.route(i, out)?;
        }
        Ok(())
    }

    /// Hands one input to the stages that read it.
    pub fn feed(&mut self, input: &Input, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        match input {
            Input::Imu(s) => self.each(out, |d| d.imu(s), |i| i.imu),
            Input::Frame { header, data } => {
                self.each(out, |d| d.frame(header, data), |i| i.frames)
            }
            Input::Output { stream, t_ns, data } => {
                let header = OutputHeader { t_ns: *t_ns, seq: 0 };
                let name = stream.name;
                self.each(
                    out,
                    |d| d.output(stream, &header, data),
                    |i| i.streams.iter().any(|s| s.name == name),
                )
            }
        }
    }

    /// A run event to every stage.
    pub fn run_event(
        &mut self,
        run_id: &str,
        kind: RunKind,
        t_ns: u64,
        reason: &str,
        out: &mut Vec<Captured>,
    ) -> Result<(), ReplayError> {
        self.each(out, |d| d.run_event(run_id, kind, t_ns, reason), |_| true)
    }

    /// Stops every stage.
    pub fn stop(&mut self, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        self.each(out, |d| d.stop(), |_| true)
    }

    fn errors(&self) -> Vec<(String, u64, String)> {
        self.drivers
            .iter()
            .map(|d| {
                let c = d.counters();
                (d.name().to_string(), c.sample_errors, c.last_error.clone())
            })
            .collect()
    }

    /// Replays the inputs of `path` as one run (see the module docs).
    pub fn run_file(
        &mut self,
        path: &Path,
        spec: &RunSpec,
        progress: &mut dyn FnMut(u64),
    ) -> Result<ReplayOutput, ReplayError> {
        let mut opts = self.read_options();
        opts.gap_s = spec.gap_s;
        let mut out = Vec::new();
        let mut run_id: Option<String> = None;
        let mut last_t = 0u64;
        let mut n = 0u64;
        let mut failure: Option<ReplayError> = None;
        let report = input::read_inputs(path, &opts, &mut |_, input, _| {
            let t = input.t_ns();
            let r = (|| {
                if run_id.is_none() {
                    let id = spec.id_at(t);
                    self.run_event(&id, RunKind::Started, t, "replay", &mut out)?;
                    run_id = Some(id);
                }
                last_t = last_t.max(t);
                self.feed(&input, &mut out)
            })();
            n += 1;
            if n.is_multiple_of(4096) {
                progress(n);
            }
            match r {
                Ok(()) => Ok(Flow::Continue(())),
                Err(e) => {
                    failure = Some(e);
                    Err(Box::new(Stopped) as BoxError)
                }
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        let report = report?;
        progress(n);
        let (kind, why) = if report.interrupted {
            (RunKind::Aborted, "interrupted")
        } else if report.damaged.is_some() {
            (RunKind::Ended, "recording ended early")
        } else {
            (RunKind::Ended, "end of recording")
        };
        if let Some(id) = &run_id {
            self.run_event(id, kind, last_t, why, &mut out)?;
        }
        self.stop(&mut out)?;
        Ok(ReplayOutput {
            published: out,
            input: report,
            ended: kind,
            run_id: run_id.unwrap_or_default(),
            stage_errors: self.errors(),
        })
    }

    /// Replays in-memory inputs (already validated) as one run.
    pub fn run_inputs(
        &mut self,
        spec: &RunSpec,
        inputs: impl IntoIterator<Item = Input>,
    ) -> Result<ReplayOutput, ReplayError> {
        let mut out = Vec::new();
        let mut last_t = None;
        let mut run_id = String::new();
        for input in inputs {
            let t = input.t_ns();
            if last_t.is_none() {
                run_id = spec.id_at(t);
                self.run_event(&run_id, RunKind::Started, t, "replay", &mut out)?;
            }
            last_t = Some(last_t.map_or(t, |l: u64| l.max(t)));
            self.feed(&input, &mut out)?;
        }
        if let Some(t) = last_t {
            self.run_event(&run_id, RunKind::Ended, t, "end of input", &mut out)?;
        }
        self.stop(&mut out)?;
        Ok(ReplayOutput {
            published: out,
            input: InputReport::default(),
            ended: RunKind::Ended,
            run_id,
            stage_errors: self.errors(),
        })
    }

    /// The drivers (counters, stages).
    pub fn drivers(&self) -> &[Driver] {
        &self.drivers
    }
}

/// The marker error that stops the reader when a stage failed (the stage's error is kept).
#[derive(Debug, thiserror::Error)]
#[error("replay stopped by a stage failure")]
struct Stopped;
