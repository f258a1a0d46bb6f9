//! The order a host hands its stage the inputs in — one rule, live and replayed, as logic over
//! queues: the runner feeds it the bus's subscribers, the replay engine and the tests in-memory
//! queues.
//!
//! **Order keys.** Every item carries an order key, ns of data time: an IMU sample or a frame
//! its time; a stage's output the publisher's clock when it published ([`crate::Outputs::key_ns`],
//! never lower than the key of the event it was handling); a run event the time of the sample
//! it goes before (a start: its first sample; an end: the sample after the run's last, or just
//! past the last at the end of the input). Keys never decrease along one stream. A stage is
//! handed its inputs in the order of `(key, input)`: control first, then the IMU, frames, and
//! the declared streams in order.
//!
//! **Watermarks.** A head is handed on only when no input without a head can still bring an
//! item that goes before it: each input has a watermark (*complete through* ω: nothing with a
//! key at or below ω will still come on it), from the heartbeats of the source, of the run
//! segmentation (the control stream's, [`crate::runs::live`]) and of the producing stages, and
//! from the keys already seen. So a stage with two inputs (frames and poses) sees the same
//! order whether the odometry lags or not, and the replay engine, which knows every watermark
//! exactly, produces that same order.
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
    pub fn fill<E>(
        &mut self,
        mut fill: impl FnMut(usize) -> Result<Option<T>, E>,
    ) -> Result<(), E> {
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
}

/// A stage's watermark: it publishes under keys no lower than its own key floor (`key_ns`, the
/// largest key handed to it) and than the next item it will take (`next_key`), so it is
/// complete through just below both.
pub fn complete_through(key_ns: u64, next_key: u64) -> u64 {
    key_ns.max(next_key).saturating_sub(1)
}

/// A stage's watermark `through` held below the lowest key it may still publish under
/// (`hold_ns`, [`crate::Stage::hold_ns`]: the key of a request whose answer is still out).
pub fn held(through: u64, hold_ns: Option<u64>) -> u64 {
    match hold_ns {
        Some(h) => through.min(h.saturating_sub(1)),
        None => through,
    }
}

/// The name a source's heartbeat carries ([`Producers`]).
pub const SOURCE: &str = "source";

/// The name the run segmentation's live host beats under ([`crate::runs::live`]): its
/// watermark is the control stream's (the run events).
pub const RUNS: &str = "runs";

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
    /// The run segmentation's watermark, and when it last beat.
    runs: Option<(u64, Instant)>,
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
        Self { since: now, source_ns: 0, runs: None, stages: HashMap::new() }
    }

    /// A heartbeat arrived at `now`.
    pub fn observe(&mut self, st: &pb::StageStatus, now: Instant) {
        use pb::stage_status::State;
        if st.name == SOURCE {
            self.source_ns = self.source_ns.max(st.complete_ns);
            return;
        }
        if st.name == RUNS {
            let ns = self.runs.map_or(0, |(ns, _)| ns).max(st.complete_ns);
            self.runs = Some((ns, now));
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
        if !st.outputs.is_empty() {
            p.streams = st.outputs.iter().map(|o| o.name.clone()).collect();
        }
    }

    /// The source's watermark by its heartbeats.
    pub fn source_ns(&self) -> u64 {
        self.source_ns
    }

    /// The watermark of the control stream (the run events) at `now`: the run segmentation's
    /// by its heartbeats; `u64::MAX` (not waited for) when it fell silent for
    /// [`PRODUCER_SILENT`], or none beat within [`PRODUCER_WAIT`] of the start (no
    /// segmentation on this bus: run events are taken as they come); 0 before that.
    pub fn control_ns(&self, now: Instant) -> u64 {
        match self.runs {
            Some((_, last)) if now.duration_since(last) >= PRODUCER_SILENT => u64::MAX,
            Some((ns, _)) => ns,
            None if now.duration_since(self.since) >= PRODUCER_WAIT => u64::MAX,
            None => 0,
        }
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

    impl Keyed for It {
        fn key_ns(&self) -> u64 {
            self.0
        }
    }

    fn drain(queues: &mut [VecDeque<It>]) -> Vec<(usize, u64)> {
        let mut m = Merge::new(queues.len());
        let mut out = Vec::new();
        while let Some((k, it)) = m
            .next(|k| Ok::<_, ()>(queues[k].pop_front()), |_| u64::MAX)
            .unwrap_or_else(|()| unreachable!())
        {
            out.push((k, it.0));
        }
        out
    }

    #[test]
    fn the_lowest_key_goes_first_and_ties_go_to_the_lower_input() {
        let mut q = [
            VecDeque::from([It(10, "imu"), It(30, "imu"), It(50, "imu")]),
            VecDeque::from([It(30, "frame"), It(40, "frame")]),
            VecDeque::from([It(5, "pose"), It(30, "pose"), It(60, "pose")]),
        ];
        assert_eq!(
            drain(&mut q),
            vec![(2, 5), (0, 10), (0, 30), (1, 30), (2, 30), (1, 40), (0, 50), (2, 60)]
        );
    }

    #[test]
    fn a_head_waits_for_an_input_that_may_still_bring_something_before_it() {
        // frames (0) and poses (1): the poses lag
        let mut m = Merge::new(2);
        let mut frames = VecDeque::from([It(30, "frame")]);
        let mut poses: VecDeque<It> = VecDeque::new();
        let mut poses_through = 10;
        let mut step = |frames: &mut VecDeque<It>, poses: &mut VecDeque<It>, through: u64| {
            m.next(
                |k| Ok::<_, ()>(if k == 0 { frames.pop_front() } else { poses.pop_front() }),
                |k| if k == 0 { 0 } else { through },
            )
            .unwrap_or_else(|()| unreachable!())
            .map(|(_, i)| i.0)
        };
        assert_eq!(step(&mut frames, &mut poses, poses_through), None, "a pose before 30 may come");
        poses.push_back(It(20, "pose"));
        assert_eq!(step(&mut frames, &mut poses, poses_through), Some(20));
        poses_through = 28;
        assert_eq!(step(&mut frames, &mut poses, poses_through), None, "a pose at 29 may come");
        // complete through 29: a pose at 30 would go after the frame (the higher input)
        poses_through = 29;
        assert_eq!(step(&mut frames, &mut poses, poses_through), Some(30));
    }

    #[test]
    fn on_a_tie_a_lower_input_must_be_complete_through_the_key_itself() {
        let mut m = Merge::new(2);
        let mut q = [VecDeque::new(), VecDeque::from([It(30, "b")])];
        let through = std::cell::Cell::new(29);
        let mut next = |q: &mut [VecDeque<It>; 2]| {
            m.next(|k| Ok::<_, ()>(q[k].pop_front()), |_| through.get())
                .unwrap_or_else(|()| unreachable!())
                .map(|(k, i)| (k, i.0))
        };
        assert_eq!(next(&mut q), None, "input 0 may still bring a 30, which goes first");
        through.set(30);
        assert_eq!(next(&mut q), Some((1, 30)));
    }

    #[test]
    fn a_failing_queue_stops_the_merge_with_its_error() {
        let mut m: Merge<It> = Merge::new(2);
        let r = m.next(|k| if k == 1 { Err("bus gone") } else { Ok(Some(It(1, "a"))) }, |_| 0);
        assert_eq!(r.unwrap_err(), "bus gone");
    }

    /// The property the live runner rests on: whatever order the items of two producers
    /// arrive in, and however their watermarks lag, the consumer takes them in one order — the
    /// sorted merge the replay engine gives.
    #[test]
    fn arrival_order_and_lagging_watermarks_do_not_change_the_order() {
        let a: Vec<u64> = (0..200).map(|i| i * 7).collect();
        let b: Vec<u64> = (0..150).map(|i| i * 9 + 3).collect();
        let mut want: Vec<(u64, usize)> =
            a.iter().map(|&t| (t, 0)).chain(b.iter().map(|&t| (t, 1))).collect();
        want.sort();
        let mut rng = 0x2545_f491_4f6c_dd1d_u64;
        let mut rand = move |n: u64| {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng % n
        };
        for _ in 0..50 {
            let mut m = Merge::new(2);
            let (mut sent, mut queues) = ([0usize; 2], [VecDeque::new(), VecDeque::new()]);
            let mut through = [0u64; 2];
            let mut got = Vec::new();
            let src = [&a, &b];
            while got.len() < want.len() {
                // a producer sends a few, or its watermark moves up to what it sent
                let p = rand(2) as usize;
                if rand(3) == 0 {
                    if sent[p] > 0 {
                        through[p] = through[p].max(src[p][sent[p] - 1]);
                    }
                    if sent[p] == src[p].len() {
                        through[p] = u64::MAX;
                    }
                } else {
                    for _ in 0..rand(4) {
                        if let Some(&t) = src[p].get(sent[p]) {
                            queues[p].push_back(It(t, ""));
                            sent[p] += 1;
                        }
                    }
                }
                while let Some((k, it)) = m
                    .next(|k| Ok::<_, ()>(queues[k].pop_front()), |k| through[k])
                    .unwrap_or_else(|()| unreachable!())
                {
                    got.push((it.0, k));
                }
            }
            assert_eq!(got, want);
        }
    }

    #[test]
    fn a_stage_is_complete_just_below_its_next_input_and_its_clock() {
        let mut m = Merge::new(2);
        m.fill(|k| Ok::<_, ()>(if k == 0 { Some(It(50, "head")) } else { None })).unwrap();
        // input 1 complete through 39: its next is at 40 or later, below the head
        assert_eq!(m.next_key(|_| 39), 40);
        assert_eq!(complete_through(20, m.next_key(|_| 39)), 39);
        // the stage's own clock is past that: what it publishes is keyed no lower
        assert_eq!(complete_through(45, m.next_key(|_| 39)), 44);
        assert_eq!(complete_through(0, m.next_key(|_| u64::MAX)), 49);
        let empty: Merge<It> = Merge::new(2);
        assert_eq!(empty.next_key(|_| u64::MAX), u64::MAX, "everything came: complete for good");
    }

    #[test]
    fn a_recorded_run_event_goes_before_its_start_sample_and_after_its_last() {
        use pb::run_event::Kind;
        let ev = |kind: Kind| pb::RunEvent { kind: kind as i32, t_ns: 100, ..Default::default() };
        assert_eq!(Control::recorded(ev(Kind::Started)).key_ns, 100);
        assert_eq!(Control::recorded(ev(Kind::Docked)).key_ns, 101);
    }

    fn status(
        name: &str,
        state: pb::stage_status::State,
        streams: &[&str],
        c: u64,
    ) -> pb::StageStatus {
        pb::StageStatus {
            name: name.into(),
            state: state as i32,
            outputs: streams
                .iter()
                .map(|s| pb::StreamDecl { name: s.to_string(), ..Default::default() })
                .collect(),
            complete_ns: c,
            ..Default::default()
        }
    }

    #[test]
    fn producers_say_how_far_their_streams_are_complete() {
        use pb::stage_status::State;
        let t0 = Instant::now();
        let mut p = Producers::new(t0);
        assert_eq!(p.stream_ns("pose", t0), 0, "its producer may not have beaten yet");
        assert_eq!(p.stream_ns("pose", t0 + PRODUCER_WAIT), u64::MAX, "nobody here makes it");
        p.observe(&status("odometry", State::Running, &["pose"], 500), t0);
        p.observe(&status(SOURCE, State::Running, &[], 900), t0);
        assert_eq!(p.stream_ns("pose", t0), 500);
        assert_eq!(p.source_ns(), 900);
        // a restarted incarnation starts at 0; what its predecessor announced holds
        p.observe(&status("odometry", State::Starting, &["pose"], 0), t0);
        assert_eq!(p.stream_ns("pose", t0), 500);
        assert_eq!(p.stream_ns("pose", t0 + PRODUCER_SILENT), u64::MAX, "gone silent");
        p.observe(&status("odometry", State::Parked, &[], 0), t0);
        assert_eq!(p.stream_ns("pose", t0), u64::MAX, "parked: it will publish nothing more");
    }

    #[test]
    fn the_control_stream_is_as_complete_as_the_run_segmentation_says() {
        use pb::stage_status::State;
        let t0 = Instant::now();
        let mut p = Producers::new(t0);
        assert_eq!(p.control_ns(t0), 0, "the segmentation may not have beaten yet");
        assert_eq!(p.control_ns(t0 + PRODUCER_WAIT), u64::MAX, "no segmentation on this bus");
        let t1 = t0 + PRODUCER_WAIT;
        p.observe(&status(RUNS, State::Running, &[], 700), t1);
        p.observe(&status(SOURCE, State::Running, &[], 900), t1);
        assert_eq!(p.control_ns(t1), 700, "heard late, waited for");
        assert_eq!(p.source_ns(), 900, "each its own watermark");
        p.observe(&status(RUNS, State::Running, &[], 600), t1);
        assert_eq!(p.control_ns(t1), 700, "a watermark never goes back");
        assert_eq!(p.control_ns(t1 + PRODUCER_SILENT), u64::MAX, "gone silent");
    }
}
