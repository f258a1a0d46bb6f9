//! The Linux IIO transport of the live source: an IMU on the robot's own board (a phone-less
//! build), read through the kernel's buffered IIO interface (`Documentation/iio` of the
//! kernel: `scan_elements/`, `buffer/`, the `/dev/iio:deviceN` character device).
//!
//! Each configured device is a folder `/sys/bus/iio/devices/iio:deviceN`. The daemon enables its
//! accelerometer (`in_accel_{x,y,z}`), gyroscope (`in_anglvel_{x,y,z}`) and `in_timestamp`
//! scan elements and its buffer, then reads records from `/dev/iio:deviceN`.
//!
//! * A record holds the enabled channels in `_index` order. Each channel is aligned to its own
//!   storage size, and the record is padded to its largest one.
//! * A channel's `_type` is `[be|le]:[s|u]BITS/STORAGE[XREPEAT]>>SHIFT`.
//! * A value is `(raw + offset) × scale`, with `in_accel_scale` in m/s² and `in_anglvel_scale`
//!   in rad/s per count, as IIO defines them.
//! * The timestamp channel is the kernel's clock (`current_timestamp_clock`, realtime by
//!   default), in ns.
//!
//! A device with both accelerometer and gyroscope gives whole samples. Two devices (one each)
//! are joined on the stages' grid as a phone's two streams are (`SplitJoiner`). Axes are the
//! device's own, as IIO reports them: give the board's mount in the odometry config as for a
//! phone.
//!
//! Tested on captured bytes with a sysfs tree made by the test (`tests` below). A real device
//! has not been tried here: this machine has none.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;
use std::sync::{Arc, Mutex};

use piggyback_proto::shm::ImuSample;
use piggyback_sdk::input::SplitJoiner;

use super::{Arrival, Transport, TransportCounters};

/// Why an IIO device cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum IioError {
    #[error("{path}: {why}")]
    Sysfs { path: PathBuf, why: String },
    #[error("{path}: cannot {action}: {source}")]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
}

/// What one channel is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Acc(usize),
    Gyr(usize),
    Timestamp,
    /// Another enabled scan element (a temperature): laid out, not read.
    Other,
}

/// The role of scan element `name`.
fn role(name: &str) -> Role {
    for (k, a) in AXES.iter().enumerate() {
        if name == format!("in_accel_{a}") {
            return Role::Acc(k);
        }
        if name == format!("in_anglvel_{a}") {
            return Role::Gyr(k);
        }
    }
    if name == "in_timestamp" { Role::Timestamp } else { Role::Other }
}

/// One enabled scan element.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    pub name: String,
    pub role: Role,
    pub index: u32,
    pub big_endian: bool,
    pub signed: bool,
    pub bits: u32,
    pub storage_bits: u32,
    pub shift: u32,
    pub scale: f64,
    pub offset: f64,
    /// Byte offset in the record.
    pub at: usize,
}

/// `[be|le]:[s|u]BITS/STORAGE[XREPEAT]>>SHIFT` → (big endian, signed, bits, storage bits, shift).
pub fn parse_type(s: &str) -> Option<(bool, bool, u32, u32, u32)> {
    let (endian, rest) = s.trim().split_once(':')?;
    let big = match endian {
        "be" => true,
        "le" => false,
        _ => return None,
    };
    let signed = match rest.chars().next()? {
        's' => true,
        'u' => false,
        _ => return None,
    };
    let (sizes, shift) = rest[1..].split_once(">>")?;
    let (bits, storage) = sizes.split_once('/')?;
    // a repeat count (`X2`) is not used by IMU channels
    let storage = storage.split('X').next()?;
    let (bits, storage, shift): (u32, u32, u32) =
        (bits.parse().ok()?, storage.parse().ok()?, shift.parse().ok()?);
    if bits == 0 || bits > storage || !matches!(storage, 8 | 16 | 32 | 64) {
        return None;
    }
    Some((big, signed, bits, storage, shift))
}

/// The record layout of a device's enabled scan elements.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanLayout {
    pub channels: Vec<Channel>,
    pub record_bytes: usize,
}

const AXES: [&str; 3] = ["x", "y", "z"];

fn read_attr(path: &Path) -> Result<String, IioError> {
    std::fs::read_to_string(path).map(|s| s.trim().to_string()).map_err(|source| IioError::Io {
        path: path.into(),
        action: "read",
        source,
    })
}

fn number(path: &Path) -> Result<f64, IioError> {
    let s = read_attr(path)?;
    s.parse::<f64>()
        .map_err(|_| IioError::Sysfs { path: path.into(), why: format!("{s:?} is not a number") })
}

impl ScanLayout {
    /// The layout of the enabled IMU channels of device folder `dev`.
    pub fn from_sysfs(dev: &Path) -> Result<Self, IioError> {
        let scan = dev.join("scan_elements");
        let mut channels = Vec::new();
        // every enabled element takes its place in the record, IMU or not
        let entries = std::fs::read_dir(&scan).map_err(|source| IioError::Io {
            path: scan.clone(),
            action: "list",
            source,
        })?;
        let mut enabled: Vec<String> = Vec::new();
        for e in entries.flatten() {
            let file = e.file_name().to_string_lossy().to_string();
            if let Some(name) = file.strip_suffix("_en")
                && read_attr(&e.path())? == "1"
            {
                enabled.push(name.to_string());
            }
        }
        enabled.sort();
        for name in enabled {
            let role = role(&name);
            let kind = match role {
                Role::Acc(_) => "in_accel",
                Role::Gyr(_) => "in_anglvel",
                _ => "",
            };
            let ty_path = scan.join(format!("{name}_type"));
            let ty = read_attr(&ty_path)?;
            let Some((big_endian, signed, bits, storage_bits, shift)) = parse_type(&ty) else {
                return Err(IioError::Sysfs {
                    path: ty_path,
                    why: format!("{ty:?} is not an IIO scan type such as le:s16/16>>0"),
                });
            };
            let index = number(&scan.join(format!("{name}_index")))? as u32;
            let attr = |suffix: &str, default: f64| -> Result<f64, IioError> {
                // per-channel attribute first, then the shared one
                for p in
                    [dev.join(format!("{name}_{suffix}")), dev.join(format!("{kind}_{suffix}"))]
                {
                    if !kind.is_empty() && p.exists() {
                        return number(&p);
                    }
                }
                Ok(default)
            };
            let (scale, offset) = (attr("scale", 1.0)?, attr("offset", 0.0)?);
            channels.push(Channel {
                name,
                role,
                index,
                big_endian,
                signed,
                bits,
                storage_bits,
                shift,
                scale,
                offset,
                at: 0,
            });
        }
        channels.sort_by_key(|c| c.index);
        let mut at = 0usize;
        let mut align = 1usize;
        for c in &mut channels {
            let n = (c.storage_bits / 8) as usize;
            at = at.div_ceil(n) * n;
            c.at = at;
            at += n;
            align = align.max(n);
        }
        let record_bytes = at.div_ceil(align) * align;
        let has = |f: &dyn Fn(Role) -> bool| channels.iter().filter(|c| f(c.role)).count();
        let (acc, gyr) = (has(&|r| matches!(r, Role::Acc(_))), has(&|r| matches!(r, Role::Gyr(_))));
        let ts = has(&|r| r == Role::Timestamp);
        if ts != 1 || !(acc == 3 || gyr == 3) || (acc != 0 && acc != 3) || (gyr != 0 && gyr != 3) {
            return Err(IioError::Sysfs {
                path: scan,
                why: format!(
                    "enabled: {acc} accelerometer and {gyr} gyroscope axes, {ts} timestamp; need x, y, z of one or both, and in_timestamp"
                ),
            });
        }
        Ok(Self { channels, record_bytes })
    }

    /// Whether the device gives accelerometer / gyroscope values.
    pub fn gives(&self) -> (bool, bool) {
        let acc = self.channels.iter().any(|c| matches!(c.role, Role::Acc(_)));
        let gyr = self.channels.iter().any(|c| matches!(c.role, Role::Gyr(_)));
        (acc, gyr)
    }

    /// One record → (timestamp ns, accelerometer, gyroscope) in SI units.
    pub fn decode(&self, rec: &[u8]) -> Option<(u64, [f64; 3], [f64; 3])> {
        if rec.len() < self.record_bytes {
            return None;
        }
        let (mut t, mut acc, mut gyr) = (0u64, [0.0; 3], [0.0; 3]);
        for c in &self.channels {
            let n = (c.storage_bits / 8) as usize;
            let b = &rec[c.at..c.at + n];
            let mut raw: u64 = 0;
            for k in 0..n {
                let byte = if c.big_endian { b[k] } else { b[n - 1 - k] };
                raw = (raw << 8) | u64::from(byte);
            }
            raw >>= c.shift;
            let mask = if c.bits == 64 { u64::MAX } else { (1u64 << c.bits) - 1 };
            raw &= mask;
            let v: i64 = if c.signed && c.bits < 64 && raw & (1 << (c.bits - 1)) != 0 {
                (raw | !mask) as i64
            } else {
                raw as i64
            };
            match c.role {
                Role::Other => {}
                Role::Timestamp => t = v.max(0) as u64,
                Role::Acc(k) => acc[k] = (v as f64 + c.offset) * c.scale,
                Role::Gyr(k) => gyr[k] = (v as f64 + c.offset) * c.scale,
            }
        }
        Some((t, acc, gyr))
    }
}

/// Enables the IMU scan elements and the buffer of device folder `dev`.
fn enable(dev: &Path) -> Result<(), IioError> {
    let write = |p: PathBuf, v: &str| {
        std::fs::write(&p, v).map_err(|source| IioError::Io {
            path: p,
            action: "write (run as a user allowed to, or enable it by a udev rule)",
            source,
        })
    };
    let scan = dev.join("scan_elements");
    let _ = write(dev.join("buffer/enable"), "0");
    // the IMU's elements on, every other element off (the record is then the IMU only)
    let entries = std::fs::read_dir(&scan).map_err(|source| IioError::Io {
        path: scan.clone(),
        action: "list",
        source,
    })?;
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().to_string();
        if let Some(name) = file.strip_suffix("_en") {
            write(e.path(), if role(name) == Role::Other { "0" } else { "1" })?;
        }
    }
    write(dev.join("buffer/enable"), "1")
}

/// Turns the readings of the configured devices into arrivals.
struct Joined {
    split: Option<SplitJoiner>,
}

/// Starts reading `devices` (sysfs folders; the character device is `/dev/<folder name>`).
pub fn start(
    devices: &[PathBuf],
    imu_rate_hz: f64,
    tx: SyncSender<Arrival>,
) -> anyhow::Result<Transport> {
    if devices.is_empty() || devices.len() > 2 {
        anyhow::bail!(
            "source.iio.devices: give one device with accelerometer and gyroscope, or two (one each)"
        );
    }
    let counters = Arc::new(TransportCounters::default());
    let stop = Arc::new(AtomicBool::new(false));
    let mut layouts = Vec::new();
    for d in devices {
        enable(d)?;
        layouts.push(ScanLayout::from_sysfs(d)?);
    }
    let whole = layouts.len() == 1 && layouts[0].gives() == (true, true);
    let pair = layouts.len() == 2
        && layouts.iter().any(|l| l.gives() == (true, false))
        && layouts.iter().any(|l| l.gives() == (false, true));
    if !(whole || pair) {
        anyhow::bail!(
            "source.iio.devices: the devices give no accelerometer and gyroscope between them"
        );
    }
    let joined = Arc::new(Mutex::new(Joined {
        split: (!whole).then(|| SplitJoiner::new(imu_rate_hz, piggyback_sdk::input::DEFAULT_GAP_S)),
    }));
    let mut threads = Vec::new();
    for (dev, layout) in devices.iter().zip(layouts) {
        let node = Path::new("/dev").join(dev.file_name().unwrap_or_default());
        let mut f = std::fs::File::open(&node).map_err(|e| {
            anyhow::anyhow!("{}: cannot open the IIO character device: {e}", node.display())
        })?;
        let (tx, c, s, j) = (tx.clone(), counters.clone(), stop.clone(), joined.clone());
        threads.push(std::thread::Builder::new().name("ingest-iio".into()).spawn(move || {
            let mut buf = vec![0u8; layout.record_bytes * 64];
            let mut seq = 0u64;
            while !s.load(Ordering::Relaxed) {
                let n = match f.read(&mut buf) {
                    Ok(0) => continue,
                    Ok(n) => n,
                    Err(e) => {
                        c.reject(format!("{}: read: {e}", node.display()));
                        std::thread::sleep(std::time::Duration::from_millis(100));
                        continue;
                    }
                };
                let recv_ns = piggyback_sdk::wall_ns();
                let mut samples = Vec::new();
                let mut g = match j.lock() {
                    Ok(g) => g,
                    Err(p) => p.into_inner(),
                };
                for rec in buf[..n].chunks_exact(layout.record_bytes) {
                    let Some((t, acc, gyr)) = layout.decode(rec) else { continue };
                    match g.split.as_mut() {
                        None => {
                            samples.push(ImuSample { t_ns: t, seq, acc, gyr });
                            seq += 1;
                        }
                        Some(sj) => {
                            let (a, y) = layout.gives();
                            if a {
                                sj.push_acc(t, acc, &mut |o| samples.push(o));
                            }
                            if y {
                                sj.push_gyr(t, gyr, &mut |o| samples.push(o));
                            }
                        }
                    }
                }
                drop(g);
                if !samples.is_empty()
                    && tx
                        .send(Arrival::Imu { batch: None, samples, recv_ns, newest_ns: None })
                        .is_err()
                {
                    break;
                }
            }
        })?);
    }
    tracing::info!(devices = ?devices, whole, "IIO ingest reading");
    struct Guard(Arc<AtomicBool>);
    impl Drop for Guard {
        fn drop(&mut self) {
            // the reading threads end at their next record (a blocking read is not interrupted)
            self.0.store(true, Ordering::Relaxed);
        }
    }
    Ok(Transport { counters, _guard: Box::new((Guard(stop), threads)) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_types() {
        assert_eq!(parse_type("le:s16/16>>0"), Some((false, true, 16, 16, 0)));
        assert_eq!(parse_type("be:u12/16>>4"), Some((true, false, 12, 16, 4)));
        assert_eq!(parse_type("le:s64/64>>0"), Some((false, true, 64, 64, 0)));
        assert_eq!(parse_type("le:s16/16X2>>0"), Some((false, true, 16, 16, 0)));
        assert_eq!(parse_type("xx:s16/16>>0"), None);
        assert_eq!(parse_type("le:s17/16>>0"), None);
        assert_eq!(parse_type("le:s16/24>>0"), None);
    }

    /// A BMI160-like device: 16-bit accelerometer and gyroscope, a 64-bit timestamp.
    fn fake_device(dir: &Path, big_gyro: bool) -> PathBuf {
        let dev = dir.join("iio:device0");
        let scan = dev.join("scan_elements");
        std::fs::create_dir_all(&scan).unwrap();
        std::fs::create_dir_all(dev.join("buffer")).unwrap();
        let mut idx = 0;
        for kind in ["in_anglvel", "in_accel"] {
            for a in AXES {
                let n = format!("{kind}_{a}");
                std::fs::write(scan.join(format!("{n}_en")), "1\n").unwrap();
                std::fs::write(scan.join(format!("{n}_index")), format!("{idx}\n")).unwrap();
                let ty =
                    if kind == "in_anglvel" && big_gyro { "be:s12/16>>4" } else { "le:s16/16>>0" };
                std::fs::write(scan.join(format!("{n}_type")), format!("{ty}\n")).unwrap();
                idx += 1;
            }
        }
        std::fs::write(scan.join("in_timestamp_en"), "1").unwrap();
        std::fs::write(scan.join("in_timestamp_index"), "6").unwrap();
        std::fs::write(scan.join("in_timestamp_type"), "le:s64/64>>0").unwrap();
        std::fs::write(dev.join("in_accel_scale"), "0.000598\n").unwrap();
        std::fs::write(dev.join("in_anglvel_scale"), "0.001065264\n").unwrap();
        std::fs::write(dev.join("in_accel_z_offset"), "2").unwrap();
        dev
    }

    #[test]
    fn a_captured_record_decodes_to_si_units() {
        let d = tempfile::tempdir().unwrap();
        let dev = fake_device(d.path(), false);
        let l = ScanLayout::from_sysfs(&dev).unwrap();
        // six 16-bit values, then the 8-byte-aligned timestamp at byte 16: 24-byte records
        assert_eq!(l.record_bytes, 24);
        assert_eq!(l.channels.last().unwrap().at, 16);
        let mut rec = Vec::new();
        for v in [-100i16, 200, 300, 0, 0, 16400] {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        rec.extend_from_slice(&[0; 4]);
        rec.extend_from_slice(&1_700_000_000_123_456_789i64.to_le_bytes());
        let (t, acc, gyr) = l.decode(&rec).unwrap();
        assert_eq!(t, 1_700_000_000_123_456_789);
        assert!((gyr[0] + 100.0 * 0.001065264).abs() < 1e-12);
        assert!((gyr[2] - 300.0 * 0.001065264).abs() < 1e-12);
        assert!((acc[2] - (16400.0 + 2.0) * 0.000598).abs() < 1e-12, "{}", acc[2]);
        assert!(l.decode(&rec[..20]).is_none());
    }

    #[test]
    fn another_enabled_element_takes_its_place_in_the_record() {
        let d = tempfile::tempdir().unwrap();
        let dev = fake_device(d.path(), false);
        // a temperature between the gyroscope and the accelerometer: index 3, 16 bits
        let scan = dev.join("scan_elements");
        for (n, i) in [("in_accel_x", 4), ("in_accel_y", 5), ("in_accel_z", 6), ("in_timestamp", 7)]
        {
            std::fs::write(scan.join(format!("{n}_index")), format!("{i}")).unwrap();
        }
        std::fs::write(scan.join("in_temp_en"), "1").unwrap();
        std::fs::write(scan.join("in_temp_index"), "3").unwrap();
        std::fs::write(scan.join("in_temp_type"), "le:s16/16>>0").unwrap();
        let l = ScanLayout::from_sysfs(&dev).unwrap();
        assert_eq!(l.record_bytes, 24);
        let mut rec = Vec::new();
        for v in [0i16, 0, 0, 999, 0, 0, 16400] {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        rec.extend_from_slice(&[0; 2]);
        rec.extend_from_slice(&5i64.to_le_bytes());
        let (t, acc, _) = l.decode(&rec).unwrap();
        assert_eq!(t, 5);
        assert!(
            (acc[2] - 16402.0 * 0.000598).abs() < 1e-12,
            "the temperature shifted the rest: {acc:?}"
        );
        // enabling for a run turns the temperature off
        enable(&dev).unwrap();
        assert_eq!(std::fs::read_to_string(scan.join("in_temp_en")).unwrap(), "0");
        assert_eq!(std::fs::read_to_string(dev.join("buffer/enable")).unwrap(), "1");
    }

    #[test]
    fn big_endian_shifted_values_sign_extend() {
        let d = tempfile::tempdir().unwrap();
        let dev = fake_device(d.path(), true);
        let l = ScanLayout::from_sysfs(&dev).unwrap();
        let mut rec = vec![0u8; 24];
        // −5 as a 12-bit value, shifted left by 4, big endian
        let v = ((-5i16 as u16) & 0x0FFF) << 4;
        rec[0..2].copy_from_slice(&v.to_be_bytes());
        let (_, _, gyr) = l.decode(&rec).unwrap();
        assert!((gyr[0] + 5.0 * 0.001065264).abs() < 1e-12, "{}", gyr[0]);
    }

    #[test]
    fn a_device_without_a_timestamp_is_refused_by_name() {
        let d = tempfile::tempdir().unwrap();
        let dev = fake_device(d.path(), false);
        std::fs::write(dev.join("scan_elements/in_timestamp_en"), "0").unwrap();
        let e = ScanLayout::from_sysfs(&dev).unwrap_err().to_string();
        assert!(e.contains("scan_elements") && e.contains("0 timestamp"), "{e}");
        std::fs::write(dev.join("scan_elements/in_timestamp_en"), "1").unwrap();
        std::fs::write(dev.join("scan_elements/in_accel_x_type"), "bogus").unwrap();
        let e = ScanLayout::from_sysfs(&dev).unwrap_err().to_string();
        assert!(e.contains("in_accel_x_type") && e.contains("bogus"), "{e}");
    }
}
