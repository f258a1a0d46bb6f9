//! The sources room: where the data comes in. A recording or CSV played onto the bus
//! ([`play`], whose `Feeder` every source feeds through: the bus, the health board, the
//! watermark; the run segmentation reads what it publishes, `piggyback_sdk::runs::live`), the live phone sources ([`ingest`]: zenoh, Sensor Logger's HTTP push, the
//! board's own IIO IMU and camera), the import of CSV logs into recordings ([`import`]), the
//! reference publisher of the zenoh ingest ([`stream`]), and the `[source]` settings they all
//! read ([`SourceSection`]). The daemon (`daemon/`) starts one of them; `piggyback import` and
//! `piggyback stream` run the other two.

pub mod import;
pub mod ingest;
pub mod play;
pub mod progress;
pub mod stream;

use std::path::PathBuf;
use std::time::Duration;

use piggyback_sdk::bus::millis;
use serde::{Deserialize, Serialize};

/// Playback speed: a factor of real time, or as fast as the consumers take it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    Factor(f64),
    Max,
}

impl Rate {
    /// The slowest factor of real time: a thousandth (an hour of recording in 41 days).
    pub const MIN: f64 = 1e-3;
    /// The fastest factor: past this, `max` is what is meant.
    pub const MAX: f64 = 1e6;
}

impl std::str::FromStr for Rate {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s.eq_ignore_ascii_case("max") {
            return Ok(Rate::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if (Rate::MIN..=Rate::MAX).contains(&f) => Ok(Rate::Factor(f)),
            _ => Err(format!(
                "rate {s:?} is neither a factor of real time from {} to {} nor \"max\"",
                Rate::MIN,
                Rate::MAX
            )),
        }
    }
}

impl Serialize for Rate {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Rate::Max => s.serialize_str("max"),
            Rate::Factor(f) => s.serialize_f64(*f),
        }
    }
}

impl<'de> Deserialize<'de> for Rate {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(f64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(f) => format!("{f}").parse().map_err(serde::de::Error::custom),
            Raw::S(s) => s.parse().map_err(serde::de::Error::custom),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceKind {
    /// Play an MCAP recording onto the bus.
    Mcap,
    /// A phone app streams over zenoh: `piggyback/<store>/<robot>/ingest/imu` (`ImuBatch`) and
    /// `…/ingest/camera` (`foxglove.CompressedImage`), on the fleet session (`docs/ingest.md`).
    Zenoh,
    /// Sensor Logger's HTTP push (`[source.http]`).
    Http,
    /// An IMU on the robot's own board, through Linux IIO buffers (`[source.iio]`).
    Iio,
    /// No source of our own: another process publishes on the bus.
    None,
}

/// Which clock a live source's samples keep ([`ingest`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// The sender's timestamps, unchanged (phones keep UTC by NTP).
    Sender,
    /// The sender's timestamps plus the offset locked at the first batch.
    Receiver,
}

/// Axis and unit convention of a Sensor Logger phone (its "Standardise Units & Frames"
/// setting makes an iPhone report as Android does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PhonePlatform {
    /// Android, or iOS with standardisation on: m/s², specific force (+z up when flat).
    Android,
    /// iOS without standardisation: acceleration negated; uncalibrated acceleration in g.
    Ios,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSection {
    /// Address the endpoint listens on (loopback by default; the phone's Wi-Fi address of the
    /// edge box in a store).
    pub listen: String,
    /// File holding this robot's bearer token (one line); the phone sends it as
    /// `Authorization: Bearer …` or, since Sensor Logger sets no headers, as `?token=…` in
    /// the push URL. Empty: no token is asked (loopback only).
    pub token_file: PathBuf,
    /// Largest request body accepted; larger ones are refused unread (413).
    pub max_body_bytes: u64,
    /// The phone's axis and unit convention.
    pub platform: PhonePlatform,
}

impl Default for HttpSection {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8090".into(),
            token_file: PathBuf::new(),
            max_body_bytes: 8 << 20,
            platform: PhonePlatform::Android,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceSection {
    pub kind: SourceKind,
    /// Recording to play (relative paths are relative to the working directory).
    pub path: PathBuf,
    pub rate: Rate,
    /// Live sources: which clock the samples keep.
    pub clock: ClockMode,
    /// Live sources: how long samples wait for late ones of earlier time (sender time).
    #[serde(with = "millis")]
    pub reorder: Duration,
    /// Live sources: the sender's times jumping by more than this (beyond the arrivals') is a
    /// step of its clock.
    #[serde(with = "millis")]
    pub clock_step: Duration,
    pub http: HttpSection,
    pub iio: IioSection,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IioSection {
    /// IIO device folders (`/sys/bus/iio/devices/iio:deviceN`): one with accelerometer and
    /// gyroscope, or two (one each).
    pub devices: Vec<PathBuf>,
    /// The board's V4L2 MJPEG camera (`/dev/video0`); empty: none.
    pub camera: PathBuf,
    /// Its picture size and rate.
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

impl Default for IioSection {
    fn default() -> Self {
        Self { devices: Vec::new(), camera: PathBuf::new(), width: 640, height: 480, fps: 10 }
    }
}

impl Default for SourceSection {
    fn default() -> Self {
        Self {
            kind: SourceKind::Mcap,
            path: PathBuf::from("data/demo.mcap"),
            rate: Rate::Factor(1.0),
            clock: ClockMode::Sender,
            reorder: Duration::from_millis(100),
            clock_step: Duration::from_millis(1000),
            http: HttpSection::default(),
            iio: IioSection::default(),
        }
    }
}
