//! Store floor plans: the room outline (walls), axis-aligned obstacles (shelves, counters,
//! display islands, pillars), products on the exposed shelf faces, and the dock.
//!
//! Coordinates are the store's own plan frame `map` (metres, x east, y north, z up). The
//! recording's `world` frame is the robot's start pose on the dock; [`Store::dock`] relates the
//! two.
//!
//! Stores come from three places: the built-in layouts ([`builtin`]), a user TOML file
//! ([`Store::from_toml_file`], format in the crate README) and a procedural generator
//! ([`Store::procedural`]) used for training-set diversity.

//!
//! Files: this one holds the plan's types, its queries and its validation; `builtin`
//! the built-in layouts; `products` the product catalogue and placement; `file` the TOML format;
//! `procedural` the generator; `geometry` the polygon helpers.

mod builtin;
mod file;
mod geometry;
mod procedural;
mod products;

pub use builtin::{BUILTIN_NAMES, EXTRA_BUILTIN_NAMES, PROCEDURAL_NAME, builtin};
pub use geometry::{point_in_polygon, polygon_area, segment_distance, segments_intersect};
pub use products::{DayChange, StoreDay, fnv1a, hsv_to_rgb};

use nalgebra::{Point2, Point3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::SimError;

/// Radius of the robot's round body, metres (a typical 33 cm robot vacuum).
pub const ROBOT_RADIUS_M: f64 = 0.165;

/// What an obstacle is; decides its look and whether products sit on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObstacleKind {
    /// Shelving (wall shelf or gondola), products on several levels.
    Shelf,
    /// A checkout or service counter, products on one level.
    Counter,
    /// A low display table, products on one level.
    Island,
    /// A structural pillar, no products.
    Pillar,
}

/// An axis-aligned box standing on the floor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Obstacle {
    pub kind: ObstacleKind,
    pub min: Point2<f64>,
    pub max: Point2<f64>,
    pub height_m: f64,
    /// Body colour (sRGB).
    pub color: [u8; 3],
}

/// The four side faces of an axis-aligned box, by outward normal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Face {
    /// Normal −y.
    South,
    /// Normal +y.
    North,
    /// Normal −x.
    West,
    /// Normal +x.
    East,
}

impl Face {
    pub const ALL: [Face; 4] = [Face::South, Face::North, Face::West, Face::East];

    /// Outward unit normal.
    pub fn normal(self) -> Vector2<f64> {
        match self {
            Face::South => Vector2::new(0.0, -1.0),
            Face::North => Vector2::new(0.0, 1.0),
            Face::West => Vector2::new(-1.0, 0.0),
            Face::East => Vector2::new(1.0, 0.0),
        }
    }
}

impl Obstacle {
    pub fn new(kind: ObstacleKind, x0: f64, y0: f64, x1: f64, y1: f64, height_m: f64) -> Self {
        let color = match kind {
            ObstacleKind::Shelf => [150, 160, 172],
            ObstacleKind::Counter => [140, 98, 64],
            ObstacleKind::Island => [196, 170, 120],
            ObstacleKind::Pillar => [205, 205, 200],
        };
        Self {
            kind,
            min: Point2::new(x0.min(x1), y0.min(y1)),
            max: Point2::new(x0.max(x1), y0.max(y1)),
            height_m,
            color,
        }
    }

    /// Signed distance from `p` to the footprint (negative inside).
    pub fn signed_distance(&self, p: Point2<f64>) -> f64 {
        let c = (self.min.coords + self.max.coords) * 0.5;
        let h = (self.max.coords - self.min.coords) * 0.5;
        let q = (p.coords - c).abs() - h;
        let outside = Vector2::new(q.x.max(0.0), q.y.max(0.0)).norm();
        outside + q.x.max(q.y).min(0.0)
    }

    /// The face's start point (counter-clockwise around the box), direction and length.
    pub fn face_line(&self, face: Face) -> (Point2<f64>, Vector2<f64>, f64) {
        let (a, b) = match face {
            Face::South => {
                (Point2::new(self.min.x, self.min.y), Point2::new(self.max.x, self.min.y))
            }
            Face::East => {
                (Point2::new(self.max.x, self.min.y), Point2::new(self.max.x, self.max.y))
            }
            Face::North => {
                (Point2::new(self.max.x, self.max.y), Point2::new(self.min.x, self.max.y))
            }
            Face::West => {
                (Point2::new(self.min.x, self.max.y), Point2::new(self.min.x, self.min.y))
            }
        };
        let d = b - a;
        let len = d.norm();
        (a, d / len, len)
    }

    pub fn area(&self) -> f64 {
        (self.max.x - self.min.x) * (self.max.y - self.min.y)
    }
}

/// A product facing out of a shelf face: a named rectangle at a known 3D position.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Product {
    pub name: String,
    /// Centre of the product's front, `map` frame.
    pub position: Point3<f64>,
    /// Outward normal of the face it sits on.
    pub normal: Vector3<f64>,
    pub width_m: f64,
    pub height_m: f64,
    /// Index of the obstacle it sits on.
    pub obstacle: usize,
    pub face: Face,
    /// Package colour (sRGB).
    pub color: [u8; 3],
}

/// The robot's pose on its dock, `map` frame. The robot faces into the room.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Dock {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// A store floor plan.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Store {
    pub name: String,
    /// Simple polygon of the walls, counter-clockwise, `map` frame.
    pub boundary: Vec<Point2<f64>>,
    pub ceiling_height_m: f64,
    pub obstacles: Vec<Obstacle>,
    pub products: Vec<Product>,
    pub dock: Dock,
    /// Wall colour (sRGB).
    pub wall_color: [u8; 3],
}

impl Store {
    /// Area of the walls' polygon minus nothing (shoelace), m².
    pub fn floor_area_m2(&self) -> f64 {
        polygon_area(&self.boundary).abs()
    }

    /// Floor area not covered by obstacles, m².
    pub fn free_area_m2(&self) -> f64 {
        self.floor_area_m2() - self.obstacles.iter().map(Obstacle::area).sum::<f64>()
    }

    /// Axis-aligned bounds of the walls.
    pub fn bounds(&self) -> (Point2<f64>, Point2<f64>) {
        let mut lo = Point2::new(f64::INFINITY, f64::INFINITY);
        let mut hi = Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY);
        for p in &self.boundary {
            lo.x = lo.x.min(p.x);
            lo.y = lo.y.min(p.y);
            hi.x = hi.x.max(p.x);
            hi.y = hi.y.max(p.y);
        }
        (lo, hi)
    }

    /// Wall segments (a, b), in boundary order.
    pub fn walls(&self) -> impl Iterator<Item = (Point2<f64>, Point2<f64>)> + '_ {
        let n = self.boundary.len();
        (0..n).map(move |i| (self.boundary[i], self.boundary[(i + 1) % n]))
    }

    /// Distance from `p` to the nearest wall, or a negative value when `p` is outside the walls.
    pub fn wall_clearance(&self, p: Point2<f64>) -> f64 {
        let d = self.walls().map(|(a, b)| segment_distance(p, a, b)).fold(f64::INFINITY, f64::min);
        if point_in_polygon(p, &self.boundary) { d } else { -d }
    }

    /// Distance from `p` to the nearest wall or obstacle (negative when inside one or outside).
    pub fn clearance(&self, p: Point2<f64>) -> f64 {
        let mut d = self.wall_clearance(p);
        for o in &self.obstacles {
            d = d.min(o.signed_distance(p));
        }
        d
    }

    /// True when a disc of radius `r` centred at `p` touches nothing.
    pub fn is_free(&self, p: Point2<f64>, r: f64) -> bool {
        self.clearance(p) >= r
    }

    /// A second robot's dock (`simulate --robot 2`): the place by a wall farthest from
    /// [`Store::dock`] where a docked robot fits and faces 1 m of free floor into the room,
    /// 0.3 m out from the wall (as the built-in docks), every 0.25 m along the walls. `None` when
    /// no such place exists.
    pub fn second_dock(&self) -> Option<Dock> {
        let first = Point2::new(self.dock.x, self.dock.y);
        let mut best: Option<(f64, Dock)> = None;
        for (a, b) in self.walls() {
            let along = b - a;
            let len = along.norm();
            if len < 1.0 {
                continue;
            }
            // counter-clockwise walls: the room is on the left
            let inward = Vector2::new(-along.y, along.x) / len;
            let steps = (len / 0.25) as usize;
            for k in 1..steps {
                let p = a + along * (k as f64 * 0.25 / len) + inward * 0.3;
                let fits = self.is_free(p, ROBOT_RADIUS_M + 0.01)
                    && self.is_free(p + inward * 0.6, ROBOT_RADIUS_M + 0.02)
                    && self.is_free(p + inward * 1.0, ROBOT_RADIUS_M + 0.1);
                let d = (p - first).norm();
                if fits && best.is_none_or(|(bd, _)| d > bd) {
                    best = Some((d, Dock { x: p.x, y: p.y, yaw: inward.y.atan2(inward.x) }));
                }
            }
        }
        best.map(|b| b.1)
    }

    /// Checks the plan; `path` and keys name the offending part.
    pub fn validate(&self, path: &str) -> Result<(), SimError> {
        let bad = |key: String, why: String| {
            Err(SimError::StoreInvalid { path: path.to_string(), key, why })
        };
        if self.boundary.len() < 3 {
            return bad("boundary".into(), "needs at least 3 corners".into());
        }
        let area = polygon_area(&self.boundary);
        if area <= 0.0 {
            return bad(
                "boundary".into(),
                "corners must run counter-clockwise (positive area)".into(),
            );
        }
        if !(10.0..=2000.0).contains(&area) {
            return bad(
                "boundary".into(),
                format!("floor area {area:.1} m² is outside 10..2000 m²"),
            );
        }
        let n = self.boundary.len();
        for i in 0..n {
            for j in i + 1..n {
                if (j == i + 1) || (i == 0 && j == n - 1) {
                    continue;
                }
                let (a, b) = (self.boundary[i], self.boundary[(i + 1) % n]);
                let (c, d) = (self.boundary[j], self.boundary[(j + 1) % n]);
                if segments_intersect(a, b, c, d) {
                    return bad(
                        "boundary".into(),
                        format!("walls {i} and {j} cross (the outline must be a simple polygon)"),
                    );
                }
            }
        }
        if !(2.0..=10.0).contains(&self.ceiling_height_m) {
            return bad("ceiling_height_m".into(), "must be within 2..10 m".into());
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let key = format!("obstacle[{i}]");
            if o.max.x - o.min.x < 0.1 || o.max.y - o.min.y < 0.1 {
                return bad(key, "is thinner than 0.1 m".into());
            }
            if !(0.5..=self.ceiling_height_m).contains(&o.height_m) {
                return bad(
                    format!("{key}.height_m"),
                    format!("must be within 0.5 m and the ceiling ({} m)", self.ceiling_height_m),
                );
            }
            let c = Point2::from((o.min.coords + o.max.coords) * 0.5);
            if self.wall_clearance(c) < 0.0 {
                return bad(key, "lies outside the walls".into());
            }
        }
        let d = Point2::new(self.dock.x, self.dock.y);
        if !self.is_free(d, ROBOT_RADIUS_M + 0.01) {
            return bad(
                "dock".into(),
                format!(
                    "the robot (radius {ROBOT_RADIUS_M} m) does not fit at ({:.2}, {:.2})",
                    d.x, d.y
                ),
            );
        }
        let ahead = d + Vector2::new(self.dock.yaw.cos(), self.dock.yaw.sin()) * 0.6;
        if !self.is_free(ahead, ROBOT_RADIUS_M + 0.02) {
            return bad(
                "dock.yaw_deg".into(),
                "the robot must face 0.6 m of free floor when docked".into(),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every built-in store has a second robot's dock, far from its own, valid as a dock (the
    /// robot fits, faces free floor) and facing into the room.
    #[test]
    fn every_builtin_store_has_a_second_dock_far_from_its_own() {
        for name in BUILTIN_NAMES.iter().chain(EXTRA_BUILTIN_NAMES) {
            let store = Store::resolve(name, 0).unwrap();
            let d = store.second_dock().unwrap_or_else(|| panic!("{name}: no second dock"));
            let far = (d.x - store.dock.x).hypot(d.y - store.dock.y);
            let (lo, hi) = store.bounds();
            assert!(far > 0.5 * (hi - lo).norm(), "{name}: {d:?} only {far:.1} m from the dock");
            let mut two = store.clone();
            two.dock = d;
            two.validate(name).unwrap();
            let ahead = Point2::new(d.x, d.y) + Vector2::new(d.yaw.cos(), d.yaw.sin()) * 1.0;
            assert!(store.wall_clearance(ahead) > store.wall_clearance(Point2::new(d.x, d.y)));
        }
    }

    #[test]
    fn builtins_are_valid_and_sized() {
        for name in BUILTIN_NAMES.iter().chain(EXTRA_BUILTIN_NAMES) {
            let s = builtin(name).unwrap();
            s.validate(name).unwrap();
            let a = s.floor_area_m2();
            assert!((40.0..=150.0).contains(&a), "{name}: {a} m²");
            assert!(s.products.len() >= 40, "{name}: {} products", s.products.len());
            let mut names: Vec<_> = s.products.iter().map(|p| &p.name).collect();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), s.products.len(), "{name}: product names unique");
        }
    }

    #[test]
    fn procedural_is_valid_and_deterministic() {
        for seed in 0..20 {
            let s = Store::procedural(seed);
            s.validate("random").unwrap();
            assert!((40.0..=150.0).contains(&s.floor_area_m2()));
            assert_eq!(s, Store::procedural(seed));
        }
    }

    #[test]
    fn toml_store_and_errors() {
        let ok = r#"
name = "tiny"
boundary = [[0, 0], [6, 0], [6, 5], [0, 5]]
dock = { x = 1.0, y = 0.3, yaw_deg = 90 }
[[obstacle]]
kind = "shelf"
min = [0.0, 4.5]
max = [5.0, 5.0]
height_m = 1.8
[[product]]
name = "Test Cereal"
obstacle = 0
face = "south"
along_m = 2.0
z_m = 1.1
"#;
        let s = Store::from_toml_str(ok, "tiny.toml").unwrap();
        assert_eq!(s.products.len(), 1);
        assert!((s.products[0].position.y - 4.498).abs() < 1e-9);
        let unknown = ok.replace("height_m = 1.8", "height_m = 1.8\nheigth = 2");
        let e = Store::from_toml_str(&unknown, "tiny.toml").unwrap_err().to_string();
        assert!(e.contains("tiny.toml") && e.contains("heigth"), "{e}");
        let bad_dock = ok.replace("y = 0.3", "y = 0.05");
        let e = Store::from_toml_str(&bad_dock, "tiny.toml").unwrap_err().to_string();
        assert!(e.contains("tiny.toml") && e.contains("dock"), "{e}");
        let bad_face = ok.replace("along_m = 2.0", "along_m = 7.0");
        let e = Store::from_toml_str(&bad_face, "tiny.toml").unwrap_err().to_string();
        assert!(e.contains("product[0].along_m"), "{e}");
    }
}
