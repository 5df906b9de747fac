//! One hidden layer of the networks, Linear → ReLU → LayerNorm, as one op with its own backward.
//!
//! Forward: z = x Wᵀ + b, a = max(z, 0), y = LN(a) ⊙ g + s (`layer_norm` has the LayerNorm's
//! formulas). Backward, from ∂L/∂y: ∂L/∂a, ∂L/∂g and ∂L/∂s as the LayerNorm's backward; then
//! ∂L/∂z = ∂L/∂a ⊙ [a > 0]; ∂L/∂W = (∂L/∂z)ᵀ x, ∂L/∂b = Σ_rows ∂L/∂z, ∂L/∂x = (∂L/∂z) W.
//!
//! Composed of candle's ops the layer is five graph nodes (the product, the bias, the sum,
//! ReLU, LayerNorm), each with a full-size output and, backward, a zeroed gradient buffer and
//! an addition; here it is one, which keeps a and nothing else. The products are faer's.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use faer::{Accum, MatMut, MatRef};
use std::sync::Mutex;

use super::cpu_storage::elements;
use super::layer_norm::{BackwardScratch, normalize_row};
use super::matrix::{product, strided, strided_mut};
use super::vector_math::vectorized;

/// The op's name in errors.
const OP: &str = "dense layer";

/// LN(ReLU(x Wᵀ + b)) with gain `gain` and shift `shift`, for `x` (N, in), `weight` (out, in),
/// `bias`, `gain` and `shift` (out).
pub fn dense_relu_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    gain: &Tensor,
    shift: &Tensor,
    eps: f32,
) -> candle_core::Result<Tensor> {
    let (_, inputs) = x.dims2()?;
    let (outputs, weight_inputs) = weight.dims2()?;
    if weight_inputs != inputs || outputs == 0 {
        candle_core::bail!(
            "{OP}: weight {:?} for inputs of width {inputs}: need [out, {inputs}]",
            weight.dims()
        );
    }
    for (t, what) in [(bias, "bias"), (gain, "gain"), (shift, "shift")] {
        if t.dims() != [outputs] {
            candle_core::bail!("{OP}: {what} {:?} for {outputs} outputs", t.dims());
        }
    }
    // [W b] (out, in + 1) and [g; s] (2, out): three inputs, as candle's custom ops take.
    let weight_and_bias = Tensor::cat(&[weight, &bias.unsqueeze(1)?], 1)?;
    let gain_and_shift = Tensor::stack(&[gain, shift], 0)?;
    x.contiguous()?.apply_op3(
        &weight_and_bias,
        &gain_and_shift,
        Forward {
            eps,
            kept: Mutex::new(None),
        },
    )
}

struct Forward {
    eps: f32,
    /// a = ReLU(z) (N, out), kept for the backward.
    kept: Mutex<Option<Vec<f32>>>,
}

/// The backward as an op without a backward of its own.
struct Backward<'a> {
    eps: f32,
    activated: &'a [f32],
    gain: Vec<f32>,
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "{OP}: a thread panicked while holding the kept activations"
    ))
}

/// (N, out) = x · Wᵀ for row-major x (N, in) and [W b] (out, in + 1).
fn linear(x: &[f32], weight_and_bias: &[f32], rows: usize, inputs: usize, out: &mut [f32]) {
    let outputs = out.len() / rows.max(1);
    let w = strided(weight_and_bias, outputs, inputs, inputs + 1);
    product(
        MatMut::from_row_major_slice_mut(out, rows, outputs),
        Accum::Replace,
        MatRef::from_row_major_slice(x, rows, inputs),
        w.transpose(),
    );
}

impl CustomOp3 for Forward {
    fn name(&self) -> &'static str {
        "relform-dense-relu-norm"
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
        let (x, wb, gs) = (
            elements(s1, l1, OP, "input")?,
            elements(s2, l2, OP, "weight")?,
            elements(s3, l3, OP, "gain")?,
        );
        let (rows, inputs) = l1.shape().dims2()?;
        let outputs = gs.len() / 2;
        let (gain, shift) = gs.split_at(outputs);
        let mut activated = vec![0f32; rows * outputs];
        linear(x, wb, rows, inputs, &mut activated);
        let bias: Vec<f32> = (0..outputs)
            .map(|k| wb[k * (inputs + 1) + inputs])
            .collect();
        let mut y = vec![0f32; rows * outputs];
        vectorized(
            #[inline(always)]
            || {
                for (a, out) in activated
                    .chunks_exact_mut(outputs)
                    .zip(y.chunks_exact_mut(outputs))
                {
                    for (a, &b) in a.iter_mut().zip(&bias) {
                        *a = (*a + b).max(0.0);
                    }
                    normalize_row(a, gain, shift, self.eps, out);
                }
            },
        );
        *self.kept.lock().map_err(|_| poisoned())? = Some(activated);
        Ok((CpuStorage::F32(y), Shape::from((rows, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight_and_bias: &Tensor,
        gain_and_shift: &Tensor,
        _y: &Tensor,
        grad_y: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let guard = self.kept.lock().map_err(|_| poisoned())?;
        let Some(activated) = guard.as_ref() else {
            candle_core::bail!("{OP}: backward without the forward's activations");
        };
        let (rows, inputs) = x.dims2()?;
        let outputs = gain_and_shift.dim(1)?;
        let backward = Backward {
            eps: self.eps,
            activated,
            gain: gain_and_shift.get(0)?.to_vec1()?,
        };
        let packed = grad_y
            .contiguous()?
            .apply_op3_no_bwd(x, weight_and_bias, &backward)?;
        let sizes = [rows * inputs, outputs * (inputs + 1), 2 * outputs];
        let grad_x = packed.narrow(0, 0, sizes[0])?.reshape((rows, inputs))?;
        let grad_wb = packed
            .narrow(0, sizes[0], sizes[1])?
            .reshape((outputs, inputs + 1))?;
        let grad_gs = packed
            .narrow(0, sizes[0] + sizes[1], sizes[2])?
            .reshape((2, outputs))?;
        Ok((Some(grad_x), Some(grad_wb), Some(grad_gs)))
    }
}

impl CustomOp3 for Backward<'_> {
    fn name(&self) -> &'static str {
        "relform-dense-relu-norm-backward"
    }

    /// Packs, flat: ∂L/∂x (N · in), ∂L/∂[W b] (out · (in + 1)), ∂L/∂[g; s] (2 · out).
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (dy, x, wb) = (
            elements(s1, l1, OP, "gradient")?,
            elements(s2, l2, OP, "input")?,
            elements(s3, l3, OP, "weight")?,
        );
        let outputs = self.gain.len();
        let (rows, inputs) = l2.shape().dims2()?;
        let width = inputs + 1;
        let (x_len, wb_len) = (rows * inputs, outputs * width);
        let mut packed = vec![0f32; x_len + wb_len + 2 * outputs];
        let (grad_x, rest) = packed.split_at_mut(x_len);
        let (grad_wb, grad_gs) = rest.split_at_mut(wb_len);
        // ∂L/∂z, row by row: the LayerNorm's backward on a, then the ReLU's mask.
        let mut grad_z = vec![0f32; rows * outputs];
        let mut scratch = BackwardScratch::new(outputs);
        vectorized(
            #[inline(always)]
            || {
                let rows = self
                    .activated
                    .chunks_exact(outputs)
                    .zip(dy.chunks_exact(outputs));
                for ((a, dy), dz) in rows.zip(grad_z.chunks_exact_mut(outputs)) {
                    scratch.row(a, dy, &self.gain, self.eps, dz);
                    for (dz, &a) in dz.iter_mut().zip(a) {
                        *dz = if a > 0.0 { *dz } else { 0.0 };
                    }
                }
            },
        );
        let (grad_gain, grad_shift) = scratch.finish();
        for k in 0..outputs {
            grad_gs[k] = grad_gain[k] as f32;
            grad_gs[outputs + k] = grad_shift[k] as f32;
        }
        let dz = MatRef::from_row_major_slice(&grad_z, rows, outputs);
        // ∂L/∂b = (∂L/∂z)ᵀ 1, into the last column of [W b].
        let ones = vec![1f32; rows];
        product(
            strided_mut(&mut grad_wb[inputs..], outputs, 1, width),
            Accum::Replace,
            dz.transpose(),
            MatRef::from_column_major_slice(&ones, rows, 1),
        );
        // ∂L/∂W = (∂L/∂z)ᵀ x, into the first `inputs` columns of [W b].
        product(
            strided_mut(grad_wb, outputs, inputs, width),
            Accum::Replace,
            dz.transpose(),
            MatRef::from_row_major_slice(x, rows, inputs),
        );
        // ∂L/∂x = (∂L/∂z) W.
        product(
            MatMut::from_row_major_slice_mut(grad_x, rows, inputs),
            Accum::Replace,
            dz,
            strided(wb, outputs, inputs, width),
        );
        let len = packed.len();
        Ok((CpuStorage::F32(packed), Shape::from(len)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::op_checks::{
        Gaussian, assert_close, assert_finite_differences, assert_same_gradients,
    };
    use candle_core::{DType, Device, Var};

    struct Case {
        x: Var,
        weight: Var,
        bias: Var,
        gain: Var,
        shift: Var,
        loss_weights: Tensor,
    }

    fn case(rows: usize, inputs: usize, outputs: usize, seed: u64) -> Case {
        let mut g = Gaussian::new(seed);
        Case {
            x: g.var(&[rows, inputs], 0.0, 1.0),
            weight: g.var(&[outputs, inputs], 0.0, 0.8),
            // Biases around zero, so ReLU cuts a good share of the units.
            bias: g.var(&[outputs], 0.0, 0.5),
            gain: g.var(&[outputs], 1.0, 0.3),
            shift: g.var(&[outputs], 0.0, 0.3),
            loss_weights: g.tensor(&[rows, outputs], 0.0, 1.0),
        }
    }

    impl Case {
        fn fused(&self) -> Tensor {
            dense_relu_norm(
                &self.x,
                &self.weight,
                &self.bias,
                &self.gain,
                &self.shift,
                1e-5,
            )
            .unwrap()
        }

        /// The same layer from candle's ops: the reference.
        fn composed(&self) -> Tensor {
            let z = self
                .x
                .matmul(&self.weight.t().unwrap())
                .unwrap()
                .broadcast_add(&self.bias)
                .unwrap();
            candle_nn::ops::layer_norm_slow(&z.relu().unwrap(), &self.gain, &self.shift, 1e-5)
                .unwrap()
        }

        fn loss(&self, y: &Tensor) -> Tensor {
            (y * &self.loss_weights).unwrap().sum_all().unwrap()
        }

        fn vars(&self) -> [(&Var, &'static str); 5] {
            [
                (&self.x, "∂x"),
                (&self.weight, "∂W"),
                (&self.bias, "∂b"),
                (&self.gain, "∂g"),
                (&self.shift, "∂s"),
            ]
        }
    }

    #[test]
    fn matches_the_composed_layer_forward_and_every_gradient() {
        // One row, odd widths, and more rows than a gradient block.
        for (rows, inputs, outputs, seed) in [(1, 3, 5, 1), (7, 18, 9, 2), (150, 13, 64, 3)] {
            let c = case(rows, inputs, outputs, seed);
            let (fused, reference) = (c.fused(), c.composed());
            let shape = format!("{rows} × {inputs} → {outputs}");
            assert_close(&fused, &reference, 1e-4, &format!("y ({shape})"));
            assert_same_gradients(
                &c.loss(&fused),
                &c.loss(&reference),
                &c.vars(),
                1e-3,
                &shape,
            );
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let c = case(6, 5, 7, 4);
        assert_finite_differences(|| c.loss(&c.fused()), &c.vars(), 6, 3e-2);
    }

    #[test]
    fn mismatched_parameters_are_named_errors() {
        let c = case(4, 3, 5, 5);
        let dev = &Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, dev).unwrap();
        let e = dense_relu_norm(&c.x, &zeros(&[5, 4]), &c.bias, &c.gain, &c.shift, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("weight [5, 4] for inputs of width 3"), "{e}");
        let e = dense_relu_norm(&c.x, &c.weight, &c.bias, &zeros(&[4]), &c.shift, 1e-5)
            .unwrap_err()
            .to_string();
        assert!(e.contains("gain [4] for 5 outputs"), "{e}");
    }
}
