//! Coverage planning the way commercial robot vacuums clean: leave the dock, an edge pass along
//! the walls (and round whatever stands against them), boustrophedon lanes over the rest of the
//! floor (spacing and direction drawn per run), planned transits between lane blocks, and the
//! way home to the dock. Or, with [`Pattern::Bounce`], the way the cheapest robots clean: no
//! map, straight ahead until the bumper meets something, a turn on the spot to a random heading
//! away from it, straight ahead again ([`Planner::bounce`]).
//!
//! Free space is the store's exact clearance field ([`Store::clearance`]); transits use 8-connected
//! A* on a 5 cm grid of that field, shortened by line-of-sight string pulling against the exact
//! field, so every planned segment keeps the robot's radius plus a margin off walls and shelves.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{Point2, Vector2};
use serde::Serialize;

use crate::store::{ROBOT_RADIUS_M, Store};

/// Clearance kept on transits and lanes (robot radius plus a margin), metres.
pub const TRANSIT_CLEARANCE_M: f64 = ROBOT_RADIUS_M + 0.03;
/// Clearance of the edge pass (the robot skims walls with its side brush), metres.
pub const EDGE_CLEARANCE_M: f64 = ROBOT_RADIUS_M + 0.02;
/// How far in front of the dock the robot turns round before backing on.
pub const DOCK_APPROACH_M: f64 = 0.6;

/// What a leg of the route is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LegKind {
    Undock,
    Edge,
    Lane,
    Hop,
    Transit,
    Return,
    Dock,
    /// A straight run of the random-bounce pattern, ending in the bumper's contact (forward),
    /// or the short back-off after it (reverse).
    Bounce,
}

/// How the robot covers the floor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pattern {
    /// Edge pass, then boustrophedon lanes (the default).
    #[default]
    Lanes,
    /// Random bounce: straight until a bump, a turn on the spot by a random angle away from
    /// the obstacle, straight again (no edge pass, no lanes).
    Bounce,
}

impl Pattern {
    pub fn is_lanes(&self) -> bool {
        *self == Pattern::Lanes
    }
}

impl std::str::FromStr for Pattern {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "lanes" => Ok(Pattern::Lanes),
            "bounce" => Ok(Pattern::Bounce),
            _ => Err(format!("{s:?}: expected lanes or bounce")),
        }
    }
}

impl std::fmt::Display for Pattern {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Pattern::Lanes => "lanes",
            Pattern::Bounce => "bounce",
        })
    }
}

/// Largest turn away from the surface normal of what the bumper hit, rad (85°): the new
/// heading is uniform within ± this of the normal, so the turn itself is 95°–265°.
pub const BOUNCE_SPREAD_RAD: f64 = 85.0 * std::f64::consts::PI / 180.0;
/// A bounce heading is redrawn (up to [`BOUNCE_TRIES`] times) while its free run is shorter.
pub const BOUNCE_MIN_RUN_M: f64 = 0.5;
/// Draws of a bounce heading before the longest run drawn is taken.
pub const BOUNCE_TRIES: usize = 12;

/// A polyline the robot drives, turning in place at corners.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Leg {
    pub kind: LegKind,
    pub points: Vec<Point2<f64>>,
    /// Driven backwards (onto the dock).
    pub reverse: bool,
}

/// Drawn per run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlanParams {
    pub lane_spacing_m: f64,
    pub lane_direction_rad: f64,
    /// Edge pass direction.
    pub edge_ccw: bool,
    /// Coverage pattern (left out of the metadata when [`Pattern::Lanes`], so lane runs'
    /// metadata stays as it was).
    #[serde(skip_serializing_if = "Pattern::is_lanes")]
    pub pattern: Pattern,
}

/// Clearance field sampled on a grid, with A*.
pub struct Grid {
    origin: Point2<f64>,
    res: f64,
    nx: usize,
    ny: usize,
    clear: Vec<f32>,
}

impl Grid {
    pub fn new(store: &Store, res: f64) -> Self {
        let (lo, hi) = store.bounds();
        let nx = ((hi.x - lo.x) / res).ceil() as usize + 1;
        let ny = ((hi.y - lo.y) / res).ceil() as usize + 1;
        let mut clear = vec![0f32; nx * ny];
        for j in 0..ny {
            for i in 0..nx {
                let p = Point2::new(lo.x + i as f64 * res, lo.y + j as f64 * res);
                clear[j * nx + i] = store.clearance(p) as f32;
            }
        }
        Self { origin: lo, res, nx, ny, clear }
    }

    fn idx(&self, p: Point2<f64>) -> Option<usize> {
        let i = ((p.x - self.origin.x) / self.res).round();
        let j = ((p.y - self.origin.y) / self.res).round();
        if i < 0.0 || j < 0.0 || i as usize >= self.nx || j as usize >= self.ny {
            return None;
        }
        Some(j as usize * self.nx + i as usize)
    }

    fn center(&self, k: usize) -> Point2<f64> {
        Point2::new(
            self.origin.x + (k % self.nx) as f64 * self.res,
            self.origin.y + (k / self.nx) as f64 * self.res,
        )
    }

    /// Nearest cell with clearance ≥ r to `p` (spiral search).
    fn nearest_free(&self, p: Point2<f64>, r: f64) -> Option<usize> {
        let k0 = self.idx(p)?;
        if f64::from(self.clear[k0]) >= r {
            return Some(k0);
        }
        let (i0, j0) = ((k0 % self.nx) as i64, (k0 / self.nx) as i64);
        for rad in 1..40i64 {
            let mut best: Option<(f64, usize)> = None;
            for dj in -rad..=rad {
                for di in -rad..=rad {
                    if di.abs() != rad && dj.abs() != rad {
                        continue;
                    }
                    let (i, j) = (i0 + di, j0 + dj);
                    if i < 0 || j < 0 || i as usize >= self.nx || j as usize >= self.ny {
                        continue;
                    }
                    let k = j as usize * self.nx + i as usize;
                    if f64::from(self.clear[k]) >= r {
                        let d = (self.center(k) - p).norm();
                        if best.is_none_or(|(bd, _)| d < bd) {
                            best = Some((d, k));
                        }
                    }
                }
            }
            if let Some((_, k)) = best {
                return Some(k);
            }
        }
        None
    }

    /// Shortest 8-connected path from `a` to `b` keeping clearance `r`, string-pulled against
    /// the store's exact clearance. `None` when `b` cannot be reached.
    pub fn astar(
        &self,
        store: &Store,
        a: Point2<f64>,
        b: Point2<f64>,
        r: f64,
    ) -> Option<Vec<Point2<f64>>> {
        if segment_free(store, a, b, r) {
            return Some(vec![a, b]);
        }
        let s = self.nearest_free(a, r)?;
        let g = self.nearest_free(b, r)?;
        let n = self.nx * self.ny;
        let mut cost = vec![f64::INFINITY; n];
        let mut came = vec![usize::MAX; n];
        let mut heap = BinaryHeap::new();
        let goal = self.center(g);
        cost[s] = 0.0;
        heap.push(Reverse((0u64, s)));
        let steps: [(i64, i64, f64); 8] = [
            (1, 0, 1.0),
            (-1, 0, 1.0),
            (0, 1, 1.0),
            (0, -1, 1.0),
            (1, 1, std::f64::consts::SQRT_2),
            (1, -1, std::f64::consts::SQRT_2),
            (-1, 1, std::f64::consts::SQRT_2),
            (-1, -1, std::f64::consts::SQRT_2),
        ];
        while let Some(Reverse((_, k))) = heap.pop() {
            if k == g {
                break;
            }
            let (i, j) = ((k % self.nx) as i64, (k / self.nx) as i64);
            for (di, dj, w) in steps {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni as usize >= self.nx || nj as usize >= self.ny {
                    continue;
                }
                let m = nj as usize * self.nx + ni as usize;
                if f64::from(self.clear[m]) < r {
                    continue;
                }
                // A mild preference for open floor keeps transits off the shelves.
                let near = (r + 0.25 - f64::from(self.clear[m])).max(0.0);
                let c = cost[k] + w * self.res * (1.0 + 2.0 * near);
                if c < cost[m] {
                    cost[m] = c;
                    came[m] = k;
                    let h = (self.center(m) - goal).norm();
                    heap.push(Reverse(((c + h).to_bits(), m)));
                }
            }
        }
        if !cost[g].is_finite() {
            return None;
        }
        let mut cells = vec![g];
        let mut k = g;
        while k != s {
            k = came[k];
            cells.push(k);
        }
        cells.reverse();
        let mut raw: Vec<Point2<f64>> = Vec::with_capacity(cells.len() + 2);
        raw.push(a);
        raw.extend(cells.iter().map(|&k| self.center(k)));
        raw.push(b);
        Some(string_pull(store, &raw, r * 0.98))
    }
}

impl Grid {
    /// Path length from every cell to `goal` keeping clearance `r` (Dijkstra, 8-connected);
    /// infinite where unreachable.
    pub fn distance_field(&self, goal: Point2<f64>, r: f64) -> Vec<f64> {
        let n = self.nx * self.ny;
        let mut dist = vec![f64::INFINITY; n];
        let Some(g) = self.nearest_free(goal, r) else { return dist };
        let mut heap = BinaryHeap::new();
        dist[g] = 0.0;
        heap.push(Reverse((0u64, g)));
        while let Some(Reverse((db, k))) = heap.pop() {
            let d = f64::from_bits(db);
            if d > dist[k] {
                continue;
            }
            let (i, j) = ((k % self.nx) as i64, (k / self.nx) as i64);
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni as usize >= self.nx || nj as usize >= self.ny {
                    continue;
                }
                let m = nj as usize * self.nx + ni as usize;
                if f64::from(self.clear[m]) < r {
                    continue;
                }
                let step =
                    if di != 0 && dj != 0 { std::f64::consts::SQRT_2 } else { 1.0 } * self.res;
                if d + step < dist[m] {
                    dist[m] = d + step;
                    heap.push(Reverse(((d + step).to_bits(), m)));
                }
            }
        }
        dist
    }

    /// A field's value at the free cell nearest to `p`.
    pub fn field_at(&self, field: &[f64], p: Point2<f64>, r: f64) -> f64 {
        self.nearest_free(p, r).map_or(f64::INFINITY, |k| field[k] + (self.center(k) - p).norm())
    }
}

impl Grid {
    /// The outer boundary of the free region (clearance ≥ `r`) that contains `seed`: the path
    /// of a robot following walls, and whatever stands against them, at distance `r`.
    /// Moore-neighbour tracing on the grid, then Douglas–Peucker to 1.5 cm. Counter-clockwise.
    pub fn wall_contour(&self, seed: Point2<f64>, r: f64) -> Option<Vec<Point2<f64>>> {
        let n = self.nx * self.ny;
        let s0 = self.nearest_free(seed, r)?;
        // Flood fill (4-connected) the region holding the seed.
        let mut inside = vec![false; n];
        let mut stack = vec![s0];
        inside[s0] = true;
        while let Some(k) = stack.pop() {
            let (i, j) = ((k % self.nx) as i64, (k / self.nx) as i64);
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni as usize >= self.nx || nj as usize >= self.ny {
                    continue;
                }
                let m = nj as usize * self.nx + ni as usize;
                if !inside[m] && f64::from(self.clear[m]) >= r {
                    inside[m] = true;
                    stack.push(m);
                }
            }
        }
        // Lowest row, leftmost cell: on the outer boundary, with its south neighbour outside.
        let start = (0..n).find(|&k| inside[k])?;
        let off: [(i64, i64); 8] =
            [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];
        let is_in = |i: i64, j: i64| {
            i >= 0
                && j >= 0
                && (i as usize) < self.nx
                && (j as usize) < self.ny
                && inside[j as usize * self.nx + i as usize]
        };
        let (si, sj) = ((start % self.nx) as i64, (start / self.nx) as i64);
        let (mut ci, mut cj) = (si, sj);
        let mut back = 6usize; // index in `off` of the backtrack (outside) cell, seen from the current cell
        let mut cells: Vec<(i64, i64)> = vec![(ci, cj)];
        let mut second: Option<(i64, i64)> = None;
        for _ in 0..4 * n {
            // Counter-clockwise round the current cell from the backtrack.
            let mut found = None;
            for step in 1..=8 {
                let d = (back + step) % 8;
                let (ni, nj) = (ci + off[d].0, cj + off[d].1);
                if is_in(ni, nj) {
                    let prev = (back + step - 1) % 8;
                    found = Some((ni, nj, (ci + off[prev].0, cj + off[prev].1)));
                    break;
                }
            }
            let Some((ni, nj, (bi, bj))) = found else { break };
            if (ci, cj) == (si, sj) && second == Some((ni, nj)) {
                cells.pop();
                break;
            }
            if second.is_none() {
                second = Some((ni, nj));
            }
            let rel = (bi - ni, bj - nj);
            back = off.iter().position(|&o| o == rel).unwrap_or(6);
            ci = ni;
            cj = nj;
            cells.push((ci, cj));
        }
        let mut pts: Vec<Point2<f64>> = cells
            .iter()
            .map(|&(i, j)| {
                Point2::new(
                    self.origin.x + i as f64 * self.res,
                    self.origin.y + j as f64 * self.res,
                )
            })
            .collect();
        if pts.len() < 4 {
            return None;
        }
        if crate::store::polygon_area(&pts) < 0.0 {
            pts.reverse();
        }
        let mut closed = pts.clone();
        closed.push(pts[0]);
        let mut simple = douglas_peucker(&closed, 0.015);
        simple.pop();
        Some(simple)
    }
}

/// Douglas–Peucker simplification of an open polyline to tolerance `eps`.
pub fn douglas_peucker(p: &[Point2<f64>], eps: f64) -> Vec<Point2<f64>> {
    if p.len() < 3 {
        return p.to_vec();
    }
    let mut keep = vec![false; p.len()];
    keep[0] = true;
    keep[p.len() - 1] = true;
    let mut stack = vec![(0usize, p.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        let mut best = (0.0, 0usize);
        for i in a + 1..b {
            let d = crate::store::segment_distance(p[i], p[a], p[b]);
            if d > best.0 {
                best = (d, i);
            }
        }
        if best.0 > eps {
            keep[best.1] = true;
            stack.push((a, best.1));
            stack.push((best.1, b));
        }
    }
    p.iter().zip(keep).filter_map(|(q, k)| k.then_some(*q)).collect()
}

/// True when a disc of radius `r` swept from `a` to `b` touches nothing.
pub fn segment_free(store: &Store, a: Point2<f64>, b: Point2<f64>, r: f64) -> bool {
    let len = (b - a).norm();
    let n = (len / 0.02).ceil().max(1.0) as usize;
    (0..=n).all(|i| store.is_free(a + (b - a) * (i as f64 / n as f64), r))
}

fn string_pull(store: &Store, raw: &[Point2<f64>], r: f64) -> Vec<Point2<f64>> {
    let mut out = vec![raw[0]];
    let mut i = 0;
    while i + 1 < raw.len() {
        let mut j = raw.len() - 1;
        while j > i + 1 && !segment_free(store, raw[i], raw[j], r) {
            j -= 1;
        }
        out.push(raw[j]);
        i = j;
    }
    out
}

/// The walls' outline moved inward by `d` (each wall offset, neighbours intersected).
pub fn inset_polygon(poly: &[Point2<f64>], d: f64) -> Vec<Point2<f64>> {
    let n = poly.len();
    let line = |i: usize| {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        let t = (b - a).normalize();
        let nrm = Vector2::new(-t.y, t.x); // left of a counter-clockwise wall = inside
        (a + nrm * d, t)
    };
    (0..n)
        .map(|i| {
            let (p1, t1) = line((i + n - 1) % n);
            let (p2, t2) = line(i);
            let den = t1.x * t2.y - t1.y * t2.x;
            if den.abs() < 1e-9 {
                return p2;
            }
            let w = p2 - p1;
            let s = (w.x * t2.y - w.y * t2.x) / den;
            p1 + t1 * s
        })
        .collect()
}

/// The dock pose's position and the approach point in front of it.
pub fn dock_points(store: &Store) -> (Point2<f64>, Point2<f64>) {
    let d = Point2::new(store.dock.x, store.dock.y);
    let h = Vector2::new(store.dock.yaw.cos(), store.dock.yaw.sin());
    (d, d + h * DOCK_APPROACH_M)
}

/// Plans the run's first pass: undock, edge pass, lanes. The return home is planned by the
/// driver when the pass ends or time runs short ([`Planner::return_home`]).
pub struct Planner<'a> {
    pub store: &'a Store,
    pub grid: Grid,
}

impl<'a> Planner<'a> {
    pub fn new(store: &'a Store) -> Self {
        Self { store, grid: Grid::new(store, 0.05) }
    }

    fn transit(&self, a: Point2<f64>, b: Point2<f64>, kind: LegKind) -> Option<Leg> {
        let pts = self.grid.astar(self.store, a, b, TRANSIT_CLEARANCE_M)?;
        Some(Leg { kind, points: pts, reverse: false })
    }

    /// Undock and edge pass: once round the free region's outer boundary at
    /// [`EDGE_CLEARANCE_M`] from walls and wall-standing furniture.
    pub fn edge_pass(&self, params: &PlanParams) -> Vec<Leg> {
        let (dock, approach) = dock_points(self.store);
        let mut legs =
            vec![Leg { kind: LegKind::Undock, points: vec![dock, approach], reverse: false }];
        let Some(mut ring) = self.grid.wall_contour(approach, EDGE_CLEARANCE_M) else {
            return legs;
        };
        if !params.edge_ccw {
            ring.reverse();
        }
        let start = (0..ring.len())
            .min_by(|&i, &j| (ring[i] - approach).norm().total_cmp(&(ring[j] - approach).norm()))
            .unwrap_or(0);
        ring.rotate_left(start);
        ring.push(ring[0]);
        if let Some(l) = self.transit(approach, ring[0], LegKind::Transit) {
            legs.push(l);
        }
        legs.push(Leg { kind: LegKind::Edge, points: ring, reverse: false });
        legs
    }

    /// Boustrophedon lanes at `params`' direction and spacing, starting near `from`.
    pub fn lanes(&self, params: &PlanParams, from: Point2<f64>) -> Vec<Leg> {
        let r = TRANSIT_CLEARANCE_M;
        let u = Vector2::new(params.lane_direction_rad.cos(), params.lane_direction_rad.sin());
        let v = Vector2::new(-u.y, u.x);
        let proj = |p: &Point2<f64>| (p.coords.dot(&u), p.coords.dot(&v));
        let (mut ulo, mut uhi, mut vlo, mut vhi) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for p in &self.store.boundary {
            let (a, b) = proj(p);
            ulo = ulo.min(a);
            uhi = uhi.max(a);
            vlo = vlo.min(b);
            vhi = vhi.max(b);
        }
        let at = |a: f64, b: f64| Point2::from(u * a + v * b);
        // Free intervals along each lane.
        let mut intervals: Vec<(usize, f64, f64)> = Vec::new(); // (lane, u0, u1)
        let s = params.lane_spacing_m;
        let nl = ((vhi - vlo - 2.0 * r) / s).floor().max(0.0) as usize + 1;
        let step = 0.02;
        for k in 0..nl {
            let vb = vlo + r + k as f64 * s;
            let mut start: Option<f64> = None;
            let mut a = ulo;
            while a <= uhi + step {
                let free = a <= uhi && self.store.is_free(at(a, vb), r);
                match (free, start) {
                    (true, None) => start = Some(a),
                    (false, Some(s0)) => {
                        if a - step - s0 >= 0.25 {
                            intervals.push((k, s0, a - step));
                        }
                        start = None;
                    }
                    _ => {}
                }
                a += step;
            }
        }
        let mut done = vec![false; intervals.len()];
        let mut legs = Vec::new();
        let mut cur = from;
        let lane_v = |k: usize| vlo + r + k as f64 * s;
        let mut dir: i64 = 1;
        loop {
            // Nearest remaining interval end.
            let mut best: Option<(f64, usize, bool)> = None;
            for (i, &(k, u0, u1)) in intervals.iter().enumerate() {
                if done[i] {
                    continue;
                }
                for (end, uu) in [(false, u0), (true, u1)] {
                    let d = (at(uu, lane_v(k)) - cur).norm();
                    if best.is_none_or(|(bd, _, _)| d < bd) {
                        best = Some((d, i, end));
                    }
                }
            }
            let Some((_, mut i, mut from_hi)) = best else { break };
            let start = {
                let (k, u0, u1) = intervals[i];
                at(if from_hi { u1 } else { u0 }, lane_v(k))
            };
            match self.transit(cur, start, LegKind::Transit) {
                Some(l) if l.points.len() > 1 && (start - cur).norm() > 0.02 => legs.push(l),
                Some(_) => {}
                None => {
                    done[i] = true;
                    continue;
                }
            }
            // Sweep direction: towards the side with more undone lanes next to this one.
            let k0 = intervals[i].0 as i64;
            let has = |kk: i64| {
                intervals.iter().enumerate().any(|(j, iv)| !done[j] && j != i && iv.0 as i64 == kk)
            };
            dir = if has(k0 + dir) {
                dir
            } else if has(k0 - dir) {
                -dir
            } else {
                dir
            };
            // Follow lanes while the next one overlaps.
            loop {
                let (k, u0, u1) = intervals[i];
                done[i] = true;
                let (ua, ub) = if from_hi { (u1, u0) } else { (u0, u1) };
                let a = at(ua, lane_v(k));
                let b = at(ub, lane_v(k));
                legs.push(Leg { kind: LegKind::Lane, points: vec![a, b], reverse: false });
                cur = b;
                let nk = k as i64 + dir;
                if nk < 0 {
                    break;
                }
                let next = intervals
                    .iter()
                    .enumerate()
                    .filter(|(j, iv)| !done[*j] && iv.0 as i64 == nk)
                    .min_by(|(_, x), (_, y)| {
                        let dx = (ub.clamp(x.1, x.2) - ub).abs();
                        let dy = (ub.clamp(y.1, y.2) - ub).abs();
                        dx.total_cmp(&dy)
                    });
                let Some((j, &(nk_u, n0, n1))) = next else { break };
                let uc = ub.clamp(n0, n1);
                if (uc - ub).abs() > 0.4 {
                    break;
                }
                let hop_to = at(uc, lane_v(nk_u));
                if !segment_free(self.store, b, hop_to, r * 0.98) {
                    break;
                }
                legs.push(Leg { kind: LegKind::Hop, points: vec![b, hop_to], reverse: false });
                i = j;
                // Continue from the end nearest to where we are, i.e. back the other way.
                from_hi = (n1 - uc).abs() < (uc - n0).abs();
                // Move the lane start to the hop point.
                intervals[j] = if from_hi { (nk_u, n0, uc) } else { (nk_u, uc, n1) };
            }
        }
        legs
    }

    /// The undock leg alone: off the dock to the approach point in front of it.
    pub fn undock(&self) -> Leg {
        let (dock, approach) = dock_points(self.store);
        Leg { kind: LegKind::Undock, points: vec![dock, approach], reverse: false }
    }

    /// How far a robot at `p` can drive along `u` before its bumper meets a wall or an
    /// obstacle (the clearance falls below `r`), metres, to the millimetre. The first 5 cm may
    /// start up to 1 cm inside `r` (the robot has just backed off a contact at `r`).
    pub fn free_run(&self, p: Point2<f64>, u: Vector2<f64>, r: f64) -> f64 {
        let (lo, hi) = self.store.bounds();
        let max = (hi - lo).norm() + 1.0;
        let blocked = |s: f64| {
            let c = self.store.clearance(p + u * s);
            c < r - 0.01 || (s > 0.05 && c < r)
        };
        let step = 0.02;
        let mut s = 0.0;
        while s < max && !blocked(s + step) {
            s += step;
        }
        // Bisection within the last step.
        let (mut a, mut b) = (s, s + step);
        while b - a > 0.001 {
            let m = 0.5 * (a + b);
            if blocked(m) {
                b = m;
            } else {
                a = m;
            }
        }
        a
    }

    /// Outward unit normal of the clearance field at `p` (the direction away from the nearest
    /// wall or obstacle), or `None` where it is flat.
    fn clearance_normal(&self, p: Point2<f64>) -> Option<Vector2<f64>> {
        let h = 0.01;
        let c = |dx: f64, dy: f64| self.store.clearance(p + Vector2::new(dx, dy));
        let g = Vector2::new(c(h, 0.0) - c(-h, 0.0), c(0.0, h) - c(0.0, -h));
        (g.norm() > 1e-6).then(|| g.normalize())
    }

    /// Random-bounce coverage from `from`, where the robot faces `facing` (rad, `map`): drive
    /// straight until the bumper meets a wall or an obstacle (clearance [`TRANSIT_CLEARANCE_M`],
    /// the same the planned transits keep, so the impact's overshoot of a couple of centimetres
    /// stays clear), back off `backoff_m`, turn on the spot to a heading drawn uniform within
    /// ±[`BOUNCE_SPREAD_RAD`] of the surface normal there (a turn of 95°–265° from the heading
    /// into the obstacle; redrawn while the free run ahead is under [`BOUNCE_MIN_RUN_M`]),
    /// and drive again, until `length_m` has been driven. The first heading is drawn the same
    /// way round the normal of whatever is within 10 cm of the bumper at `from`, or round
    /// `facing` in open floor. Every heading comes from `rng`.
    pub fn bounce(
        &self,
        from: Point2<f64>,
        facing: f64,
        length_m: f64,
        backoff_m: f64,
        rng: &mut impl rand::Rng,
    ) -> Vec<Leg> {
        let r = TRANSIT_CLEARANCE_M;
        let mut legs = Vec::new();
        let mut p = from;
        let mut normal =
            if self.store.clearance(p) < r + 0.1 { self.clearance_normal(p) } else { None }
                .unwrap_or_else(|| Vector2::new(facing.cos(), facing.sin()));
        let mut driven = 0.0;
        while driven < length_m {
            let base = normal.y.atan2(normal.x);
            let mut best: Option<(f64, Vector2<f64>)> = None;
            for _ in 0..BOUNCE_TRIES {
                let h = base + rng.random_range(-BOUNCE_SPREAD_RAD..BOUNCE_SPREAD_RAD);
                let u = Vector2::new(h.cos(), h.sin());
                let run = self.free_run(p, u, r);
                if best.is_none_or(|(b, _)| run > b) {
                    best = Some((run, u));
                }
                if run >= BOUNCE_MIN_RUN_M {
                    break;
                }
            }
            let Some((run, u)) = best else { break };
            if run < 0.05 {
                tracing::debug!(x = p.x, y = p.y, "bounce: boxed in, ending the pattern");
                break;
            }
            let hit = p + u * run;
            legs.push(Leg { kind: LegKind::Bounce, points: vec![p, hit], reverse: false });
            let back = hit - u * backoff_m;
            legs.push(Leg { kind: LegKind::Bounce, points: vec![hit, back], reverse: true });
            driven += run + backoff_m;
            normal = self.clearance_normal(hit).unwrap_or(-u);
            // A normal pointing on into the obstacle (a corner's cusp) is no way out.
            if normal.dot(&u) > 0.0 {
                normal = -u;
            }
            p = back;
        }
        legs
    }

    /// The way home from `from`: transit to the approach point, then back onto the dock.
    /// The turn round in front of the dock is added by the driver.
    pub fn return_home(&self, from: Point2<f64>) -> Option<Vec<Leg>> {
        let (dock, approach) = dock_points(self.store);
        let mut legs = Vec::new();
        if (approach - from).norm() > 0.02 {
            legs.push(self.transit(from, approach, LegKind::Return)?);
        }
        legs.push(Leg { kind: LegKind::Dock, points: vec![approach, dock], reverse: true });
        Some(legs)
    }

    /// Length of a leg list, metres.
    pub fn length(legs: &[Leg]) -> f64 {
        legs.iter().flat_map(|l| l.points.windows(2).map(|w| (w[1] - w[0]).norm())).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::{BUILTIN_NAMES, EXTRA_BUILTIN_NAMES, builtin};

    #[test]
    fn plans_cover_and_stay_clear() {
        for name in BUILTIN_NAMES.iter().chain(EXTRA_BUILTIN_NAMES) {
            let store = builtin(name).unwrap();
            let p = Planner::new(&store);
            let params = PlanParams {
                lane_spacing_m: 0.3,
                lane_direction_rad: 0.1,
                edge_ccw: true,
                pattern: Pattern::Lanes,
            };
            let mut legs = p.edge_pass(&params);
            let end = *legs.last().unwrap().points.last().unwrap();
            legs.extend(p.lanes(&params, end));
            let end = *legs.last().unwrap().points.last().unwrap();
            legs.extend(p.return_home(end).unwrap());
            for l in &legs {
                for w in l.points.windows(2) {
                    let r = match l.kind {
                        LegKind::Edge => ROBOT_RADIUS_M,
                        LegKind::Undock | LegKind::Dock => ROBOT_RADIUS_M,
                        _ => TRANSIT_CLEARANCE_M * 0.97,
                    };
                    assert!(segment_free(&store, w[0], w[1], r), "{name}: {:?} {w:?}", l.kind);
                }
            }
            let lane_len: f64 = Planner::length(
                &legs.iter().filter(|l| l.kind == LegKind::Lane).cloned().collect::<Vec<_>>(),
            );
            // Lanes at 0.3 m spacing sweep most of the free floor.
            let swept = lane_len * 0.3;
            assert!(
                swept > 0.5 * store.free_area_m2(),
                "{name}: swept {swept:.1} of {:.1} m²",
                store.free_area_m2()
            );
        }
    }

    #[test]
    fn bounce_runs_stay_clear_and_spread() {
        use rand::SeedableRng;
        for name in BUILTIN_NAMES.iter().chain(EXTRA_BUILTIN_NAMES) {
            let store = builtin(name).unwrap();
            let p = Planner::new(&store);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            let (_, approach) = dock_points(&store);
            let legs = p.bounce(approach, store.dock.yaw, 150.0, 0.05, &mut rng);
            assert!(Planner::length(&legs) >= 150.0, "{name}: {}", Planner::length(&legs));
            let mut z = nalgebra::Complex::new(0.0, 0.0);
            let mut n = 0.0;
            for l in &legs {
                let (a, b) = (l.points[0], l.points[1]);
                assert!(segment_free(&store, a, b, TRANSIT_CLEARANCE_M - 0.011), "{name}: {a} {b}");
                if !l.reverse {
                    // Each run ends at the bumper's contact.
                    assert!((store.clearance(b) - TRANSIT_CLEARANCE_M).abs() < 0.003, "{name}");
                    let h = (b - a).y.atan2((b - a).x);
                    z += nalgebra::Complex::from_polar((b - a).norm(), 4.0 * h);
                    n += (b - a).norm();
                }
            }
            let conc = z.norm() / n;
            assert!(conc < 0.3, "{name}: concentration {conc:.2}");
        }
    }
}
