//! One simulated run: draws every parameter from the seed, drives the robot through its plan at
//! the physics rate, and hands the IMU samples, ground truth and camera frames to a [`Sink`]
//! (normally [`McapSink`], which writes the recording).
//!
//! **Determinism.** All randomness comes from ChaCha8 streams seeded from the run's seed, one
//! stream per subsystem (so drawing one more parameter in one subsystem does not shift the
//! others); no wall clock, no hash-map iteration, no threads inside a run.

use std::collections::BTreeMap;

use nalgebra::{Point2, Rotation3, UnitQuaternion, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::Writer;

use crate::SimError;
use crate::camera::{Intrinsics, Renderer, SeenProduct};
use crate::imu::{DECIMATION, GyroWarmUp, ImuModel, ImuOutput, ImuParams};
use crate::kinematics::{
    BodyState, ImuReading, Mount, PhoneOrientation, PhoneState, STANDARD_GRAVITY, ideal_imu,
    mount_rotation, phone_state,
};
use crate::perceive::{Perceiver, PerceptionParams, PerceptionSpec};
use crate::planner::{LegKind, Pattern, PlanParams, Planner, TRANSIT_CLEARANCE_M, dock_points};
use crate::robot::{ChassisParams, FloorParams, PHYSICS_DT_S, Phase, Robot, RobotParams};
use crate::store::{Store, hsv_to_rgb};

/// Version of the simulator's models; recorded in the metadata.
pub const SIM_MODEL_VERSION: &str = "1";

/// 2026-01-01T00:00:00Z, the earliest start of a simulated run, s since the Unix epoch.
pub const EPOCH_BASE_S: u64 = 1_767_225_600;

/// Camera output settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraConfig {
    /// Frames per second (a divisor of 400; 0 = no camera).
    pub fps: u32,
    /// Pixels along the image's long side (the short side is ¾ of it).
    pub long_side_px: u32,
    pub jpeg_quality: u8,
    /// Write a depth map with every n-th frame (0 = never).
    pub depth_every: u32,
    /// Depth map downsampling factor (integer, ≥ 1).
    pub depth_downsample: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self { fps: 10, long_side_px: 320, jpeg_quality: 80, depth_every: 1, depth_downsample: 4 }
    }
}

/// A pause only takes effect this far (m) from the dock, so that it never looks like docking.
pub const PAUSE_MIN_DOCK_DISTANCE_M: f64 = 1.0;

/// A stop mid-run, away from the dock (the robot stuck, or an operator stopping it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pause {
    /// Seconds after the start of the recording. The pause takes effect at the first moment at
    /// or after this when the robot is cleaning (not resting on the dock, not on the undock or
    /// dock legs), at least [`PAUSE_MIN_DOCK_DISTANCE_M`] from the dock, and not already paused.
    pub at_s: f64,
    /// How long the robot stands still, s.
    pub duration_s: f64,
}

impl std::str::FromStr for Pause {
    type Err = String;

    /// `AT:DURATION`, both in seconds (`40:60`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (a, d) = s
            .split_once(':')
            .ok_or_else(|| format!("{s:?}: expected AT:DURATION in seconds, e.g. 40:60"))?;
        let num = |v: &str, what: &str| {
            v.trim().parse::<f64>().map_err(|e| format!("{s:?}: {what} {v:?} is not a number: {e}"))
        };
        let p = Pause { at_s: num(a, "AT")?, duration_s: num(d, "DURATION")? };
        p.check()?;
        Ok(p)
    }
}

impl Pause {
    fn check(&self) -> Result<(), String> {
        if !(self.at_s >= 0.0 && self.at_s.is_finite()) {
            return Err(format!("pause at {} s: the start must be a time ≥ 0 s", self.at_s));
        }
        if !(self.duration_s > 0.0 && self.duration_s.is_finite()) {
            return Err(format!(
                "pause at {} s: the duration {} s must be positive",
                self.at_s, self.duration_s
            ));
        }
        Ok(())
    }
}

/// One cleaning run as it happened: from leaving the dock (the end of the rest on it, when the
/// undock leg starts) to being back on it (the dock leg done, the rest begins). Times are true
/// time: `*_s` since the start of the recording, `*_ns` on the clock of `/truth/*`
/// (`t0_ns` + true time).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RunTruth {
    pub start_s: f64,
    pub end_s: f64,
    pub start_ns: u64,
    pub end_ns: u64,
}

/// A pause as applied: from the moment it took effect (the robot starts braking, the motors
/// stop) to the moment the robot drives on. Same clocks as [`RunTruth`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PauseTruth {
    pub start_s: f64,
    pub end_s: f64,
    pub start_ns: u64,
    pub end_ns: u64,
}

/// A turn of the store's dock in place, so that the recording's `world` (and an odometry's
/// `odom`, x = the dock heading at the start) is rotated against the store's axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DockYawOffset {
    /// Turned by this many degrees (counter-clockwise seen from above).
    Deg(f64),
    /// Turned by an angle drawn uniform in ±45° from the run's seed (its own random stream).
    Random,
}

impl std::str::FromStr for DockYawOffset {
    type Err = String;

    /// `random`, or degrees (`30`, `-12.5`).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.trim() == "random" {
            return Ok(DockYawOffset::Random);
        }
        match s.trim().parse::<f64>() {
            Ok(d) if d.is_finite() => Ok(DockYawOffset::Deg(d)),
            _ => Err(format!("{s:?}: expected degrees (e.g. 30) or random")),
        }
    }
}

/// How a recording's last run ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RunEnding {
    /// Back on the dock, with the drawn docking error (lateral and yaw) actually applied.
    #[default]
    Seated,
    /// At rest 0.3–1.5 m from the dock, facing any way (a failed docking, parked by hand).
    Parked,
    /// Stopped where it is, mid-store, by an end command (recorded on `/control`).
    EndCommand,
    /// A docking that needs two tries: the first backs on misaligned and short of the dock,
    /// drives out to the approach point and backs on again (then seated, as `Seated`).
    Retry,
}

impl RunEnding {
    /// Every ending, in the order `--end` lists them.
    pub const ALL: [RunEnding; 4] =
        [RunEnding::Seated, RunEnding::Parked, RunEnding::EndCommand, RunEnding::Retry];

    /// The name in `--end` and in the metadata.
    pub fn as_str(self) -> &'static str {
        match self {
            RunEnding::Seated => "seated",
            RunEnding::Parked => "parked",
            RunEnding::EndCommand => "end-command",
            RunEnding::Retry => "retry",
        }
    }
}

/// `--end`: one ending, or one drawn per run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndingSpec {
    /// This ending.
    Kind(RunEnding),
    /// Drawn from the run's seed (its own random stream): seated 40 %, parked 25 %, retry
    /// 20 %, end command 15 %.
    Mixed,
}

impl Default for EndingSpec {
    fn default() -> Self {
        EndingSpec::Kind(RunEnding::Seated)
    }
}

impl EndingSpec {
    fn draw(self, r: &mut ChaCha8Rng) -> RunEnding {
        let u: f64 = r.random();
        match self {
            EndingSpec::Kind(k) => k,
            EndingSpec::Mixed if u < 0.40 => RunEnding::Seated,
            EndingSpec::Mixed if u < 0.65 => RunEnding::Parked,
            EndingSpec::Mixed if u < 0.85 => RunEnding::Retry,
            EndingSpec::Mixed => RunEnding::EndCommand,
        }
    }
}

impl std::str::FromStr for EndingSpec {
    type Err = String;

    /// `seated`, `parked`, `end-command`, `retry` or `mixed`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "mixed" {
            return Ok(EndingSpec::Mixed);
        }
        RunEnding::ALL
            .iter()
            .find(|k| k.as_str() == s)
            .map(|&k| EndingSpec::Kind(k))
            .ok_or_else(|| format!("{s:?}: expected seated, parked, end-command, retry or mixed"))
    }
}

/// The drawn ending of a recording's last run (the `ending` of the `piggyback.sim` metadata).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct EndParams {
    pub kind: RunEnding,
    /// Parked: distance from the dock, m (0.3–1.5; shortened where the floor is not free).
    pub parked_m: f64,
    /// Parked: bearing of the parking spot from the dock's heading, deg (±70).
    pub parked_bearing_deg: f64,
    /// Parked: the robot's heading there, relative to its heading on the dock, deg (any).
    pub parked_yaw_deg: f64,
}

impl EndParams {
    fn draw(spec: EndingSpec, r: &mut ChaCha8Rng) -> Self {
        let kind = spec.draw(r);
        Self {
            kind,
            parked_m: r.random_range(0.3..1.5),
            parked_bearing_deg: r.random_range(-70.0..70.0),
            parked_yaw_deg: r.random_range(-180.0..180.0),
        }
    }
}

/// Half-width of the range a [`DockYawOffset::Random`] turn is drawn from, degrees.
pub const RANDOM_DOCK_YAW_MAX_DEG: f64 = 45.0;

/// What to simulate.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub store: Store,
    pub seed: u64,
    /// Run length; `None` = one full coverage pass and home. With a limit, the robot heads home
    /// in time to be docked at the end, and cleans again (lanes turned 90°) if time is left.
    /// With several runs, the length of each run: the first counted from the start (its first
    /// rest on the dock included), later ones from leaving the dock (the rest between runs comes
    /// on top); pauses lengthen their run.
    pub minutes: Option<f64>,
    /// Cleaning runs back to back (a day of cleaning), ≥ 1: after docking the robot rests
    /// [`Self::dock_rest_between_s`] on the dock and leaves again the same way (undock, edge
    /// pass, lanes turned 90° per run), with a redrawn docking error.
    pub runs: u32,
    /// Rest on the dock between runs, s.
    pub dock_rest_between_s: f64,
    /// Stops mid-run away from the dock (motors off, no wheel motion: the same rest as on the
    /// dock).
    pub pauses: Vec<Pause>,
    pub camera: CameraConfig,
    /// Also write Foxglove `PoseInFrame` of the true `base_link` pose.
    pub foxglove_truth: bool,
    /// Replace the drawn IMU errors by a perfect IMU (tests).
    pub perfect_imu: bool,
    /// Turn off chassis pitch/roll/heave (tests of the pure kinematics).
    pub rigid_chassis: bool,
    /// Coverage pattern: lanes (default) or random bounce.
    pub pattern: Pattern,
    /// Turn the store's dock in place (`None`: the store's own dock yaw).
    pub dock_yaw_offset: Option<DockYawOffset>,
    /// The phone's mount yaw, deg, in place of the drawn one (`None`: drawn, ±20°).
    pub mount_yaw_deg: Option<f64>,
    /// Delivered IMU rate, Hz: a divisor of 400 that 50 divides (50, 100, 200, 400); see
    /// [`ImuModel::with_rate`].
    pub imu_rate_hz: u32,
    /// How the last run ends (earlier runs of a day always end seated).
    pub ending: EndingSpec,
    /// A gyro warm-up settling at this yaw-rate bias, deg/min ([`GyroWarmUp`]); `None`: none.
    pub gyro_warmup_deg_per_min: Option<f64>,
    /// The names and depth written: the truth, or what real models would answer
    /// ([`crate::perceive`]).
    pub perception: PerceptionSpec,
    /// The store's day (`--day K`): what changed in its products since day 0, already applied
    /// to [`Self::store`] ([`Store::apply_days`]); `None`: the store as built.
    pub store_day: Option<crate::store::StoreDay>,
    /// Which of the store's robots (`--robot N`): 1, the store's own dock; 2, a second robot
    /// docked at [`Store::second_dock`].
    pub store_robot: u32,
}

impl SimConfig {
    pub fn new(store: Store, seed: u64) -> Self {
        Self {
            store,
            seed,
            minutes: None,
            runs: 1,
            dock_rest_between_s: 60.0,
            pauses: Vec::new(),
            camera: CameraConfig::default(),
            foxglove_truth: true,
            perfect_imu: false,
            rigid_chassis: false,
            pattern: Pattern::Lanes,
            dock_yaw_offset: None,
            mount_yaw_deg: None,
            imu_rate_hz: 50,
            ending: EndingSpec::default(),
            gyro_warmup_deg_per_min: None,
            perception: PerceptionSpec::Ideal,
            store_day: None,
            store_robot: 1,
        }
    }
}

/// The phone mount, drawn per run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MountParams {
    pub orientation: PhoneOrientation,
    /// Yaw offset of the camera from the driving direction, deg (±20).
    pub yaw_deg: f64,
    /// Tilt, deg (±6; positive looks down).
    pub tilt_deg: f64,
    /// Roll of the mount, deg (±2).
    pub roll_deg: f64,
    /// IMU position in `base_link`, m (horizontal within 15 cm of the centre, 0.10–0.18 m up).
    pub lever_arm_m: [f64; 3],
}

/// Everything drawn for one run (recorded as the `piggyback.sim` metadata).
#[derive(Debug, Clone, Serialize)]
pub struct RunParams {
    pub seed: u64,
    pub store: String,
    pub robot: RobotParams,
    pub chassis: ChassisParams,
    pub floor: FloorParams,
    pub imu: ImuParams,
    pub mount: MountParams,
    pub plan: PlanParams,
    pub intrinsics: Intrinsics,
    pub camera: CameraConfig,
    /// Rest on the dock before leaving and after returning, s.
    pub rest_start_s: f64,
    pub rest_end_s: f64,
    /// Docking error at the end (lateral m, yaw rad), applied to a seated run's last pose.
    pub dock_error: [f64; 2],
    /// How the last run ends.
    pub ending: EndParams,
    /// Phone clock at true time 0, ns since the Unix epoch.
    pub t0_ns: u64,
    pub gravity_mps2: f64,
    /// Runs back to back (left out when 1, so single-run metadata stays as it was).
    #[serde(skip_serializing_if = "is_one")]
    pub runs: u32,
    /// Rest on the dock between runs, s (only with several runs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dock_rest_between_s: Option<f64>,
    /// The pauses asked for (left out when none).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pauses: Vec<Pause>,
    /// How far the store's dock was turned in place, degrees (left out when it was not; the
    /// `store_plan` and `world_in_map` metadata hold the turned dock).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dock_yaw_offset_deg: Option<f64>,
    /// The realistic perception drawn (`--perception realistic`; left out when ideal).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perception: Option<PerceptionParams>,
    /// The store's day and what changed in its products since day 0 (`--day K`; left out
    /// without).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub store_day: Option<crate::store::StoreDay>,
    /// Which of the store's robots (`--robot N`; left out for the store's own, 1): its dock is
    /// `world_in_map`.
    #[serde(skip_serializing_if = "is_one")]
    pub store_robot: u32,
}

/// `store` as robot `robot` of it sees it: robot 1 at the store's own dock, robot 2 at
/// [`Store::second_dock`].
pub fn robot_store(store: &Store, robot: u32) -> Result<Store, SimError> {
    match robot {
        1 => Ok(store.clone()),
        2 => {
            let mut s = store.clone();
            s.dock = store.second_dock().ok_or_else(|| {
                SimError::Args(format!(
                    "--robot 2: the store {} has no second place by a wall where a robot docks",
                    store.name
                ))
            })?;
            s.validate(&format!("{} (the second robot's dock)", store.name))?;
            Ok(s)
        }
        n => Err(SimError::Args(format!("--robot {n}: a store has robots 1 (its own dock) and 2"))),
    }
}

fn is_one(v: &u32) -> bool {
    *v == 1
}

impl RunParams {
    /// True when the recording's run schedule differs from the classic single run without
    /// pauses (then the metadata also carries the runs and pauses as they happened).
    pub fn has_schedule(&self) -> bool {
        self.runs != 1 || !self.pauses.is_empty()
    }
}

/// What a run produced.
#[derive(Debug, Clone, Serialize)]
pub struct SimSummary {
    pub duration_s: f64,
    pub imu_samples: u64,
    pub imu_dropped: u64,
    pub frames: u64,
    pub bumps: u32,
    pub passes: u32,
    pub path_length_m: f64,
    /// `base_link` in `map`, every 0.2 s.
    pub trace: Vec<[f64; 2]>,
    /// Final docking offset from the start pose (m).
    pub end_offset_m: f64,
    /// The cleaning runs, in order (one unless [`SimConfig::runs`] > 1).
    pub runs: Vec<RunTruth>,
    /// The pauses as applied, in order (a pause asked for after the last run is left out).
    pub pauses: Vec<PauseTruth>,
}

/// True robot pose (`base_link` in `world`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotTruth {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    pub body: BodyState,
}

/// One rendered frame with its side channels.
pub struct FrameOut<'a> {
    pub t_ns: u64,
    pub seq: u64,
    pub width: u32,
    pub height: u32,
    pub jpeg: &'a [u8],
    pub intrinsics: Intrinsics,
    /// The camera's optical frame in `base_link` (the mount's calibration): translation, m,
    /// and rotation `base_link ← optical`.
    pub base_t_optical: Vector3<f64>,
    pub base_q_optical: nalgebra::UnitQuaternion<f64>,
    pub depth: Option<(Intrinsics, &'a [f32])>,
    /// (name, box, distance from the camera to the product's centre, m)
    pub products: Vec<(String, SeenProduct, f64)>,
}

/// Receives a run's outputs, in time order per stream.
pub trait Sink {
    /// Called once before the first sample.
    fn start(
        &mut self,
        _params: &RunParams,
        _store: &Store,
        _world_products: &[(String, Vector3<f64>, Vector3<f64>)],
    ) -> Result<(), SimError> {
        Ok(())
    }
    /// Every physics step (400 Hz), in `world`: the exact motion and the ideal IMU reading.
    fn internal(&mut self, _t_s: f64, _body: &BodyState, _phone: &PhoneState, _ideal: &ImuReading) {
    }
    /// A delivered IMU sample.
    fn imu(&mut self, _s: &ImuOutput) -> Result<(), SimError> {
        Ok(())
    }
    /// Ground truth at 50 Hz.
    fn truth(
        &mut self,
        _t_ns: u64,
        _robot: &RobotTruth,
        _phone: &PhoneState,
    ) -> Result<(), SimError> {
        Ok(())
    }
    /// A camera frame.
    fn frame(&mut self, _f: &FrameOut<'_>) -> Result<(), SimError> {
        Ok(())
    }

    /// An end command reached the robot at `t_ns` (phone clock), as the daemon records one.
    fn end_command(&mut self, _t_ns: u64) -> Result<(), SimError> {
        Ok(())
    }
    /// Called once after the last sample, with the run's summary.
    fn finish(&mut self, _summary: &SimSummary) -> Result<(), SimError> {
        Ok(())
    }
}

fn stream(seed: u64, id: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(id);
    r
}

/// The way home planned for a run's end.
struct HomePlan {
    legs: Vec<crate::planner::Leg>,
    /// The heading to turn to on the spot at the end (seated: the dock's plus the docking
    /// error; parked: any).
    final_heading: Option<f64>,
    /// Stop where it is: an end command follows.
    end_command: bool,
}

/// An end command reaches the robot this long after it stopped, s.
const END_COMMAND_AFTER_S: f64 = 3.0;

impl HomePlan {
    /// Hands the plan to the robot; the time of the end command to send, if any.
    fn apply(self, robot: &mut Robot, t: f64) -> Option<f64> {
        robot.legs.extend(self.legs);
        robot.final_heading = self.final_heading;
        self.end_command.then_some(t + END_COMMAND_AFTER_S)
    }
}

/// A prepared run.
pub struct Simulation {
    pub cfg: SimConfig,
    pub params: RunParams,
    mount: Mount,
}

impl Simulation {
    /// Draws every parameter of the run from `cfg.seed`.
    pub fn new(cfg: SimConfig) -> Result<Self, SimError> {
        let c = cfg.camera;
        if c.fps > 0 && 400 % c.fps != 0 {
            return Err(SimError::Args(format!("--fps {} must divide 400", c.fps)));
        }
        if c.fps > 0 && !(32..=4096).contains(&c.long_side_px) {
            return Err(SimError::Args("the image's long side must be 32..4096 px".into()));
        }
        if c.depth_downsample == 0 {
            return Err(SimError::Args("--depth-downsample must be at least 1".into()));
        }
        if let Some(m) = cfg.minutes
            && !(m > 0.0 && m.is_finite())
        {
            return Err(SimError::Args(format!("--minutes {m} must be positive")));
        }
        if cfg.runs == 0 {
            return Err(SimError::Args("--runs must be at least 1".into()));
        }
        if ![50, 100, 200, 400].contains(&cfg.imu_rate_hz) {
            return Err(SimError::Args(format!(
                "--imu-rate-hz {} must be 50, 100, 200 or 400",
                cfg.imu_rate_hz
            )));
        }
        if !(cfg.dock_rest_between_s >= 0.0 && cfg.dock_rest_between_s.is_finite()) {
            return Err(SimError::Args(format!(
                "--dock-rest-between {} must be a time ≥ 0 s",
                cfg.dock_rest_between_s
            )));
        }
        for pz in &cfg.pauses {
            pz.check().map_err(|e| SimError::Args(format!("--pause: {e}")))?;
        }
        let mut cfg = cfg;
        cfg.pauses.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
        cfg.store = robot_store(&cfg.store, cfg.store_robot)?;
        let seed = cfg.seed;
        // The dock's turn comes from a stream of its own, so nothing else shifts.
        let dock_yaw_offset_deg = cfg.dock_yaw_offset.map(|d| match d {
            DockYawOffset::Deg(v) => v,
            DockYawOffset::Random => {
                stream(seed, 12).random_range(-RANDOM_DOCK_YAW_MAX_DEG..RANDOM_DOCK_YAW_MAX_DEG)
            }
        });
        if let Some(d) = cfg.mount_yaw_deg
            && !(d.is_finite() && d.abs() <= 45.0)
        {
            return Err(SimError::Args(format!(
                "--mount-yaw-deg {d}: expected an angle within ±45 degrees"
            )));
        }
        if let Some(d) = dock_yaw_offset_deg {
            if !d.is_finite() {
                return Err(SimError::Args(format!("--dock-yaw-offset-deg {d} is not an angle")));
            }
            cfg.store.dock.yaw = wrap_angle(cfg.store.dock.yaw + d.to_radians());
            cfg.store.validate(&format!("{} (dock turned {d:.2}°)", cfg.store.name))?;
        }
        let mut r_robot = stream(seed, 1);
        let mut r_mount = stream(seed, 2);
        let mut r_imu = stream(seed, 3);
        let mut r_plan = stream(seed, 4);
        let mut r_misc = stream(seed, 5);
        let robot = RobotParams::draw(&mut r_robot);
        let mut chassis = ChassisParams::draw(&mut r_robot);
        let mut floor = FloorParams::draw(&mut r_robot);
        if cfg.rigid_chassis {
            floor.grout_drop_m = 0.0;
            floor.roughness_m = 0.0;
            chassis.accel_tilt_rad_per_mps2 = 0.0;
            chassis.bump_kick = 0.0;
        }
        let orientation = match r_mount.random_range(0..4) {
            0 | 1 => PhoneOrientation::Portrait,
            2 => PhoneOrientation::LandscapeLeft,
            _ => PhoneOrientation::LandscapeRight,
        };
        let rad = 0.15 * r_mount.random::<f64>().sqrt();
        let ang = r_mount.random_range(0.0..std::f64::consts::TAU);
        let mount_p = MountParams {
            orientation,
            // (drawn either way, so that every later draw stays the same)
            yaw_deg: match (r_mount.random_range(-20.0..20.0), cfg.mount_yaw_deg) {
                (_, Some(d)) => d,
                (drawn, None) => drawn,
            },
            tilt_deg: r_mount.random_range(-6.0..6.0),
            roll_deg: r_mount.random_range(-2.0..2.0),
            lever_arm_m: [rad * ang.cos(), rad * ang.sin(), r_mount.random_range(0.10..0.18)],
        };
        let mut imu =
            if cfg.perfect_imu { ImuParams::perfect() } else { ImuParams::draw(&mut r_imu) };
        if let Some(d) = cfg.gyro_warmup_deg_per_min {
            if !(d.is_finite() && (0.0..=60.0).contains(&d)) {
                return Err(SimError::Args(format!(
                    "--gyro-warmup-deg-per-min {d}: expected 0 to 60 degrees per minute"
                )));
            }
            // A stream of its own, so nothing else shifts.
            imu.gyro_warmup = Some(GyroWarmUp::draw(d, &mut stream(seed, 14)));
        }
        // Lanes mostly follow the walls, sometimes not.
        let base_dir = if r_plan.random_bool(0.5) { 0.0 } else { std::f64::consts::FRAC_PI_2 };
        let lane_dir = if r_plan.random_bool(0.7) {
            base_dir + r_plan.random_range(-3f64..3.0).to_radians()
        } else {
            r_plan.random_range(0.0..std::f64::consts::PI)
        };
        let plan = PlanParams {
            lane_spacing_m: r_plan.random_range(0.22..0.35),
            lane_direction_rad: lane_dir,
            edge_ccw: r_plan.random_bool(0.5),
            pattern: cfg.pattern,
        };
        let long = c.long_side_px;
        let short = (long * 3 / 4).max(1);
        let (w, h) = if orientation.is_portrait() { (short, long) } else { (long, short) };
        let fov = r_misc.random_range(60f64..75.0).to_radians();
        let f = f64::from(long) * 0.5 / (fov * 0.5).tan();
        let intrinsics = Intrinsics {
            width: w,
            height: h,
            fx: f,
            fy: f * r_misc.random_range(0.998..1.002),
            cx: (f64::from(w) - 1.0) * 0.5
                + r_misc.random_range(-2.0..2.0) * f64::from(long) / 320.0,
            cy: (f64::from(h) - 1.0) * 0.5
                + r_misc.random_range(-2.0..2.0) * f64::from(long) / 320.0,
        };
        let offset_s = r_misc.random_range(0..365 * 86_400u64);
        let params = RunParams {
            seed,
            store: cfg.store.name.clone(),
            robot,
            chassis,
            floor,
            imu,
            mount: mount_p,
            plan,
            intrinsics,
            camera: c,
            rest_start_s: r_misc.random_range(5.0..20.0),
            rest_end_s: r_misc.random_range(10.0..30.0),
            dock_error: [
                r_misc.random_range(-0.01..0.01),
                r_misc.random_range(-1f64..1.0).to_radians(),
            ],
            ending: EndParams::draw(cfg.ending, &mut stream(seed, 13)),
            t0_ns: (EPOCH_BASE_S + offset_s) * 1_000_000_000,
            gravity_mps2: STANDARD_GRAVITY,
            runs: cfg.runs,
            dock_rest_between_s: (cfg.runs > 1).then_some(cfg.dock_rest_between_s),
            pauses: cfg.pauses.clone(),
            dock_yaw_offset_deg,
            perception: (cfg.perception == PerceptionSpec::Realistic)
                .then(|| PerceptionParams::draw(&mut stream(seed, 15))),
            store_day: cfg.store_day.clone(),
            store_robot: cfg.store_robot,
        };
        let mount = Mount {
            lever_arm: Vector3::from(mount_p.lever_arm_m),
            rotation: mount_rotation(
                orientation,
                mount_p.yaw_deg.to_radians(),
                mount_p.tilt_deg.to_radians(),
                mount_p.roll_deg.to_radians(),
            ),
            camera: orientation.camera(),
        };
        Ok(Self { cfg, params, mount })
    }

    pub fn mount(&self) -> &Mount {
        &self.mount
    }

    /// Runs to the end, feeding `sink`; `progress` gets the fraction done (by time or plan).
    pub fn run(
        &self,
        sink: &mut dyn Sink,
        progress: &mut dyn FnMut(f64),
    ) -> Result<SimSummary, SimError> {
        let p = &self.params;
        let store = &self.cfg.store;
        let planner = Planner::new(store);
        let (dock, approach) = dock_points(store);
        let home_field = planner.grid.distance_field(approach, TRANSIT_CLEARANCE_M);
        let yaw0 = store.dock.yaw;
        let (s0, c0) = yaw0.sin_cos();
        // world = Rz(−yaw0)(map − dock)
        let to_world = |x: f64, y: f64| {
            let (dx, dy) = (x - dock.x, y - dock.y);
            (c0 * dx + s0 * dy, -s0 * dx + c0 * dy)
        };
        let rot_w = Rotation3::from_axis_angle(&Vector3::z_axis(), -yaw0);
        let world_products: Vec<(String, Vector3<f64>, Vector3<f64>)> = store
            .products
            .iter()
            .map(|pr| {
                let (x, y) = to_world(pr.position.x, pr.position.y);
                (pr.name.clone(), Vector3::new(x, y, pr.position.z), rot_w * pr.normal)
            })
            .collect();
        sink.start(p, store, &world_products)?;

        let mut robot =
            Robot::new(p.robot, p.chassis, p.floor, (dock.x, dock.y, yaw0), stream(p.seed, 6));
        if self.cfg.rigid_chassis {
            robot.rigid();
        }
        robot.settle();
        let mut imu = ImuModel::new(p.imu.clone(), self.mount.rotation, p.t0_ns, stream(p.seed, 7))
            .with_rate(self.cfg.imu_rate_hz);
        let floor_rgb = {
            let mut r = stream(p.seed, 8);
            hsv_to_rgb(
                r.random_range(0.05..0.15),
                r.random_range(0.05..0.3),
                r.random_range(0.55..0.85),
            )
        };
        let cam = self.cfg.camera;
        let mut perceiver = p.perception.map(|pp| {
            let names = store.products.iter().map(|x| x.name.clone()).collect();
            Perceiver::new(pp, stream(self.cfg.seed, 16), names)
        });
        let mut renderer = (cam.fps > 0)
            .then(|| Renderer::new(store, floor_rgb, p.floor.tile_m, p.floor.tile_offset_m));
        let frame_every = 400u32.checked_div(cam.fps).map_or(u64::MAX, u64::from);
        let limit_s = self.cfg.minutes.map(|m| m * 60.0);

        robot.rest_until(p.rest_start_s);
        let mut phase = Phase::DockedStart;
        let mut returning = false;
        let mut passes = 0u32;
        let mut plan_dir = p.plan.lane_direction_rad;
        let mut expected_clean_s = 0.0;
        let mut summary = SimSummary {
            duration_s: 0.0,
            imu_samples: 0,
            imu_dropped: 0,
            frames: 0,
            bumps: 0,
            passes: 0,
            path_length_m: 0.0,
            trace: Vec::new(),
            end_offset_m: 0.0,
            runs: Vec::new(),
            pauses: Vec::new(),
        };
        let mut frame_seq = 0u64;
        let mut jpeg = Vec::with_capacity(64 * 1024);
        let mut k: u64 = 0;
        let mut last = robot.position();
        let mut last_progress = -1.0;
        let lateral = Vector2::new(-s0, c0);
        let mut dock_target = dock + lateral * p.dock_error[0];
        let return_legs = |from: Point2<f64>,
                           target: Point2<f64>|
         -> Result<Vec<crate::planner::Leg>, SimError> {
            let mut legs = planner.return_home(from).ok_or_else(|| SimError::Plan {
                store: store.name.clone(),
                why: format!("no way back to the dock from ({:.2}, {:.2})", from.x, from.y),
            })?;
            if let Some(pt) = legs.last_mut().and_then(|l| l.points.last_mut()) {
                *pt = target;
            }
            Ok(legs)
        };
        // The way home, as the run's ending has it (earlier runs of a day always dock).
        let plan_home = |from: Point2<f64>,
                         target: Point2<f64>,
                         last_run: bool|
         -> Result<HomePlan, SimError> {
            let end = if last_run { p.ending.kind } else { RunEnding::Seated };
            let seated_yaw = last_run.then_some(yaw0 + p.dock_error[1]);
            if end == RunEnding::EndCommand {
                return Ok(HomePlan { legs: Vec::new(), final_heading: None, end_command: true });
            }
            let mut legs = return_legs(from, target)?;
            let h = Vector2::new(yaw0.cos(), yaw0.sin());
            let final_heading = match end {
                RunEnding::Seated | RunEnding::EndCommand => seated_yaw,
                RunEnding::Retry => {
                    // First try: backs on misaligned and stops short, drives out, tries again.
                    let side = if p.dock_error[1] >= 0.0 { 1.0 } else { -1.0 };
                    let miss = dock + h * 0.12 + lateral * (0.05 * side);
                    let again = legs.pop().into_iter();
                    legs.push(crate::planner::Leg {
                        kind: LegKind::Dock,
                        points: vec![approach, miss],
                        reverse: true,
                    });
                    legs.push(crate::planner::Leg {
                        kind: LegKind::Undock,
                        points: vec![miss, approach],
                        reverse: false,
                    });
                    legs.extend(again);
                    seated_yaw
                }
                RunEnding::Parked => {
                    legs.pop();
                    let e = p.ending;
                    let (sb, cb) = (yaw0 + e.parked_bearing_deg.to_radians()).sin_cos();
                    let spot = (0..8)
                        .map(|i| dock + Vector2::new(cb, sb) * (e.parked_m - 0.15 * f64::from(i)))
                        .find(|q| {
                            (q - dock).norm() >= 0.3
                                && crate::planner::segment_free(
                                    store,
                                    approach,
                                    *q,
                                    TRANSIT_CLEARANCE_M,
                                )
                        })
                        .unwrap_or(approach);
                    tracing::debug!(
                        x = spot.x,
                        y = spot.y,
                        from_dock_m = (spot - dock).norm(),
                        "parked beside the dock"
                    );
                    legs.push(crate::planner::Leg {
                        kind: LegKind::Transit,
                        points: vec![approach, spot],
                        reverse: false,
                    });
                    Some(yaw0 + e.parked_yaw_deg.to_radians())
                }
            };
            Ok(HomePlan { legs, final_heading, end_command: false })
        };
        let mut end_command_at: Option<f64> = None;
        // Runs after the first redraw their docking error from a stream of their own, so the
        // first run (and a single-run recording) is what it always was.
        let mut r_runs = stream(p.seed, 10);
        // Bounce headings: a stream of their own (lane runs never draw from it).
        let mut r_bounce = stream(p.seed, 11);
        let bounce_pass_m = store.free_area_m2() / p.plan.lane_spacing_m;
        let runs = self.cfg.runs.max(1);
        let mut run_index = 0u32;
        // Start of the current run's time limit, s: 0 for the first run (its first rest on the
        // dock included, as in a single run), the moment it leaves the dock for later ones.
        let mut window_start_s = 0.0;
        // Pause time applied in the current run (lengthens its time limit).
        let mut window_pause_s = 0.0;
        let mut run_start_s = 0.0;
        let pauses = &self.cfg.pauses;
        let mut next_pause = 0usize;
        let mut paused_until: Option<f64> = None;
        let t_ns_of = |t: f64| p.t0_ns + (t * 1e9).round() as u64;
        let total_pause_s: f64 = pauses.iter().map(|pz| pz.duration_s).sum();
        loop {
            let t = k as f64 * PHYSICS_DT_S;
            let last_run = run_index + 1 >= runs;
            // Rest on the dock that the run's time limit must leave room for at its end.
            let rest_after_s = if last_run { p.rest_end_s } else { 0.0 };
            let deadline_s = limit_s.map(|l| window_start_s + l + window_pause_s);
            if paused_until.is_some_and(|u| t >= u) {
                paused_until = None;
            }
            if robot.between_legs() {
                let pos = robot.position();
                if robot.idle() {
                    match phase {
                        Phase::DockedStart => {
                            phase = Phase::Cleaning;
                            run_start_s = t;
                            let pp = PlanParams { lane_direction_rad: plan_dir, ..p.plan };
                            let legs = match p.plan.pattern {
                                Pattern::Lanes => {
                                    let mut legs = planner.edge_pass(&pp);
                                    let end = legs
                                        .last()
                                        .and_then(|l| l.points.last().copied())
                                        .unwrap_or(pos);
                                    legs.extend(planner.lanes(&pp, end));
                                    legs
                                }
                                Pattern::Bounce => {
                                    let undock = planner.undock();
                                    let end = undock.points.last().copied().unwrap_or(pos);
                                    let mut legs = vec![undock];
                                    legs.extend(planner.bounce(
                                        end,
                                        yaw0,
                                        bounce_pass_m,
                                        p.robot.backoff_m,
                                        &mut r_bounce,
                                    ));
                                    legs
                                }
                            };
                            expected_clean_s +=
                                Planner::length(&legs) / p.robot.speed_mps * 1.6 + 1.0;
                            robot.legs.extend(legs);
                            passes += 1;
                        }
                        Phase::Cleaning if !returning => {
                            let left = deadline_s.map(|l| l - t);
                            let home_s =
                                planner.grid.field_at(&home_field, pos, TRANSIT_CLEARANCE_M)
                                    / p.robot.speed_mps
                                    * 1.15
                                    + 12.0
                                    + rest_after_s;
                            if left.is_some_and(|l| l > home_s + 90.0) {
                                plan_dir += std::f64::consts::FRAC_PI_2;
                                let pp = PlanParams { lane_direction_rad: plan_dir, ..p.plan };
                                let legs = match p.plan.pattern {
                                    Pattern::Lanes => planner.lanes(&pp, pos),
                                    Pattern::Bounce => planner.bounce(
                                        pos,
                                        robot.yaw,
                                        bounce_pass_m,
                                        p.robot.backoff_m,
                                        &mut r_bounce,
                                    ),
                                };
                                expected_clean_s +=
                                    Planner::length(&legs) / p.robot.speed_mps * 1.6;
                                robot.legs.extend(legs);
                                passes += 1;
                            } else {
                                returning = true;
                                let h = plan_home(pos, dock_target, last_run)?;
                                end_command_at = h.apply(&mut robot, t);
                            }
                        }
                        Phase::Cleaning => {
                            summary.runs.push(RunTruth {
                                start_s: run_start_s,
                                end_s: t,
                                start_ns: t_ns_of(run_start_s),
                                end_ns: t_ns_of(t),
                            });
                            tracing::debug!(
                                run = run_index,
                                start_s = run_start_s,
                                end_s = t,
                                "run docked"
                            );
                            returning = false;
                            if last_run {
                                phase = Phase::DockedEnd;
                                robot.rest_until(t + p.rest_end_s);
                            } else {
                                // Rest, then leave again the same way, lanes turned 90°.
                                phase = Phase::DockedStart;
                                robot.rest_until(t + self.cfg.dock_rest_between_s);
                                run_index += 1;
                                window_start_s = t + self.cfg.dock_rest_between_s;
                                window_pause_s = 0.0;
                                plan_dir = p.plan.lane_direction_rad
                                    + f64::from(run_index) * std::f64::consts::FRAC_PI_2;
                                dock_target = dock + lateral * r_runs.random_range(-0.01..0.01);
                            }
                        }
                        Phase::DockedEnd => phase = Phase::Done,
                        Phase::Done => {}
                    }
                }
                if phase == Phase::Done {
                    break;
                }
            }
            // A pause takes effect while cleaning, mid-action, off the dock legs and away from the
            // dock (so that it never looks like docking).
            if paused_until.is_none()
                && phase == Phase::Cleaning
                && !robot.between_legs()
                && !matches!(robot.leg_kind, Some(LegKind::Undock | LegKind::Dock))
                && (robot.position() - dock).norm() >= PAUSE_MIN_DOCK_DISTANCE_M
                && let Some(pz) = pauses.get(next_pause)
                && t >= pz.at_s
            {
                let until = t + pz.duration_s;
                robot.pause_until(until);
                paused_until = Some(until);
                window_pause_s += pz.duration_s;
                next_pause += 1;
                summary.pauses.push(PauseTruth {
                    start_s: t,
                    end_s: until,
                    start_ns: t_ns_of(t),
                    end_ns: t_ns_of(until),
                });
                tracing::debug!(start_s = t, end_s = until, "pause");
            }
            if k.is_multiple_of(400)
                && phase == Phase::Cleaning
                && !returning
                && !robot.idle()
                && paused_until.is_none()
            {
                let pos = robot.position();
                {
                    if let Some(l) = deadline_s {
                        let home_s = planner.grid.field_at(&home_field, pos, TRANSIT_CLEARANCE_M)
                            / p.robot.speed_mps
                            * 1.15
                            + 12.0
                            + rest_after_s;
                        if t + home_s >= l {
                            robot.clear_plan();
                            returning = true;
                            let h = plan_home(pos, dock_target, last_run)?;
                            end_command_at = h.apply(&mut robot, t);
                        }
                    }
                }
            }
            if let Some(at) = end_command_at
                && t >= at
            {
                end_command_at = None;
                sink.end_command(imu.phone_time_ns(t))?;
            }
            robot.step(t);
            k += 1;
            let t1 = k as f64 * PHYSICS_DT_S;
            let motors_on = phase == Phase::Cleaning && paused_until.is_none();
            // Body state in world.
            let b = robot.body_state(t1);
            let (wx, wy) = to_world(b.position.x, b.position.y);
            let body = BodyState {
                position: Vector3::new(wx, wy, b.position.z),
                velocity: rot_w * b.velocity,
                acceleration: rot_w * b.acceleration,
                rotation: rot_w * b.rotation,
                omega: rot_w * b.omega,
                alpha: rot_w * b.alpha,
            };
            let phone = phone_state(&body, &self.mount);
            let ideal = ideal_imu(&body, &self.mount, p.gravity_mps2);
            sink.internal(t1, &body, &phone, &ideal);
            if let Some(s) = imu.push(t1, ideal.specific_force, ideal.angular_rate, motors_on) {
                summary.imu_samples += 1;
                sink.imu(&s)?;
            }
            if k.is_multiple_of(DECIMATION) {
                let t_ns = p.t0_ns + (t1 * 1e9).round() as u64;
                let truth = RobotTruth { x: wx, y: wy, yaw: wrap_angle(robot.yaw - yaw0), body };
                sink.truth(t_ns, &truth, &phone)?;
            }
            if k.is_multiple_of(80) {
                let here = robot.position();
                summary.path_length_m += (here - last).norm();
                last = here;
                summary.trace.push([here.x, here.y]);
                let n = f64::from(runs);
                let frac = match limit_s {
                    Some(l) => t1 / (l * n + total_pause_s),
                    None => {
                        t1 / (expected_clean_s / (f64::from(run_index) + 1.0) * n
                            + p.rest_start_s
                            + p.rest_end_s
                            + (n - 1.0) * self.cfg.dock_rest_between_s
                            + 60.0 * n
                            + total_pause_s)
                    }
                }
                .min(0.999);
                if frac - last_progress > 0.002 {
                    last_progress = frac;
                    progress(frac);
                }
            }
            if let Some(r) = renderer.as_mut()
                && k.is_multiple_of(frame_every)
            {
                // Camera at the phone's position; `map ← optical` for the renderer.
                let pos_map = Vector3::new(b.position.x, b.position.y, b.position.z)
                    + b.rotation * self.mount.lever_arm;
                let rot_map = b.rotation * self.mount.rotation * self.mount.camera;
                let want_depth =
                    cam.depth_every > 0 && frame_seq.is_multiple_of(u64::from(cam.depth_every));
                let out = r.render(
                    pos_map,
                    &rot_map,
                    &p.intrinsics,
                    if want_depth { cam.depth_downsample } else { 0 },
                );
                jpeg.clear();
                let mut enc =
                    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, cam.jpeg_quality);
                enc.encode(
                    &out.rgb,
                    p.intrinsics.width,
                    p.intrinsics.height,
                    image::ExtendedColorType::Rgb8,
                )?;
                let mut products: Vec<_> = out
                    .products
                    .iter()
                    .map(|sp| {
                        let pr = &store.products[sp.index];
                        let dist = (pr.position.coords - pos_map).norm();
                        (pr.name.clone(), sp.clone(), dist)
                    })
                    .collect();
                // what real models would answer, from their own random stream
                let mut depth =
                    out.depth.as_ref().map(|(i, d)| (*i, std::borrow::Cow::Borrowed(d.as_slice())));
                if let Some(pc) = perceiver.as_mut() {
                    products = pc.names(products, p.intrinsics.width, p.intrinsics.height);
                    if let Some((_, d)) = depth.as_mut() {
                        *d = std::borrow::Cow::Owned(pc.depth(d));
                    }
                }
                let fo = FrameOut {
                    t_ns: imu.phone_time_ns(t1),
                    seq: frame_seq,
                    width: p.intrinsics.width,
                    height: p.intrinsics.height,
                    jpeg: &jpeg,
                    intrinsics: p.intrinsics,
                    base_t_optical: self.mount.lever_arm + Vector3::new(0.0, 0.0, b.position.z),
                    base_q_optical: nalgebra::UnitQuaternion::from_rotation_matrix(
                        &(self.mount.rotation * self.mount.camera),
                    ),
                    depth: depth.as_ref().map(|(i, d)| (*i, d.as_ref())),
                    products,
                };
                sink.frame(&fo)?;
                frame_seq += 1;
                summary.frames += 1;
            }
        }
        summary.duration_s = k as f64 * PHYSICS_DT_S;
        summary.imu_dropped = imu.dropped;
        summary.bumps = robot.bumps;
        if robot.contacts > 0 {
            tracing::debug!(contacts = robot.contacts, "bounce contacts");
        }
        summary.passes = passes;
        summary.end_offset_m = (robot.position() - dock).norm();
        sink.finish(&summary)?;
        progress(1.0);
        tracing::debug!(store = %store.name, seed = p.seed, duration_s = summary.duration_s, bumps = summary.bumps, "run finished");
        Ok(summary)
    }
}

fn v3(v: &Vector3<f64>) -> pb::Vector3 {
    pb::Vector3 { x: v.x, y: v.y, z: v.z }
}

fn quat(r: &Rotation3<f64>) -> pb::Quaternion {
    let q = UnitQuaternion::from_rotation_matrix(r);
    pb::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }
}

/// Writes a run into an MCAP recording in the project's schemas.
pub struct McapSink<'w> {
    pub writer: &'w mut Writer,
    pub foxglove_truth: bool,
    t0_ns: u64,
    /// The `piggyback.sim` metadata of a recording with a run schedule (several runs or
    /// pauses), held back to the end so that it can carry the runs and pauses as they happened.
    pending_meta: Option<BTreeMap<String, String>>,
}

impl<'w> McapSink<'w> {
    pub fn new(writer: &'w mut Writer, foxglove_truth: bool) -> Self {
        Self { writer, foxglove_truth, t0_ns: 0, pending_meta: None }
    }
}

impl Sink for McapSink<'_> {
    fn start(
        &mut self,
        params: &RunParams,
        store: &Store,
        world_products: &[(String, Vector3<f64>, Vector3<f64>)],
    ) -> Result<(), SimError> {
        self.t0_ns = params.t0_ns;
        let json = |v: &dyn erased::Json| v.to_json();
        let mut meta = BTreeMap::new();
        meta.insert("model_version".to_string(), SIM_MODEL_VERSION.to_string());
        meta.insert("seed".to_string(), params.seed.to_string());
        meta.insert("store".to_string(), store.name.clone());
        meta.insert("params".to_string(), json(params)?);
        meta.insert("store_plan".to_string(), json(store)?);
        meta.insert(
            "world_in_map".to_string(),
            format!("{{\"x\":{},\"y\":{},\"yaw\":{}}}", store.dock.x, store.dock.y, store.dock.yaw),
        );
        meta.insert(
            "frames".to_string(),
            "world: robot start pose on the dock, z up; map: the store plan; base_link: robot; phone: IMU/camera body".to_string(),
        );
        if params.has_schedule() {
            self.pending_meta = Some(meta);
        } else {
            self.writer.write_metadata("piggyback.sim", meta)?;
        }
        let t = params.t0_ns;
        self.writer.write(
            names::TRUTH_DOCK.mcap,
            t,
            &pb::Pose2D {
                t_ns: t,
                x: store.dock.x,
                y: store.dock.y,
                yaw: store.dock.yaw,
                covariance: vec![],
                frame_id: "map".into(),
                yaw_rate_bias: None,
            },
        )?;
        let products = world_products
            .iter()
            .map(|(n, p, nn)| pb::Product {
                name: n.clone(),
                position: Some(v3(p)),
                face_normal: Some(v3(nn)),
            })
            .collect();
        self.writer.write(names::TRUTH_PRODUCTS.mcap, t, &pb::ProductList { t_ns: t, products })?;
        Ok(())
    }

    fn finish(&mut self, summary: &SimSummary) -> Result<(), SimError> {
        if let Some(mut meta) = self.pending_meta.take() {
            let json = |v: &dyn erased::Json| v.to_json();
            meta.insert("runs".to_string(), json(&summary.runs)?);
            meta.insert("pauses".to_string(), json(&summary.pauses)?);
            self.writer.write_metadata("piggyback.sim", meta)?;
        }
        Ok(())
    }

    fn end_command(&mut self, t_ns: u64) -> Result<(), SimError> {
        let ev = pb::RunEvent {
            run_id: String::new(),
            t_ns,
            kind: pb::run_event::Kind::Ended as i32,
            reason: names::END_COMMAND.to_string(),
        };
        self.writer.write(names::CONTROL.mcap, t_ns, &ev)?;
        Ok(())
    }

    fn imu(&mut self, s: &ImuOutput) -> Result<(), SimError> {
        let m = pb::ImuSample {
            t_ns: s.t_ns,
            seq: s.seq,
            acc: Some(v3(&s.acc)),
            gyr: Some(v3(&s.gyr)),
        };
        self.writer.write(names::IMU.mcap, s.t_ns, &m)?;
        Ok(())
    }

    fn truth(&mut self, t_ns: u64, robot: &RobotTruth, phone: &PhoneState) -> Result<(), SimError> {
        self.writer.write(
            names::TRUTH_ROBOT_POSE.mcap,
            t_ns,
            &pb::Pose2D {
                t_ns,
                x: robot.x,
                y: robot.y,
                yaw: robot.yaw,
                covariance: vec![],
                frame_id: "world".into(),
                yaw_rate_bias: None,
            },
        )?;
        self.writer.write(
            names::TRUTH_PHONE_POSE.mcap,
            t_ns,
            &pb::Pose3D {
                t_ns,
                position: Some(v3(&phone.position)),
                orientation: Some(quat(&phone.rotation)),
                frame_id: "world".into(),
                child_frame_id: "phone".into(),
            },
        )?;
        if self.foxglove_truth {
            let q = quat(&robot.body.rotation);
            let pos = robot.body.position;
            let msg = foxglove::messages::PoseInFrame {
                timestamp: Some(foxglove::messages::Timestamp::new(
                    (t_ns / 1_000_000_000) as u32,
                    (t_ns % 1_000_000_000) as u32,
                )),
                frame_id: "world".into(),
                pose: Some(foxglove::messages::Pose {
                    position: Some(foxglove::messages::Vector3 { x: pos.x, y: pos.y, z: pos.z }),
                    orientation: Some(foxglove::messages::Quaternion {
                        x: q.x,
                        y: q.y,
                        z: q.z,
                        w: q.w,
                    }),
                }),
            };
            self.writer.write_foxglove(names::foxglove::TRUTH_POSE, t_ns, &msg)?;
        }
        Ok(())
    }

    fn frame(&mut self, f: &FrameOut<'_>) -> Result<(), SimError> {
        let i = f.intrinsics;
        self.writer.write_camera_info(&pb::CameraInfo {
            t_ns: f.t_ns,
            width: i.width,
            height: i.height,
            fx: i.fx,
            fy: i.fy,
            cx: i.cx,
            cy: i.cy,
            base_t_optical: Some(v3(&f.base_t_optical)),
            base_q_optical: Some(pb::Quaternion {
                x: f.base_q_optical.i,
                y: f.base_q_optical.j,
                z: f.base_q_optical.k,
                w: f.base_q_optical.w,
            }),
        })?;
        self.writer.write(
            names::FRAME.mcap,
            f.t_ns,
            &pb::Frame {
                t_ns: f.t_ns,
                seq: f.seq,
                width: f.width,
                height: f.height,
                encoding: pb::ImageEncoding::Jpeg as i32,
                data: f.jpeg.to_vec(),
            },
        )?;
        if let Some((di, d)) = f.depth {
            let mut bytes = Vec::with_capacity(d.len() * 4);
            for v in d {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            self.writer.write(
                names::DEPTH.mcap,
                f.t_ns,
                &pb::DepthImage {
                    t_ns: f.t_ns,
                    frame_seq: f.seq,
                    width: di.width,
                    height: di.height,
                    depth_m_f32le: bytes,
                    fx: di.fx,
                    fy: di.fy,
                    cx: di.cx,
                    cy: di.cy,
                    ..Default::default()
                },
            )?;
        }
        let products = f
            .products
            .iter()
            .map(|(n, b, d)| pb::ProductBox {
                name: n.clone(),
                x_min: b.x_min,
                y_min: b.y_min,
                x_max: b.x_max,
                y_max: b.y_max,
                distance_m: *d,
            })
            .collect();
        self.writer.write(
            names::PRODUCTS_SEEN.mcap,
            f.t_ns,
            &pb::VisibleProducts { t_ns: f.t_ns, frame_seq: f.seq, products, ..Default::default() },
        )?;
        Ok(())
    }
}

mod erased {
    use crate::SimError;

    /// Object-safe JSON serialisation for the metadata values.
    pub trait Json {
        fn to_json(&self) -> Result<String, SimError>;
    }

    impl<T: serde::Serialize> Json for T {
        fn to_json(&self) -> Result<String, SimError> {
            serde_json::to_string(self)
                .map_err(|e| SimError::Args(format!("cannot serialise metadata: {e}")))
        }
    }
}

/// Convenience: simulates `cfg` into `writer` (MCAP), returning the summary.
pub fn simulate(
    cfg: &SimConfig,
    writer: &mut Writer,
    progress: &mut dyn FnMut(f64),
) -> Result<SimSummary, SimError> {
    let sim = Simulation::new(cfg.clone())?;
    let mut sink = McapSink::new(writer, cfg.foxglove_truth);
    sim.run(&mut sink, progress)
}
