//! # piggyback-plugin — the stage SDK
//!
//! * [`bus`] — the iceoryx2 services (IMU, frames, stage outputs, health), gap tracking, wake-ups;
//! * [`stage`] — the [`Stage`](stage::Stage) trait, its [`Event`](stage::Event)s and
//!   [`Outputs`](stage::Outputs);
//! * [`runner`] — hosts a stage on the bus, as a thread or as a process, same code;
//! * [`harness`] — drives a stage in a unit test;
//! * [`probe`] — a diagnostic stage that checks delivery.
//!
//! A third-party stage is any executable that links this crate and calls
//! [`runner::run_stage`] with the daemon's bus settings.

pub mod bus;
pub mod harness;
pub mod probe;
pub mod runner;
pub mod stage;

pub use stage::{Event, Health, Inputs, Outputs, Stage, StageError};
