//! The order a host hands its stage the inputs in — one rule, live and replayed, as logic over
//! queues: the runner feeds it the bus's subscribers, the replay engine and the tests in-memory
//! queues.
//!
//! **Order keys.** Every item carries an order key, ns of data time: an IMU sample or a frame
//! its time; a stage's output the publisher's clock when it published ([`crate::Outputs::key_ns`],
//! never lower than the key of the event it was handling); a run event the time of the sample
//! the source published it before (a start: its first sample; an end: the sample after the
//! run's last, or just past the last at the end of the input). Keys never decrease along one
//! stream. A stage is handed its inputs in the order of `(key, input)`: control first, then the
//! IMU, frames, and the declared streams in order.
//!
//! **Watermarks.** A head is handed on only when no input without a head can still bring an
//! item that goes before it: each input has a watermark (*complete through* ω: nothing with a
//! key at or below ω will still come on it), from the source's and the producing stages'
//! heartbeats and from the keys already seen. So a stage with two inputs (frames and poses)
//! sees the same order whether the odometry lags or not, and the replay engine, which knows
//! every watermark exactly, produces that same order.
//!
//! * [`Merge`]: the heads of the input queues, the oldest deliverable one first;
//! * [`Merge::next_key`] and [`complete_through`]: a stage's own watermark, from its inputs'
//!   and its clock: what it publishes later is keyed no lower than the next item it will take.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use piggyback_proto::pb;

/// An item with an order key.
pub trait Keyed {
    fn key_ns(&self) -> u64;
}

/// Merges input queues by order key under their watermarks (see the module docs).
#[derive(Debug)]
pub struct Merge<T> {
    heads: Vec<Option<T>>,
}

impl<T: Keyed> Merge<T> {
    /// Over `inputs` queues, numbered from 0 in tie order.
    pub fn new(inputs: usize) -> Self {
        Self { heads: (0..inputs).map(|_| None).collect() }
    }

    /// Fills each empty head with `fill(k)`: the next item of queue `k`, if any.
    pub fn fill<E>(&mut self, mut fill: impl FnMut(usize) -> Result<Option<T>, E>) -> Result<(), E> {
        for (k, head) in self.heads.iter_mut().enumerate() {
            if head.is_none() {
                *head = fill(k)?;
            }
        }
        Ok(())
    }

    /// Takes the head with the smallest `(key, input)` if it may go: every input `j` without a
    /// head must be complete through its key (`complete(j)` is `j`'s watermark) — through the
    /// key itself when `j` goes before it on a tie, through the key − 1 when after. `None`
    /// when no head may go yet (or there is none).
    pub fn take(&mut self, complete: impl Fn(usize) -> u64) -> Option<(usize, T)> {
        let mut best: Option<(u64, usize)> = None;
        for (k, head) in self.heads.iter().enumerate() {
            if let Some(h) = head
                && best.is_none_or(|(key, _)| h.key_ns() < key)
            {
                best = Some((h.key_ns(), k));
            }
        }
        let (key, i) = best?;
        let clear = self.heads.iter().enumerate().all(|(j, h)| {
            h.is_some()
                || if j < i { complete(j) >= key } else { complete(j).saturating_add(1) >= key }
        });
        if clear { self.heads[i].take().map(|item| (i, item)) } else { None }
    }

    /// [`Self::fill`], then [`Self::take`].
    pub fn next<E>(
        &mut self,
        fill: impl FnMut(usize) -> Result<Option<T>, E>,
        complete: impl Fn(usize) -> u64,
    ) -> Result<Option<(usize, T)>, E> {
        self.fill(fill)?;
        Ok(self.take(complete))
    }

    /// The smallest key an item this merge will still give can have: the lowest head, or
    /// just past the watermark of an input without a head.
    pub fn next_key(&self, complete: impl Fn(usize) -> u64) -> u64 {
        self.heads
            .iter()
            .enumerate()
            .map(|(j, h)| match h {
                Some(h) => h.key_ns(),
                None => complete(j).saturating_add(1),
            })
            .min()
            .unwrap_or(u64::MAX)
    }

    /// Drops every head (the host starts over from its queues).
    pub fn clear(&mut self) {
        self.heads.iter_mut().for_each(|h| *h = None);
    }
}

/// A stage's watermark: it publishes under keys no lower than its own key floor (`key_ns`, the
/// largest key handed to it) and than the next item it will take (`next_key`), so it is
/// complete through just below both.
pub fn complete_through(key_ns: u64, next_key: u64) -> u64 {
    key_ns.max(next_key).saturating_sub(1)
}

/// The name a source's heartbeat carries ([`Producers`]).
pub const SOURCE: &str = "source";

/// How long a host waits at its start to hear the producer of a stage stream it reads before
/// it takes the stream for one no stage here produces (and merges it by arrival).
pub const PRODUCER_WAIT: Duration = Duration::from_secs(2);

/// A producer whose heartbeats stopped this long is not waited for (it is gone; a restarted
/// one beats again within its backoff).
pub const PRODUCER_SILENT: Duration = Duration::from_secs(10);

/// What a host knows of the producers of its inputs, from their heartbeats: the source's
/// watermark, and each stage's with the streams it declares.
#[derive(Debug)]
pub struct Producers {
    since: Instant,
    source_ns: u64,
    stages: HashMap<String, Producer>,
}

#[derive(Debug)]
struct Producer {
    streams: Vec<String>,
    complete_ns: u64,
    done: bool,
    last: Instant,
}

impl Producers {
    /// Knowing nothing yet, at `now`.
    pub fn new(now: Instant) -> Self {
        Self { since: now, source_ns: 0, stages: HashMap::new() }
    }

    /// A heartbeat arrived at `now`.
    pub fn observe(&mut self, st: &pb::StageStatus, now: Instant) {
        use pb::stage_status::State;
        if st.name == SOURCE {
            self.source_ns = self.source_ns.max(st.complete_ns);
            return;
        }
        let done = matches!(st.state(), State::Stopped | State::Parked | State::Failed);
        let p = self.stages.entry(st.name.clone()).or_insert_with(|| Producer {
            streams: Vec::new(),
            complete_ns: 0,
            done,
            last: now,
        });
        // A restarted incarnation starts over at 0: what the last one announced stays true.
        p.complete_ns = p.complete_ns.max(st.complete_ns);
        p.done = done;
        p.last = now;
        if !st.outputs.is_empty() || done {
            p.streams = st.outputs.iter().map(|o| o.name.clone()).collect();
        }
    }

    /// The source's watermark by its heartbeats.
    pub fn source_ns(&self) -> u64 {
        self.source_ns
    }

    /// The watermark of stage stream `stream` at `now`: its producer's; `u64::MAX` (not waited
    /// for) when the producer has stopped or parked, fell silent for [`PRODUCER_SILENT`], or
    /// none declared the stream within [`PRODUCER_WAIT`] of the start; 0 before that.
    pub fn stream_ns(&self, stream: &str, now: Instant) -> u64 {
        let p = self.stages.values().find(|p| p.streams.iter().any(|s| s == stream));
        match p {
            Some(p) if p.done || now.duration_since(p.last) >= PRODUCER_SILENT => u64::MAX,
            Some(p) => p.complete_ns,
            None if now.duration_since(self.since) >= PRODUCER_WAIT => u64::MAX,
            None => 0,
        }
    }
}

/// A run event with its order key, as the control input carries it.
#[derive(Debug, Clone, PartialEq)]
pub struct Control {
    pub event: pb::RunEvent,
    pub key_ns: u64,
}

impl Keyed for Control {
    fn key_ns(&self) -> u64 {
        self.key_ns
    }
}

impl Control {
    /// A recorded run event, whose key the recording does not keep: a start before its own
    /// sample, an end just after its run's last.
    pub fn recorded(event: pb::RunEvent) -> Self {
        let end = crate::RunKind::from_pb(event.kind()).is_some_and(crate::RunKind::is_end);
        let key_ns = if end { event.t_ns.saturating_add(1) } else { event.t_ns };
        Self { event, key_ns }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::VecDeque;

    use super::*;

    #[derive(Debug, Clone, PartialEq)]
    struct It(u64, &'static str);

    impl Timed for It {
        fn t_ns(&self) -> u64 {
            self.0
        }
    }

    fn drain(queues: &mut [VecDeque<It>]) -> Vec<(usize, It)> {
        let mut m = Merge::new(queues.len());
        let mut out = Vec::new();
        while let Some(x) =
            m.next(|k| Ok::<_, ()>(queues[k].pop_front())).unwrap_or_else(|()| unreachable!())
        {
            out.push(x);
        }
        out
    }

    #[test]
    fn the_oldest_head_goes_first_and_ties_go_to_the_lower_input() {
        let mut q = [
            VecDeque::from([It(10, "imu"), It(30, "imu"), It(50, "imu")]),
            VecDeque::from([It(30, "frame"), It(40, "frame")]),
            VecDeque::from([It(5, "pose"), It(30, "pose"), It(60, "pose")]),
        ];
        let got: Vec<(usize, u64)> = drain(&mut q).into_iter().map(|(k, i)| (k, i.0)).collect();
        assert_eq!(
            got,
            vec![(2, 5), (0, 10), (0, 30), (1, 30), (2, 30), (1, 40), (0, 50), (2, 60)]
        );
    }

    #[test]
    fn a_queue_that_fills_later_joins_the_merge() {
        let mut m = Merge::new(2);
        let mut a = VecDeque::from([It(1, "a"), It(3, "a")]);
        let mut b: VecDeque<It> = VecDeque::new();
        let mut next = |a: &mut VecDeque<It>, b: &mut VecDeque<It>| {
            m.next(|k| Ok::<_, ()>(if k == 0 { a.pop_front() } else { b.pop_front() }))
                .unwrap_or_else(|()| unreachable!())
                .map(|(_, i)| i.0)
        };
        assert_eq!(next(&mut a, &mut b), Some(1));
        b.push_back(It(2, "b"));
        // 3 was taken as a's head; b's 2 is older and goes first
        assert_eq!(next(&mut a, &mut b), Some(2));
        assert_eq!(next(&mut a, &mut b), Some(3));
        assert_eq!(next(&mut a, &mut b), None);
    }

    #[test]
    fn a_failing_queue_stops_the_merge_with_its_error() {
        let mut m: Merge<It> = Merge::new(2);
        let r = m.next(|k| if k == 1 { Err("bus gone") } else { Ok(Some(It(1, "a"))) });
        assert_eq!(r.unwrap_err(), "bus gone");
    }

    fn ev(kind: pb::run_event::Kind, t_ns: u64) -> pb::RunEvent {
        pb::RunEvent { run_id: "r".into(), kind: kind as i32, t_ns, ..Default::default() }
    }

    #[test]
    fn a_start_comes_before_its_sample_and_an_end_after_it() {
        use pb::run_event::Kind;
        let mut c = RunControl::default();
        c.push(ev(Kind::Started, 20));
        c.push(ev(Kind::Docked, 40));
        assert!(c.due(19).is_none(), "not yet started");
        assert_eq!(c.due(20).map(|e| e.t_ns), Some(20), "the start before the sample at 20");
        assert!(c.due(40).is_none(), "the sample at the end's time is the run's last");
        assert_eq!(c.due(41).map(|e| e.t_ns), Some(40));
        assert!(c.is_empty());
    }

    #[test]
    fn events_are_due_in_order_and_the_rest_flush_when_the_data_is_handled() {
        use pb::run_event::Kind;
        let mut c = RunControl::default();
        c.push(ev(Kind::Docked, 100));
        c.push(ev(Kind::Started, 50)); // a start published after the end: waits for it
        assert!(c.due(60).is_none(), "the end at 100 is not due, so nor is what follows");
        assert_eq!(c.any().map(|e| e.t_ns), Some(100));
        assert_eq!(c.any().map(|e| e.t_ns), Some(50));
        assert!(c.any().is_none());
    }

    /// The runner's loop over in-memory queues: every sample of a run is handled inside it.
    #[test]
    fn samples_between_runs_stream_on_and_a_run_frames_its_own() {
        use pb::run_event::Kind;
        let mut q = [
            VecDeque::from((0..10).map(|i| It(i * 10, "imu")).collect::<Vec<_>>()),
            VecDeque::from([It(35, "frame"), It(75, "frame")]),
        ];
        let mut c = RunControl::default();
        c.push(ev(Kind::Started, 30));
        c.push(ev(Kind::Docked, 60));
        let mut m = Merge::new(2);
        let mut open = false;
        let mut inside = Vec::new();
        while let Some((_, it)) =
            m.next(|k| Ok::<_, ()>(q[k].pop_front())).unwrap_or_else(|()| unreachable!())
        {
            while let Some(e) = c.due(it.0) {
                open = e.kind() == Kind::Started;
            }
            if open {
                inside.push(it.0);
            }
        }
        assert_eq!(inside, vec![30, 35, 40, 50, 60]);
    }
}
