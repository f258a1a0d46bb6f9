//! The capture trigger (the paper's section III-A): the phone keeps only the pictures that
//! matter — one every `distance_m` of estimated travel and every `angle_deg` of estimated turn
//! since the last capture — and nothing else is stored.
//!
//! * [`config`]: `[[stages]] kind = "capture-trigger"` settings ([`CaptureConfig`]);
//! * [`store`]: content-addressed JPEG storage under the run's folder with a disk quota
//!   ([`ImageStore`]);
//! * [`stage`]: the stage ([`stage::CaptureStage`]): poses and frames in, `Capture` out.
//!
//! # What a capture is
//!
//! A pose of the odometry (`pose` stream) *triggers* when the robot has moved `distance_m` or
//! turned `angle_deg` (absolute yaw difference, wrapped) since the pose of the last trigger; the
//! first pose of a run triggers too (the dock's picture), so a straight 10 m run at 1 m gives
//! 11 captures (0, 1, …, 10 m) and a 360° turn in place gives 4 (the start, then at 90°, 180°,
//! 270°; the fourth quarter turn is the start's view again and triggers a fifth only when the
//! turn passes 360°). The trigger keeps the camera frame *nearest in time* to the trigger pose:
//! it waits for the first frame at or after the trigger (at most `max_wait_s` of run clock), and
//! compares it with the newest frame before it. A frame older than `max_frame_age_s` is no
//! picture of the trigger's place; then the trigger is counted as missed. The trigger's clock is
//! the poses' (frames come straight from the camera, poses after the odometry: played faster
//! than real time, the frames run ahead), so live and replay keep the same frames.
//!
//! The published `Capture` carries the pose interpolated at the *frame's* time (the mapping
//! stage re-poses it from the refined trajectory when the run closes its loop), the frame's
//! time and sequence number, the run id, and the stored image's path relative to the store's
//! root and its SHA-256. Its `id` is the frame's time in ns: unique per robot, the same in
//! every replay of a recording and after a restart of the stage.
//!
//! # Configuration (every key optional; the defaults)
//!
//! ```toml
//! distance_m = 1.0           # capture after this much travel since the last capture ...
//! angle_deg = 90.0           # ... or this much turn
//! capture_at_start = true    # the first pose of a run captures (the view from the dock)
//! max_wait_s = 0.5           # run-clock time to wait for a frame at or after the trigger
//! max_frame_age_s = 0.5      # a frame further than this from the trigger is not its picture
//! buffer_s = 1.0             # frames kept (in memory) behind the newest pose for the nearest-in-time choice
//! max_buffer_mb = 64.0       # memory for frames ahead of the poses (a recording played faster than real time)
//! store = true               # write the JPEGs (false: publish the captures only)
//! dir = "captures"           # the store's root: <dir>/<run_id>/<sha256>.jpg, relative to the working directory
//! quota_mb = 2048.0          # the store's size limit, MB (10^6 bytes); see "Disk quota"
//! ```
//!
//! # Disk quota
//!
//! The store never deletes a picture: what was recorded is kept. When writing the next image
//! would take the store (every run's folder under `dir`, counted at start and kept up to date)
//! past `quota_mb`, the capture is still published, without an image (`image` empty), counted
//! in the stage's figures (`captures_over_quota`) and logged once per run. An operator frees
//! space by moving old runs' folders away; the next start counts again.
//!
//! # Crash safety
//!
//! An image is written to `<sha256>.jpg.tmp` in its run's folder, flushed to disk, then renamed
//! to its final name, so a name that exists is a complete picture; a crash leaves at most a
//! `.tmp` file, which the next start deletes. The same picture twice (same content) is stored
//! once.

pub mod config;
pub mod stage;
pub mod store;

pub use config::{CaptureConfig, CaptureError};
pub use stage::CaptureStage;
pub use store::ImageStore;
