//! Hosts a [`Stage`] on the bus — the same loop whether it runs as a thread of the daemon or as
//! its own process (`piggyback stage NAME`).
//!
//! The loop sleeps on the bus [`Waiter`], drains its inputs (IMU, then frames, then other
//! stages' outputs, then the daemon's run control), hands each to the stage, and publishes a
//! `StageStatus` heartbeat on [`names::BUS_HEALTH`] every [`RunnerOptions::heartbeat`]. The
//! daemon's supervisor reads these heartbeats to see gaps, count missed samples across a
//! restart, and spot a hung stage (no heartbeat within its hang timeout).
//!
//! A run's end is delivered only after every sample published before it: the source publishes
//! the `ENDED` control message after its last sample, and the loop drains all data queues once
//! more before it calls [`Stage::on_run_end`].

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use piggyback_proto::names;
use piggyback_proto::pb::{self, run_event, stage_status};
use prost::Message;

use crate::bus::{
    Bus, BusError, BusOptions, FrameSubscriber, ImuSubscriber, OutputPublisher, OutputSubscriber,
    Waiter, is_shared_memory,
};
use crate::stage::{Event, Outputs, Stage, StageError};

/// How a stage is hosted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A thread of the daemon.
    Thread,
    /// Its own process (`piggyback stage NAME --config FILE`).
    Process,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Thread => "thread",
            Mode::Process => "process",
        }
    }
}

/// Runner settings.
#[derive(Debug, Clone)]
pub struct RunnerOptions {
    pub heartbeat: Duration,
    pub mode: Mode,
}

impl Default for RunnerOptions {
    fn default() -> Self {
        Self { heartbeat: Duration::from_millis(100), mode: Mode::Thread }
    }
}

/// How long a stopping stage keeps its publishers alive after its last message.
const LINGER: Duration = Duration::from_millis(200);

struct Counters {
    samples_in: u64,
    frames_in: u64,
    frames_in_place: u64,
    sample_errors: u64,
    last_error: String,
    run_ended: bool,
}

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

struct Host {
    name: String,
    mode: Mode,
    imu: Option<ImuSubscriber>,
    frames: Option<FrameSubscriber>,
    streams: Vec<(&'static names::Stream, OutputSubscriber)>,
    control: OutputSubscriber,
    health: OutputPublisher,
    waiter: Waiter,
    out: Outputs,
    c: Counters,
}

impl Host {
    fn report(&mut self, e: StageError) -> Result<(), StageError> {
        match e {
            StageError::Sample(msg) => {
                self.c.sample_errors += 1;
                if self.c.sample_errors <= 10 || self.c.sample_errors.is_power_of_two() {
                    tracing::warn!(stage = %self.name, count = self.c.sample_errors, "sample rejected: {msg}");
                }
                self.c.last_error = msg;
                Ok(())
            }
            other => Err(other),
        }
    }

    /// Drains the data queues; returns how many events were handled.
    fn drain_data(&mut self, stage: &mut dyn Stage) -> Result<u64, StageError> {
        let mut n = 0;
        while let Some(s) = match self.imu.as_mut() {
            Some(sub) => sub.try_recv()?,
            None => None,
        } {
            n += 1;
            self.c.samples_in += 1;
            if let Err(e) = stage.on_event(&Event::Imu(&s), &mut self.out) {
                self.report(e)?;
            }
        }
        while let Some(f) = match self.frames.as_mut() {
            Some(sub) => sub.try_recv()?,
            None => None,
        } {
            n += 1;
            self.c.samples_in += 1;
            self.c.frames_in += 1;
            let data = f.payload();
            if is_shared_memory(data.as_ptr()) {
                self.c.frames_in_place += 1;
            }
            let ev = Event::Frame { header: f.user_header(), data };
            if let Err(e) = stage.on_event(&ev, &mut self.out) {
                self.report(e)?;
            }
        }
        for i in 0..self.streams.len() {
            loop {
                let (stream, sub) = &mut self.streams[i];
                let stream: &'static names::Stream = stream;
                let Some(m) = sub.try_recv()? else { break };
                n += 1;
                self.c.samples_in += 1;
                let ev = Event::Output { stream, header: m.user_header(), data: m.payload() };
                if let Err(e) = stage.on_event(&ev, &mut self.out) {
                    self.report(e)?;
                }
            }
        }
        Ok(n)
    }

    fn drain_control(&mut self, stage: &mut dyn Stage) -> Result<u64, StageError> {
        let mut n = 0;
        while let Some(m) = self.control.try_recv()? {
            n += 1;
            let ev = match pb::RunEvent::decode(m.payload()) {
                Ok(ev) => ev,
                Err(e) => {
                    tracing::warn!(stage = %self.name, error = %e, "undecodable run-control message");
                    continue;
                }
            };
            match ev.kind() {
                run_event::Kind::Started => {
                    self.c.run_ended = false;
                    let e = Event::RunStarted { run_id: &ev.run_id, t_ns: ev.t_ns };
                    if let Err(e) = stage.on_event(&e, &mut self.out) {
                        self.report(e)?;
                    }
                }
                run_event::Kind::Ended | run_event::Kind::Docked | run_event::Kind::Aborted => {
                    // Everything published before the end is already queued: drain it first.
                    self.drain_data(stage)?;
                    if let Err(e) = stage.on_run_end(&ev.run_id, ev.t_ns, &mut self.out) {
                        self.report(e)?;
                    }
                    self.c.run_ended = true;
                    tracing::info!(stage = %self.name, run = %ev.run_id, "end of run handled");
                }
                run_event::Kind::Unspecified => {}
            }
        }
        Ok(n)
    }

    fn status(&self, stage: &dyn Stage, state: stage_status::State) -> pb::StageStatus {
        let (gaps, missed, first, last) = match &self.imu {
            Some(s) => {
                (s.gaps.gaps, s.gaps.missed, s.gaps.first.unwrap_or(0), s.gaps.last().unwrap_or(0))
            }
            None => (0, 0, 0, 0),
        };
        let (fg, fm) = self.frames.as_ref().map_or((0, 0), |f| (f.gaps.gaps, f.gaps.missed));
        let (og, om) =
            self.streams.iter().fold((0, 0), |(g, m), (_, s)| (g + s.gaps.gaps, m + s.gaps.missed));
        let last_error = stage.health().last_error.unwrap_or_else(|| self.c.last_error.clone());
        pb::StageStatus {
            name: self.name.clone(),
            state: state as i32,
            mode: self.mode.as_str().to_string(),
            pid: std::process::id(),
            restarts: 0,
            samples_in: self.c.samples_in,
            samples_out: self.out.published(),
            gaps: gaps + fg + og,
            samples_missed: missed + fm + om,
            last_error,
            t_ns: now_ns(),
            first_imu_seq: first,
            last_imu_seq: last,
            run_ended: self.c.run_ended,
            frames_in_place: self.c.frames_in_place,
            frames_in: self.c.frames_in,
        }
    }

    fn heartbeat(&mut self, stage: &dyn Stage, state: stage_status::State) -> Result<(), BusError> {
        let st = self.status(stage, state);
        self.health.publish(st.t_ns, &st).map(|_| ())
    }
}

/// Runs `stage` named `name` on the bus until `stop` is set. Returns when the stage has been
/// stopped; a fatal stage error or a bus failure returns `Err` (the supervisor restarts it).
pub fn run_stage(
    name: &str,
    mut stage: Box<dyn Stage>,
    bus_opts: &BusOptions,
    opts: &RunnerOptions,
    stop: Arc<AtomicBool>,
) -> Result<(), StageError> {
    let span = tracing::info_span!("stage", name = %name, mode = opts.mode.as_str());
    let _enter = span.enter();
    let bus = Bus::open(&format!("stage-{name}"), bus_opts)?;
    let inputs = stage.inputs();
    let outputs = stage.outputs();
    let mut host = Host {
        name: name.to_string(),
        mode: opts.mode,
        imu: if inputs.imu { Some(bus.imu_subscriber()?) } else { None },
        frames: if inputs.frames { Some(bus.frame_subscriber()?) } else { None },
        streams: inputs
            .streams
            .iter()
            .map(|s| Ok((*s, bus.stream_subscriber(s)?)))
            .collect::<Result<_, BusError>>()?,
        control: bus.stream_subscriber(&names::CONTROL)?,
        health: bus.output_publisher(names::BUS_HEALTH)?,
        waiter: bus.waiter()?,
        out: Outputs::on_bus(&bus, &outputs)?,
        c: Counters {
            samples_in: 0,
            frames_in: 0,
            frames_in_place: 0,
            sample_errors: 0,
            last_error: String::new(),
            run_ended: false,
        },
    };
    stage.start(&mut host.out)?;
    host.heartbeat(stage.as_ref(), stage_status::State::Running)?;
    tracing::info!(pid = std::process::id(), "stage running");
    let mut last_beat = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        let n = host.drain_data(stage.as_mut())? + host.drain_control(stage.as_mut())?;
        if last_beat.elapsed() >= opts.heartbeat {
            host.heartbeat(stage.as_ref(), stage_status::State::Running)?;
            last_beat = Instant::now();
        }
        if n == 0 {
            let left = opts.heartbeat.saturating_sub(last_beat.elapsed());
            host.waiter.wait(left.max(Duration::from_millis(1)))?;
        }
    }
    host.drain_data(stage.as_mut())?;
    host.drain_control(stage.as_mut())?;
    let stopped = stage.stop(&mut host.out);
    host.heartbeat(stage.as_ref(), stage_status::State::Stopped)?;
    // Linger before the publishers go: a subscriber maps a publisher's grown data segment only
    // when it next receives, and loses the sample if the segment's owner is already gone.
    std::thread::sleep(LINGER);
    tracing::info!(
        samples_in = host.c.samples_in,
        published = host.out.published(),
        "stage stopped"
    );
    stopped
}
