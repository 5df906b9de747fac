//! One hidden layer of the networks, Linear → ReLU → LayerNorm, and the plain Linear of the
//! heads, forward and backward over row-major buffers (parts of the network op, `network.rs`).
//!
//! Forward: z = x Wᵀ + b, a = max(z, 0), y = LN(a) ⊙ g + s (`layer_norm` has the LayerNorm's
//! formulas). Backward, from ∂L/∂y: ∂L/∂a, ∂L/∂g and ∂L/∂s as the LayerNorm's backward; then
//! ∂L/∂z = ∂L/∂a ⊙ [a > 0]; ∂L/∂W = (∂L/∂z)ᵀ x, ∂L/∂b = Σ_rows ∂L/∂z, ∂L/∂x = (∂L/∂z) W.
//!
//! Composed of candle's ops the layer is five graph nodes (the product, the bias, the sum,
//! ReLU, LayerNorm), each with a full-size output and, backward, a zeroed gradient buffer and
//! an addition; here the forward keeps a and y and the backward one buffer, all reused from
//! call to call. The products are faer's.

use faer::{Accum, MatMut, MatRef};

use super::layer_norm::{BackwardScratch, normalize_row};
use super::matrix::{column_sums, product};
use super::vector_math::vectorized;

/// A Linear layer's parameters: W (out, in) and b (out), row-major.
#[derive(Clone, Copy)]
pub struct Linear<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
}

/// Their gradients.
pub struct LinearGradients<'a> {
    pub weight: &'a mut [f32],
    pub bias: &'a mut [f32],
}

impl Linear<'_> {
    fn outputs(&self) -> usize {
        self.bias.len()
    }

    fn inputs(&self) -> usize {
        self.weight.len() / self.outputs().max(1)
    }

    fn weight(&self) -> MatRef<'_, f32> {
        MatRef::from_row_major_slice(self.weight, self.outputs(), self.inputs())
    }

    /// `out` (N, out) = x Wᵀ + b for `x` (N, in).
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        self.project(x, out);
        let bias = self.bias;
        vectorized(
            #[inline(always)]
            || {
                for row in out.chunks_exact_mut(bias.len()) {
                    for (y, &b) in row.iter_mut().zip(bias) {
                        *y += b;
                    }
                }
            },
        );
    }

    /// `out` (N, out) = x Wᵀ, without the bias.
    fn project(&self, x: &[f32], out: &mut [f32]) {
        let (inputs, outputs) = (self.inputs(), self.outputs());
        let rows = x.len() / inputs.max(1);
        product(
            MatMut::from_row_major_slice_mut(out, rows, outputs),
            Accum::Replace,
            MatRef::from_row_major_slice(x, rows, inputs),
            self.weight().transpose(),
        );
    }

    /// From ∂L/∂z (N, out) and the layer's input `x` (N, in): ∂L/∂W and ∂L/∂b into `grads`,
    /// ∂L/∂x into `grad_x` (N, in). `ones` holds at least N ones.
    pub fn backward(
        &self,
        x: &[f32],
        grad_z: &[f32],
        ones: &[f32],
        grads: LinearGradients<'_>,
        grad_x: &mut [f32],
    ) {
        let (inputs, outputs) = (self.inputs(), self.outputs());
        let rows = x.len() / inputs.max(1);
        let dz = MatRef::from_row_major_slice(grad_z, rows, outputs);
        product(
            MatMut::from_row_major_slice_mut(grads.weight, outputs, inputs),
            Accum::Replace,
            dz.transpose(),
            MatRef::from_row_major_slice(x, rows, inputs),
        );
        column_sums(dz, &ones[..rows], grads.bias);
        product(
            MatMut::from_row_major_slice_mut(grad_x, rows, inputs),
            Accum::Replace,
            dz,
            self.weight(),
        );
    }
}

/// A hidden layer's parameters: the Linear, the LayerNorm's gain g and shift s (out).
#[derive(Clone, Copy)]
pub struct Dense<'a> {
    pub linear: Linear<'a>,
    pub gain: &'a [f32],
    pub shift: &'a [f32],
}

/// Their gradients.
pub struct DenseGradients<'a> {
    pub linear: LinearGradients<'a>,
    pub gain: &'a mut [f32],
    pub shift: &'a mut [f32],
}

impl Dense<'_> {
    /// `activated` (N, out) = ReLU(x Wᵀ + b) and `y` (N, out) = LN(activated) ⊙ g + s for `x`
    /// (N, in).
    pub fn forward(&self, x: &[f32], eps: f32, activated: &mut [f32], y: &mut [f32]) {
        self.linear.project(x, activated);
        let (bias, gain, shift) = (self.linear.bias, self.gain, self.shift);
        let outputs = bias.len();
        vectorized(
            #[inline(always)]
            || {
                for (a, out) in activated
                    .chunks_exact_mut(outputs)
                    .zip(y.chunks_exact_mut(outputs))
                {
                    for (a, &b) in a.iter_mut().zip(bias) {
                        *a = (*a + b).max(0.0);
                    }
                    normalize_row(a, gain, shift, eps, out);
                }
            },
        );
    }

    /// From ∂L/∂y (N, out), the forward's `activated` and its input `x`: every parameter's
    /// gradient into `grads`, ∂L/∂x into `grad_x` (N, in); `grad_z` (N, out) is working space.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        x: &[f32],
        activated: &[f32],
        grad_y: &[f32],
        eps: f32,
        ones: &[f32],
        grad_z: &mut [f32],
        grads: DenseGradients<'_>,
        grad_x: &mut [f32],
    ) {
        let outputs = self.gain.len();
        let mut scratch = BackwardScratch::new(outputs);
        let gain = self.gain;
        // ∂L/∂z, row by row: the LayerNorm's backward on a, then the ReLU's mask.
        vectorized(
            #[inline(always)]
            || {
                let rows = activated
                    .chunks_exact(outputs)
                    .zip(grad_y.chunks_exact(outputs));
                for ((a, dy), dz) in rows.zip(grad_z.chunks_exact_mut(outputs)) {
                    scratch.row(a, dy, gain, eps, dz);
                    for (dz, &a) in dz.iter_mut().zip(a) {
                        *dz = if a > 0.0 { *dz } else { 0.0 };
                    }
                }
            },
        );
        scratch.finish_into(grads.gain, grads.shift);
        self.linear.backward(x, grad_z, ones, grads.linear, grad_x);
    }
}
