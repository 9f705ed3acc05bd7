//! The actor role: K envs per process, batched policy inference in pure Rust (nalgebra) from
//! the newest broadcast weights (tanh MLP or greedy Q-network), exploration schedules,
//! n-step transition rows ([`adder`]), chunks with sequence numbers.

pub mod adder;
pub mod env_loop;
pub mod eval;
pub mod exploration;
pub mod pacer;
pub mod policy;
pub mod q_policy;
pub mod run;
pub mod transition_publisher;
pub mod variable_client;

pub use policy::{MlpPolicy, Policy};
pub use q_policy::QPolicy;
