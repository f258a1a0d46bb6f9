//! The CSV IMU log format, read: header `t,ax,ay,az,gx,gy,gz` (any column order, extra
//! columns ignored, `#` comments and blank lines skipped), `t` in seconds (decimal, converted
//! to ns exactly up to 9 decimals), acc in m/s², gyr in rad/s, raw phone frame.
//!
//! Why here: `piggyback replay` reads such a file straight into the odometry, and the same
//! parser can serve `piggyback import`. Non-finite values (`nan`, `inf`) are read as such and
//! left to the odometry, which rejects and counts them like any other bad sample; a cell that is
//! not a number at all is an error naming the file, line and column.

use std::io::BufRead;
use std::path::{Path, PathBuf};

use piggyback_proto::shm::ImuSample;

use crate::eval::parse_seconds_ns;

/// The required columns, in the documented order.
pub const IMU_COLUMNS: [&str; 7] = ["t", "ax", "ay", "az", "gx", "gy", "gz"];

/// Why a CSV IMU file could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CsvError {
    /// I/O.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Missing columns.
    #[error(
        "{path}: header lacks column(s) {missing:?}; expected `t,ax,ay,az,gx,gy,gz` (s, m/s², rad/s, phone frame)"
    )]
    Header {
        /// File.
        path: PathBuf,
        /// Missing names.
        missing: Vec<String>,
    },
    /// A row with the wrong number of cells.
    #[error("{path}:{line}: {found} cells, the header has {expected}")]
    Cells {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Cells found.
        found: usize,
        /// Header length.
        expected: usize,
    },
    /// A cell that is not a number.
    #[error("{path}:{line}: column {column}: {value:?} is not a number")]
    NotNumber {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Column name.
        column: String,
        /// The cell.
        value: String,
    },
    /// A timestamp that is not non-negative seconds.
    #[error("{path}:{line}: column t: {value:?} is not a time in seconds >= 0")]
    Time {
        /// File.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The cell.
        value: String,
    },
    /// No rows.
    #[error("{path}: no IMU samples")]
    Empty {
        /// File.
        path: PathBuf,
    },
}

/// Reads every sample of a CSV IMU log; `seq` is the row index.
pub fn read_imu_csv(path: &Path) -> Result<Vec<ImuSample>, CsvError> {
    let io = |source| CsvError::Io { path: path.to_path_buf(), source };
    let f = std::fs::File::open(path).map_err(io)?;
    let mut lines = std::io::BufReader::new(f).lines().enumerate();
    let header = loop {
        match lines.next() {
            Some((_, l)) => {
                let l = l.map_err(io)?;
                let t = l.trim().trim_start_matches('\u{feff}');
                if !t.is_empty() && !t.starts_with('#') {
                    break t.to_string();
                }
            }
            None => return Err(CsvError::Empty { path: path.to_path_buf() }),
        }
    };
    let cols: Vec<String> = header.split(',').map(|c| c.trim().to_string()).collect();
    let missing: Vec<String> = IMU_COLUMNS
        .iter()
        .filter(|c| !cols.iter().any(|h| h == *c))
        .map(|s| s.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(CsvError::Header { path: path.to_path_buf(), missing });
    }
    let idx: Vec<usize> =
        IMU_COLUMNS.iter().filter_map(|c| cols.iter().position(|h| h == c)).collect();
    let mut out = Vec::new();
    for (i, l) in lines {
        let l = l.map_err(io)?;
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let line = i + 1;
        let cells: Vec<&str> = l.split(',').map(str::trim).collect();
        if cells.len() != cols.len() {
            return Err(CsvError::Cells {
                path: path.to_path_buf(),
                line,
                found: cells.len(),
                expected: cols.len(),
            });
        }
        let t_cell = cells[idx[0]];
        let t_ns = parse_seconds_ns(t_cell).ok_or_else(|| CsvError::Time {
            path: path.to_path_buf(),
            line,
            value: t_cell.to_string(),
        })?;
        let mut v = [0.0; 6];
        for (k, slot) in v.iter_mut().enumerate() {
            let cell = cells[idx[k + 1]];
            *slot = cell.parse::<f64>().map_err(|_| CsvError::NotNumber {
                path: path.to_path_buf(),
                line,
                column: IMU_COLUMNS[k + 1].to_string(),
                value: cell.to_string(),
            })?;
        }
        out.push(ImuSample {
            t_ns,
            seq: out.len() as u64,
            acc: [v[0], v[1], v[2]],
            gyr: [v[3], v[4], v[5]],
        });
    }
    if out.is_empty() {
        return Err(CsvError::Empty { path: path.to_path_buf() });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_and_names_bad_cells() {
        let dir = std::env::temp_dir().join(format!("piggyback-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("imu.csv");
        std::fs::write(&p, "# phone log\nt,gx,gy,gz,ax,ay,az,extra\n1.000000001,0,0,0.1,0,9.8,0,x\n\n1.02,0,0,0.1,nan,9.8,0,y\n").unwrap();
        let s = read_imu_csv(&p).unwrap();
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].t_ns, 1_000_000_001);
        assert_eq!(s[0].acc, [0.0, 9.8, 0.0]);
        assert_eq!(s[0].gyr, [0.0, 0.0, 0.1]);
        assert!(s[1].acc[0].is_nan());
        std::fs::write(&p, "t,ax,ay,az,gx,gy\n").unwrap();
        let e = read_imu_csv(&p).unwrap_err().to_string();
        assert!(e.contains("gz") && e.contains("imu.csv"), "{e}");
        std::fs::write(&p, "t,ax,ay,az,gx,gy,gz\n0,1,2,x,4,5,6\n").unwrap();
        let e = read_imu_csv(&p).unwrap_err().to_string();
        assert!(e.contains("imu.csv:2") && e.contains("column az"), "{e}");
        std::fs::write(&p, "t,ax,ay,az,gx,gy,gz\n-1,1,2,3,4,5,6\n").unwrap();
        assert!(matches!(read_imu_csv(&p), Err(CsvError::Time { line: 2, .. })));
        std::fs::write(&p, "t,ax,ay,az,gx,gy,gz\n").unwrap();
        assert!(matches!(read_imu_csv(&p), Err(CsvError::Empty { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
