//! DDPG with a "clipped double Q" target — the HalfCheetah course report's variant (docs/design.md,
//! second origin), in the CleanRL style: one file, read top to bottom.
//!
//! DDPG's actor μ and critic Q, plus a *separate* state–action Q network Q_dqn with its own
//! optimiser; each of the three has a target copy. One update:
//! 1. next action a' = clamp(μ'(s') + clamp(ε, ±c), −1, 1), ε ~ N(0, σ²);
//! 2. target  y = r + γ^m·(1 − terminated)·min(Q'(s', a'), Q_dqn'(s', a'))  — truncated
//!    transitions bootstrap (HalfCheetah never terminates: every 1000-step end is a truncation);
//!    r and γ^m are the row's m-step return and `discount` (r and γ when `n_step` = 1);
//! 3. both Q and Q_dqn minimise mean(w·(· − y)²) (w = IS weights, 1 for uniform replay);
//! 4. actor minimises −mean Q(s, μ(s)): it follows the DDPG critic only, on every update;
//! 5. targets: an exact copy every `hard_update_every` updates (the report: 800), or Polyak τ
//!    after every update when that is 0.
//!
//! Unlike TD3 there is no policy delay, and the second critic is a network of its own shape and
//! learning rate rather than a twin.

pub use shmrl_proto::config::DdpgDqnClippedConfig as Config;

use super::actor_critic::{
    actor_policy_methods, clipped_double_q_target, critic_pair, regress, side_by_side, ActorPolicy,
    CriticInputs,
};
use super::{scalar, smoothed_target_action, Algorithm, TargetUpdate, UpdateOut};
use crate::batch::Batch;
use crate::nets::{hard_update, polyak_update, Adam, Critic};
use crate::side_thread::SideThread;
use tch::nn;
use tch::{Device, Tensor};

pub struct DdpgDqnClipped {
    target_noise: f64,
    target_noise_clip: f64,
    target_update: TargetUpdate,
    updates: u64,

    policy: ActorPolicy,
    critic_vs: nn::VarStore,
    critic: Critic,
    critic_target_vs: nn::VarStore,
    critic_target: Critic,
    q_vs: nn::VarStore,
    q: Critic,
    q_target_vs: nn::VarStore,
    q_target: Critic,

    critic_opt: Adam,
    q_opt: Adam,
    /// When `learner.parallel_critics`: the kept thread the Q network steps on, beside the
    /// critic's and the actor's steps (and the target Q network's forward, beside the target
    /// critic's).
    side: Option<SideThread>,
}

impl DdpgDqnClipped {
    /// Builds the six nets and the three Adam optimisers. Seed libtorch first (see
    /// [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, obs_dim: usize, action_dim: usize, device: Device) -> Self {
        let policy = ActorPolicy::new(obs_dim, action_dim, &config.shared(), device);

        let (critic_vs, critic, critic_target_vs, critic_target) =
            critic_pair(obs_dim, action_dim, &config.critic, device);
        let (q_vs, q, q_target_vs, q_target) =
            critic_pair(obs_dim, action_dim, config.q_network_shape(), device);

        let critic_opt = Adam::new(&critic_vs, config.critic_lr, "critic");
        let q_opt = Adam::new(&q_vs, config.q_learning_rate(), "Q-network");

        DdpgDqnClipped {
            target_noise: config.target_noise,
            target_noise_clip: config.target_noise_clip,
            target_update: TargetUpdate::new(config.tau, config.hard_update_every),
            updates: 0,
            policy,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            q_vs,
            q,
            q_target_vs,
            q_target,
            critic_opt,
            q_opt,
            side: None,
        }
    }

    /// y = r + γ^m·(1 − terminated)·min(Q'(s', a'), Q_dqn'(s', a')), `[B]`, without grad.
    /// `truncated` is ignored on purpose: a time-limit cut still bootstraps.
    pub fn td_target(&mut self, batch: &Batch) -> Tensor {
        let next_actions = smoothed_target_action(
            &self.policy.target,
            &batch.next_obs,
            self.target_noise,
            self.target_noise_clip,
        );
        clipped_double_q_target(
            self.side.as_ref(),
            (&self.critic_target, &mut self.q_target),
            batch,
            &next_actions,
        )
    }

    fn update_targets(&mut self, n: u64) {
        let pairs = [
            (&mut self.policy.target_vs, &self.policy.vs),
            (&mut self.critic_target_vs, &self.critic_vs),
            (&mut self.q_target_vs, &self.q_vs),
        ];
        match self.target_update {
            TargetUpdate::Polyak(tau) => {
                for (target, online) in pairs {
                    polyak_update(target, online, tau);
                }
            }
            TargetUpdate::HardEvery(every) => {
                if n.is_multiple_of(every) {
                    for (target, online) in pairs {
                        hard_update(target, online);
                    }
                }
            }
        }
    }
}

impl Algorithm for DdpgDqnClipped {
    fn name(&self) -> &'static str {
        "ddpg-dqn-clipped"
    }

    fn update(&mut self, batch: &Batch) -> UpdateOut {
        self.updates += 1;
        let n = self.updates;

        // 1–2. The shared clipped target (no grad).
        let y = self.td_target(batch);

        // 3. Both critics regress to it, each with its own optimiser;
        // 4. the actor follows the DDPG critic (frozen meanwhile: no unused critic gradients).
        //    The Q network's step shares nothing with those two, so with
        //    `learner.parallel_critics` it runs on a second thread beside them.
        let (inputs, q_inputs) = (CriticInputs::of(batch, &y), CriticInputs::of(batch, &y));
        // `&mut`: what moves to the other thread must be `Send` (a tensor is not `Sync`)
        let (q_net, q_opt) = (&mut self.q, &mut self.q_opt);
        let ((q_ddpg, critic_loss, actor_loss), (q_dqn, q_loss)) = side_by_side(
            self.side.as_ref(),
            || {
                let (q, loss) = regress(&self.critic, &mut self.critic_opt, &inputs);
                let actor_loss = self
                    .policy
                    .improve(&batch.obs, &self.critic, &mut self.critic_vs);
                (q, loss, actor_loss)
            },
            move || regress(q_net, q_opt, &q_inputs),
        );
        let td_ddpg = &q_ddpg - &y;

        // 5. Targets.
        self.update_targets(n);

        // 6. Metrics; the priority of a row is the DDPG critic's |TD| (the one the actor follows).
        let (q_ddpg_mean, q_dqn_mean, td_errors) = tch::no_grad(|| {
            (
                scalar(&q_ddpg.mean(None)),
                scalar(&q_dqn.mean(None)),
                Vec::<f32>::try_from(&td_ddpg.abs()).expect("td errors"),
            )
        });
        UpdateOut {
            metrics: vec![
                ("losses/qf1_loss", scalar(&critic_loss)),
                ("losses/qf2_loss", scalar(&q_loss)),
                ("losses/qf1_values", q_ddpg_mean),
                ("losses/qf2_values", q_dqn_mean),
                ("losses/actor_loss", scalar(&actor_loss)),
            ],
            td_errors: Some(td_errors),
        }
    }

    actor_policy_methods!();

    fn set_parallel_critics(&mut self, on: bool) {
        if on != self.side.is_some() {
            self.side = on.then(SideThread::start);
        }
    }

    fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut stores = self.policy.var_stores();
        stores.extend([
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
            ("q_network", &self.q_vs),
            ("q_network_target", &self.q_target_vs),
        ]);
        stores
    }

    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut stores = self.policy.var_stores_mut();
        stores.extend([
            ("critic", &mut self.critic_vs),
            ("critic_target", &mut self.critic_target_vs),
            ("q_network", &mut self.q_vs),
            ("q_network_target", &mut self.q_target_vs),
        ]);
        stores
    }

    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        vec![
            self.policy.optimizer(),
            ("critic", &self.critic_opt),
            ("q_network", &self.q_opt),
        ]
    }

    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            self.policy.optimizer_mut(),
            ("critic", &mut self.critic_opt),
            ("q_network", &mut self.q_opt),
        ]
    }

    fn scale_learning_rates(&mut self, factor: f64) {
        self.policy.scale_lr(factor);
        self.critic_opt.scale_lr(factor);
        self.q_opt.scale_lr(factor);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::test_util::{
        assert_hand_written_backward_matches_autograd, assert_parallel_critics_change_nothing,
        batch, random_batch, set_layer, tiny_net,
    };
    use crate::nets::{export_flat, Mlp};
    use shmrl_proto::config::CriticShape;

    fn config(actor_hidden: Vec<usize>, hidden: Vec<usize>) -> Config {
        Config {
            actor_hidden,
            critic: CriticShape::Concat {
                hidden: hidden.clone(),
                layer_norm: false,
            },
            q_network: None,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            q_lr: None,
            gamma: 0.9,
            n_step: 1,
            tau: 0.005,
            hard_update_every: 0,
            actor_output_init: 3e-3,
            actor_preactivation_l2: 0.0,
            actor_average_tau: 0.0,
            target_noise: 0.0,
            target_noise_clip: 0.5,
        }
    }

    fn concat(critic: &Critic) -> &Mlp {
        match critic {
            Critic::Concat(mlp) => mlp,
            _ => panic!("concat critic"),
        }
    }

    #[test]
    fn target_is_min_of_both_target_critics_by_hand() {
        let mut algo = DdpgDqnClipped::new(&config(vec![2], vec![2]), 2, 1, Device::Cpu);
        let (aw0, ab0, aw1, ab1) = ([0.5, -1.0, 1.5, 0.25], [0.1, -0.2], [0.8, -0.6], 0.05);
        let ddpg_q = (
            [1.0, -0.5, 2.0, -1.5, 0.75, 0.5],
            [0.2, 0.3],
            [1.25, -0.4],
            0.1,
        );
        let dqn_q = (
            [-0.5, 1.0, 0.5, 1.0, -0.25, 1.5],
            [0.0, 0.4],
            [0.9, 0.7],
            -0.2,
        );
        set_layer(&algo.policy.target, 0, &aw0, &ab0);
        set_layer(&algo.policy.target, 1, &aw1, &[ab1]);
        for (net, (w0, b0, w1, b1)) in [(&algo.critic_target, ddpg_q), (&algo.q_target, dqn_q)] {
            set_layer(concat(net), 0, &w0, &b0);
            set_layer(concat(net), 1, &w1, &[b1]);
        }

        // Rows: terminated; truncated (a HalfCheetah episode end: must bootstrap); neither.
        let b = batch(
            &[
                (&[0.3, -0.7], &[0.2], 1.5, &[1.0, 2.0], 1.0, 0.0),
                (&[0.1, 0.1], &[-0.4], -0.5, &[-0.5, 0.8], 0.0, 1.0),
                (&[0.0, 0.2], &[0.9], 2.0, &[0.6, -1.2], 0.0, 0.0),
            ],
            0.9,
        );
        let next = [[1.0, 2.0], [-0.5, 0.8], [0.6, -1.2]];
        let rewards = [1.5, -0.5, 2.0];
        let terminated = [1.0, 0.0, 0.0];
        let y = Vec::<f32>::try_from(&algo.td_target(&b)).unwrap();
        let (mut min_was_ddpg, mut min_was_dqn) = (false, false);
        for i in 0..3 {
            let a = tiny_net(&next[i], &aw0, &ab0, &aw1, ab1).tanh();
            let x = [next[i][0], next[i][1], a];
            let q1 = tiny_net(&x, &ddpg_q.0, &ddpg_q.1, &ddpg_q.2, ddpg_q.3);
            let q2 = tiny_net(&x, &dqn_q.0, &dqn_q.1, &dqn_q.2, dqn_q.3);
            if i > 0 {
                min_was_ddpg |= q1 < q2;
                min_was_dqn |= q2 < q1;
            }
            let expected = rewards[i] + 0.9 * (1.0 - terminated[i]) * q1.min(q2);
            assert!(
                (y[i] as f64 - expected).abs() < 1e-5,
                "row {i}: {} vs {expected}",
                y[i]
            );
        }
        assert!(
            min_was_ddpg && min_was_dqn,
            "the hand values exercise the min both ways ({min_was_ddpg}, {min_was_dqn})"
        );
        assert_eq!(y[0], 1.5, "terminated row: y = r exactly");
        assert!(
            (y[1] - (-0.5)).abs() > 1e-3,
            "truncated row bootstraps: {}",
            y[1]
        );
    }

    #[test]
    fn next_action_noise_is_clipped_and_bounded() {
        let mut c = config(vec![16], vec![16]);
        c.target_noise = 0.6;
        c.target_noise_clip = 0.3;
        c.actor_output_init = 2.0;
        let algo = DdpgDqnClipped::new(&c, 3, 4, Device::Cpu);
        let next_obs = Tensor::randn([512, 3], (tch::Kind::Float, Device::Cpu)) * 3.0;
        let mu = tch::no_grad(|| algo.policy.target.forward(&next_obs));
        let a = smoothed_target_action(&algo.policy.target, &next_obs, 0.6, 0.3);
        let dev = f64::try_from((&a - &mu).abs().max()).unwrap();
        assert!(dev <= 0.3 + 1e-6 && dev > 0.1, "deviation {dev}");
        assert!(f64::try_from(a.abs().max()).unwrap() <= 1.0);
    }

    #[test]
    fn both_critics_learn_the_actor_follows_only_the_ddpg_critic() {
        let mut c = config(vec![8], vec![8]);
        c.q_network = Some(CriticShape::Concat {
            hidden: vec![16, 16],
            layer_norm: false,
        });
        let mut algo = DdpgDqnClipped::new(&c, 3, 2, Device::Cpu);
        let flat = |vs: &nn::VarStore| -> Vec<f32> {
            let mut named: Vec<_> = vs.variables().into_iter().collect();
            named.sort_by(|x, y| x.0.cmp(&y.0));
            let mut v = Vec::new();
            for (_, t) in named {
                v.extend(Vec::<f32>::try_from(t.flatten(0, -1)).unwrap());
            }
            v
        };
        let (critic0, q0, actor0) = (flat(&algo.critic_vs), flat(&algo.q_vs), algo.policy_flat());
        let out = algo.update(&random_batch(32, 3, 2));
        assert_ne!(flat(&algo.critic_vs), critic0);
        assert_ne!(flat(&algo.q_vs), q0);
        assert_ne!(algo.policy_flat(), actor0);
        assert_eq!(out.td_errors.as_ref().unwrap().len(), 32);
        for name in [
            "losses/qf1_loss",
            "losses/qf2_loss",
            "losses/qf1_values",
            "losses/qf2_values",
            "losses/actor_loss",
        ] {
            assert!(out.metric(name).unwrap().is_finite(), "{name}");
        }
        // The Q network has its own shape: [s, a] → 16 → 16 → 1.
        assert_eq!(concat(&algo.q).layer_sizes(), vec![5, 16, 16, 1]);

        // The actor's gradient comes from the DDPG critic alone. Two identical learners whose
        // Q_dqn targets are lifted by 1e6 (so the min always picks the DDPG target and y is the
        // same) but whose online Q networks differ must take the same actor step.
        let twin = |scramble: bool| {
            tch::manual_seed(7);
            let algo = DdpgDqnClipped::new(&c, 3, 2, Device::Cpu);
            tch::no_grad(|| {
                let last = concat(&algo.q_target).layers().last().unwrap();
                let _ = last.bs.as_ref().unwrap().shallow_clone().fill_(1e6);
                if scramble {
                    for (_, mut t) in algo.q_vs.variables() {
                        let _ = t.fill_(0.37);
                    }
                }
            });
            algo
        };
        let (mut a, mut b) = (twin(false), twin(true));
        let batch = random_batch(16, 3, 2);
        a.update(&batch);
        b.update(&batch);
        assert_ne!(flat(&a.q_vs), flat(&b.q_vs));
        assert_eq!(flat(&a.critic_vs), flat(&b.critic_vs));
        assert_eq!(a.policy_flat(), b.policy_flat());
    }

    #[test]
    fn the_hand_written_backward_steps_as_autograd_does() {
        let c = config(vec![16, 16], vec![16, 16]);
        assert_hand_written_backward_matches_autograd(
            DdpgDqnClipped::new(&c, 5, 2, Device::Cpu),
            DdpgDqnClipped::new(&c, 5, 2, Device::Cpu),
            5,
            2,
        );
    }

    #[test]
    fn the_q_network_stepped_on_a_second_thread_gives_the_same_nets_bit_for_bit() {
        let c = config(vec![16, 16], vec![16, 16]); // target_noise 0: no generator draws
        assert_parallel_critics_change_nothing(
            DdpgDqnClipped::new(&c, 5, 2, Device::Cpu),
            DdpgDqnClipped::new(&c, 5, 2, Device::Cpu),
            5,
            2,
        );
    }

    #[test]
    fn hard_copies_every_n_updates_move_all_three_targets() {
        let mut c = config(vec![8], vec![8]);
        c.hard_update_every = 3;
        let mut algo = DdpgDqnClipped::new(&c, 3, 2, Device::Cpu);
        let snapshot = |algo: &DdpgDqnClipped| {
            (
                export_flat(&algo.policy.target),
                export_flat(concat(&algo.critic_target)),
                export_flat(concat(&algo.q_target)),
            )
        };
        let mut previous = snapshot(&algo);
        let mut changed_on = Vec::new();
        for n in 1..=7u64 {
            algo.update(&random_batch(16, 3, 2));
            let now = snapshot(&algo);
            if now != previous {
                changed_on.push(n);
                assert_eq!(now.0, algo.policy_flat(), "actor copy is exact");
                assert_eq!(now.1, export_flat(concat(&algo.critic)), "critic copy");
                assert_eq!(now.2, export_flat(concat(&algo.q)), "Q network copy");
            }
            previous = now;
        }
        assert_eq!(changed_on, vec![3, 6]);
    }
}
