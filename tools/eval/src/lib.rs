//! # piggyback-eval
//!
//! How good is a trajectory? The paper's answer (section IV-C) and the tools around it:
//!
//! * [`metrics`] — the grid-sampled pose metric: RTE, RTE-metric, RRE and coverage on the
//!   pictures the capture rule would take ([`evaluate`]), and evo-style APE
//!   ([`ape_similarity`]) to cross-check against `evo_ape` (`tests/eval_evo.rs`);
//! * [`table`] — Table I: rows, their mean over runs, Markdown;
//! * [`runs`] — `piggyback eval RUNS...`: every method of Table I on every recording with
//!   ground truth ([`eval_runs`]);
//! * [`mapping`] — `piggyback eval --mapping RUNS...`: Table II, the item position error of the
//!   object map with each method's poses ([`mapping::eval_mapping`]);
//! * [`plot`] — the run's picture: trajectories, captures, mapped items with labels;
//! * [`tum`] — TUM trajectory files (`t x y z qx qy qz qw`), read and written.
//!
//! Why a crate of its own: scoring is not part of running. The odometry stage, the SDK and
//! the daemon's live path never score anything, so they do not carry this code; this crate
//! sits on top — it runs the odometry ([`runs`] depends on `piggyback-rae-odometry`) and
//! nothing below depends on it. What both sides need — the planar [`Pose`] and its
//! interpolation, the Umeyama alignment, the seconds parser and the truth query of a
//! recording — lives once in `piggyback-proto` ([`piggyback_proto::geometry`],
//! [`piggyback_proto::time`], [`piggyback_recording::read_truth`]).
//!
//! ```
//! use piggyback_eval::{EvalConfig, evaluate};
//! use piggyback_proto::geometry::Pose;
//!
//! // a straight line at 0.1 m per pose, scored against itself: zero errors, full coverage
//! let line: Vec<Pose> =
//!     (0..100u64).map(|i| Pose { t_ns: i * 100_000_000, x: 0.1 * i as f64, y: 0.0, yaw: 0.0 }).collect();
//! let m = evaluate(&line, &line, &EvalConfig::default())?;
//! assert_eq!(m.len(), 2); // the 0.5 m and 1.0 m grids
//! assert!(m.iter().all(|g| g.rte_m < 1e-9 && g.coverage == 1.0));
//! # Ok::<(), piggyback_eval::EvalError>(())
//! ```
//!
//! [`Pose`]: piggyback_proto::geometry::Pose

mod glyphs;
pub mod mapping;
pub mod metrics;
pub mod plot;
pub mod runs;
pub mod store_map;
pub mod table;

pub use metrics::{
    EvalConfig, EvalError, GridMetrics, SampleOn, ape_similarity, evaluate, grid_sample,
    heading_error_deg,
};
pub use runs::{
    ClosureRow, EvalMethod, EvalReport, EvalRunError, eval_runs, paper_methods, select_rows,
};
pub use table::{TableRow, mean_rows, table_i};
// TUM trajectory files live with the geometry (the edge daemon writes them without eval).
pub use piggyback_proto::tum::{self, TumError, TumPose, read_tum, read_tum_3d, write_tum};
