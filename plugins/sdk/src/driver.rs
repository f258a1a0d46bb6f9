//! The one place a stage is driven: every host — the live [`crate::runner`], the
//! [`crate::replay`] engine, the [`crate::harness`] — hands events to a stage through a
//! [`Driver`], so the clock, the ticks, the run bookkeeping and the error policy are the same
//! live and replayed.
//!
//! * **Clock**: before each event the run clock ([`Outputs::now_ns`]) advances to the event's
//!   time (never backwards). It is data time: replay reproduces it exactly.
//! * **Ticks**: a stage with a [`Stage::tick`] period gets [`Event::Tick`] while a run is open,
//!   when the clock crosses a multiple of the period, before the event that crossed it. A gap in
//!   the data longer than several periods gives *one* tick, stamped with the largest multiple
//!   passed (a stage that needs every period handles the gap itself).
//! * **Errors**: a [`StageError::Sample`] is counted, logged (the first ten, then at powers of
//!   two) and the stage goes on; an error that [`StageError::parks`] is returned and the host
//!   parks the stage; any other error is returned and the host restarts the stage.

use std::time::Duration;

use piggyback_proto::names::Stream;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::stage::{Event, Outputs, Published, RunEvent, RunKind, Stage, StageError};

/// What a driver has handed its stage.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DriverCounters {
    /// IMU samples, frames and output messages delivered.
    pub events_in: u64,
    pub imu_in: u64,
    pub frames_in: u64,
    /// Events the stage rejected ([`StageError::Sample`]).
    pub sample_errors: u64,
    /// The last rejection or failure, as text.
    pub last_error: String,
    /// Runs started / ended.
    pub runs_started: u64,
    pub runs_ended: u64,
}

/// A stage and what it needs to be driven.
pub struct Driver {
    name: String,
    stage: Box<dyn Stage>,
    out: Outputs,
    tick_ns: Option<u64>,
    next_tick_ns: Option<u64>,
    run: Option<String>,
    counters: DriverCounters,
}

impl Driver {
    /// Wraps `stage` publishing into `out`, and calls its `start`.
    pub fn new(
        name: &str,
        mut stage: Box<dyn Stage>,
        mut out: Outputs,
    ) -> Result<Self, StageError> {
        stage.start(&mut out)?;
        let tick_ns =
            stage.tick().map(|d: Duration| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX).max(1));
        Ok(Self {
            name: name.to_string(),
            stage,
            out,
            tick_ns,
            next_tick_ns: None,
            run: None,
            counters: DriverCounters::default(),
        })
    }

    /// The stage's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn stage(&self) -> &dyn Stage {
        self.stage.as_ref()
    }

    pub fn outputs(&self) -> &Outputs {
        &self.out
    }

    pub fn outputs_mut(&mut self) -> &mut Outputs {
        &mut self.out
    }

    pub fn counters(&self) -> &DriverCounters {
        &self.counters
    }

    /// The current run, if one is open.
    pub fn run(&self) -> Option<&str> {
        self.run.as_deref()
    }

    /// Captured messages (capture mode), drained.
    pub fn take_captured(&mut self) -> Vec<Published> {
        self.out.take_captured()
    }

    fn handle(&mut self, result: Result<(), StageError>) -> Result<(), StageError> {
        match result {
            Ok(()) => Ok(()),
            Err(StageError::Sample(e)) => {
                self.counters.sample_errors += 1;
                let n = self.counters.sample_errors;
                let text = crate::error_chain(e.as_ref());
                if n <= 10 || n.is_power_of_two() {
                    tracing::warn!(stage = %self.name, count = n, "event rejected: {text}");
                }
                self.counters.last_error = text;
                Ok(())
            }
            Err(e) => {
                self.counters.last_error = crate::error_chain(&e);
                Err(e)
            }
        }
    }

    /// Advances the clock to `t_ns`, delivering a tick first if a boundary was crossed while a
    /// run is open (ticks belong to a run: none between runs, the grid restarts with each run).
    fn advance(&mut self, t_ns: u64) -> Result<(), StageError> {
        if self.run.is_none() {
            self.next_tick_ns = None;
        } else if let Some(period) = self.tick_ns {
            let next = *self.next_tick_ns.get_or_insert_with(|| (t_ns / period + 1) * period);
            if t_ns >= next {
                let at = t_ns / period * period;
                self.next_tick_ns = Some(at + period);
                self.out.set_now(at);
                let r = self.stage.on_event(&Event::Tick { t_ns: at }, &mut self.out);
                self.handle(r)?;
            }
        }
        self.out.set_now(t_ns);
        Ok(())
    }

    fn deliver(&mut self, t_ns: u64, key_ns: u64, ev: &Event<'_>) -> Result<(), StageError> {
        self.out.set_key(key_ns);
        self.advance(t_ns)?;
        self.counters.events_in += 1;
        self.out.progress();
        let r = self.stage.on_event(ev, &mut self.out);
        self.handle(r)
    }

    /// One IMU sample.
    pub fn imu(&mut self, s: &ImuSample) -> Result<(), StageError> {
        self.counters.imu_in += 1;
        self.deliver(s.t_ns, s.t_ns, &Event::Imu(s))
    }

    /// One frame.
    pub fn frame(&mut self, header: &FrameHeader, data: &[u8]) -> Result<(), StageError> {
        self.counters.frames_in += 1;
        self.deliver(header.t_ns, header.t_ns, &Event::Frame { header, data })
    }

    /// One message of another stage's output stream.
    pub fn output(
        &mut self,
        stream: &'static Stream,
        header: &OutputHeader,
        data: &[u8],
    ) -> Result<(), StageError> {
        self.deliver(header.t_ns, header.key_ns, &Event::Output { stream, header, data })
    }

    /// A run event. A start while a run is open ends nothing (the stage sees the new start);
    /// an end for a run that is not open is ignored (a restarted stage hears it twice).
    pub fn run_event(
        &mut self,
        run_id: &str,
        kind: RunKind,
        t_ns: u64,
        reason: &str,
    ) -> Result<(), StageError> {
        self.run_event_keyed(run_id, kind, t_ns, t_ns, reason)
    }

    /// [`Self::run_event`] with the order key it was published under (the time of the sample
    /// it goes before, [`crate::schedule`]).
    pub fn run_event_keyed(
        &mut self,
        run_id: &str,
        kind: RunKind,
        t_ns: u64,
        key_ns: u64,
        reason: &str,
    ) -> Result<(), StageError> {
        self.out.set_key(key_ns);
        if kind.is_end() && self.run.as_deref() != Some(run_id) {
            return Ok(());
        }
        if kind == RunKind::Started && self.run.as_deref() == Some(run_id) {
            return Ok(());
        }
        self.advance(t_ns)?;
        if kind == RunKind::Started {
            self.run = Some(run_id.to_string());
            self.out.set_run(run_id);
            self.counters.runs_started += 1;
        }
        let ev = Event::Run(RunEvent { run_id, kind, t_ns, reason });
        let r = self.stage.on_event(&ev, &mut self.out);
        if kind.is_end() {
            self.run = None;
            self.counters.runs_ended += 1;
            self.out.set_run("");
        }
        self.handle(r)
    }

    /// Calls the stage's `poll` ([`Stage::poll`]).
    pub fn poll(&mut self) -> Result<(), StageError> {
        let r = self.stage.poll(&mut self.out);
        self.handle(r)
    }

    /// The stage's hold on its watermark ([`Stage::hold_ns`]).
    pub fn hold_ns(&self) -> Option<u64> {
        self.stage.hold_ns()
    }

    /// Calls the stage's `stop`.
    pub fn stop(&mut self) -> Result<(), StageError> {
        let r = self.stage.stop(&mut self.out);
        self.handle(r)
    }
}
