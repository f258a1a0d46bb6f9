//! Product names and colours, and their placement on the exposed shelf faces.

use nalgebra::{Point3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::*;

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
