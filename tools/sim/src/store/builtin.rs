//! The built-in store layouts.

use nalgebra::Point2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;

/// Names of the built-in layouts.
pub const BUILTIN_NAMES: &[&str] = &["small-shop", "parallel-aisles", "l-shape", "open-floor"];

/// Built-in layouts that `--batch` never draws by itself (so adding them changed no batch):
/// name them with `--store`.
pub const EXTRA_BUILTIN_NAMES: &[&str] = &["diagonal-aisles"];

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
        // Walls at 45° to the shelves: a 10 × 10 m square turned 45° in `map`, gondolas (and
        // the floor's tiles) along `map` x and y, with a cross aisle; the dock on the
        // south-west wall, facing north-east into the room.
        "diagonal-aisles" => {
            let h = 10.0 * std::f64::consts::FRAC_1_SQRT_2;
            let mut obs = Vec::new();
            // The middle gondola and its neighbours, split by a 1.4 m cross aisle at y = h.
            for (dx, y0) in [(0.0, h - 5.3), (-2.2, 3.95), (2.2, 3.95)] {
                let xc = h + dx;
                obs.push(o(Shelf, xc - 0.45, y0, xc + 0.45, h - 0.7, 1.6));
                obs.push(o(Shelf, xc - 0.45, h + 0.7, xc + 0.45, 2.0 * h - y0, 1.6));
            }
            obs.push(o(Shelf, h - 4.85, h - 0.9, h - 3.95, h + 0.9, 1.6));
            obs.push(o(Island, h + 3.95, h - 0.9, h + 4.85, h + 0.9, 0.9));
            let off = 0.3 * std::f64::consts::FRAC_1_SQRT_2;
            (
                vec![
                    Point2::new(h, 0.0),
                    Point2::new(2.0 * h, h),
                    Point2::new(h, 2.0 * h),
                    Point2::new(0.0, h),
                ],
                obs,
                Dock { x: h - 1.6 + off, y: 1.6 + off, yaw: std::f64::consts::FRAC_PI_4 },
                [228, 232, 226],
                3.0,
            )
        }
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
