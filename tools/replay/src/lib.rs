//! Offline tools on recordings, through the configured pipeline: [`replay`] (the stages run on
//! a recording by the SDK's replay engine, as the daemon runs them live) and [`calibrate`] (the
//! phone camera's calibration for the mapping stage, which replays the recording for the
//! phone's mount). The `plot` feature draws the replayed run (`replay --plot`, through the
//! evaluation's plotter); the edge build leaves it out. (`simulate` and `eval` are the
//! `piggyback-sim` and `piggyback-eval` crates beside this one in `tools/`.)

pub mod calibrate;
pub mod replay;
