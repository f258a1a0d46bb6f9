//! Where the data goes out: the fleet bridge from the bus onto zenoh with the daemon's
//! queryables ([`bridge`]); the routers, clients and viewer on the fleet keys are the fleet
//! room's (`fleet/`, crate `piggyback-fleet`), re-exported here.

pub mod bridge;

pub use piggyback_fleet::{query, router, view};
