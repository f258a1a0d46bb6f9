//! The phone camera: pinhole intrinsics and a fast ray-cast renderer of the store (floor tiles
//! with grout, ceiling light panels, walls with skirting, shelves with shelf lips, product
//! packages with label bands), with an exact metric depth map and the visible products' boxes.
//!
//! **How it stays fast.** Every wall and obstacle is a vertical prism, so whether a ray can hit
//! one depends first on the ray's horizontal direction. Per frame, each prism's horizontal
//! angular extent (as `tan` of the azimuth in the camera's heading frame) is binned; per pixel,
//! only the prisms of the pixel's bin are tested, nearest first, stopping as soon as the nearest
//! remaining prism is farther than the best hit. Hits themselves are exact ray–plane
//! intersections, so depth and boxes are exact, not approximations from the bins.
//!
//! Depth is the z coordinate in the camera's optical frame (as ROS depth images), metres.

use nalgebra::{Point2, Rotation3, Vector3};
use serde::Serialize;

use crate::store::{Face, ObstacleKind, Store, fnv1a};

/// Pinhole intrinsics, pixels; pixel (u, v) integer coordinates are pixel centres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// The intrinsics of an image downsampled by the integer factor `k` (pixel (i, j) of the
    /// small image looks along the ray of pixel (k·i + (k−1)/2, k·j + (k−1)/2) of this one).
    pub fn downsampled(&self, k: u32) -> Intrinsics {
        let kf = f64::from(k);
        let off = (kf - 1.0) * 0.5;
        Intrinsics {
            width: self.width / k,
            height: self.height / k,
            fx: self.fx / kf,
            fy: self.fy / kf,
            cx: (self.cx - off) / kf,
            cy: (self.cy - off) / kf,
        }
    }
}

/// A product seen in a frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeenProduct {
    pub index: usize,
    pub x_min: u32,
    pub y_min: u32,
    pub x_max: u32,
    pub y_max: u32,
    pub pixels: u32,
}

/// The result of one render.
pub struct Rendered {
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Depth map at the downsampled grid, metres (0 = no return).
    pub depth: Option<(Intrinsics, Vec<f32>)>,
    pub products: Vec<SeenProduct>,
}

#[derive(Debug, Clone, Copy)]
enum Prism {
    Box { obstacle: usize },
    Wall { a: Point2<f64>, b: Point2<f64>, normal_shade: f64 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Hit {
    Floor,
    Ceiling,
    Wall(usize),
    Face { obstacle: usize, face: Face },
}

/// Products of one obstacle face, for texture look-ups.
#[derive(Debug, Clone, Default)]
struct FaceProducts {
    /// (product index, along-face start, end, z min, z max, label bits)
    items: Vec<(usize, f64, f64, f64, f64, u64)>,
}

/// Minimum visible pixels for a product to be listed.
pub const MIN_PRODUCT_PIXELS: u32 = 12;

/// Renderer of one store.
pub struct Renderer {
    store: Store,
    prisms: Vec<Prism>,
    faces: Vec<[FaceProducts; 4]>,
    floor_rgb: [f64; 3],
    floor_rgb2: [f64; 3],
    tile_m: f64,
    tile_off: [f64; 2],
    bins: Vec<Vec<(f64, u16)>>,
    seen: Vec<(u32, u32, u32, u32, u32)>,
    touched: Vec<usize>,
    /// The camera's horizontal heading (unit x, y) of the frame being rendered.
    heading: (f64, f64),
}

const NBINS: usize = 384;

fn face_index(f: Face) -> usize {
    match f {
        Face::South => 0,
        Face::North => 1,
        Face::West => 2,
        Face::East => 3,
    }
}

/// `x.floor()` without a libm call (the baseline x86-64 target has no SSE4.1 `roundsd`).
#[inline]
fn ffloor(x: f64) -> f64 {
    let f = (x as i64) as f64;
    if f > x { f - 1.0 } else { f }
}

fn rgbf(c: [u8; 3]) -> [f64; 3] {
    [f64::from(c[0]), f64::from(c[1]), f64::from(c[2])]
}

impl Renderer {
    /// `floor_rgb`: the floor's tile colour; `tile_m`, `tile_off`: its grout grid.
    pub fn new(store: &Store, floor_rgb: [u8; 3], tile_m: f64, tile_off: [f64; 2]) -> Self {
        let mut prisms: Vec<Prism> =
            (0..store.obstacles.len()).map(|obstacle| Prism::Box { obstacle }).collect();
        for (a, b) in store.walls() {
            let d = b - a;
            let n = nalgebra::Vector2::new(-d.y, d.x).normalize();
            prisms.push(Prism::Wall { a, b, normal_shade: 0.86 + 0.1 * n.x + 0.04 * n.y });
        }
        let mut faces: Vec<[FaceProducts; 4]> = vec![Default::default(); store.obstacles.len()];
        for (i, p) in store.products.iter().enumerate() {
            let o = &store.obstacles[p.obstacle];
            let (a, dir, _) = o.face_line(p.face);
            let s = (Point2::new(p.position.x, p.position.y) - a).dot(&dir);
            faces[p.obstacle][face_index(p.face)].items.push((
                i,
                s - p.width_m * 0.5,
                s + p.width_m * 0.5,
                p.position.z - p.height_m * 0.5,
                p.position.z + p.height_m * 0.5,
                fnv1a(p.name.as_bytes()),
            ));
        }
        let f = rgbf(floor_rgb);
        Self {
            store: store.clone(),
            prisms,
            faces,
            floor_rgb: f,
            floor_rgb2: [f[0] * 0.93, f[1] * 0.93, f[2] * 0.95],
            tile_m,
            tile_off,
            bins: vec![Vec::new(); NBINS],
            seen: vec![(0, u32::MAX, u32::MAX, 0, 0); store.products.len()],
            touched: Vec::new(),
            heading: (1.0, 0.0),
        }
    }

    /// Renders the view of a camera at `pos` with orientation `map ← optical` `rot`.
    /// `depth_k`: also a depth map downsampled by this factor (0 = none).
    pub fn render(
        &mut self,
        pos: Vector3<f64>,
        rot: &Rotation3<f64>,
        intr: &Intrinsics,
        depth_k: u32,
    ) -> Rendered {
        let (w, h) = (intr.width as usize, intr.height as usize);
        let m = rot.matrix();
        let col = |c: usize| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]);
        let (cx_, cy_, cz_) = (col(0), col(1), col(2));
        // Ray of pixel (u, v): base + u du + v dv.
        let du = cx_ / intr.fx;
        let dv = cy_ / intr.fy;
        let base = cz_ - du * intr.cx - dv * intr.cy;
        let fwd = Vector3::new(cz_.x, cz_.y, 0.0);
        let fwd = if fwd.norm() > 1e-6 { fwd.normalize() } else { Vector3::x() };
        let left = Vector3::new(-fwd.y, fwd.x, 0.0);
        self.heading = (fwd.x, fwd.y);
        let key = |d: &Vector3<f64>| {
            let f = d.x * fwd.x + d.y * fwd.y;
            (d.x * left.x + d.y * left.y) / f.max(1e-6)
        };
        // Key range over the image border.
        let (mut kmin, mut kmax) = (f64::INFINITY, f64::NEG_INFINITY);
        for i in 0..=32 {
            let s = i as f64 / 32.0;
            for (u, v) in [
                (s * w as f64, 0.0),
                (s * w as f64, h as f64),
                (0.0, s * h as f64),
                (w as f64, s * h as f64),
            ] {
                let d = base + du * (u - 0.5) + dv * (v - 0.5);
                let k = key(&d);
                kmin = kmin.min(k);
                kmax = kmax.max(k);
            }
        }
        let margin = (kmax - kmin) * 0.02 + 1e-3;
        kmin -= margin;
        kmax += margin;
        let scale = NBINS as f64 / (kmax - kmin);
        for b in &mut self.bins {
            b.clear();
        }
        let cam2 = Point2::new(pos.x, pos.y);
        for (pi, pr) in self.prisms.iter().enumerate() {
            let (pts, near): ([Point2<f64>; 4], f64) = match pr {
                Prism::Box { obstacle } => {
                    let o = &self.store.obstacles[*obstacle];
                    (
                        [
                            o.min,
                            Point2::new(o.max.x, o.min.y),
                            o.max,
                            Point2::new(o.min.x, o.max.y),
                        ],
                        o.signed_distance(cam2).max(0.0),
                    )
                }
                Prism::Wall { a, b, .. } => {
                    ([*a, *b, *b, *a], crate::store::segment_distance(cam2, *a, *b))
                }
            };
            // Clip the footprint to the half-plane in front of the camera, then take key extremes.
            let rel: Vec<(f64, f64)> = pts
                .iter()
                .map(|p| {
                    let d = p - cam2;
                    (d.x * fwd.x + d.y * fwd.y, d.x * left.x + d.y * left.y)
                })
                .collect();
            let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
            let eps = 1e-3;
            let mut any = false;
            for i in 0..4 {
                let (f0, l0) = rel[i];
                let (f1, l1) = rel[(i + 1) % 4];
                if f0 >= eps {
                    any = true;
                    lo = lo.min(l0 / f0);
                    hi = hi.max(l0 / f0);
                }
                if (f0 >= eps) != (f1 >= eps) {
                    let s = (eps - f0) / (f1 - f0);
                    let l = l0 + s * (l1 - l0);
                    any = true;
                    lo = lo.min(l / eps);
                    hi = hi.max(l / eps);
                }
            }
            if !any {
                continue;
            }
            let b0 = ((lo - kmin) * scale).floor().max(0.0);
            let b1 = ((hi - kmin) * scale).floor().min(NBINS as f64 - 1.0);
            if b1 < 0.0 || b0 > NBINS as f64 - 1.0 {
                continue;
            }
            for b in (b0 as usize)..=(b1 as usize) {
                self.bins[b].push((near, pi as u16));
            }
        }
        for b in &mut self.bins {
            b.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        }
        for &i in &self.touched {
            self.seen[i] = (0, u32::MAX, u32::MAX, 0, 0);
        }
        self.touched.clear();

        let mut rgb = vec![0u8; w * h * 3];
        // Separable vignetting: 1 − 0.22 r²/r²_max.
        let cw = (w as f64 - 1.0) * 0.5;
        let ch = (h as f64 - 1.0) * 0.5;
        let rmax2 = cw * cw + ch * ch;
        let vig_u: Vec<f64> = (0..w).map(|u| 0.22 * (u as f64 - cw).powi(2) / rmax2).collect();
        let inv_tile = 1.0 / self.tile_m;
        for v in 0..h {
            let row = base + dv * v as f64;
            let vig_v = 1.0 - 0.22 * (v as f64 - ch).powi(2) / rmax2;
            for (u, vu) in vig_u.iter().enumerate() {
                let d = row + du * u as f64;
                let (t, hit) = self.cast(&pos, &d, kmin, scale);
                let p = pos + d * t;
                let (c, prod) = self.shade(hit, &p, &d, t, intr.fx, inv_tile);
                let vig = vig_v - vu;
                let o = (v * w + u) * 3;
                rgb[o] = (c[0] * vig).clamp(0.0, 255.0) as u8;
                rgb[o + 1] = (c[1] * vig).clamp(0.0, 255.0) as u8;
                rgb[o + 2] = (c[2] * vig).clamp(0.0, 255.0) as u8;
                if let Some(pi) = prod {
                    let s = &mut self.seen[pi];
                    if s.0 == 0 {
                        self.touched.push(pi);
                    }
                    s.0 += 1;
                    s.1 = s.1.min(u as u32);
                    s.2 = s.2.min(v as u32);
                    s.3 = s.3.max(u as u32 + 1);
                    s.4 = s.4.max(v as u32 + 1);
                }
            }
        }
        let mut products: Vec<SeenProduct> = self
            .touched
            .iter()
            .filter_map(|&i| {
                let s = self.seen[i];
                (s.0 >= MIN_PRODUCT_PIXELS).then_some(SeenProduct {
                    index: i,
                    x_min: s.1,
                    y_min: s.2,
                    x_max: s.3,
                    y_max: s.4,
                    pixels: s.0,
                })
            })
            .collect();
        products.sort_by_key(|p| p.index);
        let depth = (depth_k > 0).then(|| {
            let di = intr.downsampled(depth_k);
            let off = (f64::from(depth_k) - 1.0) * 0.5;
            let mut out = Vec::with_capacity((di.width * di.height) as usize);
            for j in 0..di.height {
                for i in 0..di.width {
                    let u = f64::from(i * depth_k) + off;
                    let vv = f64::from(j * depth_k) + off;
                    let d = base + du * u + dv * vv;
                    let (t, _) = self.cast(&pos, &d, kmin, scale);
                    out.push(if t.is_finite() && t < 100.0 { t as f32 } else { 0.0 });
                }
            }
            (di, out)
        });
        Rendered { rgb, depth, products }
    }

    /// Nearest hit along `pos + t d` (t is optical z-depth since d has unit optical z).
    fn cast(&self, pos: &Vector3<f64>, d: &Vector3<f64>, kmin: f64, scale: f64) -> (f64, Hit) {
        let ceil = self.store.ceiling_height_m;
        let (mut best, mut hit) = if d.z < -1e-12 {
            (-pos.z / d.z, Hit::Floor)
        } else if d.z > 1e-12 {
            ((ceil - pos.z) / d.z, Hit::Ceiling)
        } else {
            (f64::INFINITY, Hit::Floor)
        };
        let hl = (d.x * d.x + d.y * d.y).sqrt();
        let k = self.key_of(d);
        let b = ffloor((k - kmin) * scale);
        if !(0.0..NBINS as f64).contains(&b) {
            return (best, hit);
        }
        for &(near, pi) in &self.bins[b as usize] {
            if near >= best * hl {
                break;
            }
            match self.prisms[pi as usize] {
                Prism::Box { obstacle } => {
                    let o = &self.store.obstacles[obstacle];
                    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                    let mut face = Face::West;
                    if d.x.abs() > 1e-12 {
                        let (a, bb) = ((o.min.x - pos.x) / d.x, (o.max.x - pos.x) / d.x);
                        let (lo, hi, fc) =
                            if a < bb { (a, bb, Face::West) } else { (bb, a, Face::East) };
                        if lo > t0 {
                            t0 = lo;
                            face = fc;
                        }
                        t1 = t1.min(hi);
                    } else if pos.x < o.min.x || pos.x > o.max.x {
                        continue;
                    }
                    if d.y.abs() > 1e-12 {
                        let (a, bb) = ((o.min.y - pos.y) / d.y, (o.max.y - pos.y) / d.y);
                        let (lo, hi, fc) =
                            if a < bb { (a, bb, Face::South) } else { (bb, a, Face::North) };
                        if lo > t0 {
                            t0 = lo;
                            face = fc;
                        }
                        t1 = t1.min(hi);
                    } else if pos.y < o.min.y || pos.y > o.max.y {
                        continue;
                    }
                    if t0 < t1 && t0 > 0.0 && t0 < best {
                        let z = pos.z + t0 * d.z;
                        if (0.0..=o.height_m).contains(&z) {
                            best = t0;
                            hit = Hit::Face { obstacle, face };
                        }
                    }
                }
                Prism::Wall { a, b: bb, .. } => {
                    let e = bb - a;
                    let den = d.x * e.y - d.y * e.x;
                    if den.abs() < 1e-12 {
                        continue;
                    }
                    let w = Point2::new(a.x - pos.x, a.y - pos.y);
                    let t = (w.x * e.y - w.y * e.x) / den;
                    let s = (w.x * d.y - w.y * d.x) / den;
                    if t > 1e-9 && t < best && (0.0..=1.0).contains(&s) {
                        best = t;
                        hit = Hit::Wall(pi as usize);
                    }
                }
            }
        }
        (best, hit)
    }

    fn key_of(&self, d: &Vector3<f64>) -> f64 {
        let (fx, fy) = self.heading;
        let f = d.x * fx + d.y * fy;
        (d.y * fx - d.x * fy) / f.max(1e-6)
    }

    fn shade(
        &self,
        hit: Hit,
        p: &Vector3<f64>,
        d: &Vector3<f64>,
        t: f64,
        focal: f64,
        inv_tile: f64,
    ) -> ([f64; 3], Option<usize>) {
        // Fog by optical depth (≈ distance within the field of view).
        let dist = t;
        let fog = 1.0 / (1.0 + 0.025 * dist);
        let mul = |c: [f64; 3], k: f64| [c[0] * k, c[1] * k, c[2] * k];
        match hit {
            Hit::Floor => {
                let gx = (p.x - self.tile_off[0]) * inv_tile;
                let gy = (p.y - self.tile_off[1]) * inv_tile;
                let (ix, iy) = (ffloor(gx), ffloor(gy));
                let (fx, fy) = (gx - ix, gy - iy);
                let mut c =
                    if (ix as i64 + iy as i64) & 1 == 0 { self.floor_rgb } else { self.floor_rgb2 };
                // Grout, antialiased by the pixel's footprint on the floor.
                let dl = fx.min(1.0 - fx).min(fy.min(1.0 - fy)) * self.tile_m;
                let g = 0.004;
                if dl < 0.05 {
                    let hl = (d.x * d.x + d.y * d.y).sqrt();
                    let foot = dist / focal * (1.0 + hl / d.z.abs().max(1e-3)).min(30.0) * 0.5;
                    if dl < (g + foot) * 0.5 {
                        let cov = (g / foot.max(g)).min(1.0);
                        c = mul(c, 1.0 - 0.45 * cov);
                    }
                }
                // A soft pool of light under each ceiling panel.
                let lx = p.x * (1.0 / 2.4);
                let ly = p.y * (1.0 / 2.4);
                let lx = lx - ffloor(lx) - 0.5;
                let ly = ly - ffloor(ly) - 0.5;
                let pool = 1.0 + 0.08 * (1.0 - 4.0 * (lx * lx + ly * ly)).max(0.0);
                (mul(c, fog * pool), None)
            }
            Hit::Ceiling => {
                let lx = p.x * (1.0 / 2.4);
                let ly = p.y * (1.0 / 2.4);
                let (lx, ly) = (lx - ffloor(lx), ly - ffloor(ly));
                let lamp = (0.35..0.65).contains(&lx) && (0.35..0.65).contains(&ly);
                let c = if lamp { [252.0, 252.0, 246.0] } else { [196.0, 198.0, 200.0] };
                (mul(c, if lamp { 1.0 } else { fog }), None)
            }
            Hit::Wall(pi) => {
                let shade = match self.prisms[pi] {
                    Prism::Wall { normal_shade, .. } => normal_shade,
                    Prism::Box { .. } => 1.0,
                };
                let c =
                    if p.z < 0.06 { [120.0, 116.0, 110.0] } else { rgbf(self.store.wall_color) };
                (mul(c, shade * fog), None)
            }
            Hit::Face { obstacle, face } => {
                let o = &self.store.obstacles[obstacle];
                let n = face.normal();
                let shade = 0.8 + 0.12 * n.x + 0.06 * n.y;
                let (a, dir, _) = o.face_line(face);
                let s = (Point2::new(p.x, p.y) - a).dot(&dir);
                let z = p.z;
                for &(pi, s0, s1, z0, z1, bits) in &self.faces[obstacle][face_index(face)].items {
                    if s >= s0 && s <= s1 && z >= z0 && z <= z1 {
                        let prod = &self.store.products[pi];
                        let fu = (s - s0) / (s1 - s0);
                        let fz = (z - z0) / (z1 - z0);
                        let mut c = rgbf(prod.color);
                        if (0.35..0.65).contains(&fz) && (0.08..0.92).contains(&fu) {
                            // Label band with a name-dependent pattern of dark "letters".
                            let cell = ((fu - 0.08) / 0.84 * 8.0) as u32;
                            let row = u32::from(fz > 0.5);
                            let bit = (bits >> (cell + 8 * row)) & 1;
                            c = if bit == 1
                                && !(0.75..1.0).contains(&(((fu - 0.08) / 0.84 * 8.0).fract()))
                            {
                                [40.0, 40.0, 48.0]
                            } else {
                                [238.0, 236.0, 228.0]
                            };
                        } else if fz > 0.88 {
                            c = mul(c, 0.75);
                        }
                        return (mul(c, shade * fog), Some(pi));
                    }
                }
                let mut c = rgbf(o.color);
                if o.kind == ObstacleKind::Shelf {
                    // Shelf lips under each product level, darker recess between them.
                    let lip =
                        [0.3, 0.7, 1.1, 1.5].iter().any(|l| z > l - 0.2 && z < l - 0.15) || z < 0.1;
                    c = if lip { [70.0, 74.0, 82.0] } else { mul(c, 0.62) };
                } else if o.kind == ObstacleKind::Counter && z > o.height_m - 0.06 {
                    c = [60.0, 52.0, 46.0];
                }
                (mul(c, shade * fog), None)
            }
        }
    }
}
