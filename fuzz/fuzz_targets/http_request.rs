//! The HTTP push endpoint's whole request path on bytes (hyper, the limits, the token check,
//! the push decoder): any bytes a client sends give an answer or a closed connection, and only
//! an authorised, well-formed push hands anything to the source.
#![no_main]

use libfuzzer_sys::fuzz_target;
use piggyback_sources::PhonePlatform;
use piggyback_sources::ingest::http;

const TOKEN: &str = "0123456789abcdef0123";

fuzz_target!(|data: &[u8]| {
    let Ok((written, arrivals)) = http::answer(data, Some(TOKEN), 64 * 1024, PhonePlatform::Android, 50.0)
    else {
        return;
    };
    if !arrivals.is_empty() {
        let text = String::from_utf8_lossy(&written);
        assert!(text.starts_with("HTTP/1.1 200"), "arrivals from a request answered {text:?}");
        assert!(
            String::from_utf8_lossy(data).contains(TOKEN),
            "arrivals from a request without the token"
        );
    }
});
