//! The store map on a synthetic store: 60 products on four shelf lines of a 20 m × 12 m store,
//! runs that see each product with an independent error, each run's map moved by a small rigid
//! error of its own (the dock frame's), some products missed and some misnamed.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use piggyback_store_map::align::{AlignConfig, Named, align};
use piggyback_store_map::persist::Maps;
use piggyback_store_map::{Rigid2, RunInput, RunItem, Shot, Status, StoreConfig, StoreMap, View};

/// (name, x, y) of the store's products.
fn products() -> Vec<(String, f64, f64)> {
    let mut v = Vec::new();
    for (l, y) in [1.0, 4.0, 7.0, 10.0].into_iter().enumerate() {
        for k in 0..15 {
            v.push((format!("product {}", 15 * l + k), 1.0 + 1.3 * k as f64, y));
        }
    }
    v
}

/// A seeded uniform in [-1, 1).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

/// A run's map: each product at `motion⁻¹` of its place (the run's frame) with an error of
/// about `sigma` m, every `miss`-th one not seen; the captures along the shelf lines (no
/// sightings linked to them: the run's view is not learnt).
fn run_of(
    products: &[(String, f64, f64)],
    motion: Rigid2,
    sigma: f64,
    seed: u64,
    miss: usize,
) -> (Vec<RunItem>, Vec<Shot>) {
    let mut rng = Rng(seed);
    // the inverse motion
    let (s, c) = motion.yaw.sin_cos();
    let inv = |x: f64, y: f64| {
        let (dx, dy) = (x - motion.tx, y - motion.ty);
        (c * dx + s * dy, -s * dx + c * dy)
    };
    let items = products
        .iter()
        .enumerate()
        .filter(|(k, _)| miss == 0 || !(k + seed as usize).is_multiple_of(miss))
        .map(|(_, (n, x, y))| {
            let (x, y) = inv(*x, *y);
            // a triangular error of σ `sigma` per axis
            let e = |r: &mut Rng| sigma * 1.5f64.sqrt() * (r.next() + r.next());
            RunItem {
                name: n.clone(),
                x: x + e(&mut rng),
                y: y + e(&mut rng),
                spread_m: 0.1,
                pictures: 4,
                sku: String::new(),
                shots: Vec::new(),
            }
        })
        .collect();
    let mut caps = Vec::new();
    for y in [2.5, 5.5, 8.5] {
        let mut x = 0.0;
        while x < 21.0 {
            let (cx, cy) = inv(x, y);
            caps.push(Shot { x: cx, y: cy, yaw: -motion.yaw });
            x += 1.0;
        }
    }
    (items, caps)
}

fn named(v: &[RunItem]) -> Vec<Named<'_>> {
    v.iter().map(|i| Named { name: &i.name, x: i.x, y: i.y }).collect()
}

#[test]
fn a_run_is_aligned_by_its_products_despite_misses_and_wrong_names() {
    let p = products();
    let store: Vec<RunItem> = p
        .iter()
        .map(|(n, x, y)| RunItem {
            name: n.clone(),
            x: *x,
            y: *y,
            spread_m: 0.1,
            pictures: 1,
            sku: String::new(),
            shots: Vec::new(),
        })
        .collect();
    let truth = Rigid2 { yaw: 20f64.to_radians(), tx: 3.0, ty: -1.0 };
    let (mut run, _) = run_of(&p, truth, 0.05, 3, 6);
    // five boxes named as another product
    for k in 0..5 {
        run[4 * k].name = format!("product {}", (4 * k + 17) % 60);
    }
    let a = align(&named(&run), &named(&store), &AlignConfig::default()).unwrap();
    let m = a.motion;
    assert!((m.yaw - truth.yaw).abs() < 0.3f64.to_radians(), "{m:?}");
    assert!((m.tx - truth.tx).abs() < 0.05 && (m.ty - truth.ty).abs() < 0.05, "{m:?}");
    assert!(a.inliers.len() >= run.len() - 6, "{} of {}", a.inliers.len(), run.len());
    assert!(a.rms_m < 0.1, "{}", a.rms_m);
}

#[test]
fn a_run_of_another_store_is_kept_apart() {
    let p = products();
    let mut store = StoreMap::new("s");
    let cfg = StoreConfig::default();
    let (items, caps) = run_of(&p, Rigid2::IDENTITY, 0.05, 1, 0);
    store.update(
        &RunInput { run_id: "a", t_ns: 1, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    // the same products, stocked elsewhere: shuffled places
    let mut other = p.clone();
    let n = other.len();
    for k in 0..n {
        let j = (k * 37 + 11) % n;
        let (xk, yk) = (other[k].1, other[k].2);
        (other[k].1, other[k].2) = (other[j].1, other[j].2);
        (other[j].1, other[j].2) = (xk, yk);
    }
    let (items, caps) = run_of(&other, Rigid2::IDENTITY, 0.05, 2, 0);
    let before = store.clone();
    let u = store.update(
        &RunInput { run_id: "b", t_ns: 2, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    assert!(u.alignment.is_none(), "{u:?}");
    assert!(u.reason.contains("kept apart"), "{}", u.reason);
    assert!(u.changes.is_empty());
    assert_eq!(store.items, before.items, "nothing merged");
    assert_eq!((store.runs, store.kept_apart), (1, 1));
}

/// Mean distance of the store map's items from their true places.
fn error(store: &StoreMap, p: &[(String, f64, f64)]) -> f64 {
    let e: Vec<f64> = store
        .items
        .iter()
        .filter_map(|i| p.iter().find(|q| q.0 == i.name).map(|q| (q.1 - i.x).hypot(q.2 - i.y)))
        .collect();
    e.iter().sum::<f64>() / e.len() as f64
}

#[test]
fn the_store_maps_error_falls_as_runs_come() {
    let p = products();
    let cfg = StoreConfig::default();
    let mut store = StoreMap::new("s");
    let mut errs = Vec::new();
    for k in 0..5u64 {
        // the dock frame of each run off by a little, the first's too (about no motion on
        // average: each run's dock frame is as good as any other's)
        let frames = [
            (1.5, 0.15, -0.1),
            (-2.0, -0.2, 0.1),
            (1.0, 0.1, 0.2),
            (-1.5, -0.1, -0.15),
            (0.5, 0.05, -0.05),
        ];
        let (yaw, tx, ty) = frames[k as usize];
        let m = Rigid2 { yaw: f64::to_radians(yaw), tx, ty };
        let (items, caps) = run_of(&p, m, 0.25, 100 + k, 9);
        let u = store.update(
            &RunInput {
                run_id: &format!("r{k}"),
                t_ns: k,
                items: &items,
                captures: &caps,
                aisles: None,
            },
            &cfg,
        );
        assert!(u.alignment.is_some(), "run {k}: {}", u.reason);
        // nothing moved: false alarms at most 5 % of the items the run saw (issue 26)
        let false_alarms: Vec<_> = u
            .changes
            .iter()
            .filter(|c| !matches!(c.kind, Status::Confirmed | Status::New))
            .collect();
        assert!(false_alarms.len() * 20 <= items.len(), "run {k}: {false_alarms:?}");
        errs.push(error(&store, &p));
    }
    println!("store map error after each run: {errs:.3?}");
    assert!(errs[4] <= errs[0] / 2.0, "{errs:?}");
    assert!(errs[4] < 0.3, "{errs:?}");
    assert!(store.items.len() <= p.len() + 3, "{} items", store.items.len());
    assert!(store.items.iter().all(|i| i.spread_m() < 0.3), "spread falls as runs come");
}

#[test]
fn moved_missing_and_new_products_are_reported() {
    let mut p = products();
    let cfg = StoreConfig::default();
    let mut store = StoreMap::new("s");
    let run = |p: &[(String, f64, f64)], k: u64| run_of(p, Rigid2::IDENTITY, 0.1, k, 0);
    // day 1, twice: every product confirmed
    for (id, k) in [("r1", 1), ("r1b", 11)] {
        let (items, caps) = run(&p, k);
        store.update(
            &RunInput { run_id: id, t_ns: k, items: &items, captures: &caps, aisles: None },
            &cfg,
        );
    }
    // day 2: product 3 moved 2.6 m along its shelf, product 20 gone, "oat milk" new
    p[3].1 += 2.6;
    let gone = p.remove(20);
    p.push(("oat milk".into(), 5.0, 4.0));
    let (items, caps) = run(&p, 2);
    let u = store.update(
        &RunInput { run_id: "r2", t_ns: 2, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    let kinds = |k: Status| u.changes.iter().filter(move |c| c.kind == k).map(|c| c.name.clone());
    assert_eq!(kinds(Status::Moved).collect::<Vec<_>>(), ["product 3"]);
    assert_eq!(kinds(Status::New).collect::<Vec<_>>(), ["oat milk"]);
    // missing only after two runs that covered its place
    assert_eq!(kinds(Status::Missing).count(), 0);
    let moved = u.changes.iter().find(|c| c.kind == Status::Moved).unwrap();
    assert!((moved.distance_m - 2.6).abs() < 0.3, "{moved:?}");
    let (items, caps) = run(&p, 3);
    let u = store.update(
        &RunInput { run_id: "r3", t_ns: 3, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    let missing: Vec<&str> =
        u.changes.iter().filter(|c| c.kind == Status::Missing).map(|c| c.name.as_str()).collect();
    assert_eq!(missing, [gone.0.as_str()]);
    let it = store.items.iter().find(|i| i.name == "product 3").unwrap();
    assert_eq!(it.status, Status::Confirmed);
    assert!((it.x - p[3].1).abs() < 0.3, "{it:?}");
}

#[test]
fn the_store_map_survives_a_restart() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join("store.redb");
    let p = products();
    let mut store = StoreMap::new("store-12");
    let (items, caps) = run_of(&p, Rigid2::IDENTITY, 0.1, 5, 0);
    store.update(
        &RunInput { run_id: "r1", t_ns: 7, items: &items, captures: &caps, aisles: None },
        &StoreConfig::default(),
    );
    {
        let maps = Maps::open(&path).unwrap();
        assert_eq!(maps.get("store-12").unwrap(), None);
        maps.put(&store).unwrap();
    }
    let maps = Maps::open(&path).unwrap();
    assert_eq!(maps.get("store-12").unwrap(), Some(store));
    assert_eq!(maps.get("store-13").unwrap(), None);
}

/// The dock frames of five runs (yaw °, x, y).
const FRAMES: [(f64, f64, f64); 5] = [
    (1.5, 0.15, -0.1),
    (-2.0, -0.2, 0.1),
    (1.0, 0.1, 0.2),
    (-1.5, -0.1, -0.15),
    (0.5, 0.05, -0.05),
];

/// The store map of runs `k` of [`FRAMES`] with these item errors (k, σ per axis in m).
fn runs_of(runs: &[(usize, f64)]) -> StoreMap {
    let p = products();
    let cfg = StoreConfig::default();
    let mut store = StoreMap::new("s");
    for &(k, sigma) in runs {
        let (yaw, tx, ty) = FRAMES[k];
        let m = Rigid2 { yaw: yaw.to_radians(), tx, ty };
        let (items, caps) = run_of(&p, m, sigma, 200 + k as u64, 9);
        let id = format!("r{k}");
        let run =
            RunInput { run_id: &id, t_ns: k as u64, items: &items, captures: &caps, aisles: None };
        let u = store.update(&run, &cfg);
        assert!(u.alignment.is_some(), "run {k}: {}", u.reason);
    }
    store
}

#[test]
fn a_run_whose_poses_were_off_weighs_less_the_first_too() {
    let p = products();
    let good: Vec<(usize, f64)> = (1..5).map(|k| (k, 0.2)).collect();
    let four_good = error(&runs_of(&good), &p);
    // the first run 0.8 m off, then the same four: it is not taken as the truth, the runs
    // after it find it out
    let store = runs_of(&[&[(0, 0.8)], good.as_slice()].concat());
    let bad_first = error(&store, &p);
    // the plain mean of all five would be √(0.8² + 4·0.2²)/5 = 0.18 m per axis against the
    // four good runs' 0.1 m
    let plain = runs_of(&[(0, 0.2), (1, 0.2), (2, 0.2), (3, 0.2), (4, 0.2)]);
    let sigmas: Vec<f64> = store.fused.iter().map(|f| f.sigma_m).collect();
    println!(
        "four good runs: {four_good:.3} m; the first run 0.8 m off, then those four: {bad_first:.3} m (five good: {:.3} m); runs' σ {sigmas:.2?}",
        error(&plain, &p)
    );
    assert!(sigmas[1..].iter().all(|s| *s < sigmas[0] / 2.0), "{sigmas:?}");
    assert!(bad_first < 1.15 * four_good, "{bad_first} against {four_good}");
}

#[test]
fn an_item_one_run_saw_in_one_picture_is_unconfirmed_then_dropped_one_seen_in_many_goes_missing() {
    let p = products();
    let cfg = StoreConfig::default();
    let mut store = StoreMap::new("s");
    let (mut items, caps) = run_of(&p, Rigid2::IDENTITY, 0.1, 1, 0);
    // a misnamed box seen once, and a product seen in six pictures that is then taken away
    items.push(RunItem {
        name: "tomato soup".into(),
        x: 3.0,
        y: 1.1,
        spread_m: 0.1,
        pictures: 1,
        sku: String::new(),
        shots: Vec::new(),
    });
    items.push(RunItem {
        name: "rye bread".into(),
        x: 6.0,
        y: 4.1,
        spread_m: 0.1,
        pictures: 6,
        sku: String::new(),
        shots: Vec::new(),
    });
    // and a product new to the store, in two pictures, that the next run sees again
    let oat_milk = RunItem {
        name: "oat milk".into(),
        x: 9.0,
        y: 7.1,
        spread_m: 0.1,
        pictures: 2,
        sku: String::new(),
        shots: Vec::new(),
    };
    items.push(oat_milk.clone());
    store.update(
        &RunInput { run_id: "r0", t_ns: 0, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    // what one run saw in fewer than `min_pictures` pictures is unconfirmed, in the message too
    let unconfirmed = |store: &StoreMap| -> Vec<String> {
        let m = piggyback_store_map::stage::map_pb(store);
        m.items.iter().filter(|i| i.tentative).map(|i| i.name.clone()).collect()
    };
    assert_eq!(unconfirmed(&store), ["tomato soup", "oat milk"]);
    let mut dropped = 0;
    let mut missing = Vec::new();
    for k in 1..=2u64 {
        let (mut items, caps) = run_of(&p, Rigid2::IDENTITY, 0.1, 1 + k, 0);
        items.push(oat_milk.clone());
        let id = format!("r{k}");
        let u = store.update(
            &RunInput { run_id: &id, t_ns: k, items: &items, captures: &caps, aisles: None },
            &cfg,
        );
        dropped += u.dropped;
        missing
            .extend(u.changes.iter().filter(|c| c.kind == Status::Missing).map(|c| c.name.clone()));
    }
    assert_eq!(dropped, 1);
    assert!(store.items.iter().all(|i| i.name != "tomato soup"));
    assert_eq!(missing, ["rye bread"]);
    assert_eq!(store.items.len(), p.len() + 2);
    assert!(unconfirmed(&store).is_empty(), "seen again: confirmed");
}

/// With the store's aisles, a capture covers only the places of its own aisle: a product
/// behind the shelf of the aisle the robot drove (2.1 m away, within `coverage_m`) is not
/// reported missing because the robot did not go down its aisle; without them it is.
#[test]
fn with_aisles_a_capture_does_not_cover_a_place_behind_a_shelf() {
    let d = tempfile::tempdir().unwrap();
    let file = d.path().join("aisles.csv");
    std::fs::write(
        &file,
        "aisle,front_x,front_y,back_x,back_y,reach_m\nA,0,2.3,20,2.3,1.5\nB,0,5,20,5,1.5\n",
    )
    .unwrap();
    let aisles = piggyback_store_map::aisles::Aisles::from_csv(&file).unwrap();
    // aisle A's products at y = 1, aisle B's at y = 4.4 (the shelf between them)
    let item = |name: String, x: f64, y: f64| RunItem {
        name,
        x,
        y,
        spread_m: 0.1,
        pictures: 4,
        sku: String::new(),
        shots: Vec::new(),
    };
    let a: Vec<RunItem> =
        (0..12).map(|k| item(format!("a{k}"), 1.0 + 1.5 * k as f64, 1.0)).collect();
    let b: Vec<RunItem> =
        (0..12).map(|k| item(format!("b{k}"), 1.0 + 1.5 * k as f64, 4.4)).collect();
    let lane =
        |y: f64| -> Vec<Shot> { (0..20).map(|x| Shot { x: f64::from(x), y, yaw: 0.0 }).collect() };
    let both: Vec<RunItem> = a.iter().chain(&b).cloned().collect();
    let all_lanes: Vec<Shot> = lane(2.3).into_iter().chain(lane(5.0)).collect();
    let cfg = StoreConfig::default();
    for with in [None, Some(&aisles)] {
        let mut store = StoreMap::new("s");
        for k in 0..2 {
            let run = RunInput {
                run_id: &format!("r{k}"),
                t_ns: k,
                items: &both,
                captures: &all_lanes,
                aisles: with,
            };
            store.update(&run, &cfg);
        }
        // two runs down aisle A only: B's products are not seen
        let only_a = lane(2.3);
        let mut missing = 0;
        for k in 2..4 {
            let run = RunInput {
                run_id: &format!("r{k}"),
                t_ns: k,
                items: &a,
                captures: &only_a,
                aisles: with,
            };
            let u = store.update(&run, &cfg);
            missing += u.changes.iter().filter(|c| c.kind == Status::Missing).count();
        }
        if with.is_some() {
            assert_eq!(missing, 0, "aisle B was not driven: nothing of it is missing");
        } else {
            assert_eq!(missing, b.len(), "without aisles, 2.1 m covers the place behind the shelf");
        }
    }
}

/// One product the first run mapped twice — two clusters of one name 0.4 m apart, and a variant
/// of another's name beside it — is one item once a run sees it once: merged, and neither copy
/// is reported missing. A box the first run named as a product seen elsewhere is dropped, not
/// reported missing, once runs see that name at its own place only.
#[test]
fn a_product_the_map_held_twice_is_merged_and_a_misnamed_box_is_dropped_not_missing() {
    let p = products();
    let cfg = StoreConfig::default();
    // a plural the captioner says: alike, the store map's association takes it for the name
    assert!(piggyback_mapping::names::similarity("product 7", "products 7") >= 0.85);
    let mut store = StoreMap::new("s");
    let (mut items, caps) = run_of(&p, Rigid2::IDENTITY, 0.05, 1, 0);
    let extra = |name: &str, x: f64, y: f64| RunItem {
        name: name.into(),
        x,
        y,
        spread_m: 0.1,
        pictures: 4,
        sku: String::new(),
        shots: Vec::new(),
    };
    // product 5 at (7.5, 1): a second cluster; product 7 at (10.1, 1): a variant beside it;
    // a box at (3.6, 7) named "product 40" (whose place is (7.5, 7))
    items.push(extra("product 5", 7.5, 1.4));
    items.push(extra("products 7", 10.1, 1.4));
    items.push(extra("product 40", 3.6, 7.0));
    let u = store.update(
        &RunInput { run_id: "r0", t_ns: 0, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    assert_eq!(store.items.len(), p.len() + 3, "{}", u.reason);
    let (mut merged, mut dropped, mut missing) = (false, 0, Vec::new());
    for k in 1..=3u64 {
        let (items, caps) = run_of(&p, Rigid2::IDENTITY, 0.05, 1 + k, 0);
        let id = format!("r{k}");
        let u = store.update(
            &RunInput { run_id: &id, t_ns: k, items: &items, captures: &caps, aisles: None },
            &cfg,
        );
        merged |= u.reason.contains("2 items the map held twice merged");
        dropped += u.dropped;
        missing
            .extend(u.changes.iter().filter(|c| c.kind == Status::Missing).map(|c| c.name.clone()));
    }
    assert!(merged, "the two copies are merged in the first run that sees the product once");
    assert_eq!(missing, Vec::<String>::new());
    assert_eq!(dropped, 1, "the misnamed box");
    assert_eq!(store.items.len(), p.len());
    for n in ["product 5", "product 7", "product 40"] {
        let it: Vec<_> = store.items.iter().filter(|i| i.name == n).collect();
        let q = p.iter().find(|q| q.0 == n).unwrap();
        assert_eq!(it.len(), 1, "{n}");
        assert!((it[0].x - q.1).hypot(it[0].y - q.2) < 0.3, "{n}: {:?}", it[0]);
    }
}

/// The bearings a run's pictures saw products at, learnt: a camera looking left (90°) with a
/// field of ±25° gives a band about 90° that holds them, and no bearing on the right.
#[test]
fn a_runs_view_is_the_band_of_bearings_its_pictures_saw_products_at() {
    let shot = Shot { x: 1.0, y: 2.0, yaw: 0.3 };
    let seen: Vec<(Shot, (f64, f64))> = (0..50)
        .map(|k| {
            let b = 0.3 + 90f64.to_radians() + (-25.0 + f64::from(k)).to_radians();
            (shot, (1.0 + 2.0 * b.cos(), 2.0 + 2.0 * b.sin()))
        })
        .collect();
    let v = View::learn(seen.iter().copied()).unwrap();
    assert!((v.centre.to_degrees() - 89.0).abs() < 0.5, "{v:?}");
    // the 0.5th and 99.5th percentiles of -24..24° about the mean, widened by the margin
    let lo = v.lo.to_degrees() + View::MARGIN.to_degrees();
    let hi = v.hi.to_degrees() - View::MARGIN.to_degrees();
    assert!((lo + 24.0).abs() < 1.01 && (hi - 24.0).abs() < 1.01, "{lo} {hi}");
    let at = |deg: f64| {
        let b = 0.3 + deg.to_radians();
        v.sees(&shot, 1.0 + b.cos(), 2.0 + b.sin())
    };
    assert!(at(90.0) && at(70.0) && at(110.0));
    assert!(!at(-90.0) && !at(0.0) && !at(180.0));
    assert_eq!(View::learn(seen[..View::MIN_SIGHTINGS - 1].iter().copied()), None);
}

/// A phone that looks left, on a robot driving a lane between two shelves: the runs that drove
/// the lane both ways saw both shelves; two runs that drove it one way only saw the left one.
/// The right shelf's products, 1.5 m from every picture, are not reported missing: the run's
/// view (learnt from what its pictures saw) never had them. Without the pictures linked to
/// what they saw, the view is not known and the distance alone calls them covered.
#[test]
fn a_place_outside_the_runs_view_is_not_covered() {
    let cfg = StoreConfig::default();
    let left: Vec<(String, f64)> =
        (0..12).map(|k| (format!("l{k}"), 1.0 + 1.5 * k as f64)).collect();
    let right: Vec<(String, f64)> =
        (0..12).map(|k| (format!("r{k}"), 1.0 + 1.5 * k as f64)).collect();
    // a lane at y = 2.5; the left shelf (driving +x) at y = 4, the right one at y = 1
    let lane = |yaw: f64| -> Vec<Shot> {
        (0..40).map(|x| Shot { x: 0.5 * f64::from(x), y: 2.5, yaw }).collect()
    };
    // what the camera sees: 90° ± 40° from the heading, within 2.5 m
    let seen_by = |caps: &[Shot], x: f64, y: f64| -> Vec<usize> {
        (0..caps.len())
            .filter(|&k| {
                let c = caps[k];
                let b =
                    ((y - c.y).atan2(x - c.x) - c.yaw - std::f64::consts::FRAC_PI_2).sin().asin();
                let ahead = ((y - c.y).atan2(x - c.x) - c.yaw).sin() > 0.0;
                ahead && b.abs() <= 40f64.to_radians() && (c.x - x).hypot(c.y - y) <= 2.5
            })
            .collect()
    };
    let run = |ways: &[f64], linked: bool| -> (Vec<RunItem>, Vec<Shot>) {
        let caps: Vec<Shot> = ways.iter().flat_map(|w| lane(*w)).collect();
        let mut items = Vec::new();
        for (names, y) in [(&left, 4.0), (&right, 1.0)] {
            for (n, x) in names {
                let shots = seen_by(&caps, *x, y);
                if shots.is_empty() {
                    continue;
                }
                items.push(RunItem {
                    name: n.clone(),
                    x: *x,
                    y,
                    spread_m: 0.1,
                    pictures: shots.len() as u32,
                    sku: String::new(),
                    shots: if linked { shots } else { Vec::new() },
                });
            }
        }
        (items, caps)
    };
    for linked in [true, false] {
        let mut store = StoreMap::new("s");
        for k in 0..2 {
            let (items, caps) = run(&[0.0, std::f64::consts::PI], linked);
            assert_eq!(items.len(), 24, "both ways: both shelves");
            let id = format!("both{k}");
            store.update(
                &RunInput { run_id: &id, t_ns: k, items: &items, captures: &caps, aisles: None },
                &cfg,
            );
        }
        let mut missing = 0;
        for k in 2..4 {
            let (items, caps) = run(&[0.0], linked);
            assert!(items.iter().all(|i| i.name.starts_with('l')), "one way: the left shelf only");
            let id = format!("one{k}");
            let u = store.update(
                &RunInput { run_id: &id, t_ns: k, items: &items, captures: &caps, aisles: None },
                &cfg,
            );
            assert!(u.alignment.is_some(), "{}", u.reason);
            missing += u.changes.iter().filter(|c| c.kind == Status::Missing).count();
        }
        if linked {
            assert_eq!(missing, 0, "the right shelf was never in the view");
        } else {
            assert_eq!(missing, right.len(), "without the view, 1.5 m covers the right shelf");
        }
    }
}

/// Two products a catalog tells apart by SKU, alike by name and side by side ("product 7" and
/// "products 7", 0.4 m apart): the later runs see the first only, and the second is not taken
/// for its variant — neither merged into it nor seen as it — but goes missing.
#[test]
fn two_skus_are_two_products_however_alike_their_names() {
    let p = products();
    let cfg = StoreConfig::default();
    let mut store = StoreMap::new("s");
    let with_sku = |mut items: Vec<RunItem>| {
        for i in &mut items {
            i.sku = format!("sku-{}", i.name);
        }
        items
    };
    let (items, caps) = run_of(&p, Rigid2::IDENTITY, 0.05, 1, 0);
    let mut items = with_sku(items);
    items.push(RunItem {
        name: "products 7".into(),
        x: 10.1,
        y: 1.4,
        spread_m: 0.1,
        pictures: 4,
        sku: "sku-7b".into(),
        shots: Vec::new(),
    });
    store.update(
        &RunInput { run_id: "r0", t_ns: 0, items: &items, captures: &caps, aisles: None },
        &cfg,
    );
    let mut missing = Vec::new();
    for k in 1..=2u64 {
        let (items, caps) = run_of(&p, Rigid2::IDENTITY, 0.05, 1 + k, 0);
        let items = with_sku(items);
        let id = format!("r{k}");
        let u = store.update(
            &RunInput { run_id: &id, t_ns: k, items: &items, captures: &caps, aisles: None },
            &cfg,
        );
        assert!(!u.reason.contains("merged"), "{}", u.reason);
        missing
            .extend(u.changes.iter().filter(|c| c.kind == Status::Missing).map(|c| c.name.clone()));
    }
    assert_eq!(missing, ["products 7"]);
    assert_eq!(store.items.len(), p.len() + 1);
}
