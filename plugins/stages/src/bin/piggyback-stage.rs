//! `piggyback-stage NAME [--config FILE]`: one built-in stage as its own process, the lean
//! executable the supervisor starts for a `mode = "process"` stage when it lies beside the
//! daemon's (it links the stages and the SDK, not the daemon, the fleet, the sources or the
//! tools, so each stage process maps a fraction of `piggyback`'s pages). The same entry point as
//! `piggyback stage NAME` ([`piggyback_stages::process_main`]), with its exit statuses.
//!
//! `--source-id` prints the sources it was built from, which the supervisor compares with its
//! own before it uses this executable. Without arguments it reads the stage's name and config from the environment the supervisor
//! sets (`piggyback_sdk::runner::env`); the log format from `PIGGYBACK_LOG_FORMAT`.

use std::path::PathBuf;
use std::process::ExitCode;

const USAGE: &str = "usage: piggyback-stage [NAME] [--config FILE] | --source-id";

fn main() -> ExitCode {
    let mut name = None;
    let mut config = None;
    let mut args = std::env::args_os().skip(1);
    while let Some(a) = args.next() {
        match a.to_str() {
            Some("--config") => match args.next() {
                Some(f) => config = Some(PathBuf::from(f)),
                None => return usage("--config needs a FILE"),
            },
            Some("--source-id") => {
                println!("{}", piggyback_stages::SOURCE_ID);
                return ExitCode::SUCCESS;
            }
            Some("-h" | "--help") => {
                eprintln!("{USAGE}");
                return ExitCode::SUCCESS;
            }
            Some(s) if !s.starts_with('-') && name.is_none() => name = Some(s.to_string()),
            _ => return usage(&format!("unexpected argument {a:?}")),
        }
    }
    let json = std::env::var(piggyback_sdk::runner::env::LOG_FORMAT).is_ok_and(|f| f == "json");
    piggyback_stages::init_logging(json, "info");
    match piggyback_stages::process_main(name, config) {
        Ok(code) => ExitCode::from(code as u8),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A usage error: exit 2, as `piggyback`'s.
fn usage(why: &str) -> ExitCode {
    eprintln!("error: {why}\n{USAGE}");
    ExitCode::from(2)
}
