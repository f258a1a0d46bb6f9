//! The store TOML format (documented in the crate README): loading, and `--store` resolution.

use std::path::Path;

use nalgebra::{Point2, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use super::*;
use crate::SimError;

impl Store {
    /// Loads a user store from a TOML file (format: the crate README).
    pub fn from_toml_file(path: &Path) -> Result<Store, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| SimError::StoreIo { path: path.to_path_buf(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses a store from TOML text; `origin` names the source in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Store, SimError> {
        let f: StoreFile = toml::from_str(text).map_err(|e| SimError::StoreParse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        let bad = |key: String, why: String| SimError::StoreInvalid {
            path: origin.to_string(),
            key,
            why,
        };
        let mut store = Store {
            name: f.name.clone(),
            boundary: f.boundary.iter().map(|p| Point2::new(p[0], p[1])).collect(),
            ceiling_height_m: f.ceiling_height_m,
            obstacles: Vec::new(),
            products: Vec::new(),
            dock: Dock { x: f.dock.x, y: f.dock.y, yaw: f.dock.yaw_deg.to_radians() },
            wall_color: f.wall_color.unwrap_or([232, 228, 218]),
        };
        for (i, o) in f.obstacle.iter().enumerate() {
            let mut ob = Obstacle::new(o.kind, o.min[0], o.min[1], o.max[0], o.max[1], o.height_m);
            if let Some(c) = o.color {
                ob.color = c;
            }
            if o.min[0] >= o.max[0] || o.min[1] >= o.max[1] {
                return Err(bad(
                    format!("obstacle[{i}]"),
                    "`min` must be below `max` in x and y".into(),
                ));
            }
            store.obstacles.push(ob);
        }
        store.validate(origin)?;
        if f.product.is_empty() || f.auto_products {
            let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(f.name.as_bytes()));
            store.fill_products(&mut rng);
        }
        for (i, p) in f.product.iter().enumerate() {
            let key = format!("product[{i}]");
            let o = store.obstacles.get(p.obstacle).ok_or_else(|| {
                bad(
                    format!("{key}.obstacle"),
                    format!("no obstacle {} (there are {})", p.obstacle, f.obstacle.len()),
                )
            })?;
            let (a, dir, len) = o.face_line(p.face);
            if !(0.0..=len).contains(&p.along_m) {
                return Err(bad(
                    format!("{key}.along_m"),
                    format!("must be within the face's 0..{len:.2} m"),
                ));
            }
            if !(0.0..=o.height_m).contains(&p.z_m) {
                return Err(bad(
                    format!("{key}.z_m"),
                    format!("must be within the obstacle's 0..{:.2} m", o.height_m),
                ));
            }
            if store.products.iter().any(|q| q.name == p.name) {
                return Err(bad(format!("{key}.name"), format!("{:?} is used twice", p.name)));
            }
            let n = p.face.normal();
            let c = a + dir * p.along_m + n * 0.002;
            store.products.push(Product {
                name: p.name.clone(),
                position: Point3::new(c.x, c.y, p.z_m),
                normal: Vector3::new(n.x, n.y, 0.0),
                width_m: p.width_m,
                height_m: p.height_m,
                obstacle: p.obstacle,
                face: p.face,
                color: p.color.unwrap_or_else(|| {
                    let h = fnv1a(p.name.as_bytes());
                    hsv_to_rgb((h % 1000) as f64 / 1000.0, 0.7, 0.8)
                }),
            });
        }
        Ok(store)
    }

    /// Resolves `--store`: a built-in name, `random` (procedural from `seed`) or a TOML path.
    pub fn resolve(spec: &str, seed: u64) -> Result<Store, SimError> {
        if let Some(s) = builtin(spec) {
            return Ok(s);
        }
        if spec == PROCEDURAL_NAME {
            return Ok(Store::procedural(seed));
        }
        let p = Path::new(spec);
        if p.extension().is_some_and(|e| e == "toml") || p.exists() {
            return Store::from_toml_file(p);
        }
        Err(SimError::UnknownStore {
            name: spec.to_string(),
            known: format!(
                "{}, {}, {PROCEDURAL_NAME}",
                BUILTIN_NAMES.join(", "),
                EXTRA_BUILTIN_NAMES.join(", ")
            ),
        })
    }
}

// ---- the TOML format -------------------------------------------------------------------------

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoreFile {
    name: String,
    #[serde(default = "default_ceiling")]
    ceiling_height_m: f64,
    boundary: Vec<[f64; 2]>,
    dock: DockFile,
    #[serde(default)]
    wall_color: Option<[u8; 3]>,
    #[serde(default)]
    obstacle: Vec<ObstacleFile>,
    #[serde(default)]
    product: Vec<ProductFile>,
    /// Also fill every exposed face with generated products (default: only when no product is listed).
    #[serde(default)]
    auto_products: bool,
}

fn default_ceiling() -> f64 {
    3.0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DockFile {
    x: f64,
    y: f64,
    yaw_deg: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ObstacleFile {
    kind: ObstacleKind,
    min: [f64; 2],
    max: [f64; 2],
    height_m: f64,
    #[serde(default)]
    color: Option<[u8; 3]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ProductFile {
    name: String,
    obstacle: usize,
    face: Face,
    along_m: f64,
    z_m: f64,
    #[serde(default = "default_pw")]
    width_m: f64,
    #[serde(default = "default_ph")]
    height_m: f64,
    #[serde(default)]
    color: Option<[u8; 3]>,
}

fn default_pw() -> f64 {
    0.25
}
fn default_ph() -> f64 {
    0.2
}
