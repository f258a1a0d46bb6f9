//! The `piggyback` library: the edge daemon and its tools, behind the `piggyback` binary
//! (`src/main.rs`, the command line). See the README for the commands and
//! `docs/exit-codes.md` for what each exit status means. A library so that the fuzz targets
//! (`fuzz/`) reach the parsers of what a stranger sends.
//!
//! Rooms, in the order the data goes: [`sources`] (what comes in), the edge daemon at the top
//! level ([`daemon`] with its [`supervisor`] of the stages, [`stages`], the [`recorder`] and the
//! health [`status`] board), [`fleet`] (what goes out, and the operators' tools on it), and
//! [`tools`] (offline, on recordings).

pub mod config;
pub mod daemon;
pub mod fleet;
pub mod progress;
pub mod recorder;
pub mod sources;
pub mod status;
pub mod supervisor;
pub mod tools;

/// The stage kinds and their config sections (the stages room, `plugins/stages`).
pub use piggyback_stages as stages;
