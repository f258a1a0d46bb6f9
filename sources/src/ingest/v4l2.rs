//! The V4L2 camera of the live source: an MJPEG camera on the robot's own board (a phone-less
//! build), read by the kernel's Video4Linux2 streaming interface (memory-mapped buffers).
//!
//! The camera is set to MJPEG at the configured size and rate. Four buffers are mapped, queued
//! and streamed; each dequeued buffer's picture is copied out and the buffer queued again. A
//! buffer's timestamp is the kernel's monotonic clock (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`),
//! moved onto the realtime clock by the offset between the two clocks read at the dequeue.
//!
//! Many USB cameras send MJPEG frames without Huffman tables: the decoder is to use the
//! standard ones (ITU-T T.81, Annex K.3). [`complete_mjpeg`] inserts them, so every frame on
//! the bus is a JPEG that any decoder reads. That is tested against the image crate's encoder,
//! which writes the same standard tables, on real pictures. The capture loop itself has not
//! been tried on a real device: this machine has none.

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::SyncSender;

use piggyback_proto::pb;
use piggyback_proto::shm::FrameHeader;

use super::{Arrival, TransportCounters};

/// The standard Huffman tables (T.81 K.3) as one DHT segment: luminance DC (class 0, id 0),
/// chrominance DC (0, 1), luminance AC (1, 0), chrominance AC (1, 1).
fn standard_dht() -> Vec<u8> {
    const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
    const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
    const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
    const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
    const AC_LUMA_VALUES: [u8; 162] = [
        0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61,
        0x07, 0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52,
        0xd1, 0xf0, 0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25,
        0x26, 0x27, 0x28, 0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45,
        0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64,
        0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83,
        0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99,
        0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6,
        0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3,
        0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8,
        0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ];
    const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
    const AC_CHROMA_VALUES: [u8; 162] = [
        0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61,
        0x71, 0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33,
        0x52, 0xf0, 0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18,
        0x19, 0x1a, 0x26, 0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44,
        0x45, 0x46, 0x47, 0x48, 0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63,
        0x64, 0x65, 0x66, 0x67, 0x68, 0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a,
        0x82, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97,
        0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4,
        0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca,
        0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7,
        0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8, 0xf9, 0xfa,
    ];
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &DC_LUMA_BITS, &DC_VALUES),
        (0x01, &DC_CHROMA_BITS, &DC_VALUES),
        (0x10, &AC_LUMA_BITS, &AC_LUMA_VALUES),
        (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALUES),
    ];
    let mut body = Vec::new();
    for (class_id, bits, values) in tables {
        body.push(class_id);
        body.extend_from_slice(bits);
        body.extend_from_slice(values);
    }
    let mut seg = vec![0xFF, 0xC4];
    seg.extend_from_slice(&((body.len() + 2) as u16).to_be_bytes());
    seg.extend_from_slice(&body);
    seg
}

/// An MJPEG frame as a complete JPEG: the standard Huffman tables inserted before the first
/// start-of-frame when the frame has none (frames that have tables are returned as they are).
/// `None` for data that is not a JPEG.
pub fn complete_mjpeg(frame: &[u8]) -> Option<Cow<'_, [u8]>> {
    if frame.len() < 4 || frame[0] != 0xFF || frame[1] != 0xD8 {
        return None;
    }
    let mut i = 2;
    let mut insert_at = None;
    while i + 4 <= frame.len() {
        if frame[i] != 0xFF {
            return None;
        }
        let m = frame[i + 1];
        if m == 0xFF {
            i += 1;
            continue;
        }
        if m == 0xC4 {
            return Some(Cow::Borrowed(frame));
        }
        let is_sof = (0xC0..=0xCF).contains(&m) && !matches!(m, 0xC4 | 0xC8 | 0xCC);
        if (is_sof || m == 0xDA) && insert_at.is_none() {
            insert_at = Some(i);
        }
        if m == 0xDA {
            break;
        }
        let len = u16::from_be_bytes([frame[i + 2], frame[i + 3]]) as usize;
        i += 2 + len;
    }
    let at = insert_at?;
    let dht = standard_dht();
    let mut out = Vec::with_capacity(frame.len() + dht.len());
    out.extend_from_slice(&frame[..at]);
    out.extend_from_slice(&dht);
    out.extend_from_slice(&frame[at..]);
    Some(Cow::Owned(out))
}

// The V4L2 ABI (linux/videodev2.h) on 64-bit Linux: the structures this loop uses and their
// ioctl numbers, _IOC(dir, 'V', nr, size).

const fn ioc(dir: u64, nr: u64, size: u64) -> u64 {
    (dir << 30) | (size << 16) | ((b'V' as u64) << 8) | nr
}
const W: u64 = 1;
const R: u64 = 2;

#[repr(C)]
struct Capability {
    driver: [u8; 16],
    card: [u8; 32],
    bus_info: [u8; 32],
    version: u32,
    capabilities: u32,
    device_caps: u32,
    reserved: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct PixFormat {
    width: u32,
    height: u32,
    pixelformat: u32,
    field: u32,
    bytesperline: u32,
    sizeimage: u32,
    colorspace: u32,
    private: u32,
    flags: u32,
    ycbcr_enc: u32,
    quantization: u32,
    xfer_func: u32,
}

#[repr(C)]
union FormatUnion {
    pix: PixFormat,
    raw: [u8; 200],
    // the kernel's union holds pointers (v4l2_window): 8-byte aligned
    _align: [u64; 25],
}

#[repr(C)]
struct Format {
    kind: u32,
    fmt: FormatUnion,
}

#[repr(C)]
struct RequestBuffers {
    count: u32,
    kind: u32,
    memory: u32,
    capabilities: u32,
    flags: u8,
    reserved: [u8; 3],
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Timecode {
    kind: u32,
    flags: u32,
    frames: u8,
    seconds: u8,
    minutes: u8,
    hours: u8,
    userbits: [u8; 4],
}

#[repr(C)]
#[derive(Clone, Copy)]
union BufferM {
    offset: u32,
    userptr: u64,
    fd: i32,
}

#[repr(C)]
#[derive(Clone, Copy)]
struct Buffer {
    index: u32,
    kind: u32,
    bytesused: u32,
    flags: u32,
    field: u32,
    timestamp: libc::timeval,
    timecode: Timecode,
    sequence: u32,
    memory: u32,
    m: BufferM,
    length: u32,
    reserved2: u32,
    request_fd: i32,
}

#[repr(C)]
struct Fract {
    numerator: u32,
    denominator: u32,
}

#[repr(C)]
struct CaptureParm {
    capability: u32,
    capturemode: u32,
    timeperframe: Fract,
    extendedmode: u32,
    readbuffers: u32,
    reserved: [u32; 4],
}

#[repr(C)]
union ParmUnion {
    capture: std::mem::ManuallyDrop<CaptureParm>,
    raw: [u8; 200],
}

#[repr(C)]
struct StreamParm {
    kind: u32,
    parm: ParmUnion,
}

const VIDIOC_QUERYCAP: u64 = ioc(R, 0, std::mem::size_of::<Capability>() as u64);
const VIDIOC_S_FMT: u64 = ioc(R | W, 5, std::mem::size_of::<Format>() as u64);
const VIDIOC_REQBUFS: u64 = ioc(R | W, 8, std::mem::size_of::<RequestBuffers>() as u64);
const VIDIOC_QUERYBUF: u64 = ioc(R | W, 9, std::mem::size_of::<Buffer>() as u64);
const VIDIOC_QBUF: u64 = ioc(R | W, 15, std::mem::size_of::<Buffer>() as u64);
const VIDIOC_DQBUF: u64 = ioc(R | W, 17, std::mem::size_of::<Buffer>() as u64);
const VIDIOC_STREAMON: u64 = ioc(W, 18, std::mem::size_of::<i32>() as u64);
const VIDIOC_S_PARM: u64 = ioc(R | W, 22, std::mem::size_of::<StreamParm>() as u64);

const BUF_TYPE_VIDEO_CAPTURE: u32 = 1;
const MEMORY_MMAP: u32 = 1;
const CAP_VIDEO_CAPTURE: u32 = 0x1;
const CAP_STREAMING: u32 = 0x0400_0000;
const FIELD_NONE: u32 = 1;
const PIX_FMT_MJPEG: u32 = u32::from_le_bytes(*b"MJPG");
const BUF_FLAG_TIMESTAMP_MONOTONIC: u32 = 0x2000;
const BUF_FLAG_TIMESTAMP_MASK: u32 = 0xe000;

/// The V4L2 camera's settings.
#[derive(Debug, Clone)]
pub struct CameraSettings {
    pub device: PathBuf,
    pub width: u32,
    pub height: u32,
    pub fps: u32,
}

fn ioctl<T>(fd: i32, request: u64, arg: &mut T, what: &str, dev: &Path) -> anyhow::Result<()> {
    // SAFETY: `arg` is a live, properly sized #[repr(C)] value of the structure `request` names.
    let rc = unsafe { libc::ioctl(fd, request as _, arg as *mut T) };
    if rc < 0 {
        anyhow::bail!("{}: {what}: {}", dev.display(), std::io::Error::last_os_error());
    }
    Ok(())
}

struct Mapped {
    ptr: *mut libc::c_void,
    len: usize,
}

// SAFETY: the mapping is owned by the capture thread only.
unsafe impl Send for Mapped {}

impl Drop for Mapped {
    fn drop(&mut self) {
        // SAFETY: unmapping what mmap returned, once.
        unsafe { libc::munmap(self.ptr, self.len) };
    }
}

/// The realtime − monotonic clock offset now, ns.
fn monotonic_to_realtime_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid timespec pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    let mono = ts.tv_sec * 1_000_000_000 + ts.tv_nsec;
    piggyback_sdk::wall_ns() as i64 - mono
}

/// Opens and starts the camera; its frames go to `tx` from a thread of their own, counted in
/// `counters` (those of the IMU transport it goes with). Returns what keeps it running.
pub fn start(
    cam: &CameraSettings,
    tx: SyncSender<Arrival>,
    counters: Arc<TransportCounters>,
) -> anyhow::Result<Box<dyn Send>> {
    use std::os::fd::AsRawFd;
    let dev = cam.device.clone();
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(&dev)
        .map_err(|e| anyhow::anyhow!("{}: cannot open the camera: {e}", dev.display()))?;
    let fd = file.as_raw_fd();
    // SAFETY: an all-zero C structure is a valid argument for these ioctls.
    let mut caps: Capability = unsafe { std::mem::zeroed() };
    ioctl(fd, VIDIOC_QUERYCAP, &mut caps, "VIDIOC_QUERYCAP (not a V4L2 device?)", &dev)?;
    let c = if caps.device_caps != 0 { caps.device_caps } else { caps.capabilities };
    if c & CAP_VIDEO_CAPTURE == 0 || c & CAP_STREAMING == 0 {
        anyhow::bail!("{}: not a streaming video capture device", dev.display());
    }
    // SAFETY: as above.
    let mut fmt: Format = unsafe { std::mem::zeroed() };
    fmt.kind = BUF_TYPE_VIDEO_CAPTURE;
    fmt.fmt.pix = PixFormat {
        width: cam.width,
        height: cam.height,
        pixelformat: PIX_FMT_MJPEG,
        field: FIELD_NONE,
        bytesperline: 0,
        sizeimage: 0,
        colorspace: 0,
        private: 0,
        flags: 0,
        ycbcr_enc: 0,
        quantization: 0,
        xfer_func: 0,
    };
    ioctl(fd, VIDIOC_S_FMT, &mut fmt, "VIDIOC_S_FMT (MJPEG)", &dev)?;
    // SAFETY: the kernel filled the pix member of the union it was given.
    let pix = unsafe { fmt.fmt.pix };
    if pix.pixelformat != PIX_FMT_MJPEG {
        anyhow::bail!("{}: the camera does not offer MJPEG", dev.display());
    }
    // SAFETY: as above.
    let mut parm: StreamParm = unsafe { std::mem::zeroed() };
    parm.kind = BUF_TYPE_VIDEO_CAPTURE;
    // SAFETY: writing the capture member of a zeroed union.
    unsafe {
        (*parm.parm.capture).timeperframe = Fract { numerator: 1, denominator: cam.fps.max(1) };
    }
    if let Err(e) = ioctl(fd, VIDIOC_S_PARM, &mut parm, "VIDIOC_S_PARM", &dev) {
        tracing::warn!("{e:#}; the camera keeps its own frame rate");
    }
    let mut req = RequestBuffers {
        count: 4,
        kind: BUF_TYPE_VIDEO_CAPTURE,
        memory: MEMORY_MMAP,
        capabilities: 0,
        flags: 0,
        reserved: [0; 3],
    };
    ioctl(fd, VIDIOC_REQBUFS, &mut req, "VIDIOC_REQBUFS", &dev)?;
    let mut maps = Vec::new();
    for index in 0..req.count {
        // SAFETY: as above.
        let mut b: Buffer = unsafe { std::mem::zeroed() };
        b.index = index;
        b.kind = BUF_TYPE_VIDEO_CAPTURE;
        b.memory = MEMORY_MMAP;
        ioctl(fd, VIDIOC_QUERYBUF, &mut b, "VIDIOC_QUERYBUF", &dev)?;
        // SAFETY: mapping the buffer the driver described (offset and length from QUERYBUF).
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                b.length as usize,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd,
                b.m.offset as libc::off_t,
            )
        };
        if ptr == libc::MAP_FAILED {
            anyhow::bail!("{}: mmap: {}", dev.display(), std::io::Error::last_os_error());
        }
        maps.push(Mapped { ptr, len: b.length as usize });
        ioctl(fd, VIDIOC_QBUF, &mut b, "VIDIOC_QBUF", &dev)?;
    }
    let mut on = BUF_TYPE_VIDEO_CAPTURE as i32;
    ioctl(fd, VIDIOC_STREAMON, &mut on, "VIDIOC_STREAMON", &dev)?;
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (counters, stop.clone());
    let (width, height) = (pix.width, pix.height);
    let thread = std::thread::Builder::new().name("ingest-v4l2".into()).spawn(move || {
        let _keep = (&file, &maps);
        let mut seq = 0u64;
        while !s.load(Ordering::Relaxed) {
            let mut pfd = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
            // SAFETY: one valid pollfd.
            let ready = unsafe { libc::poll(&mut pfd, 1, 200) };
            if ready <= 0 {
                continue;
            }
            // SAFETY: as above.
            let mut b: Buffer = unsafe { std::mem::zeroed() };
            b.kind = BUF_TYPE_VIDEO_CAPTURE;
            b.memory = MEMORY_MMAP;
            if let Err(e) = ioctl(fd, VIDIOC_DQBUF, &mut b, "VIDIOC_DQBUF", &dev) {
                c.reject(format!("{e:#}"));
                continue;
            }
            let recv_ns = piggyback_sdk::wall_ns();
            let m = &maps[b.index as usize];
            let n = (b.bytesused as usize).min(m.len);
            // SAFETY: the driver filled `bytesused` bytes of this mapped buffer, which is ours
            // until it is queued again below.
            let bytes = unsafe { std::slice::from_raw_parts(m.ptr as *const u8, n) };
            let t_ns = if b.flags & BUF_FLAG_TIMESTAMP_MASK == BUF_FLAG_TIMESTAMP_MONOTONIC {
                let mono =
                    b.timestamp.tv_sec as i64 * 1_000_000_000 + b.timestamp.tv_usec as i64 * 1000;
                (mono + monotonic_to_realtime_ns()).max(0) as u64
            } else {
                recv_ns
            };
            let frame = complete_mjpeg(bytes).map(|f| f.into_owned());
            let _ = ioctl(fd, VIDIOC_QBUF, &mut b, "VIDIOC_QBUF", &dev);
            let Some(data) = frame else {
                c.reject("a camera buffer that is not a JPEG");
                continue;
            };
            let header = FrameHeader {
                t_ns,
                seq,
                width,
                height,
                encoding: pb::ImageEncoding::Jpeg as u32,
                _reserved: 0,
            };
            seq += 1;
            if c.room_for_frame(data.len())
                && tx.send(Arrival::Frame { header, data, recv_ns }).is_err()
            {
                break;
            }
        }
    })?;
    tracing::info!(device = %cam.device.display(), width, height, fps = cam.fps, "V4L2 camera streaming");
    struct Guard(Arc<AtomicBool>, Option<std::thread::JoinHandle<()>>);
    impl Drop for Guard {
        fn drop(&mut self) {
            self.0.store(true, Ordering::Relaxed);
            if let Some(t) = self.1.take() {
                let _ = t.join();
            }
        }
    }
    Ok(Box::new(Guard(stop, Some(thread))))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([(x * 7 % 256) as u8, (y * 11 % 256) as u8, ((x + y) * 3 % 256) as u8])
        });
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 75)
            .encode_image(&img)
            .unwrap();
        out
    }

    /// The segments of a JPEG before its scan: (marker, whole segment).
    fn segments(d: &[u8]) -> Vec<(u8, Vec<u8>)> {
        let mut out = Vec::new();
        let mut i = 2;
        while i + 4 <= d.len() {
            let m = d[i + 1];
            let len = u16::from_be_bytes([d[i + 2], d[i + 3]]) as usize;
            out.push((m, d[i..i + 2 + len].to_vec()));
            if m == 0xDA {
                break;
            }
            i += 2 + len;
        }
        out
    }

    fn strip_dht(d: &[u8]) -> Vec<u8> {
        let mut out = d[..2].to_vec();
        let mut i = 2;
        loop {
            let m = d[i + 1];
            let len = u16::from_be_bytes([d[i + 2], d[i + 3]]) as usize;
            if m == 0xDA {
                out.extend_from_slice(&d[i..]);
                return out;
            }
            if m != 0xC4 {
                out.extend_from_slice(&d[i..i + 2 + len]);
            }
            i += 2 + len;
        }
    }

    /// The image crate's encoder writes the standard tables: ours are the same, table by table.
    #[test]
    fn the_standard_tables_are_those_an_independent_encoder_writes() {
        let theirs: Vec<u8> = segments(&jpeg(64, 48))
            .into_iter()
            .filter(|(m, _)| *m == 0xC4)
            .flat_map(|(_, s)| s[4..].to_vec())
            .collect();
        let ours = standard_dht()[4..].to_vec();
        let split = |mut b: &[u8]| {
            let mut tables = Vec::new();
            while !b.is_empty() {
                let n: usize = b[1..17].iter().map(|&x| x as usize).sum();
                tables.push(b[..17 + n].to_vec());
                b = &b[17 + n..];
            }
            tables.sort();
            tables
        };
        assert_eq!(split(&ours), split(&theirs));
    }

    #[test]
    fn a_frame_without_tables_decodes_as_the_picture_with_them() {
        let full = jpeg(80, 60);
        let bare = strip_dht(&full);
        assert!(bare.len() < full.len());
        assert!(image::load_from_memory(&bare).is_err(), "a bare MJPEG frame is not a JPEG");
        let fixed = complete_mjpeg(&bare).unwrap();
        let a = image::load_from_memory(&full).unwrap().to_rgb8();
        let b = image::load_from_memory(&fixed).unwrap().to_rgb8();
        assert_eq!(a, b);
        // a frame with tables is left as it is; not a JPEG at all is refused
        assert!(matches!(complete_mjpeg(&full), Some(Cow::Borrowed(_))));
        assert!(complete_mjpeg(b"\x00\x01not a jpeg").is_none());
    }

    #[test]
    fn the_abi_sizes_are_the_kernels() {
        // linux/videodev2.h on 64-bit Linux
        assert_eq!(std::mem::size_of::<Capability>(), 104);
        assert_eq!(std::mem::size_of::<Format>(), 208);
        assert_eq!(std::mem::size_of::<RequestBuffers>(), 20);
        assert_eq!(std::mem::size_of::<Buffer>(), 88);
        assert_eq!(std::mem::size_of::<StreamParm>(), 204);
        assert_eq!(VIDIOC_QUERYCAP, 0x8068_5600);
        assert_eq!(VIDIOC_S_FMT, 0xc0d0_5605);
        assert_eq!(VIDIOC_REQBUFS, 0xc014_5608);
        assert_eq!(VIDIOC_QUERYBUF, 0xc058_5609);
        assert_eq!(VIDIOC_QBUF, 0xc058_560f);
        assert_eq!(VIDIOC_DQBUF, 0xc058_5611);
        assert_eq!(VIDIOC_STREAMON, 0x4004_5612);
        assert_eq!(VIDIOC_S_PARM, 0xc0cc_5616);
    }
}
