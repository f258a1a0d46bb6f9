//! The `piggyback` library: the edge daemon, behind the `piggyback` binary (`src/main.rs`, the
//! command line). See the README for the commands and `docs/exit-codes.md` for what each exit
//! status means. The binary's modules, as a library so that `cargo doc` documents them.
//!
//! Rooms, in the order the data goes: [`sources`] (what comes in; `sources/`), the edge daemon
//! here ([`daemon`] with its [`supervisor`] of the [`stages`] (`plugins/stages/`), the
//! [`recorder`] and the health [`status`] board), [`fleet`] (what goes out, and the operators'
//! tools on it; `fleet/`), and the offline tools on recordings ([`replay`], [`calibrate`];
//! `tools/`). The launch [`config`] (`config/`) has a table for each.

pub mod daemon;
pub mod recorder;
pub mod supervisor;

/// The launch config (`config/`): one TOML file, its tables from the rooms they configure.
pub use piggyback_config as config;
/// The fleet room (`fleet/`): the bridge onto zenoh, the router, query and monitor, the view.
pub use piggyback_fleet as fleet;
/// The offline tools on recordings (`tools/replay`): replay and the camera calibration.
pub use piggyback_replay::{calibrate, replay};
/// The health board the sources, supervisor and recorder report on (`piggyback_sdk::board`).
pub use piggyback_sdk::board as status;
/// The sources room (`sources/`): play, the live ingest, import, stream, the `[source]` table.
pub use piggyback_sources as sources;
/// The stage kinds and their config sections (the stages room, `plugins/stages`).
pub use piggyback_stages as stages;
