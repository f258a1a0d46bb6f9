//! Drives a [`Stage`] in a unit test: feed events, collect what it publishes — no bus, no
//! threads, no clock.
//!
//! ```
//! use piggyback_plugin::harness::Harness;
//! use piggyback_plugin::probe::ProbeStage;
//! use piggyback_proto::shm::ImuSample;
//! let mut h = Harness::new(Box::new(ProbeStage::new(None))).unwrap();
//! for seq in 0..3 {
//!     h.imu(ImuSample { t_ns: seq * 20_000_000, seq, ..Default::default() }).unwrap();
//! }
//! h.end_run("r1", 60_000_000).unwrap();
//! ```

use piggyback_proto::names::Stream;
use piggyback_proto::shm::{FrameHeader, ImuSample, OutputHeader};

use crate::stage::{Event, Outputs, Published, Stage, StageError};

pub struct Harness {
    stage: Box<dyn Stage>,
    out: Outputs,
    seq: u64,
}

impl Harness {
    /// Wraps `stage` and calls its `start`.
    pub fn new(mut stage: Box<dyn Stage>) -> Result<Self, StageError> {
        let mut out = Outputs::capture(&stage.outputs());
        stage.start(&mut out)?;
        Ok(Self { stage, out, seq: 0 })
    }

    fn take(&mut self) -> Vec<Published> {
        self.out.take_captured()
    }

    /// Feeds one IMU sample; returns what the stage published in response.
    pub fn imu(&mut self, s: ImuSample) -> Result<Vec<Published>, StageError> {
        self.stage.on_event(&Event::Imu(&s), &mut self.out)?;
        Ok(self.take())
    }

    /// Feeds one frame.
    pub fn frame(
        &mut self,
        header: FrameHeader,
        data: &[u8],
    ) -> Result<Vec<Published>, StageError> {
        self.stage.on_event(&Event::Frame { header: &header, data }, &mut self.out)?;
        Ok(self.take())
    }

    /// Feeds another stage's output message.
    pub fn output<M: prost::Message>(
        &mut self,
        stream: &'static Stream,
        t_ns: u64,
        msg: &M,
    ) -> Result<Vec<Published>, StageError> {
        let header = OutputHeader { t_ns, seq: self.seq };
        self.seq += 1;
        let data = msg.encode_to_vec();
        self.stage
            .on_event(&Event::Output { stream, header: &header, data: &data }, &mut self.out)?;
        Ok(self.take())
    }

    pub fn start_run(&mut self, run_id: &str, t_ns: u64) -> Result<Vec<Published>, StageError> {
        self.stage.on_event(&Event::RunStarted { run_id, t_ns }, &mut self.out)?;
        Ok(self.take())
    }

    /// Calls the end-of-run hook.
    pub fn end_run(&mut self, run_id: &str, t_ns: u64) -> Result<Vec<Published>, StageError> {
        self.stage.on_run_end(run_id, t_ns, &mut self.out)?;
        Ok(self.take())
    }

    /// Calls `stop`.
    pub fn stop(mut self) -> Result<Vec<Published>, StageError> {
        self.stage.stop(&mut self.out)?;
        Ok(self.take())
    }

    pub fn stage(&self) -> &dyn Stage {
        self.stage.as_ref()
    }
}

impl Published {
    /// Decodes the captured message.
    pub fn decode<M: prost::Message + Default>(&self) -> Result<M, prost::DecodeError> {
        M::decode(self.data.as_slice())
    }
}
