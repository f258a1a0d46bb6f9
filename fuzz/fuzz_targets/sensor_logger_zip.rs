//! A Sensor Logger zip export (`piggyback import EXPORT.zip`): any file gives a recording or
//! a typed error naming the file and the entry, and never leaves a half-written output.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_sources::import;

fuzz_target!(|data: &[u8]| {
    let Ok(dir) = tempfile::tempdir() else { return };
    let zip = dir.path().join("export.zip");
    let out = dir.path().join("out.mcap");
    if std::fs::write(&zip, data).is_err() {
        return;
    }
    match import::import_sensor_logger(&zip, &out, None, 50.0) {
        Ok(_) => assert!(out.exists(), "an import that succeeded wrote its recording"),
        Err(_) => assert!(!out.exists(), "a failed import leaves no output behind"),
    }
});
