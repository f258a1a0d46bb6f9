//! The procedural store generator (training-set diversity).

use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

impl Store {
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
