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
            let recv_ns = crate::status::wall_ns();
            match pb::ImuBatch::decode(sample.payload().to_bytes().as_ref()) {
                Ok(b) => {
                    let samples = b.samples.iter().map(ImuSample::from).collect();
                    send(
                        &t,
                        &c,
                        Arrival::Imu { batch: Some(b.seq), samples, recv_ns, newest_ns: None },
                    );
                    if b.last {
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
            let recv_ns = crate::status::wall_ns();
            match piggyback_proto::mirror::frame_of_compressed_image(
                sample.payload().to_bytes().as_ref(),
            ) {
                Ok((t_ns, width, height, enc, data)) => {
                    let header = FrameHeader {
                        t_ns,
                        seq: seq.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
                        width,
                        height,
                        encoding: enc as u32,
                        _reserved: 0,
                    };
                    if c.room_for_frame(data.len()) {
                        send(&t, &c, Arrival::Frame { header, data, recv_ns });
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
