//! Training-window export: `piggyback dataset export RUNS... -o DIR`.
//!
//! Why in Rust: the network must be trained on exactly what the stage feeds it at run time.
//! So each recording's IMU, read, validated and resampled onto the stage's rate by the SDK's
//! input layer as the daemon reads it ([`piggyback_sdk::input::read_imu_at`]: a phone's 100–400
//! Hz recording is low-passed onto 50 Hz as a live source's is), goes through the same [`Preprocessor`] (VQF +
//! HACF) and the same [`WindowBuffer`] rules (no window across a rejected sample or a
//! timestamp gap) as [`crate::stage`]; the Python trainer only reads the arrays written here. The format is
//! documented in the crate README ("Training windows") and versioned in the manifest.
//!
//! Targets: the mean ground-truth velocity of `base_link` over the window (displacement of
//! `/truth/robot_pose` between the window's first and last sample times, divided by the
//! time), rotated from `world` into the *estimated* HACF by `ψ_est − ψ_true` at the window's
//! end, where ψ is the heading of the phone's HACF reference axis — estimated from VQF
//! (HACF) and true from `/truth/phone_pose` (world). Inputs and targets then share one frame
//! even while VQF's heading drifts. A recording without `/truth/phone_pose` uses the robot's
//! yaw as the phone's true heading (phone assumed to look forward; logged).
//!
//! Split ([`Split`]): the recording's metadata `piggyback.sim` decides — key `split` (`train`,
//! `val`, `test`) if present, else the simulator's seed convention
//! ([`piggyback_proto::split::seed_split`]: `seed >> 56`, 0 train, 1 val, 2 test); without
//! either, the `--split` flag; without that, an error.
//!
//! Not done: RoNIN-format directories (`data.hdf5`). HDF5 needs the C library or a pure-Rust
//! reader we do not have; the follow-up is a small Python converter (h5py is already in the
//! project's venv) from RoNIN's `synced/{acce,gyro,game_rv}` + `pose/tango_pos` to our CSV IMU
//! format plus a truth file, then this exporter — see the README.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};
use piggyback_proto::geometry::{heading_of_axis, interpolate, rotate2};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::split::{Split, seed_split};
use piggyback_proto::time::nearest_index;
use piggyback_recording::{Reader, RecordingError, read_truth};
use piggyback_sdk::input::{InputError, read_imu_at};
use serde::{Deserialize, Serialize};

use crate::hacf::{PreprocessConfig, Preprocessor};
use crate::network::{CHANNELS, WINDOW};
use crate::window::WindowBuffer;

/// Export settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExportConfig {
    /// Samples between window starts. Default 10 (5 windows per second at 50 Hz).
    pub stride: usize,
    /// VQF + HACF: must be the stage's (`[odometry.preprocess]`).
    pub preprocess: PreprocessConfig,
    /// `--split`: used for recordings whose metadata names none.
    pub split: Option<Split>,
    /// Allowed relative deviation of the median sample rate from the configured one.
    /// Default 0.1.
    pub rate_tolerance: f64,
    /// Largest distance from a window edge to a truth pose, s. Default 0.1.
    pub truth_max_gap_s: f64,
    /// Must be the stage's `max_window_gap_periods` (default 2.5: one lost sample tolerated).
    pub max_window_gap_periods: f64,
}

impl Default for ExportConfig {
    fn default() -> Self {
        Self {
            stride: 10,
            preprocess: PreprocessConfig::default(),
            split: None,
            rate_tolerance: 0.1,
            truth_max_gap_s: 0.1,
            max_window_gap_periods: 2.5,
        }
    }
}

/// One run in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestRun {
    /// The recording's file stem.
    pub name: String,
    /// The path as given.
    pub source: String,
    /// `train`, `val` or `test`.
    pub split: Split,
    /// Windows written.
    pub windows: usize,
    /// `<stem>.inputs.f32`: N×6×64 little-endian f32, C order.
    pub inputs: String,
    /// `<stem>.targets.f32`: N×2 f32.
    pub targets: String,
    /// `<stem>.yaw.f32`: N f32.
    pub yaw: String,
    /// `<stem>.t_end_ns.u64`: N little-endian u64, each window's newest sample time, ns (what
    /// a velocity file for `method = "recorded"` is keyed by, [`crate::recorded`]). Absent in
    /// data sets exported before it was written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_end_ns: Option<String>,
}

/// `DIR/manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `"piggyback-windows"`.
    pub format: String,
    /// 1.
    pub version: u32,
    /// 64.
    pub window: usize,
    /// `acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z`.
    pub channels: Vec<String>,
    /// `"hacf"`.
    pub frame: String,
    /// 50.
    pub sample_rate_hz: f64,
    /// One entry per recording.
    pub runs: Vec<ManifestRun>,
}

/// Why an export failed. Every variant names the recording.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// Reading a recording's IMU samples.
    #[error(transparent)]
    Input(#[from] InputError),
    /// Reading a recording's truth or metadata.
    #[error(transparent)]
    Recording(#[from] RecordingError),
    /// No ground truth.
    #[error(
        "{0}: no /truth/robot_pose; export needs recordings with ground truth (simulator runs)"
    )]
    NoTruth(PathBuf),
    /// No split.
    #[error(
        "{0}: its metadata names no split (piggyback.sim split/seed): pass --split train|val|test"
    )]
    NoSplit(PathBuf),
    /// Bad split value in the metadata.
    #[error("{path}: metadata piggyback.sim split = {value:?}: expected train, val or test")]
    BadSplit {
        /// Recording.
        path: PathBuf,
        /// Value.
        value: String,
    },
    /// Two runs with one stem.
    #[error(
        "{first} and {second} have the same file name stem {stem:?}: rename one (outputs are named after it)"
    )]
    DuplicateStem {
        /// Stem.
        stem: String,
        /// First recording.
        first: PathBuf,
        /// Second recording.
        second: PathBuf,
    },
    /// Sample rate.
    #[error(
        "{path}: median IMU sample rate {measured_hz:.2} Hz, expected {expected_hz} Hz (preprocess.orientation.sample_rate_hz): resample the recording"
    )]
    SampleRate {
        /// Recording.
        path: PathBuf,
        /// Measured.
        measured_hz: f64,
        /// Configured.
        expected_hz: f64,
    },
    /// Config.
    #[error("dataset export config: {0}")]
    Config(String),
    /// Output I/O.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// What.
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// The windows of one recording, in memory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunWindows {
    /// N×6×64, C order.
    pub inputs: Vec<f32>,
    /// N×2.
    pub targets: Vec<f32>,
    /// N.
    pub yaw: Vec<f32>,
    /// Window end times, ns.
    pub t_end_ns: Vec<u64>,
}

impl RunWindows {
    /// N.
    pub fn len(&self) -> usize {
        self.yaw.len()
    }

    /// No windows.
    pub fn is_empty(&self) -> bool {
        self.yaw.is_empty()
    }
}

fn phone_truth(path: &Path) -> Result<Vec<(u64, UnitQuaternion<f64>)>, RecordingError> {
    let r = Reader::open(path)?;
    let mut out = Vec::new();
    for m in r.readable_messages()? {
        let m = m?;
        if *m.topic == *names::TRUTH_PHONE_POSE.mcap {
            let p: pb::Pose3D = m.decode(r.path())?;
            if let Some(q) = p.orientation {
                out.push((
                    p.t_ns,
                    UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
                ));
            }
        }
    }
    out.sort_by_key(|(t, _)| *t);
    Ok(out)
}

/// The split of a recording: metadata first, then `flag`.
pub fn split_of(path: &Path, flag: Option<Split>) -> Result<Split, DatasetError> {
    let meta = Reader::open(path).and_then(|r| r.metadata())?;
    if let Some(sim) = meta.get("piggyback.sim") {
        if let Some(v) = sim.get("split") {
            return v.trim().parse().map_err(|_| DatasetError::BadSplit {
                path: path.to_path_buf(),
                value: v.clone(),
            });
        }
        if let Some(split) =
            sim.get("seed").and_then(|s| s.trim().parse::<u64>().ok()).and_then(seed_split)
        {
            return Ok(split);
        }
    }
    flag.ok_or_else(|| DatasetError::NoSplit(path.to_path_buf()))
}

/// Windows and targets of one recording (see the module docs).
pub fn windows_of(path: &Path, config: &ExportConfig) -> Result<RunWindows, DatasetError> {
    // through the resampler onto the stage's rate, as every daemon source hands the IMU on
    // (a 400 Hz phone's recording gives the windows the stage would see of it)
    let (imu, _) = read_imu_at(path, Some(config.preprocess.orientation.sample_rate_hz))?;
    let truth = read_truth(path)?;
    if truth.is_empty() {
        return Err(DatasetError::NoTruth(path.to_path_buf()));
    }
    let phone = phone_truth(path)?;
    if phone.is_empty() {
        tracing::warn!(recording = %path.display(), "no /truth/phone_pose: using the robot's yaw as the phone's true heading");
    }
    let expected_hz = config.preprocess.orientation.sample_rate_hz;
    let mut dts: Vec<u64> = imu.windows(2).map(|w| w[1].t_ns.saturating_sub(w[0].t_ns)).collect();
    if !dts.is_empty() {
        let mid = dts.len() / 2;
        let median = *dts.select_nth_unstable(mid).1;
        let measured_hz = if median > 0 { 1e9 / median as f64 } else { f64::INFINITY };
        let deviation = ((measured_hz - expected_hz) / expected_hz).abs();
        if deviation.is_nan() || deviation > config.rate_tolerance {
            return Err(DatasetError::SampleRate {
                path: path.to_path_buf(),
                measured_hz,
                expected_hz,
            });
        }
    }
    let mut pre = Preprocessor::new(config.preprocess.clone())
        .map_err(|e| DatasetError::Config(e.to_string()))?;
    let mut buf = WindowBuffer::new(expected_hz, config.max_window_gap_periods);
    let max_gap = (config.truth_max_gap_s * 1e9) as u64;
    let mut out = RunWindows::default();
    let mut since = 0usize;
    let mut rejected = 0u64;
    for s in &imu {
        let h = match pre.push(s.t_ns, Vector3::from(s.acc), Vector3::from(s.gyr)) {
            Ok(h) => h,
            Err(_) => {
                rejected += 1;
                buf.reject();
                continue;
            }
        };
        buf.push(h);
        since += 1;
        if since < config.stride || !buf.usable() {
            continue;
        }
        let Some(first) = buf.oldest().copied() else { continue };
        let (Some(a), Some(b)) =
            (interpolate(&truth, first.t_ns, max_gap), interpolate(&truth, h.t_ns, max_gap))
        else {
            continue;
        };
        let axis = pre.hacf().initial_heading().map_or(Vector3::x(), |(_, a)| a.vector());
        let Some(est_yaw) = heading_of_axis(&h.quat, &axis) else { continue };
        let true_yaw = if phone.is_empty() {
            Some(b.yaw)
        } else {
            nearest_index(&phone, h.t_ns, max_gap, |(t, _)| *t)
                .and_then(|j| heading_of_axis(&phone[j].1, &axis))
        };
        let Some(true_yaw) = true_yaw else { continue };
        since = 0;
        let dt = (h.t_ns - first.t_ns) as f64 * 1e-9;
        let v_world: Vector2<f64> = (b.xy() - a.xy()) / dt;
        let v = rotate2(&v_world, est_yaw - true_yaw);
        let w = buf.window();
        for ch in &w.0 {
            out.inputs.extend_from_slice(ch);
        }
        out.targets.extend_from_slice(&[v.x as f32, v.y as f32]);
        out.yaw.push(est_yaw as f32);
        out.t_end_ns.push(h.t_ns);
    }
    debug_assert_eq!(out.inputs.len(), out.len() * CHANNELS * WINDOW);
    tracing::info!(recording = %path.display(), windows = out.len(), rejected, "windows exported");
    Ok(out)
}

fn write_f32(path: &Path, data: &[f32]) -> Result<(), DatasetError> {
    write_le(path, data.iter().map(|v| v.to_le_bytes()))
}

fn write_le<const N: usize>(
    path: &Path,
    data: impl Iterator<Item = [u8; N]>,
) -> Result<(), DatasetError> {
    let io = |source| DatasetError::Io { path: path.to_path_buf(), action: "write", source };
    let f = std::fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(f);
    for v in data {
        w.write_all(&v).map_err(io)?;
    }
    w.flush().map_err(io)
}

/// `piggyback dataset export RUNS... -o DIR`: writes the arrays and `DIR/manifest.json`.
/// `progress(run index, run count)`.
pub fn export(
    runs: &[PathBuf],
    out_dir: &Path,
    config: &ExportConfig,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Manifest, DatasetError> {
    if config.stride == 0 {
        return Err(DatasetError::Config("stride = 0: expected at least 1 sample".into()));
    }
    if config.preprocess.orientation.sample_rate_hz != 50.0 {
        tracing::warn!(
            rate = config.preprocess.orientation.sample_rate_hz,
            "exporting at a rate other than 50 Hz: the manifest records it"
        );
    }
    let mut stems: BTreeMap<String, PathBuf> = BTreeMap::new();
    for r in runs {
        let stem = r.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        if let Some(first) = stems.insert(stem.clone(), r.clone()) {
            return Err(DatasetError::DuplicateStem { stem, first, second: r.clone() });
        }
    }
    std::fs::create_dir_all(out_dir).map_err(|source| DatasetError::Io {
        path: out_dir.to_path_buf(),
        action: "create the output folder",
        source,
    })?;
    let mut manifest = Manifest {
        format: "piggyback-windows".into(),
        version: 1,
        window: WINDOW,
        channels: ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"].map(String::from).to_vec(),
        frame: "hacf".into(),
        sample_rate_hz: config.preprocess.orientation.sample_rate_hz,
        runs: Vec::new(),
    };
    for (i, r) in runs.iter().enumerate() {
        progress(i, runs.len());
        let split = split_of(r, config.split)?;
        let w = windows_of(r, config)?;
        let stem = r.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let run = ManifestRun {
            name: stem.clone(),
            source: r.display().to_string(),
            split,
            windows: w.len(),
            inputs: format!("{stem}.inputs.f32"),
            targets: format!("{stem}.targets.f32"),
            yaw: format!("{stem}.yaw.f32"),
            t_end_ns: Some(format!("{stem}.t_end_ns.u64")),
        };
        write_f32(&out_dir.join(&run.inputs), &w.inputs)?;
        write_f32(&out_dir.join(&run.targets), &w.targets)?;
        write_f32(&out_dir.join(&run.yaw), &w.yaw)?;
        if let Some(t) = &run.t_end_ns {
            write_le(&out_dir.join(t), w.t_end_ns.iter().map(|t| t.to_le_bytes()))?;
        }
        manifest.runs.push(run);
    }
    progress(runs.len(), runs.len());
    let path = out_dir.join("manifest.json");
    let json = serde_json::to_string_pretty(&manifest).map_err(|e| DatasetError::Io {
        path: path.clone(),
        action: "encode",
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&path, json + "\n").map_err(|source| DatasetError::Io {
        path,
        action: "write",
        source,
    })?;
    Ok(manifest)
}
