//! Coverage patterns and store orientation, for the odometry's rectilinear-store heading prior:
//! a random-bounce run's straight segments point every which way, a lane run's lie on the
//! store's axes, turning the dock turns the truth's headings by the same angle (modulo 90°),
//! and the diagonal-aisles store is driven to the end and back onto the dock with either pattern.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::f64::consts::{FRAC_PI_2, PI, TAU};

use nalgebra::{Complex, Vector3};
use piggyback_sim::kinematics::PhoneState;
use piggyback_sim::sim::{CameraConfig, RobotTruth};
use piggyback_sim::{
    DockYawOffset, Pattern, RunParams, SimConfig, SimError, SimSummary, Simulation, Sink, store,
};

/// The truth (t s, x, y, yaw) of `base_link` in `world`, and the run's metadata `params`.
#[derive(Default)]
struct Collect {
    truth: Vec<(f64, f64, f64, f64)>,
    t0_ns: u64,
    params: String,
}

impl Sink for Collect {
    fn start(
        &mut self,
        params: &RunParams,
        _store: &piggyback_sim::Store,
        _products: &[(String, Vector3<f64>, Vector3<f64>)],
    ) -> Result<(), SimError> {
        self.t0_ns = params.t0_ns;
        self.params = serde_json::to_string(params).unwrap();
        Ok(())
    }
    fn truth(&mut self, t_ns: u64, r: &RobotTruth, _p: &PhoneState) -> Result<(), SimError> {
        self.truth.push(((t_ns - self.t0_ns) as f64 * 1e-9, r.x, r.y, r.yaw));
        Ok(())
    }
}

fn config(store_name: &str, seed: u64, minutes: f64, pattern: Pattern) -> SimConfig {
    let mut c = SimConfig::new(store::builtin(store_name).unwrap(), seed);
    c.minutes = Some(minutes);
    c.camera = CameraConfig { fps: 0, ..CameraConfig::default() };
    c.foxglove_truth = false;
    c.pattern = pattern;
    c
}

fn run(cfg: SimConfig) -> (SimSummary, Collect, Simulation) {
    let sim = Simulation::new(cfg).unwrap();
    let mut c = Collect::default();
    let s = sim.run(&mut c, &mut |_| {}).unwrap();
    (s, c, sim)
}

/// Headings (rad, `world`) of the straight segments: where the truth's yaw rate stays under
/// 0.1 rad/s and the robot moves (> 5 cm/s) for more than 3 s; each segment's circular mean.
/// The undock and dock legs (a segment that starts or ends within 0.7 m of the dock, the
/// origin of `world`) are left out: they follow the dock, not the store.
fn straight_headings(truth: &[(f64, f64, f64, f64)]) -> Vec<f64> {
    let n = truth.len();
    let w = 5; // ±0.1 s at 50 Hz
    let mut yaw = Vec::with_capacity(n);
    let mut acc = 0.0;
    for (i, s) in truth.iter().enumerate() {
        if i > 0 {
            let mut d = s.3 - truth[i - 1].3;
            d -= TAU * (d / TAU).round();
            acc += d;
        } else {
            acc = s.3;
        }
        yaw.push(acc);
    }
    let straight = |i: usize| {
        if i < w || i + w >= n {
            return false;
        }
        let dt = truth[i + w].0 - truth[i - w].0;
        let rate = (yaw[i + w] - yaw[i - w]) / dt;
        let dist = ((truth[i + w].1 - truth[i - w].1).powi(2)
            + (truth[i + w].2 - truth[i - w].2).powi(2))
        .sqrt();
        rate.abs() < 0.1 && dist / dt > 0.05
    };
    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        if !straight(i) {
            i += 1;
            continue;
        }
        let j0 = i;
        while i < n && straight(i) {
            i += 1;
        }
        let near_dock = |k: usize| truth[k].1.hypot(truth[k].2) < 0.7;
        if truth[i - 1].0 - truth[j0].0 > 3.0 && !near_dock(j0) && !near_dock(i - 1) {
            let z: Complex<f64> = (j0..i).map(|k| Complex::from_polar(1.0, truth[k].3)).sum();
            out.push(z.arg());
        }
    }
    out
}

/// mean(exp(4iθ)): its modulus is the headings' concentration on one pair of perpendicular
/// axes, its argument / 4 the axes' direction.
fn axis_moment(h: &[f64]) -> Complex<f64> {
    moment(h, 4.0)
}

/// mean(exp(kiθ)).
fn moment(h: &[f64], k: f64) -> Complex<f64> {
    h.iter().map(|&t| Complex::from_polar(1.0, k * t)).sum::<Complex<f64>>() / h.len() as f64
}

fn wrap(a: f64) -> f64 {
    a - TAU * ((a + PI) / TAU).floor()
}

/// A seed whose lanes follow the store's walls (the lane direction is drawn along the walls
/// ±3° for 70 % of seeds, anywhere for the rest).
fn axis_lane_seed(store_name: &str) -> u64 {
    axis_lane_seed_from(store_name, 0)
}

fn axis_lane_seed_from(store_name: &str, from: u64) -> u64 {
    (from..from + 100)
        .find(|&s| {
            let sim = Simulation::new(config(store_name, s, 1.0, Pattern::Lanes)).unwrap();
            let d = sim.params.plan.lane_direction_rad;
            (d - FRAC_PI_2 * (d / FRAC_PI_2).round()).abs() < 4f64.to_radians()
        })
        .unwrap()
}

fn docked(s: &SimSummary, what: &str) {
    assert_eq!(s.runs.len(), 1, "{what}: one run");
    assert!(s.end_offset_m < 0.05, "{what}: back on the dock ({:.3} m off)", s.end_offset_m);
}

#[test]
fn bounce_headings_spread_lane_headings_concentrate() {
    let seed = axis_lane_seed("small-shop");
    let (ls, lc, _) = run(config("small-shop", seed, 6.0, Pattern::Lanes));
    let (bs, bc, _) = run(config("small-shop", seed, 6.0, Pattern::Bounce));
    docked(&ls, "lanes");
    docked(&bs, "bounce");
    let lh = straight_headings(&lc.truth);
    let bh = straight_headings(&bc.truth);
    let (lz, bz) = (axis_moment(&lh), axis_moment(&bh));
    eprintln!(
        "small-shop seed {seed}: lanes {} segments |m4| {:.3}; bounce {} segments |m4| {:.3}",
        lh.len(),
        lz.norm(),
        bh.len(),
        bz.norm()
    );
    assert!(lh.len() >= 10 && bh.len() >= 10, "{} / {} segments", lh.len(), bh.len());
    assert!(lz.norm() > 0.8, "lanes: {:.3}", lz.norm());
    // On the store's axes: small-shop's walls run along `world` x and y (dock yaw 90°).
    assert!(wrap(lz.arg()).abs() < 4.0 * 4f64.to_radians(), "lanes' axes at {:.2} rad", lz.arg());
    assert!(bz.norm() < 0.5, "bounce: {:.3}", bz.norm());
    // The bounce's pattern is in the metadata; the lane run's metadata has no new keys.
    assert!(bc.params.contains("\"pattern\":\"bounce\""), "{}", bc.params);
    assert!(!lc.params.contains("pattern") && !lc.params.contains("dock_yaw"), "{}", lc.params);
}

#[test]
fn dock_yaw_offset_rotates_lane_headings() {
    let seed = axis_lane_seed("small-shop");
    let (_, base, _) = run(config("small-shop", seed, 6.0, Pattern::Lanes));
    let z0 = axis_moment(&straight_headings(&base.truth));
    for deg in [30.0, -17.0] {
        let mut cfg = config("small-shop", seed, 6.0, Pattern::Lanes);
        cfg.dock_yaw_offset = Some(DockYawOffset::Deg(deg));
        let (s, c, sim) = run(cfg);
        docked(&s, "turned dock");
        assert!(
            (sim.cfg.store.dock.yaw - (FRAC_PI_2 + f64::to_radians(deg))).abs() < 1e-9,
            "the store's dock is turned"
        );
        assert!(c.params.contains(&format!("\"dock_yaw_offset_deg\":{deg}")), "{}", c.params);
        let z = axis_moment(&straight_headings(&c.truth));
        // world = map turned by the dock's yaw: the headings turn by −deg (4θ by −4·deg).
        let shift = wrap(z.arg() - z0.arg()) / 4.0;
        let want = wrap(-4.0 * deg.to_radians()) / 4.0;
        eprintln!(
            "dock turned {deg}°: |m4| {:.3}, axes shifted {:.2}°",
            z.norm(),
            shift.to_degrees()
        );
        assert!(z.norm() > 0.8, "{deg}°: {:.3}", z.norm());
        assert!(
            (wrap(4.0 * (shift - want)) / 4.0).abs() < 3f64.to_radians(),
            "{deg}°: axes shifted {:.2}°, want {:.2}°",
            shift.to_degrees(),
            want.to_degrees()
        );
    }
}

#[test]
fn random_dock_yaw_is_drawn_within_45_deg_and_bad_turns_are_refused() {
    let mut seen = Vec::new();
    for seed in 0..5 {
        let mut cfg = config("small-shop", seed, 1.0, Pattern::Lanes);
        cfg.dock_yaw_offset = Some(DockYawOffset::Random);
        let a = Simulation::new(cfg.clone()).unwrap();
        let b = Simulation::new(cfg).unwrap();
        let d = a.params.dock_yaw_offset_deg.unwrap();
        assert_eq!(Some(d), b.params.dock_yaw_offset_deg, "deterministic");
        assert!(d.abs() <= 45.0, "{d}");
        // Nothing else shifts.
        let plain = Simulation::new(config("small-shop", seed, 1.0, Pattern::Lanes)).unwrap();
        assert_eq!(a.params.plan, plain.params.plan);
        assert_eq!(a.params.t0_ns, plain.params.t0_ns);
        seen.push(d);
    }
    assert!(seen.windows(2).any(|w| w[0] != w[1]), "{seen:?}");
    // Facing the wall is no dock.
    let mut cfg = config("small-shop", 0, 1.0, Pattern::Lanes);
    cfg.dock_yaw_offset = Some(DockYawOffset::Deg(180.0));
    let e = Simulation::new(cfg).err().unwrap().to_string();
    assert!(e.contains("dock"), "{e}");
}

#[test]
fn diagonal_store_lanes_and_bounce_complete_and_dock() {
    let s = store::builtin("diagonal-aisles").unwrap();
    s.validate("diagonal-aisles").unwrap();
    assert!(s.products.len() >= 40, "{} products", s.products.len());
    let seed = axis_lane_seed("diagonal-aisles");
    let (ls, lc, _) = run(config("diagonal-aisles", seed, 6.0, Pattern::Lanes));
    let (bs, bc, _) = run(config("diagonal-aisles", seed, 6.0, Pattern::Bounce));
    docked(&ls, "diagonal lanes");
    docked(&bs, "diagonal bounce");
    // The lanes follow `map`'s axes, i.e. the shelves; the edge pass follows the walls, at 45°
    // to them: a lane run's straight headings lie on two pairs of axes 45° apart, so the
    // 4-fold moment is low to medium (how much is edge pass) and the 8-fold one high.
    let lh = straight_headings(&lc.truth);
    let bh = straight_headings(&bc.truth);
    let (l4, l8, b4) = (axis_moment(&lh), moment(&lh, 8.0), axis_moment(&bh));
    eprintln!(
        "diagonal-aisles seed {seed}: lanes {} segments |m4| {:.3} |m8| {:.3}; bounce {} segments |m4| {:.3}",
        lh.len(),
        l4.norm(),
        l8.norm(),
        bh.len(),
        b4.norm()
    );
    assert!(lh.len() >= 5 && bh.len() >= 10, "{} / {} segments", lh.len(), bh.len());
    assert!(l8.norm() > 0.8, "diagonal lanes |m8|: {:.3}", l8.norm());
    // The dock faces north-east (yaw 45° in `map`): in `world` the walls lie on the axes and
    // the shelves at 45°, both on the 8-fold moment's axes at 0°.
    assert!(wrap(l8.arg()).abs() < 8.0 * 4f64.to_radians(), "axes at {:.2}", l8.arg());
    assert!(b4.norm() < 0.5, "diagonal bounce: {:.3}", b4.norm());
}

/// The statistics table of the crate README (`--ignored --nocapture`): |m4|/|m8|/segments/
/// duration for six seeds per store and pattern (lane seeds with lanes along the walls).
#[test]
#[ignore]
fn heading_statistics_table() {
    for st in ["small-shop", "parallel-aisles", "open-floor", "diagonal-aisles"] {
        for pat in [Pattern::Lanes, Pattern::Bounce] {
            let mut v = Vec::new();
            let mut seed = 0;
            for _ in 0..6 {
                if pat == Pattern::Lanes {
                    seed = axis_lane_seed_from(st, seed);
                }
                let (s, c, _) = run(config(st, seed, 6.0, pat));
                let h = straight_headings(&c.truth);
                v.push(format!(
                    "{:.2}/{:.2}/{}/{:.0}",
                    axis_moment(&h).norm(),
                    moment(&h, 8.0).norm(),
                    h.len(),
                    s.duration_s
                ));
                seed += 1;
            }
            eprintln!("{st} {pat}: {}", v.join(" "));
        }
    }
}
