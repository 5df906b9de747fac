//! LayerNorm over the last dimension (Ba et al. 2016), forward and backward over row-major
//! buffers (parts of the network op, `network.rs`).
//!
//! y = (x − μ) / √(σ² + ε) ⊙ g + b, with μ and σ² the mean and (population) variance of each
//! row. candle-nn's fused LayerNorm has no backward, and the one composed of tensor ops
//! (`layer_norm_slow`) costs about ten full passes over the tensor forward and twenty backward,
//! plus reductions over the batch for g and b that candle does on a strided, scalar path. Here
//! each direction is one pass per row. With x̂ = (x − μ)·r, r = 1/√(σ² + ε) and u = ∂L/∂y ⊙ g:
//! ∂L/∂x = r · (u − mean(u) − x̂ · mean(u ⊙ x̂)), ∂L/∂g = Σ_rows ∂L/∂y ⊙ x̂, ∂L/∂b = Σ_rows ∂L/∂y.

use super::vector_math::{dot, squared_deviation, sum, vectorized};

/// Rows whose gain and bias gradients are summed in f32 before joining the f64 total.
const GRADIENT_BLOCK_ROWS: usize = 64;

/// `out` = LN(x) ⊙ g + b for every row of `x` (rows of the gain's width).
pub fn forward(x: &[f32], g: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let d = g.len();
    vectorized(
        #[inline(always)]
        || {
            for (row, out) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
                normalize_row(row, g, b, eps, out);
            }
        },
    );
}

/// From ∂L/∂y of every row of `x`: ∂L/∂x into `grad_x`, ∂L/∂g and ∂L/∂b (summed over the rows)
/// into `grad_gain` and `grad_bias`.
pub fn backward(
    x: &[f32],
    grad_y: &[f32],
    g: &[f32],
    eps: f32,
    grad_x: &mut [f32],
    grad_gain: &mut [f32],
    grad_bias: &mut [f32],
) {
    let d = g.len();
    let mut scratch = BackwardScratch::new(d);
    vectorized(
        #[inline(always)]
        || {
            let rows = x.chunks_exact(d).zip(grad_y.chunks_exact(d));
            for ((row, dy), dx) in rows.zip(grad_x.chunks_exact_mut(d)) {
                scratch.row(row, dy, g, eps, dx);
            }
        },
    );
    scratch.finish_into(grad_gain, grad_bias);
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
pub fn normalize_row(x: &[f32], g: &[f32], b: &[f32], eps: f32, out: &mut [f32]) {
    let (mean, r) = moments(x, eps);
    for (((out, &x), &g), &b) in out.iter_mut().zip(x).zip(g).zip(b) {
        *out = (x - mean) * r * g + b;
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
    pub(crate) fn finish_into(mut self, grad_gain: &mut [f32], grad_bias: &mut [f32]) {
        self.flush();
        for (out, &total) in grad_gain.iter_mut().zip(&self.grad_gain) {
            *out = total as f32;
        }
        for (out, &total) in grad_bias.iter_mut().zip(&self.grad_bias) {
            *out = total as f32;
        }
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
