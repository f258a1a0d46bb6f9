//! # piggyback-recording — MCAP recordings in the project's own schemas
//!
//! The recording room, above the schemas (`piggyback-proto`): the writer with the Foxglove
//! mirrors ([`mirror`]) and the reader every input goes through. The schema crate so needs no
//! MCAP, zstd or Foxglove.
//!
//! **Writing.** Every channel carries protobuf messages with the full `piggyback.v1`
//! FileDescriptorSet as its schema (Foxglove mirrors carry Foxglove's), so `mcap`, Foxglove and
//! the PyPI `mcap-protobuf-support` decoder read a recording with no `.proto` at hand. Chunks are
//! zstd-compressed and indexed. The writer closes a chunk itself — after [`WriterOptions::chunk_bytes`]
//! of payload or [`WriterOptions::flush_interval`] of wall time, whichever first — and flushes
//! it to the file at once, so a crash or SIGKILL loses at most the chunk in progress and the file
//! left behind reads up to the last closed chunk ([`Reader`] stops there with
//! [`RecordingError::Truncated`]).
//!
//! **Reading.** [`Reader`] maps the file and streams it linearly: it needs no summary section
//! (so it reads crashed recordings), bounds every record by the file's own length (so a
//! corrupt 2 GiB length field fails instead of allocating), and names the file, the message
//! index and what is wrong in every error. Each chunk is read whole and checked against its
//! CRC before any of its messages goes out, so a damaged chunk (a flipped bit, a bad length)
//! gives none of its messages: it is skipped and named ([`RecordingError::Damaged`], with the
//! log time it covered), and reading goes on with the next chunk. Where a record's own length
//! is what is damaged, the next chunk is found through the summary's chunk index when the file
//! has one, else by scanning for the next record that reads as a whole chunk with a good CRC.
//! Only when nothing readable follows does the recording end early ([`RecordingError::Truncated`]).

pub mod mirror;

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use piggyback_proto::{FILE_DESCRIPTOR_SET, geometry, names, pb};

/// Errors of recording I/O. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordingError {
    #[error("{path}: cannot {action}: {source}")]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: not an MCAP file or damaged header: {source} (is this a recording made by `piggyback`?)"
    )]
    NotMcap {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error(
        "{path}: recording ends early after {messages} readable messages: {source}; \
         everything before that point is intact (a crashed or still-running recorder leaves such a file)"
    )]
    Truncated {
        path: PathBuf,
        messages: u64,
        #[source]
        source: mcap::McapError,
    },
    /// A damaged stretch of a recording, skipped: reading goes on after it.
    #[error(
        "{path}: damaged {what} at byte {offset} skipped ({}): {source}; reading goes on with \
         the next readable chunk", span_words(*span_ns)
    )]
    Damaged {
        path: PathBuf,
        /// Where the damaged record starts in the file.
        offset: u64,
        /// "chunk" or "record".
        what: &'static str,
        /// The log time the lost records cover, ns, where the file still says it.
        span_ns: Option<(u64, u64)>,
        #[source]
        source: mcap::McapError,
    },
    #[error("{path}: MCAP write failed: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error(
        "{path}: message {index} on topic {topic:?} has schema {found:?}, expected {expected:?} \
         (the recording was made with another schema set; re-import it or skip the topic)"
    )]
    SchemaMismatch { path: PathBuf, index: u64, topic: String, expected: String, found: String },
    #[error("{path}: message {index} on topic {topic:?} does not decode as {schema}: {source}")]
    Decode {
        path: PathBuf,
        index: u64,
        topic: String,
        schema: String,
        #[source]
        source: prost::DecodeError,
    },
}

/// A damaged stretch's log time in words.
fn span_words(span_ns: Option<(u64, u64)>) -> String {
    match span_ns {
        Some((a, b)) => format!(
            "log time {}.{:09} s to {}.{:09} s",
            a / 1_000_000_000,
            a % 1_000_000_000,
            b / 1_000_000_000,
            b % 1_000_000_000
        ),
        None => "log time unknown".into(),
    }
}

/// Tuning of [`Writer`].
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Close and flush the chunk in progress once it holds this many payload bytes.
    pub chunk_bytes: u64,
    /// Close and flush the chunk in progress once it is this old (wall time).
    pub flush_interval: Duration,
    /// zstd level.
    pub compression_level: u32,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self { chunk_bytes: 1 << 20, flush_interval: Duration::from_secs(1), compression_level: 3 }
    }
}

/// Writes one MCAP recording.
pub struct Writer {
    inner: Option<mcap::Writer<BufWriter<File>>>,
    path: PathBuf,
    opts: WriterOptions,
    channels: HashMap<String, u16>,
    pending_bytes: u64,
    chunk_started: Option<Instant>,
    messages: u64,
    buf: Vec<u8>,
    /// The newest frames written (time, format, bytes), for the captures' image mirror.
    recent_frames: std::collections::VecDeque<(u64, &'static str, prost::bytes::Bytes)>,
    recent_bytes: usize,
    /// Captures written before their frame (frame time, capture time): mirrored when it comes.
    waiting_captures: Vec<(u64, u64)>,
}

/// Bytes of frames held for the captures' image mirror: frames run ahead of the captures by the
/// odometry's lag (seconds when a recording plays faster than real time); the captures come in
/// time order, so frames older than the last capture's are let go.
const RECENT_FRAME_BYTES: usize = 32 << 20;

impl Writer {
    /// Creates (truncates) `path`.
    pub fn create(path: impl AsRef<Path>, opts: WriterOptions) -> Result<Self, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| RecordingError::Io {
            path: path.clone(),
            action: "create the recording",
            source,
        })?;
        let inner = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_level(opts.compression_level)
            // one chunk (1 MiB) at a time on the recorder's own thread: zstd's multithreaded
            // mode (the crate's default, a worker per core) held 42 MB of job buffers for it
            .compression_threads(0)
            .profile("")
            .library(concat!("piggyback ", env!("CARGO_PKG_VERSION")))
            // We close chunks ourselves (see the module docs); this is only an upper bound.
            .chunk_size(Some(opts.chunk_bytes.saturating_mul(4).max(1 << 16)))
            .create(BufWriter::with_capacity(1 << 16, file))
            .map_err(|source| RecordingError::Write { path: path.clone(), source })?;
        let mut w = Self {
            inner: Some(inner),
            path,
            opts,
            channels: HashMap::new(),
            pending_bytes: 0,
            chunk_started: None,
            messages: 0,
            buf: Vec::with_capacity(4096),
            recent_frames: std::collections::VecDeque::new(),
            recent_bytes: 0,
            waiting_captures: Vec::new(),
        };
        let mut meta = BTreeMap::new();
        meta.insert(
            "format_version".to_string(),
            piggyback_proto::RECORDING_FORMAT_VERSION.to_string(),
        );
        meta.insert(
            "writer".to_string(),
            concat!("piggyback ", env!("CARGO_PKG_VERSION")).to_string(),
        );
        w.write_metadata("piggyback", meta)?;
        Ok(w)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn inner(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        #[allow(clippy::expect_used)]
        self.inner.as_mut().expect("writer used after finish")
    }

    fn werr(&self, source: mcap::McapError) -> RecordingError {
        RecordingError::Write { path: self.path.clone(), source }
    }

    fn channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_data: &[u8],
    ) -> Result<u16, RecordingError> {
        if let Some(id) = self.channels.get(topic) {
            return Ok(*id);
        }
        // One schema record per message type, each carrying the whole descriptor set.
        let schema_id = self
            .inner()
            .add_schema(schema_name, "protobuf", schema_data)
            .map_err(|e| self.werr(e))?;
        let id = self
            .inner()
            .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
            .map_err(|e| self.werr(e))?;
        self.channels.insert(topic.to_string(), id);
        Ok(id)
    }

    /// Writes already-encoded protobuf bytes of `schema_name` (a `piggyback.v1` type) on `topic`.
    pub fn write_encoded(
        &mut self,
        topic: &str,
        schema_name: &str,
        t_ns: u64,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let channel_id = self.channel(topic, schema_name, FILE_DESCRIPTOR_SET)?;
        self.write_raw(channel_id, t_ns, sequence, data)
    }

    /// Writes a stream's encoded message, then its Foxglove mirrors (so a recording opens in
    /// Foxglove with the path, the pose, the refined path, the pictures and the map, no
    /// plug-in): a `pose` also as `foxglove.PoseInFrame` and the `odom → base_link` transform; a
    /// trajectory (live or refined) also as `foxglove.PosesInFrame`; a `map` as
    /// `foxglove.SceneUpdate` (a labelled sphere per item), a `store_map` likewise (coloured by
    /// status); a `capture` as the `foxglove.CompressedImage` of its frame when the frame was
    /// written or held
    /// ([`Writer::write_frame`], [`Writer::hold_frame`]); a run's start also as the `map → odom`
    /// transform (identity: the run's odom origin is the dock, the map's origin), and each
    /// `map_odom` of the live solve as it.
    pub fn write_stream(
        &mut self,
        stream: &names::Stream,
        t_ns: u64,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        use names::foxglove as fx;
        use prost::Message;
        self.write_encoded(stream.mcap, stream.schema, t_ns, sequence, data)?;
        let name = stream.name;
        if name == names::POSE.name {
            if let Ok(p) = pb::Pose2D::decode(data) {
                self.write_foxglove(fx::POSE, t_ns, &mirror::pose_in_frame(&p))?;
                self.write_foxglove(fx::TF, t_ns, &mirror::frame_transform(&p, "base_link"))?;
            }
        } else if name == names::TRAJECTORY.name || name == names::TRAJECTORY_REFINED.name {
            if let Ok(t) = pb::Trajectory::decode(data) {
                let topic = if name == names::TRAJECTORY.name {
                    fx::TRAJECTORY
                } else {
                    fx::TRAJECTORY_REFINED
                };
                self.write_foxglove(topic, t_ns, &mirror::poses_in_frame(&t, t_ns))?;
            }
        } else if name == names::MAP_ODOM.name {
            // the live correction: REP-105's map → odom, until the next
            if let Ok(p) = pb::Pose2D::decode(data) {
                self.write_foxglove(fx::TF, t_ns, &mirror::frame_transform(&p, "odom"))?;
            }
        } else if name == names::MAP.name {
            if let Ok(m) = pb::ObjectMap::decode(data) {
                self.write_foxglove(fx::MAP, t_ns, &mirror::scene_update(&m, t_ns))?;
            }
        } else if name == names::STORE_MAP.name {
            if let Ok(m) = pb::StoreMap::decode(data) {
                let scene = mirror::store_scene_update(&m, t_ns);
                self.write_foxglove(fx::STORE_MAP, t_ns, &scene)?;
            }
        } else if name == names::CAPTURE.name {
            if let Ok(c) = pb::Capture::decode(data) {
                match self.recent_frames.iter().position(|f| f.0 == c.frame_t_ns) {
                    Some(i) => {
                        let (t, format, bytes) = self.recent_frames[i].clone();
                        for f in self.recent_frames.drain(..i) {
                            self.recent_bytes -= f.2.len();
                        }
                        let img = mirror::compressed_image(t, mirror::CAMERA_FRAME, format, bytes);
                        self.write_foxglove(fx::CAPTURE, t_ns, &img)?;
                    }
                    // live, the capture may be read off the bus before its frame
                    None if self.recent_frames.back().is_none_or(|f| f.0 < c.frame_t_ns) => {
                        if self.waiting_captures.len() >= 16 {
                            self.waiting_captures.remove(0);
                        }
                        self.waiting_captures.push((c.frame_t_ns, t_ns));
                    }
                    None => {}
                }
            }
        } else if name == names::CONTROL.name
            && let Ok(ev) = pb::RunEvent::decode(data)
            && ev.kind() == pb::run_event::Kind::Started
        {
            let origin = pb::Pose2D { t_ns, frame_id: "map".into(), ..Default::default() };
            self.write_foxglove(fx::TF, t_ns, &mirror::frame_transform(&origin, "odom"))?;
        }
        Ok(())
    }

    /// Writes a camera frame, its Foxglove mirror (`foxglove.CompressedImage` on
    /// `/foxglove/camera`, frame `camera`) and keeps it for the image of a capture of it
    /// ([`Writer::hold_frame`]).
    pub fn write_frame(&mut self, f: &pb::Frame) -> Result<(), RecordingError> {
        use names::foxglove as fx;
        self.write(names::FRAME.mcap, f.t_ns, f)?;
        let format = mirror::image_format(f.encoding());
        // one copy of the picture, shared by its mirrors and the held frame
        let data = prost::bytes::Bytes::from(f.data.clone());
        let img = mirror::compressed_image(f.t_ns, mirror::CAMERA_FRAME, format, data.clone());
        self.write_foxglove(fx::CAMERA, f.t_ns, &img)?;
        if let Some(i) = self.waiting_captures.iter().position(|c| c.0 == f.t_ns) {
            let (_, t_capture) = self.waiting_captures.remove(i);
            self.write_foxglove(fx::CAPTURE, t_capture, &img)?;
        }
        self.hold_frame(f.t_ns, format, data);
        Ok(())
    }

    /// Keeps an encoded frame (`format` `jpeg` or `png`) so that a `capture` of it written
    /// next ([`Writer::write_stream`]) is mirrored with its picture on `/foxglove/capture`.
    pub fn hold_frame(
        &mut self,
        t_ns: u64,
        format: &'static str,
        data: impl Into<prost::bytes::Bytes>,
    ) {
        let data = data.into();
        self.recent_bytes += data.len();
        self.recent_frames.push_back((t_ns, format, data));
        while self.recent_bytes > RECENT_FRAME_BYTES
            && let Some(f) = self.recent_frames.pop_front()
        {
            self.recent_bytes -= f.2.len();
        }
    }

    /// Writes the camera's calibration and its Foxglove mirror (`foxglove.CameraCalibration` on
    /// `/foxglove/camera_calibration`, frame `camera`, so the Image panel and the 3D panel know
    /// the camera).
    pub fn write_camera_info(&mut self, ci: &pb::CameraInfo) -> Result<(), RecordingError> {
        use names::foxglove as fx;
        self.write(names::CAMERA_INFO.mcap, ci.t_ns, ci)?;
        self.write_foxglove(fx::CAMERA_CALIBRATION, ci.t_ns, &mirror::camera_calibration(ci))
    }

    fn write_raw(
        &mut self,
        channel_id: u16,
        t_ns: u64,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: t_ns,
            publish_time: t_ns,
        };
        self.inner().write_to_known_channel(&header, data).map_err(|e| self.werr(e))?;
        self.messages += 1;
        self.pending_bytes += data.len() as u64;
        let started = *self.chunk_started.get_or_insert_with(Instant::now);
        if self.pending_bytes >= self.opts.chunk_bytes
            || started.elapsed() >= self.opts.flush_interval
        {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes a `piggyback.v1` message on `topic`.
    pub fn write<M: prost::Message + prost::Name>(
        &mut self,
        topic: &str,
        t_ns: u64,
        msg: &M,
    ) -> Result<(), RecordingError> {
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        msg.encode(&mut buf)
            .map_err(|e| self.werr(mcap::McapError::Io(std::io::Error::other(e))))?;
        let r = self.write_encoded(topic, &M::full_name(), t_ns, 0, &buf);
        self.buf = buf;
        r
    }

    /// Writes a Foxglove well-known message (its own schema) on `topic`.
    pub fn write_foxglove<M: foxglove::Encode>(
        &mut self,
        topic: &str,
        t_ns: u64,
        msg: &M,
    ) -> Result<(), RecordingError> {
        let channel_id = match self.channels.get(topic) {
            Some(id) => *id,
            None => {
                let schema = M::get_schema()
                    .unwrap_or_else(|| foxglove::Schema::new("", "", Vec::<u8>::new()));
                let encoding = M::get_message_encoding();
                let sid = self
                    .inner()
                    .add_schema(&schema.name, &schema.encoding, &schema.data)
                    .map_err(|e| self.werr(e))?;
                let id = self
                    .inner()
                    .add_channel(sid, topic, &encoding, &BTreeMap::new())
                    .map_err(|e| self.werr(e))?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let mut buf = std::mem::take(&mut self.buf);
        buf.clear();
        msg.encode(&mut buf)
            .map_err(|e| self.werr(mcap::McapError::Io(std::io::Error::other(e.to_string()))))?;
        let r = self.write_raw(channel_id, t_ns, 0, &buf);
        self.buf = buf;
        r
    }

    /// Writes a metadata record (e.g. the simulator's drawn parameters).
    pub fn write_metadata(
        &mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<(), RecordingError> {
        let m = mcap::records::Metadata { name: name.to_string(), metadata };
        self.inner().write_metadata(&m).map_err(|e| self.werr(e))
    }

    /// Closes the chunk in progress and flushes it to the file.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.inner().flush().map_err(|e| self.werr(e))?;
        self.pending_bytes = 0;
        self.chunk_started = None;
        Ok(())
    }

    /// Writes the summary and index and closes the file.
    pub fn finish(mut self) -> Result<u64, RecordingError> {
        self.finish_mut()
    }

    fn finish_mut(&mut self) -> Result<u64, RecordingError> {
        if let Some(mut inner) = self.inner.take() {
            inner.finish().map_err(|e| self.werr(e))?;
            let mut file = inner.into_inner();
            std::io::Write::flush(&mut file).map_err(|source| RecordingError::Io {
                path: self.path.clone(),
                action: "flush the recording",
                source,
            })?;
        }
        Ok(self.messages)
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        if self.inner.is_some()
            && let Err(e) = self.finish_mut()
        {
            tracing::error!(error = %e, "closing the recording on drop failed");
        }
    }
}

/// One message read back from a recording.
#[derive(Debug, Clone)]
pub struct RecordedMessage {
    /// 0-based index of the message in the file.
    pub index: u64,
    pub topic: Arc<str>,
    /// Schema name, e.g. `piggyback.v1.ImuSample`; empty when the channel has none.
    pub schema: Arc<str>,
    pub encoding: Arc<str>,
    pub log_time_ns: u64,
    pub sequence: u32,
    pub data: Vec<u8>,
}

/// Reads a recording, tolerating a missing summary (crashed writer).
pub struct Reader {
    path: PathBuf,
    map: memmap2::Mmap,
}

impl Reader {
    /// Opens and maps `path`, checking the leading magic.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| RecordingError::Io {
            path: path.clone(),
            action: "open the recording",
            source,
        })?;
        // SAFETY: the map is read-only; a recording being truncated under us by another process
        // would be a misuse we do not defend against (same contract as every mmap reader).
        #[allow(unsafe_code)]
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|source| RecordingError::Io {
            path: path.clone(),
            action: "map the recording",
            source,
        })?;
        if !map.starts_with(mcap::MAGIC) {
            return Err(RecordingError::NotMcap { path, source: mcap::McapError::BadMagic });
        }
        Ok(Self { path, map })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// File size in bytes.
    pub fn len(&self) -> usize {
        self.map.len()
    }

    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Messages per topic by the file's summary statistics (`None`: no summary, e.g. a
    /// recording cut short), for a progress bar's length.
    pub fn topic_counts(&self) -> Option<BTreeMap<String, u64>> {
        if !summary_is_bounded(&self.map) {
            return None;
        }
        let summary = mcap::read::Summary::read(&self.map).ok()??;
        let stats = summary.stats?;
        Some(
            stats
                .channel_message_counts
                .iter()
                .filter_map(|(id, n)| Some((summary.channels.get(id)?.topic.clone(), *n)))
                .collect(),
        )
    }

    /// True when the file ends with a footer and magic (the writer finished cleanly).
    pub fn is_complete(&self) -> bool {
        self.map.ends_with(mcap::MAGIC) && mcap::read::footer(&self.map).is_ok()
    }

    /// Every message in file order. A damaged chunk is one `Err(`[`RecordingError::Damaged`]`)`
    /// and the messages after it follow; an `Err(`[`RecordingError::Truncated`]`)` (nothing
    /// readable after the damage) or any other error ends the iterator.
    pub fn messages(&self) -> Result<Messages<'_>, RecordingError> {
        let mut schemas = HashMap::new();
        let mut channels = HashMap::new();
        let mut chunk_starts = Vec::new();
        // A finished file's summary knows every schema, channel and chunk: a lost chunk then
        // loses only its own messages, never the channel definitions later chunks use.
        let summary = summary_is_bounded(&self.map)
            .then(|| mcap::read::Summary::read(&self.map).ok().flatten())
            .flatten();
        if let Some(summary) = summary {
            for (id, sc) in &summary.schemas {
                schemas.insert(*id, Arc::from(sc.name.as_str()));
            }
            for (id, c) in &summary.channels {
                let schema = c.schema.as_ref().map_or("", |s| s.name.as_str());
                channels.insert(*id, channel_names(&c.topic, schema, &c.message_encoding));
            }
            chunk_starts = summary.chunk_indexes.iter().map(|c| c.chunk_start_offset).collect();
            chunk_starts.sort_unstable();
        }
        Ok(Messages {
            path: &self.path,
            map: &self.map,
            mmap: &self.map,
            released: 0,
            pos: mcap::MAGIC.len(),
            chunk: None,
            index: 0,
            done: false,
            schemas,
            channels,
            chunk_starts,
            lost_channels: std::collections::HashSet::new(),
        })
    }

    /// [`Self::messages`] past every damaged chunk (each logged as a warning): for the
    /// queries that want what is readable. Still ends with a `Truncated` or another error.
    pub fn readable_messages(
        &self,
    ) -> Result<impl Iterator<Item = Result<RecordedMessage, RecordingError>> + '_, RecordingError>
    {
        Ok(self.messages()?.filter(|m| match m {
            Err(e @ RecordingError::Damaged { .. }) => {
                tracing::warn!("{e}");
                false
            }
            _ => true,
        }))
    }

    /// The metadata records (name → key → value), read linearly so a crashed file works too.
    pub fn metadata(&self) -> Result<BTreeMap<String, BTreeMap<String, String>>, RecordingError> {
        let mut out = BTreeMap::new();
        let mut at = mcap::MAGIC.len();
        // Metadata records are top-level records of the data section; metadata before a
        // damaged record is still good.
        while let Some((op, body)) = record_at(&self.map, at) {
            match op {
                OP_DATA_END | OP_FOOTER => break,
                0x0C => match parse_bounded(op, body) {
                    Ok(mcap::records::Record::Metadata(m)) => {
                        out.insert(m.name, m.metadata);
                    }
                    _ => break,
                },
                _ => {}
            }
            at += RECORD_PREFIX + body.len();
        }
        Ok(out)
    }
}

/// The largest record (or decompressed chunk) a reader accepts: far above any frame, trajectory
/// or map we write, far below an allocation that could hurt the machine.
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// How many bytes of a recording read through [`Messages`] are handed back at once.
const RELEASE_EVERY: usize = 1 << 20;
/// Released lengths are a multiple of this (a page on every platform we run on).
const RELEASE_ALIGN: usize = 64 << 10;

/// Topic, schema name and message encoding of a channel.
type ChannelNames = (Arc<str>, Arc<str>, Arc<str>);

fn channel_names(topic: &str, schema: &str, encoding: &str) -> ChannelNames {
    (Arc::from(topic), Arc::from(schema), Arc::from(encoding))
}

/// MCAP opcodes the reader walks by (the format's specification).
const OP_SCHEMA: u8 = 0x03;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_CHUNK: u8 = 0x06;
const OP_FOOTER: u8 = 0x02;
const OP_DATA_END: u8 = 0x0F;
/// The largest opcode the specification defines.
const OP_MAX: u8 = 0x0F;
/// Opcode and length in front of every record.
const RECORD_PREFIX: usize = 9;

/// Iterator over a recording's messages; see [`Reader::messages`].
///
/// It walks the top-level records of the mapped file itself (opcode, length, body), so it
/// always knows where each record starts and ends. Each chunk goes through mcap's sans-I/O
/// linear reader on its own, with its CRC checked before any message is yielded and a record
/// length limit ([`MAX_RECORD_BYTES`]) that also bounds every record inside a chunk and every
/// chunk's declared decompressed size, so a corrupt length field is an error, never an
/// allocation.
pub struct Messages<'a> {
    path: &'a Path,
    map: &'a [u8],
    /// The same map, to hand the pages read back to the kernel ([`Messages::release`]).
    mmap: &'a memmap2::Mmap,
    /// The bytes before this offset were handed back.
    released: usize,
    /// Offset of the next top-level record.
    pos: usize,
    /// The chunk being read: its reader and its offset.
    chunk: Option<(mcap::sans_io::LinearReader, usize)>,
    index: u64,
    done: bool,
    schemas: HashMap<u16, Arc<str>>,
    channels: HashMap<u16, ChannelNames>,
    /// Chunk offsets from the summary's chunk index (empty without a summary).
    chunk_starts: Vec<u64>,
    /// Channels whose messages came with no definition (it was in a lost chunk): told once.
    lost_channels: std::collections::HashSet<u16>,
}

impl Messages<'_> {
    fn truncated(
        &mut self,
        source: mcap::McapError,
    ) -> Option<Result<RecordedMessage, RecordingError>> {
        self.done = true;
        Some(Err(RecordingError::Truncated {
            path: self.path.to_path_buf(),
            messages: self.index,
            source,
        }))
    }

    fn damaged(
        &self,
        offset: usize,
        what: &'static str,
        span_ns: Option<(u64, u64)>,
        source: mcap::McapError,
    ) -> RecordingError {
        RecordingError::Damaged {
            path: self.path.to_path_buf(),
            offset: offset as u64,
            what,
            span_ns,
            source,
        }
    }

    /// Hands back the map's pages before `upto` once a [`RELEASE_EVERY`] of them were read: a
    /// recording is read once, front to back (each chunk is copied into its reader whole), so
    /// the pages behind need not stay in this process's resident set. Without this an hour's
    /// recording played through would count in full in the player's RSS. A page touched again
    /// (a resync, a chunk's span) is simply read again from the page cache.
    fn release(&mut self, upto: usize) {
        let len = (upto.saturating_sub(self.released) / RELEASE_ALIGN) * RELEASE_ALIGN;
        if len < RELEASE_EVERY {
            return;
        }
        // SAFETY: `Mmap::map` is a read-only shared file mapping: MADV_DONTNEED only drops this
        // process's page-table entries for the range, and a later read of it faults the same
        // bytes back in from the file. No byte any borrow sees changes.
        #[allow(unsafe_code)]
        let r = unsafe {
            self.mmap.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, self.released, len)
        };
        if let Err(e) = r {
            tracing::debug!(error = %e, "madvise(DONTNEED) of a read recording failed");
        }
        self.released += len;
    }

    /// Takes in a schema or channel definition (anything else is ignored).
    fn define(&mut self, record: &mcap::records::Record<'_>) {
        use mcap::records::Record;
        match record {
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, Arc::from(header.name.as_str()));
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).map(|s| &**s).unwrap_or("");
                self.channels.insert(c.id, channel_names(&c.topic, schema, &c.message_encoding));
            }
            _ => {}
        }
    }

    /// The message of a record read at `at` (inside a chunk or not): `Some` to yield — the
    /// message, or the damage of a channel never defined (told once per channel) — `None` to
    /// go on (a later message of such a channel).
    fn message(
        &mut self,
        at: usize,
        header: &mcap::records::MessageHeader,
        data: std::borrow::Cow<'_, [u8]>,
    ) -> Option<Result<RecordedMessage, RecordingError>> {
        let Some((topic, schema, encoding)) = self.channels.get(&header.channel_id).cloned() else {
            if !self.lost_channels.insert(header.channel_id) {
                return None;
            }
            let t = header.log_time;
            let e = mcap::McapError::UnknownChannel(header.sequence, header.channel_id);
            return Some(Err(self.damaged(at, "record", Some((t, t)), e)));
        };
        let msg = RecordedMessage {
            index: self.index,
            topic,
            schema,
            encoding,
            log_time_ns: header.log_time,
            sequence: header.sequence,
            data: data.into_owned(),
        };
        self.index += 1;
        Some(Ok(msg))
    }

    /// The log time a chunk at `at` covers, by its header (`None` for any other record).
    fn chunk_span(&self, at: usize) -> Option<(u64, u64)> {
        if self.map.get(at) != Some(&OP_CHUNK) {
            return None;
        }
        let body = self.map.get(at + RECORD_PREFIX..)?;
        // The chunk header starts with the start and end times, u64 little-endian.
        let a = u64::from_le_bytes(body.get(..8)?.try_into().ok()?);
        let b = u64::from_le_bytes(body.get(8..16)?.try_into().ok()?);
        (a <= b).then_some((a, b))
    }

    /// Where reading can go on after a record at `at` that cannot be walked over: the next
    /// chunk of the summary's index, else the next offset that holds a whole chunk with a good
    /// CRC.
    fn resync(&self, at: usize) -> Option<usize> {
        if !self.chunk_starts.is_empty() {
            return self
                .chunk_starts
                .iter()
                .map(|&o| o as usize)
                .find(|&o| o > at && record_at(self.map, o).is_some_and(|(op, _)| op == OP_CHUNK));
        }
        (at + 1..self.map.len().saturating_sub(RECORD_PREFIX))
            .filter(|&o| self.map[o] == OP_CHUNK)
            .find(|&o| self.is_good_chunk(o))
    }

    /// True when the record at `at` is a chunk that decodes whole with a good, non-zero CRC.
    fn is_good_chunk(&self, at: usize) -> bool {
        let Some((OP_CHUNK, body)) = record_at(self.map, at) else { return false };
        match parse_bounded(OP_CHUNK, body) {
            Ok(mcap::records::Record::Chunk { header, .. }) if header.uncompressed_crc != 0 => {}
            _ => return false,
        }
        let mut r = chunk_reader();
        feed_all(&mut r, &self.map[at..at + RECORD_PREFIX + body.len()]);
        loop {
            match r.next_event() {
                None => return true,
                Some(Err(_)) => return false,
                Some(Ok(mcap::sans_io::LinearReadEvent::ReadRequest(_))) => r.notify_read(0),
                Some(Ok(_)) => {}
            }
        }
    }
}

/// The top-level record at `at` of `map`: opcode and body, when its length fits the file.
fn record_at(map: &[u8], at: usize) -> Option<(u8, &[u8])> {
    let head = map.get(at..at.checked_add(RECORD_PREFIX)?)?;
    let op = head[0];
    let len = usize::try_from(u64::from_le_bytes(head[1..].try_into().ok()?)).ok()?;
    let body = map.get(at + RECORD_PREFIX..(at + RECORD_PREFIX).checked_add(len)?)?;
    (op != 0 && op <= OP_MAX).then_some((op, body))
}

/// `mcap::parse_record`, after checking that every length field of the record fits it
/// ([`oversized_field`]): the parser reserves a declared string length before reading it, so a
/// corrupt 4 GiB length inside a small record would be a 4 GiB allocation (found by `fuzz/`,
/// target `mcap_input`).
fn parse_bounded(op: u8, body: &[u8]) -> Result<mcap::records::Record<'_>, mcap::McapError> {
    if let Some(len) = oversized_field(op, body) {
        return Err(mcap::McapError::RecordTooLarge { opcode: op, len });
    }
    mcap::parse_record(op, body)
}

/// The first length field of a record that runs past the record's end (`None`: all fit, or a
/// record with no length field the parser reserves by). The layouts are the MCAP
/// specification's: fixed-size fields, u32-prefixed strings and byte arrays, u32-prefixed maps.
fn oversized_field(op: u8, body: &[u8]) -> Option<u64> {
    /// One field: so many fixed bytes, a string (or byte array), a map of strings, a map of
    /// fixed-size entries.
    #[derive(Clone, Copy)]
    enum F {
        Fixed(usize),
        Str,
        StrMap,
        Map,
    }
    use F::{Fixed, Map, Str, StrMap};
    let layout: &[F] = match op {
        OP_SCHEMA => &[Fixed(2), Str, Str, Str],     // schema
        OP_CHANNEL => &[Fixed(4), Str, Str, StrMap], // channel
        OP_CHUNK => &[Fixed(28), Str],               // chunk header
        0x08 => &[Fixed(32), Map, Fixed(8), Str],    // chunk index
        0x0A => &[Fixed(40), Str, Str],              // attachment index
        0x0B => &[Fixed(42), Map],                   // statistics
        0x0C => &[Str, StrMap],                      // metadata
        0x0D => &[Fixed(16), Str],                   // metadata index
        _ => return None,
    };
    fn prefix(b: &[u8]) -> Option<usize> {
        let p: [u8; 4] = b.get(..4)?.try_into().ok()?;
        usize::try_from(u32::from_le_bytes(p)).ok()
    }
    let mut rest = body;
    for f in layout {
        // the bytes the field takes, and the length it declares
        let (len, declared) = match f {
            Fixed(n) => (*n, *n),
            Str | StrMap | Map => match prefix(rest) {
                Some(n) => (4 + n, n),
                None => (4, 4),
            },
        };
        if rest.len() < len {
            return Some(declared as u64);
        }
        if let StrMap = f {
            // the map's keys and values, each a string within it
            let mut m = &rest[4..len];
            while !m.is_empty() {
                match prefix(m) {
                    Some(n) if m.len() >= 4 + n => m = &m[4 + n..],
                    Some(n) => return Some(n as u64),
                    None => return Some(4),
                }
            }
        }
        rest = &rest[len..];
    }
    None
}

/// True when every record of the summary section (found through the footer) has its length
/// fields within it, so `mcap::read::Summary::read` cannot be made to reserve what the file
/// does not hold.
fn summary_is_bounded(map: &[u8]) -> bool {
    let magic = mcap::MAGIC.len();
    // the footer record (opcode, length 20, summary start u64, summary offset start u64, crc)
    let Some(footer) = map.len().checked_sub(magic + RECORD_PREFIX + 20) else { return false };
    let Some((OP_FOOTER, body)) = record_at(map, footer) else { return false };
    let Some(start) = body.get(..8).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes) else {
        return false;
    };
    let Ok(mut at) = usize::try_from(start) else { return false };
    if at == 0 {
        return true; // no summary: nothing to read
    }
    while at < footer {
        let Some((op, body)) = record_at(map, at) else { return false };
        if oversized_field(op, body).is_some() {
            return false;
        }
        at += RECORD_PREFIX + body.len();
    }
    at == footer
}

/// A reader for one top-level chunk record (no magic around it), its CRC checked before any of
/// its records is yielded.
fn chunk_reader() -> mcap::sans_io::LinearReader {
    mcap::sans_io::LinearReader::new_with_options(
        mcap::sans_io::LinearReaderOptions::default()
            .with_skip_start_magic(true)
            .with_skip_end_magic(true)
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_RECORD_BYTES),
    )
}

/// Hands `bytes` to a sans-I/O reader in one piece.
fn feed_all(r: &mut mcap::sans_io::LinearReader, bytes: &[u8]) {
    r.insert(bytes.len()).copy_from_slice(bytes);
    r.notify_read(bytes.len());
}

impl Iterator for Messages<'_> {
    type Item = Result<RecordedMessage, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::records::Record;
        use mcap::sans_io::LinearReadEvent;
        loop {
            if self.done {
                return None;
            }
            if let Some((reader, at)) = &mut self.chunk {
                let at = *at;
                let event = match reader.next_event() {
                    None => {
                        self.chunk = None;
                        continue;
                    }
                    Some(Err(e)) => {
                        self.chunk = None;
                        return Some(Err(self.damaged(at, "chunk", self.chunk_span(at), e)));
                    }
                    Some(Ok(LinearReadEvent::ReadRequest(_))) => {
                        // The whole record was handed over: the chunk ends here.
                        reader.notify_read(0);
                        continue;
                    }
                    Some(Ok(LinearReadEvent::Record { opcode, data })) => {
                        if !matches!(opcode, OP_SCHEMA | OP_CHANNEL | OP_MESSAGE) {
                            continue;
                        }
                        parse_bounded(opcode, data).map(Record::into_owned)
                    }
                };
                let record = match event {
                    Ok(r) => r,
                    Err(e) => {
                        self.chunk = None;
                        return Some(Err(self.damaged(at, "chunk", self.chunk_span(at), e)));
                    }
                };
                match record {
                    Record::Message { header, data } => {
                        if let Some(item) = self.message(at, &header, data) {
                            return Some(item);
                        }
                    }
                    other => self.define(&other),
                }
                continue;
            }
            // The next top-level record.
            let at = self.pos;
            if at >= self.map.len() {
                self.done = true;
                return None;
            }
            let map = self.map;
            let Some((op, body)) = record_at(map, at) else {
                // Its length or opcode is what is damaged: nothing tells where it ends.
                let source = mcap::McapError::UnexpectedEof;
                return match self.resync(at) {
                    Some(next) => {
                        self.pos = next;
                        Some(Err(self.damaged(at, "record", self.chunk_span(at), source)))
                    }
                    None => self.truncated(source),
                };
            };
            let end = at + RECORD_PREFIX + body.len();
            self.pos = end;
            match op {
                OP_CHUNK => {
                    if let Some(len) = oversized_field(OP_CHUNK, body) {
                        let e = mcap::McapError::RecordTooLarge { opcode: OP_CHUNK, len };
                        return Some(Err(self.damaged(at, "chunk", self.chunk_span(at), e)));
                    }
                    let mut r = chunk_reader();
                    feed_all(&mut r, &map[at..end]);
                    self.chunk = Some((r, at));
                    self.release(end);
                }
                // The summary section follows: nothing more to stream.
                OP_DATA_END | OP_FOOTER => {
                    self.done = true;
                    return None;
                }
                // schemas, channels and messages are what is streamed; indexes, attachments
                // and metadata are not parsed here
                OP_SCHEMA | OP_CHANNEL | OP_MESSAGE => match parse_bounded(op, body) {
                    // a message outside any chunk
                    Ok(Record::Message { header, data }) => {
                        if let Some(item) = self.message(at, &header, data) {
                            return Some(item);
                        }
                    }
                    Ok(other) => self.define(&other),
                    Err(e) => return Some(Err(self.damaged(at, "record", None, e))),
                },
                _ => {}
            }
        }
    }
}

impl RecordedMessage {
    /// Decodes the message as `M`, checking its schema name first.
    pub fn decode<M: prost::Message + prost::Name + Default>(
        &self,
        path: &Path,
    ) -> Result<M, RecordingError> {
        let expected = M::full_name();
        if *self.schema != *expected {
            return Err(RecordingError::SchemaMismatch {
                path: path.to_path_buf(),
                index: self.index,
                topic: self.topic.to_string(),
                expected,
                found: self.schema.to_string(),
            });
        }
        M::decode(self.data.as_slice()).map_err(|source| RecordingError::Decode {
            path: path.to_path_buf(),
            index: self.index,
            topic: self.topic.to_string(),
            schema: expected,
            source,
        })
    }
}

/// Recording queries: every message on `topic`, decoded as `M`, in file order, past damaged
/// chunks. A recording that ends early gives the messages before the damage.
pub fn read_topic<M: prost::Message + prost::Name + Default>(
    path: impl AsRef<Path>,
    topic: &str,
) -> Result<Vec<M>, RecordingError> {
    let r = Reader::open(path)?;
    let mut out = Vec::new();
    for m in r.readable_messages()? {
        let Ok(m) = m else { break };
        if *m.topic == *topic {
            out.push(m.decode(r.path())?);
        }
    }
    Ok(out)
}

/// Recording queries: the ground-truth robot poses (`/truth/robot_pose`, `Pose2D` of base_link
/// in `world`, written by the simulator or `piggyback import --truth`) of the recording at
/// `path`, sorted by time; empty when it has none.
pub fn read_truth(path: impl AsRef<Path>) -> Result<Vec<geometry::Pose>, RecordingError> {
    let r = Reader::open(path)?;
    let mut out = Vec::new();
    for m in r.readable_messages()? {
        let m = m?;
        if *m.topic == *names::TRUTH_ROBOT_POSE.mcap {
            let p: pb::Pose2D = m.decode(r.path())?;
            out.push(geometry::Pose::from(&p));
        }
    }
    out.sort_by_key(|p| p.t_ns);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn imu(i: u64) -> pb::ImuSample {
        pb::ImuSample {
            t_ns: 1_000_000_000 + i * 20_000_000,
            seq: i,
            acc: Some(pb::Vector3 { x: 0.1, y: 0.2, z: 9.81 }),
            gyr: Some(pb::Vector3 { x: 0.0, y: 0.0, z: i as f64 * 1e-3 }),
        }
    }

    #[test]
    fn truth_query_sorts_and_skips_other_topics() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for (t, x) in [(30u64, 3.0), (10, 1.0), (20, 2.0)] {
            let pose = pb::Pose2D { t_ns: t, x, y: -x, yaw: 0.1 * x, ..Default::default() };
            w.write(names::TRUTH_ROBOT_POSE.mcap, t, &pose).unwrap();
            w.write(names::IMU.mcap, t, &imu(t)).unwrap();
        }
        w.finish().unwrap();
        let truth = read_truth(&p).unwrap();
        assert_eq!(truth.iter().map(|p| p.t_ns).collect::<Vec<_>>(), [10, 20, 30]);
        assert_eq!(truth[1], geometry::Pose { t_ns: 20, x: 2.0, y: -2.0, yaw: 0.2 });
        let q = dir.path().join("none.mcap");
        let mut w = Writer::create(&q, WriterOptions::default()).unwrap();
        w.write(names::IMU.mcap, 1, &imu(1)).unwrap();
        w.finish().unwrap();
        assert!(read_truth(&q).unwrap().is_empty());
        assert!(read_truth(dir.path().join("missing.mcap")).is_err());
    }

    /// A capture gets its frame's picture on `/foxglove/capture` whether the frame was written
    /// before it or (live, read off the bus later) after it; a map becomes a scene.
    #[test]
    fn captures_and_maps_get_their_foxglove_mirrors() {
        use names::foxglove as fx;
        use prost::Message;
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        let frame = |t: u64| pb::Frame {
            t_ns: t,
            data: vec![0xff, 0xd8, t as u8],
            encoding: pb::ImageEncoding::Jpeg as i32,
            ..Default::default()
        };
        let capture = |t: u64| pb::Capture { id: t, frame_t_ns: t, ..Default::default() };
        w.write_frame(&frame(10)).unwrap();
        w.write_stream(&names::CAPTURE, 11, 0, &capture(10).encode_to_vec()).unwrap();
        // the capture first, its frame after
        w.write_stream(&names::CAPTURE, 21, 0, &capture(20).encode_to_vec()).unwrap();
        w.write_frame(&frame(20)).unwrap();
        let map = pb::ObjectMap {
            run_id: "r".into(),
            items: vec![pb::MapItem { name: "oat milk".into(), ..Default::default() }],
            ..Default::default()
        };
        w.write_stream(&names::MAP, 30, 0, &map.encode_to_vec()).unwrap();
        let store_map = pb::StoreMap {
            store: "store-12".into(),
            items: vec![pb::StoreMapItem {
                name: "oat milk".into(),
                status: "moved".into(),
                ..Default::default()
            }],
            ..Default::default()
        };
        w.write_stream(&names::STORE_MAP, 31, 0, &store_map.encode_to_vec()).unwrap();
        w.finish().unwrap();
        let r = Reader::open(&p).unwrap();
        let msgs: Vec<_> = r.messages().unwrap().collect::<Result<_, _>>().unwrap();
        let on = |topic: &str| msgs.iter().filter(|m| *m.topic == *topic).count();
        assert_eq!(on(fx::CAMERA), 2);
        assert_eq!(on(fx::CAPTURE), 2);
        assert_eq!(on(fx::MAP), 1);
        let schema =
            |topic: &str| msgs.iter().find(|m| *m.topic == *topic).map(|m| m.schema.to_string());
        assert_eq!(schema(fx::CAPTURE).as_deref(), Some("foxglove.CompressedImage"));
        assert_eq!(schema(fx::MAP).as_deref(), Some("foxglove.SceneUpdate"));
        assert_eq!(on(fx::STORE_MAP), 1);
        assert_eq!(schema(fx::STORE_MAP).as_deref(), Some("foxglove.SceneUpdate"));
    }

    /// The pages of a recording read through are handed back as it is read (an hour's file
    /// played through must not stay resident), and every message still reads back whole.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_recording_read_through_does_not_stay_resident() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("big.mcap");
        let opts = WriterOptions { chunk_bytes: 128 << 10, ..WriterOptions::default() };
        let mut w = Writer::create(&p, opts).unwrap();
        // incompressible pictures: 64 × 96 KiB = 6 MiB on disk
        let mut x = 0x2545_f491_4f6c_dd1du64;
        let mut noise = |n: usize| -> Vec<u8> {
            (0..n)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect()
        };
        let frames: Vec<pb::Frame> = (0..64u64)
            .map(|i| pb::Frame { t_ns: 1 + i, data: noise(96 << 10), ..Default::default() })
            .collect();
        for f in &frames {
            w.write(names::FRAME.mcap, f.t_ns, f).unwrap();
        }
        w.finish().unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 6 << 20);
        let r = Reader::open(&p).unwrap();
        let mut read = Vec::new();
        let mut most_resident = 0;
        for m in r.messages().unwrap() {
            let m = m.unwrap();
            if *m.topic == *names::FRAME.mcap {
                read.push(m.decode::<pb::Frame>(r.path()).unwrap());
            }
            most_resident = most_resident.max(resident_kb(&p));
        }
        assert_eq!(read, frames);
        // what is behind is handed back in steps of RELEASE_EVERY; a chunk is ~0.5 MiB
        assert!(most_resident < 3 << 10, "{most_resident} kB of the map resident");
    }

    /// This process's resident kB of its mappings of `path` (/proc/self/smaps).
    #[cfg(target_os = "linux")]
    fn resident_kb(path: &Path) -> u64 {
        let smaps = std::fs::read_to_string("/proc/self/smaps").unwrap();
        let name = path.to_str().unwrap();
        let mut ours = false;
        let mut kb = 0;
        for line in smaps.lines() {
            if line.split_whitespace().nth(1).is_some_and(|perm| perm.len() == 4)
                && line.contains('-')
                && !line.starts_with(char::is_uppercase)
            {
                ours = line.ends_with(name);
            } else if ours && let Some(v) = line.strip_prefix("Rss:") {
                kb += v.trim().trim_end_matches(" kB").parse::<u64>().unwrap();
            }
        }
        kb
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for i in 0..1000 {
            w.write(names::IMU.mcap, imu(i).t_ns, &imu(i)).unwrap();
        }
        assert_eq!(w.finish().unwrap(), 1000);
        let r = Reader::open(&p).unwrap();
        assert!(r.is_complete());
        let msgs: Vec<_> = r.messages().unwrap().collect::<Result<_, _>>().unwrap();
        assert_eq!(msgs.len(), 1000);
        for (i, m) in msgs.iter().enumerate() {
            assert_eq!(m.decode::<pb::ImuSample>(r.path()).unwrap(), imu(i as u64));
        }
        let meta = r.metadata().unwrap();
        assert_eq!(meta["piggyback"]["format_version"], piggyback_proto::RECORDING_FORMAT_VERSION);
        let err = msgs[0].decode::<pb::Frame>(r.path()).unwrap_err();
        assert!(err.to_string().contains("piggyback.v1.ImuSample"), "{err}");
    }

    #[test]
    fn truncated_mid_chunk_reads_up_to_last_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let opts = WriterOptions { chunk_bytes: 2000, ..Default::default() };
        let mut w = Writer::create(&p, opts).unwrap();
        for i in 0..2000 {
            w.write("/imu", imu(i).t_ns, &imu(i)).unwrap();
        }
        w.finish().unwrap();
        let full = std::fs::read(&p).unwrap();
        // Cut inside the data section, well before the summary.
        let cut = full.len() / 2;
        std::fs::write(&p, &full[..cut]).unwrap();
        let r = Reader::open(&p).unwrap();
        assert!(!r.is_complete());
        let mut ok = 0;
        let mut err = None;
        for m in r.messages().unwrap() {
            match m {
                Ok(m) => {
                    assert_eq!(m.decode::<pb::ImuSample>(r.path()).unwrap(), imu(ok));
                    ok += 1;
                }
                Err(e) => err = Some(e),
            }
        }
        assert!(ok > 500 && ok < 2000, "read {ok}");
        let err = err.expect("truncation reported");
        assert!(matches!(err, RecordingError::Truncated { messages, .. } if messages == ok));
        assert!(err.to_string().contains("a.mcap"), "{err}");
    }

    #[test]
    fn huge_declared_record_length_fails_without_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        w.write("/imu", 1, &imu(0)).unwrap();
        w.finish().unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        // The first record after the 8 magic bytes is the header: opcode, then u64 length.
        bytes[9..17].copy_from_slice(&(2u64 << 30).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let r = Reader::open(&p).unwrap();
        let first = r.messages().unwrap().next().expect("an error, not silence");
        let err = first.unwrap_err();
        assert!(err.to_string().contains("a.mcap"), "{err}");
    }

    /// Offset of the first record with `opcode` (walking top-level records from the magic).
    fn find_record(bytes: &[u8], opcode: u8) -> usize {
        let mut at = 8;
        while bytes[at] != opcode {
            let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
            at += 9 + len;
        }
        at
    }

    #[test]
    fn huge_declared_chunk_size_is_a_damaged_chunk_not_an_allocation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for i in 0..10 {
            w.write("/imu", imu(i).t_ns, &imu(i)).unwrap();
        }
        w.finish().unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let chunk = find_record(&bytes, 0x06);
        // Chunk body: start time, end time, then the declared uncompressed size: 64 GiB.
        bytes[chunk + 25..chunk + 33].copy_from_slice(&(64u64 << 30).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let r = Reader::open(&p).unwrap();
        // The lie is caught by the record length limit before anything is sized from it (an
        // allocation of 64 GiB would abort this test): the chunk is damaged, named, skipped.
        let all: Vec<_> = r.messages().unwrap().collect();
        assert_eq!(all.len(), 1, "{all:?}");
        let err = all[0].as_ref().unwrap_err();
        assert!(
            matches!(err, RecordingError::Damaged { offset, span_ns: Some((a, b)), .. }
                if *offset == chunk as u64 && *a == imu(0).t_ns && *b == imu(9).t_ns),
            "{err}"
        );
    }

    /// A recording of `n` IMU samples in many small chunks; its bytes and its chunks' offsets.
    fn chunked(p: &Path, n: u64) -> (Vec<u8>, Vec<usize>) {
        let opts = WriterOptions { chunk_bytes: 2000, ..Default::default() };
        let mut w = Writer::create(p, opts).unwrap();
        for i in 0..n {
            w.write("/imu", imu(i).t_ns, &imu(i)).unwrap();
        }
        w.finish().unwrap();
        let bytes = std::fs::read(p).unwrap();
        let mut chunks = Vec::new();
        let mut at = 8;
        while bytes[at] != 0x0F {
            if bytes[at] == 0x06 {
                chunks.push(at);
            }
            at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        }
        (bytes, chunks)
    }

    /// Reads `p` through: the samples' indices in `imu(i)` terms and the errors.
    fn read_through(p: &Path) -> (Vec<u64>, Vec<RecordingError>) {
        let r = Reader::open(p).unwrap();
        let (mut got, mut errs) = (Vec::new(), Vec::new());
        for m in r.messages().unwrap() {
            match m {
                Ok(m) => got.push(m.decode::<pb::ImuSample>(r.path()).unwrap().seq),
                Err(e) => errs.push(e),
            }
        }
        (got, errs)
    }

    /// The samples a chunk at `at` holds, by its header's time span.
    fn samples_of(bytes: &[u8], at: usize) -> std::ops::RangeInclusive<u64> {
        let t = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
        let seq = |t_ns: u64| (t_ns - 1_000_000_000) / 20_000_000;
        seq(t(at + 9))..=seq(t(at + 17))
    }

    #[test]
    fn a_flipped_bit_in_a_chunk_loses_that_chunk_only_and_names_its_span() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let (mut bytes, chunks) = chunked(&p, 3000);
        assert!(chunks.len() > 10, "{} chunks", chunks.len());
        let bad = chunks[chunks.len() / 2];
        let lost = samples_of(&bytes, bad);
        // A bit in the compressed data, well inside the chunk.
        let mid = bad + (chunks[chunks.len() / 2 + 1] - bad) / 2;
        bytes[mid] ^= 0x10;
        std::fs::write(&p, &bytes).unwrap();
        let (got, errs) = read_through(&p);
        let want: Vec<u64> = (0..3000).filter(|i| !lost.contains(i)).collect();
        assert_eq!(got, want);
        assert_eq!(errs.len(), 1, "{errs:?}");
        let t = |i: u64| imu(i).t_ns;
        assert!(
            matches!(&errs[0], RecordingError::Damaged { offset, what: "chunk", span_ns: Some(s), .. }
                if *offset == bad as u64 && *s == (t(*lost.start()), t(*lost.end()))),
            "{}",
            errs[0]
        );
        let text = errs[0].to_string();
        assert!(text.contains("a.mcap") && text.contains("skipped"), "{text}");
    }

    #[test]
    fn a_damaged_record_length_is_passed_by_the_chunk_index_or_by_a_scan() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let (bytes, chunks) = chunked(&p, 3000);
        let k = chunks.len() / 3;
        let lost = samples_of(&bytes, chunks[k]);
        let mut damaged = bytes.clone();
        // The chunk's own length: 1 TiB, past the end of the file.
        damaged[chunks[k] + 1..chunks[k] + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
        // A finished file: the summary's chunk index says where the next chunk starts.
        std::fs::write(&p, &damaged).unwrap();
        let (got, errs) = read_through(&p);
        let want: Vec<u64> = (0..3000).filter(|i| !lost.contains(i)).collect();
        assert_eq!(got, want);
        assert!(matches!(&errs[..], [RecordingError::Damaged { what: "record", .. }]), "{errs:?}");
        // A crashed file (no summary, cut inside the chunk after the last whole one): a scan
        // finds the next chunk, and the cut is where it ends.
        let cut = chunks[chunks.len() - 1] + 40;
        std::fs::write(&p, &damaged[..cut]).unwrap();
        let (got, errs) = read_through(&p);
        let last = samples_of(&bytes, chunks[chunks.len() - 1]);
        let want: Vec<u64> = (0..*last.start()).filter(|i| !lost.contains(i)).collect();
        assert_eq!(got, want);
        assert!(
            matches!(&errs[..], [RecordingError::Damaged { .. }, RecordingError::Truncated { .. }]),
            "{errs:?}"
        );
    }

    #[test]
    fn huge_declared_message_length_inside_a_chunk_fails_without_allocating() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        {
            // Uncompressed chunks, so the message records inside can be patched.
            let f = File::create(&p).unwrap();
            let mut w =
                mcap::WriteOptions::new().compression(None).create(BufWriter::new(f)).unwrap();
            let sid =
                w.add_schema("piggyback.v1.ImuSample", "protobuf", FILE_DESCRIPTOR_SET).unwrap();
            let cid = w.add_channel(sid, "/imu", "protobuf", &BTreeMap::new()).unwrap();
            let data = prost::Message::encode_to_vec(&imu(0));
            for t in 0..10 {
                let h = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: 0,
                    log_time: t,
                    publish_time: t,
                };
                w.write_to_known_channel(&h, &data).unwrap();
            }
            w.finish().unwrap();
        }
        let mut bytes = std::fs::read(&p).unwrap();
        let chunk = find_record(&bytes, 0x06);
        // Records start after opcode+length (9), times (16), size (8), crc (4), the empty
        // compression string (4) and the records length (8); walk to the first message (0x05).
        let mut msg = chunk + 49;
        while bytes[msg] != 0x05 {
            msg += 9 + u64::from_le_bytes(bytes[msg + 1..msg + 9].try_into().unwrap()) as usize;
        }
        bytes[msg + 1..msg + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let r = Reader::open(&p).unwrap();
        let errs: Vec<_> = r.messages().unwrap().filter_map(Result::err).collect();
        assert_eq!(errs.len(), 1);
        assert!(errs[0].to_string().contains("a.mcap"), "{}", errs[0]);
    }

    #[test]
    fn not_mcap() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.mcap");
        std::fs::write(&p, b"t,ax,ay,az\n").unwrap();
        let err = Reader::open(&p).err().unwrap();
        assert!(err.to_string().contains("not an MCAP"), "{err}");
    }

    /// Found by `fuzz/` (target `mcap_input`): a string length of 4 GiB inside a small record
    /// made the parser reserve 4 GiB. Every such field is checked against its record first: a
    /// chunk header's compression, a channel's topic and its metadata map, a metadata record's
    /// name, a summary's chunk index — each an error or a skipped record, never an allocation.
    #[test]
    fn a_huge_string_length_inside_a_record_is_damage_not_an_allocation() {
        fn record(op: u8, body: &[u8]) -> Vec<u8> {
            let mut r = vec![op];
            r.extend_from_slice(&(body.len() as u64).to_le_bytes());
            r.extend_from_slice(body);
            r
        }
        let huge = u32::MAX.to_le_bytes();
        // a chunk header: three u64 and a crc, then the compression string's length
        let mut chunk = vec![0u8; 28];
        chunk[24..28].copy_from_slice(&1u32.to_le_bytes());
        chunk.extend_from_slice(&huge);
        chunk.extend_from_slice(&[0u8; 16]);
        // a channel: id, schema id, then the topic's length
        let mut channel = vec![1, 0, 0, 0];
        channel.extend_from_slice(&huge);
        // a metadata record: the name's length
        let metadata = huge.to_vec();
        let dir = tempfile::tempdir().unwrap();
        for (name, rec) in [
            ("chunk", record(0x06, &chunk)),
            ("channel", record(0x04, &channel)),
            ("metadata", record(0x0C, &metadata)),
        ] {
            let p = dir.path().join(format!("{name}.mcap"));
            // twice, so that a scan for the next chunk meets the second after the first
            let bytes = [mcap::MAGIC, &rec, &rec[..], &[0xA5; 64][..]].concat();
            std::fs::write(&p, &bytes).unwrap();
            let r = Reader::open(&p).unwrap();
            let all: Vec<_> = r.messages().unwrap().collect();
            assert!(all.iter().all(Result::is_err), "{name}: {all:?}");
            assert!(r.metadata().unwrap().is_empty(), "{name}");
            assert!(r.topic_counts().is_none(), "{name}");
            // the guard, not the parser, said no (with overcommit, an unguarded 4 GiB reserve
            // may well succeed and fail later, so the kind of error is what tells)
            let guarded = |e: &mcap::McapError| matches!(e, mcap::McapError::RecordTooLarge { len, .. } if *len == u64::from(u32::MAX));
            assert!(guarded(&parse_bounded(rec[0], &rec[9..]).unwrap_err()), "{name}");
            if name != "metadata" {
                assert!(
                    matches!(&all[0], Err(RecordingError::Damaged { source, .. }) if guarded(source)),
                    "{name}: {all:?}"
                );
            }
        }
        // a finished file whose summary holds a chunk index with a 4 GiB map length: the
        // summary is not read (no counts), the messages still are
        let p = dir.path().join("summary.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for i in 0..10 {
            w.write("/imu", imu(i).t_ns, &imu(i)).unwrap();
        }
        w.finish().unwrap();
        let mut bytes = std::fs::read(&p).unwrap();
        let index = (0..bytes.len() - 9).rev().find(|&o| {
            bytes[o] == 0x08
                && u64::from_le_bytes(bytes[o + 1..o + 9].try_into().unwrap()) < 200
                && o + 9 + 32 + 4 < bytes.len()
        });
        let index = index.expect("a chunk index in the summary");
        // past the four u64, the message index offsets map's byte length: 4 GiB
        bytes[index + 9 + 32..index + 9 + 36].copy_from_slice(&huge);
        std::fs::write(&p, &bytes).unwrap();
        let r = Reader::open(&p).unwrap();
        assert!(r.topic_counts().is_none());
        assert_eq!(r.messages().unwrap().filter(Result::is_ok).count(), 10);
        // found by the fuzzer too: a footer record shorter than its fields, where a footer
        // belongs (the end of the file, before the magic)
        let mut short = [mcap::MAGIC, &record(0x02, &[0u8; 7])].concat();
        short.extend_from_slice(&[0u8; 20 - 7]);
        short.extend_from_slice(mcap::MAGIC);
        let footer = short.len() - mcap::MAGIC.len() - 9 - 20;
        short[footer] = 0x02;
        short[footer + 1..footer + 9].copy_from_slice(&7u64.to_le_bytes());
        std::fs::write(&p, &short).unwrap();
        let r = Reader::open(&p).unwrap();
        assert!(r.topic_counts().is_none());
        let _ = r.messages().unwrap().count();
    }

    /// Messages outside any chunk (a writer with chunks off) are read as they are.
    #[test]
    fn messages_outside_chunks_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("flat.mcap");
        {
            let f = File::create(&p).unwrap();
            let mut w =
                mcap::WriteOptions::new().use_chunks(false).create(BufWriter::new(f)).unwrap();
            let sid =
                w.add_schema("piggyback.v1.ImuSample", "protobuf", FILE_DESCRIPTOR_SET).unwrap();
            let cid = w.add_channel(sid, "/imu", "protobuf", &BTreeMap::new()).unwrap();
            for i in 0..5 {
                let h = mcap::records::MessageHeader {
                    channel_id: cid,
                    sequence: i as u32,
                    log_time: imu(i).t_ns,
                    publish_time: imu(i).t_ns,
                };
                w.write_to_known_channel(&h, &prost::Message::encode_to_vec(&imu(i))).unwrap();
            }
            w.finish().unwrap();
        }
        let r = Reader::open(&p).unwrap();
        let got: Vec<pb::ImuSample> =
            r.messages().unwrap().map(|m| m.unwrap().decode(r.path()).unwrap()).collect();
        assert_eq!(got, (0..5).map(imu).collect::<Vec<_>>());
    }
}
