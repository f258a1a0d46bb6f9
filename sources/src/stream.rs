//! `piggyback stream FILE`: the reference publisher of the zenoh ingest (`docs/ingest.md`). It
//! streams a recording or CSV IMU log, at its own rate and paced at real time (or faster), as
//! a phone app would: `piggyback.v1.ImuBatch` every `batch_ms` on
//! `piggyback/<store>/<robot>/ingest/imu` and each camera frame as a
//! `foxglove.CompressedImage` on `…/ingest/camera`, then a last, empty batch marked `last`.
//! `--repeat N` streams the file N times back to back, each time following the one before (a
//! night of runs from one recording, for the soak: `scripts/soak.sh`).
//!
//! Puts block rather than drop when the network is behind (zenoh congestion control
//! `Block`), and the stream waits (up to `wait_s`) until the daemon's subscription is seen, so
//! no sample is lost to a daemon that was still starting.

use std::path::Path;
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::input::{self, Flow, Input};
use prost::Message;
use zenoh::Wait;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;

use crate::Rate;

/// What a stream sent.
#[derive(Debug, Default, serde::Serialize)]
pub struct StreamReport {
    pub batches: u64,
    pub samples: u64,
    pub frames: u64,
    /// Times the file was streamed (`--repeat`).
    pub repetitions: u64,
    /// The source's span, s (all repetitions).
    pub span_s: f64,
    pub wall_s: f64,
}

/// How a stream is paced and stamped (the `piggyback stream` flags).
#[derive(Debug, Clone, Copy)]
pub struct StreamOptions {
    /// Pace: a factor of real time, or as fast as the network takes it.
    pub rate: Rate,
    /// One IMU batch per this many ms of samples.
    pub batch_ms: u64,
    /// How long to wait for the daemon's subscription, s.
    pub wait_s: f64,
    /// Move the file's times so that its first input is now.
    pub restamp: bool,
    /// Times the file is streamed, back to back.
    pub repeat: u64,
}

/// A fault on purpose (`--clock-step AT:BY`): the phone's clock set by `by_s` seconds once
/// `at_s` seconds of the stream have been sent; every later stamp carries it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockStep {
    pub at_s: f64,
    pub by_s: f64,
}

impl std::str::FromStr for ClockStep {
    type Err = String;
    fn from_str(v: &str) -> Result<Self, String> {
        let bad = || format!("{v:?}: expected AT:BY in seconds, e.g. 10:3600 or 20:-3600");
        let (a, b) = v.split_once(':').ok_or_else(bad)?;
        let (at_s, by_s): (f64, f64) =
            (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
        if !(at_s.is_finite() && by_s.is_finite() && at_s >= 0.0 && by_s.abs() <= 86_400.0 * 365.0)
        {
            return Err(format!("{v:?}: AT must be 0 or more and BY at most a year either way"));
        }
        Ok(Self { at_s, by_s })
    }
}

/// Streams `path` to `store`/`robot` over `session`.
pub fn stream(
    session: &zenoh::Session,
    path: &Path,
    ids: (&str, &str),
    opt: StreamOptions,
    steps: &[ClockStep],
) -> anyhow::Result<StreamReport> {
    let StreamOptions { rate, batch_ms, wait_s, restamp, repeat } = opt;
    let imu_key = names::fleet_key(ids.0, ids.1, names::INGEST_IMU)?;
    let cam_key = names::fleet_key(ids.0, ids.1, names::INGEST_CAMERA)?;
    let declare = |key: &str, schema: &str| {
        session
            .declare_publisher(key.to_string())
            .encoding(Encoding::APPLICATION_PROTOBUF.with_schema(schema))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot declare a publisher on {key}: {e}"))
    };
    let imu_pub = declare(&imu_key, names::INGEST_IMU_SCHEMA)?;
    let cam_pub = declare(&cam_key, names::INGEST_CAMERA_SCHEMA)?;
    let until = Instant::now() + piggyback_sdk::duration_s(wait_s);
    loop {
        let matched = imu_pub
            .matching_status()
            .wait()
            .map_err(|e| anyhow::anyhow!("{imu_key}: matching status: {e}"))?
            .matching();
        if matched {
            break;
        }
        if Instant::now() >= until {
            anyhow::bail!(
                "no daemon subscribes to {imu_key} after {wait_s} s: is a daemon with source.kind = \"zenoh\", store {:?} and robot {:?} reachable?",
                ids.0,
                ids.1
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut rep = StreamReport::default();
    let mut batch = pb::ImuBatch::default();
    let batch_ns = batch_ms.max(1) * 1_000_000;
    let mut batch_start: Option<u64> = None;
    let mut started: Option<(Instant, u64)> = None;
    let mut first_last: Option<(u64, u64)> = None;
    let wall0 = Instant::now();
    let put_batch = |batch: &mut pb::ImuBatch, rep: &mut StreamReport| -> anyhow::Result<()> {
        batch.sent_ns = piggyback_sdk::wall_ns();
        batch.seq = rep.batches;
        imu_pub
            .put(batch.encode_to_vec())
            .wait()
            .map_err(|e| anyhow::anyhow!("{imu_key}: put: {e}"))?;
        rep.batches += 1;
        batch.samples.clear();
        Ok(())
    };
    // The file as it is: no resampling here (the daemon does it), frames too.
    let opts = input::ReadOptions { frames: true, ..Default::default() };
    // Where the next repetition's first IMU sample goes (the previous one's last plus its
    // sample period), when not restamped.
    let mut next_start: Option<u64> = None;
    for _ in 0..repeat.max(1) {
        // --restamp: the file's times moved so that its first input is now (a phone on NTP
        // time); else each repetition follows the one before.
        let mut shift: Option<i64> = None;
        let mut imu_span: Option<(u64, u64, u64)> = None; // first, last, samples (shifted)
        let read = input::read_inputs(path, &opts, &mut |_, inp, _| {
            let raw = inp.t_ns();
            let d = *shift.get_or_insert_with(|| match (restamp, next_start) {
                (true, _) => piggyback_sdk::wall_ns() as i64 - raw as i64,
                (false, Some(at)) => at as i64 - raw as i64,
                (false, None) => 0,
            });
            let t = raw.saturating_add_signed(d);
            first_last = Some(first_last.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
            let (wall_start, t0) = *started.get_or_insert((Instant::now(), t));
            // the phone's clock as set so far (the pacing goes by the true time)
            let sent_s = t.saturating_sub(t0) as f64 * 1e-9;
            let set_ns: i64 =
                steps.iter().filter(|c| sent_s >= c.at_s).map(|c| (c.by_s * 1e9) as i64).sum();
            if let Rate::Factor(f) = rate {
                let due =
                    wall_start + piggyback_sdk::duration_s(t.saturating_sub(t0) as f64 * 1e-9 / f);
                if let Some(left) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(left);
                }
            }
            match inp {
                Input::Imu(mut s) => {
                    s.t_ns = t.saturating_add_signed(set_ns);
                    imu_span =
                        Some(imu_span.map_or((t, t, 1), |(a, b, n)| (a.min(t), b.max(t), n + 1)));
                    // batches by the true time (a clock set back must not hold one open)
                    let start = *batch_start.get_or_insert(t);
                    batch.samples.push(pb::ImuSample::from(&s));
                    rep.samples += 1;
                    if t >= start + batch_ns {
                        put_batch(&mut batch, &mut rep)?;
                        batch_start = None;
                    }
                }
                Input::Frame { mut header, data } => {
                    header.t_ns = t.saturating_add_signed(set_ns);
                    let format = piggyback_recording::mirror::image_format(
                        pb::ImageEncoding::try_from(header.encoding as i32)
                            .unwrap_or(pb::ImageEncoding::Jpeg),
                    );
                    let img = piggyback_recording::mirror::compressed_image(
                        header.t_ns,
                        piggyback_recording::mirror::CAMERA_FRAME,
                        format,
                        data,
                    );
                    cam_pub
                        .put(img.encode_to_vec())
                        .wait()
                        .map_err(|e| anyhow::anyhow!("{cam_key}: put: {e}"))?;
                    rep.frames += 1;
                }
                Input::Output { .. } => {}
            }
            Ok(Flow::Continue(()))
        })?;
        if read.damaged.is_some() {
            tracing::warn!(path = %path.display(), "the recording was damaged; streamed up to the damage");
        }
        next_start = imu_span.map(|(a, b, n)| b + (b - a) / n.saturating_sub(1).max(1));
        rep.repetitions += 1;
    }
    if !batch.samples.is_empty() {
        put_batch(&mut batch, &mut rep)?;
    }
    batch.last = true;
    put_batch(&mut batch, &mut rep)?;
    rep.span_s = first_last.map_or(0.0, |(a, b)| (b - a) as f64 * 1e-9);
    rep.wall_s = wall0.elapsed().as_secs_f64();
    Ok(rep)
}
