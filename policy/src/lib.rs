//! The policies, without libtorch: what the actors run, what evaluation judges, and what
//! `shmrl eval` loads. It sits under both the actor and the learner, so neither needs the other.
//!
//! - [`mlp`]: the [`Policy`] trait, the tanh MLP of the actor–critics ([`MlpPolicy`], nalgebra),
//!   the random and constant policies.
//! - [`load`]: either kind from a layout and flat weights, or from a learner checkpoint
//!   ([`load_checkpoint`]).
//! - [`q_network`]: the greedy Q-network policies (MLP, dueling, CNN, ego-attention).
//! - [`eval`]: deterministic, batched greedy evaluation on seeded episodes, with standard
//!   errors and the two-standard-error comparison.

pub mod eval;
pub mod load;
pub mod mlp;
pub mod q_network;

pub use load::{from_layout, load_checkpoint};
pub use mlp::{
    checkpoint_layout, layout_for_env, ConstantPolicy, DiscreteRandomPolicy, MlpPolicy, Policy,
    PolicyError, RandomPolicy,
};
pub use q_network::{argmax, QEnsemble, QPolicy};
