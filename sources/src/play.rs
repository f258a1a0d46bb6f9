//! Playback: a recording (or CSV log) onto the bus, as the live source.
//!
//! It reads through the SDK's one input layer (`piggyback_sdk::input`): the same CSV
//! reader, the same sample validator, log-time order — as `replay` and `import` do — so a
//! defect gets the same verdict from every command (`docs/conventions.md`, "Input").
//!
//! It publishes the IMU samples and camera frames on the bus, paced at `rate` × real time from
//! the source timestamps, or as fast as the consumers take them (`max`: the bus blocks rather
//! than drops, see `piggyback_sdk::bus`). The runs in it are decided by the SDK's run
//! segmentation (`piggyback_sdk::runs::Segmentation`, the same component `replay` runs): each
//! sample goes through it before it is published, the run events it decides are published on
//! the control stream before the sample (keyed by it: `piggyback_sdk::schedule`), and the live
//! poses of the odometry are read back from the bus for the dock decisions (waiting, when the odometry lags, for the pose a decision needs or for
//! the odometry's watermark to say it has handled every earlier sample without one: on data,
//! as replay decides, never on a clock). An end
//! command (`…/cmd/end`, through the board) ends the open run at the next sample. The run ids
//! come from the data (`piggyback_proto::names::run_id` of each run's start). A recording that
//! ends early plays up to the damage, then ends the open run as at any end of input; a topic
//! with an unknown schema is skipped with one warning; dropped samples are logged once per
//! stretch and counted in `status`. Every few milliseconds while it publishes, and with
//! `u64::MAX` once its input has ended, the source tells the stages its watermark on the
//! health service (a heartbeat named `source`): the stages' schedulers wait on it.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::bus::{Bus, FramePublisher, ImuPublisher, OutputPublisher, OutputSubscriber};
use piggyback_sdk::input::{self, Flow, Input};
use piggyback_sdk::runs::{InputEnd, RunDecision, RunRecord, Segmentation, SegmenterConfig};
use piggyback_sdk::schedule::Producers;
use prost::Message;

use crate::Rate;
use piggyback_sdk::board::Board;

/// What a playback did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct PlayReport {
    /// What the input layer read and validated.
    pub input: input::InputReport,
    pub imu: u64,
    pub frames: u64,
    /// The runs, as decided.
    pub runs: Vec<RunRecord>,
}

/// How often the source tells its watermark (`piggyback_sdk::schedule`) while it publishes.
const SOURCE_BEAT: Duration = Duration::from_millis(5);

/// Publishers a playback writes to.
pub struct Publishers {
    pub imu: ImuPublisher,
    pub frames: FramePublisher,
    pub control: OutputPublisher,
    /// The odometry's live poses, for the dock decisions, and the heartbeats that say how far
    /// they are complete.
    pub poses: OutputSubscriber,
    heartbeats: OutputSubscriber,
    producers: Producers,
    /// The camera's side channels a recording carries (camera_info, depth, products_seen),
    /// played onto the bus like the frames they belong to.
    pub side: Vec<(&'static names::Stream, OutputPublisher)>,
    /// The source's heartbeat: its watermark, for the stages' schedulers.
    pub health: OutputPublisher,
}

/// The recorded camera side channels a playback publishes (see [`Publishers::side`]).
pub const SIDE_CHANNELS: [&names::Stream; 3] =
    [&names::CAMERA_INFO, &names::DEPTH, &names::PRODUCTS_SEEN];

impl Publishers {
    pub fn new(bus: &Bus) -> Result<Self, piggyback_sdk::bus::BusError> {
        Ok(Self {
            imu: bus.imu_publisher()?,
            frames: bus.frame_publisher()?,
            control: bus.stream_publisher(&names::CONTROL)?,
            poses: bus.stream_subscriber(&names::POSE)?,
            heartbeats: bus.health_subscriber()?,
            producers: Producers::new(Instant::now()),
            side: SIDE_CHANNELS
                .iter()
                .map(|&st| Ok((st, bus.stream_publisher(st)?)))
                .collect::<Result<_, piggyback_sdk::bus::BusError>>()?,
            health: bus.health_publisher()?,
        })
    }

    /// Tells the stages that the source has published everything keyed at or before
    /// `complete_ns` (`piggyback_sdk::schedule`).
    pub fn beat(&mut self, complete_ns: u64) -> Result<(), piggyback_sdk::bus::BusError> {
        let st = pb::StageStatus {
            name: piggyback_sdk::schedule::SOURCE.to_string(),
            state: pb::stage_status::State::Running as i32,
            pid: std::process::id(),
            complete_ns,
            ..Default::default()
        };
        self.health.publish(complete_ns, &st)?;
        Ok(())
    }
}

/// Publishes a run event, keyed `key_ns` (the sample it goes before), and notes it on the
/// board and in the report.
fn control(
    p: &mut Publishers,
    board: &Board,
    rep: &mut PlayReport,
    d: RunDecision,
    key_ns: u64,
) -> Result<(), piggyback_sdk::bus::BusError> {
    let ev = d.to_pb();
    tracing::info!(run = %d.run_id, kind = d.kind.as_str(), reason = %d.reason, "run event");
    board.run_event(&ev);
    p.control.publish_keyed(d.t_ns, key_ns, &ev)?;
    RunRecord::note(&mut rep.runs, &d);
    Ok(())
}

/// Feeds the poses the odometry has published to the segmentation; returns how far the pose
/// stream is complete (its producer's watermark, `piggyback_sdk::schedule`).
fn read_poses(
    p: &mut Publishers,
    seg: &mut Segmentation,
) -> Result<u64, piggyback_sdk::bus::BusError> {
    let now = Instant::now();
    while let Some(m) = p.heartbeats.try_recv()? {
        if let Ok(st) = pb::StageStatus::decode(m.payload()) {
            p.producers.observe(&st, now);
        }
    }
    while let Some(m) = p.poses.try_recv()? {
        match pb::Pose2D::decode(m.payload()) {
            Ok(pose) => seg.pose(pose.t_ns, pose.x, pose.y),
            Err(e) => tracing::warn!(error = %e, "undecodable pose"),
        }
    }
    Ok(p.producers.stream_ns(names::POSE.name, now))
}

/// Waits until the segmentation has the pose `waits` asks for, or the odometry is complete
/// through `through` (what the source has published) without having published it: then the
/// decision goes without it, as replay's does ([`Segmentation::go_without`]). A stopped,
/// parked or silent odometry is not waited for.
fn wait_for_pose(
    p: &mut Publishers,
    seg: &mut Segmentation,
    through: u64,
    stop: &AtomicBool,
    waits: impl Fn(&Segmentation) -> Option<u64>,
) -> Result<(), piggyback_sdk::bus::BusError> {
    if waits(seg).is_none() {
        return Ok(());
    }
    let mut complete = read_poses(p, seg)?;
    let mut beat = Instant::now();
    while waits(seg).is_some() && complete < through && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(1));
        complete = read_poses(p, seg)?;
        // the source has published everything up to `through`: saying so lets a stage that
        // lost samples (a restart) go on, and with it the pose stream's watermark
        if beat.elapsed() >= SOURCE_BEAT {
            p.beat(through)?;
            beat = Instant::now();
        }
    }
    if let Some(rest_from) = waits(seg)
        && !stop.load(Ordering::Relaxed)
    {
        seg.go_without(rest_from);
    }
    Ok(())
}

/// What every source does with each input it hands on: the run segmentation, the bus, the
/// board. Playback of a file ([`play`]) and the live sources (`crate::ingest`) feed through it,
/// so a live stream and a recording of it reach the stages the same way.
pub struct Feeder<'a> {
    pubs: &'a mut Publishers,
    board: &'a Board,
    stop: &'a AtomicBool,
    seg: Segmentation,
    last_t: u64,
    last_beat: Option<Instant>,
    n: u64,
    pub rep: PlayReport,
}

impl<'a> Feeder<'a> {
    pub fn new(
        ids: (&str, &str),
        runs: &SegmenterConfig,
        pubs: &'a mut Publishers,
        board: &'a Board,
        stop: &'a AtomicBool,
    ) -> Self {
        Self {
            pubs,
            board,
            stop,
            seg: Segmentation::new(runs.clone(), ids.0, ids.1),
            last_t: 0,
            last_beat: None,
            n: 0,
            rep: PlayReport::default(),
        }
    }

    /// Hands one validated input on (see [`play`]).
    pub fn input(&mut self, inp: Input, summary: &input::InputSummary) -> anyhow::Result<()> {
        let (pubs, board, stop) = (&mut *self.pubs, self.board, self.stop);
        let t = inp.t_ns();
        match inp {
            Input::Imu(s) => {
                read_poses(pubs, &mut self.seg)?;
                if board.take_end_request() {
                    self.seg.request_end();
                }
                if board.declares(names::POSE.name) {
                    // until the odometry has handled every sample before this one
                    let through = self.last_t.saturating_sub(1);
                    wait_for_pose(pubs, &mut self.seg, through, stop, |seg| seg.waits_for(&s))?;
                }
                for (d, key) in self.seg.imu(&s) {
                    control(pubs, board, &mut self.rep, d, key)?;
                }
                pubs.imu.publish(s)?;
                self.rep.imu += 1;
            }
            Input::Frame { header, data } => {
                // Into the loaned shared memory; the stages read that memory in place.
                match pubs.frames.publish(header, &data) {
                    Ok(_) => self.rep.frames += 1,
                    Err(e @ piggyback_sdk::bus::BusError::FrameTooLarge { .. }) => {
                        tracing::warn!("{}; frame dropped", piggyback_sdk::error_chain(&e));
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            Input::Output { stream, t_ns, data, .. } => {
                if let Some((_, p)) = pubs.side.iter_mut().find(|(st, _)| st.name == stream.name) {
                    p.publish_encoded(t_ns, &data)?;
                }
            }
        }
        self.last_t = self.last_t.max(t);
        board.set_clock(self.last_t);
        if self.last_beat.is_none_or(|b| b.elapsed() >= SOURCE_BEAT) {
            // Complete through the last time but one: another input of this time may follow.
            pubs.beat(self.last_t.saturating_sub(1))?;
            self.last_beat = Some(Instant::now());
        }
        self.n += 1;
        if self.n.is_multiple_of(32) {
            // Hands a stage that (re)started since the run began its STARTED message.
            pubs.control.update_connections();
        }
        if self.n.is_multiple_of(256) {
            board.set_published(pubs.imu.published(), pubs.frames.published());
            board.set_input(summary.to_pb());
        }
        Ok(())
    }

    /// The input ended (`interrupted`: stopped; `failed`: could not be read on; `damaged`:
    /// read up to damage): ends the open run as decided for that end.
    pub fn finish(
        mut self,
        interrupted: bool,
        failed: bool,
        damaged: bool,
    ) -> anyhow::Result<PlayReport> {
        let (pubs, board, stop) = (&mut *self.pubs, self.board, self.stop);
        board.set_published(pubs.imu.published(), pubs.frames.published());
        let (how, why) = InputEnd::of(interrupted || stop.load(Ordering::Relaxed), failed, damaged);
        // The end-of-input decision reads the pose of the rest the input ended in.
        read_poses(pubs, &mut self.seg)?;
        if board.declares(names::POSE.name) {
            let through = self.last_t.saturating_sub(1);
            wait_for_pose(pubs, &mut self.seg, through, stop, Segmentation::waits_at_end)?;
        }
        if let Some((d, key)) = self.seg.finish(how, why, self.last_t) {
            control(pubs, board, &mut self.rep, d, key)?;
        }
        // Nothing more comes: the stages need not wait for the source any longer.
        pubs.beat(u64::MAX)?;
        Ok(self.rep)
    }
}

/// Plays `path` (a recording or a CSV IMU log, through the one input layer, resampled onto
/// `imu_rate_hz`) onto the bus. Returns when the input is done or `stop` is set.
#[allow(clippy::too_many_arguments)]
pub fn play(
    path: &Path,
    rate: Rate,
    imu_rate_hz: Option<f64>,
    ids: (&str, &str),
    runs: &SegmenterConfig,
    pubs: &mut Publishers,
    board: &Board,
    stop: &AtomicBool,
) -> anyhow::Result<PlayReport> {
    let mut feeder = Feeder::new(ids, runs, pubs, board, stop);
    let mut started: Option<(Instant, u64)> = None;
    let progress = crate::progress::bar(0, "play");
    let opts = input::ReadOptions {
        frames: true,
        streams: SIDE_CHANNELS.to_vec(),
        imu_rate_hz,
        ..Default::default()
    };
    let read = input::read_inputs(path, &opts, &mut |_, inp, summary| {
        if stop.load(Ordering::Relaxed) {
            return Ok(Flow::Break(()));
        }
        let t = inp.t_ns();
        // Pacing by the source clock.
        let (wall0, t0) = *started.get_or_insert((Instant::now(), t));
        if let Rate::Factor(f) = rate {
            let due = wall0 + piggyback_sdk::duration_s(t.saturating_sub(t0) as f64 * 1e-9 / f);
            while let Some(left) = due.checked_duration_since(Instant::now()) {
                if stop.load(Ordering::Relaxed) {
                    return Ok(Flow::Break(()));
                }
                std::thread::sleep(left.min(Duration::from_millis(50)));
            }
        }
        feeder.input(inp, summary)?;
        if feeder.n.is_multiple_of(256)
            && let Some(p) = &progress
        {
            p.set_position(feeder.rep.imu);
            p.set_message("IMU samples");
        }
        Ok(Flow::Continue(()))
    });
    if let Some(p) = progress {
        p.finish_and_clear();
    }
    // The run ends even when the input failed part-way: the stages close what they have.
    let failed = read.as_ref().err().map(|e| piggyback_sdk::error_chain(e));
    let mut input_rep = input::InputReport::default();
    if let Ok(r) = &read {
        board.set_input(r.imu.to_pb());
        input_rep = r.clone();
    }
    let mut rep =
        feeder.finish(input_rep.interrupted, failed.is_some(), input_rep.damaged.is_some())?;
    rep.input = input_rep;
    if let Some(d) = &rep.input.damaged {
        board.error(d.clone());
    }
    if let Some(last) = rep.input.skipped.last() {
        let n = rep.input.skipped.len();
        board.error(format!("{n} damaged chunk(s) of the recording skipped, the last: {last}"));
    }
    read?;
    Ok(rep)
}

/// Spawns playback on its own thread. The thread hands the publishers back with its report:
/// the daemon keeps them alive until the stages have stopped, because a subscriber that has
/// not yet mapped a publisher's (re)allocated segment loses the sample if the publisher is gone.
#[allow(clippy::too_many_arguments)]
pub fn spawn_play(
    path: PathBuf,
    rate: Rate,
    imu_rate_hz: Option<f64>,
    ids: (String, String),
    runs: SegmenterConfig,
    mut pubs: Publishers,
    board: Arc<Board>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<anyhow::Result<(PlayReport, Publishers)>>> {
    std::thread::Builder::new().name("source".into()).spawn(move || {
        let _span = tracing::info_span!("source", path = %path.display()).entered();
        let rep =
            play(&path, rate, imu_rate_hz, (&ids.0, &ids.1), &runs, &mut pubs, &board, &stop)?;
        Ok((rep, pubs))
    })
}
