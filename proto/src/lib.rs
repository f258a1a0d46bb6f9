//! # piggyback-proto
//!
//! The one schema set of piggyback, used by the bus, the recorder and the fleet (MCAP
//! recordings in these schemas are `piggyback-recording`'s):
//!
//! * [`pb`] — the `piggyback.v1` protobuf messages (prost, compiled at build time by protox, no
//!   system `protoc`), and [`FILE_DESCRIPTOR_SET`], the schema every MCAP channel carries;
//! * [`shm`] — the fixed-size `#[repr(C)]` structs that travel over shared memory;
//! * [`names`] — every bus service, MCAP topic and zenoh key expression, named once;
//! * [`geometry`] — the shared planar math (rotations about z, angle wrapping, yaw quaternions,
//!   Umeyama alignment) and the timestamped planar [`geometry::Pose`];
//! * [`split`] — the train / val / test splits and the simulator's seed convention;
//! * [`time`] — decimal seconds to nanoseconds, exactly;
//! * [`tum`] — TUM trajectory files (evo's format), read and written to the nanosecond.
//!
//! ```
//! use piggyback_proto::pb;
//! use prost::Message;
//! let s = pb::ImuSample { t_ns: 1, seq: 0, acc: Some(pb::Vector3 { x: 0.0, y: 0.0, z: 9.81 }), gyr: None };
//! let back = pb::ImuSample::decode(s.encode_to_vec().as_slice()).unwrap();
//! assert_eq!(back, s);
//! ```

pub mod geometry;
pub mod names;
pub mod shm;
pub mod split;
pub mod time;
pub mod tum;

/// The `piggyback.v1` protobuf messages.
#[allow(clippy::all, missing_docs)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/piggyback.v1.rs"));
}

/// The encoded `google.protobuf.FileDescriptorSet` of all `piggyback.v1` schemas.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/piggyback_v1.fds"));

/// Version of the recorded format; written into every recording's `piggyback` metadata.
pub const RECORDING_FORMAT_VERSION: &str = "1";

/// Fully-qualified protobuf name of a message type, e.g. `piggyback.v1.ImuSample`.
pub fn full_name<M: prost::Name>() -> String {
    M::full_name()
}
