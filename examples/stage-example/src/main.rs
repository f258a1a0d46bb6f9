//! `piggyback-stage-example`: the speedometer as its own executable.
//!
//! The daemon's supervisor starts it for a `[[stages]] kind = "external"` entry and hands it,
//! in the environment ([`piggyback_sdk::runner::env`]), the stage's name, the daemon's
//! effective config (bus settings, heartbeat, the stage's `[stages.config]`), the recording to
//! rebuild its state from after a restart, and the log format. Started any other way it exits
//! with status 1 and says which variable is missing.
//!
//! Logs go to stderr (the supervisor collects them): JSON when `PIGGYBACK_LOG_FORMAT=json`,
//! text otherwise, filtered by `RUST_LOG` (default `info`).

use std::io::IsTerminal;
use std::process::ExitCode;

use piggyback_sdk::runner::{env, stage_main};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::filter::LevelFilter;

fn main() -> ExitCode {
    init_logs();
    stage_main(piggyback_stage_example::build)
}

fn init_logs() {
    let filter =
        EnvFilter::builder().with_default_directive(LevelFilter::INFO.into()).from_env_lossy();
    let logs = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    if std::env::var(env::LOG_FORMAT).is_ok_and(|f| f == "json") {
        logs.json().init();
    } else {
        logs.with_ansi(std::io::stderr().is_terminal()).init();
    }
}
