//! The GRU over a whole chunk of T steps, forward and backpropagation through time, as loops
//! over row-major buffers (the recurrent part of the network op, `network.rs`).
//!
//! With the input projections g = x Wᵀ (all steps at once, one matrix product) and biases b,
//! the recurrent weight U (3H × H) and bias c (3H), the episode masks m and, for every step t,
//! the masked previous state p = m_t ⊙ h_{t−1} (h_{−1} = h0), u = U p:
//!
//! r = σ(g_r + b_r + u_r + c_r), z = σ(g_z + b_z + u_z + c_z), q = u_n + c_n,
//! n = tanh(g_n + b_n + r ⊙ q), h_t = (1 − z) ⊙ n + z ⊙ p.
//!
//! Backward, from t = T − 1 down, with δ = ∂L/∂h_t (the output's gradient plus what step t + 1
//! sent back):
//!
//! a_n = δ ⊙ (1 − z) ⊙ (1 − n²), a_z = δ ⊙ (p − n) ⊙ z(1 − z), a_r = a_n ⊙ q ⊙ r(1 − r);
//! ∂L/∂g_t = [a_r, a_z, a_n]; the recurrent pre-activations get e_t = [a_r, a_z, a_n ⊙ r];
//! ∂L/∂p = δ ⊙ z + e_t U, sent to step t − 1 as m_t ⊙ ∂L/∂p (or to h0 at t = 0);
//! with E and G the e_t and ∂L/∂g_t of all steps and P the p_t: ∂L/∂U = Eᵀ P, ∂L/∂c = Eᵀ 1,
//! ∂L/∂W = Gᵀ x, ∂L/∂b = Gᵀ 1 and ∂L/∂x = G W, one matrix product each, after the loop.
//!
//! candle composes one step of this from about fifteen tensor ops forward and thirty backward,
//! each a pass over the batch into a freshly allocated buffer. Here the forward keeps p, r, z,
//! n and q (five floats per state element and step) in buffers reused from call to call, and
//! each direction is one matrix product and one element-wise pass per step. The products are
//! faer's.

use faer::{Accum, MatMut, MatRef};

use super::matrix::{column_sums, product};
use super::vector_math::{sigmoid, tanh, vectorized};

/// The GRU's parameters, row-major, gates in the order r, z, n.
pub struct GruParameters<'a> {
    /// W (3H, I).
    pub input_weight: &'a [f32],
    /// b (3H).
    pub input_bias: &'a [f32],
    /// U (3H, H).
    pub weight: &'a [f32],
    /// c (3H).
    pub bias: &'a [f32],
}

/// Their gradients, in the same layout.
pub struct GruGradients<'a> {
    pub input_weight: &'a mut [f32],
    pub input_bias: &'a mut [f32],
    pub weight: &'a mut [f32],
    pub bias: &'a mut [f32],
}

/// What the recurrence runs over: `batch` sequences of `hidden` states from inputs of width
/// `inputs`, and one mask per row (T·B, time-major: row t·B + b is step t of sequence b).
#[derive(Clone, Copy)]
pub struct Sequences<'a> {
    pub batch: usize,
    pub hidden: usize,
    pub inputs: usize,
    pub masks: &'a [f32],
}

impl Sequences<'_> {
    fn rows(&self) -> usize {
        self.masks.len()
    }

    fn steps(&self) -> usize {
        self.rows() / self.batch
    }
}

/// The forward's outputs and what its backward needs, and the backward's working buffers, all
/// kept from call to call so no pass allocates. Time-major like the rows.
#[derive(Default)]
pub struct GruBuffers {
    /// x Wᵀ for all steps (T·B, 3H).
    projected: Vec<f32>,
    /// U p of one step (B, 3H).
    recurrent: Vec<f32>,
    /// p (T·B, H).
    previous: Vec<f32>,
    /// r, z, n, q side by side (T·B, 4H).
    gates: Vec<f32>,
    /// h_t (T·B, H).
    pub states: Vec<f32>,
    /// ∂L/∂g (T·B, 3H).
    grad_projected: Vec<f32>,
    /// e (T·B, 3H).
    grad_recurrent: Vec<f32>,
    /// ∂L/∂h_t sent back from step t + 1 (B, H), and ∂L/∂p of the step (B, H).
    carried: Vec<f32>,
    grad_previous: Vec<f32>,
}

/// Sets `buffer` to `len` elements, keeping its allocation (and, where it grows, zeros).
pub fn fit(buffer: &mut Vec<f32>, len: usize) {
    buffer.resize(len, 0.0);
}

impl GruBuffers {
    /// Runs the recurrence over `x` (T·B, I) from `h0` (B, H): the states into `self.states`.
    pub fn forward(&mut self, s: Sequences<'_>, x: &[f32], h0: &[f32], p: &GruParameters<'_>) {
        let (b, h, rows) = (s.batch, s.hidden, s.rows());
        fit(&mut self.projected, rows * 3 * h);
        fit(&mut self.recurrent, b * 3 * h);
        fit(&mut self.previous, rows * h);
        fit(&mut self.gates, rows * 4 * h);
        fit(&mut self.states, rows * h);
        product(
            MatMut::from_row_major_slice_mut(&mut self.projected, rows, 3 * h),
            Accum::Replace,
            MatRef::from_row_major_slice(x, rows, s.inputs),
            MatRef::from_row_major_slice(p.input_weight, 3 * h, s.inputs).transpose(),
        );
        let u = MatRef::from_row_major_slice(p.weight, 3 * h, h).transpose();
        let GruBuffers {
            projected,
            recurrent,
            previous,
            gates,
            states,
            ..
        } = self;
        vectorized(
            #[inline(always)]
            || {
                for t in 0..s.steps() {
                    let step = t * b..(t + 1) * b;
                    for row in step.clone() {
                        let before = if t == 0 {
                            &h0[(row - step.start) * h..(row - step.start + 1) * h]
                        } else {
                            &states[(row - b) * h..(row - b + 1) * h]
                        };
                        let m = s.masks[row];
                        for (p, &x) in previous[row * h..(row + 1) * h].iter_mut().zip(before) {
                            *p = x * m;
                        }
                    }
                    product(
                        MatMut::from_row_major_slice_mut(recurrent, b, 3 * h),
                        Accum::Replace,
                        MatRef::from_row_major_slice(&previous[step.start * h..step.end * h], b, h),
                        u,
                    );
                    for (i, row) in step.enumerate() {
                        gates_forward(
                            &projected[row * 3 * h..(row + 1) * 3 * h],
                            &recurrent[i * 3 * h..(i + 1) * 3 * h],
                            p,
                            &previous[row * h..(row + 1) * h],
                            &mut gates[row * 4 * h..(row + 1) * 4 * h],
                            &mut states[row * h..(row + 1) * h],
                        );
                    }
                }
            },
        );
    }

    /// Backpropagates `grad_states` (T·B, H) through the last [`GruBuffers::forward`] (same
    /// `s`, `x` and parameters): the parameters' gradients into `grads`, ∂L/∂x (T·B, I) into
    /// `grad_x`, ∂L/∂h0 (B, H) into `grad_h0` if given. `ones` holds at least T·B ones.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &mut self,
        s: Sequences<'_>,
        x: &[f32],
        p: &GruParameters<'_>,
        grad_states: &[f32],
        ones: &[f32],
        grads: GruGradients<'_>,
        grad_x: &mut [f32],
        grad_h0: Option<&mut [f32]>,
    ) {
        let (b, h, rows) = (s.batch, s.hidden, s.rows());
        fit(&mut self.grad_projected, rows * 3 * h);
        fit(&mut self.grad_recurrent, rows * 3 * h);
        fit(&mut self.carried, b * h);
        fit(&mut self.grad_previous, b * h);
        self.carried.fill(0.0);
        // An empty ∂L/∂h0 where none is wanted: the loop then stops before step 0's product.
        let grad_h0 = grad_h0.unwrap_or_default();
        let u = MatRef::from_row_major_slice(p.weight, 3 * h, h);
        let GruBuffers {
            previous,
            gates,
            grad_projected,
            grad_recurrent,
            carried,
            grad_previous,
            ..
        } = self;
        vectorized(
            #[inline(always)]
            || {
                for t in (0..s.steps()).rev() {
                    let step = t * b..(t + 1) * b;
                    for (i, row) in step.clone().enumerate() {
                        gates_backward(
                            &grad_states[row * h..(row + 1) * h],
                            &carried[i * h..(i + 1) * h],
                            &previous[row * h..(row + 1) * h],
                            &gates[row * 4 * h..(row + 1) * 4 * h],
                            &mut grad_projected[row * 3 * h..(row + 1) * 3 * h],
                            &mut grad_recurrent[row * 3 * h..(row + 1) * 3 * h],
                            &mut grad_previous[i * h..(i + 1) * h],
                        );
                    }
                    if t == 0 && grad_h0.is_empty() {
                        break;
                    }
                    product(
                        MatMut::from_row_major_slice_mut(grad_previous, b, h),
                        Accum::Add,
                        MatRef::from_row_major_slice(
                            &grad_recurrent[step.start * 3 * h..step.end * 3 * h],
                            b,
                            3 * h,
                        ),
                        u,
                    );
                    let to = if t == 0 { &mut *grad_h0 } else { &mut *carried };
                    for (i, row) in step.enumerate() {
                        let m = s.masks[row];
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
        let e = MatRef::from_row_major_slice(grad_recurrent, rows, 3 * h);
        let g = MatRef::from_row_major_slice(grad_projected, rows, 3 * h);
        // ∂L/∂U = Eᵀ P, ∂L/∂c = Eᵀ 1.
        product(
            MatMut::from_row_major_slice_mut(grads.weight, 3 * h, h),
            Accum::Replace,
            e.transpose(),
            MatRef::from_row_major_slice(previous, rows, h),
        );
        column_sums(e, &ones[..rows], grads.bias);
        // ∂L/∂W = Gᵀ x, ∂L/∂b = Gᵀ 1, ∂L/∂x = G W.
        product(
            MatMut::from_row_major_slice_mut(grads.input_weight, 3 * h, s.inputs),
            Accum::Replace,
            g.transpose(),
            MatRef::from_row_major_slice(x, rows, s.inputs),
        );
        column_sums(g, &ones[..rows], grads.input_bias);
        product(
            MatMut::from_row_major_slice_mut(grad_x, rows, s.inputs),
            Accum::Replace,
            g,
            MatRef::from_row_major_slice(p.input_weight, 3 * h, s.inputs),
        );
    }
}

/// The r, z and n parts (H each) of a row of three gates.
#[inline(always)]
fn gates_of(row: &[f32], h: usize) -> [&[f32]; 3] {
    [&row[..h], &row[h..2 * h], &row[2 * h..3 * h]]
}

/// One row of one step: from the input projections `g` (3H), the recurrent products `u` (3H),
/// the biases and the masked previous state `p` (H), the gate values [r z n q] (4H) and the
/// state (H).
#[inline(always)]
fn gates_forward(
    g: &[f32],
    u: &[f32],
    parameters: &GruParameters<'_>,
    p: &[f32],
    gates: &mut [f32],
    state: &mut [f32],
) {
    let h = state.len();
    let [g_r, g_z, g_n] = gates_of(g, h);
    let [u_r, u_z, u_n] = gates_of(u, h);
    let [b_r, b_z, b_n] = gates_of(parameters.input_bias, h);
    let [c_r, c_z, c_n] = gates_of(parameters.bias, h);
    let p = &p[..h];
    let (r, rest) = gates[..4 * h].split_at_mut(h);
    let (z, rest) = rest.split_at_mut(h);
    let (n, q) = rest.split_at_mut(h);
    for k in 0..h {
        r[k] = sigmoid(g_r[k] + b_r[k] + u_r[k] + c_r[k]);
        z[k] = sigmoid(g_z[k] + b_z[k] + u_z[k] + c_z[k]);
        q[k] = u_n[k] + c_n[k];
        n[k] = tanh(g_n[k] + b_n[k] + r[k] * q[k]);
        state[k] = n[k] + z[k] * (p[k] - n[k]);
    }
}

/// One row of one step of the backward (module docs): from ∂L/∂h_t (the output's `grad_state`
/// plus the `carried` part, H), p (H) and the gate values (4H), ∂L/∂g (3H), e (3H) and the
/// direct part δ ⊙ z of ∂L/∂p (H).
#[inline(always)]
fn gates_backward(
    grad_state: &[f32],
    carried: &[f32],
    p: &[f32],
    gates: &[f32],
    grad_projected: &mut [f32],
    grad_recurrent: &mut [f32],
    grad_previous: &mut [f32],
) {
    let h = grad_state.len();
    let (carried, p) = (&carried[..h], &p[..h]);
    let (r, z, n, q) = (
        &gates[..h],
        &gates[h..2 * h],
        &gates[2 * h..3 * h],
        &gates[3 * h..4 * h],
    );
    let (gx_r, rest) = grad_projected[..3 * h].split_at_mut(h);
    let (gx_z, gx_n) = rest.split_at_mut(h);
    let (e_r, rest) = grad_recurrent[..3 * h].split_at_mut(h);
    let (e_z, e_n) = rest.split_at_mut(h);
    let grad_previous = &mut grad_previous[..h];
    for k in 0..h {
        let delta = grad_state[k] + carried[k];
        let a_n = delta * (1.0 - z[k]) * (1.0 - n[k] * n[k]);
        let a_z = delta * (p[k] - n[k]) * z[k] * (1.0 - z[k]);
        let a_r = a_n * q[k] * r[k] * (1.0 - r[k]);
        gx_r[k] = a_r;
        gx_z[k] = a_z;
        gx_n[k] = a_n;
        e_r[k] = a_r;
        e_z[k] = a_z;
        e_n[k] = a_n * r[k];
        grad_previous[k] = delta * z[k];
    }
}
