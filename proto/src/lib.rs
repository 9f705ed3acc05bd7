//! Wire types, channel names, the run spec and the topology configuration shared by every
//! shmrl process. Nothing here links libtorch or an environment, so any process can use it.

pub mod channels;
pub mod config;
pub mod crc32c;
pub mod cuts;
pub mod demonstrations;
pub mod hosts;
pub mod layout;
pub mod ledger;
pub mod process;
pub mod rate;
pub mod reports;
pub mod shape;
pub mod spec;
pub mod wire;

pub use config::{AlgorithmConfig, ConfigError, Topology};
pub use spec::RunSpec;
