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

use std::path::Path;

use nalgebra::{Point2, Point3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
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

/// Names of the built-in layouts.
pub const BUILTIN_NAMES: &[&str] = &["small-shop", "parallel-aisles", "l-shape", "open-floor"];

/// The pseudo store name that draws a procedural layout from the seed.
pub const PROCEDURAL_NAME: &str = "random";

/// A built-in store by name.
pub fn builtin(name: &str) -> Option<Store> {
    use ObstacleKind::*;
    let o = Obstacle::new;
    let rect = |w: f64, h: f64| {
        vec![Point2::new(0.0, 0.0), Point2::new(w, 0.0), Point2::new(w, h), Point2::new(0.0, h)]
    };
    let (boundary, obstacles, dock, wall_color, ceiling) = match name {
        "small-shop" => (
            rect(8.0, 6.0),
            vec![
                o(Shelf, 0.0, 5.5, 6.5, 6.0, 1.8),
                o(Shelf, 0.0, 1.5, 0.5, 4.8, 1.8),
                o(Shelf, 2.0, 2.2, 5.0, 3.0, 1.5),
                o(Counter, 5.8, 0.8, 7.4, 1.4, 0.95),
                o(Shelf, 7.4, 2.5, 8.0, 5.0, 2.0),
            ],
            Dock { x: 1.2, y: 0.3, yaw: std::f64::consts::FRAC_PI_2 },
            [232, 226, 212],
            2.8,
        ),
        "parallel-aisles" => {
            let mut obs =
                vec![o(Shelf, 0.0, 9.5, 12.0, 10.0, 2.0), o(Shelf, 11.5, 1.5, 12.0, 9.0, 2.0)];
            for xc in [2.0, 4.4, 6.8, 9.2] {
                obs.push(o(Shelf, xc - 0.45, 2.5, xc + 0.45, 8.0, 1.6));
            }
            obs.push(o(Counter, 1.0, 0.8, 3.0, 1.4, 0.9));
            obs.push(o(Counter, 4.0, 0.8, 6.0, 1.4, 0.9));
            (
                rect(12.0, 10.0),
                obs,
                Dock { x: 9.0, y: 0.3, yaw: std::f64::consts::FRAC_PI_2 },
                [225, 230, 236],
                3.2,
            )
        }
        "l-shape" => (
            vec![
                Point2::new(0.0, 0.0),
                Point2::new(12.0, 0.0),
                Point2::new(12.0, 5.0),
                Point2::new(5.0, 5.0),
                Point2::new(5.0, 10.0),
                Point2::new(0.0, 10.0),
            ],
            vec![
                o(Shelf, 1.0, 0.0, 9.5, 0.5, 1.8),
                o(Shelf, 0.0, 1.5, 0.5, 9.0, 1.8),
                o(Shelf, 0.8, 9.5, 4.5, 10.0, 1.8),
                o(Shelf, 2.5, 2.0, 9.5, 2.8, 1.5),
                o(Shelf, 2.0, 5.5, 2.8, 8.5, 1.5),
                o(Island, 7.0, 3.7, 8.2, 4.3, 0.9),
                o(Counter, 10.0, 4.3, 11.5, 5.0, 0.95),
            ],
            Dock { x: 11.7, y: 2.5, yaw: std::f64::consts::PI },
            [236, 228, 220],
            3.0,
        ),
        "open-floor" => (
            rect(11.0, 9.0),
            vec![
                o(Shelf, 0.5, 8.5, 10.5, 9.0, 2.0),
                o(Shelf, 0.0, 1.0, 0.5, 7.5, 1.8),
                o(Island, 2.4, 2.4, 3.6, 3.6, 0.8),
                o(Island, 2.4, 5.4, 3.6, 6.6, 0.8),
                o(Island, 5.5, 2.5, 6.9, 3.5, 0.8),
                o(Island, 5.6, 5.5, 6.6, 6.5, 0.8),
                o(Island, 8.4, 3.8, 9.4, 5.2, 0.8),
                o(Pillar, 4.4, 4.3, 4.8, 4.7, 3.0),
                o(Pillar, 7.6, 7.0, 8.0, 7.4, 3.0),
                o(Counter, 10.4, 6.0, 11.0, 8.0, 0.95),
            ],
            Dock { x: 8.0, y: 0.3, yaw: std::f64::consts::FRAC_PI_2 },
            [240, 236, 226],
            3.0,
        ),
        _ => return None,
    };
    let mut store = Store {
        name: name.to_string(),
        boundary,
        ceiling_height_m: ceiling,
        obstacles,
        products: Vec::new(),
        dock,
        wall_color,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(name.as_bytes()));
    store.fill_products(&mut rng);
    Some(store)
}

/// FNV-1a, a stable string hash (std's hasher is not guaranteed stable across releases).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

const BRANDS: &[&str] = &[
    "Alpine",
    "Bluebird",
    "Copperleaf",
    "Daybreak",
    "Evergreen",
    "Fjord",
    "Golden Hour",
    "Harbor",
    "Ironwood",
    "Juniper",
    "Kestrel",
    "Lakeside",
    "Meadow",
    "Northstar",
    "Orchard",
    "Pebble",
    "Quarry",
    "Riverbend",
    "Saffron",
    "Timber",
    "Upland",
    "Velvet",
    "Willow",
    "Yarrow",
    "Zephyr",
    "Brightside",
    "Cedar",
    "Driftwood",
    "Ember",
    "Foxglen",
];

const ITEMS: &[&str] = &[
    "Oat Milk",
    "Corn Flakes",
    "Green Tea",
    "Espresso Beans",
    "Tomato Soup",
    "Rice Crackers",
    "Dish Soap",
    "Paper Towels",
    "Olive Oil",
    "Peanut Butter",
    "Sparkling Water",
    "Apple Juice",
    "Dark Chocolate",
    "Pasta Shells",
    "Basmati Rice",
    "Canned Beans",
    "Hand Cream",
    "Toothpaste",
    "Shampoo",
    "Laundry Pods",
    "Granola",
    "Honey",
    "Strawberry Jam",
    "Ketchup",
    "Soy Sauce",
    "Chili Flakes",
    "Sea Salt",
    "Black Pepper",
    "Rolled Oats",
    "Muesli",
    "Cat Food",
    "Dog Treats",
    "Batteries",
    "Light Bulbs",
    "Notebook",
    "Gel Pens",
    "Sunscreen",
    "Lip Balm",
    "Coffee Filters",
    "Trail Mix",
];

const SIZES: &[&str] = &["", " 250g", " 500g", " 1L", " 2-pack", " 6-pack", " Large", " Mini"];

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

    /// Places products on every exposed face of shelves, counters and islands.
    pub fn fill_products(&mut self, rng: &mut ChaCha8Rng) {
        let mut names: Vec<String> = Vec::new();
        for b in BRANDS {
            for i in ITEMS {
                names.push(format!("{b} {i}"));
            }
        }
        // Deterministic shuffle.
        for i in (1..names.len()).rev() {
            let j = rng.random_range(0..=i);
            names.swap(i, j);
        }
        let mut next = 0usize;
        let mut products = Vec::new();
        for (oi, o) in self.obstacles.iter().enumerate() {
            let levels: Vec<f64> = match o.kind {
                ObstacleKind::Shelf => {
                    [0.3, 0.7, 1.1, 1.5].into_iter().filter(|z| *z + 0.2 < o.height_m).collect()
                }
                ObstacleKind::Counter | ObstacleKind::Island => vec![o.height_m * 0.55],
                ObstacleKind::Pillar => continue,
            };
            for face in Face::ALL {
                let (a, dir, len) = o.face_line(face);
                let n = face.normal();
                let mid = a + dir * (len * 0.5) + n * 0.35;
                let exposed = self.wall_clearance(mid) > 0.05
                    && self
                        .obstacles
                        .iter()
                        .enumerate()
                        .all(|(j, q)| j == oi || q.signed_distance(mid) > 0.05);
                if !exposed || len < 0.4 {
                    continue;
                }
                for &z in &levels {
                    let mut s = rng.random_range(0.15..0.6);
                    while s + 0.2 < len {
                        let w = rng.random_range(0.18..0.4_f64).min(len - s - 0.05);
                        let h = rng.random_range(0.12..0.28);
                        if next >= names.len() {
                            break;
                        }
                        let base_name = &names[next];
                        next += 1;
                        let size = SIZES[rng.random_range(0..SIZES.len())];
                        let c = a + dir * (s + w * 0.5) + n * 0.002;
                        let hue = rng.random_range(0.0..1.0);
                        products.push(Product {
                            name: format!("{base_name}{size}"),
                            position: Point3::new(c.x, c.y, z),
                            normal: Vector3::new(n.x, n.y, 0.0),
                            width_m: w,
                            height_m: h,
                            obstacle: oi,
                            face,
                            color: hsv_to_rgb(
                                hue,
                                rng.random_range(0.45..0.9),
                                rng.random_range(0.55..0.95),
                            ),
                        });
                        s += w + rng.random_range(0.3..1.0);
                    }
                }
            }
        }
        self.products = products;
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

    /// Loads a user store from a TOML file (format: the crate README).
    pub fn from_toml_file(path: &Path) -> Result<Store, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| SimError::StoreIo { path: path.to_path_buf(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses a store from TOML text; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Store, SimError> {
        let f: StoreFile = toml::from_str(text).map_err(|e| SimError::StoreParse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        let bad = |key: String, why: String| SimError::StoreInvalid {
            path: origin.to_string(),
            key,
            why,
        };
        let mut store = Store {
            name: f.name.clone(),
            boundary: f.boundary.iter().map(|p| Point2::new(p[0], p[1])).collect(),
            ceiling_height_m: f.ceiling_height_m,
            obstacles: Vec::new(),
            products: Vec::new(),
            dock: Dock { x: f.dock.x, y: f.dock.y, yaw: f.dock.yaw_deg.to_radians() },
            wall_color: f.wall_color.unwrap_or([232, 228, 218]),
        };
        for (i, o) in f.obstacle.iter().enumerate() {
            let mut ob = Obstacle::new(o.kind, o.min[0], o.min[1], o.max[0], o.max[1], o.height_m);
            if let Some(c) = o.color {
                ob.color = c;
            }
            if o.min[0] >= o.max[0] || o.min[1] >= o.max[1] {
                return Err(bad(
                    format!("obstacle[{i}]"),
                    "`min` must be below `max` in x and y".into(),
                ));
            }
            store.obstacles.push(ob);
        }
        store.validate(origin)?;
        if f.product.is_empty() || f.auto_products {
            let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(f.name.as_bytes()));
            store.fill_products(&mut rng);
        }
        for (i, p) in f.product.iter().enumerate() {
            let key = format!("product[{i}]");
            let o = store.obstacles.get(p.obstacle).ok_or_else(|| {
                bad(
                    format!("{key}.obstacle"),
                    format!("no obstacle {} (there are {})", p.obstacle, f.obstacle.len()),
                )
            })?;
            let (a, dir, len) = o.face_line(p.face);
            if !(0.0..=len).contains(&p.along_m) {
                return Err(bad(
                    format!("{key}.along_m"),
                    format!("must be within the face's 0..{len:.2} m"),
                ));
            }
            if !(0.0..=o.height_m).contains(&p.z_m) {
                return Err(bad(
                    format!("{key}.z_m"),
                    format!("must be within the obstacle's 0..{:.2} m", o.height_m),
                ));
            }
            if store.products.iter().any(|q| q.name == p.name) {
                return Err(bad(format!("{key}.name"), format!("{:?} is used twice", p.name)));
            }
            let n = p.face.normal();
            let c = a + dir * p.along_m + n * 0.002;
            store.products.push(Product {
                name: p.name.clone(),
                position: Point3::new(c.x, c.y, p.z_m),
                normal: Vector3::new(n.x, n.y, 0.0),
                width_m: p.width_m,
                height_m: p.height_m,
                obstacle: p.obstacle,
                face: p.face,
                color: p.color.unwrap_or_else(|| {
                    let h = fnv1a(p.name.as_bytes());
                    hsv_to_rgb((h % 1000) as f64 / 1000.0, 0.7, 0.8)
                }),
            });
        }
        Ok(store)
    }

    /// Resolves `--store`: a built-in name, `random` (procedural from `seed`) or a TOML path.
    pub fn resolve(spec: &str, seed: u64) -> Result<Store, SimError> {
        if let Some(s) = builtin(spec) {
            return Ok(s);
        }
        if spec == PROCEDURAL_NAME {
            return Ok(Store::procedural(seed));
        }
        let p = Path::new(spec);
        if p.extension().is_some_and(|e| e == "toml") || p.exists() {
            return Store::from_toml_file(p);
        }
        Err(SimError::UnknownStore {
            name: spec.to_string(),
            known: format!("{}, {PROCEDURAL_NAME}", BUILTIN_NAMES.join(", ")),
        })
    }

    /// A procedural store of 40–150 m²: a rectangle with wall shelves, a block of parallel
    /// gondolas along x or y, a counter, sometimes display islands. Always valid.
    pub fn procedural(seed: u64) -> Store {
        for attempt in 0u64.. {
            let mut rng = ChaCha8Rng::seed_from_u64(
                seed ^ 0x5eed_5eed_0000_0000 ^ attempt.wrapping_mul(0x9e37_79b9),
            );
            if let Some(s) = Self::try_procedural(&mut rng, seed)
                && s.validate("random").is_ok()
            {
                return s;
            }
        }
        unreachable!("the loop only ends by returning")
    }

    fn try_procedural(rng: &mut ChaCha8Rng, seed: u64) -> Option<Store> {
        use ObstacleKind::*;
        let w: f64 = rng.random_range(7.0..13.0);
        let d: f64 = rng.random_range(6.0..(150.0 / w).min(11.5));
        if w * d < 40.0 {
            return None;
        }
        let boundary = vec![
            Point2::new(0.0, 0.0),
            Point2::new(w, 0.0),
            Point2::new(w, d),
            Point2::new(0.0, d),
        ];
        let mut obs = Vec::new();
        let depth = rng.random_range(0.4..0.6);
        let hs = rng.random_range(1.6..2.1);
        // North wall shelf always; west and east sometimes.
        obs.push(Obstacle::new(
            Shelf,
            rng.random_range(0.0..1.0),
            d - depth,
            w - rng.random_range(0.0..1.5),
            d,
            hs,
        ));
        if rng.random_bool(0.7) {
            obs.push(Obstacle::new(Shelf, 0.0, rng.random_range(1.2..2.0), depth, d - 1.2, hs));
        }
        if rng.random_bool(0.5) {
            obs.push(Obstacle::new(Shelf, w - depth, rng.random_range(1.5..2.5), w, d - 1.5, hs));
        }
        // Gondolas.
        let along_x = rng.random_bool(0.5);
        let aisle = rng.random_range(1.2..2.0);
        let gw = rng.random_range(0.6..1.0);
        let gh = rng.random_range(1.2..1.8);
        let (span_lo, span_hi) = if along_x { (2.0, d - 1.6) } else { (1.6, w - 1.6) };
        let (len_lo, len_hi) = if along_x { (1.6, w - 1.6) } else { (2.4, d - 1.6) };
        if len_hi - len_lo > 2.0 {
            let l0 = len_lo + rng.random_range(0.0..0.6);
            let l1 = len_hi - rng.random_range(0.0..0.6);
            let mut c = span_lo + aisle * 0.5;
            while c + gw < span_hi {
                if along_x {
                    obs.push(Obstacle::new(Shelf, l0, c, l1, c + gw, gh));
                } else {
                    obs.push(Obstacle::new(Shelf, c, l0, c + gw, l1, gh));
                }
                c += gw + aisle;
            }
        }
        // Counter near the south wall, away from the dock.
        let dock_x = rng.random_range(w * 0.55..w - 0.8);
        let cx = rng.random_range(0.8..(dock_x - 2.6).max(1.0));
        obs.push(Obstacle::new(Counter, cx, 0.7, cx + rng.random_range(1.0..1.8), 1.3, 0.95));
        let mut store = Store {
            name: format!("random-{seed}"),
            boundary,
            ceiling_height_m: rng.random_range(2.7..3.5),
            obstacles: Vec::new(),
            products: Vec::new(),
            dock: Dock { x: dock_x, y: 0.3, yaw: std::f64::consts::FRAC_PI_2 },
            wall_color: hsv_to_rgb(rng.random_range(0.0..1.0), rng.random_range(0.03..0.15), 0.92),
        };
        // Keep only obstacles that leave the robot a way round (0.6 m from every other one).
        for o in obs {
            let ok = store.obstacles.iter().all(|q: &Obstacle| {
                let gap_x = (o.min.x - q.max.x).max(q.min.x - o.max.x);
                let gap_y = (o.min.y - q.max.y).max(q.min.y - o.max.y);
                gap_x.max(gap_y) > 0.6
            });
            if ok
                && o.max.x <= w
                && o.max.y <= d
                && o.max.x - o.min.x > 0.3
                && o.max.y - o.min.y > 0.3
            {
                store.obstacles.push(o);
            }
        }
        store.fill_products(rng);
        Some(store)
    }
}

// ---- the TOML format -------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoreFile {
    name: String,
    #[serde(default = "default_ceiling")]
    ceiling_height_m: f64,
    boundary: Vec<[f64; 2]>,
    dock: DockFile,
    #[serde(default)]
    wall_color: Option<[u8; 3]>,
    #[serde(default)]
    obstacle: Vec<ObstacleFile>,
    #[serde(default)]
    product: Vec<ProductFile>,
    /// Also fill every exposed face with generated products (default: only when no product is listed).
    #[serde(default)]
    auto_products: bool,
}

fn default_ceiling() -> f64 {
    3.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DockFile {
    x: f64,
    y: f64,
    yaw_deg: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObstacleFile {
    kind: ObstacleKind,
    min: [f64; 2],
    max: [f64; 2],
    height_m: f64,
    #[serde(default)]
    color: Option<[u8; 3]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProductFile {
    name: String,
    obstacle: usize,
    face: Face,
    along_m: f64,
    z_m: f64,
    #[serde(default = "default_pw")]
    width_m: f64,
    #[serde(default = "default_ph")]
    height_m: f64,
    #[serde(default)]
    color: Option<[u8; 3]>,
}

fn default_pw() -> f64 {
    0.25
}
fn default_ph() -> f64 {
    0.2
}

// ---- geometry ---------------------------------------------------------------------------------

/// Signed area (positive when counter-clockwise).
pub fn polygon_area(p: &[Point2<f64>]) -> f64 {
    let n = p.len();
    (0..n).map(|i| p[i].x * p[(i + 1) % n].y - p[(i + 1) % n].x * p[i].y).sum::<f64>() * 0.5
}

/// Even-odd point-in-polygon test.
pub fn point_in_polygon(q: Point2<f64>, p: &[Point2<f64>]) -> bool {
    let n = p.len();
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (p[i], p[j]);
        if (a.y > q.y) != (b.y > q.y) && q.x < (b.x - a.x) * (q.y - a.y) / (b.y - a.y) + a.x {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// Distance from `p` to segment `ab`.
pub fn segment_distance(p: Point2<f64>, a: Point2<f64>, b: Point2<f64>) -> f64 {
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

fn cross(a: Vector2<f64>, b: Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

/// Proper or touching intersection of segments `ab` and `cd`.
pub fn segments_intersect(a: Point2<f64>, b: Point2<f64>, c: Point2<f64>, d: Point2<f64>) -> bool {
    let d1 = cross(b - a, c - a);
    let d2 = cross(b - a, d - a);
    let d3 = cross(d - c, a - c);
    let d4 = cross(d - c, b - c);
    ((d1 > 0.0) != (d2 > 0.0)) && ((d3 > 0.0) != (d4 > 0.0))
}

/// HSV (all in 0..1) to sRGB bytes.
pub fn hsv_to_rgb(h: f64, s: f64, v: f64) -> [u8; 3] {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match i as i32 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [(r * 255.0).round() as u8, (g * 255.0).round() as u8, (b * 255.0).round() as u8]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_are_valid_and_sized() {
        for name in BUILTIN_NAMES {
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
