//! The `Stage` trait: one job, fed by bus events, publishing results.
//!
//! A stage is copper's lifecycle (`start` / `on_event` / `stop`, only `on_event` required) plus
//! dora's event enum. It never reads the wall clock (time is the `t_ns` of the events it gets),
//! never touches zenoh, and never knows whether it runs as a thread of the daemon or as its own
//! process: [`crate::runner`] hosts it either way, [`crate::harness`] drives it in a unit test.

use std::collections::BTreeMap;

use piggyback_proto::names::Stream;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::bus::{Bus, BusError, OutputPublisher};

/// What a stage is fed. New variants may be added; match with a wildcard arm.
#[derive(Debug)]
#[non_exhaustive]
pub enum Event<'a> {
    /// A raw IMU sample (phone frame).
    Imu(&'a ImuSample),
    /// A camera frame; `data` is the encoded image, in shared memory for the call's duration.
    Frame { header: &'a FrameHeader, data: &'a [u8] },
    /// A protobuf message of another stage's output stream.
    Output { stream: &'static Stream, header: &'a OutputHeader, data: &'a [u8] },
    /// A run began (source started).
    RunStarted { run_id: &'a str, t_ns: u64 },
}

/// The bus inputs of a stage.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Inputs {
    pub imu: bool,
    pub frames: bool,
    pub streams: Vec<&'static Stream>,
}

/// A stage's failure.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StageError {
    /// This event could not be handled; the stage goes on with the next one.
    #[error("{0}")]
    Sample(String),
    /// The stage cannot go on; its host restarts it.
    #[error("fatal: {0}")]
    Fatal(String),
    #[error("stage configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// A stage's own report of its health, merged into its `StageStatus`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Health {
    /// Last error the stage wants shown, if any.
    pub last_error: Option<String>,
}

/// One pipeline stage.
pub trait Stage: Send {
    /// The bus inputs this stage reads.
    fn inputs(&self) -> Inputs;

    /// The output streams this stage publishes.
    fn outputs(&self) -> Vec<&'static Stream>;

    /// Called once before the first event.
    fn start(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        Ok(())
    }

    /// Handles one event.
    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError>;

    /// The end-of-run hook: the source has ended the run (end of a recording, robot docked).
    /// Every event of the run has been delivered before this call.
    fn on_run_end(
        &mut self,
        _run_id: &str,
        _t_ns: u64,
        _out: &mut Outputs,
    ) -> Result<(), StageError> {
        Ok(())
    }

    /// Called once when the host stops the stage.
    fn stop(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        Ok(())
    }

    /// The stage's view of its own health.
    fn health(&self) -> Health {
        Health::default()
    }
}

/// One message captured by [`Outputs`] in capture mode (the test harness).
#[derive(Debug, Clone, PartialEq)]
pub struct Published {
    pub stream: &'static Stream,
    pub t_ns: u64,
    pub data: Vec<u8>,
}

enum Sink {
    Bus(BTreeMap<&'static str, OutputPublisher>),
    Capture(Vec<Published>),
}

/// Where a stage publishes: the bus when hosted, a vector in tests.
pub struct Outputs {
    sink: Sink,
    allowed: Vec<&'static Stream>,
    published: u64,
}

impl Outputs {
    /// Publishers on `bus` for each of `streams`.
    pub fn on_bus(bus: &Bus, streams: &[&'static Stream]) -> Result<Self, BusError> {
        let mut map = BTreeMap::new();
        for s in streams {
            map.insert(s.name, bus.stream_publisher(s)?);
        }
        Ok(Self { sink: Sink::Bus(map), allowed: streams.to_vec(), published: 0 })
    }

    /// Captures into memory (see [`crate::harness`]).
    pub fn capture(streams: &[&'static Stream]) -> Self {
        Self { sink: Sink::Capture(Vec::new()), allowed: streams.to_vec(), published: 0 }
    }

    /// Publishes `msg` on `stream`, which must be one of the stage's declared outputs and whose
    /// schema must be `M`.
    pub fn publish<M: prost::Message + prost::Name>(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        msg: &M,
    ) -> Result<(), StageError> {
        if !self.allowed.iter().any(|s| s.name == stream.name) {
            return Err(StageError::Fatal(format!(
                "publishes on {:?}, which is not among its declared outputs",
                stream.name
            )));
        }
        if M::full_name() != stream.schema {
            return Err(StageError::Fatal(format!(
                "publishes {} on {:?}, whose schema is {}",
                M::full_name(),
                stream.name,
                stream.schema
            )));
        }
        match &mut self.sink {
            Sink::Bus(map) => {
                if let Some(p) = map.get_mut(stream.name) {
                    p.publish(t_ns, msg)?;
                }
            }
            Sink::Capture(v) => v.push(Published { stream, t_ns, data: msg.encode_to_vec() }),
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
