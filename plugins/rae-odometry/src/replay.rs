//! Offline replay: `piggyback replay INPUT --out DIR [--config FILE] [--ensemble K]
//! [--no-loop-closure]`.
//!
//! Why it exists: a researcher improving the odometry needs the stage's exact answer on a
//! recording, as fast as the CPU allows, in files other tools read. So [`replay`] feeds every
//! IMU sample of INPUT, in order, through the same [`OdometryCore`] the daemon's stage runs
//! (no second code path; `tests/replay.rs` checks the replay against the stage harness pose
//! for pose), then writes:
//!
//! * `DIR/trajectory.tum` — the online estimate, one line per published pose (TUM
//!   `t x y z qx qy qz qw`, t in s with ns precision, z = 0, yaw-only quaternion);
//! * `DIR/trajectory_smoothed.tum` — the same after the Rauch–Tung–Striebel smoother
//!   (positions smoothed, yaw as online), unless [`ReplayOptions::smooth`] is off;
//! * `DIR/summary.json` — [`ReplaySummary`].
//!
//! Loop closure (`trajectory_refined.tum`) belongs to the loop-closure stage, which does not
//! exist yet; `loop_closure` is recorded in the summary as requested/not available.
//!
//! INPUT is a `.mcap` recording (topic `/imu`, `piggyback.v1.ImuSample`) or a `.csv` log
//! ([`crate::csv`]). Progress: the caller passes a callback `(samples done, samples total)`;
//! the CLI draws an indicatif bar with it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::recording::{Reader, RecordingError};
use piggyback_proto::shm::ImuSample;
use serde::{Deserialize, Serialize};

use crate::csv::{CsvError, read_imu_csv};
use crate::eval::{EvalError, Pose, write_tum};
use crate::rae::EnsembleConfig;
use crate::stage::{OdometryConfig, OdometryCore, OdometryError};

/// Replay switches (the CLI's flags).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayOptions {
    /// `--ensemble K`: replaces the ensemble size (uniform angles; function and floor kept).
    pub ensemble_k: Option<usize>,
    /// Write `trajectory_smoothed.tum`. Default true.
    pub smooth: bool,
    /// `--no-loop-closure` clears it. Default true (no effect until the loop-closure stage
    /// exists; recorded in the summary).
    pub loop_closure: bool,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self { ensemble_k: None, smooth: true, loop_closure: true }
    }
}

/// Why a replay failed. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// INPUT is neither `.mcap` nor `.csv`.
    #[error(
        "{0}: unknown input type; expected a .mcap recording or a .csv IMU log (t,ax,ay,az,gx,gy,gz)"
    )]
    InputKind(PathBuf),
    /// Reading the recording.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// Reading the CSV.
    #[error(transparent)]
    Csv(#[from] CsvError),
    /// No IMU samples in the input.
    #[error("{0}: no IMU samples (topic /imu in a recording)")]
    NoImu(PathBuf),
    /// The odometry refused the configuration or the data.
    #[error("{path}: {source}")]
    Odometry {
        /// Input file.
        path: PathBuf,
        /// Why.
        #[source]
        source: OdometryError,
    },
    /// Writing an output.
    #[error(transparent)]
    Output(#[from] EvalError),
    /// Creating the output folder or writing the summary.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        /// File or folder.
        path: PathBuf,
        /// What.
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// Timings per step, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TimingsMs {
    /// Reading and decoding INPUT.
    pub read: f64,
    /// VQF + HACF.
    pub preprocess: f64,
    /// Window assembly and network (or baseline).
    pub velocity: f64,
    /// Kalman filter.
    pub kalman: f64,
    /// RTS smoother.
    pub smoother: f64,
    /// Writing the outputs.
    pub write: f64,
    /// Wall time of the whole replay.
    pub total: f64,
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplaySummary {
    /// Format marker.
    pub format: String,
    /// INPUT as given.
    pub input: String,
    /// `rae` or `baseline` (the method actually used).
    pub method: String,
    /// Ensemble size (0 for the baseline).
    pub k: usize,
    /// The model file, if any.
    pub model: Option<String>,
    /// IMU samples read.
    pub samples: u64,
    /// Samples rejected (non-finite, time not increasing).
    pub rejected: u64,
    /// Timestamp gaps, and those longer than a window.
    pub gaps: u64,
    /// Gaps longer than one window.
    pub long_gaps: u64,
    /// Poses written.
    pub poses: usize,
    /// Emissions without a usable window.
    pub skipped_windows: u64,
    /// From the first to the last sample, s.
    pub duration_s: f64,
    /// Path length of the online estimate, m.
    pub distance_m: f64,
    /// IMU time / processing time (preprocess + velocity + kalman).
    pub realtime_factor: f64,
    /// Per step, ms.
    pub timings_ms: TimingsMs,
    /// Whether loop closure was requested; it is not available yet.
    pub loop_closure: String,
    /// Files written (names inside DIR).
    pub outputs: Vec<String>,
}

/// Reads the raw IMU samples of a `.mcap` or `.csv` input, in file order.
pub fn read_imu(input: &Path) -> Result<Vec<ImuSample>, ReplayError> {
    let ext = input.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let samples = match ext.as_deref() {
        Some("csv") => read_imu_csv(input)?,
        Some("mcap") => {
            let r = Reader::open(input)?;
            let mut out = Vec::new();
            for m in r.messages()? {
                let m = m?;
                if *m.topic == *names::IMU.mcap {
                    let s: pb::ImuSample = m.decode(r.path())?;
                    out.push(ImuSample::from(&s));
                }
            }
            out
        }
        _ => return Err(ReplayError::InputKind(input.to_path_buf())),
    };
    if samples.is_empty() {
        return Err(ReplayError::NoImu(input.to_path_buf()));
    }
    Ok(samples)
}

/// The ground-truth robot poses (`/truth/robot_pose`, `Pose2D` of base_link in world) of a
/// recording, in time order; empty when it has none.
pub fn read_truth(input: &Path) -> Result<Vec<Pose>, ReplayError> {
    let r = Reader::open(input)?;
    let mut out = Vec::new();
    for m in r.messages()? {
        let m = m?;
        if *m.topic == *names::TRUTH_ROBOT_POSE.mcap {
            let p: pb::Pose2D = m.decode(r.path())?;
            out.push(Pose::from(&p));
        }
    }
    out.sort_by_key(|p| p.t_ns);
    Ok(out)
}

/// Applies the replay flags to a config.
pub fn apply_options(config: &OdometryConfig, opts: &ReplayOptions) -> OdometryConfig {
    let mut c = config.clone();
    if let Some(k) = opts.ensemble_k {
        c.ensemble = EnsembleConfig { k: Some(k), angles_deg: None, ..c.ensemble };
    }
    c
}

/// Runs `samples` through `core`; returns every emitted pose. A rejected sample is counted
/// and skipped; a sample-rate mismatch or a model failure stops the run.
pub fn run_core(
    core: &mut OdometryCore,
    samples: &[ImuSample],
    progress: &mut dyn FnMut(u64, u64),
) -> Result<Vec<Pose>, OdometryError> {
    let total = samples.len() as u64;
    let mut poses = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        match core.push(s) {
            Ok(Some(e)) => {
                poses.push(Pose { t_ns: e.t_ns, x: e.position.x, y: e.position.y, yaw: e.yaw })
            }
            Ok(None) => {}
            Err(OdometryError::Preprocess(e)) => {
                let r = core.counters().rejected;
                if r <= 10 || r.is_power_of_two() {
                    tracing::warn!(rejected = r, "sample rejected: {e}");
                }
            }
            Err(e) => return Err(e),
        }
        if i % 4096 == 0 || i + 1 == samples.len() {
            progress(i as u64 + 1, total);
        }
    }
    Ok(poses)
}

/// The replay (see the module docs). `config` is the `[odometry]` table's settings (relative
/// model paths already resolved); `progress` receives `(done, total)` samples.
pub fn replay(
    input: &Path,
    out_dir: &Path,
    config: &OdometryConfig,
    opts: &ReplayOptions,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<ReplaySummary, ReplayError> {
    let t_all = Instant::now();
    let odo = |source| ReplayError::Odometry { path: input.to_path_buf(), source };
    let mut config = apply_options(config, opts);
    config.kalman.keep_history = opts.smooth;
    let mut core = OdometryCore::new(config.clone()).map_err(odo)?;
    core.set_profiling(true);
    let t_read = Instant::now();
    let samples = read_imu(input)?;
    let read_ms = t_read.elapsed().as_secs_f64() * 1e3;
    let poses = run_core(&mut core, &samples, progress).map_err(odo)?;
    let t_smooth = Instant::now();
    let smoothed: Option<Vec<Pose>> = opts.smooth.then(|| {
        let states = core.kalman().smooth();
        let mut j = 0;
        poses
            .iter()
            .map(|p| {
                while j + 1 < states.len() && states[j].t_ns < p.t_ns {
                    j += 1;
                }
                match states.get(j).filter(|s| s.t_ns == p.t_ns) {
                    Some(s) => Pose { x: s.x[0], y: s.x[1], ..*p },
                    None => *p,
                }
            })
            .collect()
    });
    let smoother_ms = t_smooth.elapsed().as_secs_f64() * 1e3;
    let t_write = Instant::now();
    std::fs::create_dir_all(out_dir).map_err(|source| ReplayError::Io {
        path: out_dir.to_path_buf(),
        action: "create the output folder",
        source,
    })?;
    let mut outputs = vec!["trajectory.tum".to_string()];
    write_tum(&out_dir.join("trajectory.tum"), &poses)?;
    if let Some(s) = &smoothed {
        write_tum(&out_dir.join("trajectory_smoothed.tum"), s)?;
        outputs.push("trajectory_smoothed.tum".into());
    }
    outputs.push("summary.json".into());
    let c = core.counters();
    let t = core.timings();
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    let duration_s = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) => b.t_ns.saturating_sub(a.t_ns) as f64 * 1e-9,
        _ => 0.0,
    };
    let distance_m = poses.windows(2).map(|w| (w[1].xy() - w[0].xy()).norm()).sum();
    let work_s = (t.preprocess + t.velocity + t.kalman).as_secs_f64();
    let mut summary = ReplaySummary {
        format: "piggyback-replay-summary/1".into(),
        input: input.display().to_string(),
        method: core.method().as_str().into(),
        k: core.k(),
        model: config.model.as_ref().filter(|_| core.k() > 0).map(|m| m.display().to_string()),
        samples: c.samples,
        rejected: c.rejected,
        gaps: c.gaps,
        long_gaps: c.long_gaps,
        poses: poses.len(),
        skipped_windows: c.skipped_windows,
        duration_s,
        distance_m,
        realtime_factor: if work_s > 0.0 { duration_s / work_s } else { 0.0 },
        timings_ms: TimingsMs {
            read: read_ms,
            preprocess: ms(t.preprocess),
            velocity: ms(t.velocity),
            kalman: ms(t.kalman),
            smoother: smoother_ms,
            write: 0.0,
            total: 0.0,
        },
        loop_closure: if opts.loop_closure {
            "requested; not available yet (no loop-closure stage)".into()
        } else {
            "off".into()
        },
        outputs,
    };
    summary.timings_ms.write = t_write.elapsed().as_secs_f64() * 1e3;
    summary.timings_ms.total = t_all.elapsed().as_secs_f64() * 1e3;
    let path = out_dir.join("summary.json");
    let json = serde_json::to_string_pretty(&summary).map_err(|e| ReplayError::Io {
        path: path.clone(),
        action: "encode the summary",
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&path, json + "\n").map_err(|source| ReplayError::Io {
        path,
        action: "write the summary",
        source,
    })?;
    tracing::info!(
        input = %input.display(),
        poses = summary.poses,
        distance_m = summary.distance_m,
        realtime_factor = summary.realtime_factor,
        "replay done"
    );
    Ok(summary)
}
