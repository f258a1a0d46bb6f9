//! # piggyback-sdk — the stage SDK
//!
//! Everything a stage needs, and nothing of the daemon:
//!
//! * [`stage`] — the [`Stage`] trait (API v2), its [`Event`]s, [`Outputs`] and the run clock;
//! * [`driver`] — the one place a stage is driven (clock, ticks, error policy);
//! * [`runner`] — hosts a stage on the bus, as a thread or as a process, same code; rebuilds a
//!   restarted stage's state from the run's recording;
//! * [`replay`] — the replay engine: a pipeline of stages driven from a recording, in process;
//! * [`input`] — the one input layer: the CSV reader, the sample validator, recordings in
//!   log-time order;
//! * [`bus`] — the iceoryx2 services (IMU, frames, stage outputs, health), gap tracking,
//!   wake-ups;
//! * [`harness`] — drives a stage in a unit test;
//! * [`probe`] — a diagnostic stage that checks delivery.
//!
//! A third-party stage is any executable that links this crate and calls
//! [`runner::run_stage`] with the daemon's bus settings (see `examples/stage-example/`); its
//! tests run it in process under [`replay::Pipeline`].

pub mod bus;
pub mod driver;
pub mod harness;
pub mod input;
pub mod probe;
pub mod replay;
pub mod runner;
pub mod runs;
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

#[cfg(test)]
mod tests {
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
