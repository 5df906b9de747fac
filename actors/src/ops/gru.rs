//! The GRU over a whole chunk of T steps as one op with its own backward: backpropagation
//! through time in one pass.
//!
//! With the input projections g = x Wᵀ + b (all steps at once, one matrix product), the
//! recurrent weight U (3H × H) and bias c (3H), the episode masks m and, for every step t, the
//! masked previous state p = m_t ⊙ h_{t−1} (h_{−1} = h0):
//!
//! r = σ(g_r + U_r p + c_r), z = σ(g_z + U_z p + c_z), q = U_n p + c_n,
//! n = tanh(g_n + r ⊙ q), h_t = (1 − z) ⊙ n + z ⊙ p.
//!
//! Backward, from t = T − 1 down, with δ = ∂L/∂h_t (the output's gradient plus what step t + 1
//! sent back):
//!
//! a_n = δ ⊙ (1 − z) ⊙ (1 − n²), a_z = δ ⊙ (p − n) ⊙ z(1 − z), a_r = a_n ⊙ q ⊙ r(1 − r);
//! ∂L/∂g_t = [a_r, a_z, a_n]; the recurrent pre-activations get e_t = [a_r, a_z, a_n ⊙ r];
//! ∂L/∂p = δ ⊙ z + e_t U, sent to step t − 1 as m_t ⊙ ∂L/∂p (or to h0 at t = 0);
//! ∂L/∂[U c] = Σ_t e_tᵀ [p_t 1], and with G = ∂L/∂g over all steps, ∂L/∂W = Gᵀ x,
//! ∂L/∂b = Gᵀ 1 and ∂L/∂x = G W: one matrix product each, after the loop.
//!
//! candle composes one step of this from about fifteen tensor ops forward and thirty backward,
//! each a pass over the batch into a freshly allocated buffer, and keeps the whole graph. Here
//! the forward keeps p, r, z, n and q (five floats per state element and step), and each
//! direction is one matrix product and one element-wise pass per step. The products are faer's.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use faer::{Accum, MatMut, MatRef};
use std::sync::Mutex;

use super::cpu_storage::elements;
use super::matrix::{product, strided, strided_mut};
use super::vector_math::{sigmoid, tanh, vectorized};

/// The op's name in errors.
const OP: &str = "gru";

/// All T states (T·B, H), time-major (row t·B + b is step t of sequence b), of the GRU run from
/// `h0` (B, H) over the inputs `x` (T·B, I) with the input weight (3H, I) and bias (3H), the
/// recurrent weight (3H, H) and bias (3H) — gates in the order r, z, n — and `masks` (T·B, 1),
/// 0 where an episode starts.
pub fn gru_sequence(
    x: &Tensor,
    h0: &Tensor,
    (input_weight, input_bias): (&Tensor, &Tensor),
    (weight, bias): (&Tensor, &Tensor),
    masks: &Tensor,
) -> candle_core::Result<Tensor> {
    let (batch, hidden) = h0.dims2()?;
    let (rows, inputs) = x.dims2()?;
    if hidden == 0 || batch == 0 || rows % batch != 0 {
        candle_core::bail!(
            "{OP}: inputs of shape ({rows}, {inputs}) for {batch} sequences of width {hidden}: need T·{batch} rows"
        );
    }
    for (t, name, width) in [
        (input_weight, "input weight", inputs),
        (weight, "recurrent weight", hidden),
    ] {
        if t.dims() != [3 * hidden, width] {
            candle_core::bail!(
                "{OP}: {name} {:?} for inputs of width {width} and states of width {hidden}: need [{}, {width}]",
                t.dims(),
                3 * hidden
            );
        }
    }
    for (t, name) in [(input_bias, "input bias"), (bias, "recurrent bias")] {
        if t.dims() != [3 * hidden] {
            candle_core::bail!("{OP}: {name} {:?}: need [{}]", t.dims(), 3 * hidden);
        }
    }
    let masks = masks.flatten_all()?.to_vec1::<f32>()?;
    if masks.len() != rows {
        candle_core::bail!("{OP}: {} masks for {rows} rows", masks.len());
    }
    // [W b U c] (3H, I + 1 + H + 1): every parameter in one input, as candle's custom ops take
    // three, and each bias beside its weight so one product applies both.
    let column = |b: &Tensor| b.unsqueeze(1);
    let parameters = Tensor::cat(
        &[input_weight, &column(input_bias)?, weight, &column(bias)?],
        1,
    )?;
    let op = Sequence {
        batch,
        hidden,
        inputs,
        masks,
        kept: Mutex::new(None),
        keep: [x, h0, input_weight, input_bias, weight, bias]
            .iter()
            .any(|t| t.track_op()),
    };
    x.contiguous()?
        .apply_op3(&h0.contiguous()?, &parameters, op)
}

/// Views of [W b U c] (3H × (I + 1 + H + 1), row-major).
struct Parameters<'a> {
    all: &'a [f32],
    inputs: usize,
    hidden: usize,
}

impl<'a> Parameters<'a> {
    fn width(&self) -> usize {
        self.inputs + self.hidden + 2
    }

    /// W (3H, I).
    fn input_weight(&self) -> MatRef<'a, f32> {
        strided(self.all, 3 * self.hidden, self.inputs, self.width())
    }

    /// b (3H).
    fn input_bias(&self, gate: usize) -> f32 {
        self.all[gate * self.width() + self.inputs]
    }

    /// [U c] (3H, H + 1).
    fn recurrent(&self) -> MatRef<'a, f32> {
        strided(
            &self.all[self.inputs + 1..],
            3 * self.hidden,
            self.hidden + 1,
            self.width(),
        )
    }

    /// U (3H, H).
    fn recurrent_weight(&self) -> MatRef<'a, f32> {
        self.recurrent().subcols(0, self.hidden)
    }
}

/// The forward op. It keeps the activations its backward needs when an input takes part in a
/// gradient computation.
struct Sequence {
    batch: usize,
    hidden: usize,
    inputs: usize,
    masks: Vec<f32>,
    keep: bool,
    kept: Mutex<Option<Activations>>,
}

/// Per step and sequence, time-major like the output: p with a trailing 1 (T·B, H + 1), and
/// the gate values r, z, n, q side by side (T·B, 4H). (The input projections are not kept:
/// the backward does not need them.)
struct Activations {
    previous: Vec<f32>,
    gates: Vec<f32>,
}

/// The backward's sequential part, as an op without a backward of its own.
struct Backward<'a> {
    forward: &'a Sequence,
    activations: &'a Activations,
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg("gru: a thread panicked while holding the kept activations".into())
}

impl Sequence {
    fn steps(&self) -> usize {
        self.masks.len() / self.batch
    }

    /// Runs the recurrence: the states (T·B, H), and the activations into `kept` if given.
    fn run(
        &self,
        x: &[f32],
        h0: &[f32],
        parameters: &Parameters<'_>,
        mut kept: Option<&mut Activations>,
    ) -> Vec<f32> {
        let (b, h) = (self.batch, self.hidden);
        let (rows, width) = (self.masks.len(), h + 1);
        // g = x Wᵀ + b for all steps at once: each row starts as b, the product is added.
        let bias: Vec<f32> = (0..3 * h).map(|k| parameters.input_bias(k)).collect();
        let mut gx = bias.repeat(rows);
        product(
            MatMut::from_row_major_slice_mut(&mut gx, rows, 3 * h),
            Accum::Add,
            MatRef::from_row_major_slice(x, rows, self.inputs),
            parameters.input_weight().transpose(),
        );
        let mut states = vec![0f32; rows * h];
        let mut previous = vec![0f32; b * width];
        let mut recurrent = vec![0f32; b * 3 * h];
        // The gate values of one row when they are not kept.
        let mut scratch = vec![0f32; 4 * h];
        let wb = parameters.recurrent().transpose();
        vectorized(
            #[inline(always)]
            || {
                for t in 0..self.steps() {
                    let step = t * b..(t + 1) * b;
                    for (i, row) in step.clone().enumerate() {
                        let before = if t == 0 {
                            &h0[i * h..(i + 1) * h]
                        } else {
                            &states[(row - b) * h..(row - b + 1) * h]
                        };
                        let p = &mut previous[i * width..(i + 1) * width];
                        let m = self.masks[row];
                        for (p, &x) in p.iter_mut().zip(before) {
                            *p = x * m;
                        }
                        p[h] = 1.0;
                    }
                    product(
                        MatMut::from_row_major_slice_mut(&mut recurrent, b, 3 * h),
                        Accum::Replace,
                        MatRef::from_row_major_slice(&previous, b, width),
                        wb,
                    );
                    for (i, row) in step.clone().enumerate() {
                        let gates = match kept.as_deref_mut() {
                            Some(a) => &mut a.gates[row * 4 * h..(row + 1) * 4 * h],
                            None => &mut scratch,
                        };
                        gates_forward(
                            &gx[row * 3 * h..(row + 1) * 3 * h],
                            &recurrent[i * 3 * h..(i + 1) * 3 * h],
                            &previous[i * width..i * width + h],
                            gates,
                            &mut states[row * h..(row + 1) * h],
                        );
                    }
                    if let Some(a) = kept.as_deref_mut() {
                        a.previous[step.start * width..step.end * width].copy_from_slice(&previous);
                    }
                }
            },
        );
        states
    }

    fn parameters<'a>(&self, all: &'a [f32]) -> Parameters<'a> {
        Parameters {
            all,
            inputs: self.inputs,
            hidden: self.hidden,
        }
    }

    fn zero_activations(&self) -> Activations {
        let (rows, h) = (self.masks.len(), self.hidden);
        Activations {
            previous: vec![0f32; rows * (h + 1)],
            gates: vec![0f32; rows * 4 * h],
        }
    }
}

/// One row of one step: from the input projections `g` (3H), the recurrent products `u` (3H)
/// and the masked previous state `p` (H), the gate values [r z n q] (4H) and the state (H).
#[inline(always)]
fn gates_forward(g: &[f32], u: &[f32], p: &[f32], gates: &mut [f32], state: &mut [f32]) {
    let h = state.len();
    let (g_r, g_z, g_n) = (&g[..h], &g[h..2 * h], &g[2 * h..3 * h]);
    let (u_r, u_z, u_n) = (&u[..h], &u[h..2 * h], &u[2 * h..3 * h]);
    let p = &p[..h];
    let (r, rest) = gates[..4 * h].split_at_mut(h);
    let (z, rest) = rest.split_at_mut(h);
    let (n, q) = rest.split_at_mut(h);
    for k in 0..h {
        r[k] = sigmoid(g_r[k] + u_r[k]);
        z[k] = sigmoid(g_z[k] + u_z[k]);
        q[k] = u_n[k];
        n[k] = tanh(g_n[k] + r[k] * u_n[k]);
        state[k] = n[k] + z[k] * (p[k] - n[k]);
    }
}

/// One row of one step of the backward (module docs): from ∂L/∂h_t (`delta`, H), p (H) and the
/// gate values (4H), ∂L/∂g (3H), e (3H) and the direct part δ ⊙ z of ∂L/∂p (H).
#[inline(always)]
fn gates_backward(
    delta: &[f32],
    p: &[f32],
    gates: &[f32],
    grad_gx: &mut [f32],
    grad_recurrent: &mut [f32],
    grad_previous: &mut [f32],
) {
    let h = delta.len();
    let p = &p[..h];
    let (r, z, n, q) = (
        &gates[..h],
        &gates[h..2 * h],
        &gates[2 * h..3 * h],
        &gates[3 * h..4 * h],
    );
    let (gx_r, rest) = grad_gx[..3 * h].split_at_mut(h);
    let (gx_z, gx_n) = rest.split_at_mut(h);
    let (e_r, rest) = grad_recurrent[..3 * h].split_at_mut(h);
    let (e_z, e_n) = rest.split_at_mut(h);
    let grad_previous = &mut grad_previous[..h];
    for k in 0..h {
        let a_n = delta[k] * (1.0 - z[k]) * (1.0 - n[k] * n[k]);
        let a_z = delta[k] * (p[k] - n[k]) * z[k] * (1.0 - z[k]);
        let a_r = a_n * q[k] * r[k] * (1.0 - r[k]);
        gx_r[k] = a_r;
        gx_z[k] = a_z;
        gx_n[k] = a_n;
        e_r[k] = a_r;
        e_z[k] = a_z;
        e_n[k] = a_n * r[k];
        grad_previous[k] = delta[k] * z[k];
    }
}

impl CustomOp3 for Sequence {
    fn name(&self) -> &'static str {
        "relform-gru-sequence"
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
        let (x, h0, all) = (
            elements(s1, l1, OP, "inputs")?,
            elements(s2, l2, OP, "initial state")?,
            elements(s3, l3, OP, "parameters")?,
        );
        let parameters = self.parameters(all);
        let states = if self.keep {
            let mut kept = self.zero_activations();
            let states = self.run(x, h0, &parameters, Some(&mut kept));
            *self.kept.lock().map_err(|_| poisoned())? = Some(kept);
            states
        } else {
            self.run(x, h0, &parameters, None)
        };
        let rows = self.masks.len();
        Ok((CpuStorage::F32(states), Shape::from((rows, self.hidden))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _h0: &Tensor,
        parameters: &Tensor,
        _states: &Tensor,
        grad_states: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let guard = self.kept.lock().map_err(|_| poisoned())?;
        // The forward keeps them whenever an input tracks gradients, the only case in which
        // candle calls this.
        let Some(activations) = guard.as_ref() else {
            candle_core::bail!("{OP}: backward without the forward's activations");
        };
        let (rows, b, h) = (self.masks.len(), self.batch, self.hidden);
        let packed = grad_states.contiguous()?.apply_op3_no_bwd(
            x,
            parameters,
            &Backward {
                forward: self,
                activations,
            },
        )?;
        let sizes = [rows * self.inputs, b * h];
        let grad_x = packed
            .narrow(0, 0, sizes[0])?
            .reshape((rows, self.inputs))?;
        let grad_h0 = packed.narrow(0, sizes[0], sizes[1])?.reshape((b, h))?;
        let grad_parameters = packed
            .narrow(0, sizes[0] + sizes[1], parameters.elem_count())?
            .reshape(parameters.shape())?;
        Ok((Some(grad_x), Some(grad_h0), Some(grad_parameters)))
    }
}

impl CustomOp3 for Backward<'_> {
    fn name(&self) -> &'static str {
        "relform-gru-sequence-backward"
    }

    /// Packs, flat: ∂L/∂x (T·B · I), ∂L/∂h0 (B · H), ∂L/∂[W b U c] (3H · (I + 1 + H + 1)).
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let f = self.forward;
        let a = self.activations;
        let (b, h, rows, inputs) = (f.batch, f.hidden, f.masks.len(), f.inputs);
        let width = h + 1;
        let grad_states = elements(s1, l1, OP, "state gradient")?;
        let x = elements(s2, l2, OP, "inputs")?;
        let parameters = f.parameters(elements(s3, l3, OP, "parameters")?);
        let parameters_width = parameters.width();
        let gx_len = rows * 3 * h;
        let mut packed = vec![0f32; rows * inputs + b * h + 3 * h * parameters_width];
        let (grad_x, rest) = packed.split_at_mut(rows * inputs);
        let (grad_h0, grad_parameters) = rest.split_at_mut(b * h);
        // ∂L/∂g for all steps (T·B, 3H).
        let mut grad_gx = vec![0f32; gx_len];
        // e_t for all steps (T·B, 3H), for the weight gradient after the loop.
        let mut grad_recurrent = vec![0f32; gx_len];
        // ∂L/∂h_t carried from step t + 1 (zero at the last step), then ∂L/∂p of this step.
        let mut carried = vec![0f32; b * h];
        let mut grad_previous = vec![0f32; b * h];
        let u = parameters.recurrent_weight();
        let mut delta = vec![0f32; h];
        vectorized(
            #[inline(always)]
            || {
                for t in (0..f.steps()).rev() {
                    let step = t * b..(t + 1) * b;
                    for (i, row) in step.clone().enumerate() {
                        for ((d, &g), &c) in delta
                            .iter_mut()
                            .zip(&grad_states[row * h..(row + 1) * h])
                            .zip(&carried[i * h..(i + 1) * h])
                        {
                            *d = g + c;
                        }
                        gates_backward(
                            &delta,
                            &a.previous[row * width..row * width + h],
                            &a.gates[row * 4 * h..(row + 1) * 4 * h],
                            &mut grad_gx[row * 3 * h..(row + 1) * 3 * h],
                            &mut grad_recurrent[row * 3 * h..(row + 1) * 3 * h],
                            &mut grad_previous[i * h..(i + 1) * h],
                        );
                    }
                    product(
                        MatMut::from_row_major_slice_mut(&mut grad_previous, b, h),
                        Accum::Add,
                        MatRef::from_row_major_slice(
                            &grad_recurrent[step.start * 3 * h..step.end * 3 * h],
                            b,
                            3 * h,
                        ),
                        u,
                    );
                    let to = if t == 0 { &mut *grad_h0 } else { &mut carried };
                    for (i, row) in step.enumerate() {
                        let m = f.masks[row];
                        for (to, &g) in to[i * h..(i + 1) * h]
                            .iter_mut()
                            .zip(&grad_previous[i * h..(i + 1) * h])
                        {
                            *to = g * m;
                        }
                    }
                }
            },
        );
        // ∂L/∂[U c] = Σ_t e_tᵀ [p_t 1] = Eᵀ P over all T·B rows.
        let recurrent_columns = &mut grad_parameters[inputs + 1..];
        product(
            strided_mut(recurrent_columns, 3 * h, width, parameters_width),
            Accum::Replace,
            MatRef::from_row_major_slice(&grad_recurrent, rows, 3 * h).transpose(),
            MatRef::from_row_major_slice(&a.previous, rows, width),
        );
        // ∂L/∂W = Gᵀ x, ∂L/∂b = Gᵀ 1, ∂L/∂x = G W, with G = ∂L/∂g.
        let g = MatRef::from_row_major_slice(&grad_gx, rows, 3 * h);
        product(
            strided_mut(grad_parameters, 3 * h, inputs, parameters_width),
            Accum::Replace,
            g.transpose(),
            MatRef::from_row_major_slice(x, rows, inputs),
        );
        let ones = vec![1f32; rows];
        product(
            strided_mut(&mut grad_parameters[inputs..], 3 * h, 1, parameters_width),
            Accum::Replace,
            g.transpose(),
            MatRef::from_column_major_slice(&ones, rows, 1),
        );
        product(
            MatMut::from_row_major_slice_mut(grad_x, rows, inputs),
            Accum::Replace,
            g,
            parameters.input_weight(),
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
    use candle_core::{D, DType, Device, Var};
    use rand::{RngExt, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    /// The same recurrence composed of candle's tensor ops, one step at a time: the reference.
    fn composed(c: &Case) -> Tensor {
        let (h0, weight, bias, masks) = (
            c.h0.as_tensor(),
            c.weight.as_tensor(),
            c.bias.as_tensor(),
            &c.masks,
        );
        let gx =
            c.x.matmul(&c.input_weight.t().unwrap())
                .unwrap()
                .broadcast_add(&c.input_bias)
                .unwrap();
        let gx = &gx;
        let (b, h) = h0.dims2().unwrap();
        let steps = gx.dim(0).unwrap() / b;
        let mut state = h0.clone();
        let mut states = Vec::new();
        for t in 0..steps {
            let rows = |x: &Tensor| x.narrow(0, t * b, b).unwrap();
            let p = state.broadcast_mul(&rows(masks)).unwrap();
            let u = p
                .matmul(&weight.t().unwrap())
                .unwrap()
                .broadcast_add(bias)
                .unwrap();
            let g = rows(gx);
            let gate = |x: &Tensor, k: usize| x.narrow(D::Minus1, k * h, h).unwrap();
            let r = candle_nn::ops::sigmoid(&(gate(&g, 0) + gate(&u, 0)).unwrap()).unwrap();
            let z = candle_nn::ops::sigmoid(&(gate(&g, 1) + gate(&u, 1)).unwrap()).unwrap();
            let n = (gate(&g, 2) + (&r * gate(&u, 2)).unwrap())
                .unwrap()
                .tanh()
                .unwrap();
            state = (&n + (z * (p - &n).unwrap()).unwrap()).unwrap();
            states.push(state.clone());
        }
        Tensor::cat(&states, 0).unwrap()
    }

    struct Case {
        x: Var,
        input_weight: Var,
        input_bias: Var,
        h0: Var,
        weight: Var,
        bias: Var,
        masks: Tensor,
        /// Weights of the scalar loss Σ w ⊙ states.
        loss_weights: Tensor,
    }

    /// Random inputs, with episode starts (mask 0) scattered inside the chunk.
    fn case(steps: usize, batch: usize, hidden: usize, inputs: usize, seed: u64) -> Case {
        let dev = &Device::Cpu;
        let mut g = Gaussian::new(seed);
        let x = g.var(&[steps * batch, inputs], 0.0, 1.0);
        let input_weight = g.var(&[3 * hidden, inputs], 0.0, 0.7);
        let input_bias = g.var(&[3 * hidden], 0.0, 0.3);
        let h0 = g.var(&[batch, hidden], 0.0, 0.5);
        let weight = g.var(&[3 * hidden, hidden], 0.0, 0.6);
        let bias = g.var(&[3 * hidden], 0.0, 0.3);
        let loss_weights = g.tensor(&[steps * batch, hidden], 0.0, 1.0);
        let mut rng = Pcg64Mcg::seed_from_u64(seed + 1);
        let masks: Vec<f32> = (0..steps * batch)
            .map(|_| if rng.random_bool(0.3) { 0.0 } else { 1.0 })
            .collect();
        Case {
            x,
            input_weight,
            input_bias,
            h0,
            weight,
            bias,
            masks: Tensor::from_vec(masks, (steps * batch, 1), dev).unwrap(),
            loss_weights,
        }
    }

    impl Case {
        fn fused(&self) -> Tensor {
            gru_sequence(
                &self.x,
                &self.h0,
                (&self.input_weight, &self.input_bias),
                (&self.weight, &self.bias),
                &self.masks,
            )
            .unwrap()
        }

        fn loss(&self, states: &Tensor) -> Tensor {
            (states * &self.loss_weights).unwrap().sum_all().unwrap()
        }

        fn vars(&self) -> [(&Var, &'static str); 6] {
            [
                (&self.x, "∂x"),
                (&self.input_weight, "∂W"),
                (&self.input_bias, "∂b"),
                (&self.h0, "∂h0"),
                (&self.weight, "∂U"),
                (&self.bias, "∂c"),
            ]
        }
    }

    #[test]
    fn matches_the_composed_gru_forward_and_every_gradient() {
        // Odd batches and widths, a single step, and chunks with resets inside.
        for (steps, batch, hidden, inputs, seed) in [
            (1, 1, 3, 2, 1),
            (1, 5, 4, 7, 2),
            (6, 3, 5, 1, 3),
            (10, 7, 9, 13, 4),
        ] {
            let c = case(steps, batch, hidden, inputs, seed);
            let (fused, reference) = (c.fused(), composed(&c));
            let shape = format!("T {steps}, B {batch}, H {hidden}, I {inputs}");
            assert_close(&fused, &reference, 1e-5, &format!("states ({shape})"));
            assert_same_gradients(
                &c.loss(&fused),
                &c.loss(&reference),
                &c.vars(),
                1e-4,
                &shape,
            );
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let c = case(5, 3, 4, 6, 7);
        assert_finite_differences(|| c.loss(&c.fused()), &c.vars(), 7, 2e-2);
    }

    #[test]
    fn shapes_it_cannot_run_are_named_errors() {
        let c = case(2, 3, 4, 5, 9);
        let dev = &Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, dev).unwrap();
        let error = |x: &Tensor, input_weight: &Tensor, weight: &Tensor, masks: &Tensor| {
            gru_sequence(
                x,
                &c.h0,
                (input_weight, &c.input_bias),
                (weight, &c.bias),
                masks,
            )
            .unwrap_err()
            .to_string()
        };
        let (x, w, u) = (
            c.x.as_tensor(),
            c.input_weight.as_tensor(),
            c.weight.as_tensor(),
        );
        let e = error(&zeros(&[7, 5]), w, u, &c.masks);
        assert!(e.contains("(7, 5)") && e.contains("need T·3 rows"), "{e}");
        let e = error(&zeros(&[6, 4]), w, u, &c.masks);
        assert!(
            e.contains("input weight [12, 5]") && e.contains("need [12, 4]"),
            "{e}"
        );
        let e = error(x, w, &zeros(&[4, 4]), &c.masks);
        assert!(e.contains("recurrent weight [4, 4]"), "{e}");
        let e = error(x, w, u, &zeros(&[5, 1]));
        assert!(e.contains("5 masks for 6 rows"), "{e}");
    }

    #[test]
    fn inference_keeps_no_activations_and_computes_the_same_states() {
        let c = case(4, 3, 5, 6, 11);
        let d = |v: &Var| v.as_tensor().detach();
        let detached = gru_sequence(
            &d(&c.x),
            &d(&c.h0),
            (&d(&c.input_weight), &d(&c.input_bias)),
            (&d(&c.weight), &d(&c.bias)),
            &c.masks,
        )
        .unwrap();
        assert!(!detached.track_op());
        assert_close(&detached, &c.fused(), 0.0, "states");
    }
}
