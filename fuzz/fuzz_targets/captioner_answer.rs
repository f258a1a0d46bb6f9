//! The captioner's answer (a multimodal model's text, asked for JSON but free to say anything):
//! any text gives items or none, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    for item in piggyback_mapping::captioner::parse_answer(&text) {
        assert!(!item.name.trim().is_empty(), "an item without a name: {item:?}");
    }
});
