//! The one CSV reader ([`CsvTable`]) and, on it, the IMU log ([`read_imu_csv`]): header `t,ax,ay,az,gx,gy,gz` (any column order), `t` in seconds
//! (decimal, converted to ns exactly up to 9 decimals), acc in m/s², gyr in rad/s, raw phone
//! frame. `import`, `play` (through an import) and `replay` all read CSV through it, so they
//! accept and refuse the same files.
//!
//! Cells are parsed by the `csv` crate (BurntSushi's, the Rust standard): RFC 4180 quoting, so a
//! quoted cell may hold commas. Accepted and ignored: a UTF-8 byte-order mark, CRLF line ends,
//! spaces around cells, blank lines, `#` comment lines; extra columns (named once in a
//! warning). Refused, naming the file, line and column: a missing required column, a row with the wrong number of cells, a cell
//! that is not a number, a time that is not seconds ≥ 0. Values `nan` / `inf` *are* numbers:
//! they are read as such and left to the [`super::Validator`], which drops and counts them like
//! a NaN in a recording — one decision per defect, whatever the file type.

use std::path::{Path, PathBuf};

use piggyback_proto::shm::ImuSample;
use piggyback_proto::time::{TimeUnit, parse_time_ns};

/// The required columns, in the documented order.
pub const IMU_COLUMNS: [&str; 7] = ["t", "ax", "ay", "az", "gx", "gy", "gz"];

/// The documented header (seconds, m/s², rad/s, phone frame).
pub const IMU_HEADER: &str = "t,ax,ay,az,gx,gy,gz (s, m/s², rad/s, phone frame)";

/// Why a CSV file could not be read. Every variant names the file; row errors the line and
/// column.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CsvError {
    #[error("{path}: cannot read")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: line {line}: the header lacks column(s) {missing:?}; expected `{expected}`")]
    Header { path: PathBuf, line: usize, missing: Vec<String>, expected: &'static str },
    #[error("{path}: line {line}: {found} cells, the header has {expected}; fix or delete the row")]
    Cells { path: PathBuf, line: usize, found: usize, expected: usize },
    #[error(
        "{path}: line {line}: column {column:?} is {value:?}, not a number; fix or delete the row"
    )]
    NotNumber { path: PathBuf, line: usize, column: String, value: String },
    #[error(
        "{path}: line {line}: column {column:?} is {value:?}, not a time in seconds >= 0 (since the Unix epoch or any origin)"
    )]
    Time { path: PathBuf, line: usize, column: String, value: String },
    #[error("{path}: no rows (a header `{expected}` and at least one row)")]
    Empty { path: PathBuf, expected: &'static str },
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

/// The records of a CSV text, parsed by the `csv` crate (RFC 4180: quoted cells may hold
/// commas, quotes and line breaks): the header row and the data rows, each with its 1-based
/// line, cells trimmed. Blank lines and lines starting with `#` are skipped, a UTF-8
/// byte-order mark is dropped. `path` names the source in errors. No cell counts are checked
/// here ([`CsvTable::read`] does).
pub fn records(path: &Path, reader: impl std::io::Read) -> Result<CsvRecords, CsvError> {
    use std::io::BufRead as _;
    let io = |source| CsvError::Io { path: path.to_path_buf(), source };
    let mut reader = std::io::BufReader::new(reader);
    if reader.fill_buf().map_err(io)?.starts_with(b"\xef\xbb\xbf") {
        reader.consume(3);
    }
    let mut rd = ::csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .trim(::csv::Trim::All)
        .from_reader(NoCr(reader));
    let mut header: Option<(u64, Vec<String>)> = None;
    let mut rows = Vec::new();
    for rec in rd.records() {
        let rec = rec.map_err(|e| CsvError::Io { path: path.to_path_buf(), source: e.into() })?;
        let line = rec.position().map_or(0, ::csv::Position::line);
        let cells: Vec<String> = rec.iter().map(str::to_string).collect();
        // blank, or a comment (csv's own comment option miscounts the lines after one)
        if cells.iter().all(String::is_empty) || cells[0].starts_with('#') {
            continue;
        }
        match header {
            None => header = Some((line, cells)),
            Some(_) => rows.push((line, cells)),
        }
    }
    Ok(CsvRecords { header, rows })
}

/// Drops carriage returns: csv counts a CRLF file's lines one short from its second record on.
struct NoCr<R>(R);

impl<R: std::io::Read> std::io::Read for NoCr<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            let n = self.0.read(buf)?;
            if n == 0 {
                return Ok(0);
            }
            let mut k = 0;
            for i in 0..n {
                if buf[i] != b'\r' {
                    buf[k] = buf[i];
                    k += 1;
                }
            }
            if k > 0 {
                return Ok(k);
            }
        }
    }
}

/// What [`records`] read: the header (its line and cells), if any, and the data rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CsvRecords {
    pub header: Option<(u64, Vec<String>)>,
    pub rows: Vec<(u64, Vec<String>)>,
}

/// A CSV file with a header naming its columns, read by the rules of this module (any CSV
/// piggyback reads: the IMU log, `import`'s frame index).
#[derive(Debug, Clone, PartialEq)]
pub struct CsvTable {
    pub path: PathBuf,
    /// Every column of the header.
    pub columns: Vec<String>,
    /// Where each required column is, in the order asked for.
    pub index: Vec<usize>,
    /// Data rows: (1-based line, cells), each with as many cells as the header.
    pub rows: Vec<(u64, Vec<String>)>,
}

impl CsvTable {
    /// Reads `path`, requiring the columns `required` (`expected`: the documented header, for
    /// messages). Extra columns are named once in a warning.
    pub fn read(path: &Path, required: &[&str], expected: &'static str) -> Result<Self, CsvError> {
        let io = |source| CsvError::Io { path: path.to_path_buf(), source };
        let f = std::fs::File::open(path).map_err(io)?;
        let CsvRecords { header, rows: data } = records(path, f)?;
        let Some((header_line, columns)) = header else {
            return Err(CsvError::Empty { path: path.to_path_buf(), expected });
        };
        let header_line = header_line as usize;
        let missing: Vec<String> = required
            .iter()
            .filter(|c| !columns.iter().any(|h| h == *c))
            .map(|s| s.to_string())
            .collect();
        if !missing.is_empty() {
            return Err(CsvError::Header {
                path: path.to_path_buf(),
                line: header_line,
                missing,
                expected,
            });
        }
        let index = required.iter().filter_map(|c| columns.iter().position(|h| h == c)).collect();
        let extra: Vec<&String> =
            columns.iter().filter(|c| !required.contains(&c.as_str())).collect();
        if !extra.is_empty() {
            tracing::warn!(file = %path.display(), columns = ?extra, "extra CSV columns ignored");
        }
        let mut rows = Vec::with_capacity(data.len());
        for (line, c) in data {
            if c.len() != columns.len() {
                return Err(CsvError::Cells {
                    path: path.to_path_buf(),
                    line: line as usize,
                    found: c.len(),
                    expected: columns.len(),
                });
            }
            rows.push((line, c));
        }
        if rows.is_empty() {
            return Err(CsvError::Empty { path: path.to_path_buf(), expected });
        }
        Ok(Self { path: path.to_path_buf(), columns, index, rows })
    }

    /// The columns beyond the required ones.
    pub fn extra_columns(&self) -> Vec<String> {
        (0..self.columns.len())
            .filter(|i| !self.index.contains(i))
            .map(|i| self.columns[i].clone())
            .collect()
    }

    /// Required column `k` of row `r` as it stands.
    pub fn cell(&self, r: usize, k: usize) -> &str {
        &self.rows[r].1[self.index[k]]
    }

    /// Required column `k` of row `r` as a number (`nan` and `inf` are numbers: the sample
    /// validator decides about them).
    pub fn number(&self, r: usize, k: usize) -> Result<f64, CsvError> {
        let cell = self.cell(r, k);
        cell.parse::<f64>().map_err(|_| CsvError::NotNumber {
            path: self.path.clone(),
            line: self.rows[r].0 as usize,
            column: self.columns[self.index[k]].clone(),
            value: cell.to_string(),
        })
    }

    /// Required column `k` of row `r` as a time in seconds, exactly in ns.
    pub fn time_ns(&self, r: usize, k: usize) -> Result<u64, CsvError> {
        self.time_ns_in(r, k, TimeUnit::S)
    }

    /// Required column `k` of row `r` as a time in `unit`, exactly in ns.
    pub fn time_ns_in(&self, r: usize, k: usize, unit: TimeUnit) -> Result<u64, CsvError> {
        let cell = self.cell(r, k);
        parse_time_ns(cell, unit).ok_or_else(|| CsvError::Time {
            path: self.path.clone(),
            line: self.rows[r].0 as usize,
            column: self.columns[self.index[k]].clone(),
            value: cell.to_string(),
        })
    }
}

/// The units a CSV IMU log's columns are in (the default: s, m/s², rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CsvUnits {
    pub time: TimeUnit,
    /// Factor to m/s² (9.80665 for g).
    pub acc_scale: f64,
    /// Factor to rad/s (π/180 for deg/s).
    pub gyr_scale: f64,
}

impl Default for CsvUnits {
    fn default() -> Self {
        Self { time: TimeUnit::S, acc_scale: 1.0, gyr_scale: 1.0 }
    }
}

/// Reads every row of a CSV IMU log; `seq` is the row index.
pub fn read_imu_csv(path: &Path) -> Result<CsvImu, CsvError> {
    read_imu_csv_in(path, &CsvUnits::default())
}

/// Reads every row of a CSV IMU log whose columns are in `units`, converted to SI.
pub fn read_imu_csv_in(path: &Path, units: &CsvUnits) -> Result<CsvImu, CsvError> {
    let t = CsvTable::read(path, &IMU_COLUMNS, IMU_HEADER)?;
    let mut rows = Vec::with_capacity(t.rows.len());
    for r in 0..t.rows.len() {
        let t_ns = t.time_ns_in(r, 0, units.time)?;
        let mut v = [0.0; 6];
        for (k, slot) in v.iter_mut().enumerate() {
            let scale = if k < 3 { units.acc_scale } else { units.gyr_scale };
            *slot = t.number(r, k + 1)? * scale;
        }
        rows.push(CsvRow {
            line: t.rows[r].0,
            sample: ImuSample {
                t_ns,
                seq: r as u64,
                acc: [v[0], v[1], v[2]],
                gyr: [v[3], v[4], v[5]],
            },
        });
    }
    Ok(CsvImu { path: path.to_path_buf(), extra_columns: t.extra_columns(), rows })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn stated_units_are_converted() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("imu.csv");
        std::fs::write(&p, "t,ax,ay,az,gx,gy,gz\n1700000000123,0,0,1,0,0,90\n").unwrap();
        let u = CsvUnits {
            time: TimeUnit::Ms,
            acc_scale: 9.80665,
            gyr_scale: std::f64::consts::PI / 180.0,
        };
        let s = read_imu_csv_in(&p, &u).unwrap();
        assert_eq!(s.rows[0].sample.t_ns, 1_700_000_000_123_000_000);
        assert_eq!(s.rows[0].sample.acc[2], 9.80665);
        assert!((s.rows[0].sample.gyr[2] - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }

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
    fn quoted_cells_are_cells() {
        let s = read(
            "\"t\",\"ax\",ay,az,gx,gy,gz,note\n\"1.5\",0,9.8,0,0,0,0.1,\"stopped, then \"\"went\"\"\"\n",
        )
        .unwrap();
        assert_eq!(s.rows.len(), 1);
        assert_eq!(s.rows[0].sample.t_ns, 1_500_000_000);
        assert_eq!(s.rows[0].sample.acc, [0.0, 9.8, 0.0]);
        let d = tempfile::tempdir().unwrap();
        let r = records(&d.path().join("x.csv"), "t,file\n1,\"a,b.jpg\"\n".as_bytes()).unwrap();
        assert_eq!(r.rows, vec![(2, vec!["1".to_string(), "a,b.jpg".to_string()])]);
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
