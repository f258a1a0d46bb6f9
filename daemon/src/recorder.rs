//! The recorder: every bus message and every stage result into one MCAP file.
//!
//! It subscribes before the source starts, so it sees the run from its first sample. IMU
//! samples and frames with the camera's side channels a source publishes beside them
//! (camera_info, depth, products_seen; unless `recorder.record_inputs = false`), the camera
//! calibration of the config's mapping stage (a phone sends none; once, at the first sample's
//! time), run control, the output
//! streams the stages *declare* with `record = true` (read from their heartbeats, so a
//! third-party stage's streams are recorded like ours; the daemon waits for every stage's first
//! heartbeat before the source starts) and, once a second, the daemon's status are written with
//! protobuf schemas. Every channel is stamped with the one run clock (the source's time; the
//! status too, with the wall clock inside the message). Poses are mirrored as Foxglove
//! `PoseInFrame` and `FrameTransform` (odom → base_link) so Foxglove shows them in 3D. Chunks are closed and flushed every `recorder.chunk_bytes` or
//! `recorder.flush_interval`: a crash or SIGKILL of the daemon loses at most that much (see
//! `piggyback_recording`). On stop it drains its queues, then writes the index.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_recording::{Writer, WriterOptions};
use piggyback_sdk::bus::{Bus, BusOptions, FrameSubscriber, ImuSubscriber, OutputSubscriber};

use crate::config::RecorderSection;
use crate::status::Board;

struct Subs {
    imu: Option<ImuSubscriber>,
    frames: Option<FrameSubscriber>,
    /// The camera's side channels a source publishes with its frames (camera_info, depth,
    /// products_seen: `crate::sources::play::SIDE_CHANNELS`), with the inputs.
    side: Vec<(&'static Stream, OutputSubscriber)>,
    outputs: Vec<(&'static Stream, OutputSubscriber)>,
}

/// The recorder's subscriptions, made before anything is published.
pub struct Recorder {
    bus: Bus,
    subs: Subs,
    writer: Writer,
    /// The board's declarations version last followed.
    declarations_seen: u64,
    /// The camera calibration of the config, written at the first message's time: a phone
    /// sends none, so without it a replay of the recording could place no capture.
    camera: Option<pb::CameraInfo>,
}

impl Recorder {
    pub fn new(
        cfg: &RecorderSection,
        path: &std::path::Path,
        bus_opts: &BusOptions,
        camera: Option<pb::CameraInfo>,
    ) -> anyhow::Result<Self> {
        let bus = Bus::open("recorder", bus_opts)?;
        let side = if cfg.record_inputs {
            crate::sources::play::SIDE_CHANNELS
                .iter()
                .map(|&st| Ok((st, bus.stream_subscriber(st)?)))
                .collect::<Result<_, piggyback_sdk::bus::BusError>>()?
        } else {
            Vec::new()
        };
        let subs = Subs {
            imu: if cfg.record_inputs { Some(bus.imu_subscriber()?) } else { None },
            frames: if cfg.record_inputs { Some(bus.frame_subscriber()?) } else { None },
            side,
            // the run events and every stage output: as declared (the board declares the
            // daemon's own run events)
            outputs: Vec::new(),
        };
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let writer = Writer::create(
            path,
            WriterOptions {
                chunk_bytes: cfg.chunk_bytes,
                flush_interval: cfg.flush_interval,
                ..Default::default()
            },
        )?;
        Ok(Self { bus, subs, writer, declarations_seen: 0, camera })
    }

    /// Subscribes to streams the stages declared since the last call.
    fn follow_declarations(&mut self, board: &Board) -> anyhow::Result<()> {
        let Some((version, decls)) = board.declarations(self.declarations_seen) else {
            return Ok(());
        };
        self.declarations_seen = version;
        for d in decls {
            if !d.record || self.subs.outputs.iter().any(|(s, _)| s.name == d.stream.name) {
                continue;
            }
            let stream = d.stream;
            tracing::debug!(
                stream = stream.name,
                topic = stream.mcap,
                "recording a declared stream"
            );
            self.subs.outputs.push((stream, self.bus.stream_subscriber(stream)?));
            board.follows("recorder", stream.name);
        }
        Ok(())
    }

    /// Writes everything queued now; returns how many messages.
    fn drain(&mut self) -> anyhow::Result<u64> {
        let mut n = 0;
        if let Some(sub) = self.subs.imu.as_mut() {
            while let Some(s) = sub.try_recv()? {
                if let Some(mut ci) = self.camera.take() {
                    ci.t_ns = s.t_ns;
                    self.writer.write_camera_info(&ci)?;
                }
                self.writer.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(&s))?;
                n += 1;
            }
        }
        if let Some(sub) = self.subs.frames.as_mut() {
            while let Some(f) = sub.try_recv()? {
                let h = *f.user_header();
                let msg = pb::Frame {
                    t_ns: h.t_ns,
                    seq: h.seq,
                    width: h.width,
                    height: h.height,
                    encoding: h.encoding as i32,
                    data: f.payload().to_vec(),
                };
                self.writer.write_frame(&msg)?;
                n += 1;
            }
        }
        for (stream, sub) in self.subs.side.iter_mut().chain(&mut self.subs.outputs) {
            while let Some(m) = sub.try_recv()? {
                let h = *m.user_header();
                if stream.name == names::CAMERA_INFO.name
                    && let Ok(ci) = <pb::CameraInfo as prost::Message>::decode(m.payload())
                {
                    // with its Foxglove mirror, as the simulator writes it
                    self.writer.write_camera_info(&ci)?;
                } else {
                    self.writer.write_stream(stream, h.t_ns, h.seq as u32, m.payload())?;
                }
                n += 1;
            }
        }
        Ok(n)
    }

    /// Records until `stop` is set, then drains and closes the file. Returns messages written.
    pub fn run(mut self, board: Arc<Board>, stop: Arc<AtomicBool>) -> anyhow::Result<u64> {
        let waiter = self.bus.waiter()?;
        let mut last_status = Instant::now();
        loop {
            let stopping = stop.load(Ordering::Relaxed);
            self.follow_declarations(&board)?;
            let n = self.drain()?;
            board.set_recorded(self.writer.messages());
            if last_status.elapsed() >= Duration::from_secs(1) {
                let st = board.snapshot();
                // On the run clock, like every other channel (none before the first sample).
                if st.t_ns > 0 {
                    self.writer.write(names::STATUS.mcap, st.t_ns, &st)?;
                }
                last_status = Instant::now();
            }
            if stopping && n == 0 {
                break;
            }
            if n == 0 {
                waiter.wait(Duration::from_millis(100))?;
            }
        }
        let st = board.snapshot();
        if st.t_ns > 0 {
            self.writer.write(names::STATUS.mcap, st.t_ns, &st)?;
        }
        let n = self.writer.finish()?;
        board.set_recorded(n);
        Ok(n)
    }
}
