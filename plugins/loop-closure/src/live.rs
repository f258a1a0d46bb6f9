//! The landmarks' live solve (issue 25): during a run, the run so far is corrected by its
//! products as landmarks — the end solve's graph without the dock ([`crate::refine_live`]) — and
//! published while the robot drives: the corrected run on `trajectory_live` (frame `map`, not yet
//! loop-closed) and REP-105's `map → odom` on `map_odom`, which takes the odometry's live `odom`
//! poses into `map` until the next solve. At the run's end the stage's full solve with the dock
//! constraints replaces it.
//!
//! **When** ([`LiveRun::on_capture`]): a solve is due after every `live_every_captures` captures
//! and at least `live_interval_of_run` of the run so far after the previous one. A solve costs
//! about the run's length (its nodes), so the second rule bounds the solves' share of a core
//! however long the run (`benches/landmarks.rs`: 0.33 % of a core over a 30-minute run, 1.05 %
//! over an hour, release).
//!
//! **The path is the captures' poses**: each capture carries the odometry's pose at its frame
//! (with the odometry's covariance there), and the live graph's nodes are those poses (a capture every metre and quarter turn: about
//! the end solve's 1 Hz node rate), the odometry between two captures one factor. The stage does
//! not read the odometry's 10 Hz `pose` stream: a stage waiting with a full queue of poses for
//! the captures that need those poses would stall the odometry until the bus drops one.
//!
//! **Live equals replay**: what a solve sees is a function of the data alone, never of when it
//! arrived. A solve due at the K-th capture covers the first K captures (the sighting feed hands
//! them over in capture order), their poses and sightings.

use piggyback_proto::pb;

use crate::Report;
use crate::config::{LoopClosureConfig, LoopClosureError};
use crate::landmarks::Sighting;

/// Poses of one run kept for the live solve, at most (above, 5.5 h at 10 Hz, the live solve
/// stops for the run; the end solve reads the odometry's trajectory and is not affected).
pub const MAX_POSES: usize = 200_000;

/// A run under way, as the live solve sees it: its poses, its captures' sightings, and what
/// was solved.
#[derive(Debug)]
pub struct LiveRun {
    run_id: String,
    poses: Vec<pb::Pose2D>,
    /// The captures taken, in order: frame time, and the sightings' count once its own are in.
    captures: Vec<(u64, usize)>,
    sightings: Vec<Sighting>,
    /// The run's start, ns.
    start_ns: u64,
    /// Captures covered by the last solve scheduled, and its frame time.
    scheduled: (usize, Option<u64>),
    /// The solves due (the captures each covers), in order.
    due: std::collections::VecDeque<usize>,
    /// Solves run.
    solves: u64,
    full: bool,
}

/// What one live solve publishes.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveSolution {
    /// The last pose solved: the outputs' stamp.
    pub t_ns: u64,
    /// The run so far, corrected (frame `map`, `refined` false).
    pub trajectory: pb::Trajectory,
    /// `map → odom` at `t_ns`: the odom frame's origin and heading in `map`.
    pub map_odom: pb::Pose2D,
    /// The solve's report (decision `not-closed`: no dock during a run).
    pub report: Report,
}

impl LiveRun {
    /// A run that started at `start_ns`.
    pub fn new(run_id: &str, start_ns: u64) -> Self {
        Self {
            run_id: run_id.to_string(),
            poses: Vec::new(),
            captures: Vec::new(),
            sightings: Vec::new(),
            start_ns,
            scheduled: (0, None),
            due: std::collections::VecDeque::new(),
            solves: 0,
            full: false,
        }
    }

    /// The run's id.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// Solves run so far.
    pub fn solves(&self) -> u64 {
        self.solves
    }

    /// An odometry pose of the run (one before the run's start or out of time order, or not
    /// finite, is dropped).
    fn on_pose(&mut self, p: pb::Pose2D) {
        if !(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite())
            || p.t_ns < self.start_ns
            || self.poses.last().is_some_and(|q| p.t_ns <= q.t_ns)
        {
            return;
        }
        if self.poses.len() >= MAX_POSES {
            if !self.full {
                tracing::warn!(
                    run = self.run_id,
                    poses = MAX_POSES,
                    "loop closure: the run is too long for the live solve; it stops until the run's end"
                );
                self.full = true;
            }
            return;
        }
        self.poses.push(p);
    }

    /// A capture of the run, taken at `frame_t_ns` at the odometry's `pose`, with its
    /// sightings; decides whether a solve is due (see the module docs).
    pub fn on_capture(
        &mut self,
        frame_t_ns: u64,
        pose: Option<&pb::Pose2D>,
        sightings: impl IntoIterator<Item = Sighting>,
        cfg: &LoopClosureConfig,
    ) {
        if let Some(p) = pose {
            self.on_pose(pb::Pose2D { t_ns: frame_t_ns, ..p.clone() });
        }
        if self.full {
            return;
        }
        self.sightings.extend(sightings);
        self.captures.push((frame_t_ns, self.sightings.len()));
        let l = &cfg.landmarks;
        if l.live_every_captures == 0 {
            return;
        }
        let k = self.captures.len();
        let since = frame_t_ns.saturating_sub(self.scheduled.1.unwrap_or(self.start_ns)) as f64;
        let run = frame_t_ns.saturating_sub(self.start_ns) as f64;
        if k - self.scheduled.0 >= l.live_every_captures && since >= l.live_interval_of_run * run {
            self.scheduled = (k, Some(frame_t_ns));
            self.due.push_back(k);
        }
    }

    /// Whether a solve is due.
    pub fn ready(&self) -> bool {
        !self.due.is_empty()
    }

    /// Runs the next due solve if [`Self::ready`]: `Ok(None)` when none was, or when the
    /// landmarks applied nothing (too few seen twice yet).
    pub fn solve(
        &mut self,
        cfg: &LoopClosureConfig,
    ) -> Result<Option<LiveSolution>, LoopClosureError> {
        let Some(k) = self.due.pop_front() else { return Ok(None) };
        let (t_k, n_sightings) = self.captures[k - 1];
        let upto = self.poses.partition_point(|p| p.t_ns <= t_k);
        let poses = &self.poses[..upto];
        if poses.len() < 3 {
            return Ok(None);
        }
        self.solves += 1;
        let refined = crate::refine_live(poses, &self.sightings[..n_sightings], cfg)?;
        let r = refined.report;
        if !r.applied() {
            return Ok(None);
        }
        let (Some(o), Some(c)) = (poses.last(), refined.poses.last()) else { return Ok(None) };
        let map_odom = map_to_odom(c, o, &cfg.frame_id);
        let trajectory = pb::Trajectory {
            run_id: self.run_id.clone(),
            poses: refined.poses,
            refined: false,
            camera_yaw_rad: r.calibration.map_or(0.0, |c| c.camera_yaw_rad),
            depth_scale: r.calibration.map_or(0.0, |c| c.depth_scale),
        };
        Ok(Some(LiveSolution { t_ns: o.t_ns, trajectory, map_odom, report: r }))
    }
}

/// `map → odom` from one pose in both frames (`corrected` in `map`, `odom` as the odometry gave
/// it): the transform `T` with `corrected = T ∘ odom`, as a pose in frame `frame_id`.
pub fn map_to_odom(corrected: &pb::Pose2D, odom: &pb::Pose2D, frame_id: &str) -> pb::Pose2D {
    let yaw = piggyback_proto::geometry::wrap_angle(corrected.yaw - odom.yaw);
    let (s, c) = yaw.sin_cos();
    pb::Pose2D {
        t_ns: odom.t_ns,
        x: corrected.x - (c * odom.x - s * odom.y),
        y: corrected.y - (s * odom.x + c * odom.y),
        yaw,
        covariance: Vec::new(),
        frame_id: frame_id.to_string(),
        yaw_rate_bias: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(t_ns: u64, x: f64, y: f64, yaw: f64) -> pb::Pose2D {
        pb::Pose2D { t_ns, x, y, yaw, ..Default::default() }
    }

    #[test]
    fn map_to_odom_takes_the_odom_pose_onto_the_corrected_one() {
        let (o, c) = (pose(5, 2.0, -1.0, 0.4), pose(5, 2.3, -0.6, 0.55));
        let t = map_to_odom(&c, &o, "map");
        // T ∘ o
        let (s, co) = t.yaw.sin_cos();
        let x = t.x + co * o.x - s * o.y;
        let y = t.y + s * o.x + co * o.y;
        assert!((x - c.x).abs() < 1e-12 && (y - c.y).abs() < 1e-12, "{x} {y}");
        assert!((t.yaw + o.yaw - c.yaw).abs() < 1e-12);
        assert_eq!((t.t_ns, t.frame_id.as_str()), (5, "map"));
    }

    fn cfg(every: usize, share: f64) -> LoopClosureConfig {
        let mut c = LoopClosureConfig::default();
        c.landmarks.enabled = true;
        c.landmarks.live_every_captures = every;
        c.landmarks.live_interval_of_run = share;
        c
    }

    #[test]
    fn a_solve_is_due_every_n_captures_and_a_share_of_the_run() {
        let c = cfg(2, 0.5);
        let mut run = LiveRun::new("r", 0);
        // captures at 1, 2, 3, ... s
        let s = |k: u64| k * 1_000_000_000;
        let at = pose(0, 0.0, 0.0, 0.0);
        run.on_capture(s(1), Some(&at), [], &c);
        assert!(!run.ready());
        run.on_capture(s(2), Some(&at), [], &c);
        assert_eq!(run.due, [2]);
        // too few poses, nothing applied, but done
        assert_eq!(run.solve(&c).unwrap(), None);
        assert!(!run.ready());
        // two captures more, but half the run (2 s of 4) has not passed
        run.on_capture(s(3), Some(&at), [], &c);
        run.on_capture(s(3) + 1, None, [], &c);
        assert!(!run.ready());
        run.on_capture(s(4), Some(&at), [], &c);
        assert_eq!(run.due, [5]);
        // the captures' poses at their frames' times; the one without a pose is skipped
        let t: Vec<u64> = run.poses.iter().map(|p| p.t_ns).collect();
        assert_eq!(t, [s(1), s(2), s(3), s(4)]);
    }

    #[test]
    fn out_of_order_and_non_finite_poses_are_dropped() {
        let mut run = LiveRun::new("r", 0);
        run.on_pose(pose(2, 0.0, 0.0, 0.0));
        run.on_pose(pose(1, 0.0, 0.0, 0.0));
        run.on_pose(pose(2, 0.0, 0.0, 0.0));
        run.on_pose(pose(3, f64::NAN, 0.0, 0.0));
        assert_eq!(run.poses.len(), 1);
    }
}
