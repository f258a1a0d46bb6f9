//! What a real phone's perception would answer instead of the truth (`simulate --perception
//! realistic`): the names and boxes of a multimodal LLM and the depth of a monocular metric depth
//! model, each drawn per run from its own random stream (so the IMU, the path and the pictures
//! are the same as the ideal run's) and recorded in the run's metadata (`perception`).
//!
//! **Names** (`products_seen`), per visible product: missed (`miss`); otherwise named as a
//! variant of its name (`variant`: the case changed, a plural, the brand or the size left out);
//! or as another product of the store (`wrong`: what a captioner confusing two packs says); its
//! box's edges jittered by `box_jitter` × the box's size (σ, each edge); named without a box
//! (`no_box`: a box of no area, as the captioner's answer without one).
//!
//! **Depth** (`depth`), per picture: one scale error (monocular metric depth is right up to a
//! scale that varies from picture to picture: a factor `N(1, depth_scale_sigma)`), then a
//! relative noise per pixel (`N(0, depth_noise)` × depth).
//!
//! The ranges the parameters are drawn from are in [`PerceptionParams::draw`]; they are
//! deliberately wide, a phone's models are not one model.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use crate::camera::SeenProduct;

/// `--perception`: the truth, or what real models would answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PerceptionSpec {
    /// The visible products' names and boxes and the depth as rendered.
    #[default]
    Ideal,
    /// Drawn per run ([`PerceptionParams`]).
    Realistic,
}

impl std::str::FromStr for PerceptionSpec {
    type Err = String;

    /// `ideal` or `realistic`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "ideal" => Ok(Self::Ideal),
            "realistic" => Ok(Self::Realistic),
            _ => Err(format!("{s:?}: expected ideal or realistic")),
        }
    }
}

/// The perception of one run (recorded as the metadata's `perception`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PerceptionParams {
    /// P(a visible product is not named).
    pub miss: f64,
    /// P(a named product is named as a variant of its name).
    pub variant: f64,
    /// P(a named product is named as another product of the store).
    pub wrong: f64,
    /// P(a named product comes without a box).
    pub no_box: f64,
    /// σ of each box edge, as a fraction of the box's width or height.
    pub box_jitter: f64,
    /// σ of the per-picture depth scale factor around 1.
    pub depth_scale_sigma: f64,
    /// σ of the per-pixel relative depth noise.
    pub depth_noise: f64,
}

impl PerceptionParams {
    /// Drawn from `r`.
    pub fn draw(r: &mut ChaCha8Rng) -> Self {
        Self {
            miss: r.random_range(0.05..0.25),
            variant: r.random_range(0.10..0.30),
            wrong: r.random_range(0.02..0.08),
            no_box: r.random_range(0.0..0.10),
            box_jitter: r.random_range(0.05..0.15),
            depth_scale_sigma: r.random_range(0.05..0.15),
            depth_noise: r.random_range(0.02..0.06),
        }
    }
}

/// Applies [`PerceptionParams`] to each frame's truth.
pub struct Perceiver {
    pub params: PerceptionParams,
    rng: ChaCha8Rng,
    /// The store's product names (what a wrong name is drawn from).
    names: Vec<String>,
}

/// A product as the perception names it: name, box, distance (as the truth's).
pub type Named = (String, SeenProduct, f64);

impl Perceiver {
    /// For a run with `params`, its draws from `rng`, over a store with `names`.
    pub fn new(params: PerceptionParams, rng: ChaCha8Rng, names: Vec<String>) -> Self {
        Self { params, rng, names }
    }

    /// The named products of a frame `width` × `height`, from the visible ones.
    pub fn names(&mut self, seen: Vec<Named>, width: u32, height: u32) -> Vec<Named> {
        let p = self.params;
        let mut out = Vec::with_capacity(seen.len());
        for (name, mut b, dist) in seen {
            if self.rng.random_bool(p.miss) {
                continue;
            }
            let u: f64 = self.rng.random();
            let name = if u < p.wrong && self.names.len() > 1 {
                let other = loop {
                    let k = self.rng.random_range(0..self.names.len());
                    if self.names[k] != name {
                        break k;
                    }
                };
                self.names[other].clone()
            } else if u < p.wrong + p.variant {
                variant(&name, &mut self.rng)
            } else {
                name
            };
            if self.rng.random_bool(p.no_box) {
                b.x_max = b.x_min;
                b.y_max = b.y_min;
            } else {
                let (w, h) = (f64::from(b.x_max - b.x_min), f64::from(b.y_max - b.y_min));
                let mut edge = |v: u32, size: f64, max: u32| {
                    let n = Normal::new(0.0, p.box_jitter * size)
                        .map_or(0.0, |d| d.sample(&mut self.rng));
                    (f64::from(v) + n).round().clamp(0.0, f64::from(max)) as u32
                };
                let (x0, x1) = (edge(b.x_min, w, width), edge(b.x_max, w, width));
                let (y0, y1) = (edge(b.y_min, h, height), edge(b.y_max, h, height));
                // a box stays a box: at least a pixel, its corners in order
                b.x_min = x0.min(x1);
                b.x_max = x0.max(x1).max(b.x_min + 1).min(width);
                b.y_min = y0.min(y1);
                b.y_max = y0.max(y1).max(b.y_min + 1).min(height);
            }
            out.push((name, b, dist));
        }
        out
    }

    /// A picture's depth as the model measures it (0 stays 0: no return).
    pub fn depth(&mut self, depth: &[f32]) -> Vec<f32> {
        let p = self.params;
        let scale = Normal::new(1.0, p.depth_scale_sigma).map_or(1.0, |d| d.sample(&mut self.rng));
        let scale = scale.max(0.2);
        let noise = Normal::new(0.0, p.depth_noise).ok();
        depth
            .iter()
            .map(|&z| {
                if z <= 0.0 {
                    return z;
                }
                let n = noise.map_or(0.0, |d| d.sample(&mut self.rng));
                (f64::from(z) * scale * (1.0 + n)).max(0.0) as f32
            })
            .collect()
    }
}

/// A variant of a product's name as a captioner may write it: the case changed, a plural, the
/// brand (first word) or the size (last word) left out.
fn variant(name: &str, r: &mut ChaCha8Rng) -> String {
    let words: Vec<&str> = name.split_whitespace().collect();
    match r.random_range(0..4) {
        0 => {
            if r.random_bool(0.5) {
                name.to_uppercase()
            } else {
                words
                    .iter()
                    .map(|w| {
                        let mut c = w.chars();
                        c.next().map_or(String::new(), |f| f.to_uppercase().chain(c).collect())
                    })
                    .collect::<Vec<_>>()
                    .join(" ")
            }
        }
        1 if !name.ends_with('s') => format!("{name}s"),
        2 if words.len() > 2 => words[1..].join(" "),
        3 if words.len() > 2 => words[..words.len() - 1].join(" "),
        _ => name.to_lowercase(),
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    fn seen(k: usize) -> Vec<Named> {
        (0..k)
            .map(|i| {
                let b = SeenProduct {
                    index: i,
                    x_min: 100,
                    y_min: 80,
                    x_max: 140,
                    y_max: 120,
                    pixels: 1600,
                };
                (format!("brand{} oat milk 1l", i % 7), b, 2.0)
            })
            .collect()
    }

    fn perceiver(seed: u64) -> Perceiver {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let p = PerceptionParams::draw(&mut r);
        let names = (0..7).map(|i| format!("brand{i} oat milk 1l")).collect();
        Perceiver::new(p, r, names)
    }

    #[test]
    fn names_are_missed_varied_and_confused_at_the_drawn_rates() {
        let mut p = perceiver(3);
        let n = 20_000;
        let got = p.names(seen(n), 320, 240);
        let pr = p.params;
        let sd = |q: f64| (q * (1.0 - q) / n as f64).sqrt();
        let kept = got.len() as f64 / n as f64;
        assert!((kept - (1.0 - pr.miss)).abs() < 4.0 * sd(pr.miss), "{kept} vs {pr:?}");
        let exact = got
            .iter()
            .filter(|(name, b, _)| name == &format!("brand{} oat milk 1l", b.index % 7))
            .count();
        // exact: neither a variant (a lowercased name is the name itself) nor a wrong name
        let changed = 1.0 - exact as f64 / got.len() as f64;
        assert!(
            changed > pr.wrong && changed < pr.wrong + pr.variant + 0.02,
            "{changed} vs {pr:?}"
        );
        let unboxed =
            got.iter().filter(|(_, b, _)| b.x_max == b.x_min).count() as f64 / got.len() as f64;
        assert!((unboxed - pr.no_box).abs() < 4.0 * sd(pr.no_box.max(1e-3)) + 1e-3, "{unboxed}");
        // every box inside the picture, in order
        assert!(got.iter().all(|(_, b, _)| b.x_min <= b.x_max && b.x_max <= 320 && b.y_max <= 240));
    }

    #[test]
    fn a_pictures_depth_is_scaled_as_one_and_noisy_per_pixel() {
        let mut p = perceiver(5);
        let truth = vec![2.0f32; 10_000];
        let mut scales = Vec::new();
        for _ in 0..200 {
            let d = p.depth(&truth);
            let mean = d.iter().map(|&z| f64::from(z)).sum::<f64>() / d.len() as f64 / 2.0;
            let rel: f64 =
                (d.iter().map(|&z| (f64::from(z) / 2.0 / mean - 1.0).powi(2)).sum::<f64>()
                    / d.len() as f64)
                    .sqrt();
            assert!((rel - p.params.depth_noise).abs() < 0.1 * p.params.depth_noise, "{rel}");
            scales.push(mean);
        }
        let m = scales.iter().sum::<f64>() / scales.len() as f64;
        let sd = (scales.iter().map(|s| (s - m).powi(2)).sum::<f64>() / scales.len() as f64).sqrt();
        assert!((m - 1.0).abs() < 0.03, "{m}");
        assert!((sd - p.params.depth_scale_sigma).abs() < 0.3 * p.params.depth_scale_sigma, "{sd}");
        assert_eq!(p.depth(&[0.0, 0.0]), vec![0.0, 0.0], "no return stays no return");
    }

    #[test]
    fn the_same_seed_draws_the_same_perception() {
        let (mut a, mut b) = (perceiver(9), perceiver(9));
        assert_eq!(a.names(seen(50), 320, 240), b.names(seen(50), 320, 240));
        assert_eq!(a.depth(&[1.0, 2.0, 3.0]), b.depth(&[1.0, 2.0, 3.0]));
    }
}
