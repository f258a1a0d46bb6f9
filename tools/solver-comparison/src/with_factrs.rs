//! The same graph in factrs 0.3: SE2 variables, our relative-pose residual as a custom binary
//! factor (factrs's own `BetweenResidual` is the SE(2) log, a different function), the same
//! information matrices as Gaussian noise, factrs's Cauchy (`weight = 1/(1 + s/c²)`, the same
//! IRLS weight; its loss is half ours, which scales the cost, not the minimiser), node 0 held
//! by a tight prior (factrs cannot fix a variable). Forward-mode dual numbers give the
//! Jacobians.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use factrs::containers::{Graph, Values};
use factrs::linalg::{Const, ForwardProp, Matrix3, Numeric, VectorX};
use factrs::noise::GaussianNoise;
use factrs::optimizers::{
    GncGemanMcClure, GncParams, GraduatedNonConvexity, LevenMarquardt, LevenParams, OptError,
    OptObserver,
};
use factrs::residuals::{PriorResidual, Residual2};
use factrs::robust::Cauchy;
use factrs::traits::{Optimizer, Variable};
use factrs::variables::{SE2, SO2};
use factrs::{assign_symbols, fac};

use crate::Solution;
use crate::problem::Problem;

assign_symbols!(X: SE2);

/// Our residual `(R(ψ_i)ᵀ(p_j − p_i) − z_p, wrap(ψ_j − ψ_i − z_ψ))` on two SE2 variables.
#[derive(Clone, Debug)]
pub struct OurBetween {
    z: [f64; 3],
}

#[factrs::mark]
impl Residual2 for OurBetween {
    type Differ = ForwardProp<Const<6>>;
    type V1 = SE2;
    type V2 = SE2;
    type DimIn = Const<6>;
    type DimOut = Const<3>;

    fn residual2<T: Numeric>(&self, a: SE2<T>, b: SE2<T>) -> VectorX<T> {
        let ti = a.theta();
        let (s, c) = (ti.sin(), ti.cos());
        let (dx, dy) = (b.x() - a.x(), b.y() - a.y());
        // the wrapped heading difference: the angle of the relative rotation
        let dpsi = SO2::from_theta(b.theta() - ti - T::from(self.z[2])).log()[0];
        // (factrs's vectorx! names the crate nalgebra, which is 0.35 here, factrs's 0.34)
        VectorX::from_vec(vec![
            c * dx + s * dy - T::from(self.z[0]),
            -s * dx + c * dy - T::from(self.z[1]),
            dpsi,
        ])
    }
}

/// Counts the optimiser's steps.
struct Steps(Arc<AtomicUsize>);

impl OptObserver for Steps {
    fn on_step(&self, _values: &Values, _time: i64) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }
}

fn graph(p: &Problem) -> (Graph, Values) {
    let mut values = Values::new();
    for (k, x) in p.x0.iter().enumerate() {
        values.insert(X(k as u32), SE2::new(x[2], x[0], x[1]));
    }
    let mut graph = Graph::with_capacity(p.factors.len() + 1);
    let [x, y, psi] = p.x0[0];
    let prior = PriorResidual::new(SE2::new(psi, x, y));
    graph.add_factor(fac![prior, X(0), 1e-6 as std]);
    for f in &p.factors {
        let m = Matrix3::from_fn(|r, c| f.info[(r, c)]);
        let Some(noise) = GaussianNoise::<3>::from_matrix_inf(m.as_view()) else {
            panic!("factor {} → {}: information not positive definite", f.i, f.j);
        };
        let res = OurBetween { z: [f.z[0], f.z[1], f.z[2]] };
        graph.add_factor(fac![res, (X(f.i as u32), X(f.j as u32)), noise, Cauchy::new(p.scale)]);
    }
    (graph, values)
}

/// Stops as ours does: at most 20 iterations, a relative decrease below 1e-10.
fn lm_params(p: &Problem) -> LevenParams {
    let mut params = LevenParams::default();
    params.base.max_iterations = p.max_iterations;
    params.base.error_tol_relative = 1e-10;
    params.base.error_tol_absolute = 0.0;
    params
}

fn read(p: &Problem, values: &Values, iterations: usize) -> Solution {
    let poses = (0..p.x0.len())
        .map(|k| {
            let v: &SE2 = values.get(X(k as u32)).expect("every variable is in the result");
            [v.x(), v.y(), v.theta()]
        })
        .collect();
    Solution { poses, iterations }
}

fn finish(
    p: &Problem,
    r: Result<Values, OptError>,
    steps: &AtomicUsize,
) -> Result<Solution, String> {
    match r {
        Ok(v) | Err(OptError::MaxIterations(v)) => Ok(read(p, &v, steps.load(Ordering::Relaxed))),
        Err(OptError::FailedToStep) => Err("LM failed to step (λ above its maximum)".into()),
        Err(OptError::InvalidSystem) => Err("invalid system".into()),
    }
}

/// factrs Levenberg–Marquardt, Cauchy on every factor (our problem).
pub fn solve_lm(p: &Problem) -> Result<Solution, String> {
    let (graph, values) = graph(p);
    let steps = Arc::new(AtomicUsize::new(0));
    let mut opt = LevenMarquardt::new(lm_params(p), graph);
    opt.add_observer(Steps(steps.clone()));
    finish(p, opt.optimize(values), &steps)
}

/// factrs graduated non-convexity over LM. factrs's GNC treats factors between consecutive
/// keys as known inliers (they keep their Cauchy kernel) and puts its graduated Geman–McClure
/// kernel on the others: here the dock factor (and the prior). A different robust problem
/// from ours; its iterations are GNC's outer steps. Its inner LM runs with factrs's default
/// tolerances (relative 1e-6, 100 iterations): with ours (1e-10) the inner LM ends in
/// `FailedToStep` once no damping lowers the cost, and GNC passes that error on.
pub fn solve_gnc(p: &Problem) -> Result<Solution, String> {
    let (graph, values) = graph(p);
    let steps = Arc::new(AtomicUsize::new(0));
    let params: GncParams<LevenMarquardt> = GncParams::default();
    let mut opt: GraduatedNonConvexity<GncGemanMcClure, LevenMarquardt> =
        GraduatedNonConvexity::new(params, graph);
    opt.add_observer(Steps(steps.clone()));
    finish(p, opt.optimize(values), &steps)
}
