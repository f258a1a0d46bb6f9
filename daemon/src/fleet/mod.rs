//! Where the data goes out: the fleet bridge from the bus onto zenoh with the daemon's
//! queryables ([`bridge`]), a store's or the fleet's zenoh router ([`router`]), and the
//! operators' tools on the fleet keys ([`query`] and `monitor`, [`view`] for Foxglove).

pub mod bridge;
pub mod query;
pub mod router;
pub mod view;
