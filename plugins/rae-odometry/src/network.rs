//! The velocity network: an ONNX model run with tract (paper, section III-B).
//!
//! Why this shape: the rotation-augmented ensemble needs K forward passes per window; running
//! them as one batch of K is what keeps RAE K = 5 well under 5× the cost of K = 1. So the model
//! is loaded once, its input fact is fixed to `[K, 6, 64]` f32 (channels first: acc xyz, gyr
//! xyz in the HACF; 64 samples = 1.28 s at 50 Hz), optimised for exactly that shape, and
//! [`VelocityNet::predict`] runs all windows it is given in batches of K (padding the last
//! batch with zeros, whose answers are dropped). Output: `[K, 2]` velocities in m/s, in the
//! frame of the input window.
//!
//! A model exported with a dynamic batch dimension (`torch.onnx.export(..., dynamic_axes)`)
//! and one exported with a fixed batch equal to K both load; a model whose output is not
//! `[K, 2]` is refused at load time with the shape it produced.
//!
//! `toy` (feature `test-support`) builds small ONNX models in memory (no Python, no torch): exactly
//! rotation-equivariant and plain linear maps for the tests, and a RoNIN-sized ResNet1D with
//! random weights for the bench.

use std::path::{Path, PathBuf};

use nalgebra::Vector2;
use tract_onnx::prelude::*;

/// Samples per window (τ = 64: 1.28 s at 50 Hz, the paper's).
pub const WINDOW: usize = 64;
/// Input channels: acc x, y, z then gyr x, y, z, all in the HACF.
pub const CHANNELS: usize = 6;

/// One network input: `[channel][time]`, channels-first as the model expects.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window(pub [[f32; WINDOW]; CHANNELS]);

impl Default for Window {
    fn default() -> Self {
        Window([[0.0; WINDOW]; CHANNELS])
    }
}

impl Window {
    /// True when every value is finite.
    pub fn is_finite(&self) -> bool {
        self.0.iter().flatten().all(|v| v.is_finite())
    }
}

/// Why the network could not be loaded or run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NetworkError {
    /// The file could not be read or parsed as ONNX, or tract could not type/optimise it.
    #[error(
        "velocity model {path}: cannot load it as an ONNX model with input [{batch}, 6, 64] f32: {reason} \
         (check `model` in the odometry config; the model must take one [batch, 6, 64] input and return [batch, 2])"
    )]
    Load {
        /// The model file (or `<memory>`).
        path: PathBuf,
        /// The batch size it was being fixed to.
        batch: usize,
        /// tract's explanation.
        reason: String,
    },
    /// The model loaded but its output is not `[batch, 2]`.
    #[error(
        "velocity model {path}: output shape is {shape}, expected [{batch}, 2] (a 2D velocity per window)"
    )]
    OutputShape {
        /// The model file.
        path: PathBuf,
        /// Expected batch.
        batch: usize,
        /// What it produced.
        shape: String,
    },
    /// The model's `piggyback.frame` metadata names a frame the stage does not know.
    #[error(
        "velocity model {path}: metadata piggyback.frame = {frame:?}: expected \"hacf\" or \"heading\" (re-export it with training/export_onnx.py)"
    )]
    Frame {
        /// The model file.
        path: PathBuf,
        /// What the metadata says.
        frame: String,
    },
    /// A batch size of 0.
    #[error("velocity model: batch size must be at least 1")]
    ZeroBatch,
    /// tract failed while running.
    #[error("velocity model {path}: inference failed: {reason}")]
    Run {
        /// The model file.
        path: PathBuf,
        /// tract's explanation.
        reason: String,
    },
}

type Plan = Arc<TypedRunnableModel>;

/// The frame a model's input windows and output velocity are expressed in: the ONNX metadata
/// `piggyback.frame` written by `training/export_onnx.py` (absent: `hacf`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ModelFrame {
    /// The heading-agnostic coordinate frame (the paper's; the RAE rotates it about gravity).
    #[default]
    Hacf,
    /// The HACF turned by −ψ, ψ the phone's HACF heading at the window's newest sample: x is
    /// the phone's forward axis. Not rotation-equivariant, so only K = 1.
    Heading,
}

impl ModelFrame {
    /// `"hacf"` or `"heading"`.
    pub fn as_str(self) -> &'static str {
        match self {
            ModelFrame::Hacf => "hacf",
            ModelFrame::Heading => "heading",
        }
    }
}

/// Metadata key naming the model's frame.
pub const FRAME_METADATA: &str = "piggyback.frame";

/// A loaded, optimised velocity network with a fixed batch size.
pub struct VelocityNet {
    plan: Plan,
    batch: usize,
    plan_batch: usize,
    path: PathBuf,
    frame: ModelFrame,
}

impl std::fmt::Debug for VelocityNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VelocityNet").field("path", &self.path).field("batch", &self.batch).finish()
    }
}

impl VelocityNet {
    /// Loads `path` and optimises it for a batch of `batch` windows.
    pub fn load(path: impl AsRef<Path>, batch: usize) -> Result<Self, NetworkError> {
        let path = path.as_ref().to_path_buf();
        let model = tract_onnx::onnx().model_for_path(&path).map_err(|e| NetworkError::Load {
            path: path.clone(),
            batch,
            reason: format!("{e:#}"),
        })?;
        Self::from_inference_model(model, batch, path)
    }

    /// Loads a model from its ONNX bytes (tests, benches, embedded models).
    pub fn from_bytes(bytes: &[u8], batch: usize) -> Result<Self, NetworkError> {
        let path = PathBuf::from("<memory>");
        let model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).map_err(|e| {
            NetworkError::Load { path: path.clone(), batch, reason: format!("{e:#}") }
        })?;
        Self::from_inference_model(model, batch, path)
    }

    fn from_inference_model(
        model: InferenceModel,
        batch: usize,
        path: PathBuf,
    ) -> Result<Self, NetworkError> {
        if batch == 0 {
            return Err(NetworkError::ZeroBatch);
        }
        let frame = Self::frame_of(&model, &path)?;
        match Self::plan_for(model.clone(), batch, &path) {
            Ok(plan) => {
                tracing::info!(model = %path.display(), batch, frame = frame.as_str(), "velocity network loaded");
                Ok(Self { plan, batch, plan_batch: batch, path, frame })
            }
            // a model exported with a fixed batch of 1 (no dynamic axis): K passes of one
            Err(first) if batch > 1 => match Self::plan_for(model, 1, &path) {
                Ok(plan) => {
                    tracing::warn!(
                        model = %path.display(),
                        batch,
                        "velocity model only accepts a batch of 1 (export it with a dynamic batch axis): running {batch} passes per window"
                    );
                    Ok(Self { plan, batch, plan_batch: 1, path, frame })
                }
                Err(_) => Err(first),
            },
            Err(e) => Err(e),
        }
    }

    fn frame_of(model: &InferenceModel, path: &Path) -> Result<ModelFrame, NetworkError> {
        let key = format!("onnx.metadata_props.{FRAME_METADATA}");
        let Some(value) = model.properties.get(&key) else { return Ok(ModelFrame::Hacf) };
        let view = value.to_plain_array_view::<String>();
        let value =
            view.as_ref().ok().and_then(|v| v.iter().next()).map_or("<not a string>", |s| s);
        match value {
            "hacf" => Ok(ModelFrame::Hacf),
            "heading" => Ok(ModelFrame::Heading),
            other => {
                Err(NetworkError::Frame { path: path.to_path_buf(), frame: other.to_string() })
            }
        }
    }

    fn plan_for(model: InferenceModel, batch: usize, path: &Path) -> Result<Plan, NetworkError> {
        let load = |e: TractError| NetworkError::Load {
            path: path.to_path_buf(),
            batch,
            reason: format!("{e:#}"),
        };
        let typed = model
            .with_input_fact(0, f32::fact([batch, CHANNELS, WINDOW]).into())
            .and_then(|m| m.into_optimized())
            .map_err(load)?;
        let out_fact = typed.output_fact(0).map_err(load)?.clone();
        let shape: Vec<Option<usize>> =
            out_fact.shape.iter().map(|d| d.to_i64().ok().map(|v| v as usize)).collect();
        if shape != [Some(batch), Some(2)] {
            return Err(NetworkError::OutputShape {
                path: path.to_path_buf(),
                batch,
                shape: format!("{:?}", out_fact.shape),
            });
        }
        typed.into_runnable().map_err(load)
    }

    /// The batch the plan itself takes: [`batch`](Self::batch), or 1 for a model exported with
    /// a fixed batch of 1.
    pub fn plan_batch(&self) -> usize {
        self.plan_batch
    }

    /// The number of windows one [`predict`](Self::predict) call is built for (K).
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The frame the model expects its windows in.
    pub fn frame(&self) -> ModelFrame {
        self.frame
    }

    /// One velocity (m/s, frame of the window) per window, in order. Runs `windows` in batches
    /// of [`plan_batch`](Self::plan_batch); with exactly `batch` windows and a model with a
    /// dynamic (or matching) batch axis that is one forward pass.
    pub fn predict(&self, windows: &[Window]) -> Result<Vec<Vector2<f64>>, NetworkError> {
        let mut out = Vec::with_capacity(windows.len());
        let b = self.plan_batch;
        for chunk in windows.chunks(b) {
            let mut input = vec![0f32; b * CHANNELS * WINDOW];
            for (k, w) in chunk.iter().enumerate() {
                for (c, ch) in w.0.iter().enumerate() {
                    let o = (k * CHANNELS + c) * WINDOW;
                    input[o..o + WINDOW].copy_from_slice(ch);
                }
            }
            let run = |e: TractError| NetworkError::Run {
                path: self.path.clone(),
                reason: format!("{e:#}"),
            };
            let tensor = Tensor::from_shape(&[b, CHANNELS, WINDOW], &input).map_err(run)?;
            let result = self.plan.run(tvec!(tensor.into())).map_err(run)?;
            let first = result.first().ok_or_else(|| NetworkError::Run {
                path: self.path.clone(),
                reason: "the model returned no output".into(),
            })?;
            let view = first.to_plain_array_view::<f32>().map_err(run)?;
            let flat: Vec<f32> = view.iter().copied().collect();
            for k in 0..chunk.len() {
                out.push(Vector2::new(flat[2 * k] as f64, flat[2 * k + 1] as f64));
            }
        }
        Ok(out)
    }
}

/// Small ONNX models built in memory with tract's own protobuf types (no Python, no torch),
/// for tests and benches. Every model takes `input` `[batch, 6, 64]` f32 (batch a
/// `dim_param`, i.e. dynamic) and returns `output` `[batch, 2]`.
///
/// Test support only: compiled for this crate's unit tests and with the `test-support`
/// feature (this crate's integration tests and benches enable it through a dev-dependency
/// on the crate itself; another crate's tests name it in their dev-dependencies).
#[cfg(any(test, feature = "test-support"))]
pub mod toy {
    use tract_onnx::pb;
    use tract_onnx::pb::attribute_proto::AttributeType;
    use tract_onnx::pb::tensor_proto::DataType;
    use tract_onnx::pb::tensor_shape_proto::{Dimension, dimension};

    use super::{CHANNELS, WINDOW};

    fn value_info(name: &str, dims: &[Option<i64>]) -> pb::ValueInfoProto {
        let dim = dims
            .iter()
            .map(|d| Dimension {
                value: Some(match d {
                    Some(v) => dimension::Value::DimValue(*v),
                    None => dimension::Value::DimParam("batch".into()),
                }),
                ..Default::default()
            })
            .collect();
        pb::ValueInfoProto {
            name: name.into(),
            r#type: Some(pb::TypeProto {
                value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                    elem_type: DataType::Float as i32,
                    shape: Some(pb::TensorShapeProto { dim }),
                })),
                ..Default::default()
            }),
            ..Default::default()
        }
    }

    fn tensor(name: &str, dims: &[i64], data: Vec<f32>) -> pb::TensorProto {
        pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: DataType::Float as i32,
            float_data: data,
            ..Default::default()
        }
    }

    fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
        pb::AttributeProto {
            name: name.into(),
            r#type: AttributeType::Ints as i32,
            ints: v.to_vec(),
            ..Default::default()
        }
    }

    fn int(name: &str, v: i64) -> pb::AttributeProto {
        pb::AttributeProto {
            name: name.into(),
            r#type: AttributeType::Int as i32,
            i: v,
            ..Default::default()
        }
    }

    fn node(
        op: &str,
        inputs: &[&str],
        output: &str,
        attrs: Vec<pb::AttributeProto>,
    ) -> pb::NodeProto {
        pb::NodeProto {
            op_type: op.into(),
            name: output.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            attribute: attrs,
            ..Default::default()
        }
    }

    fn model(nodes: Vec<pb::NodeProto>, init: Vec<pb::TensorProto>) -> Vec<u8> {
        model_with_batch(nodes, init, None)
    }

    fn model_with_batch(
        nodes: Vec<pb::NodeProto>,
        init: Vec<pb::TensorProto>,
        batch: Option<i64>,
    ) -> Vec<u8> {
        use prost::Message;
        let graph = pb::GraphProto {
            name: "piggyback-toy".into(),
            node: nodes,
            initializer: init,
            input: vec![value_info("input", &[batch, Some(CHANNELS as i64), Some(WINDOW as i64)])],
            output: vec![value_info("output", &[batch, Some(2)])],
            ..Default::default()
        };
        let m = pb::ModelProto {
            ir_version: 7,
            producer_name: "piggyback-rae-odometry toy".into(),
            opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 13 }],
            graph: Some(graph),
            ..Default::default()
        };
        m.encode_to_vec()
    }

    /// `output = mean_t(input) · W + b`: a linear map of the per-channel time means.
    /// `weights[c] = (w_vx, w_vy)` for input channel `c`.
    pub fn linear(weights: [[f32; 2]; CHANNELS], bias: [f32; 2]) -> Vec<u8> {
        let w: Vec<f32> = weights.iter().flatten().copied().collect();
        model(
            vec![
                node(
                    "ReduceMean",
                    &["input"],
                    "mean",
                    vec![ints("axes", &[2]), int("keepdims", 0)],
                ),
                node("MatMul", &["mean", "W"], "lin", vec![]),
                node("Add", &["lin", "b"], "output", vec![]),
            ],
            vec![tensor("W", &[CHANNELS as i64, 2], w), tensor("b", &[2], bias.to_vec())],
        )
    }

    /// [`linear`] as a torch export without a dynamic axis would write it: input fixed to
    /// `[1, 6, 64]` and a final `Reshape` to the constant `[1, 2]`, so it only runs a batch of 1.
    pub fn linear_fixed_batch1(weights: [[f32; 2]; CHANNELS], bias: [f32; 2]) -> Vec<u8> {
        let w: Vec<f32> = weights.iter().flatten().copied().collect();
        let shape = pb::TensorProto {
            name: "shape".into(),
            dims: vec![2],
            data_type: DataType::Int64 as i32,
            int64_data: vec![1, 2],
            ..Default::default()
        };
        model_with_batch(
            vec![
                node(
                    "ReduceMean",
                    &["input"],
                    "mean",
                    vec![ints("axes", &[2]), int("keepdims", 0)],
                ),
                node("MatMul", &["mean", "W"], "lin", vec![]),
                node("Add", &["lin", "b"], "sum", vec![]),
                node("Reshape", &["sum", "shape"], "output", vec![]),
            ],
            vec![tensor("W", &[CHANNELS as i64, 2], w), tensor("b", &[2], bias.to_vec()), shape],
            Some(1),
        )
    }

    /// An exactly z-rotation-equivariant network: `v = (a + bJ) · mean(acc_xy) + (c + dJ) ·
    /// mean(gyr_xy)` with `J` the 90° rotation. Rotating the window's xy by θ rotates `v` by θ.
    pub fn equivariant(a: f32, b: f32, c: f32, d: f32) -> Vec<u8> {
        // out = in · W: row acc_x → (a, b), acc_y → (-b, a); same for gyr with (c, d).
        linear([[a, b], [-b, a], [0.0, 0.0], [c, d], [-d, c], [0.0, 0.0]], [0.0, 0.0])
    }

    /// `model` (ONNX bytes) with the metadata `piggyback.frame = frame`, as
    /// `training/export_onnx.py` writes it.
    pub fn with_frame(model: &[u8], frame: &str) -> Vec<u8> {
        use prost::Message;
        // a toy model of ours always decodes
        let mut m = pb::ModelProto::decode(model).unwrap_or_default();
        m.metadata_props.retain(|e| e.key != super::FRAME_METADATA);
        m.metadata_props.push(pb::StringStringEntryProto {
            key: super::FRAME_METADATA.into(),
            value: frame.into(),
        });
        m.encode_to_vec()
    }

    /// A deterministic pseudo-random generator (splitmix64) for reproducible weights.
    struct Rng(u64);
    impl Rng {
        fn next_f32(&mut self) -> f32 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
        fn weights(&mut self, n: usize, fan_in: usize) -> Vec<f32> {
            let s = (6.0 / fan_in as f32).sqrt();
            (0..n).map(|_| self.next_f32() * s).collect()
        }
    }

    /// The RoNIN ResNet1D layout (stem conv k7 s2 + max-pool k3 s2, four stages of two basic
    /// blocks with `base`, 2·base, 4·base, 8·base channels and strides 1, 2, 2, 2, then RoNIN's
    /// FC output module: 1×1 conv to 128 channels, flatten, FC 512, FC 512, FC 2) with random
    /// weights and batch norm folded away. Same compute as the trained model (base = 64:
    /// about 4.3 million parameters); only for timing.
    pub fn resnet1d(base: usize, seed: u64) -> Vec<u8> {
        let mut rng = Rng(seed);
        let mut nodes = Vec::new();
        let mut init = Vec::new();
        let mut conv = |nodes: &mut Vec<pb::NodeProto>,
                        init: &mut Vec<pb::TensorProto>,
                        input: &str,
                        out: &str,
                        cin: usize,
                        cout: usize,
                        k: usize,
                        stride: usize| {
            let (w, b) = (format!("{out}.w"), format!("{out}.b"));
            init.push(tensor(
                &w,
                &[cout as i64, cin as i64, k as i64],
                rng.weights(cout * cin * k, cin * k),
            ));
            init.push(tensor(&b, &[cout as i64], vec![0.0; cout]));
            let pad = (k / 2) as i64;
            nodes.push(node(
                "Conv",
                &[input, &w, &b],
                out,
                vec![
                    ints("kernel_shape", &[k as i64]),
                    ints("strides", &[stride as i64]),
                    ints("pads", &[pad, pad]),
                ],
            ));
        };
        conv(&mut nodes, &mut init, "input", "stem", CHANNELS, base, 7, 2);
        nodes.push(node("Relu", &["stem"], "stem.r", vec![]));
        nodes.push(node(
            "MaxPool",
            &["stem.r"],
            "pool",
            vec![ints("kernel_shape", &[3]), ints("strides", &[2]), ints("pads", &[1, 1])],
        ));
        let mut x = "pool".to_string();
        let mut cin = base;
        let mut len = WINDOW.div_ceil(2).div_ceil(2);
        for (stage, (mult, stride)) in [(1, 1), (2, 2), (4, 2), (8, 2)].into_iter().enumerate() {
            let cout = base * mult;
            for block in 0..2 {
                let s = if block == 0 { stride } else { 1 };
                let p = format!("s{stage}b{block}");
                conv(&mut nodes, &mut init, &x, &format!("{p}.c1"), cin, cout, 3, s);
                nodes.push(node("Relu", &[&format!("{p}.c1")], &format!("{p}.r1"), vec![]));
                conv(
                    &mut nodes,
                    &mut init,
                    &format!("{p}.r1"),
                    &format!("{p}.c2"),
                    cout,
                    cout,
                    3,
                    1,
                );
                let skip = if s != 1 || cin != cout {
                    conv(&mut nodes, &mut init, &x, &format!("{p}.down"), cin, cout, 1, s);
                    format!("{p}.down")
                } else {
                    x.clone()
                };
                nodes.push(node("Add", &[&format!("{p}.c2"), &skip], &format!("{p}.sum"), vec![]));
                nodes.push(node("Relu", &[&format!("{p}.sum")], &format!("{p}.out"), vec![]));
                x = format!("{p}.out");
                cin = cout;
            }
            if stride == 2 {
                len = len.div_ceil(2);
            }
        }
        conv(&mut nodes, &mut init, &x, "head.conv", cin, 128, 1, 1);
        nodes.push(node("Flatten", &["head.conv"], "head.flat", vec![int("axis", 1)]));
        let mut fc = |nodes: &mut Vec<pb::NodeProto>,
                      input: &str,
                      out: &str,
                      fin: usize,
                      fout: usize,
                      relu: bool| {
            let (w, b) = (format!("{out}.w"), format!("{out}.b"));
            init.push(tensor(&w, &[fout as i64, fin as i64], rng.weights(fout * fin, fin)));
            init.push(tensor(&b, &[fout as i64], vec![0.0; fout]));
            let g = if relu { format!("{out}.g") } else { out.to_string() };
            nodes.push(node("Gemm", &[input, &w, &b], &g, vec![int("transB", 1)]));
            if relu {
                nodes.push(node("Relu", &[&g], out, vec![]));
            }
        };
        fc(&mut nodes, "head.flat", "fc1", 128 * len, 512, true);
        fc(&mut nodes, "fc1", "fc2", 512, 512, true);
        fc(&mut nodes, "fc2", "output", 512, 2, false);
        model(nodes, init)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn window(f: impl Fn(usize, usize) -> f32) -> Window {
        let mut w = Window::default();
        for c in 0..CHANNELS {
            for t in 0..WINDOW {
                w.0[c][t] = f(c, t);
            }
        }
        w
    }

    #[test]
    fn linear_toy_model_runs_in_one_batch() {
        let bytes = toy::linear(
            [[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.5, 0.0]],
            [0.1, -0.1],
        );
        let net = VelocityNet::from_bytes(&bytes, 3).unwrap();
        assert_eq!(net.batch(), 3);
        let ws: Vec<Window> =
            (0..5).map(|k| window(|c, t| (c as f32 + 1.0) * (k as f32) + t as f32 * 0.0)).collect();
        let v = net.predict(&ws).unwrap();
        assert_eq!(v.len(), 5);
        for (k, v) in v.iter().enumerate() {
            let k = k as f64;
            // mean acc_x = k, acc_y = 2k, gyr_z = 6k
            assert!((v.x - (k + 0.5 * 6.0 * k + 0.1)).abs() < 1e-4, "{k} {v:?}");
            assert!((v.y - (2.0 * 2.0 * k - 0.1)).abs() < 1e-4, "{k} {v:?}");
        }
    }

    #[test]
    fn loads_from_a_file_and_reports_bad_files() {
        let dir = std::env::temp_dir().join(format!("piggyback-net-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("toy.onnx");
        std::fs::write(&p, toy::equivariant(1.0, 0.0, 0.0, 0.0)).unwrap();
        let net = VelocityNet::load(&p, 1).unwrap();
        let v = net.predict(&[window(|c, _| if c == 0 { 0.3 } else { 0.0 })]).unwrap();
        assert!((v[0] - Vector2::new(0.3, 0.0)).norm() < 1e-6);
        let bad = dir.join("bad.onnx");
        std::fs::write(&bad, b"not onnx").unwrap();
        let e = VelocityNet::load(&bad, 1).unwrap_err();
        assert!(e.to_string().contains("bad.onnx"), "{e}");
        let e = VelocityNet::load(dir.join("missing.onnx"), 1).unwrap_err();
        assert!(e.to_string().contains("missing.onnx"), "{e}");
        assert!(matches!(
            VelocityNet::from_bytes(&toy::equivariant(1.0, 0.0, 0.0, 0.0), 0),
            Err(NetworkError::ZeroBatch)
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_model_with_a_fixed_batch_of_one_runs_k_passes() {
        let w = [[1.0, 0.0], [0.0, 2.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.5, 0.0]];
        let fixed = toy::linear_fixed_batch1(w, [0.1, -0.1]);
        let dynamic = toy::linear(w, [0.1, -0.1]);
        let net = VelocityNet::from_bytes(&fixed, 3).unwrap();
        assert_eq!((net.batch(), net.plan_batch()), (3, 1));
        let reference = VelocityNet::from_bytes(&dynamic, 3).unwrap();
        assert_eq!(reference.plan_batch(), 3);
        let ws: Vec<Window> =
            (0..3).map(|k| window(|c, t| (c * 7 + t + k) as f32 * 0.01)).collect();
        let (a, b) = (net.predict(&ws).unwrap(), reference.predict(&ws).unwrap());
        for (a, b) in a.iter().zip(&b) {
            assert!((a - b).norm() < 1e-6);
        }
    }

    #[test]
    fn resnet_sized_model_loads_and_runs() {
        let bytes = toy::resnet1d(8, 1);
        let net = VelocityNet::from_bytes(&bytes, 2).unwrap();
        let v = net.predict(&[window(|c, t| (c + t) as f32 * 0.01); 2]).unwrap();
        assert_eq!(v.len(), 2);
        assert!(v.iter().all(|v| v.x.is_finite() && v.y.is_finite()));
        assert!((v[0] - v[1]).norm() < 1e-6);
    }
}
