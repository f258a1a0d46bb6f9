//! Run segmentation: where a cleaning run begins and ends in a stream of IMU samples and live
//! pose estimates — the one decision every host makes the same way (the daemon's live host,
//! [`live`], and the [`crate::replay`] engine offline), so a recording re-segments into the
//! runs the daemon announced.
//!
//! A commercial robot vacuum leaves its dock, cleans, and comes back to charge. From the phone
//! alone:
//!
//! * **rest** is the IMU at rest. Per sample, the deviations of the accelerometer and the gyro
//!   from their low-pass means (time constant `rest.tau_s`, as VQF's rest detector, Laidig & Seel
//!   2023) are averaged over the last `rest.window_s` (RMS). A robot driving straight at constant
//!   speed is told from one standing by its vibration only, and how much a robot shakes a phone
//!   varies from robot to robot, so the thresholds are relative: `rest.ratio` × the quietest
//!   window the input has had (the phone at rest on its dock), clamped to
//!   [`rest.acc_min_mps2`, `rest.acc_mps2`] and [`rest.gyr_dev_min_deg_s`, `rest.gyr_dev_deg_s`];
//!   and the gyro rate itself must stay below `rest.gyr_deg_s` (a turn on the spot at a constant
//!   rate does not deviate from its mean). Both for `rest.min_s`: rest. (Measured on simulated
//!   runs: the windowed deviations at rest are 0.015–0.05 m/s² and 0.08–0.17 °/s, while
//!   driving never below 0.066 m/s² and 0.3 °/s.) An input that begins in motion has no quiet
//!   window yet: until it has rested once, a very smooth robot may look at rest to it;
//! * a run **starts** at the first sample that is not at rest, after rest (on the dock), or at
//!   the first moving sample of an input that began in motion (said in the reason); after a
//!   run has ended, the next starts only after rest again;
//! * a run ends **docked** when the robot has been at rest for `dock_rest_s` (default 30 s) within
//!   `dock_radius_m + dock_radius_per_m × path length` of the run's start *by the live
//!   estimate* (the first pose of the run and the first pose of the rest stretch). Drift grows
//!   with the distance driven, so the radius does too: a run that drifted 5 m over 300 m still
//!   docks, a pause in the middle of the store does not;
//! * a **pause** mid-run (stuck, bumped, lifted, an operator stopping it) is rest away from the
//!   start, or shorter than `dock_rest_s`: not an end;
//! * an **end command** (`piggyback/<store>/<robot>/cmd/end`) ends the open run at the next
//!   sample: `docked` if the robot is at rest for `end_rest_min_s` near its start, else `ended`;
//! * the **end of the input** ends an open run: `docked` if at rest near the start, else
//!   `aborted` (not back at the dock, interrupted, or the input failed) — no loop closure. When
//!   the robot has stopped for good like this (and on an end command), "near" allows what the
//!   odometry may have drifted: `dock_radius_m + end_radius_per_m × path` (10 %: the simulated
//!   held-out runs end up to 4 % of their path away from their start by the estimate);
//! * a run shorter than `min_run_s` that comes back to rest near its start (someone nudged the
//!   docked robot) is `aborted` as a false start.
//!
//! Order (what makes live and replay agree): [`RunSegmenter::imu`] is called with each sample
//! *before* the sample is handed on, and returns the run events to publish before it. A start
//! carries the sample's own time (the sample belongs to the run); an end carries the previous
//! sample's time (the sample does not). The decisions read poses only up to the start of the
//! rest stretch they judge, which the odometry published long before (`dock_rest_s` earlier):
//! the poses are an input that lags. Both hosts, the daemon's live host ([`live`]: fed by the
//! bus, beside the source) and the replay engine, run the one [`Segmentation`] (the segmenter,
//! the end commands, the keys of the events, the rule of the pose a decision waits for:
//! [`Segmentation::offer`]), so they decide on the same data.

pub mod live;

use piggyback_proto::shm::ImuSample;

use crate::stage::RunKind;

/// The reason of a run end that an end command caused; a replay of a recording honours the
/// recorded ones (they are the only run events it does not recompute).
pub use piggyback_proto::names::END_COMMAND;

/// The IMU rest detector's settings.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct RestConfig {
    /// Largest gyro rate at rest, deg/s (no turning on the spot).
    pub gyr_deg_s: f64,
    /// Rest: the windowed deviations below this many times the quietest window seen.
    pub ratio: f64,
    /// The accelerometer threshold is clamped to [acc_min_mps2, acc_mps2], m/s².
    pub acc_min_mps2: f64,
    pub acc_mps2: f64,
    /// The gyro-deviation threshold is clamped to [gyr_dev_min_deg_s, gyr_dev_deg_s], deg/s.
    pub gyr_dev_min_deg_s: f64,
    pub gyr_dev_deg_s: f64,
    /// Time constant of the low-pass means, s.
    pub tau_s: f64,
    /// Length of the RMS window, s.
    pub window_s: f64,
    /// How long the criteria must hold before it is rest, s.
    pub min_s: f64,
}

impl Default for RestConfig {
    fn default() -> Self {
        Self {
            gyr_deg_s: 1.5,
            ratio: 2.0,
            acc_min_mps2: 0.01,
            acc_mps2: 0.25,
            gyr_dev_min_deg_s: 0.05,
            gyr_dev_deg_s: 1.0,
            tau_s: 0.5,
            window_s: 1.0,
            min_s: 1.5,
        }
    }
}

/// Run segmentation settings (the daemon's `[runs]` section).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SegmenterConfig {
    /// At rest this long near the start: docked, s.
    pub dock_rest_s: f64,
    /// Near the start: within this distance of it by the live estimate, m ...
    pub dock_radius_m: f64,
    /// ... plus this fraction of the path length driven (the estimate drifts with distance).
    pub dock_radius_per_m: f64,
    /// At the end of the input or on an end command the robot has stopped for good, so "near"
    /// is looser: within `dock_radius_m` + this fraction of the path (what IMU odometry may
    /// plausibly drift). Farther, the robot is taken to have stopped elsewhere.
    pub end_radius_per_m: f64,
    /// At the end of the input or on an end command, the robot counts as docked when it has
    /// been at rest this long near the start, s.
    pub end_rest_min_s: f64,
    /// A run shorter than this that returns to rest near its start is a false start, s.
    pub min_run_s: f64,
    pub rest: RestConfig,
}

impl Default for SegmenterConfig {
    fn default() -> Self {
        Self {
            dock_rest_s: 30.0,
            dock_radius_m: 2.0,
            dock_radius_per_m: 0.03,
            end_radius_per_m: 0.10,
            end_rest_min_s: 2.0,
            min_run_s: 10.0,
            rest: RestConfig::default(),
        }
    }
}

/// An invalid setting.
#[derive(Debug, thiserror::Error)]
#[error("runs.{key} = {value}: {expected}")]
pub struct SegmenterConfigError {
    pub key: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl SegmenterConfig {
    /// The first invalid value ([`SegmenterConfig::problems`] lists them all).
    pub fn validate(&self) -> Result<(), SegmenterConfigError> {
        match self.problems().into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Every invalid value.
    pub fn problems(&self) -> Vec<SegmenterConfigError> {
        let r = &self.rest;
        let checks: [(&'static str, f64, bool, &'static str); 15] = [
            (
                "dock_rest_s",
                self.dock_rest_s,
                self.dock_rest_s > 0.0,
                "expected > 0 (30: half a minute on the dock)",
            ),
            ("dock_radius_m", self.dock_radius_m, self.dock_radius_m >= 0.0, "expected ≥ 0 m"),
            (
                "dock_radius_per_m",
                self.dock_radius_per_m,
                self.dock_radius_per_m >= 0.0,
                "expected ≥ 0 (0.03 = 3 % of the path)",
            ),
            (
                "end_radius_per_m",
                self.end_radius_per_m,
                self.end_radius_per_m >= self.dock_radius_per_m,
                "expected ≥ dock_radius_per_m (0.10 = 10 % of the path)",
            ),
            ("end_rest_min_s", self.end_rest_min_s, self.end_rest_min_s >= 0.0, "expected ≥ 0 s"),
            ("min_run_s", self.min_run_s, self.min_run_s >= 0.0, "expected ≥ 0 s"),
            ("rest.gyr_deg_s", r.gyr_deg_s, r.gyr_deg_s > 0.0, "expected > 0 deg/s"),
            ("rest.ratio", r.ratio, r.ratio >= 1.0, "expected ≥ 1 (2: twice the quiet level)"),
            ("rest.acc_min_mps2", r.acc_min_mps2, r.acc_min_mps2 > 0.0, "expected > 0 m/s²"),
            (
                "rest.acc_mps2",
                r.acc_mps2,
                r.acc_mps2 >= r.acc_min_mps2,
                "expected ≥ rest.acc_min_mps2",
            ),
            (
                "rest.gyr_dev_min_deg_s",
                r.gyr_dev_min_deg_s,
                r.gyr_dev_min_deg_s > 0.0,
                "expected > 0 deg/s",
            ),
            (
                "rest.gyr_dev_deg_s",
                r.gyr_dev_deg_s,
                r.gyr_dev_deg_s >= r.gyr_dev_min_deg_s,
                "expected ≥ rest.gyr_dev_min_deg_s",
            ),
            ("rest.tau_s", r.tau_s, r.tau_s > 0.0, "expected > 0 s"),
            (
                "rest.window_s",
                r.window_s,
                r.window_s > 0.0 && r.window_s <= 10.0,
                "expected in (0, 10] s",
            ),
            ("rest.min_s", r.min_s, r.min_s >= 0.0, "expected ≥ 0 s"),
        ];
        checks
            .into_iter()
            .filter(|(_, value, ok, _)| !ok || !value.is_finite())
            .map(|(key, value, _, expected)| SegmenterConfigError { key, value, expected })
            .collect()
    }
}

/// One run event the segmenter decided.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDecision {
    pub run_id: String,
    pub kind: RunKind,
    pub t_ns: u64,
    pub reason: String,
}

/// One run as decided: its id, how and when it started and ended.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct RunRecord {
    pub run_id: String,
    /// How it ended (`started` while open).
    pub kind: RunKind,
    pub start_ns: u64,
    pub end_ns: u64,
    /// Why it started, then why it ended.
    pub reason: String,
}

impl RunRecord {
    /// Notes decision `d` in `runs`: a start opens a record, an end closes its run's.
    pub fn note(runs: &mut Vec<RunRecord>, d: &RunDecision) {
        if d.kind == RunKind::Started {
            runs.push(RunRecord {
                run_id: d.run_id.clone(),
                kind: RunKind::Started,
                start_ns: d.t_ns,
                end_ns: d.t_ns,
                reason: d.reason.clone(),
            });
        } else if let Some(r) = runs.iter_mut().rev().find(|r| r.run_id == d.run_id) {
            r.kind = d.kind;
            r.end_ns = d.t_ns;
            r.reason.clone_from(&d.reason);
        }
    }
}

impl RunDecision {
    /// As published on the control stream.
    pub fn to_pb(&self) -> piggyback_proto::pb::RunEvent {
        piggyback_proto::pb::RunEvent {
            run_id: self.run_id.clone(),
            t_ns: self.t_ns,
            kind: self.kind.to_pb() as i32,
            reason: self.reason.clone(),
        }
    }
}

/// How the input ended, for [`RunSegmenter::finish`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputEnd {
    /// The input was read to its end (or to the damage of a recording that ends early).
    Complete,
    /// Stopped on request.
    Interrupted,
    /// Reading failed part-way.
    Failed,
}

/// A running RMS over the last `window_ns` of values, and the smallest full-window RMS seen.
#[derive(Debug, Clone)]
struct WindowRms {
    sq: std::collections::VecDeque<(u64, f64)>,
    sum: f64,
    window_ns: u64,
    quietest: f64,
}

impl WindowRms {
    fn new(window_s: f64) -> Self {
        Self {
            sq: std::collections::VecDeque::new(),
            sum: 0.0,
            window_ns: (window_s * 1e9) as u64,
            quietest: f64::INFINITY,
        }
    }

    /// Adds a value at `t_ns`; the RMS of the last window once the values span one.
    fn push(&mut self, t_ns: u64, v: f64) -> Option<f64> {
        self.sq.push_back((t_ns, v * v));
        self.sum += v * v;
        let mut spans = false;
        while let Some(&(t0, old)) = self.sq.front() {
            if t0 + self.window_ns >= t_ns {
                break;
            }
            spans = true;
            self.sum -= old;
            self.sq.pop_front();
        }
        if !spans && self.sq.front().is_none_or(|&(t0, _)| t0 + self.window_ns > t_ns) {
            return None;
        }
        let rms = (self.sum.max(0.0) / self.sq.len() as f64).sqrt();
        self.quietest = self.quietest.min(rms);
        Some(rms)
    }
}

/// The rest detector (see the module docs): per sample, whether the IMU is still, and since
/// when it has been.
#[derive(Debug, Clone)]
struct Rest {
    cfg: RestConfig,
    acc_lp: Option<[f64; 3]>,
    gyr_lp: Option<[f64; 3]>,
    acc_rms: WindowRms,
    gyr_rms: WindowRms,
    last_t: Option<u64>,
    /// First sample of the current still stretch.
    still_since: Option<u64>,
}

/// Deviation of `v` from the low-pass `lp` (updated with factor `a`).
fn deviation(lp: &mut Option<[f64; 3]>, v: [f64; 3], a: f64) -> f64 {
    let lp = lp.get_or_insert(v);
    for (l, x) in lp.iter_mut().zip(v) {
        *l += a * (x - *l);
    }
    lp.iter().zip(v).map(|(l, x)| (x - l).powi(2)).sum::<f64>().sqrt()
}

impl Rest {
    fn new(cfg: RestConfig) -> Self {
        Self {
            acc_rms: WindowRms::new(cfg.window_s),
            gyr_rms: WindowRms::new(cfg.window_s),
            cfg,
            acc_lp: None,
            gyr_lp: None,
            last_t: None,
            still_since: None,
        }
    }

    /// Takes one sample; returns whether it is still (`None` until a window is full).
    fn push(&mut self, s: &ImuSample) -> Option<bool> {
        let dt = self.last_t.map_or(0.0, |t| s.t_ns.saturating_sub(t) as f64 * 1e-9);
        self.last_t = Some(s.t_ns);
        let a = (dt / self.cfg.tau_s).min(1.0);
        let gyr_deg = s.gyr.map(f64::to_degrees);
        let da = deviation(&mut self.acc_lp, s.acc, a);
        let dg = deviation(&mut self.gyr_lp, gyr_deg, a);
        let rate = gyr_deg.iter().map(|g| g * g).sum::<f64>().sqrt();
        let c = &self.cfg;
        let still = match (self.acc_rms.push(s.t_ns, da), self.gyr_rms.push(s.t_ns, dg)) {
            (Some(ra), Some(rg)) => {
                let ta = (c.ratio * self.acc_rms.quietest).clamp(c.acc_min_mps2, c.acc_mps2);
                let tg =
                    (c.ratio * self.gyr_rms.quietest).clamp(c.gyr_dev_min_deg_s, c.gyr_dev_deg_s);
                ra < ta && rg < tg && rate < c.gyr_deg_s
            }
            _ => return None,
        };
        if still {
            self.still_since.get_or_insert(s.t_ns);
        } else {
            self.still_since = None;
        }
        Some(still)
    }

    /// Start of the current rest (still for at least `min_s`), if at rest at `t_ns`.
    fn rest_since(&self, t_ns: u64) -> Option<u64> {
        self.still_since.filter(|&s| t_ns.saturating_sub(s) as f64 * 1e-9 >= self.cfg.min_s)
    }
}

#[derive(Debug, Clone)]
struct OpenRun {
    id: String,
    start_ns: u64,
    /// First pose of the run.
    start_xy: Option<[f64; 2]>,
    /// The rest stretch being judged: its start and its first pose (with the path length
    /// driven up to it).
    rest_start: Option<u64>,
    rest_pose: Option<([f64; 2], f64)>,
    /// The last [`RECENT_NS`] of poses (time, position, path length up to it; never empty once
    /// a pose came): the pose at a rest's start is the first pose at or after it, whenever it
    /// arrived.
    recent: std::collections::VecDeque<(u64, [f64; 2], f64)>,
}

/// How much pose history a run keeps for its rest decisions (longer than `rest.min_s`).
const RECENT_NS: u64 = 10_000_000_000;

impl OpenRun {
    fn distance_at_rest(&self) -> Option<(f64, f64)> {
        let (xy, path) = self.rest_pose?;
        let s = self.start_xy?;
        Some((((xy[0] - s[0]).powi(2) + (xy[1] - s[1]).powi(2)).sqrt(), path))
    }
}

/// Decides the runs (see the module docs).
#[derive(Debug, Clone)]
pub struct RunSegmenter {
    cfg: SegmenterConfig,
    store: String,
    robot: String,
    rest: Rest,
    /// Rest has been seen since the input began or the last run ended.
    rested: bool,
    /// A run has ended: the next one starts only after rest (the robot back on a dock).
    ended_one: bool,
    run: Option<OpenRun>,
    prev_t: Option<u64>,
    end_requested: bool,
    /// A requested end applies at the first sample after this time (a replayed command).
    end_after: u64,
    /// Runs started, and ids used, to keep ids unique within a second.
    last_id_s: Option<u64>,
    same_second: u32,
}

impl InputEnd {
    /// From what the input layer reports: stopped on request (`interrupted`), reading failed
    /// (`failed`), a recording that ends early (`damaged`), or complete; with the reason.
    pub fn of(interrupted: bool, failed: bool, damaged: bool) -> (Self, &'static str) {
        if interrupted {
            (InputEnd::Interrupted, "interrupted")
        } else if failed {
            (InputEnd::Failed, "input failed")
        } else if damaged {
            (InputEnd::Complete, "recording ended early")
        } else {
            (InputEnd::Complete, "end of recording")
        }
    }
}

impl RunSegmenter {
    /// A segmenter naming runs `<store>-<robot>-<unix seconds of the start>`.
    pub fn new(cfg: SegmenterConfig, store: &str, robot: &str) -> Self {
        Self {
            rest: Rest::new(cfg.rest.clone()),
            cfg,
            store: store.to_string(),
            robot: robot.to_string(),
            rested: false,
            ended_one: false,
            run: None,
            prev_t: None,
            end_requested: false,
            end_after: 0,
            last_id_s: None,
            same_second: 0,
        }
    }

    /// The open run's id.
    pub fn run(&self) -> Option<&str> {
        self.run.as_ref().map(|r| r.id.as_str())
    }

    /// The settings.
    pub fn config(&self) -> &SegmenterConfig {
        &self.cfg
    }

    fn new_id(&mut self, t_ns: u64) -> String {
        let s = t_ns / 1_000_000_000;
        let id = piggyback_proto::names::run_id(&self.store, &self.robot, t_ns);
        if self.last_id_s == Some(s) {
            self.same_second += 1;
            return format!("{id}-{}", self.same_second + 1);
        }
        self.last_id_s = Some(s);
        self.same_second = 0;
        id
    }

    /// A live pose estimate (the odometry's `pose` stream), in time order.
    pub fn pose(&mut self, t_ns: u64, x: f64, y: f64) {
        let Some(r) = self.run.as_mut() else { return };
        if t_ns < r.start_ns || !x.is_finite() || !y.is_finite() {
            return;
        }
        let xy = [x, y];
        // the path so far: the newest pose's, plus the step to this one
        let path = r
            .recent
            .back()
            .map_or(0.0, |&(_, l, path)| path + ((x - l[0]).powi(2) + (y - l[1]).powi(2)).sqrt());
        r.start_xy.get_or_insert(xy);
        r.recent.push_back((t_ns, xy, path));
        while r.recent.front().is_some_and(|p| p.0 + RECENT_NS < t_ns) {
            r.recent.pop_front();
        }
        if let Some(rs) = r.rest_start
            && t_ns >= rs
            && r.rest_pose.is_none()
        {
            r.rest_pose = Some((xy, path));
        }
    }

    /// Asks for the end of the open run at the next sample ([`END_COMMAND`]).
    pub fn request_end(&mut self) {
        self.request_end_after(0);
    }

    /// Asks for the end of the open run at the first sample after `t_ns`: a replay applies a
    /// recorded end command (whose event carries the time it took effect) exactly there,
    /// whichever order the recording holds the event and the sample of that time in.
    pub fn request_end_after(&mut self, t_ns: u64) {
        if self.run.is_some() {
            self.end_requested = true;
            self.end_after = t_ns;
        } else {
            tracing::info!("end command with no run open: ignored");
        }
    }

    /// The pose time the decision at sample `s` needs and has not got: the host waits for a
    /// pose at or after it (live, when the odometry lags), then calls [`RunSegmenter::imu`].
    pub fn needs_pose(&self, s: &ImuSample) -> Option<u64> {
        let r = self.run.as_ref()?;
        let rs = r.rest_start?;
        let due =
            self.end_requested || s.t_ns.saturating_sub(rs) as f64 * 1e-9 >= self.cfg.dock_rest_s;
        (due && r.rest_pose.is_none()).then_some(rs)
    }

    /// At the end of the input: the pose time [`RunSegmenter::finish`] needs and has not got.
    pub fn needs_pose_at_end(&self) -> Option<u64> {
        let r = self.run.as_ref()?;
        let rs = r.rest_start?;
        r.rest_pose.is_none().then_some(rs)
    }

    /// Whether the open run, at rest since `rest_start`, is near its start; with the distance,
    /// the allowed radius and the path length for the reason.
    fn near_start(&self, stopped: bool) -> Option<(bool, f64, f64, f64)> {
        let r = self.run.as_ref()?;
        let (d, path) = r.distance_at_rest()?;
        let per_m = if stopped { self.cfg.end_radius_per_m } else { self.cfg.dock_radius_per_m };
        let radius = self.cfg.dock_radius_m + per_m * path;
        Some((d <= radius, d, radius, path))
    }

    fn end(&mut self, kind: RunKind, t_ns: u64, reason: String) -> Option<RunDecision> {
        let r = self.run.take()?;
        self.rested = false;
        self.ended_one = true;
        self.end_requested = false;
        let moving_s = r.rest_start.unwrap_or(t_ns).saturating_sub(r.start_ns) as f64 * 1e-9;
        if kind == RunKind::Docked && moving_s < self.cfg.min_run_s {
            // an end command keeps its prefix: a replay must see it was one
            let by = if reason.starts_with(END_COMMAND) { "end command: " } else { "" };
            let reason = format!(
                "{by}false start: back at rest after {moving_s:.1} s (less than {} s)",
                self.cfg.min_run_s
            );
            return Some(RunDecision { run_id: r.id, kind: RunKind::Aborted, t_ns, reason });
        }
        Some(RunDecision { run_id: r.id, kind, t_ns, reason })
    }

    /// Takes sample `s` (before it is handed on); returns the run events to publish before it.
    pub fn imu(&mut self, s: &ImuSample) -> Vec<RunDecision> {
        let mut out = Vec::new();
        let still = self.rest.push(s);
        let prev = self.prev_t.unwrap_or(s.t_ns);
        self.prev_t = Some(s.t_ns);
        let rest_since = self.rest.rest_since(s.t_ns);
        let Some(r) = self.run.as_mut() else {
            if rest_since.is_some() {
                self.rested = true;
            }
            if still == Some(false) && (self.rested || !self.ended_one) {
                let id = self.new_id(s.t_ns);
                let reason = if self.rested {
                    "left the dock (motion after rest)"
                } else {
                    "moving when the input began (not seen on the dock)"
                };
                self.run = Some(OpenRun {
                    id: id.clone(),
                    start_ns: s.t_ns,
                    start_xy: None,
                    rest_start: None,
                    rest_pose: None,
                    recent: std::collections::VecDeque::new(),
                });
                out.push(RunDecision {
                    run_id: id,
                    kind: RunKind::Started,
                    t_ns: s.t_ns,
                    reason: reason.to_string(),
                });
            }
            return out;
        };
        // The rest stretch being judged (a new one resets the pose taken for it).
        let stretch = rest_since.map(|t| t.max(r.start_ns));
        if r.rest_start != stretch {
            r.rest_start = stretch;
            r.rest_pose = stretch.and_then(|rs| {
                r.recent.iter().find(|p| p.0 >= rs).map(|&(_, xy, path)| (xy, path))
            });
        }
        let rested_s = r.rest_start.map(|t| s.t_ns.saturating_sub(t) as f64 * 1e-9);
        if self.end_requested && s.t_ns > self.end_after {
            let (kind, reason) = match (rested_s, self.near_start(true)) {
                (Some(rs), Some((true, d, _, _))) if rs >= self.cfg.end_rest_min_s => {
                    (RunKind::Docked, format!("{END_COMMAND}: at rest {d:.1} m from the start"))
                }
                _ => (RunKind::Ended, END_COMMAND.to_string()),
            };
            out.extend(self.end(kind, prev, reason));
        } else if rested_s.is_some_and(|rs| rs >= self.cfg.dock_rest_s)
            && let Some((true, d, radius, path)) = self.near_start(false)
        {
            let reason = format!(
                "at rest for {:.0} s, {d:.1} m from the start (within {radius:.1} m after {path:.0} m)",
                self.cfg.dock_rest_s
            );
            out.extend(self.end(RunKind::Docked, prev, reason));
        }
        out
    }

    /// The input ended: the open run's end, if one is open.
    pub fn finish(&mut self, how: InputEnd, why: &str) -> Option<RunDecision> {
        let t = self.prev_t?;
        self.run.as_ref()?;
        let rested_s = self
            .run
            .as_ref()
            .and_then(|r| r.rest_start)
            .map(|rs| t.saturating_sub(rs) as f64 * 1e-9);
        let (kind, reason) = match how {
            InputEnd::Interrupted => (RunKind::Aborted, "interrupted".to_string()),
            InputEnd::Failed => (RunKind::Aborted, "input failed".to_string()),
            InputEnd::Complete => match (rested_s, self.near_start(true)) {
                (Some(rs), Some((true, d, _, _))) if rs >= self.cfg.end_rest_min_s => {
                    (RunKind::Docked, format!("{why}, at rest {d:.1} m from the start"))
                }
                (Some(_), Some((false, d, radius, _))) => (
                    RunKind::Aborted,
                    format!(
                        "{why}, at rest {d:.1} m from the start (more than {radius:.1} m): not back at the dock"
                    ),
                ),
                (Some(rs), Some((true, d, _, _))) => (
                    RunKind::Aborted,
                    format!(
                        "{why}, {d:.1} m from the start but at rest for only {rs:.1} s (less than {} s): not known to be back at the dock",
                        self.cfg.end_rest_min_s
                    ),
                ),
                _ => (RunKind::Aborted, format!("{why}, while moving: not back at the dock")),
            },
        };
        self.end(kind, t, reason)
    }
}

/// The run segmentation as every host runs it: the [`RunSegmenter`] with the end commands it
/// is given (live, from the fleet; replayed, the recorded ones at their time), fed the IMU
/// samples and the odometry's poses, deciding the run events and the key each goes under. The
/// daemon's live host ([`live::LiveRuns`]) runs it fed by the bus, the replay engine in
/// process; they differ only in how the poses reach it.
///
/// The poses are an input that lags: a decision at sample `s` reads the pose at the start of
/// the rest stretch it judges, which the odometry published long before `s` (`dock_rest_s`
/// earlier). A host hands it the poses it has and offers `s` ([`Segmentation::offer`]) with
/// how far the pose stream is complete; the decision waits until the pose is there or the pose
/// stream is complete through every sample handed on before `s` without it: then it goes
/// without it, and is not waited for again. The replay engine has every earlier pose by then,
/// so it never waits.
#[derive(Debug, Clone)]
pub struct Segmentation {
    seg: RunSegmenter,
    /// Recorded end commands not yet applied: the time each took effect, ascending.
    commands: std::collections::VecDeque<u64>,
    /// The rest stretch whose pose never came (waited for once only).
    went_without: Option<u64>,
    /// The time of the last sample handed on ([`Segmentation::imu`]).
    last_imu_ns: Option<u64>,
}

/// How far a host's pose stream is complete, for [`Segmentation::offer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Poses {
    /// No stage produces poses (or the host stops): decisions go on what has come.
    Absent,
    /// Every pose keyed at or below this time (the IMU sample the odometry handled) has been
    /// handed to [`Segmentation::pose`].
    Through(u64),
}

/// What [`Segmentation::offer`] makes of a sample (or the end of the input).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Offered<T> {
    /// The decision waits for a pose that may still come: hand on the poses that come, and
    /// offer it again.
    Waits,
    Decided(T),
}

/// A run event decided, with the order key it goes under ([`crate::schedule`]).
pub type KeyedDecision = (RunDecision, u64);

impl Segmentation {
    /// Runs named `<store>-<robot>-<unix seconds of the start>`.
    pub fn new(cfg: SegmenterConfig, store: &str, robot: &str) -> Self {
        Self {
            seg: RunSegmenter::new(cfg, store, robot),
            commands: std::collections::VecDeque::new(),
            went_without: None,
            last_imu_ns: None,
        }
    }

    /// With the end commands a recording holds (the times they took effect, any order): each
    /// ends the run open at its time, as it did live.
    pub fn with_recorded_commands(mut self, t_ns: impl IntoIterator<Item = u64>) -> Self {
        let mut t: Vec<u64> = t_ns.into_iter().collect();
        t.sort_unstable();
        self.commands.extend(t);
        self
    }

    /// An end command now: the open run ends at the next sample.
    pub fn request_end(&mut self) {
        self.seg.request_end();
    }

    /// A pose of the odometry's `pose` stream, in time order.
    pub fn pose(&mut self, t_ns: u64, x: f64, y: f64) {
        self.seg.pose(t_ns, x, y);
    }

    /// The pose time the decision at sample `s` waits for (`None`: it may go).
    fn waits_for(&self, s: &ImuSample) -> Option<u64> {
        self.seg.needs_pose(s).filter(|&n| self.went_without != Some(n))
    }

    /// At the end of the input: the pose time the last decision waits for.
    fn waits_at_end(&self) -> Option<u64> {
        self.seg.needs_pose_at_end().filter(|&n| self.went_without != Some(n))
    }

    /// The pose stream is complete through the samples before the one being decided and has
    /// not brought the pose the decision waits for (`rest_from_ns`): it goes without it.
    fn go_without(&mut self, rest_from_ns: u64) {
        tracing::warn!(
            rest_from_ns,
            "no pose from the odometry for the rest being judged: the run is not ended by it"
        );
        self.went_without = Some(rest_from_ns);
    }

    /// Whether the decision waiting for the pose of the rest from `rest_from` may go without
    /// it: the pose stream is complete through every sample handed on before.
    fn may_go_without(&mut self, rest_from: Option<u64>, poses: Poses) -> bool {
        let Some(rest_from) = rest_from else { return true };
        match poses {
            Poses::Absent => true,
            Poses::Through(t) if t >= self.last_imu_ns.unwrap_or(0) => {
                self.go_without(rest_from);
                true
            }
            Poses::Through(_) => false,
        }
    }

    /// Sample `s`, offered by a host whose pose stream is complete as `poses` says: the run
    /// events that go before it, keyed by it ([`Self::imu`]) — or [`Offered::Waits`] while
    /// the decision at `s` waits for a pose that may still come. This is the one rule of
    /// every host: a decision waits for its pose until the pose stream is complete through the
    /// sample before `s`, then goes without it (a warning says so, once per rest). The replay
    /// engine has every earlier pose by then (it offers `Poses::Through(u64::MAX)`); the live
    /// host waits on the odometry's watermark.
    pub fn offer(&mut self, s: &ImuSample, poses: Poses) -> Offered<Vec<KeyedDecision>> {
        let waits = self.waits_for(s);
        if self.may_go_without(waits, poses) {
            Offered::Decided(self.imu(s))
        } else {
            Offered::Waits
        }
    }

    /// The input ended after its last input at `last_t_ns`, offered as [`Self::offer`]: the
    /// open run's end ([`Self::finish`]), or [`Offered::Waits`].
    pub fn offer_finish(
        &mut self,
        how: InputEnd,
        why: &str,
        last_t_ns: u64,
        poses: Poses,
    ) -> Offered<Option<KeyedDecision>> {
        let waits = self.waits_at_end();
        if self.may_go_without(waits, poses) {
            Offered::Decided(self.finish(how, why, last_t_ns))
        } else {
            Offered::Waits
        }
    }

    /// Sample `s`, before it is handed on: the run events that go before it, keyed by it.
    pub fn imu(&mut self, s: &ImuSample) -> Vec<KeyedDecision> {
        self.last_imu_ns = Some(s.t_ns);
        while self.commands.front().is_some_and(|&c| c < s.t_ns) {
            if let Some(c) = self.commands.pop_front() {
                self.seg.request_end_after(c);
            }
        }
        self.seg.imu(s).into_iter().map(|d| (d, s.t_ns)).collect()
    }

    /// The input ended after its last input at `last_t_ns`: the open run's end, keyed just
    /// past it.
    pub fn finish(&mut self, how: InputEnd, why: &str, last_t_ns: u64) -> Option<KeyedDecision> {
        self.seg.finish(how, why).map(|d| (d, last_t_ns.saturating_add(1)))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    const DT: u64 = 20_000_000;

    /// A sample at `t`, moving (vibration) or at rest (sensor noise only).
    pub(super) fn sample(k: u64, moving: bool) -> ImuSample {
        let noise = |salt: u64| {
            ((k.wrapping_mul(7919).wrapping_add(salt * 104_729)) % 101) as f64 / 101.0 - 0.5
        };
        let (acc, gyr) = if moving { (0.4, 0.02) } else { (0.04, 0.001) };
        ImuSample {
            t_ns: 1_700_000_000_000_000_000 + k * DT,
            acc: [acc * noise(1), acc * noise(2), 9.81 + acc * noise(3)],
            gyr: [gyr * noise(4), gyr * noise(5), gyr * noise(6)],
            ..Default::default()
        }
    }

    struct Script {
        seg: RunSegmenter,
        k: u64,
        events: Vec<RunDecision>,
    }

    impl Script {
        fn new() -> Self {
            Self {
                seg: RunSegmenter::new(SegmenterConfig::default(), "s", "r"),
                k: 0,
                events: Vec::new(),
            }
        }

        /// `secs` of samples; while moving, the pose walks along x at 0.3 m/s from `x0`
        /// (going `dir`), poses at 10 Hz.
        fn drive(&mut self, secs: f64, moving: bool, x: &mut f64, dir: f64) {
            let n = (secs * 50.0) as u64;
            for _ in 0..n {
                let s = sample(self.k, moving);
                self.events.extend(self.seg.imu(&s));
                if moving {
                    *x += dir * 0.3 * 0.02;
                }
                if self.k.is_multiple_of(5) {
                    self.seg.pose(s.t_ns, *x, 0.0);
                }
                self.k += 1;
            }
        }

        fn kinds(&self) -> Vec<RunKind> {
            self.events.iter().map(|e| e.kind).collect()
        }
    }

    #[test]
    fn a_run_from_rest_to_rest_at_the_dock() {
        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(10.0, false, &mut x, 1.0);
        assert!(s.events.is_empty());
        s.drive(60.0, true, &mut x, 1.0);
        s.drive(60.0, true, &mut x, -1.0);
        assert_eq!(s.kinds(), [RunKind::Started]);
        assert!(s.events[0].reason.contains("left the dock"), "{:?}", s.events[0]);
        // the windowed detector sees the motion within half a window
        let lag = s.events[0].t_ns - sample(500, true).t_ns;
        assert!(lag <= 500_000_000, "started {lag} ns after the motion");
        s.drive(40.0, false, &mut x, 1.0);
        assert_eq!(s.kinds(), [RunKind::Started, RunKind::Docked], "{:?}", s.events);
        let end = &s.events[1];
        assert_eq!(end.run_id, s.events[0].run_id);
        // At rest from sample 6500 (+ the detector's time), docked 30 s later.
        let rest_from = sample(6500, false).t_ns;
        let docked_after = (end.t_ns - rest_from) as f64 * 1e-9;
        assert!((29.9..31.0).contains(&docked_after), "{docked_after} s");
        assert!(s.seg.finish(InputEnd::Complete, "end of recording").is_none());
    }

    /// The host-side component: a decision waits for the pose at the start of the rest it
    /// judges, which may come late (the poses lag); without it the run does not dock, and it is
    /// not waited for again; a recorded end command ends the run at its time.
    #[test]
    fn the_segmentation_waits_for_the_lagging_pose_of_the_rest_it_judges() {
        // moving 60 s out and 60 s back, then at rest; the poses walk along x at 10 Hz
        let pose_x = |k: u64| {
            let moving_s = (k.saturating_sub(250) as f64 * 0.02).min(120.0);
            0.3 * if moving_s <= 60.0 { moving_s } else { 120.0 - moving_s }
        };
        let moving = |k: u64| (250..6250).contains(&k);
        let run = |lag: u64, poses: bool, command_at: Option<u64>| {
            let mut seg = Segmentation::new(SegmenterConfig::default(), "s", "r")
                .with_recorded_commands(command_at.map(|k| sample(k, false).t_ns));
            let (mut out, mut waited) = (Vec::new(), 0);
            // the odometry: it has handled the samples before `handled`, a pose every 5th
            let mut handled = 0u64;
            let odometry = |seg: &mut Segmentation, upto: u64, handled: &mut u64| {
                while *handled < upto {
                    let j = *handled;
                    if poses && j.is_multiple_of(5) {
                        seg.pose(sample(j, false).t_ns, pose_x(j), 0.0);
                    }
                    *handled += 1;
                }
            };
            let through = |handled: u64| {
                Poses::Through(handled.checked_sub(1).map_or(0, |j| sample(j, false).t_ns))
            };
            for k in 0..9000u64 {
                let s = sample(k, moving(k));
                // the odometry is `lag` samples behind
                odometry(&mut seg, k.saturating_sub(lag), &mut handled);
                let mut waits = false;
                let decided = loop {
                    match seg.offer(&s, through(handled)) {
                        Offered::Decided(d) => break d,
                        Offered::Waits => {
                            waits = true;
                            assert!(handled < k, "it waits only for what may still come");
                            odometry(&mut seg, handled + 1, &mut handled);
                        }
                    }
                };
                waited += u64::from(waits);
                out.extend(decided.into_iter().map(|(d, key)| {
                    assert_eq!(key, s.t_ns, "a decision is keyed by the sample it goes before");
                    d
                }));
            }
            let last = sample(8999, false).t_ns;
            let end = loop {
                match seg.offer_finish(
                    InputEnd::Complete,
                    "end of recording",
                    last,
                    through(handled),
                ) {
                    Offered::Decided(d) => break d,
                    Offered::Waits => odometry(&mut seg, handled + 1, &mut handled),
                }
            };
            if let Some((d, key)) = end {
                assert_eq!(key, last + 1, "the end of the input: past it");
                out.push(d);
            }
            (out.iter().map(|d| d.kind).collect::<Vec<_>>(), out, waited)
        };
        // poses 10 s late: the dock 30 s into the rest still finds the pose it needs
        let (kinds, late, waited) = run(500, true, None);
        assert_eq!(kinds, [RunKind::Started, RunKind::Docked], "{late:?}");
        assert_eq!(waited, 0, "the pose of the rest's start came long before it was due");
        let (_, on_time, _) = run(0, true, None);
        assert_eq!(late, on_time, "how late the poses come does not change the decisions");
        // no pose at all: the run is not ended as docked (the end of the input aborts it);
        // a lagging odometry is waited for once, until it has handled every earlier sample
        let (kinds, without, waited) = run(0, false, None);
        assert_eq!(kinds, [RunKind::Started, RunKind::Aborted]);
        assert_eq!(waited, 0, "complete through the sample before: nothing to wait for");
        let (_, lagging, waited) = run(500, false, None);
        assert_eq!(waited, 1, "waited for once only");
        assert_eq!(lagging, without);
        // no pose stream at all: decided as without the pose, never waiting
        let mut seg = Segmentation::new(SegmenterConfig::default(), "s", "r");
        let mut kinds = Vec::new();
        for k in 0..9000u64 {
            let Offered::Decided(d) = seg.offer(&sample(k, moving(k)), Poses::Absent) else {
                panic!("waited with no pose stream")
            };
            kinds.extend(d.into_iter().map(|(d, _)| d.kind));
        }
        assert_eq!(kinds, [RunKind::Started]);
        // a recorded end command 5 s into the rest, at the start: the run ends there, docked,
        // before the 30 s of rest would dock it
        let (kinds, out, _) = run(0, true, Some(6700));
        assert_eq!(kinds, [RunKind::Started, RunKind::Docked], "{out:?}");
        assert!(out[1].t_ns < on_time[1].t_ns);
        assert!(out[1].reason.starts_with(END_COMMAND), "{:?}", out[1]);
        assert_eq!(out[1].t_ns, sample(6700, false).t_ns, "ended at the command's time");
    }

    #[test]
    fn a_pause_away_from_the_dock_is_not_an_end() {
        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(60.0, true, &mut x, 1.0);
        s.drive(60.0, false, &mut x, 1.0);
        assert_eq!(s.kinds(), [RunKind::Started], "{:?}", s.events);
        s.drive(60.0, true, &mut x, -1.0);
        s.drive(35.0, false, &mut x, 1.0);
        assert_eq!(s.kinds(), [RunKind::Started, RunKind::Docked], "{:?}", s.events);
    }

    #[test]
    fn two_runs_and_an_aborted_end() {
        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(30.0, true, &mut x, 1.0);
        s.drive(30.0, true, &mut x, -1.0);
        s.drive(40.0, false, &mut x, 1.0);
        s.drive(30.0, true, &mut x, 1.0);
        let r = s.seg.finish(InputEnd::Complete, "end of recording").unwrap();
        s.events.push(r);
        assert_eq!(
            s.kinds(),
            [RunKind::Started, RunKind::Docked, RunKind::Started, RunKind::Aborted],
            "{:?}",
            s.events
        );
        assert_ne!(s.events[0].run_id, s.events[2].run_id);
        assert!(s.events[3].reason.contains("while moving"), "{}", s.events[3].reason);
    }

    #[test]
    fn end_of_input_at_the_dock_docks_and_far_away_aborts() {
        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(30.0, true, &mut x, 1.0);
        s.drive(30.0, true, &mut x, -1.0);
        s.drive(5.0, false, &mut x, 1.0);
        assert_eq!(
            s.seg.finish(InputEnd::Complete, "end of recording").unwrap().kind,
            RunKind::Docked
        );

        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(60.0, true, &mut x, 1.0);
        s.drive(5.0, false, &mut x, 1.0);
        let e = s.seg.finish(InputEnd::Complete, "end of recording").unwrap();
        assert_eq!(e.kind, RunKind::Aborted);
        assert!(e.reason.contains("not back at the dock"), "{}", e.reason);
    }

    #[test]
    fn end_command_and_false_start() {
        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(20.0, true, &mut x, 1.0);
        s.seg.request_end();
        s.drive(1.0, true, &mut x, 1.0);
        assert_eq!(s.kinds(), [RunKind::Started, RunKind::Ended]);
        assert_eq!(s.events[1].reason, END_COMMAND);

        let mut s = Script::new();
        let mut x = 0.0;
        s.drive(5.0, false, &mut x, 1.0);
        s.drive(2.0, true, &mut x, 1.0);
        s.drive(2.0, true, &mut x, -1.0);
        s.drive(35.0, false, &mut x, 1.0);
        assert_eq!(s.kinds(), [RunKind::Started, RunKind::Aborted], "{:?}", s.events);
        assert!(s.events[1].reason.contains("false start"));
    }

    #[test]
    fn the_dock_decision_waits_for_its_pose() {
        let mut seg = RunSegmenter::new(SegmenterConfig::default(), "s", "r");
        for k in 0..250 {
            seg.imu(&sample(k, false));
        }
        for k in 250..1000 {
            seg.imu(&sample(k, true));
            if k % 5 == 0 {
                seg.pose(sample(k, true).t_ns, 0.0, 0.0);
            }
        }
        // 31 s at rest and no pose since: the decision needs one.
        let mut needed = None;
        for k in 1000..2600 {
            let s = sample(k, false);
            if let Some(t) = seg.needs_pose(&s) {
                needed = Some((k, t));
                break;
            }
            assert!(seg.imu(&s).is_empty());
        }
        let (k, t) = needed.expect("a pose is asked for");
        seg.pose(t, 0.1, 0.0);
        let s = sample(k, false);
        assert!(seg.needs_pose(&s).is_none());
        assert_eq!(seg.imu(&s).len(), 1);
    }

    #[test]
    fn config_errors_name_the_key() {
        let c = SegmenterConfig { dock_rest_s: 0.0, min_run_s: -1.0, ..Default::default() };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.starts_with("runs.dock_rest_s = 0"), "{e}");
        let keys: Vec<&str> = c.problems().iter().map(|p| p.key).collect();
        assert_eq!(keys, ["dock_rest_s", "min_run_s"]);
    }
}
