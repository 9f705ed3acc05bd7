//! The DQN family in one update, in the CleanRL style: read top to bottom.
//!
//! - DQN (Mnih et al. 2015, Nature 518): the target net values its own best next action,
//!   `V(s') = max_a Q'(s', a)` ([`Target::Max`]).
//! - Double DQN (van Hasselt, Guez & Silver 2016, AAAI): max over one noisy estimate biases it
//!   upwards, so the online net picks and the target net values,
//!   `V(s') = Q'(s', argmax_a Q(s', a))` ([`Target::Double`]).
//! - Dueling DQN (Wang et al. 2016, ICML): the network changes, not the update — after the
//!   torso a value head V(s) and an advantage head A(s, a) give Q = V + A − mean_a A (see
//!   [`super::q_learning::dueling_aggregate`]); as in the paper its target is Double DQN's.
//! - Munchausen DQN (Vieillard, Pietquin & Geist 2020, NeurIPS): the target net's softmax
//!   policy π = softmax(Q'/τ) values s' softly, `V(s') = Σ_a' π(a'|s')·(Q'(s', a') − τ·log
//!   π(a'|s'))`, and the reward gains `α·clip(τ·log π(a|s), l₀, 0)` for the action taken
//!   ([`Target::Munchausen`]). The bonus penalises actions the current policy already finds
//!   unlikely, which widens the gap between the best action and the rest — the gap that noise in
//!   Q must cross before the greedy choice flips. With n-step rows the bonus is the first step's.
//! - QR-DQN (Dabney, Rowland, Bellemare & Munos 2018, AAAI): the network gives N return
//!   quantiles θ_i(s, a) per action at the midpoints τ_i = (2i + 1)/2N, and Q is their mean. The
//!   target net's greedy action a* = argmax_a Q'(s', a) gives N target samples
//!   T_j = r + γ^m·(1 − terminated)·θ'_j(s', a*), and the loss is the quantile Huber loss
//!   Σ_i mean_j |τ_i − 1{u_ij < 0}|·L_κ(u_ij)/κ with u_ij = T_j − θ_i(s, a) ([`Target::Quantiles`],
//!   κ = `huber_delta`). Learning the whole return distribution, not its mean alone, is what
//!   Rainbow's ablation found among its most useful parts.
//!
//! One update:
//! 1. target  y = r (+ Munchausen's bonus) + γ^m·(1 − terminated)·V(s') — truncated
//!    transitions bootstrap (Gymnasium: a time limit is not the end of the MDP); r and γ^m are
//!    the row's m-step return and `discount` (the reward and γ when `algorithm.n_step` = 1);
//! 2. loss    mean(w·ℓ(Q(s, a) − y)), ℓ = squared error or Huber (QR-DQN: its quantile Huber
//!    loss against the N samples), w = IS weights (1 for uniform replay); one Adam step with
//!    the gradient's global norm clipped;
//! 3. target  an exact copy every `target_update_every` updates, or Polyak τ after each.
//!
//! With demonstrations (`algorithm.demonstrations`; DQfD, Hester et al. 2018, AAAI) the batch
//! ends with a teacher's rows, which take the same TD loss, and step 2's loss gains
//! λ·mean over them of max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), with l = `demo_margin` for
//! a ≠ a_E and 0 for the demonstrated a_E ([`DemoLoss`]): the demonstrated action must beat the
//! others by the margin, which TD alone cannot ask of actions the teacher never took.
//!
//! The actors act ε-greedily on the broadcast Q-network; evaluation is greedy. The config
//! names stay what users write: `dqn` (max, plain head), `double-dqn` (double, plain),
//! `dueling-dqn` (double, dueling head), `munchausen-dqn` (Munchausen, plain head) and `qr-dqn`
//! (quantiles, plain head).

pub use shmrl_proto::config::QLearningConfig as Config;

use super::q_learning::{
    double_next_value, elementwise_loss, max_next_value, td_target, QNets, QNetwork,
};
use super::{Algorithm, UpdateOut};
use crate::batch::Batch;
use crate::nets::Adam;
use shmrl_proto::config::QLoss;
use shmrl_proto::layout::{PolicyLayout, QNetworkLayout};
use tch::nn;
use tch::{Device, Kind, Tensor};

/// How the next state's value in the target is formed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    /// max_a Q'(s', a)
    Max,
    /// Q'(s', argmax_a Q(s', a))
    Double,
    /// Σ_a' π(a'|s')·(Q'(s', a') − τ·log π(a'|s')) with π = softmax(Q'/τ), plus the bonus
    /// α·clip(τ·log π(a|s), l₀, 0) on the reward.
    Munchausen(Munchausen),
    /// The target net's quantiles θ'_j(s', a*) of a* = argmax_a Q'(s', a), regressed with the
    /// quantile Huber loss of threshold κ.
    Quantiles { kappa: f64 },
}

/// The settings of [`Target::Munchausen`]: `algorithm.entropy_temperature`,
/// `algorithm.munchausen_alpha` and `algorithm.munchausen_log_clip`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Munchausen {
    pub temperature: f64,
    pub alpha: f64,
    pub log_clip: f64,
}

impl Munchausen {
    pub fn of(config: &Config) -> Munchausen {
        Munchausen {
            temperature: config.entropy_temperature,
            alpha: config.munchausen_alpha,
            log_clip: config.munchausen_log_clip,
        }
    }

    /// y = r + α·clip(τ·log π(a|s), l₀, 0) + γ^m·(1 − terminated)·V_soft(s'), `[B]`, no grad.
    fn td_target(&self, target: &QNetwork, batch: &Batch) -> Tensor {
        tch::no_grad(|| {
            let tau = self.temperature;
            // τ·log softmax(q/τ) = q − τ·logsumexp(q/τ), stable for any τ.
            let tau_log_policy = |q: &Tensor| (q / tau).log_softmax(-1, Kind::Float) * tau;
            let taken = batch.actions.to_kind(Kind::Int64);
            let bonus = tau_log_policy(&target.forward_t(&batch.obs, false))
                .gather(-1, &taken, false)
                .squeeze_dim(-1)
                .clamp(self.log_clip, 0.0)
                * self.alpha;
            let next_q = target.forward_t(&batch.next_obs, false);
            let next_tau_log_policy = tau_log_policy(&next_q);
            let next_policy = (&next_tau_log_policy / tau).exp();
            let soft_next_value = (next_policy * (next_q - next_tau_log_policy)).sum_dim_intlist(
                -1,
                false,
                Kind::Float,
            );
            td_target(batch, &soft_next_value) + bonus
        })
    }
}

/// DQfD's large-margin loss on the batch's demonstration rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DemoLoss {
    pub margin: f64,
    pub weight: f64,
}

impl DemoLoss {
    /// mean over the demonstration rows of max_a [Q(s, a) + l(a_E, a)] − Q(s, a_E), with grad.
    pub fn loss(&self, q: &Tensor, demonstrated: &Tensor) -> Tensor {
        let a_e = demonstrated.to_kind(Kind::Int64);
        let others = q.ones_like().scatter_value(-1, &a_e, 0.0);
        let best = (q + others * self.margin).amax(-1, false);
        (best - q.gather(-1, &a_e, false).squeeze_dim(-1)).mean(None)
    }
}

pub struct Dqn {
    nets: QNets,
    target: Target,
    demo: DemoLoss,
    updates: u64,
}

impl Dqn {
    /// Builds Q and Q' (an exact copy) from `layout` (plain or dueling head) and the Adam
    /// optimiser. Seed libtorch first (see [`super::build`]) for reproducible weights.
    pub fn new(config: &Config, layout: &QNetworkLayout, target: Target, device: Device) -> Dqn {
        Dqn {
            nets: QNets::new(config, layout, device),
            target,
            demo: DemoLoss {
                margin: config.demo_margin,
                weight: config.demo_loss_weight,
            },
            updates: 0,
        }
    }

    /// y = r + γ^m·(1 − terminated)·V(s'), `[B]`, without grad (QR-DQN: the mean of its target
    /// samples, which its update does not read).
    pub fn td_target(&self, batch: &Batch) -> Tensor {
        let next_value = match self.target {
            Target::Max => max_next_value(&self.nets.target, &batch.next_obs),
            Target::Double => {
                double_next_value(&self.nets.online, &self.nets.target, &batch.next_obs)
            }
            Target::Munchausen(m) => return m.td_target(&self.nets.target, batch),
            Target::Quantiles { .. } => max_next_value(&self.nets.target, &batch.next_obs),
        };
        tch::no_grad(|| td_target(batch, &next_value))
    }

    /// QR-DQN's IS-weighted quantile Huber loss, the taken actions' Q (the mean quantile, with
    /// grad) and the TD errors Q(s, a) − mean_j T_j.
    pub fn quantile_loss(&self, batch: &Batch, kappa: f64) -> (Tensor, Tensor, Tensor) {
        let n = self.nets.online.layout().quantiles as i64;
        let of_taken =
            |actions: &Tensor| -> Tensor { actions.unsqueeze(-1).expand([-1, 1, n], false) };
        // T_j = r + γ^m·(1 − terminated)·θ'_j(s', a*), `[B, N]`.
        let samples = tch::no_grad(|| {
            let next = self.nets.target.forward_quantiles(&batch.next_obs, false);
            let best = next.mean_dim(-1, false, Kind::Float).argmax(-1, true);
            let next_theta = next.gather(1, &of_taken(&best), false).squeeze_dim(1);
            let not_done: Tensor = 1.0 - &batch.terminated;
            let bootstrap = (not_done * &batch.discount).unsqueeze(-1);
            next_theta * bootstrap + batch.rewards.unsqueeze(-1)
        });
        let taken = batch.actions.to_kind(Kind::Int64);
        let theta = self
            .nets
            .online
            .forward_quantiles(&batch.obs, true)
            .gather(1, &of_taken(&taken), false)
            .squeeze_dim(1); // [B, N]
        let u = samples.unsqueeze(1) - theta.unsqueeze(2); // u_ij, [B, N_i, N_j]
        let midpoints =
            (Tensor::arange(n, (Kind::Float, batch.obs.device())) * 2.0 + 1.0) / (2 * n) as f64;
        let asymmetry = (midpoints.view([1, n, 1]) - u.lt(0.0).to_kind(Kind::Float)).abs();
        let per_row = (asymmetry * elementwise_loss(&u, QLoss::Huber, kappa) / kappa)
            .mean_dim(-1, false, Kind::Float)
            .sum_dim_intlist(-1, false, Kind::Float);
        let loss = (per_row * &batch.weights).mean(None);
        let q = theta.mean_dim(-1, false, Kind::Float);
        let td = tch::no_grad(|| &q - samples.mean_dim(-1, false, Kind::Float));
        (loss, q, td)
    }

    /// Q(s, ·) of the online net (batch norm with running statistics), without grad.
    pub fn q_values(&self, obs: &Tensor) -> Tensor {
        self.nets.q_values(obs)
    }
}

impl Algorithm for Dqn {
    fn name(&self) -> &'static str {
        match (self.target, self.nets.online.layout().dueling) {
            (Target::Max, false) => "dqn",
            (Target::Double, false) => "double-dqn",
            (Target::Double, true) => "dueling-dqn",
            (Target::Max, true) => "dqn (dueling head)",
            (Target::Munchausen(_), false) => "munchausen-dqn",
            (Target::Munchausen(_), true) => "munchausen-dqn (dueling head)",
            (Target::Quantiles { .. }, _) => "qr-dqn",
        }
    }

    fn update(&mut self, batch: &Batch) -> UpdateOut {
        self.updates += 1;

        // 1. Compute targets (no grad); 2. regress Q(s, a) of the stored actions towards them
        //    (QR-DQN: its quantiles towards the target samples); one clipped Adam step.
        let (loss, q, td) = match self.target {
            Target::Quantiles { kappa } => self.quantile_loss(batch, kappa),
            _ => {
                let y = self.td_target(batch);
                let q = self.nets.taken_q(batch);
                let (loss, td) = self.nets.td_loss(&q, &y, &batch.weights);
                (loss, q, td)
            }
        };
        let demo_loss = (batch.demonstrations > 0).then(|| {
            let (k, from) = (batch.demonstrations as i64, batch.replay_rows() as i64);
            let q_demo = self
                .nets
                .online
                .forward_t(&batch.obs.narrow(0, from, k), true);
            self.demo.loss(&q_demo, &batch.actions.narrow(0, from, k))
        });
        let total = match &demo_loss {
            Some(margin) => &loss + margin * self.demo.weight,
            None => loss.shallow_clone(),
        };
        let grad_norm = self.nets.step(&total);

        // 3. Update the target net (hard sync every N updates, or Polyak), and the averaged
        //    net evaluation judges when there is one.
        self.nets.update_target(self.updates);
        self.nets.update_average();

        // 4. Metrics and |TD| per replay row for prioritized replay.
        let mut out = self.nets.report(&loss, &q, &td, grad_norm);
        if let Some(margin) = demo_loss {
            out.metrics
                .push(("losses/demo_margin_loss", margin.double_value(&[])));
            if let Some(td) = out.td_errors.as_mut() {
                td.truncate(batch.replay_rows());
            }
        }
        out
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

    fn evaluated_policy_flat(&self) -> Vec<f32> {
        self.nets.evaluated_policy_flat()
    }

    fn policy_layer_sizes(&self) -> Vec<usize> {
        self.nets.layer_sizes()
    }

    fn policy_layout(&self) -> PolicyLayout {
        PolicyLayout::QNetwork(self.nets.online.layout().clone())
    }

    fn policy_prefix(&self) -> &'static str {
        self.nets.policy_prefix()
    }

    fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        self.nets.var_stores()
    }

    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        self.nets.var_stores_mut()
    }

    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        self.nets.optimizers()
    }

    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        self.nets.optimizers_mut()
    }

    fn scale_learning_rates(&mut self, factor: f64) {
        self.nets.scale_lr(factor);
    }

    fn set_updates(&mut self, n: u64) {
        self.updates = n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::test_util::{bandit_batch, batch, q_config, set_var};
    use tch::Kind;

    fn linear(obs_dim: usize, actions: usize) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim,
            conv: None,
            attention: None,
            hidden: vec![],
            dueling: false,
            actions,
            quantiles: 1,
        }
    }

    #[test]
    fn td_target_by_hand_is_the_target_nets_max() {
        let dqn = Dqn::new(
            &q_config("name = \"dqn\"\ngamma = 0.9"),
            &linear(2, 3),
            Target::Max,
            Device::Cpu,
        );
        // Q'(s') = W·s' + b with W = [[1, 0], [0, 1], [1, 1]], b = [0, 0.5, −1]; the online
        // net is zero and must not matter.
        set_var(
            &dqn.nets.target_vs,
            "out.weight",
            &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
        );
        set_var(&dqn.nets.target_vs, "out.bias", &[0.0, 0.5, -1.0]);
        set_var(&dqn.nets.online_vs, "out.weight", &[0.0; 6]);
        set_var(&dqn.nets.online_vs, "out.bias", &[0.0, 0.0, 9.0]);
        // Rows: terminated; truncated (must bootstrap); neither.
        let b = batch(
            &[
                (&[0.0, 0.0], &[0.0], 1.5, &[1.0, 2.0], 1.0, 0.0),
                (&[0.0, 0.0], &[1.0], -0.5, &[3.0, -1.0], 0.0, 1.0),
                (&[0.0, 0.0], &[2.0], 2.0, &[-2.0, 1.5], 0.0, 0.0),
            ],
            0.9,
        );
        // Q'(s'): [1, 2.5, 2]; [3, −0.5, 1] → max 3; [−2, 2, −1.5] → max 2.
        let y = Vec::<f32>::try_from(&dqn.td_target(&b)).unwrap();
        let expected = [1.5, -0.5 + 0.9 * 3.0, 2.0 + 0.9 * 2.0];
        for (got, want) in y.iter().zip(expected) {
            assert!((got - want).abs() < 1e-6, "{y:?} vs {expected:?}");
        }
    }

    #[test]
    fn update_reports_loss_q_values_and_td_errors() {
        let layout = QNetworkLayout {
            hidden: vec![8],
            ..linear(3, 4)
        };
        let mut dqn = Dqn::new(
            &q_config("name = \"dqn\""),
            &layout,
            Target::Max,
            Device::Cpu,
        );
        let b = batch(
            &[
                (&[0.1, 0.2, 0.3], &[3.0], 1.0, &[0.0, 0.1, 0.2], 0.0, 0.0),
                (&[-0.1, 0.5, 0.0], &[0.0], -1.0, &[0.3, 0.1, 0.2], 1.0, 0.0),
            ],
            0.99,
        );
        let q_before = dqn.q_values(&b.obs);
        let y = dqn.td_target(&b);
        let taken = [
            q_before.double_value(&[0, 3]),
            q_before.double_value(&[1, 0]),
        ];
        let out = dqn.update(&b);
        let td = out.td_errors.as_ref().unwrap();
        for i in 0..2 {
            let want = (taken[i] - y.double_value(&[i as i64])).abs();
            assert!(
                (td[i] as f64 - want).abs() < 1e-5,
                "row {i}: {} vs {want}",
                td[i]
            );
        }
        for name in ["losses/td_loss", "losses/q_values", "losses/grad_norm"] {
            assert!(out.metric(name).unwrap().is_finite(), "{name}");
        }
        assert_eq!(dqn.updates(), 1);
        assert_eq!(dqn.act(&b.obs).size(), [2, 1]);
        assert_eq!(dqn.policy_layer_sizes(), [3, 8, 4]);
    }

    #[test]
    fn the_evaluated_net_is_the_polyak_average_of_the_online_net() {
        let layout = QNetworkLayout {
            hidden: vec![4],
            ..linear(3, 2)
        };
        let b = batch(
            &[
                (&[0.1, 0.2, 0.3], &[1.0], 1.0, &[0.0, 0.1, 0.2], 0.0, 0.0),
                (&[-0.1, 0.5, 0.0], &[0.0], -1.0, &[0.3, 0.1, 0.2], 1.0, 0.0),
            ],
            0.99,
        );
        let plain = Dqn::new(
            &q_config("name = \"dqn\""),
            &layout,
            Target::Max,
            Device::Cpu,
        );
        assert_eq!(plain.policy_prefix(), "q");
        assert_eq!(plain.var_stores().len(), 2);

        let c = q_config("name = \"dqn\"\nq_average_tau = 0.25");
        let mut dqn = Dqn::new(&c, &layout, Target::Max, Device::Cpu);
        assert_eq!(dqn.policy_prefix(), "q_average");
        let names: Vec<&str> = dqn.var_stores().iter().map(|(n, _)| *n).collect();
        assert_eq!(names, ["q", "q_target", "q_average"]);
        let mut average = dqn.evaluated_policy_flat();
        assert_eq!(average, dqn.policy_flat(), "Q̄ starts as a copy of Q");
        for _ in 0..3 {
            dqn.update(&b);
            let online = dqn.policy_flat();
            for (a, q) in average.iter_mut().zip(&online) {
                *a = 0.75 * *a + 0.25 * q;
            }
            let got = dqn.evaluated_policy_flat();
            assert_ne!(got, online, "Q̄ lags the online net");
            for (g, want) in got.iter().zip(&average) {
                assert!((g - want).abs() < 1e-6, "{g} vs {want}");
            }
        }
    }

    #[test]
    fn learns_a_contextual_bandit() {
        // obs x ~ U(−1, 1); action 1 pays 1 when x > 0, action 0 pays 1 when x ≤ 0; every
        // transition terminates, so Q(s, a) regresses to the expected reward (plus Munchausen's
        // bonus, which is ≈ 0 for the greedy action and negative for the other).
        let mut c = q_config("name = \"dqn\"\nhidden = [32]\ntarget_update_every = 10");
        c.lr = 1e-2;
        let munchausen = Target::Munchausen(Munchausen::of(&c));
        let quantiles = Target::Quantiles { kappa: 1.0 };
        for target in [Target::Max, munchausen, quantiles] {
            tch::manual_seed(0);
            let layout = QNetworkLayout {
                quantiles: if target == quantiles { 8 } else { 1 },
                ..linear(1, 2)
            };
            let mut dqn = Dqn::new(&c, &layout, target, Device::Cpu);
            let opts = (Kind::Float, Device::Cpu);
            for _ in 0..400 {
                let obs = Tensor::rand([64, 1], opts) * 2.0 - 1.0;
                let actions = Tensor::randint(2, [64, 1], opts);
                let right = obs.gt(0.0).to_kind(Kind::Float);
                let rewards = (&actions - right).abs().neg().squeeze_dim(-1) + 1.0;
                dqn.update(&bandit_batch(obs, actions, rewards));
            }
            let probe = Tensor::from_slice(&[-0.8f32, -0.3, 0.3, 0.8]).view([4, 1]);
            let greedy = Vec::<f32>::try_from(dqn.act(&probe).view([-1])).unwrap();
            assert_eq!(greedy, [0.0, 0.0, 1.0, 1.0], "{target:?}");
        }
    }

    #[test]
    fn demo_margin_loss_by_hand() {
        let demo = DemoLoss {
            margin: 0.8,
            weight: 1.0,
        };
        let q = Tensor::from_slice(&[1.0f32, 2.0, 0.5, 0.0, -1.0, 3.0]).view([2, 3]);
        let demonstrated = Tensor::from_slice(&[0.0f32, 2.0]).view([2, 1]);
        // Row 0: max(1.0, 2.0 + 0.8, 0.5 + 0.8) − 1.0 = 1.8; row 1: max(0.8, −0.2, 3.0) − 3.0 = 0.
        let loss = demo.loss(&q, &demonstrated).double_value(&[]);
        assert!((loss - 0.9).abs() < 1e-6, "{loss}");
    }

    #[test]
    fn demonstrations_make_the_demonstrated_action_greedy_and_send_no_priorities() {
        // Every action pays 0 and terminates, so TD alone leaves the two actions tied; the
        // demonstrations always take action 1, and the margin must make it the greedy one.
        let mut c = q_config("name = \"double-dqn\"\nhidden = [16]");
        c.lr = 1e-2;
        tch::manual_seed(0);
        let mut dqn = Dqn::new(&c, &linear(1, 2), Target::Double, Device::Cpu);
        let opts = (Kind::Float, Device::Cpu);
        let mut out = None;
        for _ in 0..200 {
            let obs = Tensor::rand([32, 1], opts) * 2.0 - 1.0;
            let actions = Tensor::randint(2, [32, 1], opts);
            let replay = bandit_batch(obs, actions, Tensor::zeros([32], opts));
            let demo_obs = Tensor::rand([8, 1], opts) * 2.0 - 1.0;
            let demos = bandit_batch(
                demo_obs,
                Tensor::ones([8, 1], opts),
                Tensor::zeros([8], opts),
            );
            out = Some(dqn.update(&replay.with_demonstrations(demos)));
        }
        let out = out.unwrap();
        assert_eq!(
            out.td_errors.unwrap().len(),
            32,
            "priorities for the replay's rows only"
        );
        let margin = out
            .metrics
            .iter()
            .find(|(n, _)| *n == "losses/demo_margin_loss")
            .unwrap()
            .1;
        assert!(margin < 0.1, "margin loss {margin}");
        let probe = Tensor::from_slice(&[-0.9f32, -0.2, 0.2, 0.9]).view([4, 1]);
        let greedy = Vec::<f32>::try_from(dqn.act(&probe).view([-1])).unwrap();
        assert_eq!(greedy, [1.0; 4]);
    }

    #[test]
    fn td_target_by_hand_values_the_online_argmax_with_the_target_net() {
        let c = q_config("name = \"double-dqn\"\ngamma = 0.9");
        let double = Dqn::new(&c, &linear(2, 3), Target::Double, Device::Cpu);
        let dqn = Dqn::new(&c, &linear(2, 3), Target::Max, Device::Cpu);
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

    fn dueling(obs_dim: usize, actions: usize) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim,
            conv: None,
            attention: None,
            hidden: vec![],
            dueling: true,
            actions,
            quantiles: 1,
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
        let d = Dqn::new(&c, &dueling(2, 3), Target::Double, Device::Cpu);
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
        let d = Dqn::new(&c, &dueling(2, 3), Target::Double, Device::Cpu);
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

    /// τ·logsumexp(q/τ): the soft value Σ π·(q − τ·log π) of π = softmax(q/τ) in closed form.
    fn soft_max(q: &[f64], tau: f64) -> f64 {
        tau * q.iter().map(|v| (v / tau).exp()).sum::<f64>().ln()
    }

    #[test]
    fn munchausen_target_by_hand_adds_the_clipped_log_policy_bonus_to_the_soft_value() {
        let c = q_config(
            "name = \"munchausen-dqn\"\ngamma = 0.9\nentropy_temperature = 0.5\n\
             munchausen_alpha = 0.8\nmunchausen_log_clip = -1.0",
        );
        let m = Munchausen::of(&c);
        let mdqn = Dqn::new(&c, &linear(2, 3), Target::Munchausen(m), Device::Cpu);
        assert_eq!(mdqn.name(), "munchausen-dqn");
        // Q'(s) = W·s + b with W = [[1, 0], [0, 1], [1, 1]], b = [0, 0.5, −1]; the online net
        // must not matter.
        set_var(
            &mdqn.nets.target_vs,
            "out.weight",
            &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
        );
        set_var(&mdqn.nets.target_vs, "out.bias", &[0.0, 0.5, -1.0]);
        set_var(&mdqn.nets.online_vs, "out.bias", &[9.0, 0.0, 0.0]);
        let target_q = |s: [f64; 2]| [s[0], s[1] + 0.5, s[0] + s[1] - 1.0];
        // Rows: terminated (no soft value); truncated (bootstraps); an action of probability
        // so low that τ·log π is clipped at −1.
        // (s, a, r, s', terminated, truncated)
        type HandRow = ([f64; 2], usize, f64, [f64; 2], f32, f32);
        let rows: [HandRow; 3] = [
            ([0.0, 0.0], 1, 1.5, [1.0, 2.0], 1.0, 0.0),
            ([1.0, 0.0], 0, -0.5, [3.0, -1.0], 0.0, 1.0),
            ([0.0, 0.0], 2, 2.0, [-2.0, 1.5], 0.0, 0.0),
        ];
        let floats = |v: [f64; 2]| [v[0] as f32, v[1] as f32];
        let data: Vec<_> = rows
            .iter()
            .map(|&(s, a, r, s2, term, trunc)| {
                (floats(s), [a as f32], r as f32, floats(s2), term, trunc)
            })
            .collect();
        let refs: Vec<_> = data
            .iter()
            .map(|(s, a, r, s2, term, trunc)| (&s[..], &a[..], *r, &s2[..], *term, *trunc))
            .collect();
        let b = batch(&refs, 0.9);
        let y = Vec::<f32>::try_from(&mdqn.td_target(&b)).unwrap();
        let (tau, alpha) = (0.5, 0.8);
        let mut clipped = 0;
        for (i, &(s, a, r, s2, term, _)) in rows.iter().enumerate() {
            let q = target_q(s);
            let tau_log_pi = q[a] - soft_max(&q, tau);
            clipped += usize::from(tau_log_pi < -1.0);
            let bonus = alpha * tau_log_pi.max(-1.0);
            let next = if term == 1.0 {
                0.0
            } else {
                0.9 * soft_max(&target_q(s2), tau)
            };
            let want = r + bonus + next;
            assert!(
                (y[i] as f64 - want).abs() < 1e-5,
                "row {i}: {} vs {want}",
                y[i]
            );
        }
        assert_eq!(clipped, 1, "the third row's bonus is the clipped one");
    }

    #[test]
    fn quantile_loss_by_hand() {
        let c = q_config("name = \"qr-dqn\"\nquantiles = 2");
        let layout = QNetworkLayout {
            quantiles: 2,
            ..linear(2, 2)
        };
        let qr = Dqn::new(&c, &layout, Target::Quantiles { kappa: 1.0 }, Device::Cpu);
        assert_eq!(qr.name(), "qr-dqn");
        // Bias only. Target quantiles: action 0 [1, 3] (mean 2), action 1 [0, 5] (mean 2.5),
        // so a* = 1. Online: action 0 [0.5, 1.5], action 1 [−1, 2].
        set_var(&qr.nets.target_vs, "out.weight", &[0.0; 8]);
        set_var(&qr.nets.target_vs, "out.bias", &[1.0, 3.0, 0.0, 5.0]);
        set_var(&qr.nets.online_vs, "out.weight", &[0.0; 8]);
        set_var(&qr.nets.online_vs, "out.bias", &[0.5, 1.5, -1.0, 2.0]);
        let b = batch(
            &[
                (&[0.3, 0.1], &[0.0], 1.0, &[0.0, 0.0], 0.0, 0.0),
                (&[0.0, 0.2], &[1.0], -2.0, &[1.0, 1.0], 1.0, 0.0),
            ],
            0.9,
        );
        // Row 0: T = 1 + 0.9·[0, 5] = [1, 5.5], θ = [0.5, 1.5]; row 1 (terminated): T = [−2, −2],
        // θ = [−1, 2].
        let rows: [([f64; 2], [f64; 2]); 2] =
            [([1.0, 5.5], [0.5, 1.5]), ([-2.0, -2.0], [-1.0, 2.0])];
        let huber = |u: f64| {
            if u.abs() <= 1.0 {
                0.5 * u * u
            } else {
                u.abs() - 0.5
            }
        };
        let mut want = 0.0;
        for (samples, theta) in rows {
            for (i, tau) in [0.25f64, 0.75].into_iter().enumerate() {
                for t in samples {
                    let u: f64 = t - theta[i];
                    let below = if u < 0.0 { 1.0 } else { 0.0 };
                    want += (tau - below).abs() * huber(u) / 2.0; // mean over the 2 samples
                }
            }
        }
        want /= 2.0; // mean over the 2 rows
        let (loss, q, td) = qr.quantile_loss(&b, 1.0);
        assert!(
            (loss.double_value(&[]) - want).abs() < 1e-6,
            "{loss} vs {want}"
        );
        assert_eq!(Vec::<f32>::try_from(&q).unwrap(), [1.0, 0.5]);
        assert_eq!(Vec::<f32>::try_from(&td).unwrap(), [-2.25, 2.5]);
        // Q is the mean quantile everywhere the greedy action is read.
        let q_values = Vec::<f32>::try_from(qr.q_values(&b.obs).view([-1])).unwrap();
        assert_eq!(q_values, [1.0, 0.5, 1.0, 0.5]);
    }

    #[test]
    fn names_follow_the_target_and_the_head() {
        let c = q_config("name = \"dqn\"");
        let names: Vec<_> = [
            (linear(2, 3), Target::Max),
            (linear(2, 3), Target::Double),
            (dueling(2, 3), Target::Double),
        ]
        .iter()
        .map(|(layout, target)| Dqn::new(&c, layout, *target, Device::Cpu).name())
        .collect();
        assert_eq!(names, ["dqn", "double-dqn", "dueling-dqn"]);
    }
}
