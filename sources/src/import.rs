//! `piggyback import imu.csv [--frames frames.csv] [--truth truth.tum] -o out.mcap`: a CSV
//! IMU log (and a frame index, and ground truth) into a recording.
//!
//! The IMU log and the frame index are read by the SDK's one CSV reader
//! (`piggyback_sdk::input::CsvTable`) and every sample passes the one sample validator, so
//! `import`, `play` and `replay` give a file the same verdict (`docs/conventions.md`,
//! "Input"). The recording is written atomically (a temporary file renamed at the end): a
//! refused import leaves no half file behind. See [`ImportError`] for what is refused.

use std::path::{Path, PathBuf};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use piggyback_recording::{RecordingError, Writer, WriterOptions};
use piggyback_sdk::input::{self, CsvTable};

/// Why an import was refused. Each names the file and the line.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Csv(#[from] input::CsvError),
    #[error("{path}: cannot {action}")]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: line {line}: frame time {t} s is not after the previous row's {prev} s; rows must be in time order with no duplicates (sort the file)"
    )]
    Backwards { path: PathBuf, line: usize, t: f64, prev: f64 },
    #[error("{path}: line {line}: frame file {frame:?}: {source}")]
    FrameFile {
        path: PathBuf,
        line: usize,
        frame: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: no samples")]
    Empty { path: PathBuf },
    #[error(transparent)]
    Truth(#[from] piggyback_proto::tum::TumError),
    #[error(
        "{path}: the ground truth ({truth_start} s .. {truth_end} s) does not overlap the IMU ({imu_start} s .. {imu_end} s); both files must use the same clock"
    )]
    TruthDisjoint { path: PathBuf, truth_start: f64, truth_end: f64, imu_start: f64, imu_end: f64 },
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("{path}: not a readable zip file: {source}")]
    Zip {
        path: PathBuf,
        #[source]
        source: zip::result::ZipError,
    },
    #[error("{path}: {entry}: line {line}: {why}")]
    ExportRow { path: PathBuf, entry: String, line: usize, why: String },
    #[error(
        "{path}: no accelerometer and gyroscope files of a Sensor Logger export (found: {found}); export with AccelerometerUncalibrated or TotalAcceleration (or Accelerometer and Gravity), and Gyroscope or GyroscopeUncalibrated, as CSV"
    )]
    NotAnExport { path: PathBuf, found: String },
}

/// The result of an import.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImportReport {
    /// What the one sample validator dropped (the same verdicts as `play` and `replay`).
    pub input: input::InputSummary,
    pub imu: u64,
    pub frames: u64,
    /// Ground-truth poses written.
    pub truth: u64,
    /// IMU gaps longer than the limit, as (line, gap seconds). Kept, logged and recorded as a
    /// warning on `/log`, so downstream stages can reset rather than integrate across them.
    pub gaps: Vec<(usize, f64)>,
}

/// The frame index's documented header.
const FRAMES_HEADER: &str = "t,file (seconds; JPEG paths relative to this CSV)";

/// What to import besides the IMU CSV.
#[derive(Debug, Clone, Default)]
pub struct ImportExtras<'a> {
    /// Frame index, header `t,file` with JPEG paths relative to that CSV.
    pub frames_csv: Option<&'a Path>,
    /// Ground truth as a TUM file (`t x y z qx qy qz qw`): the phone's pose in a z-up world
    /// frame, on the IMU's clock (e.g. from `training/ronin_convert.py`). Written as
    /// `/truth/phone_pose` and as `/truth/robot_pose` (the position, and the heading of the
    /// phone axis the HACF uses), so `dataset export` and `eval` can use the recording.
    pub truth_tum: Option<&'a Path>,
    /// The units of the IMU CSV's columns (default s, m/s², rad/s).
    pub units: input::CsvUnits,
}

/// Imports `imu_csv` (and the `extras`) into the recording `out`. IMU gaps over `max_gap_s`
/// are kept and reported.
pub fn import(
    imu_csv: &Path,
    extras: &ImportExtras<'_>,
    out: &Path,
    max_gap_s: f64,
) -> Result<ImportReport, ImportError> {
    atomically(out, |tmp| import_into(imu_csv, extras, tmp, max_gap_s))
}

/// Writes the recording `out` through `write` into a temporary file renamed at the end: a
/// refused import leaves no half file behind.
fn atomically(
    out: &Path,
    write: impl FnOnce(&Path) -> Result<ImportReport, ImportError>,
) -> Result<ImportReport, ImportError> {
    let tmp = out.with_extension("mcap.partial");
    match write(&tmp) {
        Ok(r) => {
            std::fs::rename(&tmp, out).map_err(|source| ImportError::Io {
                path: out.to_path_buf(),
                action: "move the finished recording into place",
                source,
            })?;
            Ok(r)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// `/truth/robot_pose` and `/truth/phone_pose` messages of a TUM truth file, in time order.
fn truth_messages(path: &Path) -> Result<Vec<(u64, pb::Pose2D, pb::Pose3D)>, ImportError> {
    use piggyback_proto::geometry::heading_of_axis;
    let poses = piggyback_proto::tum::read_tum_3d(path)?;
    let Some(first) = poses.first() else { return Err(ImportError::Empty { path: path.into() }) };
    // the carrier's yaw: the heading of the phone axis the HACF would pick at the start
    let (_, axis) =
        piggyback_rae_odometry::hacf::HacfConfig::default().initial_heading(&first.orientation);
    let axis = axis.vector();
    let mut yaw = 0.0;
    Ok(poses
        .iter()
        .map(|p| {
            yaw = heading_of_axis(&p.orientation, &axis).unwrap_or(yaw);
            let q = p.orientation.quaternion();
            (
                p.t_ns,
                pb::Pose2D {
                    t_ns: p.t_ns,
                    x: p.position.x,
                    y: p.position.y,
                    yaw,
                    covariance: vec![],
                    frame_id: "world".into(),
                    yaw_rate_bias: None,
                },
                pb::Pose3D {
                    t_ns: p.t_ns,
                    position: Some(pb::Vector3 {
                        x: p.position.x,
                        y: p.position.y,
                        z: p.position.z,
                    }),
                    orientation: Some(pb::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
                    frame_id: "world".into(),
                    child_frame_id: "phone".into(),
                },
            )
        })
        .collect())
}

fn import_into(
    imu_csv: &Path,
    extras: &ImportExtras<'_>,
    out: &Path,
    max_gap_s: f64,
) -> Result<ImportReport, ImportError> {
    let frames_csv = extras.frames_csv;
    let truth = match extras.truth_tum {
        Some(p) => truth_messages(p)?,
        None => Vec::new(),
    };
    let mut next_truth = 0usize;
    let mut write_truth = |w: &mut Writer, until_ns: u64, rep: &mut ImportReport| {
        while next_truth < truth.len() && truth[next_truth].0 <= until_ns {
            let (t, robot, phone) = &truth[next_truth];
            w.write(names::TRUTH_ROBOT_POSE.mcap, *t, robot)?;
            w.write(names::TRUTH_PHONE_POSE.mcap, *t, phone)?;
            rep.truth += 1;
            next_truth += 1;
        }
        Ok::<(), ImportError>(())
    };
    let csv = input::read_imu_csv_in(imu_csv, &extras.units)?;
    // Frames: read and validate the whole (small) index first, then merge by time.
    let mut frames: Vec<(u64, PathBuf, usize)> = Vec::new();
    let frames_path = frames_csv.map(Path::to_path_buf);
    if let Some(fp) = &frames_path {
        let fc = CsvTable::read(fp, &["t", "file"], FRAMES_HEADER)?;
        let base = fp.parent().unwrap_or(Path::new("."));
        let mut prev: Option<u64> = None;
        for r in 0..fc.rows.len() {
            let line = fc.rows[r].0 as usize;
            let t_ns = fc.time_ns(r, 0)?;
            if let Some(p) = prev
                && t_ns <= p
            {
                let s = |t: u64| t as f64 * 1e-9;
                return Err(ImportError::Backwards {
                    path: fp.clone(),
                    line,
                    t: s(t_ns),
                    prev: s(p),
                });
            }
            prev = Some(t_ns);
            frames.push((t_ns, base.join(fc.cell(r, 1)), line));
        }
    }
    let mut w = Writer::create(out, WriterOptions::default())?;
    let mut rep = ImportReport::default();
    let mut imu_span: Option<(u64, u64)> = None;
    let mut next_frame = 0usize;
    let write_frame =
        |w: &mut Writer, i: usize, rep: &mut ImportReport| -> Result<(), ImportError> {
            let (t_ns, file, line) = &frames[i];
            let Some(fp) = frames_path.as_ref() else { return Ok(()) };
            let data = std::fs::read(file).map_err(|source| ImportError::FrameFile {
                path: fp.clone(),
                line: *line,
                frame: file.clone(),
                source,
            })?;
            let (width, height) = piggyback_recording::mirror::jpeg_size(&data).unwrap_or((0, 0));
            let f = pb::Frame {
                t_ns: *t_ns,
                seq: rep.frames,
                width,
                height,
                encoding: pb::ImageEncoding::Jpeg as i32,
                data,
            };
            w.write(names::FRAME.mcap, *t_ns, &f)?;
            rep.frames += 1;
            Ok(())
        };
    let mut validator = input::Validator::new(imu_csv.display().to_string(), "line", max_gap_s);
    for row in &csv.rows {
        let t_ns = row.sample.t_ns;
        let gap_s = match validator.check(&row.sample, row.line) {
            input::Verdict::Accept { gap_s } => gap_s,
            input::Verdict::Drop(_) => continue,
        };
        let line = row.line as usize;
        if let Some(gap) = gap_s {
            let entry = pb::LogEntry {
                t_ns,
                level: pb::log_entry::Level::Warn as i32,
                target: "import".into(),
                message: format!(
                    "{}: line {line}: IMU gap of {gap:.3} s before this sample",
                    imu_csv.display()
                ),
            };
            w.write(names::LOG.mcap, entry.t_ns, &entry)?;
            rep.gaps.push((line, gap));
        }
        imu_span = Some((imu_span.map_or(t_ns, |s| s.0), t_ns));
        write_truth(&mut w, t_ns, &mut rep)?;
        while next_frame < frames.len() && frames[next_frame].0 <= t_ns {
            write_frame(&mut w, next_frame, &mut rep)?;
            next_frame += 1;
        }
        w.write(
            names::IMU.mcap,
            t_ns,
            &pb::ImuSample::from(&ImuSample { seq: rep.imu, ..row.sample }),
        )?;
        rep.imu += 1;
    }
    rep.input = validator.finish();
    while next_frame < frames.len() {
        write_frame(&mut w, next_frame, &mut rep)?;
        next_frame += 1;
    }
    write_truth(&mut w, u64::MAX, &mut rep)?;
    let Some((imu_start, imu_end)) = imu_span else {
        return Err(ImportError::Empty { path: imu_csv.to_path_buf() });
    };
    if let (Some(p), Some(first), Some(last)) = (extras.truth_tum, truth.first(), truth.last())
        && (first.0 > imu_end || last.0 < imu_start)
    {
        let s = |t: u64| t as f64 * 1e-9;
        return Err(ImportError::TruthDisjoint {
            path: p.to_path_buf(),
            truth_start: s(first.0),
            truth_end: s(last.0),
            imu_start: s(imu_start),
            imu_end: s(imu_end),
        });
    }
    w.finish()?;
    Ok(rep)
}

/// `piggyback import EXPORT.zip -o out.mcap`: a Sensor Logger zip export (its accelerometer,
/// gyroscope and camera files, raw or calibrated), decoded and resampled onto `imu_rate_hz`
/// exactly as the HTTP push of the same readings is (`crate::ingest::sensorlogger`), so an
/// export replays the way the live stream ran. `platform` `None`: from the export's
/// `Metadata.csv` (`platform`, `standardisation`), Android when it has none.
pub fn import_sensor_logger(
    zip_path: &Path,
    out: &Path,
    platform: Option<crate::PhonePlatform>,
    imu_rate_hz: f64,
) -> Result<ImportReport, ImportError> {
    atomically(out, |tmp| sensor_logger_into(zip_path, tmp, platform, imu_rate_hz))
}

/// A CSV entry of an export: its lowercase header, and its rows (line number, cells).
type ExportTable = (Vec<String>, Vec<(usize, Vec<String>)>);

/// The header and rows of one CSV entry.
fn export_csv(zip_path: &Path, entry: &str, text: &str) -> Result<ExportTable, ImportError> {
    let read = input::csv::records(&zip_path.join(entry), text.as_bytes())?;
    let Some((_, head)) = read.header else {
        return Err(ImportError::ExportRow {
            path: zip_path.into(),
            entry: entry.into(),
            line: 1,
            why: "empty file (expected a header such as time,seconds_elapsed,z,y,x)".into(),
        });
    };
    let header = head.iter().map(|c| c.to_ascii_lowercase()).collect();
    let rows = read.rows.into_iter().map(|(line, cells)| (line as usize, cells)).collect();
    Ok((header, rows))
}

fn sensor_logger_into(
    zip_path: &Path,
    out: &Path,
    platform: Option<crate::PhonePlatform>,
    imu_rate_hz: f64,
) -> Result<ImportReport, ImportError> {
    use crate::PhonePlatform;
    use crate::ingest::sensorlogger::{Decoder, Reading};
    use std::io::Read;
    let zerr = |source| ImportError::Zip { path: zip_path.to_path_buf(), source };
    let file = std::fs::File::open(zip_path).map_err(|source| ImportError::Io {
        path: zip_path.to_path_buf(),
        action: "open the export",
        source,
    })?;
    let mut zip = zip::ZipArchive::new(file).map_err(zerr)?;
    let mut readings: Vec<Reading> = Vec::new();
    let mut found = Vec::new();
    let mut meta_platform: Option<PhonePlatform> = None;
    for i in 0..zip.len() {
        let mut e = zip.by_index(i).map_err(zerr)?;
        if e.is_dir() {
            continue;
        }
        let name = e.name().to_string();
        let base = name.rsplit('/').next().unwrap_or(&name).to_string();
        let (stem, ext) = base.rsplit_once('.').unwrap_or((&base, ""));
        let (stem, ext) = (stem.to_ascii_lowercase(), ext.to_ascii_lowercase());
        let in_camera = name.to_ascii_lowercase().split('/').any(|d| d == "camera");
        let mut bytes = Vec::new();
        let read_err = |source| ImportError::Io {
            path: zip_path.to_path_buf(),
            action: "read an entry of the export",
            source,
        };
        if in_camera && matches!(ext.as_str(), "jpg" | "jpeg" | "png") {
            // Camera/<UTC milliseconds>.jpg
            let Ok(ms) = stem.parse::<u64>() else {
                return Err(ImportError::ExportRow {
                    path: zip_path.into(),
                    entry: name,
                    line: 0,
                    why: "a camera picture's name is not its time in milliseconds".into(),
                });
            };
            e.read_to_end(&mut bytes).map_err(read_err)?;
            readings.push(Reading::Image { t_ns: ms * 1_000_000, format: ext, data: bytes });
            continue;
        }
        if ext != "csv" {
            continue;
        }
        let is_imu = crate::ingest::sensorlogger::IMU_NAMES.contains(&stem.as_str());
        if !is_imu && stem != "metadata" {
            continue;
        }
        e.read_to_end(&mut bytes).map_err(read_err)?;
        let text = String::from_utf8_lossy(&bytes);
        let (header, rows) = export_csv(zip_path, &name, &text)?;
        let col = |c: &str| header.iter().position(|h| h == c);
        if stem == "metadata" {
            if let (Some(p), Some(row)) = (col("platform"), rows.first()) {
                let ios = row.1.get(p).is_some_and(|v| v.eq_ignore_ascii_case("ios"));
                let standard = col("standardisation")
                    .and_then(|k| row.1.get(k))
                    .is_some_and(|v| v.eq_ignore_ascii_case("true"));
                meta_platform = Some(if ios && !standard {
                    PhonePlatform::Ios
                } else {
                    PhonePlatform::Android
                });
            }
            continue;
        }
        found.push(base.clone());
        let (Some(ct), Some(cx), Some(cy), Some(cz)) = (col("time"), col("x"), col("y"), col("z"))
        else {
            return Err(ImportError::ExportRow {
                path: zip_path.into(),
                entry: name,
                line: 1,
                why: format!("header {header:?} lacks time, x, y or z"),
            });
        };
        for (line, cells) in rows {
            let bad = |why: String| ImportError::ExportRow {
                path: zip_path.into(),
                entry: name.clone(),
                line,
                why,
            };
            let num = |k: usize, what: &str| -> Result<f64, ImportError> {
                cells
                    .get(k)
                    .and_then(|c| c.parse::<f64>().ok())
                    .ok_or_else(|| bad(format!("{what} {:?} is not a number", cells.get(k))))
            };
            let t_ns = cells
                .get(ct)
                .and_then(|c| c.parse::<u64>().ok())
                .ok_or_else(|| bad(format!("time {:?} is not UTC nanoseconds", cells.get(ct))))?;
            let v = [num(cx, "x")?, num(cy, "y")?, num(cz, "z")?];
            readings.push(Reading::Xyz { name: stem.clone(), t_ns, v });
        }
    }
    let has = |n: &str| found.iter().any(|f| f.to_ascii_lowercase().starts_with(n));
    let acc = has("accelerometeruncalibrated.")
        || has("totalacceleration.")
        || (has("accelerometer.") && has("gravity."));
    let gyr = has("gyroscope.") || has("gyroscopeuncalibrated.");
    if !acc || !gyr {
        return Err(ImportError::NotAnExport { path: zip_path.into(), found: found.join(", ") });
    }
    let platform = platform.or(meta_platform).unwrap_or(PhonePlatform::Android);
    tracing::info!(?platform, files = %found.join(", "), "Sensor Logger export");
    let mut decoder = Decoder::new(platform, imu_rate_hz);
    let decoded = decoder.readings(readings);
    let mut imu = decoded.imu;
    imu.extend(decoder.finish());
    let mut frames = decoded.frames;
    frames.sort_by_key(|f| f.0.t_ns);
    let mut w = Writer::create(out, WriterOptions::default())?;
    let mut rep = ImportReport::default();
    let mut validator =
        input::Validator::new(zip_path.display().to_string(), "sample", input::DEFAULT_GAP_S);
    let mut next_frame = 0;
    let mut write_frames =
        |w: &mut Writer, until: u64, rep: &mut ImportReport| -> Result<(), ImportError> {
            while next_frame < frames.len() && frames[next_frame].0.t_ns <= until {
                let (h, data) = &frames[next_frame];
                let f = pb::Frame {
                    t_ns: h.t_ns,
                    seq: h.seq,
                    width: h.width,
                    height: h.height,
                    encoding: h.encoding as i32,
                    data: data.clone(),
                };
                w.write(names::FRAME.mcap, h.t_ns, &f)?;
                rep.frames += 1;
                next_frame += 1;
            }
            Ok(())
        };
    for (k, s) in imu.iter().enumerate() {
        if let input::Verdict::Drop(_) = validator.check(s, k as u64) {
            continue;
        }
        write_frames(&mut w, s.t_ns, &mut rep)?;
        w.write(names::IMU.mcap, s.t_ns, &pb::ImuSample::from(s))?;
        rep.imu += 1;
    }
    write_frames(&mut w, u64::MAX, &mut rep)?;
    rep.input = validator.finish();
    if rep.imu == 0 {
        return Err(ImportError::Empty { path: zip_path.to_path_buf() });
    }
    tracing::info!(counts = ?decoder.counts, "Sensor Logger export decoded");
    w.finish()?;
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use piggyback_recording::Reader;

    fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn rows(n: usize, dt: f64) -> String {
        let mut s = String::from("t,ax,ay,az,gx,gy,gz\n");
        for i in 0..n {
            s += &format!("{},0.1,0.0,9.81,0.0,0.0,0.01\n", 1000.0 + i as f64 * dt);
        }
        s
    }

    fn err(text: &str) -> String {
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), "imu.csv", text);
        let out = d.path().join("out.mcap");
        let e = import(&p, &ImportExtras::default(), &out, 1.0).unwrap_err().to_string();
        assert!(!out.exists(), "a failed import must leave no output");
        assert!(!out.with_extension("mcap.partial").exists());
        assert!(e.contains("imu.csv"), "{e}");
        e
    }

    #[test]
    fn good_csv_round_trips() {
        let d = tempfile::tempdir().unwrap();
        let p = write(d.path(), "imu.csv", &rows(100, 0.02));
        let out = d.path().join("out.mcap");
        let r = import(&p, &ImportExtras::default(), &out, 1.0).unwrap();
        assert_eq!(r.imu, 100);
        let reader = Reader::open(&out).unwrap();
        let msgs: Vec<_> = reader.messages().unwrap().collect::<Result<_, _>>().unwrap();
        assert_eq!(msgs.len(), 100);
        let s: pb::ImuSample = msgs[1].decode(&out).unwrap();
        assert_eq!(s.t_ns, 1_000_020_000_000);
        assert_eq!(s.acc.unwrap().z, 9.81);
    }

    #[test]
    fn timestamps_are_exact_to_the_nanosecond() {
        let d = tempfile::tempdir().unwrap();
        let p = write(
            d.path(),
            "imu.csv",
            "t,ax,ay,az,gx,gy,gz\n1700000000.123456789,0,0,9.81,0,0,0\n",
        );
        let out = d.path().join("out.mcap");
        import(&p, &ImportExtras::default(), &out, 1.0).unwrap();
        let r = Reader::open(&out).unwrap();
        let m = r.messages().unwrap().next().unwrap().unwrap();
        let s: pb::ImuSample = m.decode(&out).unwrap();
        assert_eq!(s.t_ns, 1_700_000_000_123_456_789);
    }

    /// A portrait phone (rear camera forward, top edge up) carried straight at 0.4 m/s along
    /// world yaw `heading`, as IMU CSV rows and TUM truth lines.
    fn straight_walk(n: usize, heading: f64, t_shift: f64) -> (String, String) {
        let (s, c) = heading.sin_cos();
        // phone → world: columns are the phone's x, y, z axes in the world
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            nalgebra::Vector3::new(s, -c, 0.0),
            nalgebra::Vector3::z(),
            nalgebra::Vector3::new(-c, -s, 0.0),
        ]));
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
        let mut imu = String::from("t,ax,ay,az,gx,gy,gz\n");
        let mut tum = String::from("# t x y z qx qy qz qw\n");
        for i in 0..n {
            let t = 1000.0 + i as f64 * 0.02;
            // constant velocity: the specific force is gravity alone, (0, 9.81, 0) in the phone
            imu += &format!("{t:.2},0,9.81,0,0,0,0\n");
            let d = 0.4 * i as f64 * 0.02;
            tum += &format!(
                "{:.2} {} {} 0.9 {} {} {} {}\n",
                t + t_shift,
                d * c,
                d * s,
                q.i,
                q.j,
                q.k,
                q.w
            );
        }
        (imu, tum)
    }

    #[test]
    fn truth_makes_an_imported_recording_a_training_run() {
        let d = tempfile::tempdir().unwrap();
        let heading = 0.5;
        let (imu, tum) = straight_walk(1500, heading, 0.0);
        let p = write(d.path(), "imu.csv", &imu);
        let truth = write(d.path(), "truth.tum", &tum);
        let out = d.path().join("out.mcap");
        let extras = ImportExtras { truth_tum: Some(&truth), ..Default::default() };
        let r = import(&p, &extras, &out, 1.0).unwrap();
        assert_eq!((r.imu, r.truth), (1500, 1500));
        // the robot pose carries the rear camera's heading
        let poses = piggyback_recording::read_truth(&out).unwrap();
        assert_eq!(poses.len(), 1500);
        assert!((poses[10].yaw - heading).abs() < 1e-9, "{:?}", poses[10]);
        assert!((poses[1499].x - 0.4 * 29.98 * heading.cos()).abs() < 1e-9);
        // and the exporter turns it into windows whose target is 0.4 m/s along HACF x (the
        // camera looks where the phone goes)
        let w = piggyback_rae_odometry::dataset::windows_of(&out, &Default::default()).unwrap();
        assert!(w.len() > 100, "{} windows", w.len());
        for k in 0..w.len() {
            let (vx, vy) = (w.targets[2 * k], w.targets[2 * k + 1]);
            assert!((vx - 0.4).abs() < 1e-3 && vy.abs() < 1e-3, "window {k}: ({vx}, {vy})");
        }
    }

    #[test]
    fn truth_on_another_clock_or_malformed_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let (imu, tum) = straight_walk(100, 0.0, 5000.0);
        let p = write(d.path(), "imu.csv", &imu);
        let truth = write(d.path(), "truth.tum", &tum);
        let out = d.path().join("out.mcap");
        let extras = ImportExtras { truth_tum: Some(&truth), ..Default::default() };
        let e = import(&p, &extras, &out, 1.0).unwrap_err().to_string();
        assert!(e.contains("truth.tum") && e.contains("same clock"), "{e}");
        assert!(!out.exists());
        for (bad, why) in [
            ("1000.00 0 0 0 0 0 0\n", "7 fields"),
            ("1000.00 0 0 NaN 0 0 0 1\n", "finite"),
            ("1000.00 0 0 0 0 0 0 0\n", "zero"),
            ("1000.02 0 0 0 0 0 0 1\n1000.00 0 0 0 0 0 0 1\n", "not after"),
        ] {
            let truth = write(d.path(), "bad.tum", bad);
            let extras = ImportExtras { truth_tum: Some(&truth), ..Default::default() };
            let e = import(&p, &extras, &out, 1.0).unwrap_err().to_string();
            assert!(e.contains("bad.tum") && e.contains(why), "{why}: {e}");
            assert!(!out.exists());
        }
    }

    #[test]
    fn missing_column() {
        let e = err("t,ax,ay,az,gx,gy\n0,0,0,9.8,0,0\n");
        assert!(e.contains("gz") && e.contains("line 1"), "{e}");
    }

    #[test]
    fn non_numeric_cell() {
        let mut t = rows(3, 0.02);
        t += "1000.1,0.1,abc,9.81,0,0,0\n";
        let e = err(&t);
        assert!(e.contains("line 5") && e.contains("\"ay\"") && e.contains("abc"), "{e}");
    }

    /// NaN and backwards rows get the one validator's verdict — dropped and counted, as
    /// `play` and `replay` do — and the rest is imported.
    #[test]
    fn nan_and_backwards_rows_are_dropped_and_counted() {
        let d = tempfile::tempdir().unwrap();
        let mut t = rows(3, 0.02);
        t += "1000.06,0.1,0.0,9.81,NaN,0,0\n";
        t += "1000.01,0.1,0.0,9.81,0,0,0\n";
        t += "1000.04,0.1,0.0,9.81,0,0,0\n";
        t += "1000.08,0.1,0.0,9.81,0,0,0\n";
        let p = write(d.path(), "imu.csv", &t);
        let out = d.path().join("out.mcap");
        let r = import(&p, &ImportExtras::default(), &out, 1.0).unwrap();
        assert_eq!(
            (r.imu, r.input.non_finite, r.input.backwards, r.input.duplicates),
            (4, 1, 1, 1)
        );
        let reader = Reader::open(&out).unwrap();
        let ts: Vec<u64> = reader
            .messages()
            .unwrap()
            .map(|m| m.unwrap().decode::<pb::ImuSample>(&out).unwrap().t_ns)
            .collect();
        assert_eq!(
            ts,
            vec![1_000_000_000_000, 1_000_020_000_000, 1_000_040_000_000, 1_000_080_000_000]
        );
    }

    #[test]
    fn five_second_gap_is_kept_and_logged() {
        let d = tempfile::tempdir().unwrap();
        let mut t = rows(3, 0.02);
        t += "1005.04,0.1,0.0,9.81,0,0,0\n";
        let p = write(d.path(), "imu.csv", &t);
        let out = d.path().join("out.mcap");
        let r = import(&p, &ImportExtras::default(), &out, 1.0).unwrap();
        assert_eq!(r.imu, 4);
        assert_eq!(r.gaps.len(), 1);
        assert_eq!(r.gaps[0].0, 5);
        assert!((r.gaps[0].1 - 5.0).abs() < 1e-9);
        let reader = Reader::open(&out).unwrap();
        let logs: Vec<pb::LogEntry> = reader
            .messages()
            .unwrap()
            .map(|m| m.unwrap())
            .filter(|m| &*m.topic == names::LOG.mcap)
            .map(|m| m.decode(&out).unwrap())
            .collect();
        assert_eq!(logs.len(), 1);
        assert!(logs[0].message.contains("gap of 5.000 s"), "{}", logs[0].message);
    }

    #[test]
    fn ragged_row() {
        let mut t = rows(2, 0.02);
        t += "1000.1,0.1\n";
        let e = err(&t);
        assert!(e.contains("line 4") && e.contains("2 cells"), "{e}");
    }
}
