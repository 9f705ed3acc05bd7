//! Double DQN (van Hasselt, Guez & Silver 2016, "Deep Reinforcement Learning with Double
//! Q-learning", AAAI), in the CleanRL style: one file, read top to bottom.
//!
//! DQN's max_a Q'(s', a) both picks and values the next action with the same noisy estimate,
//! which biases it upwards. Double DQN picks with the online net and values with the target
//! net. One update:
//! 1. target  y = r + γ^m·(1 − terminated)·Q'(s', argmax_a Q(s', a))  — truncated transitions
//!    bootstrap (Gymnasium: a time limit is not the end of the MDP); r and γ^m are the row's
//!    m-step return and `discount` (the reward and γ when `algorithm.n_step` = 1);
//! 2. loss    mean(w·ℓ(Q(s, a) − y)), ℓ = squared error or Huber, w = IS weights (1 for
//!    uniform replay); one Adam step with the gradient's global norm clipped;
//! 3. target  an exact copy every `target_update_every` updates, or Polyak τ after each.
//!
//! The actors act ε-greedily on the broadcast Q-network; evaluation is greedy.

pub use shmrl_proto::config::QLearningConfig as Config;

use super::q_learning::{double_next_value, td_target, QNets};
use super::{Algorithm, UpdateOut};
use crate::batch::Batch;
use shmrl_proto::layout::{PolicyLayout, QNetworkLayout};
use tch::nn;
use tch::{Device, Tensor};

pub struct DoubleDqn {
    nets: QNets,
    updates: u64,
}

impl DoubleDqn {
    /// Builds Q and Q' (an exact copy) from `layout` and the Adam optimiser. Seed libtorch
    /// first (see [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, layout: &QNetworkLayout, device: Device) -> DoubleDqn {
        DoubleDqn {
            nets: QNets::new(config, layout, device),
            updates: 0,
        }
    }

    /// y = r + γ^m·(1 − terminated)·Q'(s', argmax_a Q(s', a)), `[B]`, without grad.
    pub fn td_target(&self, batch: &Batch) -> Tensor {
        let next_value = double_next_value(&self.nets.online, &self.nets.target, &batch.next_obs);
        tch::no_grad(|| td_target(batch, &next_value))
    }

    /// Q(s, ·) of the online net (batch norm with running statistics), without grad.
    pub fn q_values(&self, obs: &Tensor) -> Tensor {
        self.nets.q_values(obs)
    }
}

impl Algorithm for DoubleDqn {
    fn name(&self) -> &'static str {
        "double-dqn"
    }

    fn update(&mut self, batch: &Batch) -> UpdateOut {
        self.updates += 1;

        // 1. Compute targets: the online net picks the next action, the target net values it.
        let y = self.td_target(batch);

        // 2. Regress Q(s, a) of the stored actions towards y; one clipped Adam step.
        let q = self.nets.taken_q(batch);
        let (loss, td) = self.nets.td_loss(&q, &y, &batch.weights);
        let grad_norm = self.nets.step(&loss);

        // 3. Update the target net (hard sync every N updates, or Polyak).
        self.nets.update_target(self.updates);

        // 4. Metrics and |TD| per row for prioritized replay.
        self.nets.report(&loss, &q, &td, grad_norm)
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn act(&self, obs: &Tensor) -> Tensor {
        self.nets.greedy(obs)
    }

    fn policy_flat(&self) -> Vec<f32> {
        self.nets.policy_flat()
    }

    fn policy_layer_sizes(&self) -> Vec<usize> {
        self.nets.layer_sizes()
    }

    fn policy_layout(&self) -> PolicyLayout {
        PolicyLayout::QNetwork(self.nets.online.layout().clone())
    }

    fn policy_prefix(&self) -> &'static str {
        "q"
    }

    fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        self.nets.var_stores()
    }

    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        self.nets.var_stores_mut()
    }

    fn set_updates(&mut self, n: u64) {
        self.updates = n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::dqn::Dqn;
    use crate::algorithms::test_util::{batch, q_config, set_var};

    fn linear(obs_dim: usize, actions: usize) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim,
            conv: None,
            attention: None,
            hidden: vec![],
            dueling: false,
            actions,
        }
    }

    #[test]
    fn td_target_by_hand_values_the_online_argmax_with_the_target_net() {
        let c = q_config("name = \"double-dqn\"\ngamma = 0.9");
        let double = DoubleDqn::new(&c, &linear(2, 3), Device::Cpu);
        let dqn = Dqn::new(&c, &linear(2, 3), Device::Cpu);
        // Target Q'(s') = W·s' + b, W = [[1, 0], [0, 1], [1, 1]], b = [0, 0.5, −1] (both
        // algorithms); the online net prefers action 2 everywhere (bias only).
        let dqn_stores = dqn.var_stores();
        assert_eq!(dqn_stores[1].0, "q_target");
        for vs in [&double.nets.target_vs, dqn_stores[1].1] {
            set_var(vs, "out.weight", &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
            set_var(vs, "out.bias", &[0.0, 0.5, -1.0]);
        }
        set_var(&double.nets.online_vs, "out.weight", &[0.0; 6]);
        set_var(&double.nets.online_vs, "out.bias", &[0.0, 0.0, 9.0]);
        let b = batch(
            &[
                (&[0.0, 0.0], &[0.0], 1.5, &[1.0, 2.0], 1.0, 0.0),
                (&[0.0, 0.0], &[1.0], -0.5, &[3.0, -1.0], 0.0, 1.0),
                (&[0.0, 0.0], &[2.0], 2.0, &[-2.0, 1.5], 0.0, 0.0),
            ],
            0.9,
        );
        // Q'(s', 2) = s'0 + s'1 − 1: 2 (terminated row: unused), 1, −1.5.
        let y = Vec::<f32>::try_from(&double.td_target(&b)).unwrap();
        let expected = [1.5, -0.5 + 0.9 * 1.0, 2.0 + 0.9 * -1.5];
        for (got, want) in y.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{y:?} vs {expected:?}");
        }
        // DQN's max over the same target net is larger (3 and 2 on the bootstrapped rows).
        let y_dqn = Vec::<f32>::try_from(&dqn.td_target(&b)).unwrap();
        assert!((y_dqn[1] - (-0.5 + 2.7)).abs() < 1e-6 && (y_dqn[2] - 3.8).abs() < 1e-6);
    }
}
