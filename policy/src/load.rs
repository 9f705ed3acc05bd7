//! A policy from what describes it: a layout and flat weights (the broadcast), or a learner
//! checkpoint; either kind, the tanh MLP or the greedy Q-network.

use crate::mlp::{checkpoint_layout, MlpPolicy, Policy, PolicyError};
use crate::q_network::QPolicy;
use shmrl_proto::layout::PolicyLayout;
use std::path::Path;

/// The policy of `layout` from its flat weights: a tanh MLP or a greedy Q-network.
pub fn from_layout(layout: &PolicyLayout, flat: &[f32]) -> Result<Box<dyn Policy>, PolicyError> {
    Ok(match layout {
        PolicyLayout::TanhMlp { layer_sizes } => {
            Box::new(MlpPolicy::from_flat(layer_sizes, flat, true)?)
        }
        PolicyLayout::QNetwork(q) => Box::new(QPolicy::from_flat(q, flat)?),
    })
}

/// The greedy policy of a learner checkpoint, whichever kind it holds.
pub fn load_checkpoint(stem: &Path) -> Result<Box<dyn Policy>, PolicyError> {
    match checkpoint_layout(stem)? {
        Some(PolicyLayout::QNetwork(_)) => Ok(Box::new(QPolicy::from_checkpoint(stem)?)),
        _ => Ok(Box::new(MlpPolicy::from_checkpoint(stem)?)),
    }
}
