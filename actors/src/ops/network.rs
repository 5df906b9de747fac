//! The whole recurrent network of `policy.rs` — input scale → LayerNorm → 3 × (Linear → ReLU →
//! LayerNorm) → GRU over the chunk → LayerNorm → Linear head — as one candle op with its own
//! backward.
//!
//! The forward runs the layers' kernels (`layer_norm`, `dense`, `gru`) one after another; the
//! backward runs their backwards in reverse, each layer's ∂L/∂input becoming the ∂L/∂output of
//! the layer below. Composed of one op per layer the network was a dozen graph nodes, each with
//! a fresh output buffer and, backward, a zeroed gradient buffer that candle adds into, and a
//! tenth of an update went to the kernel zeroing fresh pages and to `memset`. Here candle
//! records one node per network, whose parameters arrive as one flat tensor (the network's
//! part of the weights blob, in [`NetworkShape::parameter_sizes`] order). Every activation and
//! gradient buffer lives in a [`Workspace`] that a network keeps in a pool and reuses from
//! minibatch to minibatch and iteration to iteration: a workspace is taken by a forward, held
//! until its graph is dropped (after the backward), then returned. A forward whose inputs track
//! no gradient (the actors' inference, the recomputed GRU start states) returns it at once.

use candle_core::{CpuStorage, CustomOp3, Layout, Shape, Tensor};
use std::sync::{Arc, Mutex};

use super::cpu_storage::elements;
use super::dense::{Dense, DenseGradients, Linear, LinearGradients};
use super::gru::{GruBuffers, GruGradients, GruParameters, Sequences, fit};
use super::layer_norm;
use super::vector_math::vectorized;

/// The op's name in errors.
const OP: &str = "network";

/// Hidden layers between the input LayerNorm and the GRU (paper §IV-A, Fig. 3).
pub const HIDDEN_LAYERS: usize = 3;

/// Parameters of one network, in blob order (`NetworkShape::parameter_sizes`).
const PARAMETERS: usize = 2 + 4 * HIDDEN_LAYERS + 4 + 2 + 2;

/// The widths a network is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetworkShape {
    pub inputs: usize,
    pub hidden: usize,
    pub outputs: usize,
}

impl NetworkShape {
    /// Elements of each parameter, in the order of the flat parameter tensor: the input
    /// LayerNorm's gain and bias (I each); per hidden layer the Linear's weight (H, in) and bias
    /// (H) and the LayerNorm's gain and bias (H); the GRU's input weight (3H, H) and bias (3H)
    /// and recurrent weight (3H, H) and bias (3H); the GRU LayerNorm's gain and bias (H); the
    /// head's weight (out, H) and bias (out).
    pub fn parameter_sizes(&self) -> [usize; PARAMETERS] {
        let (i, h, o) = (self.inputs, self.hidden, self.outputs);
        let mut sizes = [0; PARAMETERS];
        sizes[..2].copy_from_slice(&[i, i]);
        for layer in 0..HIDDEN_LAYERS {
            let inputs = if layer == 0 { i } else { h };
            sizes[2 + 4 * layer..6 + 4 * layer].copy_from_slice(&[h * inputs, h, h, h]);
        }
        let gru = 2 + 4 * HIDDEN_LAYERS;
        sizes[gru..].copy_from_slice(&[3 * h * h, 3 * h, 3 * h * h, 3 * h, h, h, o * h, o]);
        sizes
    }
}

/// Views of the flat parameter tensor.
struct Parameters<'a> {
    input_norm: [&'a [f32]; 2],
    layers: [Dense<'a>; HIDDEN_LAYERS],
    gru: GruParameters<'a>,
    gru_norm: [&'a [f32]; 2],
    head: Linear<'a>,
}

/// The gradient of each, in the same layout.
struct Gradients<'a> {
    input_norm: [&'a mut [f32]; 2],
    layers: [DenseGradients<'a>; HIDDEN_LAYERS],
    gru: GruGradients<'a>,
    gru_norm: [&'a mut [f32]; 2],
    head: LinearGradients<'a>,
}

impl<'a> Parameters<'a> {
    /// `flat` cut at [`NetworkShape::parameter_sizes`] (its length checked by the caller).
    fn new(flat: &'a [f32], shape: &NetworkShape) -> Self {
        let mut rest = flat;
        let pieces = shape.parameter_sizes().map(|n| {
            let (piece, tail) = rest.split_at(n);
            rest = tail;
            piece
        });
        let [
            g_in,
            b_in,
            layer_pieces @ ..,
            w_x,
            b_x,
            w_h,
            b_h,
            g_n,
            b_n,
            w_o,
            b_o,
        ] = pieces;
        let layers: [_; HIDDEN_LAYERS] = std::array::from_fn(|k| {
            let [weight, bias, gain, shift] = [0, 1, 2, 3].map(|j| layer_pieces[4 * k + j]);
            Dense {
                linear: Linear { weight, bias },
                gain,
                shift,
            }
        });
        Parameters {
            input_norm: [g_in, b_in],
            layers,
            gru: GruParameters {
                input_weight: w_x,
                input_bias: b_x,
                weight: w_h,
                bias: b_h,
            },
            gru_norm: [g_n, b_n],
            head: Linear {
                weight: w_o,
                bias: b_o,
            },
        }
    }
}

impl<'a> Gradients<'a> {
    /// `flat` cut like the parameters.
    fn new(flat: &'a mut [f32], shape: &NetworkShape) -> Self {
        let mut rest = flat;
        let pieces = shape.parameter_sizes().map(|n| {
            let (piece, tail) = std::mem::take(&mut rest).split_at_mut(n);
            rest = tail;
            piece
        });
        let [
            g_in,
            b_in,
            layer_pieces @ ..,
            w_x,
            b_x,
            w_h,
            b_h,
            g_n,
            b_n,
            w_o,
            b_o,
        ] = pieces;
        let mut layer_pieces = layer_pieces.into_iter();
        let layers: [_; HIDDEN_LAYERS] = std::array::from_fn(|_| {
            let mut next = || layer_pieces.next().unwrap_or_default();
            let (weight, bias, gain, shift) = (next(), next(), next(), next());
            DenseGradients {
                linear: LinearGradients { weight, bias },
                gain,
                shift,
            }
        });
        Gradients {
            input_norm: [g_in, b_in],
            layers,
            gru: GruGradients {
                input_weight: w_x,
                input_bias: b_x,
                weight: w_h,
                bias: b_h,
            },
            gru_norm: [g_n, b_n],
            head: LinearGradients {
                weight: w_o,
                bias: b_o,
            },
        }
    }
}

/// Every buffer of one forward and its backward, reused across calls (each fitted to the rows
/// of the call, keeping its allocation).
#[derive(Default)]
struct Workspace {
    /// x ⊙ scale (N, I).
    scaled: Vec<f32>,
    /// Its LayerNorm (N, I): the first hidden layer's input.
    normalized: Vec<f32>,
    /// Each hidden layer's ReLU output and LayerNorm output (N, H).
    activated: [Vec<f32>; HIDDEN_LAYERS],
    normalized_hidden: [Vec<f32>; HIDDEN_LAYERS],
    gru: GruBuffers,
    /// The GRU states' LayerNorm (N, H): the head's input.
    normalized_states: Vec<f32>,
    /// N ones, for the bias gradients.
    ones: Vec<f32>,
    /// Backward: two (N, H) gradients passed down the layers in turn, the dense layers'
    /// ∂L/∂z (N, H), and ∂L/∂ of the first layer's input and of the scaled input (N, I).
    grad_hidden: [Vec<f32>; 2],
    grad_z: Vec<f32>,
    grad_normalized: Vec<f32>,
    grad_scaled: Vec<f32>,
}

/// What one call runs over.
struct Call<'a> {
    shape: &'a NetworkShape,
    scale: &'a [f32],
    eps: f32,
    sequences: Sequences<'a>,
}

impl Workspace {
    /// The outputs (N, out) into `out`; the states stay in `self.gru.states`.
    fn forward(
        &mut self,
        c: &Call<'_>,
        x: &[f32],
        h0: &[f32],
        p: &Parameters<'_>,
        out: &mut [f32],
    ) {
        let (rows, i, h) = (c.sequences.masks.len(), c.shape.inputs, c.shape.hidden);
        fit(&mut self.scaled, rows * i);
        fit(&mut self.normalized, rows * i);
        for buffer in self.activated.iter_mut().chain(&mut self.normalized_hidden) {
            fit(buffer, rows * h);
        }
        fit(&mut self.normalized_states, rows * h);
        self.ones.resize(rows, 1.0);
        let scale = c.scale;
        let scaled = &mut self.scaled;
        vectorized(
            #[inline(always)]
            || {
                for (out, x) in scaled.chunks_exact_mut(i).zip(x.chunks_exact(i)) {
                    for ((out, &x), &s) in out.iter_mut().zip(x).zip(scale) {
                        *out = x * s;
                    }
                }
            },
        );
        let [gain, bias] = p.input_norm;
        layer_norm::forward(&self.scaled, gain, bias, c.eps, &mut self.normalized);
        for (k, layer) in p.layers.iter().enumerate() {
            let (below, this) = self.normalized_hidden.split_at_mut(k);
            let input = below.last().unwrap_or(&self.normalized);
            layer.forward(input, c.eps, &mut self.activated[k], &mut this[0]);
        }
        let gru_input = &self.normalized_hidden[HIDDEN_LAYERS - 1];
        self.gru.forward(c.sequences, gru_input, h0, &p.gru);
        let [gain, bias] = p.gru_norm;
        layer_norm::forward(
            &self.gru.states,
            gain,
            bias,
            c.eps,
            &mut self.normalized_states,
        );
        p.head.forward(&self.normalized_states, out);
    }

    /// Backpropagates ∂L/∂outputs through the last forward (same call, inputs and parameters):
    /// every parameter's gradient into `grads`, ∂L/∂x and ∂L/∂h0 where asked for.
    fn backward(
        &mut self,
        c: &Call<'_>,
        x_wanted: Option<&mut [f32]>,
        h0_wanted: Option<&mut [f32]>,
        p: &Parameters<'_>,
        grad_out: &[f32],
        grads: Gradients<'_>,
    ) {
        let (rows, i, h) = (c.sequences.masks.len(), c.shape.inputs, c.shape.hidden);
        for buffer in self.grad_hidden.iter_mut().chain([&mut self.grad_z]) {
            fit(buffer, rows * h);
        }
        fit(&mut self.grad_normalized, rows * i);
        fit(&mut self.grad_scaled, rows * i);
        let Workspace {
            scaled,
            normalized,
            activated,
            normalized_hidden,
            gru,
            normalized_states,
            ones,
            grad_hidden: [upper, lower],
            grad_z,
            grad_normalized,
            grad_scaled,
        } = self;
        let Gradients {
            input_norm: [grad_input_gain, grad_input_bias],
            layers: grad_layers,
            gru: grad_gru,
            gru_norm: [grad_states_gain, grad_states_bias],
            head: grad_head,
        } = grads;
        // Head, then the states' LayerNorm, then the GRU: ∂L/∂ of the last hidden layer's
        // output ends in `upper`.
        p.head
            .backward(normalized_states, grad_out, ones, grad_head, upper);
        let gain = p.gru_norm[0];
        layer_norm::backward(
            &gru.states,
            upper,
            gain,
            c.eps,
            lower,
            grad_states_gain,
            grad_states_bias,
        );
        let last_hidden = &normalized_hidden[HIDDEN_LAYERS - 1];
        gru.backward(
            c.sequences,
            last_hidden,
            &p.gru,
            lower,
            ones,
            grad_gru,
            upper,
            h0_wanted,
        );
        // The hidden layers from the top; the first sends its ∂L/∂input to `grad_normalized`.
        let (mut grad_y, mut grad_below) = (upper, lower);
        for (k, grad_layer) in grad_layers.into_iter().enumerate().rev() {
            let (input, grad_input) = if k == 0 {
                (&normalized[..], &mut grad_normalized[..])
            } else {
                (&normalized_hidden[k - 1][..], &mut grad_below[..])
            };
            p.layers[k].backward(
                input,
                &activated[k],
                grad_y,
                c.eps,
                ones,
                grad_z,
                grad_layer,
                grad_input,
            );
            std::mem::swap(&mut grad_y, &mut grad_below);
        }
        let gain = p.input_norm[0];
        layer_norm::backward(
            scaled,
            grad_normalized,
            gain,
            c.eps,
            grad_scaled,
            grad_input_gain,
            grad_input_bias,
        );
        if let Some(grad_x) = x_wanted {
            for (out, g) in grad_x.chunks_exact_mut(i).zip(grad_scaled.chunks_exact(i)) {
                for ((out, &g), &s) in out.iter_mut().zip(g).zip(c.scale) {
                    *out = g * s;
                }
            }
        }
    }
}

fn poisoned() -> candle_core::Error {
    candle_core::Error::Msg(format!("{OP}: a thread panicked while holding a workspace"))
}

/// A network's fixed parts: its shape, its input scale, the LayerNorms' ε, and its pool of
/// workspaces.
pub struct Network {
    shape: NetworkShape,
    scale: Arc<[f32]>,
    eps: f32,
    pool: Arc<Mutex<Vec<Workspace>>>,
}

impl Network {
    /// A network of `shape` whose input is multiplied by `scale` (I) before its LayerNorm.
    pub fn new(shape: NetworkShape, scale: &[f32], eps: f32) -> candle_core::Result<Self> {
        if scale.len() != shape.inputs || shape.hidden == 0 || shape.outputs == 0 {
            candle_core::bail!(
                "{OP}: input scale of width {} for {shape:?}: need {} scales and nonzero widths",
                scale.len(),
                shape.inputs
            );
        }
        Ok(Network {
            shape,
            scale: scale.into(),
            eps,
            pool: Default::default(),
        })
    }

    /// The network over a time-major chunk: `x` (T·B, I) with row t·B + b for step t of
    /// sequence b, `h0` (B, H) the states before step 0, `masks` (T·B, 1), 0 where an episode
    /// starts, `parameters` the flat parameter tensor. Returns the outputs (T·B, out), which
    /// carry the gradient of whichever inputs track one, and the GRU states after every step
    /// (T·B, H), which do not.
    pub fn sequence(
        &self,
        x: &Tensor,
        h0: &Tensor,
        parameters: &Tensor,
        masks: &Tensor,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (outputs, states) = self.run(x, h0, parameters, masks, true)?;
        let Some(states) = states else {
            candle_core::bail!("{OP}: the forward left no states");
        };
        let states = Tensor::from_vec(states, (x.dim(0)?, self.shape.hidden), x.device())?;
        Ok((outputs, states))
    }

    /// The outputs alone, as [`Network::sequence`] gives them: what a training pass needs,
    /// without copying out the states.
    pub fn outputs(
        &self,
        x: &Tensor,
        h0: &Tensor,
        parameters: &Tensor,
        masks: &Tensor,
    ) -> candle_core::Result<Tensor> {
        Ok(self.run(x, h0, parameters, masks, false)?.0)
    }

    fn run(
        &self,
        x: &Tensor,
        h0: &Tensor,
        parameters: &Tensor,
        masks: &Tensor,
        with_states: bool,
    ) -> candle_core::Result<(Tensor, Option<Vec<f32>>)> {
        let NetworkShape { inputs, hidden, .. } = self.shape;
        let (rows, width) = x.dims2()?;
        let (batch, state_width) = h0.dims2()?;
        if width != inputs || state_width != hidden || batch == 0 || rows % batch != 0 {
            candle_core::bail!(
                "{OP}: inputs ({rows}, {width}) and states ({batch}, {state_width}) for a network of {inputs} inputs and {hidden} states: need (T·B, {inputs}) and (B, {hidden})"
            );
        }
        let expected: usize = self.shape.parameter_sizes().iter().sum();
        if parameters.elem_count() != expected {
            candle_core::bail!(
                "{OP}: {} parameters for a network of {expected}",
                parameters.elem_count()
            );
        }
        let masks = masks.flatten_all()?.to_vec1::<f32>()?;
        if masks.len() != rows {
            candle_core::bail!("{OP}: {} masks for {rows} rows", masks.len());
        }
        let states = with_states.then(|| Arc::new(Mutex::new(None)));
        let op = Forward {
            network: Network {
                shape: self.shape,
                scale: self.scale.clone(),
                eps: self.eps,
                pool: self.pool.clone(),
            },
            batch,
            masks,
            keep: [x, h0, parameters].iter().any(|t| t.track_op()),
            kept: Mutex::new(None),
            states: states.clone(),
        };
        let outputs =
            x.contiguous()?
                .apply_op3(&h0.contiguous()?, &parameters.contiguous()?, op)?;
        let states = match states {
            Some(slot) => slot.lock().map_err(|_| poisoned())?.take(),
            None => None,
        };
        Ok((outputs, states))
    }
}

/// The forward op. It keeps its workspace for the backward when an input takes part in a
/// gradient computation, and gives it back to the pool when dropped.
struct Forward {
    network: Network,
    batch: usize,
    masks: Vec<f32>,
    keep: bool,
    kept: Mutex<Option<Workspace>>,
    /// Where the forward leaves a copy of its GRU states, when [`Network::sequence`] asks.
    states: Option<Arc<Mutex<Option<Vec<f32>>>>>,
}

impl Forward {
    fn call(&self) -> Call<'_> {
        let n = &self.network;
        Call {
            shape: &n.shape,
            scale: &n.scale,
            eps: n.eps,
            sequences: Sequences {
                batch: self.batch,
                hidden: n.shape.hidden,
                inputs: n.shape.hidden,
                masks: &self.masks,
            },
        }
    }

    fn give_back(&self, workspace: Workspace) -> candle_core::Result<()> {
        self.network
            .pool
            .lock()
            .map_err(|_| poisoned())?
            .push(workspace);
        Ok(())
    }
}

impl Drop for Forward {
    fn drop(&mut self) {
        if let Some(workspace) = self.kept.get_mut().ok().and_then(Option::take) {
            // A poisoned pool only loses the buffers, which the next forward allocates anew.
            let _ = self.give_back(workspace);
        }
    }
}

impl CustomOp3 for Forward {
    fn name(&self) -> &'static str {
        "relform-network"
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
        let (x, h0, flat) = (
            elements(s1, l1, OP, "inputs")?,
            elements(s2, l2, OP, "initial state")?,
            elements(s3, l3, OP, "parameters")?,
        );
        let call = self.call();
        let parameters = Parameters::new(flat, call.shape);
        let mut workspace = self
            .network
            .pool
            .lock()
            .map_err(|_| poisoned())?
            .pop()
            .unwrap_or_default();
        let rows = self.masks.len();
        let mut outputs = vec![0f32; rows * call.shape.outputs];
        workspace.forward(&call, x, h0, &parameters, &mut outputs);
        if let Some(slot) = &self.states {
            let states = workspace.gru.states[..rows * call.shape.hidden].to_vec();
            *slot.lock().map_err(|_| poisoned())? = Some(states);
        }
        if self.keep {
            *self.kept.lock().map_err(|_| poisoned())? = Some(workspace);
        } else {
            self.give_back(workspace)?;
        }
        Ok((
            CpuStorage::F32(outputs),
            Shape::from((rows, call.shape.outputs)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        h0: &Tensor,
        parameters: &Tensor,
        _outputs: &Tensor,
        grad_outputs: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let backward = Backward {
            forward: self,
            x_wanted: x.track_op(),
            h0_wanted: h0.track_op(),
        };
        let packed = grad_outputs
            .contiguous()?
            .apply_op3_no_bwd(x, parameters, &backward)?;
        let p = parameters.elem_count();
        let grad_parameters = packed.narrow(0, 0, p)?.reshape(parameters.shape())?;
        let mut at = p;
        let mut take = |wanted: bool, t: &Tensor| -> candle_core::Result<Option<Tensor>> {
            if !wanted {
                return Ok(None);
            }
            let n = t.elem_count();
            let grad = packed.narrow(0, at, n)?.reshape(t.shape())?;
            at += n;
            Ok(Some(grad))
        };
        let grad_x = take(backward.x_wanted, x)?;
        let grad_h0 = take(backward.h0_wanted, h0)?;
        Ok((grad_x, grad_h0, Some(grad_parameters)))
    }
}

/// The backward as an op without a backward of its own (the way to reach the tensors' CPU
/// storage).
struct Backward<'a> {
    forward: &'a Forward,
    x_wanted: bool,
    h0_wanted: bool,
}

impl CustomOp3 for Backward<'_> {
    fn name(&self) -> &'static str {
        "relform-network-backward"
    }

    /// Packs, flat: ∂L/∂parameters, then ∂L/∂x (T·B · I) and ∂L/∂h0 (B · H) where wanted.
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        _inputs: &CpuStorage,
        _inputs_layout: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        // The inputs are not read: the workspace kept what the backward needs of them.
        let grad_outputs = elements(s1, l1, OP, "output gradient")?;
        let flat = elements(s3, l3, OP, "parameters")?;
        let f = self.forward;
        let call = f.call();
        let (rows, batch) = (f.masks.len(), f.batch);
        let p = flat.len();
        let x_len = if self.x_wanted {
            rows * call.shape.inputs
        } else {
            0
        };
        let h0_len = if self.h0_wanted {
            batch * call.shape.hidden
        } else {
            0
        };
        let mut packed = vec![0f32; p + x_len + h0_len];
        let (grad_parameters, rest) = packed.split_at_mut(p);
        let (grad_x, grad_h0) = rest.split_at_mut(x_len);
        let mut kept = f.kept.lock().map_err(|_| poisoned())?;
        let Some(workspace) = kept.as_mut() else {
            candle_core::bail!("{OP}: backward without the forward's activations");
        };
        workspace.backward(
            &call,
            self.x_wanted.then_some(grad_x),
            self.h0_wanted.then_some(grad_h0),
            &Parameters::new(flat, call.shape),
            grad_outputs,
            Gradients::new(grad_parameters, call.shape),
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
    use candle_core::{D, Device, Var};
    use candle_nn::ops::{layer_norm_slow, sigmoid};
    use rand::{RngExt, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    const EPS: f32 = 1e-5;

    struct Case {
        shape: NetworkShape,
        scale: Vec<f32>,
        x: Var,
        h0: Var,
        /// Every parameter, in blob order.
        parameters: Vec<Var>,
        masks: Tensor,
        /// Weights of the scalar loss Σ w ⊙ outputs.
        loss_weights: Tensor,
    }

    /// Random inputs and parameters, with episode starts (mask 0) scattered inside the chunk.
    fn case(steps: usize, batch: usize, shape: NetworkShape, seed: u64) -> Case {
        let mut g = Gaussian::new(seed);
        let rows = steps * batch;
        let (i, h) = (shape.inputs, shape.hidden);
        let mut rng = Pcg64Mcg::seed_from_u64(seed + 1);
        let scale = (0..i).map(|_| rng.random_range(0.2..3.0)).collect();
        let masks: Vec<f32> = (0..rows)
            .map(|_| if rng.random_bool(0.3) { 0.0 } else { 1.0 })
            .collect();
        // Gains around 1, everything else around 0.
        let gains = [0, 4, 8, 12, 18];
        let parameters = shape
            .parameter_sizes()
            .iter()
            .enumerate()
            .map(|(k, &n)| {
                let mean = if gains.contains(&k) { 1.0 } else { 0.0 };
                g.var(&[n], mean, 0.5)
            })
            .collect();
        Case {
            shape,
            scale,
            x: g.var(&[rows, i], 0.5, 2.0),
            h0: g.var(&[batch, h], 0.0, 0.5),
            parameters,
            masks: Tensor::from_vec(masks, (rows, 1), &Device::Cpu).unwrap(),
            loss_weights: g.tensor(&[rows, shape.outputs], 0.0, 1.0),
        }
    }

    impl Case {
        fn flat(&self) -> Tensor {
            let pieces: Vec<Tensor> = self
                .parameters
                .iter()
                .map(|v| v.as_tensor().clone())
                .collect();
            Tensor::cat(&pieces, 0).unwrap()
        }

        fn fused(&self, network: &Network) -> (Tensor, Tensor) {
            network
                .sequence(
                    self.x.as_tensor(),
                    self.h0.as_tensor(),
                    &self.flat(),
                    &self.masks,
                )
                .unwrap()
        }

        fn network(&self) -> Network {
            Network::new(self.shape, &self.scale, EPS).unwrap()
        }

        fn loss(&self, outputs: &Tensor) -> Tensor {
            (outputs * &self.loss_weights).unwrap().sum_all().unwrap()
        }

        fn vars(&self) -> Vec<(&Var, String)> {
            let mut vars = vec![(&self.x, "∂x".to_string()), (&self.h0, "∂h0".to_string())];
            for (k, v) in self.parameters.iter().enumerate() {
                vars.push((v, format!("∂parameter {k}")));
            }
            vars
        }

        /// The same network composed of candle's tensor ops, the GRU one step at a time: the
        /// reference. Returns the outputs and the states.
        fn composed(&self) -> (Tensor, Tensor) {
            let NetworkShape { hidden: h, .. } = self.shape;
            let p: Vec<&Tensor> = self.parameters.iter().map(|v| v.as_tensor()).collect();
            let matrix =
                |t: &Tensor, cols: usize| t.reshape((t.elem_count() / cols, cols)).unwrap();
            let linear = |x: &Tensor, w: &Tensor, b: &Tensor| {
                let w = matrix(w, x.dim(1).unwrap());
                x.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap()
            };
            let norm = |x: &Tensor, g: &Tensor, b: &Tensor| layer_norm_slow(x, g, b, EPS).unwrap();
            let scale =
                Tensor::from_slice(&self.scale, (1, self.scale.len()), &Device::Cpu).unwrap();
            let mut y = norm(
                &self.x.as_tensor().broadcast_mul(&scale).unwrap(),
                p[0],
                p[1],
            );
            for k in 0..HIDDEN_LAYERS {
                let [w, b, g, s] = [0, 1, 2, 3].map(|j| p[2 + 4 * k + j]);
                y = norm(&linear(&y, w, b).relu().unwrap(), g, s);
            }
            let at = 2 + 4 * HIDDEN_LAYERS;
            let gx = linear(&y, p[at], p[at + 1]);
            let (weight, bias) = (matrix(p[at + 2], h), p[at + 3]);
            let h0 = self.h0.as_tensor();
            let b = h0.dim(0).unwrap();
            let mut state = h0.clone();
            let mut states = Vec::new();
            for t in 0..gx.dim(0).unwrap() / b {
                let rows = |x: &Tensor| x.narrow(0, t * b, b).unwrap();
                let prev = state.broadcast_mul(&rows(&self.masks)).unwrap();
                let u = prev
                    .matmul(&weight.t().unwrap())
                    .unwrap()
                    .broadcast_add(bias)
                    .unwrap();
                let g = rows(&gx);
                let gate = |x: &Tensor, k: usize| x.narrow(D::Minus1, k * h, h).unwrap();
                let r = sigmoid(&(gate(&g, 0) + gate(&u, 0)).unwrap()).unwrap();
                let z = sigmoid(&(gate(&g, 1) + gate(&u, 1)).unwrap()).unwrap();
                let n = (gate(&g, 2) + (&r * gate(&u, 2)).unwrap())
                    .unwrap()
                    .tanh()
                    .unwrap();
                state = (&n + (z * (prev - &n).unwrap()).unwrap()).unwrap();
                states.push(state.clone());
            }
            let states = Tensor::cat(&states, 0).unwrap();
            let o = norm(&states, p[at + 4], p[at + 5]);
            (linear(&o, p[at + 6], p[at + 7]), states)
        }
    }

    fn shape(inputs: usize, hidden: usize, outputs: usize) -> NetworkShape {
        NetworkShape {
            inputs,
            hidden,
            outputs,
        }
    }

    #[test]
    fn matches_the_composed_network_forward_and_every_gradient() {
        // Odd batches and widths, a single step, and chunks with resets inside.
        for (steps, batch, s, seed) in [
            (1, 1, shape(2, 3, 1), 1),
            (1, 5, shape(7, 4, 7), 2),
            (6, 3, shape(1, 5, 2), 3),
            (10, 7, shape(13, 9, 3), 4),
        ] {
            let c = case(steps, batch, s, seed);
            let ((outputs, states), (reference, reference_states)) =
                (c.fused(&c.network()), c.composed());
            let context = format!("T {steps}, B {batch}, {s:?}");
            assert_close(&outputs, &reference, 1e-4, &format!("outputs ({context})"));
            assert_close(
                &states,
                &reference_states,
                1e-5,
                &format!("states ({context})"),
            );
            assert!(!states.track_op(), "the states carry no gradient");
            let vars = c.vars();
            let named: Vec<(&Var, &str)> = vars.iter().map(|(v, n)| (*v, n.as_str())).collect();
            assert_same_gradients(
                &c.loss(&outputs),
                &c.loss(&reference),
                &named,
                2e-4,
                &context,
            );
        }
    }

    #[test]
    fn gradients_match_finite_differences() {
        let c = case(5, 3, shape(6, 4, 3), 7);
        let network = c.network();
        let vars = c.vars();
        let named: Vec<(&Var, &str)> = vars.iter().map(|(v, n)| (*v, n.as_str())).collect();
        assert_finite_differences(|| c.loss(&c.fused(&network).0), &named, 5, 2e-2);
    }

    #[test]
    fn reused_workspaces_give_what_fresh_ones_give() {
        // One network over a large batch, a small one and the large one again, forward and
        // backward each time, against a fresh network for each.
        let large = case(6, 5, shape(5, 4, 3), 11);
        let mut small = case(2, 2, shape(5, 4, 3), 12);
        small.parameters = large
            .parameters
            .iter()
            .map(|v| Var::from_tensor(v.as_tensor()).unwrap())
            .collect();
        small.scale = large.scale.clone();
        let shared = large.network();
        for c in [&large, &small, &large] {
            let (reused, _) = c.fused(&shared);
            let (fresh, _) = c.fused(&c.network());
            assert_close(&reused, &fresh, 0.0, "outputs");
            let (a, b) = (
                c.loss(&reused).backward().unwrap(),
                c.loss(&fresh).backward().unwrap(),
            );
            for (var, what) in c.vars() {
                let (a, b) = (
                    a.get(var.as_tensor()).unwrap(),
                    b.get(var.as_tensor()).unwrap(),
                );
                assert_close(a, b, 0.0, &what);
            }
        }
        // Every graph is gone: the one workspace the three calls shared is back in the pool.
        assert_eq!(shared.pool.lock().unwrap().len(), 1);
    }

    #[test]
    fn inference_returns_its_workspace_at_once_and_computes_the_same_outputs() {
        let c = case(4, 3, shape(6, 5, 2), 13);
        let network = c.network();
        let d = |v: &Var| v.as_tensor().detach();
        let flat = Tensor::cat(&c.parameters.iter().map(d).collect::<Vec<_>>(), 0).unwrap();
        let (outputs, _) = network
            .sequence(&d(&c.x), &d(&c.h0), &flat, &c.masks)
            .unwrap();
        assert!(!outputs.track_op());
        assert_eq!(
            network.pool.lock().unwrap().len(),
            1,
            "inference keeps nothing"
        );
        let (tracked, _) = c.fused(&network);
        assert_eq!(
            network.pool.lock().unwrap().len(),
            0,
            "the graph holds the workspace"
        );
        assert_close(&outputs, &tracked, 0.0, "outputs");
        drop(tracked);
        assert_eq!(
            network.pool.lock().unwrap().len(),
            1,
            "dropping the graph gives it back"
        );
    }

    #[test]
    fn shapes_it_cannot_run_are_named_errors() {
        let c = case(2, 3, shape(5, 4, 2), 9);
        let network = c.network();
        let dev = &Device::Cpu;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, dev).unwrap();
        let error = |x: &Tensor, h0: &Tensor, parameters: &Tensor, masks: &Tensor| {
            network
                .sequence(x, h0, parameters, masks)
                .unwrap_err()
                .to_string()
        };
        let (x, h0, flat) = (c.x.as_tensor(), c.h0.as_tensor(), c.flat());
        let e = error(&zeros(&[6, 4]), h0, &flat, &c.masks);
        assert!(
            e.contains("inputs (6, 4)") && e.contains("need (T·B, 5)"),
            "{e}"
        );
        let e = error(&zeros(&[7, 5]), h0, &flat, &c.masks);
        assert!(e.contains("inputs (7, 5) and states (3, 4)"), "{e}");
        let e = error(x, &zeros(&[3, 5]), &flat, &c.masks);
        assert!(e.contains("states (3, 5)") && e.contains("(B, 4)"), "{e}");
        let e = error(x, h0, &zeros(&[10]), &c.masks);
        assert!(e.contains("10 parameters for a network of"), "{e}");
        let e = error(x, h0, &flat, &zeros(&[5, 1]));
        assert!(e.contains("5 masks for 6 rows"), "{e}");
        let e = Network::new(shape(5, 4, 2), &[1.0; 3], EPS)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("input scale of width 3"), "{e}");
    }
}
