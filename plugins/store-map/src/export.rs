//! The store map as a store manager opens it: GeoJSON (each item a point with its properties)
//! and CSV (one row an item). `piggyback store-map export` writes both (and, in the full build,
//! a PNG of the floor with the items coloured by status, drawn by `piggyback-eval`).
//!
//! **Coordinates are the store's frame, in metres** (`frame_id` `map`: x forward from the dock,
//! y to its left, REP-103), not longitude and latitude: a store has no survey of its own. The
//! GeoJSON says so in its foreign members `frame_id` and `units` (RFC 7946 §6.1 lets a file
//! carry them); a GIS opens it as a plane in a local projection.

use piggyback_proto::pb;
use serde_json::{Value, json};

/// The CSV's columns, in order.
pub const CSV_COLUMNS: [&str; 15] = [
    "name",
    "sku",
    "aisle",
    "aisle_m",
    "x_m",
    "y_m",
    "spread_m",
    "status",
    "tentative",
    "runs_seen",
    "pictures",
    "missed",
    "first_seen_ns",
    "last_seen_ns",
    "last_run",
];

/// `m` as a GeoJSON FeatureCollection.
pub fn geojson(m: &pb::StoreMap) -> Value {
    let features: Vec<Value> = m
        .items
        .iter()
        .map(|i| {
            json!({
                "type": "Feature",
                "geometry": { "type": "Point", "coordinates": [i.x, i.y] },
                "properties": {
                    "name": i.name,
                    "sku": i.sku,
                    "aisle": i.aisle,
                    "aisle_m": i.aisle_m,
                    "status": i.status,
                    "tentative": i.tentative,
                    "spread_m": i.spread_m,
                    "runs_seen": i.runs_seen,
                    "pictures": i.pictures,
                    "missed": i.missed,
                    "first_seen_ns": i.first_seen_ns,
                    "last_seen_ns": i.last_seen_ns,
                    "last_run": i.last_run,
                },
            })
        })
        .collect();
    json!({
        "type": "FeatureCollection",
        "store": m.store,
        "frame_id": m.frame_id,
        "units": "m",
        "t_ns": m.t_ns,
        "runs": m.runs,
        "kept_apart": m.kept_apart,
        "features": features,
    })
}

/// `m` as CSV ([`CSV_COLUMNS`], quoted where a name needs it).
pub fn csv(m: &pb::StoreMap) -> Result<String, ::csv::Error> {
    let mut w = ::csv::Writer::from_writer(Vec::new());
    w.write_record(CSV_COLUMNS)?;
    for i in &m.items {
        w.write_record([
            i.name.clone(),
            i.sku.clone(),
            i.aisle.clone(),
            if i.aisle.is_empty() { String::new() } else { format!("{:.2}", i.aisle_m) },
            format!("{:.3}", i.x),
            format!("{:.3}", i.y),
            format!("{:.3}", i.spread_m),
            i.status.clone(),
            i.tentative.to_string(),
            i.runs_seen.to_string(),
            i.pictures.to_string(),
            i.missed.to_string(),
            i.first_seen_ns.to_string(),
            i.last_seen_ns.to_string(),
            i.last_run.clone(),
        ])?;
    }
    let bytes = w.into_inner().map_err(|e| e.into_error())?;
    Ok(String::from_utf8_lossy(&bytes).into_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map() -> pb::StoreMap {
        pb::StoreMap {
            store: "store-12".into(),
            frame_id: "map".into(),
            runs: 3,
            items: vec![
                pb::StoreMapItem {
                    name: "oat milk, barista".into(),
                    x: 1.25,
                    y: -2.5,
                    spread_m: 0.1,
                    runs_seen: 3,
                    status: "confirmed".into(),
                    pictures: 12,
                    aisle: "3".into(),
                    aisle_m: 1.2,
                    ..Default::default()
                },
                pb::StoreMapItem {
                    name: "rye bread".into(),
                    status: "moved".into(),
                    ..Default::default()
                },
            ],
            ..Default::default()
        }
    }

    #[test]
    fn geojson_has_a_point_per_item_with_its_properties() {
        let g = geojson(&map());
        assert_eq!(g["type"], "FeatureCollection");
        assert_eq!((g["frame_id"].as_str(), g["units"].as_str()), (Some("map"), Some("m")));
        let f = g["features"].as_array().unwrap();
        assert_eq!(f.len(), 2);
        assert_eq!(f[0]["geometry"]["coordinates"], json!([1.25, -2.5]));
        assert_eq!(f[0]["properties"]["name"], "oat milk, barista");
        assert_eq!(f[0]["properties"]["aisle"], "3");
        assert_eq!(f[1]["properties"]["status"], "moved");
    }

    #[test]
    fn csv_quotes_a_name_with_a_comma_and_reads_back() {
        let text = csv(&map()).unwrap();
        let mut r = ::csv::Reader::from_reader(text.as_bytes());
        assert_eq!(r.headers().unwrap().iter().collect::<Vec<_>>(), CSV_COLUMNS);
        let rows: Vec<::csv::StringRecord> = r.records().map(Result::unwrap).collect();
        assert_eq!(rows.len(), 2);
        assert_eq!(&rows[0][0], "oat milk, barista");
        assert_eq!((&rows[0][4], &rows[0][5], &rows[0][7]), ("1.250", "-2.500", "confirmed"));
        assert_eq!((&rows[0][2], &rows[0][3]), ("3", "1.20"), "its aisle, so far from the front");
        assert_eq!((&rows[1][2], &rows[1][3]), ("", ""), "near no aisle: none");
    }
}
