//! Topology configuration (TOML): what to run, how many processes, where to pin them, and the
//! algorithm's hyperparameters. Every field has a documented default; unknown fields and
//! out-of-range values are refused with the field's path, the value and what was expected.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A config section whose every field has a default, written beside the field as
/// `pub name: Type = value,`: the struct gets `#[serde(default)]` and an `impl Default` of
/// exactly those values, so a key left out reads as its default.
macro_rules! section {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $($(#[$field_meta:meta])* pub $field:ident: $ty:ty = $value:expr,)*
        }
    ) => {
        $(#[$meta])*
        #[serde(default)]
        pub struct $name {
            $($(#[$field_meta])* pub $field: $ty,)*
        }

        impl Default for $name {
            fn default() -> Self {
                $name {
                    $($field: $value,)*
                }
            }
        }
    };
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read topology {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("topology {path}: {message}")]
    Parse { path: String, message: String },
    #[error("field `{field}`: value {value}, expected {expected}")]
    Invalid {
        field: String,
        value: String,
        expected: String,
    },
    #[error("--set {assignment}: {message}")]
    Override { assignment: String, message: String },
}

/// Longest n-step return: beyond it γ^n is tiny for any usual γ and the actors keep n steps
/// per env.
pub const MAX_N_STEP: usize = 100;

/// Ok when `ok`, else [`invalid`]'s error for `field`.
fn require(
    ok: bool,
    field: &str,
    value: impl std::fmt::Display,
    expected: &str,
) -> Result<(), ConfigError> {
    match ok {
        true => Ok(()),
        false => Err(invalid(field, value, expected)),
    }
}

fn invalid(field: &str, value: impl std::fmt::Display, expected: &str) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_string(),
        value: value.to_string(),
        expected: expected.to_string(),
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Topology {
    pub run: RunConfig,
    pub env: EnvSection,
    pub algorithm: AlgorithmConfig,
    #[serde(default)]
    pub actors: ActorsConfig,
    #[serde(default)]
    pub replay: ReplayConfig,
    #[serde(default)]
    pub learner: LearnerConfig,
    /// The hosts of a run that spans machines, by name (none: every process on this host;
    /// docs/hosts.md).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub hosts: crate::hosts::Hosts,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Name used in run ids (`<name>-<seed>-<time>`).
    pub name: String,
    /// Root seed; every random stream derives from it, the process role and its index.
    #[serde(default = "RunConfig::default_seed")]
    pub seed: u64,
    /// Stop once the learner has done this many updates (0 = no limit).
    #[serde(default)]
    pub learner_updates: u64,
    /// Stop once the actors have stepped this many transitions in total (0 = no limit).
    #[serde(default)]
    pub env_steps: u64,
    /// Safety cap: stop training after this many seconds (0 = no cap). A run it stops is
    /// reported as short of its budget (`budget_reached: false` in summary.json).
    #[serde(default)]
    pub max_train_seconds: u64,
    /// Episodes of the final evaluation of the best checkpoint (seeds disjoint from training).
    #[serde(default = "RunConfig::default_final_eval_episodes")]
    pub final_eval_episodes: u32,
    /// Lock-step rounds, so that one seed gives byte-identical checkpoints on the CPU: the
    /// replay server inserts the r-th chunk of every actor together, in actor order, and
    /// serves no batch beyond the updates those rows earn; each actor steps its next chunk
    /// only with the weights of every update its last one earned (`shmrl run --deterministic`;
    /// docs/design.md, "Deterministic mode").
    #[serde(default)]
    pub deterministic: bool,
    /// Deterministic mode: env steps between the consistent cuts a killed run resumes from
    /// (the replay server's buffer, the learner's training state and every actor's place in its
    /// action log, all at one round's end; 0 = none, so such a run cannot be resumed).
    #[serde(default = "RunConfig::default_deterministic_cut_every")]
    pub deterministic_cut_every: u64,
}

impl RunConfig {
    fn default_seed() -> u64 {
        1
    }
    fn default_deterministic_cut_every() -> u64 {
        20_000
    }
    fn default_final_eval_episodes() -> u32 {
        100
    }
}

/// The env's id plus its own parameters, which the env crate parses (and validates).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EnvSection {
    pub id: String,
    #[serde(flatten)]
    pub params: toml::Table,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "kebab-case")]
pub enum AlgorithmConfig {
    Ddpg(DdpgConfig),
    Td3(Td3Config),
    DdpgDqnClipped(DdpgDqnClippedConfig),
    Dqn(QLearningConfig),
    DoubleDqn(QLearningConfig),
    DuelingDqn(QLearningConfig),
    MunchausenDqn(QLearningConfig),
    QrDqn(QLearningConfig),
}

impl AlgorithmConfig {
    pub fn name(&self) -> &'static str {
        match self {
            AlgorithmConfig::Ddpg(_) => "ddpg",
            AlgorithmConfig::Td3(_) => "td3",
            AlgorithmConfig::DdpgDqnClipped(_) => "ddpg-dqn-clipped",
            AlgorithmConfig::Dqn(_) => "dqn",
            AlgorithmConfig::DoubleDqn(_) => "double-dqn",
            AlgorithmConfig::DuelingDqn(_) => "dueling-dqn",
            AlgorithmConfig::MunchausenDqn(_) => "munchausen-dqn",
            AlgorithmConfig::QrDqn(_) => "qr-dqn",
        }
    }
    /// The algorithm's family with the settings its members share.
    pub fn family(&self) -> AlgorithmFamily<'_> {
        match self {
            AlgorithmConfig::Ddpg(c) => AlgorithmFamily::ActorCritic(c.shared()),
            AlgorithmConfig::Td3(c) => AlgorithmFamily::ActorCritic(c.shared()),
            AlgorithmConfig::DdpgDqnClipped(c) => AlgorithmFamily::ActorCritic(c.shared()),
            AlgorithmConfig::Dqn(c)
            | AlgorithmConfig::DoubleDqn(c)
            | AlgorithmConfig::DuelingDqn(c)
            | AlgorithmConfig::MunchausenDqn(c)
            | AlgorithmConfig::QrDqn(c) => AlgorithmFamily::QLearning(c),
        }
    }
    /// Hidden sizes of the policy the actors run (a Q-learner's dense `hidden` layers).
    pub fn actor_hidden(&self) -> &[usize] {
        match self.family() {
            AlgorithmFamily::ActorCritic(ac) => ac.actor_hidden,
            AlgorithmFamily::QLearning(q) => &q.hidden,
        }
    }
    /// The discount γ of the TD targets.
    pub fn gamma(&self) -> f64 {
        match self.family() {
            AlgorithmFamily::ActorCritic(ac) => ac.gamma,
            AlgorithmFamily::QLearning(q) => q.gamma,
        }
    }
    /// Steps per n-step return (`algorithm.n_step`, ≥ 1).
    pub fn n_step(&self) -> usize {
        match self.family() {
            AlgorithmFamily::ActorCritic(ac) => ac.n_step,
            AlgorithmFamily::QLearning(q) => q.n_step,
        }
    }
    /// The Q-learning settings of a DQN-family algorithm (discrete actions); `None` for the
    /// actor–critic algorithms (continuous actions).
    pub fn q_learning(&self) -> Option<&QLearningConfig> {
        match self {
            AlgorithmConfig::Dqn(c)
            | AlgorithmConfig::DoubleDqn(c)
            | AlgorithmConfig::DuelingDqn(c)
            | AlgorithmConfig::MunchausenDqn(c)
            | AlgorithmConfig::QrDqn(c) => Some(c),
            _ => None,
        }
    }
}

/// Critic shape: one MLP over `[obs, action]`, or the notebook's separate state and action
/// towers whose outputs are concatenated and fed to a head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum CriticShape {
    Concat {
        hidden: Vec<usize>,
        /// LayerNorm (with its affine gain and bias) after every hidden Linear, before the
        /// ReLU: keeps the critic's features at one scale while its targets move.
        #[serde(default)]
        layer_norm: bool,
    },
    TwoTower {
        state_tower: Vec<usize>,
        action_tower: Vec<usize>,
        head: Vec<usize>,
    },
}

impl Default for CriticShape {
    fn default() -> Self {
        CriticShape::Concat {
            hidden: vec![256, 256],
            layer_norm: false,
        }
    }
}

/// Continuous-action actor–critics or discrete-action Q-learners, each with what its members
/// share.
#[derive(Debug, Clone, Copy)]
pub enum AlgorithmFamily<'a> {
    ActorCritic(ActorCriticShared<'a>),
    QLearning(&'a QLearningConfig),
}

/// What DDPG, TD3 and the clipped variant share, read from any of their configs by `shared()`.
#[derive(Debug, Clone, Copy)]
pub struct ActorCriticShared<'a> {
    pub actor_hidden: &'a [usize],
    pub critic: &'a CriticShape,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub gamma: f64,
    pub n_step: usize,
    pub tau: f64,
    pub hard_update_every: u64,
    pub actor_output_init: f64,
    pub actor_preactivation_l2: f64,
    pub actor_average_tau: f64,
}

/// An actor–critic's config section: the fields of [`ActorCriticShared`] (same keys, same
/// defaults in every actor–critic, documented here once) followed by the algorithm's own.
macro_rules! actor_critic_section {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $($(#[$field_meta:meta])* pub $field:ident: $ty:ty = $value:expr,)*
        }
    ) => {
        section! {
            $(#[$meta])*
            pub struct $name {
                /// Hidden sizes of the actor (ReLU), followed by a tanh head.
                pub actor_hidden: Vec<usize> = vec![256, 256],
                /// The critic the actor follows (TD3: each of the twins).
                pub critic: CriticShape = CriticShape::default(),
                pub actor_lr: f64 = 1e-3,
                pub critic_lr: f64 = 1e-3,
                pub gamma: f64 = 0.99,
                /// Rewards summed per transition row (n-step returns, computed by the actors;
                /// the target bootstraps with γ^m from m ≤ n steps later). 1 = one-step TD.
                pub n_step: usize = 1,
                /// Polyak factor of the target networks after every eligible update (ignored
                /// when hard copies are set).
                pub tau: f64 = 0.005,
                /// Copy the online networks into the targets every N updates instead of Polyak
                /// (0 = Polyak; the HalfCheetah report's clipped variant: 800).
                pub hard_update_every: u64 = 0,
                /// The actor's last layer is drawn from U(±init): keeps first actions near zero
                /// (DDPG paper).
                pub actor_output_init: f64 = 3e-3,
                /// Weight of `mean(pre_tanh²)` in the actor loss: keeps the tanh head out of
                /// saturation, where its gradient vanishes and a saturated policy cannot recover
                /// (0 = off).
                pub actor_preactivation_l2: f64 = 0.0,
                /// τ̄ of the evaluated policy: after every actor step μ̄ ← (1 − τ̄)·μ̄ + τ̄·μ, and
                /// evaluation, checkpoints' policy and `shmrl eval` use μ̄ while the actors
                /// explore with μ. 0 (default) evaluates μ itself.
                pub actor_average_tau: f64 = 0.0,
                $($(#[$field_meta])* pub $field: $ty = $value,)*
            }
        }

        impl $name {
            /// The fields every actor–critic shares.
            pub fn shared(&self) -> ActorCriticShared<'_> {
                ActorCriticShared {
                    actor_hidden: &self.actor_hidden,
                    critic: &self.critic,
                    actor_lr: self.actor_lr,
                    critic_lr: self.critic_lr,
                    gamma: self.gamma,
                    n_step: self.n_step,
                    tau: self.tau,
                    hard_update_every: self.hard_update_every,
                    actor_output_init: self.actor_output_init,
                    actor_preactivation_l2: self.actor_preactivation_l2,
                    actor_average_tau: self.actor_average_tau,
                }
            }
        }
    };
}

actor_critic_section! {
    /// DDPG (Lillicrap et al. 2015) with Gymnasium's terminated/truncated split.
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct DdpgConfig {}
}

actor_critic_section! {
    /// TD3 (Fujimoto et al. 2018): twin critics, clipped double-Q target, target policy smoothing,
    /// delayed actor and target updates.
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Td3Config {
        /// Actor and target updates happen every `policy_delay` critic updates.
        pub policy_delay: u64 = 2,
        /// σ of the smoothing noise added to the target action (action units, [-1, 1] scale).
        pub target_noise: f64 = 0.2,
        pub target_noise_clip: f64 = 0.5,
    }
}

actor_critic_section! {
    /// The HalfCheetah report's "clipped double Q" DDPG: a DDPG actor and critic plus a separate
    /// state–action Q network; both critics regress to `r + γ·(1 − terminated)·min(Q'(s', a'),
    /// Q_dqn'(s', a'))` with `a'` the target actor's action plus clipped Gaussian noise; the actor
    /// follows the DDPG critic (`critic`) only.
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct DdpgDqnClippedConfig {
        /// The separate Q network (absent → the critic's shape).
        pub q_network: Option<CriticShape> = None,
        /// Learning rate of the Q network (absent → `critic_lr`).
        pub q_lr: Option<f64> = None,
        /// σ of the Gaussian noise on the target action `a'` (action units).
        pub target_noise: f64 = 0.2,
        /// The noise is clipped to ±this; `a'` is then clamped to [−1, 1].
        pub target_noise_clip: f64 = 0.5,
    }
}

impl DdpgDqnClippedConfig {
    pub fn q_network_shape(&self) -> &CriticShape {
        self.q_network.as_ref().unwrap_or(&self.critic)
    }
    pub fn q_learning_rate(&self) -> f64 {
        self.q_lr.unwrap_or(self.critic_lr)
    }
}

section! {
    /// The DQN family over discrete actions: `dqn` (Mnih et al. 2015), `double-dqn` (van Hasselt,
    /// Guez & Silver 2016: the online net picks the next action, the target net values it) and
    /// `dueling-dqn` (Wang et al. 2016: value and mean-subtracted advantage heads, with the Double
    /// DQN target as in that paper) and `munchausen-dqn` (Vieillard, Pietquin & Geist 2020: a
    /// softmax policy's entropy-regularised target plus the scaled log-policy of the taken action
    /// added to the reward) and `qr-dqn` (Dabney et al. 2018: `quantiles` return quantiles per
    /// action regressed with the quantile Huber loss; Q is their mean). Defaults are the intersection tutorial's (docs/design.md, third
    /// origin) where it gives them: MLP 1024-512, lr 1e-3, γ 0.99, target sync every 10 updates.
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct QLearningConfig {
        /// "mlp": dense layers over the flat observation; "cnn": conv blocks over the observation
        /// as a one-channel `obs_shape` image, then the dense layers; "ego-attention": the
        /// observation as `obs_shape` = vehicles × features (row 0 the ego), each row embedded by a
        /// shared MLP, the ego's embedding attending over all present rows, then the dense layers.
        pub network: QNetworkKind = QNetworkKind::default(),
        /// Dense hidden layers (ReLU after each), after the conv blocks for "cnn" or the attention
        /// for "ego-attention" (whose Social Attention configuration uses [64, 64]).
        pub hidden: Vec<usize> = vec![1024, 512],
        /// Output channels of each conv block (3×3 conv, padding 1 → batch norm → ReLU → 3×3
        /// stride-1 max-pool). Three blocks over 15×7 leave 9×1 per channel.
        pub cnn_channels: Vec<usize> = vec![32, 64, 64],
        /// `[rows, cols]` of the observation for "cnn" (row-major; rows × cols = observation size,
        /// checked when the run starts). Intersection: 15 vehicles × 7 features.
        pub obs_shape: Vec<usize> = vec![15, 7],
        /// "ego-attention": the embedding MLP every vehicle row goes through (ReLU after each layer,
        /// the last included). Its last width is the attention's feature size.
        // rl-agents' `ego_attention_2h` for the intersection: embedding [64, 64], 2 heads.
        pub attention_embedding: Vec<usize> = vec![64, 64],
        /// "ego-attention": attention heads; they split the feature size (the last
        /// `attention_embedding` width) evenly, so they must divide it.
        pub attention_heads: usize = 2,
        /// "ego-attention": the column of `obs_shape` holding presence (1 = a vehicle, 0 = an empty
        /// row); rows with presence < 0.5 are left out of the attention (the ego never is).
        pub attention_presence_column: usize = 0,
        /// "ego-attention": embed every row together with the ego's row (`2·cols` inputs), so each
        /// vehicle's features can say how it stands to the ego; false = rl-agents' network.
        pub attention_ego_in_rows: bool = false,
        pub lr: f64 = 1e-3,
        pub gamma: f64 = 0.99,
        /// Rewards summed per transition row (n-step returns, computed by the actors; the target
        /// bootstraps with γ^m from m ≤ n steps later). 1 = one-step TD.
        pub n_step: usize = 1,
        /// Copy the online net into the target every N updates (0 = Polyak with `tau` after
        /// every update).
        pub target_update_every: u64 = 10,
        pub tau: f64 = 0.005,
        /// Per-row TD loss: "mse" (δ²) or "huber" (δ²/2 within ±huber_delta, linear beyond).
        pub loss: QLoss = QLoss::default(),
        pub huber_delta: f64 = 1.0,
        /// Clip the global L2 norm of the gradient to this (0 = off; SB3's DQN uses 10).
        pub max_grad_norm: f64 = 10.0,
        /// ε-greedy exploration on the actors (evaluation is greedy).
        pub epsilon: EpsilonConfig = EpsilonConfig::default(),
        /// > 0: evaluation, checkpoints and the final policy judge a Polyak average of the
        /// online Q-network, Q̄ ← (1 − τ̄)·Q̄ + τ̄·Q after every update (weight averaging,
        /// Nikishin et al. 2018), while the actors explore with the online net. 0 = off.
        pub q_average_tau: f64 = 0.0,
        /// `munchausen-dqn`: the temperature τ of the softmax policy π = softmax(Q'/τ) its target
        /// is built from (the paper's 0.03; not the Polyak `tau`). Other names ignore it.
        pub entropy_temperature: f64 = 0.03,
        /// `munchausen-dqn`: the scale α of the bonus α·τ·log π(a|s) added to the reward (the
        /// paper's 0.9; 0 leaves soft DQN).
        pub munchausen_alpha: f64 = 0.9,
        /// `munchausen-dqn`: the lower clip l₀ of τ·log π(a|s) in that bonus (the paper's −1), so a
        /// near-zero probability cannot send the target to −∞.
        pub munchausen_log_clip: f64 = -1.0,
        /// `qr-dqn`: return quantiles per action, at the midpoints τ_i = (2i + 1) / 2N; the
        /// quantile Huber loss uses `huber_delta` as its κ. Other names ignore it.
        pub quantiles: usize = 32,
        /// A demonstration file's stem (`shmrl env plan --record STEM`: STEM.json and STEM.rows),
        /// kept apart from the replay for the whole run, as DQfD does (Hester et al. 2018): each
        /// update adds `demo_rows` of its transitions, drawn uniformly, to the replay's batch;
        /// they take the TD loss like the others, plus a large-margin loss that pushes the
        /// demonstrated action's Q above every other action's Q + `demo_margin`. The file must be
        /// recorded on this run's `[env]` settings. Unset = no demonstrations.
        pub demonstrations: Option<String> = None,
        /// Demonstration rows added to every update's batch.
        pub demo_rows: usize = 16,
        /// The large-margin loss's margin l(a_E, a) for a ≠ a_E (DQfD's 0.8).
        pub demo_margin: f64 = 0.8,
        /// The weight λ of the large-margin loss beside the TD loss (DQfD's 1).
        pub demo_loss_weight: f64 = 1.0,
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QNetworkKind {
    #[default]
    Mlp,
    Cnn,
    /// Social Attention (Leurent & Mercat 2019), as rl-agents' `EgoAttentionNetwork`.
    EgoAttention,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QLoss {
    #[default]
    Mse,
    Huber,
}

/// ε of the actors' ε-greedy exploration. The schedules count the fleet's env steps as each
/// actor sees them (its own steps × `actors.count`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "schedule", rename_all = "kebab-case", deny_unknown_fields)]
pub enum EpsilonConfig {
    /// ε falls linearly from `start` to `end` over `decay_steps`, then stays at `end`.
    Linear {
        #[serde(default = "EpsilonConfig::default_start")]
        start: f64,
        #[serde(default = "EpsilonConfig::default_end")]
        end: f64,
        #[serde(default = "EpsilonConfig::default_decay_steps")]
        decay_steps: u64,
    },
    /// ε = end + (start − end)·exp(−steps / decay_steps).
    Exponential {
        #[serde(default = "EpsilonConfig::default_start")]
        start: f64,
        #[serde(default = "EpsilonConfig::default_end")]
        end: f64,
        #[serde(default = "EpsilonConfig::default_decay_steps")]
        decay_steps: u64,
    },
    /// Ape-X (Horgan et al. 2018): a fixed ε per env, ε_i = base^(1 + alpha·i/(N − 1)), i over
    /// every env of the fleet (actor a's env e is i = a·envs_per_actor + e, N = actors.count ·
    /// envs_per_actor; N = 1 gives ε = base).
    Apex {
        #[serde(default = "EpsilonConfig::default_apex_base")]
        base: f64,
        #[serde(default = "EpsilonConfig::default_apex_alpha")]
        alpha: f64,
    },
}

/// The variants' defaults: ε from 1 to 0.05 over 10 k fleet steps; Ape-X's base 0.4 and α 7.
impl EpsilonConfig {
    fn default_start() -> f64 {
        1.0
    }
    fn default_end() -> f64 {
        0.05
    }
    fn default_decay_steps() -> u64 {
        10_000
    }
    fn default_apex_base() -> f64 {
        0.4
    }
    fn default_apex_alpha() -> f64 {
        7.0
    }
}

impl Default for EpsilonConfig {
    fn default() -> Self {
        EpsilonConfig::Linear {
            start: 1.0,
            end: EpsilonConfig::default_end(),
            decay_steps: EpsilonConfig::default_decay_steps(),
        }
    }
}

section! {
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ExplorationConfig {
        /// σ of the Gaussian action noise at the start (action units, [-1, 1] scale).
        pub sigma_start: f64 = 0.1,
        /// σ is multiplied by this after every episode of an env.
        pub sigma_decay: f64 = 1.0,
        pub sigma_floor: f64 = 0.01,
    }
}

section! {
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ActorsConfig {
        /// Actor processes.
        pub count: usize = 2,
        /// Envs stepped together (one batched policy call) in each actor process.
        pub envs_per_actor: usize = 4,
        /// Transitions per published chunk.
        pub chunk_size: usize = 64,
        /// Uniformly random actions for this many env steps per actor before using the policy.
        pub random_steps: u64 = 2_500,
        pub exploration: ExplorationConfig = ExplorationConfig::default(),
        /// An actor pauses when the fleet is this many env steps ahead of what the learner's
        /// `updates_per_insert` would consume (keeps the data fresh; 0 = never pause).
        pub max_steps_ahead: u64 = 5_000,
        /// CPU of actor i is `cpus[i % len]` (empty = no pinning).
        pub cpus: Vec<usize> = Vec::new(),
        /// Nice level of the actor processes, 0..=19: above 0 they yield a shared core to the
        /// learner's second intra-op thread (`learner.threads = 2`) rather than take half of it.
        pub nice: i32 = 0,
    }
}

section! {
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ReplayConfig {
        pub capacity: usize = 100_000,
        /// "uniform", or "prioritized": proportional prioritized replay (Schaul et al. 2016,
        /// arXiv:1511.05952) — P(i) = p_i^α / Σ_k p_k^α with p_i = |δ_i| + ε from the learner's
        /// latest TD error, new transitions at the largest priority seen so far, IS weights
        /// (N·P(i))^(−β) normalised by their largest value over the stored transitions.
        pub sampler: String = "uniform".to_string(),
        /// Prioritization exponent α (0 = uniform, 1 = fully proportional).
        // Schaul et al. 2016, proportional variant (also the highway-env tutorial's α).
        pub alpha: f64 = 0.6,
        /// IS-correction exponent β at the first batch; it grows linearly to 1.
        pub beta0: f64 = 0.4,
        /// Sampled batches over which β goes from `beta0` to 1 (then stays at 1).
        pub beta_steps: u64 = 100_000,
        /// ε added to |δ| so that no transition's priority reaches 0 (it would never be replayed).
        pub priority_eps: f64 = 1e-6,
        /// Seconds between snapshots of the whole buffer into `runs/<id>/replay/snapshot.bin`,
        /// written beside the serving loop (0 = none while running): what a restarted replay
        /// server starts from.
        pub snapshot_every_seconds: u64 = 300,
        /// One more snapshot after the last chunk was taken in: what `shmrl run --resume`
        /// starts from.
        pub snapshot_at_exit: bool = true,
        pub cpu: Option<usize> = None,
        /// Nice level of the replay server, 0..=19 (as `actors.nice`).
        pub nice: i32 = 0,
    }
}

impl ReplayConfig {
    pub fn prioritized(&self) -> bool {
        self.sampler == "prioritized"
    }
}

section! {
    #[derive(Debug, Clone, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct LearnerConfig {
        pub batch_size: usize = 256,
        /// No update before the buffer holds this many transitions.
        pub learning_starts: u64 = 5_000,
        /// Samples-per-insert limit expressed as updates per inserted transition: the learner
        /// waits rather than over-sample a young buffer.
        pub updates_per_insert: f64 = 1.0,
        /// Broadcast the policy weights every N updates.
        pub broadcast_every: u64 = 50,
        /// Evaluate the greedy policy every N updates on fixed seeds; keep the best checkpoint.
        pub eval_every: u64 = 5_000,
        pub eval_episodes: u32 = 20,
        /// Save the last checkpoint every N updates (and always at the end).
        pub checkpoint_every: u64 = 10_000,
        /// libtorch intra-op threads (1 on a shared 2-core machine; see docs/design.md).
        pub threads: usize = 1,
        /// TD3: critic 2 steps on a second thread while critic 1 and the actor step on the
        /// learner's, and target critic 2's forward runs beside target critic 1's; the clipped
        /// DDPG variant: its Q network (and target) beside the critic and the actor (the same
        /// arithmetic, so the same results). Needs a second core to gain: leave `cpu`
        /// unset, or the thread shares the learner's core.
        pub parallel_critics: bool = false,
        /// "cpu", "cuda" or "cuda:N".
        pub device: String = "cpu".to_string(),
        /// Sample requests kept in flight so the learner never waits for a round trip.
        pub requests_in_flight: usize = 2,
        pub cpu: Option<usize> = None,
        /// How every learning rate of the algorithm moves over the run: `constant` (default) or
        /// `linear`, from its configured value at update 0 down to 0 at the run's planned updates
        /// (`run.learner_updates`, or the updates `run.env_steps` earn), so the last policy is the
        /// settled end of training rather than a snapshot of a still-moving one.
        pub lr_schedule: LrSchedule = LrSchedule::default(),
        /// The arithmetic of every Linear layer's forward and backward: `fp32` (default),
        /// `bf16` (inputs, weights and biases cast to bfloat16 for the product, the result cast
        /// back; the weights, their gradients and Adam's moments stay fp32, as under torch's
        /// CPU autocast; convolutions, attention products and losses stay fp32), or `auto`:
        /// bf16 where the learner's CPU multiplies bf16 in hardware, fp32 elsewhere (where
        /// bf16 would be emulated, many times slower). The learner's report names the one used.
        pub precision: Precision = Precision::default(),
        /// How the actor–critics' steps get their gradients: `hand` (default: the MLPs'
        /// backward written out, where it applies — MLPs without LayerNorm, the concatenating
        /// critic, in either precision) or `autograd` (libtorch's autograd everywhere; the same
        /// gradients up to rounding, slower on small nets).
        pub backward: Backward = Backward::default(),
        /// Which library multiplies the fp32 Linear layers' forwards and input gradients:
        /// `blas` (libtorch's BLAS, MKL in the shipped wheels), `onednn` (oneDNN's fp32
        /// kernels, for every 2-D Linear product that needs no autograd graph), or `auto`
        /// (default): oneDNN for the layers at least 256 wide on both sides on AMD CPUs with
        /// AVX-512, where MKL takes an AVX2 path and oneDNN's kernels were measured 1.6–2.6×
        /// faster, BLAS everywhere else. Both are fp32 products with fp32 sums; they differ in
        /// summation order only. bf16 products go through libtorch's own choice, oneDNN.
        pub fp32_matmul: Fp32Matmul = Fp32Matmul::default(),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fp32Matmul {
    #[default]
    Auto,
    Blas,
    #[serde(rename = "onednn")]
    OneDnn,
}

impl Fp32Matmul {
    /// The narrowest Linear layer (the smaller of its input and output widths) that this
    /// choice multiplies with oneDNN on this machine; `None`: none of them.
    pub fn onednn_min_width(self) -> Option<i64> {
        match self {
            Fp32Matmul::Blas => None,
            Fp32Matmul::OneDnn => Some(1),
            Fp32Matmul::Auto if crate::process::mkl_takes_avx2_path_on_avx512() => Some(256),
            Fp32Matmul::Auto => None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Backward {
    /// The written-out backward where it applies, autograd elsewhere.
    #[default]
    #[serde(rename = "hand")]
    HandWritten,
    /// libtorch's autograd everywhere.
    #[serde(rename = "autograd")]
    Autograd,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    Bf16,
    /// `Bf16` where [`crate::process::cpu_multiplies_bf16`], else `Fp32` ([`Precision::resolve`]).
    Auto,
}

impl Precision {
    /// The arithmetic this choice means on this machine: `Auto` becomes `Bf16` or `Fp32`.
    pub fn resolve(self) -> Precision {
        match self {
            Precision::Auto if crate::process::cpu_multiplies_bf16() => Precision::Bf16,
            Precision::Auto => Precision::Fp32,
            chosen => chosen,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    #[default]
    Constant,
    Linear,
}

impl LrSchedule {
    /// The factor on the configured learning rates after `updates` of `planned`.
    pub fn factor(self, updates: u64, planned: u64) -> f64 {
        match self {
            LrSchedule::Constant => 1.0,
            LrSchedule::Linear if planned == 0 => 1.0,
            LrSchedule::Linear => (1.0 - updates as f64 / planned as f64).max(0.0),
        }
    }
}

/// A typed-deserialization error as `field `<dotted path>`: <what>`. The algorithm table is an
/// internally tagged enum, whose fields serde reads from a buffer that loses their path, so an
/// error there is found again by reading the table as its variant's own struct.
fn field_error(table: &toml::Table, e: serde_path_to_error::Error<toml::de::Error>) -> String {
    let path = e.path().to_string();
    let inner = e.into_inner();
    if path == "algorithm" {
        if let Some(message) = table.get("algorithm").and_then(algorithm_field_error) {
            return message;
        }
    }
    format!("field `{path}`: {}", inner.message())
}

fn algorithm_field_error(algorithm: &toml::Value) -> Option<String> {
    fn as_struct<T: serde::de::DeserializeOwned>(fields: toml::Table) -> Option<String> {
        serde_path_to_error::deserialize::<_, T>(toml::Value::Table(fields))
            .err()
            .map(|e| {
                let path = e.path().to_string();
                format!("field `algorithm.{path}`: {}", e.into_inner().message())
            })
    }
    let mut fields = algorithm.as_table()?.clone();
    let name = fields.remove("name")?;
    match name.as_str()? {
        "ddpg" => as_struct::<DdpgConfig>(fields),
        "td3" => as_struct::<Td3Config>(fields),
        "ddpg-dqn-clipped" => as_struct::<DdpgDqnClippedConfig>(fields),
        "dqn" | "double-dqn" | "dueling-dqn" | "munchausen-dqn" | "qr-dqn" => {
            as_struct::<QLearningConfig>(fields)
        }
        _ => None,
    }
}

/// What a nice level may be: 0 (the default) up to 19; below 0 needs privileges a run should
/// not ask for.
const NICE_RANGE: &str = "0..=19 (0: as the launcher; higher: yield the core sooner)";

fn validate_nice(field: &str, nice: i32) -> Result<(), ConfigError> {
    match (0..=19).contains(&nice) {
        true => Ok(()),
        false => Err(invalid(field, nice, NICE_RANGE)),
    }
}

impl Topology {
    pub fn load(path: &Path, overrides: &[String]) -> Result<Topology, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Topology::parse(&text, &path.display().to_string(), overrides)
    }

    /// Parses TOML text, applies `key=value` overrides (dotted paths; `seed` means `run.seed`),
    /// and validates every range.
    pub fn parse(text: &str, origin: &str, overrides: &[String]) -> Result<Topology, ConfigError> {
        let mut value: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        for assignment in overrides {
            apply_override(&mut value, assignment)?;
        }
        let topology: Topology =
            serde_path_to_error::deserialize(toml::Value::Table(value.clone())).map_err(|e| {
                ConfigError::Parse {
                    path: origin.to_string(),
                    message: field_error(&value, e),
                }
            })?;
        topology.validate()?;
        Ok(topology)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_run()?;
        self.validate_actors()?;
        self.validate_replay()?;
        self.validate_learner()?;
        self.validate_algorithm()?;
        crate::hosts::validate(&self.hosts, self.actors.count).map_err(|e| ConfigError::Invalid {
            field: e.field,
            value: e.value,
            expected: e.expected,
        })
    }

    /// `[run]`: a name, and a budget in steps or updates.
    fn validate_run(&self) -> Result<(), ConfigError> {
        let run = &self.run;
        if run.name.is_empty()
            || !run
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(invalid(
                "run.name",
                format!("{:?}", run.name),
                "a non-empty name of ASCII letters, digits, '-' or '_'",
            ));
        }
        // A budget in seconds would give a slower machine a worse policy instead of the same
        // policy later, so only steps or updates end a run; seconds are a safety cap.
        if run.learner_updates == 0 && run.env_steps == 0 {
            return Err(invalid(
                "run.env_steps",
                0,
                "a budget in steps: run.env_steps or run.learner_updates > 0 \
                 (run.max_train_seconds is only a safety cap)",
            ));
        }
        if run.deterministic {
            // Priorities come back on their own channel, in their own time, and change what
            // the next batch draws; a GPU sums in an order of its own.
            if self.replay.prioritized() {
                return Err(invalid(
                    "replay.sampler",
                    "\"prioritized\"",
                    "\"uniform\" with run.deterministic (prioritized replay is not deterministic)",
                ));
            }
            if self.learner.device != "cpu" {
                return Err(invalid(
                    "learner.device",
                    format!("{:?}", self.learner.device),
                    "\"cpu\" with run.deterministic",
                ));
            }
        }
        Ok(())
    }

    /// This actor's share of the run's env-step budget (`u64::MAX` without one): the fleet
    /// splits `run.env_steps` as evenly as it divides.
    pub fn actor_step_budget(&self, index: usize) -> u64 {
        match self.run.env_steps {
            0 => u64::MAX,
            total => {
                let count = self.actors.count as u64;
                total / count + u64::from((index as u64) < total % count)
            }
        }
    }

    /// The env steps (= rows) actor `index` takes in all: it steps its envs together, so it
    /// ends on the first multiple of `envs_per_actor` at or past its budget.
    pub fn actor_steps_taken(&self, index: usize) -> u64 {
        let envs = self.actors.envs_per_actor as u64;
        match self.actor_step_budget(index) {
            u64::MAX => u64::MAX,
            budget => budget.div_ceil(envs) * envs,
        }
    }

    /// `[actors]`: counts, chunk size and exploration.
    fn validate_actors(&self) -> Result<(), ConfigError> {
        let a = &self.actors;
        if a.count == 0 || a.count > crate::wire::MAX_ACTORS {
            return Err(invalid(
                "actors.count",
                a.count,
                &format!("1..={}", crate::wire::MAX_ACTORS),
            ));
        }
        if a.envs_per_actor == 0 || a.envs_per_actor > 4096 {
            return Err(invalid(
                "actors.envs_per_actor",
                a.envs_per_actor,
                "1..=4096",
            ));
        }
        if a.chunk_size == 0 || a.chunk_size > 65_536 {
            return Err(invalid("actors.chunk_size", a.chunk_size, "1..=65536"));
        }
        validate_nice("actors.nice", a.nice)?;
        let e = &a.exploration;
        if !(e.sigma_start >= 0.0 && e.sigma_start.is_finite()) {
            return Err(invalid(
                "actors.exploration.sigma_start",
                e.sigma_start,
                "a finite σ ≥ 0",
            ));
        }
        if !(e.sigma_decay > 0.0 && e.sigma_decay <= 1.0) {
            return Err(invalid(
                "actors.exploration.sigma_decay",
                e.sigma_decay,
                "a factor in (0, 1]",
            ));
        }
        if !(e.sigma_floor >= 0.0 && e.sigma_floor.is_finite()) {
            return Err(invalid(
                "actors.exploration.sigma_floor",
                e.sigma_floor,
                "a finite σ ≥ 0",
            ));
        }
        Ok(())
    }

    /// `[replay]`: capacity and the sampler with its parameters.
    fn validate_replay(&self) -> Result<(), ConfigError> {
        if self.replay.capacity < 1 {
            return Err(invalid("replay.capacity", self.replay.capacity, "≥ 1"));
        }
        let r = &self.replay;
        validate_nice("replay.nice", r.nice)?;
        if r.capacity > u32::MAX as usize {
            // Batches name their slots with u32 (wire::SampledSlot).
            return Err(invalid("replay.capacity", r.capacity, "≤ 4294967295"));
        }
        if r.sampler != "uniform" && r.sampler != "prioritized" {
            return Err(invalid(
                "replay.sampler",
                format!("{:?}", r.sampler),
                "\"uniform\" or \"prioritized\"",
            ));
        }
        if !(0.0..=1.0).contains(&r.alpha) {
            return Err(invalid("replay.alpha", r.alpha, "an exponent in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&r.beta0) {
            return Err(invalid("replay.beta0", r.beta0, "an exponent in [0, 1]"));
        }
        if r.beta_steps == 0 {
            return Err(invalid("replay.beta_steps", 0, "≥ 1"));
        }
        if !(r.priority_eps > 0.0 && r.priority_eps.is_finite()) {
            return Err(invalid(
                "replay.priority_eps",
                r.priority_eps,
                "a finite ε > 0",
            ));
        }
        Ok(())
    }

    /// `[learner]`: batch, warm-up against the replay capacity, cadences, threads and device.
    fn validate_learner(&self) -> Result<(), ConfigError> {
        let l = &self.learner;
        if l.batch_size == 0 || l.batch_size > 65_536 {
            return Err(invalid("learner.batch_size", l.batch_size, "1..=65536"));
        }
        if (l.learning_starts as usize) < l.batch_size {
            return Err(invalid(
                "learner.learning_starts",
                l.learning_starts,
                &format!("≥ learner.batch_size ({})", l.batch_size),
            ));
        }
        if l.learning_starts as usize > self.replay.capacity {
            return Err(invalid(
                "learner.learning_starts",
                l.learning_starts,
                &format!("≤ replay.capacity ({})", self.replay.capacity),
            ));
        }
        if !(l.updates_per_insert > 0.0 && l.updates_per_insert.is_finite()) {
            return Err(invalid(
                "learner.updates_per_insert",
                l.updates_per_insert,
                "a finite ratio > 0",
            ));
        }
        for (field, v) in [
            ("learner.broadcast_every", l.broadcast_every),
            ("learner.eval_every", l.eval_every),
            ("learner.checkpoint_every", l.checkpoint_every),
        ] {
            if v == 0 {
                return Err(invalid(field, v, "≥ 1"));
            }
        }
        if l.eval_episodes == 0 {
            return Err(invalid("learner.eval_episodes", 0, "≥ 1"));
        }
        if l.threads == 0 || l.threads > 256 {
            return Err(invalid("learner.threads", l.threads, "1..=256"));
        }
        if !(l.device == "cpu" || l.device == "cuda" || l.device.starts_with("cuda:")) {
            return Err(invalid(
                "learner.device",
                format!("{:?}", l.device),
                "\"cpu\", \"cuda\" or \"cuda:N\"",
            ));
        }
        if l.requests_in_flight == 0 || l.requests_in_flight > 16 {
            return Err(invalid(
                "learner.requests_in_flight",
                l.requests_in_flight,
                "1..=16",
            ));
        }
        Ok(())
    }

    fn validate_algorithm(&self) -> Result<(), ConfigError> {
        let n = self.algorithm.n_step();
        if !(1..=MAX_N_STEP).contains(&n) {
            return Err(invalid(
                "algorithm.n_step",
                n,
                &format!(
                    "an integer in 1..={MAX_N_STEP} (steps per n-step return; 1 = one-step TD)"
                ),
            ));
        }
        match &self.algorithm {
            AlgorithmConfig::Td3(c) => {
                if c.policy_delay == 0 {
                    return Err(invalid("algorithm.policy_delay", 0, "≥ 1"));
                }
                check_target_noise(c.target_noise, c.target_noise_clip)?;
            }
            AlgorithmConfig::DdpgDqnClipped(c) => {
                check_target_noise(c.target_noise, c.target_noise_clip)?;
                if let Some(q) = &c.q_network {
                    check_critic_shape("algorithm.q_network", q)?;
                }
                if let Some(lr) = c.q_lr {
                    check_learning_rate("algorithm.q_lr", lr)?;
                }
            }
            _ => {}
        }
        let common = match self.algorithm.family() {
            AlgorithmFamily::ActorCritic(common) => common,
            AlgorithmFamily::QLearning(q) => return validate_q_learning(q),
        };
        let l2 = common.actor_preactivation_l2;
        if !(l2 >= 0.0 && l2.is_finite()) {
            return Err(invalid(
                "algorithm.actor_preactivation_l2",
                l2,
                "a finite weight ≥ 0",
            ));
        }
        let average_tau = common.actor_average_tau;
        if !(0.0..=1.0).contains(&average_tau) {
            return Err(invalid(
                "algorithm.actor_average_tau",
                average_tau,
                "a weight in [0, 1] (0 = evaluate the online actor)",
            ));
        }
        check_layers("algorithm.actor_hidden", common.actor_hidden, false)?;
        check_critic_shape("algorithm.critic", common.critic)?;
        check_learning_rate("algorithm.actor_lr", common.actor_lr)?;
        check_learning_rate("algorithm.critic_lr", common.critic_lr)?;
        check_discount_and_tau(common.gamma, common.tau)
    }

    /// The spec every process of this run must share.
    pub fn run_spec(&self, obs_dim: usize, action_dim: usize) -> crate::RunSpec {
        crate::RunSpec {
            env_id: self.env.id.clone(),
            obs_dim,
            action_dim,
            algorithm: self.algorithm.name().to_string(),
            policy_hidden: self.algorithm.actor_hidden().to_vec(),
        }
    }
}

fn check_target_noise(sigma: f64, clip: f64) -> Result<(), ConfigError> {
    if !(sigma >= 0.0 && sigma.is_finite()) {
        return Err(invalid("algorithm.target_noise", sigma, "σ ≥ 0"));
    }
    if !(clip >= 0.0 && clip.is_finite()) {
        return Err(invalid("algorithm.target_noise_clip", clip, "a bound ≥ 0"));
    }
    Ok(())
}

fn validate_q_learning(c: &QLearningConfig) -> Result<(), ConfigError> {
    check_layers("algorithm.hidden", &c.hidden, false)?;
    if c.network == QNetworkKind::Cnn {
        check_layers("algorithm.cnn_channels", &c.cnn_channels, true)?;
    }
    if c.obs_shape.len() != 2 || c.obs_shape.contains(&0) {
        return Err(invalid(
            "algorithm.obs_shape",
            format!("{:?}", c.obs_shape),
            "[rows, cols], both ≥ 1",
        ));
    }
    if c.network == QNetworkKind::EgoAttention {
        check_layers(
            "algorithm.attention_embedding",
            &c.attention_embedding,
            true,
        )?;
        check_attention(
            c.obs_shape[1],
            c.attention_presence_column,
            *c.attention_embedding.last().expect("checked non-empty"),
            c.attention_heads,
        )?;
    }
    check_learning_rate("algorithm.lr", c.lr)?;
    check_discount_and_tau(c.gamma, c.tau)?;
    let rate = |p: f64| (0.0..=1.0).contains(&p);
    let finite_above = |x: f64, floor: f64| x > floor && x.is_finite();
    require(
        rate(c.q_average_tau),
        "algorithm.q_average_tau",
        c.q_average_tau,
        "a rate in [0, 1] (0 = no averaged Q-network)",
    )?;
    require(
        finite_above(c.entropy_temperature, 0.0),
        "algorithm.entropy_temperature",
        c.entropy_temperature,
        "a finite temperature > 0",
    )?;
    require(
        rate(c.munchausen_alpha),
        "algorithm.munchausen_alpha",
        c.munchausen_alpha,
        "a scale in [0, 1]",
    )?;
    require(
        c.munchausen_log_clip <= 0.0 && c.munchausen_log_clip.is_finite(),
        "algorithm.munchausen_log_clip",
        c.munchausen_log_clip,
        "a finite lower bound ≤ 0 for τ·log π",
    )?;
    if let Some(path) = &c.demonstrations {
        require(
            c.n_step == 1,
            "algorithm.n_step",
            c.n_step,
            &format!(
                "1 with algorithm.demonstrations = {path:?}: its rows are one-step transitions"
            ),
        )?;
        require(
            (1..=65536).contains(&c.demo_rows),
            "algorithm.demo_rows",
            c.demo_rows,
            "1..=65536 demonstration rows per update",
        )?;
        require(
            finite_above(c.demo_margin, 0.0),
            "algorithm.demo_margin",
            c.demo_margin,
            "a finite margin > 0",
        )?;
        require(
            c.demo_loss_weight >= 0.0 && c.demo_loss_weight.is_finite(),
            "algorithm.demo_loss_weight",
            c.demo_loss_weight,
            "a finite weight ≥ 0",
        )?;
    }
    require(
        (1..=1024).contains(&c.quantiles),
        "algorithm.quantiles",
        c.quantiles,
        "1..=1024 return quantiles per action",
    )?;
    require(
        finite_above(c.huber_delta, 0.0),
        "algorithm.huber_delta",
        c.huber_delta,
        "a finite threshold > 0",
    )?;
    require(
        c.max_grad_norm >= 0.0 && c.max_grad_norm.is_finite(),
        "algorithm.max_grad_norm",
        c.max_grad_norm,
        "a finite norm ≥ 0 (0 = no clipping)",
    )?;
    let probability = |field: &str, p: f64| {
        if (0.0..=1.0).contains(&p) {
            Ok(())
        } else {
            Err(invalid(field, p, "a probability in [0, 1]"))
        }
    };
    match &c.epsilon {
        EpsilonConfig::Linear {
            start,
            end,
            decay_steps,
        }
        | EpsilonConfig::Exponential {
            start,
            end,
            decay_steps,
        } => {
            probability("algorithm.epsilon.start", *start)?;
            probability("algorithm.epsilon.end", *end)?;
            if *decay_steps == 0 {
                return Err(invalid("algorithm.epsilon.decay_steps", 0, "≥ 1"));
            }
        }
        EpsilonConfig::Apex { base, alpha } => {
            probability("algorithm.epsilon.base", *base)?;
            if !(*alpha >= 0.0 && alpha.is_finite()) {
                return Err(invalid("algorithm.epsilon.alpha", alpha, "a finite α ≥ 0"));
            }
        }
    }
    Ok(())
}

fn check_attention(
    cols: usize,
    presence_column: usize,
    feature: usize,
    heads: usize,
) -> Result<(), ConfigError> {
    if presence_column >= cols {
        return Err(invalid(
            "algorithm.attention_presence_column",
            presence_column,
            &format!("a column index below {cols} (obs_shape's columns, the features per row)"),
        ));
    }
    if heads == 0 || !feature.is_multiple_of(heads) {
        return Err(invalid(
            "algorithm.attention_heads",
            heads,
            &format!(
                "a divisor ≥ 1 of the attention feature size {feature} (the last \
                 attention_embedding width), which the heads split evenly"
            ),
        ));
    }
    Ok(())
}

fn check_discount_and_tau(gamma: f64, tau: f64) -> Result<(), ConfigError> {
    if !(0.0..=1.0).contains(&gamma) {
        return Err(invalid("algorithm.gamma", gamma, "a discount in [0, 1]"));
    }
    if !(tau > 0.0 && tau <= 1.0) {
        return Err(invalid("algorithm.tau", tau, "a Polyak factor in (0, 1]"));
    }
    Ok(())
}

fn check_learning_rate(field: &str, lr: f64) -> Result<(), ConfigError> {
    if lr > 0.0 && lr < 1.0 {
        Ok(())
    } else {
        Err(invalid(field, lr, "a learning rate in (0, 1)"))
    }
}

/// `prefix` is the critic's field path, e.g. "algorithm.critic".
fn check_critic_shape(prefix: &str, shape: &CriticShape) -> Result<(), ConfigError> {
    match shape {
        CriticShape::Concat { hidden, .. } => {
            check_layers(&format!("{prefix}.hidden"), hidden, false)
        }
        CriticShape::TwoTower {
            state_tower,
            action_tower,
            head,
        } => {
            check_layers(&format!("{prefix}.state_tower"), state_tower, true)?;
            check_layers(&format!("{prefix}.action_tower"), action_tower, true)?;
            check_layers(&format!("{prefix}.head"), head, false)
        }
    }
}

fn check_layers(field: &str, layers: &[usize], nonempty: bool) -> Result<(), ConfigError> {
    if nonempty && layers.is_empty() {
        return Err(invalid(field, "[]", "at least one layer"));
    }
    if let Some(&bad) = layers.iter().find(|&&n| n == 0 || n > 65_536) {
        return Err(invalid(
            field,
            format!("{layers:?} (layer {bad})"),
            "layer sizes in 1..=65536",
        ));
    }
    Ok(())
}

/// `a.b.c=value` (`seed` is short for `run.seed`): the value is read as TOML (number, bool,
/// array, quoted string) and falls back to a bare string.
pub fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), ConfigError> {
    let err = |message: String| ConfigError::Override {
        assignment: assignment.to_string(),
        message,
    };
    let (key, value) = shmrl_dotted::parse_assignment(assignment).map_err(err)?;
    let key = if key == "seed" { "run.seed" } else { key };
    shmrl_dotted::set(table, key, value).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
        [run]
        name = "t"
        learner_updates = 10
        [env]
        id = "quadrotor"
        [algorithm]
        name = "td3"
    "#;

    /// [`MINIMAL`] with one `key = value` line in a `[learner]` section.
    fn with_learner_line(line: &str) -> String {
        MINIMAL.replace("[algorithm]", &format!("[learner]\n{line}\n[algorithm]"))
    }

    #[test]
    fn a_linear_schedule_falls_from_one_to_zero_over_the_planned_updates() {
        let linear = LrSchedule::Linear;
        assert_eq!(linear.factor(0, 1000), 1.0);
        assert_eq!(linear.factor(250, 1000), 0.75);
        assert_eq!(linear.factor(1000, 1000), 0.0);
        assert_eq!(linear.factor(1200, 1000), 0.0, "never negative");
        assert_eq!(LrSchedule::Constant.factor(900, 1000), 1.0);
        let text = with_learner_line("lr_schedule = \"linear\"");
        let topology = Topology::parse(&text, "test", &[]).unwrap();
        assert_eq!(topology.learner.lr_schedule, LrSchedule::Linear);
        let text = with_learner_line("lr_schedule = \"cosine\"");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(err.contains("cosine") && err.contains("linear"), "{err}");
    }

    #[test]
    fn deterministic_mode_refuses_prioritized_replay_and_a_gpu() {
        let parse = |extra: &[&str]| {
            let overrides: Vec<String> = ["run.deterministic=true"]
                .iter()
                .chain(extra)
                .map(|s| s.to_string())
                .collect();
            Topology::parse(MINIMAL, "test", &overrides)
        };
        assert!(parse(&[]).unwrap().run.deterministic);
        let err = parse(&["replay.sampler=\"prioritized\""])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("replay.sampler") && err.contains("uniform"),
            "{err}"
        );
        let err = parse(&["learner.device=\"cuda\""]).unwrap_err().to_string();
        assert!(
            err.contains("learner.device") && err.contains("cuda"),
            "{err}"
        );
    }

    #[test]
    fn actors_split_the_step_budget_and_end_on_a_whole_step_of_their_envs() {
        let mut topology = Topology::parse(MINIMAL, "test", &[]).unwrap();
        topology.run.env_steps = 1003;
        topology.actors.count = 2;
        topology.actors.envs_per_actor = 4;
        assert_eq!(topology.actor_step_budget(0), 502);
        assert_eq!(topology.actor_step_budget(1), 501);
        assert_eq!(topology.actor_steps_taken(0), 504);
        assert_eq!(topology.actor_steps_taken(1), 504);
        topology.run.env_steps = 0;
        assert_eq!(topology.actor_steps_taken(0), u64::MAX);
    }

    #[test]
    fn precision_is_fp32_unless_bf16_or_auto_is_asked_for() {
        let topology = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!(topology.learner.precision, Precision::Fp32);
        let text = with_learner_line("precision = \"bf16\"");
        let topology = Topology::parse(&text, "test", &[]).unwrap();
        assert_eq!(topology.learner.precision, Precision::Bf16);
        let text = with_learner_line("precision = \"auto\"");
        let topology = Topology::parse(&text, "test", &[]).unwrap();
        assert_eq!(topology.learner.precision, Precision::Auto);
        let on_this_cpu = if crate::process::cpu_multiplies_bf16() {
            Precision::Bf16
        } else {
            Precision::Fp32
        };
        assert_eq!(Precision::Auto.resolve(), on_this_cpu);
        assert_eq!(Precision::Bf16.resolve(), Precision::Bf16);
        assert_eq!(Precision::Fp32.resolve(), Precision::Fp32);
        let text = with_learner_line("precision = \"fp16\"");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(
            err.contains("learner.precision") && err.contains("fp16") && err.contains("bf16"),
            "{err}"
        );
    }

    #[test]
    fn the_backward_is_hand_written_unless_autograd_is_asked_for() {
        let topology = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!(topology.learner.backward, Backward::HandWritten);
        let text = with_learner_line("backward = \"autograd\"");
        let topology = Topology::parse(&text, "test", &[]).unwrap();
        assert_eq!(topology.learner.backward, Backward::Autograd);
        let text = with_learner_line("backward = \"manual\"");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(
            err.contains("learner.backward") && err.contains("manual") && err.contains("hand"),
            "{err}"
        );
    }

    #[test]
    fn the_fp32_matmul_is_auto_unless_a_library_is_named() {
        let topology = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!(topology.learner.fp32_matmul, Fp32Matmul::Auto);
        for (name, expected) in [("blas", Fp32Matmul::Blas), ("onednn", Fp32Matmul::OneDnn)] {
            let text = with_learner_line(&format!("fp32_matmul = \"{name}\""));
            let topology = Topology::parse(&text, "test", &[]).unwrap();
            assert_eq!(topology.learner.fp32_matmul, expected);
        }
        assert_eq!(Fp32Matmul::Blas.onednn_min_width(), None);
        assert_eq!(Fp32Matmul::OneDnn.onednn_min_width(), Some(1));
        let text = with_learner_line("fp32_matmul = \"mkl\"");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(
            err.contains("learner.fp32_matmul") && err.contains("mkl") && err.contains("onednn"),
            "{err}"
        );
    }

    #[test]
    fn a_budget_in_seconds_alone_is_refused() {
        let text = MINIMAL.replace("learner_updates = 10", "max_train_seconds = 60");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(
            err.contains("run.env_steps") && err.contains("safety cap"),
            "{err}"
        );
    }

    #[test]
    fn every_shipped_topology_stops_on_steps() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy");
        let mut checked = 0;
        for folder in ["topologies", "experiments"] {
            for entry in std::fs::read_dir(root.join(folder)).unwrap() {
                let path = entry.unwrap().path();
                if path.extension().is_some_and(|e| e == "toml") {
                    let t = Topology::load(&path, &[]).unwrap();
                    assert!(
                        t.run.env_steps > 0 || t.run.learner_updates > 0,
                        "{}",
                        path.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked >= 13, "{checked} files");
    }

    #[test]
    fn a_value_of_the_wrong_type_names_its_field_even_inside_the_algorithm() {
        let err = |set: &str| {
            Topology::parse(MINIMAL, "test", &[set.into()])
                .unwrap_err()
                .to_string()
        };
        assert_eq!(
            err("algorithm.n_step=-1"),
            "topology test: field `algorithm.n_step`: invalid value: integer `-1`, expected usize"
        );
        assert_eq!(
            err("actors.count=\"two\""),
            "topology test: field `actors.count`: invalid type: string \"two\", expected usize"
        );
    }

    #[test]
    fn minimal_topology_takes_defaults() {
        let t = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!(t.actors.count, 2);
        assert_eq!(t.learner.batch_size, 256);
        assert_eq!(t.algorithm.name(), "td3");
        assert!(t.env.params.is_empty());
    }

    #[test]
    fn overrides_reach_nested_fields_and_seed_shortcut() {
        let t = Topology::parse(
            MINIMAL,
            "test",
            &[
                "seed=7".into(),
                "algorithm.tau=0.01".into(),
                "env.reward=\"notebook\"".into(),
            ],
        )
        .unwrap();
        assert_eq!(t.run.seed, 7);
        match t.algorithm {
            AlgorithmConfig::Td3(c) => assert_eq!(c.tau, 0.01),
            _ => panic!("td3 expected"),
        }
        assert_eq!(t.env.params["reward"].as_str(), Some("notebook"));
    }

    #[test]
    fn unknown_field_is_named() {
        let text = format!("{MINIMAL}\n[actors]\ncuont = 3\n");
        let err = Topology::parse(&text, "test", &[]).unwrap_err().to_string();
        assert!(err.contains("cuont"), "{err}");
    }

    #[test]
    fn out_of_range_names_field_value_and_expectation() {
        let err = Topology::parse(MINIMAL, "test", &["actors.count=0".into()])
            .unwrap_err()
            .to_string();
        assert_eq!(err, "field `actors.count`: value 0, expected 1..=32");
        let err = Topology::parse(MINIMAL, "test", &["algorithm.gamma=1.5".into()])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("algorithm.gamma") && err.contains("1.5"),
            "{err}"
        );
    }

    #[test]
    fn nice_levels_are_zero_unless_asked_for_and_never_negative() {
        let topology = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!((topology.actors.nice, topology.replay.nice), (0, 0));
        let set = ["actors.nice=10".into(), "replay.nice=19".into()];
        let topology = Topology::parse(MINIMAL, "test", &set).unwrap();
        assert_eq!((topology.actors.nice, topology.replay.nice), (10, 19));
        for (field, value) in [("actors.nice", -5), ("replay.nice", 20)] {
            let err = Topology::parse(MINIMAL, "test", &[format!("{field}={value}")])
                .unwrap_err()
                .to_string();
            assert_eq!(
                err,
                format!("field `{field}`: value {value}, expected {NICE_RANGE}")
            );
        }
    }

    const DQN: &str = r#"
        [run]
        name = "t"
        learner_updates = 10
        [env]
        id = "intersection"
        [algorithm]
        name = "double-dqn"
    "#;

    #[test]
    fn n_step_defaults_to_one_and_is_checked_for_every_algorithm() {
        for (text, name) in [
            (MINIMAL, "td3"),
            (MINIMAL, "ddpg"),
            (MINIMAL, "ddpg-dqn-clipped"),
            (DQN, "dqn"),
            (DQN, "double-dqn"),
            (DQN, "dueling-dqn"),
            (DQN, "munchausen-dqn"),
            (DQN, "qr-dqn"),
        ] {
            let set_name = format!("algorithm.name=\"{name}\"");
            let t = Topology::parse(text, "test", std::slice::from_ref(&set_name)).unwrap();
            assert_eq!(
                (t.algorithm.n_step(), t.algorithm.gamma()),
                (1, 0.99),
                "{name}"
            );
            let parse = |n: &str| {
                Topology::parse(
                    text,
                    "test",
                    &[set_name.clone(), format!("algorithm.n_step={n}")],
                )
            };
            let t = parse("3").unwrap();
            assert_eq!(t.algorithm.n_step(), 3, "{name}");
            for bad in ["0", "101"] {
                assert_eq!(
                    parse(bad).unwrap_err().to_string(),
                    format!(
                        "field `algorithm.n_step`: value {bad}, expected an integer in 1..=100 \
                         (steps per n-step return; 1 = one-step TD)"
                    ),
                    "{name}"
                );
            }
        }
        let t = Topology::parse(MINIMAL, "test", &["algorithm.gamma=0.5".into()]).unwrap();
        assert_eq!(t.algorithm.gamma(), 0.5);
    }

    #[test]
    fn dqn_family_takes_the_tutorial_defaults() {
        let t = Topology::parse(DQN, "test", &[]).unwrap();
        assert_eq!(t.algorithm.name(), "double-dqn");
        let q = t.algorithm.q_learning().unwrap();
        assert_eq!(q.network, QNetworkKind::Mlp);
        assert_eq!(q.hidden, vec![1024, 512]);
        assert_eq!(q.cnn_channels, vec![32, 64, 64]);
        assert_eq!(q.obs_shape, vec![15, 7]);
        assert_eq!(q.attention_embedding, vec![64, 64]);
        assert_eq!((q.attention_heads, q.attention_presence_column), (2, 0));
        assert_eq!((q.lr, q.gamma), (1e-3, 0.99));
        assert_eq!(q.target_update_every, 10);
        assert_eq!(q.loss, QLoss::Mse);
        assert_eq!(q.epsilon, EpsilonConfig::default());
        assert_eq!(t.algorithm.actor_hidden(), &[1024, 512]);
        assert!(Topology::parse(MINIMAL, "test", &[])
            .unwrap()
            .algorithm
            .q_learning()
            .is_none());

        let t = Topology::parse(
            DQN,
            "test",
            &[
                "algorithm.name=\"dueling-dqn\"".into(),
                "algorithm.network=\"cnn\"".into(),
                "algorithm.loss=\"huber\"".into(),
                "algorithm.epsilon={ schedule = \"apex\" }".into(),
            ],
        )
        .unwrap();
        let q = t.algorithm.q_learning().unwrap();
        assert_eq!(t.algorithm.name(), "dueling-dqn");
        assert_eq!((q.network, q.loss), (QNetworkKind::Cnn, QLoss::Huber));
        assert_eq!(
            q.epsilon,
            EpsilonConfig::Apex {
                base: 0.4,
                alpha: 7.0
            }
        );
    }

    #[test]
    fn intersection_topology_has_the_tutorial_settings() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/topologies/intersection-double-dqn.toml");
        let t = Topology::load(&path, &[]).unwrap();
        assert_eq!(
            (t.env.id.as_str(), t.algorithm.name()),
            ("intersection", "double-dqn")
        );
        let q = t.algorithm.q_learning().unwrap();
        assert_eq!(q.hidden, vec![1024, 512]);
        assert_eq!((q.lr, q.gamma, q.target_update_every), (1e-3, 0.99, 10));
        assert_eq!(t.learner.batch_size, 64);
        // the measured placement: two learner threads on both cores, the rest yielding
        assert_eq!((t.learner.threads, t.learner.cpu), (2, None));
        assert_eq!((t.actors.nice, t.replay.nice), (10, 10));
    }

    #[test]
    fn dqn_family_errors_name_field_value_and_expectation() {
        let cases = [
            (
                "algorithm.network=\"rnn\"",
                "rnn",
            ),
            (
                "algorithm.obs_shape=[15]",
                "field `algorithm.obs_shape`: value [15], expected [rows, cols], both ≥ 1",
            ),
            (
                "algorithm.max_grad_norm=-1.0",
                "field `algorithm.max_grad_norm`: value -1, expected a finite norm ≥ 0 (0 = no clipping)",
            ),
            (
                "algorithm.epsilon={ schedule = \"linear\", end = 1.5 }",
                "field `algorithm.epsilon.end`: value 1.5, expected a probability in [0, 1]",
            ),
            (
                "algorithm.epsilon={ schedule = \"exponential\", decay_steps = 0 }",
                "field `algorithm.epsilon.decay_steps`: value 0, expected ≥ 1",
            ),
            (
                "algorithm.epsilon={ schedule = \"apex\", alpha = -7.0 }",
                "field `algorithm.epsilon.alpha`: value -7, expected a finite α ≥ 0",
            ),
            (
                "algorithm.q_average_tau=1.5",
                "field `algorithm.q_average_tau`: value 1.5, expected a rate in [0, 1] (0 = no \
                 averaged Q-network)",
            ),
            (
                "algorithm.huber_delta=0.0",
                "field `algorithm.huber_delta`: value 0, expected a finite threshold > 0",
            ),
            (
                "algorithm.entropy_temperature=0.0",
                "field `algorithm.entropy_temperature`: value 0, expected a finite temperature > 0",
            ),
            (
                "algorithm.quantiles=0",
                "field `algorithm.quantiles`: value 0, expected 1..=1024 return quantiles per action",
            ),
            (
                "algorithm.munchausen_alpha=1.5",
                "field `algorithm.munchausen_alpha`: value 1.5, expected a scale in [0, 1]",
            ),
            (
                "algorithm.munchausen_log_clip=0.5",
                "field `algorithm.munchausen_log_clip`: value 0.5, expected a finite lower bound ≤ 0 \
                 for τ·log π",
            ),
            (
                "algorithm.cnn_channels=[]",
                "field `algorithm.cnn_channels`: value [], expected at least one layer",
            ),
            ("algorithm.actor_hidden=[64]", "actor_hidden"),
            (
                "algorithm.demo_rows=0",
                "field `algorithm.demo_rows`: value 0, expected 1..=65536 demonstration rows per update",
            ),
            (
                "algorithm.demo_margin=0.0",
                "field `algorithm.demo_margin`: value 0, expected a finite margin > 0",
            ),
            (
                "algorithm.n_step=3",
                "field `algorithm.n_step`: value 3, expected 1 with algorithm.demonstrations = \
                 \"d\": its rows are one-step transitions",
            ),
            (
                "algorithm.attention_heads=3",
                "field `algorithm.attention_heads`: value 3, expected a divisor ≥ 1 of the \
                 attention feature size 64 (the last attention_embedding width), which the heads \
                 split evenly",
            ),
            (
                "algorithm.attention_heads=0",
                "field `algorithm.attention_heads`: value 0, expected a divisor ≥ 1",
            ),
            (
                "algorithm.attention_presence_column=7",
                "field `algorithm.attention_presence_column`: value 7, expected a column index \
                 below 7 (obs_shape's columns, the features per row)",
            ),
            (
                "algorithm.attention_embedding=[]",
                "field `algorithm.attention_embedding`: value [], expected at least one layer",
            ),
        ];
        for (assignment, expected) in cases {
            let mut sets = vec![assignment.to_string()];
            if assignment.contains("cnn_channels") {
                sets.push("algorithm.network=\"cnn\"".into());
            }
            if assignment.contains("demo_") || assignment.contains("n_step") {
                // Checked only when there are demonstrations.
                assert!(Topology::parse(DQN, "test", &[assignment.to_string()]).is_ok());
                sets.push("algorithm.demonstrations=\"d\"".into());
            }
            if assignment.contains("attention_") {
                sets.push("algorithm.network=\"ego-attention\"".into());
                // Ignored by the other networks, as cnn_channels is.
                assert!(Topology::parse(DQN, "test", &[assignment.to_string()]).is_ok());
            }
            let err = Topology::parse(DQN, "test", &sets).unwrap_err().to_string();
            assert!(err.contains(expected), "{assignment}: {err}");
        }
    }

    #[test]
    fn replay_sampler_and_per_fields_are_checked() {
        let t = Topology::parse(MINIMAL, "test", &[]).unwrap();
        assert_eq!(t.replay.sampler, "uniform");
        assert!(!t.replay.prioritized());
        assert_eq!(
            (t.replay.alpha, t.replay.beta0, t.replay.priority_eps),
            (0.6, 0.4, 1e-6)
        );
        let t = Topology::parse(MINIMAL, "test", &["replay.sampler=prioritized".into()]).unwrap();
        assert!(t.replay.prioritized());
        let cases = [
            (
                "replay.sampler=\"rank\"",
                "field `replay.sampler`: value \"rank\", expected \"uniform\" or \"prioritized\"",
            ),
            (
                "replay.alpha=1.5",
                "field `replay.alpha`: value 1.5, expected an exponent in [0, 1]",
            ),
            (
                "replay.beta0=-0.1",
                "field `replay.beta0`: value -0.1, expected an exponent in [0, 1]",
            ),
            (
                "replay.beta_steps=0",
                "field `replay.beta_steps`: value 0, expected ≥ 1",
            ),
            (
                "replay.priority_eps=0.0",
                "field `replay.priority_eps`: value 0, expected a finite ε > 0",
            ),
            (
                "replay.alpha=nan",
                "field `replay.alpha`: value NaN, expected an exponent in [0, 1]",
            ),
        ];
        for (assignment, message) in cases {
            let err = Topology::parse(MINIMAL, "test", &[assignment.into()])
                .unwrap_err()
                .to_string();
            assert_eq!(err, message, "{assignment}");
        }
    }

    #[test]
    fn unknown_algorithm_is_refused() {
        let err = Topology::parse(MINIMAL, "test", &["algorithm.name=\"sac\"".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("sac"), "{err}");
    }
}
