//! The paper's refinement: a small MLP predicts per-frame corrections of the trajectory and is
//! trained, on this one trajectory, to close the loop.
//!
//! # The model
//!
//! Frames `t = 1..T` (the trajectory decimated to `rate_hz`, see below) with positions `p_t`
//! and yaws `ψ_t`; `v_t = p_t − p_{t−1}` the odometry's displacement. A three-layer MLP
//! (1 input, `hidden` units, ReLU, `hidden` units, ReLU, 3 outputs) maps the normalised frame
//! index `x_t = 2(t−1)/(T−1) − 1 ∈ [−1, 1]` to `(a_t, l_t)`, and
//!
//! ```text
//! r_t  = a_t / T                         rotation increment, rad
//! θ_t  = Σ_{s=2..t} r_s                  cumulative rotation correction (θ_1 = 0)
//! p'_t = p_1 + Σ_{t'=2..t} Z(v_{t'} | θ_{t'}) + (l_t − l_1)
//! ψ'_t = ψ_t + θ_t
//! L    = ‖p'_T − p_1‖² + (Σ_{t=2..T} r_t)² + max_{t≥2} ‖p'_t − p'_{t−1} − v_t‖
//!        [ + w · wrap(ψ'_T − ψ'_1)²   ours, `yaw_closure_weight`, off by default ]
//! ```
//!
//! **Interpretation.** The paper writes `Z(p_{t'} − p_{t'−1} | r_{t'})` and calls `r_t` an
//! *incremental* rotation correction. Read literally — each displacement rotated by its own
//! `r_{t'}` — a heading drift (which rotates every later displacement by the heading error
//! accumulated so far) cannot be expressed without `r` itself growing along the run, and the
//! regulariser `(Σ r_t)²` would then grow with `T²`. We read "incremental" as the paper says:
//! the displacement of frame `t'` is rotated by the *accumulated* correction `θ_{t'}`, so a
//! constant `r` undoes a constant gyro bias, and `(Σ r_t)² = θ_T²` is the total heading
//! correction at the end — a regulariser on how far the end heading is turned.
//!
//! **The dock stays put.** The paper's formula adds `l_t` as is and compares `p'_T` with the
//! *unrefined* `p_1`; then a constant `l_t = p_1 − p_T` (the whole run shifted by the gap)
//! makes every term zero — the closure holds, no displacement changes — and Adam finds that
//! degenerate answer (we measured it: the gap "closes" while the first pose moves away from the
//! dock by the gap). The paper's text says `p'_T` should match `p'_1`; we take `l_t − l_1`, so
//! `p'_1 = p_1` (the dock is the origin) and both readings coincide.
//!
//! **Scaling.** `r_t = a_t / T` keeps the cumulative correction `O(1)` rad for `O(1)` network
//! outputs whatever `T`; `l_t` is in metres. The last layer starts at zero, so the refinement
//! starts at the identity (refined = input, loss = the squared gap) and Adam moves away from it;
//! the other layers use PyTorch's default uniform initialisation (`±1/√fan_in`) from a
//! splitmix64 generator seeded by `seed` — same seed, same input: same output bits.
//!
//! **What the loss constrains.** The closure term pulls the end onto the start; the max term
//! bounds the largest per-frame change of the displacement, so the correction is spread over
//! the run; the regulariser keeps the end heading correction small. Nothing in the paper's loss
//! asks the heading to close, and the displacement corrections `l_t` can close any gap alone at
//! a max-term cost of only `gap / T`: on a pure heading drift the MLP closes the gap to
//! centimetres but spreads it as a translation ramp rather than a rotation — the regulariser
//! prefers no rotation — so the refined path need not be closer to the truth than the input.
//! The crate's synthetic-drift test measures it: on a 10-minute lawnmower run with a 15°
//! heading drift the gap goes from 2.04 m to 0.04 m, but the RMS error against the truth from
//! 0.94 m to 1.66 m. `yaw_closure_weight` adds the heading closure the dock gives us for free
//! (with 10: RMS 0.21 m, heading RMS 1.2°).
//!
//! **Adam and small gaps.** Adam's steps are about `lr` in parameter space whatever the
//! gradient's size, so even a run that closes to a micrometre is moved a little (0.7 mm at
//! most on the synthetic run); and more epochs do not converge further, the max term being
//! non-smooth (1000 epochs are no better than 100 on the synthetic run).
//!
//! **Gradients** are by hand, reverse mode: the loss's derivatives with respect to `θ_t` (the
//! closure term through every rotation, the max term at its argmax — a subgradient, zero when
//! all terms are zero — the regulariser and the heading closure at `T`) are turned into
//! derivatives with respect to `r_t` by a reverse cumulative sum, divided by `T`, and
//! back-propagated through the MLP as matrix products over the batch of `T` frames. A
//! finite-difference test checks every parameter of every layer in f64: the code is generic
//! over the scalar ([`Float`]); the optimiser runs it in f32 by default (`precision = "f64"` to
//! change) — f32 halves the time of the matrix products and gives the same gap to the
//! millimetre in the bench.
//!
//! **Frame rate.** The optimisation runs on the trajectory decimated to `rate_hz` (default
//! 2 Hz; 0 = every pose): the MLP's cost is `O(T · hidden²)` per epoch, so decimation is the
//! difference between milliseconds and seconds for an hour's run, and the corrections are
//! smooth functions of time (a ReLU network of one input is piecewise linear with at most a
//! few hundred pieces), so nothing is lost by evaluating them at 2 Hz. For a pose between two
//! frames, its displacement from the earlier frame is rotated by the later frame's `θ` (as in
//! the model, where the whole displacement between the two frames is), `l` and the yaw
//! correction are interpolated linearly in time; at the frames this is exactly the model.

use nalgebra::{DMatrix, RealField};

use piggyback_proto::geometry::wrap_angle;
use piggyback_proto::pb;

use crate::config::{LoopClosureError, MlpConfig, Precision};
use crate::{P3, segments};

/// The MLP's scalar type: f32 or f64.
pub trait Float: RealField + Copy {
    /// From f64.
    fn of(x: f64) -> Self;
    /// To f64.
    fn f64(self) -> f64;
}

impl Float for f32 {
    fn of(x: f64) -> Self {
        x as f32
    }
    fn f64(self) -> f64 {
        self as f64
    }
}

impl Float for f64 {
    fn of(x: f64) -> Self {
        x
    }
    fn f64(self) -> f64 {
        self
    }
}

/// splitmix64 (Steele, Lea & Flood 2014): a tiny, well-mixed, seedable generator — all the
/// randomness the initialisation needs.
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * u
    }
}

/// The network's parameters: `[W1 (h×1), b1 (h×1), W2 (h×h), b2 (h×1), W3 (3×h), b3 (3×1)]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Net<F: Float> {
    pub params: [DMatrix<F>; 6],
}

impl<F: Float> Net<F> {
    /// PyTorch's default initialisation (`U(±1/√fan_in)` for weights and biases), the last
    /// layer zero when `zero_last` (the refinement starts at the identity).
    pub fn new(hidden: usize, seed: u64, zero_last: bool) -> Self {
        let mut rng = SplitMix64::new(seed);
        let mut init = |rows: usize, cols: usize, fan_in: usize, zero: bool| {
            let bound = 1.0 / (fan_in as f64).sqrt();
            // column-major fill, element by element: the order fixes the bits
            DMatrix::from_fn(rows, cols, |_, _| {
                if zero { F::zero() } else { F::of(rng.uniform(-bound, bound)) }
            })
        };
        let w1 = init(hidden, 1, 1, false);
        let b1 = init(hidden, 1, 1, false);
        let w2 = init(hidden, hidden, hidden, false);
        let b2 = init(hidden, 1, hidden, false);
        let w3 = init(3, hidden, hidden, zero_last);
        let b3 = init(3, 1, hidden, zero_last);
        Self { params: [w1, b1, w2, b2, w3, b3] }
    }

    fn hidden(&self) -> usize {
        self.params[0].nrows()
    }
}

/// Buffers of one forward and backward pass over `T` frames (allocated once per refinement).
struct Work<F: Float> {
    x: DMatrix<F>,
    x_t: DMatrix<F>,
    h1: DMatrix<F>,
    h2: DMatrix<F>,
    o: DMatrix<F>,
    d_o: DMatrix<F>,
    dh1: DMatrix<F>,
    dh2: DMatrix<F>,
    tr: DMatrix<F>,
    wt2: DMatrix<F>,
    wt3: DMatrix<F>,
    grads: [DMatrix<F>; 6],
}

impl<F: Float> Work<F> {
    fn new(hidden: usize, t: usize) -> Self {
        let denom = (t.max(2) - 1) as f64;
        let x = DMatrix::from_fn(1, t, |_, k| F::of(2.0 * k as f64 / denom - 1.0));
        let x_t = x.transpose();
        let z = |r, c| DMatrix::zeros(r, c);
        Self {
            x,
            x_t,
            h1: z(hidden, t),
            h2: z(hidden, t),
            o: z(3, t),
            d_o: z(3, t),
            dh1: z(hidden, t),
            dh2: z(hidden, t),
            tr: z(t, hidden),
            wt2: z(hidden, hidden),
            wt3: z(hidden, 3),
            grads: [
                z(hidden, 1),
                z(hidden, 1),
                z(hidden, hidden),
                z(hidden, 1),
                z(3, hidden),
                z(3, 1),
            ],
        }
    }

    /// `o = W3 relu(W2 relu(W1 x + b1) + b2) + b3`.
    fn forward(&mut self, net: &Net<F>) {
        let [w1, b1, w2, b2, w3, b3] = &net.params;
        self.h1.gemm(F::one(), w1, &self.x, F::zero());
        add_bias_relu(&mut self.h1, b1, true);
        self.h2.gemm(F::one(), w2, &self.h1, F::zero());
        add_bias_relu(&mut self.h2, b2, true);
        self.o.gemm(F::one(), w3, &self.h2, F::zero());
        add_bias_relu(&mut self.o, b3, false);
    }

    /// Gradients of the loss with respect to every parameter, from `d_o` = ∂L/∂o (after
    /// [`Work::forward`] with the same `net`).
    fn backward(&mut self, net: &Net<F>) {
        let [_, _, w2, _, w3, _] = &net.params;
        let [g_w1, g_b1, g_w2, g_b2, g_w3, g_b3] = &mut self.grads;
        // layer 3
        self.h2.transpose_to(&mut self.tr);
        g_w3.gemm(F::one(), &self.d_o, &self.tr, F::zero());
        row_sums(&self.d_o, g_b3);
        w3.transpose_to(&mut self.wt3);
        self.dh2.gemm(F::one(), &self.wt3, &self.d_o, F::zero());
        relu_mask(&mut self.dh2, &self.h2);
        // layer 2
        self.h1.transpose_to(&mut self.tr);
        g_w2.gemm(F::one(), &self.dh2, &self.tr, F::zero());
        row_sums(&self.dh2, g_b2);
        w2.transpose_to(&mut self.wt2);
        self.dh1.gemm(F::one(), &self.wt2, &self.dh2, F::zero());
        relu_mask(&mut self.dh1, &self.h1);
        // layer 1
        g_w1.gemm(F::one(), &self.dh1, &self.x_t, F::zero());
        row_sums(&self.dh1, g_b1);
    }
}

fn add_bias_relu<F: Float>(m: &mut DMatrix<F>, b: &DMatrix<F>, relu: bool) {
    let rows = m.nrows();
    for col in m.as_mut_slice().chunks_exact_mut(rows) {
        for (v, bi) in col.iter_mut().zip(b.as_slice()) {
            *v += *bi;
            if relu && !is_positive(*v) {
                *v = F::zero();
            }
        }
    }
}

/// `v > 0` (false for NaN: a NaN activation is cut, and the loss check reports the divergence).
fn is_positive<F: Float>(v: F) -> bool {
    matches!(v.partial_cmp(&F::zero()), Some(std::cmp::Ordering::Greater))
}

fn relu_mask<F: Float>(d: &mut DMatrix<F>, h: &DMatrix<F>) {
    for (dv, hv) in d.as_mut_slice().iter_mut().zip(h.as_slice()) {
        if !is_positive(*hv) {
            *dv = F::zero();
        }
    }
}

fn row_sums<F: Float>(m: &DMatrix<F>, out: &mut DMatrix<F>) {
    let rows = m.nrows();
    out.fill(F::zero());
    for col in m.as_slice().chunks_exact(rows) {
        for (o, v) in out.as_mut_slice().iter_mut().zip(col) {
            *o += *v;
        }
    }
}

/// The trajectory side of the loss, in f64: frames, displacements and the loss weights.
pub struct Problem {
    /// `v_t` for `t = 2..T` at index `t − 1` (index 0 unused, zero).
    v: Vec<[f64; 2]>,
    yaw_first: f64,
    yaw_last: f64,
    yaw_weight: f64,
    // scratch
    theta: Vec<f64>,
    jrv: Vec<[f64; 2]>,
    dtheta: Vec<f64>,
}

/// The loss's terms at one set of corrections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossTerms {
    pub closure: f64,
    pub rotation: f64,
    pub smoothness: f64,
    pub yaw_closure: f64,
}

impl LossTerms {
    pub fn total(&self) -> f64 {
        self.closure + self.rotation + self.smoothness + self.yaw_closure
    }
}

impl Problem {
    /// The frames' positions and yaws; `yaw_weight` is `yaw_closure_weight`.
    pub fn new(frames: &[P3Like], yaw_weight: f64) -> Self {
        let t = frames.len();
        let mut v = vec![[0.0; 2]; t];
        for k in 1..t {
            v[k] = [frames[k].0 - frames[k - 1].0, frames[k].1 - frames[k - 1].1];
        }
        Self {
            v,
            yaw_first: frames[0].2,
            yaw_last: frames[t - 1].2,
            yaw_weight,
            theta: vec![0.0; t],
            jrv: vec![[0.0; 2]; t],
            dtheta: vec![0.0; t],
        }
    }

    fn frames(&self) -> usize {
        self.v.len()
    }

    /// The loss at the network outputs `o` (3×T: `a_t`, `l_t.x`, `l_t.y`), and, with `grad`,
    /// ∂L/∂o written into it.
    pub fn eval<F: Float>(&mut self, o: &DMatrix<F>, grad: Option<&mut DMatrix<F>>) -> LossTerms {
        let t = self.frames();
        let tf = t as f64;
        let oo = |r: usize, k: usize| o[(r, k)].f64();
        // cumulative rotation
        self.theta[0] = 0.0;
        for k in 1..t {
            self.theta[k] = self.theta[k - 1] + oo(0, k) / tf;
        }
        let mut c = [0.0f64; 2];
        let mut best = (-1.0f64, 1usize, [0.0f64; 2]);
        for k in 1..t {
            let (s, co) = self.theta[k].sin_cos();
            let [vx, vy] = self.v[k];
            let rv = [co * vx - s * vy, s * vx + co * vy];
            self.jrv[k] = [-rv[1], rv[0]];
            c[0] += rv[0];
            c[1] += rv[1];
            let e = [rv[0] - vx + oo(1, k) - oo(1, k - 1), rv[1] - vy + oo(2, k) - oo(2, k - 1)];
            let n = e[0].hypot(e[1]);
            // `>`: the first maximum wins (deterministic subgradient); NaN never wins
            if n > best.0 {
                best = (n, k, e);
            }
        }
        let last = t - 1;
        // l_t − l_1: the dock stays where it is (see the module docs)
        let end = [c[0] + oo(1, last) - oo(1, 0), c[1] + oo(2, last) - oo(2, 0)];
        let theta_end = self.theta[last];
        let yaw_err = wrap_angle(self.yaw_last + theta_end - self.yaw_first);
        let terms = LossTerms {
            closure: end[0] * end[0] + end[1] * end[1],
            rotation: theta_end * theta_end,
            smoothness: best.0.max(0.0),
            yaw_closure: self.yaw_weight * yaw_err * yaw_err,
        };
        let Some(g) = grad else { return terms };
        g.fill(F::zero());
        let ge = [2.0 * end[0], 2.0 * end[1]];
        self.dtheta[0] = 0.0;
        for k in 1..t {
            self.dtheta[k] = ge[0] * self.jrv[k][0] + ge[1] * self.jrv[k][1];
        }
        self.dtheta[last] += 2.0 * theta_end + 2.0 * self.yaw_weight * yaw_err;
        let dl = |g: &mut DMatrix<F>, k: usize, d: [f64; 2]| {
            g[(1, k)] = F::of(g[(1, k)].f64() + d[0]);
            g[(2, k)] = F::of(g[(2, k)].f64() + d[1]);
        };
        dl(g, last, ge);
        dl(g, 0, [-ge[0], -ge[1]]);
        let (n, k, e) = best;
        if n > 0.0 {
            let u = [e[0] / n, e[1] / n];
            self.dtheta[k] += u[0] * self.jrv[k][0] + u[1] * self.jrv[k][1];
            dl(g, k, u);
            dl(g, k - 1, [-u[0], -u[1]]);
        }
        // θ_k = Σ_{s≤k} a_s / T  ⇒  ∂L/∂a_s = Σ_{k≥s} ∂L/∂θ_k / T (reverse cumulative sum)
        let mut acc = 0.0;
        for k in (1..t).rev() {
            acc += self.dtheta[k];
            g[(0, k)] = F::of(acc / tf);
        }
        terms
    }
}

/// `(x, y, yaw)` of one frame.
pub type P3Like = (f64, f64, f64);

/// Adam (Kingma & Ba 2015) with PyTorch's defaults (β = 0.9, 0.999, ε = 1e-8).
struct Adam<F: Float> {
    lr: f64,
    step: i32,
    m: [DMatrix<F>; 6],
    v: [DMatrix<F>; 6],
}

impl<F: Float> Adam<F> {
    fn new(net: &Net<F>, lr: f64) -> Self {
        let z = |p: &DMatrix<F>| DMatrix::zeros(p.nrows(), p.ncols());
        let m = std::array::from_fn(|i| z(&net.params[i]));
        let v = std::array::from_fn(|i| z(&net.params[i]));
        Self { lr, step: 0, m, v }
    }

    fn update(&mut self, net: &mut Net<F>, grads: &[DMatrix<F>; 6]) {
        const B1: f64 = 0.9;
        const B2: f64 = 0.999;
        const EPS: f64 = 1e-8;
        self.step += 1;
        let c1 = 1.0 - B1.powi(self.step);
        let c2 = 1.0 - B2.powi(self.step);
        let (b1, b2) = (F::of(B1), F::of(B2));
        let (nb1, nb2) = (F::of(1.0 - B1), F::of(1.0 - B2));
        let step = F::of(self.lr / c1);
        let sc2 = F::of(1.0 / c2.sqrt());
        let eps = F::of(EPS);
        let layers = net.params.iter_mut().zip(&mut self.m).zip(&mut self.v).zip(grads);
        for (((p, m), v), g) in layers {
            let (p, m, v) = (p.as_mut_slice(), m.as_mut_slice(), v.as_mut_slice());
            for (((p, m), v), g) in p.iter_mut().zip(m).zip(v).zip(g.as_slice()) {
                *m = b1 * *m + nb1 * *g;
                *v = b2 * *v + nb2 * *g * *g;
                *p -= step * *m / ((*v).sqrt() * sc2 + eps);
            }
        }
    }
}

/// The outcome of training on the frames.
pub struct Trained {
    /// Network outputs at the frames, f64: `(a_t, l_t.x, l_t.y)`.
    pub outputs: Vec<[f64; 3]>,
    /// The loss at the returned parameters.
    pub final_loss: f64,
    pub epochs: usize,
}

/// Trains a fresh network on `frames`.
pub fn train<F: Float>(frames: &[P3Like], cfg: &MlpConfig) -> Result<Trained, LoopClosureError> {
    let mut net = Net::<F>::new(cfg.hidden, cfg.seed, true);
    train_net(&mut net, frames, cfg)
}

fn train_net<F: Float>(
    net: &mut Net<F>,
    frames: &[P3Like],
    cfg: &MlpConfig,
) -> Result<Trained, LoopClosureError> {
    let t = frames.len();
    let mut problem = Problem::new(frames, cfg.yaw_closure_weight);
    let mut work = Work::<F>::new(net.hidden(), t);
    let mut adam = Adam::new(net, cfg.lr);
    for epoch in 0..cfg.epochs {
        work.forward(net);
        let loss = problem.eval(&work.o, Some(&mut work.d_o)).total();
        if !loss.is_finite() {
            return Err(LoopClosureError::Diverged { method: "mlp", step: epoch });
        }
        if epoch % 20 == 0 {
            tracing::debug!(epoch, loss, "loop closure mlp");
        }
        work.backward(net);
        adam.update(net, &work.grads);
    }
    work.forward(net);
    let final_loss = problem.eval(&work.o, None).total();
    if !final_loss.is_finite() {
        return Err(LoopClosureError::Diverged { method: "mlp", step: cfg.epochs });
    }
    let outputs = (0..t)
        .map(|k| [work.o[(0, k)].f64(), work.o[(1, k)].f64(), work.o[(2, k)].f64()])
        .collect();
    Ok(Trained { outputs, final_loss, epochs: cfg.epochs })
}

/// The MLP method's result, before the protobuf wrapping.
pub(crate) struct MlpResult {
    pub poses: Vec<P3>,
    pub epochs: usize,
    pub final_loss: f64,
}

/// Trains on the `nodes` of `input` and interpolates the corrections to every pose.
pub(crate) fn refine_nodes(
    pb_poses: &[pb::Pose2D],
    input: &[P3],
    nodes: &[usize],
    cfg: &MlpConfig,
) -> Result<MlpResult, LoopClosureError> {
    let frames: Vec<P3Like> =
        nodes.iter().map(|&i| (input[i].x, input[i].y, input[i].yaw)).collect();
    let trained = match cfg.precision {
        Precision::F32 => train::<f32>(&frames, cfg)?,
        Precision::F64 => train::<f64>(&frames, cfg)?,
    };
    let t = frames.len();
    let tf = t as f64;
    // per frame: θ_k, l_k and p'_k
    let l = |k: usize| {
        let (o, o1) = (&trained.outputs[k], &trained.outputs[0]);
        [o[1] - o1[1], o[2] - o1[2]]
    };
    let mut theta = vec![0.0; t];
    let mut refined = vec![[0.0; 2]; t];
    let mut c = [0.0f64; 2];
    for k in 0..t {
        if k > 0 {
            theta[k] = theta[k - 1] + trained.outputs[k][0] / tf;
            let (s, co) = theta[k].sin_cos();
            let (vx, vy) = (frames[k].0 - frames[k - 1].0, frames[k].1 - frames[k - 1].1);
            c[0] += co * vx - s * vy;
            c[1] += s * vx + co * vy;
        }
        refined[k] = [frames[0].0 + c[0] + l(k)[0], frames[0].1 + c[1] + l(k)[1]];
    }
    let mut poses = Vec::with_capacity(input.len());
    for (i, (k, alpha)) in segments(pb_poses, nodes).into_iter().enumerate() {
        let p = input[i];
        if i == 0 {
            poses.push(P3 { x: refined[0][0], y: refined[0][1], yaw: p.yaw });
            continue;
        }
        let (lk, lk1) = (l(k), l(k + 1));
        let base = input[nodes[k]];
        let (s, co) = theta[k + 1].sin_cos();
        let (dx, dy) = (p.x - base.x, p.y - base.y);
        let lerp = |a: f64, b: f64| a + alpha * (b - a);
        poses.push(P3 {
            x: refined[k][0] - lk[0] + co * dx - s * dy + lerp(lk[0], lk1[0]),
            y: refined[k][1] - lk[1] + s * dx + co * dy + lerp(lk[1], lk1[1]),
            yaw: p.yaw + lerp(theta[k], theta[k + 1]),
        });
    }
    Ok(MlpResult { poses, epochs: trained.epochs, final_loss: trained.final_loss })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wiggly open trajectory of `t` frames (the gap is what the loss closes).
    fn frames(t: usize) -> Vec<P3Like> {
        let mut rng = SplitMix64::new(7);
        let (mut x, mut y, mut yaw) = (0.0, 0.0, 0.0);
        (0..t)
            .map(|_| {
                let f = (x, y, yaw);
                yaw += rng.uniform(-0.3, 0.3);
                x += 0.1 * f64::cos(yaw);
                y += 0.1 * f64::sin(yaw);
                f
            })
            .collect()
    }

    fn loss_at(net: &Net<f64>, work: &mut Work<f64>, problem: &mut Problem) -> f64 {
        work.forward(net);
        problem.eval(&work.o, None).total()
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // indices name the parameter in the failure message
    fn gradient_matches_central_differences_in_every_layer() {
        let fr = frames(50);
        let hidden = 16;
        // every layer random (the zero last layer would hide layers 1 and 2's gradients)
        let mut net = Net::<f64>::new(hidden, 3, false);
        // scale layer 3 up so that every term of the loss is active and of order one
        for v in net.params[4].iter_mut() {
            *v *= 4.0;
        }
        let mut problem = Problem::new(&fr, 0.7);
        let mut work = Work::<f64>::new(hidden, fr.len());
        work.forward(&net);
        let terms = problem.eval(&work.o, Some(&mut work.d_o));
        assert!(terms.closure > 0.0 && terms.rotation > 0.0, "{terms:?}");
        assert!(terms.smoothness > 0.0 && terms.yaw_closure > 0.0, "{terms:?}");
        eprintln!("loss terms at the checked point: {terms:?}");
        work.backward(&net);
        let analytic = work.grads.clone();
        let h = 1e-5;
        let mut checked = 0;
        let mut worst = 0.0f64;
        for layer in 0..6 {
            for idx in 0..net.params[layer].len() {
                let orig = net.params[layer][idx];
                net.params[layer][idx] = orig + h;
                let lp = loss_at(&net, &mut work, &mut problem);
                net.params[layer][idx] = orig - h;
                let lm = loss_at(&net, &mut work, &mut problem);
                net.params[layer][idx] = orig;
                let fd = (lp - lm) / (2.0 * h);
                let an = analytic[layer][idx];
                let rel = (fd - an).abs() / an.abs().max(fd.abs()).max(1e-3);
                worst = worst.max(rel);
                assert!(rel < 1e-5, "layer {layer} index {idx}: analytic {an}, fd {fd}, rel {rel}");
                checked += 1;
            }
        }
        // 16 + 16 + 256 + 16 + 48 + 3
        assert_eq!(checked, 355);
        assert!(worst < 1e-5, "{worst}");
        eprintln!("worst relative error {worst:e} over {checked} parameters");
    }

    #[test]
    fn starts_at_the_identity() {
        let fr = frames(30);
        let mut net = Net::<f64>::new(8, 0, true);
        let mut problem = Problem::new(&fr, 0.0);
        let mut work = Work::<f64>::new(8, fr.len());
        work.forward(&net);
        let terms = problem.eval(&work.o, None);
        let gap2 = (fr[29].0 - fr[0].0).powi(2) + (fr[29].1 - fr[0].1).powi(2);
        assert!((terms.closure - gap2).abs() < 1e-12);
        assert_eq!(terms.smoothness, 0.0);
        let cfg = MlpConfig { hidden: 8, epochs: 0, ..MlpConfig::default() };
        let r = train_net(&mut net, &fr, &cfg).unwrap();
        assert!(r.outputs.iter().all(|o| *o == [0.0; 3]));
    }

    #[test]
    fn training_closes_the_gap() {
        let fr = frames(60);
        let cfg = MlpConfig { precision: Precision::F64, ..MlpConfig::default() };
        let r = train::<f64>(&fr, &cfg).unwrap();
        let gap2 = (fr[59].0 - fr[0].0).powi(2) + (fr[59].1 - fr[0].1).powi(2);
        assert!(r.final_loss < 0.05 * gap2, "loss {} vs gap² {gap2}", r.final_loss);
    }

    #[test]
    fn splitmix_is_the_reference() {
        // the first outputs of splitmix64 seeded with 0 (the reference implementation's)
        let mut r = SplitMix64::new(0);
        assert_eq!(r.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(r.next_u64(), 0x6E78_9E6A_A1B9_65F4);
    }
}
