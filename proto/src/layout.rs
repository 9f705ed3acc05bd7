//! The policy network the actors run, described well enough to rebuild its forward pass from
//! the flat weights the learner broadcasts or from a checkpoint. The learner builds its tch
//! network from this same description, so the two sides agree by construction; the layout hash
//! in every weights header makes an actor refuse weights of another layout.
//!
//! # Flat weights
//!
//! * [`PolicyLayout::TanhMlp`]: layer by layer, weight row-major `[out][in]` (torch's Linear),
//!   then bias `[out]`.
//! * [`PolicyLayout::QNetwork`]: the tensors of [`QNetworkLayout::tensors`], in that order, each
//!   row-major in torch's layout (a convolution weight is `[out_channels, in_channels, 3, 3]`,
//!   an attention projection `[out, in]` like any Linear weight).

use crate::config::{AlgorithmConfig, ConfigError, QNetworkKind};
use crate::spec::{fnv1a, layout_hash};
use serde::{Deserialize, Serialize};

/// Side of the square convolution kernel; padding 1 keeps rows × cols.
pub const CONV_KERNEL: usize = 3;
/// Side of the max-pool window (stride 1, no padding): each block trims 2 rows and 2 columns.
pub const POOL_KERNEL: usize = 3;
/// Batch-norm ε (torch's default).
pub const BATCH_NORM_EPS: f64 = 1e-5;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum PolicyLayout {
    /// Deterministic actor μ(s): Linear layers `[obs, hidden..., action]`, ReLU between them,
    /// tanh after the last.
    TanhMlp { layer_sizes: Vec<usize> },
    /// Q(s, ·) over discrete actions; the actors act greedily on it (plus ε).
    QNetwork(QNetworkLayout),
}

/// A Q-network: an optional convolutional or ego-attention torso (at most one), dense hidden
/// layers, a plain or dueling head.
///
/// Forward pass: the observation `[obs_dim]`; with `conv`, read as a one-channel `rows × cols`
/// image (row-major) through blocks of conv 3×3 (padding 1, no bias) → batch norm (running
/// statistics) → ReLU → max-pool 3×3 stride 1, flattened channel-major (torch's `flatten`);
/// with `attention`, see [`EgoAttentionTorso`]; then each `hidden` Linear followed by ReLU;
/// then the head: `out` (Q = Linear), or `value` and `advantage` with Q = V + A − mean(A).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QNetworkLayout {
    pub obs_dim: usize,
    pub conv: Option<ConvTorso>,
    /// Absent from the JSON when `None`, so layouts without it keep their JSON and hash.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attention: Option<EgoAttentionTorso>,
    pub hidden: Vec<usize>,
    pub dueling: bool,
    pub actions: usize,
    /// Return quantiles per action (QR-DQN): the plain head has `actions × quantiles` outputs,
    /// action-major (output `a·quantiles + j` is quantile j of action a), and Q(s, a) is their
    /// mean. 1 = one value per action; absent from the JSON then, so such layouts keep their
    /// JSON and hash.
    #[serde(default = "one_quantile", skip_serializing_if = "is_one_quantile")]
    pub quantiles: usize,
}

fn one_quantile() -> usize {
    1
}

fn is_one_quantile(n: &usize) -> bool {
    *n == 1
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvTorso {
    pub rows: usize,
    pub cols: usize,
    /// Output channels of each block (the input has one channel).
    pub channels: Vec<usize>,
}

/// Social Attention's ego-attention torso (Leurent & Mercat 2019), as rl-agents'
/// `EgoAttentionNetwork` without self-attention.
///
/// The observation is `rows` vehicles × `cols` features, row-major, row 0 the ego. Every row
/// (with `ego_in_rows`: the row followed by the ego's row, `2·cols` inputs) goes through the
/// same embedding MLP (`embedding.l{i}`, ReLU after every layer, the last
/// included) to `F` = the last embedding width. The ego's embedding `e₀` is projected to the
/// query, every row's embedding to keys and values (`attention.query`, `.key`, `.value`:
/// `[F, F]` Linear weights without bias). Head `h` takes features `h·d .. (h+1)·d`
/// (`d = F / heads`) of each: scores `q·kᵣ / √d` over the rows, −∞ for rows whose
/// `presence_column` is below 0.5 (never for the ego, so the softmax has a finite entry),
/// softmax, then the weighted sum of the values. The heads' outputs, concatenated in head
/// order, go through `attention.output` (`[F, F]`, no bias) and are averaged with `e₀`:
/// features = (output + e₀) / 2, `F` of them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EgoAttentionTorso {
    pub rows: usize,
    pub cols: usize,
    pub presence_column: usize,
    /// Widths of the embedding layers; the last is the feature size `F`.
    pub embedding: Vec<usize>,
    pub heads: usize,
    /// Every row's embedding also sees the ego's row, so a vehicle's features can say how it
    /// stands to the ego (a conflict ahead, a gap closing), which attention over separately
    /// embedded rows can only weigh, not compute. Absent from the JSON when false, so layouts
    /// without it keep their JSON and hash.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub ego_in_rows: bool,
}

impl EgoAttentionTorso {
    /// Inputs of the first embedding layer: a row, and with `ego_in_rows` the ego's row after it.
    pub fn embedding_inputs(&self) -> usize {
        if self.ego_in_rows {
            2 * self.cols
        } else {
            self.cols
        }
    }

    /// The feature size `F` (queries, keys, values and the torso's output).
    pub fn feature(&self) -> usize {
        *self
            .embedding
            .last()
            .expect("an attention torso has an embedding")
    }

    /// Features per head, `F / heads`.
    pub fn head_dim(&self) -> usize {
        self.feature() / self.heads
    }
}

impl ConvTorso {
    /// `(channels, rows, cols)` after the last block.
    pub fn output_shape(&self) -> (usize, usize, usize) {
        let trim = (POOL_KERNEL - 1) * self.channels.len();
        (
            *self.channels.last().expect("a conv torso has blocks"),
            self.rows - trim,
            self.cols - trim,
        )
    }
}

impl QNetworkLayout {
    /// Inputs of the first dense layer (or of the head when `hidden` is empty).
    pub fn features(&self) -> usize {
        if let Some(a) = &self.attention {
            return a.feature();
        }
        match &self.conv {
            None => self.obs_dim,
            Some(c) => {
                let (ch, r, w) = c.output_shape();
                ch * r * w
            }
        }
    }

    /// Refuses a layout no forward pass can run (one read from a checkpoint's JSON can be
    /// anything): both torsos, or an attention torso that does not fit the observation.
    pub fn check(&self) -> Result<(), ConfigError> {
        let invalid = |field: &str, value: String, expected: String| ConfigError::Invalid {
            field: format!("policy_layout.{field}"),
            value,
            expected,
        };
        if self.quantiles == 0 || (self.quantiles > 1 && self.dueling) {
            return Err(invalid(
                "quantiles",
                format!("{} (dueling: {})", self.quantiles, self.dueling),
                "≥ 1, and 1 with a dueling head".into(),
            ));
        }
        let Some(a) = &self.attention else {
            return Ok(());
        };
        if self.conv.is_some() {
            return Err(invalid(
                "conv",
                "a conv torso beside an attention torso".into(),
                "at most one torso".into(),
            ));
        }
        if a.rows == 0 || a.rows * a.cols != self.obs_dim {
            return Err(invalid(
                "attention.rows",
                format!("{} rows × {} cols", a.rows, a.cols),
                format!("rows ≥ 1 and rows × cols = obs_dim {}", self.obs_dim),
            ));
        }
        if a.presence_column >= a.cols {
            return Err(invalid(
                "attention.presence_column",
                a.presence_column.to_string(),
                format!("a column index below {}", a.cols),
            ));
        }
        if a.embedding.is_empty() || a.embedding.contains(&0) {
            return Err(invalid(
                "attention.embedding",
                format!("{:?}", a.embedding),
                "at least one layer, none of width 0".into(),
            ));
        }
        if a.heads == 0 || !a.feature().is_multiple_of(a.heads) {
            return Err(invalid(
                "attention.heads",
                a.heads.to_string(),
                format!("a divisor ≥ 1 of the feature size {}", a.feature()),
            ));
        }
        Ok(())
    }

    /// Every tensor of the network, in the order of the flat weights, with its shape. Names are
    /// those of the tch variables (and, under the prefix `q.`, of a checkpoint).
    pub fn tensors(&self) -> Vec<(String, Vec<usize>)> {
        let mut out = Vec::new();
        if let Some(conv) = &self.conv {
            let mut in_channels = 1;
            for (i, &c) in conv.channels.iter().enumerate() {
                out.push((
                    format!("conv{i}.weight"),
                    vec![c, in_channels, CONV_KERNEL, CONV_KERNEL],
                ));
                for part in ["weight", "bias", "running_mean", "running_var"] {
                    out.push((format!("bn{i}.{part}"), vec![c]));
                }
                in_channels = c;
            }
        }
        if let Some(a) = &self.attention {
            let mut inputs = a.embedding_inputs();
            for (i, &e) in a.embedding.iter().enumerate() {
                out.push((format!("embedding.l{i}.weight"), vec![e, inputs]));
                out.push((format!("embedding.l{i}.bias"), vec![e]));
                inputs = e;
            }
            for part in ["query", "key", "value", "output"] {
                out.push((format!("attention.{part}.weight"), vec![inputs, inputs]));
            }
        }
        let mut inputs = self.features();
        for (i, &h) in self.hidden.iter().enumerate() {
            out.push((format!("l{i}.weight"), vec![h, inputs]));
            out.push((format!("l{i}.bias"), vec![h]));
            inputs = h;
        }
        let heads: &[(&str, usize)] = if self.dueling {
            &[("value", 1), ("advantage", self.actions)]
        } else {
            &[("out", self.actions * self.quantiles)]
        };
        for &(name, n) in heads {
            out.push((format!("{name}.weight"), vec![n, inputs]));
            out.push((format!("{name}.bias"), vec![n]));
        }
        out
    }
}

impl PolicyLayout {
    /// The layout of the policy that `config` trains for an env with `obs_dim` observations and
    /// `outputs` = the action dimension (actor–critic) or the number of discrete actions
    /// (Q-learning). Refuses a CNN or ego-attention network whose `obs_shape` does not match the
    /// observation, and a CNN that trims the image to nothing.
    pub fn for_algorithm(
        config: &AlgorithmConfig,
        obs_dim: usize,
        outputs: usize,
    ) -> Result<PolicyLayout, ConfigError> {
        let Some(q) = config.q_learning() else {
            let layer_sizes = [&[obs_dim][..], config.actor_hidden(), &[outputs]].concat();
            return Ok(PolicyLayout::TanhMlp { layer_sizes });
        };
        let (rows, cols) = (q.obs_shape[0], q.obs_shape[1]);
        if q.network != QNetworkKind::Mlp && rows * cols != obs_dim {
            return Err(ConfigError::Invalid {
                field: "algorithm.obs_shape".into(),
                value: format!("{:?} ({} values)", q.obs_shape, rows * cols),
                expected: format!("rows × cols = the env's observation size {obs_dim}"),
            });
        }
        let attention = (q.network == QNetworkKind::EgoAttention).then(|| EgoAttentionTorso {
            rows,
            cols,
            presence_column: q.attention_presence_column,
            embedding: q.attention_embedding.clone(),
            heads: q.attention_heads,
            ego_in_rows: q.attention_ego_in_rows,
        });
        let conv = match q.network {
            QNetworkKind::Mlp | QNetworkKind::EgoAttention => None,
            QNetworkKind::Cnn => {
                let trim = (POOL_KERNEL - 1) * q.cnn_channels.len();
                if rows <= trim || cols <= trim {
                    return Err(ConfigError::Invalid {
                        field: "algorithm.cnn_channels".into(),
                        value: format!("{:?} ({} blocks)", q.cnn_channels, q.cnn_channels.len()),
                        expected: format!(
                            "at most {} blocks for obs_shape {:?} (each 3×3 stride-1 max-pool \
                             trims 2 rows and 2 columns)",
                            (rows.min(cols) - 1) / (POOL_KERNEL - 1),
                            q.obs_shape
                        ),
                    });
                }
                Some(ConvTorso {
                    rows,
                    cols,
                    channels: q.cnn_channels.clone(),
                })
            }
        };
        let layout = QNetworkLayout {
            obs_dim,
            conv,
            attention,
            hidden: q.hidden.clone(),
            dueling: matches!(config, AlgorithmConfig::DuelingDqn(_)),
            actions: outputs,
            quantiles: match config {
                AlgorithmConfig::QrDqn(_) => q.quantiles,
                _ => 1,
            },
        };
        layout.check()?;
        Ok(PolicyLayout::QNetwork(layout))
    }

    /// Stamped into every weights header. For a tanh MLP it is [`layout_hash`] of the layer
    /// sizes; a Q-network hashes its canonical JSON, so any change of shape, torso or head
    /// changes it.
    pub fn hash(&self) -> u64 {
        match self {
            PolicyLayout::TanhMlp { layer_sizes } => layout_hash(layer_sizes),
            PolicyLayout::QNetwork(q) => {
                let text = serde_json::to_string(q).expect("layout serialises");
                fnv1a(format!("q-network {text}").as_bytes())
            }
        }
    }

    /// Floats of the flat weights.
    pub fn parameter_count(&self) -> usize {
        match self {
            PolicyLayout::TanhMlp { layer_sizes } => mlp_parameter_count(layer_sizes),
            PolicyLayout::QNetwork(q) => q
                .tensors()
                .iter()
                .map(|(_, shape)| shape.iter().product::<usize>())
                .sum(),
        }
    }

    pub fn obs_dim(&self) -> usize {
        match self {
            PolicyLayout::TanhMlp { layer_sizes } => layer_sizes[0],
            PolicyLayout::QNetwork(q) => q.obs_dim,
        }
    }

    /// Floats of one action the policy emits: the action dimension, or 1 (the action index).
    pub fn action_floats(&self) -> usize {
        match self {
            PolicyLayout::TanhMlp { layer_sizes } => *layer_sizes.last().unwrap(),
            PolicyLayout::QNetwork(_) => 1,
        }
    }

    /// A one-line description for error messages.
    pub fn describe(&self) -> String {
        serde_json::to_string(self).expect("layout serialises")
    }
}

/// Parameters of an MLP with these layer sizes `[in, hidden..., out]`: weights plus biases.
pub fn mlp_parameter_count(layer_sizes: &[usize]) -> usize {
    layer_sizes.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
}

/// Checkpoint prefix of an actor–critic's online actor μ (its var store's name).
pub const ACTOR_PREFIX: &str = "actor";
/// Checkpoint prefix of the averaged actor μ̄ (`algorithm.actor_average_tau` > 0), which is
/// then the evaluated policy.
pub const ACTOR_AVERAGE_PREFIX: &str = "actor_average";

/// The checkpoint name of layer `i`'s `part` ("weight" or "bias") of an actor–critic's policy
/// stored under `prefix` (a checkpoint's `policy_prefix`: `actor`, or `actor_average` for the
/// averaged actor): `{prefix}.l{i}.{part}`, torch's `nn.Linear` names under that var store.
pub fn actor_tensor_name(prefix: &str, i: usize, part: &str) -> String {
    format!("{prefix}.l{i}.{part}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(text: &str) -> AlgorithmConfig {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn tanh_mlp_keeps_the_layer_size_hash() {
        let layout = PolicyLayout::for_algorithm(&config("name = \"td3\""), 9, 2).unwrap();
        assert_eq!(
            layout,
            PolicyLayout::TanhMlp {
                layer_sizes: vec![9, 256, 256, 2]
            }
        );
        assert_eq!(layout.hash(), layout_hash(&[9, 256, 256, 2]));
        assert_eq!(
            layout.parameter_count(),
            9 * 256 + 256 + 256 * 256 + 256 + 256 * 2 + 2
        );
    }

    #[test]
    fn cnn_tensors_shapes_and_count() {
        let text =
            "name = \"dueling-dqn\"\nnetwork = \"cnn\"\ncnn_channels = [4, 8]\nhidden = [16]";
        let layout = PolicyLayout::for_algorithm(&config(text), 105, 3).unwrap();
        let PolicyLayout::QNetwork(q) = &layout else {
            panic!("q-network")
        };
        // 15×7 → (conv keeps, pool −2) 13×5 → 11×3, 8 channels.
        assert_eq!(q.features(), 8 * 11 * 3);
        let tensors = q.tensors();
        let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "conv0.weight",
                "bn0.weight",
                "bn0.bias",
                "bn0.running_mean",
                "bn0.running_var",
                "conv1.weight",
                "bn1.weight",
                "bn1.bias",
                "bn1.running_mean",
                "bn1.running_var",
                "l0.weight",
                "l0.bias",
                "value.weight",
                "value.bias",
                "advantage.weight",
                "advantage.bias"
            ]
        );
        assert_eq!(tensors[5].1, vec![8, 4, 3, 3]);
        assert_eq!(tensors[10].1, vec![16, 264]);
        assert_eq!(tensors[14].1, vec![3, 16]);
        let expected = 4 * 9 + 4 * 4 + 8 * 4 * 9 + 8 * 4 + 16 * 264 + 16 + 16 + 1 + 3 * 16 + 3;
        assert_eq!(layout.parameter_count(), expected);
        assert_eq!(layout.action_floats(), 1);
    }

    #[test]
    fn ego_attention_tensors_shapes_and_count() {
        let text = "name = \"dueling-dqn\"\nnetwork = \"ego-attention\"\nhidden = [64, 64]";
        let layout = PolicyLayout::for_algorithm(&config(text), 105, 3).unwrap();
        let PolicyLayout::QNetwork(q) = &layout else {
            panic!("q-network")
        };
        assert_eq!(
            q.attention,
            Some(EgoAttentionTorso {
                rows: 15,
                cols: 7,
                presence_column: 0,
                embedding: vec![64, 64],
                heads: 2,
                ego_in_rows: false,
            })
        );
        assert_eq!(q.features(), 64);
        assert_eq!(q.attention.as_ref().unwrap().head_dim(), 32);
        let tensors = q.tensors();
        let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "embedding.l0.weight",
                "embedding.l0.bias",
                "embedding.l1.weight",
                "embedding.l1.bias",
                "attention.query.weight",
                "attention.key.weight",
                "attention.value.weight",
                "attention.output.weight",
                "l0.weight",
                "l0.bias",
                "l1.weight",
                "l1.bias",
                "value.weight",
                "value.bias",
                "advantage.weight",
                "advantage.bias"
            ]
        );
        assert_eq!(tensors[0].1, vec![64, 7]);
        assert_eq!(tensors[7].1, vec![64, 64]);
        assert_eq!(tensors[8].1, vec![64, 64]);
        // embedding 7→64→64, four 64×64 projections, 64→64→64, value and advantage heads.
        let expected =
            (7 * 64 + 64) + (64 * 64 + 64) + 4 * 64 * 64 + 2 * (64 * 64 + 64) + 65 + 3 * 65;
        assert_eq!(layout.parameter_count(), expected);
    }

    #[test]
    fn ego_attention_layout_errors_name_the_field() {
        let text = "name = \"dqn\"\nnetwork = \"ego-attention\"";
        let err = PolicyLayout::for_algorithm(&config(text), 100, 3)
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "field `algorithm.obs_shape`: value [15, 7] (105 values), expected rows × cols = \
             the env's observation size 100"
        );
        // A layout read from a checkpoint is checked before any forward pass runs on it.
        let PolicyLayout::QNetwork(good) =
            PolicyLayout::for_algorithm(&config(text), 105, 3).unwrap()
        else {
            panic!("q-network")
        };
        let with = |f: &dyn Fn(&mut QNetworkLayout)| {
            let mut l = good.clone();
            f(&mut l);
            l.check().unwrap_err().to_string()
        };
        assert_eq!(
            with(&|l| l.attention.as_mut().unwrap().heads = 3),
            "field `policy_layout.attention.heads`: value 3, expected a divisor ≥ 1 of the \
             feature size 64"
        );
        assert_eq!(
            with(&|l| l.attention.as_mut().unwrap().presence_column = 7),
            "field `policy_layout.attention.presence_column`: value 7, expected a column index \
             below 7"
        );
        assert_eq!(
            with(&|l| l.obs_dim = 104),
            "field `policy_layout.attention.rows`: value 15 rows × 7 cols, expected rows ≥ 1 and \
             rows × cols = obs_dim 104"
        );
        assert_eq!(
            with(&|l| l.attention.as_mut().unwrap().embedding = vec![]),
            "field `policy_layout.attention.embedding`: value [], expected at least one layer, \
             none of width 0"
        );
        assert!(with(&|l| {
            l.conv = Some(ConvTorso {
                rows: 15,
                cols: 7,
                channels: vec![4],
            })
        })
        .starts_with("field `policy_layout.conv`"));
    }

    #[test]
    fn hash_separates_torso_and_head() {
        let hashes: Vec<u64> = [
            "name = \"dqn\"",
            "name = \"dueling-dqn\"",
            "name = \"dqn\"\nnetwork = \"cnn\"",
            "name = \"dqn\"\nnetwork = \"cnn\"\ncnn_channels = [32, 64]",
            "name = \"dqn\"\nhidden = [64]",
            "name = \"dqn\"\nnetwork = \"ego-attention\"",
            "name = \"dqn\"\nnetwork = \"ego-attention\"\nattention_heads = 4",
            "name = \"dqn\"\nnetwork = \"ego-attention\"\nattention_embedding = [32]",
            "name = \"dqn\"\nnetwork = \"ego-attention\"\nattention_presence_column = 1",
            "name = \"dqn\"\nnetwork = \"ego-attention\"\nattention_ego_in_rows = true",
        ]
        .iter()
        .map(|t| {
            PolicyLayout::for_algorithm(&config(t), 105, 5)
                .unwrap()
                .hash()
        })
        .collect();
        for i in 0..hashes.len() {
            for j in 0..i {
                assert_ne!(hashes[i], hashes[j], "layouts {i} and {j}");
            }
        }
        // Double DQN trains the same network as DQN: same layout, same hash.
        let dqn = PolicyLayout::for_algorithm(&config("name = \"dqn\""), 105, 5).unwrap();
        let double = PolicyLayout::for_algorithm(&config("name = \"double-dqn\""), 105, 5).unwrap();
        assert_eq!(dqn, double);
    }

    #[test]
    fn cnn_shape_errors_name_the_field() {
        let err = PolicyLayout::for_algorithm(&config("name = \"dqn\"\nnetwork = \"cnn\""), 9, 3)
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "field `algorithm.obs_shape`: value [15, 7] (105 values), expected rows × cols = \
             the env's observation size 9"
        );
        let text = "name = \"dqn\"\nnetwork = \"cnn\"\ncnn_channels = [8, 8, 8, 8]";
        let err = PolicyLayout::for_algorithm(&config(text), 105, 3)
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("field `algorithm.cnn_channels`: value [8, 8, 8, 8] (4 blocks), expected at most 3 blocks"),
            "{err}"
        );
    }

    #[test]
    fn layout_round_trips_through_json() {
        let text = "name = \"dueling-dqn\"\nnetwork = \"cnn\"";
        let layout = PolicyLayout::for_algorithm(&config(text), 105, 5).unwrap();
        let json = serde_json::to_value(&layout).unwrap();
        assert_eq!(json["kind"], "q-network");
        let back: PolicyLayout = serde_json::from_value(json).unwrap();
        assert_eq!(back, layout);

        let text = "name = \"dqn\"\nnetwork = \"ego-attention\"";
        let layout = PolicyLayout::for_algorithm(&config(text), 105, 5).unwrap();
        let json = serde_json::to_value(&layout).unwrap();
        assert_eq!(json["attention"]["heads"], 2);
        let back: PolicyLayout = serde_json::from_value(json).unwrap();
        assert_eq!(back, layout);
    }

    #[test]
    fn qr_dqn_layouts_carry_their_quantiles_and_others_do_not() {
        let qr = PolicyLayout::for_algorithm(&config("name = \"qr-dqn\"\nquantiles = 8"), 105, 3)
            .unwrap();
        let PolicyLayout::QNetwork(q) = &qr else {
            panic!("{qr:?}")
        };
        assert_eq!(q.quantiles, 8);
        assert_eq!(
            q.tensors().last().unwrap(),
            &("out.bias".to_string(), vec![24])
        );
        let json = serde_json::to_value(&qr).unwrap();
        assert_eq!(json["quantiles"], 8);
        let back: PolicyLayout = serde_json::from_value(json).unwrap();
        assert_eq!(back, qr);
        let plain =
            PolicyLayout::for_algorithm(&config("name = \"dqn\"\nquantiles = 8"), 105, 3).unwrap();
        assert!(serde_json::to_value(&plain)
            .unwrap()
            .get("quantiles")
            .is_none());
        assert_ne!(plain.hash(), qr.hash());
        // A checkpoint's JSON asking for quantiles under a dueling head is refused by name.
        let PolicyLayout::QNetwork(mut bad) = plain else {
            unreachable!()
        };
        bad.dueling = true;
        bad.quantiles = 4;
        let err = bad.check().unwrap_err().to_string();
        assert!(err.contains("policy_layout.quantiles"), "{err}");
    }

    #[test]
    fn layouts_without_attention_keep_their_json() {
        // Checkpoints written before the attention torso existed have no `attention` key; they
        // must read back, and hash (the hash is of this JSON), as before.
        let layout = PolicyLayout::for_algorithm(&config("name = \"dqn\""), 105, 5).unwrap();
        let text = serde_json::to_string(&layout).unwrap();
        assert_eq!(
            text,
            "{\"kind\":\"q-network\",\"obs_dim\":105,\"conv\":null,\"hidden\":[1024,512],\
             \"dueling\":false,\"actions\":5}"
        );
        let back: PolicyLayout = serde_json::from_str(&text).unwrap();
        assert_eq!(back, layout);
    }
}
