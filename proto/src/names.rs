//! Every name that crosses a process boundary, in one place: iceoryx2 bus services, MCAP topics
//! and zenoh key expressions. Nothing else in the workspace spells these strings.

/// iceoryx2 service of raw IMU samples ([`crate::shm::ImuSample`]).
pub const BUS_IMU: &str = IMU.bus;
/// iceoryx2 service of camera frames (`[u8]` JPEG behind a [`crate::shm::FrameHeader`]).
pub const BUS_FRAME: &str = FRAME.bus;
/// iceoryx2 service on which every stage publishes its [`crate::pb::StageStatus`].
pub const BUS_HEALTH: &str = "piggyback/health";
/// The largest [`crate::pb::StageStatus`] on [`BUS_HEALTH`] (a status's `last_error` is cut to
/// [`MAX_ERROR_BYTES`] to stay within it).
pub const HEALTH_SIZE: Size = Size::Bounded(64 * 1024);
/// The longest error text a status carries; a longer one is cut at a character boundary.
pub const MAX_ERROR_BYTES: usize = 8 * 1024;
/// iceoryx2 event service every publisher notifies after a send; consumers sleep on it.
pub const BUS_WAKE: &str = "piggyback/wake";

/// One logical data stream: its bus service, MCAP topic, fleet topic and protobuf type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stream {
    /// Short name, used in config and logs.
    pub name: &'static str,
    /// iceoryx2 service name (stage outputs carry protobuf bytes behind an `OutputHeader`).
    pub bus: &'static str,
    /// MCAP topic.
    pub mcap: &'static str,
    /// Last chunk of the zenoh key `piggyback/<store>/<robot>/<topic>`, if published to the fleet.
    pub fleet: Option<&'static str>,
    /// Fully-qualified protobuf message name.
    pub schema: &'static str,
    /// How large one message may be on the bus: what its publisher's shared memory is sized by.
    pub size: Size,
    /// The most messages a second it carries at real time (0: a few a run); its subscribers'
    /// queues on the bus are sized by it (`piggyback_sdk::bus`). The truth streams are never
    /// on the bus (0).
    pub rate_hz: u32,
}

/// The largest message of a stream, as its bus publisher allocates for it.
///
/// A bounded stream's publisher keeps one fixed shared-memory segment of slots that size; a
/// growable one may grow its segment (by powers of two, up to 255 times), and iceoryx2 keeps,
/// in every publisher, subscriber and connection, the bookkeeping of every segment it may grow
/// to — the main job's largest memory cost before the bounded streams (README, *The memory
/// budget*). A message larger than its stream's bound is refused with an error that names both.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// At most this many encoded bytes.
    Bounded(usize),
    /// Any size (a whole run's trajectory, a map, a depth image).
    Growable,
    /// A setting of the bus (the camera frames: `bus.frame_max_bytes`).
    Setting,
}

impl Stream {
    /// Published by a stage (`piggyback/out/…`), not by the daemon's source (the IMU, the
    /// camera and its side channels, the run control).
    pub fn is_stage_output(&self) -> bool {
        self.bus.starts_with("piggyback/out/")
    }
}

macro_rules! stream {
    ($id:ident, $name:literal, $bus:literal, $mcap:literal, $fleet:expr, $schema:literal, $size:expr, $rate:literal) => {
        #[doc = concat!("`", $name, "`: MCAP `", $mcap, "`, `", $schema, "`.")]
        pub const $id: Stream = Stream {
            name: $name,
            bus: $bus,
            mcap: $mcap,
            fleet: $fleet,
            schema: $schema,
            size: $size,
            rate_hz: $rate,
        };
    };
}

// Sources.
stream!(
    IMU,
    "imu",
    "piggyback/imu",
    "/imu",
    None,
    "piggyback.v1.ImuSample",
    Size::Bounded(core::mem::size_of::<crate::shm::ImuSample>()),
    400
);
stream!(
    FRAME,
    "frame",
    "piggyback/camera/frame",
    "/camera/image",
    None,
    "piggyback.v1.Frame",
    Size::Setting,
    30
);
stream!(
    CAMERA_INFO,
    "camera_info",
    "piggyback/camera/info",
    "/camera/info",
    None,
    "piggyback.v1.CameraInfo",
    Size::Bounded(16 * 1024),
    30
);
stream!(
    DEPTH,
    "depth",
    "piggyback/camera/depth",
    "/camera/depth",
    None,
    "piggyback.v1.DepthImage",
    Size::Growable,
    30
);
stream!(
    PRODUCTS_SEEN,
    "products_seen",
    "piggyback/camera/products",
    "/camera/products",
    None,
    "piggyback.v1.VisibleProducts",
    Size::Growable,
    30
);
// Stage outputs. The odometry's 10 Hz (every 5 samples at 50 Hz) has up to 11 in a second of a
// phone's jittered stamps (tests/pipeline.rs `assert_declared_rates`): 12 declared.
stream!(
    VELOCITY,
    "velocity",
    "piggyback/out/velocity",
    "/odometry/velocity",
    None,
    "piggyback.v1.Velocity2D",
    Size::Bounded(16 * 1024),
    12
);
stream!(
    POSE,
    "pose",
    "piggyback/out/pose",
    "/odometry/pose",
    Some("pose"),
    "piggyback.v1.Pose2D",
    Size::Bounded(16 * 1024),
    12
);
stream!(
    CAPTURE,
    "capture",
    "piggyback/out/capture",
    "/capture",
    Some("capture"),
    "piggyback.v1.Capture",
    Size::Bounded(16 * 1024),
    2
);
stream!(
    TRAJECTORY,
    "trajectory",
    "piggyback/out/trajectory",
    "/trajectory",
    Some("trajectory"),
    "piggyback.v1.Trajectory",
    Size::Growable,
    0
);
stream!(
    TRAJECTORY_SMOOTHED,
    "trajectory_smoothed",
    "piggyback/out/trajectory_smoothed",
    "/odometry/trajectory_smoothed",
    None,
    "piggyback.v1.Trajectory",
    Size::Growable,
    0
);
// The loop-closed run (frame `map`), on the same fleet topic as the live one: subscribers tell
// them apart by `Trajectory.refined`, and the `…/trajectory` queryable answers the latest.
stream!(
    TRAJECTORY_REFINED,
    "trajectory_refined",
    "piggyback/out/trajectory_refined",
    "/trajectory_refined",
    Some("trajectory"),
    "piggyback.v1.Trajectory",
    Size::Growable,
    0
);
// The landmarks' live solve during a run (the loop-closure stage, `[landmarks]
// live_every_captures`): the run so far corrected (frame `map`, `Trajectory.refined` false: not
// yet loop-closed), and REP-105's `map → odom` at its last pose (a `Pose2D` in frame `map`: the
// odom frame's origin and heading), which takes any live `odom` pose into `map`.
stream!(
    TRAJECTORY_LIVE,
    "trajectory_live",
    "piggyback/out/trajectory_live",
    "/loop_closure/trajectory_live",
    None,
    "piggyback.v1.Trajectory",
    Size::Growable,
    0
);
stream!(
    MAP_ODOM,
    "map_odom",
    "piggyback/out/map_odom",
    "/loop_closure/map_odom",
    Some("map_odom"),
    "piggyback.v1.Pose2D",
    Size::Bounded(16 * 1024),
    0
);
// What the loop closure did with each run that ended: the dock tests, the decision, the
// solver's figures.
stream!(
    CLOSURE,
    "closure",
    "piggyback/out/closure",
    "/closure",
    Some("closure"),
    "piggyback.v1.ClosureReport",
    Size::Growable,
    0
);
stream!(
    MAP,
    "map",
    "piggyback/out/map",
    "/map",
    Some("map"),
    "piggyback.v1.ObjectMap",
    Size::Growable,
    0
);
// The store map (the store-map stage): the store's map after each merged run, and what the run
// changed (or why it was kept apart).
stream!(
    STORE_MAP,
    "store_map",
    "piggyback/out/store_map",
    "/store_map",
    Some("store-map"),
    "piggyback.v1.StoreMap",
    Size::Growable,
    0
);
stream!(
    STORE_CHANGES,
    "store_changes",
    "piggyback/out/store_changes",
    "/store_map/changes",
    Some("changes"),
    "piggyback.v1.StoreChanges",
    Size::Growable,
    0
);
// What the perception stage's providers (a captioner, a depth model) answered for each capture,
// stamped with the capture's frame time and keyed by the capture: the mapping stage maps from
// them (`perceived`), and a recording carries them, so its replay maps without asking again.
stream!(
    PERCEIVED_PRODUCTS,
    "perceived_products",
    "piggyback/out/perceived_products",
    "/mapping/products",
    None,
    "piggyback.v1.VisibleProducts",
    Size::Growable,
    2
);
stream!(
    PERCEIVED_DEPTH,
    "perceived_depth",
    "piggyback/out/perceived_depth",
    "/mapping/depth",
    None,
    "piggyback.v1.DepthImage",
    Size::Growable,
    2
);
// Daemon. Run events (started, docked, ended, aborted), decided by the run segmentation
// (`piggyback_sdk::runs::live` in the daemon, in process in replay): the stages are framed by them on the bus, the recorder keeps them and the
// fleet bridge puts them on `…/event`.
stream!(
    CONTROL,
    "control",
    "piggyback/control",
    "/control",
    Some("event"),
    "piggyback.v1.RunEvent",
    Size::Bounded(16 * 1024),
    0
);
// Recorded once a wall second and at the end (never on the bus).
stream!(
    STATUS,
    "status",
    "piggyback/status",
    "/status",
    Some("status"),
    "piggyback.v1.DaemonStatus",
    Size::Growable,
    2
);
stream!(LOG, "log", "piggyback/log", "/log", None, "piggyback.v1.LogEntry", Size::Growable, 10);
// Ground truth written by the simulator (never published live).
stream!(
    TRUTH_ROBOT_POSE,
    "truth_robot_pose",
    "piggyback/truth/robot_pose",
    "/truth/robot_pose",
    None,
    "piggyback.v1.Pose2D",
    Size::Growable,
    0
);
stream!(
    TRUTH_PHONE_POSE,
    "truth_phone_pose",
    "piggyback/truth/phone_pose",
    "/truth/phone_pose",
    None,
    "piggyback.v1.Pose3D",
    Size::Growable,
    0
);
stream!(
    TRUTH_DOCK,
    "truth_dock",
    "piggyback/truth/dock",
    "/truth/dock",
    None,
    "piggyback.v1.Pose2D",
    Size::Growable,
    0
);
stream!(
    TRUTH_PRODUCTS,
    "truth_products",
    "piggyback/truth/products",
    "/truth/products",
    None,
    "piggyback.v1.ProductList",
    Size::Growable,
    0
);

/// The reason of a run end that an end command caused (`…/cmd/end`); a replay of a recording
/// honours the recorded ones, and the simulator writes one where its robot is stopped by one.
pub const END_COMMAND: &str = "end command";

/// Every stream, for look-ups by MCAP topic or name.
pub const ALL: &[Stream] = &[
    IMU,
    FRAME,
    CAMERA_INFO,
    DEPTH,
    PRODUCTS_SEEN,
    VELOCITY,
    POSE,
    CAPTURE,
    TRAJECTORY,
    TRAJECTORY_SMOOTHED,
    TRAJECTORY_REFINED,
    TRAJECTORY_LIVE,
    MAP_ODOM,
    CLOSURE,
    MAP,
    STORE_MAP,
    STORE_CHANGES,
    PERCEIVED_PRODUCTS,
    PERCEIVED_DEPTH,
    CONTROL,
    STATUS,
    LOG,
    TRUTH_ROBOT_POSE,
    TRUTH_PHONE_POSE,
    TRUTH_DOCK,
    TRUTH_PRODUCTS,
];

/// The stream recorded on an MCAP topic.
pub fn by_mcap_topic(topic: &str) -> Option<&'static Stream> {
    ALL.iter().find(|s| s.mcap == topic)
}

/// The stream of a short name.
pub fn by_name(name: &str) -> Option<&'static Stream> {
    ALL.iter().find(|s| s.name == name)
}

/// Foxglove well-known mirrors, written beside our own messages so Foxglove shows a 3D view.
pub mod foxglove {
    /// `foxglove.PoseInFrame` of the online odometry estimate.
    pub const POSE: &str = "/foxglove/pose";
    /// `foxglove.FrameTransform` odom → base_link (and map → odom at each run's start and from each live `map_odom`).
    pub const TF: &str = "/tf";
    /// `foxglove.PosesInFrame` of each run's live trajectory (frame `odom`).
    pub const TRAJECTORY: &str = "/foxglove/trajectory";
    /// `foxglove.PosesInFrame` of each run's loop-closed trajectory (frame `map`).
    pub const TRAJECTORY_REFINED: &str = "/foxglove/trajectory_refined";
    /// `foxglove.PoseInFrame` of the simulator's ground truth.
    pub const TRUTH_POSE: &str = "/foxglove/truth_pose";
    /// `foxglove.CompressedImage` of every recorded camera frame.
    pub const CAMERA: &str = "/foxglove/camera";
    /// `foxglove.CompressedImage` of each captured frame.
    pub const CAPTURE: &str = "/foxglove/capture";
    /// `foxglove.CameraCalibration` of the camera.
    pub const CAMERA_CALIBRATION: &str = "/foxglove/camera_calibration";
    /// `foxglove.SceneUpdate` of the object map: a labelled sphere per item.
    pub const MAP: &str = "/foxglove/map";
    /// `foxglove.SceneUpdate` of the store map: a labelled sphere per item, coloured by status.
    pub const STORE_MAP: &str = "/foxglove/store_map";
}

/// The id of a run of `store`/`robot` whose first sample is at source time `t_ns`:
/// `<store>-<robot>-<unix seconds>`. From the data, so the live daemon and `replay` name the
/// same run the same way.
pub fn run_id(store: &str, robot: &str, t_ns: u64) -> String {
    format!("{store}-{robot}-{}", t_ns / 1_000_000_000)
}

/// Root of every fleet key.
pub const FLEET_ROOT: &str = "piggyback";

/// Fleet topics answered by queryables only (the others are `Stream::fleet`).
pub const FLEET_SCHEMA: &str = "schema";

/// Why a fleet key could not be built.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid {what} {value:?} for a fleet key: {why} (use letters, digits, '-', '_' or '.')")]
pub struct KeyError {
    pub what: &'static str,
    pub value: String,
    pub why: &'static str,
}

/// Checks one chunk of a fleet key (store, robot or topic): non-empty, no `/`, no wildcards.
pub fn check_key_chunk(what: &'static str, value: &str) -> Result<(), KeyError> {
    let err = |why| Err(KeyError { what, value: value.to_string(), why });
    if value.is_empty() {
        return err("it is empty");
    }
    if !value.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')) {
        return err("it holds a character other than [A-Za-z0-9._-]");
    }
    Ok(())
}

/// Fleet topic of the end command: a put on `piggyback/<store>/<robot>/cmd/end` ends the
/// robot's open run.
pub const CMD_END: &str = "cmd/end";

/// Fleet topic a phone app puts its IMU batches on (`piggyback.v1.ImuBatch`, any rate).
pub const INGEST_IMU: &str = "ingest/imu";
/// Fleet topic a phone app puts its camera frames on (`foxglove.CompressedImage`, JPEG).
pub const INGEST_CAMERA: &str = "ingest/camera";
/// Schema of [`INGEST_IMU`].
pub const INGEST_IMU_SCHEMA: &str = "piggyback.v1.ImuBatch";
/// Schema of [`INGEST_CAMERA`].
pub const INGEST_CAMERA_SCHEMA: &str = "foxglove.CompressedImage";

/// `piggyback/<store>/<robot>/<topic>` (a topic may have several chunks: `cmd/end`).
pub fn fleet_key(store: &str, robot: &str, topic: &str) -> Result<String, KeyError> {
    check_key_chunk("store", store)?;
    check_key_chunk("robot", robot)?;
    for chunk in topic.split('/') {
        check_key_chunk("topic", chunk)?;
    }
    Ok(format!("{FLEET_ROOT}/{store}/{robot}/{topic}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique() {
        for (i, a) in ALL.iter().enumerate() {
            for b in &ALL[i + 1..] {
                assert_ne!(a.name, b.name);
                assert_ne!(a.mcap, b.mcap);
                assert_ne!(a.bus, b.bus, "{} and {}", a.name, b.name);
                assert_ne!(a.bus, BUS_HEALTH);
            }
        }
    }

    #[test]
    fn fleet_keys() {
        assert_eq!(fleet_key("store-12", "r1", "pose").unwrap(), "piggyback/store-12/r1/pose");
        assert!(fleet_key("a/b", "r1", "pose").is_err());
        assert!(fleet_key("*", "r1", "pose").is_err());
        assert!(fleet_key("", "r1", "pose").is_err());
        assert_eq!(fleet_key("s", "r1", CMD_END).unwrap(), "piggyback/s/r1/cmd/end");
        assert!(fleet_key("s", "r1", "cmd//end").is_err());
    }
}
