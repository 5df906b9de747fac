//! LayerNorm over the last dimension (Ba et al. 2016) as one fused op with its own backward.
//!
//! y = (x − μ) / √(σ² + ε) ⊙ g + b, with μ and σ² the mean and (population) variance of each
//! row. candle-nn's fused LayerNorm has no backward, and the one composed of tensor ops
//! (`layer_norm_slow`) costs about ten full passes over the tensor forward and twenty backward,
//! plus reductions over the batch for g and b that candle does on a strided, scalar path. Here
//! each direction is one pass per row. With x̂ = (x − μ)·r, r = 1/√(σ² + ε) and u = ∂L/∂y ⊙ g:
//! ∂L/∂x = r · (u − mean(u) − x̂ · mean(u ⊙ x̂)), ∂L/∂g = Σ_rows ∂L/∂y ⊙ x̂, ∂L/∂b = Σ_rows ∂L/∂y.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};

use super::cpu_storage::elements;
use super::vector_math::{dot, squared_deviation, sum, vectorized};

/// The op's name in errors.
const OP: &str = "layer norm";

/// Rows whose gain and bias gradients are summed in f32 before joining the f64 total.
const GRADIENT_BLOCK_ROWS: usize = 64;

/// LayerNorm of `x` (…, D) with gain and bias (D).
pub fn layer_norm(
    x: &Tensor,
    gain: &Tensor,
    bias: &Tensor,
    eps: f32,
) -> candle_core::Result<Tensor> {
    x.contiguous()?
        .apply_op3(&gain.contiguous()?, &bias.contiguous()?, Forward { eps })
}

struct Forward {
    eps: f32,
}

struct Backward {
    eps: f32,
}

/// Mean and reciprocal standard deviation of a row.
#[inline(always)]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = sum(row) / n;
    let var = squared_deviation(row, mean) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// One row of the forward: `out` = (x − μ) r ⊙ g + b.
#[inline(always)]
pub(crate) fn normalize_row(x: &[f32], g: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let (mean, r) = moments(x, eps);
    for (((out, &x), &g), &b) in out.iter_mut().zip(x).zip(g).zip(b) {
        *out = (x - mean) * r * g + b;
    }
}

/// The width D of the last dimension, checked against the gain's and bias's.
fn width(x: &Layout, others: &[(&Layout, &str)]) -> candle_core::Result<usize> {
    let d = *x.dims().last().unwrap_or(&0);
    for &(layout, what) in others {
        if layout.shape().elem_count() != d {
            candle_core::bail!(
                "layer norm: {what} has {} elements, rows have {d}",
                layout.shape().elem_count()
            );
        }
    }
    if d == 0 {
        candle_core::bail!("layer norm of an empty last dimension");
    }
    Ok(d)
}

impl CustomOp3 for Forward {
    fn name(&self) -> &'static str {
        "relform-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = width(l1, &[(l2, "gain"), (l3, "bias")])?;
        let (x, g, b) = (
            elements(s1, l1, OP, "input")?,
            elements(s2, l2, OP, "gain")?,
            elements(s3, l3, OP, "bias")?,
        );
        let mut y = vec![0f32; x.len()];
        vectorized(
            #[inline(always)]
            || {
                for (row, out) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
                    normalize_row(row, g, b, self.eps, out);
                }
            },
        );
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gain: &Tensor,
        _bias: &Tensor,
        _y: &Tensor,
        grad_y: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = gain.elem_count();
        let rows = x.elem_count() / d;
        // One pass computes all three: rows of ∂L/∂x, then ∂L/∂g, then ∂L/∂b.
        let packed =
            x.apply_op3_no_bwd(gain, &grad_y.contiguous()?, &Backward { eps: self.eps })?;
        let grad_x = packed.narrow(0, 0, rows)?.reshape(x.shape())?;
        let grad_gain = packed.narrow(0, rows, 1)?.reshape(gain.shape())?;
        let grad_bias = packed.narrow(0, rows + 1, 1)?.reshape(gain.shape())?;
        Ok((Some(grad_x), Some(grad_gain), Some(grad_bias)))
    }
}

/// The backward's per-row buffers. ∂L/∂g and ∂L/∂b sum over all rows: in f32 over blocks of
/// rows (so the loop vectorizes), the blocks' sums in f64 (so thousands of rows lose no
/// precision).
pub(crate) struct BackwardScratch {
    normalized: Vec<f32>,
    u: Vec<f32>,
    block_gain: Vec<f32>,
    block_bias: Vec<f32>,
    grad_gain: Vec<f64>,
    grad_bias: Vec<f64>,
    rows_in_block: usize,
}

impl BackwardScratch {
    pub(crate) fn new(d: usize) -> Self {
        BackwardScratch {
            normalized: vec![0.0; d],
            u: vec![0.0; d],
            block_gain: vec![0.0; d],
            block_bias: vec![0.0; d],
            grad_gain: vec![0.0; d],
            grad_bias: vec![0.0; d],
            rows_in_block: 0,
        }
    }

    /// One row: ∂L/∂x into `dx`, its terms of ∂L/∂g and ∂L/∂b into the block sums. Every slice
    /// is cut to the width first, so the loops run without bounds checks and vectorize.
    #[inline(always)]
    pub(crate) fn row(&mut self, x: &[f32], dy: &[f32], g: &[f32], eps: f32, dx: &mut [f32]) {
        let d = self.u.len();
        let (x, dy, g, dx) = (&x[..d], &dy[..d], &g[..d], &mut dx[..d]);
        let (normalized, u) = (&mut self.normalized[..d], &mut self.u[..d]);
        let (block_gain, block_bias) = (&mut self.block_gain[..d], &mut self.block_bias[..d]);
        let (mean, r) = moments(x, eps);
        for k in 0..d {
            normalized[k] = (x[k] - mean) * r;
            u[k] = dy[k] * g[k];
            block_gain[k] += dy[k] * normalized[k];
            block_bias[k] += dy[k];
        }
        let mean_u = sum(u) / d as f32;
        let mean_ux = dot(u, normalized) / d as f32;
        for k in 0..d {
            dx[k] = r * (u[k] - mean_u - normalized[k] * mean_ux);
        }
        self.rows_in_block += 1;
        if self.rows_in_block == GRADIENT_BLOCK_ROWS {
            self.flush();
        }
    }

    /// ∂L/∂g and ∂L/∂b over all rows seen.
    pub(crate) fn finish(mut self) -> (Vec<f64>, Vec<f64>) {
        self.flush();
        (self.grad_gain, self.grad_bias)
    }

    /// Adds the block sums to the totals and starts a new block.
    fn flush(&mut self) {
        self.rows_in_block = 0;
        for (blocks, totals) in [
            (&mut self.block_gain, &mut self.grad_gain),
            (&mut self.block_bias, &mut self.grad_bias),
        ] {
            for (b, t) in blocks.iter_mut().zip(totals.iter_mut()) {
                *t += *b as f64;
                *b = 0.0;
            }
        }
    }
}

impl CustomOp3 for Backward {
    fn name(&self) -> &'static str {
        "relform-layer-norm-backward"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let d = width(l1, &[(l2, "gain")])?;
        let (x, g, dy) = (
            elements(s1, l1, OP, "input")?,
            elements(s2, l2, OP, "gain")?,
            elements(s3, l3, OP, "gradient")?,
        );
        if dy.len() != x.len() {
            candle_core::bail!(
                "layer norm backward: gradient of {} elements for {}",
                dy.len(),
                x.len()
            );
        }
        let rows = x.len() / d;
        let mut out = vec![0f32; (rows + 2) * d];
        let (grad_x, sums) = out.split_at_mut(rows * d);
        let mut scratch = BackwardScratch::new(d);
        vectorized(
            #[inline(always)]
            || {
                let rows = x.chunks_exact(d).zip(dy.chunks_exact(d));
                for ((row, dy_row), dx) in rows.zip(grad_x.chunks_exact_mut(d)) {
                    scratch.row(row, dy_row, g, self.eps, dx);
                }
            },
        );
        let (grad_gain, grad_bias) = scratch.finish();
        for k in 0..d {
            sums[k] = grad_gain[k] as f32;
            sums[d + k] = grad_bias[k] as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from_dims(&[rows + 2, d])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::op_checks::{Gaussian, assert_close, assert_same_gradients};
    use candle_core::{DType, Device};

    #[test]
    fn matches_the_composed_layer_norm_forward_and_backward() {
        let mut gaussian = Gaussian::new(1);
        let x = gaussian.var(&[150, 19], 2.0, 3.0);
        let g = gaussian.var(&[19], 1.0, 0.5);
        let b = gaussian.var(&[19], 0.0, 0.5);
        let weights = gaussian.tensor(&[150, 19], 0.0, 1.0);
        let fused = layer_norm(x.as_tensor(), g.as_tensor(), b.as_tensor(), 1e-5).unwrap();
        let reference =
            candle_nn::ops::layer_norm_slow(x.as_tensor(), g.as_tensor(), b.as_tensor(), 1e-5)
                .unwrap();
        assert_close(&fused, &reference, 1e-5, "y");
        let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let vars = [(&x, "∂x"), (&g, "∂g"), (&b, "∂b")];
        assert_same_gradients(&loss(&fused), &loss(&reference), &vars, 1e-4, "150 × 19");
    }

    #[test]
    fn a_mismatched_gain_is_an_error_not_a_panic() {
        let dev = &Device::Cpu;
        let x = Tensor::ones((2, 4), DType::F32, dev).unwrap();
        let g = Tensor::ones(3, DType::F32, dev).unwrap();
        let err = layer_norm(&x, &g, &g, 1e-5).unwrap_err().to_string();
        assert!(err.contains("gain has 3 elements"), "{err}");
    }
}
