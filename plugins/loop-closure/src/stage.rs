//! The loop-closure stage (`kind = "loop-closure"`): a run's odometry trajectory in, the
//! refined trajectory out on `trajectory_refined` when the run ended on its dock.
//!
//! The odometry publishes a run's `pb::Trajectory` when the run ends, and the run's end
//! reaches this stage as an [`Event::Run`]; live, the two may arrive in either order (the
//! trajectory comes through the bus, the event from the daemon), so the stage keeps both per
//! run id and acts once both are in:
//!
//! * `Docked`: refine ([`crate::refine`]) and publish `Trajectory { refined: true }` at the
//!   event's time; the report is logged;
//! * `Ended` / `Aborted`: nothing to close — the robot is not back at its start — logged as
//!   skipped (this needs no trajectory, so it is decided on the event).
//!
//! With `[landmarks] enabled`, the stage also reads the captures, the camera's calibration and
//! their names and depth (recorded, or the perception stage's), and refines each docked run with
//! its products as landmarks ([`crate::refine_with`], [`crate::landmarks`]) — and each run that
//! ended away from its dock too, with the landmarks alone ([`crate::refine_away`]).
//!
//! With `[landmarks] live_every_captures` too, the stage corrects the run while it is under way
//! ([`crate::live`], the path of the captures' poses): the run so far on `trajectory_live` and
//! `map → odom` on `map_odom` after every few captures.
//!
//! A refinement that fails is a rejected event ([`StageError::Sample`]): the stage goes on.
//! Memory stays bounded: a run is forgotten once handled (its id kept in a short list, so that
//! its late other half is dropped), and at most [`MAX_PENDING`] half-complete runs are kept.

use std::collections::VecDeque;

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_sdk::{Event, Health, Inputs, OutputDecl, Outputs, RunKind, Stage, StageError};
use prost::Message;

use crate::config::{LoopClosureConfig, LoopClosureError};

/// Runs waiting for their other half, at most.
pub const MAX_PENDING: usize = 4;
/// Handled run ids remembered (to drop a late trajectory or event of a handled run).
const DONE_MEMORY: usize = 16;

struct Pending {
    run_id: String,
    poses: Option<Vec<pb::Pose2D>>,
    /// The run's end: kind and time.
    end: Option<(RunKind, u64)>,
    /// Why it ended (the segmenter's reason).
    end_reason: String,
}

/// The daemon stage: `trajectory` (or `trajectory_smoothed`) in, `trajectory_refined` out.
pub struct LoopClosureStage {
    config: LoopClosureConfig,
    pending: VecDeque<Pending>,
    done: VecDeque<String>,
    /// With landmarks: the captures' sightings, and per run those taken so far.
    feed: Option<piggyback_mapping::sightings::SightingFeed>,
    sightings: VecDeque<(String, Vec<crate::landmarks::Sighting>)>,
    /// The run under way, for the live solve (`landmarks.live_every_captures`).
    live: Option<crate::live::LiveRun>,
    live_counts: LiveCounts,
}

/// The live solve's figures, for the stage's health.
#[derive(Debug, Default)]
struct LiveCounts {
    solves: u64,
    published: u64,
    failed: u64,
    last_elapsed_s: f64,
    total_elapsed_s: f64,
}

impl LoopClosureStage {
    /// A stage with `config` (validated).
    pub fn new(config: LoopClosureConfig) -> Result<Self, LoopClosureError> {
        config.validate()?;
        let l = &config.landmarks;
        let feed = l.enabled.then(|| {
            // names without boxes at the mapping stage's default sampling of the depth map
            let stride = piggyback_mapping::config::MappingConfig::default().image_stride;
            piggyback_mapping::sightings::SightingFeed::new(l.names, l.depth, l.max_depth_m, stride)
        });
        Ok(Self {
            config,
            pending: VecDeque::new(),
            done: VecDeque::new(),
            feed,
            sightings: VecDeque::new(),
            live: None,
            live_counts: LiveCounts::default(),
        })
    }

    fn live_enabled(&self) -> bool {
        self.feed.is_some() && self.config.landmarks.live_every_captures > 0
    }

    /// Runs the live solve when one is due and ready, and publishes what it corrected. A solve
    /// that fails is logged and counted; the run goes on (its end solve is unaffected).
    fn live_step(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        while self.live.as_ref().is_some_and(|r| r.ready()) {
            self.live_solve(out)?;
        }
        Ok(())
    }

    fn live_solve(&mut self, out: &mut Outputs) -> Result<(), StageError> {
        let Some(run) = self.live.as_mut() else { return Ok(()) };
        let solved = run.solve(&self.config);
        let run_id = run.run_id().to_string();
        self.live_counts.solves += 1;
        let sol = match solved {
            Ok(Some(sol)) => sol,
            Ok(None) => return Ok(()),
            Err(e) => {
                self.live_counts.failed += 1;
                tracing::warn!(run = run_id, "loop closure: the live solve failed: {e}");
                return Ok(());
            }
        };
        let r = &sol.report;
        self.live_counts.published += 1;
        self.live_counts.last_elapsed_s = r.elapsed_s;
        self.live_counts.total_elapsed_s += r.elapsed_s;
        tracing::debug!(
            run = run_id,
            poses = sol.trajectory.poses.len(),
            landmarks = r.landmarks,
            landmark_sightings = r.landmark_sightings,
            iterations = r.iterations,
            speed_scale = r.calibration.map_or(1.0, |c| c.speed_scale),
            map_odom_x = sol.map_odom.x,
            map_odom_y = sol.map_odom.y,
            map_odom_yaw = sol.map_odom.yaw,
            elapsed_s = r.elapsed_s,
            "loop closure: live solve"
        );
        out.publish(&names::TRAJECTORY_LIVE, sol.t_ns, &sol.trajectory)?;
        out.publish(&names::MAP_ODOM, sol.t_ns, &sol.map_odom)
    }

    /// From the daemon's `[stages.config]` table.
    pub fn from_toml(table: &toml::Table) -> Result<Self, LoopClosureError> {
        Self::new(LoopClosureConfig::from_toml(table)?)
    }

    /// The configuration.
    pub fn config(&self) -> &LoopClosureConfig {
        &self.config
    }

    /// Runs waiting for their trajectory or their end.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    fn entry(&mut self, run_id: &str) -> Option<&mut Pending> {
        if self.done.iter().any(|d| d == run_id) {
            return None;
        }
        if let Some(i) = self.pending.iter().position(|p| p.run_id == run_id) {
            return self.pending.get_mut(i);
        }
        if self.pending.len() >= MAX_PENDING
            && let Some(old) = self.pending.pop_front()
        {
            tracing::warn!(
                run = old.run_id,
                has_trajectory = old.poses.is_some(),
                has_end = old.end.is_some(),
                "loop closure: forgot a run that never got both its trajectory and its end"
            );
        }
        self.pending.push_back(Pending {
            run_id: run_id.to_string(),
            poses: None,
            end: None,
            end_reason: String::new(),
        });
        self.pending.back_mut()
    }

    fn mark_done(&mut self, run_id: &str) {
        self.pending.retain(|p| p.run_id != run_id);
        if self.done.len() >= DONE_MEMORY {
            self.done.pop_front();
        }
        self.done.push_back(run_id.to_string());
    }

    /// Tests, refines and publishes when both halves of a run are in (a docked run, or with
    /// landmarks any): the run report on `closure` always, the refined trajectory when a
    /// constraint was applied.
    fn try_close(&mut self, run_id: &str, out: &mut Outputs) -> Result<(), StageError> {
        let Some(i) = self.pending.iter().position(|p| p.run_id == run_id) else { return Ok(()) };
        let p = &self.pending[i];
        let (Some(_), Some((kind, t_ns))) = (&p.poses, p.end) else { return Ok(()) };
        let end_reason = p.end_reason.clone();
        let poses = self.pending.remove(i).and_then(|p| p.poses).unwrap_or_default();
        self.mark_done(run_id);
        self.take_sightings();
        let mut seen = match self.sightings.iter().position(|(r, _)| r == run_id) {
            Some(k) => self.sightings.remove(k).map(|(_, v)| v).unwrap_or_default(),
            None => Vec::new(),
        };
        seen.sort_by_key(|s| (s.t_ns, s.capture));
        let end_kind = kind.as_str();
        let refined = match kind {
            RunKind::Docked => crate::refine_with(&poses, &seen, &self.config),
            _ => crate::refine_away(&poses, &seen, &self.config, end_kind),
        };
        let refined = match refined {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(run = run_id, "loop closure failed: {e}");
                let report = crate::skipped_report(
                    run_id,
                    t_ns,
                    end_kind,
                    self.config.method,
                    format!("refinement failed: {e}"),
                );
                out.publish(&names::CLOSURE, t_ns, &report)?;
                return Err(StageError::sample(e));
            }
        };
        if kind != RunKind::Docked && !refined.report.applied() {
            // nothing to close and no landmarks to correct it by: as without landmarks
            let reason = format!("{}; no landmarks", away_reason(kind, &end_reason));
            tracing::info!(run = run_id, "loop closure skipped: {reason}");
            let report = crate::skipped_report(run_id, t_ns, end_kind, self.config.method, reason);
            return out.publish(&names::CLOSURE, t_ns, &report);
        }
        let r = &refined.report;
        tracing::info!(
            run = run_id,
            method = r.method.as_str(),
            decision = r.verdict.decision.as_str(),
            poses = refined.poses.len(),
            frames = r.frames,
            iterations = r.iterations,
            gap_before_m = r.gap_before_m,
            gap_after_m = r.gap_after_m,
            final_loss = r.final_loss,
            down_weighted = r.down_weighted,
            landmarks = r.landmarks,
            landmark_sightings = r.landmark_sightings,
            speed_scale = r.calibration.map_or(1.0, |c| c.speed_scale),
            depth_scale = r.calibration.map_or(1.0, |c| c.depth_scale),
            elapsed_s = r.elapsed_s,
            "loop closure: {}",
            r.verdict.reason
        );
        out.publish(&names::CLOSURE, t_ns, &r.to_pb(run_id, t_ns, end_kind, poses.len()))?;
        if !r.applied() {
            return Ok(());
        }
        let msg = pb::Trajectory {
            run_id: run_id.to_string(),
            poses: refined.poses,
            refined: true,
            camera_yaw_rad: r.calibration.map_or(0.0, |c| c.camera_yaw_rad),
            depth_scale: r.calibration.map_or(0.0, |c| c.depth_scale),
        };
        out.publish(&names::TRAJECTORY_REFINED, t_ns, &msg)
    }

    /// Moves the sightings the feed has ready into their runs.
    fn take_sightings(&mut self) {
        let Some(feed) = self.feed.as_mut() else { return };
        for c in feed.take() {
            let k = match self.sightings.iter().position(|(r, _)| *r == c.run_id) {
                Some(k) => k,
                None => {
                    if self.sightings.len() > MAX_PENDING {
                        self.sightings.pop_front();
                    }
                    self.sightings.push_back((c.run_id.clone(), Vec::new()));
                    self.sightings.len() - 1
                }
            };
            let seen: Vec<_> = c
                .items
                .into_iter()
                .map(|(name, p)| crate::landmarks::Sighting {
                    t_ns: c.frame_t_ns,
                    capture: c.capture,
                    name,
                    point: nalgebra::Vector2::new(p.x, p.y),
                })
                .collect();
            if let Some(run) = self.live.as_mut().filter(|r| r.run_id() == c.run_id) {
                run.on_capture(c.frame_t_ns, c.pose.as_ref(), seen.iter().cloned(), &self.config);
            }
            self.sightings[k].1.extend(seen);
        }
    }
}

impl Stage for LoopClosureStage {
    fn inputs(&self) -> Inputs {
        let mut streams = vec![self.config.input.stream()];
        if let Some(f) = &self.feed {
            streams.extend_from_slice(f.streams());
        }
        Inputs { streams, ..Inputs::default() }
    }

    fn outputs(&self) -> Vec<OutputDecl> {
        let mut v =
            vec![OutputDecl::new(&names::TRAJECTORY_REFINED), OutputDecl::new(&names::CLOSURE)];
        if self.live_enabled() {
            v.push(OutputDecl::new(&names::TRAJECTORY_LIVE));
            v.push(OutputDecl::new(&names::MAP_ODOM));
        }
        v
    }

    fn health(&self) -> Health {
        let c = &self.live_counts;
        Health {
            last_error: None,
            figures: vec![
                ("live_solves".into(), c.solves as f64),
                ("live_published".into(), c.published as f64),
                ("live_failed".into(), c.failed as f64),
                ("live_last_solve_s".into(), c.last_elapsed_s),
                ("live_solve_s_total".into(), c.total_elapsed_s),
            ],
        }
    }

    fn on_event(&mut self, event: &Event<'_>, out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Output { stream, data, .. }
                if stream.name == self.config.input.stream().name =>
            {
                let traj = pb::Trajectory::decode(*data).map_err(StageError::sample)?;
                let run_id = traj.run_id.clone();
                if let Some(p) = self.entry(&run_id) {
                    p.poses = Some(traj.poses);
                    self.try_close(&run_id, out)?;
                }
                Ok(())
            }
            Event::Output { stream, data, .. }
                if self.feed.as_ref().is_some_and(|f| f.reads(stream)) =>
            {
                if let Some(f) = self.feed.as_mut() {
                    f.on_output(stream, data).map_err(StageError::sample)?;
                }
                self.take_sightings();
                self.live_step(out)
            }
            Event::Run(r) if r.kind == RunKind::Started => {
                if self.live_enabled() {
                    self.live = Some(crate::live::LiveRun::new(r.run_id, r.t_ns));
                }
                Ok(())
            }
            Event::Run(r) if r.kind.is_end() => {
                if self.live.as_ref().is_some_and(|l| l.run_id() == r.run_id) {
                    // the end solve takes over
                    self.live = None;
                }
                // without landmarks a run that did not dock has nothing to close
                if r.kind != RunKind::Docked && self.feed.is_none() {
                    if !self.done.iter().any(|d| d == r.run_id) {
                        let reason = away_reason(r.kind, r.reason);
                        tracing::info!(run = r.run_id, "loop closure skipped: {reason}");
                        self.mark_done(r.run_id);
                        let report = crate::skipped_report(
                            r.run_id,
                            r.t_ns,
                            r.kind.as_str(),
                            self.config.method,
                            reason,
                        );
                        out.publish(&names::CLOSURE, r.t_ns, &report)?;
                    }
                    return Ok(());
                }
                if let Some(p) = self.entry(r.run_id) {
                    p.end = Some((r.kind, r.t_ns));
                    p.end_reason = r.reason.to_string();
                    self.try_close(r.run_id, out)?;
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }
}

/// Why a run that did not end docked is not closed.
fn away_reason(kind: RunKind, why: &str) -> String {
    format!("run {} ({why}): not at rest near its start, no closure", kind.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;
    use piggyback_sdk::harness::Harness;

    /// A square of side 2 m at 10 Hz that misses its start by ~0.3 m.
    fn trajectory(run_id: &str) -> pb::Trajectory {
        let mut poses = Vec::new();
        let (mut x, mut y) = (0.0f64, 0.0f64);
        let mut t_ns = 0u64;
        for side in 0..4 {
            let yaw = side as f64 * std::f64::consts::FRAC_PI_2 + 0.02 * side as f64;
            for _ in 0..20 {
                // the filter's position variance grows 0.01 m²/s
                let var = 0.01 * t_ns as f64 * 1e-9;
                poses.push(pb::Pose2D {
                    t_ns,
                    x,
                    y,
                    yaw,
                    covariance: vec![var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 0.0025],
                    frame_id: "odom".into(),
                    yaw_rate_bias: None,
                });
                x += 0.1 * yaw.cos();
                y += 0.1 * yaw.sin();
                t_ns += 100_000_000;
            }
        }
        let var = 0.01 * t_ns as f64 * 1e-9;
        poses.push(pb::Pose2D {
            t_ns,
            x,
            y,
            yaw: 0.06,
            covariance: vec![var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, 0.0025],
            ..Default::default()
        });
        pb::Trajectory { run_id: run_id.into(), poses, ..Default::default() }
    }

    /// The pose graph pulling the end onto the start (σ 5 cm).
    fn stage() -> Harness {
        let mut cfg =
            LoopClosureConfig { method: crate::Method::PoseGraph, ..LoopClosureConfig::default() };
        cfg.pose_graph.dock_sigma_m = 0.05;
        Harness::new(Box::new(LoopClosureStage::new(cfg).unwrap())).unwrap()
    }

    fn check_refined(out: &[piggyback_sdk::stage::Published], run_id: &str, t_ns: u64, gap_m: f64) {
        assert_eq!(out.len(), 2, "{out:?}");
        assert_eq!(out[0].stream.name, names::CLOSURE.name);
        let report: pb::ClosureReport = out[0].decode().unwrap();
        assert_eq!((report.run_id.as_str(), report.end_kind.as_str()), (run_id, "docked"));
        assert!(
            ["closed", "position-only"].contains(&report.decision.as_str()),
            "{}",
            report.reason
        );
        assert_eq!(report.tests.len(), 3);
        assert!(report.tests.iter().all(|t| t.passed));
        assert_eq!(out[1].stream.name, names::TRAJECTORY_REFINED.name);
        assert_eq!(out[1].t_ns, t_ns);
        let t: pb::Trajectory = out[1].decode().unwrap();
        assert_eq!(t.run_id, run_id);
        assert!(t.refined);
        assert_eq!(t.poses.len(), trajectory(run_id).poses.len());
        assert!(t.poses.iter().all(|p| p.frame_id == "map"));
        let (a, b) = (&t.poses[0], &t.poses[t.poses.len() - 1]);
        assert!((a.x - b.x).hypot(a.y - b.y) < gap_m, "gap after {a:?} {b:?}");
    }

    #[test]
    fn trajectory_then_docked() {
        let mut h = stage();
        h.run_event("r1", RunKind::Started, 0).unwrap();
        let out = h.output(&names::TRAJECTORY, 8_000_000_000, &trajectory("r1")).unwrap();
        assert!(out.is_empty());
        let out = h.run_event("r1", RunKind::Docked, 8_100_000_000).unwrap();
        check_refined(&out, "r1", 8_100_000_000, 0.05);
        assert_eq!(h.driver().counters().sample_errors, 0);
    }

    #[test]
    fn docked_then_trajectory() {
        let mut h = stage();
        h.run_event("r2", RunKind::Started, 0).unwrap();
        assert!(h.run_event("r2", RunKind::Docked, 8_000_000_000).unwrap().is_empty());
        let out = h.output(&names::TRAJECTORY, 8_200_000_000, &trajectory("r2")).unwrap();
        // published at the run's end, not at the trajectory's arrival
        check_refined(&out, "r2", 8_000_000_000, 0.05);
    }

    #[test]
    fn the_default_stage_and_the_mlp_refine_too() {
        // the default pose graph holds the end position loosely (σ 3 m): the gap narrows
        let gap_before = {
            let p = &trajectory("m").poses;
            let (a, b) = (&p[0], &p[p.len() - 1]);
            (a.x - b.x).hypot(a.y - b.y)
        };
        let mlp = LoopClosureConfig { method: crate::Method::Mlp, ..LoopClosureConfig::default() };
        for (cfg, gap) in [(LoopClosureConfig::default(), gap_before), (mlp, 0.05)] {
            let s = LoopClosureStage::new(cfg).unwrap();
            let mut h = Harness::new(Box::new(s)).unwrap();
            h.run_event("m", RunKind::Started, 0).unwrap();
            h.output(&names::TRAJECTORY, 8_000_000_000, &trajectory("m")).unwrap();
            let out = h.run_event("m", RunKind::Docked, 8_100_000_000).unwrap();
            check_refined(&out, "m", 8_100_000_000, gap);
        }
    }

    /// The report alone, on `closure`.
    fn only_report(out: &[piggyback_sdk::stage::Published]) -> pb::ClosureReport {
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].stream.name, names::CLOSURE.name);
        out[0].decode().unwrap()
    }

    #[test]
    fn aborted_and_ended_runs_are_not_refined() {
        let mut h = stage();
        for (id, kind) in [("a", RunKind::Aborted), ("e", RunKind::Ended)] {
            h.run_event(id, RunKind::Started, 0).unwrap();
            assert!(h.output(&names::TRAJECTORY, 1, &trajectory(id)).unwrap().is_empty());
            let r = only_report(&h.run_event(id, kind, 2).unwrap());
            assert_eq!((r.decision.as_str(), r.end_kind.as_str()), ("skipped", kind.as_str()));
            assert!(r.reason.contains("not at rest near its start"), "{}", r.reason);
        }
        // the other order: the late trajectory of a handled run is dropped, not kept
        h.run_event("b", RunKind::Started, 3).unwrap();
        only_report(&h.run_event("b", RunKind::Aborted, 4).unwrap());
        assert!(h.output(&names::TRAJECTORY, 5, &trajectory("b")).unwrap().is_empty());
        assert_eq!(h.driver().counters().sample_errors, 0);
    }

    #[test]
    fn a_run_that_ends_facing_the_other_way_is_reported_not_refined() {
        let mut h = stage();
        h.run_event("t", RunKind::Started, 0).unwrap();
        let mut t = trajectory("t");
        if let Some(last) = t.poses.last_mut() {
            last.yaw = 3.0;
        }
        h.output(&names::TRAJECTORY, 8_000_000_000, &t).unwrap();
        let r = only_report(&h.run_event("t", RunKind::Docked, 8_100_000_000).unwrap());
        assert_eq!(r.decision, "not-closed");
        assert!(
            r.reason.contains("heading test") && r.reason.contains("not applied"),
            "{}",
            r.reason
        );
        assert!(!r.tests[1].passed);
    }

    #[test]
    fn pending_runs_are_bounded() {
        let mut s = LoopClosureStage::new(LoopClosureConfig::default()).unwrap();
        let mut out = Outputs::capture(&s.outputs());
        for i in 0..10 {
            let t = trajectory(&format!("r{i}"));
            let data = t.encode_to_vec();
            let header = piggyback_proto::shm::OutputHeader::at(i, i);
            s.on_event(
                &Event::Output { stream: &names::TRAJECTORY, header: &header, data: &data },
                &mut out,
            )
            .unwrap();
        }
        assert_eq!(s.pending(), MAX_PENDING);
    }

    #[test]
    fn a_failed_refinement_is_a_rejected_event() {
        let mut h = stage();
        h.run_event("short", RunKind::Started, 0).unwrap();
        let mut t = trajectory("short");
        t.poses.truncate(2);
        h.output(&names::TRAJECTORY, 1, &t).unwrap();
        let out = h.run_event("short", RunKind::Docked, 2).unwrap();
        assert_eq!(only_report(&out).decision, "skipped");
        assert_eq!(h.driver().counters().sample_errors, 1);
        assert!(h.driver().counters().last_error.contains("at least 3 poses"));
    }

    #[test]
    fn inputs_follow_the_config() {
        let t: toml::Table = "input = \"trajectory_smoothed\"".parse().unwrap();
        let s = LoopClosureStage::from_toml(&t).unwrap();
        assert_eq!(s.inputs().streams[0].name, names::TRAJECTORY_SMOOTHED.name);
        assert!(!s.inputs().imu);
    }
}
