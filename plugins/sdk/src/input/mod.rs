//! The one input layer: what every source reads, in what order, through which validation.
//!
//! [`read_inputs`] reads a `.mcap` recording or a `.csv` IMU log and hands each input —
//! IMU sample, camera frame, or a recorded stage output a consumer asked for — to a callback,
//! in log-time order, every IMU sample first through the one [`Validator`]. The daemon's
//! playback (`play`, `run`) publishes what it is handed onto the bus; the replay engine
//! ([`crate::replay`]) hands it to the stages in process; `import` writes it into a recording.
//! So a defect gets the same verdict from every command (see [`validate`]).
//!
//! Order: recordings are read in file order through a reorder buffer of
//! [`REORDER_HORIZON_NS`] (1 s) of log time, so inputs reach the stages in log-time order even
//! where a writer interleaved topics (the recorder writes each topic's queue in turn); ties keep
//! file order. A recording that ends early (a crashed recorder, a truncated copy) is read up to
//! the damage, which the report names; it is not an error.

pub mod csv;
pub mod validate;

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};
use std::path::{Path, PathBuf};

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_proto::recording::{Reader, RecordingError};
use piggyback_proto::shm::{FrameHeader, ImuSample};

pub use self::csv::{CsvError, CsvTable, read_imu_csv};
pub use self::validate::{DEFAULT_GAP_S, Defect, InputSummary, Validator, Verdict};

/// How much log time the reorder buffer holds back.
pub const REORDER_HORIZON_NS: u64 = 1_000_000_000;

/// One input, as the sources hand it on.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// An IMU sample that passed the validator.
    Imu(ImuSample),
    /// A camera frame.
    Frame { header: FrameHeader, data: Vec<u8> },
    /// A recorded message of a stage output stream the reader was asked for.
    Output { stream: &'static Stream, t_ns: u64, data: Vec<u8> },
}

impl Input {
    /// The input's time, ns.
    pub fn t_ns(&self) -> u64 {
        match self {
            Input::Imu(s) => s.t_ns,
            Input::Frame { header, .. } => header.t_ns,
            Input::Output { t_ns, .. } => *t_ns,
        }
    }
}

/// What to read besides the IMU.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// Deliver camera frames.
    pub frames: bool,
    /// Deliver these recorded stage-output streams (by MCAP topic).
    pub streams: Vec<&'static Stream>,
    /// Gap threshold of the validator, s (default [`DEFAULT_GAP_S`]).
    pub gap_s: Option<f64>,
}

/// What a read saw.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct InputReport {
    /// The file read.
    pub path: PathBuf,
    /// IMU validation.
    pub imu: InputSummary,
    /// Frames handed on.
    pub frames: u64,
    /// Frames or output messages dropped because they did not decode.
    pub undecodable: u64,
    /// Topics skipped because this build does not know their schema.
    pub skipped_topics: BTreeSet<String>,
    /// Extra CSV columns (ignored).
    pub extra_columns: Vec<String>,
    /// Set when a recording ended early; it was read up to the damage.
    pub damaged: Option<String>,
    /// The callback asked to stop.
    pub interrupted: bool,
}

/// Why an input could not be read at all.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InputError {
    #[error(
        "{0}: unknown input type; expected a .mcap recording or a .csv IMU log (header t,ax,ay,az,gx,gy,gz)"
    )]
    Kind(PathBuf),
    #[error("{0}: does not exist")]
    Missing(PathBuf),
    #[error(transparent)]
    Csv(#[from] CsvError),
    #[error(transparent)]
    Recording(#[from] RecordingError),
    #[error("{0}: no IMU samples (topic /imu of a recording, rows of a CSV)")]
    NoImu(PathBuf),
    /// The consumer failed.
    #[error("{path}: while handling {what} {at}")]
    Consumer {
        path: PathBuf,
        what: &'static str,
        at: u64,
        #[source]
        source: crate::stage::BoxError,
    },
}

impl InputError {
    /// Whether the input file itself is at fault (exit status 4), rather than the consumer.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, InputError::Consumer { .. })
            && !matches!(self, InputError::Recording(RecordingError::Io { .. }))
    }
}

/// Whether the callback wants more.
pub type Flow = std::ops::ControlFlow<()>;

/// The kind of an input file, by extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    Mcap,
    Csv,
}

impl FileKind {
    /// By extension; an error naming the file otherwise.
    pub fn of(path: &Path) -> Result<Self, InputError> {
        match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("mcap") => Ok(FileKind::Mcap),
            Some("csv") => Ok(FileKind::Csv),
            _ => Err(InputError::Kind(path.to_path_buf())),
        }
    }
}

/// Reads `path` (see the module docs), handing every input with its position (CSV line or
/// message index) and the validation counts so far to `f`.
pub fn read_inputs(
    path: &Path,
    opts: &ReadOptions,
    f: &mut dyn FnMut(u64, Input, &InputSummary) -> Result<Flow, crate::stage::BoxError>,
) -> Result<InputReport, InputError> {
    let kind = FileKind::of(path)?;
    if !path.exists() {
        return Err(InputError::Missing(path.to_path_buf()));
    }
    let gap_s = opts.gap_s.unwrap_or(DEFAULT_GAP_S);
    let mut rep = InputReport { path: path.to_path_buf(), ..Default::default() };
    let consumer =
        |what, at, source| InputError::Consumer { path: path.to_path_buf(), what, at, source };
    match kind {
        FileKind::Csv => {
            let csv = read_imu_csv(path)?;
            rep.extra_columns = csv.extra_columns;
            let mut v = Validator::new(path.display().to_string(), "line", gap_s);
            for row in csv.rows {
                if let Verdict::Accept { .. } = v.check(&row.sample, row.line) {
                    let flow = f(row.line, Input::Imu(row.sample), &v.summary())
                        .map_err(|e| consumer("line", row.line, e))?;
                    if flow.is_break() {
                        rep.interrupted = true;
                        break;
                    }
                }
            }
            rep.imu = v.finish();
        }
        FileKind::Mcap => {
            let reader = Reader::open(path)?;
            let mut v = Validator::new(path.display().to_string(), "message", gap_s);
            let mut held: BinaryHeap<Reverse<(u64, u64)>> = BinaryHeap::new();
            let mut pending: std::collections::HashMap<u64, Pending> = Default::default();
            let mut newest = 0u64;
            let mut release = |until: u64,
                               held: &mut BinaryHeap<Reverse<(u64, u64)>>,
                               pending: &mut std::collections::HashMap<u64, Pending>,
                               v: &mut Validator,
                               rep: &mut InputReport|
             -> Result<Flow, InputError> {
                while let Some(Reverse((t, idx))) = held.peek().copied() {
                    if t > until {
                        break;
                    }
                    held.pop();
                    let Some(p) = pending.remove(&idx) else { continue };
                    let input = match p {
                        Pending::Imu(Some(s)) => match v.check(&s, idx) {
                            Verdict::Accept { .. } => Input::Imu(s),
                            Verdict::Drop(_) => continue,
                        },
                        Pending::Imu(None) => {
                            v.undecodable(idx);
                            continue;
                        }
                        Pending::Other(i) => {
                            if matches!(i, Input::Frame { .. }) {
                                rep.frames += 1;
                            }
                            i
                        }
                    };
                    let flow =
                        f(idx, input, &v.summary()).map_err(|e| consumer("message", idx, e))?;
                    if flow.is_break() {
                        return Ok(Flow::Break(()));
                    }
                }
                Ok(Flow::Continue(()))
            };
            for msg in reader.messages()? {
                let msg = match msg {
                    Ok(m) => m,
                    Err(e @ RecordingError::Truncated { .. }) => {
                        tracing::warn!("{e}; read up to the damage");
                        rep.damaged = Some(crate::error_chain(&e));
                        break;
                    }
                    Err(e) => return Err(e.into()),
                };
                let (log_time, index) = (msg.log_time_ns, msg.index);
                let Some(p) = classify(msg, opts, reader.path(), &mut rep) else { continue };
                newest = newest.max(log_time);
                held.push(Reverse((log_time, index)));
                pending.insert(index, p);
                let flow = release(
                    newest.saturating_sub(REORDER_HORIZON_NS),
                    &mut held,
                    &mut pending,
                    &mut v,
                    &mut rep,
                )?;
                if flow.is_break() {
                    rep.interrupted = true;
                    break;
                }
            }
            if !rep.interrupted
                && release(u64::MAX, &mut held, &mut pending, &mut v, &mut rep)?.is_break()
            {
                rep.interrupted = true;
            }
            rep.imu = v.finish();
        }
    }
    if rep.imu.accepted == 0 && rep.imu.dropped() == 0 && !rep.interrupted && rep.damaged.is_none()
    {
        return Err(InputError::NoImu(path.to_path_buf()));
    }
    Ok(rep)
}

enum Pending {
    /// `None`: did not decode.
    Imu(Option<ImuSample>),
    Other(Input),
}

fn classify(
    msg: piggyback_proto::recording::RecordedMessage,
    opts: &ReadOptions,
    path: &Path,
    rep: &mut InputReport,
) -> Option<Pending> {
    let known = names::by_mcap_topic(&msg.topic);
    match known {
        Some(s) if s.name == names::IMU.name => {
            let decoded = msg.decode::<pb::ImuSample>(path).ok().map(|s| ImuSample::from(&s));
            Some(Pending::Imu(decoded))
        }
        Some(s) if s.name == names::FRAME.name => {
            if !opts.frames {
                return None;
            }
            match msg.decode::<pb::Frame>(path) {
                Ok(f) => Some(Pending::Other(Input::Frame {
                    header: FrameHeader {
                        t_ns: f.t_ns,
                        seq: f.seq,
                        width: f.width,
                        height: f.height,
                        encoding: f.encoding as u32,
                        _reserved: 0,
                    },
                    data: f.data,
                })),
                Err(e) => {
                    rep.undecodable += 1;
                    tracing::warn!("{}; frame dropped", crate::error_chain(&e));
                    None
                }
            }
        }
        _ => {
            if let Some(&s) = opts.streams.iter().find(|s| *s.mcap == *msg.topic) {
                if *s.schema != *msg.schema {
                    rep.undecodable += 1;
                    return None;
                }
                return Some(Pending::Other(Input::Output {
                    stream: s,
                    t_ns: msg.log_time_ns,
                    data: msg.data,
                }));
            }
            // Ground truth, camera info, status, earlier stage outputs: not inputs. A schema
            // this build does not know is reported once per topic.
            if known.is_none_or(|s| s.schema != &*msg.schema)
                && !msg.topic.starts_with("/foxglove")
                && msg.topic.as_ref() != names::foxglove::TF
                && rep.skipped_topics.insert(msg.topic.to_string())
            {
                tracing::warn!(topic = %msg.topic, schema = %msg.schema, "skipping a topic this build does not know");
            }
            None
        }
    }
}

/// Every accepted IMU sample of `path`, in order (tools that need the samples, not a pipeline).
pub fn read_imu(path: &Path) -> Result<(Vec<ImuSample>, InputReport), InputError> {
    let mut out = Vec::new();
    let rep = read_inputs(path, &ReadOptions::default(), &mut |_, input, _| {
        if let Input::Imu(s) = input {
            out.push(s);
        }
        Ok(Flow::Continue(()))
    })?;
    if out.is_empty() {
        return Err(InputError::NoImu(path.to_path_buf()));
    }
    Ok((out, rep))
}
