//! The zenoh ingest's payloads (`piggyback.v1.ImuBatch` on `…/ingest/imu`,
//! `foxglove.CompressedImage` on `…/ingest/camera`) and the feed behind them (order,
//! duplicates, clock rule, validator, resampler): any sequence of payloads at any arrival times
//! gives samples in time order, never a panic.
//!
//! Input: records of [kind: u8][recv offset ms: u8][len: u16 le][payload]; the first byte
//! picks the clock rule and the resampling rate.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_sources::{ClockMode, SourceSection};
use piggyback_sources::ingest::{Feed, zenoh_ingest};
use piggyback_sdk::input::Input;

fuzz_target!(|data: &[u8]| {
    let Some((&pick, mut rest)) = data.split_first() else { return };
    let src = SourceSection {
        clock: if pick & 1 == 0 { ClockMode::Sender } else { ClockMode::Receiver },
        ..SourceSection::default()
    };
    let rate = [None, Some(50.0), Some(100.0), Some(200.0)][usize::from(pick >> 1) & 3];
    let mut feed = Feed::new(&src, "zenoh", rate);
    let mut last = 0u64;
    let mut check = |i: Input, _: &piggyback_sdk::input::InputSummary| {
        if let Input::Imu(s) = i {
            assert!(s.t_ns >= last, "samples handed on out of order: {} after {last}", s.t_ns);
            last = s.t_ns;
        }
        Ok(())
    };
    let mut recv_ns = 1_700_000_000_000_000_000u64;
    let mut frames = 0;
    while rest.len() >= 4 {
        let (kind, dt, len) = (rest[0], rest[1], usize::from(u16::from_le_bytes([rest[2], rest[3]])));
        rest = &rest[4..];
        let payload = &rest[..len.min(rest.len())];
        rest = &rest[payload.len()..];
        recv_ns += u64::from(dt) * 1_000_000;
        let arrival = if kind & 1 == 0 {
            match zenoh_ingest::imu_arrival(payload, recv_ns) {
                Ok((a, _)) => a,
                Err(_) => continue,
            }
        } else {
            frames += 1;
            match zenoh_ingest::frame_arrival(payload, frames, recv_ns) {
                Ok(a) => a,
                Err(_) => continue,
            }
        };
        if !feed.arrive(arrival, &mut check).unwrap_or(false) {
            return;
        }
    }
    let _ = feed.finish(&mut check);
});
