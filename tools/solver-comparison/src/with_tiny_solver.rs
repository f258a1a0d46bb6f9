//! The same graph in tiny-solver 0.18: each node a plain 3-vector `(x, y, ψ)` updated
//! additively (as ours), node 0 fixed with `fix_variable`, our residual whitened by the
//! Cholesky factor of its information (`r = Lᵀe`, so `|r|² = eᵀΩe`), tiny-solver's
//! `CauchyLoss` (`c² ln(1 + s/c²)`, ours exactly; Ceres-style residual correction instead of
//! plain reweighting), its Levenberg–Marquardt with sparse Cholesky. tiny-solver reports no
//! iteration count.

use std::collections::HashMap;

use tiny_solver::factors::Factor;
use tiny_solver::loss_functions::CauchyLoss;
use tiny_solver::na;
use tiny_solver::optimizer::{Optimizer, OptimizerOptions};
use tiny_solver::{LevenbergMarquardtOptimizer, Problem as TinyProblem};

use crate::Solution;
use crate::problem::Problem;

/// Our residual, whitened: `Lᵀ e` with `Ω = L Lᵀ` (`lt` row-major).
struct OurBetween {
    z: [f64; 3],
    lt: [[f64; 3]; 3],
}

impl<T: na::RealField> Factor<T> for OurBetween {
    fn residual_func(&self, params: &[na::DVector<T>]) -> na::DVector<T> {
        let (a, b) = (&params[0], &params[1]);
        let k = |v: f64| T::from_f64(v).expect("f64 converts");
        let (s, c) = (a[2].clone().sin(), a[2].clone().cos());
        let (dx, dy) = (b[0].clone() - a[0].clone(), b[1].clone() - a[1].clone());
        let d = b[2].clone() - a[2].clone() - k(self.z[2]);
        let e = [
            c.clone() * dx.clone() + s.clone() * dy.clone() - k(self.z[0]),
            -s * dx + c * dy - k(self.z[1]),
            // wrapped: the angle of (cos d, sin d)
            d.clone().sin().atan2(d.cos()),
        ];
        na::DVector::from_fn(3, |r, _| {
            (0..3).fold(T::zero(), |acc, m| acc + k(self.lt[r][m]) * e[m].clone())
        })
    }
}

fn name(k: usize) -> String {
    format!("x{k}")
}

pub fn solve_lm(p: &Problem) -> Result<crate::Solution, String> {
    let mut problem = TinyProblem::new();
    for f in &p.factors {
        let Some(chol) = f.info.cholesky() else {
            return Err(format!("factor {} → {}: information not positive definite", f.i, f.j));
        };
        let l = chol.l();
        let lt = [0, 1, 2].map(|r| [0, 1, 2].map(|m| l[(m, r)]));
        let (i, j) = (name(f.i), name(f.j));
        problem.add_residual_block(
            3,
            &[&i, &j],
            Box::new(OurBetween { z: [f.z[0], f.z[1], f.z[2]], lt }),
            Some(Box::new(CauchyLoss::new(p.scale))),
        );
    }
    for a in 0..3 {
        problem.fix_variable(&name(0), a);
    }
    let init: HashMap<String, na::DVector<f64>> =
        p.x0.iter()
            .enumerate()
            .map(|(k, x)| (name(k), na::DVector::from_vec(x.to_vec())))
            .collect();
    let options = OptimizerOptions {
        max_iteration: p.max_iterations,
        min_rel_error_decrease_threshold: 1e-10,
        min_abs_error_decrease_threshold: 0.0,
        ..OptimizerOptions::default()
    };
    let out = LevenbergMarquardtOptimizer::default()
        .optimize(&problem, &init, Some(options))
        .ok_or("LM returned nothing (NaN cost)")?;
    let poses = (0..p.x0.len())
        .map(|k| {
            let v = &out[&name(k)];
            [v[0], v[1], v[2]]
        })
        .collect();
    Ok(Solution { poses, iterations: 0 })
}
