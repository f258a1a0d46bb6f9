//! The last 64 HACF samples ([`WindowBuffer`]) and what a new sample's timestamp says about
//! the stream ([`Gap`]). Shared by the odometry core and the dataset exporter, so training
//! windows obey the same rules as inference windows.

use crate::hacf::HacfSample;
use crate::network::{WINDOW, Window};

/// What a new sample's timestamp says about the stream.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Gap {
    /// Within `max_gap_periods` periods of the previous sample.
    None,
    /// Longer: the windows spanning it are unusable.
    Short,
    /// Longer than a window (s given): the buffer was emptied.
    Long(f64),
}

/// The last 64 HACF samples and whether they form a usable network window: full, and no
/// rejected sample or timestamp gap inside. Shared by the stage and the dataset exporter, so
/// training windows obey the same rules as inference windows.
#[derive(Debug, Clone)]
pub struct WindowBuffer {
    ring: Vec<HacfSample>,
    head: usize,
    /// Accepted samples until the newest defect has left the window.
    defect_left: usize,
    last_t_ns: Option<u64>,
    period_s: f64,
    max_gap_periods: f64,
}

impl WindowBuffer {
    /// An empty buffer for a stream at `sample_rate_hz`.
    /// `max_gap_periods`: the longest step between samples, in sample periods, that a window
    /// may contain (2.5 tolerates one lost sample).
    pub fn new(sample_rate_hz: f64, max_gap_periods: f64) -> Self {
        Self {
            ring: Vec::with_capacity(WINDOW),
            head: 0,
            defect_left: 0,
            last_t_ns: None,
            period_s: 1.0 / sample_rate_hz,
            max_gap_periods,
        }
    }

    /// Empties the buffer.
    pub fn clear(&mut self) {
        self.ring.clear();
        self.head = 0;
        self.defect_left = 0;
        self.last_t_ns = None;
    }

    /// A sample was rejected: the windows that would contain the hole are unusable.
    pub fn reject(&mut self) {
        self.defect_left = WINDOW;
    }

    /// Appends an accepted sample.
    pub fn push(&mut self, h: HacfSample) -> Gap {
        let mut gap = Gap::None;
        if let Some(prev) = self.last_t_ns {
            let dt_s = h.t_ns.saturating_sub(prev) as f64 * 1e-9;
            if dt_s > WINDOW as f64 * self.period_s {
                self.ring.clear();
                self.head = 0;
                self.defect_left = 0;
                gap = Gap::Long(dt_s);
            } else if dt_s > self.max_gap_periods * self.period_s {
                self.defect_left = WINDOW;
                gap = Gap::Short;
            }
        }
        self.last_t_ns = Some(h.t_ns);
        if self.ring.len() < WINDOW {
            self.ring.push(h);
        } else {
            self.ring[self.head] = h;
            self.head = (self.head + 1) % WINDOW;
        }
        self.defect_left = self.defect_left.saturating_sub(1);
        gap
    }

    /// Full and free of holes and gaps.
    pub fn usable(&self) -> bool {
        self.ring.len() == WINDOW && self.defect_left == 0
    }

    /// The samples, oldest first.
    pub fn samples(&self) -> impl Iterator<Item = &HacfSample> {
        let n = self.ring.len();
        (0..n).map(move |i| &self.ring[(self.head + i) % n])
    }

    /// The oldest sample.
    pub fn oldest(&self) -> Option<&HacfSample> {
        self.samples().next()
    }

    /// The network input (channels first: acc xyz, gyr xyz); zero-padded when not full.
    pub fn window(&self) -> Window {
        let mut w = Window::default();
        for (t, s) in self.samples().enumerate() {
            for c in 0..3 {
                w.0[c][t] = s.acc[c] as f32;
                w.0[c + 3][t] = s.gyr[c] as f32;
            }
        }
        w
    }
}
