//! What the actor–critics here (DDPG, TD3, the clipped DDPG variant) share, written once: the
//! deterministic tanh actor μ with its target μ' and optimiser, the actor's step that maximises
//! a critic, the optional averaged actor μ̄ that evaluation judges, the online/target
//! critic pair, a critic's regression step, and the running of two independent steps at once.

use super::q_learning::td_target;
use crate::backprop;
use crate::batch::Batch;
use crate::nets::{export_flat, hard_update, polyak_update, Adam, Critic, Mlp};
use crate::side_thread::SideThread;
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
        let by_hand = backprop::hand_differentiable(&self.net)
            .and(backprop::hand_differentiable_critic(critic));
        let loss = match by_hand {
            Some(critic_mlp) => self.improve_by_hand(obs, critic_mlp),
            None => {
                critic_vs.freeze();
                let pre_tanh = self.net.forward_pre_activation(obs);
                let loss = self.actor_loss(&pre_tanh, critic.forward(obs, &pre_tanh.tanh()));
                self.opt.backward_step(&loss);
                critic_vs.unfreeze();
                loss
            }
        };
        if let Some(average) = &mut self.average {
            polyak_update(&mut average.vs, &self.vs, average.tau);
        }
        loss
    }

    /// −mean Q + the pre-tanh penalty.
    fn actor_loss(&self, pre_tanh: &Tensor, q: Tensor) -> Tensor {
        let follow = -q.mean(None);
        if self.preactivation_l2 > 0.0 {
            follow + pre_tanh.square().mean(None) * self.preactivation_l2
        } else {
            follow
        }
    }

    /// [`ActorPolicy::improve`]'s step with the backward written out.
    fn improve_by_hand(&mut self, obs: &Tensor, critic: &Mlp) -> Tensor {
        let loss = self.actor_gradients_by_hand(obs, critic);
        self.opt.step_from_buffers();
        loss
    }

    /// The actor's loss, its gradients left in the optimiser's buffers: backpropagated
    /// through the concat critic's MLP to its action columns only (the critic's weights get
    /// none), then through tanh and μ.
    fn actor_gradients_by_hand(&mut self, obs: &Tensor, critic: &Mlp) -> Tensor {
        let actor = backprop::forward(&self.net, obs);
        let pre_tanh = &actor.output;
        let (rows, obs_dim, action_dim) = (obs.size()[0], obs.size()[1], pre_tanh.size()[1]);
        tch::no_grad(|| {
            let action = pre_tanh.tanh();
            let q = backprop::forward(critic, &Tensor::cat(&[obs, &action], 1));
            let loss = self.actor_loss(pre_tanh, q.output.shallow_clone());
            // ∂(−mean Q)/∂Q = −1/B on every row
            let d_q = q.output.full_like(-1.0 / rows as f64);
            let columns = obs_dim as usize..(obs_dim + action_dim) as usize;
            let d_action = backprop::backward(critic, &q, d_q, None, Some(columns))
                .expect("the critic's action-column gradient");
            let mut d_pre_tanh = Tensor::tanh_backward(&d_action, &action);
            if self.preactivation_l2 > 0.0 {
                // ∂(l2·mean(pre²))/∂pre = 2·l2·pre / (B·act)
                let per_element = (rows * action_dim) as f64;
                d_pre_tanh += pre_tanh * (2.0 * self.preactivation_l2 / per_element);
            }
            backprop::backward(&self.net, &actor, d_pre_tanh, Some(&mut self.opt), None);
            loss
        })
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
    if let Some(mlp) = backprop::hand_differentiable_critic(critic) {
        return regress_by_hand(mlp, opt, inputs);
    }
    let q = critic.forward(&inputs.obs, &inputs.actions);
    let loss = ((&q - &inputs.y).square() * &inputs.weights).mean(None);
    opt.backward_step(&loss);
    (q, loss)
}

/// [`regress`] with the backward written out.
fn regress_by_hand(critic: &Mlp, opt: &mut Adam, inputs: &CriticInputs) -> (Tensor, Tensor) {
    let (q, loss) = critic_gradients_by_hand(critic, opt, inputs);
    opt.step_from_buffers();
    (q, loss)
}

/// The critic's Q values and loss, its gradients left in `opt`'s buffers: ∂/∂Q of
/// mean(w·(Q − y)²) is 2·w·(Q − y)/B.
fn critic_gradients_by_hand(
    critic: &Mlp,
    opt: &mut Adam,
    inputs: &CriticInputs,
) -> (Tensor, Tensor) {
    let x = Tensor::cat(&[&inputs.obs, &inputs.actions], 1);
    let taped = backprop::forward(critic, &x);
    tch::no_grad(|| {
        let q = taped.output.squeeze_dim(-1);
        let td = &q - &inputs.y;
        let weighted_td = &td * &inputs.weights;
        let rows = td.size()[0] as f64;
        let loss = weighted_td.dot(&td) / rows;
        let d_q = (weighted_td * (2.0 / rows)).unsqueeze(-1);
        backprop::backward(critic, &taped, d_q, Some(opt), None);
        (q, loss)
    })
}

/// The clipped double-Q target y = r + γ^m·(1 − terminated)·min(Q_a'(s', a'), Q_b'(s', a')),
/// `[B]`, without grad, of TD3 and of the clipped DDPG variant. With a side thread the second
/// target critic's forward runs there while the first runs here (a third of a HalfCheetah-sized
/// TD3 update's serial part); the values are the same either way.
pub(crate) fn clipped_double_q_target(
    side: Option<&SideThread>,
    (first, second): (&Critic, &mut Critic),
    batch: &Batch,
    next_actions: &Tensor,
) -> Tensor {
    // handles of their own for the other thread: a tensor is `Send`, not `Sync`
    let (obs, actions) = (batch.next_obs.shallow_clone(), next_actions.shallow_clone());
    let (q_first, q_second) = side_by_side(
        side,
        || tch::no_grad(|| first.forward(&batch.next_obs, next_actions)),
        move || tch::no_grad(|| second.forward(&obs, &actions)),
    );
    tch::no_grad(|| td_target(batch, &q_first.minimum(&q_second)))
}

/// Runs two steps that share no tensor they write: `second` on the side thread while `first`
/// runs here when there is one (`learner.parallel_critics`), else `first` then `second`. Each
/// does the same arithmetic either way, so the results are the same bit for bit.
pub(crate) fn side_by_side<A, B: Send>(
    side: Option<&SideThread>,
    first: impl FnOnce() -> A,
    second: impl FnOnce() -> B + Send,
) -> (A, B) {
    match side {
        Some(side) => side.join(first, second),
        None => {
            let a = first();
            (a, second())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::test_util::random_batch;
    use tch::Kind;

    fn assert_buffers_hold_autograds_gradients(mlp: &Mlp, opt: &mut Adam) {
        for (i, layer) in mlp.layers().iter().enumerate() {
            let (w, b) = opt.layer_grad_buffers(layer);
            let bias = layer.bs.as_ref().unwrap();
            for (what, ours, theirs) in [("weight", w, layer.ws.grad()), ("bias", b, bias.grad())] {
                let worst = (&ours - &theirs).abs().max().double_value(&[]);
                let scale = theirs.abs().max().double_value(&[]);
                assert!(
                    worst <= 1e-5 * scale,
                    "layer {i} {what}: {worst:e} of {scale:e}"
                );
            }
        }
    }

    /// Both steps' gradients — their scale included, which Adam's steps would not show — are
    /// autograd's: the critic's weighted MSE with unequal IS weights, and the actor's −mean Q
    /// with the pre-tanh penalty.
    #[test]
    fn hand_written_gradients_of_both_steps_equal_autograds() {
        tch::manual_seed(21);
        let shape = CriticShape::Concat {
            hidden: vec![16, 16],
            layer_norm: false,
        };
        let (critic_vs, critic, _, _) = critic_pair(5, 2, &shape, Device::Cpu);
        let Critic::Concat(critic_mlp) = &critic else {
            unreachable!("a concat critic")
        };
        let mut batch = random_batch(32, 5, 2);
        batch.weights = Tensor::rand([32], (Kind::Float, Device::Cpu)) + 0.5;
        let y = Tensor::randn([32], (Kind::Float, Device::Cpu));

        let q = critic.forward(&batch.obs, &batch.actions);
        let loss = ((&q - &y).square() * &batch.weights).mean(None);
        loss.backward();
        let mut critic_opt = Adam::new(&critic_vs, 1e-3, "critic");
        let (q_hand, loss_hand) =
            critic_gradients_by_hand(critic_mlp, &mut critic_opt, &CriticInputs::of(&batch, &y));
        assert!(q_hand.allclose(&q.detach(), 0.0, 0.0, false));
        assert!(loss_hand.allclose(&loss.detach(), 1e-6, 0.0, false));
        assert_buffers_hold_autograds_gradients(critic_mlp, &mut critic_opt);

        let settings = ActorCriticShared {
            actor_hidden: &[16, 16],
            critic: &shape,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            gamma: 0.99,
            n_step: 1,
            tau: 0.005,
            hard_update_every: 0,
            // a head large enough that tanh's slope is far from 1 and the penalty matters
            actor_output_init: 3.0,
            actor_preactivation_l2: 0.05,
            actor_average_tau: 0.0,
        };
        let mut policy = ActorPolicy::new(5, 2, &settings, Device::Cpu);
        let pre_tanh = policy.net.forward_pre_activation(&batch.obs);
        let loss = policy.actor_loss(&pre_tanh, critic.forward(&batch.obs, &pre_tanh.tanh()));
        loss.backward();
        let loss_hand = policy.actor_gradients_by_hand(&batch.obs, critic_mlp);
        assert!(loss_hand.allclose(&loss.detach(), 1e-6, 0.0, false));
        assert_buffers_hold_autograds_gradients(&policy.net, &mut policy.opt);
    }
}
