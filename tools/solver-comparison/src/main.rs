//! Issue 24: the loop-closure pose graph solved by ours (`piggyback_loop_closure::refine`,
//! default config), factrs (LM, and its GNC) and tiny-solver (LM) on held-out runs; prints
//! markdown tables. See README.md.
//!
//! Usage: solver-comparison [--repo DIR] [--cache DIR] [--reps N] RUN.mcap...

mod problem;
#[cfg(feature = "factrs")]
mod with_factrs;
#[cfg(feature = "tiny-solver")]
mod with_tiny_solver;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use nalgebra::Vector2;
use piggyback_loop_closure::{Decision, LoopClosureConfig, refine};
use piggyback_proto::geometry::{Pose, interpolate, umeyama, wrap_angle};
use piggyback_proto::{names, pb};
use piggyback_recording as recording;

use problem::Problem;

/// A solver's nodes `(x, y, ψ)` and its iteration count (0: not reported).
pub struct Solution {
    pub poses: Vec<[f64; 3]>,
    pub iterations: usize,
}

type Solver = fn(&Problem) -> Result<Solution, String>;

fn solvers() -> Vec<(&'static str, Solver)> {
    #[allow(unused_mut)]
    let mut v: Vec<(&'static str, Solver)> = Vec::new();
    #[cfg(feature = "factrs")]
    {
        v.push(("factrs LM", with_factrs::solve_lm));
        v.push(("factrs GNC", with_factrs::solve_gnc));
    }
    #[cfg(feature = "tiny-solver")]
    v.push(("tiny-solver LM", with_tiny_solver::solve_lm));
    v
}

struct Args {
    repo: PathBuf,
    cache: PathBuf,
    reps: usize,
    runs: Vec<PathBuf>,
}

fn args() -> Args {
    let mut a = Args {
        repo: Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."),
        cache: std::env::var_os("CARGO_TARGET_DIR")
            .map_or_else(|| PathBuf::from("replays"), |t| PathBuf::from(t).join("replays")),
        reps: 5,
        runs: Vec::new(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(s) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{s} needs a value"));
        match s.as_str() {
            "--repo" => a.repo = value().into(),
            "--cache" => a.cache = value().into(),
            "--reps" => a.reps = value().parse().expect("--reps N"),
            _ => a.runs.push(s.into()),
        }
    }
    a.repo = std::fs::canonicalize(&a.repo).expect("--repo exists");
    assert!(
        !a.runs.is_empty(),
        "usage: solver-comparison [--repo DIR] [--cache DIR] [--reps N] RUN.mcap..."
    );
    a
}

/// `DIR/outputs.mcap` of `piggyback replay RUN --no-loop-closure`, replayed once into the cache.
fn replay(a: &Args, run: &Path) -> PathBuf {
    let group = run.parent().and_then(|p| p.file_name()).unwrap_or_default();
    let dir = a.cache.join(group).join(run.file_stem().expect("a file name"));
    let out = dir.join("outputs.mcap");
    if !out.exists() {
        std::fs::create_dir_all(&dir).expect("cache directory");
        // absolute: the replay runs in the repo root
        let dir = std::fs::canonicalize(&dir).expect("cache directory");
        let run = std::fs::canonicalize(run).expect("run exists");
        let status = Command::new(a.repo.join("target/debug/piggyback"))
            .current_dir(&a.repo) // the default config's model path is relative to the repo
            .args(["replay".as_ref(), run.as_os_str(), "--out".as_ref(), dir.as_os_str()])
            .arg("--no-loop-closure")
            .stdout(std::process::Stdio::null())
            .stderr(std::fs::File::create(dir.join("log.txt")).expect("log file"))
            .status()
            .expect("piggyback runs");
        assert!(
            status.success(),
            "replay of {} failed: see {}/log.txt",
            run.display(),
            dir.display()
        );
    }
    out
}

/// Median wall time of `reps` calls, s, and the last result.
fn timed<T>(reps: usize, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut times = Vec::with_capacity(reps);
    let mut last = None;
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        last = Some(f());
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], last.expect("at least one repetition"))
}

/// RMSE of the positions against the truth interpolated at the pose times, after the rigid
/// (Umeyama, no scale) alignment of the whole path; m.
fn ate(poses: &[[f64; 3]], t_ns: &[u64], truth: &[Pose]) -> f64 {
    let (est, gt): (Vec<_>, Vec<_>) = poses
        .iter()
        .zip(t_ns)
        .filter_map(|(p, &t)| {
            interpolate(truth, t, 1_000_000_000).map(|g| (Vector2::new(p[0], p[1]), g.xy()))
        })
        .unzip();
    let Ok(sim) = umeyama(&est, &gt, false) else { return f64::NAN };
    (est.iter().zip(&gt).map(|(e, g)| (sim.apply(e) - g).norm_squared()).sum::<f64>()
        / est.len() as f64)
        .sqrt()
}

/// Largest position (m) and heading (rad) difference between two solutions.
fn max_diff(a: &[[f64; 3]], b: &[[f64; 3]]) -> (f64, f64) {
    a.iter().zip(b).fold((0.0f64, 0.0f64), |(dp, dy), (p, q)| {
        (dp.max((p[0] - q[0]).hypot(p[1] - q[1])), dy.max(wrap_angle(p[2] - q[2]).abs()))
    })
}

#[derive(Default)]
struct Total {
    runs: usize,
    time_s: f64,
    ate_m: f64,
    cost: f64,
    dp: f64,
    dy: f64,
    failed: usize,
}

fn main() {
    let a = args();
    let cfg = LoopClosureConfig::default();
    let names_: Vec<&str> =
        ["open (input)", "ours"].into_iter().chain(solvers().iter().map(|s| s.0)).collect();
    let mut totals: Vec<Total> = names_.iter().map(|_| Total::default()).collect();
    let mut skipped = Vec::new();
    println!(
        "| run | poses | solver | time ms | iterations | robust cost | max Δp m | max Δψ rad | ATE m |"
    );
    println!("|---|---:|---|---:|---:|---:|---:|---:|---:|");
    for run in &a.runs {
        let out = replay(&a, run);
        let truth = recording::read_truth(run).expect("truth");
        let trajs: Vec<pb::Trajectory> =
            recording::read_topic(&out, names::TRAJECTORY.mcap).expect("trajectory");
        // the last message of each run is its whole trajectory
        let Some(traj) = trajs.last() else {
            skipped.push(format!("{}: no trajectory", run.display()));
            continue;
        };
        let label = format!(
            "{}/{}",
            run.parent().and_then(|p| p.file_name()).unwrap_or_default().to_string_lossy(),
            run.file_stem().unwrap_or_default().to_string_lossy()
        );
        let poses = &traj.poses;
        let t_ns: Vec<u64> = poses.iter().map(|p| p.t_ns).collect();
        let refined = match refine(poses, &cfg) {
            Ok(r) => r,
            Err(e) => {
                skipped.push(format!("{label}: refine failed: {e}"));
                continue;
            }
        };
        let decision = refined.report.verdict.decision;
        if decision != Decision::Closed {
            skipped.push(format!("{label}: decision {}", decision.as_str()));
            continue;
        }
        let problem = problem::build(poses, &cfg);
        let ours: Vec<[f64; 3]> = refined.poses.iter().map(|p| [p.x, p.y, p.yaw]).collect();
        let check = problem.cost(&ours);
        let rel = (check - refined.report.final_loss).abs() / refined.report.final_loss.max(1e-300);
        assert!(
            rel < 1e-6,
            "{label}: restated cost {check} ≠ refine's {}",
            refined.report.final_loss
        );
        // ours: refine as a whole, and its dock tests alone; the solve is the difference
        let (t_refine, _) = timed(a.reps, || refine(poses, &cfg));
        let (t_dock, _) = timed(a.reps, || {
            piggyback_loop_closure::dock::test_dock_return(
                poses,
                &cfg.dock_test,
                &cfg.pose_graph,
                cfg.pose_graph.dock_yaw,
            )
        });
        let mut rows: Vec<(f64, Result<Solution, String>)> = vec![
            (0.0, Ok(Solution { poses: problem.x0.clone(), iterations: 0 })),
            (
                t_refine - t_dock,
                Ok(Solution { poses: ours.clone(), iterations: refined.report.iterations }),
            ),
        ];
        for (_, solve) in solvers() {
            rows.push(timed(a.reps, || solve(&problem)));
        }
        for ((name, (t, sol)), total) in names_.iter().zip(rows).zip(&mut totals) {
            match sol {
                Ok(s) => {
                    let cost = problem.cost(&s.poses);
                    let (dp, dy) = max_diff(&s.poses, &ours);
                    let e = ate(&s.poses, &t_ns, &truth);
                    let iters =
                        if s.iterations == 0 { "–".into() } else { s.iterations.to_string() };
                    let time = if *name == "open (input)" {
                        "–".into()
                    } else {
                        format!("{:.1}", t * 1e3)
                    };
                    println!(
                        "| {label} | {} | {name} | {time} | {iters} | {cost:.2} | {dp:.2e} | {dy:.2e} | {e:.3} |",
                        poses.len()
                    );
                    total.runs += 1;
                    total.time_s += t;
                    total.ate_m += e;
                    total.cost += cost;
                    total.dp = total.dp.max(dp);
                    total.dy = total.dy.max(dy);
                }
                Err(err) => {
                    println!(
                        "| {label} | {} | {name} | {:.1} | failed: {err} | | | | |",
                        poses.len(),
                        t * 1e3
                    );
                    total.failed += 1;
                }
            }
        }
        eprintln!(
            "{label}: refine {:.1} ms whole, dock tests {:.1} ms, LM iterations {}",
            t_refine * 1e3,
            t_dock * 1e3,
            refined.report.iterations
        );
    }
    println!(
        "\n| solver | runs | failed | total time s | Σ robust cost | mean ATE m | max Δp m | max Δψ rad |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (name, t) in names_.iter().zip(&totals) {
        println!(
            "| {name} | {} | {} | {:.3} | {:.2} | {:.3} | {:.2e} | {:.2e} |",
            t.runs,
            t.failed,
            t.time_s,
            t.cost,
            t.ate_m / t.runs.max(1) as f64,
            t.dp,
            t.dy
        );
    }
    println!("\nNot compared (not closed by our dock tests):");
    for s in &skipped {
        println!("- {s}");
    }
}
