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

/// One change of a store's products between two days (`simulate --day K`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DayChange {
    /// The day it happened (1: between day 0, the store as built, and day 1).
    pub day: u32,
    /// `"moved"`, `"removed"` or `"added"`.
    pub kind: &'static str,
    pub name: String,
    /// Where it was (moved, removed), `map` frame, m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub from: Option<[f64; 2]>,
    /// Where it is (moved, added), m.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub to: Option<[f64; 2]>,
}

/// The store's products on a later day: what changed since day 0, day by day (the
/// `store_day` of the `piggyback.sim` metadata).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StoreDay {
    pub day: u32,
    pub changes: Vec<DayChange>,
}

impl Store {
    /// The store's products on day `day` (0: as built): each day about 3 % of the products are
    /// moved (two products more than 1.5 m apart swap places: restocked elsewhere), 2 % removed,
    /// and as many new ones stocked where the removed ones were; drawn from the store's name and
    /// the day alone, so every run of a day sees the same store whatever its seed.
    pub fn apply_days(&mut self, day: u32) -> StoreDay {
        use rand::SeedableRng;
        let xy = |p: &Product| [p.position.x, p.position.y];
        let mut changes = Vec::new();
        let mut used: std::collections::BTreeSet<String> =
            self.products.iter().map(|p| p.name.clone()).collect();
        let mut unused: Vec<String> = BRANDS
            .iter()
            .flat_map(|b| ITEMS.iter().map(move |i| format!("{b} {i}")))
            .filter(|n| !used.contains(n))
            .collect();
        for d in 1..=day {
            let seed =
                fnv1a(self.name.as_bytes()) ^ u64::from(d).wrapping_mul(0x9e37_79b9_7f4a_7c15);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = self.products.len();
            if n < 4 {
                break;
            }
            let (moves, removes) = ((n * 3 / 200).max(1), (n / 50).max(1));
            let mut touched = std::collections::BTreeSet::new();
            for _ in 0..moves {
                for _try in 0..20 {
                    let (i, j) = (rng.random_range(0..n), rng.random_range(0..n));
                    let far = (self.products[i].position - self.products[j].position).xy().norm();
                    if i == j || far < 1.5 || touched.contains(&i) || touched.contains(&j) {
                        continue;
                    }
                    let (a, b) = (xy(&self.products[i]), xy(&self.products[j]));
                    let pi = self.products[i].clone();
                    let pj = self.products[j].clone();
                    for (k, to) in [(i, &pj), (j, &pi)] {
                        let p = &mut self.products[k];
                        (p.position, p.normal, p.obstacle, p.face) =
                            (to.position, to.normal, to.obstacle, to.face);
                    }
                    changes.push(DayChange {
                        day: d,
                        kind: "moved",
                        name: pi.name,
                        from: Some(a),
                        to: Some(b),
                    });
                    changes.push(DayChange {
                        day: d,
                        kind: "moved",
                        name: pj.name,
                        from: Some(b),
                        to: Some(a),
                    });
                    touched.extend([i, j]);
                    break;
                }
            }
            for _ in 0..removes {
                let candidates: Vec<usize> =
                    (0..self.products.len()).filter(|k| !touched.contains(k)).collect();
                let Some(&k) = candidates.get(rng.random_range(0..candidates.len().max(1))) else {
                    break;
                };
                let gone = self.products.remove(k);
                // indices past k shift down
                touched = touched.into_iter().map(|t| if t > k { t - 1 } else { t }).collect();
                changes.push(DayChange {
                    day: d,
                    kind: "removed",
                    name: gone.name.clone(),
                    from: Some(xy(&gone)),
                    to: None,
                });
                if unused.is_empty() {
                    continue;
                }
                let name = unused.remove(rng.random_range(0..unused.len()));
                used.insert(name.clone());
                let h = fnv1a(name.as_bytes());
                let new = Product {
                    name: name.clone(),
                    color: hsv_to_rgb((h % 1000) as f64 / 1000.0, 0.7, 0.85),
                    ..gone
                };
                changes.push(DayChange {
                    day: d,
                    kind: "added",
                    name,
                    from: None,
                    to: Some(xy(&new)),
                });
                touched.insert(self.products.len());
                self.products.push(new);
            }
        }
        StoreDay { day, changes }
    }
}

#[cfg(test)]
mod day_tests {
    #[test]
    fn a_day_changes_the_same_products_whatever_the_run_and_says_which() {
        let base = super::super::builtin("parallel-aisles").unwrap();
        let n = base.products.len();
        let mut a = base.clone();
        let day = a.apply_days(2);
        let mut b = super::super::builtin("parallel-aisles").unwrap();
        assert_eq!(b.apply_days(2), day, "drawn from the store and the day alone");
        assert_eq!(a.products, b.products);
        let count = |k: &str| day.changes.iter().filter(|c| c.kind == k).count();
        assert!(count("moved") >= 2 && count("removed") >= 2, "{day:?}");
        assert_eq!(count("added"), count("removed"));
        assert_eq!(a.products.len(), n);
        assert!(day.changes.iter().all(|c| c.day == 1 || c.day == 2));
        // each change as said: moved products where they went, removed ones gone, new ones in
        for c in &day.changes {
            let now = a.products.iter().find(|p| p.name == c.name);
            match c.kind {
                "removed" => assert!(
                    now.is_none()
                        || day.changes.iter().any(|x| x.name == c.name && x.kind != "removed"),
                    "{c:?}"
                ),
                "added" => assert!(now.is_some(), "{c:?}"),
                _ => {
                    let moved_again = day.changes.iter().filter(|x| x.name == c.name).count() > 1;
                    let p = now.unwrap();
                    let to = c.to.unwrap();
                    assert!(
                        moved_again || (p.position.x - to[0]).hypot(p.position.y - to[1]) < 1e-9,
                        "{c:?}"
                    );
                    let from = c.from.unwrap();
                    assert!((from[0] - to[0]).hypot(from[1] - to[1]) >= 1.5);
                }
            }
        }
        // day 0 is the store as built
        let mut c = base.clone();
        assert!(c.apply_days(0).changes.is_empty());
        assert_eq!(c.products, base.products);
    }
}
