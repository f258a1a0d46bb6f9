//! A store's aisles (optional per store): where a shopper would look for an item, said as the
//! store says it — "aisle 3, 1.2 m from the front" — rather than as coordinates.
//!
//! A CSV with a header row, `aisle,front_x,front_y,back_x,back_y` and optionally `reach_m`: one
//! row an aisle, its name and its centre line from its front end to its back end, in the store
//! map's frame in metres (`map`: x forward from the dock, y to its left; the coordinates of
//! `piggyback store-map export`'s GeoJSON, CSV and picture, where a store manager draws them).
//! An item belongs to the aisle whose centre line is nearest, if that is within the aisle's
//! `reach_m` (default [`DEFAULT_REACH_M`]: half an aisle and a shelf's depth); its place along
//! the aisle is its distance from the front end, measured along the centre line (clamped to
//! the aisle's ends). An item near no aisle (an end cap, a promotion stand) has none.

use std::path::{Path, PathBuf};

use nalgebra::Vector2;

/// How far from its centre line an item still belongs to an aisle when `reach_m` is not given,
/// m: half of a 2 m aisle and a shelf's 0.6 m depth, with a margin for the map's error.
pub const DEFAULT_REACH_M: f64 = 2.0;

/// One aisle.
#[derive(Debug, Clone, PartialEq)]
pub struct Aisle {
    pub name: String,
    pub front: Vector2<f64>,
    pub back: Vector2<f64>,
    pub reach_m: f64,
}

/// Where an item is: its aisle's name and its distance from the aisle's front end, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Located {
    pub aisle: String,
    pub from_front_m: f64,
}

/// Why an aisles file was refused.
#[derive(Debug, thiserror::Error)]
pub enum AislesError {
    #[error(
        "aisles {path}: {why} (a CSV with the header aisle,front_x,front_y,back_x,back_y and optionally reach_m; see plugins/store-map/src/aisles.rs)"
    )]
    Read { path: PathBuf, why: String },
    #[error("aisles {path}, line {line}: {field}: {why}")]
    Row { path: PathBuf, line: u64, field: &'static str, why: String },
}

/// The aisles of one store.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Aisles {
    pub aisles: Vec<Aisle>,
}

impl Aisles {
    /// Reads `path` (see the module docs); every row checked: a name given once, finite
    /// coordinates, two distinct ends, a positive reach.
    pub fn from_csv(path: &Path) -> Result<Self, AislesError> {
        let read = |why: String| AislesError::Read { path: path.to_path_buf(), why };
        let (mut r, headers) = crate::table::open(path).map_err(read)?;
        let col = |name: &str| crate::table::column(&headers, name);
        let need = ["aisle", "front_x", "front_y", "back_x", "back_y"];
        let cols: Vec<usize> = need.iter().filter_map(|n| col(n)).collect();
        if cols.len() != need.len() {
            return Err(read(format!(
                "its header is {:?}: it needs {}",
                headers.iter().collect::<Vec<_>>(),
                need.join(",")
            )));
        }
        let reach_col = col("reach_m");
        let mut aisles: Vec<Aisle> = Vec::new();
        for rec in r.records() {
            let rec = rec.map_err(|e| read(e.to_string()))?;
            let line = rec.position().map_or(0, csv::Position::line);
            let row = |field, why: String| AislesError::Row {
                path: path.to_path_buf(),
                line,
                field,
                why,
            };
            let name = rec.get(cols[0]).unwrap_or("").to_string();
            if name.is_empty() {
                return Err(row("aisle", "empty".into()));
            }
            if aisles.iter().any(|a| a.name == name) {
                return Err(row("aisle", format!("{name:?} is on an earlier line too")));
            }
            let number = |k: usize, field: &'static str| -> Result<f64, AislesError> {
                let text = rec.get(cols[k]).unwrap_or("");
                match text.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v),
                    _ => Err(row(field, format!("{text:?} is not a finite number of metres"))),
                }
            };
            let front = Vector2::new(number(1, "front_x")?, number(2, "front_y")?);
            let back = Vector2::new(number(3, "back_x")?, number(4, "back_y")?);
            if (back - front).norm() < 0.1 {
                return Err(row(
                    "back_x",
                    "the back end is the front end: an aisle needs a length".into(),
                ));
            }
            let reach_m = match reach_col.and_then(|c| rec.get(c)).filter(|t| !t.is_empty()) {
                None => DEFAULT_REACH_M,
                Some(t) => match t.parse::<f64>() {
                    Ok(v) if v.is_finite() && v > 0.0 => v,
                    _ => {
                        return Err(row(
                            "reach_m",
                            format!("{t:?} is not a positive number of metres"),
                        ));
                    }
                },
            };
            aisles.push(Aisle { name, front, back, reach_m });
        }
        Ok(Self { aisles })
    }

    /// The aisle of the place `(x, y)` (see the module docs), if any.
    pub fn locate(&self, x: f64, y: f64) -> Option<Located> {
        let p = Vector2::new(x, y);
        self.aisles
            .iter()
            .filter_map(|a| {
                let d = a.back - a.front;
                let along = ((p - a.front).dot(&d) / d.norm_squared()).clamp(0.0, 1.0);
                let off = (a.front + d * along - p).norm();
                (off <= a.reach_m).then(|| (off, a, along * d.norm()))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, a, from_front_m)| Located { aisle: a.name.clone(), from_front_m })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("aisles.csv");
        std::fs::write(&p, text).unwrap();
        (dir, p)
    }

    #[test]
    fn an_item_is_in_the_nearest_aisle_within_reach_at_its_distance_from_the_front() {
        let (_d, p) = write(
            "aisle,front_x,front_y,back_x,back_y,reach_m\n\
             1,0,2,10,2,\n\
             2,0,5,10,5,\n\
             \"3, frozen\",12,0,12,8,1.0\n",
        );
        let a = Aisles::from_csv(&p).unwrap();
        assert_eq!(a.aisles.len(), 3);
        assert_eq!(a.aisles[0].reach_m, DEFAULT_REACH_M);
        // on aisle 1's north shelf, 1.2 m in
        let l = a.locate(1.2, 2.6).unwrap();
        assert_eq!(l.aisle, "1");
        assert!((l.from_front_m - 1.2).abs() < 1e-12);
        // nearer aisle 2's line
        assert_eq!(a.locate(4.0, 4.0).unwrap().aisle, "2");
        // past the back end: clamped to the aisle's length
        let l = a.locate(10.8, 5.3).unwrap();
        assert_eq!((l.aisle.as_str(), l.from_front_m), ("2", 10.0));
        // a quoted name with a comma; its own narrower reach
        assert_eq!(a.locate(12.8, 3.0).unwrap().aisle, "3, frozen");
        assert_eq!(a.locate(13.5, 3.0), None, "beyond aisle 3's reach of 1 m");
        assert_eq!(a.locate(5.0, 9.0), None, "near no aisle");
    }

    #[test]
    fn a_bad_aisles_file_names_the_file_the_line_and_the_field() {
        let (_d, p) = write("name,x\n1,2\n");
        let e = Aisles::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("aisles.csv") && e.contains("it needs aisle,front_x"), "{e}");
        let (_d, p) = write("aisle,front_x,front_y,back_x,back_y\n1,0,0,5,0\n1,0,3,5,3\n");
        let e = Aisles::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 3: aisle:") && e.contains("earlier line"), "{e}");
        let (_d, p) = write("aisle,front_x,front_y,back_x,back_y\n1,0,zero,5,0\n");
        let e = Aisles::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 2: front_y:") && e.contains("\"zero\""), "{e}");
        let (_d, p) = write("aisle,front_x,front_y,back_x,back_y\n1,2,2,2,2\n");
        let e = Aisles::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 2: back_x:") && e.contains("length"), "{e}");
        let (_d, p) = write("aisle,front_x,front_y,back_x,back_y,reach_m\n1,0,0,5,0,-1\n");
        let e = Aisles::from_csv(&p).unwrap_err().to_string();
        assert!(e.contains("line 2: reach_m:"), "{e}");
        let e = Aisles::from_csv(Path::new("no-such-aisles.csv")).unwrap_err().to_string();
        assert!(e.contains("no-such-aisles.csv"), "{e}");
    }
}
