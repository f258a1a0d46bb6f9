//! The run's picture: floor plan (walls, shelves, counters, islands, pillars), products, the
//! dock and the robot's path, drawn with plotters on a bitmap. No text is drawn, so no font is
//! needed; the legend lives in the README: grey = shelves, brown = counters, sand = islands,
//! light grey = pillars, coloured dots = products, blue = path, green square = dock.

use std::path::Path;

use plotters::prelude::*;

use crate::SimError;
use crate::store::{ObstacleKind, Store};

/// Writes a PNG of `store` with the path `trace` (`map` frame, metres) to `path`.
pub fn plot_run(store: &Store, trace: &[[f64; 2]], path: &Path) -> Result<(), SimError> {
    let err =
        |e: &dyn std::fmt::Display| SimError::Plot { path: path.to_path_buf(), why: e.to_string() };
    let (lo, hi) = store.bounds();
    let pad = 0.4;
    let (x0, x1, y0, y1) = (lo.x - pad, hi.x + pad, lo.y - pad, hi.y + pad);
    let px_per_m = (1000.0 / (x1 - x0)).min(1000.0 / (y1 - y0));
    let w = ((x1 - x0) * px_per_m).round() as u32;
    let h = ((y1 - y0) * px_per_m).round() as u32;
    let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart =
        ChartBuilder::on(&root).build_cartesian_2d(x0..x1, y0..y1).map_err(|e| err(&e))?;
    // 1 m grid.
    let grid = RGBColor(232, 232, 236);
    let mut gx = x0.ceil();
    while gx <= x1 {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(gx, y0), (gx, y1)],
                grid.stroke_width(1),
            )))
            .map_err(|e| err(&e))?;
        gx += 1.0;
    }
    let mut gy = y0.ceil();
    while gy <= y1 {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x0, gy), (x1, gy)],
                grid.stroke_width(1),
            )))
            .map_err(|e| err(&e))?;
        gy += 1.0;
    }
    // Floor.
    let floor: Vec<(f64, f64)> = store.boundary.iter().map(|p| (p.x, p.y)).collect();
    chart
        .draw_series(std::iter::once(Polygon::new(floor.clone(), RGBColor(250, 247, 240).filled())))
        .map_err(|e| err(&e))?;
    for o in &store.obstacles {
        let c = match o.kind {
            ObstacleKind::Shelf => RGBColor(120, 128, 140),
            ObstacleKind::Counter => RGBColor(140, 98, 64),
            ObstacleKind::Island => RGBColor(205, 180, 130),
            ObstacleKind::Pillar => RGBColor(175, 175, 170),
        };
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(o.min.x, o.min.y), (o.max.x, o.max.y)],
                c.filled(),
            )))
            .map_err(|e| err(&e))?;
    }
    // Walls.
    let mut ring = floor;
    if let Some(first) = ring.first().copied() {
        ring.push(first);
    }
    chart
        .draw_series(std::iter::once(PathElement::new(ring, BLACK.stroke_width(4))))
        .map_err(|e| err(&e))?;
    // Path.
    let path_pts: Vec<(f64, f64)> = trace.iter().map(|p| (p[0], p[1])).collect();
    chart
        .draw_series(std::iter::once(PathElement::new(
            path_pts,
            RGBColor(30, 90, 200).mix(0.75).stroke_width(2),
        )))
        .map_err(|e| err(&e))?;
    // Products.
    chart
        .draw_series(store.products.iter().map(|p| {
            let c = RGBColor(p.color[0], p.color[1], p.color[2]);
            Circle::new((p.position.x, p.position.y), 4, c.filled())
        }))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            store
                .products
                .iter()
                .map(|p| Circle::new((p.position.x, p.position.y), 4, BLACK.stroke_width(1))),
        )
        .map_err(|e| err(&e))?;
    // Dock: a green square with a tick in the robot's heading.
    let d = store.dock;
    let s = 0.14;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(d.x - s, d.y - s), (d.x + s, d.y + s)],
            RGBColor(20, 160, 60).filled(),
        )))
        .map_err(|e| err(&e))?;
    chart
        .draw_series(std::iter::once(PathElement::new(
            vec![(d.x, d.y), (d.x + 0.4 * d.yaw.cos(), d.y + 0.4 * d.yaw.sin())],
            RGBColor(20, 120, 40).stroke_width(4),
        )))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
