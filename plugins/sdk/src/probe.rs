//! `probe`: a diagnostic stage that checks what the bus delivers and writes a JSON report.
//!
//! It verifies that IMU samples arrive once each and in order (by bus sequence number and by
//! timestamp) and that frame payloads are read in place from shared memory. Operators use it
//! to check a new deployment's bus; the end-to-end tests use it to prove delivery.

use std::path::PathBuf;

use serde::Serialize;

use crate::bus::is_shared_memory;
use crate::stage::{Event, Inputs, Outputs, Stage, StageError};

/// What the probe saw.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ProbeReport {
    pub imu_received: u64,
    pub imu_first_seq: Option<u64>,
    pub imu_last_seq: Option<u64>,
    /// Samples whose sequence number was not the previous one + 1.
    pub imu_seq_breaks: u64,
    /// Samples whose timestamp was not after the previous one's.
    pub imu_time_breaks: u64,
    pub frames_received: u64,
    /// Frames whose payload lay in a shared-memory mapping of this process.
    pub frames_in_place: u64,
    pub frame_bytes: u64,
    pub runs_ended: u64,
    pub pid: u32,
    /// Age of each IMU sample at this stage's input (the wall clock − its timestamp), ms,
    /// median and 99th percentile: the end-to-end latency of a source that stamps on the wall
    /// clock (`piggyback stream --restamp`). Meaningless for a played recording.
    pub imu_age_ms_p50: Option<f64>,
    pub imu_age_ms_p99: Option<f64>,
}

pub struct ProbeStage {
    report_path: Option<PathBuf>,
    r: ProbeReport,
    last_t: Option<u64>,
    /// The latest IMU ages, ms (at most [`AGES`]).
    ages: std::collections::VecDeque<f64>,
}

/// IMU ages kept for the percentiles (the last 10 minutes at 50 Hz).
const AGES: usize = 30_000;

impl ProbeStage {
    /// `report_path`: where to write the JSON report at each run end and at stop.
    pub fn new(report_path: Option<PathBuf>) -> Self {
        Self {
            report_path,
            r: ProbeReport { pid: std::process::id(), ..Default::default() },
            last_t: None,
            ages: Default::default(),
        }
    }

    pub fn report(&self) -> &ProbeReport {
        &self.r
    }

    fn write(&mut self) -> Result<(), StageError> {
        let Some(p) = &self.report_path else { return Ok(()) };
        if !self.ages.is_empty() {
            let mut a: Vec<f64> = self.ages.iter().copied().collect();
            a.sort_by(f64::total_cmp);
            let q = |f: f64| a[((a.len() - 1) as f64 * f).round() as usize];
            self.r.imu_age_ms_p50 = Some(q(0.5));
            self.r.imu_age_ms_p99 = Some(q(0.99));
        }
        let json = serde_json::to_vec_pretty(&self.r).map_err(StageError::fatal)?;
        if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| {
                StageError::sample(format!(
                    "{}: cannot create the report folder: {e}",
                    dir.display()
                ))
            })?;
        }
        let tmp = p.with_extension("tmp");
        std::fs::write(&tmp, json).and_then(|_| std::fs::rename(&tmp, p)).map_err(|e| {
            StageError::sample(format!("{}: cannot write the probe report: {e}", p.display()))
        })
    }
}

impl Stage for ProbeStage {
    fn inputs(&self) -> Inputs {
        Inputs { imu: true, frames: true, streams: vec![], imu_rate_hz: None }
    }

    fn outputs(&self) -> Vec<crate::stage::OutputDecl> {
        vec![]
    }

    fn on_event(&mut self, event: &Event<'_>, _out: &mut Outputs) -> Result<(), StageError> {
        match event {
            Event::Imu(s) => {
                self.r.imu_received += 1;
                if let Some(last) = self.r.imu_last_seq
                    && Some(s.seq) != last.checked_add(1)
                {
                    self.r.imu_seq_breaks += 1;
                }
                if let Some(t) = self.last_t
                    && s.t_ns <= t
                {
                    self.r.imu_time_breaks += 1;
                }
                let now = crate::wall_ns();
                if self.ages.len() == AGES {
                    self.ages.pop_front();
                }
                self.ages.push_back((now as f64 - s.t_ns as f64) * 1e-6);
                self.r.imu_first_seq.get_or_insert(s.seq);
                self.r.imu_last_seq = Some(s.seq);
                self.last_t = Some(s.t_ns);
            }
            Event::Frame { data, .. } => {
                self.r.frames_received += 1;
                self.r.frame_bytes += data.len() as u64;
                if is_shared_memory(data.as_ptr()) {
                    self.r.frames_in_place += 1;
                }
            }
            Event::Run(r) if r.kind.is_end() => {
                self.r.runs_ended += 1;
                self.write()?;
            }
            _ => {}
        }
        Ok(())
    }

    fn stop(&mut self, _out: &mut Outputs) -> Result<(), StageError> {
        self.write()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::harness::Harness;
    use piggyback_proto::shm::ImuSample;

    #[test]
    fn counts_breaks() {
        let mut h = Harness::new(Box::new(ProbeStage::new(None))).unwrap();
        for seq in [0u64, 1, 2, 4, 5] {
            h.imu(ImuSample { t_ns: 1 + seq, seq, ..Default::default() }).unwrap();
        }
        h.imu(ImuSample { t_ns: 3, seq: 6, ..Default::default() }).unwrap();
        // Heap memory is not shared memory.
        h.frame(Default::default(), &[1, 2, 3]).unwrap();
        let probe = h.stage() as *const dyn Stage as *const ProbeStage;
        // SAFETY: the harness holds exactly the ProbeStage boxed above.
        let r = unsafe { &*probe }.report().clone();
        assert_eq!(r.imu_received, 6);
        assert_eq!(r.imu_seq_breaks, 1);
        assert_eq!(r.imu_time_breaks, 1);
        assert_eq!(r.frames_received, 1);
        assert_eq!(r.frames_in_place, 0);
    }
}
