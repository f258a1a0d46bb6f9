//! TEMPORARY shims: trajectory evaluation moved to the `piggyback-eval` crate (metrics,
//! Table I, `eval_runs`, TUM files) and the planar pose, its interpolation and the seconds
//! parser to `piggyback-proto`. This crate must not depend on `piggyback-eval` (that crate
//! runs this one), so what files outside this task still import from here is re-exported from
//! proto or, for the TUM reader, copied. Remove this module once
//!
//! * `crate::csv` imports `piggyback_proto::time::parse_seconds_ns` (or is gone: the SDK's
//!   input layer has the CSV reader), and
//! * the daemon's `source.rs` imports `piggyback_eval::{read_tum_3d, TumError}` instead of
//!   `piggyback_odometry::eval::{read_tum_3d, EvalError}` (the daemon already depends on
//!   piggyback-eval).
//!
//! Do not add users; new code imports `piggyback_eval` or `piggyback_proto`.

use std::io::BufRead;
use std::path::{Path, PathBuf};

pub use piggyback_proto::time::parse_seconds_ns;

/// TEMPORARY: a copy of `piggyback_eval::TumError` under its old name, for `read_tum_3d`.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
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
    /// A TUM line that does not parse.
    #[error("{path}:{line}: not a TUM pose line `t x y z qx qy qz qw`: {why}")]
    Tum {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        why: String,
    },
}

/// TEMPORARY: a copy of `piggyback_eval::TumPose`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TumPose {
    /// ns.
    pub t_ns: u64,
    /// m.
    pub position: nalgebra::Vector3<f64>,
    /// Normalised.
    pub orientation: nalgebra::UnitQuaternion<f64>,
}

// TEMPORARY: moves to piggyback-eval once the daemon's source.rs is rewritten (a copy of
// `piggyback_eval::read_tum_3d`; change both or neither until then).
/// Reads a TUM file in full 3D (see `piggyback_eval::read_tum_3d`).
pub fn read_tum_3d(path: &Path) -> Result<Vec<TumPose>, EvalError> {
    let f = std::fs::File::open(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        action: "open the TUM file",
        source,
    })?;
    let mut out: Vec<TumPose> = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.map_err(|source| EvalError::Io {
            path: path.to_path_buf(),
            action: "read the TUM file",
            source,
        })?;
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: String| EvalError::Tum { path: path.to_path_buf(), line: i + 1, why };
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
        let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
        if q.norm() < 1e-9 {
            return Err(bad("quaternion (qx qy qz qw) is zero".into()));
        }
        out.push(TumPose {
            t_ns,
            position: nalgebra::Vector3::new(v[0], v[1], v[2]),
            orientation: nalgebra::UnitQuaternion::from_quaternion(q),
        });
    }
    Ok(out)
}
