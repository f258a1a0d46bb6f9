//! The capture-trigger stage (`kind = "capture-trigger"`): `pose` and camera frames in,
//! `capture` out (crate docs: what a capture is).

use std::collections::VecDeque;

use piggyback_proto::geometry::{Pose, interpolate, wrap_angle};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, RunKind, Stage, StageError};
use prost::Message;

use crate::config::{CaptureConfig, CaptureError};
use crate::store::{ImageStore, Stored};

/// A kept frame.
struct Held {
    t_ns: u64,
    seq: u64,
    encoding: u32,
    data: Vec<u8>,
}

/// A trigger waiting for its frame.
#[derive(Debug, Clone, Copy)]
struct Trigger {
    t_ns: u64,
}

/// What the stage counted (its status figures).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CaptureCounts {
    pub triggers: u64,
    pub captures: u64,
    pub stored: u64,
    pub stored_bytes: u64,
    pub over_quota: u64,
    /// Triggers with no frame within `max_frame_age_s`.
    pub missed: u64,
    /// Triggers whose nearest frame was the last capture's (not captured twice).
    pub repeated_frame: u64,
    pub store_errors: u64,
}

/// The stage.
pub struct CaptureStage {
    config: CaptureConfig,
    store: Option<ImageStore>,
    frames: VecDeque<Held>,
    poses: VecDeque<Pose>,
    /// Each pose's covariance (row-major 3×3, the odometry's), beside `poses`.
    covariances: VecDeque<Vec<f64>>,
    pose_frame_id: String,
    /// The pose of the last trigger (the reference of the next).
    last: Option<Pose>,
    pending: Option<Trigger>,
    last_frame_t: Option<u64>,
    /// The newest pose's time: the trigger's clock (frames may run ahead of the poses, which
    /// wait for the odometry).
    pose_clock: u64,
    /// Between runs (the robot on its dock) only `buffer_s` of frames are kept.
    in_run: bool,
    held_bytes: usize,
    over_quota_logged: bool,
    /// A store error was logged in this run.
    store_error_logged: bool,
    counts: CaptureCounts,
}

impl CaptureStage {
    /// A stage with `config` (validated); opens the store when `store` is on.
    pub fn new(config: CaptureConfig) -> Result<Self, CaptureError> {
        config.validate()?;
        let store = if config.store {
            Some(ImageStore::open(&config.dir, config.quota_bytes())?)
        } else {
            None
        };
        Ok(Self {
            config,
            store,
            frames: VecDeque::new(),
            poses: VecDeque::new(),
            covariances: VecDeque::new(),
            pose_frame_id: String::new(),
            last: None,
            pending: None,
            last_frame_t: None,
            pose_clock: 0,
            in_run: false,
            held_bytes: 0,
            over_quota_logged: false,
            store_error_logged: false,
            counts: CaptureCounts::default(),
        })
    }

    /// From the daemon's `[stages.config]` table.
    pub fn from_toml(table: &toml::Table) -> Result<Self, CaptureError> {
        Self::new(CaptureConfig::from_toml(table)?)
    }

    /// The counts so far.
    pub fn counts(&self) -> CaptureCounts {
        self.counts
    }

    fn ns(s: f64) -> u64 {
        (s * 1e9) as u64
    }

    fn on_pose(&mut self, p: &pb::Pose2D, out: &mut Outputs) -> Result<(), StageError> {
        let pose = Pose::from(p);
        if self.pose_frame_id != p.frame_id {
            self.pose_frame_id.clone_from(&p.frame_id);
        }
        if self.poses.back().is_some_and(|b| b.t_ns >= pose.t_ns) {
            return Ok(()); // out of order or repeated: not a new pose
        }
        self.poses.push_back(pose);
        self.covariances.push_back(p.covariance.clone());
        self.pose_clock = pose.t_ns;
        self.trim_frames();
        let keep = Self::ns(self.config.buffer_s + self.config.max_wait_s + 1.0);
        while self.poses.front().is_some_and(|f| f.t_ns + keep < pose.t_ns) {
            self.poses.pop_front();
            self.covariances.pop_front();
        }
        let fire = match &self.last {
            None => self.config.capture_at_start,
            Some(l) => {
                let d = (pose.x - l.x).hypot(pose.y - l.y);
                let turn = wrap_angle(pose.yaw - l.yaw).abs();
                d >= self.config.distance_m || turn >= self.config.angle_deg.to_radians()
            }
        };
        if self.last.is_none() && !self.config.capture_at_start {
            self.last = Some(pose);
        }
        if fire {
            self.last = Some(pose);
            self.counts.triggers += 1;
            // a previous trigger still waiting takes the best frame it has
            self.resolve(out, true)?;
            self.pending = Some(Trigger { t_ns: pose.t_ns });
            self.resolve(out, false)?;
        }
        self.expire(out)
    }

    fn on_frame(
        &mut self,
        h: &piggyback_proto::shm::FrameHeader,
        data: &[u8],
        out: &mut Outputs,
    ) -> Result<(), StageError> {
        if self.frames.back().is_some_and(|b| b.t_ns >= h.t_ns) {
            return Ok(());
        }
        self.held_bytes += data.len();
        self.frames.push_back(Held {
            t_ns: h.t_ns,
            seq: h.seq,
            encoding: h.encoding,
            data: data.to_vec(),
        });
        self.trim_frames();
        self.resolve(out, false)?;
        self.expire(out)
    }

    /// Frames more than `buffer_s` behind the pose clock can no longer be a trigger's nearest;
    /// frames ahead of it are kept (the poses catch up), up to `max_buffer_mb`. Between runs
    /// the clock is the newest frame's.
    fn trim_frames(&mut self) {
        let keep = Self::ns(self.config.buffer_s);
        let cap = (self.config.max_buffer_mb * 1e6) as usize;
        let clock = match (self.in_run, self.frames.back()) {
            (false, Some(f)) => f.t_ns,
            _ => self.pose_clock,
        };
        loop {
            let stale =
                self.frames.len() > 2 && self.frames.front().is_some_and(|f| f.t_ns + keep < clock);
            let full = self.held_bytes > cap && self.frames.len() > 1;
            if !(stale || full) {
                break;
            }
            if let Some(f) = self.frames.pop_front() {
                self.held_bytes -= f.data.len();
            }
        }
    }

    /// A pending trigger whose wait has passed on the pose clock takes the best frame there is.
    fn expire(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        if let Some(t) = self.pending
            && self.pose_clock > t.t_ns + Self::ns(self.config.max_wait_s)
        {
            return self.resolve(out, true);
        }
        Ok(())
    }

    /// Captures for the pending trigger once a frame at or after it is in (or `force`).
    fn resolve(&mut self, out: &mut Outputs, force: bool) -> Result<(), StageError> {
        let Some(trig) = self.pending else { return Ok(()) };
        let after = self.frames.iter().position(|f| f.t_ns >= trig.t_ns);
        if after.is_none() && !force {
            return Ok(());
        }
        self.pending = None;
        let before = match after {
            Some(0) => None,
            Some(i) => Some(i - 1),
            None => self.frames.len().checked_sub(1),
        };
        let dist = |i: usize| self.frames[i].t_ns.abs_diff(trig.t_ns);
        let best = match (before, after) {
            (Some(b), Some(a)) => Some(if dist(a) < dist(b) { a } else { b }),
            (b, a) => b.or(a),
        };
        let Some(i) = best.filter(|&i| dist(i) <= Self::ns(self.config.max_frame_age_s)) else {
            self.counts.missed += 1;
            tracing::debug!(trigger_ns = trig.t_ns, "capture: no frame near the trigger");
            return Ok(());
        };
        if self.last_frame_t == Some(self.frames[i].t_ns) {
            self.counts.repeated_frame += 1;
            return Ok(());
        }
        self.capture(i, trig, out)
    }

    fn capture(&mut self, i: usize, trig: Trigger, out: &mut Outputs) -> Result<(), StageError> {
        let f = &self.frames[i];
        let (frame_t, frame_seq) = (f.t_ns, f.seq);
        self.last_frame_t = Some(frame_t);
        let poses = self.poses.make_contiguous();
        let pose = interpolate(poses, frame_t, Self::ns(self.config.max_frame_age_s))
            .or_else(|| interpolate(poses, trig.t_ns, 0))
            .unwrap_or(Pose { t_ns: frame_t, x: 0.0, y: 0.0, yaw: 0.0 });
        // the covariance of the first pose at or after the frame (the last one before it when
        // none is): what the loop closure's live solve weighs the capture's pose by
        let at = poses.partition_point(|p| p.t_ns < frame_t).min(poses.len().saturating_sub(1));
        let covariance = self.covariances.get(at).cloned().unwrap_or_default();
        let run_id = out.run_id().to_string();
        let (mut image, mut sha256) = (String::new(), String::new());
        if let Some(store) = &mut self.store {
            let ext = match pb::ImageEncoding::try_from(f.encoding as i32) {
                Ok(pb::ImageEncoding::Png) => "png",
                _ => "jpg",
            };
            match store.put(&run_id, &f.data, ext) {
                Ok(Stored::Image { path, sha256: h, new_bytes }) => {
                    self.counts.stored += 1;
                    self.counts.stored_bytes += new_bytes;
                    image = path;
                    sha256 = h;
                }
                Ok(Stored::OverQuota { sha256: h }) => {
                    self.counts.over_quota += 1;
                    sha256 = h;
                    if !self.over_quota_logged {
                        self.over_quota_logged = true;
                        tracing::warn!(
                            run = run_id,
                            dir = %store.root().display(),
                            used_bytes = store.used_bytes(),
                            quota_mb = self.config.quota_mb,
                            "capture store full: captures are published without their image until space is freed (nothing is deleted)"
                        );
                    }
                }
                Err(e) => {
                    // a full disk fails every later capture the same way: said once per run,
                    // counted always (the figure `store_errors`)
                    self.counts.store_errors += 1;
                    if !self.store_error_logged {
                        self.store_error_logged = true;
                        tracing::error!(
                            run = run_id,
                            frame_ns = frame_t,
                            "capture image not stored: {e}; captures are published without \
                             their image while the store fails (counted, said once per run)"
                        );
                    }
                }
            }
        }
        self.counts.captures += 1;
        let msg = pb::Capture {
            id: frame_t,
            t_ns: out.now_ns(),
            pose: Some(pb::Pose2D {
                t_ns: frame_t,
                x: pose.x,
                y: pose.y,
                yaw: pose.yaw,
                covariance,
                frame_id: self.pose_frame_id.clone(),
                yaw_rate_bias: None,
            }),
            frame_t_ns: frame_t,
            frame_seq,
            run_id,
            image,
            sha256,
        };
        let t = out.now_ns();
        out.publish(&names::CAPTURE, t, &msg)
    }

    fn reset_run(&mut self) {
        self.last = None;
        self.pending = None;
        self.poses.clear();
        self.covariances.clear();
        self.over_quota_logged = false;
        self.store_error_logged = false;
    }
}

impl Stage for CaptureStage {
    fn inputs(&self) -> Inputs {
        Inputs { imu: false, frames: true, streams: vec![&names::POSE], imu_rate_hz: None }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        vec![OutputDecl::new(&names::CAPTURE)]
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Output { stream, data, .. } if stream.name == names::POSE.name => {
                let p = pb::Pose2D::decode(*data).map_err(StageError::sample)?;
                if out.run_id().is_empty() {
                    // between runs (live, the odometry's last poses of a run may come after
                    // its end): the robot rests on its dock, nothing to capture
                    return Ok(());
                }
                self.on_pose(&p, out)
            }
            Event::Frame { header, data } => self.on_frame(header, data, out),
            Event::Run(r) if r.kind == RunKind::Started => {
                self.reset_run();
                self.in_run = true;
                Ok(())
            }
            Event::Run(r) if r.kind.is_end() => {
                // the last trigger of the run takes the best frame it has
                let res = self.resolve(out, true);
                self.reset_run();
                self.in_run = false;
                self.trim_frames();
                res
            }
            _ => Ok(()),
        }
    }

    fn health(&self) -> Health {
        let c = &self.counts;
        let mut figures = vec![
            ("captures".to_string(), c.captures as f64),
            ("captures_stored".to_string(), c.stored as f64),
            ("captures_over_quota".to_string(), c.over_quota as f64),
            ("triggers_missed".to_string(), c.missed as f64),
            ("store_errors".to_string(), c.store_errors as f64),
        ];
        if let Some(s) = &self.store {
            figures.push(("store_used_mb".to_string(), s.used_bytes() as f64 / 1e6));
        }
        Health { last_error: None, figures }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use piggyback_proto::shm::FrameHeader;
    use piggyback_sdk::harness::Harness;
    use std::f64::consts::PI;

    const FRAME_NS: u64 = 100_000_000; // 10 Hz

    fn config(dir: &std::path::Path) -> CaptureConfig {
        CaptureConfig { dir: dir.to_path_buf(), ..CaptureConfig::default() }
    }

    fn pose(t_ns: u64, x: f64, yaw: f64) -> pb::Pose2D {
        pb::Pose2D { t_ns, x, y: 0.0, yaw, frame_id: "odom".into(), ..Default::default() }
    }

    fn frame(t_ns: u64) -> (FrameHeader, Vec<u8>) {
        let h = FrameHeader {
            t_ns,
            seq: t_ns / FRAME_NS,
            width: 4,
            height: 3,
            encoding: pb::ImageEncoding::Jpeg as u32,
            _reserved: 0,
        };
        (h, format!("jpeg at {t_ns}").into_bytes())
    }

    /// Drives poses at 10 Hz (offset by 37 ms from the frames, which are 10 Hz too) from
    /// `motion(t_s) -> (x, yaw)`; returns the captures.
    fn drive(
        h: &mut Harness,
        seconds: f64,
        motion: impl Fn(f64) -> (f64, f64),
    ) -> Vec<pb::Capture> {
        let mut caps = Vec::new();
        h.run_event("r1", RunKind::Started, 0).unwrap();
        let n = (seconds * 10.0) as u64;
        for k in 0..=n {
            let tf = k * FRAME_NS;
            let (fh, data) = frame(tf);
            for p in h.frame(fh, &data).unwrap() {
                caps.push(p.decode().unwrap());
            }
            let tp = tf + 37_000_000;
            let (x, yaw) = motion(tp as f64 * 1e-9);
            for p in h.output(&names::POSE, tp, &pose(tp, x, yaw)).unwrap() {
                caps.push(p.decode().unwrap());
            }
        }
        for p in h.run_event("r1", RunKind::Ended, n * FRAME_NS + 50_000_000).unwrap() {
            caps.push(p.decode().unwrap());
        }
        caps
    }

    /// The trigger rule computed independently: the times of the poses that trigger.
    fn reference_triggers(seconds: f64, motion: impl Fn(f64) -> (f64, f64)) -> Vec<u64> {
        let mut out = Vec::new();
        let mut last: Option<(f64, f64)> = None;
        for k in 0..=(seconds * 10.0) as u64 {
            let tp = k * FRAME_NS + 37_000_000;
            let (x, yaw) = motion(tp as f64 * 1e-9);
            let fire = last.is_none_or(|(lx, ly)| {
                (x - lx).abs() >= 1.0 || wrap_angle(yaw - ly).abs() >= 90f64.to_radians()
            });
            if fire {
                out.push(tp);
                last = Some((x, yaw));
            }
        }
        out
    }

    #[test]
    fn a_straight_ten_metre_run_captures_every_metre() {
        let d = tempfile::tempdir().unwrap();
        let mut h = Harness::new(Box::new(CaptureStage::new(config(d.path())).unwrap())).unwrap();
        // 0.3 m/s for 10 m
        let motion = |t: f64| ((0.3 * t).min(10.0), 0.0);
        let caps = drive(&mut h, 10.0 / 0.3 + 1.0, motion);
        // the start, then every metre driven since the last capture (each trigger is the first
        // pose past the metre, so the captures creep ahead by up to one pose step, 3 cm)
        assert!((10..=11).contains(&caps.len()), "{} captures", caps.len());
        assert!(caps[0].pose.as_ref().unwrap().x < 0.05);
        for w in caps.windows(2) {
            let step = w[1].pose.as_ref().unwrap().x - w[0].pose.as_ref().unwrap().x;
            assert!((0.97..1.06).contains(&step), "{step} m between captures");
        }
        for c in &caps {
            assert_eq!(c.id, c.frame_t_ns);
            assert_eq!(c.run_id, "r1");
            // the pose is the motion's at the frame's time (interpolated between the poses;
            // the first frame comes before the first pose, which stands for it)
            let want = motion(c.frame_t_ns as f64 * 1e-9).0;
            assert!((c.pose.as_ref().unwrap().x - want).abs() < 0.015, "{c:?}");
            // the image is stored, content addressed, and is the frame's bytes
            let bytes = std::fs::read(d.path().join(&c.image)).unwrap();
            assert_eq!(bytes, format!("jpeg at {}", c.frame_t_ns).into_bytes());
            assert!(c.image.ends_with(&format!("{}.jpg", c.sha256)));
        }
    }

    #[test]
    fn each_capture_is_within_one_frame_period_of_its_trigger() {
        let motion = |t: f64| (0.27 * t, 0.0);
        let d = tempfile::tempdir().unwrap();
        let mut h = Harness::new(Box::new(CaptureStage::new(config(d.path())).unwrap())).unwrap();
        let caps = drive(&mut h, 20.0, motion);
        let triggers = reference_triggers(20.0, motion);
        assert_eq!(caps.len(), triggers.len());
        for (c, t) in caps.iter().zip(&triggers) {
            // the nearest frame: at most half a period away (one period is the requirement)
            assert!(
                c.frame_t_ns.abs_diff(*t) <= FRAME_NS / 2,
                "frame {} trigger {t}",
                c.frame_t_ns
            );
        }
    }

    #[test]
    fn a_full_turn_in_place_captures_four() {
        let d = tempfile::tempdir().unwrap();
        let mut h = Harness::new(Box::new(CaptureStage::new(config(d.path())).unwrap())).unwrap();
        // 30 °/s for 11.9 s: one turn, ending short of 360°
        let motion = |t: f64| (0.0, wrap_angle((30.0 * t).to_radians()));
        let caps = drive(&mut h, 11.9, motion);
        assert_eq!(caps.len(), 4, "{caps:?}");
        for (i, c) in caps.iter().enumerate() {
            let yaw = c.pose.as_ref().unwrap().yaw;
            // a quarter turn apart, give or take one pose step (3°) and the frame's offset
            let want = wrap_angle(i as f64 * PI / 2.0);
            assert!(wrap_angle(yaw - want).abs() < 5f64.to_radians(), "capture {i} at {yaw}");
            let at_frame = motion(c.frame_t_ns as f64 * 1e-9).1;
            assert!(wrap_angle(yaw - at_frame).abs() < 1.5f64.to_radians(), "{c:?}");
        }
    }

    #[test]
    fn no_frames_no_captures_and_every_trigger_counted_missed() {
        let d = tempfile::tempdir().unwrap();
        let mut h = Harness::new(Box::new(CaptureStage::new(config(d.path())).unwrap())).unwrap();
        h.run_event("r1", RunKind::Started, 0).unwrap();
        for k in 0..100u64 {
            let t = k * FRAME_NS;
            assert!(h.output(&names::POSE, t, &pose(t, 0.1 * k as f64, 0.0)).unwrap().is_empty());
        }
        assert!(h.run_event("r1", RunKind::Ended, 100 * FRAME_NS).unwrap().is_empty());
        let missed =
            h.stage().health().figures.iter().find(|(k, _)| k == "triggers_missed").unwrap().1;
        // the start and every metre of the 9.9 m
        assert_eq!(missed, 10.0);
    }

    #[test]
    fn a_full_store_still_publishes_captures_and_keeps_its_images() {
        let d = tempfile::tempdir().unwrap();
        // room for three of the ~14-byte test frames
        let cfg = CaptureConfig { quota_mb: 45e-6, ..config(d.path()) };
        let mut h = Harness::new(Box::new(CaptureStage::new(cfg).unwrap())).unwrap();
        let caps = drive(&mut h, 10.0 / 0.3, |t| ((0.3 * t).min(10.0), 0.0));
        assert!(caps.len() >= 10);
        let stored: Vec<_> = caps.iter().filter(|c| !c.image.is_empty()).collect();
        assert_eq!(stored.len(), 3, "{caps:?}");
        assert!(caps.iter().all(|c| c.sha256.len() == 64));
        for c in stored {
            assert!(d.path().join(&c.image).exists());
        }
    }

    #[test]
    fn store_off_publishes_captures_without_writing() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("never");
        let cfg = CaptureConfig { store: false, dir: root.clone(), ..CaptureConfig::default() };
        let mut h = Harness::new(Box::new(CaptureStage::new(cfg).unwrap())).unwrap();
        let caps = drive(&mut h, 5.0, |t| (0.3 * t, 0.0));
        assert!(caps.len() >= 2);
        assert!(caps.iter().all(|c| c.image.is_empty()));
        assert!(!root.exists());
    }
}
