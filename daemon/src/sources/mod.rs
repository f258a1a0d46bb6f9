//! Where the data comes in: a recording or CSV played onto the bus ([`play`], whose `Feeder`
//! every source feeds through: the run segmentation, the bus, the board), the live phone
//! sources ([`ingest`]: zenoh, Sensor Logger's HTTP push, the board's own IIO IMU and camera),
//! the import of CSV logs into recordings ([`import`]) and the reference publisher of the zenoh
//! ingest ([`stream`]).

pub mod import;
pub mod ingest;
pub mod play;
pub mod stream;
