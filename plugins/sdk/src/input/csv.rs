//! The one CSV IMU reader: header `t,ax,ay,az,gx,gy,gz` (any column order), `t` in seconds
//! (decimal, converted to ns exactly up to 9 decimals), acc in m/s², gyr in rad/s, raw phone
//! frame. `import`, `play` (through an import) and `replay` all read CSV through it, so they
//! accept and refuse the same files.
//!
//! Accepted and ignored: a UTF-8 byte-order mark, CRLF line ends, spaces around cells, blank
//! lines, `#` comment lines; extra columns (named once in a warning). Refused, naming the file,
//! line and column: a missing required column, a row with the wrong number of cells, a cell
//! that is not a number, a time that is not seconds ≥ 0. Values `nan` / `inf` *are* numbers:
//! they are read as such and left to the [`super::Validator`], which drops and counts them like
//! a NaN in a recording — one decision per defect, whatever the file type.

use std::io::BufRead;
use std::path::{Path, PathBuf};

use piggyback_proto::shm::ImuSample;
use piggyback_proto::time::parse_seconds_ns;

/// The required columns, in the documented order.
pub const IMU_COLUMNS: [&str; 7] = ["t", "ax", "ay", "az", "gx", "gy", "gz"];

/// The documented header.
pub const IMU_HEADER: &str = "t,ax,ay,az,gx,gy,gz";

/// Why a CSV IMU file could not be read. Every variant names the file; row errors the line
/// and column.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CsvError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: line {line}: the header lacks column(s) {missing:?}; expected `{IMU_HEADER}` (s, m/s², rad/s, phone frame)"
    )]
    Header { path: PathBuf, line: usize, missing: Vec<String> },
    #[error("{path}: line {line}: {found} cells, the header has {expected}; fix or delete the row")]
    Cells { path: PathBuf, line: usize, found: usize, expected: usize },
    #[error(
        "{path}: line {line}: column {column:?} is {value:?}, not a number; fix or delete the row"
    )]
    NotNumber { path: PathBuf, line: usize, column: String, value: String },
    #[error(
        "{path}: line {line}: column \"t\" is {value:?}, not a time in seconds >= 0 (since the Unix epoch or any origin)"
    )]
    Time { path: PathBuf, line: usize, value: String },
    #[error("{path}: no IMU samples (a header `{IMU_HEADER}` and at least one row)")]
    Empty { path: PathBuf },
}

/// One CSV row as read: the sample and its 1-based line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CsvRow {
    pub line: u64,
    pub sample: ImuSample,
}

/// A whole CSV IMU log.
#[derive(Debug, Clone, PartialEq)]
pub struct CsvImu {
    pub path: PathBuf,
    pub rows: Vec<CsvRow>,
    /// Columns beyond the required ones (ignored).
    pub extra_columns: Vec<String>,
}

/// Splits a data line into trimmed cells; `None` for a blank or comment line.
pub fn cells(line: &str) -> Option<Vec<&str>> {
    let l = line.trim().trim_start_matches('\u{feff}').trim();
    if l.is_empty() || l.starts_with('#') {
        return None;
    }
    Some(l.split(',').map(str::trim).collect())
}

/// Reads every row of a CSV IMU log; `seq` is the row index.
pub fn read_imu_csv(path: &Path) -> Result<CsvImu, CsvError> {
    let io = |source| CsvError::Io { path: path.to_path_buf(), source };
    let f = std::fs::File::open(path).map_err(io)?;
    let mut lines = std::io::BufReader::new(f).lines().enumerate();
    let (header_line, cols) = loop {
        match lines.next() {
            Some((i, l)) => {
                let l = l.map_err(io)?;
                if let Some(c) = cells(&l) {
                    break (i + 1, c.into_iter().map(str::to_string).collect::<Vec<_>>());
                }
            }
            None => return Err(CsvError::Empty { path: path.to_path_buf() }),
        }
    };
    let missing: Vec<String> = IMU_COLUMNS
        .iter()
        .filter(|c| !cols.iter().any(|h| h == *c))
        .map(|s| s.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(CsvError::Header { path: path.to_path_buf(), line: header_line, missing });
    }
    let idx: Vec<usize> =
        IMU_COLUMNS.iter().filter_map(|c| cols.iter().position(|h| h == c)).collect();
    let extra_columns: Vec<String> =
        cols.iter().filter(|c| !IMU_COLUMNS.contains(&c.as_str())).cloned().collect();
    if !extra_columns.is_empty() {
        tracing::warn!(file = %path.display(), columns = ?extra_columns, "extra CSV columns ignored");
    }
    let mut rows = Vec::new();
    for (i, l) in lines {
        let l = l.map_err(io)?;
        let Some(cells) = cells(&l) else { continue };
        let line = i + 1;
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
        rows.push(CsvRow {
            line: line as u64,
            sample: ImuSample {
                t_ns,
                seq: rows.len() as u64,
                acc: [v[0], v[1], v[2]],
                gyr: [v[3], v[4], v[5]],
            },
        });
    }
    if rows.is_empty() {
        return Err(CsvError::Empty { path: path.to_path_buf() });
    }
    Ok(CsvImu { path: path.to_path_buf(), rows, extra_columns })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn read(text: &str) -> Result<CsvImu, CsvError> {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("imu.csv");
        std::fs::write(&p, text).unwrap();
        read_imu_csv(&p)
    }

    #[test]
    fn bom_crlf_spaces_comments_and_extra_columns() {
        let s = read(
            "\u{feff}# phone log\r\n t , gx,gy,gz,ax,ay,az,extra\r\n1.000000001, 0,0,0.1,0,9.8,0,x\r\n\r\n# mid\r\n1.02,0,0,0.1,nan,9.8,0,y\r\n",
        )
        .unwrap();
        assert_eq!(s.rows.len(), 2);
        assert_eq!(s.rows[0].line, 3);
        assert_eq!(s.rows[1].line, 6);
        assert_eq!(s.rows[0].sample.t_ns, 1_000_000_001);
        assert_eq!(s.rows[0].sample.acc, [0.0, 9.8, 0.0]);
        assert_eq!(s.rows[0].sample.gyr, [0.0, 0.0, 0.1]);
        assert!(s.rows[1].sample.acc[0].is_nan(), "nan is a number: the validator drops it");
        assert_eq!(s.extra_columns, vec!["extra".to_string()]);
    }

    #[test]
    fn structural_errors_name_file_line_and_column() {
        let e = read("t,ax,ay,az,gx,gy\n").unwrap_err();
        assert!(
            matches!(&e, CsvError::Header { line: 1, missing, .. } if missing == &["gz"]),
            "{e}"
        );
        let e = read("t,ax,ay,az,gx,gy,gz\n0,1,2,x,4,5,6\n").unwrap_err();
        assert!(
            matches!(&e, CsvError::NotNumber { line: 2, column, value, .. } if column == "az" && value == "x"),
            "{e}"
        );
        assert!(e.to_string().contains("imu.csv: line 2: column \"az\""), "{e}");
        let e = read("t,ax,ay,az,gx,gy,gz\n-1,1,2,3,4,5,6\n").unwrap_err();
        assert!(matches!(e, CsvError::Time { line: 2, .. }), "{e}");
        let e = read("t,ax,ay,az,gx,gy,gz\n0,1,2\n").unwrap_err();
        assert!(matches!(e, CsvError::Cells { line: 2, found: 3, expected: 7, .. }), "{e}");
        assert!(matches!(read("t,ax,ay,az,gx,gy,gz\n").unwrap_err(), CsvError::Empty { .. }));
        assert!(matches!(read("").unwrap_err(), CsvError::Empty { .. }));
    }
}
