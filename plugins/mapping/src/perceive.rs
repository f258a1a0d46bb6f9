//! The perception stage (`kind = "perception"`): the providers that look at a capture's picture —
//! a multimodal LLM naming its items ([`crate::captioner`]) and Depth Anything V2 measuring its
//! metric depth ([`crate::depth_anything`]) — as a stage of their own on the bus, before the
//! mapping stage.
//!
//! Requests and answers are messages keyed by the capture: for each `Capture` it hears, the
//! stage asks its providers (who work on several at once, on their threads or a server), and
//! publishes each capture's answers on `perceived_products` and `perceived_depth`, stamped with
//! the capture's frame time, **under the order key of the capture** ([`Outputs::publish_keyed`])
//! and in capture order. While answers are out it holds its watermark below the oldest
//! ([`Stage::hold_ns`], `piggyback_sdk::schedule::held`), so the mapping stage (`names` /
//! `depth = "perceived"`) takes each capture's answers exactly where the capture was, live and
//! replayed alike: what it maps never depends on how fast a model or a server answered, and
//! it never waits on a clock. A provider's failure for one capture is an answer too (its
//! `error` field), so the mapping stage knows the capture will not be placed.
//!
//! **An outage** (a server down, retried with back-off) would hold every consumer. When no
//! answer has come for `answer_wait_s` while answers are out, the stage lets its watermark go:
//! those captures' answers are published when they come, under the key of that moment, and the
//! mapping stage places them by a new map (its late-answer rule). That is the one wall-clock
//! rule here, and it only bounds an outage. At its stop the stage waits for the answers still
//! out, by the same rule.
//!
//! The recording keeps every answer (`/mapping/products`, `/mapping/depth`): a replay with the
//! mapping stage on `"perceived"` and no perception stage maps the live run's answers again
//! without asking anyone.
//!
//! # Configuration (`[[stages]] kind = "perception"`; the defaults)
//!
//! ```toml
//! names = "none"             # or "captioner" ([captioner] says where)
//! depth = "none"             # or "depth-anything" ([depth_anything] names the model)
//! answer_wait_s = 60.0       # no answer at all this long while answers are out: an outage (late answers join a later map)
//! # intrinsics = { width = 320, height = 240, fx = 250.0, fy = 250.0, cx = 159.5, cy = 119.5 }  # else camera_info
//! ```

use std::collections::VecDeque;
use std::time::Instant;

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, Stage, StageError};
use prost::Message;
use serde::{Deserialize, Serialize};

use crate::captioner::CaptionerConfig;
use crate::depth_anything::DepthAnythingConfig;
use crate::geometry::{DepthMap, Intrinsics};
use crate::perception::{
    CaptureInput, DepthProvider, NamedItem, Namer, depth_error, depth_image, products_error,
    visible_products,
};

/// Which namer the stage asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum AskNames {
    #[default]
    #[serde(rename = "none")]
    None,
    /// A multimodal LLM behind an OpenAI-compatible chat API on the stored picture.
    #[serde(rename = "captioner")]
    Captioner,
}

/// Which depth model the stage asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum AskDepth {
    #[default]
    #[serde(rename = "none")]
    None,
    /// Depth Anything V2 (metric) on the stored picture.
    #[serde(rename = "depth-anything")]
    DepthAnything,
}

/// The perception stage's configuration (the module docs list the defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerceptionConfig {
    pub names: AskNames,
    pub depth: AskDepth,
    /// No answer at all this long while answers are out: an outage, s (see the module docs).
    pub answer_wait_s: f64,
    /// The frames' pinhole intrinsics (else the camera_info stream's).
    pub intrinsics: Option<Intrinsics>,
    /// With `names = "captioner"`: the endpoint, model, prompt, queue.
    pub captioner: Option<CaptionerConfig>,
    /// With `depth = "depth-anything"`: the model and its settings.
    pub depth_anything: Option<DepthAnythingConfig>,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self {
            names: AskNames::None,
            depth: AskDepth::None,
            answer_wait_s: 60.0,
            intrinsics: None,
            captioner: None,
            depth_anything: None,
        }
    }
}

/// Why the perception stage could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PerceptionConfigError {
    #[error("perception config: {path}: {message}")]
    Toml { path: String, message: String },
    #[error(
        "perception config: it asks nothing: set names = \"captioner\" (with [captioner]) or depth = \"depth-anything\" (with [depth_anything] model = \"PATH\")"
    )]
    Nothing,
    #[error("perception config: answer_wait_s = {0}: expected a finite number of seconds >= 0")]
    Wait(f64),
    #[error(
        "perception config: depth = \"depth-anything\" needs [depth_anything] model = \"PATH\" (an ONNX export of Depth Anything V2 metric; see models/README.md)"
    )]
    NoDepthModel,
    #[error("perception config: intrinsics: {0}")]
    Intrinsics(String),
    #[error("perception config")]
    Depth(#[source] crate::depth_anything::DepthModelError),
    #[error("perception config")]
    Captioner(#[source] crate::captioner::CaptionerError),
}

impl PerceptionConfig {
    /// From the daemon's `[stages.config]` table; unknown keys are rejected with their path.
    pub fn from_toml(table: &toml::Table) -> Result<Self, PerceptionConfigError> {
        let cfg: Self = serde_path_to_error::deserialize(toml::Value::Table(table.clone()))
            .map_err(|e| PerceptionConfigError::Toml {
                path: e.path().to_string(),
                message: e.inner().message().to_string(),
            })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), PerceptionConfigError> {
        if self.names == AskNames::None && self.depth == AskDepth::None {
            return Err(PerceptionConfigError::Nothing);
        }
        if !(self.answer_wait_s.is_finite() && self.answer_wait_s >= 0.0) {
            return Err(PerceptionConfigError::Wait(self.answer_wait_s));
        }
        if self.depth == AskDepth::DepthAnything
            && self.depth_anything.as_ref().is_none_or(|d| d.model.as_os_str().is_empty())
        {
            return Err(PerceptionConfigError::NoDepthModel);
        }
        if let Some(c) = &self.captioner {
            c.validate().map_err(PerceptionConfigError::Captioner)?;
        }
        if let Some(i) = &self.intrinsics {
            i.validate().map_err(|e| PerceptionConfigError::Intrinsics(e.to_string()))?;
        }
        Ok(())
    }
}

/// One provider's part of a capture's answer.
enum Part<T> {
    /// Not asked (the provider is off) or already published.
    Done,
    Waiting,
    /// The answer, and who gave it (`provider:model`).
    Ready(Result<T, String>, String),
}

impl<T> Part<T> {
    fn ready(&self) -> bool {
        !matches!(self, Part::Waiting)
    }
}

/// A capture asked about.
struct Asked {
    id: u64,
    frame_t: u64,
    /// The order key the capture was handled under: its answers are published under it.
    key_ns: u64,
    names: Part<Vec<NamedItem>>,
    depth: Part<DepthMap>,
}

/// What the stage counted (its status figures).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PerceptionCounts {
    pub captures: u64,
    pub answers: u64,
    pub errors: u64,
    /// Captures let go by an outage (answered late, under a later key).
    pub late: u64,
}

/// The stage.
pub struct PerceptionStage {
    config: PerceptionConfig,
    namer: Option<Box<dyn Namer>>,
    depth: Option<Box<dyn DepthProvider>>,
    intrinsics: Option<Intrinsics>,
    /// Captures whose answers are out, in capture order (the watermark's hold).
    asked: VecDeque<Asked>,
    /// Captures let go by an outage, their answers still to come.
    late: Vec<Asked>,
    /// The newest capture ids heard (a restarted producer repeats some).
    heard: VecDeque<u64>,
    /// When an answer last came, or answers began to be out.
    last_answer: Instant,
    counts: PerceptionCounts,
}

/// Capture ids remembered against repeats.
const HEARD: usize = 256;

impl PerceptionStage {
    /// A stage with `config` (validated) and its providers.
    pub fn new(config: PerceptionConfig) -> Result<Self, PerceptionConfigError> {
        config.validate()?;
        let namer: Option<Box<dyn Namer>> = match config.names {
            AskNames::None => None,
            AskNames::Captioner => {
                let c = config.captioner.clone().unwrap_or_default();
                Some(Box::new(
                    crate::captioner::Captioner::new(&c)
                        .map_err(PerceptionConfigError::Captioner)?,
                ))
            }
        };
        let depth: Option<Box<dyn DepthProvider>> = match config.depth {
            AskDepth::None => None,
            AskDepth::DepthAnything => {
                let c = config.depth_anything.clone().unwrap_or_default();
                Some(Box::new(
                    crate::depth_anything::DepthAnything::new(&c)
                        .map_err(PerceptionConfigError::Depth)?,
                ))
            }
        };
        Ok(Self::with_providers(config, namer, depth))
    }

    /// A stage with other providers (tests).
    pub fn with_providers(
        config: PerceptionConfig,
        namer: Option<Box<dyn Namer>>,
        depth: Option<Box<dyn DepthProvider>>,
    ) -> Self {
        Self {
            intrinsics: config.intrinsics,
            config,
            namer,
            depth,
            asked: VecDeque::new(),
            late: Vec::new(),
            heard: VecDeque::new(),
            last_answer: Instant::now(),
            counts: PerceptionCounts::default(),
        }
    }

    /// From the daemon's `[stages.config]` table.
    pub fn from_toml(table: &toml::Table) -> Result<Self, PerceptionConfigError> {
        Self::new(PerceptionConfig::from_toml(table)?)
    }

    pub fn counts(&self) -> PerceptionCounts {
        self.counts
    }

    fn on_capture(&mut self, c: &pb::Capture, key_ns: u64) {
        if self.heard.contains(&c.id) {
            return;
        }
        if self.heard.len() >= HEARD {
            self.heard.pop_front();
        }
        self.heard.push_back(c.id);
        self.counts.captures += 1;
        let input = [CaptureInput { capture: c, image: None, frame: self.intrinsics }];
        if let Some(n) = self.namer.as_mut() {
            n.submit(&input);
        }
        if let Some(d) = self.depth.as_mut() {
            d.submit(&input);
        }
        if self.asked.is_empty() {
            self.last_answer = Instant::now();
        }
        self.asked.push_back(Asked {
            id: c.id,
            frame_t: c.frame_t_ns,
            key_ns,
            names: if self.namer.is_some() { Part::Waiting } else { Part::Done },
            depth: if self.depth.is_some() { Part::Waiting } else { Part::Done },
        });
    }

    /// Takes the providers' answers into their captures.
    fn collect(&mut self) {
        let names = self.namer.as_mut().map(|n| n.poll()).unwrap_or_default();
        let depth = self.depth.as_mut().map(|d| d.poll()).unwrap_or_default();
        if !(names.is_empty() && depth.is_empty()) {
            self.last_answer = Instant::now();
        }
        fn find<'a>(
            asked: &'a mut VecDeque<Asked>,
            late: &'a mut [Asked],
            id: u64,
        ) -> Option<&'a mut Asked> {
            asked.iter_mut().chain(late.iter_mut()).find(|a| a.id == id)
        }
        for a in names {
            if let Some(x) = find(&mut self.asked, &mut self.late, a.capture)
                && matches!(x.names, Part::Waiting)
            {
                x.names = Part::Ready(a.result.map_err(|e| e.to_string()), a.provenance.label());
            }
        }
        for a in depth {
            if let Some(x) = find(&mut self.asked, &mut self.late, a.capture)
                && matches!(x.depth, Part::Waiting)
            {
                x.depth = Part::Ready(a.result.map_err(|e| e.to_string()), a.provenance.label());
            }
        }
    }

    /// Publishes the parts of `a` that are ready, under `key_ns` (a part still waiting stays).
    fn send(
        a: &mut Asked,
        key_ns: u64,
        counts: &mut PerceptionCounts,
        out: &mut Outputs,
    ) -> Result<(), StageError> {
        if matches!(a.names, Part::Ready(..))
            && let Part::Ready(r, source) = std::mem::replace(&mut a.names, Part::Done)
        {
            let mut msg = match &r {
                Ok(items) => visible_products(a.frame_t, items),
                Err(e) => products_error(a.frame_t, e),
            };
            msg.source = source;
            note(counts, a.id, "names", r.as_ref().err());
            out.publish_keyed(&names::PERCEIVED_PRODUCTS, a.frame_t, key_ns, &msg)?;
        }
        if matches!(a.depth, Part::Ready(..))
            && let Part::Ready(r, source) = std::mem::replace(&mut a.depth, Part::Done)
        {
            let mut msg = match &r {
                Ok(d) => depth_image(a.frame_t, d),
                Err(e) => depth_error(a.frame_t, e),
            };
            msg.source = source;
            note(counts, a.id, "depth", r.as_ref().err());
            out.publish_keyed(&names::PERCEIVED_DEPTH, a.frame_t, key_ns, &msg)?;
        }
        Ok(())
    }

    /// Publishes what is answered: in capture order under each capture's key; the captures an
    /// outage let go as their parts come, under the key of now. Lets the watermark go when no
    /// answer came for `answer_wait_s`.
    fn publish(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        self.collect();
        while self.asked.front().is_some_and(|a| a.names.ready() && a.depth.ready()) {
            let Some(mut a) = self.asked.pop_front() else { break };
            let key = a.key_ns;
            Self::send(&mut a, key, &mut self.counts, out)?;
        }
        let now_key = out.key_ns();
        for a in &mut self.late {
            Self::send(a, now_key, &mut self.counts, out)?;
        }
        self.late.retain(|a| !(matches!(a.names, Part::Done) && matches!(a.depth, Part::Done)));
        let limit = piggyback_sdk::duration_s(self.config.answer_wait_s);
        if !self.asked.is_empty() && self.last_answer.elapsed() >= limit {
            tracing::warn!(
                captures = self.asked.len(),
                trouble = self.namer.as_ref().and_then(|n| n.trouble()),
                "perception: no answer for answer_wait_s; these captures' answers join a later map when they come"
            );
            self.counts.late += self.asked.len() as u64;
            self.late.extend(self.asked.drain(..));
        }
        Ok(())
    }
}

fn note(counts: &mut PerceptionCounts, id: u64, what: &str, err: Option<&String>) {
    counts.answers += 1;
    if let Some(e) = err {
        counts.errors += 1;
        tracing::warn!(capture = id, "perception: no {what}: {e}");
    }
}

impl Stage for PerceptionStage {
    fn inputs(&self) -> Inputs {
        Inputs {
            imu: false,
            frames: false,
            streams: vec![&names::CAPTURE, &names::CAMERA_INFO],
            imu_rate_hz: None,
        }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        let mut v = Vec::new();
        if self.namer.is_some() {
            v.push(OutputDecl::new(&names::PERCEIVED_PRODUCTS));
        }
        if self.depth.is_some() {
            v.push(OutputDecl::new(&names::PERCEIVED_DEPTH));
        }
        v
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        if let Event::Output { stream, data, .. } = event {
            if stream.name == names::CAPTURE.name {
                let c = pb::Capture::decode(*data).map_err(StageError::sample)?;
                self.on_capture(&c, out.key_ns());
            } else if stream.name == names::CAMERA_INFO.name && self.config.intrinsics.is_none() {
                let ci = pb::CameraInfo::decode(*data).map_err(StageError::sample)?;
                let (i, _) = crate::geometry::from_camera_info(&ci);
                if i.validate().is_ok() {
                    self.intrinsics = Some(i);
                }
            }
        }
        self.publish(out)
    }

    fn poll(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        self.publish(out)
    }

    fn hold_ns(&self) -> Option<u64> {
        self.asked.front().map(|a| a.key_ns)
    }

    /// Waits for the answers still out (as long as answers keep coming, or `answer_wait_s`
    /// without one), and publishes them.
    fn stop(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        loop {
            self.publish(out)?;
            if self.asked.is_empty() {
                break;
            }
            out.progress();
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        if !self.late.is_empty() {
            tracing::warn!(
                captures = self.late.len(),
                "perception: stopped with answers still out (a captioner's queue keeps its requests for the next start)"
            );
        }
        Ok(())
    }

    fn health(&self) -> Health {
        let c = &self.counts;
        Health {
            last_error: self.namer.as_ref().and_then(|n| n.trouble()),
            figures: vec![
                ("captures".into(), c.captures as f64),
                ("captures_waiting".into(), (self.asked.len() + self.late.len()) as f64),
                ("answers".into(), c.answers as f64),
                ("errors".into(), c.errors as f64),
                ("late".into(), c.late as f64),
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc;

    use piggyback_proto::shm::OutputHeader;
    use piggyback_sdk::input::Input;
    use piggyback_sdk::replay::{Pipeline, RunSpec};

    use super::*;
    use crate::config::{MappingConfig, NamesFrom};
    use crate::geometry::optical_in_base;
    use crate::perception::{Answer, Provenance};
    use crate::stage::MappingStage;

    const FRAME: Intrinsics =
        Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

    /// Names every capture "Oat Milk" from a thread that yields up to `spin` times before each
    /// answer (a slow server); `open` false: it answers nothing (an outage).
    struct Slow {
        ask: mpsc::Sender<u64>,
        answers: mpsc::Receiver<u64>,
        out: usize,
    }

    impl Slow {
        fn new(spin: u64, open: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Self {
            let (ask, rx) = mpsc::channel::<u64>();
            let (tx, answers) = mpsc::channel();
            std::thread::spawn(move || {
                let mut r = 99u64;
                for id in rx {
                    r = r.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    for _ in 0..(r >> 33) % (spin + 1) {
                        std::thread::yield_now();
                    }
                    while !open.load(std::sync::atomic::Ordering::SeqCst) {
                        std::thread::yield_now();
                    }
                    if tx.send(id).is_err() {
                        return;
                    }
                }
            });
            Self { ask, answers, out: 0 }
        }
    }

    impl Namer for Slow {
        fn source(&self) -> String {
            "slow".into()
        }
        fn submit(&mut self, batch: &[CaptureInput<'_>]) {
            for c in batch {
                self.out += 1;
                let _ = self.ask.send(c.capture.id);
            }
        }
        fn poll(&mut self) -> Vec<Answer<Vec<NamedItem>>> {
            let mut v = Vec::new();
            while let Ok(capture) = self.answers.try_recv() {
                self.out -= 1;
                // every third capture: the server could not name it
                let result = if capture % 3 == 0 {
                    Err(crate::perception::PerceptionError::Invalid {
                        capture,
                        what: "no JSON in the answer".into(),
                    })
                } else {
                    Ok(vec![NamedItem {
                        name: "Oat Milk".into(),
                        bbox: Some([300, 220, 340, 260]),
                    }])
                };
                v.push(Answer { capture, result, provenance: Provenance::default() });
            }
            v
        }
        fn pending(&self) -> usize {
            self.out
        }
    }

    fn open() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
        std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true))
    }

    fn names_only() -> PerceptionConfig {
        PerceptionConfig { names: AskNames::Captioner, ..PerceptionConfig::default() }
    }

    /// Camera info, then per capture its recorded depth (2 m everywhere) and the capture.
    fn scene() -> Vec<Input> {
        let ext = optical_in_base(0.1, 0.0, 0.3, 0.0, 0.0);
        let info = crate::geometry::camera_info(1, &FRAME, Some(&ext));
        let mut v = vec![Input::Output {
            stream: &names::CAMERA_INFO,
            t_ns: 1,
            seq: 0,
            data: info.encode_to_vec(),
        }];
        let k = FRAME.scaled(160, 120);
        for i in 1..=12u64 {
            let t = i * 500_000_000;
            let d = pb::DepthImage {
                t_ns: t,
                width: k.width,
                height: k.height,
                depth_m_f32le: (0..160 * 120).flat_map(|_| 2.0f32.to_le_bytes()).collect(),
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
                ..Default::default()
            };
            v.push(Input::Output {
                stream: &names::DEPTH,
                t_ns: t,
                seq: i,
                data: d.encode_to_vec(),
            });
            let pose = pb::Pose2D { t_ns: t, x: 0.1 * i as f64, ..Default::default() };
            let c = pb::Capture {
                id: i,
                t_ns: t + 1,
                pose: Some(pose),
                frame_t_ns: t,
                run_id: "r".into(),
                ..Default::default()
            };
            v.push(Input::Output {
                stream: &names::CAPTURE,
                t_ns: t + 1,
                seq: i,
                data: c.encode_to_vec(),
            });
        }
        v
    }

    fn replay(spin: u64) -> Vec<(String, &'static str, u64, u64, Vec<u8>)> {
        let perception = PerceptionStage::with_providers(
            names_only(),
            Some(Box::new(Slow::new(spin, open()))),
            None,
        );
        let mapping = MappingStage::new(MappingConfig {
            names: NamesFrom::Perceived,
            publish_every: 4,
            ..MappingConfig::default()
        })
        .unwrap();
        let mut p = Pipeline::new(vec![
            ("perception".into(), Box::new(perception) as _),
            ("mapping".into(), Box::new(mapping) as _),
        ])
        .unwrap();
        let out = p.run_inputs(&RunSpec::new("r"), scene()).unwrap();
        out.published
            .into_iter()
            .map(|c| {
                let m = c.message;
                (c.stage, m.stream.name, m.t_ns, m.key_ns, m.data)
            })
            .collect()
    }

    #[test]
    fn the_map_does_not_depend_on_how_fast_the_answers_come() {
        let at_once = replay(0);
        // each capture's answer under the capture's key, in capture order
        let answers: Vec<(u64, u64)> = at_once
            .iter()
            .filter(|m| m.1 == names::PERCEIVED_PRODUCTS.name)
            .map(|m| (m.2, m.3))
            .collect();
        let want: Vec<(u64, u64)> =
            (1..=12u64).map(|i| (i * 500_000_000, i * 500_000_000 + 1)).collect();
        assert_eq!(answers, want);
        let errors = at_once
            .iter()
            .filter(|m| m.1 == names::PERCEIVED_PRODUCTS.name)
            .filter(|m| !pb::VisibleProducts::decode(m.4.as_slice()).unwrap().error.is_empty())
            .count();
        assert_eq!(errors, 4, "captures 3, 6, 9, 12 answered with the server's error");
        let maps: Vec<pb::ObjectMap> = at_once
            .iter()
            .filter(|m| m.1 == names::MAP.name)
            .map(|m| pb::ObjectMap::decode(m.4.as_slice()).unwrap())
            .collect();
        assert_eq!(maps.len(), 4, "three incremental maps and the run's end: {maps:?}");
        let last = maps.last().unwrap();
        assert_eq!((last.captures, last.captures_mapped), (12, 12));
        assert_eq!(last.items.len(), 1);
        assert_eq!(last.items[0].name, "oat milk");
        // what each stream carries, message by message (how the stages' publications
        // interleave in the engine's log is timing; every consumer reads per stream)
        let per_stream = |v: Vec<(String, &'static str, u64, u64, Vec<u8>)>| {
            let mut v: Vec<_> = v.into_iter().enumerate().collect();
            v.sort_by_key(|(i, m)| (m.1, *i));
            v.into_iter().map(|(_, m)| m).collect::<Vec<_>>()
        };
        let at_once = per_stream(at_once);
        for spin in [0, 100, 5000] {
            assert!(per_stream(replay(spin)) == at_once, "answers slowed by up to {spin} yields");
        }
    }

    fn capture_event(
        stage: &mut PerceptionStage,
        out: &mut Outputs,
        id: u64,
    ) -> Result<(), StageError> {
        let c = pb::Capture { id, frame_t_ns: id * 10, run_id: "r".into(), ..Default::default() };
        let data = c.encode_to_vec();
        let header = OutputHeader::at(id * 10 + 1, id);
        stage
            .on_event(&Event::Output { stream: &names::CAPTURE, header: &header, data: &data }, out)
    }

    #[test]
    fn an_outage_lets_the_watermark_go_and_the_late_answers_come_after() {
        let gate = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cfg = PerceptionConfig { answer_wait_s: 0.0, ..names_only() };
        let mut stage =
            PerceptionStage::with_providers(cfg, Some(Box::new(Slow::new(0, gate.clone()))), None);
        let mut out = Outputs::capture(&stage.outputs());
        capture_event(&mut stage, &mut out, 1).unwrap();
        // nothing came within answer_wait_s (0): the capture no longer holds the watermark
        assert_eq!(stage.hold_ns(), None);
        assert_eq!(stage.counts().late, 1);
        assert!(out.take_captured().is_empty());
        // the server is back: the late answer is published when it comes
        gate.store(true, std::sync::atomic::Ordering::SeqCst);
        let mut got = Vec::new();
        while got.is_empty() {
            stage.poll(&mut out).unwrap();
            got = out.take_captured();
        }
        assert_eq!(got.len(), 1);
        let m: pb::VisibleProducts = got[0].decode().unwrap();
        assert_eq!((m.t_ns, m.products.len()), (10, 1));
        assert_eq!(stage.health().figures[1], ("captures_waiting".into(), 0.0));
    }

    #[test]
    fn a_stage_that_asks_nothing_is_refused_with_the_fix() {
        let e = PerceptionConfig::from_toml(&toml::Table::new()).unwrap_err().to_string();
        assert!(e.contains("names = \"captioner\""), "{e}");
        let t: toml::Table = "depth = \"depth-anything\"".parse().unwrap();
        let e = PerceptionConfig::from_toml(&t).unwrap_err().to_string();
        assert!(e.contains("[depth_anything] model"), "{e}");
        let block = piggyback_sdk::harness::doc_toml_block(include_str!("perceive.rs")).unwrap();
        let parsed: PerceptionConfig = toml::from_str(&block).unwrap();
        assert_eq!(parsed, PerceptionConfig::default(), "the module docs list the defaults");
    }
}
