//! The actor role: K envs per process stepped by [`env_loop`] with exploration, batched policy
//! inference (the `shmrl-policy` crate) from the newest broadcast weights
//! ([`variable_client`]), n-step transition rows ([`adder`]), chunks with sequence numbers
//! over [`transition_publisher`], paced by [`pacer`] (or in [`lock_step`] with the learner, in
//! deterministic mode, where [`action_log`] lets a resumed actor step back to a cut); [`run`]
//! composes them.

pub mod action_log;
pub mod adder;
pub mod env_loop;
pub mod exploration;
pub mod lock_step;
pub mod pacer;
pub mod run;
pub mod transition_publisher;
pub mod variable_client;
