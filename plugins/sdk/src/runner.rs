//! Hosts a [`Stage`] on the bus — the same loop whether it runs as a thread of the daemon or as
//! its own process (`piggyback stage NAME`, or a third-party executable calling
//! [`run_stage`]), and the same [`Driver`] as the replay engine.
//!
//! The loop sleeps on the bus [`Waiter`], takes what may go of its inputs (run control, IMU,
//! frames and other stages' outputs) and hands each to the driver. A thread of its own
//! publishes a `StageStatus` heartbeat on [`names::BUS_HEALTH`] every
//! [`RunnerOptions::heartbeat`], from before the stage starts until it stops, whatever the loop
//! is doing: its counters (refreshed by the loop as often), its declared output streams (the
//! recorder and the fleet bridge route those), its state (Starting, Recovering, Running), its
//! progress, whether the loop is idle ([`crate::liveness`]) and its watermark. The daemon's
//! supervisor reads these heartbeats to count missed samples across a restart and to tell a
//! busy stage from a hung one; the other stages read the watermarks.
//!
//! **Order** ([`crate::schedule`], the same rule as the replay engine's): the inputs are merged
//! by order key, and a head goes only when no input without one can still bring an item that
//! goes before it. What the source published before an item that arrived is in its queue by
//! then (it publishes in key order), so the keys seen bound the source's streams; the source's
//! heartbeats (`source`, every few ms while it plays, `u64::MAX` at the end of its input) say
//! more when nothing comes; the run events are bounded by the run segmentation's heartbeat
//! (`runs`, [`crate::runs::live`]) and a stage's stream by its producer's (each told at once
//! when it moves, at most every 5 ms). So a stage never handles samples of a run before its
//! start nor after its end, and a stage with two inputs sees the same order whether its
//! producers lag or not. A stream no
//! stage here declares within [`schedule::PRODUCER_WAIT`] of the start, or whose producer
//! stopped, parked or fell silent, is not waited for. When the host stops, what is queued is
//! handed on in key order without waiting.
//!
//! **Restart without losing the run**: with [`RunnerOptions::history`] (the daemon passes the
//! recording it is writing) a (re)started stage first rebuilds its state by replaying the
//! current run from that recording through the same driver, its outputs muted (they were
//! published already), then goes on live, skipping live samples the history already held. It
//! waits up to [`HISTORY_WAIT`] for the recorder to flush the samples between the history's end
//! and the first live sample; what is still missing is the counted gap. A stage that crashes
//! costs a gap, not the run. Without a recording the stage starts from scratch (logged).
//!
//! **Fatal errors park**: [`run_stage`] returns the error; [`RunOutcome`] tells the host
//! whether to restart (a crash, a bus failure) or park (a fatal or configuration error, which
//! a restart would repeat). A process host exits with [`EXIT_PARKED`] so the supervisor knows.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb::{self, stage_status};
use piggyback_proto::shm::{ImuSample, OutputHeader};
use prost::Message;
use serde::Deserialize as _;

use crate::bus::{
    Bus, BusError, BusOptions, FrameSample, FrameSubscriber, ImuSubscriber, OutputPublisher,
    OutputSample, OutputSubscriber, Waiter, is_shared_memory,
};
use crate::driver::Driver;
use crate::input::{self, Flow, Input, ReadOptions};
use crate::liveness::Liveness;
use crate::schedule::{self, Control, Keyed, Merge, Producers};
use crate::stage::{OutputDecl, Outputs, RunKind, Stage, StageError};

/// Exit status of a stage process parked by a fatal error (the supervisor does not restart it).
pub const EXIT_PARKED: i32 = 5;

/// How long a restarted stage waits for the recorder to flush the samples it missed.
pub const HISTORY_WAIT: Duration = Duration::from_secs(3);

/// How a stage is hosted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// A thread of the daemon.
    Thread,
    /// Its own process (`piggyback stage NAME --config FILE`, or an executable of its own).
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
    /// The recording of the current run, to rebuild the stage's state from at start.
    pub history: Option<PathBuf>,
}

impl Default for RunnerOptions {
    fn default() -> Self {
        Self { heartbeat: Duration::from_millis(100), mode: Mode::Thread, history: None }
    }
}

/// The history has caught up with the live queue when its newest sample is this close to the
/// first live one (three sample periods at 50 Hz: one lost sample is not worth waiting for).
const CAUGHT_UP_NS: u64 = 60_000_000;

/// How much of the data before the current run's start a restarted stage is fed (between runs
/// the stages see the samples on the dock; the orientation filter converges there).
const WARM_UP_NS: u64 = 30_000_000_000;

/// The shortest spacing of the heartbeats that tell a watermark that moved.
const IMMEDIATE: Duration = Duration::from_millis(5);

/// How often a stage holding its watermark for answers still out is polled when no event
/// comes ([`crate::Stage::poll`]).
const POLL_HELD: Duration = Duration::from_millis(2);

/// How long a stopping stage keeps its publishers alive after its last message.
const LINGER: Duration = Duration::from_millis(200);

struct Host {
    name: String,
    mode: Mode,
    imu: Option<ImuSubscriber>,
    frames: Option<FrameSubscriber>,
    streams: Vec<(&'static names::Stream, OutputSubscriber)>,
    control: OutputSubscriber,
    beat: Arc<Beat>,
    waiter: Waiter,
    decls: Vec<OutputDecl>,
    frames_in_place: u64,
    /// Sequence numbers of the first and last live IMU sample handled.
    first_seq: Option<u64>,
    last_seq: Option<u64>,
    run_ended: bool,
    recovered: u64,
    /// Live samples the history already held are skipped: the newest history time per input.
    skip_imu_until: Option<u64>,
    skip_frames_until: Option<u64>,
    skip_outputs_until: Option<u64>,
    /// IMU samples taken off the queue while waiting for the history.
    early: VecDeque<ImuSample>,
    /// Run events read from the control queue and not yet handed on.
    control_q: VecDeque<Control>,
    /// The heads of the inputs: control, IMU, frames, then the streams ([`crate::schedule`]).
    merge: Merge<Item>,
    /// The producers' watermarks, from the heartbeats.
    health: OutputSubscriber,
    producers: Producers,
    /// The largest key received on any input, and per stream the last key received.
    seen_ns: u64,
    last_key: Vec<u64>,
}

/// The head of one of a host's input queues.
enum Item {
    Control(Control),
    Imu(ImuSample),
    Frame(FrameSample),
    Output(OutputSample),
}

impl Keyed for Item {
    fn key_ns(&self) -> u64 {
        match self {
            Item::Control(c) => c.key_ns,
            Item::Imu(s) => s.t_ns,
            Item::Frame(f) => f.user_header().t_ns,
            Item::Output(m) => m.user_header().key_ns,
        }
    }
}

/// Merge inputs before the streams: control, IMU, frames.
const FIRST_STREAM: usize = 3;

impl Host {
    fn imu_sample(&mut self, d: &mut Driver, s: &ImuSample) -> Result<(), StageError> {
        if self.skip_imu_until.is_some_and(|t| s.t_ns <= t) {
            return Ok(());
        }
        self.first_seq.get_or_insert(s.seq);
        self.last_seq = Some(s.seq);
        d.imu(s)
    }

    /// The next item of input `k` off its queue (see [`FIRST_STREAM`]).
    fn fill(&mut self, k: usize) -> Result<Option<Item>, BusError> {
        let item = match k {
            0 => {
                self.read_control()?;
                self.control_q.pop_front().map(Item::Control)
            }
            1 => match self.early.pop_front() {
                Some(s) => Some(Item::Imu(s)),
                None => match self.imu.as_mut() {
                    Some(sub) => sub.try_recv()?.map(Item::Imu),
                    None => None,
                },
            },
            2 => match self.frames.as_mut() {
                Some(sub) => sub.try_recv()?.map(Item::Frame),
                None => None,
            },
            k => self.streams[k - FIRST_STREAM].1.try_recv()?.map(Item::Output),
        };
        if let Some(it) = &item {
            let key = it.key_ns();
            self.seen_ns = self.seen_ns.max(key);
            if k >= FIRST_STREAM {
                self.last_key[k - FIRST_STREAM] = key;
            }
        }
        Ok(item)
    }

    /// Reads the producers' heartbeats.
    fn read_health(&mut self) -> Result<(), BusError> {
        let now = Instant::now();
        while let Some(m) = self.health.try_recv()? {
            if let Ok(st) = pb::StageStatus::decode(m.payload()) {
                self.producers.observe(&st, now);
            }
        }
        Ok(())
    }

    /// The watermark of input `k`, given `seen`: the largest key received before the queues
    /// were last polled. Whatever the source published before an item that was received is
    /// in its queue by then (it publishes in key order), so the source's streams are complete
    /// through `seen − 1`; its heartbeats say more when nothing comes. The control stream: the
    /// run segmentation's heartbeat ([`crate::runs::live`]). A stage's stream: its producer's
    /// heartbeat, or the key it last sent − 1.
    ///
    /// An input the stage does not read (the IMU of a stage of frames and poses) is complete:
    /// it never holds a head back. (It once did: a stage of frames waited on the IMU's
    /// watermark, which only the source's heartbeat moves, while the source, blocked on that
    /// stage's full frame queue, could not beat — 20 s stalled and 5 s of frames dropped.)
    fn complete(&self, k: usize, seen: u64, now: Instant) -> u64 {
        let source = self.producers.source_ns();
        match k {
            1 if self.imu.is_none() && self.early.is_empty() => u64::MAX,
            2 if self.frames.is_none() => u64::MAX,
            0 => self.producers.control_ns(now),
            1 | 2 => source.max(seen.saturating_sub(1)),
            k => {
                let stream = self.streams[k - FIRST_STREAM].0;
                let last = self.last_key[k - FIRST_STREAM].saturating_sub(1);
                if stream.is_stage_output() {
                    self.producers.stream_ns(stream.name, now).max(last)
                } else {
                    source.max(seen.saturating_sub(1)).max(last)
                }
            }
        }
    }

    /// Hands on the items that may go, in key order across the inputs under their watermarks
    /// ([`crate::schedule`]); with `flush` (the host stops: nothing more comes) every item
    /// queued. Returns how many items were handled; updates the stage's own watermark.
    fn drain_data(&mut self, d: &mut Driver, flush: bool) -> Result<u64, StageError> {
        let mut n = 0;
        self.read_health()?;
        // answers that came in since (a provider's threads): published before the stage's
        // watermark is told again
        d.poll()?;
        let mut merge = std::mem::replace(&mut self.merge, Merge::new(0));
        let result = (|| -> Result<(), StageError> {
            loop {
                merge.fill(|k| self.fill(k))?;
                // What arrived before this second look is all in the queues now.
                let seen = self.seen_ns;
                merge.fill(|k| self.fill(k))?;
                let now = Instant::now();
                let next = if flush {
                    merge.take(|_| u64::MAX)
                } else {
                    merge.take(|k| self.complete(k, seen, now))
                };
                let Some((k, item)) = next else {
                    let through = schedule::held(
                        schedule::complete_through(
                            d.outputs().key_ns(),
                            merge.next_key(|k| self.complete(k, seen, now)),
                        ),
                        d.hold_ns(),
                    );
                    self.beat.live.set_complete(through);
                    return Ok(());
                };
                n += 1;
                self.hand_on(d, k, item)?;
            }
        })();
        self.merge = merge;
        result.map(|()| n)
    }

    fn hand_on(&mut self, d: &mut Driver, k: usize, item: Item) -> Result<(), StageError> {
        match item {
            Item::Control(c) => self.control_event(d, &c)?,
            Item::Imu(s) => self.imu_sample(d, &s)?,
            Item::Frame(f) => {
                let header = *f.user_header();
                if self.skip_frames_until.is_some_and(|t| header.t_ns <= t) {
                    return Ok(());
                }
                let data = f.payload();
                if is_shared_memory(data.as_ptr()) {
                    self.frames_in_place += 1;
                }
                d.frame(&header, data)?;
            }
            Item::Output(m) => {
                let stream: &'static names::Stream = self.streams[k - FIRST_STREAM].0;
                if self.skip_outputs_until.is_some_and(|t| m.user_header().t_ns <= t) {
                    return Ok(());
                }
                d.output(stream, m.user_header(), m.payload())?;
            }
        }
        Ok(())
    }

    fn control_event(&mut self, d: &mut Driver, c: &Control) -> Result<(), StageError> {
        let ev = &c.event;
        let Some(kind) = RunKind::from_pb(ev.kind()) else { return Ok(()) };
        let open = d.run() == Some(ev.run_id.as_str());
        d.run_event_keyed(&ev.run_id, kind, ev.t_ns, c.key_ns, &ev.reason)?;
        if kind.is_end() {
            if open {
                tracing::info!(stage = %self.name, run = %ev.run_id, kind = kind.as_str(), "end of run handled");
            }
            // between runs (a stage restarted on the dock hears the last end again): ended too
            if open || d.run().is_none() {
                self.run_ended = true;
            }
        } else {
            self.run_ended = false;
        }
        Ok(())
    }

    /// Reads the control queue into `control_q`; returns how many messages it read.
    fn read_control(&mut self) -> Result<u64, BusError> {
        let mut n = 0;
        while let Some(m) = self.control.try_recv()? {
            n += 1;
            match pb::RunEvent::decode(m.payload()) {
                Ok(event) => {
                    self.control_q.push_back(Control { event, key_ns: m.user_header().key_ns })
                }
                Err(e) => {
                    tracing::warn!(stage = %self.name, error = %e, "undecodable run-control message")
                }
            }
        }
        Ok(n)
    }

    fn status(&self, d: &Driver, state: stage_status::State) -> pb::StageStatus {
        let (mut gaps, mut missed) = match &self.imu {
            Some(s) => (s.gaps.gaps, s.gaps.missed),
            None => (0, 0),
        };
        if let Some(f) = &self.frames {
            gaps += f.gaps.gaps;
            missed += f.gaps.missed;
        }
        for (_, s) in &self.streams {
            gaps += s.gaps.gaps;
            missed += s.gaps.missed;
        }
        let c = d.counters();
        let health = d.stage().health();
        let last_error = health.last_error.unwrap_or_else(|| c.last_error.clone());
        pb::StageStatus {
            name: self.name.clone(),
            state: state as i32,
            mode: self.mode.as_str().to_string(),
            pid: std::process::id(),
            restarts: 0,
            samples_in: c.events_in.saturating_sub(self.recovered),
            samples_out: d.outputs().published(),
            gaps,
            samples_missed: missed,
            last_error,
            t_ns: d.outputs().now_ns(),
            first_imu_seq: self.first_seq.unwrap_or(0),
            last_imu_seq: self.last_seq.unwrap_or(0),
            run_ended: self.run_ended,
            frames_in_place: self.frames_in_place,
            frames_in: c.frames_in,
            outputs: self.decls.iter().map(OutputDecl::to_pb).collect(),
            samples_recovered: self.recovered,
            outputs_recovered: d.outputs().recovered(),
            sample_errors: c.sample_errors,
            figures: health.figures.into_iter().collect(),
            progress: self.beat.live.progress(),
            idle: self.beat.live.idle(),
            complete_ns: self.beat.live.complete(),
        }
    }

    /// Sets the state and publishes a heartbeat now (a change of state).
    fn heartbeat(&mut self, d: &Driver, state: stage_status::State) -> Result<(), BusError> {
        self.beat.live.set_state(state);
        let st = self.status(d, state);
        self.beat.publish(st)
    }

    /// Hands the heartbeat thread a fresh picture of the counters (it beats with the latest).
    fn refresh(&mut self, d: &Driver) {
        let st = self.status(d, self.beat.live.state());
        *self.beat.snapshot.lock().unwrap_or_else(PoisonError::into_inner) = st;
    }

    /// Hands on the queued run events keyed at or before an item keyed `key_ns` (history).
    fn apply_due(&mut self, d: &mut Driver, key_ns: u64) -> Result<(), StageError> {
        while self.control_q.front().is_some_and(|c| c.key_ns <= key_ns) {
            if let Some(c) = self.control_q.pop_front() {
                self.control_event(d, &c)?;
            }
        }
        Ok(())
    }

    /// Rebuilds the stage's state from the run in `path` (see the module docs).
    fn recover(&mut self, d: &mut Driver, path: &Path) -> Result<(), StageError> {
        if !path.exists() {
            return Ok(());
        }
        let began = Instant::now();
        let inputs = d.stage().inputs();
        // The recording holds the bus's samples, already at the stages' rate.
        let mut opts = ReadOptions {
            frames: inputs.frames,
            streams: inputs.streams.clone(),
            gap_s: None,
            imu_rate_hz: None,
        };
        opts.streams.push(&names::CONTROL);
        // Pass 1: where does the current run start (message index, run-clock time)? And, per
        // recorded output of the stage, the newest its previous incarnation published: what
        // the history recomputes beyond it is published (the time the stage was down).
        let own: Vec<&'static piggyback_proto::names::Stream> =
            self.decls.iter().filter(|d| d.record).map(|d| d.stream).collect();
        let mut published: BTreeMap<&'static str, u64> = own.iter().map(|s| (s.name, 0)).collect();
        let mut first_opts = opts.clone();
        first_opts.streams.extend(own.iter().copied());
        let mut history = History::default();
        let first_pass = input::read_inputs(path, &first_opts, &mut |at, input, _| {
            if let Input::Output { stream, t_ns, .. } = &input
                && let Some(p) = published.get_mut(stream.name)
            {
                *p = (*p).max(*t_ns);
                return Ok(Flow::Continue(()));
            }
            if let Input::Output { stream, data, .. } = &input
                && stream.name == names::CONTROL.name
                && let Ok(ev) = pb::RunEvent::decode(data.as_slice())
            {
                history.note_event(at, &ev);
            }
            Ok(Flow::Continue(()))
        });
        let Ok(_) = first_pass else {
            tracing::info!(stage = %self.name, "no readable history yet: starting from scratch");
            return Ok(());
        };
        if history.start.is_none() {
            tracing::info!(stage = %self.name, "no open run in the history: starting from scratch");
            return Ok(());
        }
        self.beat.live.set_state(stage_status::State::Recovering);
        let deadline = Instant::now() + HISTORY_WAIT;
        let published_until = published.clone();
        d.outputs_mut().set_muted_until(Some(published));
        let result = loop {
            // Pass 2: feed the run (the part not fed yet).
            let mut failure = None;
            let read = input::read_inputs(path, &opts, &mut |at, input, _| {
                match history.take(at, &input) {
                    Take::Skip => return Ok(Flow::Continue(())),
                    Take::Control(ev) => {
                        self.control_q.push_back(Control::recorded(ev));
                        return Ok(Flow::Continue(()));
                    }
                    Take::Feed => {}
                }
                self.recovered += 1;
                let r = match &input {
                    Input::Imu(s) => self.apply_due(d, s.t_ns).and_then(|()| d.imu(s)),
                    Input::Frame { header, data } => {
                        self.apply_due(d, header.t_ns).and_then(|()| d.frame(header, data))
                    }
                    Input::Output { stream, t_ns, seq, data } => {
                        let header = OutputHeader::at(*t_ns, *seq);
                        self.apply_due(d, *t_ns).and_then(|()| d.output(stream, &header, data))
                    }
                };
                match r {
                    Ok(()) => Ok(Flow::Continue(())),
                    Err(e) => {
                        failure = Some(e);
                        Ok(Flow::Break(()))
                    }
                }
            });
            if let Some(e) = failure {
                break Err(e);
            }
            if let Err(e) = read {
                tracing::warn!(stage = %self.name, "history: {}", crate::error_chain(&e));
            }
            // Has the history caught up with the live queue?
            if let Some(sub) = self.imu.as_mut() {
                while let Some(s) = sub.try_recv()? {
                    self.early.push_back(s);
                }
            }
            let live_first = self.early.front().map(|s| s.t_ns);
            let caught_up = match (history.fed_until, live_first) {
                (Some(h), Some(l)) => h + CAUGHT_UP_NS >= l,
                _ => self.imu.is_none(),
            };
            if caught_up || Instant::now() >= deadline {
                break Ok(());
            }
            // waiting for the recorder is work in progress, not a hang
            self.beat.live.tick();
            std::thread::sleep(Duration::from_millis(250));
        };
        d.outputs_mut().set_muted_until(None);
        result?;
        self.skip_imu_until = history.fed_until;
        self.skip_frames_until = history.frames_until;
        self.skip_outputs_until = history.outputs_until;
        tracing::info!(
            stage = %self.name,
            recovered = self.recovered,
            history_until_ns = history.fed_until.unwrap_or(0),
            live_from_ns = self.early.front().map_or(0, |s| s.t_ns),
            took_s = began.elapsed().as_secs_f64(),
            "state rebuilt from the run's recording"
        );
        let down = d.outputs().recovered();
        if down > 0 {
            tracing::info!(
                stage = %self.name,
                published = down,
                after = ?published_until,
                "published the outputs recomputed for the time the stage was down"
            );
        }
        Ok(())
    }
}

/// What of a recording a (re)started stage is fed to rebuild its state — the half of
/// [`Host::recover`] that is logic, not I/O (see the module docs): the current run, its own
/// events from its start, its data from a warm-up before it; and, read again (the recorder has
/// flushed more), nothing twice.
#[derive(Debug, Default)]
struct History {
    /// The current run's start: the index of its `Started` event in the recording, its time.
    start: Option<(u64, u64)>,
    /// The newest time fed of each kind of data, and the index of the last run event taken.
    fed_until: Option<u64>,
    frames_until: Option<u64>,
    outputs_until: Option<u64>,
    control_until: Option<u64>,
}

/// What [`History::take`] makes of a recorded input.
#[derive(Debug, PartialEq)]
enum Take {
    Skip,
    /// A run event of the current run, to queue as live ones are.
    Control(pb::RunEvent),
    /// Data to feed the stage.
    Feed,
}

impl History {
    /// First pass: the recording's run event `ev` at index `at`. A start opens the current run,
    /// an end closes it.
    fn note_event(&mut self, at: u64, ev: &pb::RunEvent) {
        match RunKind::from_pb(ev.kind()) {
            Some(RunKind::Started) => self.start = Some((at, ev.t_ns)),
            Some(_) => self.start = None,
            None => {}
        }
    }

    /// Second pass (and every re-read): what to do with the recorded `input` at index `at`.
    fn take(&mut self, at: u64, input: &Input) -> Take {
        let Some((start_at, start_t)) = self.start else { return Take::Skip };
        let control = match input {
            Input::Output { stream, data, .. } if stream.name == names::CONTROL.name => Some(data),
            _ => None,
        };
        // The run's own events from its start; its data from a warm-up before it (the samples
        // a stage sees on the dock, between runs: VQF converges there).
        if at < start_at && (control.is_some() || input.t_ns() + WARM_UP_NS < start_t) {
            return Take::Skip;
        }
        // Run events queue up as live ones do and go before the first item of their key or
        // later, whatever order the recorder wrote them in.
        if let Some(data) = control {
            if self.control_until.is_some_and(|c| at <= c) {
                return Take::Skip;
            }
            self.control_until = Some(at);
            return pb::RunEvent::decode(data.as_slice()).map_or(Take::Skip, Take::Control);
        }
        let until = match input {
            Input::Imu(_) => &mut self.fed_until,
            Input::Frame { .. } => &mut self.frames_until,
            Input::Output { .. } => &mut self.outputs_until,
        };
        let t = input.t_ns();
        if until.is_some_and(|u| t <= u) {
            return Take::Skip;
        }
        *until = Some(t);
        Take::Feed
    }
}

/// The heartbeat thread's half of a host: the health publisher, the latest picture of the
/// counters, and the liveness each beat is stamped with ([`crate::liveness`]).
struct Beat {
    publisher: Mutex<OutputPublisher>,
    snapshot: Mutex<pb::StageStatus>,
    live: Arc<Liveness>,
}

impl Beat {
    /// Publishes `st` now and keeps it as the picture the thread beats with.
    fn publish(&self, mut st: pb::StageStatus) -> Result<(), BusError> {
        cut_text(&mut st.last_error, names::MAX_ERROR_BYTES);
        let r = self.publisher.lock().unwrap_or_else(PoisonError::into_inner).publish(st.t_ns, &st);
        *self.snapshot.lock().unwrap_or_else(PoisonError::into_inner) = st;
        r.map(|_| ())
    }

    /// One beat of the thread: the latest picture, with the liveness as it is now.
    fn beat(&self) -> Result<(), BusError> {
        let mut st = self.snapshot.lock().unwrap_or_else(PoisonError::into_inner).clone();
        st.state = self.live.state() as i32;
        st.progress = self.live.progress();
        st.idle = self.live.idle();
        st.complete_ns = self.live.complete();
        self.publisher.lock().unwrap_or_else(PoisonError::into_inner).publish(st.t_ns, &st)?;
        Ok(())
    }
}

/// Cuts `text` to at most `max` bytes at a character boundary, marking the cut with `…`.
fn cut_text(text: &mut String, max: usize) {
    if text.len() <= max {
        return;
    }
    let mark = "…";
    let mut end = max.saturating_sub(mark.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    text.truncate(end);
    text.push_str(mark);
}

/// Beats every `period` on a thread of its own, from before the stage starts until dropped.
struct BeatThread {
    stop: Arc<AtomicBool>,
    join: Option<std::thread::JoinHandle<()>>,
}

impl BeatThread {
    fn start(name: &str, beat: Arc<Beat>, period: Duration) -> Result<Self, StageError> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let span = tracing::Span::current();
        let join = std::thread::Builder::new()
            .name(format!("{name}-heartbeat"))
            .spawn(move || {
                let _enter = span.enter();
                let mut failures = 0u64;
                while !flag.load(Ordering::Relaxed) {
                    if let Err(e) = beat.beat() {
                        failures += 1;
                        if failures.is_power_of_two() {
                            tracing::warn!(failures, "heartbeat not sent: {e}");
                        }
                    }
                    std::thread::sleep(period);
                }
            })
            .map_err(StageError::fatal)?;
        Ok(Self { stop, join: Some(join) })
    }
}

impl Drop for BeatThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
    }
}

/// How [`run_stage`] ended, for its host.
#[derive(Debug)]
pub enum RunOutcome {
    /// Stopped on request.
    Stopped,
    /// A fatal error: do not restart (the error says why).
    Parked(StageError),
}

/// Runs `stage` named `name` on the bus until `stop` is set. `Ok(Stopped)` when stopped;
/// `Ok(Parked(e))` when a fatal error parked it (its last heartbeat says so); `Err` for a
/// failure a restart may cure (bus, a non-fatal stage error escaping its handler).
pub fn run_stage(
    name: &str,
    stage: Box<dyn Stage>,
    bus_opts: &BusOptions,
    opts: &RunnerOptions,
    stop: Arc<AtomicBool>,
) -> Result<RunOutcome, StageError> {
    run_built(name, move || Ok(stage), bus_opts, opts, stop)
}

/// [`run_stage`] for a stage that `build` makes once the host's heartbeats are going (state
/// Starting): a stage that takes long to build — a model to load — is not taken for hung. A
/// build error is a configuration error: it parks the stage (a restart would repeat it).
pub fn run_built(
    name: &str,
    build: impl FnOnce() -> Result<Box<dyn Stage>, crate::BoxError>,
    bus_opts: &BusOptions,
    opts: &RunnerOptions,
    stop: Arc<AtomicBool>,
) -> Result<RunOutcome, StageError> {
    let span = tracing::info_span!("stage", name = %name, mode = opts.mode.as_str());
    let _enter = span.enter();
    let bus = Bus::open(&format!("stage-{name}"), bus_opts)?;
    let beat = Arc::new(Beat {
        publisher: Mutex::new(bus.health_publisher()?),
        snapshot: Mutex::new(pb::StageStatus {
            name: name.to_string(),
            state: stage_status::State::Starting as i32,
            mode: opts.mode.as_str().to_string(),
            pid: std::process::id(),
            ..Default::default()
        }),
        live: Arc::new(Liveness::default()),
    });
    let _beating = BeatThread::start(name, beat.clone(), opts.heartbeat)?;
    let parked = |e: StageError| -> Result<RunOutcome, StageError> {
        tracing::error!("cannot start: {}", crate::error_chain(&e));
        let st = pb::StageStatus {
            name: name.to_string(),
            state: stage_status::State::Parked as i32,
            mode: opts.mode.as_str().to_string(),
            pid: std::process::id(),
            last_error: crate::error_chain(&e),
            ..Default::default()
        };
        beat.live.set_state(stage_status::State::Parked);
        beat.publish(st)?;
        std::thread::sleep(LINGER);
        Ok(RunOutcome::Parked(e))
    };
    let stage = match build() {
        Ok(s) => s,
        Err(e) => {
            let why = format!("configuration: {}", crate::error_chain(e.as_ref()));
            return parked(StageError::config(why));
        }
    };
    let inputs = stage.inputs();
    let decls = stage.outputs();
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
        beat: beat.clone(),
        waiter: bus.waiter()?,
        decls: decls.clone(),
        frames_in_place: 0,
        first_seq: None,
        last_seq: None,
        run_ended: false,
        recovered: 0,
        skip_imu_until: None,
        skip_frames_until: None,
        skip_outputs_until: None,
        early: VecDeque::new(),
        control_q: VecDeque::new(),
        merge: Merge::new(FIRST_STREAM + inputs.streams.len()),
        health: bus.health_subscriber()?,
        producers: Producers::new(Instant::now()),
        seen_ns: 0,
        last_key: vec![0; inputs.streams.len()],
    };
    let mut out = Outputs::on_bus(&bus, &decls)?;
    out.set_liveness(beat.live.clone());
    let mut d = match Driver::new(name, stage, out) {
        Ok(d) => d,
        Err(e) if e.parks() => return parked(e),
        Err(e) => return Err(e),
    };
    host.refresh(&d);
    let result = (|| -> Result<(), StageError> {
        if let Some(h) = &opts.history {
            host.recover(&mut d, h)?;
        }
        host.heartbeat(&d, stage_status::State::Running)?;
        tracing::info!(pid = std::process::id(), "stage running");
        let mut last_beat = Instant::now();
        let mut last_complete = 0;
        while !stop.load(Ordering::Relaxed) {
            let n = host.drain_data(&mut d, false)?;
            let complete = host.beat.live.complete();
            // A watermark that moved is told at once (consumers wait on it), not at the next
            // beat; but at most every IMMEDIATE.
            let tell = complete > last_complete && last_beat.elapsed() >= IMMEDIATE;
            if tell || last_beat.elapsed() >= opts.heartbeat {
                host.refresh(&d);
                if tell {
                    host.beat.beat()?;
                }
                last_complete = complete;
                last_beat = Instant::now();
            }
            if n == 0 {
                let mut left = opts.heartbeat.saturating_sub(last_beat.elapsed());
                if d.hold_ns().is_some() {
                    // answers are out: looked for every POLL_HELD (Stage::poll)
                    left = left.min(POLL_HELD);
                }
                host.beat.live.set_idle(true);
                let woke = host.waiter.wait(left.max(Duration::from_millis(1)));
                host.beat.live.set_idle(false);
                woke?;
            }
        }
        host.drain_data(&mut d, true)?;
        d.stop()
    })();
    match result {
        Ok(()) => {
            host.heartbeat(&d, stage_status::State::Stopped)?;
            // Linger before the publishers go: a subscriber maps a publisher's grown data
            // segment only when it next receives, and loses the sample if its owner is gone.
            std::thread::sleep(LINGER);
            let c = d.counters();
            tracing::info!(
                events_in = c.events_in,
                published = d.outputs().published(),
                "stage stopped"
            );
            Ok(RunOutcome::Stopped)
        }
        Err(e) if e.parks() => {
            tracing::error!("parked: {}", crate::error_chain(&e));
            host.heartbeat(&d, stage_status::State::Parked)?;
            std::thread::sleep(LINGER);
            Ok(RunOutcome::Parked(e))
        }
        Err(e) => Err(e),
    }
}

/// The process entry of a stage executable: runs `stage` until SIGTERM/SIGINT (the caller
/// installs the handlers on `stop`) and maps the outcome to an exit status: 0 stopped,
/// [`EXIT_PARKED`] parked, 1 failed.
pub fn exit_status(r: &Result<RunOutcome, StageError>) -> i32 {
    match r {
        Ok(RunOutcome::Stopped) => 0,
        Ok(RunOutcome::Parked(_)) => EXIT_PARKED,
        Err(e) => {
            tracing::error!("{}", crate::error_chain(e));
            1
        }
    }
}

/// Environment a supervisor hands a stage executable (see [`stage_main`]).
pub mod env {
    /// The stage's `name` in the daemon config.
    pub const NAME: &str = "PIGGYBACK_STAGE_NAME";
    /// The daemon's effective config (TOML): `[bus]`, `[supervisor]`, `[[stages]]`.
    pub const CONFIG: &str = "PIGGYBACK_STAGE_CONFIG";
    /// The recording of the current run ([`super::RunnerOptions::history`]), if any.
    pub const HISTORY: &str = "PIGGYBACK_STAGE_HISTORY";
    /// `text` or `json`: the daemon's log format.
    pub const LOG_FORMAT: &str = "PIGGYBACK_LOG_FORMAT";
}

/// Why a stage process could not read what its supervisor handed it.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LaunchError {
    #[error(
        "{var} is not set: a stage executable is started by the piggyback supervisor (`[[stages]] kind = \"external\"`)"
    )]
    Env { var: &'static str },
    #[error("{path}: cannot read the daemon config")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {key}: {message}")]
    Config { path: PathBuf, key: String, message: String },
}

/// What a stage process needs from the daemon's effective config.
#[derive(Debug, Clone)]
pub struct Launch {
    pub name: String,
    /// The section's `kind` (empty when it names none): which built-in stage a host builds.
    pub kind: String,
    pub bus: BusOptions,
    pub options: RunnerOptions,
    /// The stage's own `[stages.config]` table.
    pub config: toml::Table,
}

impl Launch {
    /// Reads the stage `name`'s settings from the daemon config at `path`.
    pub fn from_config(name: &str, path: &Path, mode: Mode) -> Result<Self, LaunchError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| LaunchError::Read { path: path.to_path_buf(), source })?;
        let bad = |key: &str, message: String| LaunchError::Config {
            path: path.to_path_buf(),
            key: key.to_string(),
            message,
        };
        let table: toml::Table =
            text.parse().map_err(|e: toml::de::Error| bad("(file)", e.message().to_string()))?;
        let bus = match table.get("bus") {
            Some(v) => BusOptions::deserialize(v.clone()).map_err(|e| bad("bus", e.to_string()))?,
            None => BusOptions::default(),
        };
        let heartbeat = table
            .get("supervisor")
            .and_then(|s| s.get("heartbeat"))
            .and_then(toml::Value::as_integer)
            .map_or(RunnerOptions::default().heartbeat, |ms| {
                Duration::from_millis(ms.max(1) as u64)
            });
        let stages =
            table.get("stages").and_then(toml::Value::as_array).cloned().unwrap_or_default();
        let section = stages
            .iter()
            .find(|s| s.get("name").and_then(toml::Value::as_str) == Some(name))
            .ok_or_else(|| bad("stages", format!("no [[stages]] named {name:?}")))?;
        let config =
            section.get("config").and_then(toml::Value::as_table).cloned().unwrap_or_default();
        let kind = section.get("kind").and_then(toml::Value::as_str).unwrap_or_default();
        Ok(Self {
            name: name.to_string(),
            kind: kind.to_string(),
            bus,
            options: RunnerOptions { heartbeat, mode, history: None },
            config,
        })
    }

    /// From the environment a supervisor sets ([`mod@env`]).
    pub fn from_env() -> Result<Self, LaunchError> {
        let var = |var| std::env::var(var).map_err(|_| LaunchError::Env { var });
        let name = var(env::NAME)?;
        let path = PathBuf::from(var(env::CONFIG)?);
        let mut l = Self::from_config(&name, &path, Mode::Process)?;
        l.options.history = std::env::var_os(env::HISTORY).map(PathBuf::from);
        Ok(l)
    }
}

/// The `main` of a stage executable: reads [`Launch::from_env`], builds the stage from its
/// config table with `build`, runs it until SIGTERM/SIGINT, and returns the exit status the
/// supervisor reads (0 stopped, [`EXIT_PARKED`] parked — also for a bad config —, 1 failed).
///
/// ```no_run
/// use piggyback_sdk::runner::stage_main;
/// # fn build(_: &toml::Table) -> Result<Box<dyn piggyback_sdk::Stage>, piggyback_sdk::BoxError> { todo!() }
/// fn main() -> std::process::ExitCode {
///     stage_main(build)
/// }
/// ```
pub fn stage_main(
    build: impl FnOnce(&toml::Table) -> Result<Box<dyn Stage>, crate::BoxError>,
) -> std::process::ExitCode {
    std::process::ExitCode::from(launch_main(Launch::from_env(), build) as u8)
}

/// A flag that SIGINT and SIGTERM set: how every piggyback process (daemon, stage, router,
/// viewer) learns it is asked to stop.
pub fn stop_on_signals() -> std::io::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    Ok(stop)
}

/// The one process entry of a stage, [`stage_main`]'s and `piggyback stage`'s: runs the stage
/// `launch` names, built by `build` from its config table once its heartbeats are going, until
/// SIGTERM/SIGINT. Exit status: 0 stopped, [`EXIT_PARKED`] parked — a launch the supervisor's
/// config cannot start or a bad stage config, which a restart would repeat —, 1 failed (also
/// when no supervisor started it: its environment is missing).
pub fn launch_main(
    launch: Result<Launch, LaunchError>,
    build: impl FnOnce(&toml::Table) -> Result<Box<dyn Stage>, crate::BoxError>,
) -> i32 {
    let code = (|| -> Result<i32, crate::BoxError> {
        let launch = match launch {
            Ok(l) => l,
            // not started by a supervisor (run by hand): a plain failure
            Err(e @ LaunchError::Env { .. }) => return Err(e.into()),
            Err(e) => {
                let text = crate::error_chain(&e);
                tracing::error!("{text}");
                eprintln!("error: {text}");
                return Ok(EXIT_PARKED);
            }
        };
        let stop = stop_on_signals()?;
        let config = launch.config.clone();
        let r = run_built(&launch.name, move || build(&config), &launch.bus, &launch.options, stop);
        Ok(exit_status(&r))
    })();
    match code {
        Ok(c) => c,
        Err(e) => {
            // Also on stderr: a stage binary may have installed no log subscriber.
            let text = crate::error_chain(e.as_ref());
            tracing::error!("{text}");
            eprintln!("error: {text}");
            1
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(kind: pb::run_event::Kind, t_s: u64) -> pb::RunEvent {
        pb::RunEvent {
            run_id: "r".into(),
            t_ns: t_s * 1_000_000_000,
            kind: kind as i32,
            ..Default::default()
        }
    }

    fn control(ev: &pb::RunEvent) -> Input {
        Input::Output { stream: &names::CONTROL, t_ns: ev.t_ns, seq: 0, data: ev.encode_to_vec() }
    }

    fn imu(t_s: u64) -> Input {
        Input::Imu(ImuSample { t_ns: t_s * 1_000_000_000, ..Default::default() })
    }

    fn frame(t_s: u64) -> Input {
        let header =
            piggyback_proto::shm::FrameHeader { t_ns: t_s * 1_000_000_000, ..Default::default() };
        Input::Frame { header, data: Vec::new() }
    }

    /// A stage restarted in its second run is fed that run from a warm-up before its start,
    /// its own events only, and, when the recording is read again, nothing twice.
    #[test]
    fn a_restarted_stage_is_fed_its_current_run_from_a_warm_up_and_nothing_twice() {
        use pb::run_event::Kind;
        let (start1, end1, start2) =
            (event(Kind::Started, 100), event(Kind::Docked, 200), event(Kind::Started, 300));
        // (index in the recording, input)
        let recording = vec![
            (0, imu(90)),
            (1, control(&start1)),
            (2, imu(150)),
            (3, control(&end1)),
            (4, imu(250)),
            (5, imu(280)),
            (6, frame(285)),
            (7, control(&start2)),
            (8, imu(300)),
            (9, frame(305)),
            (10, imu(310)),
        ];
        let mut h = History::default();
        for (at, input) in &recording {
            if let Input::Output { data, .. } = input {
                h.note_event(*at, &pb::RunEvent::decode(data.as_slice()).unwrap());
            }
        }
        assert_eq!(h.start, Some((7, 300_000_000_000)), "the open run is the second");
        let took: Vec<(u64, Take)> =
            recording.iter().map(|(at, i)| (*at, h.take(*at, i))).collect();
        let fed: Vec<u64> = took.iter().filter(|t| t.1 == Take::Feed).map(|t| t.0).collect();
        // 30 s of warm-up before the start (280 s, the frame at 285 s), not the first run's
        assert_eq!(fed, [5, 6, 8, 9, 10]);
        let events: Vec<u64> =
            took.iter().filter(|t| matches!(t.1, Take::Control(_))).map(|t| t.0).collect();
        assert_eq!(events, [7], "the current run's own start, not the first run's events");
        // read again with more flushed: only what is new
        let mut again = recording.clone();
        again.push((11, imu(320)));
        again.push((12, control(&event(Kind::Docked, 330))));
        let took: Vec<(u64, Take)> = again.iter().map(|(at, i)| (*at, h.take(*at, i))).collect();
        let new: Vec<u64> = took.iter().filter(|t| t.1 != Take::Skip).map(|t| t.0).collect();
        assert_eq!(new, [11, 12]);
        assert_eq!(h.fed_until, Some(320_000_000_000), "live samples up to it are skipped");
        assert_eq!(h.frames_until, Some(305_000_000_000));
    }

    #[test]
    fn a_history_whose_last_run_ended_starts_the_stage_from_scratch() {
        use pb::run_event::Kind;
        let mut h = History::default();
        h.note_event(1, &event(Kind::Started, 100));
        h.note_event(3, &event(Kind::Aborted, 200));
        assert_eq!(h.start, None);
        assert_eq!(h.take(4, &imu(210)), Take::Skip);
    }

    #[test]
    fn a_long_error_is_cut_at_a_character_boundary_and_marked() {
        let mut short = "captioner down".to_string();
        cut_text(&mut short, 64);
        assert_eq!(short, "captioner down");
        // 'é' is two bytes: a cut at an odd byte would split one.
        let mut long = "é".repeat(100);
        cut_text(&mut long, 51);
        assert!(long.len() <= 51, "{} bytes", long.len());
        assert!(long.ends_with('…'));
        assert_eq!(long.trim_end_matches('…'), "é".repeat(24));
    }
}
