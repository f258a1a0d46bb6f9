//! Foxglove well-known mirrors of our messages, so a recording opens in Foxglove with a 3D view
//! and no plug-in. REP-103: planar poses lie in the z = 0 plane, yaw about +z.

use foxglove::messages::{
    CameraCalibration, Color, CompressedImage, FrameTransform, Pose, PoseInFrame, PosesInFrame,
    Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};

use piggyback_proto::geometry::yaw_quaternion_xyzw;
use piggyback_proto::pb;

fn stamp(t_ns: u64) -> Timestamp {
    Timestamp::new((t_ns / 1_000_000_000) as u32, (t_ns % 1_000_000_000) as u32)
}

fn yaw_quat(yaw: f64) -> Quaternion {
    let [x, y, z, w] = yaw_quaternion_xyzw(yaw);
    Quaternion { x, y, z, w }
}

/// `Pose2D` → `foxglove.PoseInFrame`.
pub fn pose_in_frame(p: &pb::Pose2D) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(stamp(p.t_ns)),
        frame_id: if p.frame_id.is_empty() { "world".into() } else { p.frame_id.clone() },
        pose: Some(Pose {
            position: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
            orientation: Some(yaw_quat(p.yaw)),
        }),
    }
}

/// `Pose2D` → `foxglove.FrameTransform` parent (`world`) → `child`.
pub fn frame_transform(p: &pb::Pose2D, child: &str) -> FrameTransform {
    FrameTransform {
        timestamp: Some(stamp(p.t_ns)),
        parent_frame_id: if p.frame_id.is_empty() { "world".into() } else { p.frame_id.clone() },
        child_frame_id: child.to_string(),
        translation: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
        rotation: Some(yaw_quat(p.yaw)),
    }
}

/// `Trajectory` → `foxglove.PosesInFrame` stamped `t_ns`, in its poses' frame (`odom` live,
/// `map` refined).
pub fn poses_in_frame(t: &pb::Trajectory, t_ns: u64) -> PosesInFrame {
    let frame = t.poses.first().map(|p| p.frame_id.as_str()).filter(|f| !f.is_empty());
    PosesInFrame {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame.unwrap_or(if t.refined { "map" } else { "odom" }).to_string(),
        poses: t
            .poses
            .iter()
            .map(|p| Pose {
                position: Some(Vector3 { x: p.x, y: p.y, z: 0.0 }),
                orientation: Some(yaw_quat(p.yaw)),
            })
            .collect(),
    }
}

/// The camera's frame id in the mirrors (its optical frame: x right, y down, z forward).
pub const CAMERA_FRAME: &str = "camera";

/// The Foxglove image format of an encoding (`jpeg` unless PNG).
pub fn image_format(e: pb::ImageEncoding) -> &'static str {
    match e {
        pb::ImageEncoding::Png => "png",
        _ => "jpeg",
    }
}

/// An encoded image → `foxglove.CompressedImage`.
pub fn compressed_image(
    t_ns: u64,
    frame_id: &str,
    format: &str,
    data: impl Into<prost::bytes::Bytes>,
) -> CompressedImage {
    CompressedImage {
        timestamp: Some(stamp(t_ns)),
        frame_id: frame_id.to_string(),
        data: data.into(),
        format: format.to_string(),
    }
}

/// `CameraInfo` → `foxglove.CameraCalibration` (pinhole, no distortion).
pub fn camera_calibration(ci: &pb::CameraInfo) -> CameraCalibration {
    CameraCalibration {
        timestamp: Some(stamp(ci.t_ns)),
        frame_id: CAMERA_FRAME.into(),
        width: ci.width,
        height: ci.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: vec![ci.fx, 0.0, ci.cx, 0.0, ci.fy, ci.cy, 0.0, 0.0, 1.0],
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![ci.fx, 0.0, ci.cx, 0.0, 0.0, ci.fy, ci.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    }
}

/// `ObjectMap` → `foxglove.SceneUpdate`: one entity per map (`map/<run_id>`, replacing the
/// run's previous map), a sphere per item (diameter its spread, at least 0.2 m) and its name
/// as a label above it, in the map's frame.
pub fn scene_update(m: &pb::ObjectMap, t_ns: u64) -> SceneUpdate {
    let frame_id = if m.frame_id.is_empty() { "map".to_string() } else { m.frame_id.clone() };
    let colour = Color { r: 0.9, g: 0.2, b: 0.2, a: 0.9 };
    let spheres = m.items.iter().map(|i| sphere(i.x, i.y, i.z, i.spread_m, colour)).collect();
    let texts = m
        .items
        .iter()
        .map(|i| label(i.x, i.y, i.z, format!("{} ({})", i.name, i.observations)))
        .collect();
    labelled_spheres(frame_id, format!("map/{}", m.run_id), t_ns, spheres, texts)
}

fn at(x: f64, y: f64, z: f64) -> Pose {
    Pose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
    }
}

/// An item's sphere: its diameter the spread's double, at least 0.2 m.
fn sphere(x: f64, y: f64, z: f64, spread_m: f64, color: Color) -> SpherePrimitive {
    let d = (2.0 * spread_m).max(0.2);
    SpherePrimitive {
        pose: Some(at(x, y, z)),
        size: Some(Vector3 { x: d, y: d, z: d }),
        color: Some(color),
    }
}

/// An item's label, above it.
fn label(x: f64, y: f64, z: f64, text: String) -> TextPrimitive {
    TextPrimitive {
        pose: Some(at(x, y, z + 0.25)),
        billboard: true,
        font_size: 14.0,
        scale_invariant: true,
        color: Some(Color { r: 1.0, g: 1.0, b: 1.0, a: 1.0 }),
        text,
    }
}

/// One entity of spheres and their labels, replacing the entity of that id.
fn labelled_spheres(
    frame_id: String,
    id: String,
    t_ns: u64,
    spheres: Vec<SpherePrimitive>,
    texts: Vec<TextPrimitive>,
) -> SceneUpdate {
    SceneUpdate {
        deletions: vec![],
        entities: vec![SceneEntity {
            timestamp: Some(stamp(t_ns)),
            frame_id,
            id,
            lifetime: None,
            frame_locked: false,
            metadata: vec![],
            arrows: vec![],
            cubes: vec![],
            spheres,
            cylinders: vec![],
            lines: vec![],
            triangles: vec![],
            texts,
            models: vec![],
        }],
    }
}

/// The colour of a store map item's status, 8-bit RGB — one palette for the Foxglove scene and
/// `piggyback eval`'s picture: confirmed dark grey, new blue, moved orange, missing red.
pub fn store_status_rgb(status: &str) -> [u8; 3] {
    match status {
        "new" => [40, 110, 220],
        "moved" => [240, 140, 20],
        "missing" => [210, 40, 40],
        _ => [70, 70, 80],
    }
}

fn status_colour(status: &str) -> Color {
    let [r, g, b] = store_status_rgb(status).map(|c| f64::from(c) / 255.0);
    Color { r, g, b, a: 0.9 }
}

/// `StoreMap` → `foxglove.SceneUpdate`: one entity per store (`store-map/<store>`, replacing
/// the one before), a sphere per item (diameter its spread, at least 0.2 m) coloured by its
/// status, and a label "name (status, N runs)" above it, in the store's frame.
pub fn store_scene_update(m: &pb::StoreMap, t_ns: u64) -> SceneUpdate {
    let frame_id = if m.frame_id.is_empty() { "map".to_string() } else { m.frame_id.clone() };
    let spheres = m
        .items
        .iter()
        .map(|i| sphere(i.x, i.y, 0.0, i.spread_m, status_colour(&i.status)))
        .collect();
    let texts = m
        .items
        .iter()
        .map(|i| {
            let unconfirmed = if i.tentative { ", unconfirmed" } else { "" };
            label(
                i.x,
                i.y,
                0.0,
                format!("{} ({}{unconfirmed}, {} runs)", i.name, i.status, i.runs_seen),
            )
        })
        .collect();
    labelled_spheres(frame_id, format!("store-map/{}", m.store), t_ns, spheres, texts)
}

/// Why an incoming `foxglove.CompressedImage` is not a frame we can use.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum ImageError {
    #[error("not a foxglove.CompressedImage: {0}")]
    Decode(String),
    #[error("image format {0:?}: only \"jpeg\" (or \"jpg\") and \"png\" are read")]
    Format(String),
    #[error("the {0} data has no readable size (a truncated or corrupt picture)")]
    Size(&'static str),
    #[error("no timestamp")]
    NoTime,
}

/// A `foxglove.CompressedImage` (protobuf bytes) → a frame: time ns, width, height, encoding,
/// the encoded picture. The size is read from the picture's own header.
pub fn frame_of_compressed_image(
    bytes: &[u8],
) -> Result<(u64, u32, u32, pb::ImageEncoding, Vec<u8>), ImageError> {
    use prost::Message;
    let img = CompressedImage::decode(bytes).map_err(|e| ImageError::Decode(e.to_string()))?;
    let t_ns = img.timestamp.map(|t| t.total_nanos()).ok_or(ImageError::NoTime)?;
    let (enc, size) = match img.format.to_ascii_lowercase().as_str() {
        "jpeg" | "jpg" => {
            (pb::ImageEncoding::Jpeg, jpeg_size(&img.data).ok_or(ImageError::Size("JPEG"))?)
        }
        "png" => (pb::ImageEncoding::Png, png_size(&img.data).ok_or(ImageError::Size("PNG"))?),
        other => return Err(ImageError::Format(other.to_string())),
    };
    Ok((t_ns, size.0, size.1, enc, img.data.to_vec()))
}

/// Width and height of a JPEG from its start-of-frame marker.
pub fn jpeg_size(d: &[u8]) -> Option<(u32, u32)> {
    if d.len() < 4 || d[0] != 0xFF || d[1] != 0xD8 {
        return None;
    }
    let mut i = 2;
    while i + 4 <= d.len() {
        if d[i] != 0xFF {
            return None;
        }
        let m = d[i + 1];
        if m == 0xFF {
            i += 1; // fill byte
            continue;
        }
        if m == 0xD8 || m == 0x01 || (0xD0..=0xD7).contains(&m) {
            i += 2;
            continue;
        }
        let len = u16::from_be_bytes([d[i + 2], d[i + 3]]) as usize;
        let is_sof = (0xC0..=0xCF).contains(&m) && !matches!(m, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            if i + 9 > d.len() {
                return None;
            }
            let h = u16::from_be_bytes([d[i + 5], d[i + 6]]) as u32;
            let w = u16::from_be_bytes([d[i + 7], d[i + 8]]) as u32;
            return (w > 0 && h > 0).then_some((w, h));
        }
        i += 2 + len;
    }
    None
}

/// Width and height of a PNG from its IHDR chunk.
pub fn png_size(d: &[u8]) -> Option<(u32, u32)> {
    if d.len() < 24 || &d[..8] != b"\x89PNG\r\n\x1a\n" || &d[12..16] != b"IHDR" {
        return None;
    }
    let w = u32::from_be_bytes(d[16..20].try_into().ok()?);
    let h = u32::from_be_bytes(d[20..24].try_into().ok()?);
    Some((w, h))
}

#[cfg(test)]
mod image_tests {
    use super::*;

    #[test]
    fn sizes_of_real_pictures() {
        let mut jpg = Vec::new();
        let img = image::RgbImage::from_pixel(37, 21, image::Rgb([10, 200, 30]));
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 70)
            .encode_image(&img)
            .unwrap();
        assert_eq!(jpeg_size(&jpg), Some((37, 21)));
        assert_eq!(jpeg_size(&jpg[..10]), None);
        assert_eq!(jpeg_size(b"not a jpeg"), None);
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert_eq!(png_size(&png), Some((37, 21)));
        let msg = compressed_image(1_500_000_123, "camera", "jpeg", jpg.clone());
        let bytes = prost::Message::encode_to_vec(&msg);
        let (t, w, h, enc, data) = frame_of_compressed_image(&bytes).unwrap();
        assert_eq!((t, w, h, enc), (1_500_000_123, 37, 21, pb::ImageEncoding::Jpeg));
        assert_eq!(data, jpg);
        let bad = compressed_image(1, "camera", "webp", jpg);
        assert!(matches!(
            frame_of_compressed_image(&prost::Message::encode_to_vec(&bad)),
            Err(ImageError::Format(_))
        ));
    }
}
