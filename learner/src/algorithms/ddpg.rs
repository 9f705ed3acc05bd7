//! DDPG — Deep Deterministic Policy Gradient (Lillicrap et al. 2015, "Continuous control with
//! deep reinforcement learning", arXiv:1509.02971), in the CleanRL style: one file, read top to
//! bottom.
//!
//! A deterministic actor μ(s) ∈ [−1, 1]^act (tanh head) and a critic Q(s, a), each with a target
//! copy μ', Q'. One update:
//! 1. target  y = r + γ^m·(1 − terminated)·Q'(s', μ'(s'))  — truncated transitions bootstrap
//!    (Gymnasium: a time limit is not the end of the MDP); r and γ^m are the row's m-step
//!    return and `discount` (the reward and γ when `algorithm.n_step` = 1);
//! 2. critic  minimise mean(w·(Q(s, a) − y)²) (w = IS weights, 1 for uniform replay);
//! 3. actor   minimise −mean Q(s, μ(s));
//! 4. targets Polyak θ' ← τθ + (1 − τ)θ' after every update, or an exact copy every
//!    `hard_update_every` updates when that is > 0.

pub use shmrl_proto::config::DdpgConfig as Config;

use super::actor_critic::{actor_policy_methods, critic_pair, regress, ActorPolicy, CriticInputs};
use super::q_learning::td_target;
use super::{scalar, Algorithm, TargetUpdate, UpdateOut};
use crate::batch::Batch;
use crate::nets::{hard_update, polyak_update, Adam, Critic};
use tch::nn;
use tch::{Device, Tensor};

pub struct Ddpg {
    target_update: TargetUpdate,
    updates: u64,

    policy: ActorPolicy,
    critic_vs: nn::VarStore,
    critic: Critic,
    critic_target_vs: nn::VarStore,
    critic_target: Critic,

    critic_opt: Adam,
}

impl Ddpg {
    /// Builds the four nets (targets start as exact copies) and the two Adam optimisers.
    /// Seed libtorch first (see [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, obs_dim: usize, action_dim: usize, device: Device) -> Ddpg {
        let policy = ActorPolicy::new(obs_dim, action_dim, &config.shared(), device);
        let (critic_vs, critic, critic_target_vs, critic_target) =
            critic_pair(obs_dim, action_dim, &config.critic, device);
        let critic_opt = Adam::new(&critic_vs, config.critic_lr, "critic");

        Ddpg {
            target_update: TargetUpdate::new(config.tau, config.hard_update_every),
            updates: 0,
            policy,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            critic_opt,
        }
    }

    /// y = r + γ^m·(1 − terminated)·Q'(s', μ'(s')), `[B]`, without grad. `truncated` is ignored
    /// on purpose: a time-limit cut still bootstraps.
    pub fn td_target(&self, batch: &Batch) -> Tensor {
        tch::no_grad(|| {
            let next_actions = self.policy.target.forward(&batch.next_obs);
            let next_value = self.critic_target.forward(&batch.next_obs, &next_actions);
            td_target(batch, &next_value)
        })
    }
}

impl Algorithm for Ddpg {
    fn name(&self) -> &'static str {
        "ddpg"
    }

    fn update(&mut self, batch: &Batch) -> UpdateOut {
        self.updates += 1;
        let n = self.updates;

        // 1. Compute targets (no grad).
        let y = self.td_target(batch);

        // 2. Update the critic: weighted MSE towards y.
        let (q, critic_loss) = regress(
            &self.critic,
            &mut self.critic_opt,
            &CriticInputs::of(batch, &y),
        );
        let td = &q - &y;

        // 3. Update the actor: maximise Q(s, μ(s)) (critic frozen meanwhile).
        let actor_loss = self
            .policy
            .improve(&batch.obs, &self.critic, &mut self.critic_vs);

        // 4. Update the targets.
        match self.target_update {
            TargetUpdate::Polyak(tau) => {
                polyak_update(&mut self.policy.target_vs, &self.policy.vs, tau);
                polyak_update(&mut self.critic_target_vs, &self.critic_vs, tau);
            }
            TargetUpdate::HardEvery(every) => {
                if n.is_multiple_of(every) {
                    hard_update(&mut self.policy.target_vs, &self.policy.vs);
                    hard_update(&mut self.critic_target_vs, &self.critic_vs);
                }
            }
        }

        // 5. Metrics.
        let (q_mean, td_errors) = tch::no_grad(|| {
            let td_abs = td.abs();
            (
                scalar(&q.mean(None)),
                Vec::<f32>::try_from(&td_abs).expect("td errors"),
            )
        });
        UpdateOut {
            metrics: vec![
                ("losses/qf1_loss", scalar(&critic_loss)),
                ("losses/qf1_values", q_mean),
                ("losses/actor_loss", scalar(&actor_loss)),
            ],
            td_errors: Some(td_errors),
        }
    }

    actor_policy_methods!();

    fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut stores = self.policy.var_stores();
        stores.extend([
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
        ]);
        stores
    }

    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut stores = self.policy.var_stores_mut();
        stores.extend([
            ("critic", &mut self.critic_vs),
            ("critic_target", &mut self.critic_target_vs),
        ]);
        stores
    }

    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        vec![self.policy.optimizer(), ("critic", &self.critic_opt)]
    }

    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            self.policy.optimizer_mut(),
            ("critic", &mut self.critic_opt),
        ]
    }

    fn scale_learning_rates(&mut self, factor: f64) {
        self.policy.scale_lr(factor);
        self.critic_opt.scale_lr(factor);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::test_util::{
        assert_hand_written_backward_matches_autograd, bandit_batch, batch, random_batch,
        set_layer, tiny_net,
    };
    use crate::nets::export_flat;
    use shmrl_proto::config::CriticShape;

    fn config(actor_hidden: Vec<usize>, critic_hidden: Vec<usize>) -> Config {
        Config {
            actor_hidden,
            critic: CriticShape::Concat {
                hidden: critic_hidden,
                layer_norm: false,
            },
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            gamma: 0.9,
            n_step: 1,
            tau: 0.005,
            hard_update_every: 0,
            actor_output_init: 3e-3,
            actor_preactivation_l2: 0.0,
            actor_average_tau: 0.0,
        }
    }

    #[test]
    fn the_hand_written_backward_steps_as_autograd_does() {
        let c = config(vec![16, 16], vec![16, 16]);
        assert_hand_written_backward_matches_autograd(
            Ddpg::new(&c, 5, 2, Device::Cpu),
            Ddpg::new(&c, 5, 2, Device::Cpu),
            5,
            2,
        );
    }

    #[test]
    fn td_target_by_hand() {
        // Actor target 2 → 2 → 1 (tanh), critic target [s, a] 3 → 2 → 1.
        let ddpg = Ddpg::new(&config(vec![2], vec![2]), 2, 1, Device::Cpu);
        let (aw0, ab0, aw1, ab1) = ([0.5, -1.0, 1.5, 0.25], [0.1, -0.2], [0.8, -0.6], 0.05);
        let (cw0, cb0, cw1, cb1) = (
            [1.0, -0.5, 2.0, -1.5, 0.75, 0.5],
            [0.2, 0.3],
            [1.25, -0.4],
            0.1,
        );
        set_layer(&ddpg.policy.target, 0, &aw0, &ab0);
        set_layer(&ddpg.policy.target, 1, &aw1, &[ab1]);
        let Critic::Concat(qt) = &ddpg.critic_target else {
            panic!("concat critic")
        };
        set_layer(qt, 0, &cw0, &cb0);
        set_layer(qt, 1, &cw1, &[cb1]);

        // Rows: terminated; truncated (must bootstrap); neither. Each bootstraps with its own
        // discount: γ = 0.9 for one step, γ² and γ³ for 2- and 3-step rows.
        let mut b = batch(
            &[
                (&[0.3, -0.7], &[0.2], 1.5, &[1.0, 2.0], 1.0, 0.0),
                (&[0.1, 0.1], &[-0.4], -0.5, &[-0.5, 0.8], 0.0, 1.0),
                (&[0.0, 0.2], &[0.9], 2.0, &[0.6, -1.2], 0.0, 0.0),
            ],
            0.9,
        );
        let discounts = [0.9f32, 0.81, 0.729];
        b.discount = Tensor::from_slice(&discounts);
        let next = [[1.0, 2.0], [-0.5, 0.8], [0.6, -1.2]];
        let rewards = [1.5, -0.5, 2.0];
        let terminated = [1.0, 0.0, 0.0];
        let y = Vec::<f32>::try_from(&ddpg.td_target(&b)).unwrap();
        for i in 0..3 {
            let a = tiny_net(&next[i], &aw0, &ab0, &aw1, ab1).tanh();
            let q = tiny_net(&[next[i][0], next[i][1], a], &cw0, &cb0, &cw1, cb1);
            let expected = rewards[i] + discounts[i] as f64 * (1.0 - terminated[i]) * q;
            assert!(
                (y[i] as f64 - expected).abs() < 1e-5,
                "row {i}: {} vs {expected}",
                y[i]
            );
            if i > 0 {
                assert!(
                    (y[i] as f64 - rewards[i]).abs() > 1e-3,
                    "row {i} must bootstrap"
                );
            }
        }
        assert_eq!(y[0], 1.5, "terminated row: y = r exactly");
    }

    #[test]
    fn hard_update_every_three() {
        let mut c = config(vec![8], vec![8]);
        c.hard_update_every = 3;
        let mut ddpg = Ddpg::new(&c, 3, 2, Device::Cpu);
        let mut previous = export_flat(&ddpg.policy.target);
        assert_eq!(previous, ddpg.policy_flat(), "targets start as copies");
        let mut changed_on = Vec::new();
        for n in 1..=7u64 {
            let b = random_batch(16, 3, 2);
            ddpg.update(&b);
            let now = export_flat(&ddpg.policy.target);
            if now != previous {
                changed_on.push(n);
                assert_eq!(now, ddpg.policy_flat(), "hard copy is exact");
            }
            previous = now;
        }
        assert_eq!(changed_on, vec![3, 6]);
    }

    #[test]
    fn polyak_moves_targets_every_update() {
        let mut ddpg = Ddpg::new(&config(vec![8], vec![8]), 3, 2, Device::Cpu);
        let before = export_flat(&ddpg.policy.target);
        let out = ddpg.update(&random_batch(16, 3, 2));
        assert_ne!(export_flat(&ddpg.policy.target), before);
        assert_eq!(ddpg.updates(), 1);
        assert_eq!(out.td_errors.as_ref().unwrap().len(), 16);
        for name in ["losses/qf1_loss", "losses/qf1_values", "losses/actor_loss"] {
            assert!(out.metric(name).unwrap().is_finite(), "{name}");
        }
    }

    #[test]
    fn learns_one_step_bandit() {
        // obs ~ U(−1, 1) (irrelevant), reward = −(a − 0.5)², every transition terminated.
        // (Over 10 seeds this setting ends within 0.06 of the optimum.)
        tch::manual_seed(0);
        let mut c = config(vec![256, 256], vec![256, 256]);
        c.actor_lr = 1e-3;
        c.critic_lr = 3e-3;
        let mut ddpg = Ddpg::new(&c, 1, 1, Device::Cpu);
        let opts = (tch::Kind::Float, Device::Cpu);
        for _ in 0..300 {
            let obs = Tensor::rand([64, 1], opts) * 2.0 - 1.0;
            let actions = Tensor::rand([64, 1], opts) * 2.0 - 1.0;
            let rewards = -(&actions - 0.5).square().squeeze_dim(-1);
            ddpg.update(&bandit_batch(obs, actions, rewards));
        }
        let probe = Tensor::from_slice(&[-0.9f32, -0.3, 0.0, 0.4, 0.9]).view([5, 1]);
        let a = Vec::<f32>::try_from(ddpg.act(&probe).view([-1])).unwrap();
        for x in a {
            assert!((x - 0.5).abs() < 0.1, "greedy action {x}");
        }
    }

    #[test]
    fn notebook_shapes_build_and_update() {
        let c = Config {
            actor_hidden: vec![128, 128, 256, 256, 512, 512, 512],
            critic: CriticShape::TwoTower {
                state_tower: vec![128, 256, 512, 512, 512],
                action_tower: vec![512],
                head: vec![256, 256, 256, 256, 64],
            },
            ..config(vec![], vec![])
        };
        let mut ddpg = Ddpg::new(&c, 12, 4, Device::Cpu);
        let out = ddpg.update(&random_batch(8, 12, 4));
        assert!(out.metric("losses/qf1_loss").unwrap().is_finite());
        assert_eq!(
            ddpg.policy_layer_sizes(),
            vec![12, 128, 128, 256, 256, 512, 512, 512, 4]
        );
        assert_eq!(
            ddpg.act(&Tensor::zeros([3, 12], (tch::Kind::Float, Device::Cpu)))
                .size(),
            vec![3, 4]
        );
    }
}
