//! Table I of the paper: one row per method, a column group per grid (RTE, RTE-metric, RRE,
//! coverage), each number the mean over runs.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

use crate::metrics::GridMetrics;

/// One row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TableRow {
    /// e.g. `RAE (K=3)`.
    pub method: String,
    /// One entry per grid, in the grid order of the table.
    pub grids: Vec<GridMetrics>,
}

/// Table I as Markdown: a column group per grid (RTE, RTE-metric, RRE, coverage).
pub fn table_i(rows: &[TableRow]) -> String {
    let grids: Vec<f64> =
        rows.first().map(|r| r.grids.iter().map(|g| g.grid_m).collect()).unwrap_or_default();
    let mut s = String::from("| Method |");
    for g in &grids {
        let _ = write!(
            s,
            " RTE@{g:.1} m [m] | RTE-metric@{g:.1} m [m] | RRE@{g:.1} m [rad] | Coverage@{g:.1} m |"
        );
    }
    s.push('\n');
    s.push_str("|---|");
    for _ in &grids {
        s.push_str("---:|---:|---:|---:|");
    }
    s.push('\n');
    for r in rows {
        let _ = write!(s, "| {} |", r.method);
        for g in &r.grids {
            let _ = write!(
                s,
                " {:.2} | {:.2} | {:.2} | {:.2} |",
                g.rte_m, g.rte_metric_m, g.rre_rad, g.coverage
            );
        }
        s.push('\n');
    }
    s
}

/// Averages per-run rows of the same method (mean of each number over runs; samples summed).
pub fn mean_rows(method: &str, runs: &[Vec<GridMetrics>]) -> Option<TableRow> {
    let first = runs.first()?;
    let n = runs.len() as f64;
    let grids = (0..first.len())
        .map(|j| {
            let mean = |f: fn(&GridMetrics) -> f64| runs.iter().map(|r| f(&r[j])).sum::<f64>() / n;
            GridMetrics {
                grid_m: first[j].grid_m,
                rte_m: mean(|g| g.rte_m),
                rte_metric_m: mean(|g| g.rte_metric_m),
                rre_rad: mean(|g| g.rre_rad),
                coverage: mean(|g| g.coverage),
                samples: runs.iter().map(|r| r[j].samples).sum(),
                scale: mean(|g| g.scale),
            }
        })
        .collect();
    Some(TableRow { method: method.to_string(), grids })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(grid_m: f64, rte_m: f64) -> GridMetrics {
        GridMetrics {
            grid_m,
            rte_m,
            rte_metric_m: 2.0 * rte_m,
            rre_rad: 0.1,
            coverage: 1.0,
            samples: 10,
            scale: 1.0,
        }
    }

    #[test]
    fn mean_and_markdown() {
        let runs = vec![vec![grid(0.5, 0.0), grid(1.0, 0.2)], vec![grid(0.5, 0.0), grid(1.0, 0.4)]];
        let row = mean_rows("RAE (K=3)", &runs).unwrap();
        assert!((row.grids[1].rte_m - 0.3).abs() < 1e-12);
        assert_eq!(row.grids[1].samples, 20);
        let t = table_i(&[row]);
        assert!(t.starts_with("| Method | RTE@0.5 m [m] |"), "{t}");
        assert!(
            t.contains("| RAE (K=3) | 0.00 | 0.00 | 0.10 | 1.00 | 0.30 | 0.60 | 0.10 | 1.00 |"),
            "{t}"
        );
        assert_eq!(t.lines().count(), 3);
        assert!(mean_rows("none", &[]).is_none());
        assert_eq!(table_i(&[]), "| Method |\n|---|\n");
    }
}
