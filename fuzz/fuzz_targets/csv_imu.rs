//! The CSV IMU reader (`piggyback_sdk::input::read_imu_csv` through `read_inputs`, as `play`,
//! `replay` and `import` read a CSV): any bytes give samples or a typed error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_sdk::input::{ReadOptions, read_inputs};

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("imu.csv");
    std::fs::write(&path, data).expect("write the input");
    let opts = ReadOptions { imu_rate_hz: Some(50.0), ..ReadOptions::default() };
    let _ = read_inputs(&path, &opts, &mut |_, _, _| Ok(std::ops::ControlFlow::Continue(())));
});
