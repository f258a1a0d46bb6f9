//! The object map: where each named item is in the store, in the `map` frame.
//!
//! # `map.json` (format `"piggyback-map/1"`)
//!
//! One JSON object:
//!
//! | field | type | meaning |
//! |---|---|---|
//! | `format` | string | always `"piggyback-map/1"` ([`MAP_JSON_FORMAT`]); readers refuse any other value |
//! | `run_id` | string | the run the map was built from (`<store>-<robot>-<second of its start>`) |
//! | `frame_id` | string | the frame of every position: `"map"` (REP-105: origin the dock, z up; placed with the loop-closed trajectory), or `"odom"` for a live map placed with the live poses; optional on reading, default `"map"` |
//! | `t_ns` | integer | when the map was built, run clock, nanoseconds since the Unix epoch |
//! | `items` | array | the map items, sorted by name, then by most observations |
//!
//! Each item:
//!
//! | field | type | meaning |
//! |---|---|---|
//! | `name` | string | the item's normalised name ([`crate::names::normalize`]) |
//! | `x`, `y`, `z` | number | its robust centre in `frame_id`, metres (z: height above the floor) |
//! | `observations` | integer | how many sightings the item's cluster holds |
//! | `spread_m` | number | RMS xy distance of those sightings from (x, y), metres |
//! | `captures` | array of integers | the captures that saw it (`Capture.id`), ascending, no duplicates |
//! | `name_source` | string | where its name came from (`"recorded"`, a captioner's model name, ...) |
//! | `depth_source` | string | where its depth came from (`"recorded"`, a depth model's name, ...) |
//!
//! One product stocked in two places is two items of the same name. Unknown fields are ignored
//! on reading; numbers must be finite (JSON has no NaN).
//!
//! ```
//! use piggyback_mapping::map::{MapEntry, ObjectMap};
//! let map = ObjectMap {
//!     run_id: "store1-rae7-1700000000".into(),
//!     frame_id: "map".into(),
//!     t_ns: 1_700_000_600_000_000_000,
//!     items: vec![MapEntry {
//!         name: "oat milk".into(), x: 3.2, y: -1.0, z: 0.45, observations: 12, spread_m: 0.04,
//!         captures: vec![3, 4, 9], name_source: "recorded".into(), depth_source: "recorded".into(),
//!     }],
//! };
//! let json = map.to_json();
//! assert_eq!(json["format"], "piggyback-map/1");
//! assert_eq!(ObjectMap::from_json(&json).unwrap(), map);
//! assert_eq!(map.query("Oat Milks", 0.5)[0].1.x, 3.2);
//! ```

use piggyback_proto::pb;
use serde_json::{Map, Value};

use crate::cluster::Cluster;
use crate::names;

/// The `format` value of a `map.json` this version writes and reads.
pub const MAP_JSON_FORMAT: &str = "piggyback-map/1";

/// The frame every object-map position is in.
pub const MAP_FRAME: &str = "map";

/// What is wrong with a `map.json`.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// The text is not JSON.
    #[error("map.json: not valid JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The document is not a JSON object.
    #[error(
        "map.json: the document is {found}; expected an object with `format`, `run_id`, `t_ns` and `items`"
    )]
    NotAnObject {
        /// The kind of JSON value found.
        found: &'static str,
    },
    /// `format` is missing.
    #[error("map.json: `format` is missing; expected \"{expected}\"")]
    MissingFormat {
        /// [`MAP_JSON_FORMAT`].
        expected: &'static str,
    },
    /// `format` is not the one this version reads.
    #[error(
        "map.json: `format` is {found}; expected \"{expected}\" (written by another version of \
         piggyback? rebuild the map with this version)"
    )]
    UnknownFormat {
        /// The `format` value found, as JSON.
        found: String,
        /// [`MAP_JSON_FORMAT`].
        expected: &'static str,
    },
    /// A field is missing or has the wrong type.
    #[error("map.json: at `{path}`: {message}")]
    Field {
        /// Where, as a path (`items[2].x`; `.` for the top level).
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// One item of the object map (see the module doc for the fields' meaning).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapEntry {
    /// Normalised item name.
    pub name: String,
    /// Position in `map`, metres.
    pub x: f64,
    /// Position in `map`, metres.
    pub y: f64,
    /// Height in `map` (above the floor), metres.
    pub z: f64,
    /// Number of sightings in the item's cluster.
    pub observations: u32,
    /// RMS xy distance of the sightings from (x, y), metres.
    pub spread_m: f64,
    /// The captures that saw it (`Capture.id`), ascending.
    pub captures: Vec<u64>,
    /// Where its name came from.
    pub name_source: String,
    /// Where its depth came from.
    pub depth_source: String,
}

/// The object map of a run: named items at positions in `frame_id` (`map`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectMap {
    /// The run it was built from.
    pub run_id: String,
    /// The frame of the positions: `"map"` (loop-closed poses; what [`ObjectMap::from_clusters`]
    /// sets), or `"odom"` for a live map.
    pub frame_id: String,
    /// When it was built, run clock, ns since the Unix epoch.
    pub t_ns: u64,
    /// The items.
    pub items: Vec<MapEntry>,
}

/// `map.json` as read (the `format` field is checked before).
#[derive(serde::Deserialize)]
struct MapJson {
    run_id: String,
    #[serde(default = "default_frame")]
    frame_id: String,
    t_ns: u64,
    items: Vec<MapEntry>,
}

fn default_frame() -> String {
    MAP_FRAME.to_owned()
}

impl ObjectMap {
    /// The map of `clusters` (in their order), all named by `name_source` and measured by
    /// `depth_source`, in frame `map`.
    pub fn from_clusters(
        run_id: impl Into<String>,
        t_ns: u64,
        clusters: Vec<Cluster>,
        name_source: &str,
        depth_source: &str,
    ) -> ObjectMap {
        let items = clusters
            .into_iter()
            .map(|c| MapEntry {
                name: c.name,
                x: c.position[0],
                y: c.position[1],
                z: c.position[2],
                observations: c.observations,
                spread_m: c.spread_m,
                captures: c.captures,
                name_source: name_source.to_owned(),
                depth_source: depth_source.to_owned(),
            })
            .collect();
        ObjectMap { run_id: run_id.into(), frame_id: MAP_FRAME.to_owned(), t_ns, items }
    }

    /// The protobuf message (`piggyback.v1.ObjectMap`): `frame_id` copied, `refined` set when
    /// the frame is `map` (placed with the loop-closed trajectory rather than the live `odom`
    /// poses), and the capture counts (`captures`, `captures_mapped`) left 0 for the caller,
    /// which knows them, to fill in.
    pub fn to_pb(&self) -> pb::ObjectMap {
        pb::ObjectMap {
            run_id: self.run_id.clone(),
            t_ns: self.t_ns,
            frame_id: self.frame_id.clone(),
            refined: self.frame_id == MAP_FRAME,
            items: self
                .items
                .iter()
                .map(|e| pb::MapItem {
                    name: e.name.clone(),
                    x: e.x,
                    y: e.y,
                    z: e.z,
                    observations: e.observations,
                    spread_m: e.spread_m,
                    captures: e.captures.clone(),
                    name_source: e.name_source.clone(),
                    depth_source: e.depth_source.clone(),
                })
                .collect(),
            ..Default::default()
        }
    }

    /// The map of a protobuf message; its frame is the message's `frame_id`, or `map` when that
    /// is empty (older messages). `refined` and the capture counts are not kept.
    pub fn from_pb(msg: &pb::ObjectMap) -> ObjectMap {
        ObjectMap {
            run_id: msg.run_id.clone(),
            frame_id: if msg.frame_id.is_empty() {
                MAP_FRAME.to_owned()
            } else {
                msg.frame_id.clone()
            },
            t_ns: msg.t_ns,
            items: msg
                .items
                .iter()
                .map(|i| MapEntry {
                    name: i.name.clone(),
                    x: i.x,
                    y: i.y,
                    z: i.z,
                    observations: i.observations,
                    spread_m: i.spread_m,
                    captures: i.captures.clone(),
                    name_source: i.name_source.clone(),
                    depth_source: i.depth_source.clone(),
                })
                .collect(),
        }
    }

    /// The `map.json` document (schema in the module doc). A non-finite number is written as
    /// `null`, which [`ObjectMap::from_json`] refuses.
    pub fn to_json(&self) -> Value {
        let items: Vec<Value> = self
            .items
            .iter()
            .map(|e| {
                let mut m = Map::new();
                m.insert("name".into(), Value::from(e.name.as_str()));
                m.insert("x".into(), Value::from(e.x));
                m.insert("y".into(), Value::from(e.y));
                m.insert("z".into(), Value::from(e.z));
                m.insert("observations".into(), Value::from(e.observations));
                m.insert("spread_m".into(), Value::from(e.spread_m));
                m.insert("captures".into(), Value::from(e.captures.clone()));
                m.insert("name_source".into(), Value::from(e.name_source.as_str()));
                m.insert("depth_source".into(), Value::from(e.depth_source.as_str()));
                Value::Object(m)
            })
            .collect();
        let mut m = Map::new();
        m.insert("format".into(), Value::from(MAP_JSON_FORMAT));
        m.insert("run_id".into(), Value::from(self.run_id.as_str()));
        m.insert("frame_id".into(), Value::from(self.frame_id.as_str()));
        m.insert("t_ns".into(), Value::from(self.t_ns));
        m.insert("items".into(), Value::Array(items));
        Value::Object(m)
    }

    /// Reads a `map.json` document, refusing any `format` but [`MAP_JSON_FORMAT`]; errors name
    /// the field (`items[2].x`).
    pub fn from_json(value: &Value) -> Result<ObjectMap, MapError> {
        let Value::Object(top) = value else {
            return Err(MapError::NotAnObject { found: json_kind(value) });
        };
        match top.get("format") {
            None => return Err(MapError::MissingFormat { expected: MAP_JSON_FORMAT }),
            Some(Value::String(f)) if f == MAP_JSON_FORMAT => {}
            Some(other) => {
                return Err(MapError::UnknownFormat {
                    found: other.to_string(),
                    expected: MAP_JSON_FORMAT,
                });
            }
        }
        let doc: MapJson = serde_path_to_error::deserialize(value).map_err(|e| {
            MapError::Field { path: e.path().to_string(), message: e.inner().to_string() }
        })?;
        Ok(ObjectMap {
            run_id: doc.run_id,
            frame_id: doc.frame_id,
            t_ns: doc.t_ns,
            items: doc.items,
        })
    }

    /// Reads `map.json` text (see [`ObjectMap::from_json`]).
    pub fn from_json_str(text: &str) -> Result<ObjectMap, MapError> {
        Self::from_json(&serde_json::from_str::<Value>(text)?)
    }

    /// The items whose names match `item` with a [`names::similarity`] of at least `min_score`,
    /// best first (ties by name, then map order), with their scores.
    pub fn query(&self, item: &str, min_score: f64) -> Vec<(f64, &MapEntry)> {
        names::rank(item, &self.items, |e| e.name.as_str(), min_score)
    }
}

/// The lowest [`names::similarity`] a map query (`…/map?item=NAME`, `ObjectMap::query`)
/// answers with: a typo still matches ("oat mlik"), another product that shares a word does
/// not ("almond milk" for "oat milk" scores 0.5).
pub const QUERY_MIN_SCORE: f64 = 0.6;

/// `map` with only the items matching `item` ([`QUERY_MIN_SCORE`]), best match first: what the
/// fleet's map queryable answers for `?item=NAME`.
pub fn matching(map: &pb::ObjectMap, item: &str) -> pb::ObjectMap {
    let items = names::rank(item, &map.items, |i| i.name.as_str(), QUERY_MIN_SCORE)
        .into_iter()
        .map(|(_, i)| i.clone())
        .collect();
    pb::ObjectMap { items, ..map.clone() }
}

fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn sample() -> ObjectMap {
        let clusters = vec![
            Cluster {
                name: "almond milk".into(),
                position: [1.0, 2.0, 0.3],
                observations: 4,
                spread_m: 0.02,
                captures: vec![1, 2],
            },
            Cluster {
                name: "oat milk".into(),
                position: [-3.25, 0.5, 0.9],
                observations: 12,
                spread_m: 0.05,
                captures: vec![2, 5, 8],
            },
            Cluster {
                name: "oat milk".into(),
                position: [7.0, -1.5, 0.4],
                observations: 3,
                spread_m: 0.1,
                captures: vec![9],
            },
        ];
        ObjectMap::from_clusters(
            "store-rae-1700000000",
            1_700_000_123_456_789_012,
            clusters,
            "recorded",
            "depth-anything",
        )
    }

    #[test]
    fn from_clusters_copies_everything() {
        let m = sample();
        assert_eq!(m.frame_id, "map");
        assert_eq!(m.run_id, "store-rae-1700000000");
        assert_eq!(m.items.len(), 3);
        let e = &m.items[1];
        assert_eq!((e.x, e.y, e.z, e.observations, e.spread_m), (-3.25, 0.5, 0.9, 12, 0.05));
        assert_eq!(e.captures, [2, 5, 8]);
        assert_eq!(
            (e.name_source.as_str(), e.depth_source.as_str()),
            ("recorded", "depth-anything")
        );
    }

    #[test]
    fn json_round_trip_and_schema() {
        let m = sample();
        let j = m.to_json();
        assert_eq!(j["format"], MAP_JSON_FORMAT);
        assert_eq!(j["frame_id"], "map");
        assert_eq!(j["t_ns"], 1_700_000_123_456_789_012u64);
        let mut keys: Vec<&str> =
            j["items"][0].as_object().unwrap().keys().map(String::as_str).collect();
        keys.sort_unstable();
        let mut want = [
            "name",
            "x",
            "y",
            "z",
            "observations",
            "spread_m",
            "captures",
            "name_source",
            "depth_source",
        ];
        want.sort_unstable();
        assert_eq!(keys, want);
        assert_eq!(ObjectMap::from_json(&j).unwrap(), m);
        // Through text too.
        let text = serde_json::to_string_pretty(&j).unwrap();
        assert_eq!(ObjectMap::from_json_str(&text).unwrap(), m);
        // The serde derive writes the same fields (less `format`).
        let derived = serde_json::to_value(&m).unwrap();
        let mut with_format = derived.as_object().unwrap().clone();
        with_format.insert("format".into(), json!(MAP_JSON_FORMAT));
        assert_eq!(Value::Object(with_format), j);
    }

    #[test]
    fn from_json_refuses_other_formats() {
        let mut j = sample().to_json();
        j["format"] = json!("piggyback-map/2");
        let err = ObjectMap::from_json(&j).unwrap_err();
        assert!(matches!(err, MapError::UnknownFormat { .. }));
        let text = err.to_string();
        assert!(text.contains("`format`") && text.contains("\"piggyback-map/1\""), "{text}");
        assert!(text.contains("piggyback-map/2"), "{text}");
        j["format"] = json!(1);
        assert!(matches!(ObjectMap::from_json(&j), Err(MapError::UnknownFormat { .. })));
        j.as_object_mut().unwrap().remove("format");
        let err = ObjectMap::from_json(&j).unwrap_err();
        assert!(matches!(err, MapError::MissingFormat { .. }), "{err}");
        assert!(matches!(ObjectMap::from_json(&json!([])), Err(MapError::NotAnObject { .. })));
        assert!(matches!(ObjectMap::from_json_str("{"), Err(MapError::Json(_))));
    }

    #[test]
    fn from_json_names_the_bad_field() {
        let mut j = sample().to_json();
        j["items"][2]["x"] = json!("seven");
        let err = ObjectMap::from_json(&j).unwrap_err();
        assert!(matches!(&err, MapError::Field { path, .. } if path == "items[2].x"), "{err}");
        let mut j = sample().to_json();
        j["items"][0].as_object_mut().unwrap().remove("spread_m");
        let err = ObjectMap::from_json(&j).unwrap_err().to_string();
        assert!(err.contains("items[0]") && err.contains("spread_m"), "{err}");
        // NaN is written as null and refused on reading.
        let mut m = sample();
        m.items[0].z = f64::NAN;
        assert!(ObjectMap::from_json(&m.to_json()).is_err());
    }

    #[test]
    fn frame_defaults_to_map_and_unknown_fields_are_ignored() {
        let mut j = sample().to_json();
        let top = j.as_object_mut().unwrap();
        top.remove("frame_id");
        top.insert("comment".into(), json!("hand-edited"));
        let m = ObjectMap::from_json(&j).unwrap();
        assert_eq!(m.frame_id, "map");
        assert_eq!(m.items, sample().items);
    }

    #[test]
    fn pb_round_trip() {
        use prost::Message;
        let m = sample();
        let msg = m.to_pb();
        assert_eq!(msg.items.len(), 3);
        assert_eq!(msg.items[1].captures, [2, 5, 8]);
        assert_eq!((msg.frame_id.as_str(), msg.refined), ("map", true));
        let decoded = pb::ObjectMap::decode(msg.encode_to_vec().as_slice()).unwrap();
        assert_eq!(ObjectMap::from_pb(&decoded), m);
        // A live map (frame `odom`) is not refined and keeps its frame.
        let live = ObjectMap { frame_id: "odom".into(), ..m.clone() };
        let msg = live.to_pb();
        assert!(!msg.refined);
        assert_eq!(ObjectMap::from_pb(&msg), live);
        // A message without a frame reads as `map`.
        let bare = pb::ObjectMap { frame_id: String::new(), ..m.to_pb() };
        assert_eq!(ObjectMap::from_pb(&bare).frame_id, "map");
    }

    #[test]
    fn query_ranks_by_name() {
        let m = sample();
        let hits = m.query("Oat Mlik", 0.6);
        assert_eq!(hits.len(), 2);
        assert!(hits.iter().all(|(s, e)| e.name == "oat milk" && *s >= 0.7));
        // Equal names keep map order (most observations first).
        assert_eq!(hits[0].1.observations, 12);
        let all = m.query("milk", 0.1);
        assert_eq!(all.len(), 3);
        assert!(m.query("dish soap", 0.3).is_empty());
    }

    #[test]
    fn matching_keeps_the_matches_best_first() {
        let item = |name: &str| pb::MapItem { name: name.into(), ..Default::default() };
        let map = pb::ObjectMap {
            run_id: "r".into(),
            items: vec![item("almond milk"), item("oat milk 1l"), item("oat milk"), item("rice")],
            ..Default::default()
        };
        let m = matching(&map, "Oat Milks");
        let got: Vec<&str> = m.items.iter().map(|i| i.name.as_str()).collect();
        assert_eq!(got, ["oat milk", "oat milk 1l"]);
        assert_eq!(m.run_id, "r");
        assert_eq!(matching(&map, "oat mlik").items[0].name, "oat milk");
        assert!(matching(&map, "toothpaste").items.is_empty());
    }
}
