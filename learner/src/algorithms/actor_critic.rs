//! What the actor–critics here (DDPG, TD3, the clipped DDPG variant) share, written once: the
//! deterministic tanh actor μ with its target μ' and optimiser, the actor's step that maximises
//! a critic, the optional averaged actor μ̄ that evaluation judges, the online/target
//! critic pair, a critic's regression step, and the running of two independent steps at once.

use crate::batch::Batch;
use crate::nets::{export_flat, hard_update, polyak_update, Adam, Critic, Mlp};
use shmrl_proto::config::{ActorCriticShared, CriticShape};
use shmrl_proto::layout::{ACTOR_AVERAGE_PREFIX, ACTOR_PREFIX};
use tch::nn;
use tch::{Device, Tensor};

/// The [`super::Algorithm`] methods every actor–critic answers from its `policy: ActorPolicy`
/// and `updates: u64` fields, written once; each algorithm file writes the rest (its update,
/// and its critics' var stores and optimisers, which differ).
macro_rules! actor_policy_methods {
    () => {
        fn updates(&self) -> u64 {
            self.updates
        }

        fn set_updates(&mut self, n: u64) {
            self.updates = n;
        }

        fn act(&self, obs: &Tensor) -> Tensor {
            self.policy.act(obs)
        }

        fn policy_flat(&self) -> Vec<f32> {
            self.policy.flat()
        }

        fn evaluated_policy_flat(&self) -> Vec<f32> {
            self.policy.evaluated_flat()
        }

        fn policy_prefix(&self) -> &'static str {
            self.policy.evaluated_prefix()
        }

        fn policy_layer_sizes(&self) -> Vec<usize> {
            self.policy.layer_sizes()
        }
    };
}
pub(crate) use actor_policy_methods;

pub struct ActorPolicy {
    pub vs: nn::VarStore,
    pub net: Mlp,
    pub target_vs: nn::VarStore,
    pub target: Mlp,
    opt: Adam,
    /// Weight of the penalty on the pre-tanh action (0 = none).
    preactivation_l2: f64,
    /// μ̄ and its τ̄ when `actor_average_tau` > 0.
    average: Option<AveragedActor>,
}

/// A Polyak average of μ's weights over its steps, μ̄ ← (1 − τ̄)·μ̄ + τ̄·μ.
///
/// Why: on the quadrotor the online actor's greedy success swings by up to 0.4 between two
/// evaluations 2 500 updates apart while the average of those policies stays good; μ̄ is what a
/// run evaluates and ships, μ what the actors explore with (as a target network, μ̄ never feeds
/// the gradient).
pub struct AveragedActor {
    pub vs: nn::VarStore,
    pub net: Mlp,
    tau: f64,
}

impl ActorPolicy {
    /// μ over `[obs_dim, actor_hidden..., action_dim]` and μ' (an exact, frozen copy), with
    /// Adam at `actor_lr`; μ̄ as well when `actor_average_tau` > 0.
    pub fn new(
        obs_dim: usize,
        action_dim: usize,
        settings: &ActorCriticShared,
        device: Device,
    ) -> ActorPolicy {
        let sizes = [&[obs_dim][..], settings.actor_hidden, &[action_dim]].concat();
        let init = Some(settings.actor_output_init);
        let vs = nn::VarStore::new(device);
        let net = Mlp::new(vs.root(), &sizes, true, init);
        let mut target_vs = nn::VarStore::new(device);
        let target = Mlp::new(target_vs.root(), &sizes, true, init);
        hard_update(&mut target_vs, &vs);
        target_vs.freeze();
        let average = (settings.actor_average_tau > 0.0).then(|| {
            let mut average_vs = nn::VarStore::new(device);
            let average_net = Mlp::new(average_vs.root(), &sizes, true, init);
            hard_update(&mut average_vs, &vs);
            average_vs.freeze();
            AveragedActor {
                vs: average_vs,
                net: average_net,
                tau: settings.actor_average_tau,
            }
        });
        let opt = Adam::new(&vs, settings.actor_lr, "actor");
        ActorPolicy {
            vs,
            net,
            target_vs,
            target,
            opt,
            preactivation_l2: settings.actor_preactivation_l2,
            average,
        }
    }

    /// One step on −mean Q(s, μ(s)) (+ the pre-tanh penalty, which keeps the head out of
    /// saturation where no gradient reaches it); the critic is frozen meanwhile so that no
    /// (unused) critic gradients are computed. Returns the loss.
    pub fn improve(
        &mut self,
        obs: &Tensor,
        critic: &Critic,
        critic_vs: &mut nn::VarStore,
    ) -> Tensor {
        critic_vs.freeze();
        let pre_tanh = self.net.forward_pre_activation(obs);
        let follow = -critic.forward(obs, &pre_tanh.tanh()).mean(None);
        let loss = if self.preactivation_l2 > 0.0 {
            follow + pre_tanh.square().mean(None) * self.preactivation_l2
        } else {
            follow
        };
        self.opt.backward_step(&loss);
        critic_vs.unfreeze();
        if let Some(average) = &mut self.average {
            polyak_update(&mut average.vs, &self.vs, average.tau);
        }
        loss
    }

    /// The actor's learning rate at `factor` × its configured value.
    pub fn scale_lr(&mut self, factor: f64) {
        self.opt.scale_lr(factor);
    }

    /// The policy evaluation judges: μ̄ when averaging, else μ.
    fn evaluated_net(&self) -> &Mlp {
        self.average.as_ref().map_or(&self.net, |a| &a.net)
    }

    /// Greedy actions of the evaluated policy for `obs`, without grad.
    pub fn act(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.evaluated_net().forward(obs))
    }

    /// μ's flat weights, as the actors read them.
    pub fn flat(&self) -> Vec<f32> {
        export_flat(&self.net)
    }

    /// The evaluated policy's flat weights (μ̄ when averaging, else μ).
    pub fn evaluated_flat(&self) -> Vec<f32> {
        export_flat(self.evaluated_net())
    }

    /// Where the evaluated policy's tensors are in a checkpoint.
    pub fn evaluated_prefix(&self) -> &'static str {
        match self.average {
            Some(_) => ACTOR_AVERAGE_PREFIX,
            None => ACTOR_PREFIX,
        }
    }

    /// The actor's var stores as checkpoints name them (μ, μ', and μ̄ when averaging).
    pub fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut stores = vec![(ACTOR_PREFIX, &self.vs), ("actor_target", &self.target_vs)];
        if let Some(average) = &self.average {
            stores.push((ACTOR_AVERAGE_PREFIX, &average.vs));
        }
        stores
    }

    pub fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut stores = vec![
            (ACTOR_PREFIX, &mut self.vs),
            ("actor_target", &mut self.target_vs),
        ];
        if let Some(average) = &mut self.average {
            stores.push((ACTOR_AVERAGE_PREFIX, &mut average.vs));
        }
        stores
    }

    pub fn layer_sizes(&self) -> Vec<usize> {
        self.net.layer_sizes()
    }

    pub fn optimizer(&self) -> (&'static str, &Adam) {
        (ACTOR_PREFIX, &self.opt)
    }

    pub fn optimizer_mut(&mut self) -> (&'static str, &mut Adam) {
        (ACTOR_PREFIX, &mut self.opt)
    }
}

/// An online critic and its target, which starts as an exact copy and is frozen.
pub fn critic_pair(
    obs_dim: usize,
    action_dim: usize,
    shape: &CriticShape,
    device: Device,
) -> (nn::VarStore, Critic, nn::VarStore, Critic) {
    let online_vs = nn::VarStore::new(device);
    let online = Critic::new(online_vs.root(), obs_dim, action_dim, shape);
    let mut target_vs = nn::VarStore::new(device);
    let target = Critic::new(target_vs.root(), obs_dim, action_dim, shape);
    hard_update(&mut target_vs, &online_vs);
    target_vs.freeze();
    (online_vs, online, target_vs, target)
}

/// What a critic's regression reads — the batch's columns and its target y — as handles of
/// their own (`shallow_clone`: the same memory), so that another thread can hold them: a
/// libtorch tensor handle is `Send` but not `Sync`.
pub(crate) struct CriticInputs {
    obs: Tensor,
    actions: Tensor,
    weights: Tensor,
    y: Tensor,
}

impl CriticInputs {
    pub(crate) fn of(batch: &Batch, y: &Tensor) -> CriticInputs {
        CriticInputs {
            obs: batch.obs.shallow_clone(),
            actions: batch.actions.shallow_clone(),
            weights: batch.weights.shallow_clone(),
            y: y.shallow_clone(),
        }
    }
}

/// One critic's regression step towards y: its Q values and its IS-weighted MSE (returned for
/// the metrics and priorities), then one Adam step.
pub(crate) fn regress(critic: &Critic, opt: &mut Adam, inputs: &CriticInputs) -> (Tensor, Tensor) {
    let q = critic.forward(&inputs.obs, &inputs.actions);
    let loss = ((&q - &inputs.y).square() * &inputs.weights).mean(None);
    opt.backward_step(&loss);
    (q, loss)
}

/// Runs two steps that share no tensor they write: `second` on a scoped thread while `first`
/// runs here when `parallel` (`learner.parallel_critics`), else `first` then `second`. Each
/// does the same arithmetic either way, so the results are the same bit for bit. The thread
/// takes this thread's Linear precision; the denormal mode it inherits.
pub(crate) fn side_by_side<A, B: Send>(
    parallel: bool,
    first: impl FnOnce() -> A,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    if !parallel {
        let a = first();
        return (a, second());
    }
    let precision = crate::nets::precision();
    std::thread::scope(|scope| {
        let other = scope.spawn(move || {
            crate::nets::set_precision(precision);
            second()
        });
        let a = first();
        (a, other.join().expect("the second step's thread"))
    })
}
