//! The one sample validator: every source (playback onto the live bus, the replay engine,
//! `import`) passes each IMU sample through [`Validator::check`] before anything else sees it.
//!
//! One decision per defect (documented in `docs/conventions.md`):
//!
//! | defect | decision |
//! |---|---|
//! | a NaN or infinite value | dropped, counted (`non_finite`) |
//! | a timestamp before the previous accepted one | dropped, counted (`backwards`) |
//! | a timestamp equal to the previous accepted one | dropped, counted (`duplicates`) |
//! | a step longer than `gap_s` | kept, counted (`gaps`, `longest_gap_s`); the stages handle it |
//! | an IMU message that does not decode | dropped, counted (`undecodable`) |
//!
//! Dropped samples are logged once per *stretch* (consecutive drops of one kind), not per
//! sample, and summarised in `status`, `summary.json` and the end-of-source log line.

use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use serde::Serialize;

/// What was wrong with a dropped sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Defect {
    NonFinite,
    Backwards,
    Duplicate,
    Undecodable,
}

impl Defect {
    pub fn as_str(self) -> &'static str {
        match self {
            Defect::NonFinite => "a NaN or infinite value",
            Defect::Backwards => "a timestamp before the previous sample's",
            Defect::Duplicate => "a timestamp equal to the previous sample's",
            Defect::Undecodable => "a message that does not decode",
        }
    }
}

/// The validator's verdict on one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    /// Pass it on; `gap_s` is set when the step from the previous accepted sample exceeded
    /// the gap threshold.
    Accept { gap_s: Option<f64> },
    /// Drop it.
    Drop(Defect),
}

/// Counts of what the validator saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct InputSummary {
    pub accepted: u64,
    pub non_finite: u64,
    pub backwards: u64,
    pub duplicates: u64,
    pub undecodable: u64,
    pub gaps: u64,
    pub longest_gap_s: f64,
}

impl InputSummary {
    /// Samples dropped, all kinds.
    pub fn dropped(&self) -> u64 {
        self.non_finite + self.backwards + self.duplicates + self.undecodable
    }

    /// As carried in `DaemonStatus`.
    pub fn to_pb(&self) -> pb::InputSummary {
        pb::InputSummary {
            accepted: self.accepted,
            non_finite: self.non_finite,
            backwards: self.backwards,
            duplicates: self.duplicates + self.undecodable,
            gaps: self.gaps,
            longest_gap_s: self.longest_gap_s,
        }
    }
}

/// A run of consecutive drops of one kind, logged when it ends.
#[derive(Debug, Clone)]
struct Stretch {
    defect: Defect,
    count: u64,
    first_at: u64,
    last_at: u64,
    first_t_ns: u64,
}

/// The one sample validator (see the module docs).
#[derive(Debug, Clone)]
pub struct Validator {
    /// What the source calls a sample's position: `line` (CSV) or `message` (recording).
    what: &'static str,
    /// File name for log lines.
    file: String,
    gap_ns: u64,
    last_t_ns: Option<u64>,
    summary: InputSummary,
    stretch: Option<Stretch>,
}

/// The default gap threshold: 0.1 s (5 sample periods at 50 Hz).
pub const DEFAULT_GAP_S: f64 = 0.1;

impl Validator {
    /// A validator for samples of `file`, whose positions are `what` (`"line"` or
    /// `"message"`); steps longer than `gap_s` are counted as gaps.
    pub fn new(file: impl Into<String>, what: &'static str, gap_s: f64) -> Self {
        Self {
            what,
            file: file.into(),
            gap_ns: (gap_s.max(0.0) * 1e9) as u64,
            last_t_ns: None,
            summary: InputSummary::default(),
            stretch: None,
        }
    }

    /// Checks one sample at position `at` (line or message index).
    pub fn check(&mut self, s: &ImuSample, at: u64) -> Verdict {
        let defect = if !s.is_finite() {
            Some(Defect::NonFinite)
        } else {
            match self.last_t_ns {
                Some(prev) if s.t_ns < prev => Some(Defect::Backwards),
                Some(prev) if s.t_ns == prev => Some(Defect::Duplicate),
                _ => None,
            }
        };
        match defect {
            Some(d) => {
                self.drop(d, at, s.t_ns);
                Verdict::Drop(d)
            }
            None => {
                self.close_stretch();
                let gap_s = self.last_t_ns.and_then(|prev| {
                    let dt = s.t_ns - prev;
                    (dt > self.gap_ns).then_some(dt as f64 * 1e-9)
                });
                if let Some(g) = gap_s {
                    self.summary.gaps += 1;
                    self.summary.longest_gap_s = self.summary.longest_gap_s.max(g);
                    tracing::info!(file = %self.file, "{} {at}: IMU gap of {g:.3} s before this sample (kept)", self.what);
                }
                self.last_t_ns = Some(s.t_ns);
                self.summary.accepted += 1;
                Verdict::Accept { gap_s }
            }
        }
    }

    /// Counts an IMU message that did not decode.
    pub fn undecodable(&mut self, at: u64) {
        let t = self.last_t_ns.unwrap_or(0);
        self.drop(Defect::Undecodable, at, t);
    }

    fn drop(&mut self, d: Defect, at: u64, t_ns: u64) {
        match d {
            Defect::NonFinite => self.summary.non_finite += 1,
            Defect::Backwards => self.summary.backwards += 1,
            Defect::Duplicate => self.summary.duplicates += 1,
            Defect::Undecodable => self.summary.undecodable += 1,
        }
        match &mut self.stretch {
            Some(st) if st.defect == d => {
                st.count += 1;
                st.last_at = at;
            }
            _ => {
                self.close_stretch();
                self.stretch = Some(Stretch {
                    defect: d,
                    count: 1,
                    first_at: at,
                    last_at: at,
                    first_t_ns: t_ns,
                });
            }
        }
    }

    fn close_stretch(&mut self) {
        if let Some(st) = self.stretch.take() {
            let at = if st.first_at == st.last_at {
                format!("{} {}", self.what, st.first_at)
            } else {
                format!("{}s {}..{}", self.what, st.first_at, st.last_at)
            };
            tracing::warn!(
                file = %self.file,
                t_ns = st.first_t_ns,
                "{at}: {} IMU sample(s) dropped: {}",
                st.count,
                st.defect.as_str()
            );
        }
    }

    /// Ends the input: logs an open stretch and the summary; returns the counts.
    pub fn finish(&mut self) -> InputSummary {
        self.close_stretch();
        let s = self.summary;
        if s.dropped() > 0 || s.gaps > 0 {
            tracing::warn!(
                file = %self.file,
                accepted = s.accepted,
                non_finite = s.non_finite,
                backwards = s.backwards,
                duplicates = s.duplicates,
                undecodable = s.undecodable,
                gaps = s.gaps,
                longest_gap_s = s.longest_gap_s,
                "input summary: {} sample(s) dropped",
                s.dropped()
            );
        }
        s
    }

    /// The counts so far.
    pub fn summary(&self) -> InputSummary {
        self.summary
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn s(t_ns: u64, x: f64) -> ImuSample {
        ImuSample { t_ns, seq: 0, acc: [x, 0.0, 9.81], gyr: [0.0; 3] }
    }

    #[test]
    fn one_decision_per_defect() {
        let mut v = Validator::new("x.mcap", "message", 0.1);
        let ms = 1_000_000;
        let verdicts: Vec<Verdict> = [
            s(0, 0.0),
            s(20 * ms, f64::NAN),
            s(20 * ms, f64::INFINITY),
            s(20 * ms, 0.0),
            s(20 * ms, 0.0),
            s(10 * ms, 0.0),
            s(540 * ms, 0.0),
        ]
        .iter()
        .enumerate()
        .map(|(i, x)| v.check(x, i as u64))
        .collect();
        assert_eq!(
            verdicts,
            vec![
                Verdict::Accept { gap_s: None },
                Verdict::Drop(Defect::NonFinite),
                Verdict::Drop(Defect::NonFinite),
                Verdict::Accept { gap_s: None },
                Verdict::Drop(Defect::Duplicate),
                Verdict::Drop(Defect::Backwards),
                Verdict::Accept { gap_s: Some(0.52) },
            ]
        );
        let sum = v.finish();
        assert_eq!(
            (sum.accepted, sum.non_finite, sum.duplicates, sum.backwards, sum.gaps),
            (3, 2, 1, 1, 1)
        );
        assert!((sum.longest_gap_s - 0.52).abs() < 1e-12);
        assert_eq!(sum.dropped(), 4);
    }
}
