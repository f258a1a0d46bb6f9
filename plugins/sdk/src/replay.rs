//! The replay engine: any pipeline of [`Stage`]s driven from a recording, in process, as fast
//! as the CPU allows — the same stages, the same sample validation ([`crate::input`]), the same
//! [`Driver`] (clock, ticks, error policy) as the live daemon, so `piggyback replay`, `eval`
//! and the tests run exactly what the daemon runs.
//!
//! Order of events, as live ([`crate::schedule`]: every stage merges its inputs by order key
//! under their watermarks, in the replay engine exactly as in the runner):
//!
//! 1. the runs: with [`RunId::Segmented`] (what `piggyback replay` uses) the SDK's run
//!    segmentation ([`crate::runs::Segmentation`]) decides them from the IMU samples and the
//!    poses the pipeline publishes, exactly as the daemon's live host does
//!    ([`crate::runs::live`]) — several runs in a
//!    recording of a day, a run's events keyed by the sample they go before, end commands
//!    recorded on the control stream honoured at their time. Otherwise one run frames the whole
//!    input: `Run(Started)` at the time of the first input;
//! 2. every input in log-time order ([`crate::input::read_inputs`]) joins the queues of the
//!    stages that read it: an IMU sample, a frame, a recorded stage-output message of a stream
//!    that *no stage of this pipeline produces* (else the recomputed one is used). After each,
//!    the stages, in pipeline order, take what may go of their queues; what a stage publishes
//!    joins the queues of the stages after it that read that stream, keyed by its clock;
//! 3. the open run's end just past the last input (`Ended`, `Aborted` when interrupted;
//!    segmented: as [`crate::runs::Segmentation::finish`] decides); every queue drains; then
//!    each stage's `stop`, what it publishes then reaching the stages after it first.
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

use std::collections::VecDeque;

use piggyback_proto::names::Stream;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::driver::Driver;
use crate::input::{self, Flow, Input, InputError, InputReport, ReadOptions};
pub use crate::runs::RunRecord;
use crate::runs::{
    END_COMMAND, InputEnd, Offered, Poses, RunDecision, Segmentation, SegmenterConfig,
};
use crate::schedule::{Control, Keyed, Merge};
use crate::stage::{BoxError, Outputs, Published, RunKind, Stage, StageError};
use piggyback_proto::names;
use piggyback_proto::pb;
use prost::Message;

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

/// The publisher name of the run events in [`ReplayOutput::published`].
pub const RUNS_STAGE: &str = "runs";

/// A message a stage published during the replay (or a run event, from [`RUNS_STAGE`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Captured {
    /// The stage that published it.
    pub stage: String,
    pub message: Published,
}

/// What a replay produced.
#[derive(Debug, Clone, Default)]
pub struct ReplayOutput {
    /// Every published message and run event, in publication order.
    pub published: Vec<Captured>,
    /// What the input reader saw (empty for [`Pipeline::run_inputs`]).
    pub input: InputReport,
    /// How the (last) run was closed.
    pub ended: RunKind,
    /// The (first) run's id (empty when there was no run).
    pub run_id: String,
    /// Every run, in order.
    pub runs: Vec<RunRecord>,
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
#[derive(Debug, Clone, PartialEq)]
pub enum RunId {
    /// This id.
    Given(String),
    /// The runs the daemon's live segmentation finds in the data, named as it names them.
    Segmented { store: String, robot: String, config: SegmenterConfig },
}

impl RunSpec {
    /// A run with a fixed id.
    pub fn new(run_id: &str) -> Self {
        Self { run_id: RunId::Given(run_id.to_string()), gap_s: None }
    }

    /// The runs of `store`/`robot` as the live daemon segments them.
    pub fn segmented(store: &str, robot: &str, config: SegmenterConfig) -> Self {
        Self {
            run_id: RunId::Segmented { store: store.into(), robot: robot.into(), config },
            gap_s: None,
        }
    }

    /// The run's id, given the time of its first input (one run framing the input).
    pub fn id_at(&self, first_t_ns: u64) -> String {
        match &self.run_id {
            RunId::Given(id) => id.clone(),
            RunId::Segmented { store, robot, .. } => {
                piggyback_proto::names::run_id(store, robot, first_t_ns)
            }
        }
    }

    fn segmentation(&self) -> Option<Segmentation> {
        match &self.run_id {
            RunId::Segmented { store, robot, config } => {
                Some(Segmentation::new(config.clone(), store, robot))
            }
            _ => None,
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
    /// Each stage's input queues and merge ([`crate::schedule`], as the live runner's).
    slots: Vec<Slot>,
    /// The source's watermarks: its control, its data.
    control_ns: u64,
    source_ns: u64,
    /// Scratch: the watermarks of one stage's inputs (reused, not allocated per input).
    complete: Vec<u64>,
}

/// One queued input of a stage.
enum Queued {
    Control(Control),
    Imu(ImuSample),
    Frame { header: FrameHeader, data: Vec<u8> },
    Output { stream: &'static Stream, header: OutputHeader, data: Vec<u8> },
}

impl Keyed for Queued {
    fn key_ns(&self) -> u64 {
        match self {
            Queued::Control(c) => c.key_ns,
            Queued::Imu(s) => s.t_ns,
            Queued::Frame { header, .. } => header.t_ns,
            Queued::Output { header, .. } => header.key_ns,
        }
    }
}

/// The stages in an order in which each comes after the stages that produce the streams it
/// reads (the engine hands a stage's outputs to the stages after it), keeping the given order
/// where the data allows it: a config may list its stages in any order, as the live host runs
/// them. Stages in a cycle keep their given order.
pub fn data_order(mut stages: Vec<(String, Box<dyn Stage>)>) -> Vec<(String, Box<dyn Stage>)> {
    let io: Vec<(Vec<&'static str>, Vec<&'static str>)> = stages
        .iter()
        .map(|(_, s)| {
            let reads = s.inputs().streams.iter().map(|x| x.name).collect();
            let writes = s.outputs().iter().map(|d| d.stream.name).collect();
            (reads, writes)
        })
        .collect();
    let mut left: Vec<usize> = (0..stages.len()).collect();
    let mut order = Vec::with_capacity(stages.len());
    while !left.is_empty() {
        // the first stage none of whose streams another stage still left produces
        let ready = left.iter().position(|&i| {
            io[i].0.iter().all(|r| left.iter().all(|&j| j == i || !io[j].1.contains(r)))
        });
        order.push(left.remove(ready.unwrap_or(0)));
    }
    let mut slots: Vec<Option<(String, Box<dyn Stage>)>> = stages.drain(..).map(Some).collect();
    order.into_iter().filter_map(|i| slots[i].take()).collect()
}

/// Merge inputs before the streams: control, IMU, frames (as the runner's).
const FIRST_STREAM: usize = 3;

/// A stage's queues (control, IMU, frames, its streams), its merge and its watermark.
struct Slot {
    queues: Vec<VecDeque<Queued>>,
    merge: Merge<Queued>,
    /// Per stream input: the stage of this pipeline that produces it (else the recording).
    producers: Vec<Option<usize>>,
    complete_ns: u64,
}

impl Pipeline {
    /// Starts every stage (their `start`), each after the stages whose streams it reads
    /// ([`data_order`]).
    pub fn new(stages: Vec<(String, Box<dyn Stage>)>) -> Result<Self, ReplayError> {
        let stages = data_order(stages);
        let mut drivers = Vec::new();
        let mut produced = Vec::new();
        let mut slots = Vec::new();
        let mut producer_of: Vec<(&'static str, usize)> = Vec::new();
        for (i, (name, stage)) in stages.into_iter().enumerate() {
            let decls = stage.outputs();
            let streams = stage.inputs().streams;
            let n = FIRST_STREAM + streams.len();
            slots.push(Slot {
                queues: (0..n).map(|_| VecDeque::new()).collect(),
                merge: Merge::new(n),
                producers: streams
                    .iter()
                    .map(|s| producer_of.iter().find(|(p, _)| *p == s.name).map(|&(_, k)| k))
                    .collect(),
                complete_ns: 0,
            });
            producer_of.extend(decls.iter().map(|d| (d.stream.name, i)));
            produced.extend(decls.iter().map(|d| d.stream.name));
            let out = Outputs::capture(&decls);
            let d = Driver::new(&name, stage, out)
                .map_err(|source| ReplayError::Stage { stage: name.clone(), source })?;
            drivers.push(d);
        }
        let seq = vec![0; drivers.len()];
        let inputs = drivers.iter().map(|d| d.stage().inputs()).collect();
        Ok(Self {
            drivers,
            inputs,
            produced,
            seq,
            slots,
            control_ns: 0,
            source_ns: 0,
            complete: Vec::new(),
        })
    }

    /// What the reader must deliver: frames if a stage reads them; recorded streams that a
    /// stage reads and no stage here produces; the IMU at the first rate a stage declares (a
    /// stage that wants another refuses the stream with its own error).
    pub fn read_options(&self) -> ReadOptions {
        let mut o = ReadOptions::default();
        for inputs in &self.inputs {
            o.frames |= inputs.frames;
            if o.imu_rate_hz.is_none() {
                o.imu_rate_hz = inputs.imu_rate_hz;
            }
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

    /// Queues what stage `from` published for the stages after it that read it, and captures
    /// it.
    fn route(&mut self, from: usize, out: &mut Vec<Captured>) {
        for m in self.drivers[from].take_captured() {
            for j in from + 1..self.drivers.len() {
                if let Some(k) = self.inputs[j].streams.iter().position(|s| s.name == m.stream.name)
                {
                    let header =
                        OutputHeader { t_ns: m.t_ns, seq: self.seq[from], key_ns: m.key_ns };
                    self.slots[j].queues[FIRST_STREAM + k].push_back(Queued::Output {
                        stream: m.stream,
                        header,
                        data: m.data.clone(),
                    });
                }
            }
            self.seq[from] += 1;
            out.push(Captured { stage: self.drivers[from].name().to_string(), message: m });
        }
    }

    /// Runs every stage from `first` on over what may go of its queues, in pipeline order
    /// (a stage's outputs reach only the stages after it), and updates their watermarks.
    fn pump(&mut self, first: usize, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        // the watermarks of stage i's inputs: the source's, or the producing stage's (earlier
        // in the pipeline, so already settled in this pass); one buffer for every pass
        let mut complete = std::mem::take(&mut self.complete);
        for i in first..self.drivers.len() {
            complete.clear();
            complete.extend((0..self.slots[i].queues.len()).map(|k| match k {
                0 => self.control_ns,
                1 | 2 => self.source_ns,
                k => match self.slots[i].producers[k - FIRST_STREAM] {
                    Some(p) => self.slots[p].complete_ns,
                    None => self.source_ns,
                },
            }));
            loop {
                let slot = &mut self.slots[i];
                let queues = &mut slot.queues;
                let next = slot
                    .merge
                    .next(
                        |k| Ok::<_, std::convert::Infallible>(queues[k].pop_front()),
                        |k| complete[k],
                    )
                    .unwrap_or_else(|e| match e {});
                let Some((_, item)) = next else {
                    let next_key = slot.merge.next_key(|k| complete[k]);
                    // answers that came in (a provider's threads), then the watermark held
                    // below the requests still out
                    if let Err(e) = self.drivers[i].poll() {
                        self.complete = complete;
                        return Err(Self::stage_err(&self.drivers[i], e));
                    }
                    self.route(i, out);
                    let d = &self.drivers[i];
                    let through = crate::schedule::complete_through(d.outputs().key_ns(), next_key);
                    self.slots[i].complete_ns = crate::schedule::held(through, d.hold_ns());
                    break;
                };
                let d = &mut self.drivers[i];
                let r = match &item {
                    Queued::Control(c) => {
                        let e = &c.event;
                        match RunKind::from_pb(e.kind()) {
                            Some(kind) => {
                                d.run_event_keyed(&e.run_id, kind, e.t_ns, c.key_ns, &e.reason)
                            }
                            None => Ok(()),
                        }
                    }
                    Queued::Imu(s) => d.imu(s),
                    Queued::Frame { header, data } => d.frame(header, data),
                    Queued::Output { stream, header, data } => d.output(stream, header, data),
                };
                if let Err(e) = r {
                    self.complete = complete;
                    return Err(Self::stage_err(&self.drivers[i], e));
                }
                self.route(i, out);
            }
        }
        self.complete = complete;
        Ok(())
    }

    /// Hands one input of the source (keyed by its time) to the stages that read it.
    pub fn feed(&mut self, input: &Input, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        let t = input.t_ns();
        for (i, inputs) in self.inputs.iter().enumerate() {
            let q = &mut self.slots[i].queues;
            match input {
                Input::Imu(s) if inputs.imu => q[1].push_back(Queued::Imu(*s)),
                Input::Frame { header, data } if inputs.frames => {
                    q[2].push_back(Queued::Frame { header: *header, data: data.clone() })
                }
                Input::Output { stream, t_ns, seq, data } => {
                    if let Some(k) = inputs.streams.iter().position(|s| s.name == stream.name) {
                        q[FIRST_STREAM + k].push_back(Queued::Output {
                            stream,
                            header: OutputHeader::at(*t_ns, *seq),
                            data: data.clone(),
                        });
                    }
                }
                _ => {}
            }
        }
        // Inputs come in key order, and a sample's run events go before it (keyed by it).
        self.control_ns = self.control_ns.max(t);
        self.source_ns = self.source_ns.max(t.saturating_sub(1));
        self.pump(0, out)
    }

    /// A run event, keyed `key_ns`, to every stage (the time of the sample it goes before;
    /// past the last input for the end of the input).
    fn run_event(
        &mut self,
        d: &RunDecision,
        key_ns: u64,
        out: &mut Vec<Captured>,
    ) -> Result<(), ReplayError> {
        for slot in &mut self.slots {
            slot.queues[0].push_back(Queued::Control(Control { event: d.to_pb(), key_ns }));
        }
        self.control_ns = self.control_ns.max(key_ns);
        self.pump(0, out)
    }

    /// The end of the source: every queue drains, then each stage stops (what it publishes
    /// then reaches the stages after it before they stop).
    fn finish(&mut self, out: &mut Vec<Captured>) -> Result<(), ReplayError> {
        self.control_ns = u64::MAX;
        self.source_ns = u64::MAX;
        self.pump(0, out)?;
        // a stage with answers still out holds the stages after it: they drain as the answers
        // come (the stage bounds its own wait, Stage::hold_ns)
        while self.drivers.iter().any(|d| d.hold_ns().is_some()) {
            std::thread::sleep(std::time::Duration::from_millis(1));
            self.pump(0, out)?;
        }
        for i in 0..self.drivers.len() {
            self.drivers[i].stop().map_err(|e| Self::stage_err(&self.drivers[i], e))?;
            self.route(i, out);
            self.slots[i].complete_ns = u64::MAX;
            self.pump(i + 1, out)?;
        }
        Ok(())
    }

    /// Starts over on the source's side (a new input; the stages go on).
    fn begin(&mut self) {
        self.control_ns = 0;
        self.source_ns = 0;
        for s in &mut self.slots {
            s.complete_ns = 0;
        }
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

    /// A decided run event, keyed `key_ns`, to every stage, noted in `runs`.
    fn decision(
        &mut self,
        d: &RunDecision,
        key_ns: u64,
        runs: &mut Vec<RunRecord>,
        out: &mut Vec<Captured>,
    ) -> Result<(), ReplayError> {
        RunRecord::note(runs, d);
        // The run event itself, as the daemon's source publishes it on the control stream.
        let ev = d.to_pb();
        out.push(Captured {
            stage: RUNS_STAGE.to_string(),
            message: Published {
                stream: &names::CONTROL,
                t_ns: d.t_ns,
                key_ns,
                data: ev.encode_to_vec(),
            },
        });
        self.run_event(d, key_ns, out)
    }

    /// Replays the inputs of `path` (see the module docs).
    pub fn run_file(
        &mut self,
        path: &Path,
        spec: &RunSpec,
        progress: &mut dyn FnMut(u64),
    ) -> Result<ReplayOutput, ReplayError> {
        let mut opts = self.read_options();
        opts.gap_s = spec.gap_s;
        let mut seg = spec.segmentation();
        // End commands the daemon recorded (`/control`, reason `end command…`): each ends the
        // run open at its time, as it did live. Read ahead, so that where the recorder wrote
        // the event among the samples does not matter.
        if let Some(sg) = seg.take() {
            let mut t = Vec::new();
            if input::FileKind::of(path)? == input::FileKind::Mcap {
                let recorded: Vec<pb::RunEvent> =
                    piggyback_recording::read_topic(path, names::CONTROL.mcap).unwrap_or_default();
                t.extend(
                    recorded
                        .iter()
                        .filter(|e| {
                            e.reason.starts_with(END_COMMAND)
                                && RunKind::from_pb(e.kind()).is_some_and(RunKind::is_end)
                        })
                        .map(|e| e.t_ns),
                );
            }
            seg = Some(sg.with_recorded_commands(t));
        }
        self.begin();
        // Depth first: the poses of every sample before the one decided have come.
        let poses = if self.produced.contains(&names::POSE.name) {
            Poses::Through(u64::MAX)
        } else {
            Poses::Absent
        };
        let mut out = Vec::new();
        let mut runs: Vec<RunRecord> = Vec::new();
        let mut framed: Option<String> = None;
        let mut last_t = 0u64;
        let mut n = 0u64;
        let mut failure: Option<ReplayError> = None;
        let report = input::read_inputs(path, &opts, &mut |_, input, _| {
            let t = input.t_ns();
            let r = (|| {
                last_t = last_t.max(t);
                let Some(seg) = seg.as_mut() else {
                    if framed.is_none() {
                        let d = RunDecision {
                            run_id: spec.id_at(t),
                            kind: RunKind::Started,
                            t_ns: t,
                            reason: "replay".into(),
                        };
                        self.decision(&d, t, &mut runs, &mut out)?;
                        framed = Some(d.run_id);
                    }
                    return self.feed(&input, &mut out);
                };
                match &input {
                    Input::Imu(s) => {
                        // every pose of the samples before this one has come (the stages
                        // have taken all that may go): the decision never waits
                        if let Offered::Decided(decided) = seg.offer(s, poses) {
                            for (d, key) in decided {
                                self.decision(&d, key, &mut runs, &mut out)?;
                            }
                        }
                        let from = out.len();
                        self.feed(&input, &mut out)?;
                        for c in &out[from..] {
                            if c.message.stream.name == names::POSE.name
                                && let Ok(p) = pb::Pose2D::decode(c.message.data.as_slice())
                            {
                                seg.pose(p.t_ns, p.x, p.y);
                            }
                        }
                        Ok(())
                    }
                    _ => self.feed(&input, &mut out),
                }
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
        let (how, why) = InputEnd::of(report.interrupted, false, report.damaged.is_some());
        let end = match (seg.as_mut(), framed) {
            (Some(seg), _) => match seg.offer_finish(how, why, last_t, poses) {
                Offered::Decided(d) => d,
                Offered::Waits => None,
            },
            (None, Some(run_id)) => Some((
                RunDecision {
                    run_id,
                    kind: if how == InputEnd::Interrupted {
                        RunKind::Aborted
                    } else {
                        RunKind::Ended
                    },
                    t_ns: last_t,
                    reason: why.into(),
                },
                last_t.saturating_add(1),
            )),
            (None, None) => None,
        };
        if let Some((d, key)) = end {
            self.decision(&d, key, &mut runs, &mut out)?;
        }
        self.finish(&mut out)?;
        Ok(ReplayOutput {
            published: out,
            input: report,
            ended: runs.last().map_or(RunKind::Ended, |r| r.kind),
            run_id: runs.first().map(|r| r.run_id.clone()).unwrap_or_default(),
            runs,
            stage_errors: self.errors(),
        })
    }

    /// Replays in-memory inputs (already validated) as one run.
    pub fn run_inputs(
        &mut self,
        spec: &RunSpec,
        inputs: impl IntoIterator<Item = Input>,
    ) -> Result<ReplayOutput, ReplayError> {
        self.begin();
        let mut out = Vec::new();
        let mut last_t = None;
        let mut runs = Vec::new();
        for input in inputs {
            let t = input.t_ns();
            if last_t.is_none() {
                let d = RunDecision {
                    run_id: spec.id_at(t),
                    kind: RunKind::Started,
                    t_ns: t,
                    reason: "replay".into(),
                };
                RunRecord::note(&mut runs, &d);
                self.run_event(&d, t, &mut out)?;
            }
            last_t = Some(last_t.map_or(t, |l: u64| l.max(t)));
            self.feed(&input, &mut out)?;
        }
        let run_id = runs.first().map(|r| r.run_id.clone()).unwrap_or_default();
        if let Some(t) = last_t {
            let d = RunDecision {
                run_id: run_id.clone(),
                kind: RunKind::Ended,
                t_ns: t,
                reason: "end of input".into(),
            };
            RunRecord::note(&mut runs, &d);
            self.run_event(&d, t.saturating_add(1), &mut out)?;
        }
        self.finish(&mut out)?;
        Ok(ReplayOutput {
            published: out,
            input: InputReport::default(),
            ended: RunKind::Ended,
            run_id,
            runs,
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

#[cfg(test)]
mod tests {
    use piggyback_recording::{Writer, WriterOptions};

    use super::*;
    use crate::stage::{Event, Inputs, OutputDecl};

    /// Notes the bus sequence number of every pose it is handed.
    struct Seqs(std::sync::Arc<std::sync::Mutex<Vec<u64>>>);

    impl Stage for Seqs {
        fn inputs(&self) -> Inputs {
            Inputs { streams: vec![&names::POSE], ..Inputs::default() }
        }
        fn outputs(&self) -> Vec<OutputDecl> {
            Vec::new()
        }
        fn on_event(&mut self, event: &Event<'_>, _: &mut Outputs) -> Result<(), StageError> {
            if let Event::Output { header, .. } = event {
                self.0.lock().map_err(|_| StageError::fatal("poisoned"))?.push(header.seq);
            }
            Ok(())
        }
    }

    #[test]
    fn recorded_outputs_are_replayed_with_their_recorded_sequence_numbers() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("poses.mcap");
        let mut w = Writer::create(&path, WriterOptions::default()).unwrap();
        // a replay needs IMU; the poses lie between its samples
        for (i, seq) in [41u32, 42, 44].into_iter().enumerate() {
            let t = 1_000_000_000 + i as u64 * 20_000_000;
            let v = |z| Some(pb::Vector3 { x: 0.0, y: 0.0, z });
            let s = pb::ImuSample { t_ns: t, seq: i as u64, acc: v(9.81), gyr: v(0.0) };
            w.write(names::IMU.mcap, t, &s).unwrap();
            let p = pb::Pose2D { t_ns: t + 1, ..Default::default() };
            w.write_stream(&names::POSE, p.t_ns, seq, &p.encode_to_vec()).unwrap();
        }
        w.finish().unwrap();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut p =
            Pipeline::new(vec![("seqs".into(), Box::new(Seqs(seen.clone())) as _)]).unwrap();
        p.run_file(&path, &RunSpec::new("r"), &mut |_| {}).unwrap();
        assert_eq!(*seen.lock().unwrap(), vec![41, 42, 44], "a gap in the recording stays a gap");
    }

    /// Asks a worker thread about every 5th IMU sample; publishes each answer as a pose keyed
    /// at the sample that asked, in the order asked, and holds its watermark below the oldest
    /// question still out.
    struct Asker {
        ask: std::sync::mpsc::Sender<(u64, u64)>,
        answers: std::sync::mpsc::Receiver<(u64, u64)>,
        /// (key, t, answered)
        out: VecDeque<(u64, u64, bool)>,
        n: u64,
    }

    impl Asker {
        /// `spin`: the worker yields up to this many times before each answer (slowness).
        fn new(spin: u64) -> Self {
            let (ask, rx) = std::sync::mpsc::channel::<(u64, u64)>();
            let (tx, answers) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                let mut r = 12345u64;
                for q in rx {
                    r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    for _ in 0..(r >> 33) % (spin + 1) {
                        std::thread::yield_now();
                    }
                    if tx.send(q).is_err() {
                        return;
                    }
                }
            });
            Self { ask, answers, out: VecDeque::new(), n: 0 }
        }
    }

    impl Stage for Asker {
        fn inputs(&self) -> Inputs {
            Inputs { imu: true, ..Inputs::default() }
        }
        fn outputs(&self) -> Vec<OutputDecl> {
            vec![OutputDecl::new(&names::POSE)]
        }
        fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
            if let Event::Imu(s) = event {
                self.n += 1;
                if self.n.is_multiple_of(5) {
                    self.out.push_back((out.key_ns(), s.t_ns, false));
                    self.ask.send((out.key_ns(), s.t_ns)).map_err(StageError::fatal)?;
                }
            }
            Ok(())
        }
        fn poll(&mut self, out: &mut Outputs) -> Result<(), StageError> {
            while let Ok((key, _)) = self.answers.try_recv() {
                if let Some(q) = self.out.iter_mut().find(|q| q.0 == key) {
                    q.2 = true;
                }
            }
            while self.out.front().is_some_and(|q| q.2) {
                let Some((key, t, _)) = self.out.pop_front() else { break };
                out.publish_keyed(
                    &names::POSE,
                    t,
                    key,
                    &pb::Pose2D { t_ns: t, ..Default::default() },
                )?;
            }
            Ok(())
        }
        fn hold_ns(&self) -> Option<u64> {
            self.out.front().map(|q| q.0)
        }
    }

    /// Notes the order it is handed IMU samples and poses in.
    struct Order(std::sync::Arc<std::sync::Mutex<Vec<(char, u64)>>>);

    impl Stage for Order {
        fn inputs(&self) -> Inputs {
            Inputs { imu: true, streams: vec![&names::POSE], ..Inputs::default() }
        }
        fn outputs(&self) -> Vec<OutputDecl> {
            Vec::new()
        }
        fn on_event(&mut self, event: &Event<'_>, _: &mut Outputs) -> Result<(), StageError> {
            let e = match event {
                Event::Imu(s) => ('i', s.t_ns),
                Event::Output { header, .. } => ('p', header.t_ns),
                _ => return Ok(()),
            };
            self.0.lock().map_err(|_| StageError::fatal("poisoned"))?.push(e);
            Ok(())
        }
    }

    #[test]
    fn answers_that_come_late_reach_the_next_stage_where_they_were_asked() {
        let order = |spin: u64| {
            let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
            let mut p = Pipeline::new(vec![
                ("asker".into(), Box::new(Asker::new(spin)) as _),
                ("order".into(), Box::new(Order(seen.clone())) as _),
            ])
            .unwrap();
            let inputs = (1..=200u64)
                .map(|i| Input::Imu(ImuSample { t_ns: i * 20_000_000, ..Default::default() }));
            p.run_inputs(&RunSpec::new("r"), inputs).unwrap();
            seen.lock().unwrap().clone()
        };
        let at_once = order(0);
        // every answer right after the sample that asked, before the next sample
        let mut want = Vec::new();
        for i in 1..=200u64 {
            want.push(('i', i * 20_000_000));
            if i % 5 == 0 {
                want.push(('p', i * 20_000_000));
            }
        }
        assert_eq!(at_once, want);
        for spin in [0, 50, 2000] {
            assert_eq!(order(spin), want, "answers slowed by up to {spin} yields");
        }
    }

    #[test]
    fn a_stage_listed_before_its_producer_runs_after_it() {
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let mut p = Pipeline::new(vec![
            ("order".into(), Box::new(Order(seen.clone())) as _),
            ("asker".into(), Box::new(Asker::new(0)) as _),
        ])
        .unwrap();
        let inputs = (1..=10u64)
            .map(|i| Input::Imu(ImuSample { t_ns: i * 20_000_000, ..Default::default() }));
        p.run_inputs(&RunSpec::new("r"), inputs).unwrap();
        let poses = seen.lock().unwrap().iter().filter(|e| e.0 == 'p').count();
        assert_eq!(poses, 2, "the consumer got the producer's outputs");
    }
}
