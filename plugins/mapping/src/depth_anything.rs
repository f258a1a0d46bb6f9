//! Metric depth from the capture's picture with a Depth Anything V2 (metric, indoor) ONNX model,
//! run by tract on a worker thread ([`DepthAnything`], a [`DepthProvider`]).
//!
//! The model is a path in the config (no weights are downloaded or committed; see
//! `models/README.md` for where a user gets one). It is loaded and checked once when the stage
//! starts — a file that is not ONNX, or a model whose signature is not `[1, 3, H, W]` in and
//! `[1, H, W]` (or `[1, 1, H, W]`) out, is one clear error then, not at the first capture — and
//! optimised for the captures' size at the first capture (one plan per picture size, kept).
//!
//! Per capture, as the model expects (the reference's `Resize(keep_aspect_ratio,
//! ensure_multiple_of=14, lower_bound)` and `NormalizeImage`): the stored JPEG decoded to RGB,
//! resized (bilinear) so that its shorter side is `input_size` (518) and both sides are
//! multiples of 14 (the longer side rounded), ImageNet mean/std normalisation, NCHW f32; the
//! output resized back (bilinear) to the picture's size and multiplied by `scale` (the metric
//! models answer in metres; the paper rescaled its maximum depth on training data, which
//! `scale` stands for). Each capture's time is logged.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tract_onnx::prelude::*;

use crate::geometry::{DepthMap, Intrinsics};
use crate::perception::{Answer, CaptureInput, DepthProvider, PerceptionError, Provenance};

/// ImageNet normalisation, RGB.
const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// The model's patch size: input sides are multiples of it.
const PATCH: u32 = 14;

/// `[stages.config.depth_anything]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthAnythingConfig {
    /// The ONNX file (relative to the working directory). Required.
    pub model: PathBuf,
    /// The shorter side of the model's input, pixels (518, the model's training size).
    pub input_size: u32,
    /// Metres per unit of the model's output (1 for the metric models).
    pub scale: f64,
    /// Where the capture trigger stores the pictures (its `dir`).
    pub images_dir: PathBuf,
}

impl Default for DepthAnythingConfig {
    fn default() -> Self {
        Self {
            model: PathBuf::new(),
            input_size: 518,
            scale: 1.0,
            images_dir: PathBuf::from("out/captures"),
        }
    }
}

/// Why the model cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DepthModelError {
    #[error(
        "depth_anything.model = {path:?}: {why} (a Depth Anything V2 metric ONNX export: input [1, 3, H, W], output [1, H, W]; see models/README.md)"
    )]
    Model { path: PathBuf, why: String },
    #[error("depth_anything.{key} = {value}: expected {expected}")]
    Number { key: &'static str, value: f64, expected: &'static str },
}

type Plan = Arc<TypedRunnableModel>;

/// The loaded model: plans per input size.
struct Model {
    path: PathBuf,
    inference: InferenceModel,
    plans: HashMap<(u32, u32), Plan>,
}

impl Model {
    fn load(cfg: &DepthAnythingConfig) -> Result<Self, DepthModelError> {
        let path = cfg.model.clone();
        let err = |why: String| DepthModelError::Model { path: path.clone(), why };
        if path.as_os_str().is_empty() {
            return Err(err("no model given".into()));
        }
        let inference =
            tract_onnx::onnx().model_for_path(&path).map_err(|e| err(format!("{e:#}")))?;
        let mut m = Self { path: path.clone(), inference, plans: HashMap::new() };
        // the signature, checked now on the model's own size
        let side = cfg.input_size.div_ceil(PATCH) * PATCH;
        m.plan(side, side).map_err(err)?;
        Ok(m)
    }

    /// The plan for an input of `h` × `w`.
    fn plan(&mut self, h: u32, w: u32) -> Result<&Plan, String> {
        if !self.plans.contains_key(&(h, w)) {
            let inputs = self.inference.input_outlets().map_err(|e| format!("{e:#}"))?.len();
            let outputs = self.inference.output_outlets().map_err(|e| format!("{e:#}"))?.len();
            if inputs != 1 || outputs < 1 {
                return Err(format!("{inputs} input(s) and {outputs} output(s), expected 1 and 1"));
            }
            let typed = self
                .inference
                .clone()
                .with_input_fact(0, f32::fact([1, 3, h as usize, w as usize]).into())
                .and_then(|m| m.into_optimized())
                .map_err(|e| format!("not an image model of [1, 3, {h}, {w}]: {e:#}"))?;
            let fact = typed.output_fact(0).map_err(|e| format!("{e:#}"))?.clone();
            let shape: Vec<Option<usize>> =
                fact.shape.iter().map(|d| d.to_i64().ok().map(|v| v as usize)).collect();
            let (h, w) = (h as usize, w as usize);
            let ok = shape == [Some(1), Some(h), Some(w)]
                || shape == [Some(1), Some(1), Some(h), Some(w)];
            if !ok {
                return Err(format!(
                    "its output for a [1, 3, {h}, {w}] input is {:?}, expected [1, {h}, {w}]",
                    fact.shape
                ));
            }
            let plan = typed.into_runnable().map_err(|e| format!("{e:#}"))?;
            self.plans.insert((h as u32, w as u32), plan);
        }
        self.plans.get(&(h, w)).ok_or_else(|| "no plan".to_string())
    }
}

/// The model's input size for a picture of `w` × `h`: the shorter side `input_size`, both
/// sides multiples of 14 (rounded, never below the lower bound: the reference's
/// `ensure_multiple_of` with `lower_bound`).
pub fn input_size(w: u32, h: u32, input_size: u32) -> (u32, u32) {
    let scale = f64::from(input_size) / f64::from(w.min(h));
    let fit = |x: u32| {
        let v = f64::from(x) * scale;
        let mut m = (v / f64::from(PATCH)).round() as u32 * PATCH;
        if f64::from(m) < v.min(f64::from(input_size)) - 1e-9 || m == 0 {
            m = (v / f64::from(PATCH)).ceil() as u32 * PATCH;
        }
        m.max(PATCH)
    };
    (fit(w), fit(h))
}

/// Bilinear resampling of a single-channel `sw` × `sh` image to `dw` × `dh` (pixel centres
/// aligned, as `align_corners = false`).
pub fn resize_bilinear(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
    let mut out = vec![0f32; dw * dh];
    let (fx, fy) = (sw as f64 / dw as f64, sh as f64 / dh as f64);
    for j in 0..dh {
        let y = ((j as f64 + 0.5) * fy - 0.5).clamp(0.0, (sh - 1) as f64);
        let (y0, ty) = (y.floor() as usize, y - y.floor());
        let y1 = (y0 + 1).min(sh - 1);
        for i in 0..dw {
            let x = ((i as f64 + 0.5) * fx - 0.5).clamp(0.0, (sw - 1) as f64);
            let (x0, tx) = (x.floor() as usize, x - x.floor());
            let x1 = (x0 + 1).min(sw - 1);
            let at = |x: usize, y: usize| f64::from(src[y * sw + x]);
            let v = (1.0 - ty) * ((1.0 - tx) * at(x0, y0) + tx * at(x1, y0))
                + ty * ((1.0 - tx) * at(x0, y1) + tx * at(x1, y1));
            out[j * dw + i] = v as f32;
        }
    }
    out
}

/// The model's input tensor for an RGB picture: resized to `(w, h)`, normalised, NCHW.
pub fn preprocess(rgb: &image::RgbImage, w: u32, h: u32) -> Vec<f32> {
    let resized = image::imageops::resize(rgb, w, h, image::imageops::FilterType::Triangle);
    let plane = (w * h) as usize;
    let mut out = vec![0f32; 3 * plane];
    for (k, p) in resized.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + k] = (f32::from(p[c]) / 255.0 - MEAN[c]) / STD[c];
        }
    }
    out
}

struct Job {
    capture: u64,
    image: PathBuf,
    bytes: Option<Vec<u8>>,
    frame: Option<Intrinsics>,
}

/// Runs the model on a worker thread (see the module docs).
pub struct DepthAnything {
    jobs: Option<Sender<Job>>,
    answers: Receiver<Answer<DepthMap>>,
    worker: Option<std::thread::JoinHandle<()>>,
    images_dir: PathBuf,
    model: String,
    in_flight: usize,
}

impl DepthAnything {
    /// Loads and checks the model (an error names the file and what is wrong), then starts the
    /// worker.
    pub fn new(cfg: &DepthAnythingConfig) -> Result<Self, DepthModelError> {
        if cfg.input_size < PATCH || cfg.input_size > 4096 {
            return Err(DepthModelError::Number {
                key: "input_size",
                value: f64::from(cfg.input_size),
                expected: "pixels in [14, 4096] (the model's own: 518)",
            });
        }
        if !(cfg.scale.is_finite() && cfg.scale > 0.0) {
            return Err(DepthModelError::Number {
                key: "scale",
                value: cfg.scale,
                expected: "a finite number > 0 (1 for the metric models)",
            });
        }
        let mut model = Model::load(cfg)?;
        tracing::info!(model = %cfg.model.display(), input_size = cfg.input_size, "depth model loaded");
        let (jtx, jrx) = channel::<Job>();
        let (atx, arx) = channel();
        let (size, scale) = (cfg.input_size, cfg.scale);
        let name = model_name(&cfg.model);
        let provenance = Provenance { provider: "depth-anything-v2".into(), detail: name.clone() };
        let worker = std::thread::Builder::new()
            .name("depth-anything".into())
            .spawn(move || {
                while let Ok(job) = jrx.recv() {
                    let t0 = Instant::now();
                    let result = run_one(&mut model, &job, size, scale);
                    match &result {
                        Ok(_) => tracing::info!(
                            capture = job.capture,
                            seconds = t0.elapsed().as_secs_f64(),
                            "depth: capture measured"
                        ),
                        Err(e) => tracing::warn!(capture = job.capture, "depth: {e}"),
                    }
                    let a = Answer { capture: job.capture, result, provenance: provenance.clone() };
                    if atx.send(a).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| DepthModelError::Model {
                path: cfg.model.clone(),
                why: format!("cannot start its worker thread: {e}"),
            })?;
        Ok(Self {
            jobs: Some(jtx),
            answers: arx,
            worker: Some(worker),
            images_dir: cfg.images_dir.clone(),
            model: name,
            in_flight: 0,
        })
    }
}

fn model_name(p: &Path) -> String {
    p.file_name().map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned())
}

fn run_one(
    model: &mut Model,
    job: &Job,
    size: u32,
    scale: f64,
) -> Result<DepthMap, PerceptionError> {
    let invalid = |what: String| PerceptionError::Invalid { capture: job.capture, what };
    let Some(frame) = job.frame else {
        return Err(PerceptionError::Missing {
            capture: job.capture,
            what: "no camera intrinsics (camera_info or [camera] intrinsics)".into(),
        });
    };
    let bytes = match &job.bytes {
        Some(b) => b.clone(),
        None => std::fs::read(&job.image).map_err(|e| PerceptionError::Missing {
            capture: job.capture,
            what: format!("picture {}: {e}", job.image.display()),
        })?,
    };
    let rgb = image::load_from_memory(&bytes)
        .map_err(|e| invalid(format!("picture {}: {e}", job.image.display())))?
        .to_rgb8();
    let (w, h) = rgb.dimensions();
    let (iw, ih) = input_size(w, h, size);
    let input = preprocess(&rgb, iw, ih);
    let path = model.path.clone();
    let plan = model.plan(ih, iw).map_err(|e| invalid(format!("{}: {e}", path.display())))?;
    let run = |e: TractError| invalid(format!("{}: {e:#}", path.display()));
    let tensor = Tensor::from_shape(&[1, 3, ih as usize, iw as usize], &input).map_err(run)?;
    let out = plan.run(tvec!(tensor.into())).map_err(run)?;
    let first = out.first().ok_or_else(|| invalid("the model returned no output".into()))?;
    let view = first.to_plain_array_view::<f32>().map_err(run)?;
    let raw: Vec<f32> = view.iter().copied().collect();
    let back = resize_bilinear(&raw, iw as usize, ih as usize, w as usize, h as usize);
    let data = back.into_iter().map(|v| (f64::from(v) * scale) as f32).collect();
    // the picture's own intrinsics (a capture smaller or larger than camera_info says is scaled)
    let intr = if (frame.width, frame.height) == (w, h) { frame } else { frame.scaled(w, h) };
    DepthMap::new(intr, data).map_err(|e| invalid(e.to_string()))
}

impl DepthProvider for DepthAnything {
    fn source(&self) -> String {
        format!("depth-anything-v2:{}", self.model)
    }

    fn submit(&mut self, batch: &[CaptureInput<'_>]) {
        for c in batch {
            let job = Job {
                capture: c.capture.id,
                image: self.images_dir.join(&c.capture.image),
                bytes: c.image.map(<[u8]>::to_vec),
                frame: c.frame,
            };
            if c.capture.image.is_empty() && job.bytes.is_none() {
                tracing::warn!(
                    capture = c.capture.id,
                    "depth: the capture has no stored picture (store off or full)"
                );
            }
            match &self.jobs {
                Some(tx) if tx.send(job).is_ok() => self.in_flight += 1,
                _ => tracing::error!(capture = c.capture.id, "depth: the worker has stopped"),
            }
        }
    }

    fn poll(&mut self) -> Vec<Answer<DepthMap>> {
        let a: Vec<_> = self.answers.try_iter().collect();
        self.in_flight = self.in_flight.saturating_sub(a.len());
        a
    }

    fn pending(&self) -> usize {
        self.in_flight
    }
}

impl Drop for DepthAnything {
    fn drop(&mut self) {
        self.jobs = None; // the worker ends when its queue closes
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}
