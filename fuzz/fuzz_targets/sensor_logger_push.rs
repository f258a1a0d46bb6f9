//! Sensor Logger's HTTP push body (JSON): any bytes give readings or a typed error, and the
//! decoder (both phone conventions, the two streams joined on the stages' grid) takes any
//! readings.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_sources::PhonePlatform;
use piggyback_sources::ingest::sensorlogger::{Decoder, parse_push};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, body)) = data.split_first() else { return };
    let platform = if pick & 1 == 0 { PhonePlatform::Android } else { PhonePlatform::Ios };
    let rate = [50.0, 100.0, 200.0, 400.0][usize::from(pick >> 1) & 3];
    let Ok((id, readings)) = parse_push(body) else { return };
    let mut d = Decoder::new(platform, rate);
    if d.first_time(&id) {
        let _ = d.push(readings);
        let _ = d.finish();
    }
});
