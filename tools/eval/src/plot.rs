//! The run's picture, like the paper's Fig. 6 and 7: the estimated trajectory (and the true one
//! when known), the capture points, the mapped items with their names, and — when the truth is
//! known — each item's true place with a line to where the map put it. A PNG drawn with
//! plotters on a bitmap; labels use our own pixel font ([`crate::glyphs`]), so no font file is
//! needed.
//!
//! Colours: grey = true path, blue = estimated path, thin light blue = the odometry before the
//! correction (when the estimate is a loop-closed or landmark-corrected one: the picture shows
//! the correction), orange dots = captures, red dots with labels = mapped items, green crosses =
//! the items' true places, thin red lines = the error.

use std::path::{Path, PathBuf};

use piggyback_proto::geometry::Pose;
use plotters::prelude::*;

/// A labelled point on the floor, m.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    pub name: String,
    pub x: f64,
    pub y: f64,
}

/// What one picture shows.
#[derive(Debug, Clone, Default)]
pub struct Picture<'a> {
    pub title: String,
    pub estimate: &'a [Pose],
    /// The odometry before the correction, when `estimate` is a corrected path (else empty).
    pub open: &'a [Pose],
    pub truth: &'a [Pose],
    pub captures: &'a [Pose],
    pub items: &'a [Item],
    /// True places of the items, matched to `items` by name.
    pub true_items: &'a [Item],
    /// Each item's status in a store map (`new`, `confirmed`, `moved`, `missing`), parallel to
    /// `items`; empty: the items of a run's map (all "mapped item").
    pub statuses: &'a [String],
}

/// Why a picture could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("plot {path}: {why}")]
pub struct PlotError {
    pub path: PathBuf,
    pub why: String,
}

/// Writes a run's picture (`paths`: its title, paths and captures) with its map to `path`: the
/// map's items by name and, of `products` (true places by normalised name), those the map has.
pub fn plot_with_map(
    path: &Path,
    paths: Picture<'_>,
    map: Option<&piggyback_proto::pb::ObjectMap>,
    products: &[(String, [f64; 2])],
) -> Result<(), PlotError> {
    let items: Vec<Item> = map
        .map(|m| m.items.iter().map(|i| Item { name: i.name.clone(), x: i.x, y: i.y }).collect())
        .unwrap_or_default();
    let true_items = true_places(&items, products);
    let pic = Picture { items: &items, true_items: &true_items, ..paths };
    plot(&pic, path)
}

/// Of `products` (true places by normalised name), those of a name `items` has.
fn true_places(items: &[Item], products: &[(String, [f64; 2])]) -> Vec<Item> {
    products
        .iter()
        .filter(|(n, _)| items.iter().any(|i| &i.name == n))
        .map(|(n, xy)| Item { name: n.clone(), x: xy[0], y: xy[1] })
        .collect()
}

/// The odometry's path before the correction.
const OPEN: RGBColor = RGBColor(140, 180, 235);

/// The statuses of a store map's items, in the legend's order (colours:
/// `piggyback_recording::mirror::store_status_rgb`, the Foxglove scene's).
const STATUSES: [&str; 4] = ["confirmed", "new", "moved", "missing"];

fn status_colour(status: &str) -> RGBColor {
    let [r, g, b] = piggyback_recording::mirror::store_status_rgb(status);
    RGBColor(r, g, b)
}

/// Writes the store map `m` as a PNG to `path`: the floor with its items, coloured by status
/// (confirmed dark grey, new blue, moved orange, missing red); with `products` (true places by
/// normalised name, the simulator's) each item's true place too.
pub fn plot_store_map(
    path: &Path,
    m: &piggyback_proto::pb::StoreMap,
    products: &[(String, [f64; 2])],
) -> Result<(), PlotError> {
    let items: Vec<Item> =
        m.items.iter().map(|i| Item { name: i.name.clone(), x: i.x, y: i.y }).collect();
    let statuses: Vec<String> = m.items.iter().map(|i| i.status.clone()).collect();
    let true_items = true_places(&items, products);
    let title = format!("store map of {}: {} items, {} runs", m.store, m.items.len(), m.runs);
    let pic = Picture {
        title,
        items: &items,
        true_items: &true_items,
        statuses: &statuses,
        ..Picture::default()
    };
    plot(&pic, path)
}

/// Writes `pic` as a PNG to `path`.
pub fn plot(pic: &Picture<'_>, path: &Path) -> Result<(), PlotError> {
    let err =
        |e: &dyn std::fmt::Display| PlotError { path: path.to_path_buf(), why: e.to_string() };
    let xy = pic
        .estimate
        .iter()
        .chain(pic.open)
        .chain(pic.truth)
        .chain(pic.captures)
        .map(|p| (p.x, p.y))
        .chain(pic.items.iter().chain(pic.true_items).map(|i| (i.x, i.y)));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in xy.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        return Err(err(&"nothing to draw"));
    }
    let pad = 1.0;
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad + 1.0);
    let px_per_m = (1400.0 / (x1 - x0)).min(1400.0 / (y1 - y0)).max(10.0);
    let w = ((x1 - x0) * px_per_m).round().max(200.0) as u32;
    let h = ((y1 - y0) * px_per_m).round().max(200.0) as u32;
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart =
        ChartBuilder::on(&root).build_cartesian_2d(x0..x1, y0..y1).map_err(|e| err(&e))?;
    let grid = RGBColor(232, 232, 236);
    let mut lines = Vec::new();
    let mut g = x0.ceil();
    while g <= x1 {
        lines.push(vec![(g, y0), (g, y1)]);
        g += 1.0;
    }
    let mut g = y0.ceil();
    while g <= y1 {
        lines.push(vec![(x0, g), (x1, g)]);
        g += 1.0;
    }
    chart
        .draw_series(lines.into_iter().map(|l| PathElement::new(l, grid.stroke_width(1))))
        .map_err(|e| err(&e))?;
    let path_of = |t: &[Pose]| t.iter().map(|p| (p.x, p.y)).collect::<Vec<_>>();
    if !pic.truth.is_empty() {
        chart
            .draw_series(std::iter::once(PathElement::new(
                path_of(pic.truth),
                RGBColor(150, 150, 150).stroke_width(2),
            )))
            .map_err(|e| err(&e))?;
    }
    if !pic.open.is_empty() {
        chart
            .draw_series(std::iter::once(PathElement::new(path_of(pic.open), OPEN.stroke_width(1))))
            .map_err(|e| err(&e))?;
    }
    chart
        .draw_series(std::iter::once(PathElement::new(
            path_of(pic.estimate),
            RGBColor(30, 90, 200).mix(0.8).stroke_width(2),
        )))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            pic.captures
                .iter()
                .map(|p| Circle::new((p.x, p.y), 3, RGBColor(240, 140, 20).filled())),
        )
        .map_err(|e| err(&e))?;
    let red = RGBColor(210, 40, 40);
    let green = RGBColor(20, 150, 60);
    // error lines and true places
    for t in pic.true_items {
        if let Some(i) = pic.items.iter().find(|i| i.name == t.name) {
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![(t.x, t.y), (i.x, i.y)],
                    red.mix(0.6).stroke_width(1),
                )))
                .map_err(|e| err(&e))?;
            chart
                .draw_series(std::iter::once(Cross::new((t.x, t.y), 4, green.stroke_width(2))))
                .map_err(|e| err(&e))?;
        }
    }
    let colour_of = |k: usize| pic.statuses.get(k).map_or(red, |s| status_colour(s));
    chart
        .draw_series(
            pic.items
                .iter()
                .enumerate()
                .map(|(k, i)| Circle::new((i.x, i.y), 4, colour_of(k).filled())),
        )
        .map_err(|e| err(&e))?;
    // labels: the pixel font, right of each item
    let to_px = |x: f64, y: f64| (((x - x0) * px_per_m) as i32, ((y1 - y) * px_per_m) as i32);
    let label = |text: &str, at: (i32, i32), scale: i32, colour: &RGBColor| {
        for (dx, dy) in crate::glyphs::pixels(text, scale) {
            let (px, py) = (at.0 + dx, at.1 + dy);
            if px >= 0 && py >= 0 && (px as u32) < w && (py as u32) < h {
                let _ = root.draw_pixel((px, py), colour);
            }
        }
    };
    let text_w = |text: &str, scale: i32| text.chars().count() as i32 * 6 * scale;
    for i in pic.items {
        let (px, py) = to_px(i.x, i.y);
        // right of the item, or left of it where the right would run off the picture
        let tw = text_w(&i.name, 1);
        let x = if px + 6 + tw < w as i32 { px + 6 } else { (px - 6 - tw).max(0) };
        label(&i.name, (x, (py - 3).clamp(0, h as i32 - 8)), 1, &RGBColor(60, 20, 20));
    }
    label(&pic.title, (8, 8), 2, &BLACK);
    // axes: a labelled tick every `step` metres (at least 60 px apart) along the bottom and
    // the left edge, and the axes' names
    let step = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0]
        .into_iter()
        .find(|s| s * px_per_m >= 60.0)
        .unwrap_or(100.0);
    let ink = RGBColor(90, 90, 90);
    let (hi, wi) = (h as i32, w as i32);
    let mut g = (x0 / step).ceil() * step;
    while g <= x1 {
        let (px, _) = to_px(g, y0);
        let t = format!("{g:.0}");
        root.draw(&PathElement::new(vec![(px, hi - 1), (px, hi - 6)], ink.stroke_width(1)))
            .map_err(|e| err(&e))?;
        label(&t, (px - text_w(&t, 1) / 2, hi - 16), 1, &ink);
        g += step;
    }
    let mut g = (y0 / step).ceil() * step;
    while g <= y1 {
        let (_, py) = to_px(x0, g);
        let t = format!("{g:.0}");
        root.draw(&PathElement::new(vec![(0, py), (5, py)], ink.stroke_width(1)))
            .map_err(|e| err(&e))?;
        label(&t, (8, py - 3), 1, &ink);
        g += step;
    }
    label("x (m)", (wi / 2 - text_w("x (m)", 1) / 2, hi - 28), 1, &ink);
    label("y (m)", (8, hi / 2 - 20), 1, &ink);
    // a scale bar of `step` metres, bottom right
    let bar = (step * px_per_m) as i32;
    let (bx, by) = (wi - bar - 16, hi - 40);
    root.draw(&PathElement::new(vec![(bx, by), (bx + bar, by)], BLACK.stroke_width(3)))
        .map_err(|e| err(&e))?;
    let t = format!("{step:.0} m");
    label(&t, (bx + bar / 2 - text_w(&t, 1) / 2, by - 12), 1, &BLACK);
    // the legend, top right
    let entries: Vec<(&str, RGBColor, bool)> = [
        ("estimate", RGBColor(30, 90, 200), !pic.estimate.is_empty()),
        ("before the correction", OPEN, !pic.open.is_empty()),
        ("truth", RGBColor(150, 150, 150), !pic.truth.is_empty()),
        ("capture", RGBColor(240, 140, 20), !pic.captures.is_empty()),
        ("mapped item", red, !pic.items.is_empty() && pic.statuses.is_empty()),
        ("true place", green, !pic.true_items.is_empty()),
    ]
    .into_iter()
    .chain(STATUSES.iter().map(|s| (*s, status_colour(s), pic.statuses.iter().any(|t| t == s))))
    .filter(|e| e.2)
    .collect();
    let lw = 30 + entries.iter().map(|e| text_w(e.0, 1)).max().unwrap_or(0);
    let (lx, ly) = (wi - lw - 12, 8);
    root.draw(&Rectangle::new(
        [(lx - 6, ly - 4), (wi - 6, ly + 14 * entries.len() as i32)],
        WHITE.mix(0.9).filled(),
    ))
    .map_err(|e| err(&e))?;
    for (k, (name, colour, _)) in entries.iter().enumerate() {
        let y = ly + 14 * k as i32 + 3;
        root.draw(&PathElement::new(vec![(lx, y), (lx + 20, y)], colour.stroke_width(3)))
            .map_err(|e| err(&e))?;
        label(name, (lx + 26, y - 3), 1, &BLACK);
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_picture_is_written_and_an_empty_one_refused() {
        let d = tempfile::tempdir().unwrap();
        let line: Vec<Pose> = (0..50u64)
            .map(|i| Pose { t_ns: i, x: 0.1 * i as f64, y: 0.02 * i as f64, yaw: 0.0 })
            .collect();
        let items = vec![Item { name: "oat milk".into(), x: 2.0, y: 1.5 }];
        let truth = vec![Item { name: "oat milk".into(), x: 2.2, y: 1.4 }];
        let pic = Picture {
            title: "test".into(),
            estimate: &line,
            open: &[],
            truth: &line,
            captures: &line[..5],
            items: &items,
            true_items: &truth,
            statuses: &[],
        };
        let p = d.path().join("a.png");
        plot(&pic, &p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        // the odometry before the correction is drawn too
        let bent: Vec<Pose> = line.iter().map(|p| Pose { y: p.y + 0.5, ..*p }).collect();
        let q = d.path().join("c.png");
        plot(&Picture { open: &bent, ..pic.clone() }, &q).unwrap();
        assert_ne!(std::fs::read(&q).unwrap(), bytes);
        let e = plot(&Picture::default(), &d.path().join("b.png")).unwrap_err().to_string();
        assert!(e.contains("nothing to draw"), "{e}");
        // a store map, its items coloured by status: a moved item drawn otherwise than a new one
        let item = |name: &str, status: &str| piggyback_proto::pb::StoreMapItem {
            name: name.into(),
            x: 1.0,
            y: 1.0,
            status: status.into(),
            ..Default::default()
        };
        let m = |status: &str| piggyback_proto::pb::StoreMap {
            store: "store-12".into(),
            items: vec![item("oat milk", status), item("rye bread", "confirmed")],
            ..Default::default()
        };
        let (a, b) = (d.path().join("new.png"), d.path().join("moved.png"));
        plot_store_map(&a, &m("new"), &[]).unwrap();
        plot_store_map(&b, &m("moved"), &[]).unwrap();
        assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    }
}
