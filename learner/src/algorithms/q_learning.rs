//! What the DQN family shares: the Q-network (MLP, CNN or ego-attention torso, plain or
//! dueling head) built from the [`QNetworkLayout`] the actors also read, the TD targets, the
//! per-row loss, gradient clipping and the online/target pair with its optimiser and target
//! schedule.
//!
//! Actions arrive in the batch as one float holding the action index. Batch norm (CNN only)
//! uses batch statistics in the online forward pass of the loss and its running statistics
//! everywhere else — acting, evaluation, and the no-grad passes over s' — so the targets are
//! the same function of s' that the actors run.

use super::{scalar, TargetUpdate};
use crate::batch::Batch;
use crate::nets::{hard_update, linear_forward, polyak_update, Adam};
use shmrl_proto::config::{QLearningConfig, QLoss};
use shmrl_proto::layout::{
    EgoAttentionTorso, QNetworkLayout, BATCH_NORM_EPS, CONV_KERNEL, POOL_KERNEL,
};
use std::collections::BTreeSet;
use tch::nn::{self, Init, Module, ModuleT};
use tch::{Device, Kind, Tensor};

/// PyTorch's default initialisation of Linear and Conv2d: weight and bias ~ U(±1/√fan_in).
fn torch_default_init(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

fn linear(path: nn::Path, inputs: usize, outputs: usize) -> nn::Linear {
    let init = torch_default_init(inputs);
    let config = nn::LinearConfig {
        ws_init: init,
        bs_init: Some(init),
        bias: true,
    };
    nn::linear(path, inputs as i64, outputs as i64, config)
}

/// The ego-attention torso of [`EgoAttentionTorso`] (its doc gives the forward pass).
struct EgoAttention {
    torso: EgoAttentionTorso,
    embedding: Vec<nn::Linear>,
    query: nn::Linear,
    key: nn::Linear,
    value: nn::Linear,
    output: nn::Linear,
}

impl EgoAttention {
    fn new(path: &nn::Path, torso: &EgoAttentionTorso) -> EgoAttention {
        let mut inputs = torso.embedding_inputs();
        let mut embedding = Vec::new();
        for (i, &e) in torso.embedding.iter().enumerate() {
            embedding.push(linear(path / "embedding" / format!("l{i}"), inputs, e));
            inputs = e;
        }
        // rl-agents' projections have no bias; torch's default weight init like every Linear.
        let projection = |name: &str| {
            let config = nn::LinearConfig {
                ws_init: torch_default_init(inputs),
                bs_init: None,
                bias: false,
            };
            nn::linear(
                path / "attention" / name,
                inputs as i64,
                inputs as i64,
                config,
            )
        };
        EgoAttention {
            torso: torso.clone(),
            embedding,
            query: projection("query"),
            key: projection("key"),
            value: projection("value"),
            output: projection("output"),
        }
    }

    /// `obs` `[B, rows·cols]` → `[B, F]`.
    fn forward(&self, obs: &Tensor) -> Tensor {
        let t = &self.torso;
        let (rows, heads, d) = (t.rows as i64, t.heads as i64, t.head_dim() as i64);
        let x = obs.view([-1, rows, t.cols as i64]);
        // Linear acts on the last dimension: the same embedding for every row.
        let mut e = if t.ego_in_rows {
            let ego_row = x.narrow(1, 0, 1).expand_as(&x);
            Tensor::cat(&[&x, &ego_row], 2)
        } else {
            x.shallow_clone()
        };
        for layer in &self.embedding {
            e = linear_forward(layer, &e).relu();
        }
        let ego = e.select(1, 0); // [B, F]
        let query = linear_forward(&self.query, &ego).view([-1, heads, 1, d]);
        // [B, R, F] → [B, H, R, d]: head h owns features h·d .. (h+1)·d.
        let split = |t: Tensor| t.view([-1, rows, heads, d]).permute([0, 2, 1, 3]);
        let key = split(linear_forward(&self.key, &e));
        let value = split(linear_forward(&self.value, &e));
        let scores = query.matmul(&key.transpose(-2, -1)) / (d as f64).sqrt(); // [B, H, 1, R]
        let absent = x.select(2, t.presence_column as i64).lt(0.5);
        // The ego is always attended, so every softmax has a finite entry.
        let _ = absent.narrow(1, 0, 1).fill_(0);
        let scores = scores.masked_fill(&absent.view([-1, 1, 1, rows]), f64::NEG_INFINITY);
        let mixed = scores
            .softmax(-1, Kind::Float)
            .matmul(&value)
            .reshape([-1, heads * d]); // heads concatenated in order
        (linear_forward(&self.output, &mixed) + ego) * 0.5
    }
}

enum Head {
    Plain(nn::Linear),
    Dueling {
        value: nn::Linear,
        advantage: nn::Linear,
    },
}

/// Q(s, ·) → `[B, actions]`. Variable names are [`QNetworkLayout::tensors`]'s.
pub struct QNetwork {
    layout: QNetworkLayout,
    attention: Option<EgoAttention>,
    blocks: Vec<(nn::Conv2D, nn::BatchNorm)>,
    hidden: Vec<nn::Linear>,
    head: Head,
}

impl QNetwork {
    pub fn new(path: nn::Path, layout: &QNetworkLayout) -> QNetwork {
        if let Err(e) = layout.check() {
            panic!("Q-network layout: {e}");
        }
        let attention = layout
            .attention
            .as_ref()
            .map(|torso| EgoAttention::new(&path, torso));
        let mut blocks = Vec::new();
        if let Some(conv) = &layout.conv {
            let mut in_channels = 1;
            for (i, &c) in conv.channels.iter().enumerate() {
                let conv_config = nn::ConvConfig {
                    padding: (CONV_KERNEL / 2) as i64,
                    // Batch norm subtracts the channel mean right after, so a bias would cancel.
                    bias: false,
                    ws_init: torch_default_init(in_channels * CONV_KERNEL * CONV_KERNEL),
                    ..Default::default()
                };
                let conv2d = nn::conv2d(
                    &path / format!("conv{i}"),
                    in_channels as i64,
                    c as i64,
                    CONV_KERNEL as i64,
                    conv_config,
                );
                let bn_config = nn::BatchNormConfig {
                    eps: BATCH_NORM_EPS,
                    // torch's BatchNorm2d starts at γ = 1, β = 0 (tch's default draws γ).
                    ws_init: Init::Const(1.0),
                    bs_init: Init::Const(0.0),
                    ..Default::default()
                };
                let bn = nn::batch_norm2d(&path / format!("bn{i}"), c as i64, bn_config);
                blocks.push((conv2d, bn));
                in_channels = c;
            }
        }
        let mut inputs = layout.features();
        let mut hidden = Vec::new();
        for (i, &h) in layout.hidden.iter().enumerate() {
            hidden.push(linear(&path / format!("l{i}"), inputs, h));
            inputs = h;
        }
        let head = if layout.dueling {
            Head::Dueling {
                value: linear(&path / "value", inputs, 1),
                advantage: linear(&path / "advantage", inputs, layout.actions),
            }
        } else {
            Head::Plain(linear(
                &path / "out",
                inputs,
                layout.actions * layout.quantiles,
            ))
        };
        QNetwork {
            layout: layout.clone(),
            attention,
            blocks,
            hidden,
            head,
        }
    }

    /// `obs` `[B, obs_dim]` → Q `[B, actions]`: with quantiles, their mean per action. `train`
    /// selects batch statistics (and updates the running ones) in batch norm; MLPs and
    /// ego-attention ignore it.
    pub fn forward_t(&self, obs: &Tensor, train: bool) -> Tensor {
        let out = self.head_output(obs, train);
        match self.layout.quantiles {
            1 => out,
            n => out
                .view([-1, self.layout.actions as i64, n as i64])
                .mean_dim(-1, false, Kind::Float),
        }
    }

    /// `obs` `[B, obs_dim]` → the return quantiles `[B, actions, quantiles]` (QR-DQN).
    pub fn forward_quantiles(&self, obs: &Tensor, train: bool) -> Tensor {
        let (actions, n) = (self.layout.actions as i64, self.layout.quantiles as i64);
        self.head_output(obs, train).view([-1, actions, n])
    }

    /// The head's outputs, `[B, actions · quantiles]`.
    fn head_output(&self, obs: &Tensor, train: bool) -> Tensor {
        let mut h = match &self.layout.conv {
            None => match &self.attention {
                None => obs.shallow_clone(),
                Some(attention) => attention.forward(obs),
            },
            Some(conv) => {
                let mut x = obs.view([-1, 1, conv.rows as i64, conv.cols as i64]);
                let pool = POOL_KERNEL as i64;
                for (conv2d, bn) in &self.blocks {
                    x = bn.forward_t(&conv2d.forward(&x), train).relu();
                    x = x.max_pool2d([pool, pool], [1, 1], [0, 0], [1, 1], false);
                }
                x.flatten(1, -1)
            }
        };
        for layer in &self.hidden {
            h = linear_forward(layer, &h).relu();
        }
        match &self.head {
            Head::Plain(out) => linear_forward(out, &h),
            Head::Dueling { value, advantage } => {
                dueling_aggregate(&linear_forward(value, &h), &linear_forward(advantage, &h))
            }
        }
    }

    pub fn layout(&self) -> &QNetworkLayout {
        &self.layout
    }
}

/// Q = V + A − mean_a(A): `value` `[B, 1]`, `advantage` `[B, actions]` → `[B, actions]`.
/// Subtracting the mean makes V and A identifiable (Wang et al. 2016, eq. 9).
pub fn dueling_aggregate(value: &Tensor, advantage: &Tensor) -> Tensor {
    advantage - advantage.mean_dim(-1, true, Kind::Float) + value
}

/// y = r + discount·(1 − terminated)·next_value, `[B]`, with each row's own discount γ^m (γ for
/// one-step rows, fewer powers for n-step rows cut by the episode's end). `truncated` is
/// ignored on purpose: a time-limit cut still bootstraps.
pub fn td_target(batch: &Batch, next_value: &Tensor) -> Tensor {
    let not_done = 1.0 - &batch.terminated;
    next_value * not_done * &batch.discount + &batch.rewards
}

/// max_a Q'(s', a) (DQN), `[B]`, without grad.
pub fn max_next_value(target: &QNetwork, next_obs: &Tensor) -> Tensor {
    tch::no_grad(|| target.forward_t(next_obs, false).amax(-1, false))
}

/// Q'(s', argmax_a Q(s', a)) (Double DQN): the online net picks, the target net values,
/// `[B]`, without grad.
pub fn double_next_value(online: &QNetwork, target: &QNetwork, next_obs: &Tensor) -> Tensor {
    tch::no_grad(|| {
        let best = online.forward_t(next_obs, false).argmax(-1, true);
        target
            .forward_t(next_obs, false)
            .gather(-1, &best, false)
            .squeeze_dim(-1)
    })
}

/// Per-row loss of the TD error δ: MSE δ², or Huber δ²/2 for |δ| ≤ d and d·(|δ| − d/2)
/// beyond (torch's `huber_loss`).
pub fn elementwise_loss(td: &Tensor, loss: QLoss, huber_delta: f64) -> Tensor {
    match loss {
        QLoss::Mse => td.square(),
        QLoss::Huber => {
            let abs = td.abs();
            let quadratic = td.square() * 0.5;
            let linear = (&abs - 0.5 * huber_delta) * huber_delta;
            quadratic.where_self(&abs.le(huber_delta), &linear)
        }
    }
}

/// Scales the gradients of `vars` so their global L2 norm is at most `max_norm` (as torch's
/// `clip_grad_norm_`: factor max/(norm + 1e-6) when below 1) and returns the norm before.
pub fn clip_grad_norm(vars: &[Tensor], max_norm: f64) -> f64 {
    tch::no_grad(|| {
        let grads: Vec<Tensor> = vars
            .iter()
            .map(|v| v.grad())
            .filter(|g| g.defined())
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.norm()).collect();
        let total = scalar(&Tensor::stack(&norms, 0).norm());
        let factor = max_norm / (total + 1e-6);
        if factor < 1.0 {
            for mut g in grads {
                let _ = g.g_mul_scalar_(factor);
            }
        }
        total
    })
}

/// Flat weights of `vs` in the order of `layout.tensors()` (what the actors read).
pub fn export_flat(vs: &nn::VarStore, layout: &QNetworkLayout) -> Vec<f32> {
    let vars = vs.variables();
    let tensors = layout.tensors();
    let total = tensors
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    let mut out = vec![0f32; total];
    let mut at = 0;
    for (name, shape) in tensors {
        let t = vars
            .get(&name)
            .unwrap_or_else(|| panic!("Q-network lacks tensor {name}"));
        let size: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        assert_eq!(size, shape, "tensor {name}");
        let n = t.numel();
        t.copy_data(&mut out[at..at + n], n);
        at += n;
    }
    out
}

/// Name prefix of the averaged Q-network's tensors in a checkpoint.
pub const Q_AVERAGE_PREFIX: &str = "q_average";

/// Q̄, a Polyak average of the online net that evaluation judges (`q_average_tau` > 0).
pub struct AveragedQ {
    pub vs: nn::VarStore,
    net: QNetwork,
    tau: f64,
}

/// The online Q-network, its target copy, the Adam optimiser and the settings every DQN-family
/// update uses.
pub struct QNets {
    pub online_vs: nn::VarStore,
    pub online: QNetwork,
    pub target_vs: nn::VarStore,
    pub target: QNetwork,
    pub average: Option<AveragedQ>,
    opt: Adam,
    loss: QLoss,
    huber_delta: f64,
    max_grad_norm: f64,
    target_update: TargetUpdate,
    device: Device,
}

impl QNets {
    /// The optimiser's learning rate at `factor` × its configured value.
    pub fn scale_lr(&mut self, factor: f64) {
        self.opt.scale_lr(factor);
    }

    /// Builds both nets from `layout` (the target starts as an exact copy).
    pub fn new(config: &QLearningConfig, layout: &QNetworkLayout, device: Device) -> QNets {
        let online_vs = nn::VarStore::new(device);
        let online = QNetwork::new(online_vs.root(), layout);
        let mut target_vs = nn::VarStore::new(device);
        let target = QNetwork::new(target_vs.root(), layout);
        let built: BTreeSet<String> = online_vs.variables().into_keys().collect();
        let described: BTreeSet<String> = layout.tensors().into_iter().map(|(n, _)| n).collect();
        assert_eq!(built, described, "Q-network variables vs its layout");
        hard_update(&mut target_vs, &online_vs);
        target_vs.freeze();
        let average = (config.q_average_tau > 0.0).then(|| {
            let mut vs = nn::VarStore::new(device);
            let net = QNetwork::new(vs.root(), layout);
            hard_update(&mut vs, &online_vs);
            vs.freeze();
            AveragedQ {
                vs,
                net,
                tau: config.q_average_tau,
            }
        });
        let opt = Adam::new(&online_vs, config.lr, "Q-network");
        QNets {
            online_vs,
            online,
            target_vs,
            target,
            average,
            opt,
            loss: config.loss,
            huber_delta: config.huber_delta,
            max_grad_norm: config.max_grad_norm,
            target_update: TargetUpdate::new(config.tau, config.target_update_every),
            device,
        }
    }

    /// Q(s, a) of the batch's actions, `[B]`, with grad (batch norm in training mode).
    pub fn taken_q(&self, batch: &Batch) -> Tensor {
        let actions = batch.actions.to_kind(Kind::Int64);
        self.online
            .forward_t(&batch.obs, true)
            .gather(-1, &actions, false)
            .squeeze_dim(-1)
    }

    /// IS-weighted mean of the per-row loss: mean(w · ℓ(q − y)). Returns the loss and the TD
    /// errors q − y.
    pub fn td_loss(&self, q: &Tensor, y: &Tensor, weights: &Tensor) -> (Tensor, Tensor) {
        let td = q - y;
        let loss = (elementwise_loss(&td, self.loss, self.huber_delta) * weights).mean(None);
        (loss, td)
    }

    /// One Adam step on `loss` with the gradient norm clipped (when configured). Returns the
    /// gradient norm before clipping (NaN when clipping is off: not computed).
    pub fn step(&mut self, loss: &Tensor) -> f64 {
        self.opt.zero_grad();
        loss.backward();
        let norm = if self.max_grad_norm > 0.0 {
            clip_grad_norm(&self.online_vs.trainable_variables(), self.max_grad_norm)
        } else {
            f64::NAN
        };
        self.opt.step();
        norm
    }

    /// After update number `n`: Polyak every update, or a hard copy when `n` is a multiple of
    /// the sync period.
    pub fn update_target(&mut self, n: u64) {
        match self.target_update {
            TargetUpdate::Polyak(tau) => polyak_update(&mut self.target_vs, &self.online_vs, tau),
            TargetUpdate::HardEvery(every) => {
                if n.is_multiple_of(every) {
                    hard_update(&mut self.target_vs, &self.online_vs);
                }
            }
        }
    }

    /// Q̄ ← (1 − τ̄)·Q̄ + τ̄·Q, after every update (nothing when averaging is off).
    pub fn update_average(&mut self) {
        if let Some(average) = &mut self.average {
            polyak_update(&mut average.vs, &self.online_vs, average.tau);
        }
    }

    /// Q(s, ·) of the online net with running statistics, `[B, actions]`, without grad.
    pub fn q_values(&self, obs: &Tensor) -> Tensor {
        tch::no_grad(|| self.online.forward_t(&obs.to_device(self.device), false))
    }

    /// The greedy action index as a float, `[B, 1]`.
    pub fn greedy(&self, obs: &Tensor) -> Tensor {
        self.q_values(obs).argmax(-1, true).to_kind(Kind::Float)
    }

    pub fn policy_flat(&self) -> Vec<f32> {
        export_flat(&self.online_vs, self.online.layout())
    }

    /// Q̄'s flat weights when averaging, else the online net's.
    pub fn evaluated_policy_flat(&self) -> Vec<f32> {
        match &self.average {
            Some(average) => export_flat(&average.vs, average.net.layout()),
            None => self.policy_flat(),
        }
    }

    /// The checkpoint prefix of the evaluated net: "q_average" or "q".
    pub fn policy_prefix(&self) -> &'static str {
        match self.average {
            Some(_) => Q_AVERAGE_PREFIX,
            None => "q",
        }
    }

    /// `[obs_dim, hidden..., actions]`: a summary; the layout is the full description.
    pub fn layer_sizes(&self) -> Vec<usize> {
        let l = self.online.layout();
        [&[l.obs_dim][..], &l.hidden, &[l.actions]].concat()
    }

    /// The metrics every DQN-family update reports (CleanRL's names) and |δ| per row.
    pub fn report(
        &self,
        loss: &Tensor,
        q: &Tensor,
        td: &Tensor,
        grad_norm: f64,
    ) -> super::UpdateOut {
        let (q_mean, td_errors) = tch::no_grad(|| {
            (
                scalar(&q.mean(None)),
                Vec::<f32>::try_from(&td.abs()).expect("td errors"),
            )
        });
        let mut metrics = vec![
            ("losses/td_loss", scalar(loss)),
            ("losses/q_values", q_mean),
        ];
        if !grad_norm.is_nan() {
            metrics.push(("losses/grad_norm", grad_norm));
        }
        super::UpdateOut {
            metrics,
            td_errors: Some(td_errors),
        }
    }

    pub fn var_stores(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut stores = vec![("q", &self.online_vs), ("q_target", &self.target_vs)];
        if let Some(average) = &self.average {
            stores.push((Q_AVERAGE_PREFIX, &average.vs));
        }
        stores
    }

    pub fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut nn::VarStore)> {
        let mut stores = vec![
            ("q", &mut self.online_vs),
            ("q_target", &mut self.target_vs),
        ];
        if let Some(average) = &mut self.average {
            stores.push((Q_AVERAGE_PREFIX, &mut average.vs));
        }
        stores
    }

    pub fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        vec![("q", &self.opt)]
    }

    pub fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![("q", &mut self.opt)]
    }
}

/// The Q-network layout of `config` for these dims; panics with the configuration error when
/// they do not fit (the learner checks [`shmrl_proto::layout::PolicyLayout::for_algorithm`]
/// before building).
pub(crate) fn layout_for(
    config: &shmrl_proto::config::AlgorithmConfig,
    obs_dim: usize,
    actions: usize,
) -> QNetworkLayout {
    use shmrl_proto::layout::PolicyLayout;
    match PolicyLayout::for_algorithm(config, obs_dim, actions) {
        Ok(PolicyLayout::QNetwork(q)) => q,
        Ok(other) => panic!("{} is not a Q-learner: {}", config.name(), other.describe()),
        Err(e) => panic!("{e}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algorithms::test_util::{batch, q_config, set_var};

    fn vec(t: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(t.reshape([-1])).unwrap()
    }

    fn linear_layout(obs_dim: usize, actions: usize) -> QNetworkLayout {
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
    fn dueling_aggregation_by_hand() {
        let value = Tensor::from_slice(&[1.0f32, -2.0]).view([2, 1]);
        let advantage = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 0.0, 0.0, 6.0]).view([2, 3]);
        // Row 0: mean A = 2 → [−1, 0, 1] + 1; row 1: mean 2 → [−2, −2, 4] − 2.
        assert_eq!(
            vec(&dueling_aggregate(&value, &advantage)),
            [0.0, 1.0, 2.0, -4.0, -4.0, 2.0]
        );
    }

    #[test]
    fn huber_and_mse_by_hand() {
        let td = Tensor::from_slice(&[0.5f32, -2.0, 3.0]);
        assert_eq!(
            vec(&elementwise_loss(&td, QLoss::Mse, 1.0)),
            [0.25, 4.0, 9.0]
        );
        // δ = 1: |0.5| ≤ 1 → 0.125; 2 → 1·(2 − 0.5); 3 → 1·(3 − 0.5).
        assert_eq!(
            vec(&elementwise_loss(&td, QLoss::Huber, 1.0)),
            [0.125, 1.5, 2.5]
        );
        // δ = 2: 0.5 and −2 are inside (0.125, 2); 3 → 2·(3 − 1).
        assert_eq!(
            vec(&elementwise_loss(&td, QLoss::Huber, 2.0)),
            [0.125, 2.0, 4.0]
        );
    }

    #[test]
    fn td_target_bootstraps_truncated_but_not_terminated_rows() {
        // Rows: terminated; truncated; neither. next_value = [10, 10, 10], γ = 0.5.
        let b = batch(
            &[
                (&[0.0], &[0.0], 1.0, &[0.0], 1.0, 0.0),
                (&[0.0], &[0.0], 2.0, &[0.0], 0.0, 1.0),
                (&[0.0], &[0.0], 3.0, &[0.0], 0.0, 0.0),
            ],
            0.5,
        );
        let y = td_target(&b, &Tensor::from_slice(&[10.0f32, 10.0, 10.0]));
        assert_eq!(vec(&y), [1.0, 7.0, 8.0]);
    }

    #[test]
    fn td_target_bootstraps_with_each_rows_discount() {
        // n-step rows: a full 3-step row (γ³ = 0.125 for γ = 0.5), a 1-step row cut by a
        // truncation (γ = 0.5) and a 2-step terminated one (no bootstrap whatever its
        // discount). next_value = [8, 6, 100].
        let mut b = batch(
            &[
                (&[0.0], &[0.0], 2.75, &[0.0], 0.0, 0.0),
                (&[0.0], &[0.0], 5.0, &[0.0], 0.0, 1.0),
                (&[0.0], &[0.0], 6.5, &[0.0], 1.0, 0.0),
            ],
            0.0,
        );
        b.discount = Tensor::from_slice(&[0.125f32, 0.5, 0.25]);
        let y = td_target(&b, &Tensor::from_slice(&[8.0f32, 6.0, 100.0]));
        // 2.75 + 0.125·8, 5 + 0.5·6, 6.5
        assert_eq!(vec(&y), [3.75, 8.0, 6.5]);
    }

    #[test]
    fn is_weights_scale_each_rows_loss_and_gradient() {
        // Q(s) = W·s + b over 1 input and 2 actions; W = [[1], [−1]], b = [0, 0]; discount 0 and
        // next values 0: y = r.
        let c = q_config("name = \"dqn\"\nmax_grad_norm = 0.0");
        let nets = QNets::new(&c, &linear_layout(1, 2), Device::Cpu);
        set_var(&nets.online_vs, "out.weight", &[1.0, -1.0]);
        set_var(&nets.online_vs, "out.bias", &[0.0, 0.0]);
        let mut b = batch(
            &[
                (&[2.0], &[0.0], 1.0, &[0.0], 0.0, 0.0), // Q = 2, δ = 1
                (&[1.0], &[1.0], 1.0, &[0.0], 0.0, 0.0), // Q = −1, δ = −2
                (&[3.0], &[1.0], 0.0, &[0.0], 0.0, 0.0), // Q = −3, δ = −3
            ],
            0.0,
        );
        b.weights = Tensor::from_slice(&[2.0f32, 0.5, 0.0]);
        let q = nets.taken_q(&b);
        assert_eq!(vec(&q), [2.0, -1.0, -3.0]);
        let y = td_target(&b, &Tensor::zeros([3], (Kind::Float, Device::Cpu)));
        let (loss, td) = nets.td_loss(&q, &y, &b.weights);
        assert_eq!(vec(&td), [1.0, -2.0, -3.0]);
        // mean(w·δ²) = (2·1 + 0.5·4 + 0·9)/3
        assert!((scalar(&loss) - 4.0 / 3.0).abs() < 1e-6);
        loss.backward();
        // ∂L/∂b_a = (1/B)·Σ_i w_i·2·δ_i·[a_i = a]: action 0 ← row 0 only; action 1 ← row 1
        // (row 2 has weight 0 and adds nothing).
        let grad = vec(&nets.online_vs.variables()["out.bias"].grad());
        assert!((grad[0] - 2.0 * 2.0 * 1.0 / 3.0).abs() < 1e-6, "{grad:?}");
        assert!((grad[1] - 0.5 * 2.0 * -2.0 / 3.0).abs() < 1e-6, "{grad:?}");
    }

    #[test]
    fn grad_clipping_bounds_the_global_norm() {
        let c = q_config("name = \"dqn\"");
        let layout = QNetworkLayout {
            hidden: vec![8],
            ..linear_layout(3, 4)
        };
        let nets = QNets::new(&c, &layout, Device::Cpu);
        let obs = Tensor::randn([16, 3], (Kind::Float, Device::Cpu)) * 10.0;
        let vars = nets.online_vs.trainable_variables();
        let norm_of_grads = || {
            let sq: f64 = vars
                .iter()
                .map(|v| scalar(&v.grad().square().sum(Kind::Double)))
                .sum();
            sq.sqrt()
        };
        let loss = nets.online.forward_t(&obs, true).square().sum(Kind::Float) * 100.0;
        loss.backward();
        let before = norm_of_grads();
        assert!(before > 1.0, "{before}");
        let reported = clip_grad_norm(&vars, 0.5);
        assert!(
            (reported - before).abs() < 1e-3 * before,
            "{reported} vs {before}"
        );
        let after = norm_of_grads();
        assert!((after - 0.5).abs() < 1e-4, "clipped norm {after}");
        // A norm already below the bound is left alone.
        let again = clip_grad_norm(&vars, 10.0);
        assert!((again - after).abs() < 1e-6 && (norm_of_grads() - after).abs() < 1e-9);
    }

    #[test]
    fn hard_sync_every_n_and_polyak_every_update() {
        let b = batch(&[(&[1.0, -1.0], &[2.0], 1.0, &[0.5, 0.5], 0.0, 0.0)], 0.99);
        let flat = |vs: &nn::VarStore| export_flat(vs, &linear_layout(2, 3));

        let mut c = q_config("name = \"dqn\"\ntarget_update_every = 3");
        c.lr = 0.1;
        let mut nets = QNets::new(&c, &linear_layout(2, 3), Device::Cpu);
        assert_eq!(
            flat(&nets.target_vs),
            flat(&nets.online_vs),
            "targets start as copies"
        );
        let mut changed_on = Vec::new();
        for n in 1..=7u64 {
            let before = flat(&nets.target_vs);
            let q = nets.taken_q(&b);
            let (loss, _) = nets.td_loss(&q, &Tensor::from_slice(&[5.0f32]), &b.weights);
            nets.step(&loss);
            nets.update_target(n);
            if flat(&nets.target_vs) != before {
                changed_on.push(n);
                assert_eq!(flat(&nets.target_vs), flat(&nets.online_vs), "exact copy");
            }
        }
        assert_eq!(changed_on, [3, 6]);

        let mut c = q_config("name = \"dqn\"\ntarget_update_every = 0\ntau = 0.25");
        c.lr = 0.1;
        let mut nets = QNets::new(&c, &linear_layout(2, 3), Device::Cpu);
        let target0 = flat(&nets.target_vs);
        let q = nets.taken_q(&b);
        let (loss, _) = nets.td_loss(&q, &Tensor::from_slice(&[5.0f32]), &b.weights);
        nets.step(&loss);
        nets.update_target(1);
        let online = flat(&nets.online_vs);
        assert_ne!(online, target0, "the online net moved");
        for ((t, o), t0) in flat(&nets.target_vs).iter().zip(&online).zip(&target0) {
            assert!((t - (0.25 * o + 0.75 * t0)).abs() < 1e-6);
        }
    }

    #[test]
    fn cnn_names_shapes_and_batch_norm_modes() {
        let layout = QNetworkLayout {
            obs_dim: 35,
            conv: Some(shmrl_proto::layout::ConvTorso {
                rows: 7,
                cols: 5,
                channels: vec![3, 4],
            }),
            attention: None,
            hidden: vec![6],
            dueling: true,
            actions: 5,
            quantiles: 1,
        };
        let c = q_config("name = \"dueling-dqn\"");
        let nets = QNets::new(&c, &layout, Device::Cpu);
        let mut names: Vec<String> = nets.online_vs.variables().into_keys().collect();
        names.sort();
        assert!(names.contains(&"bn1.running_var".to_string()), "{names:?}");
        // 7×5 → 5×3 → 3×1 after two blocks, 4 channels: 12 features.
        assert_eq!(nets.online_vs.variables()["l0.weight"].size(), [6, 12]);
        let obs = Tensor::randn([9, 35], (Kind::Float, Device::Cpu)) * 3.0 + 1.0;
        let mean = || vec(&nets.online_vs.variables()["bn0.running_mean"]);
        assert_eq!(nets.q_values(&obs).size(), [9, 5]);
        assert_eq!(
            mean(),
            [0.0; 3],
            "eval mode leaves running statistics alone"
        );
        assert_eq!(nets.online.forward_t(&obs, true).size(), [9, 5]);
        assert_ne!(mean(), [0.0; 3], "train mode updates them");
        assert_eq!(
            vec(&nets.greedy(&obs)),
            vec(&nets.q_values(&obs).argmax(-1, false).to_kind(Kind::Float))
        );
        let count = shmrl_proto::layout::PolicyLayout::QNetwork(layout).parameter_count();
        assert_eq!(nets.policy_flat().len(), count);
    }
}
