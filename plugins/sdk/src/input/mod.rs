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
//! [`REORDER_HORIZON_NS`] (30 s) of log time, so inputs reach the stages in log-time order even
//! where a writer interleaved topics: the daemon's recorder writes each subscription's queue in
//! turn, and when it falls behind (a recording made at `rate = "max"`) one topic lags another
//! in the file by up to a queue's worth — 20 s of IMU at 50 Hz (`bus.imu_buffer`); 4.2 s
//! measured on the demo. Ties keep file order. A damaged chunk inside a recording (a flipped
//! bit, a bad length) is skipped, named with the log time it covered
//! ([`InputReport::skipped`]), and reading goes on with the next readable chunk; the IMU gap it
//! leaves is a gap like any other to the validator. A recording that ends early (a crashed
//! recorder, a truncated copy) is read up to the damage, which the report names; neither is an
//! error.

pub mod csv;
pub mod resample;
pub mod validate;

use std::cmp::Reverse;
use std::collections::{BTreeSet, BinaryHeap};
use std::path::{Path, PathBuf};

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_proto::shm::{FrameHeader, ImuSample};
use piggyback_recording::{Reader, RecordingError};

pub use self::csv::{CsvError, CsvTable, CsvUnits, read_imu_csv, read_imu_csv_in};
pub use self::resample::{RateMode, Resampler, SplitJoiner};
pub use self::validate::{DEFAULT_GAP_S, Defect, InputSummary, Validator, Verdict};

/// How much log time the reorder buffer holds back (see the module docs).
pub const REORDER_HORIZON_NS: u64 = 30_000_000_000;

/// One input, as the sources hand it on.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// An IMU sample that passed the validator.
    Imu(ImuSample),
    /// A camera frame.
    Frame { header: FrameHeader, data: Vec<u8> },
    /// A recorded message of a stage output stream the reader was asked for, with the bus
    /// sequence number it was recorded with (the MCAP message's `sequence`; 0 for input made
    /// in memory).
    Output { stream: &'static Stream, t_ns: u64, seq: u64, data: Vec<u8> },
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
    /// The IMU rate the consumers need (a stage's [`crate::stage::Inputs::imu_rate_hz`]):
    /// samples are resampled onto it ([`resample`]); `None` hands them on as they are.
    pub imu_rate_hz: Option<f64>,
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
    /// Damaged chunks skipped on the way, each named with the log time it covered; reading
    /// went on after each.
    pub skipped: Vec<String>,
    /// What the resampler decided (`None`: no rate was asked for).
    pub rate: Option<RateMode>,
    /// IMU samples handed on after resampling (equal to `imu.accepted` when native).
    pub imu_out: u64,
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
    let mut cond = Conditioner::new(opts.imu_rate_hz, gap_s);
    let consumer =
        |what, at, source| InputError::Consumer { path: path.to_path_buf(), what, at, source };
    match kind {
        FileKind::Csv => {
            let csv = read_imu_csv(path)?;
            rep.extra_columns = csv.extra_columns;
            let mut v = Validator::new(path.display().to_string(), "line", gap_s);
            let mut last_line = 0;
            for row in csv.rows {
                if let Verdict::Accept { .. } = v.check(&row.sample, row.line) {
                    let sum = v.summary();
                    last_line = row.line;
                    let flow = cond
                        .push(Input::Imu(row.sample), &mut |i| f(row.line, i, &sum))
                        .map_err(|e| consumer("line", row.line, e))?;
                    if flow.is_break() {
                        rep.interrupted = true;
                        break;
                    }
                }
            }
            if !rep.interrupted {
                let sum = v.summary();
                if cond
                    .finish(&mut |i| f(last_line, i, &sum))
                    .map_err(|e| consumer("line", last_line, e))?
                    .is_break()
                {
                    rep.interrupted = true;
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
            let mut reader_last_index = 0u64;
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
                    let sum = v.summary();
                    let flow = cond
                        .push(input, &mut |i| f(idx, i, &sum))
                        .map_err(|e| consumer("message", idx, e))?;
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
                    Err(e @ RecordingError::Damaged { .. }) => {
                        let why = crate::error_chain(&e);
                        tracing::warn!("{why}");
                        rep.skipped.push(why);
                        continue;
                    }
                    Err(e) => return Err(e.into()),
                };
                let (log_time, index) = (msg.log_time_ns, msg.index);
                reader_last_index = index;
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
            if !rep.interrupted {
                let sum = v.summary();
                let at = reader_last_index;
                if cond
                    .finish(&mut |i| f(at, i, &sum))
                    .map_err(|e| consumer("message", at, e))?
                    .is_break()
                {
                    rep.interrupted = true;
                }
            }
            rep.imu = v.finish();
        }
    }
    rep.rate = cond.mode();
    rep.imu_out = cond.imu_out();
    // Nothing readable at all — an empty input, or a recording damaged before its first sample
    // (the MCAP magic and garbage) — is an input error, not a run that played nothing.
    if rep.imu.accepted == 0 && rep.imu.dropped() == 0 && !rep.interrupted {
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
    msg: piggyback_recording::RecordedMessage,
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
                    seq: u64::from(msg.sequence),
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
    read_imu_at(path, None)
}

/// [`read_imu`], the samples resampled onto `imu_rate_hz` as every source hands them to the
/// stages ([`resample`]); `None`: as recorded.
pub fn read_imu_at(
    path: &Path,
    imu_rate_hz: Option<f64>,
) -> Result<(Vec<ImuSample>, InputReport), InputError> {
    let mut out = Vec::new();
    let opts = ReadOptions { imu_rate_hz, ..ReadOptions::default() };
    let rep = read_inputs(path, &opts, &mut |_, input, _| {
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

/// How far behind the newest input a held non-IMU input may fall before it is handed on
/// anyway (an IMU gap must not hold the frames back for ever).
pub const HOLD_LIMIT_NS: u64 = 1_500_000_000;
/// Non-IMU inputs held at most (a frame stamped in the future must not hold the others back
/// for ever); beyond, the oldest go on.
pub const HOLD_MAX: usize = 512;

/// Between the validator and a consumer: resamples the IMU onto the consumers' rate
/// ([`Resampler`]) and hands every other input (frames, side channels) on in time order with
/// the resampled IMU, which lags its input by up to the kernel's half width. Every source uses
/// it: the file reader here, the daemon's live sources.
#[derive(Debug)]
pub struct Conditioner {
    rs: Option<Resampler>,
    held: std::collections::VecDeque<Input>,
    newest_ns: u64,
    imu_out: u64,
    made: Vec<ImuSample>,
}

impl Conditioner {
    /// Resamples onto `imu_rate_hz` (none: passes everything through as it comes); input
    /// steps longer than `gap_s` are gaps.
    pub fn new(imu_rate_hz: Option<f64>, gap_s: f64) -> Self {
        Self {
            rs: imu_rate_hz.map(|hz| Resampler::new(hz, gap_s)),
            held: Default::default(),
            newest_ns: 0,
            imu_out: 0,
            made: Vec::new(),
        }
    }

    /// What the resampler decided (`None`: no rate asked for).
    pub fn mode(&self) -> Option<RateMode> {
        self.rs.as_ref().map(Resampler::mode)
    }

    /// IMU samples handed on.
    pub fn imu_out(&self) -> u64 {
        self.imu_out
    }

    /// Feeds one validated input (in time order); hands what is due to `f`.
    pub fn push<E>(
        &mut self,
        input: Input,
        f: &mut dyn FnMut(Input) -> Result<Flow, E>,
    ) -> Result<Flow, E> {
        let Some(rs) = self.rs.as_mut() else {
            if matches!(input, Input::Imu(_)) {
                self.imu_out += 1;
            }
            return f(input);
        };
        self.newest_ns = self.newest_ns.max(input.t_ns());
        match input {
            Input::Imu(s) => {
                let made = &mut self.made;
                rs.push(s, &mut |o| made.push(o));
            }
            other => self.held.push_back(other),
        }
        self.release(false, f)
    }

    /// The input ended: hands on everything left.
    pub fn finish<E>(&mut self, f: &mut dyn FnMut(Input) -> Result<Flow, E>) -> Result<Flow, E> {
        if let Some(rs) = self.rs.as_mut() {
            let made = &mut self.made;
            rs.finish(&mut |o| made.push(o));
        }
        self.release(true, f)
    }

    /// Hands `made` on, each after the held inputs that are not later than it.
    fn hand_on<E>(
        &mut self,
        made: &mut Vec<ImuSample>,
        f: &mut dyn FnMut(Input) -> Result<Flow, E>,
    ) -> Result<Flow, E> {
        for s in made.drain(..) {
            while self.held.front().is_some_and(|h| h.t_ns() <= s.t_ns) {
                let Some(h) = self.held.pop_front() else { break };
                if f(h)?.is_break() {
                    return Ok(Flow::Break(()));
                }
            }
            self.imu_out += 1;
            if f(Input::Imu(s))?.is_break() {
                return Ok(Flow::Break(()));
            }
        }
        Ok(Flow::Continue(()))
    }

    fn release<E>(
        &mut self,
        all: bool,
        f: &mut dyn FnMut(Input) -> Result<Flow, E>,
    ) -> Result<Flow, E> {
        // the made samples' buffer keeps its capacity: no allocation per sample
        let mut made = std::mem::take(&mut self.made);
        let flow = self.hand_on(&mut made, f);
        made.clear();
        self.made = made;
        if flow?.is_break() {
            return Ok(Flow::Break(()));
        }
        let native = matches!(self.mode(), Some(RateMode::Native { .. }));
        while let Some(h) = self.held.front() {
            let full = self.held.len() > HOLD_MAX;
            if !(all || native || full || h.t_ns() + HOLD_LIMIT_NS < self.newest_ns) {
                break;
            }
            let Some(h) = self.held.pop_front() else { break };
            if f(h)?.is_break() {
                return Ok(Flow::Break(()));
            }
        }
        Ok(Flow::Continue(()))
    }
}
