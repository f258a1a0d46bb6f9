//! Live sources: a real phone (or the robot's board) streams its IMU and camera into the daemon.
//!
//! Every transport — zenoh ([`zenoh_ingest`]: `…/ingest/imu` and `…/ingest/camera`), Sensor
//! Logger's HTTP push ([`http`]), a board's IIO buffers ([`iio`]) and V4L2 camera ([`v4l2`]) —
//! turns what it receives into [`Arrival`]s on one channel. One
//! [`Feed`] puts them in order, applies the clock rule, and passes every sample through the
//! one validator and the one resampler (`piggyback_sdk::input`), then the playback's
//! [`Feeder`] (bus, board, watermark): a live stream reaches the stages the way a
//! recording of it does in `play` and `replay`.
//!
//! The rules (`docs/ingest.md`):
//!
//! * **Order.** Samples are held in a reorder buffer for `reorder` (100 ms) of sender time
//!   behind the newest one, and handed on in time order. A sample placed before samples that
//!   arrived earlier is counted (`reordered`); one older than what was already handed on is
//!   dropped and counted (`late`). Nothing is reordered silently.
//! * **Duplicates.** A batch whose sequence number was seen in the last 1024 is dropped
//!   (`duplicate_batches`); a repeated sample time is the validator's duplicate.
//! * **Clock.** The offset receiver − sender is the smallest (arrival time − newest sample
//!   time) seen since the sender's clock last stepped, a lower envelope of the transport delay
//!   (reported as `clock_offset_s`). The sender's clock stepped when a batch's times go back by
//!   more than `clock_step` (1 s) from the batch before (no stream's do; a reorder is shorter),
//!   or ahead by more than that beyond the time between their arrivals, and the next batch goes
//!   on from it (else the jumped batch was an odd one, held up on the way, and is placed as it
//!   is); counted in `clock_steps`. A backlog sent fast after an outage is no step (its times go
//!   on 10 ms apart), nor is a pause of the phone (its times and the arrivals move alike).
//!   `clock = "sender"` (default) keeps the sender's timestamps with the steps taken out: phones
//!   keep UTC by NTP, a recording of the stream replays with the same times, and a phone whose
//!   clock is set by an hour mid-run goes on from where it was. `clock = "receiver"` adds the
//!   offset locked at the first batch (and again at each step) to every sample and frame.
//!   Samples that fall behind are the validator's `backwards`.
//! * **Gaps** are the validator's (`gaps`, `longest_gap_s` in status); the resampler leaves them
//!   gaps.

pub mod http;
pub mod iio;
pub mod sensorlogger;
pub mod v4l2;
pub mod zenoh_ingest;

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use piggyback_proto::pb;
use piggyback_proto::shm::{FrameHeader, ImuSample};
use piggyback_sdk::input::{Conditioner, Flow, Input, Validator, Verdict};

use crate::play::{Feeder, PlayReport, Publishers};
use crate::{ClockMode, SourceSection};
use piggyback_sdk::board::Board;

/// Batches remembered for duplicate detection.
const SEEN_BATCHES: usize = 1024;
/// Arrivals a transport may queue before it refuses more (bounded memory).
pub const QUEUE: usize = 1024;
/// Bytes of camera frames a transport may queue for the source; a frame beyond is refused.
pub const QUEUE_BYTES: u64 = 64 << 20;
/// Samples further than this from their batch's median time are refused (a corrupt stamp
/// must not move the stream's clock).
const OUTLIER_NS: u64 = 10_000_000_000;
/// Samples the reorder buffer holds at most (20 s at 500 Hz); beyond, the oldest go on.
const MAX_HELD: usize = 10_000;

/// What a transport hands the feed.
#[derive(Debug)]
pub enum Arrival {
    /// IMU samples on the sender's clock, any order, any rate. `batch`: the sender's batch
    /// sequence number, when it has one. `newest_ns`: the newest raw reading's time when the
    /// samples were made from readings by a filter that lags them (the clock estimate uses it).
    Imu { batch: Option<u64>, samples: Vec<ImuSample>, recv_ns: u64, newest_ns: Option<u64> },
    /// A camera frame on the sender's clock.
    Frame { header: FrameHeader, data: Vec<u8>, recv_ns: u64 },
    /// The sender ended its stream: the input ends, as at the end of a file.
    End,
}

/// Counts the transports keep themselves (refusals happen before an arrival exists).
#[derive(Debug, Default)]
pub struct TransportCounters {
    /// Batches refused: undecodable, malformed, wrong token, too large, queue full.
    pub rejected: AtomicU64,
    /// Batches the transport recognised as seen already (a retried push).
    pub duplicates: AtomicU64,
    /// The sender said its stream ends (set where a blocking send is not allowed).
    pub ended: AtomicBool,
    /// Bytes of frames queued for the source, not yet taken (at most [`QUEUE_BYTES`]).
    pub queued_bytes: AtomicU64,
    /// Readings a decoder dropped as older than their stream's newest (Sensor Logger's two
    /// streams are ordered before the feed sees them).
    pub late: AtomicU64,
    /// Readings a decoder refused: outliers, pictures without a size, no gravity to add, a
    /// reading it could not decode.
    pub refused: AtomicU64,
    /// The sender's own reading rate, mHz, where the transport resamples before the feed
    /// (Sensor Logger's two streams); 0: the feed's measured rate is the sender's.
    pub sender_rate_mhz: AtomicU64,
}

impl TransportCounters {
    /// Takes room for a frame of `n` bytes in the queue; `false` (and counted) when full.
    pub fn room_for_frame(&self, n: usize) -> bool {
        let before = self.queued_bytes.fetch_add(n as u64, Ordering::Relaxed);
        if before + n as u64 > QUEUE_BYTES {
            self.queued_bytes.fetch_sub(n as u64, Ordering::Relaxed);
            self.reject(format!("a frame of {n} bytes: the source is {before} bytes behind"));
            return false;
        }
        true
    }

    pub fn reject(&self, why: impl Into<String>) {
        let why = why.into();
        let n = self.rejected.fetch_add(1, Ordering::Relaxed);
        // once per power of two: a misbehaving sender does not flood the log
        if (n + 1).is_power_of_two() {
            tracing::warn!(rejected = n + 1, "ingest: refused: {why}");
        }
    }
}

/// A batch held back by the step detection.
struct Suspect {
    samples: Vec<ImuSample>,
    recv_ns: u64,
    newest_ns: u64,
    /// How far it jumped beyond the time between arrivals, ns.
    jump: i64,
}

/// The order, duplicate and clock rules, the validator and the resampler (module docs).
pub struct Feed {
    clock: ClockMode,
    reorder_ns: u64,
    step_ns: i64,
    validator: Validator,
    cond: Conditioner,
    /// Held samples by (time, arrival order).
    held: BTreeMap<(u64, u64), ImuSample>,
    arrivals: u64,
    newest: u64,
    /// Samples up to this time have been handed on.
    released: Option<u64>,
    seen: HashSet<u64>,
    seen_order: VecDeque<u64>,
    max_seq: Option<u64>,
    /// Samples refused by the feed: outliers, impossible times.
    refused: u64,
    /// Lowest (arrival − newest sample) seen since the last step, ns.
    envelope: Option<i64>,
    locked: Option<i64>,
    /// `clock = "sender"`: the steps of the sender's clock taken out so far, ns.
    taken_out: i64,
    /// The previous batch's newest sample (sender's clock) and arrival (receiver's).
    prev: Option<(u64, u64)>,
    /// A batch that jumped, waiting for the next one to tell a step from an odd batch.
    suspect: Option<Suspect>,
    last_arrival: Option<Instant>,
    status: pb::IngestStatus,
}

impl Feed {
    /// A feed for `transport` resampling onto `imu_rate_hz`.
    pub fn new(src: &SourceSection, transport: &str, imu_rate_hz: Option<f64>) -> Self {
        let gap_s = piggyback_sdk::input::DEFAULT_GAP_S;
        Self {
            clock: src.clock,
            reorder_ns: src.reorder.as_nanos() as u64,
            step_ns: src.clock_step.as_nanos() as i64,
            validator: Validator::new(transport.to_string(), "sample", gap_s),
            cond: Conditioner::new(imu_rate_hz, gap_s),
            held: BTreeMap::new(),
            arrivals: 0,
            newest: 0,
            released: None,
            seen: HashSet::new(),
            seen_order: VecDeque::new(),
            max_seq: None,
            refused: 0,
            envelope: None,
            locked: None,
            taken_out: 0,
            prev: None,
            suspect: None,
            last_arrival: None,
            status: pb::IngestStatus {
                transport: transport.to_string(),
                clock: match src.clock {
                    ClockMode::Sender => "sender",
                    ClockMode::Receiver => "receiver",
                }
                .into(),
                rate_mode: "deciding".into(),
                ..Default::default()
            },
        }
    }

    /// The figures so far.
    pub fn status(&self) -> pb::IngestStatus {
        let mut s = self.status.clone();
        s.rejected = self.refused;
        s.held_samples = self.held.len() as u64;
        s.clock_offset_s = self.envelope.map(|e| e as f64 * 1e-9).unwrap_or(0.0);
        if let Some(m) = self.cond.mode() {
            s.rate_mode = m.name().into();
            s.measured_rate_hz = m.measured_hz().unwrap_or(0.0);
        }
        s
    }

    /// The validator's counts.
    pub fn input_summary(&self) -> piggyback_sdk::input::InputSummary {
        self.validator.summary()
    }

    /// The clock's offset for samples arriving at `recv_ns` whose newest is `newest_ns`.
    fn clock(&mut self, recv_ns: u64, newest_ns: u64) -> i64 {
        let est = recv_ns as i64 - newest_ns as i64;
        self.envelope = Some(self.envelope.map_or(est, |e| e.min(est)));
        if self.locked.is_none() {
            self.locked = Some(est);
        }
        self.shift()
    }

    /// What is added to the sender's times: the locked offset (`receiver`), or the steps of
    /// the sender's clock taken out, 0 until its first step (`sender`).
    fn shift(&self) -> i64 {
        match (self.clock, self.locked) {
            (ClockMode::Receiver, Some(l)) => l,
            (ClockMode::Receiver, None) => 0,
            (ClockMode::Sender, _) => self.taken_out,
        }
    }

    /// Whether a batch (newest sample `newest_ns`, arrived at `recv_ns`) jumps from the one
    /// before: its times go back by more than the step limit (no stream's times do; a reorder
    /// is shorter), or ahead by more than the step limit beyond the time between their
    /// arrivals. Returns the jump beyond that time. A backlog sent after an outage is none (its
    /// times go on 10 ms apart, however long the outage and however fast it comes), nor is a
    /// pause of the phone (its times and the arrivals move alike).
    fn jump(&self, newest_ns: u64, recv_ns: u64) -> Option<i64> {
        let (n, r) = self.prev?;
        let ds = newest_ns as i64 - n as i64;
        let j = ds - (recv_ns as i64 - r as i64);
        (ds < -self.step_ns || (ds > self.step_ns && j > self.step_ns)).then_some(j)
    }

    /// Samples whose newest (the sender's clock) is `newest_ns`, arrived at `recv_ns`: into the
    /// reorder buffer on the receiver's timeline, what is due handed on.
    fn place(
        &mut self,
        samples: Vec<ImuSample>,
        recv_ns: u64,
        newest_ns: u64,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        let shift = self.clock(recv_ns, newest_ns);
        for mut s in samples {
            s.t_ns = s.t_ns.saturating_add_signed(shift);
            if self.released.is_some_and(|r| s.t_ns <= r) {
                self.status.late += 1;
                continue;
            }
            if self.held.range((s.t_ns + 1, 0)..).next().is_some() {
                self.status.reordered += 1;
            }
            self.held.insert((s.t_ns, self.arrivals), s);
            self.arrivals += 1;
            self.newest = self.newest.max(s.t_ns);
        }
        self.release(self.newest.saturating_sub(self.reorder_ns), out)?;
        // a sender whose times stand still must not fill the memory
        while self.held.len() > MAX_HELD {
            let Some((&(t, _), _)) = self.held.first_key_value() else { break };
            self.release(t, out)?;
        }
        Ok(())
    }

    /// A batch that jumped waits for the next one. If that one goes on from it, the sender's
    /// clock was stepped (counted in `clock_steps`): `sender` takes the step out from the
    /// jumped batch on, `receiver` locks its offset again. If it goes on from before, the
    /// jumped batch was an odd one (held up on the way): it is placed as it is.
    fn settle_suspect(
        &mut self,
        next: Option<(u64, u64)>,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        let Some(sus) = self.suspect.take() else { return Ok(()) };
        let confirmed = next.is_some_and(|(n, r)| {
            let j = (n as i64 - sus.newest_ns as i64) - (r as i64 - sus.recv_ns as i64);
            j.abs() <= self.step_ns
        });
        if confirmed {
            tracing::warn!(
                step_s = sus.jump as f64 * 1e-9,
                "ingest: the sender's clock stepped; the step is taken out of its times"
            );
            self.taken_out -= sus.jump;
            self.locked = self.locked.map(|l| l - sus.jump);
            // the offset of the sender's clock as it is now
            self.envelope = self.locked;
            self.status.clock_steps += 1;
        }
        self.place(sus.samples, sus.recv_ns, sus.newest_ns, out)
    }

    /// Takes one arrival; hands what is due on to `out`. Returns `false` at the sender's end.
    pub fn arrive(
        &mut self,
        a: Arrival,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<bool> {
        self.last_arrival = Some(Instant::now());
        match a {
            Arrival::End => {
                self.finish(out)?;
                return Ok(false);
            }
            Arrival::Imu { batch, samples, recv_ns, newest_ns } => {
                self.status.batches += 1;
                if let Some(b) = batch {
                    // a sequence far below the highest seen: the sender started again
                    if self.max_seq.is_some_and(|m| b + (SEEN_BATCHES as u64) < m) {
                        tracing::info!(seq = b, "ingest: the sender's batches start again");
                        self.seen.clear();
                        self.seen_order.clear();
                        self.max_seq = None;
                    }
                    self.max_seq = Some(self.max_seq.map_or(b, |m| m.max(b)));
                    if !self.seen.insert(b) {
                        self.status.duplicate_batches += 1;
                        return Ok(true);
                    }
                    self.seen_order.push_back(b);
                    if self.seen_order.len() > SEEN_BATCHES
                        && let Some(old) = self.seen_order.pop_front()
                    {
                        self.seen.remove(&old);
                    }
                }
                let mut samples = samples;
                if !samples.is_empty() {
                    let mut times: Vec<u64> = samples.iter().map(|s| s.t_ns).collect();
                    times.sort_unstable();
                    let median = times[times.len() / 2];
                    let before = samples.len();
                    samples.retain(|s| {
                        s.t_ns.abs_diff(median) <= OUTLIER_NS
                            && s.t_ns <= piggyback_sdk::input::resample::MAX_TIME_NS
                    });
                    self.refused += (before - samples.len()) as u64;
                }
                let Some(newest) = samples.iter().map(|s| s.t_ns).max() else { return Ok(true) };
                let newest = newest_ns.unwrap_or(newest).max(newest);
                if self.suspect.is_some() {
                    self.settle_suspect(Some((newest, recv_ns)), out)?;
                } else if let Some(jump) = self.jump(newest, recv_ns) {
                    self.prev = Some((newest, recv_ns));
                    self.suspect = Some(Suspect { samples, recv_ns, newest_ns: newest, jump });
                    return Ok(true);
                }
                self.prev = Some((newest, recv_ns));
                self.place(samples, recv_ns, newest, out)?;
            }
            Arrival::Frame { mut header, data, recv_ns } => {
                self.status.frames += 1;
                let shift = match (self.clock, self.locked) {
                    (ClockMode::Receiver, None) => recv_ns as i64 - header.t_ns as i64,
                    _ => self.shift(),
                };
                header.t_ns = header.t_ns.saturating_add_signed(shift);
                let sum = self.validator.summary();
                let _: Flow = self.cond.push(Input::Frame { header, data }, &mut |i| {
                    out(i, &sum).map(|_| Flow::Continue(()))
                })?;
            }
        }
        Ok(true)
    }

    /// Hands on every held sample up to `until` (sender time), in time order.
    fn release(
        &mut self,
        until: u64,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        while let Some(entry) = self.held.first_entry() {
            let (t, k) = *entry.key();
            if t > until {
                break;
            }
            let s = entry.remove();
            self.released = Some(self.released.map_or(t, |r| r.max(t)));
            if let Verdict::Accept { .. } = self.validator.check(&s, k) {
                let sum = self.validator.summary();
                let _: Flow = self
                    .cond
                    .push(Input::Imu(s), &mut |i| out(i, &sum).map(|_| Flow::Continue(())))?;
            }
        }
        Ok(())
    }

    /// Nothing arrived for a reorder window of wall time: the held samples are handed on
    /// (a sender that paused must not keep its last samples back).
    pub fn idle(
        &mut self,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        let quiet = self
            .last_arrival
            .is_some_and(|t| t.elapsed() >= Duration::from_nanos(self.reorder_ns.max(1)));
        if quiet && !self.held.is_empty() {
            self.release(u64::MAX, out)?;
        }
        Ok(())
    }

    /// The input ended: hands on everything held, the resampler's tail included.
    pub fn finish(
        &mut self,
        out: &mut dyn FnMut(Input, &piggyback_sdk::input::InputSummary) -> anyhow::Result<()>,
    ) -> anyhow::Result<()> {
        self.settle_suspect(None, out)?;
        self.release(u64::MAX, out)?;
        let sum = self.validator.summary();
        let _: Flow = self.cond.finish(&mut |i| out(i, &sum).map(|_| Flow::Continue(())))?;
        Ok(())
    }
}

/// Runs a live source: arrivals from `rx` through the [`Feed`] and the [`Feeder`] until the
/// sender ends its stream, every transport is gone, or `stop` is set.
#[allow(clippy::too_many_arguments)]
pub fn live(
    rx: Receiver<Arrival>,
    src: &SourceSection,
    transport: &str,
    counters: &TransportCounters,
    imu_rate_hz: Option<f64>,
    pubs: &mut Publishers,
    board: &Board,
    stop: &AtomicBool,
) -> anyhow::Result<PlayReport> {
    let mut feeder = Feeder::new(pubs, board, stop);
    let mut feed = Feed::new(src, transport, imu_rate_hz);
    let mut last_status = Instant::now();
    let mut interrupted = false;
    let mut failed = None;
    loop {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        let step = match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(a) => {
                if let Arrival::Frame { data, .. } = &a {
                    counters.queued_bytes.fetch_sub(data.len() as u64, Ordering::Relaxed);
                }
                feed.arrive(a, &mut |i, s| feeder.input(i, s))
            }
            Err(RecvTimeoutError::Timeout) if counters.ended.load(Ordering::Relaxed) => {
                feed.finish(&mut |i, s| feeder.input(i, s)).map(|_| false)
            }
            Err(RecvTimeoutError::Timeout) => {
                feed.idle(&mut |i, s| feeder.input(i, s)).map(|_| true)
            }
            Err(RecvTimeoutError::Disconnected) => {
                feed.finish(&mut |i, s| feeder.input(i, s)).map(|_| false)
            }
        };
        match step {
            Ok(true) => {}
            Ok(false) => break,
            Err(e) => {
                failed = Some(e);
                break;
            }
        }
        if last_status.elapsed() >= Duration::from_millis(500) {
            last_status = Instant::now();
            board.set_ingest(with_counters(feed.status(), counters));
            board.set_input(feed.input_summary().to_pb());
        }
    }
    if interrupted && failed.is_none() {
        // What arrived before the stop is handed on.
        if let Err(e) = feed.finish(&mut |i, s| feeder.input(i, s)) {
            failed = Some(e);
        }
    }
    board.set_ingest(with_counters(feed.status(), counters));
    let summary = feed.input_summary();
    board.set_input(summary.to_pb());
    let mut rep = feeder.finish(interrupted, failed.is_some(), false)?;
    rep.input.imu = summary;
    rep.input.rate = feed.cond.mode();
    rep.input.imu_out = feed.cond.imu_out();
    rep.input.path = transport.into();
    tracing::info!(status = ?with_counters(feed.status(), counters), "live source ended");
    match failed {
        Some(e) => Err(e),
        None => Ok(rep),
    }
}

fn with_counters(mut s: pb::IngestStatus, c: &TransportCounters) -> pb::IngestStatus {
    s.rejected += c.rejected.load(Ordering::Relaxed) + c.refused.load(Ordering::Relaxed);
    s.late += c.late.load(Ordering::Relaxed);
    s.duplicate_batches += c.duplicates.load(Ordering::Relaxed);
    s.queued_frame_bytes = c.queued_bytes.load(Ordering::Relaxed);
    let sender = c.sender_rate_mhz.load(Ordering::Relaxed) as f64 * 1e-3;
    s.sender_rate_hz = if sender > 0.0 { sender } else { s.measured_rate_hz };
    s
}

/// A transport's handle: what it needs to stop and what it counted.
pub struct Transport {
    pub counters: Arc<TransportCounters>,
    /// Held to keep the transport up (its subscriptions or server); dropping it stops it.
    pub _guard: Box<dyn Send>,
}

/// Starts the configured live source (`source.kind` zenoh, http or iio) on its own thread, as
/// `play::spawn_play` does for a file, resampled onto `imu_rate_hz` (50 Hz when the odometry
/// names none), for robot `ids` (store, robot). The transport is up (subscribed, listening) when
/// this returns, so a bad address fails the start, not the run. A zenoh source needs the fleet
/// `session`.
#[allow(clippy::too_many_arguments)]
pub fn spawn_live(
    source: &SourceSection,
    imu_rate_hz: Option<f64>,
    ids: (String, String),
    session: Option<zenoh::Session>,
    mut pubs: Publishers,
    board: Arc<Board>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<anyhow::Result<(PlayReport, Publishers)>>> {
    use crate::SourceKind;
    let (tx, rx) = std::sync::mpsc::sync_channel(QUEUE);
    let (transport, name) = match source.kind {
        SourceKind::Zenoh => {
            let session = session.ok_or_else(|| {
                anyhow::anyhow!("source.kind = \"zenoh\" needs the fleet session ([fleet] enabled)")
            })?;
            (zenoh_ingest::start(&session, &ids.0, &ids.1, tx)?, "zenoh")
        }
        SourceKind::Http => {
            let (t, addr) = http::start(&source.http, imu_rate_hz.unwrap_or(50.0), tx)?;
            tracing::info!(%addr, "ingest: http");
            (t, "http")
        }
        SourceKind::Iio => {
            let imu = iio::start(&source.iio.devices, imu_rate_hz.unwrap_or(50.0), tx.clone())?;
            let cam = &source.iio.camera;
            let t = if cam.as_os_str().is_empty() {
                imu
            } else {
                let settings = v4l2::CameraSettings {
                    device: cam.clone(),
                    width: source.iio.width,
                    height: source.iio.height,
                    fps: source.iio.fps,
                };
                let camera = v4l2::start(&settings, tx, imu.counters.clone())?;
                Transport { counters: imu.counters, _guard: Box::new((imu._guard, camera)) }
            };
            (t, "iio")
        }
        other => anyhow::bail!("source.kind {other:?} is not a live source"),
    };
    let src = source.clone();
    Ok(std::thread::Builder::new().name("source".into()).spawn(move || {
        let _span = tracing::info_span!("source", transport = name).entered();
        let counters = transport.counters.clone();
        let rep = live(rx, &src, name, &counters, imu_rate_hz, &mut pubs, &board, &stop);
        drop(transport);
        Ok((rep?, pubs))
    })?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn src(clock: ClockMode) -> SourceSection {
        SourceSection { clock, ..SourceSection::default() }
    }

    fn sample(t_ms: u64) -> ImuSample {
        ImuSample { t_ns: t_ms * 1_000_000, seq: t_ms, acc: [0.0, 0.0, 9.81], gyr: [0.0; 3] }
    }

    fn drive(feed: &mut Feed, arrivals: Vec<Arrival>) -> Vec<u64> {
        let mut out = Vec::new();
        for a in arrivals {
            feed.arrive(a, &mut |i, _| {
                if let Input::Imu(s) = i {
                    out.push(s.t_ns / 1_000_000);
                }
                Ok(())
            })
            .unwrap();
        }
        feed.finish(&mut |i, _| {
            if let Input::Imu(s) = i {
                out.push(s.t_ns / 1_000_000);
            }
            Ok(())
        })
        .unwrap();
        out
    }

    fn batch(b: u64, ms: &[u64], recv_ms: u64) -> Arrival {
        Arrival::Imu {
            batch: Some(b),
            samples: ms.iter().map(|&m| sample(m)).collect(),
            recv_ns: recv_ms * 1_000_000,
            newest_ns: None,
        }
    }

    #[test]
    fn order_duplicates_and_late_samples_are_counted_never_silent() {
        let mut f = Feed::new(&src(ClockMode::Sender), "test", None);
        let out = drive(
            &mut f,
            vec![
                batch(0, &[1000, 1020, 1060, 1040], 1070), // reordered within the batch
                batch(1, &[1080, 1100], 1110),
                batch(1, &[1080, 1100], 1111), // the same batch again
                batch(3, &[1200, 1220, 1240, 1260], 1270), // arrives before batch 2
                batch(2, &[1120, 1140], 1280), // within the reorder window
                batch(4, &[1300, 1400, 1500], 1510),
                batch(5, &[1160], 1520), // far too late
            ],
        );
        let s = f.status();
        assert_eq!(s.batches, 7);
        assert_eq!(s.duplicate_batches, 1);
        assert_eq!(s.reordered, 3, "{s:?}");
        assert_eq!(s.late, 1);
        let mut sorted = out.clone();
        sorted.sort_unstable();
        assert_eq!(out, sorted, "handed on in time order");
        assert!(!out.contains(&1160));
        assert_eq!(out.len(), 15);
        // the envelope: the smallest arrival − newest sample
        assert!((s.clock_offset_s - 0.0).abs() < 0.0105, "{}", s.clock_offset_s);
    }

    #[test]
    fn receiver_clock_adds_the_locked_offset_and_relocks_on_a_step() {
        let mut f = Feed::new(&src(ClockMode::Receiver), "test", None);
        // sender 5 s behind the receiver, 10 ms transport delay
        let mut arrivals = Vec::new();
        for b in 0..10 {
            let t = 1000 + b * 100;
            arrivals.push(batch(b, &[t, t + 50], t + 50 + 5010));
        }
        // the sender's clock steps 3 s forward
        for b in 10..20 {
            let t = 1000 + b * 100 + 3000;
            arrivals.push(batch(b, &[t, t + 50], t + 50 + 2010));
        }
        let out = drive(&mut f, arrivals);
        let s = f.status();
        assert_eq!(s.clock_steps, 1, "{s:?}");
        assert_eq!(out[0], 1000 + 5010);
        // after the step the samples carry receiver time again
        assert_eq!(*out.last().unwrap(), 1000 + 1900 + 3000 + 50 + 2010);
    }

    #[test]
    fn a_phone_clock_set_an_hour_ahead_and_back_mid_run_goes_on_from_where_it_was() {
        const HOUR_MS: u64 = 3_600_000;
        for clock in [ClockMode::Sender, ClockMode::Receiver] {
            let mut f = Feed::new(&src(clock), "test", None);
            // 10 ms transport delay; batches of 10 samples every 100 ms for 30 s; the phone's
            // clock set an hour ahead at 10 s and back again at 20 s
            let mut arrivals = Vec::new();
            for b in 0..300u64 {
                let t = 10 * HOUR_MS + b * 100;
                let step = if (100..200).contains(&b) { HOUR_MS } else { 0 };
                let ms: Vec<u64> = (0..10).map(|k| t + k * 10 + step).collect();
                arrivals.push(batch(b, &ms, t + 90 + 10));
            }
            let out = drive(&mut f, arrivals);
            let s = f.status();
            assert_eq!(s.clock_steps, 2, "{clock:?}: {s:?}");
            assert_eq!(
                out.len(),
                3000,
                "{clock:?}: every sample handed on, none dropped as going back"
            );
            let d = |i: usize| out[i + 1] - out[i];
            assert!((0..out.len() - 1).all(|i| d(i) == 10), "{clock:?}: 10 ms apart throughout");
            let expected0 = match clock {
                ClockMode::Sender => 10 * HOUR_MS,
                ClockMode::Receiver => 10 * HOUR_MS + 10,
            };
            assert_eq!(out[0], expected0, "{clock:?}");
        }
    }

    #[test]
    fn a_backlog_sent_fast_and_a_batch_held_up_are_not_clock_steps() {
        for clock in [ClockMode::Sender, ClockMode::Receiver] {
            let mut f = Feed::new(&src(clock), "test", None);
            let mut arrivals = Vec::new();
            // 10 s live, then an outage: the 60 s of batches it held come at its end, within
            // 60 ms, before the next live one
            for b in 0..100u64 {
                let t = 1_000_000 + b * 100;
                arrivals.push(batch(b, &[t, t + 50], t + 50 + 10));
            }
            for b in 100..700u64 {
                let t = 1_000_000 + b * 100;
                arrivals.push(batch(b, &[t, t + 50], 1_000_000 + 70_000 + (b - 100) / 10));
            }
            // then live again, one batch held up on the way for 3 s
            for b in 700..760u64 {
                let t = 1_000_000 + b * 100;
                let delay = if b == 720 { 3000 } else { 10 };
                arrivals.push(batch(b, &[t, t + 50], t + 50 + delay));
            }
            arrivals.sort_by_key(|a| match a {
                Arrival::Imu { recv_ns, .. } => *recv_ns,
                _ => 0,
            });
            let out = drive(&mut f, arrivals);
            let s = f.status();
            assert_eq!(s.clock_steps, 0, "{clock:?}: {s:?}");
            if clock == ClockMode::Sender {
                assert_eq!(out[0], 1_000_000, "the sender's times kept");
                assert!(out.len() >= 2 * 760 - 2, "{clock:?}: {} samples", out.len());
            }
        }
    }

    #[test]
    fn a_400_hz_stream_is_resampled_like_the_file_reader_does() {
        let mut f = Feed::new(&src(ClockMode::Sender), "test", Some(50.0));
        let samples: Vec<ImuSample> = (0..2000)
            .map(|k| ImuSample {
                t_ns: 1_000_000_000_000 + k * 2_500_000,
                seq: k,
                acc: [0.0, 0.0, 9.81],
                gyr: [0.0; 3],
            })
            .collect();
        let mut arrivals = Vec::new();
        for (b, c) in samples.chunks(40).enumerate() {
            arrivals.push(Arrival::Imu {
                batch: Some(b as u64),
                samples: c.to_vec(),
                recv_ns: c.last().unwrap().t_ns + 1_000_000,
                newest_ns: None,
            });
        }
        let out = drive(&mut f, arrivals);
        let mut direct = Conditioner::new(Some(50.0), piggyback_sdk::input::DEFAULT_GAP_S);
        let mut want = Vec::new();
        for s in &samples {
            let _: Flow = direct
                .push::<()>(Input::Imu(*s), &mut |i| {
                    want.push(i.t_ns() / 1_000_000);
                    Ok(Flow::Continue(()))
                })
                .unwrap();
        }
        let _: Flow = direct
            .finish::<()>(&mut |i| {
                want.push(i.t_ns() / 1_000_000);
                Ok(Flow::Continue(()))
            })
            .unwrap();
        assert_eq!(out, want);
        assert_eq!(f.status().rate_mode, "filtered");
    }
}
