//! The plain MLP's forward and backward written out, for the actor–critics' two steps: a
//! critic's regression towards y and the actor's step through a frozen critic.
//!
//! Why: a quadrotor-sized TD3 update spends half its CPU time outside the matrix products, in
//! libtorch's per-operator dispatch, its autograd graph (a node and saved tensors per operator,
//! then the engine's walk back) and the allocation of every intermediate. Written out, the
//! backward of a Linear–ReLU stack is three products and a mask per layer; the weight and bias
//! gradients go straight into the optimiser's buffers ([`Adam::layer_grad_buffers`]), and no
//! gradient that nothing reads is computed (the frozen critic's weights in the actor's step,
//! the observation columns of its input).
//!
//! For a layer `h_out = x·Wᵀ + b` with the loss's gradient `g = ∂L/∂h_out` `[B, out]`:
//! `∂L/∂W = gᵀ·x` `[out, in]`, `∂L/∂b = Σ_rows g`, `∂L/∂x = g·W`, and through the ReLU that
//! made `x`, `∂L/∂(pre-ReLU) = ∂L/∂x ⊙ [x > 0]` (ReLU's output is positive exactly where its
//! input was).
//!
//! Under bf16 products ([`crate::nets::set_precision`]) the same three products run on bf16
//! copies of the weights and the taped inputs, as autograd's bf16 path runs them: the forward
//! gives the same values bit for bit, the gradients flow in bf16 between layers, and only the
//! weight and bias gradients are widened to fp32 for the optimiser. There it also saves the
//! cast nodes autograd records around every product (six elementwise passes per layer).
//!
//! It covers what the shipped actor–critics use: MLPs without LayerNorm. Anything else (a
//! LayerNorm critic, the two-tower critic) goes through autograd as before, and so does every
//! step on a thread that asks for it ([`set_backward`]) — the reference the tests hold this
//! against.

use crate::nets::{onednn_linear, onednn_multiplies, product_kind, to_onednn, Adam, Critic, Mlp};
pub use shmrl_proto::config::Backward;
use std::cell::Cell;
use std::ops::Range;
use tch::{Kind, Tensor};

thread_local! {
    // per thread, like the Linear precision: a test that asks for autograd changes no other
    // test's arithmetic
    static BACKWARD: Cell<Backward> = const { Cell::new(Backward::HandWritten) };
}

/// The backward the actor–critic steps on this thread use from now on.
pub fn set_backward(backward: Backward) {
    BACKWARD.with(|b| b.set(backward));
}

pub fn backward_in_use() -> Backward {
    BACKWARD.with(Cell::get)
}

/// `mlp` when this thread's steps may differentiate it by hand: the hand-written backward is
/// on and the MLP has no LayerNorm.
pub fn hand_differentiable(mlp: &Mlp) -> Option<&Mlp> {
    let on = backward_in_use() == Backward::HandWritten;
    (on && !mlp.has_layer_norm()).then_some(mlp)
}

/// The concatenating critic's MLP when it may be differentiated by hand.
pub fn hand_differentiable_critic(critic: &Critic) -> Option<&Mlp> {
    match critic {
        Critic::Concat(mlp) => hand_differentiable(mlp),
        Critic::TwoTower { .. } => None,
    }
}

/// One forward of an MLP with what its backward needs: every layer's input and the weights
/// its product used, both in the product's dtype.
pub struct Taped {
    /// The last layer's output before any output activation, `[B, out]`, fp32.
    pub output: Tensor,
    /// `inputs[i]` is layer `i`'s input: the MLP's input, then each hidden layer's ReLU output.
    inputs: Vec<Tensor>,
    /// `weights[i]` is layer `i`'s weight as its product saw it: the variable itself under
    /// fp32, its bf16 copy under bf16 (cast once, read by the forward and the backward).
    weights: Vec<Tensor>,
    /// `onednn_inputs[i]`: layer `i`'s input in oneDNN's layout when oneDNN multiplies the
    /// layer ([`onednn_multiplies`]): converted once, read by the forward's product and by
    /// the weight gradient's.
    onednn_inputs: Vec<Option<Tensor>>,
}

/// `mlp`'s forward up to its pre-activation output (no tanh), keeping the layers' inputs. The
/// same operators as [`Mlp::forward_pre_activation`] in this thread's precision, so the same
/// values bit for bit (ReLU commutes with rounding to bf16, so applying it before or after the
/// cast back to fp32 gives the same numbers); no autograd graph is recorded.
pub fn forward(mlp: &Mlp, x: &Tensor) -> Taped {
    let kind = product_kind();
    tch::no_grad(|| {
        let layers = mlp.layers();
        let mut inputs = Vec::with_capacity(layers.len());
        let mut weights = Vec::with_capacity(layers.len());
        let mut onednn_inputs = Vec::with_capacity(layers.len());
        let mut h = x.to_kind(kind);
        for (i, layer) in layers.iter().enumerate() {
            let weight = layer.ws.to_kind(kind);
            let bias = layer.bs.as_ref().map(|b| b.to_kind(kind));
            let onednn_input = onednn_multiplies(&weight).then(|| to_onednn(&h));
            let mut out = match &onednn_input {
                Some(input) => onednn_linear(input, &weight, bias.as_ref()),
                None => h.linear(&weight, bias.as_ref()),
            };
            inputs.push(h);
            weights.push(weight);
            onednn_inputs.push(onednn_input);
            if i + 1 < layers.len() {
                let _ = out.relu_();
            }
            h = out;
        }
        Taped {
            output: h.to_kind(Kind::Float),
            inputs,
            weights,
            onednn_inputs,
        }
    })
}

/// Backpropagates `d_output` (∂L/∂ the pre-activation output, `[B, out]`) through `mlp`.
/// With `optimizer`, every layer's weight and bias gradient is written into its buffers (then
/// [`Adam::step_from_buffers`] steps); without, none is computed (a frozen net). With
/// `input_columns`, returns ∂L/∂ those columns of the input, `[B, columns]`.
pub fn backward(
    mlp: &Mlp,
    taped: &Taped,
    d_output: Tensor,
    mut optimizer: Option<&mut Adam>,
    input_columns: Option<Range<usize>>,
) -> Option<Tensor> {
    let kind = taped.inputs[0].kind();
    tch::no_grad(|| {
        let mut g = d_output.to_kind(kind);
        for (i, layer) in mlp.layers().iter().enumerate().rev() {
            let (input, weight) = (&taped.inputs[i], &taped.weights[i]);
            let onednn_products_needed = optimizer.is_some() || i > 0;
            if let Some(onednn_input) = taped.onednn_inputs[i]
                .as_ref()
                .filter(|_| onednn_products_needed)
            {
                // g in oneDNN's layout once, for both of the layer's products
                let g_onednn = to_onednn(&g);
                if let Some(optimizer) = optimizer.as_deref_mut() {
                    let (weight_grad, bias_grad) = optimizer.layer_grad_buffers(layer);
                    let _ = onednn_input.mkldnn_linear_backward_weights_out(
                        &weight_grad,
                        &bias_grad,
                        &g_onednn,
                        weight,
                        true,
                    );
                }
                if i > 0 {
                    let d_input =
                        Tensor::mkldnn_linear_backward_input(input.size(), &g_onednn, weight)
                            .to_dense(None, false);
                    g = input.threshold_backward(&d_input, 0.0);
                    continue;
                }
            } else if let Some(optimizer) = optimizer.as_deref_mut() {
                let (weight_grad, bias_grad) = optimizer.layer_grad_buffers(layer);
                write_layer_gradients(&g, input, &weight_grad, &bias_grad);
            }
            if i > 0 {
                g = input.threshold_backward(&g.mm(weight), 0.0);
            } else if let Some(columns) = &input_columns {
                let width = (columns.end - columns.start) as i64;
                let weights = weight.narrow(1, columns.start as i64, width);
                return Some(g.mm(&weights).to_kind(Kind::Float));
            }
        }
        None
    })
}

/// `∂L/∂W = gᵀ·x` and `∂L/∂b = Σ_rows g` into the optimiser's fp32 buffers. fp32 products write
/// straight into them; bf16 products make the weight gradient in bf16 (as autograd's bf16 path
/// does) and widen it, and sum the bias gradient in fp32.
fn write_layer_gradients(g: &Tensor, input: &Tensor, weight_grad: &Tensor, bias_grad: &Tensor) {
    let rows = [0i64];
    if g.kind() == Kind::Float {
        let _ = g.tr().mm_out(weight_grad, input);
        let _ = g.sum_intlist_out(bias_grad, rows.as_slice(), false, None);
    } else {
        let mut weight_grad = weight_grad.shallow_clone();
        weight_grad.copy_(&g.tr().mm(input));
        let _ = g.sum_intlist_out(bias_grad, rows.as_slice(), false, Kind::Float);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn;
    use tch::{Device, Kind};

    fn close(a: &Tensor, b: &Tensor, tolerance: f64) {
        let worst = (a - b).abs().max().double_value(&[]);
        let scale = b.abs().max().double_value(&[]).max(1e-6);
        assert!(
            worst <= tolerance * scale,
            "max |a − b| = {worst:e}, {:e} of max |b| = {scale:e}",
            worst / scale
        );
    }

    /// The loss Σ tanh(out)² of the tests below differentiated by hand: the taped forward, the
    /// gradients in a fresh Adam's buffers, and ∂L/∂ the input's `columns`.
    fn tanh_square_by_hand(
        mlp: &Mlp,
        vs: &nn::VarStore,
        x: &Tensor,
        columns: Range<usize>,
    ) -> (Taped, Adam, Tensor) {
        let mut adam = Adam::new(vs, 1e-3, "test");
        let taped = forward(mlp, &x.detach());
        let a = taped.output.tanh();
        let d_out = Tensor::tanh_backward(&(&a * 2.0), &a);
        let d_x = backward(mlp, &taped, d_out, Some(&mut adam), Some(columns)).unwrap();
        (taped, adam, d_x)
    }

    /// The written-out gradients of a Linear–ReLU stack equal autograd's, weights, biases and
    /// the input's columns, for a loss with a nonlinear dependence on the output.
    #[test]
    fn hand_written_gradients_equal_autograds() {
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[7, 16, 12, 3], false, None);
        let x = Tensor::randn([32, 7], (Kind::Float, Device::Cpu)).set_requires_grad(true);

        let out = mlp.forward_pre_activation(&x);
        out.tanh().square().sum(Kind::Float).backward();

        let (taped, mut adam, d_x) = tanh_square_by_hand(&mlp, &vs, &x, 2..7);
        close(&taped.output, &out.detach(), 0.0);

        for layer in mlp.layers() {
            let (w, b) = adam.layer_grad_buffers(layer);
            close(&w, &layer.ws.grad(), 1e-5);
            close(&b, &layer.bs.as_ref().unwrap().grad(), 1e-5);
        }
        close(&d_x, &x.grad().narrow(1, 2, 5), 1e-5);
    }

    /// Under bf16 products the taped forward is autograd's bf16 forward bit for bit, and the
    /// written-out gradients are autograd's bf16 gradients: the weights' and the input's the
    /// same products on the same bf16 operands, the biases' summed in fp32 instead of rounded
    /// to bf16 (within one bf16 step, 2⁻⁸). Both differ from fp32's, so bf16 did run.
    #[test]
    fn bf16_hand_written_gradients_equal_autograds_bf16() {
        use crate::nets::set_precision;
        use shmrl_proto::config::Precision;
        tch::manual_seed(13);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[23, 256, 256, 1], false, None);
        let x = Tensor::randn([64, 23], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let fp32_out = tch::no_grad(|| mlp.forward_pre_activation(&x));

        set_precision(Precision::Bf16);
        let out = mlp.forward_pre_activation(&x);
        out.tanh().square().sum(Kind::Float).backward();
        let (taped, mut adam, d_x) = tanh_square_by_hand(&mlp, &vs, &x, 20..23);
        set_precision(Precision::Fp32);

        close(&taped.output, &out.detach(), 0.0);
        let moved = (&taped.output - &fp32_out).abs().max().double_value(&[]);
        assert!(moved > 0.0, "the taped forward did not compute in bf16");
        assert_eq!(d_x.kind(), Kind::Float);
        close(&d_x, &x.grad().narrow(1, 20, 3), 1e-6);
        for layer in mlp.layers() {
            let (w, b) = adam.layer_grad_buffers(layer);
            close(&w, &layer.ws.grad(), 1e-6);
            close(&b, &layer.bs.as_ref().unwrap().grad(), 2f64.powi(-8));
        }
    }

    /// With oneDNN multiplying the 256-wide layer (`learner.fp32_matmul = "onednn"`, every
    /// layer; `auto` picks that one on AMD CPUs) the taped forward and the written-out
    /// gradients equal BLAS's autograd to fp32 rounding, and they are not BLAS's bits (the sums
    /// run in another order), so oneDNN did run.
    #[test]
    fn onednn_hand_written_gradients_equal_blas_autograds() {
        use crate::nets::set_fp32_matmul;
        use shmrl_proto::config::Fp32Matmul;
        tch::manual_seed(14);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[23, 256, 256, 1], false, None);
        let x = Tensor::randn([256, 23], (Kind::Float, Device::Cpu)).set_requires_grad(true);
        let out = mlp.forward_pre_activation(&x);
        out.tanh().square().sum(Kind::Float).backward();
        let blas_taped = forward(&mlp, &x.detach());

        set_fp32_matmul(Fp32Matmul::OneDnn);
        let (taped, mut adam, d_x) = tanh_square_by_hand(&mlp, &vs, &x, 20..23);
        set_fp32_matmul(Fp32Matmul::Blas);

        close(&taped.output, &out.detach(), 1e-5);
        let differs = taped
            .output
            .ne_tensor(&blas_taped.output)
            .any()
            .int64_value(&[]);
        assert_eq!(
            differs, 1,
            "the taped forward gave BLAS's bits: oneDNN did not run"
        );
        close(&d_x, &x.grad().narrow(1, 20, 3), 1e-5);
        for layer in mlp.layers() {
            let (w, b) = adam.layer_grad_buffers(layer);
            close(&w, &layer.ws.grad(), 1e-5);
            close(&b, &layer.bs.as_ref().unwrap().grad(), 1e-5);
        }
    }

    /// A frozen net gets no gradient written; only the input's is returned.
    #[test]
    fn a_net_without_optimizer_gets_no_gradient() {
        tch::manual_seed(12);
        let vs = nn::VarStore::new(Device::Cpu);
        let mlp = Mlp::new(vs.root(), &[4, 8, 1], false, None);
        let mut adam = Adam::new(&vs, 1e-3, "test");
        let x = Tensor::randn([5, 4], (Kind::Float, Device::Cpu));
        let taped = forward(&mlp, &x);
        let ones = taped.output.ones_like();
        let d_x = backward(&mlp, &taped, ones, None, Some(0..4)).unwrap();
        assert_eq!(d_x.size(), [5, 4]);
        let (w, _) = adam.layer_grad_buffers(&mlp.layers()[0]);
        assert_eq!(w.abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn layer_norm_and_autograd_threads_fall_back() {
        let vs = nn::VarStore::new(Device::Cpu);
        let normed = Mlp::layer_normed(vs.root() / "n", &[4, 8, 1]);
        let plain = Mlp::new(vs.root() / "p", &[4, 8, 1], false, None);
        assert!(hand_differentiable(&normed).is_none());
        assert!(hand_differentiable(&plain).is_some());
        set_backward(Backward::Autograd);
        assert!(hand_differentiable(&plain).is_none());
        set_backward(Backward::HandWritten);
    }
}
