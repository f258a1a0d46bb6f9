//! Liveness that tells a busy stage from a hung one.
//!
//! A stage's host publishes its heartbeats from a thread of their own, independent of the
//! event loop, so a stage that is busy — rebuilding a long run from its recording, solving a
//! graph, waiting at a run's end for a model's answers — keeps beating. Each beat carries the
//! host's state (Starting, Recovering, Running), a progress counter and whether the loop is
//! idle (asleep on the bus with every input queue drained). The supervisor calls a stage hung
//! when its beats stop (the process is frozen), or when it is working — not idle — and its
//! progress has not moved for `supervisor.hang_timeout` (a handler that never returns).
//!
//! Progress moves with every event the driver hands the stage and every event replayed from
//! history; a handler that takes long on one event calls [`crate::Outputs::progress`] as it
//! goes.

use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};

use piggyback_proto::pb::stage_status::State;

/// The host's view of its stage, shared between the event loop and the heartbeat thread.
#[derive(Debug)]
pub struct Liveness {
    progress: AtomicU64,
    state: AtomicI32,
    idle: AtomicBool,
    complete: AtomicU64,
}

impl Default for Liveness {
    fn default() -> Self {
        Self {
            progress: AtomicU64::new(0),
            state: AtomicI32::new(State::Starting as i32),
            idle: AtomicBool::new(false),
            complete: AtomicU64::new(0),
        }
    }
}

impl Liveness {
    /// One step of work done.
    pub fn tick(&self) {
        self.progress.fetch_add(1, Ordering::Relaxed);
    }

    pub fn progress(&self) -> u64 {
        self.progress.load(Ordering::Relaxed)
    }

    pub fn set_state(&self, s: State) {
        self.state.store(s as i32, Ordering::Relaxed);
    }

    pub fn state(&self) -> State {
        State::try_from(self.state.load(Ordering::Relaxed)).unwrap_or(State::Unspecified)
    }

    /// The loop is asleep with its queues drained (`true`), or working (`false`).
    pub fn set_idle(&self, idle: bool) {
        self.idle.store(idle, Ordering::Relaxed);
    }

    pub fn idle(&self) -> bool {
        self.idle.load(Ordering::Relaxed)
    }

    /// The stage's watermark ([`crate::schedule`]); it only grows.
    pub fn set_complete(&self, through_ns: u64) {
        self.complete.fetch_max(through_ns, Ordering::Relaxed);
    }

    pub fn complete(&self) -> u64 {
        self.complete.load(Ordering::Relaxed)
    }
}

/// The supervisor's side: is a stage whose beats say `state`, `idle` and `progress` stalled?
/// Feed it every heartbeat; ask [`Stall::stalled_for`] how long progress has stood still while
/// the stage was working.
#[derive(Debug, Clone, Default)]
pub struct Stall {
    last: Option<(u64, std::time::Instant)>,
    working: bool,
}

impl Stall {
    /// A heartbeat arrived at `now`.
    pub fn beat(&mut self, state: State, idle: bool, progress: u64, now: std::time::Instant) {
        // Starting (a constructor loading a model) is judged by beats alone.
        let was_working = self.working;
        self.working = !idle && matches!(state, State::Running | State::Recovering);
        match self.last {
            Some((p, _)) if p == progress && was_working && self.working => {}
            _ => self.last = Some((progress, now)),
        }
    }

    /// How long the stage has been working without progress (zero when idle or moving).
    pub fn stalled_for(&self, now: std::time::Instant) -> std::time::Duration {
        match self.last {
            Some((_, since)) if self.working => now.saturating_duration_since(since),
            _ => std::time::Duration::ZERO,
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::*;

    #[test]
    fn progress_while_working_is_not_a_stall() {
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut s = Stall::default();
        s.beat(State::Recovering, false, 10, at(0));
        s.beat(State::Recovering, false, 5000, at(5));
        assert_eq!(s.stalled_for(at(5)), Duration::ZERO);
        // the same count while working: stalled since the count last moved
        s.beat(State::Running, false, 5000, at(8));
        assert_eq!(s.stalled_for(at(9)), Duration::from_secs(4));
    }

    #[test]
    fn idle_and_starting_never_stall() {
        let t0 = Instant::now();
        let at = |s: u64| t0 + Duration::from_secs(s);
        let mut s = Stall::default();
        s.beat(State::Running, true, 7, at(0));
        s.beat(State::Running, true, 7, at(60));
        assert_eq!(s.stalled_for(at(61)), Duration::ZERO);
        let mut s = Stall::default();
        s.beat(State::Starting, false, 0, at(0));
        s.beat(State::Starting, false, 0, at(60));
        assert_eq!(s.stalled_for(at(61)), Duration::ZERO);
        // waking from idle starts the clock afresh
        let mut s = Stall::default();
        s.beat(State::Running, true, 7, at(0));
        s.beat(State::Running, false, 7, at(50));
        assert_eq!(s.stalled_for(at(52)), Duration::from_secs(2));
    }

    #[test]
    fn the_shared_view_reads_back() {
        let l = Liveness::default();
        assert_eq!(l.state(), State::Starting);
        l.tick();
        l.tick();
        l.set_state(State::Recovering);
        l.set_idle(true);
        assert_eq!((l.progress(), l.state(), l.idle()), (2, State::Recovering, true));
    }
}
