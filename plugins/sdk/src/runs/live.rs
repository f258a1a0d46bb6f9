//! The run segmentation's live host: a component of the daemon beside its source and its
//! stages, fed by the bus like a stage (the IMU samples the source published, the odometry's
//! poses, the producers' heartbeats), publishing the run events on the control stream.
//!
//! Data flows one way: the source publishes the data and knows nothing of runs; this host reads
//! the poses downstream of the odometry, never the source. It runs the one rule every host runs
//! ([`Segmentation::offer`]): a decision that needs the pose of the rest it judges waits until
//! the odometry's watermark ([`crate::schedule`]) says it has handled every sample before the one
//! decided, then goes without it — on data, as the replay engine decides, never on a clock.
//!
//! **Its watermark is the control stream's.** It beats under [`schedule::RUNS`]; the stages'
//! hosts take an item keyed `k` only once the control stream is complete through `k`
//! ([`crate::schedule::Producers::control_ns`]). It is complete through the last sample it
//! decided on (a decision is keyed by the sample it goes before, so the next comes at a later
//! sample); while a decision waits at sample `s`, through `s − 1`; `u64::MAX` once it has
//! published the end of the input's run. Not through the source's watermark when its queue is
//! empty: a live source resamples the IMU, and its frames can come out ahead of samples still
//! in the resampler (a watermark taken from them let a run's start through after its first
//! samples: `tests/ingest.rs`, the zenoh stream at real time). The odometry, which
//! reads the control stream, is not held back by a decision that waits: the wait is for poses of
//! samples the control stream is already complete through.
//!
//! **The end of the input** comes from the source in process ([`EndOfInput`]: how it ended and
//! the time of its last input), after the last sample was published; the host decides the open
//! run's end once it has decided on every sample. An end command (`…/cmd/end`, through the
//! board) ends the open run at the next sample.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use prost::Message;

use super::{InputEnd, KeyedDecision, Offered, Poses, RunRecord, Segmentation, SegmenterConfig};
use crate::board::Board;
use crate::bus::{Bus, BusError, ImuSubscriber, OutputPublisher, OutputSubscriber, Waiter};
use crate::schedule::{self, Producers};

/// The shortest spacing of the heartbeats that tell a watermark that moved.
const IMMEDIATE: Duration = Duration::from_millis(5);

/// The longest spacing of the heartbeats (the stages take a silent host for gone after
/// [`schedule::PRODUCER_SILENT`]).
const PERIOD: Duration = Duration::from_millis(100);

/// How the input ended, as the source tells the host (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ended {
    pub how: InputEnd,
    pub why: &'static str,
    /// The time of the input's last item (of any kind), ns: the end goes just past it.
    pub last_t_ns: u64,
}

/// Where the source says the input ended; shared with the host (cloned).
#[derive(Debug, Clone, Default)]
pub struct EndOfInput(Arc<Mutex<Option<Ended>>>);

impl EndOfInput {
    /// The input ended (`how`, `why`) after its last item at `last_t_ns`. Call after the last
    /// sample was published. The first call counts.
    pub fn end(&self, how: InputEnd, why: &'static str, last_t_ns: u64) {
        let mut e = self.0.lock().unwrap_or_else(PoisonError::into_inner);
        e.get_or_insert(Ended { how, why, last_t_ns });
    }

    fn get(&self) -> Option<Ended> {
        *self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// What the host decided, and what it read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunsReport {
    /// The runs, in order.
    pub runs: Vec<RunRecord>,
    /// IMU samples decided on, and those the bus lost before the host read them.
    pub samples: u64,
    pub missed: u64,
}

/// The host (see the module docs). Create it before the source publishes, so that its
/// subscribers see every sample; then [`LiveRuns::spawn`].
pub struct LiveRuns {
    seg: Segmentation,
    imu: ImuSubscriber,
    poses: OutputSubscriber,
    health_in: OutputSubscriber,
    producers: Producers,
    control: OutputPublisher,
    health: OutputPublisher,
    waiter: Waiter,
    board: Arc<Board>,
    end: EndOfInput,
    /// The sample whose decision waits for a pose.
    waiting: Option<ImuSample>,
    /// The control stream is complete through this.
    through: u64,
    last_imu_ns: u64,
    beaten: Option<(u64, Instant)>,
    decided: u64,
    records: Vec<RunRecord>,
}

impl LiveRuns {
    /// A host deciding the runs of `ids` (store, robot) on `bus`.
    pub fn new(
        cfg: &SegmenterConfig,
        ids: (&str, &str),
        bus: &Bus,
        board: Arc<Board>,
    ) -> Result<Self, BusError> {
        Ok(Self {
            seg: Segmentation::new(cfg.clone(), ids.0, ids.1),
            imu: bus.imu_subscriber()?,
            poses: bus.stream_subscriber(&names::POSE)?,
            health_in: bus.health_subscriber()?,
            producers: Producers::new(Instant::now()),
            control: bus.stream_publisher(&names::CONTROL)?,
            health: bus.health_publisher()?,
            waiter: bus.waiter()?,
            board,
            end: EndOfInput::default(),
            waiting: None,
            through: 0,
            last_imu_ns: 0,
            beaten: None,
            decided: 0,
            records: Vec::new(),
        })
    }

    /// Where the source tells this host the input ended.
    pub fn end_of_input(&self) -> EndOfInput {
        self.end.clone()
    }

    /// Runs the host on its own thread until it has decided the end of the input's run (or
    /// `stop` is set and the input has ended). Returns the runs.
    pub fn spawn(
        self,
        stop: Arc<AtomicBool>,
    ) -> std::io::Result<std::thread::JoinHandle<Result<RunsReport, BusError>>> {
        std::thread::Builder::new().name("runs".into()).spawn(move || {
            let _span = tracing::info_span!("runs").entered();
            self.run(&stop)
        })
    }

    /// See [`LiveRuns::spawn`].
    pub fn run(mut self, stop: &AtomicBool) -> Result<RunsReport, BusError> {
        self.beat(0, true)?;
        loop {
            // In this order: what the source published before it said the input ended is in
            // the queue when the queue is drained.
            let ended = self.end.get();
            self.read_inputs()?;
            let idle = self.decide(stop)?;
            if idle && let Some(e) = ended {
                let last = e.last_t_ns.max(self.last_imu_ns);
                match self.seg.offer_finish(e.how, e.why, last, self.poses(stop)) {
                    Offered::Decided(d) => {
                        if let Some(d) = d {
                            self.publish(d)?;
                        }
                        self.beat(u64::MAX, true)?;
                        let missed = self.imu.gaps.missed;
                        if missed > 0 {
                            tracing::warn!(
                                missed,
                                "the run segmentation missed IMU samples the bus dropped for it"
                            );
                        }
                        return Ok(RunsReport {
                            runs: self.records,
                            samples: self.decided,
                            missed,
                        });
                    }
                    Offered::Waits => {}
                }
            }
            let through = self.through;
            self.beat(through, false)?;
            self.waiter.wait(IMMEDIATE)?;
        }
    }

    /// Reads the heartbeats and the poses that came.
    fn read_inputs(&mut self) -> Result<(), BusError> {
        let now = Instant::now();
        while let Some(m) = self.health_in.try_recv()? {
            if let Ok(st) = pb::StageStatus::decode(m.payload()) {
                self.producers.observe(&st, now);
            }
        }
        while let Some(m) = self.poses.try_recv()? {
            match pb::Pose2D::decode(m.payload()) {
                Ok(p) => self.seg.pose(p.t_ns, p.x, p.y),
                Err(e) => tracing::warn!(error = %e, "undecodable pose"),
            }
        }
        Ok(())
    }

    /// How far the pose stream is complete: the odometry's watermark (not waited for when
    /// the host stops, or no stage declares poses).
    fn poses(&self, stop: &AtomicBool) -> Poses {
        if stop.load(Ordering::Relaxed) || !self.board.declares(names::POSE.name) {
            Poses::Absent
        } else {
            Poses::Through(self.producers.stream_ns(names::POSE.name, Instant::now()))
        }
    }

    /// Decides on the queued samples until one waits for a pose; returns whether the queue
    /// is empty with no sample waiting.
    fn decide(&mut self, stop: &AtomicBool) -> Result<bool, BusError> {
        loop {
            let s = match self.waiting.take() {
                Some(s) => s,
                None => match self.imu.try_recv()? {
                    Some(s) => s,
                    None => return Ok(true),
                },
            };
            if self.board.take_end_request() {
                self.seg.request_end();
            }
            match self.seg.offer(&s, self.poses(stop)) {
                Offered::Decided(decided) => {
                    for d in decided {
                        self.publish(d)?;
                    }
                    self.through = self.through.max(s.t_ns);
                    self.last_imu_ns = s.t_ns;
                    self.decided += 1;
                    if self.decided.is_multiple_of(32) {
                        // Hands a stage that (re)started since the run began its STARTED
                        // message (the control stream keeps its last).
                        self.control.update_connections();
                    }
                }
                Offered::Waits => {
                    self.through = self.through.max(s.t_ns.saturating_sub(1));
                    self.waiting = Some(s);
                    return Ok(false);
                }
            }
            let through = self.through;
            self.beat(through, false)?;
        }
    }

    /// Publishes a run event under its key, and notes it on the board and in the runs.
    fn publish(&mut self, (d, key): KeyedDecision) -> Result<(), BusError> {
        let ev = d.to_pb();
        tracing::info!(run = %d.run_id, kind = d.kind.as_str(), reason = %d.reason, "run event");
        self.board.run_event(&ev);
        self.control.publish_keyed(d.t_ns, key, &ev)?;
        RunRecord::note(&mut self.records, &d);
        Ok(())
    }

    /// Tells the stages how far the control stream is complete: now with `force`, else when
    /// it moved and [`IMMEDIATE`] has passed, or every [`PERIOD`].
    fn beat(&mut self, through: u64, force: bool) -> Result<(), BusError> {
        let now = Instant::now();
        let due = match self.beaten {
            None => true,
            Some((ns, at)) => {
                let since = now.duration_since(at);
                (ns != through && since >= IMMEDIATE) || since >= PERIOD
            }
        };
        if !(force || due) {
            return Ok(());
        }
        let st = pb::StageStatus {
            name: schedule::RUNS.to_string(),
            state: pb::stage_status::State::Running as i32,
            pid: std::process::id(),
            complete_ns: through,
            ..Default::default()
        };
        self.health.publish(through, &st)?;
        self.beaten = Some((through, now));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::sample;
    use super::*;
    use crate::OutputDecl;
    use crate::bus::BusOptions;
    use crate::stage::RunKind;

    const N: u64 = 9000;

    /// At rest 5 s, moving 120 s (60 s out along x, 60 s back), then at rest: one run, docked.
    fn moving(k: u64) -> bool {
        (250..6250).contains(&k)
    }

    fn pose_x(k: u64) -> f64 {
        let moving_s = (k.saturating_sub(250) as f64 * 0.02).min(120.0);
        0.3 * if moving_s <= 60.0 { moving_s } else { 120.0 - moving_s }
    }

    fn t(k: u64) -> u64 {
        sample(k, false).t_ns
    }

    fn status(name: &str, outputs: &[&'static names::Stream], complete_ns: u64) -> pb::StageStatus {
        pb::StageStatus {
            name: name.into(),
            state: pb::stage_status::State::Running as i32,
            outputs: outputs.iter().map(|s| OutputDecl::new(s).to_pb()).collect(),
            complete_ns,
            ..Default::default()
        }
    }

    /// The run events as the replay engine decides them: every earlier pose given.
    fn in_process(declared: bool, poses: bool) -> Vec<(String, i32, u64)> {
        let mut seg = Segmentation::new(SegmenterConfig::default(), "s", "r");
        let through = if declared { Poses::Through(u64::MAX) } else { Poses::Absent };
        let mut out = Vec::new();
        for k in 0..N {
            let Offered::Decided(d) = seg.offer(&sample(k, moving(k)), through) else {
                panic!("waited in process")
            };
            out.extend(d);
            if poses && k.is_multiple_of(5) {
                seg.pose(t(k), pose_x(k), 0.0);
            }
        }
        let Offered::Decided(end) = seg.offer_finish(InputEnd::Complete, "end", t(N - 1), through)
        else {
            panic!("waited at the end in process")
        };
        out.extend(end);
        out.into_iter().map(|(d, key)| (d.run_id, d.kind.to_pb() as i32, key)).collect()
    }

    /// The same data through the live host on a bus: a source thread publishing as fast as
    /// the bus takes it, and an odometry (this thread) that lags, handling a sample only once
    /// the control stream is complete through it, as a stage's host does.
    fn live(tag: &str, declared: bool, poses: bool) -> (Vec<(String, i32, u64)>, RunsReport, bool) {
        let opts = BusOptions {
            prefix: format!("pbr_{tag}_{}_", std::process::id()),
            ..Default::default()
        };
        let bus = Bus::open("test", &opts).unwrap();
        // the publishers exist before the host's subscribers
        let mut imu = bus.imu_publisher().unwrap();
        let mut source_health = bus.health_publisher().unwrap();
        let mut pose_pub = bus.stream_publisher(&names::POSE).unwrap();
        let mut odometry_health = bus.health_publisher().unwrap();
        let board = Arc::new(Board::new("s", "r"));
        if declared {
            board.add_stage("odometry", "thread");
            board.heartbeat(status("odometry", &[&names::POSE], 0));
        }
        let host = LiveRuns::new(&SegmenterConfig::default(), ("s", "r"), &bus, board).unwrap();
        let end = host.end_of_input();
        let mut control = bus.stream_subscriber(&names::CONTROL).unwrap();
        let mut health = bus.health_subscriber().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let runs = host.spawn(stop).unwrap();
        let source = std::thread::spawn(move || {
            for k in 0..N {
                imu.publish(sample(k, moving(k))).unwrap();
                if k.is_multiple_of(16) {
                    source_health.publish(0, &status(schedule::SOURCE, &[], t(k) - 1)).unwrap();
                }
            }
            end.end(InputEnd::Complete, "end", t(N - 1));
            source_health.publish(0, &status(schedule::SOURCE, &[], u64::MAX)).unwrap();
        });
        let (mut events, mut control_ns, mut checked, mut next) = (Vec::new(), 0, 0, 0u64);
        // The odometry holds at sample HOLD, before the rest, until the host's watermark has
        // stood still for a while after the source's last sample: where it stands.
        const HOLD: u64 = 6000;
        let (mut stalled_at, mut still_since) = (None, (0, Instant::now()));
        loop {
            let finished = runs.is_finished();
            while let Some(m) = health.try_recv().unwrap() {
                let st = pb::StageStatus::decode(m.payload()).unwrap();
                if st.name == schedule::RUNS {
                    control_ns = control_ns.max(st.complete_ns);
                }
            }
            while let Some(m) = control.try_recv().unwrap() {
                let key = m.user_header().key_ns;
                assert!(
                    key > checked,
                    "a run event keyed {key} after the stream was complete through {checked}"
                );
                let ev = pb::RunEvent::decode(m.payload()).unwrap();
                events.push((ev.run_id, ev.kind, key));
            }
            // every event keyed at or before the watermark read first is in by now
            checked = control_ns;
            if finished {
                break;
            }
            if control_ns != still_since.0 {
                still_since = (control_ns, Instant::now());
            } else if stalled_at.is_none() && still_since.1.elapsed() > Duration::from_millis(100) {
                stalled_at = Some(control_ns);
            }
            let upto = if stalled_at.is_some() { N } else { HOLD };
            // the odometry: a few samples a step, those the control stream is complete through
            let mut handled = 0;
            while next < upto && t(next) <= control_ns && handled < 40 {
                if poses && next.is_multiple_of(5) {
                    pose_pub
                        .publish(
                            t(next),
                            &pb::Pose2D { t_ns: t(next), x: pose_x(next), ..Default::default() },
                        )
                        .unwrap();
                }
                next += 1;
                handled += 1;
            }
            if next > 0 {
                odometry_health
                    .publish(0, &status("odometry", &[&names::POSE], t(next - 1)))
                    .unwrap();
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        let waited = stalled_at.is_some_and(|w| w < t(N - 1));
        source.join().unwrap();
        (events, runs.join().unwrap().unwrap(), waited)
    }

    #[test]
    fn the_live_host_decides_as_the_replay_engine_and_never_publishes_under_its_watermark() {
        for (tag, declared, poses, kinds, waits) in [
            // the dock decision waits for the lagging odometry's pose of the rest's start
            ("dock", true, true, [RunKind::Started, RunKind::Docked], true),
            // the odometry declares poses and publishes none: waited for, then gone without
            ("nopose", true, false, [RunKind::Started, RunKind::Aborted], true),
            // no stage makes poses: nothing to wait for
            ("nostream", false, false, [RunKind::Started, RunKind::Aborted], false),
        ] {
            let want = in_process(declared, poses);
            let kinds: Vec<i32> = kinds.iter().map(|k| k.to_pb() as i32).collect();
            assert_eq!(want.iter().map(|e| e.1).collect::<Vec<_>>(), kinds, "{tag}");
            let (got, report, waited) = live(tag, declared, poses);
            // (a host that needs no pose may still stand still a moment on a busy machine)
            assert!(waited || !waits, "{tag}: the host waits for the odometry where it must");
            assert_eq!(got, want, "{tag}: live as in process, with the same keys");
            assert_eq!((report.samples, report.missed), (N, 0), "{tag}: every sample, none lost");
            assert_eq!(report.runs.len(), 1, "{tag}");
            assert_eq!(report.runs[0].kind.to_pb() as i32, kinds[1], "{tag}");
        }
    }
}
