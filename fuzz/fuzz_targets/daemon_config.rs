//! The daemon's config file (`piggyback run --config`, `piggyback config check`): any text
//! gives a config or every problem with its key path, and a config that parses validates
//! without a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_config as config;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(cfg) = config::parse(std::path::Path::new("fuzz.toml"), text) {
        let _ = config::validate(&cfg);
        let _ = config::warnings(&cfg);
    }
});
