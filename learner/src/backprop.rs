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
//! It covers what the shipped actor–critics use: fp32 products and MLPs without LayerNorm.
//! Anything else (bf16 products, a LayerNorm critic, the two-tower critic) goes through autograd
//! as before, and so does every step on a thread that asks for it ([`set_backward`]) — the
//! reference the tests hold this against.

use crate::nets::{precision, Adam, Critic, Mlp};
pub use shmrl_proto::config::Backward;
use shmrl_proto::config::Precision;
use std::cell::Cell;
use std::ops::Range;
use tch::Tensor;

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
/// on, products are fp32 and the MLP has no LayerNorm.
pub fn hand_differentiable(mlp: &Mlp) -> Option<&Mlp> {
    let on = backward_in_use() == Backward::HandWritten && precision() == Precision::Fp32;
    (on && !mlp.has_layer_norm()).then_some(mlp)
}

/// The concatenating critic's MLP when it may be differentiated by hand.
pub fn hand_differentiable_critic(critic: &Critic) -> Option<&Mlp> {
    match critic {
        Critic::Concat(mlp) => hand_differentiable(mlp),
        Critic::TwoTower { .. } => None,
    }
}

/// One forward of an MLP with what its backward needs: every layer's input.
pub struct Taped {
    /// The last layer's output before any output activation, `[B, out]`.
    pub output: Tensor,
    /// `inputs[i]` is layer `i`'s input: the MLP's input, then each hidden layer's ReLU output.
    inputs: Vec<Tensor>,
}

/// `mlp`'s forward up to its pre-activation output (no tanh), keeping the layers' inputs. The
/// same operators as [`Mlp::forward_pre_activation`], so the same values bit for bit; no
/// autograd graph is recorded.
pub fn forward(mlp: &Mlp, x: &Tensor) -> Taped {
    tch::no_grad(|| {
        let layers = mlp.layers();
        let mut inputs = Vec::with_capacity(layers.len());
        let mut h = x.shallow_clone();
        for (i, layer) in layers.iter().enumerate() {
            let mut out = h.linear(&layer.ws, layer.bs.as_ref());
            inputs.push(h);
            if i + 1 < layers.len() {
                let _ = out.relu_();
            }
            h = out;
        }
        Taped { output: h, inputs }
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
    tch::no_grad(|| {
        let mut g = d_output;
        for (i, layer) in mlp.layers().iter().enumerate().rev() {
            let input = &taped.inputs[i];
            if let Some(optimizer) = optimizer.as_deref_mut() {
                let (weight_grad, bias_grad) = optimizer.layer_grad_buffers(layer);
                let _ = g.tr().mm_out(&weight_grad, input);
                let _ = g.sum_intlist_out(&bias_grad, [0i64].as_slice(), false, None);
            }
            if i > 0 {
                g = input.threshold_backward(&g.mm(&layer.ws), 0.0);
            } else if let Some(columns) = &input_columns {
                let width = (columns.end - columns.start) as i64;
                let weights = layer.ws.narrow(1, columns.start as i64, width);
                return Some(g.mm(&weights));
            }
        }
        None
    })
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

        let mut adam = Adam::new(&vs, 1e-3, "test");
        let taped = forward(&mlp, &x.detach());
        close(&taped.output, &out.detach(), 0.0);
        let a = taped.output.tanh();
        let d_out = Tensor::tanh_backward(&(&a * 2.0), &a);
        let d_x = backward(&mlp, &taped, d_out, Some(&mut adam), Some(2..7)).unwrap();

        for layer in mlp.layers() {
            let (w, b) = adam.layer_grad_buffers(layer);
            close(&w, &layer.ws.grad(), 1e-5);
            close(&b, &layer.bs.as_ref().unwrap().grad(), 1e-5);
        }
        close(&d_x, &x.grad().narrow(1, 2, 5), 1e-5);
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
