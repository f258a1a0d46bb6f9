//! A host's health board: what `piggyback/<store>/<robot>/status` answers and the recorder
//! writes on `/status`. The daemon's sources, recorder and supervisor update it; the fleet
//! bridge (`piggyback_fleet::bridge`) reads it. Here, below both, so that neither room depends
//! on the daemon.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::time::Instant;

use piggyback_proto::names::{self, Stream};
use piggyback_proto::pb::{self, stage_status};

/// A stage as the supervisor sees it.
#[derive(Debug, Clone)]
pub struct StageEntry {
    /// Latest heartbeat (or the supervisor's own view before the first one).
    pub status: pb::StageStatus,
    pub last_heartbeat: Option<Instant>,
    pub restarts: u32,
    /// Samples lost across restarts: between the last sample a dead incarnation reported and
    /// the first its successor got.
    pub missed_in_restarts: u64,
    /// Restarts that lost samples (each is one gap).
    pub gaps_in_restarts: u64,
    /// `last_imu_seq` of the incarnation that died, until its successor reports.
    pub dead_last_seq: Option<u64>,
    /// pid of the incarnation whose heartbeats count.
    pub pid: u32,
    /// Why the stage last died, shown while the stage reports no error of its own.
    pub last_death: String,
    /// How long its progress has stood still while it works (its heartbeats' liveness).
    pub stall: crate::liveness::Stall,
}

#[derive(Debug, Default)]
struct Inner {
    store: String,
    robot: String,
    imu_published: u64,
    frames_published: u64,
    recorded: u64,
    stages: BTreeMap<String, StageEntry>,
    last_error: String,
    run_id: String,
    recording: String,
    /// The run clock: the source time of the newest sample published, ns.
    clock_ns: u64,
    input: pb::InputSummary,
    ingest: Option<pb::IngestStatus>,
    /// Bumped whenever a stage's declared outputs change.
    declarations_version: u64,
    /// Declared streams the recorder / the bridge have subscribed to.
    following: BTreeMap<&'static str, std::collections::BTreeSet<String>>,
    /// Runs started by the source, and the time of the last run end it published.
    runs_started: u64,
    last_end_ns: Option<u64>,
    /// An end command arrived (`…/cmd/end`) and the source has not taken it yet.
    end_requested: bool,
    /// The run `run_id` is open.
    run_open: bool,
    /// The newest live pose and the open run's path length over the live poses, m.
    pose: Option<pb::Pose2D>,
    run_distance_m: f64,
}

/// Shared, thread-safe health state.
/// A stream a stage declared, as the recorder and the bridge route it.
#[derive(Debug, Clone, Copy)]
pub struct Declared {
    pub stream: &'static Stream,
    pub record: bool,
    pub publish: bool,
}

pub struct Board {
    inner: Mutex<Inner>,
    started: Instant,
}

impl Board {
    pub fn new(store: &str, robot: &str) -> Self {
        Self {
            inner: Mutex::new(Inner {
                store: store.into(),
                robot: robot.into(),
                // version 1: the daemon's own declarations, followed from the start
                declarations_version: 1,
                ..Default::default()
            }),
            started: Instant::now(),
        }
    }

    fn with<R>(&self, f: impl FnOnce(&mut Inner) -> R) -> R {
        let mut g = match self.inner.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        f(&mut g)
    }

    pub fn set_published(&self, imu: u64, frames: u64) {
        self.with(|i| {
            i.imu_published = imu;
            i.frames_published = frames;
        })
    }

    pub fn set_recorded(&self, n: u64) {
        self.with(|i| i.recorded = n)
    }

    pub fn set_recording(&self, path: &str) {
        self.with(|i| i.recording = path.to_string())
    }

    /// Advances the run clock (the source time of the newest sample published).
    pub fn set_clock(&self, t_ns: u64) {
        self.with(|i| i.clock_ns = i.clock_ns.max(t_ns))
    }

    /// The source's sample-validation counts.
    pub fn set_input(&self, input: pb::InputSummary) {
        self.with(|i| i.input = input)
    }

    /// A live source's transport, order and clock figures.
    pub fn set_ingest(&self, ingest: pb::IngestStatus) {
        self.with(|i| i.ingest = Some(ingest))
    }

    /// The output streams the daemon and the stages declared (the stages' from their
    /// heartbeats), first declaration of each name kept. The daemon's own: the run events of
    /// its run segmentation (`crate::runs::live`), recorded and on the fleet (`…/event`).
    fn declared(&self) -> Vec<pb::StreamDecl> {
        self.with(|i| {
            let mut out: Vec<pb::StreamDecl> =
                vec![crate::OutputDecl::new(&names::CONTROL).to_pb()];
            for e in i.stages.values() {
                for d in &e.status.outputs {
                    if !out.iter().any(|o| o.name == d.name) {
                        out.push(d.clone());
                    }
                }
            }
            out
        })
    }

    /// Whether a stage declares `stream` (by name).
    pub fn declares(&self, stream: &str) -> bool {
        self.declared().iter().any(|d| d.name == stream)
    }

    /// The declared streams, when they changed since version `seen` (the recorder and the
    /// bridge poll this every loop; it costs a lock and a compare until a stage declares).
    pub fn declarations(&self, seen: u64) -> Option<(u64, Vec<Declared>)> {
        let version = self.with(|i| i.declarations_version);
        if version == seen {
            return None;
        }
        let decls = self
            .declared()
            .iter()
            .map(|d| Declared { stream: intern(d), record: d.record, publish: d.publish })
            .collect();
        Some((version, decls))
    }

    /// `part` (`recorder`, `bridge`) now receives the declared stream `stream`.
    pub fn follows(&self, part: &'static str, stream: &str) {
        self.with(|i| {
            i.following.entry(part).or_default().insert(stream.to_string());
        })
    }

    /// Every declared stream is followed by the parts that must record / publish it.
    pub fn declarations_followed(&self, recorder: bool, bridge: bool) -> bool {
        let decls = self.declared();
        self.with(|i| {
            let has =
                |part: &str, name: &str| i.following.get(part).is_some_and(|s| s.contains(name));
            decls.iter().all(|d| {
                (!recorder || !d.record || has("recorder", &d.name))
                    && (!bridge || !d.publish || has("bridge", &d.name))
            })
        })
    }

    /// A run event the run segmentation published: the status shows the run (the last one between runs).
    pub fn run_event(&self, ev: &pb::RunEvent) {
        self.with(|i| {
            i.run_id = ev.run_id.clone();
            if ev.kind() == pb::run_event::Kind::Started {
                i.runs_started += 1;
                i.run_open = true;
                i.run_distance_m = 0.0;
                // the new run's poses start from its own origin
                i.pose = None;
            } else {
                i.last_end_ns = Some(ev.t_ns);
                i.run_open = false;
            }
        })
    }

    /// A live pose of the odometry: the newest pose, and the open run's path grows by the step
    /// from the one before.
    pub fn live_pose(&self, p: pb::Pose2D) {
        self.with(|i| {
            if i.run_open
                && let Some(prev) = &i.pose
            {
                i.run_distance_m += (p.x - prev.x).hypot(p.y - prev.y);
            }
            i.pose = Some(p);
        })
    }

    /// Asks the source to end the open run (an end command).
    pub fn request_end(&self) {
        self.with(|i| i.end_requested = true)
    }

    /// Takes a pending end command.
    pub fn take_end_request(&self) -> bool {
        self.with(|i| std::mem::take(&mut i.end_requested))
    }

    pub fn error(&self, msg: impl Into<String>) {
        let msg = msg.into();
        self.with(|i| i.last_error = msg)
    }

    /// Registers a stage before it starts.
    pub fn add_stage(&self, name: &str, mode: &str) {
        self.with(|i| {
            i.stages.insert(
                name.to_string(),
                StageEntry {
                    status: pb::StageStatus {
                        name: name.to_string(),
                        state: stage_status::State::Starting as i32,
                        mode: mode.to_string(),
                        ..Default::default()
                    },
                    last_heartbeat: None,
                    restarts: 0,
                    missed_in_restarts: 0,
                    gaps_in_restarts: 0,
                    dead_last_seq: None,
                    pid: 0,
                    last_death: String::new(),
                    stall: Default::default(),
                },
            );
        })
    }

    /// A heartbeat arrived.
    pub fn heartbeat(&self, st: pb::StageStatus) {
        self.with(|i| {
            let Some(e) = i.stages.get_mut(&st.name) else {
                tracing::debug!(stage = %st.name, "heartbeat from a stage this daemon does not host");
                return;
            };
            if e.pid != 0 && st.pid != e.pid {
                // A late heartbeat of an incarnation already replaced.
                return;
            }
            if let Some(dead) = e.dead_last_seq
                && st.samples_in > 0
                && (st.first_imu_seq > 0 || st.last_imu_seq > 0)
            {
                if st.first_imu_seq > dead + 1 {
                    let lost = st.first_imu_seq - dead - 1;
                    e.missed_in_restarts += lost;
                    e.gaps_in_restarts += 1;
                    tracing::warn!(stage = %st.name, after = dead, next = st.first_imu_seq, lost, "samples missed while the stage restarted");
                }
                e.dead_last_seq = None;
            }
            let now = Instant::now();
            e.last_heartbeat = Some(now);
            e.stall.beat(st.state(), st.idle, st.progress, now);
            if e.status.outputs != st.outputs {
                i.declarations_version += 1;
            }
            e.status = st;
        })
    }

    /// The supervisor saw the stage die (crash, kill, hang) and will restart it.
    pub fn stage_died(&self, name: &str, why: &str) {
        self.with(|i| {
            if let Some(e) = i.stages.get_mut(name) {
                e.restarts += 1;
                // Samples handled by the dead incarnation end at its last heartbeat; if it died
                // before handling any, the previous watermark stands. Its own gap counts carry
                // over: the successor starts counting from zero.
                let last = if e.status.samples_in > 0 { Some(e.status.last_imu_seq) } else { None };
                e.dead_last_seq = last.or(e.dead_last_seq);
                e.gaps_in_restarts += e.status.gaps;
                e.missed_in_restarts += e.status.samples_missed;
                e.status.gaps = 0;
                e.status.samples_missed = 0;
                e.status.state = stage_status::State::Restarting as i32;
                e.status.last_error = why.to_string();
                e.last_death = why.to_string();
                e.status.samples_in = 0;
                e.last_heartbeat = None;
                e.stall = Default::default();
            }
            i.last_error = format!("stage {name}: {why}");
        })
    }

    pub fn set_stage_state(&self, name: &str, state: stage_status::State, pid: u32) {
        self.with(|i| {
            if let Some(e) = i.stages.get_mut(name) {
                e.status.state = state as i32;
                if pid != 0 {
                    e.status.pid = pid;
                }
            }
        })
    }

    /// A new incarnation of the stage was started as `pid`: only its heartbeats count now.
    pub fn stage_started(&self, name: &str, pid: u32) {
        self.with(|i| {
            if let Some(e) = i.stages.get_mut(name) {
                e.status.state = stage_status::State::Starting as i32;
                e.status.pid = pid;
                e.pid = pid;
                e.last_heartbeat = None;
                e.stall = Default::default();
            }
        })
    }

    pub fn stage(&self, name: &str) -> Option<StageEntry> {
        self.with(|i| i.stages.get(name).cloned())
    }

    /// Every stage has handled the end of the last run (or none is hosted, or no run began),
    /// and everything its inputs will ever bring: its watermark says it is complete for good
    /// (`crate::schedule`; the source has ended, and every stage before it), so the
    /// last maps of a run that its producers publish after the end are in too.
    pub fn all_run_ended(&self) -> bool {
        // A parked stage will never confirm: it does not hold the run up. A stage confirms the
        // last end when it reports the run ended with its run clock at that end.
        self.with(|i| {
            let Some(last_end) = i.last_end_ns else { return i.runs_started == 0 };
            i.stages.values().all(|e| {
                (e.status.run_ended
                    && e.status.t_ns >= last_end
                    && e.status.complete_ns >= u64::MAX - 1)
                    || e.status.state == stage_status::State::Parked as i32
            })
        })
    }

    /// Every stage is past starting since its (re)start: a heartbeat that is not `Starting`
    /// (a starting stage beats while it builds — a model loads — before its subscribers exist,
    /// so a source started then would publish samples nobody reads), or parked.
    pub fn all_ready(&self) -> bool {
        self.with(|i| {
            i.stages.values().all(|e| {
                let state = e.status.state();
                (e.last_heartbeat.is_some() && state != stage_status::State::Starting)
                    || state == stage_status::State::Parked
            })
        })
    }

    /// The status message.
    pub fn snapshot(&self) -> pb::DaemonStatus {
        let uptime = self.started.elapsed().as_nanos() as u64;
        self.with(|i| pb::DaemonStatus {
            store: i.store.clone(),
            robot: i.robot.clone(),
            version: env!("CARGO_PKG_VERSION").to_string(),
            t_ns: i.clock_ns,
            wall_ns: crate::wall_ns(),
            uptime_ns: uptime,
            imu_published: i.imu_published,
            frames_published: i.frames_published,
            recorded_messages: i.recorded,
            stages: i
                .stages
                .values()
                .map(|e| {
                    let mut s = e.status.clone();
                    s.restarts = e.restarts;
                    s.samples_missed += e.missed_in_restarts;
                    s.gaps += e.gaps_in_restarts;
                    if s.last_error.is_empty() && !e.last_death.is_empty() {
                        s.last_error = format!("last restart: {}", e.last_death);
                    }
                    s
                })
                .collect(),
            last_error: i.last_error.clone(),
            run_id: i.run_id.clone(),
            recording: i.recording.clone(),
            input: Some(i.input),
            ingest: i.ingest.clone(),
            pose: i.pose.clone(),
            run_distance_m: i.run_distance_m,
            run_open: i.run_open,
        })
    }
}

/// The `Stream` of a declaration: ours when the name and names match one of
/// `piggyback_proto::names`, otherwise a third-party stream, allocated once per distinct
/// declaration for the life of the daemon (a handful).
fn intern(d: &pb::StreamDecl) -> &'static Stream {
    use std::sync::Mutex;
    static SEEN: Mutex<Vec<&'static Stream>> = Mutex::new(Vec::new());
    let same = |s: &Stream| {
        s.name == d.name
            && s.bus == d.bus
            && s.mcap == d.mcap
            && s.schema == d.schema
            && s.fleet.unwrap_or("") == d.fleet
            && s.rate_hz == d.rate_hz
    };
    if let Some(s) = names::ALL.iter().find(|s| same(s)) {
        return s;
    }
    let mut seen = match SEEN.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    };
    if let Some(s) = seen.iter().find(|s| same(s)) {
        return s;
    }
    let leak = |x: &str| -> &'static str { Box::leak(x.to_string().into_boxed_str()) };
    let s: &'static Stream = Box::leak(Box::new(Stream {
        name: leak(&d.name),
        bus: leak(&d.bus),
        mcap: leak(&d.mcap),
        fleet: (!d.fleet.is_empty()).then(|| leak(&d.fleet)),
        schema: leak(&d.schema),
        // The daemon only subscribes to a third-party stream; its publisher's bound is the
        // stage's own declaration (a subscriber needs none).
        size: names::Size::Growable,
        rate_hz: d.rate_hz,
    }));
    seen.push(s);
    s
}
