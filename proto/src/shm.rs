//! Fixed-size shared-memory payloads of the bus.
//!
//! They are `#[repr(C)]`, hold no pointers and need no `Drop`, so iceoryx2 can hand them between
//! processes without serialisation. High-rate data (IMU, frames) travels as these structs; stage
//! outputs travel as protobuf bytes behind an [`OutputHeader`] (a few per second, and the
//! recorder and the fleet bridge forward them without decoding).

use iceoryx2::prelude::ZeroCopySend;

use crate::pb;

/// One raw IMU reading in the phone frame. SI units, nanosecond timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("piggyback.v1.shm.ImuSample")]
#[repr(C)]
pub struct ImuSample {
    /// Nanoseconds since the Unix epoch.
    pub t_ns: u64,
    /// Per-source sequence number, +1 per sample; a jump is a lost sample.
    pub seq: u64,
    /// Specific force, m/s², phone frame.
    pub acc: [f64; 3],
    /// Angular rate, rad/s, phone frame.
    pub gyr: [f64; 3],
}

impl ImuSample {
    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        self.acc.iter().chain(self.gyr.iter()).all(|v| v.is_finite())
    }
}

impl From<&ImuSample> for pb::ImuSample {
    fn from(s: &ImuSample) -> Self {
        let v = |a: [f64; 3]| pb::Vector3 { x: a[0], y: a[1], z: a[2] };
        pb::ImuSample { t_ns: s.t_ns, seq: s.seq, acc: Some(v(s.acc)), gyr: Some(v(s.gyr)) }
    }
}

impl From<&pb::ImuSample> for ImuSample {
    fn from(s: &pb::ImuSample) -> Self {
        let v = |a: &Option<pb::Vector3>| a.as_ref().map_or([f64::NAN; 3], |v| [v.x, v.y, v.z]);
        ImuSample { t_ns: s.t_ns, seq: s.seq, acc: v(&s.acc), gyr: v(&s.gyr) }
    }
}

/// Image encodings of [`FrameHeader::encoding`], the numbers of [`pb::ImageEncoding`].
pub const ENCODING_JPEG: u32 = pb::ImageEncoding::Jpeg as u32;

/// The user header in front of a camera frame's encoded bytes (a `[u8]` slice).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("piggyback.v1.shm.FrameHeader")]
#[repr(C)]
pub struct FrameHeader {
    pub t_ns: u64,
    pub seq: u64,
    pub width: u32,
    pub height: u32,
    /// A [`pb::ImageEncoding`] number.
    pub encoding: u32,
    pub _reserved: u32,
}

/// The user header in front of a stage output (protobuf bytes of the service's message type).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("piggyback.v1.shm.OutputHeader")]
#[repr(C)]
pub struct OutputHeader {
    pub t_ns: u64,
    pub seq: u64,
    /// The order key (`piggyback_sdk::schedule`): the publisher's clock when it published,
    /// never below an earlier message's of the same publisher. Hosts merge their inputs by it.
    pub key_ns: u64,
}

impl OutputHeader {
    /// A header whose order key is its time (a recorded message, a source's).
    pub fn at(t_ns: u64, seq: u64) -> Self {
        Self { t_ns, seq, key_ns: t_ns }
    }
}
