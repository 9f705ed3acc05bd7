//! The actor role: K envs per process, batched policy inference in pure Rust (nalgebra) from
//! the newest broadcast weights, exploration schedules, transition chunks with sequence numbers.

pub mod eval;
pub mod exploration;
pub mod policy;
pub mod run;

pub use policy::{MlpPolicy, Policy};
