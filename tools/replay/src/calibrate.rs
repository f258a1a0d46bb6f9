//! `piggyback calibrate RECORDING --hfov-deg D --position-m X,Y,Z [--config FILE [--write]]`:
//! the phone camera's calibration for the mapping stage (`[stages.config.camera]`), from what a
//! phone on a robot can tell without a target:
//!
//! * **Intrinsics** from the camera's horizontal field of view, which phones report (Android's
//!   `CameraCharacteristics`, the spec sheet; the lens's 35 mm equivalent focal length `f35`
//!   gives it as `2·atan(18 / f35)`): `fx = fy = (w / 2) / tan(hfov / 2)`, the principal point
//!   the picture's centre; the picture's size from the recording's first frame. A pinhole with
//!   square pixels and no distortion: phones undistort their pictures, and a few percent of
//!   focal length are a few percent of a product's range.
//! * **The rotation `base_link ← optical`** from the IMU, as the odometry sees the phone: the
//!   mean specific force over the recording in the phone frame is gravity (the robot's own
//!   accelerations average out; its floor is flat), which gives `base_link` z; the odometry's
//!   mount estimate (`crate::replay` of the recording, the stage's `mount_yaw_deg` figure) gives
//!   the robot's forward axis from the heading frame's (the HACF reference axis, the rear
//!   camera's `-z`, projected on the floor). The rear camera looks along the phone's `-z`; the
//!   picture's up is the phone axis (±x, ±y) that points most up, as a phone's camera app
//!   saves an upright picture (`--image-up` overrides).
//! * **The translation**: measured with a tape, `--position-m` (the camera's lens in
//!   `base_link`: forward, left, up from the point midway between the wheels on the floor).
//!
//! It prints the TOML; with `--config FILE --write` it writes it into FILE's mapping stage,
//! keeping the file's comments and order (`toml_edit`, the format-preserving editor cargo
//! uses). Not done: a checkerboard calibration (corner detection and Zhang's method) — the
//! field of view is the phone maker's own calibration, and what the mount adds is measured.

use std::path::Path;

use anyhow::Context;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use piggyback_proto::names;
use piggyback_proto::pb;
use serde::Serialize;

use piggyback_mapping::geometry::Intrinsics;

use piggyback_config::Config;

/// Straight driving the mount estimate needs at least here, s (two of its 20 s batches).
const MOUNT_MIN_S: f64 = 40.0;

/// Which phone axis is up in the pictures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
pub enum ImageUp {
    /// The phone axis that points most up (the picture is saved upright).
    Auto,
    #[value(name = "+x")]
    PlusX,
    #[value(name = "-x")]
    MinusX,
    #[value(name = "+y")]
    PlusY,
    #[value(name = "-y")]
    MinusY,
}

/// What `calibrate` measured and made.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    #[serde(flatten)]
    pub intrinsics: Intrinsics,
    pub base_t_optical_m: [f64; 3],
    pub base_q_optical_xyzw: [f64; 4],
    /// Gravity's direction in the phone frame (unit, up), from the mean specific force.
    pub up_in_phone: [f64; 3],
    /// The mount yaw used, deg, and its standard deviation (`None`: the configured value, the
    /// recording had no straight driving to estimate it from).
    pub mount_yaw_deg: f64,
    pub mount_yaw_sigma_deg: Option<f64>,
    /// Straight driving the mount estimate counted, s.
    pub mount_counted_s: f64,
    /// The optical axis above the floor's plane, deg (a level camera: 0).
    pub camera_pitch_deg: f64,
    pub image_up: String,
}

/// The rotation `base_link ← optical` (see the module docs). `up`: gravity's direction in the
/// phone frame (up); `reference`: the phone axis whose floor projection is the heading frame's
/// x; `mount_yaw`: the angle from `base_link` x to that projection, counter-clockwise, rad;
/// `image_up`: the phone axis up in the pictures.
pub fn base_r_optical(
    up: &Vector3<f64>,
    reference: &Vector3<f64>,
    mount_yaw: f64,
    image_up: &Vector3<f64>,
) -> anyhow::Result<Rotation3<f64>> {
    let u = up.normalize();
    let h = reference - u * reference.dot(&u);
    anyhow::ensure!(h.norm() > 0.1, "the phone's reference axis is (nearly) vertical");
    let h = h.normalize();
    let yh = u.cross(&h);
    let (s, c) = mount_yaw.sin_cos();
    // h is at the mount yaw from base x: h = c·x + s·y
    let xb = h * c - yh * s;
    let yb = h * s + yh * c;
    let phone_r_base = Matrix3::from_columns(&[xb, yb, u]);
    // the rear camera: optical z along the phone's -z, optical y down the picture
    let zo = -Vector3::z();
    let yo = -image_up.normalize();
    let xo = yo.cross(&zo);
    let phone_r_optical = Matrix3::from_columns(&[xo, yo, zo]);
    Ok(Rotation3::from_matrix_unchecked(phone_r_base.transpose() * phone_r_optical))
}

/// The phone axis most up (`Auto`), or the one given.
fn image_up_axis(up: &Vector3<f64>, choice: ImageUp) -> (Vector3<f64>, &'static str) {
    let axes =
        [(Vector3::x(), "+x"), (-Vector3::x(), "-x"), (Vector3::y(), "+y"), (-Vector3::y(), "-y")];
    let pick = |name: &str| axes.iter().find(|a| a.1 == name).copied().unwrap_or(axes[2]);
    match choice {
        ImageUp::PlusX => pick("+x"),
        ImageUp::MinusX => pick("-x"),
        ImageUp::PlusY => pick("+y"),
        ImageUp::MinusY => pick("-y"),
        ImageUp::Auto => {
            axes.into_iter().max_by(|a, b| a.0.dot(up).total_cmp(&b.0.dot(up))).unwrap_or(axes[2])
        }
    }
}

/// Measures the calibration of `recording` (see the module docs) with the odometry of `cfg`.
pub fn calibrate(
    cfg: &Config,
    recording: &Path,
    hfov_deg: f64,
    position_m: [f64; 3],
    image_up: ImageUp,
) -> anyhow::Result<Calibration> {
    anyhow::ensure!(
        hfov_deg.is_finite() && hfov_deg > 1.0 && hfov_deg < 179.0,
        "--hfov-deg {hfov_deg}: a horizontal field of view in degrees, between 1 and 179 (a phone's main camera: 60–80)"
    );
    anyhow::ensure!(
        position_m.iter().all(|v| v.is_finite() && v.abs() < 5.0),
        "--position-m {position_m:?}: the camera's position in base_link in metres (forward, left, up), each within 5 m"
    );
    let rec = piggyback_recording::Reader::open(recording)?;
    let mut frame = None;
    let mut sum = Vector3::zeros();
    let mut n = 0u64;
    for m in rec.readable_messages()? {
        let m = m?;
        if &*m.topic == names::IMU.mcap {
            let s: pb::ImuSample = m.decode(recording)?;
            if let Some(a) = s.acc
                && a.x.is_finite()
                && a.y.is_finite()
                && a.z.is_finite()
            {
                sum += Vector3::new(a.x, a.y, a.z);
                n += 1;
            }
        } else if frame.is_none() && &*m.topic == names::FRAME.mcap {
            let f: pb::Frame = m.decode(recording)?;
            frame = Some((f.width, f.height));
        }
    }
    let (width, height) = frame.with_context(|| {
        format!("{}: no camera frame: record a run with the camera on", recording.display())
    })?;
    anyhow::ensure!(n > 0, "{}: no IMU sample", recording.display());
    let up = sum / n as f64;
    anyhow::ensure!(
        (up.norm() - 9.81).abs() < 2.0,
        "{}: the mean specific force is {:.2} m/s², not gravity: is the IMU in m/s²?",
        recording.display(),
        up.norm()
    );
    let up = up.normalize();
    // the odometry on the recording: its mount estimate
    let mut odo = cfg.clone();
    odo.stages.retain(|s| s.kind == piggyback_stages::ODOMETRY && s.enabled);
    anyhow::ensure!(!odo.stages.is_empty(), "the config has no enabled rae-odometry stage");
    let reference = reference_axis(&odo, &up)?;
    // the estimate from as little driving as its jackknife takes (two 20 s batches): the
    // odometry waits for `min_s` (100 s) before it uses one, calibrate reports its σ instead
    let mount = odo.stages[0]
        .config
        .entry("mount")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(m) = mount.as_table_mut() {
        m.insert("min_s".into(), toml::Value::Float(MOUNT_MIN_S));
    }
    let out = tempfile::tempdir()?;
    let summary = crate::replay::run(
        &odo,
        recording,
        out.path(),
        &crate::replay::Options { ensemble: None, loop_closure: false, plot: false },
    )
    .with_context(|| format!("the odometry on {}", recording.display()))?;
    let figures = &summary.stages.first().context("the odometry did not run")?.figures;
    // the estimate however uncertain (a short recording has less than the `min_s` the
    // odometry waits for before it uses it), with its standard deviation; else the configured
    let (mount_yaw_deg, mount_yaw_sigma_deg) = match figures.get("mount_yaw_estimate_deg") {
        Some(e) => (*e, figures.get("mount_yaw_sigma_deg").copied()),
        None => (figures.get("mount_yaw_deg").copied().unwrap_or(0.0), None),
    };
    let mount_counted_s = figures.get("mount_counted_s").copied().unwrap_or(0.0);
    let (up_axis, up_name) = image_up_axis(&up, image_up);
    let r = base_r_optical(&up, &reference, mount_yaw_deg.to_radians(), &up_axis)?;
    let q = UnitQuaternion::from_rotation_matrix(&r);
    let fx = (f64::from(width) / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
    let optical_axis = r * Vector3::z();
    Ok(Calibration {
        intrinsics: Intrinsics {
            width,
            height,
            fx,
            fy: fx,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
        },
        base_t_optical_m: position_m,
        base_q_optical_xyzw: [q.i, q.j, q.k, q.w],
        up_in_phone: [up.x, up.y, up.z],
        mount_yaw_deg,
        mount_yaw_sigma_deg,
        mount_counted_s,
        camera_pitch_deg: optical_axis.z.asin().to_degrees(),
        image_up: up_name.to_string(),
    })
}

/// The HACF reference axis the odometry uses with gravity `up` (its `heading_axis`, or the
/// fallback when that is too near vertical).
fn reference_axis(odo: &Config, up: &Vector3<f64>) -> anyhow::Result<Vector3<f64>> {
    let section = &odo.stages[0];
    let oc = piggyback_rae_odometry::config::OdometryConfig::from_toml(&section.config)
        .map_err(|e| anyhow::anyhow!("stage {:?}: {e}", section.name))?;
    let h = &oc.preprocess.hacf;
    let axis = h.heading_axis.vector();
    let horizontal = (axis - up * axis.dot(up)).norm();
    Ok(if horizontal >= h.min_horizontal { axis } else { h.fallback_axis.vector() })
}

/// The `[stages.config.camera]` table of `c`.
pub fn camera_toml(c: &Calibration) -> toml_edit::Table {
    let mut t = toml_edit::Table::new();
    let arr = |v: &[f64]| {
        let mut a = toml_edit::Array::new();
        for x in v {
            a.push((x * 1e6).round() / 1e6);
        }
        toml_edit::value(a)
    };
    t["base_t_optical_m"] = arr(&c.base_t_optical_m);
    t["base_q_optical_xyzw"] = arr(&c.base_q_optical_xyzw);
    let mut i = toml_edit::InlineTable::new();
    let k = &c.intrinsics;
    i.insert("width", i64::from(k.width).into());
    i.insert("height", i64::from(k.height).into());
    for (k, v) in [("fx", k.fx), ("fy", k.fy), ("cx", k.cx), ("cy", k.cy)] {
        i.insert(k, ((v * 1e3).round() / 1e3).into());
    }
    t["intrinsics"] = toml_edit::value(i);
    t.decor_mut().set_prefix(format!(
        "\n# `piggyback calibrate`: hfov → fx {:.1} px; gravity in the phone frame ({:.3}, {:.3}, {:.3}); mount yaw {:.2}°{}; camera pitch {:+.1}°; picture up = phone {}\n",
        c.intrinsics.fx,
        c.up_in_phone[0],
        c.up_in_phone[1],
        c.up_in_phone[2],
        c.mount_yaw_deg,
        c.mount_yaw_sigma_deg.map_or(" (configured: no straight driving to estimate it)".to_string(), |s| format!(" ± {s:.2}° over {:.0} s of straight driving", c.mount_counted_s)),
        c.camera_pitch_deg,
        c.image_up
    ));
    t
}

/// `text` (a daemon config) with `camera` as its mapping stage's `[stages.config.camera]`.
pub fn write_into(text: &str, file: &Path, camera: toml_edit::Table) -> anyhow::Result<String> {
    let mut doc: toml_edit::DocumentMut =
        text.parse().with_context(|| format!("{}: not TOML", file.display()))?;
    let stages =
        doc.get_mut("stages").and_then(toml_edit::Item::as_array_of_tables_mut).with_context(
            || format!("{}: no [[stages]]: add the mapping stage first", file.display()),
        )?;
    let mapping = stages
        .iter_mut()
        .find(|t| {
            t.get("kind").and_then(toml_edit::Item::as_str) == Some(piggyback_stages::MAPPING)
        })
        .with_context(|| {
            format!("{}: no [[stages]] of kind \"mapping\": add it first", file.display())
        })?;
    if !mapping.contains_key("config") {
        mapping.insert("config", toml_edit::Item::Table(toml_edit::Table::new()));
    }
    let config = mapping["config"].as_table_mut().with_context(|| {
        format!("{}: the mapping stage's `config` is not a table", file.display())
    })?;
    config.insert("camera", toml_edit::Item::Table(camera));
    Ok(doc.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_portrait_phone_looking_forward_is_the_level_camera() {
        // portrait, rear camera to the robot's front: phone +y up, -z forward; mount yaw 0
        let r = base_r_optical(&Vector3::y(), &-Vector3::z(), 0.0, &Vector3::y()).unwrap();
        let level =
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.5, -0.5, 0.5, -0.5));
        assert!(r.angle_to(&level.to_rotation_matrix()) < 1e-9, "{r}");
        // optical z (forward) is base x; optical y (down) is base -z
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-9);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-9);
    }

    #[test]
    fn the_mount_yaw_turns_the_camera_about_the_vertical() {
        // the heading frame's x 30° left of the robot's forward axis: the camera looks 30° left
        let yaw = 30f64.to_radians();
        let r = base_r_optical(&Vector3::y(), &-Vector3::z(), yaw, &Vector3::y()).unwrap();
        let fwd = r * Vector3::z();
        assert!((fwd - Vector3::new(yaw.cos(), yaw.sin(), 0.0)).norm() < 1e-9, "{fwd}");
        // a phone tilted back 10°: the camera looks 10° up, its picture's up still up-ish
        let t = 10f64.to_radians();
        let up = Vector3::new(0.0, t.cos(), -t.sin());
        let r = base_r_optical(&up, &-Vector3::z(), 0.0, &Vector3::y()).unwrap();
        assert!(((r * Vector3::z()).z - t.sin()).abs() < 1e-9);
        assert_eq!(image_up_axis(&up, ImageUp::Auto).1, "+y");
        assert_eq!(image_up_axis(&Vector3::new(-0.99, 0.1, 0.0), ImageUp::Auto).1, "-x");
    }

    #[test]
    fn the_camera_table_goes_into_the_mapping_stage_keeping_the_rest() {
        let text = "# my robot\n[daemon]\nstore = \"s\" # here\n\n[[stages]]\nname = \"odometry\"\nkind = \"rae-odometry\"\n\n[[stages]]\nname = \"mapping\"\nkind = \"mapping\"\n[stages.config]\nnames = \"perceived\"\n";
        let c = Calibration {
            intrinsics: Intrinsics {
                width: 640,
                height: 480,
                fx: 500.0,
                fy: 500.0,
                cx: 319.5,
                cy: 239.5,
            },
            base_t_optical_m: [0.1, 0.0, 0.3],
            base_q_optical_xyzw: [-0.5, 0.5, -0.5, 0.5],
            up_in_phone: [0.0, 1.0, 0.0],
            mount_yaw_deg: 0.0,
            mount_yaw_sigma_deg: Some(0.4),
            mount_counted_s: 120.0,
            camera_pitch_deg: 0.0,
            image_up: "+y".into(),
        };
        let out = write_into(text, Path::new("t.toml"), camera_toml(&c)).unwrap();
        assert!(out.starts_with("# my robot\n[daemon]\nstore = \"s\" # here\n"), "{out}");
        let v: toml::Value = toml::from_str(&out).unwrap();
        let cam = &v["stages"][1]["config"]["camera"];
        assert_eq!(cam["intrinsics"]["fx"].as_float(), Some(500.0));
        assert_eq!(cam["base_t_optical_m"][0].as_float(), Some(0.1));
        assert_eq!(v["stages"][1]["config"]["names"].as_str(), Some("perceived"));
        // the mapping stage's own parser takes it
        let mc: piggyback_mapping::config::MappingConfig =
            toml::from_str(&toml::to_string(&v["stages"][1]["config"]).unwrap()).unwrap();
        assert_eq!(mc.camera.intrinsics.unwrap().width, 640);
        assert!(write_into("[daemon]\n", Path::new("t.toml"), camera_toml(&c)).is_err());
    }
}
