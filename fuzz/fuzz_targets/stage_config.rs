//! A stage's TOML config (the loop closure's `[stages.config]`, whose keys are the most
//! numerous): any text gives a config that validates or a typed error naming the key.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(table) = text.parse::<toml::Table>() else { return };
    if let Ok(cfg) = piggyback_loop_closure::LoopClosureConfig::from_toml(&table) {
        let _ = cfg.validate();
    }
});
