//! The zenoh transport of the live source: a phone app built on zenoh's Kotlin or Swift
//! bindings (or `piggyback stream`) puts `piggyback.v1.ImuBatch` on
//! `piggyback/<store>/<robot>/ingest/imu` and `foxglove.CompressedImage` on `…/ingest/camera`
//! (`docs/ingest.md`). The subscriptions live on the fleet bridge's session.

use std::sync::Arc;
use std::sync::mpsc::{SyncSender, TrySendError};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::shm::{FrameHeader, ImuSample};
use prost::Message;
use zenoh::Wait;

use super::{Arrival, Transport, TransportCounters};

fn send(tx: &SyncSender<Arrival>, c: &TransportCounters, a: Arrival) {
    match tx.try_send(a) {
        Ok(()) => {}
        Err(TrySendError::Full(a)) => {
            if let Arrival::Frame { data, .. } = &a {
                c.queued_bytes.fetch_sub(data.len() as u64, std::sync::atomic::Ordering::Relaxed);
            }
            c.reject("the ingest queue is full (the source is behind)")
        }
        Err(TrySendError::Disconnected(_)) => {}
    }
}

/// An `…/ingest/imu` payload (`piggyback.v1.ImuBatch`) received at `recv_ns`, as the source
/// takes it, and whether the sender said its stream ends after it.
pub fn imu_arrival(payload: &[u8], recv_ns: u64) -> Result<(Arrival, bool), prost::DecodeError> {
    let b = pb::ImuBatch::decode(payload)?;
    let samples = b.samples.iter().map(ImuSample::from).collect();
    Ok((Arrival::Imu { batch: Some(b.seq), samples, recv_ns, newest_ns: None }, b.last))
}

/// An `…/ingest/camera` payload (`foxglove.CompressedImage`) received at `recv_ns`, as the
/// source's frame number `seq`.
pub fn frame_arrival(payload: &[u8], seq: u64, recv_ns: u64) -> Result<Arrival, String> {
    let (t_ns, width, height, enc, data) =
        piggyback_recording::mirror::frame_of_compressed_image(payload)
            .map_err(|e| e.to_string())?;
    let header = FrameHeader { t_ns, seq, width, height, encoding: enc as u32, _reserved: 0 };
    Ok(Arrival::Frame { header, data, recv_ns })
}

/// Subscribes to this robot's ingest keys; arrivals go to `tx`.
pub fn start(
    session: &zenoh::Session,
    store: &str,
    robot: &str,
    tx: SyncSender<Arrival>,
) -> anyhow::Result<Transport> {
    let counters = Arc::new(TransportCounters::default());
    let imu_key = names::fleet_key(store, robot, names::INGEST_IMU)?;
    let cam_key = names::fleet_key(store, robot, names::INGEST_CAMERA)?;
    let (c, t) = (counters.clone(), tx.clone());
    let imu = session
        .declare_subscriber(&imu_key)
        .callback(move |sample| {
            let recv_ns = piggyback_sdk::wall_ns();
            match imu_arrival(sample.payload().to_bytes().as_ref(), recv_ns) {
                Ok((arrival, last)) => {
                    send(&t, &c, arrival);
                    if last {
                        // not a blocking send in zenoh's receive thread: the source ends
                        // once it has taken what is queued
                        c.ended.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                }
                Err(e) => {
                    c.reject(format!("{}: not a piggyback.v1.ImuBatch: {e}", sample.key_expr()))
                }
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("ingest: cannot subscribe to {imu_key}: {e}"))?;
    let (c, t) = (counters.clone(), tx);
    let seq = std::sync::atomic::AtomicU64::new(0);
    let cam = session
        .declare_subscriber(&cam_key)
        .callback(move |sample| {
            let recv_ns = piggyback_sdk::wall_ns();
            let n = seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            match frame_arrival(sample.payload().to_bytes().as_ref(), n, recv_ns) {
                Ok(arrival) => {
                    let Arrival::Frame { data, .. } = &arrival else { return };
                    if c.room_for_frame(data.len()) {
                        send(&t, &c, arrival);
                    }
                }
                Err(e) => c.reject(format!("{}: {e}", sample.key_expr())),
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("ingest: cannot subscribe to {cam_key}: {e}"))?;
    tracing::info!(imu = %imu_key, camera = %cam_key, "zenoh ingest listening");
    Ok(Transport { counters, _guard: Box::new((imu, cam)) })
}
