//! Object mapping (the paper's section III-E): each capture's item names and metric depth,
//! back-projected with the camera intrinsics, moved into `map` by the capture's (refined) pose,
//! and clustered per normalised name into an object map.
//!
//! Modules: [`names`] (normalisation and fuzzy lookup), [`geometry`] (intrinsics, camera
//! extrinsics, back-projection), [`cluster`] (robust per-name clustering), [`map`] (the object
//! map, its `map.json` schema and queries), [`perception`] (the namer and depth-provider
//! interfaces and the recorded providers), [`captioner`] and [`depth_anything`] (the live
//! providers), [`perceive`] (the `perception` stage that asks them, its answers on the bus),
//! [`config`] and [`stage`] (the `mapping` stage).
//!
//! The pipeline for one detection: [`DepthMap::box_depth`] gives the median depth `z` (optical z,
//! metres) in the box's centre and the box centre (u, v) in frame pixels;
//! [`Intrinsics::back_project`] turns them into a point in the camera optical frame (x right,
//! y down, z forward); `base_in_map(x, y, yaw) * base_T_optical` (see [`geometry::base_in_map`],
//! [`geometry::optical_in_base`]) moves it into `map` (z up); the [`Observation`]s of a run go
//! through [`cluster::cluster`] and [`ObjectMap::from_clusters`] into the map, written as
//! `map.json` by [`ObjectMap::to_json`] and looked up by [`ObjectMap::query`].

pub mod captioner;
pub mod cluster;
pub mod config;
pub mod depth_anything;
pub mod geometry;
pub mod map;
pub mod names;
pub mod perceive;
pub mod perception;
pub mod sightings;
pub mod stage;

pub use cluster::{Cluster, ClusterError, ClusterParams, Observation};
pub use geometry::{BoxDepth, DepthMap, GeometryError, Intrinsics};
pub use map::{MAP_JSON_FORMAT, MapEntry, MapError, ObjectMap};
