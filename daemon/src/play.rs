//! Playback: a recording (or CSV log) onto the bus, as the live source.
//!
//! It reads through the SDK's one input layer (`piggyback_sdk::input`): the same CSV
//! reader, the same sample validator, log-time order — as `replay` and `import` do — so a
//! defect gets the same verdict from every command (`docs/conventions.md`, "Input").
//!
//! It publishes the IMU samples and camera frames on the bus, paced at `rate` × real time from
//! the source timestamps, or as fast as the consumers take them (`max`: the bus blocks rather
//! than drops, see `piggyback_sdk::bus`). It frames them with run-control messages
//! (`STARTED` before the first sample, `ENDED` after the last, `ABORTED` when interrupted); the
//! run id comes from the data (`piggyback_proto::names::run_id`). A recording that ends early
//! plays up to the damage, then ends the run normally; a topic with an unknown schema is
//! skipped with one warning; dropped samples are logged once per stretch and counted in
//! `status`.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::RunKind;
use piggyback_sdk::bus::{Bus, FramePublisher, ImuPublisher, OutputPublisher};
use piggyback_sdk::input::{self, Flow, Input};

use crate::config::Rate;
use crate::status::Board;

/// What a playback did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct PlayReport {
    /// What the input layer read and validated.
    pub input: input::InputReport,
    pub imu: u64,
    pub frames: u64,
    /// The run's id (derived from the data: `<store>-<robot>-<first sample's second>`).
    pub run_id: Option<String>,
}

/// Publishers a playback writes to.
pub struct Publishers {
    pub imu: ImuPublisher,
    pub frames: FramePublisher,
    pub control: OutputPublisher,
}

impl Publishers {
    pub fn new(bus: &Bus) -> Result<Self, piggyback_sdk::bus::BusError> {
        Ok(Self {
            imu: bus.imu_publisher()?,
            frames: bus.frame_publisher()?,
            control: bus.stream_publisher(&names::CONTROL)?,
        })
    }
}

fn control(
    p: &mut Publishers,
    run_id: &str,
    t_ns: u64,
    kind: RunKind,
    reason: &str,
) -> Result<(), piggyback_sdk::bus::BusError> {
    let ev = pb::RunEvent {
        run_id: run_id.to_string(),
        t_ns,
        kind: kind.to_pb() as i32,
        reason: reason.to_string(),
    };
    p.control.publish(t_ns, &ev).map(|_| ())
}

/// Plays `path` (a recording or a CSV IMU log, through the one input layer) onto the bus.
/// Returns when the input is done or `stop` is set.
pub fn play(
    path: &Path,
    rate: Rate,
    ids: (&str, &str),
    pubs: &mut Publishers,
    board: &Board,
    stop: &AtomicBool,
) -> anyhow::Result<PlayReport> {
    let mut rep = PlayReport::default();
    let mut started: Option<(Instant, u64)> = None;
    let mut last_t = 0u64;
    let mut n = 0u64;
    let progress = crate::progress::bar(0, "play");
    let opts = input::ReadOptions { frames: true, ..Default::default() };
    let read = input::read_inputs(path, &opts, &mut |_, inp, summary| {
        if stop.load(Ordering::Relaxed) {
            return Ok(Flow::Break(()));
        }
        let t = inp.t_ns();
        if started.is_none() {
            let id = names::run_id(ids.0, ids.1, t);
            board.set_run(&id);
            control(pubs, &id, t, RunKind::Started, "playback")?;
            rep.run_id = Some(id);
        }
        // Pacing by the source clock.
        let (wall0, t0) = *started.get_or_insert((Instant::now(), t));
        if let Rate::Factor(f) = rate {
            let due = wall0 + Duration::from_secs_f64(t.saturating_sub(t0) as f64 * 1e-9 / f);
            while let Some(left) = due.checked_duration_since(Instant::now()) {
                if stop.load(Ordering::Relaxed) {
                    return Ok(Flow::Break(()));
                }
                std::thread::sleep(left.min(Duration::from_millis(50)));
            }
        }
        match inp {
            Input::Imu(s) => {
                pubs.imu.publish(s)?;
                rep.imu += 1;
            }
            Input::Frame { header, data } => {
                // Into the loaned shared memory; the stages read that memory in place.
                match pubs.frames.publish(header, &data) {
                    Ok(_) => rep.frames += 1,
                    Err(e @ piggyback_sdk::bus::BusError::FrameTooLarge { .. }) => {
                        tracing::warn!("{}; frame dropped", piggyback_sdk::error_chain(&e));
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            Input::Output { .. } => {}
        }
        last_t = last_t.max(t);
        board.set_clock(last_t);
        n += 1;
        if n.is_multiple_of(32) {
            // Hands a stage that (re)started since the run began its STARTED message.
            pubs.control.update_connections();
        }
        if n.is_multiple_of(256) {
            board.set_published(pubs.imu.published(), pubs.frames.published());
            board.set_input(summary.to_pb());
            if let Some(p) = &progress {
                p.set_position(rep.imu);
                p.set_message("IMU samples");
            }
        }
        Ok(Flow::Continue(()))
    });
    board.set_published(pubs.imu.published(), pubs.frames.published());
    if let Some(p) = progress {
        p.finish_and_clear();
    }
    // The run ends even when the input failed part-way: the stages close what they have.
    let failed = read.as_ref().err().map(|e| piggyback_sdk::error_chain(e));
    if let Ok(r) = &read {
        board.set_input(r.imu.to_pb());
        rep.input = r.clone();
    }
    if let Some(id) = rep.run_id.clone() {
        let interrupted = rep.input.interrupted || stop.load(Ordering::Relaxed);
        let (kind, why) = if interrupted {
            (RunKind::Aborted, "interrupted")
        } else if failed.is_some() {
            (RunKind::Aborted, "input failed")
        } else if rep.input.damaged.is_some() {
            (RunKind::Ended, "recording ended early")
        } else {
            (RunKind::Ended, "end of recording")
        };
        control(pubs, &id, last_t, kind, why)?;
    }
    if let Some(d) = &rep.input.damaged {
        board.error(d.clone());
    }
    read?;
    Ok(rep)
}

/// Spawns playback on its own thread. The thread hands the publishers back with its report:
/// the daemon keeps them alive until the stages have stopped, because a subscriber that has
/// not yet mapped a publisher's (re)allocated segment loses the sample if the publisher is gone.
pub fn spawn_play(
    path: PathBuf,
    rate: Rate,
    ids: (String, String),
    mut pubs: Publishers,
    board: Arc<Board>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<anyhow::Result<(PlayReport, Publishers)>>> {
    std::thread::Builder::new().name("source".into()).spawn(move || {
        let _span = tracing::info_span!("source", path = %path.display()).entered();
        let rep = play(&path, rate, (&ids.0, &ids.1), &mut pubs, &board, &stop)?;
        Ok((rep, pubs))
    })
}
