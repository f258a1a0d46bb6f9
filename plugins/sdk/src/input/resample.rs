//! Rate conditioning: every source's IMU stream onto the rate the stages were built for.
//!
//! Phones log at 100–500 Hz (Sensor Logger's default is 100 Hz), boards at whatever their IIO
//! driver was set to; the odometry's orientation filter, window and network assume one rate
//! (50 Hz, `preprocess.orientation.sample_rate_hz`, declared by the stage in
//! [`crate::stage::Inputs::imu_rate_hz`]). Every source — CSV, MCAP, zenoh, HTTP — passes its
//! validated samples through one [`Resampler`], so a file and a live stream of the same samples
//! give the same stream to the stages.
//!
//! The rule, decided once per stream from its first second (or first [`DECIDE_SAMPLES`]
//! samples, whichever comes first), by the median sample interval:
//!
//! | measured rate | what happens |
//! |---|---|
//! | within ±[`RATE_TOLERANCE`] (10 %) of the target | **native**: every sample passes unchanged (time, sequence number, values) |
//! | faster | **filtered**: an anti-aliasing low-pass and resampling in one step, below |
//! | slower | **interpolated**: linear interpolation between the two neighbours |
//!
//! *Filtered*: each output sample at `t_k` is the weighted mean of the input samples within
//! ±[`HALF_WIDTH_S`] (0.2 s), weight = windowed sinc `sinc(2·f_c·τ)·blackman(τ)` × the sample's
//! share of time (half the distance to its neighbours), normalised to sum 1. `f_c` is
//! [`CUTOFF_FRACTION`] × the target rate (20 Hz for 50 Hz). The time share makes it exact for
//! irregular timestamps; the normalisation makes the DC gain exactly 1 (a constant bias or
//! gravity passes unchanged), also at a gap's edge where the window is cut. The Blackman window
//! over 0.4 s gives a transition band of about 14 Hz (passband flat to ~13 Hz, stopband ≥ 74 dB
//! from ~27 Hz), so what would alias into the 0–25 Hz band of a 50 Hz stream is removed. The cost
//! is latency: an output is due 0.2 s after its time.
//!
//! *Interpolated*: an output between two samples further apart than the gap threshold is not
//! made (the gap stays a gap for the stages to see).
//!
//! Output times lie on the absolute grid of the target period (multiples of 20 ms since the
//! epoch for 50 Hz), so the same input gives the same outputs whatever the chunking. Output
//! sequence numbers count grid points: across a gap they jump by the points not made, as a
//! lost sample does. Grid points inside a gap (no input sample within one target period) are
//! not made.

use std::collections::VecDeque;

use piggyback_proto::shm::ImuSample;
use serde::Serialize;

/// Relative rate deviation accepted as the target rate itself (as the odometry's check).
pub const RATE_TOLERANCE: f64 = 0.10;
/// At most this many samples are measured before deciding (or one second of them).
pub const DECIDE_SAMPLES: usize = 64;
/// Half the width of the anti-aliasing kernel, s.
pub const HALF_WIDTH_S: f64 = 0.2;
/// Cut-off of the anti-aliasing filter as a fraction of the target rate (0.4: 20 Hz of 50 Hz).
pub const CUTOFF_FRACTION: f64 = 0.4;

/// What the resampler decided for a stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum RateMode {
    /// Still measuring.
    Deciding,
    /// Passed through unchanged.
    Native { measured_hz: f64 },
    /// Low-passed and resampled down.
    Filtered { measured_hz: f64 },
    /// Interpolated up.
    Interpolated { measured_hz: f64 },
}

impl RateMode {
    /// The mode's name, as in `summary.json` and status: deciding, native, filtered, interpolated.
    pub fn name(&self) -> &'static str {
        match self {
            RateMode::Deciding => "deciding",
            RateMode::Native { .. } => "native",
            RateMode::Filtered { .. } => "filtered",
            RateMode::Interpolated { .. } => "interpolated",
        }
    }

    /// The measured input rate, Hz (`None` while deciding).
    pub fn measured_hz(&self) -> Option<f64> {
        match *self {
            RateMode::Deciding => None,
            RateMode::Native { measured_hz }
            | RateMode::Filtered { measured_hz }
            | RateMode::Interpolated { measured_hz } => Some(measured_hz),
        }
    }
}

/// The one resampler (see the module docs). Feed it validated samples in time order.
#[derive(Debug, Clone)]
pub struct Resampler {
    target_hz: f64,
    period_ns: u64,
    gap_ns: u64,
    mode: RateMode,
    /// Input samples still needed (deciding: all of them; filtered: the kernel's reach;
    /// interpolated: the last one).
    buf: VecDeque<ImuSample>,
    /// The next grid point to make, ns.
    next_ns: Option<u64>,
    /// Its sequence number.
    next_seq: u64,
    /// Never native: always onto the grid ([`Resampler::on_grid`]).
    grid_only: bool,
    last_in: Option<u64>,
    /// Samples left out by [`Resampler::push`].
    pub refused: u64,
}

/// The first grid point at or after `t` (saturating: a time near `u64::MAX` stays there).
fn grid_ceil(t: u64, period: u64) -> u64 {
    t.div_ceil(period).saturating_mul(period)
}

/// Samples beyond this time (year 2096) are refused: no clock of a phone or board reads it, and
/// the grid arithmetic stays far from `u64::MAX`.
pub const MAX_TIME_NS: u64 = 4_000_000_000_000_000_000;

impl Resampler {
    /// A resampler onto `target_hz`; input steps longer than `gap_s` are gaps.
    pub fn new(target_hz: f64, gap_s: f64) -> Self {
        assert!(target_hz > 0.0 && target_hz.is_finite(), "target rate {target_hz} Hz");
        Self {
            target_hz,
            period_ns: (1e9 / target_hz).round() as u64,
            gap_ns: (gap_s.max(0.0) * 1e9) as u64,
            mode: RateMode::Deciding,
            buf: VecDeque::new(),
            next_ns: None,
            next_seq: 0,
            grid_only: false,
            last_in: None,
            refused: 0,
        }
    }

    /// A resampler that always puts its outputs on the grid, also at the target rate itself
    /// (filtered at or above it, interpolated below): for a stream that must meet another on
    /// the same grid points ([`SplitJoiner`]).
    pub fn on_grid(target_hz: f64, gap_s: f64) -> Self {
        Self { grid_only: true, ..Self::new(target_hz, gap_s) }
    }

    /// What was decided so far.
    pub fn mode(&self) -> RateMode {
        self.mode
    }

    /// Feeds one sample (strictly after the previous one); hands every output now due to `out`.
    /// A sample not after the previous one, or past [`MAX_TIME_NS`], is left out (the
    /// validator before this has counted such samples; a split stream's own order is
    /// its decoder's).
    pub fn push(&mut self, s: ImuSample, out: &mut dyn FnMut(ImuSample)) {
        if s.t_ns > MAX_TIME_NS || self.last_in.is_some_and(|l| s.t_ns <= l) {
            self.refused += 1;
            return;
        }
        self.last_in = Some(s.t_ns);
        match self.mode {
            RateMode::Deciding => {
                self.buf.push_back(s);
                let span = s.t_ns - self.buf[0].t_ns;
                if self.buf.len() >= DECIDE_SAMPLES || span >= 1_000_000_000 {
                    self.decide(out);
                }
            }
            RateMode::Native { .. } => out(s),
            RateMode::Filtered { .. } => self.push_filtered(s, out),
            RateMode::Interpolated { .. } => self.push_interpolated(s, out),
        }
    }

    /// The input ended: hands every output that can still be made to `out`.
    pub fn finish(&mut self, out: &mut dyn FnMut(ImuSample)) {
        if self.mode == RateMode::Deciding {
            self.decide(out);
        }
        if let RateMode::Filtered { .. } = self.mode {
            let last = self.buf.back().map(|s| s.t_ns);
            if let Some(last) = last {
                self.make_filtered_until(last + self.period_ns, out);
            }
        }
        self.buf.clear();
    }

    fn decide(&mut self, out: &mut dyn FnMut(ImuSample)) {
        let mut steps: Vec<u64> =
            self.buf.iter().zip(self.buf.iter().skip(1)).map(|(a, b)| b.t_ns - a.t_ns).collect();
        if steps.is_empty() && self.grid_only {
            // One sample: onto the grid only if it lies on it.
            self.mode = RateMode::Filtered { measured_hz: self.target_hz };
        } else if steps.is_empty() {
            // One sample: nothing to measure; pass it as it is.
            self.mode = RateMode::Native { measured_hz: self.target_hz };
        } else {
            steps.sort_unstable();
            let median = steps[steps.len() / 2].max(1) as f64 * 1e-9;
            let measured_hz = 1.0 / median;
            let rel = measured_hz / self.target_hz - 1.0;
            self.mode = if self.grid_only {
                if rel >= -RATE_TOLERANCE {
                    RateMode::Filtered { measured_hz }
                } else {
                    RateMode::Interpolated { measured_hz }
                }
            } else if rel.abs() <= RATE_TOLERANCE {
                RateMode::Native { measured_hz }
            } else if rel > 0.0 {
                RateMode::Filtered { measured_hz }
            } else {
                RateMode::Interpolated { measured_hz }
            };
            if !matches!(self.mode, RateMode::Native { .. }) {
                tracing::info!(
                    measured_hz,
                    target_hz = self.target_hz,
                    mode = ?self.mode,
                    "IMU rate differs from the stages' rate: resampling"
                );
            }
        }
        let held: Vec<ImuSample> = self.buf.drain(..).collect();
        for s in held {
            match self.mode {
                RateMode::Filtered { .. } => self.push_filtered(s, out),
                RateMode::Interpolated { .. } => self.push_interpolated(s, out),
                _ => out(s),
            }
        }
    }

    fn start_grid(&mut self, t_ns: u64) {
        let g = grid_ceil(t_ns, self.period_ns);
        self.next_seq = match self.next_ns {
            // grid points skipped over a gap still count
            Some(prev) => self.next_seq + (g.saturating_sub(prev)) / self.period_ns,
            None => 0,
        };
        self.next_ns = Some(g);
    }

    fn push_filtered(&mut self, s: ImuSample, out: &mut dyn FnMut(ImuSample)) {
        if let Some(prev) = self.buf.back().copied()
            && s.t_ns - prev.t_ns > self.gap_ns
        {
            // A gap: make what the samples before it can support, then start after it.
            self.make_filtered_until(prev.t_ns + self.period_ns, out);
            self.buf.clear();
            self.start_grid(s.t_ns);
        }
        if self.next_ns.is_none() {
            self.start_grid(s.t_ns);
        }
        self.buf.push_back(s);
        let half = (HALF_WIDTH_S * 1e9) as u64;
        // Outputs whose whole window has arrived.
        self.make_filtered_until(s.t_ns.saturating_sub(half), out);
    }

    /// Makes every grid point up to `until` (inclusive) from the samples held.
    fn make_filtered_until(&mut self, until: u64, out: &mut dyn FnMut(ImuSample)) {
        let half = (HALF_WIDTH_S * 1e9) as u64;
        while let Some(t) = self.next_ns
            && t <= until
        {
            // Samples before the kernel's reach are done with.
            while self.buf.len() > 2 && self.buf[1].t_ns + half < t {
                self.buf.pop_front();
            }
            if let Some(v) = self.kernel_at(t) {
                out(ImuSample { t_ns: t, seq: self.next_seq, acc: v.0, gyr: v.1 });
            }
            self.next_ns = Some(t + self.period_ns);
            self.next_seq += 1;
        }
    }

    /// The windowed-sinc mean at `t` of the samples held; `None` with no sample within one
    /// target period of `t`.
    fn kernel_at(&self, t: u64) -> Option<([f64; 3], [f64; 3])> {
        let near = self.buf.iter().any(|s| s.t_ns.abs_diff(t) <= self.period_ns);
        if !near {
            return None;
        }
        let fc = CUTOFF_FRACTION * self.target_hz;
        let n = self.buf.len();
        let (mut acc, mut gyr, mut wsum) = ([0.0; 3], [0.0; 3], 0.0);
        for i in 0..n {
            let s = &self.buf[i];
            let tau = (s.t_ns as f64 - t as f64) * 1e-9;
            if tau.abs() >= HALF_WIDTH_S {
                continue;
            }
            let lo = if i > 0 { self.buf[i - 1].t_ns } else { s.t_ns };
            let hi = if i + 1 < n { self.buf[i + 1].t_ns } else { s.t_ns };
            // The time this sample stands for; an edge sample stands for half its one step.
            let share = ((hi - lo) as f64 * 0.5e-9).max(1e-6);
            let w = kernel(tau, fc) * share;
            wsum += w;
            for k in 0..3 {
                acc[k] += w * s.acc[k];
                gyr[k] += w * s.gyr[k];
            }
        }
        if wsum.abs() < 1e-12 {
            return None;
        }
        Some((acc.map(|a| a / wsum), gyr.map(|g| g / wsum)))
    }

    fn push_interpolated(&mut self, s: ImuSample, out: &mut dyn FnMut(ImuSample)) {
        let Some(a) = self.buf.pop_back() else {
            self.start_grid(s.t_ns);
            self.buf.push_back(s);
            return;
        };
        if s.t_ns - a.t_ns > self.gap_ns {
            self.start_grid(s.t_ns);
        }
        while let Some(t) = self.next_ns
            && t <= s.t_ns
        {
            if t >= a.t_ns {
                let f = (t - a.t_ns) as f64 / (s.t_ns - a.t_ns) as f64;
                let lerp =
                    |x: [f64; 3], y: [f64; 3]| std::array::from_fn(|k| x[k] + f * (y[k] - x[k]));
                out(ImuSample {
                    t_ns: t,
                    seq: self.next_seq,
                    acc: lerp(a.acc, s.acc),
                    gyr: lerp(a.gyr, s.gyr),
                });
            }
            self.next_ns = Some(t + self.period_ns);
            self.next_seq += 1;
        }
        self.buf.push_back(s);
    }
}

/// Grid points one stream of a [`SplitJoiner`] may get ahead of the other (a minute at 50 Hz).
pub const JOIN_QUEUE: usize = 3000;

/// Accelerometer and gyroscope logged as two streams with their own timestamps (phone apps
/// do): each resampled onto the same absolute grid ([`Resampler::on_grid`]), then joined per
/// grid point into one IMU stream. A grid point only one of them reached (a gap in the other)
/// is left out and counted.
#[derive(Debug, Clone)]
pub struct SplitJoiner {
    acc: Resampler,
    gyr: Resampler,
    a: VecDeque<(u64, [f64; 3])>,
    g: VecDeque<(u64, [f64; 3])>,
    period_ns: u64,
    /// Grid points only one stream reached.
    pub unmatched: u64,
}

impl SplitJoiner {
    pub fn new(target_hz: f64, gap_s: f64) -> Self {
        let acc = Resampler::on_grid(target_hz, gap_s);
        let period_ns = acc.period_ns;
        Self {
            acc,
            gyr: Resampler::on_grid(target_hz, gap_s),
            a: VecDeque::new(),
            g: VecDeque::new(),
            period_ns,
            unmatched: 0,
        }
    }

    /// What the two resamplers decided (accelerometer, gyroscope).
    pub fn modes(&self) -> (RateMode, RateMode) {
        (self.acc.mode(), self.gyr.mode())
    }

    /// One accelerometer reading (specific force, m/s², phone frame), after the previous one.
    pub fn push_acc(&mut self, t_ns: u64, v: [f64; 3], out: &mut dyn FnMut(ImuSample)) {
        let a = &mut self.a;
        self.acc.push(ImuSample { t_ns, seq: 0, acc: v, gyr: [0.0; 3] }, &mut |o| {
            a.push_back((o.t_ns, o.acc))
        });
        self.join(out);
    }

    /// One gyroscope reading (rad/s, phone frame), after the previous one.
    pub fn push_gyr(&mut self, t_ns: u64, v: [f64; 3], out: &mut dyn FnMut(ImuSample)) {
        let g = &mut self.g;
        self.gyr.push(ImuSample { t_ns, seq: 0, acc: [0.0; 3], gyr: v }, &mut |o| {
            g.push_back((o.t_ns, o.gyr))
        });
        self.join(out);
    }

    /// Both streams ended.
    pub fn finish(&mut self, out: &mut dyn FnMut(ImuSample)) {
        let (a, g) = (&mut self.a, &mut self.g);
        self.acc.finish(&mut |o| a.push_back((o.t_ns, o.acc)));
        self.gyr.finish(&mut |o| g.push_back((o.t_ns, o.gyr)));
        self.join(out);
        self.unmatched += (self.a.len() + self.g.len()) as u64;
        self.a.clear();
        self.g.clear();
    }

    fn join(&mut self, out: &mut dyn FnMut(ImuSample)) {
        // One stream without the other (a sensor the phone does not send): its outputs are
        // dropped beyond a minute of them, counted, rather than kept for ever.
        for q in [&mut self.a, &mut self.g] {
            while q.len() > JOIN_QUEUE {
                q.pop_front();
                self.unmatched += 1;
            }
        }
        while let (Some(&(ta, va)), Some(&(tg, vg))) = (self.a.front(), self.g.front()) {
            if ta == tg {
                out(ImuSample { t_ns: ta, seq: ta / self.period_ns, acc: va, gyr: vg });
                self.a.pop_front();
                self.g.pop_front();
            } else if ta < tg {
                self.a.pop_front();
                self.unmatched += 1;
            } else {
                self.g.pop_front();
                self.unmatched += 1;
            }
        }
    }
}

/// The anti-aliasing kernel at offset `tau` s (unnormalised): sinc(2·fc·τ) × a Blackman window
/// over ±[`HALF_WIDTH_S`].
fn kernel(tau: f64, fc: f64) -> f64 {
    use std::f64::consts::PI;
    let x = 2.0 * fc * tau;
    let sinc = if x.abs() < 1e-9 { 1.0 } else { (PI * x).sin() / (PI * x) };
    let u = tau / HALF_WIDTH_S; // −1 … 1
    let win = 0.42 + 0.5 * (PI * u).cos() + 0.08 * (2.0 * PI * u).cos();
    sinc * win
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stream(hz: f64, secs: f64, f: impl Fn(f64) -> f64) -> Vec<ImuSample> {
        let n = (hz * secs) as u64;
        (0..n)
            .map(|k| {
                let t = 1_000.0 + k as f64 / hz;
                let v = f(t);
                ImuSample {
                    t_ns: (t * 1e9).round() as u64,
                    seq: k,
                    acc: [v, 2.0 * v, 9.81],
                    gyr: [0.1, -v, 0.0],
                }
            })
            .collect()
    }

    fn run(r: &mut Resampler, input: &[ImuSample]) -> Vec<ImuSample> {
        let mut out = Vec::new();
        for s in input {
            r.push(*s, &mut |o| out.push(o));
        }
        r.finish(&mut |o| out.push(o));
        out
    }

    #[test]
    fn native_rate_passes_unchanged() {
        let input = stream(52.0, 5.0, |t| t.sin());
        let out = run(&mut Resampler::new(50.0, 0.1), &input);
        assert_eq!(out, input);
    }

    #[test]
    fn constant_passes_exactly_and_times_are_on_the_grid() {
        let input = stream(400.0, 5.0, |_| 0.3);
        let mut r = Resampler::new(50.0, 0.1);
        let out = run(&mut r, &input);
        assert!(
            matches!(r.mode(), RateMode::Filtered { measured_hz } if (measured_hz - 400.0).abs() < 1.0)
        );
        // 5 s at 50 Hz, the ends included as far as one period reaches
        assert!((249..=251).contains(&out.len()), "{}", out.len());
        for (i, s) in out.iter().enumerate() {
            assert_eq!(s.t_ns % 20_000_000, 0);
            assert!((s.acc[0] - 0.3).abs() < 1e-12 && (s.acc[2] - 9.81).abs() < 1e-12);
            if i > 0 {
                assert_eq!(s.t_ns - out[i - 1].t_ns, 20_000_000);
                assert_eq!(s.seq, out[i - 1].seq + 1);
            }
        }
    }

    /// Passband: a 2 Hz tone comes through within 0.5 %; stopband: a 60 Hz tone, which plain
    /// decimation would alias to 10 Hz at full amplitude, is gone.
    #[test]
    fn passband_kept_and_alias_removed() {
        let tone = |hz: f64| move |t: f64| (std::f64::consts::TAU * hz * t).sin();
        let input = stream(400.0, 10.0, tone(2.0));
        let out = run(&mut Resampler::new(50.0, 0.1), &input);
        let mut worst: f64 = 0.0;
        for s in &out[20..out.len() - 20] {
            let t = s.t_ns as f64 * 1e-9;
            worst = worst.max((s.acc[0] - tone(2.0)(t)).abs());
        }
        assert!(worst < 5e-3, "2 Hz passband error {worst}");
        let input = stream(400.0, 10.0, tone(60.0));
        let out = run(&mut Resampler::new(50.0, 0.1), &input);
        let peak = out[20..out.len() - 20].iter().map(|s| s.acc[0].abs()).fold(0.0, f64::max);
        assert!(peak < 1e-3, "60 Hz leaks {peak}");
        // decimating by 8 would have kept it
        let plain = input.iter().step_by(8).map(|s| s.acc[0].abs()).fold(0.0, f64::max);
        assert!(plain > 0.5);
    }

    /// Irregular timestamps (±30 % jitter of a 200 Hz stream): a ramp (linear in time) is
    /// reproduced at the grid times, which only a time-aware filter does.
    #[test]
    fn irregular_timestamps() {
        let mut t = 1_000.0;
        let mut input = Vec::new();
        let mut k = 0u64;
        while t < 1_006.0 {
            let v = 0.5 * (t - 1_000.0);
            input.push(ImuSample {
                t_ns: (t * 1e9) as u64,
                seq: k,
                acc: [v, 0.0, 9.81],
                gyr: [0.0; 3],
            });
            // deterministic jitter
            let j = ((k * 7919) % 61) as f64 / 60.0 - 0.5;
            t += 0.005 * (1.0 + 0.6 * j);
            k += 1;
        }
        let out = run(&mut Resampler::new(50.0, 0.1), &input);
        for s in &out[15..out.len() - 15] {
            let want = 0.5 * (s.t_ns as f64 * 1e-9 - 1_000.0);
            assert!((s.acc[0] - want).abs() < 2e-3, "{} vs {want}", s.acc[0]);
        }
    }

    #[test]
    fn gap_stays_a_gap_and_sequence_jumps() {
        let mut input = stream(200.0, 2.0, |_| 1.0);
        let later: Vec<ImuSample> = stream(200.0, 2.0, |_| 1.0)
            .into_iter()
            .map(|mut s| {
                s.t_ns += 3_000_000_000;
                s
            })
            .collect();
        input.extend(later);
        let out = run(&mut Resampler::new(50.0, 0.1), &input);
        let big = out.windows(2).filter(|w| w[1].t_ns - w[0].t_ns > 20_000_000).count();
        assert_eq!(big, 1, "one gap");
        let w = out.windows(2).find(|w| w[1].t_ns - w[0].t_ns > 20_000_000).unwrap();
        assert_eq!(w[1].seq - w[0].seq, (w[1].t_ns - w[0].t_ns) / 20_000_000);
        assert!(out.iter().all(|s| (s.acc[0] - 1.0).abs() < 1e-12));
    }

    #[test]
    fn slow_stream_is_interpolated() {
        let input = stream(25.0, 4.0, |t| 3.0 * t);
        let mut r = Resampler::new(50.0, 0.1);
        let out = run(&mut r, &input);
        assert!(matches!(r.mode(), RateMode::Interpolated { .. }));
        assert!(out.len() >= 195, "{}", out.len());
        for s in &out {
            let want = 3.0 * s.t_ns as f64 * 1e-9;
            assert!((s.acc[0] - want).abs() < 1e-6 * want.abs().max(1.0));
        }
    }

    #[test]
    fn absurd_and_backward_times_are_left_out() {
        let mut r = Resampler::new(50.0, 0.1);
        let mut out = Vec::new();
        let base = stream(400.0, 2.0, |_| 1.0);
        for s in &base[..400] {
            r.push(*s, &mut |o| out.push(o));
        }
        r.push(ImuSample { t_ns: u64::MAX, ..base[400] }, &mut |o| out.push(o));
        r.push(base[10], &mut |o| out.push(o));
        for s in &base[400..] {
            r.push(*s, &mut |o| out.push(o));
        }
        r.finish(&mut |o| out.push(o));
        assert_eq!(r.refused, 2);
        assert!(out.windows(2).all(|w| w[1].t_ns - w[0].t_ns == 20_000_000));
        // one stream alone does not grow the joiner without bound
        let mut j = SplitJoiner::new(50.0, 0.1);
        for k in 0..100_000u64 {
            j.push_gyr(1_000_000_000_000 + k * 10_000_000, [0.0; 3], &mut |_| {});
        }
        assert!(j.g.len() <= JOIN_QUEUE && j.unmatched > 40_000);
    }

    /// Two streams at 100 Hz with timestamps 3 ms apart meet on the 50 Hz grid.
    #[test]
    fn split_streams_are_joined_on_the_grid() {
        let mut j = SplitJoiner::new(50.0, 0.1);
        let mut out = Vec::new();
        for k in 0..500u64 {
            let t = 1_000_000_000_000 + k * 10_000_000;
            let x = k as f64 * 0.01;
            j.push_acc(t, [x, 0.0, 9.81], &mut |o| out.push(o));
            j.push_gyr(t + 3_000_000, [0.0, 0.0, 2.0 * x], &mut |o| out.push(o));
        }
        j.finish(&mut |o| out.push(o));
        assert!(matches!(j.modes().0, RateMode::Filtered { .. }));
        assert!(out.len() >= 245, "{}", out.len());
        for w in out.windows(2) {
            assert_eq!(w[1].t_ns - w[0].t_ns, 20_000_000);
            assert_eq!(w[1].seq, w[0].seq + 1);
        }
        // a ramp in each stream, read at the grid time
        for s in &out[15..out.len() - 15] {
            let tk = (s.t_ns - 1_000_000_000_000) as f64 * 1e-9;
            assert!((s.acc[0] - tk).abs() < 1e-3, "{} vs {tk}", s.acc[0]);
            assert!((s.gyr[2] - 2.0 * (tk - 0.003)).abs() < 2e-3, "{}", s.gyr[2]);
        }
    }

    /// The same input in any chunking gives the same outputs (live batches vs a file).
    #[test]
    fn chunking_does_not_matter() {
        let input = stream(400.0, 3.0, |t| (7.0 * t).sin());
        let a = run(&mut Resampler::new(50.0, 0.1), &input);
        let mut r = Resampler::new(50.0, 0.1);
        let mut b = Vec::new();
        for chunk in input.chunks(37) {
            for s in chunk {
                r.push(*s, &mut |o| b.push(o));
            }
        }
        r.finish(&mut |o| b.push(o));
        assert_eq!(a, b);
    }
}
