//! Sensor Logger (Kelvin Choi's phone app, iOS and Android): its HTTP push batches and its zip
//! export, decoded once for both.
//!
//! Followed: the app's documentation for version 1.63 (`PUSHING.md`, `UNITS.md`,
//! `CROSSPLATFORM.md` of `tszheichoi/awesome-sensor-logger`, August 2026), checked against
//! public parsers of the format. A push is a JSON body
//! `{"messageId": N, "sessionId": "…", "deviceId": "…", "payload": [{"name": "accelerometer",
//! "time": <UTC ns>, "values": {"x": …, "y": …, "z": …}}, …]}`; an export holds
//! `Accelerometer.csv`, `Gyroscope.csv`, … with header `time,seconds_elapsed,z,y,x` (UTC ns;
//! columns read by name) and camera pictures `Camera/<UTC ms>.jpg`.
//!
//! Which readings make the IMU (chosen at the first batch that has any, then kept, so the stream
//! never switches variant mid-run):
//!
//! * specific force: `accelerometeruncalibrated` (raw, gravity included) if sent, else
//!   `totalacceleration` (Android), else `accelerometer` (user acceleration) + `gravity`
//!   (interpolated to the accelerometer's times);
//! * angular rate: `gyroscopeuncalibrated` if sent (the odometry's orientation filter estimates
//!   the bias itself), else `gyroscope`.
//!
//! Units and axes: Android, or iOS with "Standardise Units & Frames" on: m/s², rad/s, axes as
//! Android's, gravity +z when the phone lies face up — our phone frame. iOS without it
//! (`platform = "ios"`): acceleration and gravity are negated, uncalibrated acceleration is in
//! g (× 9.80665). The gyroscope agrees on both.
//!
//! The two streams have their own timestamps and rates (100 Hz by default); each is
//! resampled onto the stages' grid and the two are joined per grid point
//! (`piggyback_sdk::input::SplitJoiner`). Readings of one stream older than its newest one
//! already taken are dropped and counted (`late`); a `messageId` seen again is a duplicate.

use std::collections::{HashSet, VecDeque};

use base64::Engine;
use piggyback_proto::pb;
use piggyback_proto::shm::{FrameHeader, ImuSample};
use piggyback_sdk::input::SplitJoiner;
use serde::Deserialize;

use crate::PhonePlatform;

/// Standard gravity, m/s² (Sensor Logger's `g`).
pub const G: f64 = 9.80665;

/// Why a push body or an export was refused.
#[derive(Debug, thiserror::Error)]
pub enum SensorLoggerError {
    #[error("not a Sensor Logger push (JSON with messageId and payload): {0}")]
    Json(#[from] serde_json::Error),
}

#[derive(Debug, Deserialize)]
struct Push {
    #[serde(rename = "messageId")]
    message_id: Option<u64>,
    #[serde(rename = "sessionId", default)]
    session_id: Option<String>,
    /// Each reading is decoded on its own (an unusable one is skipped and counted, never the
    /// batch around it).
    payload: Vec<serde_json::Value>,
}

/// One reading of an XYZ sensor or a camera picture.
#[derive(Debug, Clone, PartialEq)]
pub enum Reading {
    Xyz {
        name: String,
        t_ns: u64,
        v: [f64; 3],
    },
    Image {
        t_ns: u64,
        format: String,
        data: Vec<u8>,
    },
    /// Any other sensor (location, battery, …): ignored.
    Other,
    /// A reading of ours the decoder cannot use (no time, a missing axis, an image that is not
    /// base64): skipped and counted (`DecodeCounts::unusable`), the rest of the push goes on.
    Unusable {
        index: usize,
        name: String,
        why: String,
    },
}

impl Reading {
    /// The time of an IMU reading (`None` for pictures and other sensors).
    pub fn imu_time(&self) -> Option<u64> {
        match self {
            Reading::Xyz { t_ns, .. } => Some(*t_ns),
            _ => None,
        }
    }
}

/// A number the app may send as a JSON number or as a string of one ("1700000000000000000",
/// "9.81"; versions and platforms differ).
fn number(v: &serde_json::Value) -> Option<f64> {
    match v {
        serde_json::Value::Number(n) => n.as_f64(),
        serde_json::Value::String(s) => s.trim().parse().ok(),
        _ => None,
    }
}

/// The app's time field: an integer of UTC ns, as a number or a string.
fn time_ns(v: &serde_json::Value) -> Option<u64> {
    match v {
        serde_json::Value::Number(n) => {
            n.as_u64().or_else(|| n.as_f64().filter(|f| *f >= 0.0).map(|f| f as u64))
        }
        serde_json::Value::String(s) => s.trim().parse().ok(),
        _ => None,
    }
}

/// Who sent a push: its `messageId` within its `sessionId` (a recording on the phone).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PushId {
    pub message_id: Option<u64>,
    pub session_id: Option<String>,
}

/// The readings of one push body (in body order), and who sent it. Only a body that is not a
/// push at all (not JSON, no `payload` array) is an error; each reading is decoded on its own
/// and one the decoder cannot use is a [`Reading::Unusable`], naming it and why.
pub fn parse_push(body: &[u8]) -> Result<(PushId, Vec<Reading>), SensorLoggerError> {
    let push: Push = serde_json::from_slice(body)?;
    let id = PushId { message_id: push.message_id, session_id: push.session_id };
    let out = push.payload.iter().enumerate().map(|(index, r)| reading(index, r)).collect();
    Ok((id, out))
}

/// One reading of a push (see [`parse_push`]).
fn reading(index: usize, r: &serde_json::Value) -> Reading {
    let name = r.get("name").and_then(serde_json::Value::as_str).unwrap_or("").to_string();
    let bad = |why: &str| Reading::Unusable { index, name: name.clone(), why: why.to_string() };
    let lower = name.to_ascii_lowercase();
    if !is_imu(&lower) && lower != "camera" {
        return Reading::Other;
    }
    let Some(t_ns) = r
        .get("time")
        .and_then(time_ns)
        .filter(|t| *t <= piggyback_sdk::input::resample::MAX_TIME_NS)
    else {
        return bad("`time` is not a number of nanoseconds since 1970 (before 2096)");
    };
    let values = r.get("values").and_then(serde_json::Value::as_object);
    // a field inside `values`, or beside it in the reading (the documentation shows the first;
    // senders do both)
    let field = |k: &str| values.and_then(|v| v.get(k)).or_else(|| r.get(k));
    if is_imu(&lower) {
        let f = |k: &str| field(k).and_then(number).filter(|x| x.is_finite());
        let (Some(x), Some(y), Some(z)) = (f("x"), f("y"), f("z")) else {
            return bad("`values` lacks a numeric x, y or z");
        };
        return Reading::Xyz { name: lower, t_ns, v: [x, y, z] };
    }
    let Some(img) = field("image").and_then(serde_json::Value::as_str) else {
        return bad("`values.image` (base64) is missing");
    };
    let data = match base64::engine::general_purpose::STANDARD.decode(img.trim()) {
        Ok(d) => d,
        Err(e) => return bad(&format!("`values.image` is not base64: {e}")),
    };
    let format = field("imageFormat")
        .and_then(serde_json::Value::as_str)
        .unwrap_or("jpg")
        .to_ascii_lowercase();
    Reading::Image { t_ns, format, data }
}

/// The sensors that make the IMU (push reading names; the lowercase stems of an export's CSV
/// files).
pub const IMU_NAMES: [&str; 6] = [
    "accelerometeruncalibrated",
    "totalacceleration",
    "accelerometer",
    "gravity",
    "gyroscopeuncalibrated",
    "gyroscope",
];

fn is_imu(name: &str) -> bool {
    IMU_NAMES.contains(&name)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum AccFrom {
    Uncalibrated,
    Total,
    UserPlusGravity,
}

/// What a decoder counted.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DecodeCounts {
    pub messages: u64,
    pub duplicate_messages: u64,
    /// Readings older than their stream's newest: dropped.
    pub late: u64,
    /// Accelerometer readings with no gravity reading within 0.1 s (user + gravity variant).
    pub no_gravity: u64,
    pub frames: u64,
    /// Pictures in a format other than JPEG or PNG, or without a readable size.
    pub bad_frames: u64,
    /// Readings more than 10 s from their batch's others: dropped.
    pub outliers: u64,
    /// Readings of ours that could not be decoded ([`Reading::Unusable`]): skipped.
    pub unusable: u64,
    /// The phone's own rate, Hz: the median interval of its first specific-force readings
    /// (0 until 32 are in), before they are resampled onto the stages' grid.
    pub sender_rate_hz: f64,
}

/// The decoder of one phone's stream (module docs): readings in, joined IMU samples and
/// frames out.
pub struct Decoder {
    platform: PhonePlatform,
    acc_from: Option<AccFrom>,
    gyr_uncal: Option<bool>,
    joiner: SplitJoiner,
    last_acc: Option<u64>,
    last_gyr: Option<u64>,
    /// The first specific-force intervals, ns (for `sender_rate_hz`).
    acc_steps: Vec<u64>,
    /// Recent gravity readings, for the user + gravity variant.
    gravity: VecDeque<(u64, [f64; 3])>,
    seen: HashSet<u64>,
    seen_order: VecDeque<u64>,
    session: Option<String>,
    frame_seq: u64,
    pub counts: DecodeCounts,
}

/// Decoded output of a batch.
#[derive(Debug, Default)]
pub struct Decoded {
    pub imu: Vec<ImuSample>,
    pub frames: Vec<(FrameHeader, Vec<u8>)>,
}

impl Decoder {
    pub fn new(platform: PhonePlatform, imu_rate_hz: f64) -> Self {
        Self {
            platform,
            acc_from: None,
            gyr_uncal: None,
            joiner: SplitJoiner::new(imu_rate_hz, piggyback_sdk::input::DEFAULT_GAP_S),
            last_acc: None,
            last_gyr: None,
            acc_steps: Vec::new(),
            gravity: VecDeque::new(),
            seen: HashSet::new(),
            seen_order: VecDeque::new(),
            session: None,
            frame_seq: 0,
            counts: DecodeCounts::default(),
        }
    }

    /// Whether the push is new (a push seen again is dropped whole). Message ids count within
    /// a session (a recording on the phone): a new session starts them again.
    pub fn first_time(&mut self, push: &PushId) -> bool {
        self.counts.messages += 1;
        if push.session_id.is_some() && push.session_id != self.session {
            self.session = push.session_id.clone();
            self.seen.clear();
            self.seen_order.clear();
        }
        let Some(id) = push.message_id else { return true };
        if !self.seen.insert(id) {
            self.counts.duplicate_messages += 1;
            return false;
        }
        self.seen_order.push_back(id);
        if self.seen_order.len() > 1024
            && let Some(old) = self.seen_order.pop_front()
        {
            self.seen.remove(&old);
        }
        true
    }

    /// Decodes one push's readings (a reading more than 10 s from the push's others is
    /// dropped as a corrupt stamp).
    pub fn push(&mut self, readings: Vec<Reading>) -> Decoded {
        self.decode(readings, true)
    }

    /// Decodes a whole recording's readings (an export).
    pub fn readings(&mut self, readings: Vec<Reading>) -> Decoded {
        self.decode(readings, false)
    }

    fn decode(&mut self, readings: Vec<Reading>, one_push: bool) -> Decoded {
        let mut out = Decoded::default();
        let names: HashSet<&str> = readings
            .iter()
            .filter_map(|r| match r {
                Reading::Xyz { name, .. } => Some(name.as_str()),
                _ => None,
            })
            .collect();
        if self.acc_from.is_none() {
            self.acc_from = if names.contains("accelerometeruncalibrated") {
                Some(AccFrom::Uncalibrated)
            } else if names.contains("totalacceleration") {
                Some(AccFrom::Total)
            } else if names.contains("accelerometer") && names.contains("gravity") {
                Some(AccFrom::UserPlusGravity)
            } else {
                None
            };
            if let Some(a) = self.acc_from {
                tracing::info!(variant = ?a, "Sensor Logger: specific force from");
            }
        }
        if self.gyr_uncal.is_none() {
            self.gyr_uncal = if names.contains("gyroscopeuncalibrated") {
                Some(true)
            } else if names.contains("gyroscope") {
                Some(false)
            } else {
                None
            };
        }
        let mut acc: Vec<(u64, [f64; 3])> = Vec::new();
        let mut gyr: Vec<(u64, [f64; 3])> = Vec::new();
        let ios = self.platform == PhonePlatform::Ios;
        let neg = |v: [f64; 3]| if ios { v.map(|x| -x) } else { v };
        for r in readings {
            match r {
                Reading::Xyz { name, t_ns, v } => match (name.as_str(), self.acc_from) {
                    ("accelerometeruncalibrated", Some(AccFrom::Uncalibrated)) => {
                        acc.push((t_ns, if ios { neg(v).map(|x| x * G) } else { v }))
                    }
                    ("totalacceleration", Some(AccFrom::Total)) => acc.push((t_ns, neg(v))),
                    ("accelerometer", Some(AccFrom::UserPlusGravity)) => acc.push((t_ns, neg(v))),
                    ("gravity", Some(AccFrom::UserPlusGravity)) => {
                        let pos = self.gravity.partition_point(|g| g.0 < t_ns);
                        self.gravity.insert(pos, (t_ns, neg(v)));
                    }
                    ("gyroscopeuncalibrated", _) if self.gyr_uncal == Some(true) => {
                        gyr.push((t_ns, v))
                    }
                    ("gyroscope", _) if self.gyr_uncal == Some(false) => gyr.push((t_ns, v)),
                    _ => {}
                },
                Reading::Image { t_ns, format, data } => {
                    let size = match format.as_str() {
                        "jpg" | "jpeg" => piggyback_recording::mirror::jpeg_size(&data)
                            .map(|s| (s, pb::ImageEncoding::Jpeg)),
                        "png" => piggyback_recording::mirror::png_size(&data)
                            .map(|s| (s, pb::ImageEncoding::Png)),
                        _ => None,
                    };
                    let Some(((width, height), enc)) = size else {
                        self.counts.bad_frames += 1;
                        continue;
                    };
                    let header = FrameHeader {
                        t_ns,
                        seq: self.frame_seq,
                        width,
                        height,
                        encoding: enc as u32,
                        _reserved: 0,
                    };
                    self.frame_seq += 1;
                    self.counts.frames += 1;
                    out.frames.push((header, data));
                }
                Reading::Other => {}
                Reading::Unusable { index, name, why } => {
                    self.counts.unusable += 1;
                    // once per power of two: a sender that always sends one bad field does not
                    // flood the log
                    if self.counts.unusable.is_power_of_two() {
                        tracing::warn!(
                            unusable = self.counts.unusable,
                            "Sensor Logger: reading {index} ({name:?}) skipped: {why}"
                        );
                    }
                }
            }
        }
        acc.sort_by_key(|r| r.0);
        gyr.sort_by_key(|r| r.0);
        // a reading far from its batch's others has a corrupt stamp: it must not hold the
        // stream back (every later reading would look late)
        for v in [&mut acc, &mut gyr].into_iter().filter(|_| one_push) {
            if let Some(&(median, _)) = v.get(v.len() / 2) {
                let before = v.len();
                v.retain(|r| r.0.abs_diff(median) <= 10_000_000_000);
                self.counts.outliers += (before - v.len()) as u64;
            }
        }
        if self.acc_from == Some(AccFrom::UserPlusGravity) {
            acc = acc
                .into_iter()
                .filter_map(|(t, a)| match self.gravity_at(t) {
                    Some(g) => Some((t, [a[0] + g[0], a[1] + g[1], a[2] + g[2]])),
                    None => {
                        self.counts.no_gravity += 1;
                        None
                    }
                })
                .collect();
            // gravity older than a second is no longer needed
            if let Some(&(newest, _)) = self.gravity.back() {
                while self.gravity.len() > 2 && self.gravity[0].0 + 1_000_000_000 < newest {
                    self.gravity.pop_front();
                }
            }
        }
        // Both streams in time order onto the grid; the one a reading's time is earlier in
        // goes first, so the joiner's queues stay short.
        let (mut i, mut k) = (0, 0);
        let imu = &mut out.imu;
        while i < acc.len() || k < gyr.len() {
            let take_acc = k >= gyr.len() || (i < acc.len() && acc[i].0 <= gyr[k].0);
            if take_acc {
                let (t, v) = acc[i];
                i += 1;
                if self.last_acc.is_some_and(|l| t <= l) {
                    self.counts.late += 1;
                    continue;
                }
                if let Some(l) = self.last_acc
                    && self.counts.sender_rate_hz == 0.0
                {
                    self.acc_steps.push(t - l);
                    if self.acc_steps.len() >= 32 {
                        let mid = self.acc_steps.len() / 2;
                        let median = *self.acc_steps.select_nth_unstable(mid).1;
                        self.counts.sender_rate_hz = 1e9 / median as f64;
                    }
                }
                self.last_acc = Some(t);
                self.joiner.push_acc(t, v, &mut |s| imu.push(s));
            } else {
                let (t, v) = gyr[k];
                k += 1;
                if self.last_gyr.is_some_and(|l| t <= l) {
                    self.counts.late += 1;
                    continue;
                }
                self.last_gyr = Some(t);
                self.joiner.push_gyr(t, v, &mut |s| imu.push(s));
            }
        }
        out
    }

    /// The end of the stream: the joiner's tail.
    pub fn finish(&mut self) -> Vec<ImuSample> {
        let mut imu = Vec::new();
        self.joiner.finish(&mut |s| imu.push(s));
        imu
    }

    /// Gravity interpolated at `t`, from readings within 0.1 s.
    fn gravity_at(&self, t: u64) -> Option<[f64; 3]> {
        let pos = self.gravity.partition_point(|g| g.0 < t);
        let near = 100_000_000;
        let after = self.gravity.get(pos);
        let before = pos.checked_sub(1).and_then(|p| self.gravity.get(p));
        match (before, after) {
            (Some(a), Some(b)) if b.0 > a.0 && b.0 - a.0 <= 2 * near => {
                let f = (t - a.0) as f64 / (b.0 - a.0) as f64;
                Some(std::array::from_fn(|j| a.1[j] + f * (b.1[j] - a.1[j])))
            }
            (_, Some(b)) if b.0.abs_diff(t) <= near => Some(b.1),
            (Some(a), _) if a.0.abs_diff(t) <= near => Some(a.1),
            _ => None,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A push body as the app writes it (PUSHING.md's shape), readings of two streams whose
    /// timestamps differ.
    pub fn push_body(id: u64, t0_ns: u64, n: u64, acc_name: &str, gyr_name: &str) -> String {
        let mut payload = Vec::new();
        for k in 0..n {
            let t = t0_ns + k * 10_000_000;
            payload.push(format!(
                r#"{{"name":"{acc_name}","time":{t},"accuracy":3,"values":{{"z":9.81,"y":0.1,"x":-0.2}}}}"#
            ));
            payload.push(format!(
                r#"{{"name":"{gyr_name}","time":{},"values":{{"x":0.01,"y":-0.02,"z":0.5}}}}"#,
                t + 4_000_000
            ));
        }
        payload.push(r#"{"name":"battery","time":1,"values":{"batteryLevel":0.5}}"#.into());
        format!(
            r#"{{"messageId":{id},"sessionId":"s-1","deviceId":"d-1","payload":[{}]}}"#,
            payload.join(",")
        )
    }

    #[test]
    fn a_push_is_decoded_joined_and_deduplicated() {
        let mut d = Decoder::new(PhonePlatform::Android, 50.0);
        let t0 = 1_700_000_000_000_000_000;
        let mut imu = Vec::new();
        for id in 0..10 {
            let body =
                push_body(id, t0 + id * 200_000_000, 20, "accelerometeruncalibrated", "gyroscope");
            let (pid, readings) = parse_push(body.as_bytes()).unwrap();
            assert_eq!(pid.message_id, Some(id));
            if d.first_time(&pid) {
                imu.extend(d.push(readings).imu);
            }
            // the same push again
            let (pid, _) = parse_push(body.as_bytes()).unwrap();
            assert!(!d.first_time(&pid));
        }
        imu.extend(d.finish());
        assert_eq!(d.counts.duplicate_messages, 10);
        // a new recording on the phone counts its messages from 0 again: not duplicates
        let body = push_body(0, t0 + 3_000_000_000, 20, "accelerometeruncalibrated", "gyroscope")
            .replace("s-1", "s-2");
        let (pid, _) = parse_push(body.as_bytes()).unwrap();
        assert!(d.first_time(&pid));
        assert!((95..=101).contains(&imu.len()), "{}", imu.len());
        for s in &imu {
            assert_eq!(s.t_ns % 20_000_000, 0);
            assert!((s.acc[2] - 9.81).abs() < 1e-9 && (s.acc[0] + 0.2).abs() < 1e-9);
            assert!((s.gyr[2] - 0.5).abs() < 1e-9);
        }
    }

    #[test]
    fn ios_without_standardisation_is_turned_into_our_frame_and_units() {
        let mut d = Decoder::new(PhonePlatform::Ios, 50.0);
        let t0 = 1_700_000_000_000_000_000;
        // iOS raw: −1 g on z when face up
        let body = push_body(1, t0, 100, "accelerometeruncalibrated", "gyroscopeuncalibrated")
            .replace(r#""z":9.81,"y":0.1,"x":-0.2"#, r#""z":-1.0,"y":0.0,"x":0.0"#);
        let (_, r) = parse_push(body.as_bytes()).unwrap();
        let mut imu = d.readings(r).imu;
        imu.extend(d.finish());
        assert!(!imu.is_empty());
        for s in &imu {
            assert!((s.acc[2] - G).abs() < 1e-9, "{}", s.acc[2]);
        }
    }

    #[test]
    fn user_acceleration_plus_gravity() {
        let mut d = Decoder::new(PhonePlatform::Android, 50.0);
        let t0 = 1_700_000_000_000_000_000;
        let mut body = push_body(1, t0, 100, "accelerometer", "gyroscope")
            .replace(r#""z":9.81,"y":0.1,"x":-0.2"#, r#""z":0.5,"y":0.0,"x":0.0"#);
        let grav: Vec<String> = (0..100)
            .map(|k| {
                format!(
                    r#"{{"name":"gravity","time":{},"values":{{"x":0.0,"y":0.0,"z":9.8}}}}"#,
                    t0 + k * 10_000_000
                )
            })
            .collect();
        body = body.replace(r#""payload":["#, &format!(r#""payload":[{},"#, grav.join(",")));
        let (_, r) = parse_push(body.as_bytes()).unwrap();
        let mut imu = d.readings(r).imu;
        imu.extend(d.finish());
        assert!(imu.len() > 40);
        for s in &imu {
            assert!((s.acc[2] - 10.3).abs() < 1e-9, "{}", s.acc[2]);
        }
    }

    #[test]
    fn an_unusable_reading_is_skipped_and_named_the_push_goes_on() {
        let t = 1_700_000_000_000_000_000u64;
        let body = format!(
            r#"{{"messageId":1,"payload":[{{"name":"gyroscope","time":{t},"values":{{"x":1}}}},{{"name":"gyroscope","time":{t},"values":{{"x":1,"y":2,"z":3}}}},{{"name":"camera","time":5,"values":{{"image":"@@@"}}}},{{"name":"location","time":"soon"}}]}}"#
        );
        let (_, r) = parse_push(body.as_bytes()).unwrap();
        assert_eq!(r.len(), 4);
        match &r[0] {
            Reading::Unusable { index: 0, name, why } => {
                assert_eq!(name, "gyroscope");
                assert!(why.contains("x, y or z"), "{why}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(r[1], Reading::Xyz { name: "gyroscope".into(), t_ns: t, v: [1.0, 2.0, 3.0] });
        assert!(matches!(&r[2], Reading::Unusable { why, .. } if why.contains("base64")));
        assert_eq!(r[3], Reading::Other);
        let mut d = Decoder::new(PhonePlatform::Android, 50.0);
        d.push(r);
        assert_eq!(d.counts.unusable, 2);
        // only a body that is no push at all is refused
        assert!(parse_push(b"{not json").is_err());
        assert!(parse_push(br#"{"messageId":1}"#).is_err());
    }

    #[test]
    fn numbers_as_strings_and_an_image_beside_values_are_read() {
        let t = 1_700_000_000_000_000_000u64;
        let png = base64::engine::general_purpose::STANDARD.encode([1u8, 2, 3]);
        let body = format!(
            r#"{{"messageId":1,"payload":[{{"name":"accelerometerUncalibrated","time":"{t}","values":{{"x":"0.5","y":"-0.25","z":"9.81"}}}},{{"name":"camera","time":{t},"image":"{png}","imageFormat":"png","values":{{}}}}]}}"#
        );
        let (_, r) = parse_push(body.as_bytes()).unwrap();
        assert_eq!(
            r[0],
            Reading::Xyz {
                name: "accelerometeruncalibrated".into(),
                t_ns: t,
                v: [0.5, -0.25, 9.81]
            }
        );
        assert_eq!(r[1], Reading::Image { t_ns: t, format: "png".into(), data: vec![1, 2, 3] });
    }
}
