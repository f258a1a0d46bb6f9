//! Bad input (issue 5): a window with a NaN, a gap longer than a window, a sample rate other
//! than 50 Hz — each through the stage harness.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use piggyback_proto::pb;
use piggyback_proto::shm::ImuSample;
use piggyback_rae_odometry::config::{OdometryConfig, OdometryError};
use piggyback_rae_odometry::core::OdometryCore;
use piggyback_rae_odometry::network::{VelocityNet, toy};
use piggyback_rae_odometry::rae::{EnsembleConfig, Rae};
use piggyback_rae_odometry::stage::OdometryStage;
use piggyback_sdk::harness::Harness;
use piggyback_sdk::{RunKind, StageError};

fn rae_core() -> OdometryCore {
    let ens = EnsembleConfig::with_k(3);
    let rae =
        Rae::new(VelocityNet::from_bytes(&toy::equivariant(0.5, 0.0, 0.0, 0.0), 3).unwrap(), &ens)
            .unwrap();
    OdometryCore::with_rae(OdometryConfig { ensemble: ens, ..OdometryConfig::default() }, rae)
        .unwrap()
}

/// Feeds samples inside one run (the stage emits poses only in a run); returns, per emission,
/// (t_ns, pose, had a velocity).
fn feed(h: &mut Harness, imu: &[ImuSample]) -> Vec<(u64, pb::Pose2D, bool)> {
    let mut out = Vec::new();
    if h.driver().run().is_none() {
        h.run_event("r1", RunKind::Started, imu.first().map_or(0, |s| s.t_ns)).unwrap();
    }
    for s in imu {
        let rejected = h.driver().counters().sample_errors;
        let published = h.imu(*s).unwrap();
        if h.driver().counters().sample_errors > rejected {
            // the driver counts a rejected sample and goes on (the stage's Sample error)
            let msg = &h.driver().counters().last_error;
            assert!(msg.contains("finite"), "{msg}");
            continue;
        }
        let mut pose = None;
        let mut vel = false;
        for p in published {
            match p.stream.name {
                "pose" => pose = Some(p.decode::<pb::Pose2D>().unwrap()),
                "velocity" => vel = true,
                _ => {}
            }
        }
        if let Some(p) = pose {
            out.push((p.t_ns, p, vel));
        }
    }
    out
}

#[test]
fn a_nan_sample_is_skipped_and_its_windows_are_not_used() {
    let (mut imu, _) = common::synth(2.0, 8.0, 50.0, 0.3);
    let bad = 300;
    imu[bad].acc[1] = f64::NAN;
    let bad_t = imu[bad].t_ns;
    let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
    let e = h.imu(imu[0]).map(|_| ());
    assert!(e.is_ok());
    // the stage rejects it (a StageError::Sample); the driver counts it and goes on
    let published =
        h.imu(ImuSample { t_ns: imu[1].t_ns, acc: [f64::NAN, 0.0, 9.8], ..imu[1] }).unwrap();
    assert!(published.is_empty());
    assert_eq!(h.driver().counters().sample_errors, 1);
    assert!(
        h.driver().counters().last_error.contains("finite"),
        "{}",
        h.driver().counters().last_error
    );
    let out = feed(&mut h, &imu[1..]);
    // every emission whose 64-sample window would contain the hole is predict-only
    let window_ns = 64 * 20_000_000;
    for (t, _, vel) in &out {
        let contains_hole = *t > bad_t && *t <= bad_t + window_ns;
        if *t > 64 * 20_000_000 + imu[0].t_ns + 40_000_000 {
            assert_eq!(*vel, !contains_hole, "t = {}", t - imu[0].t_ns);
        }
    }
    assert!(out.iter().any(|(t, _, v)| *t > bad_t + window_ns && *v), "velocity resumes");
    // the core's counters through a direct run
    let mut core = rae_core();
    let mut rejected = 0;
    for s in &imu {
        if let Err(e) = core.push(s) {
            assert!(matches!(e, OdometryError::Preprocess(_)), "{e}");
            rejected += 1;
        }
    }
    assert_eq!(rejected, 1);
    assert_eq!(core.counters().rejected, 1);
    assert!(core.counters().skipped_windows >= 12 + 12);
}

#[test]
fn a_gap_longer_than_a_window_empties_the_buffer_and_keeps_the_pose() {
    let (imu, _) = common::synth(2.0, 10.0, 50.0, 0.3);
    let cut = 400;
    let gap_ns = 3_000_000_000u64;
    let shifted: Vec<ImuSample> = imu
        .iter()
        .enumerate()
        .map(|(i, s)| if i >= cut { ImuSample { t_ns: s.t_ns + gap_ns, ..*s } } else { *s })
        .collect();
    let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
    let out = feed(&mut h, &shifted);
    let gap_t = shifted[cut].t_ns;
    let i = out.iter().rposition(|(t, _, _)| *t < gap_t).unwrap();
    let (prev, before, after) = (&out[i - 1].1, &out[i].1, &out[i + 1].1);
    // the pose carries on, predicted across the gap with the last velocity (not reset)
    let dt = |a: &pb::Pose2D, b: &pb::Pose2D| (b.t_ns - a.t_ns) as f64 * 1e-9;
    let (vx, vy) = ((before.x - prev.x) / dt(prev, before), (before.y - prev.y) / dt(prev, before));
    let (ex, ey) = (before.x + vx * dt(before, after), before.y + vy * dt(before, after));
    let miss = ((after.x - ex).powi(2) + (after.y - ey).powi(2)).sqrt();
    let travelled = (vx * vx + vy * vy).sqrt() * dt(before, after);
    assert!(dt(before, after) > 3.0);
    assert!(miss < 0.2 * travelled + 0.05, "miss {miss} of {travelled}");
    assert!(before.x != 0.0 || before.y != 0.0);
    // and its uncertainty grew over the gap
    assert!(after.covariance[0] > 2.0 * before.covariance[0], "{before:?} {after:?}");
    // no velocity until 64 new samples have arrived
    for (t, _, vel) in &out {
        if *t >= gap_t && *t < gap_t + 63 * 20_000_000 {
            assert!(!vel, "window across the gap used at {}", t - gap_t);
        }
    }
    assert!(out.iter().any(|(t, _, v)| *t >= gap_t + 64 * 20_000_000 && *v));
    let mut core = rae_core();
    for s in &shifted {
        core.push(s).unwrap();
    }
    assert_eq!(core.counters().long_gaps, 1);
}

fn at_rate(rate: f64) -> Vec<ImuSample> {
    common::synth(2.0, 1.0, rate, 0.3).0
}

#[test]
fn a_sample_rate_other_than_50_hz_is_refused_with_the_measured_rate_and_the_fix() {
    for rate in [100.0, 25.0, 200.0] {
        let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
        let mut fatal = None;
        for s in at_rate(rate) {
            match h.imu(s) {
                Ok(_) => {}
                Err(e @ StageError::Fatal(_)) => {
                    assert!(e.parks(), "a fatal error parks the stage (no restart)");
                    fatal = Some(piggyback_sdk::error_chain(&e));
                    break;
                }
                Err(e) => panic!("{e}"),
            }
        }
        let m = fatal.unwrap_or_else(|| panic!("{rate} Hz accepted"));
        assert!(m.contains(&format!("{rate:.2} Hz")), "{m}");
        assert!(m.contains("resample"), "{m}");
        assert!(m.contains("sample_rate_hz"), "{m}");
    }
    // within 10 %: accepted
    let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
    for s in at_rate(52.0) {
        h.imu(s).unwrap();
    }
}

#[test]
fn one_lost_sample_is_tolerated_a_longer_gap_is_not() {
    let (imu, _) = common::synth(2.0, 8.0, 50.0, 0.3);
    for (drop, usable) in [(1usize, true), (2, false)] {
        // remove `drop` consecutive samples after 6 s
        let cut = 300;
        let kept: Vec<ImuSample> = imu[..cut].iter().chain(&imu[cut + drop..]).copied().collect();
        let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
        let out = feed(&mut h, &kept);
        let gap_t = kept[cut].t_ns;
        let spanning: Vec<bool> = out
            .iter()
            .filter(|(t, _, _)| *t >= gap_t && *t < gap_t + 60 * 20_000_000)
            .map(|(_, _, v)| *v)
            .collect();
        assert!(!spanning.is_empty());
        assert!(spanning.iter().all(|v| *v == usable), "drop {drop}: {spanning:?}");
        let mut core = rae_core();
        for s in &kept {
            core.push(s).unwrap();
        }
        assert_eq!(core.counters().gaps, u64::from(!usable), "drop {drop}");
    }
}

/// Issue 30: a phone's HTTP push loses a 0.2 s batch in the stream's first second. Counting
/// samples over the span read that as 41 Hz and parked the stage for the daemon's life; the
/// median interval reads 50 Hz, and the lost batch is a gap, counted.
#[test]
fn a_lost_batch_in_the_first_second_is_a_gap_not_another_rate() {
    let (imu, _) = common::synth(2.0, 8.0, 50.0, 0.3);
    // samples 10..20 (0.2 s) never arrive
    let kept: Vec<ImuSample> = imu[..10].iter().chain(&imu[20..]).copied().collect();
    let mut h = Harness::new(Box::new(OdometryStage::from_core(rae_core()))).unwrap();
    let out = feed(&mut h, &kept);
    assert!(out.len() > 50, "{} poses", out.len());
    let mut core = rae_core();
    for s in &kept {
        core.push(s).unwrap();
    }
    assert_eq!(core.counters().gaps + core.counters().long_gaps, 1);
}
