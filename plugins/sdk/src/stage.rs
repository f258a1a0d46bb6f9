//! The `Stage` trait (API v2): one job, fed by bus events, publishing results.
//!
//! A stage is copper's lifecycle (`start` / `on_event` / `stop`, only `on_event` required) plus
//! dora's event enum plus an injected clock. It never reads the wall clock (time is the run
//! clock of [`Outputs::now_ns`], the source's time of the newest event), never touches zenoh,
//! and never knows whether it runs as a thread of the daemon, as its own process, or under the
//! replay engine: [`crate::runner`] hosts it live, [`crate::replay`] drives it from a recording,
//! [`crate::harness`] in a unit test — all three through the one [`crate::driver::Driver`], so
//! they hand it the same events in the same order.
//!
//! What changed from v1, and why:
//!
//! * the end of a run is an [`Event::Run`] with its [`RunKind`] (`Started`, `Docked`, `Ended`,
//!   `Aborted`): a loop-closure stage refines on `Docked` and not on `Aborted`;
//! * [`Event::Tick`] at every [`Stage::tick`] period of the run clock (data time, so replay
//!   ticks at the same instants as live);
//! * errors are typed with their sources; a [`StageError::Fatal`] *parks* the stage (its host
//!   does not restart it, `status` says why), while a crash is restarted;
//! * stages declare their output streams ([`OutputDecl`]: recorded, published) and the daemon's
//!   recorder and fleet bridge route what the stages declare, third-party streams included.

use std::collections::BTreeMap;
use std::time::Duration;

use piggyback_proto::names::Stream;
use piggyback_proto::pb;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::bus::{Bus, BusError, OutputPublisher};

/// Any error, as a stage error's source.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// What a run event says.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunKind {
    /// The robot left its dock (or the recording began): a new run.
    Started,
    /// The robot is back on its dock and at rest: the run is complete (loop closure applies).
    Docked,
    /// The run ended otherwise (end of a recording, an explicit end command) — not at the dock.
    #[default]
    Ended,
    /// The run was cut short (interrupted, damaged input).
    Aborted,
}

impl RunKind {
    /// Whether this event ends a run.
    pub fn is_end(self) -> bool {
        !matches!(self, RunKind::Started)
    }

    /// From the protobuf enum (`None` for `KIND_UNSPECIFIED`).
    pub fn from_pb(kind: pb::run_event::Kind) -> Option<Self> {
        use pb::run_event::Kind as K;
        match kind {
            K::Started => Some(RunKind::Started),
            K::Docked => Some(RunKind::Docked),
            K::Ended => Some(RunKind::Ended),
            K::Aborted => Some(RunKind::Aborted),
            K::Unspecified => None,
        }
    }

    /// To the protobuf enum.
    pub fn to_pb(self) -> pb::run_event::Kind {
        use pb::run_event::Kind as K;
        match self {
            RunKind::Started => K::Started,
            RunKind::Docked => K::Docked,
            RunKind::Ended => K::Ended,
            RunKind::Aborted => K::Aborted,
        }
    }

    /// `started`, `docked`, `ended` or `aborted`.
    pub fn as_str(self) -> &'static str {
        match self {
            RunKind::Started => "started",
            RunKind::Docked => "docked",
            RunKind::Ended => "ended",
            RunKind::Aborted => "aborted",
        }
    }
}

/// A run's start or end, as a stage sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunEvent<'a> {
    pub run_id: &'a str,
    pub kind: RunKind,
    /// Run-clock time of the event, ns.
    pub t_ns: u64,
    /// Why (free text: "end of recording", "interrupted", ...).
    pub reason: &'a str,
}

/// What a stage is fed. New variants may be added; match with a wildcard arm.
#[derive(Debug)]
#[non_exhaustive]
pub enum Event<'a> {
    /// A raw IMU sample (phone frame), already through the source's sample validation.
    Imu(&'a ImuSample),
    /// A camera frame; `data` is the encoded image (in shared memory when hosted live).
    Frame { header: &'a FrameHeader, data: &'a [u8] },
    /// A protobuf message of another stage's output stream.
    Output { stream: &'static Stream, header: &'a OutputHeader, data: &'a [u8] },
    /// A run started or ended. Every event of the run has been delivered before its end.
    Run(RunEvent<'a>),
    /// The run clock passed a multiple of [`Stage::tick`].
    Tick { t_ns: u64 },
}

/// The bus inputs of a stage.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Inputs {
    pub imu: bool,
    pub frames: bool,
    pub streams: Vec<&'static Stream>,
    /// The IMU rate the stage was built for, Hz: every source resamples onto it
    /// (`crate::input::resample`). `None`: any rate, as it comes.
    pub imu_rate_hz: Option<f64>,
}

/// One output stream a stage declares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OutputDecl {
    pub stream: &'static Stream,
    /// The recorder writes it to the run's MCAP file.
    pub record: bool,
    /// The fleet bridge puts it on zenoh (`piggyback/<store>/<robot>/<stream.fleet>`); needs
    /// `stream.fleet`.
    pub publish: bool,
}

impl OutputDecl {
    /// Recorded, and published when the stream has a fleet topic.
    pub const fn new(stream: &'static Stream) -> Self {
        Self { stream, record: true, publish: stream.fleet.is_some() }
    }

    /// Recorded only.
    pub const fn record_only(stream: &'static Stream) -> Self {
        Self { stream, record: true, publish: false }
    }

    /// As carried in a heartbeat.
    pub fn to_pb(&self) -> pb::StreamDecl {
        pb::StreamDecl {
            name: self.stream.name.to_string(),
            bus: self.stream.bus.to_string(),
            mcap: self.stream.mcap.to_string(),
            fleet: self.stream.fleet.unwrap_or("").to_string(),
            schema: self.stream.schema.to_string(),
            record: self.record,
            publish: self.publish && self.stream.fleet.is_some(),
            rate_hz: self.stream.rate_hz,
        }
    }
}

/// A stage's failure. The `Display` of each variant is its own layer only; the cause is its
/// `source()` (print the chain with [`crate::error_chain`]).
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StageError {
    /// This event could not be handled; the stage goes on with the next one (counted).
    #[error("event rejected")]
    Sample(#[source] BoxError),
    /// The stage cannot go on: its host parks it (no restart) and reports why in `status`.
    #[error("fatal")]
    Fatal(#[source] BoxError),
    /// The stage's configuration is invalid (a fatal error found before the first event).
    #[error("stage configuration")]
    Config(#[source] BoxError),
    /// The stage published on a stream it did not declare (a bug in the stage).
    #[error("published on {stream:?}, which is not among its declared outputs")]
    Undeclared { stream: &'static str },
    /// The stage published a message type other than its stream's schema (a bug in the stage).
    #[error("published {found} on {stream:?}, whose schema is {expected}")]
    Schema { stream: &'static str, found: String, expected: &'static str },
    #[error("bus")]
    Bus(#[from] BusError),
}

impl StageError {
    /// A rejected event, from any error.
    pub fn sample(e: impl Into<BoxError>) -> Self {
        StageError::Sample(e.into())
    }

    /// A fatal error, from any error.
    pub fn fatal(e: impl Into<BoxError>) -> Self {
        StageError::Fatal(e.into())
    }

    /// A configuration error, from any error.
    pub fn config(e: impl Into<BoxError>) -> Self {
        StageError::Config(e.into())
    }

    /// Whether the host parks the stage rather than restarting it: fatal and configuration
    /// errors, and the stage's own bugs (restarting would repeat them).
    pub fn parks(&self) -> bool {
        matches!(
            self,
            StageError::Fatal(_)
                | StageError::Config(_)
                | StageError::Undeclared { .. }
                | StageError::Schema { .. }
        )
    }
}

/// A stage's own report of its health, merged into its `StageStatus`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Health {
    /// Last error the stage wants shown, if any.
    pub last_error: Option<String>,
    /// The stage's own figures (name with its unit, value), shown in its `StageStatus` and the
    /// replay's `summary.json`.
    pub figures: Vec<(String, f64)>,
}

/// One pipeline stage.
pub trait Stage: Send {
    /// The bus inputs this stage reads.
    fn inputs(&self) -> Inputs;

    /// The output streams this stage publishes.
    fn outputs(&self) -> Vec<OutputDecl>;

    /// The tick period on the run clock, if the stage wants [`Event::Tick`]s.
    fn tick(&self) -> Option<Duration> {
        None
    }

    /// Called once before the first event.
    fn start(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        Ok(())
    }

    /// Handles one event.
    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError>;

    /// Called once when the host stops the stage.
    fn stop(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        Ok(())
    }

    /// Work that finishes off the event loop: a stage that hands requests to a provider (a
    /// model on its threads, a server) publishes the answers that came in since. The host calls
    /// it after the events it handed on and, while [`Stage::hold_ns`] is `Some`, every few
    /// milliseconds when no event comes (live) or before it lets the stages after it go on
    /// (replay). It must not block.
    fn poll(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        Ok(())
    }

    /// The lowest order key the stage may still publish under, when lower than its clock: the
    /// key of the oldest request still out, whose answer it will publish under that key
    /// ([`Outputs::publish_keyed`]). The host holds the stage's watermark below it
    /// ([`crate::schedule::held`]), so its consumers take what comes after the request only
    /// once the answer is in: what they see never depends on how fast the answers came.
    fn hold_ns(&self) -> Option<u64> {
        None
    }

    /// The stage's view of its own health.
    fn health(&self) -> Health {
        Health::default()
    }
}

/// One message captured by [`Outputs`] in capture mode (replay engine, test harness).
#[derive(Debug, Clone, PartialEq)]
pub struct Published {
    pub stream: &'static Stream,
    pub t_ns: u64,
    /// Its order key ([`crate::schedule`]): the publisher's clock when it published.
    pub key_ns: u64,
    pub data: Vec<u8>,
}

enum Sink {
    Bus(BTreeMap<&'static str, OutputPublisher>),
    Capture(Vec<Published>),
}

/// Where a stage publishes — the bus when hosted live, a vector under the replay engine and in
/// tests — and the run clock it reads.
pub struct Outputs {
    sink: Sink,
    allowed: Vec<&'static Stream>,
    published: u64,
    now_ns: u64,
    /// The largest order key of the events handed to the stage: what it publishes is keyed no
    /// lower ([`crate::schedule`]).
    key_ns: u64,
    run_id: String,
    /// While a restarted stage catches up on its run's history: per output stream, the newest
    /// time its previous incarnation published (from the recording). `None`: not catching up.
    muted_until: Option<BTreeMap<&'static str, u64>>,
    /// Messages published while catching up, newer than what the previous incarnation had
    /// published: the outputs for the time the stage was down.
    recovered: u64,
    liveness: Option<std::sync::Arc<crate::liveness::Liveness>>,
}

impl Outputs {
    /// Publishers on `bus` for each of `decls`.
    pub fn on_bus(bus: &Bus, decls: &[OutputDecl]) -> Result<Self, BusError> {
        let mut map = BTreeMap::new();
        for d in decls {
            map.insert(d.stream.name, bus.stream_publisher(d.stream)?);
        }
        Ok(Self::with_sink(Sink::Bus(map), decls))
    }

    /// Captures into memory.
    pub fn capture(decls: &[OutputDecl]) -> Self {
        Self::with_sink(Sink::Capture(Vec::new()), decls)
    }

    fn with_sink(sink: Sink, decls: &[OutputDecl]) -> Self {
        Self {
            sink,
            allowed: decls.iter().map(|d| d.stream).collect(),
            published: 0,
            now_ns: 0,
            key_ns: 0,
            run_id: String::new(),
            muted_until: None,
            recovered: 0,
            liveness: None,
        }
    }

    /// Tells the host the stage is at work: a handler that takes long on one event (a solve, a
    /// wait for a model's answers) calls this as it goes, so that its heartbeats show progress
    /// and the supervisor does not take it for hung ([`crate::liveness`]). Cheap; a no-op
    /// under the replay engine.
    pub fn progress(&self) {
        if let Some(l) = &self.liveness {
            l.tick();
        }
    }

    pub(crate) fn set_liveness(&mut self, l: std::sync::Arc<crate::liveness::Liveness>) {
        self.liveness = Some(l);
    }

    /// The run clock: the source time of the newest event handed to the stage, ns.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// The current run's id (empty between runs).
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    pub(crate) fn set_now(&mut self, t_ns: u64) {
        self.now_ns = self.now_ns.max(t_ns);
    }

    /// The order key of what the stage publishes now: its clock, or the key of the event it
    /// handles if that is later.
    pub fn key_ns(&self) -> u64 {
        self.now_ns.max(self.key_ns)
    }

    pub(crate) fn set_key(&mut self, key_ns: u64) {
        self.key_ns = self.key_ns.max(key_ns);
    }

    pub(crate) fn set_run(&mut self, run_id: &str) {
        self.run_id.clear();
        self.run_id.push_str(run_id);
    }

    /// While a restarted stage catches up on its run's history, what it recomputes is checked
    /// but goes nowhere up to `until` (per stream: the newest time its previous incarnation
    /// published; a stream missing from it, not recorded, goes nowhere at all); what is newer
    /// is published — the outputs of the time it was down, so that subscribers see no gap.
    /// `None` ends the catching up.
    pub(crate) fn set_muted_until(&mut self, until: Option<BTreeMap<&'static str, u64>>) {
        self.muted_until = until;
    }

    /// Messages published while catching up (see [`Outputs::set_muted_until`]).
    pub fn recovered(&self) -> u64 {
        self.recovered
    }

    /// Publishes `msg` on `stream`, which must be one of the stage's declared outputs and whose
    /// schema must be `M`.
    pub fn publish<M: prost::Message + prost::Name>(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        msg: &M,
    ) -> Result<(), StageError> {
        self.publish_keyed(stream, t_ns, self.key_ns(), msg)
    }

    /// [`Self::publish`] under an earlier order key: the key of the event a late answer belongs
    /// to (never above [`Self::key_ns`]). The stage keeps its [`Stage::hold_ns`] at or below
    /// every key it will still publish under, so that keys never decrease along a stream.
    pub fn publish_keyed<M: prost::Message + prost::Name>(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        key_ns: u64,
        msg: &M,
    ) -> Result<(), StageError> {
        if !self.allowed.iter().any(|s| s.name == stream.name) {
            return Err(StageError::Undeclared { stream: stream.name });
        }
        if M::full_name() != stream.schema {
            return Err(StageError::Schema {
                stream: stream.name,
                found: M::full_name(),
                expected: stream.schema,
            });
        }
        if let Some(until) = &self.muted_until {
            match until.get(stream.name) {
                Some(&u) if t_ns > u => self.recovered += 1,
                _ => return Ok(()),
            }
        }
        let key_ns = key_ns.min(self.key_ns());
        match &mut self.sink {
            Sink::Bus(map) => {
                if let Some(p) = map.get_mut(stream.name) {
                    p.publish_keyed(t_ns, key_ns, msg)?;
                }
            }
            Sink::Capture(v) => {
                v.push(Published { stream, t_ns, key_ns, data: msg.encode_to_vec() })
            }
        }
        self.published += 1;
        Ok(())
    }

    /// Messages published so far.
    pub fn published(&self) -> u64 {
        self.published
    }

    /// Captured messages (capture mode), drained.
    pub fn take_captured(&mut self) -> Vec<Published> {
        match &mut self.sink {
            Sink::Capture(v) => std::mem::take(v),
            Sink::Bus(_) => Vec::new(),
        }
    }
}

impl Published {
    /// Decodes the captured message.
    pub fn decode<M: prost::Message + Default>(&self) -> Result<M, prost::DecodeError> {
        M::decode(self.data.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use piggyback_proto::names;

    #[test]
    fn catching_up_publishes_only_what_the_predecessor_had_not() {
        let decls = [OutputDecl::new(&names::POSE), OutputDecl::new(&names::VELOCITY)];
        let mut out = Outputs::capture(&decls);
        // the predecessor published poses up to t = 20; velocities: not recorded
        out.set_muted_until(Some(BTreeMap::from([(names::POSE.name, 20)])));
        for t in [10, 20, 30, 40] {
            out.publish(&names::POSE, t, &pb::Pose2D { t_ns: t, ..Default::default() }).unwrap();
            out.publish(&names::VELOCITY, t, &pb::Velocity2D::default()).unwrap();
        }
        assert_eq!(out.recovered(), 2);
        // live again: everything goes out
        out.set_muted_until(None);
        out.publish(&names::VELOCITY, 50, &pb::Velocity2D::default()).unwrap();
        let got: Vec<(&str, u64)> =
            out.take_captured().iter().map(|p| (p.stream.name, p.t_ns)).collect();
        assert_eq!(got, [("pose", 30), ("pose", 40), ("velocity", 50)]);
    }
}
