//! MCAP recordings in the project's own schemas.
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
//! index and what is wrong in every error.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mcap::read::Options as ReadOptions;

use crate::FILE_DESCRIPTOR_SET;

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
        meta.insert("format_version".to_string(), crate::RECORDING_FORMAT_VERSION.to_string());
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
    /// `foxglove.SceneUpdate` (a labelled sphere per item); a `capture` as the
    /// `foxglove.CompressedImage` of its frame when the frame was written or held
    /// ([`Writer::write_frame`], [`Writer::hold_frame`]); a run's start also as the `map → odom`
    /// transform (identity: the run's odom origin is the dock, the map's origin).
    pub fn write_stream(
        &mut self,
        stream: &crate::names::Stream,
        t_ns: u64,
        sequence: u32,
        data: &[u8],
    ) -> Result<(), RecordingError> {
        use crate::names::{self, foxglove as fx};
        use crate::{mirror, pb};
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
        } else if name == names::MAP.name {
            if let Ok(m) = pb::ObjectMap::decode(data) {
                self.write_foxglove(fx::MAP, t_ns, &mirror::scene_update(&m, t_ns))?;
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
    pub fn write_frame(&mut self, f: &crate::pb::Frame) -> Result<(), RecordingError> {
        use crate::names::{self, foxglove as fx};
        self.write(names::FRAME.mcap, f.t_ns, f)?;
        let format = crate::mirror::image_format(f.encoding());
        // one copy of the picture, shared by its mirrors and the held frame
        let data = prost::bytes::Bytes::from(f.data.clone());
        let img = crate::mirror::compressed_image(
            f.t_ns,
            crate::mirror::CAMERA_FRAME,
            format,
            data.clone(),
        );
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
    pub fn write_camera_info(&mut self, ci: &crate::pb::CameraInfo) -> Result<(), RecordingError> {
        use crate::names::{self, foxglove as fx};
        self.write(names::CAMERA_INFO.mcap, ci.t_ns, ci)?;
        self.write_foxglove(fx::CAMERA_CALIBRATION, ci.t_ns, &crate::mirror::camera_calibration(ci))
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

    /// Every message in file order. After an error the iterator ends.
    pub fn messages(&self) -> Result<Messages<'_>, RecordingError> {
        let reader = mcap::sans_io::LinearReader::new_with_options(
            mcap::sans_io::LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_record_length_limit(MAX_RECORD_BYTES),
        );
        Ok(Messages {
            path: &self.path,
            map: &self.map,
            pos: 0,
            reader,
            index: 0,
            done: false,
            schemas: HashMap::new(),
            channels: HashMap::new(),
        })
    }

    /// The metadata records (name → key → value), read linearly so a crashed file works too.
    pub fn metadata(&self) -> Result<BTreeMap<String, BTreeMap<String, String>>, RecordingError> {
        let reader = mcap::read::LinearReader::new_with_options(
            &self.map,
            ReadOptions::IgnoreEndMagic.into(),
        )
        .map_err(|source| RecordingError::NotMcap { path: self.path.clone(), source })?;
        let mut out = BTreeMap::new();
        for rec in reader {
            match rec {
                Ok(mcap::records::Record::Metadata(m)) => {
                    out.insert(m.name, m.metadata);
                }
                Ok(_) => {}
                // Metadata before the damage is still good.
                Err(_) => break,
            }
        }
        Ok(out)
    }
}

/// The largest record (or decompressed chunk) a reader accepts: far above any frame, trajectory
/// or map we write, far below an allocation that could hurt the machine.
pub const MAX_RECORD_BYTES: usize = 64 << 20;

/// Topic, schema name and message encoding of a channel.
type ChannelNames = (Arc<str>, Arc<str>, Arc<str>);

/// Iterator over a recording's messages; see [`Reader::messages`].
///
/// It drives mcap's sans-I/O linear reader from the mapped file with a record length limit
/// ([`MAX_RECORD_BYTES`]) that also bounds every record inside a chunk and every chunk's
/// declared decompressed size, so a corrupt length field is an error, never an allocation.
pub struct Messages<'a> {
    path: &'a Path,
    map: &'a [u8],
    pos: usize,
    reader: mcap::sans_io::LinearReader,
    index: u64,
    done: bool,
    schemas: HashMap<u16, Arc<str>>,
    channels: HashMap<u16, ChannelNames>,
}

impl Messages<'_> {
    fn fail(&mut self, source: mcap::McapError) -> Option<Result<RecordedMessage, RecordingError>> {
        self.done = true;
        Some(Err(RecordingError::Truncated {
            path: self.path.to_path_buf(),
            messages: self.index,
            source,
        }))
    }
}

impl Iterator for Messages<'_> {
    type Item = Result<RecordedMessage, RecordingError>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::records::Record;
        use mcap::sans_io::LinearReadEvent;
        if self.done {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return None;
                }
                Some(Err(e)) => return self.fail(e),
                Some(Ok(ev)) => ev,
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(self.map.len() - self.pos);
                    self.reader.insert(n).copy_from_slice(&self.map[self.pos..self.pos + n]);
                    self.reader.notify_read(n);
                    self.pos += n;
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => return self.fail(e),
            };
            match record {
                Record::Schema { header, .. } => {
                    self.schemas.insert(header.id, Arc::from(header.name.as_str()));
                }
                Record::Channel(c) => {
                    let schema =
                        self.schemas.get(&c.schema_id).cloned().unwrap_or_else(|| Arc::from(""));
                    self.channels.insert(
                        c.id,
                        (
                            Arc::from(c.topic.as_str()),
                            schema,
                            Arc::from(c.message_encoding.as_str()),
                        ),
                    );
                }
                Record::Message { header, data } => {
                    let Some((topic, schema, encoding)) =
                        self.channels.get(&header.channel_id).cloned()
                    else {
                        return self.fail(mcap::McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        ));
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
                    return Some(Ok(msg));
                }
                // The summary section follows: nothing more to stream.
                Record::DataEnd(_) | Record::Footer(_) => {
                    self.done = true;
                    return None;
                }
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

/// Recording queries: every message on `topic`, decoded as `M`, in file order. A recording that
/// ends early gives the messages before the damage.
pub fn read_topic<M: prost::Message + prost::Name + Default>(
    path: impl AsRef<Path>,
    topic: &str,
) -> Result<Vec<M>, RecordingError> {
    let r = Reader::open(path)?;
    let mut out = Vec::new();
    for m in r.messages()? {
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
pub fn read_truth(path: impl AsRef<Path>) -> Result<Vec<crate::geometry::Pose>, RecordingError> {
    let r = Reader::open(path)?;
    let mut out = Vec::new();
    for m in r.messages()? {
        let m = m?;
        if *m.topic == *crate::names::TRUTH_ROBOT_POSE.mcap {
            let p: crate::pb::Pose2D = m.decode(r.path())?;
            out.push(crate::geometry::Pose::from(&p));
        }
    }
    out.sort_by_key(|p| p.t_ns);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pb;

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
            w.write(crate::names::TRUTH_ROBOT_POSE.mcap, t, &pose).unwrap();
            w.write(crate::names::IMU.mcap, t, &imu(t)).unwrap();
        }
        w.finish().unwrap();
        let truth = read_truth(&p).unwrap();
        assert_eq!(truth.iter().map(|p| p.t_ns).collect::<Vec<_>>(), [10, 20, 30]);
        assert_eq!(truth[1], crate::geometry::Pose { t_ns: 20, x: 2.0, y: -2.0, yaw: 0.2 });
        let q = dir.path().join("none.mcap");
        let mut w = Writer::create(&q, WriterOptions::default()).unwrap();
        w.write(crate::names::IMU.mcap, 1, &imu(1)).unwrap();
        w.finish().unwrap();
        assert!(read_truth(&q).unwrap().is_empty());
        assert!(read_truth(dir.path().join("missing.mcap")).is_err());
    }

    /// A capture gets its frame's picture on `/foxglove/capture` whether the frame was written
    /// before it or (live, read off the bus later) after it; a map becomes a scene.
    #[test]
    fn captures_and_maps_get_their_foxglove_mirrors() {
        use crate::names::{self, foxglove as fx};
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
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.mcap");
        let mut w = Writer::create(&p, WriterOptions::default()).unwrap();
        for i in 0..1000 {
            w.write(crate::names::IMU.mcap, imu(i).t_ns, &imu(i)).unwrap();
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
        assert_eq!(meta["piggyback"]["format_version"], crate::RECORDING_FORMAT_VERSION);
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
    fn huge_declared_chunk_size_is_harmless() {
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
        // The reader decompresses in bounded pieces and never sizes a buffer from the header:
        // the lie costs nothing (an allocation of 64 GiB would abort this test).
        let ok = r.messages().unwrap().filter(Result::is_ok).count();
        assert_eq!(ok, 10);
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
}
