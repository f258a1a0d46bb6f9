//! The MCAP reader and the input layer (`piggyback_sdk::input::read_inputs`: chunks, CRCs,
//! damage skipping, the reorder buffer, the validator, the resampler) with frames and every
//! recorded stage stream asked for: any bytes give inputs, a damage report or a typed error,
//! never a panic or an allocation the file does not pay for.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_proto::names;
use piggyback_sdk::input::{ReadOptions, read_inputs};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("run.mcap");
    std::fs::write(&path, data).expect("write the input");
    let opts = ReadOptions {
        frames: true,
        streams: names::ALL
            .iter()
            .filter(|s| s.mcap != names::IMU.mcap && s.mcap != names::FRAME.mcap)
            .collect(),
        imu_rate_hz: Some(50.0),
        ..ReadOptions::default()
    };
    let _ = read_inputs(&path, &opts, &mut |_, _, _| Ok(std::ops::ControlFlow::Continue(())));
    // the metadata reader too (the simulator's truth, the recording's provenance)
    if let Ok(r) = piggyback_recording::Reader::open(&path) {
        let _ = r.metadata();
        let _ = r.topic_counts();
    }
});
