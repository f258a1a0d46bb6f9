//! Camera geometry: pinhole intrinsics, back-projection, the robot's and camera's poses, and the
//! depth of a detection box.
//!
//! Frames (ROS REP-103/105): `map` is the world frame, z up; `base_link` is the robot, x forward,
//! y left, z up, on the floor; the camera *optical* frame has x right, y down and z forward
//! (along the optical axis). Depth is the optical z of the surface seen by a pixel, in metres;
//! 0 or a non-finite value means no return.
//!
//! Pixel coordinates follow ROS/OpenCV: the centre of pixel (column i, row j) is at (u, v) =
//! (i, j), so pixel i covers u ∈ [i − 0.5, i + 0.5). A pixel *edge* index k (as in a detection
//! box's `x_min`/`x_max`) is the line u = k − 0.5.

use std::ops::Range;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use piggyback_proto::pb;

/// What is wrong with camera intrinsics or a depth map, and how to fix it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeometryError {
    /// A field of [`Intrinsics`] is out of range.
    #[error("camera intrinsics: `{field}` is {value}; {fix}")]
    Intrinsics {
        /// The offending field (`width`, `height`, `fx`, `fy`, `cx` or `cy`).
        field: &'static str,
        /// Its value, as written.
        value: String,
        /// What a valid value looks like.
        fix: &'static str,
    },
    /// A depth map's data does not hold one value per pixel.
    #[error(
        "depth map: `data` has {found} values, expected {expected} (`width` {width} × `height` \
         {height}); send one f32 depth in metres per pixel, row-major, or fix the size in the \
         depth intrinsics"
    )]
    DepthLength {
        /// The depth map's width, pixels.
        width: u32,
        /// The depth map's height, pixels.
        height: u32,
        /// `width × height`.
        expected: usize,
        /// The length of `data`.
        found: usize,
    },
}

/// Pinhole camera intrinsics of an image (no distortion), in pixels.
///
/// A point (x, y, z) in the camera optical frame (metres, z > 0) projects to
/// u = fx·x/z + cx, v = fy·y/z + cy, with the ROS/OpenCV pixel-centre convention (pixel (i, j)'s
/// centre at u = i, v = j).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Horizontal focal length, pixels.
    pub fx: f64,
    /// Vertical focal length, pixels.
    pub fy: f64,
    /// Principal point, horizontal, pixels (`(width − 1) / 2` for a centred optical axis).
    pub cx: f64,
    /// Principal point, vertical, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// Checks that the size is nonzero, the focal lengths are finite and positive and the
    /// principal point is finite; the error names the first bad field.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let bad = |field, value: String, fix| Err(GeometryError::Intrinsics { field, value, fix });
        if self.width == 0 {
            return bad("width", "0".into(), "give the image width in pixels (at least 1)");
        }
        if self.height == 0 {
            return bad("height", "0".into(), "give the image height in pixels (at least 1)");
        }
        if !(self.fx.is_finite() && self.fx > 0.0) {
            return bad(
                "fx",
                self.fx.to_string(),
                "give the horizontal focal length in pixels, finite and > 0",
            );
        }
        if !(self.fy.is_finite() && self.fy > 0.0) {
            return bad(
                "fy",
                self.fy.to_string(),
                "give the vertical focal length in pixels, finite and > 0",
            );
        }
        if !self.cx.is_finite() {
            return bad("cx", self.cx.to_string(), "give the principal point's u in pixels");
        }
        if !self.cy.is_finite() {
            return bad("cy", self.cy.to_string(), "give the principal point's v in pixels");
        }
        Ok(())
    }

    /// The point in the camera optical frame (metres) seen at pixel coordinates (u, v) (pixels,
    /// pixel (i, j)'s centre at (i, j)) with depth `z` (optical z, metres):
    /// x = (u − cx)·z / fx, y = (v − cy)·z / fy.
    pub fn back_project(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        Point3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }

    /// The pixel coordinates (u, v) of a point in the camera optical frame (metres), or `None`
    /// when it is not in front of the camera (z not finite and positive). The result may lie
    /// outside the image.
    pub fn project(&self, p: &Point3<f64>) -> Option<(f64, f64)> {
        (p.z.is_finite() && p.z > 0.0)
            .then(|| (self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// These intrinsics for an image of `width × height` pixels covering the same field of view
    /// (a depth map of another resolution): with sx = width / self.width and
    /// sy = height / self.height, fx' = fx·sx, cx' = (cx + 0.5)·sx − 0.5, and the same for y, so a
    /// pixel edge at u = k − 0.5 maps to u' = k·sx − 0.5. `self` must have a nonzero size.
    pub fn scaled(&self, width: u32, height: u32) -> Intrinsics {
        let sx = f64::from(width) / f64::from(self.width);
        let sy = f64::from(height) / f64::from(self.height);
        Intrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: (self.cx + 0.5) * sx - 0.5,
            cy: (self.cy + 0.5) * sy - 0.5,
        }
    }
}

/// The pose of `base_link` in `map` for a planar robot pose: position (x, y) in metres on the
/// floor (z = 0) and heading `yaw` in radians about `map`'s z axis (0 = facing map +x,
/// counter-clockwise positive).
pub fn base_in_map(x: f64, y: f64, yaw: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x, y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

/// The pose of a camera's optical frame in `base_link`: the camera at (x, y, z) metres in
/// `base_link`, turned by `yaw` radians about base z (positive: looking left) and then tilted
/// by `pitch` radians about the turned y axis (positive: looking down, REP-103). With
/// yaw = pitch = 0 the camera looks forward: optical z = base x, optical x = −base y,
/// optical y = −base z.
pub fn optical_in_base(x: f64, y: f64, z: f64, yaw: f64, pitch: f64) -> Isometry3<f64> {
    // Columns: the optical axes written in base_link.
    let forward = Rotation3::from_matrix_unchecked(Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    ));
    let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch)
        * UnitQuaternion::from_rotation_matrix(&forward);
    Isometry3::from_parts(Translation3::new(x, y, z), turn)
}

/// The pose `base_link ← optical` of a translation (m) and a quaternion `[x, y, z, w]`.
pub fn extrinsic(t: [f64; 3], q_xyzw: [f64; 4]) -> Isometry3<f64> {
    let [x, y, z, w] = q_xyzw;
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
    )
}

/// The camera's calibration as a `CameraInfo`: the frames' intrinsics and, when known, the
/// optical frame in `base_link`.
pub fn camera_info(
    t_ns: u64,
    i: &Intrinsics,
    base_optical: Option<&Isometry3<f64>>,
) -> pb::CameraInfo {
    let (t, q) = base_optical.map_or((None, None), |e| {
        let (t, q) = (e.translation.vector, e.rotation);
        (
            Some(pb::Vector3 { x: t.x, y: t.y, z: t.z }),
            Some(pb::Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
        )
    });
    pb::CameraInfo {
        t_ns,
        width: i.width,
        height: i.height,
        fx: i.fx,
        fy: i.fy,
        cx: i.cx,
        cy: i.cy,
        base_t_optical: t,
        base_q_optical: q,
    }
}

/// A `CameraInfo`'s intrinsics and (when it carries one) extrinsic.
pub fn from_camera_info(ci: &pb::CameraInfo) -> (Intrinsics, Option<Isometry3<f64>>) {
    let i = Intrinsics {
        width: ci.width,
        height: ci.height,
        fx: ci.fx,
        fy: ci.fy,
        cx: ci.cx,
        cy: ci.cy,
    };
    let e = match (&ci.base_t_optical, &ci.base_q_optical) {
        (Some(t), Some(q)) => Some(extrinsic([t.x, t.y, t.z], [q.x, q.y, q.z, q.w])),
        _ => None,
    };
    (i, e)
}

/// The depth of a detection box: the median valid depth in its central part, and its centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxDepth {
    /// Median depth (optical z) of the valid depth pixels in the box's centre, metres.
    pub z_m: f64,
    /// The box centre's u, in the *frame's* pixels (pixel-centre convention).
    pub u: f64,
    /// The box centre's v, in the frame's pixels.
    pub v: f64,
    /// How many valid depth pixels the median is taken over.
    pub valid: usize,
}

/// A metric depth map: optical z in metres per pixel, row-major (`data[j · width + i]` is
/// column i, row j), 0 or non-finite where there is no return.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// The depth map's own intrinsics (its size may differ from the colour frame's; see
    /// [`Intrinsics::scaled`]).
    pub intrinsics: Intrinsics,
    /// Depths, metres, row-major, `width × height` values.
    pub data: Vec<f32>,
}

impl DepthMap {
    /// A depth map, after checking the intrinsics and that `data` has `width × height` values.
    pub fn new(intrinsics: Intrinsics, data: Vec<f32>) -> Result<Self, GeometryError> {
        intrinsics.validate()?;
        let expected = intrinsics.width as usize * intrinsics.height as usize;
        if data.len() != expected {
            return Err(GeometryError::DepthLength {
                width: intrinsics.width,
                height: intrinsics.height,
                expected,
                found: data.len(),
            });
        }
        Ok(Self { intrinsics, data })
    }

    /// The depth at column `i`, row `j` in metres, if that pixel is in the map and has a return
    /// (finite and > 0).
    pub fn at(&self, i: u32, j: u32) -> Option<f32> {
        if i >= self.intrinsics.width || j >= self.intrinsics.height {
            return None;
        }
        let k = j as usize * self.intrinsics.width as usize + i as usize;
        self.data.get(k).copied().filter(|z| z.is_finite() && *z > 0.0)
    }

    /// The depth of a detection box given in the colour *frame's* pixels.
    ///
    /// The box is half-open in pixel indices: it covers columns `x_min..x_max` and rows
    /// `y_min..y_max` of the frame (clamped to the frame), i.e. the area between pixel edges
    /// `x_min` and `x_max`. The depth map may have another resolution with the same field of
    /// view; the box's edges are scaled by the resolution ratio. The box is shrunk to its
    /// middle 50 % in each axis (at least the one depth pixel under its centre), and the median
    /// of the valid depths there is returned — the median, so that background seen between
    /// products does not pull the depth. The centre (u, v) is in frame pixels, for
    /// `frame.back_project(u, v, z_m)`. `None` for an empty box, a frame of size 0, or no valid
    /// depth in the box's centre.
    pub fn box_depth(
        &self,
        frame: &Intrinsics,
        x_min: u32,
        y_min: u32,
        x_max: u32,
        y_max: u32,
    ) -> Option<BoxDepth> {
        if frame.width == 0 || frame.height == 0 {
            return None;
        }
        let (x_max, y_max) = (x_max.min(frame.width), y_max.min(frame.height));
        if x_min >= x_max || y_min >= y_max {
            return None;
        }
        let sx = f64::from(self.intrinsics.width) / f64::from(frame.width);
        let sy = f64::from(self.intrinsics.height) / f64::from(frame.height);
        let cols =
            central_pixels(f64::from(x_min) * sx, f64::from(x_max) * sx, self.intrinsics.width);
        let rows =
            central_pixels(f64::from(y_min) * sy, f64::from(y_max) * sy, self.intrinsics.height);
        let mut depths: Vec<f32> = Vec::with_capacity(cols.len() * rows.len());
        for j in rows {
            depths.extend(cols.clone().filter_map(|i| self.at(i, j)));
        }
        let z_m = median(&mut depths)?;
        Some(BoxDepth {
            z_m,
            u: (f64::from(x_min) + f64::from(x_max)) / 2.0 - 0.5,
            v: (f64::from(y_min) + f64::from(y_max)) / 2.0 - 0.5,
            valid: depths.len(),
        })
    }

    /// The valid pixels of every `stride`-th column and row (starting at 0; a stride of 0 counts
    /// as 1), back-projected with the depth map's intrinsics: points in the camera optical
    /// frame, metres.
    pub fn image_points(&self, stride: u32) -> Vec<Point3<f64>> {
        let step = stride.max(1) as usize;
        let mut points = Vec::new();
        for j in (0..self.intrinsics.height).step_by(step) {
            for i in (0..self.intrinsics.width).step_by(step) {
                if let Some(z) = self.at(i, j) {
                    points.push(self.intrinsics.back_project(
                        f64::from(i),
                        f64::from(j),
                        f64::from(z),
                    ));
                }
            }
        }
        points
    }
}

/// The pixels (of `n`) whose centres lie in the middle half of the span between pixel edges
/// `lo` and `hi` (edge k is the left edge of pixel k), or the pixel under the span's centre
/// when none does.
fn central_pixels(lo: f64, hi: f64, n: u32) -> Range<u32> {
    let centre = 0.5 * (lo + hi);
    let half = 0.25 * (hi - lo);
    let clamp = |x: f64| x.clamp(0.0, f64::from(n)) as u32;
    // Pixel i's centre is at edge coordinate i + 0.5: keep centre − half ≤ i + 0.5 < centre + half.
    let first = clamp((centre - half - 0.5).ceil());
    let end = clamp((centre + half - 0.5).ceil());
    if first < end {
        return first..end;
    }
    let k = clamp(centre.floor()).min(n.saturating_sub(1));
    k..(k + 1).min(n)
}

/// The median (mean of the middle two for an even count), or `None` for no values.
fn median(values: &mut [f32]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f32::total_cmp);
    let mid = values.len() / 2;
    let upper = f64::from(values[mid]);
    if values.len() % 2 == 1 {
        Some(upper)
    } else {
        Some(0.5 * (f64::from(values[mid - 1]) + upper))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME: Intrinsics =
        Intrinsics { width: 640, height: 480, fx: 500.0, fy: 510.0, cx: 319.5, cy: 239.5 };

    fn close(a: &Point3<f64>, b: &Point3<f64>, tol: f64) -> bool {
        (a - b).norm() < tol
    }

    #[test]
    fn validate_names_the_field() {
        assert_eq!(FRAME.validate(), Ok(()));
        let cases = [
            (Intrinsics { width: 0, ..FRAME }, "width"),
            (Intrinsics { height: 0, ..FRAME }, "height"),
            (Intrinsics { fx: 0.0, ..FRAME }, "fx"),
            (Intrinsics { fx: f64::NAN, ..FRAME }, "fx"),
            (Intrinsics { fy: -3.0, ..FRAME }, "fy"),
            (Intrinsics { cx: f64::INFINITY, ..FRAME }, "cx"),
            (Intrinsics { cy: f64::NAN, ..FRAME }, "cy"),
        ];
        for (k, want) in cases {
            let err = k.validate().unwrap_err();
            assert!(matches!(err, GeometryError::Intrinsics { field, .. } if field == want));
            assert!(err.to_string().contains(&format!("`{want}`")), "{err}");
        }
    }

    #[test]
    fn back_project_inverts_project() {
        let p = Point3::new(0.3, -0.2, 1.7);
        let (u, v) = FRAME.project(&p).unwrap();
        assert!(close(&FRAME.back_project(u, v, p.z), &p, 1e-12));
        // The principal point looks straight down the optical axis.
        assert!(close(&FRAME.back_project(319.5, 239.5, 2.0), &Point3::new(0.0, 0.0, 2.0), 1e-15));
        assert_eq!(FRAME.project(&Point3::new(0.0, 0.0, -1.0)), None);
        assert_eq!(FRAME.project(&Point3::new(0.0, 0.0, 0.0)), None);
    }

    /// A point at a known place in `map`, seen by a forward camera on a robot at a known pose:
    /// projected by hand, back-projected and moved into `map` again.
    #[test]
    fn closed_form_back_projection_through_the_extrinsics() {
        // Robot at (1, 2) facing map +y: base x = map +y, base y = map −x.
        let map_t_base = base_in_map(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        // Forward-looking camera 0.1 m ahead of the base origin, 0.3 m up.
        let base_t_optical = optical_in_base(0.1, 0.0, 0.3, 0.0, 0.0);
        let truth = Point3::new(1.5, 4.0, 0.5);
        // By hand: in base_link, (4.0 − 2.0, −(1.5 − 1.0), 0.5) = (2.0, −0.5, 0.5); relative to
        // the camera (1.9, −0.5, 0.2); optical (x, y, z) = (−y, −z, x) = (0.5, −0.2, 1.9).
        let (x, y, z) = (0.5, -0.2, 1.9);
        let u = FRAME.fx * x / z + FRAME.cx;
        let v = FRAME.fy * y / z + FRAME.cy;
        let optical = FRAME.back_project(u, v, z);
        assert!(close(&optical, &Point3::new(x, y, z), 1e-12));
        let back = map_t_base * base_t_optical * optical;
        assert!(close(&back, &truth, 1e-9), "{back} vs {truth}");
        // And the extrinsic's inverse takes the truth to the hand-computed optical point.
        let forward = (map_t_base * base_t_optical).inverse() * truth;
        assert!(close(&forward, &Point3::new(x, y, z), 1e-9));
    }

    #[test]
    fn optical_in_base_axes() {
        let t = optical_in_base(0.0, 0.0, 0.3, 0.0, 0.0);
        let r = t.rotation;
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12);
        // Pitched down by 90°: the optical axis points at the floor.
        let down = optical_in_base(0.0, 0.0, 0.3, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((down.rotation * Vector3::z() + Vector3::z()).norm() < 1e-12);
        // Turned left by 90°: the optical axis is base +y.
        let left = optical_in_base(0.0, 0.0, 0.3, std::f64::consts::FRAC_PI_2, 0.0);
        assert!((left.rotation * Vector3::z() - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn base_in_map_is_planar() {
        let t = base_in_map(2.0, -1.0, 0.25);
        let p = t * Point3::new(1.0, 0.0, 0.0);
        assert!(close(&p, &Point3::new(2.0 + 0.25f64.cos(), -1.0 + 0.25f64.sin(), 0.0), 1e-12));
        assert!((t * Point3::origin()).z.abs() < 1e-15);
    }

    #[test]
    fn scaled_keeps_the_rays() {
        let small = FRAME.scaled(160, 120);
        assert_eq!((small.width, small.height), (160, 120));
        assert!((small.fx - 125.0).abs() < 1e-12 && (small.fy - 127.5).abs() < 1e-12);
        assert!((small.cx - 79.5).abs() < 1e-12 && (small.cy - 59.5).abs() < 1e-12);
        // The frame's pixel edge u = −0.5 is the small map's edge u' = −0.5, and the ray through
        // a frame pixel is the ray through the matching small-map coordinate.
        for (u, v) in [(-0.5, -0.5), (100.0, 50.0), (639.5, 479.5)] {
            let (us, vs) = ((u + 0.5) * 0.25 - 0.5, (v + 0.5) * 0.25 - 0.5);
            assert!(close(&FRAME.back_project(u, v, 1.0), &small.back_project(us, vs, 1.0), 1e-12));
        }
        assert_eq!(FRAME.scaled(640, 480), FRAME);
    }

    #[test]
    fn depth_map_checks_length_and_returns() {
        let k = FRAME.scaled(4, 3);
        let err = DepthMap::new(k, vec![1.0; 11]).unwrap_err();
        assert_eq!(
            err,
            GeometryError::DepthLength { width: 4, height: 3, expected: 12, found: 11 }
        );
        assert!(err.to_string().contains("expected 12"), "{err}");
        assert!(matches!(
            DepthMap::new(Intrinsics { fx: 0.0, ..k }, vec![1.0; 12]),
            Err(GeometryError::Intrinsics { field: "fx", .. })
        ));
        let mut data = vec![1.0f32; 12];
        data[1] = 0.0;
        data[2] = f32::NAN;
        data[3] = f32::INFINITY;
        data[4] = -1.0;
        data[6] = 2.5; // column 2, row 1
        let d = DepthMap::new(k, data).unwrap();
        assert_eq!(d.at(0, 0), Some(1.0));
        assert_eq!(d.at(1, 0), None);
        assert_eq!(d.at(2, 0), None);
        assert_eq!(d.at(3, 0), None);
        assert_eq!(d.at(0, 1), None);
        assert_eq!(d.at(2, 1), Some(2.5));
        assert_eq!(d.at(4, 0), None);
        assert_eq!(d.at(0, 3), None);
    }

    #[test]
    fn box_depth_takes_the_median_of_the_centre() {
        // Same resolution: box columns 10..30, rows 20..40 of a 64 × 48 map.
        let k = FRAME.scaled(64, 48);
        let mut data = vec![4.0f32; 64 * 48];
        for j in 20..40 {
            for i in 10..30 {
                data[j * 64 + i] = 1.5;
            }
        }
        // Background showing between products inside the box's centre, and missing returns.
        for (i, j) in [(18, 28), (19, 28), (20, 30)] {
            data[j * 64 + i] = 4.0;
        }
        data[29 * 64 + 19] = 0.0;
        let d = DepthMap::new(k, data).unwrap();
        let b = d.box_depth(&k, 10, 20, 30, 40).unwrap();
        assert_eq!(b.z_m, 1.5);
        // Middle 50 %: columns 15..25, rows 25..35, one of them with no return.
        assert_eq!(b.valid, 99);
        assert_eq!((b.u, b.v), (19.5, 29.5));
        // Clamped to the frame; empty and reversed boxes have no depth.
        assert!(d.box_depth(&k, 60, 40, 1000, 1000).is_some());
        assert_eq!(d.box_depth(&k, 30, 20, 30, 40), None);
        assert_eq!(d.box_depth(&k, 31, 20, 30, 40), None);
        assert_eq!(d.box_depth(&k, 70, 20, 80, 40), None);
    }

    #[test]
    fn box_depth_maps_frame_boxes_onto_a_smaller_depth_map() {
        // A 640 × 480 frame with a 160 × 120 depth map: frame box 400..480 × 100..200 is depth
        // columns 100..120, rows 25..50; their middle half, columns 105..115, rows 31..44.
        let k = FRAME.scaled(160, 120);
        let mut data = vec![0.0f32; 160 * 120];
        for j in 31..44 {
            for i in 105..115 {
                data[j * 160 + i] = 2.0;
            }
        }
        let d = DepthMap::new(k, data).unwrap();
        let b = d.box_depth(&FRAME, 400, 100, 480, 200).unwrap();
        assert_eq!(b.z_m, 2.0);
        assert_eq!(b.valid, 10 * 13);
        assert_eq!((b.u, b.v), (439.5, 149.5));
        // A box smaller than one depth pixel still reads the depth pixel under its centre.
        let tiny = d.box_depth(&FRAME, 441, 141, 442, 142).unwrap();
        assert_eq!((tiny.z_m, tiny.valid), (2.0, 1));
        // No valid depth in the centre: none.
        assert_eq!(d.box_depth(&FRAME, 0, 0, 80, 80), None);
    }

    #[test]
    fn median_is_robust() {
        assert_eq!(median(&mut []), None);
        assert_eq!(median(&mut [3.0, 1.0, 100.0]), Some(3.0));
        assert_eq!(median(&mut [1.0, 2.0, 3.0, 100.0]), Some(2.5));
    }

    #[test]
    fn image_points_back_project_valid_pixels() {
        let k = FRAME.scaled(4, 4);
        let mut data = vec![0.0f32; 16];
        data[0] = 1.0; // (0, 0)
        data[2 * 4 + 2] = 2.0; // (2, 2)
        data[4 + 1] = 3.0; // (1, 1): skipped by stride 2
        let d = DepthMap::new(k, data).unwrap();
        let pts = d.image_points(2);
        assert_eq!(pts.len(), 2);
        assert!(close(&pts[0], &k.back_project(0.0, 0.0, 1.0), 1e-12));
        assert!(close(&pts[1], &k.back_project(2.0, 2.0, 2.0), 1e-12));
        assert_eq!(d.image_points(0).len(), 3);
        assert_eq!(d.image_points(1).len(), 3);
    }
}
