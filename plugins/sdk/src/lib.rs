//! # piggyback-sdk — the stage SDK
//!
//! Everything a stage needs, and the host's parts the daemon's rooms share (no daemon logic):
//!
//! * [`stage`] — the [`Stage`] trait (API v2), its [`Event`]s, [`Outputs`] and the run clock;
//! * [`driver`] — the one place a stage is driven (clock, ticks, error policy);
//! * [`runner`] — hosts a stage on the bus, as a thread or as a process, same code; rebuilds a
//!   restarted stage's state from the run's recording;
//! * [`schedule`] — the order a host hands its stage the inputs in (time merge, run events);
//! * [`replay`] — the replay engine: a pipeline of stages driven from a recording, in process;
//! * [`input`] — the one input layer: the CSV reader, the sample validator, recordings in
//!   log-time order;
//! * [`bus`] — the iceoryx2 services (IMU, frames, stage outputs, health), gap tracking,
//!   wake-ups;
//! * [`harness`] — drives a stage in a unit test;
//! * [`liveness`] — heartbeats that tell a busy stage from a hung one;
//! * [`probe`] — a diagnostic stage that checks delivery;
//! * [`board`] — a host's health board: what the sources, the supervisor and the recorder
//!   report, and the fleet bridge answers as `…/status`;
//! * [`notify`] — systemd's readiness and watchdog protocol, for the daemon and the router.
//!
//! A third-party stage is any executable that links this crate and calls
//! [`runner::run_stage`] with the daemon's bus settings (see `examples/stage-example/`); its
//! tests run it in process under [`replay::Pipeline`].

pub mod board;
pub mod bus;
pub mod driver;
pub mod harness;
pub mod input;
pub mod liveness;
pub mod notify;
pub mod probe;
pub mod replay;
pub mod runner;
pub mod runs;
pub mod schedule;
pub mod stage;

pub use stage::{
    BoxError, Event, Health, Inputs, OutputDecl, Outputs, RunEvent, RunKind, Stage, StageError,
};

/// An error and its sources as one line, `a: b: c`, skipping a layer whose text its parent
/// already holds (so a message that embeds its cause is not printed twice).
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut parts: Vec<String> = vec![e.to_string()];
    let mut cur = e.source();
    while let Some(s) = cur {
        let text = s.to_string();
        if !parts.iter().any(|p| p.contains(&text)) {
            parts.push(text);
        }
        cur = s.source();
    }
    parts.join(": ")
}

/// The longest wait [`duration_s`] gives: a year (far past any run, far below where
/// `Instant::now() + d` would overflow).
pub const MAX_WAIT: std::time::Duration = std::time::Duration::from_secs(365 * 24 * 3600);

/// A duration of `s` seconds taken from outside — a flag, a config value, a server's
/// `Retry-After` — that cannot panic: NaN and negatives are zero, anything longer than
/// [`MAX_WAIT`] (infinity included) is [`MAX_WAIT`]. `Duration::from_secs_f64` panics on all
/// three, and `Instant + Duration` on a sum past the clock's range.
pub fn duration_s(s: f64) -> std::time::Duration {
    if s.is_nan() || s <= 0.0 {
        return std::time::Duration::ZERO;
    }
    std::time::Duration::try_from_secs_f64(s).map_or(MAX_WAIT, |d| d.min(MAX_WAIT))
}

/// The wall clock, ns since the Unix epoch (0 before it).
pub fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    #[test]
    fn outside_durations_never_panic() {
        use super::{MAX_WAIT, duration_s};
        assert_eq!(duration_s(1.5), Duration::from_millis(1500));
        assert_eq!(duration_s(0.0), Duration::ZERO);
        assert_eq!(duration_s(-3.0), Duration::ZERO);
        assert_eq!(duration_s(f64::NAN), Duration::ZERO);
        assert_eq!(duration_s(f64::INFINITY), MAX_WAIT);
        assert_eq!(duration_s(1e300), MAX_WAIT);
        assert_eq!(duration_s(1e-300), Duration::ZERO);
        // the longest is still a deadline
        let _ = Instant::now() + duration_s(f64::INFINITY);
    }

    #[derive(Debug, thiserror::Error)]
    #[error("outer")]
    struct Outer(#[source] Inner);
    #[derive(Debug, thiserror::Error)]
    #[error("middle: inner detail")]
    struct Inner(#[source] Leaf);
    #[derive(Debug, thiserror::Error)]
    #[error("inner detail")]
    struct Leaf;

    #[test]
    fn chain_skips_repeated_text() {
        assert_eq!(super::error_chain(&Outer(Inner(Leaf))), "outer: middle: inner detail");
    }
}
