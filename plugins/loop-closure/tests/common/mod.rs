//! Synthetic runs: a boustrophedon ("lawnmower") coverage path that returns to its dock, and
//! an odometry estimate of it with a heading drift growing linearly in time.
#![allow(dead_code)]

use piggyback_proto::pb;

pub const RATE_HZ: f64 = 10.0;
const SPEED_MPS: f64 = 0.3;
const TURN_RADPS: f64 = std::f64::consts::FRAC_PI_2;

#[derive(Clone, Copy)]
enum Move {
    Straight(f64),
    Turn(f64),
}

/// Rows of `row_m` m along ±x, `rows` of them 1 m apart, then back along x = 0 to the dock
/// and a turn to face the way it left: (0, 0), yaw 0 at both ends. In-place turns at 90°/s,
/// straights at 0.3 m/s. With 14 rows of 10 m: 166 m, 581 s.
fn moves(rows: usize, row_m: f64) -> Vec<Move> {
    use std::f64::consts::FRAC_PI_2 as Q;
    let mut m = Vec::new();
    for r in 0..rows {
        m.push(Move::Straight(row_m));
        if r + 1 < rows {
            let s = if r % 2 == 0 { 1.0 } else { -1.0 };
            m.extend([Move::Turn(s * Q), Move::Straight(1.0), Move::Turn(s * Q)]);
        }
    }
    assert!(rows.is_multiple_of(2), "an even number of rows ends at x = 0");
    m.extend([Move::Turn(Q), Move::Straight((rows - 1) as f64), Move::Turn(Q)]);
    m
}

/// The true poses at 10 Hz, `(t_s, x, y, yaw unwrapped)`.
pub fn truth(rows: usize, row_m: f64) -> Vec<(f64, f64, f64, f64)> {
    let mv = moves(rows, row_m);
    // start pose and duration of each move
    let mut starts = Vec::new();
    let (mut x, mut y, mut yaw, mut t) = (0.0, 0.0, 0.0, 0.0);
    for m in &mv {
        let dur = match *m {
            Move::Straight(l) => l / SPEED_MPS,
            Move::Turn(a) => a.abs() / TURN_RADPS,
        };
        starts.push((t, x, y, yaw, dur, *m));
        match *m {
            Move::Straight(l) => {
                x += l * f64::cos(yaw);
                y += l * f64::sin(yaw);
            }
            Move::Turn(a) => yaw += a,
        }
        t += dur;
    }
    let end = t;
    let n = (end * RATE_HZ).floor() as usize;
    let mut out = Vec::with_capacity(n + 2);
    let mut j = 0;
    for k in 0..=n {
        let tk = k as f64 / RATE_HZ;
        while j + 1 < starts.len() && tk >= starts[j + 1].0 {
            j += 1;
        }
        out.push(pose_at(&starts[j], tk));
    }
    if out.last().map(|p| p.0) != Some(end) {
        out.push((end, x, y, yaw));
    }
    out
}

fn pose_at(s: &(f64, f64, f64, f64, f64, Move), t: f64) -> (f64, f64, f64, f64) {
    let (t0, x, y, yaw, dur, m) = *s;
    let u = ((t - t0) / dur).clamp(0.0, 1.0);
    match m {
        Move::Straight(l) => (t, x + u * l * f64::cos(yaw), y + u * l * f64::sin(yaw), yaw),
        Move::Turn(a) => (t, x, y, yaw + u * a),
    }
}

/// As `pb::Pose2D`s (yaw wrapped), with the covariance an odometry filter would report:
/// position variance growing by `q` m²/s, yaw entry a constant 0.05².
pub fn to_pb(poses: &[(f64, f64, f64, f64)], q: f64) -> Vec<pb::Pose2D> {
    poses
        .iter()
        .map(|&(t, x, y, yaw)| {
            let v = 1e-4 + q * t;
            pb::Pose2D {
                t_ns: (t * 1e9).round() as u64,
                x,
                y,
                yaw: piggyback_proto::geometry::wrap_angle(yaw),
                covariance: vec![v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, 0.05 * 0.05],
                frame_id: "odom".into(),
                yaw_rate_bias: None,
            }
        })
        .collect()
}

/// The odometry of `truth` with a heading error growing linearly to `drift_deg` at the end:
/// each true displacement rotated by the heading error at its time, the yaw likewise.
pub fn drifted(truth: &[(f64, f64, f64, f64)], drift_deg: f64) -> Vec<(f64, f64, f64, f64)> {
    let end = truth.last().map_or(1.0, |p| p.0);
    let mut out = Vec::with_capacity(truth.len());
    let (mut x, mut y) = (truth[0].1, truth[0].2);
    for (k, &(t, tx, ty, tyaw)) in truth.iter().enumerate() {
        let e = drift_deg.to_radians() * t / end;
        if k > 0 {
            let (dx, dy) = (tx - truth[k - 1].1, ty - truth[k - 1].2);
            let (s, c) = e.sin_cos();
            x += c * dx - s * dy;
            y += s * dx + c * dy;
        }
        out.push((t, x, y, tyaw + e));
    }
    out
}

/// RMS and max position error of `est` against `truth`, m.
pub fn errors(est: &[pb::Pose2D], truth: &[pb::Pose2D]) -> (f64, f64) {
    let mut s = 0.0;
    let mut m = 0.0f64;
    for (a, b) in est.iter().zip(truth) {
        let d = (a.x - b.x).hypot(a.y - b.y);
        s += d * d;
        m = m.max(d);
    }
    ((s / est.len() as f64).sqrt(), m)
}

/// RMS heading error, degrees.
pub fn yaw_rms_deg(est: &[pb::Pose2D], truth: &[pb::Pose2D]) -> f64 {
    let s: f64 = est
        .iter()
        .zip(truth)
        .map(|(a, b)| piggyback_proto::geometry::wrap_angle(a.yaw - b.yaw).powi(2))
        .sum();
    (s / est.len() as f64).sqrt().to_degrees()
}

/// The true path of [`long_run`].
pub fn long_truth(poses: usize) -> Vec<(f64, f64, f64, f64)> {
    let dur_s = poses as f64 / RATE_HZ;
    let rows = if dur_s <= 900.0 { 14 } else { 30 };
    // 2·rows turns of 1 s; straights: rows·row_m + 2·(rows − 1) m at 0.3 m/s
    let turns_s = 2.0 * rows as f64;
    let row_m = ((dur_s - turns_s) * SPEED_MPS - 2.0 * (rows - 1) as f64) / rows as f64;
    truth(rows, row_m)
}

/// A returning lawnmower run of about `poses` 10 Hz poses (for the bench; within a few poses),
/// drifted by 15° over the run: 14 rows for runs up to 15 min, 30 beyond, their length chosen
/// for the duration.
pub fn long_run(poses: usize) -> Vec<pb::Pose2D> {
    to_pb(&drifted(&long_truth(poses), 15.0), 1e-3)
}

/// What a forward camera sees of `products` `(name, x, y)` along the true path, once a second
/// (every 10th pose): each product within 3 m and ±70° of the heading, as a [`Sighting`] in
/// `base_link` with a uniform error of ±1 cm per axis; with the index of each one's product.
///
/// [`Sighting`]: piggyback_loop_closure::landmarks::Sighting
pub fn sightings(
    truth: &[(f64, f64, f64, f64)],
    products: &[(String, f64, f64)],
) -> (Vec<piggyback_loop_closure::landmarks::Sighting>, Vec<usize>) {
    let mut noise = 1u64;
    let mut n = move || {
        noise = noise.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((noise >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02
    };
    let (mut out, mut truth_of) = (Vec::new(), Vec::new());
    for (k, &(t, x, y, yaw)) in truth.iter().enumerate().step_by(10) {
        let (s, c) = yaw.sin_cos();
        for (i, (name, px, py)) in products.iter().enumerate() {
            let (dx, dy) = (px - x, py - y);
            let body = nalgebra::Vector2::new(c * dx + s * dy, -s * dx + c * dy);
            let bearing = body.y.atan2(body.x).to_degrees();
            if body.norm() > 3.0 || bearing.abs() > 70.0 {
                continue;
            }
            out.push(piggyback_loop_closure::landmarks::Sighting {
                t_ns: (t * 1e9).round() as u64,
                capture: k as u64,
                name: name.clone(),
                point: body + nalgebra::Vector2::new(n(), n()),
            });
            truth_of.push(i);
        }
    }
    (out, truth_of)
}
