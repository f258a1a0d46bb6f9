//! `piggyback run`: the daemon's lifecycle.
//!
//! Start-up order makes sure nothing is missed: stale shared memory of a crashed predecessor is
//! removed; the recorder and the fleet bridge subscribe; the stages start and the daemon waits
//! for each one's first heartbeat (`supervisor.hang_timeout` at most); only then does the source
//! publish. Shutdown runs the other way — on SIGINT/SIGTERM, or when the source has ended and
//! every stage has handled the end of the run (`daemon.exit_at_end`): the source stops, the
//! stages get SIGTERM and `supervisor.stop_grace` to finish their end-of-run work, the recorder
//! drains its queues and writes the index, the bridge drains and closes its session. A second
//! signal during shutdown skips the waiting.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use piggyback_sdk::bus::{self, Bus};
use piggyback_sdk::runs::InputEnd;
use piggyback_sdk::runs::live::{LiveRuns, RunsReport};

use crate::config::{Config, Rate, SourceKind};
use crate::fleet::bridge::Bridge;
use crate::recorder::Recorder;
use crate::sources::play::{self, Publishers};
use crate::status::Board;
use crate::supervisor::Supervisor;

/// How long a recording played at `rate = "max"` waits for a full subscriber queue.
const MAX_RATE_BLOCK: Duration = Duration::from_secs(20);

/// How a daemon run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The source ended and every stage handled the run's end.
    Completed,
    /// SIGINT or SIGTERM.
    Signalled,
}

/// A background part of the daemon (recorder, bridge) with its stop flag. Dropped without
/// [`Background::finish`] — an error path of start-up or of the main loop — it still stops and
/// joins its thread, so the recording gets its index whatever went wrong.
struct Background<T> {
    what: &'static str,
    stop: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<anyhow::Result<T>>>,
}

impl<T> Background<T> {
    fn spawn(
        what: &'static str,
        f: impl FnOnce(Arc<AtomicBool>) -> anyhow::Result<T> + Send + 'static,
    ) -> anyhow::Result<Self>
    where
        T: Send + 'static,
    {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let handle = std::thread::Builder::new().name(what.into()).spawn(move || f(s))?;
        Ok(Self { what, stop, handle: Some(handle) })
    }

    /// The thread ended on its own (only on an error: it runs until stopped).
    fn died(&self) -> bool {
        self.handle.as_ref().is_some_and(|h| h.is_finished())
    }

    fn finish(mut self) -> anyhow::Result<Option<T>> {
        self.stop.store(true, Ordering::Relaxed);
        join(self.handle.take(), self.what)
    }
}

impl<T> Drop for Background<T> {
    fn drop(&mut self) {
        if self.handle.is_some() {
            self.stop.store(true, Ordering::Relaxed);
            if let Err(e) = join(self.handle.take(), self.what) {
                tracing::error!("{e:#}");
            }
        }
    }
}

fn join<T>(
    h: Option<std::thread::JoinHandle<anyhow::Result<T>>>,
    what: &str,
) -> anyhow::Result<Option<T>> {
    match h {
        None => Ok(None),
        Some(h) => match h.join() {
            Ok(r) => r.with_context(|| what.to_string()).map(Some),
            Err(_) => Err(anyhow::anyhow!("{what}: thread panicked")),
        },
    }
}

/// The stem of a recording's file name: `<store>-<robot>-<unix seconds>` of the wall clock
/// (the daemon's session; the runs inside carry their own ids).
pub fn recording_stem(store: &str, robot: &str) -> String {
    format!("{store}-{robot}-{}", piggyback_sdk::wall_ns() / 1_000_000_000)
}

/// The recording path of this run. An existing file is never overwritten: a `-1`, `-2`, ...
/// suffix is added instead (a restart within the same second, or a fixed `recorder.path`).
fn recording_path(cfg: &Config, stem: &str) -> PathBuf {
    let base = match &cfg.recorder.path {
        Some(p) => p.clone(),
        None => cfg.recorder.dir.join(format!("{stem}.mcap")),
    };
    let mut p = base.clone();
    let mut n = 1;
    while p.exists() {
        let stem = base.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        p = base.with_file_name(format!("{stem}-{n}.mcap"));
        n += 1;
    }
    if p != base {
        tracing::warn!(
            exists = %base.display(),
            recording = %p.display(),
            "recorder: the recording path exists; recording beside it (nothing is overwritten)"
        );
    }
    p
}

/// Another daemon on this machine holds the bus prefix: a refused start (exit status 3, as a
/// config problem: the fix is in the config).
#[derive(Debug, thiserror::Error)]
#[error(
    "bus.prefix {prefix:?} is in use by another piggyback daemon on this machine{holder}: two daemons on one bus would record and publish each other's IMU, frames, poses and maps as their own. Give this one its own [bus] prefix (or leave bus.prefix out: it is then derived from daemon.store and daemon.robot), or stop the other one (lock {lock})"
)]
pub struct BusInUse {
    pub prefix: String,
    pub holder: String,
    pub lock: String,
}

/// The machine-wide claim on a bus prefix: an advisory lock on a file of the temporary folder
/// named after the prefix, held for the daemon's life. The kernel drops it when the process
/// ends, however it ends, so a crashed daemon leaves no stale claim.
fn claim_bus(prefix: &str) -> anyhow::Result<std::fs::File> {
    use std::io::{Read, Seek, Write};
    let path = std::env::temp_dir().join(format!("piggyback-bus-{prefix}.lock"));
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| format!("bus: cannot open the prefix lock {}", path.display()))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let mut pid = String::new();
            let _ = f.read_to_string(&mut pid);
            let pid = pid.trim();
            return Err(BusInUse {
                prefix: prefix.to_string(),
                holder: if pid.is_empty() { String::new() } else { format!(" (pid {pid})") },
                lock: path.display().to_string(),
            }
            .into());
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(anyhow::anyhow!("bus: cannot lock {}: {e}", path.display()));
        }
    }
    f.set_len(0)?;
    f.rewind()?;
    write!(f, "{}", std::process::id())?;
    f.flush()?;
    Ok(f)
}

/// The camera calibration of the config's enabled mapping stage, complete (`[camera]` with the
/// extrinsic and the intrinsics, as `piggyback calibrate` writes it), as a `CameraInfo` for the
/// recording; `None` without one.
fn configured_camera(cfg: &Config) -> Option<piggyback_proto::pb::CameraInfo> {
    let st = cfg.stages.iter().find(|s| s.enabled && s.kind == crate::stages::MAPPING)?;
    let cam: piggyback_mapping::config::CameraConfig =
        st.config.get("camera")?.clone().try_into().ok()?;
    let (t, q, i) = (cam.base_t_optical_m?, cam.base_q_optical_xyzw?, cam.intrinsics?);
    let e = piggyback_mapping::geometry::extrinsic(t, q);
    Some(piggyback_mapping::geometry::camera_info(0, &i, Some(&e)))
}

/// The source has ended: the run segmentation learns so even when the source could not tell
/// it (it failed before its end; the first word counts, so a source that told it is believed).
fn end_runs<T>(runs: &Option<(piggyback_sdk::runs::live::EndOfInput, T)>) {
    if let Some((end, _)) = runs {
        end.end(InputEnd::Failed, "input failed", 0);
    }
}

/// Waits for the run segmentation's end and says how it went.
fn join_runs<E>(
    runs: Option<(E, std::thread::JoinHandle<Result<RunsReport, bus::BusError>>)>,
    board: &Board,
) -> bool {
    let Some((_, h)) = runs else { return true };
    let why = match h.join() {
        Ok(Ok(r)) => {
            tracing::info!(
                runs = r.runs.len(),
                samples = r.samples,
                missed = r.missed,
                "run segmentation finished"
            );
            return true;
        }
        Ok(Err(e)) => format!("{e}"),
        Err(_) => "it panicked".to_string(),
    };
    tracing::error!("the run segmentation stopped: {why}; the stages go on without run events");
    board.error(format!("the run segmentation stopped: {why}"));
    false
}

/// Runs the daemon until the run completes or a signal arrives.
pub fn run(cfg: &Config, effective_config: &Path) -> anyhow::Result<Outcome> {
    let _claim = claim_bus(&cfg.bus.prefix)?;
    let signalled =
        piggyback_sdk::runner::stop_on_signals().context("installing signal handlers")?;
    let removed = bus::cleanup_dead_nodes(&cfg.bus)?;
    if removed > 0 {
        tracing::warn!(
            removed,
            "a previous daemon or stage died without cleaning up; its shared memory was removed"
        );
    }
    let board = Arc::new(Board::new(&cfg.daemon.store, &cfg.daemon.robot));
    let stem = recording_stem(&cfg.daemon.store, &cfg.daemon.robot);
    let daemon_bus = Bus::open("daemon", &cfg.bus)?;
    // The source's publishers exist before any subscriber: an iceoryx2 subscriber connects to
    // the publishers that exist when it is created, but to a later publisher only at its next
    // receive — a fast source could fill its queue before that and lose samples.
    // Played as fast as the stages take it, a recording waits for a stage that lags (a stage
    // waits on its producers' watermarks: the capture trigger on the odometry's) rather than
    // drop samples for it after `bus.block_timeout`; a hung stage is the supervisor's to
    // restart, within `supervisor.hang_timeout`.
    let source_bus = match (cfg.source.kind, cfg.source.rate) {
        (SourceKind::Mcap, Rate::Max) => {
            let block_timeout = cfg.bus.block_timeout.max(MAX_RATE_BLOCK);
            Some(Bus::open("source", &bus::BusOptions { block_timeout, ..cfg.bus.clone() })?)
        }
        _ => None,
    };
    // The run segmentation reads the samples the source publishes and the odometry's poses:
    // its subscribers, too, exist before the source publishes.
    let (pubs, runs) = match cfg.source.kind {
        SourceKind::Mcap | SourceKind::Zenoh | SourceKind::Http | SourceKind::Iio => {
            let bus = source_bus.as_ref().unwrap_or(&daemon_bus);
            let ids = (cfg.daemon.store.as_str(), cfg.daemon.robot.as_str());
            let runs = LiveRuns::new(&cfg.runs, ids, bus, board.clone())?;
            (Some(Publishers::new(bus, runs.end_of_input())?), Some(runs))
        }
        SourceKind::None => (None, None),
    };
    let runs_stop = Arc::new(AtomicBool::new(false));
    let mut runs = match runs {
        Some(r) => Some((r.end_of_input(), r.spawn(runs_stop.clone())?)),
        None => None,
    };

    // The recording the stages rebuild their state from after a restart.
    let mut history: Option<PathBuf> = None;
    let mut recorder = if cfg.recorder.enabled {
        let path = recording_path(cfg, &stem);
        let rec = Recorder::new(&cfg.recorder, &path, &cfg.bus, configured_camera(cfg))
            .with_context(|| format!("starting the recorder on {}", path.display()))?;
        board.set_recording(&path.display().to_string());
        history = (cfg.recorder.record_inputs).then(|| path.clone());
        tracing::info!(path = %path.display(), "recording");
        let b = board.clone();
        Some(Background::spawn("recorder", move |stop| rec.run(b, stop))?)
    } else {
        None
    };

    // The zenoh source subscribes on the fleet's one session.
    let mut fleet_session = None;
    let bridge = if cfg.fleet.enabled {
        let br = Bridge::new(&cfg.fleet, &cfg.daemon.store, &cfg.daemon.robot, &cfg.bus)?;
        fleet_session = Some(br.session());
        let b = board.clone();
        Some(Background::spawn("fleet bridge", move |stop| br.run(b, stop))?)
    } else {
        None
    };

    let mut sup = Supervisor::new(
        &cfg.stages,
        &cfg.supervisor,
        &cfg.bus,
        crate::supervisor::Handover {
            config_path: effective_config.to_path_buf(),
            history,
            log_format: cfg.daemon.log_format,
        },
        board.clone(),
        &daemon_bus,
    )?;
    let ready_by = Instant::now() + cfg.supervisor.hang_timeout;
    loop {
        sup.poll();
        // Every stage is up and what it declared is being recorded and bridged: nothing the
        // run publishes can be missed.
        if (board.all_ready()
            && board.declarations_followed(cfg.recorder.enabled, cfg.fleet.enabled))
            || signalled.load(Ordering::Relaxed)
        {
            break;
        }
        if Instant::now() >= ready_by {
            tracing::warn!("not every stage is up yet; starting the source anyway");
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    let src_stop = Arc::new(AtomicBool::new(false));
    let mut source = match pubs {
        Some(pubs) if cfg.source.kind != SourceKind::Mcap => {
            tracing::info!(kind = ?cfg.source.kind, clock = ?cfg.source.clock, "live source");
            Some(crate::sources::ingest::spawn_live(
                &cfg.source,
                crate::stages::imu_rate_hz(&cfg.stages),
                (cfg.daemon.store.clone(), cfg.daemon.robot.clone()),
                fleet_session.take(),
                pubs,
                board.clone(),
                src_stop.clone(),
            )?)
        }
        Some(pubs) => {
            tracing::info!(path = %cfg.source.path.display(), rate = ?cfg.source.rate, "playing");
            Some(play::spawn_play(
                cfg.source.path.clone(),
                cfg.source.rate,
                crate::stages::imu_rate_hz(&cfg.stages),
                pubs,
                board.clone(),
                src_stop.clone(),
            )?)
        }
        None => None,
    };

    // Stages up, source started: systemd may count the service as running.
    let mut notifier = piggyback_sdk::notify::Notifier::from_env();
    notifier.ready();
    let mut outcome = Outcome::Signalled;
    let mut source_error = None;
    let mut spent_publishers = None;
    let mut ended_at: Option<Instant> = None;
    let mut said_staying = false;
    let mut part_error = None;
    while !signalled.load(Ordering::Relaxed) {
        notifier.alive();
        sup.poll();
        // The recorder runs until stopped: one that ended has failed (a full disk, its folder
        // gone). The pipeline goes on unrecorded — the poses, captures and maps still reach the
        // stages and the fleet — with the problem in status; what it wrote reads up to its
        // last closed chunk. The daemon exits 1 at the end.
        if recorder.as_ref().is_some_and(Background::died)
            && let Some(r) = recorder.take()
        {
            let why = match r.finish() {
                Err(e) => format!("{e:#}"),
                Ok(_) => "it ended".to_string(),
            };
            tracing::error!("the recording stopped: {why}; the pipeline goes on unrecorded");
            board.error(format!("the recording stopped: {why}"));
            part_error = Some(());
        }
        // The run segmentation runs until the end of the input's run: one that ended before
        // the source did has failed (the stages take the run events as they come, after
        // `schedule::PRODUCER_SILENT`).
        if source.is_some()
            && runs.as_ref().is_some_and(|(_, h)| h.is_finished())
            && !join_runs(runs.take(), &board)
        {
            part_error = Some(());
        }
        // The bridge runs until stopped too: one that ended has failed (zenoh gone).
        if bridge.as_ref().is_some_and(Background::died) {
            tracing::error!("the fleet bridge stopped; shutting down");
            part_error = Some(());
            break;
        }
        if source.as_ref().is_some_and(|h| h.is_finished()) {
            match join(source.take(), "playback") {
                Ok(Some((rep, pubs))) => {
                    spent_publishers = Some(pubs);
                    tracing::info!(
                        imu = rep.imu,
                        frames = rep.frames,
                        dropped = rep.input.imu.dropped(),
                        imu_rate = ?rep.input.rate,
                        "source finished"
                    );
                    if let Some(d) = &rep.input.damaged {
                        tracing::warn!("the recording was damaged; played up to the damage: {d}");
                    }
                    if !rep.input.skipped.is_empty() {
                        let n = rep.input.skipped.len();
                        tracing::warn!("played past {n} damaged chunk(s) (each named above)");
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    tracing::error!("{e:#}");
                    board.error(format!("{e:#}"));
                    source_error = Some(e);
                }
            }
            ended_at = Some(Instant::now());
            end_runs(&runs);
        }
        if let Some(t) = ended_at
            && !cfg.daemon.exit_at_end
            && !said_staying
            && (board.all_run_ended() || t.elapsed() > cfg.daemon.shutdown_timeout)
        {
            said_staying = true;
            tracing::info!(
                "the source has ended; still serving the map, trajectory and status queries (`piggyback query`, `monitor`) until SIGINT/SIGTERM (daemon.exit_at_end = false)"
            );
        }
        if let Some(t) = ended_at
            && cfg.daemon.exit_at_end
        {
            if board.all_run_ended() || source_error.is_some() {
                tracing::info!(
                    "the run has ended: exiting, and with it the map and trajectory queries (daemon.exit_at_end = true; set it false, or pass --stay, to keep serving them)"
                );
                outcome = Outcome::Completed;
                break;
            }
            if t.elapsed() > cfg.daemon.shutdown_timeout {
                tracing::warn!(
                    "stages did not all confirm the end of the run in time; stopping anyway"
                );
                outcome = Outcome::Completed;
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    if outcome == Outcome::Signalled {
        tracing::info!("signal received; shutting down");
    }
    // Shutdown ladder.
    notifier.stopping();
    src_stop.store(true, Ordering::Relaxed);
    match join(source.take(), "playback") {
        Ok(Some((_, pubs))) => spent_publishers = Some(pubs),
        Ok(None) => {}
        Err(e) => tracing::error!("{e:#}"),
    }
    end_runs(&runs);
    runs_stop.store(true, Ordering::Relaxed);
    join_runs(runs.take(), &board);
    sup.stop_all();
    drop(spent_publishers);
    let recorded = recorder.map(Background::finish).transpose();
    let bridged = bridge.map(Background::finish).transpose();
    if let Some(Some(n)) = recorded? {
        tracing::info!(messages = n, "recording closed");
    }
    bridged?;
    if part_error.is_some() {
        anyhow::bail!("a part of the daemon failed (see the log above)");
    }
    drop(daemon_bus);
    if let Some(e) = source_error {
        return Err(e);
    }
    Ok(outcome)
}
