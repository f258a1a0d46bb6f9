//! The mapping stage (`kind = "mapping"`): captures in, the run's object map out on `map`.
//!
//! For each `Capture` of a run the stage takes its names and depth from its providers
//! ([`crate::perception`]: the recording's side channels, or what the perception stage
//! ([`crate::perceive`]) answered, `perceived`); once both are in, the capture's observations
//! are computed in the camera's optical frame — per named item with a pixel box, the box centre back-projected at
//! the box's robust depth ([`crate::geometry::DepthMap::box_depth`]); without boxes (the paper's
//! association), every name of the image at the robust centre of the image's points — and kept
//! (the depth map itself is dropped). A map places them with the capture's pose and the camera's
//! extrinsic calibration, clusters them per normalised name ([`crate::cluster`]) and is
//! published as `ObjectMap`:
//!
//! * while the run goes on, every `publish_every` captures of the run (live poses, `odom`);
//! * at the run's end (live poses, `odom`), and again when late answers (the perception
//!   stage let an outage go, its `answer_wait_s`) have all come in;
//! * when the run's loop-closed trajectory (`trajectory_refined`) arrives — before or after the
//!   run's end event, live the two may come in either order — again, every capture re-posed
//!   from it at its frame's time (`refined = true`, frame `map`);
//! * while the run goes on, when the loop closure's live solve corrected it
//!   (`trajectory_live`): the captures it covered re-posed from it (`refined = false`, frame
//!   `map`).
//!
//! A map waits for its captures' answers by capture id, never on a clock: an incremental map
//! goes out once the captures it holds are all answered. The perception stage publishes each
//! answer under its capture's order key and holds its watermark while answers are out, so the
//! answers are in before the stage takes anything after their capture (the run's end, a
//! loop-closed trajectory): what a map holds depends on the captures and the events before it,
//! never on how fast the answers came, and live and replay publish the same maps.
//!
//! The camera's calibration (intrinsics of the frames, the optical frame in `base_link`) comes
//! from `[camera]` of the config, or else from the recording's `camera_info` stream; a capture
//! that cannot be placed for want of it is counted and logged, not dropped silently.
//!
//! # Configuration (every key optional; the defaults)
//!
//! ```toml
//! names = "recorded"         # the namer: the recording's products_seen (names with pixel boxes), or "perceived":
//!                            # what the perception stage's captioner answered (live, or its recording's /mapping/products)
//! depth = "recorded"         # the depth provider: the recording's depth stream, or "perceived" (/mapping/depth)
//! max_depth_m = 6.0          # observations farther than this from the camera are dropped
//! image_stride = 4           # without boxes: every n-th depth pixel stands for the image's names
//! publish_every = 20         # an incremental map every this many captures of a run (0 = at the end only)
//! keep_runs = 4              # ended runs kept for their loop-closed trajectory
//! [cluster]
//! radius_m = 1.0             # one item's points closer than this (xy) chain into one cluster
//! min_observations = 2       # a cluster with fewer is dropped as an outlier
//! min_captures = 1
//! [camera]                   # absent keys: from the recording's camera_info
//! # base_t_optical_m = [0.1, 0.0, 0.3]
//! # base_q_optical_xyzw = [-0.5, 0.5, -0.5, 0.5]   # a level camera looking forward
//! # intrinsics = { width = 320, height = 240, fx = 250.0, fy = 250.0, cx = 159.5, cy = 119.5 }
//! ```

use std::collections::VecDeque;

use nalgebra::{Isometry3, Point3};
use piggyback_proto::geometry::{Pose, interpolate};
use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, Stage, StageError};
use prost::Message;

use crate::cluster::{Observation, cluster};
use crate::config::{DepthFrom, MappingConfig, MappingError, NamesFrom};
use crate::geometry::{DepthMap, Intrinsics, base_in_map};
use crate::map::ObjectMap;
use crate::perception::{
    Answer, CaptureInput, DepthProvider, NamedItem, Namer, Provenance, RecordedDepth, RecordedNames,
};

/// Largest gap of the refined trajectory across a capture's frame time, ns.
const REPOSE_MAX_GAP_NS: u64 = 1_000_000_000;

/// One capture of a run.
struct Rec {
    id: u64,
    frame_t: u64,
    pose: Pose,
    names: Option<Result<Vec<NamedItem>, String>>,
    depth: Option<Result<DepthMap, String>>,
    /// (normalised name, point in the optical frame); computed once both answered.
    obs: Option<Vec<(String, Point3<f64>)>>,
    /// The camera's intrinsics when the capture came (what its observations are computed with).
    intrinsics: Option<Intrinsics>,
}

/// The run so far as the loop closure's live solve corrected it (`trajectory_live`).
struct LivePlacement {
    poses: Vec<Pose>,
    camera_yaw: f64,
    depth_scale: f64,
}

struct RunMap {
    run_id: String,
    recs: Vec<Rec>,
    refined: Option<Vec<Pose>>,
    /// The camera's yaw beyond its extrinsic that the refinement estimated (landmarks), rad,
    /// and the depth's scale (1: metric).
    camera_yaw: f64,
    depth_scale: f64,
    ended: bool,
    mapped_since_publish: u32,
    /// Captures since the last incremental map (their trigger).
    received_since_publish: u32,
    /// Incremental maps due and not yet published: the captures they hold (the first n of the
    /// run), their time and the camera's extrinsic then. Each goes out once those captures are
    /// all answered.
    due: VecDeque<(usize, u64, Option<Isometry3<f64>>)>,
}

/// What the stage counted (its status figures).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MappingCounts {
    pub captures: u64,
    pub mapped: u64,
    pub perception_errors: u64,
    pub uncalibrated: u64,
    pub maps_published: u64,
    pub items_last_map: u64,
}

/// The stage.
pub struct MappingStage {
    config: MappingConfig,
    namer: Box<dyn Namer>,
    depth: Box<dyn DepthProvider>,
    intrinsics: Option<Intrinsics>,
    extrinsic: Option<Isometry3<f64>>,
    runs: VecDeque<RunMap>,
    counts: MappingCounts,
    name_source: String,
    depth_source: String,
}

impl MappingStage {
    /// A stage with `config` (validated) and its providers.
    pub fn new(config: MappingConfig) -> Result<Self, MappingError> {
        config.validate()?;
        let namer: Box<dyn Namer> = match config.names {
            NamesFrom::Recorded => Box::new(RecordedNames::default()),
            NamesFrom::Perceived => Box::new(RecordedNames::perceived()),
        };
        let depth: Box<dyn DepthProvider> = match config.depth {
            DepthFrom::Recorded => Box::new(RecordedDepth::default()),
            DepthFrom::Perceived => Box::new(RecordedDepth::perceived()),
        };
        Ok(Self::with_providers(config, namer, depth))
    }

    /// A stage with other providers (tests).
    pub fn with_providers(
        config: MappingConfig,
        namer: Box<dyn Namer>,
        depth: Box<dyn DepthProvider>,
    ) -> Self {
        let c = &config.camera;
        let extrinsic = match (c.base_t_optical_m, c.base_q_optical_xyzw) {
            (Some(t), Some(q)) => Some(crate::geometry::extrinsic(t, q)),
            _ => None,
        };
        Self {
            intrinsics: c.intrinsics,
            extrinsic,
            name_source: namer.source(),
            depth_source: depth.source(),
            config,
            namer,
            depth,
            runs: VecDeque::new(),
            counts: MappingCounts::default(),
        }
    }

    /// From the daemon's `[stages.config]` table.
    pub fn from_toml(table: &toml::Table) -> Result<Self, MappingError> {
        Self::new(MappingConfig::from_toml(table)?)
    }

    /// The counts so far.
    pub fn counts(&self) -> MappingCounts {
        self.counts
    }

    fn run_mut(&mut self, run_id: &str) -> &mut RunMap {
        if let Some(i) = self.runs.iter().position(|r| r.run_id == run_id) {
            return &mut self.runs[i];
        }
        while self.runs.len() > self.config.keep_runs {
            self.runs.pop_front();
        }
        self.runs.push_back(RunMap {
            run_id: run_id.to_string(),
            recs: Vec::new(),
            refined: None,
            camera_yaw: 0.0,
            depth_scale: 1.0,
            ended: false,
            mapped_since_publish: 0,
            received_since_publish: 0,
            due: VecDeque::new(),
        });
        let n = self.runs.len() - 1;
        &mut self.runs[n]
    }

    fn on_capture(&mut self, c: pb::Capture) {
        self.counts.captures += 1;
        let pose =
            c.pose.as_ref().map_or(Pose { t_ns: c.frame_t_ns, x: 0.0, y: 0.0, yaw: 0.0 }, |p| {
                Pose { t_ns: c.frame_t_ns, ..Pose::from(p) }
            });
        let intrinsics = self.intrinsics;
        let input = [CaptureInput { capture: &c, image: None, frame: intrinsics }];
        self.namer.submit(&input);
        self.depth.submit(&input);
        let run = self.run_mut(&c.run_id);
        if run.recs.iter().any(|r| r.id == c.id) {
            return;
        }
        run.received_since_publish += 1;
        run.recs.push(Rec {
            id: c.id,
            frame_t: c.frame_t_ns,
            pose,
            names: None,
            depth: None,
            obs: None,
            intrinsics,
        });
    }

    fn on_camera_info(&mut self, ci: &pb::CameraInfo) {
        let (i, e) = crate::geometry::from_camera_info(ci);
        if self.config.camera.intrinsics.is_none() && i.validate().is_ok() {
            self.intrinsics = Some(i);
        }
        if self.config.camera.base_t_optical_m.is_none() && e.is_some() {
            self.extrinsic = e;
        }
    }

    /// Takes the providers' answers; computes the observations of captures with both.
    fn collect(&mut self) {
        fn put<T>(
            runs: &mut VecDeque<RunMap>,
            answers: Vec<Answer<T>>,
            errors: &mut u64,
            slot: fn(&mut Rec) -> &mut Option<Result<T, String>>,
            what: &str,
        ) -> Option<Provenance> {
            let mut prov = None;
            for a in answers {
                let Some(rec) = runs
                    .iter_mut()
                    .rev()
                    .flat_map(|r| r.recs.iter_mut())
                    .find(|r| r.id == a.capture)
                else {
                    continue;
                };
                if let Err(e) = &a.result {
                    *errors += 1;
                    tracing::warn!(capture = a.capture, "mapping: no {what}: {e}");
                }
                *slot(rec) = Some(a.result.map_err(|e| e.to_string()));
                prov = Some(a.provenance);
            }
            prov
        }
        let names = self.namer.poll();
        let depth = self.depth.poll();
        if let Some(p) = put(
            &mut self.runs,
            names,
            &mut self.counts.perception_errors,
            |r| &mut r.names,
            "names",
        ) {
            self.name_source = p.label();
        }
        if let Some(p) = put(
            &mut self.runs,
            depth,
            &mut self.counts.perception_errors,
            |r| &mut r.depth,
            "depth",
        ) {
            self.depth_source = p.label();
        }
        let (max_depth, stride) = (self.config.max_depth_m, self.config.image_stride);
        for run in self.runs.iter_mut() {
            for rec in run.recs.iter_mut().filter(|r| r.obs.is_none()) {
                let (Some(n), Some(d)) = (&rec.names, &rec.depth) else { continue };
                let obs = match (n, d) {
                    (Ok(items), Ok(depth)) => match rec.intrinsics.or(self.intrinsics) {
                        Some(intr) => {
                            crate::sightings::observations(items, depth, &intr, max_depth, stride)
                        }
                        None => {
                            self.counts.uncalibrated += 1;
                            tracing::warn!(
                                capture = rec.id,
                                "mapping: no camera intrinsics (neither [camera] intrinsics in the config nor a camera_info message): capture not mapped"
                            );
                            Vec::new()
                        }
                    },
                    _ => Vec::new(),
                };
                rec.depth = None; // the depth map is not needed any more
                rec.obs = Some(obs);
                run.mapped_since_publish += 1;
                self.counts.mapped += 1;
            }
        }
    }

    /// The map of `run` with its current poses (the loop-closed ones once in, or `live`'s): of
    /// its first `upto` captures, placed with the camera's extrinsic `ext`.
    fn build(
        &self,
        run: &RunMap,
        t_ns: u64,
        upto: usize,
        ext: Option<Isometry3<f64>>,
        live: Option<&LivePlacement>,
    ) -> Option<pb::ObjectMap> {
        let ext = ext?;
        let mut obs = Vec::new();
        let mut mapped = 0u32;
        let recs = &run.recs[..upto.min(run.recs.len())];
        let (poses, camera_yaw, depth_scale) = match (&run.refined, live) {
            (Some(traj), _) => (Some(traj.as_slice()), run.camera_yaw, run.depth_scale),
            (None, Some(l)) => (Some(l.poses.as_slice()), l.camera_yaw, l.depth_scale),
            (None, None) => (None, 0.0, 1.0),
        };
        for rec in recs {
            let Some(o) = &rec.obs else { continue };
            mapped += 1;
            let pose = match poses {
                Some(traj) => interpolate(traj, rec.frame_t, REPOSE_MAX_GAP_NS),
                None => Some(rec.pose),
            };
            let Some(p) = pose else { continue };
            let t = base_in_map(p.x, p.y, p.yaw) * base_in_map(0.0, 0.0, camera_yaw) * ext;
            for (name, pt) in o {
                obs.push(Observation {
                    name: name.clone(),
                    // the ranges scaled about the camera (the optical frame's origin)
                    point: t * Point3::from(pt.coords * depth_scale),
                    capture: rec.id,
                    weight: 1.0,
                });
            }
        }
        let clusters = cluster(&obs, &self.config.cluster);
        let map = ObjectMap::from_clusters(
            run.run_id.clone(),
            t_ns,
            clusters,
            &self.name_source,
            &self.depth_source,
        );
        let mut msg = map.to_pb();
        msg.refined = run.refined.is_some();
        msg.frame_id = if poses.is_some() { "map" } else { "odom" }.to_string();
        msg.captures = recs.len() as u32;
        msg.captures_mapped = mapped;
        Some(msg)
    }

    fn publish(&mut self, run_id: &str, out: &mut Outputs) -> Result<(), StageError> {
        let Some(i) = self.runs.iter().position(|r| r.run_id == run_id) else { return Ok(()) };
        self.publish_due(i, true, out)?;
        self.publish_map(i, out.now_ns(), usize::MAX, self.extrinsic, None, out)?;
        let run = &mut self.runs[i];
        run.mapped_since_publish = 0;
        run.received_since_publish = 0;
        Ok(())
    }

    /// Publishes the incremental maps of run `i` whose captures are all answered (`all`: every
    /// one due, answered or not: the run's end, the answers waited for).
    fn publish_due(&mut self, i: usize, all: bool, out: &mut Outputs) -> Result<(), StageError> {
        while let Some(&(upto, t, ext)) = self.runs[i].due.front() {
            let answered = self.runs[i].recs.iter().take(upto).all(|r| r.obs.is_some());
            if !(all || answered) {
                break;
            }
            self.runs[i].due.pop_front();
            self.publish_map(i, t, upto, ext, None, out)?;
        }
        Ok(())
    }

    /// Publishes the map of run `i`'s first `upto` captures, stamped `t`.
    fn publish_map(
        &mut self,
        i: usize,
        t: u64,
        upto: usize,
        ext: Option<Isometry3<f64>>,
        live: Option<&LivePlacement>,
        out: &mut Outputs,
    ) -> Result<(), StageError> {
        let run_id = self.runs[i].run_id.clone();
        let run_id = run_id.as_str();
        let Some(msg) = self.build(&self.runs[i], t, upto, ext, live) else {
            if self.counts.uncalibrated == 0 {
                tracing::warn!(
                    run = run_id,
                    "mapping: no camera extrinsic (neither [camera] base_t_optical_m / base_q_optical_xyzw in the config nor in camera_info): no map"
                );
            }
            self.counts.uncalibrated += 1;
            return Ok(());
        };
        self.counts.maps_published += 1;
        self.counts.items_last_map = msg.items.len() as u64;
        tracing::info!(
            run = run_id,
            items = msg.items.len(),
            captures = msg.captures,
            mapped = msg.captures_mapped,
            refined = msg.refined,
            frame = msg.frame_id,
            "mapping: map published"
        );
        out.publish(&names::MAP, t, &msg)
    }

    /// The loop closure's live solve corrected the run so far: its captures up to the solve's
    /// last pose are mapped with it (frame `map`, `refined` false: not yet loop-closed), once. A
    /// run already loop-closed or ended keeps its map.
    fn on_live(&mut self, t: &pb::Trajectory, out: &mut Outputs) -> Result<(), StageError> {
        let Some(i) =
            self.runs.iter().position(|r| r.run_id == t.run_id && !r.ended && r.refined.is_none())
        else {
            return Ok(());
        };
        let Some(end) = t.poses.last().map(|p| p.t_ns) else { return Ok(()) };
        let live = LivePlacement {
            poses: t.poses.iter().map(Pose::from).collect(),
            camera_yaw: if t.camera_yaw_rad.is_finite() { t.camera_yaw_rad } else { 0.0 },
            depth_scale: if t.depth_scale.is_finite() && t.depth_scale > 0.0 {
                t.depth_scale
            } else {
                1.0
            },
        };
        self.collect();
        // the captures the solve covered (their answers are in: the loop closure mapped them)
        let upto = self.runs[i].recs.partition_point(|r| r.frame_t <= end);
        if upto == 0 {
            return Ok(());
        }
        self.publish_map(i, out.now_ns(), upto, self.extrinsic, Some(&live), out)
    }

    fn after_event(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        // an incremental map is due every `publish_every` captures; it holds those captures
        // and goes out once they are all answered (the providers work on, the stage does not
        // wait), stamped with the time it was due: what it holds never depends on how fast
        // the answers came
        let every = self.config.publish_every;
        let (now, ext) = (out.now_ns(), self.extrinsic);
        for run in self.runs.iter_mut().filter(|r| !r.ended) {
            if every > 0 && run.received_since_publish >= every {
                run.received_since_publish = 0;
                run.due.push_back((run.recs.len(), now, ext));
            }
        }
        let waiting = |r: &RunMap| {
            !r.due.is_empty()
                || (r.ended
                    && (r.mapped_since_publish > 0 || r.recs.iter().any(|c| c.obs.is_none())))
        };
        if !self.runs.iter().any(waiting) {
            return Ok(());
        }
        self.collect();
        for i in 0..self.runs.len() {
            self.publish_due(i, false, out)?;
        }
        // an ended run whose last answers came late (the perception stage let an outage go)
        // is published again once they are all in
        if self.namer.pending() + self.depth.pending() == 0 {
            let late: Vec<String> = self
                .runs
                .iter()
                .filter(|r| r.ended && r.mapped_since_publish > 0)
                .map(|r| r.run_id.clone())
                .collect();
            for id in late {
                self.publish(&id, out)?;
            }
        }
        Ok(())
    }

    fn recorded_streams(&self) -> Vec<&'static Stream> {
        let mut v = self.namer.streams();
        for s in self.depth.streams() {
            if !v.iter().any(|x| x.name == s.name) {
                v.push(s);
            }
        }
        v
    }
}

impl Stage for MappingStage {
    fn inputs(&self) -> Inputs {
        let mut streams = vec![
            &names::CAPTURE,
            &names::CAMERA_INFO,
            &names::TRAJECTORY_REFINED,
            &names::TRAJECTORY_LIVE,
        ];
        streams.extend(self.recorded_streams());
        Inputs { imu: false, frames: false, streams, imu_rate_hz: None }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(&names::MAP)]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Output { stream, data, .. } => {
                if stream.name == names::CAPTURE.name {
                    let c = pb::Capture::decode(*data).map_err(StageError::sample)?;
                    self.on_capture(c);
                } else if stream.name == names::CAMERA_INFO.name {
                    let ci = pb::CameraInfo::decode(*data).map_err(StageError::sample)?;
                    self.on_camera_info(&ci);
                } else if stream.name == names::TRAJECTORY_REFINED.name {
                    let t = pb::Trajectory::decode(*data).map_err(StageError::sample)?;
                    if let Some(i) = self.runs.iter().position(|r| r.run_id == t.run_id) {
                        self.runs[i].refined = Some(t.poses.iter().map(Pose::from).collect());
                        self.runs[i].camera_yaw =
                            if t.camera_yaw_rad.is_finite() { t.camera_yaw_rad } else { 0.0 };
                        self.runs[i].depth_scale =
                            if t.depth_scale.is_finite() && t.depth_scale > 0.0 {
                                t.depth_scale
                            } else {
                                1.0
                            };
                        self.collect();
                        let id = t.run_id.clone();
                        self.publish(&id, out)?;
                    }
                    return Ok(());
                } else if stream.name == names::TRAJECTORY_LIVE.name {
                    let t = pb::Trajectory::decode(*data).map_err(StageError::sample)?;
                    return self.on_live(&t, out);
                } else {
                    self.namer.recorded(stream, data);
                    self.depth.recorded(stream, data);
                }
                self.after_event(out)
            }
            Event::Run(r) if r.kind.is_end() => {
                self.collect();
                let id = r.run_id.to_string();
                let Some(run) = self.runs.iter_mut().find(|x| x.run_id == id) else {
                    return Ok(());
                };
                run.ended = true;
                // a refined map already out is republished only when captures came after it
                if run.refined.is_none() || run.mapped_since_publish > 0 {
                    self.publish(&id, out)?;
                }
                Ok(())
            }
            Event::Tick { .. } => self.after_event(out),
            _ => Ok(()),
        }
    }

    fn health(&self) -> Health {
        let c = &self.counts;
        Health {
            // an outage of the providers is the operator's to see (`piggyback monitor`)
            last_error: self.namer.trouble(),
            figures: vec![
                ("captures".into(), c.captures as f64),
                ("captures_waiting".into(), (self.namer.pending() + self.depth.pending()) as f64),
                ("captures_mapped".into(), c.mapped as f64),
                ("perception_errors".into(), c.perception_errors as f64),
                ("uncalibrated".into(), c.uncalibrated as f64),
                ("maps_published".into(), c.maps_published as f64),
                ("items".into(), c.items_last_map as f64),
            ],
        }
    }
}
