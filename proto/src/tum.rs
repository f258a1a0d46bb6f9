//! TUM trajectory files: one pose per line, `t x y z qx qy qz qw` (t in s, position in m,
//! quaternion with w last), `#` comments — the format evo, the TUM RGB-D tools and RoNIN's
//! converters read.
//!
//! Why exact timestamps: a TUM file is matched against truth by time, and the seconds column
//! is read to the nanosecond ([`crate::time::parse_seconds_ns`]), so a file written
//! here reads back with the timestamps it was written with. Planar poses are written with
//! z = 0 and a yaw-only quaternion; [`read_tum`] projects a 3D file to planar poses (yaw
//! z-y-x), [`read_tum_3d`] keeps it whole.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use crate::geometry::{Pose, yaw_of, yaw_quaternion_xyzw};
use crate::time::parse_seconds_ns;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Why a TUM file could not be read or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TumError {
    /// File I/O.
    #[error("{path}: cannot {action}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// What was being done.
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A line that does not parse.
    #[error("{path}:{line}: not a TUM pose line `t x y z qx qy qz qw`: {why}")]
    Line {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        why: String,
    },
}

/// Writes poses as TUM (`t x y z qx qy qz qw`, t in s with ns precision, z = 0, yaw-only
/// quaternion), one line per pose.
pub fn write_tum(path: &Path, poses: &[Pose]) -> Result<(), TumError> {
    let io = |action, source| TumError::Io { path: path.to_path_buf(), action, source };
    let f = std::fs::File::create(path).map_err(|e| io("create the TUM file", e))?;
    let mut w = std::io::BufWriter::new(f);
    for p in poses {
        let q = yaw_quaternion_xyzw(p.yaw);
        writeln!(
            w,
            "{}.{:09} {:.6} {:.6} 0 {} {} {:.9} {:.9}",
            p.t_ns / 1_000_000_000,
            p.t_ns % 1_000_000_000,
            p.x,
            p.y,
            q[0],
            q[1],
            q[2],
            q[3]
        )
        .map_err(|e| io("write the TUM file", e))?;
    }
    w.flush().map_err(|e| io("write the TUM file", e))
}

/// One line of a TUM file: `t x y z qx qy qz qw`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumPose {
    /// ns (the seconds column read exactly by [`parse_seconds_ns`]).
    pub t_ns: u64,
    /// m.
    pub position: Vector3<f64>,
    /// Normalised.
    pub orientation: UnitQuaternion<f64>,
}

/// Reads a TUM file in full 3D (comments `#` and blank lines skipped). Refuses a line without
/// 8 numbers, a non-finite value, a zero quaternion and a timestamp not after the previous one.
pub fn read_tum_3d(path: &Path) -> Result<Vec<TumPose>, TumError> {
    let f = std::fs::File::open(path).map_err(|source| TumError::Io {
        path: path.to_path_buf(),
        action: "open the TUM file",
        source,
    })?;
    let mut out: Vec<TumPose> = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|source| TumError::Io {
            path: path.to_path_buf(),
            action: "read the TUM file",
            source,
        })?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: String| TumError::Line { path: path.to_path_buf(), line: i + 1, why };
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() != 8 {
            return Err(bad(format!("{} fields, expected 8", f.len())));
        }
        let v: Vec<f64> = f[1..]
            .iter()
            .map(|s| match s.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(x),
                Ok(x) => Err(bad(format!("{s:?} is {x}; every value must be finite"))),
                Err(e) => Err(bad(format!("{s:?}: {e}"))),
            })
            .collect::<Result<_, _>>()?;
        let t_ns = parse_seconds_ns(f[0])
            .ok_or_else(|| bad(format!("timestamp {:?} is not seconds", f[0])))?;
        if let Some(prev) = out.last()
            && t_ns <= prev.t_ns
        {
            return Err(bad(format!(
                "timestamp {} is not after the previous line's; sort the file by time",
                f[0]
            )));
        }
        let q = Quaternion::new(v[6], v[3], v[4], v[5]);
        if q.norm() < 1e-9 {
            return Err(bad("quaternion (qx qy qz qw) is zero".into()));
        }
        out.push(TumPose {
            t_ns,
            position: Vector3::new(v[0], v[1], v[2]),
            orientation: UnitQuaternion::from_quaternion(q),
        });
    }
    Ok(out)
}

/// Reads a TUM file as planar poses ([`read_tum_3d`]); yaw from the quaternion (z-y-x).
pub fn read_tum(path: &Path) -> Result<Vec<Pose>, TumError> {
    Ok(read_tum_3d(path)?
        .into_iter()
        .map(|p| Pose {
            t_ns: p.t_ns,
            x: p.position.x,
            y: p.position.y,
            yaw: yaw_of(&p.orientation),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use crate::geometry::wrap_angle;

    use super::*;

    #[test]
    fn round_trip_and_refusals() {
        let poses: Vec<Pose> = (0..500u64)
            .map(|i| Pose {
                t_ns: 1_700_000_000_000_000_001 + i * 20_000_001,
                x: (i as f64 * 0.01).sin() * 4.0,
                y: i as f64 * 0.013,
                yaw: wrap_angle(i as f64 * 0.05),
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.tum");
        write_tum(&p, &poses).unwrap();
        let back = read_tum(&p).unwrap();
        assert_eq!(back.len(), poses.len());
        for (a, b) in back.iter().zip(&poses) {
            assert_eq!(a.t_ns, b.t_ns, "timestamps read back to the ns");
            assert!((a.x - b.x).abs() < 1e-6 && wrap_angle(a.yaw - b.yaw).abs() < 1e-8);
        }
        let cases = [
            ("1.0 2 3\n", "t.tum:1", "3 fields"),
            ("# c\n\n1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "t.tum:4", "not after"),
            ("1 0 0 0 0 0 0 0\n", "t.tum:1", "zero"),
            ("1 nan 0 0 0 0 0 1\n", "t.tum:1", "finite"),
            ("x 0 0 0 0 0 0 1\n", "t.tum:1", "not seconds"),
        ];
        for (text, at, why) in cases {
            std::fs::write(&p, text).unwrap();
            let e = read_tum(&p).unwrap_err().to_string();
            assert!(e.contains(at) && e.contains(why), "{text:?}: {e}");
        }
        let e = read_tum(&dir.path().join("missing.tum")).unwrap_err().to_string();
        assert!(e.contains("missing.tum") && e.contains("open"), "{e}");
    }

    #[test]
    fn reads_3d_and_projects_to_yaw() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("3d.tum");
        // 90° about z, then a small pitch: yaw stays 90°, z is kept in 3D
        let q = UnitQuaternion::from_euler_angles(0.0, 0.1, std::f64::consts::FRAC_PI_2);
        std::fs::write(&p, format!("2.5 1 2 3 {} {} {} {}\n", q.i, q.j, q.k, q.w)).unwrap();
        let t = read_tum_3d(&p).unwrap();
        assert_eq!(t[0].t_ns, 2_500_000_000);
        assert_eq!(t[0].position, Vector3::new(1.0, 2.0, 3.0));
        let planar = read_tum(&p).unwrap();
        assert!((planar[0].yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-12, "{planar:?}");
    }
}
