//! The greedy Q-network policy of the DQN family, in pure Rust: the MLP, the dueling head and
//! the CNN and ego-attention torsos of a [`QNetworkLayout`], run from the learner's flat
//! weights (or a checkpoint). A learner test holds its Q-values equal to tch's.
//!
//! The convolutions run as one matrix product per block over an im2col matrix of the whole
//! batch (nalgebra's matrix product is far faster than nested loops); batch norm in eval mode is
//! folded into a per-channel scale and shift when the weights are loaded. The attention torso
//! embeds and projects every row of the batch in one product per layer; only the per-head
//! softmax, over a handful of rows, is a loop.

use crate::mlp::{f32s, Policy, PolicyError};
use nalgebra::{DMatrix, DVector};
use shmrl_proto::layout::{
    EgoAttentionTorso, PolicyLayout, QNetworkLayout, BATCH_NORM_EPS, CONV_KERNEL, POOL_KERNEL,
};
use std::path::Path;

/// Conv (no bias) → batch norm folded to `scale`·x + `shift` → ReLU → max-pool.
#[derive(Debug, Clone)]
struct ConvBlock {
    /// `[out_channels × in_channels·3·3]`, torch's weight layout read row-major.
    weight: DMatrix<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
    in_channels: usize,
}

/// The weights of an [`EgoAttentionTorso`] (its doc gives the forward pass).
#[derive(Debug, Clone)]
struct AttentionBlock {
    torso: EgoAttentionTorso,
    embedding: Vec<(DMatrix<f32>, DVector<f32>)>,
    query: DMatrix<f32>,
    key: DMatrix<f32>,
    value: DMatrix<f32>,
    output: DMatrix<f32>,
}

#[derive(Debug, Clone)]
enum Head {
    Plain((DMatrix<f32>, DVector<f32>)),
    Dueling {
        value: (DMatrix<f32>, DVector<f32>),
        advantage: (DMatrix<f32>, DVector<f32>),
    },
}

/// Greedy policy over a Q-network: the action is argmax_a Q(s, a) (the first of equal
/// maxima, as torch's `argmax`), written as one float.
#[derive(Debug, Clone)]
pub struct QPolicy {
    layout: QNetworkLayout,
    blocks: Vec<ConvBlock>,
    attention: Option<AttentionBlock>,
    hidden: Vec<(DMatrix<f32>, DVector<f32>)>,
    head: Head,
    q: Vec<f32>,
}

impl QPolicy {
    /// `flat` holds the tensors of `layout.tensors()` in order, each row-major.
    pub fn from_flat(layout: &QNetworkLayout, flat: &[f32]) -> Result<QPolicy, PolicyError> {
        layout.check()?;
        let tensors = layout.tensors();
        let expected: usize = tensors
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum();
        if flat.len() != expected {
            return Err(PolicyError::QLength {
                len: flat.len(),
                expected,
                layout: PolicyLayout::QNetwork(layout.clone()).describe(),
            });
        }
        let mut at = 0;
        let mut parts = tensors.iter().map(|(_, shape)| {
            let n: usize = shape.iter().product();
            at += n;
            (shape.as_slice(), &flat[at - n..at])
        });
        let mut blocks = Vec::new();
        if let Some(conv) = &layout.conv {
            let mut in_channels = 1;
            for _ in &conv.channels {
                let (shape, w) = parts.next().expect("conv weight");
                let [gamma, beta, mean, var] =
                    std::array::from_fn(|_| parts.next().expect("batch norm").1);
                let scale: Vec<f32> = gamma
                    .iter()
                    .zip(var)
                    .map(|(g, v)| g / (v + BATCH_NORM_EPS as f32).sqrt())
                    .collect();
                let shift = beta
                    .iter()
                    .zip(mean)
                    .zip(&scale)
                    .map(|((b, m), s)| b - m * s)
                    .collect();
                blocks.push(ConvBlock {
                    weight: DMatrix::from_row_slice(
                        shape[0],
                        shape[1] * CONV_KERNEL * CONV_KERNEL,
                        w,
                    ),
                    scale,
                    shift,
                    in_channels,
                });
                in_channels = shape[0];
            }
        }
        let attention = layout.attention.as_ref().map(|torso| {
            let embedding = torso.embedding.iter().map(|_| dense(&mut parts)).collect();
            let [query, key, value, output] = std::array::from_fn(|_| {
                let (shape, w) = parts.next().expect("attention projection");
                DMatrix::from_row_slice(shape[0], shape[1], w)
            });
            AttentionBlock {
                torso: torso.clone(),
                embedding,
                query,
                key,
                value,
                output,
            }
        });
        let hidden = layout.hidden.iter().map(|_| dense(&mut parts)).collect();
        let head = if layout.dueling {
            let value = dense(&mut parts);
            Head::Dueling {
                value,
                advantage: dense(&mut parts),
            }
        } else {
            Head::Plain(dense(&mut parts))
        };
        Ok(QPolicy {
            layout: layout.clone(),
            blocks,
            attention,
            hidden,
            head,
            q: Vec::new(),
        })
    }

    /// Reads the Q-network of a checkpoint written by the learner: the layout from
    /// `<stem>.json` (`policy_layout`, `policy_prefix`), the tensors from `<stem>.safetensors`.
    pub fn from_checkpoint(stem: &Path) -> Result<QPolicy, PolicyError> {
        let json_path = stem.with_extension("json");
        let err = |path: &Path, message: String| PolicyError::Checkpoint {
            path: path.display().to_string(),
            message,
        };
        let text =
            std::fs::read_to_string(&json_path).map_err(|e| err(&json_path, e.to_string()))?;
        let meta: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| err(&json_path, e.to_string()))?;
        let layout = match serde_json::from_value(meta["policy_layout"].clone()) {
            Ok(PolicyLayout::QNetwork(q)) => q,
            Ok(other) => {
                return Err(err(
                    &json_path,
                    format!("policy_layout {}, expected a q-network", other.describe()),
                ))
            }
            Err(e) => return Err(err(&json_path, format!("policy_layout: {e}"))),
        };
        let prefix = meta["policy_prefix"].as_str().unwrap_or("q");
        let path = stem.with_extension("safetensors");
        let bytes = std::fs::read(&path).map_err(|e| err(&path, e.to_string()))?;
        let stored =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| err(&path, e.to_string()))?;
        let mut flat = Vec::new();
        for (name, shape) in layout.tensors() {
            let full = format!("{prefix}.{name}");
            let t = stored
                .tensor(&full)
                .map_err(|e| err(&path, format!("{full}: {e}")))?;
            if t.shape() != shape.as_slice() || t.dtype() != safetensors::Dtype::F32 {
                return Err(err(
                    &path,
                    format!(
                        "{full}: shape {:?} {:?}, expected {shape:?} f32",
                        t.shape(),
                        t.dtype()
                    ),
                ));
            }
            flat.extend(f32s(t.data()));
        }
        QPolicy::from_flat(&layout, &flat)
    }

    pub fn layout(&self) -> &QNetworkLayout {
        &self.layout
    }

    pub fn actions(&self) -> usize {
        self.layout.actions
    }

    /// Q(s, ·) for `batch` observations: `q` receives `batch` rows of `actions` values.
    pub fn q_values(&self, obs: &[f32], batch: usize, q: &mut [f32]) {
        assert_eq!(
            obs.len(),
            batch * self.layout.obs_dim,
            "observation batch size"
        );
        assert_eq!(q.len(), batch * self.layout.actions, "Q-value batch size");
        // Activations are kept sample by sample (`[C][rows][cols]` each), which is also the
        // column-major `[features × batch]` matrix the dense layers take.
        let mut x = obs.to_vec();
        if let Some(conv) = &self.layout.conv {
            let (mut rows, mut cols) = (conv.rows, conv.cols);
            for block in &self.blocks {
                x = block.forward(&x, batch, rows, cols);
                rows -= POOL_KERNEL - 1;
                cols -= POOL_KERNEL - 1;
            }
        }
        let mut h = match &self.attention {
            Some(attention) => attention.forward(&x, batch),
            None => DMatrix::from_vec(self.layout.features(), batch, x),
        };
        for (w, b) in &self.hidden {
            h = affine(w, b, &h);
            h.apply(|v| *v = v.max(0.0));
        }
        let out = match &self.head {
            Head::Plain((w, b)) => affine(w, b, &h),
            Head::Dueling { value, advantage } => {
                let v = affine(&value.0, &value.1, &h);
                let mut a = affine(&advantage.0, &advantage.1, &h);
                for (j, mut column) in a.column_iter_mut().enumerate() {
                    let mean = column.mean();
                    column.apply(|x| *x += v[(0, j)] - mean);
                }
                a
            }
        };
        match self.layout.quantiles {
            1 => q.copy_from_slice(out.as_slice()),
            // Each sample's column holds its actions' quantiles action-major; Q is their mean.
            n => {
                for (value, quantiles) in q.iter_mut().zip(out.as_slice().chunks_exact(n)) {
                    *value = quantiles.iter().sum::<f32>() / n as f32;
                }
            }
        }
    }
}

/// The next Linear layer of the flat weights: its weight `[out, in]`, then its bias.
fn dense<'a>(
    parts: &mut impl Iterator<Item = (&'a [usize], &'a [f32])>,
) -> (DMatrix<f32>, DVector<f32>) {
    let (shape, w) = parts.next().expect("dense weight");
    let (_, b) = parts.next().expect("dense bias");
    (
        DMatrix::from_row_slice(shape[0], shape[1], w),
        DVector::from_column_slice(b),
    )
}

/// W·x + b for every column of `x`.
fn affine(w: &DMatrix<f32>, b: &DVector<f32>, x: &DMatrix<f32>) -> DMatrix<f32> {
    let mut out = w * x;
    for mut column in out.column_iter_mut() {
        column += b;
    }
    out
}

impl AttentionBlock {
    /// `obs`: `batch` samples of `rows × cols` (row-major) → `[F × batch]`.
    fn forward(&self, obs: &[f32], batch: usize) -> DMatrix<f32> {
        let t = &self.torso;
        let (rows, cols, f, d) = (t.rows, t.cols, t.feature(), t.head_dim());
        // One column per (sample, row): exactly the observation's memory order.
        let mut e = DMatrix::from_column_slice(cols, batch * rows, obs);
        if t.ego_in_rows {
            // Each column continues with its sample's ego row, as the learner's concatenation.
            e = DMatrix::from_fn(2 * cols, batch * rows, |i, column| {
                if i < cols {
                    e[(i, column)]
                } else {
                    e[(i - cols, column - column % rows)]
                }
            });
        }
        for (w, b) in &self.embedding {
            e = affine(w, b, &e);
            e.apply(|v| *v = v.max(0.0));
        }
        let keys = &self.key * &e;
        let values = &self.value * &e;
        let ego = DMatrix::from_fn(f, batch, |i, s| e[(i, s * rows)]);
        let queries = &self.query * &ego;
        let scale = 1.0 / (d as f32).sqrt();
        let mut mixed = DMatrix::<f32>::zeros(f, batch);
        let mut weights = vec![0f32; rows];
        for s in 0..batch {
            // As the learner: rows whose presence is below 0.5 are out; the ego never is.
            let present =
                |r: usize| r == 0 || obs[(s * rows + r) * cols + t.presence_column] >= 0.5;
            for h in 0..t.heads {
                let span = h * d..(h + 1) * d;
                let mut max = f32::NEG_INFINITY;
                for (r, w) in weights.iter_mut().enumerate() {
                    *w = if present(r) {
                        let column = s * rows + r;
                        span.clone()
                            .map(|i| queries[(i, s)] * keys[(i, column)])
                            .sum::<f32>()
                            * scale
                    } else {
                        f32::NEG_INFINITY
                    };
                    max = max.max(*w);
                }
                let mut total = 0.0;
                for w in weights.iter_mut() {
                    *w = (*w - max).exp(); // exp(−∞) = 0 for the absent rows
                    total += *w;
                }
                for i in span {
                    let sum: f32 = (0..rows)
                        .filter(|&r| weights[r] > 0.0)
                        .map(|r| weights[r] * values[(i, s * rows + r)])
                        .sum();
                    mixed[(i, s)] = sum / total;
                }
            }
        }
        (&self.output * mixed + ego) * 0.5
    }
}

impl ConvBlock {
    /// `x`: `batch` samples of `[in_channels][rows][cols]` → `batch` samples of
    /// `[out_channels][rows − 2][cols − 2]`.
    fn forward(&self, x: &[f32], batch: usize, rows: usize, cols: usize) -> Vec<f32> {
        let (c_in, k, pad) = (self.in_channels, CONV_KERNEL, CONV_KERNEL / 2);
        let pixels = rows * cols;
        // im2col: one column per (sample, pixel), one row per (channel, ky, kx); zero padding.
        let mut patches = DMatrix::<f32>::zeros(c_in * k * k, batch * pixels);
        for s in 0..batch {
            let sample = &x[s * c_in * pixels..(s + 1) * c_in * pixels];
            for y in 0..rows {
                for xx in 0..cols {
                    let mut column = patches.column_mut(s * pixels + y * cols + xx);
                    for c in 0..c_in {
                        for ky in 0..k {
                            let Some(sy) = (y + ky).checked_sub(pad).filter(|&v| v < rows) else {
                                continue;
                            };
                            for kx in 0..k {
                                let Some(sx) = (xx + kx).checked_sub(pad).filter(|&v| v < cols)
                                else {
                                    continue;
                                };
                                column[(c * k + ky) * k + kx] = sample[c * pixels + sy * cols + sx];
                            }
                        }
                    }
                }
            }
        }
        let conv = &self.weight * patches; // [out_channels × batch·pixels]
        let c_out = self.weight.nrows();
        let (out_rows, out_cols) = (rows - (POOL_KERNEL - 1), cols - (POOL_KERNEL - 1));
        let mut out = vec![0f32; batch * c_out * out_rows * out_cols];
        let mut activated = vec![0f32; pixels];
        for s in 0..batch {
            for c in 0..c_out {
                let (scale, shift) = (self.scale[c], self.shift[c]);
                for (p, a) in activated.iter_mut().enumerate() {
                    *a = (conv[(c, s * pixels + p)] * scale + shift).max(0.0);
                }
                let base = (s * c_out + c) * out_rows * out_cols;
                for y in 0..out_rows {
                    for xx in 0..out_cols {
                        let mut m = f32::NEG_INFINITY;
                        for dy in 0..POOL_KERNEL {
                            for dx in 0..POOL_KERNEL {
                                m = m.max(activated[(y + dy) * cols + xx + dx]);
                            }
                        }
                        out[base + y * out_cols + xx] = m;
                    }
                }
            }
        }
        out
    }
}

impl Policy for QPolicy {
    fn act(&mut self, obs: &[f32], batch: usize, actions: &mut [f32]) {
        assert_eq!(actions.len(), batch, "one action index per observation");
        let n = self.layout.actions;
        let mut q = std::mem::take(&mut self.q);
        q.resize(batch * n, 0.0);
        self.q_values(obs, batch, &mut q);
        for (row, action) in q.chunks_exact(n).zip(actions.iter_mut()) {
            *action = argmax(row) as f32;
        }
        self.q = q;
    }
}

/// Greedy policy over the mean Q-values of several Q-networks of the same observation and
/// action sizes (an ensemble of independently trained policies): argmax_a (1/K)·Σ_k Q_k(s, a).
#[derive(Debug, Clone)]
pub struct QEnsemble {
    members: Vec<QPolicy>,
    mean: Vec<f32>,
    member_q: Vec<f32>,
}

impl QEnsemble {
    /// Refuses an empty list, and members whose observation or action counts differ from the
    /// first's (naming the member).
    pub fn new(members: Vec<QPolicy>) -> Result<QEnsemble, String> {
        let Some(first) = members.first() else {
            return Err("an ensemble needs at least one Q-network".into());
        };
        let (obs_dim, actions) = (first.layout.obs_dim, first.layout.actions);
        for (k, m) in members.iter().enumerate() {
            if (m.layout.obs_dim, m.layout.actions) != (obs_dim, actions) {
                return Err(format!(
                    "ensemble member {k}: {} observations and {} actions, expected member 0's {obs_dim} and {actions}",
                    m.layout.obs_dim, m.layout.actions
                ));
            }
        }
        Ok(QEnsemble {
            members,
            mean: Vec::new(),
            member_q: Vec::new(),
        })
    }

    pub fn members(&self) -> &[QPolicy] {
        &self.members
    }
}

impl Policy for QEnsemble {
    fn act(&mut self, obs: &[f32], batch: usize, actions: &mut [f32]) {
        assert_eq!(actions.len(), batch, "one action index per observation");
        let n = self.members[0].layout.actions;
        self.mean.clear();
        self.mean.resize(batch * n, 0.0);
        self.member_q.resize(batch * n, 0.0);
        for member in &self.members {
            member.q_values(obs, batch, &mut self.member_q);
            for (sum, q) in self.mean.iter_mut().zip(&self.member_q) {
                *sum += q;
            }
        }
        // Dividing by K would not change the argmax.
        for (row, action) in self.mean.chunks_exact(n).zip(actions.iter_mut()) {
            *action = argmax(row) as f32;
        }
    }
}

/// Index of the first maximum.
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in values.iter().enumerate() {
        if v > values[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use shmrl_proto::layout::ConvTorso;

    fn layout(conv: Option<ConvTorso>, hidden: Vec<usize>, dueling: bool) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim: 2,
            conv,
            attention: None,
            hidden,
            dueling,
            actions: 3,
            quantiles: 1,
        }
    }

    #[test]
    fn mlp_q_values_and_greedy_action_by_hand() {
        // 2 → 2 (ReLU) → 3: W0 = [[1, -1], [0.5, 2]], b0 = [0, -1]; out rows [1, 0], [0, 1],
        // [1, 1], b = [0, 0.5, -4].
        let flat = [
            1.0, -1.0, 0.5, 2.0, 0.0, -1.0, // l0
            1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.5, -4.0, // out
        ];
        let mut p = QPolicy::from_flat(&layout(None, vec![2], false), &flat).unwrap();
        let obs = [1.0, 2.0, 3.0, -1.0];
        let mut q = [0.0; 6];
        p.q_values(&obs, 2, &mut q);
        // row 0: h = relu([-1, 3.5]) = [0, 3.5] → q = [0, 4, -0.5]
        // row 1: h = relu([4, -1.5]) = [4, 0] → q = [4, 0.5, 0]
        assert_eq!(q, [0.0, 4.0, -0.5, 4.0, 0.5, 0.0]);
        let mut actions = [0.0; 2];
        p.act(&obs, 2, &mut actions);
        assert_eq!(actions, [1.0, 0.0]);
    }

    #[test]
    fn an_ensemble_acts_on_the_mean_q_values_even_where_no_member_would() {
        // No hidden layers, bias only: member A's Q = [1, 0.9, 0] picks 0, member B's
        // Q = [0, 0.9, 1] picks 2; their mean [0.5, 0.9, 0.5] picks 1.
        let bias_only = |bias: [f32; 3]| {
            let mut flat = vec![0.0; 6];
            flat.extend(bias);
            QPolicy::from_flat(&layout(None, vec![], false), &flat).unwrap()
        };
        let (a, b) = (bias_only([1.0, 0.9, 0.0]), bias_only([0.0, 0.9, 1.0]));
        let obs = [0.3, -0.7, 2.0, 1.0];
        let mut actions = [0.0; 2];
        for (member, want) in [(&a, 0.0), (&b, 2.0)] {
            member.clone().act(&obs, 2, &mut actions);
            assert_eq!(actions, [want; 2]);
        }
        let mut ensemble = QEnsemble::new(vec![a.clone(), b]).unwrap();
        ensemble.act(&obs, 2, &mut actions);
        assert_eq!(actions, [1.0; 2]);
        // One member: the member's own actions.
        let mut single = QEnsemble::new(vec![a]).unwrap();
        single.act(&obs, 2, &mut actions);
        assert_eq!(actions, [0.0; 2]);
    }

    #[test]
    fn an_ensemble_refuses_no_members_and_members_of_other_sizes() {
        assert_eq!(
            QEnsemble::new(vec![]).unwrap_err(),
            "an ensemble needs at least one Q-network"
        );
        let three = QPolicy::from_flat(&layout(None, vec![], false), &[0.0; 9]).unwrap();
        let four_actions = QNetworkLayout {
            actions: 4,
            ..layout(None, vec![], false)
        };
        let four = QPolicy::from_flat(&four_actions, &[0.0; 12]).unwrap();
        assert_eq!(
            QEnsemble::new(vec![three, four]).unwrap_err(),
            "ensemble member 1: 2 observations and 4 actions, expected member 0's 2 and 3"
        );
    }

    #[test]
    fn quantile_heads_give_q_as_the_mean_of_each_actions_quantiles() {
        // No hidden layers, 2 actions × 3 quantiles: outputs x0·[1, 2, 3] and x1·[0, 0, 6]
        // plus biases [0, 0, 0.3] and [1, 1, 1] → Q = [2·x0 + 0.1, 2·x1 + 1].
        let two_actions = QNetworkLayout {
            actions: 2,
            quantiles: 3,
            ..layout(None, vec![], false)
        };
        assert_eq!(two_actions.tensors()[0], ("out.weight".into(), vec![6, 2]));
        let flat = [
            1.0, 0.0, 2.0, 0.0, 3.0, 0.0, // action 0's quantiles read x0
            0.0, 0.0, 0.0, 0.0, 0.0, 6.0, // action 1's read x1
            0.0, 0.0, 0.3, 1.0, 1.0, 1.0, // biases
        ];
        let mut p = QPolicy::from_flat(&two_actions, &flat).unwrap();
        let obs = [1.0, 0.0, 0.0, 1.0];
        let mut q = [0.0; 4];
        p.q_values(&obs, 2, &mut q);
        let want = [2.1, 1.0, 0.1, 3.0];
        for (got, want) in q.iter().zip(want) {
            assert!((got - want).abs() < 1e-6, "{q:?} vs {want:?}");
        }
        let mut actions = [0.0; 2];
        p.act(&obs, 2, &mut actions);
        assert_eq!(actions, [0.0, 1.0]);
    }

    #[test]
    fn dueling_head_subtracts_the_mean_advantage() {
        // No hidden layers: V = x0 + x1, A = [x0, 2·x0, 0] + [0, 0, 3].
        let flat = [
            1.0, 1.0, 0.0, // value
            1.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, // advantage
        ];
        let p = QPolicy::from_flat(&layout(None, vec![], true), &flat).unwrap();
        let mut q = [0.0; 3];
        p.q_values(&[1.0, 2.0], 1, &mut q);
        // V = 3, A = [1, 2, 3], mean 2 → Q = [2, 3, 4].
        assert_eq!(q, [2.0, 3.0, 4.0]);
    }

    #[test]
    fn conv_block_by_hand() {
        // 3×3 image, one conv channel with the centre tap only (identity), γ = 2, β = 1,
        // mean 0.5, var 3 (so scale = 2/√(3+ε), shift = 1 − 0.5·scale), then a 3×3 pool → 1 pixel.
        let torso = ConvTorso {
            rows: 3,
            cols: 3,
            channels: vec![1],
        };
        let mut l = layout(Some(torso), vec![], false);
        l.obs_dim = 9;
        l.actions = 1;
        let mut flat = vec![0.0; 9];
        flat[4] = 1.0;
        flat.extend([2.0, 1.0, 0.5, 3.0]); // bn γ, β, mean, var
        flat.extend([1.0, 0.0]); // out: Q = feature
        let p = QPolicy::from_flat(&l, &flat).unwrap();
        let obs = [0.1, -4.0, 0.3, 0.9, 0.2, -0.5, 0.0, 0.7, -1.0];
        let mut q = [0.0];
        p.q_values(&obs, 1, &mut q);
        let scale = 2.0 / (3.0f64 + 1e-5).sqrt();
        let expected = obs
            .iter()
            .map(|&v| (v as f64 * scale + 1.0 - 0.5 * scale).max(0.0))
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(
            (q[0] as f64 - expected).abs() < 1e-6,
            "{} vs {expected}",
            q[0]
        );
    }

    fn attention_layout(
        rows: usize,
        cols: usize,
        embedding: Vec<usize>,
        heads: usize,
        hidden: Vec<usize>,
        actions: usize,
    ) -> QNetworkLayout {
        QNetworkLayout {
            obs_dim: rows * cols,
            conv: None,
            attention: Some(EgoAttentionTorso {
                rows,
                cols,
                presence_column: 0,
                embedding,
                heads,
                ego_in_rows: false,
            }),
            hidden,
            dueling: false,
            actions,
            quantiles: 1,
        }
    }

    #[test]
    fn ego_attention_by_hand() {
        // 3 rows × [presence, x], one head, F = d = 2. Embedding = identity (no bias), so
        // e = (presence, x) for x ≥ 0; query = key = identity; value swaps the two features;
        // output = diag(2, −1); Q = the torso's two features.
        let l = attention_layout(3, 2, vec![2], 1, vec![], 2);
        let identity = [1.0, 0.0, 0.0, 1.0];
        let mut flat = Vec::new();
        flat.extend(identity); // embedding.l0.weight
        flat.extend([0.0, 0.0]); // embedding.l0.bias
        flat.extend(identity); // query
        flat.extend(identity); // key
        flat.extend([0.0, 1.0, 1.0, 0.0]); // value
        flat.extend([2.0, 0.0, 0.0, -1.0]); // output
        flat.extend(identity); // out.weight
        flat.extend([0.0, 0.0]); // out.bias
        let p = QPolicy::from_flat(&l, &flat).unwrap();
        // Ego (1, 2); a vehicle (1, 1); an absent row (0, 5), whose key (0, 5) would dominate.
        let obs = [1.0, 2.0, 1.0, 1.0, 0.0, 5.0];
        let mut q = [0.0; 2];
        p.q_values(&obs, 1, &mut q);
        // scores q·k/√2 with q = (1, 2): ego 5/√2, vehicle 3/√2 → p_ego = 1/(1 + e^(−√2)).
        // values: ego (2, 1), vehicle (1, 1) → mixed = (1 + p_ego, 1); output (2 + 2·p_ego, −1);
        // averaged with the ego's embedding (1, 2): ((3 + 2·p_ego)/2, 1/2).
        let p_ego = 1.0 / (1.0 + (-(2.0f64.sqrt())).exp());
        let expected = [(3.0 + 2.0 * p_ego) / 2.0, 0.5];
        for (got, want) in q.iter().zip(expected) {
            assert!((*got as f64 - want).abs() < 1e-6, "{q:?} vs {expected:?}");
        }
        // Had the third row been present, its score 10/√2 would have taken most of the weight.
        let mut present = obs;
        present[4] = 1.0;
        let mut q_present = [0.0; 2];
        p.q_values(&present, 1, &mut q_present);
        assert!((q_present[0] - q[0]).abs() > 0.1, "{q_present:?} vs {q:?}");
    }

    #[test]
    fn rows_embedded_with_the_ego_by_hand() {
        // 2 rows × [presence, x], one head, F = d = 2. With the ego's row after each row, the
        // embedding picks (x of the row, x of the ego); query = key = value = output = identity.
        let mut l = attention_layout(2, 2, vec![2], 1, vec![], 2);
        l.attention.as_mut().unwrap().ego_in_rows = true;
        let identity = [1.0, 0.0, 0.0, 1.0];
        let mut flat = vec![0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]; // embedding.l0.weight [2, 4]
        flat.extend([0.0, 0.0]); // embedding.l0.bias
        for _ in 0..5 {
            flat.extend(identity); // query, key, value, output, out.weight
        }
        flat.extend([0.0, 0.0]); // out.bias
        let p = QPolicy::from_flat(&l, &flat).unwrap();
        let obs = [1.0, 2.0, 1.0, 3.0]; // ego x = 2, vehicle x = 3
        let mut q = [0.0; 2];
        p.q_values(&obs, 1, &mut q);
        // e₀ = (2, 2), e₁ = (3, 2); scores 8/√2 and 10/√2 → p₁ = σ(√2); mixed = (2 + p₁, 2);
        // averaged with e₀: ((4 + p₁)/2, 2).
        let p1 = 1.0 / (1.0 + (-(2.0f64.sqrt())).exp());
        let expected = [(4.0 + p1) / 2.0, 2.0];
        for (got, want) in q.iter().zip(expected) {
            assert!((*got as f64 - want).abs() < 1e-6, "{q:?} vs {expected:?}");
        }
        // A second sample reads its own ego, not the first one's.
        let two = [1.0, 2.0, 1.0, 3.0, 1.0, 0.0, 1.0, 3.0];
        let mut q2 = [0.0; 4];
        p.q_values(&two, 2, &mut q2);
        assert_eq!(q2[..2], q[..]);
        assert!((q2[3] - 0.0).abs() < 1e-6, "{q2:?}");
    }

    /// Deterministic weights in about ±0.5, different per index.
    fn weights(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * 0.731 + 0.3).sin() * 0.5)
            .collect()
    }

    #[test]
    fn absent_rows_do_not_change_the_q_values() {
        let l = attention_layout(4, 3, vec![8, 6], 2, vec![5], 3);
        let count = PolicyLayout::QNetwork(l.clone()).parameter_count();
        let p = QPolicy::from_flat(&l, &weights(count)).unwrap();
        // Two samples; in each, row 2 is absent (presence 0, and 0.3 < 0.5 counts as absent).
        let mut obs = vec![
            1.0, 0.2, -0.4, 1.0, 0.9, 0.1, 0.0, 0.5, 0.5, 1.0, -0.7, 0.3, // sample 0
            1.0, -0.3, 0.8, 1.0, 0.4, -0.6, 0.3, -0.2, 0.9, 1.0, 0.6, 0.6, // sample 1
        ];
        let mut q = vec![0.0; 6];
        p.q_values(&obs, 2, &mut q);
        for (s, junk) in [(0, [0.0, 40.0, -30.0]), (1, [0.3, -25.0, 80.0])] {
            obs[s * 12 + 6..s * 12 + 9].copy_from_slice(&junk);
        }
        let mut after = vec![0.0; 6];
        p.q_values(&obs, 2, &mut after);
        assert_eq!(q, after);
        // A present row's features do matter (the check above is not vacuous).
        obs[4] = -0.9;
        p.q_values(&obs, 2, &mut after);
        assert!(q[..3].iter().zip(&after).any(|(a, b)| (a - b).abs() > 1e-4));
        // Even an ego whose presence reads 0 attends to itself: finite Q-values.
        obs[0] = 0.0;
        p.q_values(&obs, 2, &mut after);
        assert!(after.iter().all(|v| v.is_finite()), "{after:?}");
    }

    #[test]
    fn bad_attention_layouts_are_refused() {
        let mut l = attention_layout(3, 2, vec![4], 3, vec![], 2);
        let err = QPolicy::from_flat(&l, &[]).unwrap_err().to_string();
        assert_eq!(
            err,
            "field `policy_layout.attention.heads`: value 3, expected a divisor ≥ 1 of the \
             feature size 4"
        );
        l.attention.as_mut().unwrap().heads = 2;
        let err = QPolicy::from_flat(&l, &[0.0; 7]).unwrap_err().to_string();
        // embedding 2→4 (12), four 4×4 projections (64), out 4→2 (10)
        assert!(
            err.starts_with("Q-network weights: 7 values, expected 86 for layout"),
            "{err}"
        );
    }

    #[test]
    fn ties_pick_the_first_maximum() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, -1.0]), 1);
        assert_eq!(argmax(&[0.0]), 0);
    }

    #[test]
    fn wrong_length_names_the_layout() {
        let err = QPolicy::from_flat(&layout(None, vec![2], false), &[0.0; 4]).unwrap_err();
        let text = err.to_string();
        assert!(
            text.starts_with("Q-network weights: 4 values, expected 15 for layout"),
            "{text}"
        );
    }
}
