//! TD3 — Twin Delayed DDPG (Fujimoto, van Hoof & Meger 2018, "Addressing Function
//! Approximation Error in Actor-Critic Methods", arXiv:1802.09477), in the CleanRL style: one
//! file, read top to bottom.
//!
//! DDPG plus three fixes against Q overestimation:
//! * twin critics Q1, Q2 with targets Q1', Q2', and the clipped double-Q target
//!   y = r + γ^m·(1 − terminated)·min(Q1'(s', a'), Q2'(s', a'))  — truncated transitions
//!   bootstrap (Gymnasium: a time limit is not the end of the MDP); r and γ^m are the row's
//!   m-step return and `discount` (the reward and γ when `algorithm.n_step` = 1);
//! * target policy smoothing a' = clamp(μ'(s') + clamp(ε, −c, c), −1, 1), ε ~ N(0, σ²);
//! * delayed updates: the actor (loss −mean Q1(s, μ(s))) and all targets step once every
//!   `policy_delay` critic updates.
//!
//! Both critics regress to y with an IS-weighted MSE. Targets use Polyak τ on delayed updates,
//! or, when `hard_update_every` = N > 0, an exact copy on every update number divisible by N
//! (independent of the delay).

pub use shmrl_proto::config::Td3Config as Config;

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

pub struct Td3 {
    policy_delay: u64,
    target_noise: f64,
    target_noise_clip: f64,
    target_update: TargetUpdate,
    updates: u64,

    policy: ActorPolicy,
    critic1_vs: nn::VarStore,
    critic1: Critic,
    critic2_vs: nn::VarStore,
    critic2: Critic,
    critic1_target_vs: nn::VarStore,
    critic1_target: Critic,
    critic2_target_vs: nn::VarStore,
    critic2_target: Critic,

    // One Adam per critic: Adam is per-element, so this equals CleanRL's single optimiser over
    // both critics' parameters.
    critic1_opt: Adam,
    critic2_opt: Adam,
    /// When `learner.parallel_critics`: the kept thread critic 2 steps on while critic 1 and
    /// the actor step on the learner's (and target critic 2's forward, beside target critic 1's).
    side: Option<SideThread>,
}

impl Td3 {
    /// Builds the six nets (targets start as exact copies) and the Adam optimisers.
    /// Seed libtorch first (see [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, obs_dim: usize, action_dim: usize, device: Device) -> Td3 {
        assert!(config.policy_delay >= 1, "policy_delay must be ≥ 1");
        let policy = ActorPolicy::new(obs_dim, action_dim, &config.shared(), device);
        let (critic1_vs, critic1, critic1_target_vs, critic1_target) =
            critic_pair(obs_dim, action_dim, &config.critic, device);
        let (critic2_vs, critic2, critic2_target_vs, critic2_target) =
            critic_pair(obs_dim, action_dim, &config.critic, device);

        let critic1_opt = Adam::new(&critic1_vs, config.critic_lr, "critic1");
        let critic2_opt = Adam::new(&critic2_vs, config.critic_lr, "critic2");

        Td3 {
            policy_delay: config.policy_delay,
            target_noise: config.target_noise,
            target_noise_clip: config.target_noise_clip,
            target_update: TargetUpdate::new(config.tau, config.hard_update_every),
            updates: 0,
            policy,
            critic1_vs,
            critic1,
            critic2_vs,
            critic2,
            critic1_target_vs,
            critic1_target,
            critic2_target_vs,
            critic2_target,
            critic1_opt,
            critic2_opt,
            side: None,
        }
    }

    /// Smoothed target action a' = clamp(μ'(s') + clamp(N(0, σ²), ±c), −1, 1), without grad.
    /// With σ = 0 it is exactly μ'(s') (no random numbers drawn).
    pub fn target_action(&self, next_obs: &Tensor) -> Tensor {
        smoothed_target_action(
            &self.policy.target,
            next_obs,
            self.target_noise,
            self.target_noise_clip,
        )
    }

    /// y = r + γ^m·(1 − terminated)·min(Q1', Q2')(s', a'), `[B]`, without grad. `truncated` is
    /// ignored on purpose: a time-limit cut still bootstraps.
    pub fn td_target(&mut self, batch: &Batch) -> Tensor {
        let next_actions = self.target_action(&batch.next_obs);
        clipped_double_q_target(
            self.side.as_ref(),
            (&self.critic1_target, &mut self.critic2_target),
            batch,
            &next_actions,
        )
    }

    fn update_targets(&mut self, n: u64, delayed_step: bool) {
        let pairs = [
            (&mut self.policy.target_vs, &self.policy.vs),
            (&mut self.critic1_target_vs, &self.critic1_vs),
            (&mut self.critic2_target_vs, &self.critic2_vs),
        ];
        match self.target_update {
            TargetUpdate::Polyak(tau) if delayed_step => {
                for (target, online) in pairs {
                    polyak_update(target, online, tau);
                }
            }
            TargetUpdate::HardEvery(every) if n.is_multiple_of(every) => {
                for (target, online) in pairs {
                    hard_update(target, online);
                }
            }
            _ => {}
        }
    }
}

impl Algorithm for Td3 {
    fn name(&self) -> &'static str {
        "td3"
    }

    fn update(&mut self, batch: &Batch) -> UpdateOut {
        self.updates += 1;
        let n = self.updates;

        // 1. Compute targets: smoothed target action, clipped double-Q (no grad; the two target
        //    critics side by side with `learner.parallel_critics`).
        let y = self.td_target(batch);

        // 2. Update both critics towards the same y (weighted MSE each). Their graphs share
        //    nothing, so one step each equals one backward of the losses' sum.
        // 3. Delayed actor update: maximise Q1(s, μ(s)) every `policy_delay` updates, with Q1
        //    frozen so that no (unused) critic gradients are computed. It reads critic 1 only,
        //    so it follows critic 1's step while critic 2 steps — at once with
        //    `learner.parallel_critics`.
        let delayed_step = n.is_multiple_of(self.policy_delay);
        let (inputs1, inputs2) = (CriticInputs::of(batch, &y), CriticInputs::of(batch, &y));
        // `&mut`: a handle that moves to another thread must be `Send`; sharing one would need
        // `Sync`, which a libtorch tensor is not
        let (critic2, opt2) = (&mut self.critic2, &mut self.critic2_opt);
        let ((q1, qf1_loss, actor_loss), (q2, qf2_loss)) = side_by_side(
            self.side.as_ref(),
            || {
                let (q1, loss) = regress(&self.critic1, &mut self.critic1_opt, &inputs1);
                let actor_loss = delayed_step.then(|| {
                    self.policy
                        .improve(&batch.obs, &self.critic1, &mut self.critic1_vs)
                });
                (q1, loss, actor_loss)
            },
            move || regress(critic2, opt2, &inputs2),
        );
        let td1 = &q1 - &y;

        // 4. Update the targets (Polyak on delayed steps, or hard copies every N updates).
        self.update_targets(n, delayed_step);

        // 5. Metrics.
        let (q1_mean, q2_mean, td_errors) = tch::no_grad(|| {
            let td_abs = td1.abs();
            (
                scalar(&q1.mean(None)),
                scalar(&q2.mean(None)),
                Vec::<f32>::try_from(&td_abs).expect("td errors"),
            )
        });
        let (l1, l2) = (scalar(&qf1_loss), scalar(&qf2_loss));
        let mut metrics = vec![
            ("losses/qf1_loss", l1),
            ("losses/qf2_loss", l2),
            ("losses/qf_loss", (l1 + l2) / 2.0),
            ("losses/qf1_values", q1_mean),
            ("losses/qf2_values", q2_mean),
        ];
        if let Some(loss) = actor_loss {
            metrics.push(("losses/actor_loss", scalar(&loss)));
        }
        UpdateOut {
            metrics,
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
            ("critic1", &self.critic1_vs),
            ("critic2", &self.critic2_vs),
            ("critic1_target", &self.critic1_target_vs),
            ("critic2_target", &self.critic2_target_vs),
        ]);
        stores
    }

    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut stores = self.policy.var_stores_mut();
        stores.extend([
            ("critic1", &mut self.critic1_vs),
            ("critic2", &mut self.critic2_vs),
            ("critic1_target", &mut self.critic1_target_vs),
            ("critic2_target", &mut self.critic2_target_vs),
        ]);
        stores
    }

    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        vec![
            self.policy.optimizer(),
            ("critic1", &self.critic1_opt),
            ("critic2", &self.critic2_opt),
        ]
    }

    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![
            self.policy.optimizer_mut(),
            ("critic1", &mut self.critic1_opt),
            ("critic2", &mut self.critic2_opt),
        ]
    }

    fn scale_learning_rates(&mut self, factor: f64) {
        self.policy.scale_lr(factor);
        self.critic1_opt.scale_lr(factor);
        self.critic2_opt.scale_lr(factor);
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
            policy_delay: 2,
            target_noise: 0.0,
            target_noise_clip: 0.5,
        }
    }

    fn concat(c: &Critic) -> &Mlp {
        match c {
            Critic::Concat(m) => m,
            _ => panic!("concat critic"),
        }
    }

    /// Mean |pre-tanh action| after `n` updates of an actor whose head starts saturated.
    fn saturation_after(l2: f64, n: usize) -> f64 {
        tch::manual_seed(4);
        let mut c = config(vec![8], vec![8]);
        c.actor_preactivation_l2 = l2;
        c.policy_delay = 1;
        c.actor_lr = 1e-2;
        let mut td3 = Td3::new(&c, 2, 1, Device::Cpu);
        set_layer(&td3.policy.net, 1, &[0.0; 8], &[6.0]); // tanh(6) ≈ 1: full action everywhere
        let batch = random_batch(64, 2, 1);
        for _ in 0..n {
            td3.update(&batch);
        }
        tch::no_grad(|| {
            td3.policy
                .net
                .forward_pre_activation(&batch.obs)
                .abs()
                .mean(None)
                .double_value(&[])
        })
    }

    #[test]
    fn preactivation_penalty_pulls_a_saturated_head_back() {
        // At pre-tanh 6 the critic's gradient reaches the head through tanh' ≈ 2e-5; the
        // penalty's 2·λ·6 dominates and pulls the head back towards the unsaturated range.
        let untouched = saturation_after(0.1, 0);
        let penalised = saturation_after(0.1, 200);
        assert!((untouched - 6.0).abs() < 1e-6, "{untouched}");
        assert!(penalised < 4.5, "{penalised}");
    }

    #[test]
    fn td_target_by_hand_uses_clipped_double_q_target() {
        let mut td3 = Td3::new(&config(vec![2], vec![2]), 2, 1, Device::Cpu);
        let (aw0, ab0, aw1, ab1) = ([0.5, -1.0, 1.5, 0.25], [0.1, -0.2], [0.8, -0.6], 0.05);
        let c1 = (
            [1.0, -0.5, 2.0, -1.5, 0.75, 0.5],
            [0.2, 0.3],
            [1.25, -0.4],
            0.1,
        );
        let c2 = (
            [-0.5, 1.0, 0.5, 1.0, -0.25, 1.5],
            [0.0, 0.4],
            [0.9, 0.7],
            -0.2,
        );
        set_layer(&td3.policy.target, 0, &aw0, &ab0);
        set_layer(&td3.policy.target, 1, &aw1, &[ab1]);
        for (net, (w0, b0, w1, b1)) in [(&td3.critic1_target, c1), (&td3.critic2_target, c2)] {
            set_layer(concat(net), 0, &w0, &b0);
            set_layer(concat(net), 1, &w1, &[b1]);
        }

        // Rows: terminated; truncated (must bootstrap); neither.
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
        let y = Vec::<f32>::try_from(&td3.td_target(&b)).unwrap();
        let mut min_was_q2 = false;
        for i in 0..3 {
            let a = tiny_net(&next[i], &aw0, &ab0, &aw1, ab1).tanh();
            let x = [next[i][0], next[i][1], a];
            let q1 = tiny_net(&x, &c1.0, &c1.1, &c1.2, c1.3);
            let q2 = tiny_net(&x, &c2.0, &c2.1, &c2.2, c2.3);
            min_was_q2 |= i > 0 && q2 < q1;
            let expected = rewards[i] + 0.9 * (1.0 - terminated[i]) * q1.min(q2);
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
        assert!(
            min_was_q2,
            "the hand values should exercise the min (Q2 < Q1 on some row)"
        );
        assert_eq!(y[0], 1.5, "terminated row: y = r exactly");
    }

    #[test]
    fn target_smoothing_stays_within_clip_and_bounds() {
        let mut c = config(vec![16], vec![16]);
        c.target_noise = 0.6;
        c.target_noise_clip = 0.3;
        c.actor_output_init = 2.0; // large outputs so that the [−1, 1] clamp matters
        let td3 = Td3::new(&c, 3, 4, Device::Cpu);
        let next_obs = Tensor::randn([512, 3], (tch::Kind::Float, Device::Cpu)) * 3.0;
        let mu = tch::no_grad(|| td3.policy.target.forward(&next_obs));
        let a = td3.target_action(&next_obs);
        let dev = f64::try_from((&a - &mu).abs().max()).unwrap();
        assert!(dev <= 0.3 + 1e-6, "deviation {dev} beyond clip");
        assert!(dev > 0.1, "noise is applied ({dev})");
        assert!(f64::try_from(a.abs().max()).unwrap() <= 1.0);
        assert!(
            f64::try_from(mu.abs().max()).unwrap() > 0.9,
            "test exercises the bound"
        );
        // Without noise the target action is μ'(s') exactly.
        let td3 = Td3::new(&config(vec![16], vec![16]), 3, 4, Device::Cpu);
        let mu = tch::no_grad(|| td3.policy.target.forward(&next_obs));
        assert!(td3.target_action(&next_obs).equal(&mu));
    }

    #[test]
    fn actor_and_targets_wait_for_policy_delay() {
        let mut td3 = Td3::new(&config(vec![8], vec![8]), 3, 2, Device::Cpu);
        let actor0 = td3.policy_flat();
        let target0 = export_flat(&td3.policy.target);
        let critic0 =
            Vec::<f32>::try_from(&td3.critic1_vs.variables()["l0.weight"].reshape([-1])).unwrap();

        let out1 = td3.update(&random_batch(16, 3, 2));
        assert_eq!(td3.policy_flat(), actor0, "actor unchanged after update 1");
        assert_eq!(
            export_flat(&td3.policy.target),
            target0,
            "targets unchanged after update 1"
        );
        let critic1 =
            Vec::<f32>::try_from(&td3.critic1_vs.variables()["l0.weight"].reshape([-1])).unwrap();
        assert_ne!(critic1, critic0, "critics step every update");
        assert!(out1.metric("losses/actor_loss").is_none());
        assert!(out1.metric("losses/qf2_loss").is_some());

        let out2 = td3.update(&random_batch(16, 3, 2));
        assert_ne!(td3.policy_flat(), actor0, "actor changed after update 2");
        assert_ne!(
            export_flat(&td3.policy.target),
            target0,
            "targets moved on update 2"
        );
        assert!(out2.metric("losses/actor_loss").unwrap().is_finite());
        assert_eq!(out2.td_errors.unwrap().len(), 16);
    }

    #[test]
    fn the_averaged_actor_follows_each_actor_step_by_tau_and_is_what_evaluation_reads() {
        let mut c = config(vec![8], vec![8]);
        c.actor_average_tau = 0.25;
        let mut td3 = Td3::new(&c, 3, 2, Device::Cpu);
        let start = td3.policy_flat();
        assert_eq!(td3.evaluated_policy_flat(), start, "μ̄ starts as μ");
        assert_eq!(td3.policy_prefix(), "actor_average");
        assert_eq!(td3.var_stores().len(), 7);

        td3.update(&random_batch(16, 3, 2));
        assert_eq!(
            td3.evaluated_policy_flat(),
            start,
            "no actor step, no average step"
        );
        td3.update(&random_batch(16, 3, 2));
        let stepped = td3.policy_flat();
        assert_ne!(stepped, start);
        let expected: Vec<f32> = start
            .iter()
            .zip(&stepped)
            .map(|(a, b)| 0.75 * a + 0.25 * b)
            .collect();
        let averaged = td3.evaluated_policy_flat();
        let worst = averaged
            .iter()
            .zip(&expected)
            .map(|(a, e)| (a - e).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-6, "μ̄ = 0.75·μ0 + 0.25·μ1 within {worst}");
        assert_eq!(td3.policy_flat(), stepped, "the actors still get μ");

        let off = Td3::new(&config(vec![8], vec![8]), 3, 2, Device::Cpu);
        assert_eq!(off.policy_prefix(), "actor");
        assert_eq!(off.var_stores().len(), 6);
    }

    #[test]
    fn learning_rates_scaled_to_zero_freeze_every_net_and_back_to_one_move_them() {
        let mut td3 = Td3::new(&config(vec![8], vec![8]), 3, 2, Device::Cpu);
        let critic = |t: &Td3| {
            Vec::<f32>::try_from(&t.critic2_vs.variables()["l0.weight"].reshape([-1])).unwrap()
        };
        let (actor0, critic0) = (td3.policy_flat(), critic(&td3));
        td3.scale_learning_rates(0.0);
        for _ in 0..4 {
            td3.update(&random_batch(16, 3, 2));
        }
        assert_eq!(td3.policy_flat(), actor0, "lr 0: the actor stays");
        assert_eq!(critic(&td3), critic0, "lr 0: the critics stay");
        td3.scale_learning_rates(1.0);
        td3.update(&random_batch(16, 3, 2));
        td3.update(&random_batch(16, 3, 2));
        assert_ne!(td3.policy_flat(), actor0);
        assert_ne!(critic(&td3), critic0);
    }

    #[test]
    fn critics_stepped_on_two_threads_give_the_same_nets_bit_for_bit() {
        let c = Config {
            policy_delay: 2,
            target_noise: 0.0,
            ..config(vec![16, 16], vec![16, 16])
        };
        assert_parallel_critics_change_nothing(
            Td3::new(&c, 5, 2, Device::Cpu),
            Td3::new(&c, 5, 2, Device::Cpu),
            5,
            2,
        );
    }

    #[test]
    fn the_hand_written_backward_steps_as_autograd_does() {
        let c = Config {
            policy_delay: 2,
            actor_preactivation_l2: 0.01,
            actor_average_tau: 0.01,
            ..config(vec![16, 16], vec![16, 16])
        };
        assert_hand_written_backward_matches_autograd(
            Td3::new(&c, 5, 2, Device::Cpu),
            Td3::new(&c, 5, 2, Device::Cpu),
            5,
            2,
        );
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
            policy_delay: 1,
            target_noise: 0.2,
            ..config(vec![], vec![])
        };
        let mut td3 = Td3::new(&c, 12, 4, Device::Cpu);
        let out = td3.update(&random_batch(8, 12, 4));
        assert!(out.metric("losses/actor_loss").unwrap().is_finite());
        assert_eq!(td3.var_stores().len(), 6);
    }
}
