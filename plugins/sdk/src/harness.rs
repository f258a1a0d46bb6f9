//! Drives a [`Stage`] in a unit test: feed events, collect what it publishes — no bus, no
//! threads, no wall clock. The same [`Driver`] as the live runner and the replay engine, so
//! the clock, ticks and error policy are the daemon's.
//!
//! ```
//! use piggyback_sdk::harness::Harness;
//! use piggyback_sdk::probe::ProbeStage;
//! use piggyback_sdk::RunKind;
//! use piggyback_proto::shm::ImuSample;
//! let mut h = Harness::new(Box::new(ProbeStage::new(None))).unwrap();
//! h.run_event("r1", RunKind::Started, 0).unwrap();
//! for seq in 0..3 {
//!     h.imu(ImuSample { t_ns: seq * 20_000_000, seq, ..Default::default() }).unwrap();
//! }
//! h.run_event("r1", RunKind::Docked, 60_000_000).unwrap();
//! ```

use piggyback_proto::names::Stream;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::driver::Driver;
use crate::stage::{Outputs, Published, RunKind, Stage, StageError};

pub struct Harness {
    driver: Driver,
    seq: u64,
}

impl Harness {
    /// Wraps `stage` and calls its `start`.
    pub fn new(stage: Box<dyn Stage>) -> Result<Self, StageError> {
        let out = Outputs::capture(&stage.outputs());
        Ok(Self { driver: Driver::new("harness", stage, out)?, seq: 0 })
    }

    fn take(&mut self) -> Vec<Published> {
        self.driver.take_captured()
    }

    /// Feeds one IMU sample; returns what the stage published in response. A rejected sample
    /// is counted (see [`Harness::driver`]), not returned as an error.
    pub fn imu(&mut self, s: ImuSample) -> Result<Vec<Published>, StageError> {
        self.driver.imu(&s)?;
        Ok(self.take())
    }

    /// Feeds one frame.
    pub fn frame(
        &mut self,
        header: FrameHeader,
        data: &[u8],
    ) -> Result<Vec<Published>, StageError> {
        self.driver.frame(&header, data)?;
        Ok(self.take())
    }

    /// Feeds another stage's output message.
    pub fn output<M: prost::Message>(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        msg: &M,
    ) -> Result<Vec<Published>, StageError> {
        self.output_encoded(stream, t_ns, &msg.encode_to_vec())
    }

    /// Feeds another stage's output message, already encoded (as read from a recording).
    pub fn output_encoded(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        data: &[u8],
    ) -> Result<Vec<Published>, StageError> {
        let header = OutputHeader::at(t_ns, self.seq);
        self.seq += 1;
        self.driver.output(stream, &header, data)?;
        Ok(self.take())
    }

    /// A run event.
    pub fn run_event(
        &mut self,
        run_id: &str,
        kind: RunKind,
        t_ns: u64,
    ) -> Result<Vec<Published>, StageError> {
        self.driver.run_event(run_id, kind, t_ns, "harness")?;
        Ok(self.take())
    }

    /// Calls `stop`.
    pub fn stop(mut self) -> Result<Vec<Published>, StageError> {
        self.driver.stop()?;
        Ok(self.take())
    }

    pub fn stage(&self) -> &dyn Stage {
        self.driver.stage()
    }

    /// The driver (counters of rejected events, the run clock).
    pub fn driver(&self) -> &Driver {
        &self.driver
    }
}

/// The first ` ```toml ` block of a source file's `//!` docs, as TOML text: what a stage's
/// config test parses to check that its crate docs list the defaults.
pub fn doc_toml_block(src: &str) -> Option<String> {
    let fence = "//! ```toml\n";
    let start = src.find(fence)? + fence.len();
    let len = src[start..].find("//! ```\n")?;
    Some(
        src[start..start + len]
            .lines()
            .map(|l| format!("{}\n", l.trim_start_matches("//!").trim_start()))
            .collect(),
    )
}
