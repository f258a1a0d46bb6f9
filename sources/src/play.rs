//! Playback: a recording (or CSV log) onto the bus, as the live source.
//!
//! It reads through the SDK's one input layer (`piggyback_sdk::input`): the same CSV
//! reader, the same sample validator, log-time order — as `replay` and `import` do — so a
//! defect gets the same verdict from every command (`docs/conventions.md`, "Input").
//!
//! It publishes the IMU samples and camera frames on the bus, paced at `rate` × real time from
//! the source timestamps, or as fast as the consumers take them (`max`: the bus blocks rather
//! than drops, see `piggyback_sdk::bus`). It knows nothing of runs: the SDK's run segmentation
//! (`piggyback_sdk::runs::live`, the component `replay` runs in process) reads the samples and
//! the odometry's poses off the bus and publishes the run events; the source tells it only
//! where the input ended ([`EndOfInput`]). A recording that ends early plays up to the damage,
//! then ends as at any end of input; a topic with an unknown schema is skipped with one
//! warning; dropped samples are logged once per stretch and counted in `status`. Every few
//! milliseconds while it publishes, and with `u64::MAX` once its input has ended, the source
//! tells the stages its watermark on the health service (a heartbeat named `source`): the
//! stages' schedulers wait on it.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::bus::{Bus, FramePublisher, ImuPublisher, OutputPublisher};
use piggyback_sdk::input::{self, Flow, Input};
use piggyback_sdk::runs::InputEnd;
use piggyback_sdk::runs::live::EndOfInput;

use crate::Rate;
use piggyback_sdk::board::Board;

/// What a playback did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct PlayReport {
    /// What the input layer read and validated.
    pub input: input::InputReport,
    pub imu: u64,
    pub frames: u64,
}

/// How often the source tells its watermark (`piggyback_sdk::schedule`) while it publishes.
const SOURCE_BEAT: Duration = Duration::from_millis(5);

/// Publishers a playback writes to.
pub struct Publishers {
    pub imu: ImuPublisher,
    pub frames: FramePublisher,
    /// The camera's side channels a recording carries (camera_info, depth, products_seen),
    /// played onto the bus like the frames they belong to.
    pub side: Vec<(&'static names::Stream, OutputPublisher)>,
    /// The source's heartbeat: its watermark, for the stages' schedulers.
    pub health: OutputPublisher,
    /// Where the run segmentation learns that the input ended.
    end: EndOfInput,
}

/// The recorded camera side channels a playback publishes (see [`Publishers::side`]).
pub const SIDE_CHANNELS: [&names::Stream; 3] =
    [&names::CAMERA_INFO, &names::DEPTH, &names::PRODUCTS_SEEN];

impl Publishers {
    /// Publishers on `bus`, telling `end` where the input ended.
    pub fn new(bus: &Bus, end: EndOfInput) -> Result<Self, piggyback_sdk::bus::BusError> {
        Ok(Self {
            imu: bus.imu_publisher()?,
            frames: bus.frame_publisher()?,
            end,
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

/// What every source does with each input it hands on: the bus, the board, the watermark.
/// Playback of a file ([`play`]) and the live sources (`crate::ingest`) feed through it, so a
/// live stream and a recording of it reach the stages the same way.
pub struct Feeder<'a> {
    pubs: &'a mut Publishers,
    board: &'a Board,
    stop: &'a AtomicBool,
    last_t: u64,
    last_beat: Option<Instant>,
    n: u64,
    pub rep: PlayReport,
}

impl<'a> Feeder<'a> {
    pub fn new(pubs: &'a mut Publishers, board: &'a Board, stop: &'a AtomicBool) -> Self {
        Self { pubs, board, stop, last_t: 0, last_beat: None, n: 0, rep: PlayReport::default() }
    }

    /// Hands one validated input on (see [`play`]).
    pub fn input(&mut self, inp: Input, summary: &input::InputSummary) -> anyhow::Result<()> {
        let (pubs, board) = (&mut *self.pubs, self.board);
        let t = inp.t_ns();
        match inp {
            Input::Imu(s) => {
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
        if self.n.is_multiple_of(256) {
            board.set_published(pubs.imu.published(), pubs.frames.published());
            board.set_input(summary.to_pb());
        }
        Ok(())
    }

    /// The input ended (`interrupted`: stopped; `failed`: could not be read on; `damaged`:
    /// read up to damage): tells the run segmentation, which ends the open run as decided for
    /// that end, and the stages that nothing more comes.
    pub fn finish(
        self,
        interrupted: bool,
        failed: bool,
        damaged: bool,
    ) -> anyhow::Result<PlayReport> {
        let (pubs, board, stop) = (&mut *self.pubs, self.board, self.stop);
        board.set_published(pubs.imu.published(), pubs.frames.published());
        let (how, why) = InputEnd::of(interrupted || stop.load(Ordering::Relaxed), failed, damaged);
        pubs.end.end(how, why, self.last_t);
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
    pubs: &mut Publishers,
    board: &Board,
    stop: &AtomicBool,
) -> anyhow::Result<PlayReport> {
    let mut feeder = Feeder::new(pubs, board, stop);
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
    mut pubs: Publishers,
    board: Arc<Board>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<anyhow::Result<(PlayReport, Publishers)>>> {
    std::thread::Builder::new().name("source".into()).spawn(move || {
        let _span = tracing::info_span!("source", path = %path.display()).entered();
        let rep = play(&path, rate, imu_rate_hz, &mut pubs, &board, &stop)?;
        Ok((rep, pubs))
    })
}
