//! The order a host hands its stage the inputs in, as logic over queues: the runner feeds it
//! the bus's subscribers, the tests here in-memory queues.
//!
//! * [`Merge`]: the heads of the input queues are compared and the oldest goes first; ties go
//!   to the lower input (the runner's order: IMU, frames, then the streams in declared order);
//! * [`RunControl`]: run events wait for the data they are due before — a start at or before
//!   the next item's time, an end before it — so a stage never handles samples of a run before
//!   its start nor after its end, while samples stream on between runs.

use std::collections::VecDeque;

use piggyback_proto::pb;

/// An item with a time.
pub trait Timed {
    fn t_ns(&self) -> u64;
}

/// Merges input queues by time (see the module docs).
#[derive(Debug)]
pub struct Merge<T> {
    heads: Vec<Option<T>>,
}

impl<T: Timed> Merge<T> {
    /// Over `inputs` queues, numbered from 0 in tie order.
    pub fn new(inputs: usize) -> Self {
        Self { heads: (0..inputs).map(|_| None).collect() }
    }

    /// Fills each empty head with `fill(k)` (the next item of queue `k`, if any), then takes
    /// the oldest head: `(k, item)`. `None` when every queue is empty.
    pub fn next<E>(
        &mut self,
        mut fill: impl FnMut(usize) -> Result<Option<T>, E>,
    ) -> Result<Option<(usize, T)>, E> {
        let mut best: Option<(u64, usize)> = None;
        for (k, head) in self.heads.iter_mut().enumerate() {
            if head.is_none() {
                *head = fill(k)?;
            }
            if let Some(h) = head
                && best.is_none_or(|(t, _)| h.t_ns() < t)
            {
                best = Some((h.t_ns(), k));
            }
        }
        Ok(best.and_then(|(_, k)| self.heads[k].take().map(|item| (k, item))))
    }
}

/// Run events read from the control stream and not yet due.
#[derive(Debug, Default)]
pub struct RunControl {
    pending: VecDeque<pb::RunEvent>,
}

impl RunControl {
    pub fn push(&mut self, ev: pb::RunEvent) {
        self.pending.push_back(ev);
    }

    /// The next pending event if it is due before an item at `t_ns` (a start at or before
    /// it, an end before it); events are due in the order they came.
    pub fn due(&mut self, t_ns: u64) -> Option<pb::RunEvent> {
        let ev = self.pending.front()?;
        let due = if ev.kind() == pb::run_event::Kind::Started {
            ev.t_ns <= t_ns
        } else {
            ev.t_ns < t_ns
        };
        if due { self.pending.pop_front() } else { None }
    }

    /// The next pending event, due or not (its data has all been handled).
    pub fn any(&mut self) -> Option<pb::RunEvent> {
        self.pending.pop_front()
    }

    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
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
