//! The algorithm seam. Adding an algorithm = one file here implementing [`Algorithm`] plus one
//! line in [`build`].

pub mod actor_critic;
pub mod ddpg;
pub mod ddpg_dqn_clipped;
pub mod dqn;
pub mod q_learning;
pub mod td3;

use crate::batch::Batch;
use crate::nets::Adam;
use shmrl_proto::config::AlgorithmConfig;
use shmrl_proto::layout::PolicyLayout;
use tch::nn;
use tch::{Device, Tensor};

/// What one update reports.
#[derive(Debug, Default, Clone)]
pub struct UpdateOut {
    /// CleanRL metric names: "losses/qf1_loss", "losses/qf2_loss", "losses/actor_loss"
    /// (only on updates where the actor stepped), "losses/qf1_values", ...
    pub metrics: Vec<(&'static str, f64)>,
    /// |TD error| per batch row, in batch order (for prioritized replay).
    pub td_errors: Option<Vec<f32>>,
}

impl UpdateOut {
    /// The value of metric `name`, if reported.
    pub fn metric(&self, name: &str) -> Option<f64> {
        self.metrics
            .iter()
            .find(|(n, _)| *n == name)
            .map(|&(_, v)| v)
    }
}

/// An off-policy learner: actor–critic (continuous actions) or Q-learning (discrete actions).
pub trait Algorithm: Send {
    fn name(&self) -> &'static str;
    /// One gradient update on `batch` (tensors on the algorithm's device).
    fn update(&mut self, batch: &Batch) -> UpdateOut;
    /// Updates done so far.
    fn updates(&self) -> u64;
    /// Greedy actions for `obs` `[B, obs_dim]` (no noise, no grad), on the algorithm's
    /// device: `[B, action_dim]` in [−1, 1] for an actor–critic; `[B, 1]` holding the index of
    /// the best action as a float for a Q-learner. The learner's loop never asks (it ships
    /// weights; the actors and the evaluator act with them): the parity tests hold the actors'
    /// pure-Rust forward to this one.
    fn act(&self, obs: &Tensor) -> Tensor;
    /// The online policy's flat weights in the order [`Algorithm::policy_layout`] describes
    /// ([`crate::nets::export_flat`] of the actor; the Q-network's tensors for a Q-learner).
    fn policy_flat(&self) -> Vec<f32>;
    /// The flat weights evaluation judges and checkpoints name by [`Algorithm::policy_prefix`]:
    /// the online policy unless overridden (an actor–critic's averaged actor μ̄).
    fn evaluated_policy_flat(&self) -> Vec<f32> {
        self.policy_flat()
    }
    /// `[obs_dim, hidden..., action_dim]` of the online actor (a Q-learner:
    /// `[obs_dim, hidden..., actions]`, a summary; its layout is the full description).
    fn policy_layer_sizes(&self) -> Vec<usize>;
    /// What the actors need to run [`Algorithm::policy_flat`]; a tanh MLP unless overridden.
    fn policy_layout(&self) -> PolicyLayout {
        PolicyLayout::TanhMlp {
            layer_sizes: self.policy_layer_sizes(),
        }
    }
    /// Name prefix of the evaluated policy's tensors in a checkpoint ("actor", or
    /// "actor_average" when averaging; "q" for Q-learners).
    fn policy_prefix(&self) -> &'static str {
        shmrl_proto::layout::ACTOR_PREFIX
    }
    /// Every VarStore to save (online and target nets; no optimiser state), each with the
    /// name prefix of its tensors in a checkpoint ("actor", "actor_target", "critic", ...).
    fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)>;
    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)>;
    /// Every optimiser, named as its var store is, so a checkpoint can hold its state.
    fn optimizers(&self) -> Vec<(&'static str, &Adam)>;
    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)>;
    /// Sets every learning rate to `factor` × its configured value (a schedule's step; 1 at
    /// the start).
    fn scale_learning_rates(&mut self, factor: f64);
    /// Restores the update counter (after loading a checkpoint); it drives the delayed and
    /// periodic schedules.
    fn set_updates(&mut self, n: u64);
    /// Lets an algorithm whose update holds independent steps (TD3's two critics) run them on
    /// two threads at once (`learner.parallel_critics`); the arithmetic stays the same, so the
    /// results do too. Algorithms without such steps ignore it.
    fn set_parallel_critics(&mut self, _on: bool) {}
}

/// Builds the configured algorithm. Seeds libtorch's global RNG with `seed` first, so the
/// initial weights (and TD3's target noise stream) are reproducible.
///
/// `action_dim` is the action vector's length for an actor–critic and the number of discrete
/// actions for a Q-learner (whose batches still carry one action float). Panics when a
/// Q-network's shape does not fit `obs_dim`; [`PolicyLayout::for_algorithm`] gives that
/// error as a value, so callers check it first.
pub fn build(
    config: &AlgorithmConfig,
    obs_dim: usize,
    action_dim: usize,
    device: Device,
    seed: u64,
) -> Box<dyn Algorithm> {
    tch::manual_seed(seed as i64);
    match config {
        AlgorithmConfig::Ddpg(c) => Box::new(ddpg::Ddpg::new(c, obs_dim, action_dim, device)),
        AlgorithmConfig::Td3(c) => Box::new(td3::Td3::new(c, obs_dim, action_dim, device)),
        AlgorithmConfig::DdpgDqnClipped(c) => Box::new(ddpg_dqn_clipped::DdpgDqnClipped::new(
            c, obs_dim, action_dim, device,
        )),
        // The layout carries the head (dueling for `dueling-dqn`); the name picks the target.
        AlgorithmConfig::Dqn(c)
        | AlgorithmConfig::DoubleDqn(c)
        | AlgorithmConfig::DuelingDqn(c)
        | AlgorithmConfig::MunchausenDqn(c)
        | AlgorithmConfig::QrDqn(c) => {
            let layout = q_learning::layout_for(config, obs_dim, action_dim);
            let target = match config {
                AlgorithmConfig::Dqn(_) => dqn::Target::Max,
                AlgorithmConfig::MunchausenDqn(_) => {
                    dqn::Target::Munchausen(dqn::Munchausen::of(c))
                }
                AlgorithmConfig::QrDqn(_) => dqn::Target::Quantiles {
                    kappa: c.huber_delta,
                },
                _ => dqn::Target::Double,
            };
            Box::new(dqn::Dqn::new(c, &layout, target, device))
        }
    }
}

/// Target-network schedule shared by every algorithm: Polyak τ on every eligible update, or an
/// exact copy every `hard_every` updates when that is > 0.
#[derive(Debug, Clone, Copy)]
pub(crate) enum TargetUpdate {
    Polyak(f64),
    HardEvery(u64),
}

impl TargetUpdate {
    pub(crate) fn new(tau: f64, hard_update_every: u64) -> TargetUpdate {
        if hard_update_every > 0 {
            TargetUpdate::HardEvery(hard_update_every)
        } else {
            TargetUpdate::Polyak(tau)
        }
    }
}

/// a' = clamp(μ'(s') + clamp(ε, −clip, clip), −1, 1), ε ~ N(0, σ²), without grad: TD3's target
/// policy smoothing, also the noisy next action of the clipped DDPG variant. With σ = 0 it is
/// exactly μ'(s') and no random numbers are drawn.
pub(crate) fn smoothed_target_action(
    actor_target: &crate::nets::Mlp,
    next_obs: &Tensor,
    sigma: f64,
    clip: f64,
) -> Tensor {
    tch::no_grad(|| {
        let mu = actor_target.forward(next_obs);
        if sigma == 0.0 {
            return mu;
        }
        let mut a = mu.randn_like();
        a *= sigma;
        let _ = a.clamp_(-clip, clip);
        a += &mu;
        let _ = a.clamp_(-1.0, 1.0);
        a
    })
}

/// The value of a 0-dim tensor as f64 (one host sync on accelerators).
pub(crate) fn scalar(t: &Tensor) -> f64 {
    t.double_value(&[])
}

#[cfg(test)]
pub(crate) mod test_util {
    //! Helpers for hand-checked tests: set parameters to known values, make tiny batches.
    use crate::batch::Batch;
    use crate::nets::Mlp;
    use shmrl_proto::config::{AlgorithmConfig, QLearningConfig};
    use tch::{nn, Device, Tensor};

    /// Gives `to` every net of `from` (two copies of one algorithm), so that they start equal.
    fn copy_weights(from: &impl super::Algorithm, to: &mut impl super::Algorithm) {
        let stores: Vec<_> = to.var_stores_mut().into_iter().collect();
        for ((_, source), (_, target)) in from.var_stores().into_iter().zip(stores) {
            crate::nets::hard_update(target, source);
        }
    }

    /// Two copies of one algorithm (same weights; build them without target noise, so no
    /// draws from libtorch's generator, which tests share), one stepping its critics on two
    /// threads, updated on the same batches: their metrics, |TD| and every net must agree bit
    /// for bit.
    pub fn assert_parallel_critics_change_nothing(
        mut parallel: impl super::Algorithm,
        mut sequential: impl super::Algorithm,
        obs_dim: usize,
        action_dim: usize,
    ) {
        copy_weights(&parallel, &mut sequential);
        parallel.set_parallel_critics(true);
        let batches: Vec<Batch> = (0..4)
            .map(|_| random_batch(32, obs_dim, action_dim))
            .collect();
        for i in 0..12 {
            let a = parallel.update(&batches[i % 4]);
            let b = sequential.update(&batches[i % 4]);
            assert_eq!(a.metrics, b.metrics, "update {i}");
            assert_eq!(a.td_errors, b.td_errors, "update {i}");
        }
        for ((name, a), (_, b)) in parallel
            .var_stores()
            .into_iter()
            .zip(sequential.var_stores())
        {
            for (var, t) in a.variables() {
                assert!(t.equal(&b.variables()[&var]), "{name}.{var} differs");
            }
        }
    }

    /// Two copies of one algorithm (same weights; no target noise, as above), one updated with
    /// the hand-written backward, the other with autograd, on the same batches with unequal IS
    /// weights: their metrics and |TD| must agree to 1e-4 of their size, and so must every net
    /// after 12 updates (Adam's steps amplify the last bits of a gradient, not more).
    pub fn assert_hand_written_backward_matches_autograd(
        mut hand: impl super::Algorithm,
        mut autograd: impl super::Algorithm,
        obs_dim: usize,
        action_dim: usize,
    ) {
        use crate::backprop::{set_backward, Backward};
        copy_weights(&hand, &mut autograd);
        let batches: Vec<Batch> = (0..4)
            .map(|_| {
                let mut b = random_batch(32, obs_dim, action_dim);
                b.weights = Tensor::rand([32], (tch::Kind::Float, Device::Cpu)) + 0.5;
                b
            })
            .collect();
        let near = |a: f64, b: f64, what: &str| {
            assert!(
                (a - b).abs() <= 1e-4 * b.abs().max(1e-3),
                "{what}: hand-written {a}, autograd {b}"
            );
        };
        for i in 0..12 {
            set_backward(Backward::HandWritten);
            let a = hand.update(&batches[i % 4]);
            set_backward(Backward::Autograd);
            let b = autograd.update(&batches[i % 4]);
            set_backward(Backward::HandWritten);
            assert_eq!(a.metrics.len(), b.metrics.len(), "update {i}");
            for ((name, x), (_, y)) in a.metrics.iter().zip(&b.metrics) {
                near(*x, *y, &format!("update {i} {name}"));
            }
            let (ta, tb) = (a.td_errors.unwrap(), b.td_errors.unwrap());
            for (x, y) in ta.iter().zip(&tb) {
                near(*x as f64, *y as f64, &format!("update {i} |TD|"));
            }
        }
        for ((name, a), (_, b)) in hand.var_stores().into_iter().zip(autograd.var_stores()) {
            for (var, t) in a.variables() {
                let other = &b.variables()[&var];
                let worst = (&t - other).abs().max().double_value(&[]);
                assert!(
                    worst <= 1e-5,
                    "{name}.{var}: max |hand − autograd| = {worst:e}"
                );
            }
        }
    }

    /// The Q-learning settings of an `[algorithm]` TOML text (a DQN-family name).
    pub fn q_config(text: &str) -> QLearningConfig {
        let config: AlgorithmConfig = toml::from_str(text).expect("algorithm TOML");
        config.q_learning().expect("a DQN-family algorithm").clone()
    }

    /// Sets variable `name` of `vs` to `values` (row-major in its shape).
    pub fn set_var(vs: &nn::VarStore, name: &str, values: &[f32]) {
        let t = vs.variables()[name].shallow_clone();
        tch::no_grad(|| {
            let mut t = t;
            let shape = t.size();
            t.copy_(&Tensor::from_slice(values).view(shape.as_slice()));
        });
    }

    /// Sets layer `i` of `mlp` to `weight` (row-major `[out][in]`) and `bias`.
    pub fn set_layer(mlp: &Mlp, i: usize, weight: &[f32], bias: &[f32]) {
        let layer = &mlp.layers()[i];
        tch::no_grad(|| {
            let mut w = layer.ws.shallow_clone();
            let shape = w.size();
            w.copy_(&Tensor::from_slice(weight).view(shape.as_slice()));
            let mut b = layer.bs.as_ref().unwrap().shallow_clone();
            b.copy_(&Tensor::from_slice(bias));
        });
    }

    /// One transition: `(obs, action, reward, next_obs, terminated, truncated)`.
    pub type Row<'a> = (&'a [f32], &'a [f32], f32, &'a [f32], f32, f32);

    /// A batch from rows, every row with bootstrap discount `discount`, IS weights 1.
    pub fn batch(rows: &[Row], discount: f32) -> Batch {
        let obs_dim = rows[0].0.len();
        let action_dim = rows[0].1.len();
        let mut flat = Vec::new();
        for (o, a, r, o2, term, trunc) in rows {
            flat.extend_from_slice(o);
            flat.extend_from_slice(a);
            flat.push(*r);
            flat.extend_from_slice(o2);
            flat.push(*term);
            flat.push(*trunc);
            flat.push(discount);
        }
        flat.extend(std::iter::repeat_n(1.0, rows.len()));
        Batch::from_flat(&flat, rows.len(), obs_dim, action_dim, Device::Cpu)
    }

    /// A contextual bandit's batch: every row terminates (so s' = s is never read), discount
    /// 0.99, weight 1.
    pub fn bandit_batch(obs: Tensor, actions: Tensor, rewards: Tensor) -> Batch {
        let rows = obs.size()[0];
        let opts = (tch::Kind::Float, obs.device());
        Batch {
            next_obs: obs.shallow_clone(),
            obs,
            actions,
            rewards,
            terminated: Tensor::ones([rows], opts),
            truncated: Tensor::zeros([rows], opts),
            discount: Tensor::full([rows], 0.99, opts),
            weights: Tensor::ones([rows], opts),
            demonstrations: 0,
        }
    }

    /// Random-transition batch for a shape check: obs/next_obs ~ N(0,1), actions ~ U(−1,1),
    /// discount 0.99.
    pub fn random_batch(b: usize, obs_dim: usize, action_dim: usize) -> Batch {
        let opts = (tch::Kind::Float, Device::Cpu);
        let b64 = b as i64;
        Batch {
            obs: Tensor::randn([b64, obs_dim as i64], opts),
            actions: Tensor::rand([b64, action_dim as i64], opts) * 2.0 - 1.0,
            rewards: Tensor::randn([b64], opts),
            next_obs: Tensor::randn([b64, obs_dim as i64], opts),
            terminated: Tensor::zeros([b64], opts),
            truncated: Tensor::zeros([b64], opts),
            discount: Tensor::full([b64], 0.99, opts),
            weights: Tensor::ones([b64], opts),
            demonstrations: 0,
        }
    }

    pub fn relu(x: f64) -> f64 {
        x.max(0.0)
    }

    /// y = w1 · relu(w0 · x + b0) + b1 for a 2-input → 2-hidden → 1-output net, f64.
    pub fn tiny_net(x: &[f64], w0: &[f32], b0: &[f32], w1: &[f32], b1: f32) -> f64 {
        let mut y = b1 as f64;
        for j in 0..2 {
            let mut h = b0[j] as f64;
            for (i, xi) in x.iter().enumerate() {
                h += w0[j * x.len() + i] as f64 * xi;
            }
            y += w1[j] as f64 * relu(h);
        }
        y
    }
}
