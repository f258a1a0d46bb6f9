//! What the products of each capture are, seen from the robot: the one place a capture's named
//! boxes and depth become points — for the mapping stage's map ([`crate::stage`]) and for the
//! loop closure's landmarks ([`SightingFeed`], `piggyback_loop_closure::landmarks`).

use nalgebra::{Isometry3, Point3};
use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use prost::Message;

use crate::config::{DepthFrom, NamesFrom};
use crate::geometry::{DepthMap, Intrinsics};
use crate::names::normalize;
use crate::perception::{
    CaptureInput, DepthProvider, NamedItem, Namer, RecordedDepth, RecordedNames,
};

/// A capture's observations in the optical frame: per named item with a pixel box, the box
/// centre back-projected at the box's robust depth; the items without boxes at the robust
/// centre of the image's points (every `stride`-th depth pixel). Farther than `max_depth_m`:
/// dropped.
pub fn observations(
    items: &[NamedItem],
    depth: &DepthMap,
    frame: &Intrinsics,
    max_depth_m: f64,
    stride: u32,
) -> Vec<(String, Point3<f64>)> {
    let mut out = Vec::new();
    let mut unboxed = Vec::new();
    for it in items {
        let name = normalize(&it.name);
        if name.is_empty() {
            continue;
        }
        match it.bbox {
            Some([x0, y0, x1, y1]) => {
                if let Some(b) = depth.box_depth(frame, x0, y0, x1, y1)
                    && b.z_m <= max_depth_m
                {
                    out.push((name, frame.back_project(b.u, b.v, b.z_m)));
                }
            }
            None => unboxed.push(name),
        }
    }
    if !unboxed.is_empty() {
        let pts: Vec<Point3<f64>> =
            depth.image_points(stride).into_iter().filter(|p| p.z <= max_depth_m).collect();
        if let Some(c) = median_point(&pts) {
            for n in unboxed {
                out.push((n, c));
            }
        }
    }
    out
}

/// Per-axis median.
fn median_point(pts: &[Point3<f64>]) -> Option<Point3<f64>> {
    if pts.is_empty() {
        return None;
    }
    let med = |k: usize| {
        let mut v: Vec<f64> = pts.iter().map(|p| p[k]).collect();
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    Some(Point3::new(med(0), med(1), med(2)))
}

/// The products a capture saw: normalised names with their points in `base_link`, m.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureSightings {
    pub capture: u64,
    pub run_id: String,
    /// The frame's time, ns.
    pub frame_t_ns: u64,
    /// The odometry's pose at the frame (the capture's).
    pub pose: Option<pb::Pose2D>,
    pub items: Vec<(String, Point3<f64>)>,
}

/// Captures in, their sightings out, from the recorded providers (the recording's side channels,
/// or what a perception stage answered): the inputs a stage other than the mapping needs to
/// see the products (its [`SightingFeed::streams`]).
pub struct SightingFeed {
    namer: Box<dyn Namer>,
    depth: Box<dyn DepthProvider>,
    intrinsics: Option<Intrinsics>,
    extrinsic: Option<Isometry3<f64>>,
    max_depth_m: f64,
    image_stride: u32,
    /// What it reads ([`Self::streams`]), asked once.
    streams: Vec<&'static Stream>,
    /// Captures waiting for their answers.
    waiting: Vec<Waiting>,
}

/// A capture with its names and depth, each once answered.
type Waiting =
    (pb::Capture, Option<Result<Vec<NamedItem>, String>>, Option<Result<DepthMap, String>>);

/// Captures waiting for answers, at most (the oldest is given up).
const WAITING: usize = 256;

impl SightingFeed {
    /// From `names` and `depth`; observations farther than `max_depth_m` dropped, names without
    /// boxes at every `image_stride`-th depth pixel's centre ([`observations`]).
    pub fn new(names: NamesFrom, depth: DepthFrom, max_depth_m: f64, image_stride: u32) -> Self {
        let namer: Box<dyn Namer> = match names {
            NamesFrom::Recorded => Box::new(RecordedNames::default()),
            NamesFrom::Perceived => Box::new(RecordedNames::perceived()),
        };
        let depth: Box<dyn DepthProvider> = match depth {
            DepthFrom::Recorded => Box::new(RecordedDepth::default()),
            DepthFrom::Perceived => Box::new(RecordedDepth::perceived()),
        };
        let mut streams = vec![&names::CAPTURE, &names::CAMERA_INFO];
        for s in namer.streams().into_iter().chain(depth.streams()) {
            if !streams.iter().any(|x| x.name == s.name) {
                streams.push(s);
            }
        }
        Self {
            streams,
            namer,
            depth,
            intrinsics: None,
            extrinsic: None,
            max_depth_m,
            image_stride: image_stride.max(1),
            waiting: Vec::new(),
        }
    }

    /// The streams it reads: captures, the camera's calibration, the providers' answers.
    pub fn streams(&self) -> &[&'static Stream] {
        &self.streams
    }

    /// Whether `stream` is one of [`Self::streams`].
    pub fn reads(&self, stream: &Stream) -> bool {
        self.streams.iter().any(|s| s.name == stream.name)
    }

    /// A message of one of [`Self::streams`].
    pub fn on_output(
        &mut self,
        stream: &'static Stream,
        data: &[u8],
    ) -> Result<(), prost::DecodeError> {
        if stream.name == names::CAPTURE.name {
            let c = pb::Capture::decode(data)?;
            let input = [CaptureInput { capture: &c, image: None, frame: self.intrinsics }];
            self.namer.submit(&input);
            self.depth.submit(&input);
            if self.waiting.len() >= WAITING {
                self.waiting.remove(0);
            }
            self.waiting.push((c, None, None));
        } else if stream.name == names::CAMERA_INFO.name {
            let ci = pb::CameraInfo::decode(data)?;
            let (i, e) = crate::geometry::from_camera_info(&ci);
            if i.validate().is_ok() {
                self.intrinsics = Some(i);
            }
            if e.is_some() {
                self.extrinsic = e;
            }
        } else {
            self.namer.recorded(stream, data);
            self.depth.recorded(stream, data);
        }
        Ok(())
    }

    /// The sightings of the captures answered since, in capture order (a capture that cannot
    /// be placed — a failed answer, no calibration — gives none).
    pub fn take(&mut self) -> Vec<CaptureSightings> {
        for a in self.namer.poll() {
            if let Some(w) = self.waiting.iter_mut().find(|w| w.0.id == a.capture) {
                w.1 = Some(a.result.map_err(|e| e.to_string()));
            }
        }
        for a in self.depth.poll() {
            if let Some(w) = self.waiting.iter_mut().find(|w| w.0.id == a.capture) {
                w.2 = Some(a.result.map_err(|e| e.to_string()));
            }
        }
        let mut out = Vec::new();
        while self.waiting.first().is_some_and(|w| w.1.is_some() && w.2.is_some()) {
            let (c, n, d) = self.waiting.remove(0);
            let (Some(Ok(items)), Some(Ok(depth)), Some(intr), Some(ext)) =
                (n, d, self.intrinsics, self.extrinsic)
            else {
                continue;
            };
            let items = observations(&items, &depth, &intr, self.max_depth_m, self.image_stride)
                .into_iter()
                .map(|(name, p)| (name, ext * p))
                .collect();
            out.push(CaptureSightings {
                capture: c.id,
                run_id: c.run_id,
                frame_t_ns: c.frame_t_ns,
                pose: c.pose,
                items,
            });
        }
        out
    }
}
