//! Odometry for the piggyback camera (paper, section III): orientation, the heading-agnostic
//! frame, and — in later modules — the velocity network, the rotation-augmented ensemble and the
//! Kalman filter.
//!
//! What is here now:
//!
//! * [`orientation`]: the 6D VQF (accelerometer + gyroscope), validated sample by sample against
//!   the authors' reference implementation (`tests/golden.rs`) and on real data (BROAD,
//!   `tests/broad.rs`);
//! * [`hacf`]: the heading-agnostic coordinate frame and [`hacf::Preprocessor`], the single
//!   streaming step (filter + HACF) that both the odometry stage and the dataset exporter call.
//!
//! Units are SI (m/s², rad/s), timestamps u64 nanoseconds, geometry nalgebra.
//!
//! # Example
//!
//! ```
//! use nalgebra::Vector3;
//! use piggyback_rae_odometry::hacf::{PreprocessConfig, Preprocessor};
//!
//! let mut pre = Preprocessor::new(PreprocessConfig::default())?; // 50 Hz, reference VQF defaults
//! // a phone standing upright (its +y axis up), at rest, sampled at 50 Hz
//! let acc = Vector3::new(0.0, 9.81, 0.0);
//! let gyr = Vector3::new(0.0, 0.0, 0.0);
//! let mut last = None;
//! for i in 0..100u64 {
//!     last = Some(pre.push(1_700_000_000_000_000_000 + i * 20_000_000, acc, gyr)?);
//! }
//! let s = last.expect("100 samples pushed");
//! assert!((s.acc - Vector3::new(0.0, 0.0, 9.81)).norm() < 1e-2); // HACF z is up
//! # Ok::<(), piggyback_rae_odometry::hacf::PreprocessError>(())
//! ```

pub mod hacf;
pub mod heading;
pub mod orientation;

pub use hacf::{HacfSample, PreprocessConfig, Preprocessor};
pub use orientation::{OrientationFilter, OrientationOutput, VqfParams};
pub mod baseline;
pub mod config;
pub mod core;
pub mod dataset;
pub mod kalman;
pub mod mount;
pub mod network;
pub mod rae;
pub mod recorded;
pub mod replay;
pub mod stage;
pub mod window;
