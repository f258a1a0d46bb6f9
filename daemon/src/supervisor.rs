//! Hosts the configured stages and keeps them alive.
//!
//! A `mode = "process"` stage is a child `piggyback stage NAME --config FILE` (the daemon's
//! effective config, written to a private file). The supervisor polls its children: one that
//! exits, crashes or is killed is restarted after a back-off that doubles per consecutive crash
//! (reset after it has run cleanly for 10 s); one that stops sending heartbeats for
//! `supervisor.hang_timeout`, or whose heartbeats show it working without progress that long,
//! is hung — it is SIGKILLed and restarted. A stage busy with progress (rebuilding a long run
//! from its recording, waiting on a model at a run's end) is not: its heartbeats come from a
//! thread of their own (`piggyback_sdk::liveness`). After each death the
//! shared-memory resources of dead bus nodes are removed, and the samples the stage missed
//! meanwhile are counted on the health board. The rest of the pipeline never waits for it: the
//! bus drops a sample for a subscriber whose queue stays full past `bus.block_timeout`.
//!
//! A `mode = "thread"` stage runs the same loop on a thread; a panic or fatal error restarts it
//! the same way. A hung thread cannot be killed: it is reported as failed.
//!
//! Shutdown is a ladder: SIGTERM (or the stop flag) to every stage, `supervisor.stop_grace` to
//! finish, then SIGKILL.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use piggyback_proto::pb::{self, stage_status};
use piggyback_sdk::StageError;
use piggyback_sdk::bus::{self, BusOptions, OutputSubscriber};
use piggyback_sdk::runner::{self, Mode, RunOutcome, RunnerOptions};
use prost::Message;

use crate::config::{StageSection, SupervisorSection};
use crate::status::Board;
use piggyback_stages::{SOURCE_ID, STAGE_EXE};

enum Handle {
    Process(Child),
    Thread { join: JoinHandle<Result<RunOutcome, StageError>>, stop: Arc<AtomicBool> },
}

struct Supervised {
    section: StageSection,
    handle: Option<Handle>,
    started: Instant,
    backoff: Duration,
    restart_at: Option<Instant>,
    failed: bool,
}

/// What the supervisor hands every stage it starts (see `piggyback_sdk::runner::env`).
pub struct Handover {
    /// The daemon's effective config, which stage processes read.
    pub config_path: PathBuf,
    /// The recording a restarted stage rebuilds its state from.
    pub history: Option<PathBuf>,
    pub log_format: crate::config::LogFormat,
}

pub struct Supervisor {
    stages: Vec<Supervised>,
    cfg: SupervisorSection,
    bus: BusOptions,
    config_path: PathBuf,
    history: Option<PathBuf>,
    log_format: crate::config::LogFormat,
    exe: StageExecutable,
    board: Arc<Board>,
    health: OutputSubscriber,
    stopping: bool,
    last_sweep: Instant,
}

/// How a built-in stage's process is started: the program and the arguments before its name.
#[derive(Debug, Clone, PartialEq)]
pub struct StageExecutable {
    pub path: PathBuf,
    pub args: Vec<&'static str>,
}

/// Built-in stages run as processes from `piggyback-stage` when it lies beside the daemon's
/// executable `daemon_exe` and was built from the same stage sources ([`SOURCE_ID`]; `cargo
/// build`, `cargo test` and the installer build both): it links no daemon, fleet or tools, so
/// each stage process maps a fraction of the daemon's pages. Else from the daemon's own executable, `piggyback
/// stage NAME`, the same entry point: always when `cargo run` rebuilt only the daemon, so a
/// stage never runs older code than the daemon (said once, at start).
pub fn stage_executable(daemon_exe: &Path) -> StageExecutable {
    let own = StageExecutable { path: daemon_exe.to_path_buf(), args: vec!["stage"] };
    let lean = daemon_exe.with_file_name(STAGE_EXE);
    if !lean.is_file() {
        return own;
    }
    let id = Command::new(&lean).arg("--source-id").output();
    match id {
        Ok(o) if o.status.success() && String::from_utf8_lossy(&o.stdout).trim() == SOURCE_ID => {
            StageExecutable { path: lean, args: Vec::new() }
        }
        Ok(o) => {
            tracing::info!(
                lean = %lean.display(),
                its_sources = %String::from_utf8_lossy(&o.stdout).trim(),
                ours = %SOURCE_ID,
                "the stage executable beside the daemon is from another build (`cargo build` \
                 rebuilds both): stage processes run from the daemon's own executable"
            );
            own
        }
        Err(e) => {
            tracing::warn!(lean = %lean.display(), error = %e, "cannot run the stage executable beside the daemon: stage processes run from the daemon's own executable");
            own
        }
    }
}

/// The exit reason of a parked stage.
const PARKED: &str = "parked by a fatal error";

/// How often dead bus nodes are swept even when none of ours died.
const SWEEP_EVERY: Duration = Duration::from_secs(1);

/// Clean running time after which a stage's back-off resets.
const STABLE_AFTER: Duration = Duration::from_secs(10);

impl Supervisor {
    /// `config_path`: the effective config the stage processes read.
    pub fn new(
        stages: &[StageSection],
        cfg: &SupervisorSection,
        bus_opts: &BusOptions,
        handover: Handover,
        board: Arc<Board>,
        daemon_bus: &bus::Bus,
    ) -> anyhow::Result<Self> {
        let exe = stage_executable(&std::env::current_exe()?);
        let health = daemon_bus.health_subscriber()?;
        let stages = stages
            .iter()
            .filter(|s| s.enabled)
            .map(|s| {
                board.add_stage(&s.name, s.mode.as_str());
                Supervised {
                    section: s.clone(),
                    handle: None,
                    started: Instant::now(),
                    backoff: cfg.backoff_initial,
                    restart_at: Some(Instant::now()),
                    failed: false,
                }
            })
            .collect();
        Ok(Self {
            stages,
            cfg: cfg.clone(),
            bus: bus_opts.clone(),
            config_path: handover.config_path,
            history: handover.history,
            log_format: handover.log_format,
            exe,
            board,
            health,
            stopping: false,
            last_sweep: Instant::now(),
        })
    }

    fn spawn(&self, s: &StageSection) -> anyhow::Result<Handle> {
        match s.mode {
            Mode::Process => {
                let mut cmd = match &s.command {
                    Some(exe) => {
                        let mut c = Command::new(exe);
                        c.args(&s.args);
                        c
                    }
                    None => {
                        let mut c = Command::new(&self.exe.path);
                        c.args(&self.exe.args).arg(&s.name);
                        c
                    }
                };
                // What every stage executable reads (piggyback_sdk::runner::env).
                cmd.env(runner::env::NAME, &s.name)
                    .env(runner::env::CONFIG, &self.config_path)
                    .env(
                        runner::env::LOG_FORMAT,
                        match self.log_format {
                            crate::config::LogFormat::Json => "json",
                            crate::config::LogFormat::Text => "text",
                        },
                    );
                match &self.history {
                    Some(h) => cmd.env(runner::env::HISTORY, h),
                    None => cmd.env_remove(runner::env::HISTORY),
                };
                // Its own process group: a terminal's Ctrl-C reaches the daemon alone, which
                // then stops the stages in order.
                std::os::unix::process::CommandExt::process_group(&mut cmd, 0);
                #[cfg(target_os = "linux")]
                {
                    use std::os::unix::process::CommandExt;
                    // SAFETY: prctl is async-signal-safe; it only asks the kernel to SIGTERM the
                    // child when the daemon dies, so no stage outlives a SIGKILLed daemon.
                    #[allow(unsafe_code)]
                    unsafe {
                        cmd.pre_exec(|| {
                            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                            Ok(())
                        });
                    }
                }
                let child = cmd.spawn()?;
                Ok(Handle::Process(child))
            }
            Mode::Thread => {
                // built on the stage's thread once its heartbeats are going (a model loads)
                let (kind, table) = (s.kind.clone(), s.config.clone());
                let build = move || crate::stages::build(&kind, &table);
                let stop = Arc::new(AtomicBool::new(false));
                let (name, bus, stop2) = (s.name.clone(), self.bus.clone(), stop.clone());
                let opts = RunnerOptions {
                    heartbeat: self.cfg.heartbeat,
                    mode: Mode::Thread,
                    history: self.history.clone(),
                };
                let join = std::thread::Builder::new()
                    .name(format!("stage-{name}"))
                    .spawn(move || runner::run_built(&name, build, &bus, &opts, stop2))?;
                Ok(Handle::Thread { join, stop })
            }
        }
    }

    /// Reads heartbeats into the board.
    fn drain_health(&mut self) {
        loop {
            match self.health.try_recv() {
                Ok(Some(m)) => match pb::StageStatus::decode(m.payload()) {
                    Ok(st) => self.board.heartbeat(st),
                    Err(e) => tracing::warn!(error = %e, "undecodable stage heartbeat"),
                },
                Ok(None) => break,
                Err(e) => {
                    tracing::warn!(error = %e, "health subscription failed");
                    break;
                }
            }
        }
    }

    /// One supervision step: heartbeats, exits, hangs, due restarts. Call every ~50 ms.
    pub fn poll(&mut self) {
        self.drain_health();
        let mut died = false;
        for i in 0..self.stages.len() {
            let name = self.stages[i].section.name.clone();
            // Exit or crash?
            let exit = match self.stages[i].handle.as_mut() {
                Some(Handle::Process(child)) => match child.try_wait() {
                    Ok(Some(status)) if status.code() == Some(runner::EXIT_PARKED) => {
                        Some(PARKED.to_string())
                    }
                    Ok(Some(status)) => Some(format!("process exited: {status}")),
                    Ok(None) => None,
                    Err(e) => Some(format!("cannot wait for the process: {e}")),
                },
                Some(Handle::Thread { join, .. }) if join.is_finished() => {
                    let Some(Handle::Thread { join, .. }) = self.stages[i].handle.take() else {
                        continue;
                    };
                    Some(match join.join() {
                        Ok(Ok(RunOutcome::Stopped)) => "thread returned".to_string(),
                        Ok(Ok(RunOutcome::Parked(e))) => {
                            tracing::error!(stage = %name, "{}", piggyback_sdk::error_chain(&e));
                            PARKED.to_string()
                        }
                        Ok(Err(e)) => {
                            format!("thread failed: {}", piggyback_sdk::error_chain(&e))
                        }
                        Err(_) => "thread panicked".to_string(),
                    })
                }
                _ => None,
            };
            // Hung?
            // Hung: silent (the process is frozen), or working without progress (a handler
            // that never returns); busy with progress — recovering a long run, waiting on a
            // model — is not hung (piggyback_sdk::liveness).
            let hung = if exit.is_none() && self.stages[i].handle.is_some() && !self.stopping {
                let entry = self.board.stage(&name);
                let since = entry.as_ref().and_then(|e| e.last_heartbeat);
                let silent = since.map_or(self.stages[i].started.elapsed(), |t| t.elapsed());
                let stalled = entry.map_or(Duration::ZERO, |e| e.stall.stalled_for(Instant::now()));
                if silent > self.cfg.hang_timeout {
                    Some("no heartbeat")
                } else if stalled > self.cfg.hang_timeout {
                    Some("no progress while working")
                } else {
                    None
                }
            } else {
                None
            };
            let s = &mut self.stages[i];
            if let Some(why) = hung {
                match s.handle.as_mut() {
                    Some(Handle::Process(child)) => {
                        tracing::error!(stage = %name, timeout = ?self.cfg.hang_timeout, "stage hung ({why}); killing it");
                        let _ = child.kill();
                        let _ = child.wait();
                        s.handle = None;
                        self.board.stage_died(&name, &format!("hung: {why}; killed"));
                        died = true;
                    }
                    Some(Handle::Thread { .. }) if !s.failed => {
                        tracing::error!(stage = %name, "stage thread hung ({why}); it cannot be killed, restart the daemon");
                        self.board.set_stage_state(&name, stage_status::State::Failed, 0);
                        self.board.error(format!("stage {name}: thread hung"));
                        s.failed = true;
                    }
                    _ => {}
                }
            }
            if let Some(why) = exit {
                if let Some(Handle::Process(_)) = s.handle.take() {}
                if self.stopping {
                    continue;
                }
                if why == PARKED {
                    // A fatal error: a restart would repeat it. Its last heartbeat says why.
                    tracing::error!(stage = %name, "stage parked by a fatal error; not restarted (see status)");
                    s.failed = true;
                    let keep =
                        self.board.stage(&name).map(|e| e.status.last_error).unwrap_or_default();
                    self.board.set_stage_state(&name, stage_status::State::Parked, 0);
                    self.board.error(format!("stage {name}: parked: {keep}"));
                    continue;
                }
                tracing::error!(stage = %name, "{why}; restarting in {:?}", s.backoff);
                self.board.stage_died(&name, &why);
                died = true;
            }
            if s.handle.is_none() && !self.stopping && !s.failed && s.restart_at.is_none() {
                if s.started.elapsed() >= STABLE_AFTER {
                    s.backoff = self.cfg.backoff_initial;
                }
                s.restart_at = Some(Instant::now() + s.backoff);
                s.backoff = (s.backoff * 2).min(self.cfg.backoff_max);
            }
        }
        // Also sweep periodically: a dead node that is not ours (a third-party stage, a crashed
        // tool) would otherwise keep a full queue that slows every publisher.
        if (died || self.last_sweep.elapsed() >= SWEEP_EVERY) && !self.stopping {
            self.last_sweep = Instant::now();
            if let Err(e) = bus::cleanup_dead_nodes(&self.bus) {
                tracing::warn!(error = %e, "cleaning up dead bus nodes failed");
            }
        }
        // Due (re)starts.
        for i in 0..self.stages.len() {
            let due = self.stages[i].handle.is_none()
                && !self.stopping
                && !self.stages[i].failed
                && self.stages[i].restart_at.is_some_and(|t| Instant::now() >= t);
            if !due {
                continue;
            }
            let section = self.stages[i].section.clone();
            match self.spawn(&section) {
                Ok(h) => {
                    let pid = match &h {
                        Handle::Process(c) => c.id(),
                        Handle::Thread { .. } => std::process::id(),
                    };
                    tracing::info!(stage = %section.name, mode = section.mode.as_str(), pid, "stage started");
                    self.board.stage_started(&section.name, pid);
                    let s = &mut self.stages[i];
                    s.handle = Some(h);
                    s.started = Instant::now();
                    s.restart_at = None;
                }
                Err(e) => {
                    tracing::error!(stage = %section.name, error = %e, "cannot start the stage");
                    self.board.error(format!("stage {}: cannot start: {e}", section.name));
                    let s = &mut self.stages[i];
                    s.restart_at = Some(Instant::now() + s.backoff);
                    s.backoff = (s.backoff * 2).min(self.cfg.backoff_max);
                }
            }
        }
    }

    /// Stops every stage: SIGTERM / stop flag, `stop_grace`, then SIGKILL.
    pub fn stop_all(&mut self) {
        self.stopping = true;
        for s in &mut self.stages {
            match &s.handle {
                Some(Handle::Process(c)) => {
                    // SAFETY: kill(2) on our own child's pid.
                    #[allow(unsafe_code)]
                    unsafe {
                        libc::kill(c.id() as i32, libc::SIGTERM);
                    }
                }
                Some(Handle::Thread { stop, .. }) => stop.store(true, Ordering::Relaxed),
                None => {}
            }
        }
        let deadline = Instant::now() + self.cfg.stop_grace;
        loop {
            self.drain_health();
            let mut running = 0;
            for s in &mut self.stages {
                match &mut s.handle {
                    Some(Handle::Process(c)) => match c.try_wait() {
                        Ok(Some(st)) => {
                            if !st.success() {
                                tracing::warn!(stage = %s.section.name, "stage exited with {st}");
                            }
                            s.handle = None;
                            self.board.set_stage_state(
                                &s.section.name,
                                stage_status::State::Stopped,
                                0,
                            );
                        }
                        _ => running += 1,
                    },
                    Some(Handle::Thread { join, .. }) if join.is_finished() => {
                        if let Some(Handle::Thread { join, .. }) = s.handle.take()
                            && let Ok(Err(e)) | Err(e) =
                                join.join().map_err(|_| StageError::fatal("panicked"))
                        {
                            tracing::warn!(stage = %s.section.name, "stage thread ended with an error: {}", piggyback_sdk::error_chain(&e));
                        }
                        self.board.set_stage_state(
                            &s.section.name,
                            stage_status::State::Stopped,
                            0,
                        );
                    }
                    Some(Handle::Thread { .. }) => running += 1,
                    None => {}
                }
            }
            if running == 0 {
                break;
            }
            if Instant::now() >= deadline {
                for s in &mut self.stages {
                    if let Some(Handle::Process(c)) = &mut s.handle {
                        tracing::warn!(stage = %s.section.name, "stage did not stop in time; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        s.handle = None;
                    }
                }
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if let Err(e) = bus::cleanup_dead_nodes(&self.bus) {
            tracing::warn!(error = %e, "cleaning up dead bus nodes failed");
        }
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if !self.stopping {
            self.stop_all();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    /// A `piggyback-stage` beside `daemon` that answers `--source-id` with `id`.
    fn lean(dir: &Path, id: &str) {
        let p = dir.join(STAGE_EXE);
        std::fs::write(&p, format!("#!/bin/sh\necho {id}\n")).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }

    #[test]
    fn the_lean_stage_executable_is_used_only_when_built_from_the_same_sources() {
        let dir = tempfile::tempdir().unwrap();
        let daemon = dir.path().join("piggyback");
        std::fs::write(&daemon, "").unwrap();
        let own = StageExecutable { path: daemon.clone(), args: vec!["stage"] };
        // none beside it (`cargo run` on a fresh checkout)
        assert_eq!(stage_executable(&daemon), own);
        // one from an older build
        lean(dir.path(), "0123456789abcdef");
        assert_eq!(stage_executable(&daemon), own);
        // one from this build
        lean(dir.path(), SOURCE_ID);
        let used = StageExecutable { path: dir.path().join(STAGE_EXE), args: Vec::new() };
        assert_eq!(stage_executable(&daemon), used);
    }
}
