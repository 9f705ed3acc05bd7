//! Network pieces shared by every algorithm: the MLP, the critic Q(s, a), target-network
//! updates (hard copy and Polyak averaging), the flat parameter export the actors read and the
//! precision every Linear layer computes in ([`set_precision`], [`linear_forward`]).
//!
//! Variable naming is part of the checkpoint format (see [`crate::checkpoint`]): an [`Mlp`]
//! built under a path `p` names its layers `p.l0`, `p.l1`, ... in order, each with a
//! `weight` `[out, in]` and a `bias` `[out]`, exactly torch's `nn.Linear` layout.

use shmrl_proto::config::{CriticShape, Fp32Matmul, Precision};
use std::cell::Cell;
use tch::nn::{self, Init, LinearConfig, Module};
use tch::{Kind, Tensor};

thread_local! {
    /// Per thread, as torch's autocast state is: the learner sets it once on the thread that
    /// runs its updates, and a test that asks for bf16 changes no other test's arithmetic.
    static LINEAR_PRECISION: Cell<Precision> = const { Cell::new(Precision::Fp32) };
    /// Per thread for the same reasons; BLAS until the learner sets it (`learner.fp32_matmul`).
    static ONEDNN_MIN_WIDTH: Cell<Option<i64>> = const { Cell::new(None) };
}

/// The precision of every Linear forward (and so its backward) on this thread from now on.
/// `Auto` is resolved here, so a thread's precision is always `Fp32` or `Bf16`.
pub fn set_precision(precision: Precision) {
    LINEAR_PRECISION.with(|p| p.set(precision.resolve()));
}

pub fn precision() -> Precision {
    LINEAR_PRECISION.with(Cell::get)
}

/// `layer(x)` in this thread's [`precision`]. In fp32, a product that records no autograd graph
/// (neither `x` nor the weight requires a gradient: a frozen target net's forward) runs on
/// oneDNN where [`onednn_multiplies`] says so. Under bf16 the input, weight and bias are cast
/// for the product and the result is cast back to fp32, so the layers around it, the losses
/// and the optimiser see fp32 as before, and the gradient reaching the fp32 weight is the bf16
/// product's, cast up (autograd passes it through both casts).
pub fn linear_forward(layer: &nn::Linear, x: &Tensor) -> Tensor {
    match product_kind() {
        Kind::Float
            if x.dim() == 2
                && !x.requires_grad()
                && !layer.ws.requires_grad()
                && onednn_multiplies(&layer.ws) =>
        {
            onednn_linear(&to_onednn(x), &layer.ws, layer.bs.as_ref())
        }
        Kind::Float => layer.forward(x),
        kind => {
            let bias = layer.bs.as_ref().map(|b| b.to_kind(kind));
            x.to_kind(kind)
                .linear(&layer.ws.to_kind(kind), bias.as_ref())
                .to_kind(Kind::Float)
        }
    }
}

/// The fp32 library of every Linear product on this thread from now on (see
/// [`onednn_multiplies`]); `Auto` is resolved here, for this machine.
pub fn set_fp32_matmul(matmul: Fp32Matmul) {
    ONEDNN_MIN_WIDTH.with(|w| w.set(matmul.onednn_min_width()));
}

/// The narrowest fp32 layer this thread multiplies with oneDNN, `None` when BLAS does all.
pub fn onednn_min_width() -> Option<i64> {
    ONEDNN_MIN_WIDTH.with(Cell::get)
}

/// Whether a product with this fp32 CPU weight `[out, in]` runs on oneDNN's kernels: both widths
/// at least this thread's [`onednn_min_width`]. Narrow layers stay on BLAS where oneDNN is
/// asked for by `auto`: each oneDNN call costs tens of microseconds of fixed work (the layout
/// conversions, the primitive's lookup), more than a 17-wide or 1-wide product takes.
pub fn onednn_multiplies(weight: &Tensor) -> bool {
    let Some(min) = onednn_min_width() else {
        return false;
    };
    let size = weight.size();
    // oneDNN here is libtorch's CPU library: a CUDA learner's products stay with cuBLAS
    let on_cpu = weight.device() == tch::Device::Cpu;
    on_cpu && size.len() == 2 && size[0].min(size[1]) >= min && weight.kind() == Kind::Float
}

/// `x` `[B, in]` in oneDNN's layout, for [`onednn_linear`] (the written-out backward keeps it
/// for the layer's weight gradient too).
pub fn to_onednn(x: &Tensor) -> Tensor {
    x.contiguous().to_mkldnn()
}

/// `x·wᵀ + b` by oneDNN's fp32 kernels, `x` in oneDNN's layout ([`to_onednn`]), the result
/// dense; no autograd.
pub fn onednn_linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    x.mkldnn_linear(w, b).to_dense(None, false)
}

/// Everything this module keeps per thread about the Linear layers' arithmetic (the precision,
/// the fp32 library), taken on one thread and applied on another: the learner's side thread
/// computes as the thread that hands it work.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinearArithmetic {
    precision: Precision,
    onednn_min_width: Option<i64>,
}

impl LinearArithmetic {
    pub fn of_this_thread() -> LinearArithmetic {
        LinearArithmetic {
            precision: precision(),
            onednn_min_width: onednn_min_width(),
        }
    }

    pub fn apply_to_this_thread(self) {
        LINEAR_PRECISION.with(|p| p.set(self.precision));
        ONEDNN_MIN_WIDTH.with(|w| w.set(self.onednn_min_width));
    }
}

/// The dtype this thread's Linear products run in: `Float`, or `BFloat16` under bf16.
pub fn product_kind() -> Kind {
    match precision() {
        Precision::Bf16 => Kind::BFloat16,
        // never Auto: set_precision resolves it
        Precision::Fp32 | Precision::Auto => Kind::Float,
    }
}

/// A stack of `Linear` layers with ReLU between hidden layers and a Tanh or identity output.
///
/// Initialisation matches PyTorch's `nn.Linear` default: weight and bias drawn from
/// U(−1/√fan_in, +1/√fan_in). With `output_init = Some(b)` the last layer's weight and bias are
/// drawn from U(−b, +b) instead (the DDPG paper's small final layer).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
    /// Empty, or one LayerNorm per hidden layer (`ln{i}` after `l{i}`, before its ReLU).
    norms: Vec<nn::LayerNorm>,
    sizes: Vec<usize>,
    tanh_output: bool,
}

impl Mlp {
    /// `sizes` = `[in, hidden..., out]` (at least two entries). Layer `i` is named `l{i}`
    /// under `path`.
    pub fn new(
        path: nn::Path,
        sizes: &[usize],
        tanh_output: bool,
        output_init: Option<f64>,
    ) -> Mlp {
        assert!(
            sizes.len() >= 2 && sizes.iter().all(|&n| n > 0),
            "an Mlp needs [in, hidden..., out] sizes > 0, got {sizes:?}"
        );
        let last = sizes.len() - 2;
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, io)| {
                let (fan_in, fan_out) = (io[0] as i64, io[1] as i64);
                let bound = match output_init {
                    Some(b) if i == last => b,
                    _ => 1.0 / (fan_in as f64).sqrt(),
                };
                let init = Init::Uniform {
                    lo: -bound,
                    up: bound,
                };
                let config = LinearConfig {
                    ws_init: init,
                    bs_init: Some(init),
                    bias: true,
                };
                nn::linear(&path / format!("l{i}"), fan_in, fan_out, config)
            })
            .collect();
        Mlp {
            layers,
            norms: Vec::new(),
            sizes: sizes.to_vec(),
            tanh_output,
        }
    }

    /// An identity-output MLP with a LayerNorm after every hidden Linear (`ln{i}`, gain 1 and
    /// bias 0 at the start, as torch's `nn.LayerNorm`).
    pub fn layer_normed(path: nn::Path, sizes: &[usize]) -> Mlp {
        let norms = sizes[1..sizes.len().saturating_sub(1)]
            .iter()
            .enumerate()
            .map(|(i, &n)| {
                nn::layer_norm(&path / format!("ln{i}"), vec![n as i64], Default::default())
            })
            .collect();
        Mlp {
            norms,
            ..Mlp::new(path, sizes, false, None)
        }
    }

    pub fn forward(&self, x: &Tensor) -> Tensor {
        let out = self.forward_pre_activation(x);
        if self.tanh_output {
            out.tanh()
        } else {
            out
        }
    }

    /// The last layer's output before the output activation (the pre-tanh action).
    pub fn forward_pre_activation(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len() - 1;
        let mut h = linear_forward(&self.layers[0], x);
        for (i, layer) in self.layers.iter().enumerate() {
            if i > 0 {
                h = linear_forward(layer, &h);
            }
            if i < last {
                if let Some(norm) = self.norms.get(i) {
                    h = norm.forward(&h);
                }
                // In place: the Linear backward needs its input, not its output, and ReLU's
                // backward only needs its own result, so overwriting is safe under autograd.
                let _ = h.relu_();
            }
        }
        h
    }

    /// `[in, hidden..., out]`.
    pub fn layer_sizes(&self) -> Vec<usize> {
        self.sizes.clone()
    }

    /// The Linear layers in order (`l0`, `l1`, ...).
    pub fn layers(&self) -> &[nn::Linear] {
        &self.layers
    }

    /// Whether a LayerNorm follows each hidden layer.
    pub fn has_layer_norm(&self) -> bool {
        !self.norms.is_empty()
    }
}

/// Q(s, a) → `[B]`.
///
/// * `Concat { hidden, layer_norm }`: one MLP over `[s, a]` (`l0`, `l1`, ... at the critic's
///   root; with `layer_norm`, `ln0`, `ln1`, ... after each hidden layer).
/// * `TwoTower { state_tower, action_tower, head }`: a state tower (`state.l*`) and an action
///   tower (`action.l*`), each with ReLU after every layer, concatenated and fed to a head MLP
///   (`head.l*`, ReLU between layers, identity output of size 1).
#[derive(Debug)]
pub enum Critic {
    Concat(Mlp),
    TwoTower { state: Mlp, action: Mlp, head: Mlp },
}

impl Critic {
    pub fn new(path: nn::Path, obs_dim: usize, action_dim: usize, shape: &CriticShape) -> Critic {
        match shape {
            CriticShape::Concat { hidden, layer_norm } => {
                let sizes = [&[obs_dim + action_dim][..], hidden, &[1]].concat();
                Critic::Concat(if *layer_norm {
                    Mlp::layer_normed(path, &sizes)
                } else {
                    Mlp::new(path, &sizes, false, None)
                })
            }
            CriticShape::TwoTower {
                state_tower,
                action_tower,
                head,
            } => {
                assert!(
                    !state_tower.is_empty() && !action_tower.is_empty(),
                    "two-tower critic needs non-empty towers"
                );
                let state_sizes = [&[obs_dim][..], state_tower].concat();
                let action_sizes = [&[action_dim][..], action_tower].concat();
                let joined =
                    state_tower[state_tower.len() - 1] + action_tower[action_tower.len() - 1];
                let head_sizes = [&[joined][..], head, &[1]].concat();
                Critic::TwoTower {
                    state: Mlp::new(&path / "state", &state_sizes, false, None),
                    action: Mlp::new(&path / "action", &action_sizes, false, None),
                    head: Mlp::new(&path / "head", &head_sizes, false, None),
                }
            }
        }
    }

    /// `obs` `[B, obs_dim]`, `act` `[B, action_dim]` → `[B]`.
    pub fn forward(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let q = match self {
            Critic::Concat(mlp) => mlp.forward(&Tensor::cat(&[obs, act], 1)),
            Critic::TwoTower {
                state,
                action,
                head,
            } => {
                let mut s = state.forward(obs);
                let _ = s.relu_();
                let mut a = action.forward(act);
                let _ = a.relu_();
                head.forward(&Tensor::cat(&[s, a], 1))
            }
        };
        q.squeeze_dim(-1)
    }
}

/// Runs `f` on every `(target, online)` variable pair, matched by name, under `no_grad`.
/// Panics if the stores do not hold the same names (a programming error: targets are built
/// with the same constructor as their online net).
fn for_each_pair(
    target: &mut nn::VarStore,
    online: &nn::VarStore,
    mut f: impl FnMut(&mut Tensor, &Tensor),
) {
    let mut target_vars = target.variables_.lock().expect("target var store lock");
    let online_vars = online.variables_.lock().expect("online var store lock");
    assert_eq!(
        target_vars.named_variables.len(),
        online_vars.named_variables.len(),
        "target and online nets differ in variable count"
    );
    tch::no_grad(|| {
        for (name, t) in target_vars.named_variables.iter_mut() {
            let o = online_vars
                .named_variables
                .get(name)
                .unwrap_or_else(|| panic!("online net lacks variable {name}"));
            f(t, o);
        }
    });
}

/// target ← online, exactly (under `no_grad`).
pub fn hard_update(target: &mut nn::VarStore, online: &nn::VarStore) {
    for_each_pair(target, online, |t, o| t.copy_(o));
}

/// target ← τ·online + (1 − τ)·target (under `no_grad`): one pass of f32 arithmetic over each
/// CPU tensor, libtorch's `lerp_` (the same formula for τ < ½) elsewhere.
pub fn polyak_update(target: &mut nn::VarStore, online: &nn::VarStore, tau: f64) {
    for_each_pair(target, online, |t, o| {
        let mut online = o.shallow_clone();
        if let (Some(t), Some(o)) = (cpu_f32_mut(t), cpu_f32_mut(&mut online)) {
            if t.len() == o.len() {
                let tau = tau as f32;
                for (t, &o) in t.iter_mut().zip(o.iter()) {
                    *t += tau * (o - *t);
                }
                return;
            }
        }
        let _ = t.lerp_(o, tau);
    });
}

/// Flat f32 parameters of an [`Mlp`], layer by layer: weight row-major `[out][in]` (torch's
/// Linear layout), then bias `[out]`. Length = Σ (in·out + out).
pub fn export_flat(mlp: &Mlp) -> Vec<f32> {
    let total = shmrl_proto::layout::mlp_parameter_count(&mlp.sizes);
    let mut out = vec![0f32; total];
    let mut at = 0;
    for layer in &mlp.layers {
        let bias = layer.bs.as_ref().expect("Mlp layers have a bias");
        for t in [&layer.ws, bias] {
            let n = t.numel();
            // copy_data moves to the CPU and makes contiguous when needed.
            t.copy_data(&mut out[at..at + n], n);
            at += n;
        }
    }
    debug_assert_eq!(at, total);
    out
}

/// Adam as torch computes it (β = (0.9, 0.999), ε = 1e-8, no weight decay), written here so
/// that its state — the step count and both moment estimates — can be saved with a checkpoint
/// and restored (libtorch's optimiser keeps them out of reach). The configured learning rate
/// is kept so a schedule can scale it ([`Adam::scale_lr`]).
pub struct Adam {
    /// The trainable variables by name, sorted (the names of the state in a checkpoint).
    params: Vec<(String, Tensor)>,
    exp_avg: Vec<Tensor>,
    exp_avg_sq: Vec<Tensor>,
    /// Gradients a hand-written backward writes ([`crate::backprop`]), one per variable, made
    /// on first use; autograd's steps read each variable's own `.grad()` instead.
    grad_buffers: Vec<Tensor>,
    steps: u64,
    configured_lr: f64,
    lr: f64,
}

const ADAM_BETA1: f64 = 0.9;
const ADAM_BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

impl Adam {
    /// Adam over the trainable variables of `vs` at `lr`; `what` names the net in the panic
    /// message should it have nothing to train.
    pub fn new(vs: &nn::VarStore, lr: f64, what: &str) -> Adam {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        assert!(!params.is_empty(), "{what} Adam: no trainable variables");
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = || -> Vec<Tensor> {
            params
                .iter()
                .map(|(_, p)| tch::no_grad(|| p.zeros_like()))
                .collect()
        };
        Adam {
            exp_avg: zeros(),
            exp_avg_sq: zeros(),
            grad_buffers: Vec::new(),
            params,
            steps: 0,
            configured_lr: lr,
            lr,
        }
    }

    /// Sets the learning rate to `factor` × the configured one.
    pub fn scale_lr(&mut self, factor: f64) {
        self.lr = self.configured_lr * factor;
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            match cpu_f32_mut(&mut g) {
                Some(g) => g.fill(0.0),
                None => p.zero_grad(),
            }
        }
    }

    /// One Adam step from the gradients now in the variables (a variable without one is
    /// skipped, as torch does).
    pub fn step(&mut self) {
        self.step_with(Arithmetic::Fused);
    }

    fn step_with(&mut self, arithmetic: Arithmetic) {
        self.step_from(arithmetic, Gradients::Autograd);
    }

    /// The buffers for `layer`'s weight and bias gradients (handles to the buffers
    /// [`Adam::step_from_buffers`] reads), found by the variables' memory. Panics if `layer`
    /// is not trained by this optimiser (a programming error).
    pub fn layer_grad_buffers(&mut self, layer: &nn::Linear) -> (Tensor, Tensor) {
        if self.grad_buffers.is_empty() {
            self.grad_buffers = tch::no_grad(|| {
                self.params
                    .iter()
                    .map(|(_, p)| p.zeros_like().contiguous())
                    .collect()
            });
        }
        let bias = layer.bs.as_ref().expect("Mlp layers have a bias");
        let slot = |var: &Tensor| {
            let at = self
                .params
                .iter()
                .position(|(_, p)| p.data_ptr() == var.data_ptr())
                .expect("a layer this optimiser trains");
            self.grad_buffers[at].shallow_clone()
        };
        (slot(&layer.ws), slot(bias))
    }

    /// One Adam step from the gradients a hand-written backward left in the buffers of
    /// [`Adam::layer_grad_buffers`] (every variable's, written in full by that backward).
    pub fn step_from_buffers(&mut self) {
        assert_eq!(
            self.grad_buffers.len(),
            self.params.len(),
            "step_from_buffers before any gradient buffer was filled"
        );
        self.step_from(Arithmetic::Fused, Gradients::Buffers);
    }

    fn step_from(&mut self, arithmetic: Arithmetic, gradients: Gradients) {
        self.steps += 1;
        let t = self.steps as i32;
        let bias1 = 1.0 - ADAM_BETA1.powi(t);
        let bias2_sqrt = (1.0 - ADAM_BETA2.powi(t)).sqrt();
        // p −= lr/b1 · m / (√v/√b2 + ε), with √b2 moved out of the denominator: the same value
        // up to rounding, and one pass over each tensor fewer in the tensor-op version (7)
        let step_size = self.lr * bias2_sqrt / bias1;
        let eps = ADAM_EPS * bias2_sqrt;
        tch::no_grad(|| {
            let moments = self.exp_avg.iter_mut().zip(self.exp_avg_sq.iter_mut());
            for (i, ((_, p), (m, v))) in self.params.iter_mut().zip(moments).enumerate() {
                let mut g = match gradients {
                    Gradients::Autograd => p.grad(),
                    Gradients::Buffers => self.grad_buffers[i].shallow_clone(),
                };
                if !g.defined() {
                    continue;
                }
                let fused = match arithmetic {
                    Arithmetic::Fused => fused_adam_step(p, &mut g, m, v, step_size, eps),
                    Arithmetic::TensorOps => false,
                };
                if !fused {
                    let _ = m.lerp_(&g, 1.0 - ADAM_BETA1);
                    let _ = v.lerp_(&g.square(), 1.0 - ADAM_BETA2);
                    let mut denom = v.sqrt();
                    let _ = denom.g_add_scalar_(eps);
                    let _ = p.addcdiv_(&(&*m * -step_size), &denom);
                }
            }
        });
    }

    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// Steps taken so far (the bias corrections depend on it).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// The moment estimates as `(exp_avg.<var>, tensor)` and `(exp_avg_sq.<var>, tensor)`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for ((name, _), (m, v)) in self
            .params
            .iter()
            .zip(self.exp_avg.iter().zip(&self.exp_avg_sq))
        {
            out.push((format!("exp_avg.{name}"), m.shallow_clone()));
            out.push((format!("exp_avg_sq.{name}"), v.shallow_clone()));
        }
        out
    }

    /// What keeps `get` (a state tensor by its [`Adam::state`] name) from being restored:
    /// each missing tensor or wrong shape, named.
    pub fn state_problems(&self, get: impl Fn(&str) -> Option<Tensor>) -> Vec<String> {
        let mut problems = Vec::new();
        for (name, p) in &self.params {
            for kind in ["exp_avg", "exp_avg_sq"] {
                let key = format!("{kind}.{name}");
                match get(&key) {
                    None => problems.push(format!("missing tensor {key}")),
                    Some(t) if t.size() != p.size() => problems.push(format!(
                        "tensor {key}: stored shape {:?}, expected {:?}",
                        t.size(),
                        p.size()
                    )),
                    Some(_) => {}
                }
            }
        }
        problems
    }

    /// Restores [`Adam::state`] and the step count; nothing is copied unless
    /// [`Adam::state_problems`] finds none, which are returned otherwise.
    pub fn load_state(
        &mut self,
        steps: u64,
        get: impl Fn(&str) -> Option<Tensor>,
    ) -> Result<(), Vec<String>> {
        let problems = self.state_problems(&get);
        if !problems.is_empty() {
            return Err(problems);
        }
        tch::no_grad(|| {
            let moments = self.exp_avg.iter_mut().zip(self.exp_avg_sq.iter_mut());
            for ((name, _), (m, v)) in self.params.iter().zip(moments) {
                for (kind, dst) in [("exp_avg", m), ("exp_avg_sq", v)] {
                    let t = get(&format!("{kind}.{name}")).expect("checked above");
                    dst.copy_(&t);
                }
            }
        });
        self.steps = steps;
        Ok(())
    }
}

/// How [`Adam::step`] computes: one pass of plain f32 arithmetic over each variable's memory
/// (CPU tensors), or libtorch's tensor operations (any device; also the reference the fused
/// pass is tested against).
/// Where a step reads its gradients: each variable's `.grad()` (autograd's backward), or the
/// optimiser's own buffers (a hand-written backward's).
#[derive(Clone, Copy)]
enum Gradients {
    Autograd,
    Buffers,
}

#[derive(Clone, Copy)]
enum Arithmetic {
    Fused,
    // the reference of the fused pass's test; outside tests only reached as the fallback
    #[cfg_attr(not(test), allow(dead_code))]
    TensorOps,
}

/// The elements of `t` as a mutable f32 slice, when `t` is a contiguous fp32 tensor in CPU
/// memory; `None` otherwise (a CUDA tensor, another dtype, a strided view).
///
/// The slice aliases the tensor's storage without libtorch knowing, so callers write through it
/// only under `no_grad`, on tensors no pending autograd graph has saved.
fn cpu_f32_mut(t: &mut Tensor) -> Option<&mut [f32]> {
    if !t.defined()
        || t.device() != tch::Device::Cpu
        || t.kind() != Kind::Float
        || !t.is_contiguous()
    {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&mut []);
    }
    // SAFETY: a defined, contiguous CPU fp32 tensor of n elements holds n f32s at data_ptr,
    // alive as long as `t`; the slice borrows `t` mutably for its whole life.
    Some(unsafe { std::slice::from_raw_parts_mut(t.data_ptr() as *mut f32, n) })
}

/// One Adam step of one variable as a single pass over its elements, when the parameter, its
/// gradient and both moments are CPU fp32 and contiguous (returns false, touching nothing,
/// otherwise). The same arithmetic as the tensor-op version, element by element, in f32:
/// m += (1 − β1)(g − m); v += (1 − β2)(g² − v); p += (−step_size·m) / (√v + ε). libtorch's
/// version makes 7 passes and 3 temporaries per variable, each a dispatched operator whose
/// fixed cost outweighs the arithmetic on the learner's small tensors.
fn fused_adam_step(
    p: &mut Tensor,
    g: &mut Tensor,
    m: &mut Tensor,
    v: &mut Tensor,
    step_size: f64,
    eps: f64,
) -> bool {
    let (Some(p), Some(g), Some(m), Some(v)) = (
        cpu_f32_mut(p),
        cpu_f32_mut(g),
        cpu_f32_mut(m),
        cpu_f32_mut(v),
    ) else {
        return false;
    };
    let n = p.len();
    if g.len() != n || m.len() != n || v.len() != n {
        return false;
    }
    let (w1, w2) = ((1.0 - ADAM_BETA1) as f32, (1.0 - ADAM_BETA2) as f32);
    let (neg_step, eps) = (-step_size as f32, eps as f32);
    for (((p, &g), m), v) in p
        .iter_mut()
        .zip(g.iter())
        .zip(m.iter_mut())
        .zip(v.iter_mut())
    {
        *m += w1 * (g - *m);
        *v += w2 * (g * g - *v);
        *p += (neg_step * *m) / (v.sqrt() + eps);
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    fn set(t: &Tensor, values: &[f32]) {
        tch::no_grad(|| {
            let mut t = t.shallow_clone();
            t.copy_(&Tensor::from_slice(values).view(t.size().as_slice()));
        });
    }

    #[test]
    fn mlp_names_and_sizes() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[3, 4, 5, 2], true, Some(1e-3));
        let mut names: Vec<_> = vs.variables().into_keys().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "l0.bias",
                "l0.weight",
                "l1.bias",
                "l1.weight",
                "l2.bias",
                "l2.weight"
            ]
        );
        assert_eq!(mlp.layer_sizes(), vec![3, 4, 5, 2]);
        assert_eq!(mlp.layers()[2].ws.size(), vec![2, 5]);
        let max = f64::try_from(mlp.layers()[2].ws.abs().max()).unwrap();
        assert!(max <= 1e-3, "output init bound: {max}");
        let y = mlp.forward(&Tensor::ones([7, 3], (Kind::Float, Device::Cpu)));
        assert_eq!(y.size(), vec![7, 2]);
    }

    #[test]
    fn mlp_forward_by_hand() {
        // 1 → 2 → 1: y = w1·relu(w0·x + b0) + b1 (identity output).
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[1, 2, 1], false, None);
        set(&mlp.layers()[0].ws, &[1.0, -1.0]);
        set(mlp.layers()[0].bs.as_ref().unwrap(), &[0.5, 0.25]);
        set(&mlp.layers()[1].ws, &[2.0, 3.0]);
        set(mlp.layers()[1].bs.as_ref().unwrap(), &[-1.0]);
        let y = mlp.forward(&Tensor::from_slice(&[2.0f32]).view([1, 1]));
        // relu(2.5) = 2.5, relu(-1.75) = 0 → 2·2.5 − 1 = 4.
        assert!((y.double_value(&[0, 0]) - 4.0).abs() < 1e-6);
    }

    #[test]
    fn bf16_linears_round_their_products_and_keep_fp32_weights_and_gradients() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[17, 256, 256, 6], true, None);
        let x = Tensor::randn([64, 17], (Kind::Float, Device::Cpu));
        let fp32 = mlp.forward(&x);
        set_precision(Precision::Bf16);
        let bf16 = mlp.forward(&x);
        let other_thread = std::thread::spawn(precision).join().unwrap();
        set_precision(Precision::Fp32);
        assert_eq!(other_thread, Precision::Fp32, "the precision is per thread");
        assert_eq!(bf16.kind(), Kind::Float, "the result is cast back");
        let diff = (&bf16 - &fp32).abs().max().double_value(&[]);
        // bf16 keeps 8 significant bits: products of 17- and 256-term sums move by ~1e-2.
        assert!(
            diff > 1e-5,
            "bf16 changed nothing ({diff}): the cast was not applied"
        );
        assert!(diff < 5e-2, "bf16 moved the output by {diff}");
        assert_eq!(
            mlp.forward(&x),
            fp32,
            "back to fp32, the same output bit for bit"
        );

        set_precision(Precision::Bf16);
        let loss = mlp.forward(&x).square().mean(Kind::Float);
        loss.backward();
        set_precision(Precision::Fp32);
        for (name, var) in vs.variables() {
            assert_eq!(var.kind(), Kind::Float, "{name}");
            let grad = var.grad();
            assert!(grad.defined(), "{name} has no gradient under bf16");
            assert_eq!(grad.kind(), Kind::Float, "{name}'s gradient");
            assert!(
                grad.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                "{name}"
            );
        }
    }

    /// A frozen net's forward (a target net's) runs on oneDNN when asked, equal to BLAS's to
    /// fp32 rounding; a net that records a graph stays on BLAS, bit for bit, so autograd's
    /// backward is the one it always was. The setting is per thread.
    #[test]
    fn frozen_forwards_run_on_onednn_when_asked_and_training_forwards_on_blas() {
        tch::manual_seed(6);
        let mut vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[17, 256, 256, 6], true, None);
        let x = Tensor::randn([256, 17], (Kind::Float, Device::Cpu));
        let blas_graph = mlp.forward(&x);
        vs.freeze();
        let blas = mlp.forward(&x);
        set_fp32_matmul(Fp32Matmul::OneDnn);
        let other_thread = std::thread::spawn(onednn_min_width).join().unwrap();
        let onednn = mlp.forward(&x);
        vs.unfreeze();
        let graph = mlp.forward(&x);
        set_fp32_matmul(Fp32Matmul::Blas);

        assert_eq!(other_thread, None, "the fp32 library is per thread");
        assert_eq!(blas, blas_graph);
        let worst = (&onednn - &blas).abs().max().double_value(&[]);
        assert!(worst < 1e-5, "oneDNN's forward is {worst} from BLAS's");
        assert!(
            onednn.ne_tensor(&blas).any().int64_value(&[]) == 1,
            "the frozen forward gave BLAS's bits: oneDNN did not run"
        );
        assert!(graph.requires_grad());
        assert_eq!(graph, blas_graph, "a forward with a graph stays on BLAS");
    }

    #[test]
    fn polyak_and_hard_update_by_hand() {
        let online_vs = nn::VarStore::new(Device::Cpu);
        let online = Mlp::new(online_vs.root(), &[2, 1], false, None);
        let mut target_vs = nn::VarStore::new(Device::Cpu);
        let target = Mlp::new(target_vs.root(), &[2, 1], false, None);
        set(&online.layers()[0].ws, &[4.0, -8.0]);
        set(online.layers()[0].bs.as_ref().unwrap(), &[1.0]);
        set(&target.layers()[0].ws, &[0.0, 8.0]);
        set(target.layers()[0].bs.as_ref().unwrap(), &[-3.0]);

        polyak_update(&mut target_vs, &online_vs, 0.25);
        // 0.25·online + 0.75·target
        let w = export_flat(&target);
        assert_eq!(w, vec![1.0, 4.0, -2.0]);

        hard_update(&mut target_vs, &online_vs);
        assert_eq!(export_flat(&target), export_flat(&online));
        assert_eq!(export_flat(&target), vec![4.0, -8.0, 1.0]);
    }

    #[test]
    fn export_flat_layout() {
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[3, 4, 2], true, None);
        let flat = export_flat(&mlp);
        assert_eq!(flat.len(), 3 * 4 + 4 + 4 * 2 + 2);
        let l0 = &mlp.layers()[0];
        let l1 = &mlp.layers()[1];
        // weight [out][in] row-major: element (o, i) at o·in + i.
        assert_eq!(flat[2 * 3 + 1], l0.ws.double_value(&[2, 1]) as f32);
        assert_eq!(
            flat[3 * 4 + 3],
            l0.bs.as_ref().unwrap().double_value(&[3]) as f32
        );
        let off = 3 * 4 + 4;
        assert_eq!(flat[off + 4 + 2], l1.ws.double_value(&[1, 2]) as f32);
        assert_eq!(
            flat[off + 8 + 1],
            l1.bs.as_ref().unwrap().double_value(&[1]) as f32
        );
    }

    #[test]
    fn layer_normed_critic_normalises_each_hidden_layer_before_its_relu() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = CriticShape::Concat {
            hidden: vec![3],
            layer_norm: true,
        };
        let critic = Critic::new(vs.root(), 1, 1, &shape);
        let mut names: Vec<_> = vs.variables().into_keys().collect();
        names.sort();
        assert_eq!(
            names,
            [
                "l0.bias",
                "l0.weight",
                "l1.bias",
                "l1.weight",
                "ln0.bias",
                "ln0.weight"
            ]
        );
        let Critic::Concat(mlp) = &critic else {
            unreachable!()
        };
        // Hidden pre-activations [1, 2, 6] for the input [s, a] = [1, 1]: mean 3, variance
        // 14/3, so the normalised hidden is (h − 3)/√(14/3 + 1e-5) and its ReLU keeps only 6's.
        set(&mlp.layers()[0].ws, &[0.5, 0.5, 1.0, 1.0, 3.0, 3.0]);
        set(mlp.layers()[0].bs.as_ref().unwrap(), &[0.0, 0.0, 0.0]);
        set(&mlp.layers()[1].ws, &[1.0, 1.0, 2.0]);
        set(mlp.layers()[1].bs.as_ref().unwrap(), &[0.5]);
        let q = critic.forward(
            &Tensor::ones([1, 1], (Kind::Float, Device::Cpu)),
            &Tensor::ones([1, 1], (Kind::Float, Device::Cpu)),
        );
        let expected = 0.5 + 2.0 * 3.0 / (14.0f64 / 3.0 + 1e-5).sqrt();
        assert!((q.double_value(&[0]) - expected).abs() < 1e-5, "{q:?}");
    }

    #[test]
    fn two_tower_critic_names_and_shape() {
        let vs = nn::VarStore::new(Device::Cpu);
        let shape = CriticShape::TwoTower {
            state_tower: vec![8, 6],
            action_tower: vec![5],
            head: vec![4],
        };
        let critic = Critic::new(vs.root(), 3, 2, &shape);
        let mut names: Vec<_> = vs.variables().into_keys().collect();
        names.sort();
        assert!(names.contains(&"state.l1.weight".to_string()), "{names:?}");
        assert!(names.contains(&"action.l0.bias".to_string()), "{names:?}");
        assert!(names.contains(&"head.l1.weight".to_string()), "{names:?}");
        assert_eq!(vs.variables()["head.l0.weight"].size(), vec![4, 11]);
        let q = critic.forward(
            &Tensor::ones([5, 3], (Kind::Float, Device::Cpu)),
            &Tensor::ones([5, 2], (Kind::Float, Device::Cpu)),
        );
        assert_eq!(q.size(), vec![5]);
    }

    #[test]
    fn adam_follows_libtorch_s_adam() {
        use nn::OptimizerConfig;
        tch::manual_seed(3);
        let ours_vs = nn::VarStore::new(Device::Cpu);
        let ours_net = Mlp::new(ours_vs.root(), &[4, 8, 2], false, None);
        let mut theirs_vs = nn::VarStore::new(Device::Cpu);
        let theirs_net = Mlp::new(theirs_vs.root(), &[4, 8, 2], false, None);
        hard_update(&mut theirs_vs, &ours_vs);
        let mut ours = Adam::new(&ours_vs, 1e-2, "test");
        let mut theirs = nn::Adam::default().build(&theirs_vs, 1e-2).unwrap();
        for _ in 0..200 {
            let x = Tensor::randn([16, 4], (Kind::Float, Device::Cpu));
            let y = Tensor::randn([16, 2], (Kind::Float, Device::Cpu));
            ours.backward_step(&(ours_net.forward(&x) - &y).square().mean(Kind::Float));
            theirs.backward_step(&(theirs_net.forward(&x) - &y).square().mean(Kind::Float));
        }
        assert_eq!(ours.steps(), 200);
        let theirs_vars = theirs_vs.variables();
        for (name, t) in ours_vs.variables() {
            let diff = (&t - &theirs_vars[&name]).abs().max().double_value(&[]);
            assert!(diff < 1e-5, "{name}: {diff}");
        }
    }

    #[test]
    fn fused_adam_pass_equals_the_tensor_op_version() {
        tch::manual_seed(5);
        let fused_vs = nn::VarStore::new(Device::Cpu);
        let fused_net = Mlp::new(fused_vs.root(), &[5, 16, 3], false, None);
        let mut ops_vs = nn::VarStore::new(Device::Cpu);
        let ops_net = Mlp::new(ops_vs.root(), &[5, 16, 3], false, None);
        hard_update(&mut ops_vs, &fused_vs);
        let mut fused = Adam::new(&fused_vs, 3e-3, "fused");
        let mut ops = Adam::new(&ops_vs, 3e-3, "ops");
        for _ in 0..300 {
            let x = Tensor::randn([32, 5], (Kind::Float, Device::Cpu));
            let y = Tensor::randn([32, 3], (Kind::Float, Device::Cpu));
            fused.zero_grad();
            (fused_net.forward(&x) - &y)
                .square()
                .mean(Kind::Float)
                .backward();
            fused.step_with(Arithmetic::Fused);
            ops.zero_grad();
            (ops_net.forward(&x) - &y)
                .square()
                .mean(Kind::Float)
                .backward();
            ops.step_with(Arithmetic::TensorOps);
        }
        let ops_vars = ops_vs.variables();
        let mut moved = 0.0f64;
        for (name, t) in fused_vs.variables() {
            let diff = (&t - &ops_vars[&name]).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name}: the two versions differ by {diff}");
            moved += t.abs().sum(Kind::Float).double_value(&[]);
        }
        assert!(moved > 0.0);
        for ((name, m_fused), (_, m_ops)) in fused.state().into_iter().zip(ops.state()) {
            let diff = (&m_fused - &m_ops).abs().max().double_value(&[]);
            assert!(
                diff < 1e-7,
                "{name}: the two versions' moments differ by {diff}"
            );
        }
    }

    #[test]
    fn zero_grad_clears_every_gradient_in_place() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Mlp::new(vs.root(), &[3, 4, 2], false, None);
        let mut adam = Adam::new(&vs, 1e-3, "test");
        net.forward(&Tensor::ones([2, 3], (Kind::Float, Device::Cpu)))
            .sum(Kind::Float)
            .backward();
        let grads_before: Vec<Tensor> = vs.trainable_variables().iter().map(|p| p.grad()).collect();
        assert!(grads_before
            .iter()
            .any(|g| g.abs().sum(Kind::Float).double_value(&[]) > 0.0));
        adam.zero_grad();
        for (p, before) in vs.trainable_variables().iter().zip(&grads_before) {
            let g = p.grad();
            assert_eq!(g.abs().sum(Kind::Float).double_value(&[]), 0.0);
            // the same storage, cleared, not a new tensor: backward keeps accumulating into it
            assert_eq!(g.data_ptr(), before.data_ptr());
        }
    }

    /// `cargo test --release -p shmrl-learner --lib adam_step_time -- --ignored --nocapture`:
    /// this Adam's step, fused and as tensor ops, against libtorch's, on a HalfCheetah-sized
    /// critic (23 → 256 → 256 → 1) and a quadrotor-sized one (11 → 128 → 128 → 1), interleaved
    /// so that a busy machine slows all alike. Prints the times; asserts nothing.
    #[test]
    #[ignore]
    fn adam_step_time() {
        use nn::OptimizerConfig;
        tch::set_num_threads(1);
        for sizes in [[23, 256, 256, 1], [11, 128, 128, 1]] {
            let build = || {
                let vs = nn::VarStore::new(Device::Cpu);
                let net = Mlp::new(vs.root(), &sizes, false, None);
                let x = Tensor::randn([256, sizes[0] as i64], (Kind::Float, Device::Cpu));
                net.forward(&x).mean(Kind::Float).backward();
                vs
            };
            let (fused_vs, ops_vs, theirs_vs) = (build(), build(), build());
            let mut fused = Adam::new(&fused_vs, 1e-3, "fused");
            let mut ops = Adam::new(&ops_vs, 1e-3, "ops");
            let mut theirs = nn::Adam::default().build(&theirs_vs, 1e-3).unwrap();
            let mut seconds = [0.0f64; 3];
            for _ in 0..20 {
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    fused.step_with(Arithmetic::Fused);
                }
                seconds[0] += t.elapsed().as_secs_f64();
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    ops.step_with(Arithmetic::TensorOps);
                }
                seconds[1] += t.elapsed().as_secs_f64();
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    theirs.step();
                }
                seconds[2] += t.elapsed().as_secs_f64();
            }
            let us = seconds.map(|s| s / 4000.0 * 1e6);
            println!(
                "Adam step {sizes:?}: fused {:.1} µs, tensor ops {:.1} µs, libtorch {:.1} µs \
                 (fused / libtorch {:.2})",
                us[0],
                us[1],
                us[2],
                us[0] / us[2]
            );
        }
    }
}
