//! Offline tools on recordings: the configured pipeline replayed through the SDK's replay
//! engine ([`replay`]) and the phone camera's calibration for the mapping stage
//! ([`calibrate`]). (`simulate` and `eval` are the `piggyback-sim` and `piggyback-eval`
//! crates, behind the `tools` feature.)

pub mod calibrate;
pub mod replay;
