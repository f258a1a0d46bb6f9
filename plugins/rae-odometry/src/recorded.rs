//! Velocities computed elsewhere, fed to the odometry in place of its network
//! (`method = "recorded"`, `velocities = FILE`).
//!
//! Why: a velocity model that cannot run in the stage — RIO's test-time training needs
//! gradients, tract has none — or a researcher's model in Python is scored by the same
//! integrator, constraints, loop closure and metric as the shipped one (`piggyback eval
//! --velocities DIR`). Everything after the velocity is the stage's own code path.
//!
//! The file is CSV, one window per line, in time order:
//!
//! ```text
//! t_ns,vx,vy,cov_xx,cov_xy,cov_yy
//! 1700000000640000000,0.2512,-0.0131,0.00042,0.00001,0.00039
//! ```
//!
//! * `t_ns`: the time of the window's newest sample (`piggyback dataset export` writes these
//!   times beside the windows: `<stem>.t_end_ns.u64`);
//! * `vx, vy`: the velocity in the window's HACF frame, m/s, as the network answers (and as the
//!   exported targets are);
//! * `cov_*`: its covariance, (m/s)². The odometry adds `ensemble.floor_mps²·I`, as it does to
//!   the network ensemble's spread.
//!
//! At each emission the stage takes the line nearest its time, if that is within half the
//! file's median spacing; else the step is predict-only, like a window the network could not
//! use. So a file made from windows exported at the stage's stride (5) serves every emission,
//! whatever the phase of the two: each emission's window is then at most two samples from the
//! one the file's velocity came from.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix2, Vector2};
use piggyback_proto::time::nearest_index;

/// The header line, as it must be.
pub const HEADER: &str = "t_ns,vx,vy,cov_xx,cov_xy,cov_yy";

/// Why a velocity file cannot be used. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordedError {
    /// The file cannot be read.
    #[error("{path}: cannot read the velocity file: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The first line is not [`HEADER`].
    #[error(
        "{path}: line 1 is {found:?}; a velocity file starts with the header \"{HEADER}\" (odometry.velocities)"
    )]
    Header {
        /// The file.
        path: PathBuf,
        /// Its first line.
        found: String,
    },
    /// A field that is not a number (or not a finite one, or a covariance that is not one).
    #[error("{path}: line {line}: {field} = {value:?}: expected {expected}")]
    Field {
        /// The file.
        path: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// The column.
        field: &'static str,
        /// What it holds.
        value: String,
        /// What it must hold.
        expected: &'static str,
    },
    /// Times not increasing.
    #[error(
        "{path}: line {line}: t_ns = {t_ns} is not after the line before's {previous}: write the windows in time order, one per time"
    )]
    Order {
        /// The file.
        path: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// Its time.
        t_ns: u64,
        /// The time before.
        previous: u64,
    },
    /// No line after the header.
    #[error("{0}: no velocity after the header: write one line per window")]
    Empty(PathBuf),
}

/// A velocity file, loaded.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedVelocities {
    t_ns: Vec<u64>,
    velocity: Vec<Vector2<f64>>,
    covariance: Vec<Matrix2<f64>>,
    /// Half the median spacing of `t_ns`: how far from an emission its line may be.
    tolerance_ns: u64,
}

const COLUMNS: [&str; 6] = ["t_ns", "vx", "vy", "cov_xx", "cov_xy", "cov_yy"];

impl RecordedVelocities {
    /// Reads and checks `path` (see the module docs).
    pub fn load(path: &Path) -> Result<Self, RecordedError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| RecordedError::Io { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }

    /// Parses a velocity file's text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, RecordedError> {
        let mut lines = text.lines().enumerate();
        let header = lines.next().map_or("", |(_, l)| l.trim());
        if header != HEADER {
            return Err(RecordedError::Header { path: path.to_path_buf(), found: header.into() });
        }
        let mut out = Self {
            t_ns: Vec::new(),
            velocity: Vec::new(),
            covariance: Vec::new(),
            tolerance_ns: 0,
        };
        for (i, line) in lines {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let n = i + 1;
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let named =
                |field: &'static str, value: &str, expected: &'static str| RecordedError::Field {
                    path: path.to_path_buf(),
                    line: n,
                    field,
                    value: value.into(),
                    expected,
                };
            let field = |k: usize, value: &str, expected| named(COLUMNS[k], value, expected);
            if fields.len() != COLUMNS.len() {
                return Err(named(
                    "the line",
                    line,
                    "6 comma-separated fields (t_ns,vx,vy,cov_xx,cov_xy,cov_yy)",
                ));
            }
            let t: u64 =
                fields[0].parse().map_err(|_| field(0, fields[0], "an integer time in ns"))?;
            let mut x = [0.0; 5];
            for (k, v) in x.iter_mut().enumerate() {
                let s = fields[k + 1];
                *v = s
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| field(k + 1, s, "a finite number"))?;
            }
            let c = Matrix2::new(x[2], x[3], x[3], x[4]);
            if x[2] < 0.0 || x[4] < 0.0 || x[2] * x[4] < x[3] * x[3] {
                return Err(field(
                    4,
                    fields[4],
                    "a covariance: cov_xx, cov_yy ≥ 0 and cov_xy² ≤ cov_xx·cov_yy",
                ));
            }
            if let Some(&previous) = out.t_ns.last()
                && t <= previous
            {
                return Err(RecordedError::Order {
                    path: path.to_path_buf(),
                    line: n,
                    t_ns: t,
                    previous,
                });
            }
            out.t_ns.push(t);
            out.velocity.push(Vector2::new(x[0], x[1]));
            out.covariance.push(c);
        }
        if out.t_ns.is_empty() {
            return Err(RecordedError::Empty(path.to_path_buf()));
        }
        let mut spacing: Vec<u64> = out.t_ns.windows(2).map(|w| w[1] - w[0]).collect();
        out.tolerance_ns = if spacing.is_empty() {
            0
        } else {
            let mid = spacing.len() / 2;
            *spacing.select_nth_unstable(mid).1 / 2
        };
        Ok(out)
    }

    /// Lines in the file.
    pub fn len(&self) -> usize {
        self.t_ns.len()
    }

    /// No line (never: [`Self::parse`] refuses an empty file).
    pub fn is_empty(&self) -> bool {
        self.t_ns.is_empty()
    }

    /// The velocity and covariance of the line nearest `t_ns`, if within half the file's median
    /// spacing.
    pub fn at(&self, t_ns: u64) -> Option<(Vector2<f64>, Matrix2<f64>)> {
        nearest_index(&self.t_ns, t_ns, self.tolerance_ns, |&t| t)
            .map(|j| (self.velocity[j], self.covariance[j]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(lines: &[&str]) -> String {
        std::iter::once(HEADER).chain(lines.iter().copied()).collect::<Vec<_>>().join("\n")
    }

    #[test]
    fn the_nearest_line_within_half_the_spacing_answers() {
        let text = file(&[
            "1000000000,0.1,0.0,0.01,0.0,0.02",
            "1100000000,0.2,0.0,0.01,0.0,0.02",
            "1200000000,0.3,-0.1,0.01,0.005,0.02",
        ]);
        let r = RecordedVelocities::parse(&text, Path::new("v.csv")).unwrap();
        assert_eq!(r.len(), 3);
        assert_eq!(r.at(1_100_000_000).unwrap().0, Vector2::new(0.2, 0.0));
        // 40 ms after the second line, 60 ms before the third: the second
        assert_eq!(r.at(1_140_000_000).unwrap().0, Vector2::new(0.2, 0.0));
        let (v, c) = r.at(1_160_000_000).unwrap();
        assert_eq!(v, Vector2::new(0.3, -0.1));
        assert_eq!(c, Matrix2::new(0.01, 0.005, 0.005, 0.02));
        // beyond half the spacing of the first or the last line: nothing
        assert!(r.at(1_250_000_001).is_none() && r.at(949_999_999).is_none());
        assert!(r.at(1_250_000_000).is_some());
    }

    #[test]
    fn bad_files_are_named_with_the_line_and_the_field() {
        let p = Path::new("runs/a.velocities.csv");
        let err = |text: &str| RecordedVelocities::parse(text, p).unwrap_err().to_string();
        assert!(err("t,vx\n1,2").contains("line 1 is \"t,vx\""), "{}", err("t,vx\n1,2"));
        let e = err(&file(&["1000,0.1,nan,0.01,0,0.01"]));
        assert!(e.starts_with("runs/a.velocities.csv: line 2: vy = \"nan\""), "{e}");
        let e = err(&file(&["1000,0.1,0.0,0.01,0"]));
        assert!(e.contains("line 2: the line = ") && e.contains("6 comma-separated fields"), "{e}");
        let e = err(&file(&["1000,0.1,0.0,0.01,0.0,0.01", "900,0.1,0.0,0.01,0.0,0.01"]));
        assert!(e.contains("line 3: t_ns = 900 is not after the line before's 1000"), "{e}");
        let e = err(&file(&["1000,0.1,0.0,0.01,0.5,0.01"]));
        assert!(e.contains("line 2: cov_xy") && e.contains("a covariance"), "{e}");
        let e = err(&file(&["-5,0.1,0.0,0.01,0.0,0.01"]));
        assert!(e.contains("t_ns = \"-5\": expected an integer time in ns"), "{e}");
        assert!(err(&file(&[])).contains("no velocity after the header"));
        assert!(
            RecordedVelocities::load(Path::new("no-such-folder/v.csv"))
                .unwrap_err()
                .to_string()
                .contains("cannot read the velocity file")
        );
    }
}
