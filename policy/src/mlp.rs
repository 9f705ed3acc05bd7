//! Policies the actors run: a batch of observations in, a batch of actions out. The MLP runs on
//! nalgebra so actor processes never load libtorch; a learner test holds it equal to tch.
//! Q-networks (discrete actions) are in [`crate::q_network`]; [`crate::load`] picks between
//! them.

use nalgebra::{DMatrix, DVector};
use shmrl_envs::Space;
use shmrl_proto::config::{AlgorithmConfig, ConfigError};
use shmrl_proto::layout::{actor_tensor_name, PolicyLayout, ACTOR_PREFIX};
use std::path::Path;

pub trait Policy {
    /// `obs` holds `batch` rows of the observation, `actions` receives `batch` rows of actions.
    fn act(&mut self, obs: &[f32], batch: usize, actions: &mut [f32]);
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy weights: {len} values, expected {expected} for layer sizes {sizes:?}")]
    Length {
        len: usize,
        expected: usize,
        sizes: Vec<usize>,
    },
    #[error("policy layer sizes {0:?}: expected at least an input and an output size, none zero")]
    Layout(Vec<usize>),
    #[error("checkpoint {path}: {message}")]
    Checkpoint { path: String, message: String },
    #[error("Q-network weights: {len} values, expected {expected} for layout {layout}")]
    QLength {
        len: usize,
        expected: usize,
        layout: String,
    },
    #[error("algorithm {algorithm} needs {needs} actions; env {env} has {space}")]
    ActionSpace {
        algorithm: String,
        needs: &'static str,
        env: String,
        space: String,
    },
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// The layout of the policy `algorithm` trains on an env with these spaces (what the learner
/// broadcasts and the actors run). Refuses a Q-learner on continuous actions, an actor–critic
/// on discrete actions, and a CNN that does not fit the observation.
pub fn layout_for_env(
    algorithm: &AlgorithmConfig,
    env_id: &str,
    obs_dim: usize,
    action_space: &Space,
) -> Result<PolicyLayout, PolicyError> {
    let mismatch = |needs| PolicyError::ActionSpace {
        algorithm: algorithm.name().to_string(),
        needs,
        env: env_id.to_string(),
        space: match action_space {
            Space::Box { low, .. } => format!("Box({})", low.len()),
            Space::Discrete(n) => format!("Discrete({n})"),
        },
    };
    let outputs = match (algorithm.q_learning().is_some(), action_space) {
        (true, Space::Discrete(n)) => *n,
        (false, Space::Box { low, .. }) => low.len(),
        (true, Space::Box { .. }) => return Err(mismatch("discrete")),
        (false, Space::Discrete(_)) => return Err(mismatch("continuous (Box)")),
    };
    Ok(PolicyLayout::for_algorithm(algorithm, obs_dim, outputs)?)
}

/// The `policy_layout` recorded in `<stem>.json`, if the checkpoint has one (checkpoints of
/// actor–critic runs written before layouts were recorded do not).
pub fn checkpoint_layout(stem: &Path) -> Result<Option<PolicyLayout>, PolicyError> {
    let Some(meta) = checkpoint_metadata(stem)? else {
        return Ok(None);
    };
    let err = |message: String| PolicyError::Checkpoint {
        path: stem.with_extension("json").display().to_string(),
        message,
    };
    match meta.get("policy_layout") {
        None => Ok(None),
        Some(v) => serde_json::from_value(v.clone())
            .map(Some)
            .map_err(|e| err(format!("policy_layout: {e}"))),
    }
}

/// `<stem>.json` parsed, or None when there is no such file.
pub(crate) fn checkpoint_metadata(stem: &Path) -> Result<Option<serde_json::Value>, PolicyError> {
    let path = stem.with_extension("json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| PolicyError::Checkpoint {
            path: path.display().to_string(),
            message: e.to_string(),
        })
}

/// The checkpoint's `policy_prefix`, when its JSON names one.
fn checkpoint_policy_prefix(stem: &Path) -> Result<Option<String>, PolicyError> {
    let Some(meta) = checkpoint_metadata(stem)? else {
        return Ok(None);
    };
    match meta.get("policy_prefix") {
        None => Ok(None),
        Some(serde_json::Value::String(prefix)) => Ok(Some(prefix.clone())),
        Some(other) => Err(PolicyError::Checkpoint {
            path: stem.with_extension("json").display().to_string(),
            message: format!("policy_prefix is {other}, expected a string"),
        }),
    }
}

/// Linear layers with ReLU between them and tanh after the last (actions in [-1, 1]).
#[derive(Debug, Clone)]
pub struct MlpPolicy {
    layers: Vec<(DMatrix<f32>, DVector<f32>)>,
    layer_sizes: Vec<usize>,
    tanh_output: bool,
    scratch: Vec<DMatrix<f32>>,
}

pub use shmrl_proto::layout::mlp_parameter_count as parameter_count;

impl MlpPolicy {
    /// `flat` is laid out layer by layer: weight row-major `[out][in]` (torch's Linear), then bias.
    pub fn from_flat(
        layer_sizes: &[usize],
        flat: &[f32],
        tanh_output: bool,
    ) -> Result<MlpPolicy, PolicyError> {
        if layer_sizes.len() < 2 || layer_sizes.contains(&0) {
            return Err(PolicyError::Layout(layer_sizes.to_vec()));
        }
        let expected = parameter_count(layer_sizes);
        if flat.len() != expected {
            return Err(PolicyError::Length {
                len: flat.len(),
                expected,
                sizes: layer_sizes.to_vec(),
            });
        }
        let mut layers = Vec::with_capacity(layer_sizes.len() - 1);
        let mut offset = 0;
        for w in layer_sizes.windows(2) {
            let (n_in, n_out) = (w[0], w[1]);
            let weight = DMatrix::from_row_slice(n_out, n_in, &flat[offset..offset + n_in * n_out]);
            offset += n_in * n_out;
            let bias = DVector::from_column_slice(&flat[offset..offset + n_out]);
            offset += n_out;
            layers.push((weight, bias));
        }
        Ok(MlpPolicy {
            layers,
            layer_sizes: layer_sizes.to_vec(),
            tanh_output,
            scratch: Vec::new(),
        })
    }

    /// Reads the evaluated actor of a checkpoint written by the learner (`<stem>.safetensors`,
    /// tensors `<prefix>.l{i}.weight` / `<prefix>.l{i}.bias` with the prefix from `<stem>.json`'s
    /// `policy_prefix`, `actor` without one), without libtorch.
    pub fn from_checkpoint(stem: &Path) -> Result<MlpPolicy, PolicyError> {
        let prefix = checkpoint_policy_prefix(stem)?.unwrap_or_else(|| ACTOR_PREFIX.to_string());
        let path = stem.with_extension("safetensors");
        let err = |message: String| PolicyError::Checkpoint {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(&path).map_err(|e| err(e.to_string()))?;
        let tensors =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
        let mut flat = Vec::new();
        let mut sizes = Vec::new();
        for i in 0.. {
            let (weight_name, bias_name) = (
                actor_tensor_name(&prefix, i, "weight"),
                actor_tensor_name(&prefix, i, "bias"),
            );
            let Ok(weight) = tensors.tensor(&weight_name) else {
                break;
            };
            let bias = tensors
                .tensor(&bias_name)
                .map_err(|e| err(format!("{bias_name}: {e}")))?;
            let shape = weight.shape();
            if shape.len() != 2 || weight.dtype() != safetensors::Dtype::F32 {
                return Err(err(format!(
                    "{weight_name}: shape {shape:?} {:?}, expected a 2-D f32 matrix",
                    weight.dtype()
                )));
            }
            if sizes.is_empty() {
                sizes.push(shape[1]);
            } else if sizes.last() != Some(&shape[1]) {
                return Err(err(format!(
                    "{weight_name}: input size {}, expected {}",
                    shape[1],
                    sizes.last().unwrap()
                )));
            }
            sizes.push(shape[0]);
            flat.extend(f32s(weight.data()));
            flat.extend(f32s(bias.data()));
        }
        if sizes.is_empty() {
            return Err(err(format!(
                "no tensor {}",
                actor_tensor_name(&prefix, 0, "weight")
            )));
        }
        MlpPolicy::from_flat(&sizes, &flat, true)
    }

    pub fn layer_sizes(&self) -> &[usize] {
        &self.layer_sizes
    }

    pub fn input_dim(&self) -> usize {
        self.layer_sizes[0]
    }

    pub fn output_dim(&self) -> usize {
        *self.layer_sizes.last().unwrap()
    }
}

pub(crate) fn f32s(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

impl Policy for MlpPolicy {
    fn act(&mut self, obs: &[f32], batch: usize, actions: &mut [f32]) {
        assert_eq!(
            obs.len(),
            batch * self.input_dim(),
            "observation batch size"
        );
        assert_eq!(
            actions.len(),
            batch * self.output_dim(),
            "action batch size"
        );
        // Column-major [in × batch]: each observation row becomes one column, no copy of layout.
        let input = DMatrix::from_column_slice(self.input_dim(), batch, obs);
        if self.scratch.len() != self.layers.len() || self.scratch[0].ncols() != batch {
            self.scratch = self
                .layers
                .iter()
                .map(|(w, _)| DMatrix::zeros(w.nrows(), batch))
                .collect();
        }
        let last = self.layers.len() - 1;
        for (i, (weight, bias)) in self.layers.iter().enumerate() {
            let (before, rest) = self.scratch.split_at_mut(i);
            let out = &mut rest[0];
            let x = if i == 0 { &input } else { &before[i - 1] };
            weight.mul_to(x, out);
            for mut column in out.column_iter_mut() {
                column += bias;
                if i < last {
                    column.apply(|v| *v = v.max(0.0));
                } else if self.tanh_output {
                    column.apply(|v| *v = v.tanh());
                }
            }
        }
        actions.copy_from_slice(self.scratch[last].as_slice());
    }
}

/// Uniform actions within the action bounds.
pub struct RandomPolicy {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
    pub rng: rand_chacha::ChaCha8Rng,
}

impl Policy for RandomPolicy {
    fn act(&mut self, _obs: &[f32], batch: usize, actions: &mut [f32]) {
        use rand::Rng;
        let dim = self.low.len();
        for row in 0..batch {
            for j in 0..dim {
                actions[row * dim + j] = self.rng.gen_range(self.low[j]..=self.high[j]);
            }
        }
    }
}

/// Uniformly random action indices `0..n` of a discrete action space, one float each.
pub struct DiscreteRandomPolicy {
    pub n: usize,
    pub rng: rand_chacha::ChaCha8Rng,
}

impl Policy for DiscreteRandomPolicy {
    fn act(&mut self, _obs: &[f32], batch: usize, actions: &mut [f32]) {
        use rand::Rng;
        for a in actions.iter_mut().take(batch) {
            *a = self.rng.gen_range(0..self.n) as f32;
        }
    }
}

/// The same action every step (a baseline: zero action = hover thrust, no torque).
pub struct ConstantPolicy(pub Vec<f32>);

impl Policy for ConstantPolicy {
    fn act(&mut self, _obs: &[f32], batch: usize, actions: &mut [f32]) {
        for row in actions.chunks_exact_mut(self.0.len()).take(batch) {
            row.copy_from_slice(&self.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_matches_hand_computation() {
        // 2 → 2 → 1: W0 = [[1, -1], [0.5, 2]], b0 = [0, -1], W1 = [[1, 1]], b1 = [0.1]
        let flat = [1.0, -1.0, 0.5, 2.0, 0.0, -1.0, 1.0, 1.0, 0.1];
        let mut p = MlpPolicy::from_flat(&[2, 2, 1], &flat, true).unwrap();
        let obs = [1.0, 2.0, 3.0, -1.0];
        let mut out = [0.0; 2];
        p.act(&obs, 2, &mut out);
        // row 0: h = relu([1-2, 0.5+4-1]) = [0, 3.5]; y = tanh(3.6)
        // row 1: h = relu([3+1, 1.5-2-1]) = [4, 0]; y = tanh(4.1)
        assert!((out[0] - 3.6f32.tanh()).abs() < 1e-6);
        assert!((out[1] - 4.1f32.tanh()).abs() < 1e-6);
    }

    #[test]
    fn layout_for_env_refuses_an_algorithm_of_the_other_action_kind() {
        let dqn: AlgorithmConfig = toml::from_str("name = \"dqn\"").unwrap();
        let td3: AlgorithmConfig = toml::from_str("name = \"td3\"").unwrap();
        let boxed = Space::Box {
            low: vec![-1.0; 2],
            high: vec![1.0; 2],
        };
        let err = layout_for_env(&dqn, "quadrotor", 9, &boxed).unwrap_err();
        assert_eq!(
            err.to_string(),
            "algorithm dqn needs discrete actions; env quadrotor has Box(2)"
        );
        let err = layout_for_env(&td3, "intersection", 105, &Space::Discrete(3)).unwrap_err();
        assert_eq!(
            err.to_string(),
            "algorithm td3 needs continuous (Box) actions; env intersection has Discrete(3)"
        );
        match layout_for_env(&dqn, "intersection", 105, &Space::Discrete(3)).unwrap() {
            PolicyLayout::QNetwork(q) => assert_eq!((q.obs_dim, q.actions), (105, 3)),
            other => panic!("{other:?}"),
        }
        let cnn: AlgorithmConfig = toml::from_str("name = \"dqn\"\nnetwork = \"cnn\"").unwrap();
        let err = layout_for_env(&cnn, "other", 12, &Space::Discrete(3)).unwrap_err();
        assert!(err.to_string().contains("algorithm.obs_shape"), "{err}");
    }

    #[test]
    fn a_cnn_over_the_intersection_with_the_time_column_reads_15_by_8() {
        let params: toml::Table = "observation.time_feature = true".parse().unwrap();
        let env = shmrl_envs::make("intersection", &params).unwrap();
        let (obs_dim, actions) = (env.observation_space().dim(), env.action_space());
        assert_eq!(obs_dim, 120);
        let cnn = |shape: &str| -> AlgorithmConfig {
            toml::from_str(&format!(
                "name = \"dqn\"\nnetwork = \"cnn\"\nobs_shape = {shape}"
            ))
            .unwrap()
        };
        let err = layout_for_env(&cnn("[15, 7]"), "intersection", obs_dim, &actions).unwrap_err();
        assert!(
            err.to_string().contains("observation size 120"),
            "the default shape is refused naming the size: {err}"
        );
        match layout_for_env(&cnn("[15, 8]"), "intersection", obs_dim, &actions).unwrap() {
            PolicyLayout::QNetwork(q) => {
                let conv = q.conv.unwrap();
                assert_eq!((q.obs_dim, conv.rows, conv.cols), (120, 15, 8));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn discrete_random_policy_draws_every_index_uniformly() {
        use rand::SeedableRng;
        let mut p = DiscreteRandomPolicy {
            n: 3,
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(1),
        };
        let mut actions = vec![0.0f32; 30_000];
        p.act(&[], 30_000, &mut actions);
        for i in 0..3 {
            let share = actions.iter().filter(|&&a| a == i as f32).count() as f64 / 30_000.0;
            assert!((share - 1.0 / 3.0).abs() < 0.01, "action {i}: {share}");
        }
    }

    #[test]
    fn wrong_length_is_refused_with_sizes() {
        let err = MlpPolicy::from_flat(&[2, 2, 1], &[0.0; 8], true).unwrap_err();
        assert_eq!(
            err.to_string(),
            "policy weights: 8 values, expected 9 for layer sizes [2, 2, 1]"
        );
    }
}
