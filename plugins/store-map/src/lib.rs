//! The store map (issue 26): one map per store across its runs and robots. Each run's object
//! map is aligned to the store's by its product constellation ([`align`]: names plus geometry,
//! RANSAC over the name matches), fused into it and compared with it ([`store`]: items
//! confirmed, moved, missing, new), and kept in an embedded store ([`persist`], redb).
//!
//! [`stage::StoreMapStage`] (`kind = "store-map"`) feeds it from the daemon's loop-closed maps
//! and publishes it (`store_map`, `store_changes`, on the fleet too, where `piggyback query`
//! asks it); [`export`] writes it as GeoJSON and CSV.
//!
//! [`catalog`] grounds the names in a store's product list (SKUs); [`aisles`] says where an
//! item is as the store says it (its aisle, and how far from the aisle's front). Each daemon keeps its own
//! store map; a store's router keeps the one its robots share (`piggyback_fleet::shared`, the
//! same stage).

pub mod aisles;
pub mod align;
pub mod catalog;
pub mod export;
pub mod persist;
pub mod stage;
pub mod store;
mod table;

pub use align::{AlignConfig, Alignment, NotAligned, Rigid2};
pub use store::{
    Change, RunInput, RunItem, Shot, Status, StoreConfig, StoreItem, StoreMap, Update, View,
};
