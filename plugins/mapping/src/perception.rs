//! Perception interfaces: what names the items of a capture ([`Namer`]) and what measures its
//! metric depth ([`DepthProvider`]), with the providers that need no network — the names and
//! depth a recording carries ([`RecordedNames`], [`RecordedDepth`]: the simulator writes both;
//! a phone with a depth sensor would write depth).
//!
//! The interfaces are shaped for the real providers (Depth Anything V2 on a worker thread, a
//! multimodal LLM behind an HTTP API, both slow and fallible):
//!
//! * **asynchronous**: [`Namer::submit`] queues a batch and returns at once; answers come out of
//!   [`Namer::poll`], which the stage calls on every event and tick, in any order;
//! * **batched**: `submit` takes a slice, so a provider may send several captures in one request;
//! * **fallible per capture**: each [`Answer`] carries its own `Result`; a failed capture does not
//!   fail the others, and the stage maps what it has;
//! * **with provenance**: each answer says which provider (and model) produced it
//!   ([`Provenance`]), and the map says it per item.
//!
//! Providers that read recorded side channels get them through [`Namer::recorded`] /
//! [`DepthProvider::recorded`] (the stage forwards the streams it reads).

use std::collections::VecDeque;

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use prost::Message;

use crate::geometry::{DepthMap, Intrinsics};

/// One capture handed to the providers.
#[derive(Debug, Clone, Copy)]
pub struct CaptureInput<'a> {
    pub capture: &'a pb::Capture,
    /// The encoded image, when the host has it in memory; `None`: providers that look at
    /// pixels read the stored picture (`capture.image`).
    pub image: Option<&'a [u8]>,
    /// The frames' pinhole intrinsics, when known (camera_info or the config).
    pub frame: Option<Intrinsics>,
}

/// Who produced an answer.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Provenance {
    /// `recorded`, `depth-anything-v2`, `openai-chat`, …
    pub provider: String,
    /// The model or the recorded topic.
    pub detail: String,
}

impl Provenance {
    /// `provider` or `provider:detail`.
    pub fn label(&self) -> String {
        if self.detail.is_empty() {
            self.provider.clone()
        } else {
            format!("{}:{}", self.provider, self.detail)
        }
    }
}

/// An item named in a capture, with its pixel box in the frame when the provider gives one.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedItem {
    pub name: String,
    /// `[x_min, y_min, x_max, y_max]`, frame pixels.
    pub bbox: Option<[u32; 4]>,
}

/// Why a provider could not answer for a capture.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PerceptionError {
    #[error("capture {capture}: {what}")]
    Missing { capture: u64, what: String },
    #[error("capture {capture}: {what}")]
    Invalid { capture: u64, what: String },
}

/// One provider's answer for one capture.
#[derive(Debug, Clone)]
pub struct Answer<T> {
    pub capture: u64,
    pub result: Result<T, PerceptionError>,
    pub provenance: Provenance,
}

/// Names the items of captures.
pub trait Namer: Send {
    /// Short name, for logs and the map's `name_source`.
    fn source(&self) -> String;
    /// Queues captures; never blocks.
    fn submit(&mut self, batch: &[CaptureInput<'_>]);
    /// Answers ready now.
    fn poll(&mut self) -> Vec<Answer<Vec<NamedItem>>>;
    /// The recorded streams this provider reads.
    fn streams(&self) -> Vec<&'static Stream> {
        Vec::new()
    }
    /// A message of one of [`Namer::streams`].
    fn recorded(&mut self, _stream: &'static Stream, _data: &[u8]) {}
    /// Captures submitted and not answered yet (the stage waits for them at a run's end).
    fn pending(&self) -> usize {
        0
    }
    /// What keeps answers from coming now (a server down, being retried), for the stage's
    /// status; `None` when nothing does.
    fn trouble(&self) -> Option<String> {
        None
    }
}

/// Measures the metric depth of captures.
pub trait DepthProvider: Send {
    /// Short name, for logs and the map's `depth_source`.
    fn source(&self) -> String;
    /// Queues captures; never blocks.
    fn submit(&mut self, batch: &[CaptureInput<'_>]);
    /// Answers ready now.
    fn poll(&mut self) -> Vec<Answer<DepthMap>>;
    /// The recorded streams this provider reads.
    fn streams(&self) -> Vec<&'static Stream> {
        Vec::new()
    }
    /// A message of one of [`DepthProvider::streams`].
    fn recorded(&mut self, _stream: &'static Stream, _data: &[u8]) {}
    /// Captures submitted and not answered yet (the stage waits for them at a run's end).
    fn pending(&self) -> usize {
        0
    }
}

/// Recorded messages keyed by frame time, and captures waiting for theirs: a recorded side
/// channel is written with its frame, so it is in before the capture is; a capture whose frame
/// has none is answered with an error once messages `horizon_ns` newer than its frame arrived
/// (or at once, when the recorded message was already dropped from the buffer).
struct Matcher<T> {
    held: VecDeque<(u64, Result<T, String>)>,
    waiting: VecDeque<u64>,
    ready: Vec<(u64, Result<T, String>)>,
    newest: u64,
    /// Messages older than this are not wanted any more (captures come in time order).
    wanted_from: u64,
    /// Capture id by frame time, for the captures waiting or answered.
    ids: Vec<(u64, u64)>,
    /// How far (frame time) past a capture the held messages may go before it is answered
    /// "no recorded message": [`HORIZON_NS`] for a source's side channel, which comes with
    /// its frame; none for a live run's perceived answers, which come when the provider
    /// answered (seconds to minutes later, in any order).
    horizon_ns: u64,
}

/// Messages kept at most (at 10 Hz frames, 3.4 min: the recorded side channels run ahead of
/// the captures, which wait for the odometry, when a recording plays faster than real time).
const HELD: usize = 2048;
/// A capture waits this long (frame time) for a recorded message.
const HORIZON_NS: u64 = 2_000_000_000;

impl<T: Clone> Matcher<T> {
    fn new() -> Self {
        Self {
            held: VecDeque::new(),
            waiting: VecDeque::new(),
            ready: Vec::new(),
            newest: 0,
            wanted_from: 0,
            ids: Vec::new(),
            horizon_ns: HORIZON_NS,
        }
    }

    /// The messages are a live run's perceived answers: a capture waits for its own.
    fn unlimited(&mut self) {
        self.horizon_ns = u64::MAX / 4;
    }

    fn hold(&mut self, frame_t: u64, v: Result<T, String>) {
        if self.held.len() >= HELD {
            self.held.pop_front();
        }
        self.newest = self.newest.max(frame_t);
        self.held.push_back((frame_t, v));
        let newest = self.newest;
        let mut still = VecDeque::new();
        while let Some(c) = self.waiting.pop_front() {
            if let Some((_, v)) = self.held.iter().find(|(t, _)| *t == c) {
                self.ready.push((c, v.clone()));
            } else if newest > c.saturating_add(self.horizon_ns) {
                self.ready.push((c, Err("no recorded message for its frame".into())));
            } else {
                still.push_back(c);
            }
        }
        self.waiting = still;
    }

    fn want(&mut self, frame_t: u64) {
        self.wanted_from = self.wanted_from.max(frame_t.saturating_sub(HORIZON_NS));
        while self.held.front().is_some_and(|(t, _)| *t < self.wanted_from) {
            self.held.pop_front();
        }
        let unlimited = self.horizon_ns > HORIZON_NS;
        if let Some((_, v)) = self.held.iter().find(|(t, _)| *t == frame_t) {
            self.ready.push((frame_t, v.clone()));
        } else if !unlimited
            && (self.held.front().is_some_and(|(t, _)| *t > frame_t)
                || self.newest > frame_t + HORIZON_NS)
        {
            self.ready.push((frame_t, Err("no recorded message for its frame".into())));
        } else {
            self.waiting.push_back(frame_t);
        }
    }
}

impl<T: Clone> Matcher<T> {
    fn submit(&mut self, batch: &[CaptureInput<'_>]) {
        for c in batch {
            self.ids.push((c.capture.frame_t_ns, c.capture.id));
            self.want(c.capture.frame_t_ns);
        }
    }

    /// The answers ready, each for its capture.
    fn answers(&mut self, what: &str, provenance: &Provenance) -> Vec<Answer<T>> {
        let ready: Vec<_> = self.ready.drain(..).collect();
        ready
            .into_iter()
            .map(|(frame_t, r)| {
                let capture =
                    self.ids.iter().find(|(f, _)| *f == frame_t).map_or(frame_t, |(_, c)| *c);
                self.ids.retain(|(f, _)| *f != frame_t);
                Answer {
                    capture,
                    result: r.map_err(|e| PerceptionError::Missing {
                        capture,
                        what: format!("{what}: {e}"),
                    }),
                    provenance: provenance.clone(),
                }
            })
            .collect()
    }
}

/// Names and pixel boxes from the recording: its `products_seen` stream (the simulator's
/// visible products; [`RecordedNames::default`]), or what a live run's namer returned
/// (`perceived_products`; [`RecordedNames::perceived`]).
pub struct RecordedNames {
    m: Matcher<Vec<NamedItem>>,
    stream: &'static Stream,
    /// Who named them, when the messages say (the perception stage's answers do).
    source: Option<String>,
}

impl Default for RecordedNames {
    fn default() -> Self {
        Self { m: Matcher::new(), stream: &names::PRODUCTS_SEEN, source: None }
    }
}

impl RecordedNames {
    /// From a live run's `perceived_products`: recorded when the namer answered (seconds to
    /// minutes after the frame, in any order), so a capture waits for its own.
    pub fn perceived() -> Self {
        let mut m = Matcher::new();
        m.unlimited();
        Self { m, stream: &names::PERCEIVED_PRODUCTS, source: None }
    }
}

impl Namer for RecordedNames {
    fn source(&self) -> String {
        "recorded".into()
    }

    fn submit(&mut self, batch: &[CaptureInput<'_>]) {
        self.m.submit(batch);
    }

    fn poll(&mut self) -> Vec<Answer<Vec<NamedItem>>> {
        let p = provenance(&self.source, self.stream);
        self.m.answers("names", &p)
    }

    fn streams(&self) -> Vec<&'static Stream> {
        vec![self.stream]
    }

    fn recorded(&mut self, stream: &'static Stream, data: &[u8]) {
        if stream.name != self.stream.name {
            return;
        }
        let Ok(v) = pb::VisibleProducts::decode(data) else {
            tracing::warn!("mapping: a {} message did not decode; skipped", stream.name);
            return;
        };
        if !v.source.is_empty() {
            self.source = Some(v.source.clone());
        }
        if !v.error.is_empty() {
            // the namer's answer for this capture was an error
            self.m.hold(v.t_ns, Err(v.error));
            return;
        }
        // a box of no area: a name without one (a captioner that gives none)
        let items = v
            .products
            .into_iter()
            .map(|p| {
                let boxed = p.x_max > p.x_min && p.y_max > p.y_min;
                NamedItem {
                    name: p.name,
                    bbox: boxed.then_some([p.x_min, p.y_min, p.x_max, p.y_max]),
                }
            })
            .collect();
        self.m.hold(v.t_ns, Ok(items));
    }
}

/// Metric depth from the recording: its `depth` stream ([`RecordedDepth::default`]), or what a
/// live run's depth model returned (`perceived_depth`; [`RecordedDepth::perceived`]).
pub struct RecordedDepth {
    m: Matcher<std::sync::Arc<DepthMap>>,
    stream: &'static Stream,
    /// Who measured it, when the messages say.
    source: Option<String>,
}

/// Who produced recorded answers: what the messages say (the perception stage's provider),
/// else the recording's topic.
fn provenance(source: &Option<String>, stream: &Stream) -> Provenance {
    match source {
        Some(s) => Provenance { provider: s.clone(), detail: String::new() },
        None => Provenance { provider: "recorded".into(), detail: stream.mcap.into() },
    }
}

impl Default for RecordedDepth {
    fn default() -> Self {
        Self { m: Matcher::new(), stream: &names::DEPTH, source: None }
    }
}

impl RecordedDepth {
    /// From a live run's `perceived_depth` (see [`RecordedNames::perceived`]).
    pub fn perceived() -> Self {
        let mut m = Matcher::new();
        m.unlimited();
        Self { m, stream: &names::PERCEIVED_DEPTH, source: None }
    }
}

impl DepthProvider for RecordedDepth {
    fn source(&self) -> String {
        "recorded".into()
    }

    fn submit(&mut self, batch: &[CaptureInput<'_>]) {
        self.m.submit(batch);
    }

    fn poll(&mut self) -> Vec<Answer<DepthMap>> {
        let p = provenance(&self.source, self.stream);
        self.m
            .answers("depth", &p)
            .into_iter()
            .map(|a| Answer {
                capture: a.capture,
                result: a.result.map(|d| (*d).clone()),
                provenance: a.provenance,
            })
            .collect()
    }

    fn streams(&self) -> Vec<&'static Stream> {
        vec![self.stream]
    }

    fn recorded(&mut self, stream: &'static Stream, data: &[u8]) {
        if stream.name != self.stream.name {
            return;
        }
        let Ok(d) = pb::DepthImage::decode(data) else {
            tracing::warn!("mapping: a {} message did not decode; skipped", stream.name);
            return;
        };
        if !d.source.is_empty() {
            self.source = Some(d.source.clone());
        }
        if !d.error.is_empty() {
            self.m.hold(d.t_ns, Err(d.error));
            return;
        }
        match depth_map(&d) {
            Ok(m) => self.m.hold(d.t_ns, Ok(std::sync::Arc::new(m))),
            Err(e) => tracing::warn!(frame_ns = d.t_ns, "mapping: recorded depth skipped: {e}"),
        }
    }
}

/// A [`DepthMap`] as a `DepthImage` of the frame at `t_ns` (the inverse of [`depth_map`]).
pub fn depth_image(t_ns: u64, d: &DepthMap) -> pb::DepthImage {
    let i = &d.intrinsics;
    pb::DepthImage {
        t_ns,
        frame_seq: 0,
        width: i.width,
        height: i.height,
        depth_m_f32le: d.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        fx: i.fx,
        fy: i.fy,
        cx: i.cx,
        cy: i.cy,
        ..Default::default()
    }
}

/// A depth model's failure for the frame at `t_ns`, as its `DepthImage` answer.
pub fn depth_error(t_ns: u64, error: &str) -> pb::DepthImage {
    pb::DepthImage { t_ns, error: error.to_string(), ..Default::default() }
}

/// A namer's failure for the frame at `t_ns`, as its `VisibleProducts` answer.
pub fn products_error(t_ns: u64, error: &str) -> pb::VisibleProducts {
    pb::VisibleProducts { t_ns, error: error.to_string(), ..Default::default() }
}

/// Names (with their boxes; none: a box of no area) as a `VisibleProducts` of the frame at
/// `t_ns` (what [`RecordedNames`] reads back).
pub fn visible_products(t_ns: u64, items: &[NamedItem]) -> pb::VisibleProducts {
    pb::VisibleProducts {
        t_ns,
        frame_seq: 0,
        products: items
            .iter()
            .map(|n| {
                let [x_min, y_min, x_max, y_max] = n.bbox.unwrap_or([0; 4]);
                pb::ProductBox { name: n.name.clone(), x_min, y_min, x_max, y_max, distance_m: 0.0 }
            })
            .collect(),
        ..Default::default()
    }
}

/// A recorded `DepthImage` as a [`DepthMap`].
pub fn depth_map(d: &pb::DepthImage) -> Result<DepthMap, crate::geometry::GeometryError> {
    let intrinsics =
        Intrinsics { width: d.width, height: d.height, fx: d.fx, fy: d.fy, cx: d.cx, cy: d.cy };
    intrinsics.validate()?;
    let data = d
        .depth_m_f32le
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    DepthMap::new(intrinsics, data)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn capture(id: u64, frame_t: u64) -> pb::Capture {
        pb::Capture { id, frame_t_ns: frame_t, ..Default::default() }
    }

    fn products(t: u64, name: &str) -> Vec<u8> {
        pb::VisibleProducts {
            t_ns: t,
            frame_seq: 0,
            products: vec![pb::ProductBox {
                name: name.into(),
                x_min: 1,
                y_min: 2,
                x_max: 3,
                y_max: 4,
                distance_m: 1.0,
            }],
            ..Default::default()
        }
        .encode_to_vec()
    }

    #[test]
    fn recorded_names_answer_each_capture_from_its_frame() {
        let mut n = RecordedNames::default();
        n.recorded(&names::PRODUCTS_SEEN, &products(100, "oat milk"));
        n.recorded(&names::PRODUCTS_SEEN, &products(200, "rice"));
        let c = capture(7, 200);
        n.submit(&[CaptureInput { capture: &c, image: None, frame: None }]);
        let a = n.poll();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].capture, 7);
        let items = a[0].result.as_ref().unwrap();
        assert_eq!(items[0].name, "rice");
        assert_eq!(items[0].bbox, Some([1, 2, 3, 4]));
        assert_eq!(a[0].provenance.label(), "recorded:/camera/products");
    }

    #[test]
    fn a_capture_waits_for_its_message_then_errors_past_the_horizon() {
        let mut n = RecordedNames::default();
        let (early, never) = (capture(1, 1_000), capture(2, 5_000));
        n.recorded(&names::PRODUCTS_SEEN, &products(10, "a"));
        n.submit(&[
            CaptureInput { capture: &early, image: None, frame: None },
            CaptureInput { capture: &never, image: None, frame: None },
        ]);
        assert!(n.poll().is_empty());
        n.recorded(&names::PRODUCTS_SEEN, &products(1_000, "b"));
        let a = n.poll();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].capture, 1);
        n.recorded(&names::PRODUCTS_SEEN, &products(5_000 + HORIZON_NS + 1, "c"));
        let a = n.poll();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].capture, 2);
        let e = a[0].result.as_ref().unwrap_err().to_string();
        assert!(e.contains("capture 2") && e.contains("no recorded message"), "{e}");
    }
}
