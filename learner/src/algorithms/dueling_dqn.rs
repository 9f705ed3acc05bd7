//! Dueling DQN (Wang et al. 2016, "Dueling Network Architectures for Deep Reinforcement
//! Learning", ICML), in the CleanRL style: one file, read top to bottom.
//!
//! The network, not the update, is what changes: after the torso (MLP or CNN) a value head
//! V(s) and an advantage head A(s, a) are combined as Q = V + A − mean_a A (the mean makes V
//! and A identifiable; see [`super::q_learning::dueling_aggregate`]), so V learns from every
//! action's update. As in the paper, the target is Double DQN's, so `double-dqn` and
//! `dueling-dqn` differ only in the network. One update:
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

pub struct DuelingDqn {
    nets: QNets,
    updates: u64,
}

impl DuelingDqn {
    /// Builds Q and Q' (an exact copy) from `layout` (with the dueling head) and the Adam optimiser. Seed libtorch
    /// first (see [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, layout: &QNetworkLayout, device: Device) -> DuelingDqn {
        assert!(
            layout.dueling,
            "dueling-dqn needs a dueling head in its layout"
        );
        DuelingDqn {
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

impl Algorithm for DuelingDqn {
    fn name(&self) -> &'static str {
        "dueling-dqn"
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
    use crate::algorithms::test_util::{batch, q_config, set_var};

    fn dueling(obs_dim: usize, actions: usize) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim,
            conv: None,
            attention: None,
            hidden: vec![],
            dueling: true,
            actions,
        }
    }

    /// V(s) = s0 + s1, A(s) = [s0, 2·s0, 0] + [0, 0, 3] in `vs`.
    fn set_heads(vs: &nn::VarStore) {
        set_var(vs, "value.weight", &[1.0, 1.0]);
        set_var(vs, "value.bias", &[0.0]);
        set_var(vs, "advantage.weight", &[1.0, 0.0, 2.0, 0.0, 0.0, 0.0]);
        set_var(vs, "advantage.bias", &[0.0, 0.0, 3.0]);
    }

    #[test]
    fn q_is_value_plus_mean_subtracted_advantage() {
        let c = q_config("name = \"dueling-dqn\"");
        let d = DuelingDqn::new(&c, &dueling(2, 3), Device::Cpu);
        set_heads(&d.nets.online_vs);
        let obs = Tensor::from_slice(&[1.0f32, 2.0, -1.0, 0.0]).view([2, 2]);
        // Row 0: V = 3, A = [1, 2, 3] (mean 2) → [2, 3, 4].
        // Row 1: V = −1, A = [−1, −2, 3] (mean 0) → [−2, −3, 2].
        let q = Vec::<f32>::try_from(d.q_values(&obs).view([-1])).unwrap();
        assert_eq!(q, [2.0, 3.0, 4.0, -2.0, -3.0, 2.0]);
        assert_eq!(
            Vec::<f32>::try_from(d.act(&obs).view([-1])).unwrap(),
            [2.0, 2.0]
        );
        assert!(matches!(d.policy_layout(), PolicyLayout::QNetwork(l) if l.dueling));
    }

    #[test]
    fn td_target_is_double_dqns_over_dueling_nets() {
        let c = q_config("name = \"dueling-dqn\"\ngamma = 0.5");
        let d = DuelingDqn::new(&c, &dueling(2, 3), Device::Cpu);
        set_heads(&d.nets.target_vs);
        // Online: A prefers action 0 (bias), V = 0.
        set_var(&d.nets.online_vs, "value.weight", &[0.0, 0.0]);
        set_var(&d.nets.online_vs, "advantage.weight", &[0.0; 6]);
        set_var(&d.nets.online_vs, "advantage.bias", &[5.0, 0.0, 0.0]);
        let b = batch(&[(&[0.0, 0.0], &[1.0], 1.0, &[1.0, 2.0], 0.0, 0.0)], 0.5);
        // Q'(s') = [2, 3, 4]; the online argmax is 0 → y = 1 + 0.5·2 (DQN's max would give 3).
        let y = Vec::<f32>::try_from(&d.td_target(&b)).unwrap();
        assert!((y[0] - 2.0).abs() < 1e-6, "{y:?}");
    }

    #[test]
    #[should_panic(expected = "dueling head")]
    fn refuses_a_plain_head() {
        let mut layout = dueling(2, 3);
        layout.dueling = false;
        DuelingDqn::new(&q_config("name = \"dueling-dqn\""), &layout, Device::Cpu);
    }
}
