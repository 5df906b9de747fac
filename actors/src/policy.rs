//! The actor and critic networks (paper §IV-A, Fig. 3): the one definition the actors execute
//! and the learner trains.
//!
//! Each network is: input LayerNorm → 3 × (Linear(64) → ReLU → LayerNorm) → GRU(64) → LayerNorm
//! → Linear head (the actor's action logits, the critic's one value), as in the MAPPO reference,
//! initialized as it does: orthogonal weights (gain √2 for the hidden layers, 1 for the GRU and
//! the value head, 0.01 for the policy head), zero biases, LayerNorm gain 1 and bias 0.
//! The GRU follows the usual convention: r = σ(W_r x + U_r h + b_r), z = σ(W_z x + U_z h + b_z),
//! n = tanh(W_n x + b_n + r ⊙ (U_n h + c_n)), h' = (1 − z) ⊙ n + z ⊙ h, with h multiplied by the
//! episode mask (0 at an episode start) before the step.
//!
//! Parameters live in one ordered [`ParamSet`]: the flat f32 blob of a weights message is the
//! concatenation of every parameter, row-major, in the order they are listed by
//! [`ParamSet::names`] (actor first, then critic; within a network the layers in forward order,
//! weight before bias). The whole network, forward and backward — the recurrence and its
//! backpropagation through time included — is one fused op (`ops::Network`), which takes a
//! network's parameters as one flat tensor in that order.

use candle_core::{D, DType, Device, Tensor, Var};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sim::WorldParams;

use crate::ops::{HIDDEN_LAYERS, Network, NetworkShape};

/// Width of every hidden layer and of the GRU (paper §IV-A).
pub const HIDDEN: usize = 64;
/// LayerNorm ε (PyTorch's default, which the MAPPO reference uses).
const LAYER_NORM_EPS: f32 = 1e-5;

/// The sizes a policy is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyShape {
    pub obs_width: usize,
    pub shared_width: usize,
    pub actions: usize,
}

impl PolicyShape {
    /// The shape a scenario's observations and actions need.
    pub fn of(params: &WorldParams) -> Self {
        PolicyShape {
            obs_width: params.layout.width(),
            shared_width: params.layout.shared_width(),
            actions: params.actions.len(),
        }
    }

    /// Agent slots N_max (a shared observation is one observation per slot).
    pub fn slots(&self) -> usize {
        self.shared_width / self.obs_width.max(1)
    }
}

/// Fixed per-feature factors each network applies to its input before the input LayerNorm
/// (observation normalization: `sim::ObsLayout::feature_scales`). Not trained; derived from
/// the scenario the network is trained in.
#[derive(Debug, Clone, PartialEq)]
pub struct InputScales {
    pub obs: Vec<f32>,
    pub shared: Vec<f32>,
}

impl InputScales {
    pub fn of(params: &WorldParams) -> Self {
        let lengths = params.feature_lengths();
        InputScales {
            obs: params.layout.feature_scales(lengths),
            shared: params.layout.shared_feature_scales(lengths),
        }
    }
}

/// Named parameters in definition order.
#[derive(Debug, Default)]
pub struct ParamSet {
    names: Vec<String>,
    vars: Vec<Var>,
}

impl ParamSet {
    fn add(&mut self, name: String, init: Tensor) -> candle_core::Result<Tensor> {
        let var = Var::from_tensor(&init)?;
        let t = var.as_tensor().clone();
        self.names.push(name);
        self.vars.push(var);
        Ok(t)
    }

    /// Parameter names, in blob order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// The trainable variables, in blob order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// The variable called `name`.
    pub fn var(&self, name: &str) -> Option<&Var> {
        self.names
            .iter()
            .position(|n| n == name)
            .map(|k| &self.vars[k])
    }

    /// Floats in the flat blob.
    pub fn len(&self) -> usize {
        self.vars.iter().map(|v| v.elem_count()).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    /// Writes every parameter into `out` (length [`ParamSet::len`]), in blob order.
    pub fn write_flat(&self, out: &mut [f32]) -> candle_core::Result<()> {
        let mut at = 0;
        for v in &self.vars {
            let values = v.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            out[at..at + values.len()].copy_from_slice(&values);
            at += values.len();
        }
        Ok(())
    }

    /// Loads every parameter from a flat blob (length [`ParamSet::len`]).
    pub fn read_flat(&self, blob: &[f32]) -> candle_core::Result<()> {
        if blob.len() != self.len() {
            candle_core::bail!(
                "weights blob has {} floats, the network has {}",
                blob.len(),
                self.len()
            );
        }
        let mut at = 0;
        for v in &self.vars {
            let n = v.elem_count();
            v.set(&Tensor::from_slice(
                &blob[at..at + n],
                v.shape(),
                v.device(),
            )?)?;
            at += n;
        }
        Ok(())
    }
}

/// Orthogonal initialization (Saxe et al. 2014, as the MAPPO reference does it), from a seeded
/// generator so two processes that build the same network from one seed hold the same weights.
///
/// For a (rows, cols) weight: draw a Gaussian matrix of max × min(rows, cols), take its thin QR
/// with faer, fix the signs so R's diagonal is positive (which makes the result uniformly
/// distributed over orthogonal matrices), transpose when rows < cols, and scale by the gain. Then
/// W Wᵀ = gain² I when rows ≤ cols, and Wᵀ W = gain² I otherwise.
struct Init {
    rng: Pcg64Mcg,
    device: Device,
}

/// Gain of the hidden layers (ReLU): √2.
const HIDDEN_GAIN: f64 = std::f64::consts::SQRT_2;
/// Gain of the policy head: 0.01, so the initial policy is close to uniform (MAPPO reference).
const POLICY_HEAD_GAIN: f64 = 0.01;
/// Gain of the value head and of the GRU: 1.
const UNIT_GAIN: f64 = 1.0;

impl Init {
    fn orthogonal(&mut self, rows: usize, cols: usize, gain: f64) -> candle_core::Result<Tensor> {
        let (tall, short) = (rows.max(cols), rows.min(cols));
        let gaussian = faer::Mat::<f64>::from_fn(tall, short, |_, _| {
            self.rng.sample(rand_distr::StandardNormal)
        });
        let qr = gaussian.qr();
        let q = qr.compute_thin_Q();
        let r = qr.thin_R();
        let value = |i: usize, j: usize| {
            // Element (i, j) of the (rows, cols) result, from the tall × short Q.
            let (a, b) = if rows >= cols { (i, j) } else { (j, i) };
            let sign = if r[(b, b)] < 0.0 { -1.0 } else { 1.0 };
            (gain * sign * q[(a, b)]) as f32
        };
        let values: Vec<f32> = (0..rows * cols)
            .map(|k| value(k / cols, k % cols))
            .collect();
        Tensor::from_vec(values, (rows, cols), &self.device)
    }

    fn constant(&self, shape: &[usize], value: f32) -> candle_core::Result<Tensor> {
        Tensor::full(value, shape, &self.device)
    }
}

/// One recurrent network: its parameters and the op that runs it.
struct RecurrentNet {
    /// In blob order, which is the op's (`NetworkShape::parameter_sizes`).
    parameters: Vec<Tensor>,
    network: Network,
}

/// Adds a network's parameters to the [`ParamSet`] in blob order, each named after its layer.
struct Builder<'a> {
    params: &'a mut ParamSet,
    init: &'a mut Init,
    name: &'a str,
    parameters: Vec<Tensor>,
}

impl Builder<'_> {
    fn add(&mut self, suffix: String, init: Tensor) -> candle_core::Result<()> {
        let name = format!("{}.{suffix}", self.name);
        self.parameters.push(self.params.add(name, init)?);
        Ok(())
    }

    /// A Linear layer (inp → out): orthogonal weight of the given gain, zero bias.
    fn linear(
        &mut self,
        layer: &str,
        (inp, out): (usize, usize),
        gain: f64,
    ) -> candle_core::Result<()> {
        let weight = self.init.orthogonal(out, inp, gain)?;
        self.add(format!("{layer}.weight"), weight)?;
        let bias = self.init.constant(&[out], 0.0)?;
        self.add(format!("{layer}.bias"), bias)
    }

    /// A LayerNorm of `width`: gain 1, bias 0.
    fn layer_norm(&mut self, layer: &str, width: usize) -> candle_core::Result<()> {
        let gain = self.init.constant(&[width], 1.0)?;
        self.add(format!("{layer}.weight"), gain)?;
        let bias = self.init.constant(&[width], 0.0)?;
        self.add(format!("{layer}.bias"), bias)
    }
}

impl RecurrentNet {
    fn new(
        params: &mut ParamSet,
        init: &mut Init,
        name: &str,
        input_scale: &[f32],
        out: usize,
        head_gain: f64,
    ) -> candle_core::Result<Self> {
        let inp = input_scale.len();
        let mut b = Builder {
            params,
            init,
            name,
            parameters: Vec::new(),
        };
        b.layer_norm("input_norm", inp)?;
        let mut width = inp;
        for k in 0..HIDDEN_LAYERS {
            b.linear(&format!("layers.{k}.linear"), (width, HIDDEN), HIDDEN_GAIN)?;
            b.layer_norm(&format!("layers.{k}.norm"), HIDDEN)?;
            width = HIDDEN;
        }
        b.linear("gru.input", (HIDDEN, 3 * HIDDEN), UNIT_GAIN)?;
        b.linear("gru.recurrent", (HIDDEN, 3 * HIDDEN), UNIT_GAIN)?;
        b.layer_norm("gru_norm", HIDDEN)?;
        b.linear("head", (HIDDEN, out), head_gain)?;
        let shape = NetworkShape {
            inputs: inp,
            hidden: HIDDEN,
            outputs: out,
        };
        let sizes: Vec<usize> = b.parameters.iter().map(Tensor::elem_count).collect();
        if sizes != shape.parameter_sizes() {
            candle_core::bail!(
                "{name}: parameters of sizes {sizes:?}, the network op reads {:?}",
                shape.parameter_sizes()
            );
        }
        Ok(RecurrentNet {
            parameters: b.parameters,
            network: Network::new(shape, input_scale, LAYER_NORM_EPS)?,
        })
    }

    /// `steps` steps of a batch of sequences, time-major: `x` is (steps·batch, in) with row
    /// t·batch + b for step t of sequence b, `h0` (batch, 64) the states before step 0, `masks`
    /// (steps·batch, 1), 0 where an episode starts (the state is reset before that step).
    /// Returns the outputs (steps·batch, out) and the GRU state after every step
    /// (steps·batch, 64), in the same row order. Inference: the parameters enter detached, so
    /// candle records no graph and the op keeps none of its buffers.
    fn sequence(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<[Tensor; 2]> {
        check_rows(x, h0, steps)?;
        let parameters = self.flat_parameters()?.detach();
        let (outputs, states) = self.network.sequence(x, h0, &parameters, masks)?;
        Ok([outputs, states])
    }

    /// The outputs of the same pass, carrying the gradient of every parameter: a training
    /// pass, which needs no states.
    fn training_outputs(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<[Tensor; 1]> {
        check_rows(x, h0, steps)?;
        Ok([self
            .network
            .outputs(x, h0, &self.flat_parameters()?, masks)?])
    }

    /// The parameters as the op's one flat tensor, in blob order.
    fn flat_parameters(&self) -> candle_core::Result<Tensor> {
        let flat = self
            .parameters
            .iter()
            .map(Tensor::flatten_all)
            .collect::<candle_core::Result<Vec<_>>>()?;
        Tensor::cat(&flat, 0)
    }
}

/// `x` holds `steps` steps of the `h0.dim(0)` sequences.
fn check_rows(x: &Tensor, h0: &Tensor, steps: usize) -> candle_core::Result<()> {
    let batch = h0.dim(0)?;
    if x.dim(0)? != steps * batch {
        candle_core::bail!(
            "a sequence of {steps} steps of {batch} sequences needs {} rows, got {}",
            steps * batch,
            x.dim(0)?
        );
    }
    Ok(())
}

/// Whether all agents share one actor and one critic (parameter sharing, the MAPPO default) or
/// each agent slot has its own pair (separated policies, which the paper needs for asymmetric
/// formations, where agents are not interchangeable).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sharing {
    Shared,
    /// One actor and one critic per slot; parameters `actor.{slot}.…`, `critic.{slot}.…`.
    PerAgent {
        slots: usize,
    },
}

/// The actor (decentralized policy on one agent's observation) and the centralized critic.
///
/// Rows of every batch are agent slots fastest (`env · N_max + slot`, the chunk layout), so with
/// separated policies slot i's rows are every N_max-th, from i.
pub struct ActorCritic {
    pub shape: PolicyShape,
    pub sharing: Sharing,
    actors: Vec<RecurrentNet>,
    critics: Vec<RecurrentNet>,
    pub params: ParamSet,
    pub device: Device,
}

impl ActorCritic {
    /// A freshly initialized pair for a scenario, deterministic in `seed`.
    pub fn for_scenario(
        params: &WorldParams,
        per_agent: bool,
        seed: u64,
    ) -> candle_core::Result<Self> {
        let sharing = if per_agent {
            Sharing::PerAgent {
                slots: params.layout.slots(),
            }
        } else {
            Sharing::Shared
        };
        Self::new(
            PolicyShape::of(params),
            &InputScales::of(params),
            sharing,
            seed,
        )
    }

    /// A freshly initialized pair, deterministic in `seed`.
    pub fn new(
        shape: PolicyShape,
        scales: &InputScales,
        sharing: Sharing,
        seed: u64,
    ) -> candle_core::Result<Self> {
        if scales.obs.len() != shape.obs_width || scales.shared.len() != shape.shared_width {
            candle_core::bail!(
                "input scales of widths {}/{} for observations of widths {}/{}",
                scales.obs.len(),
                scales.shared.len(),
                shape.obs_width,
                shape.shared_width
            );
        }
        let device = Device::Cpu;
        let mut init = Init {
            rng: Pcg64Mcg::seed_from_u64(seed),
            device: device.clone(),
        };
        let mut params = ParamSet::default();
        let names = |net: &str| -> Vec<String> {
            match sharing {
                Sharing::Shared => vec![net.to_string()],
                Sharing::PerAgent { slots } => (0..slots).map(|i| format!("{net}.{i}")).collect(),
            }
        };
        let mut build = |name: &String, input: &[f32], out: usize, gain: f64| {
            RecurrentNet::new(&mut params, &mut init, name, input, out, gain)
        };
        let actors = names("actor")
            .iter()
            .map(|n| build(n, &scales.obs, shape.actions, POLICY_HEAD_GAIN))
            .collect::<candle_core::Result<_>>()?;
        let critics = names("critic")
            .iter()
            .map(|n| build(n, &scales.shared, 1, UNIT_GAIN))
            .collect::<candle_core::Result<_>>()?;
        Ok(ActorCritic {
            shape,
            sharing,
            actors,
            critics,
            params,
            device,
        })
    }

    /// Critics: 1, or one per slot.
    pub fn critics(&self) -> usize {
        self.critics.len()
    }

    /// The actor over `steps` steps of a batch ([`RecurrentNet::sequence`]): logits and states,
    /// for inference (no gradient).
    pub fn actor_sequence(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        inference(&self.actors, x, h0, masks, steps)
    }

    /// The critic likewise: values (normalized, see [`ValueScale`]) and states.
    pub fn critic_sequence(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        inference(&self.critics, x, h0, masks, steps)
    }

    /// The actor's logits over the same inputs, carrying the gradient of its parameters: for
    /// training.
    pub fn actor_training(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<Tensor> {
        training(&self.actors, x, h0, masks, steps)
    }

    /// The critic's values likewise.
    pub fn critic_training(
        &self,
        x: &Tensor,
        h0: &Tensor,
        masks: &Tensor,
        steps: usize,
    ) -> candle_core::Result<Tensor> {
        training(&self.critics, x, h0, masks, steps)
    }

    /// A (rows, width) tensor from a row-major slice.
    pub fn batch(&self, data: &[f32], rows: usize) -> candle_core::Result<Tensor> {
        Tensor::from_slice(data, (rows, data.len() / rows.max(1)), &self.device)
    }

    /// (rows, 1) episode masks: 0.0 where `reset` is set.
    pub fn masks(&self, reset: &[bool]) -> candle_core::Result<Tensor> {
        let m: Vec<f32> = reset.iter().map(|&r| if r { 0.0 } else { 1.0 }).collect();
        Tensor::from_vec(m, (reset.len(), 1), &self.device)
    }
}

/// [`RecurrentNet::sequence`] of `nets` (one, or one per slot): outputs and states.
fn inference(
    nets: &[RecurrentNet],
    x: &Tensor,
    h0: &Tensor,
    masks: &Tensor,
    steps: usize,
) -> candle_core::Result<(Tensor, Tensor)> {
    let [outputs, states] = per_slot(nets, x, h0, masks, |net, x, h0, m| {
        net.sequence(x, h0, m, steps)
    })?;
    Ok((outputs, states))
}

/// [`RecurrentNet::training_outputs`] of `nets`.
fn training(
    nets: &[RecurrentNet],
    x: &Tensor,
    h0: &Tensor,
    masks: &Tensor,
    steps: usize,
) -> candle_core::Result<Tensor> {
    let [outputs] = per_slot(nets, x, h0, masks, |net, x, h0, m| {
        net.training_outputs(x, h0, m, steps)
    })?;
    Ok(outputs)
}

/// Runs `nets` over a batch with `run` (a pass giving `N` tensors of one row per batch row):
/// the one shared net over all rows, or net i over slot i's rows (every `nets.len()`-th),
/// reassembled in the batch's row order.
fn per_slot<const N: usize>(
    nets: &[RecurrentNet],
    x: &Tensor,
    h0: &Tensor,
    masks: &Tensor,
    run: impl Fn(&RecurrentNet, &Tensor, &Tensor, &Tensor) -> candle_core::Result<[Tensor; N]>,
) -> candle_core::Result<[Tensor; N]> {
    if let [net] = nets {
        return run(net, x, h0, masks);
    }
    let n = nets.len();
    let slot = |t: &Tensor, i: usize| -> candle_core::Result<Tensor> {
        let (rows, width) = t.dims2()?;
        t.reshape((rows / n, n, width))?
            .narrow(1, i, 1)?
            .squeeze(1)?
            .contiguous()
    };
    let mut parts: [Vec<Tensor>; N] = std::array::from_fn(|_| Vec::with_capacity(n));
    for (i, net) in nets.iter().enumerate() {
        let outputs = run(net, &slot(x, i)?, &slot(h0, i)?, &slot(masks, i)?)?;
        for (part, output) in parts.iter_mut().zip(outputs) {
            part.push(output);
        }
    }
    let mut joined = Vec::with_capacity(N);
    for part in parts {
        let (rows, width) = part[0].dims2()?;
        joined.push(Tensor::stack(&part, 1)?.reshape((rows * n, width))?);
    }
    joined
        .try_into()
        .map_err(|_| candle_core::Error::Msg("per-slot pass: a part went missing".into()))
}

/// How the critic's output maps to a value in reward units: v = std · output + mean. The learner
/// normalizes value targets (PopArt); the actors report values un-normalized, so the learner can
/// bootstrap and compute advantages from a chunk alone. In a weights message this is the
/// normalizer section: `[mean, std]`, or empty for the identity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValueScale {
    pub mean: f32,
    pub std: f32,
}

impl Default for ValueScale {
    fn default() -> Self {
        ValueScale {
            mean: 0.0,
            std: 1.0,
        }
    }
}

impl ValueScale {
    /// Floats of the normalizer section of a weights message.
    pub const FLOATS: usize = 2;

    /// The section's floats.
    pub fn to_normalizer(self) -> [f32; Self::FLOATS] {
        [self.mean, self.std]
    }

    /// Reads a normalizer section; the error says what is wrong with it.
    pub fn from_normalizer(section: &[f32]) -> Result<Self, String> {
        match *section {
            [] => Ok(ValueScale::default()),
            [mean, std] if mean.is_finite() && std.is_finite() && std > 0.0 => {
                Ok(ValueScale { mean, std })
            }
            [mean, std] => Err(format!(
                "value normalizer (mean {mean}, std {std}) must be finite with std > 0"
            )),
            _ => Err(format!(
                "value normalizer has {} floats, expected 0 or {}",
                section.len(),
                Self::FLOATS
            )),
        }
    }

    /// Un-normalizes critic outputs in place.
    pub fn apply(self, outputs: &mut [f32]) {
        for v in outputs {
            *v = self.std * *v + self.mean;
        }
    }
}

/// Log-probabilities over actions from logits (rows, actions).
pub fn log_softmax(logits: &Tensor) -> candle_core::Result<Tensor> {
    candle_nn::ops::log_softmax(logits, D::Minus1)
}

/// Samples one action per row from log-probabilities, returning (action, its log-probability).
pub fn sample_actions(
    log_probs: &[f32],
    actions: usize,
    rng: &mut Pcg64Mcg,
    out_actions: &mut [u32],
    out_log_probs: &mut [f32],
) {
    for (row, lp) in log_probs.chunks_exact(actions).enumerate() {
        let u: f32 = rng.random();
        let mut acc = 0.0;
        let mut chosen = actions - 1;
        for (k, &l) in lp.iter().enumerate() {
            acc += l.exp();
            if u < acc {
                chosen = k;
                break;
            }
        }
        out_actions[row] = chosen as u32;
        out_log_probs[row] = lp[chosen];
    }
}

/// The index of the largest of `xs` (the first of equals): the most probable action of a row
/// of log-probabilities.
pub fn argmax(xs: &[f32]) -> usize {
    xs.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (k, &x)| {
            if x > best.1 { (k, x) } else { best }
        })
        .0
}

/// Zeros of shape (rows, HIDDEN), the state at an episode start.
pub fn zero_state(rows: usize, device: &Device) -> candle_core::Result<Tensor> {
    Tensor::zeros((rows, HIDDEN), DType::F32, device)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPE: PolicyShape = PolicyShape {
        obs_width: 18,
        shared_width: 72,
        actions: 7,
    };

    fn unit_scales() -> InputScales {
        InputScales {
            obs: vec![1.0; 18],
            shared: vec![1.0; 72],
        }
    }

    /// W Wᵀ (rows ≤ cols) or Wᵀ W (rows > cols), which orthogonal init makes gain² I.
    fn gram(w: &Tensor) -> Vec<Vec<f32>> {
        let (rows, cols) = w.dims2().unwrap();
        let w = if rows <= cols {
            w.clone()
        } else {
            w.t().unwrap()
        };
        w.matmul(&w.t().unwrap()).unwrap().to_vec2::<f32>().unwrap()
    }

    #[test]
    fn weights_are_orthogonal_with_the_reference_gains_and_biases_are_zero() {
        let sut = ActorCritic::new(SHAPE, &unit_scales(), Sharing::Shared, 3).unwrap();
        let mut checked = 0;
        for (name, var) in sut.params.names().iter().zip(sut.params.vars()) {
            let t = var.as_tensor();
            if name.ends_with("linear.weight")
                || name.contains("gru.") && name.ends_with(".weight")
                || name.ends_with("head.weight")
            {
                let gain: f32 = if name.contains("layers.") {
                    2f32.sqrt()
                } else if name == "actor.head.weight" {
                    0.01
                } else {
                    1.0
                };
                for (i, row) in gram(t).iter().enumerate() {
                    for (j, &x) in row.iter().enumerate() {
                        let expected = if i == j { gain * gain } else { 0.0 };
                        assert!(
                            (x - expected).abs() < 1e-4 * gain * gain.max(1.0) + 1e-6,
                            "{name}: ({i},{j}) = {x}"
                        );
                    }
                }
                checked += 1;
            } else if name.ends_with(".bias") && !name.contains("norm") {
                assert!(
                    t.flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .all(|&b| b == 0.0),
                    "{name}"
                );
            }
        }
        // Per network: 3 hidden layers, 2 GRU matrices, 1 head.
        assert_eq!(checked, 12);
    }

    #[test]
    fn the_same_seed_builds_the_same_network() {
        let (a, b) = (
            ActorCritic::new(SHAPE, &unit_scales(), Sharing::Shared, 5).unwrap(),
            ActorCritic::new(SHAPE, &unit_scales(), Sharing::Shared, 5).unwrap(),
        );
        let (mut wa, mut wb) = (vec![0.0; a.params.len()], vec![0.0; b.params.len()]);
        a.params.write_flat(&mut wa).unwrap();
        b.params.write_flat(&mut wb).unwrap();
        assert_eq!(wa, wb);
    }

    #[test]
    fn inference_records_no_graph_and_training_reaches_every_parameter() {
        for sharing in [Sharing::Shared, Sharing::PerAgent { slots: 2 }] {
            let net = ActorCritic::new(SHAPE, &unit_scales(), sharing, 4).unwrap();
            let dev = &Device::Cpu;
            let (steps, batch) = (3, 4);
            let rows = steps * batch;
            let x = Tensor::randn(0f32, 1.0, (rows, 18), dev).unwrap();
            let shared = Tensor::randn(0f32, 1.0, (rows, 72), dev).unwrap();
            let h0 = Tensor::randn(0f32, 1.0, (batch, HIDDEN), dev).unwrap();
            let masks = Tensor::ones((rows, 1), DType::F32, dev).unwrap();
            let (logits, states) = net.actor_sequence(&x, &h0, &masks, steps).unwrap();
            let (values, _) = net.critic_sequence(&shared, &h0, &masks, steps).unwrap();
            for t in [&logits, &states, &values] {
                assert!(!t.track_op(), "{sharing:?}: inference recorded a graph");
            }
            let trained = [
                (
                    "actor",
                    logits,
                    net.actor_training(&x, &h0, &masks, steps).unwrap(),
                ),
                (
                    "critic",
                    values,
                    net.critic_training(&shared, &h0, &masks, steps).unwrap(),
                ),
            ];
            for (network, inferred, trained) in trained {
                let difference = (&inferred - &trained).unwrap().abs().unwrap();
                let largest = difference.max_all().unwrap().to_scalar::<f32>().unwrap();
                assert_eq!(largest, 0.0, "{sharing:?}: {network} outputs differ");
                let grads = trained
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                for (name, var) in net.params.names().iter().zip(net.params.vars()) {
                    if name.starts_with(network) {
                        assert!(grads.get(var.as_tensor()).is_some(), "{sharing:?}: {name}");
                    }
                }
            }
        }
    }

    #[test]
    fn separated_policies_run_each_slot_through_its_own_network() {
        let slots = 4;
        let shared = ActorCritic::new(SHAPE, &unit_scales(), Sharing::Shared, 1).unwrap();
        let per = ActorCritic::new(SHAPE, &unit_scales(), Sharing::PerAgent { slots }, 2).unwrap();
        // Every slot's network a copy of the shared one: the outputs must be the shared ones.
        for (name, var) in per.params.names().iter().zip(per.params.vars()) {
            let (net, rest) = name.split_once('.').unwrap();
            let (_, layer) = rest.split_once('.').unwrap();
            var.set(
                shared
                    .params
                    .var(&format!("{net}.{layer}"))
                    .unwrap()
                    .as_tensor(),
            )
            .unwrap();
        }
        let dev = &Device::Cpu;
        let (steps, batch) = (3, 2 * slots);
        let x = Tensor::randn(0f32, 1.0, (steps * batch, 18), dev).unwrap();
        let h0 = Tensor::randn(0f32, 1.0, (batch, HIDDEN), dev).unwrap();
        let masks = Tensor::ones((steps * batch, 1), DType::F32, dev).unwrap();
        let rows = |t: &Tensor| t.to_vec2::<f32>().unwrap();
        let (a, _) = shared.actor_sequence(&x, &h0, &masks, steps).unwrap();
        let (b, _) = per.actor_sequence(&x, &h0, &masks, steps).unwrap();
        for (ra, rb) in rows(&a).iter().zip(&rows(&b)) {
            for (u, v) in ra.iter().zip(rb) {
                assert!((u - v).abs() < 1e-5, "{u} vs {v}");
            }
        }
        // Changing slot 1's head changes exactly the rows of slot 1.
        let head = per.params.var("actor.1.head.bias").unwrap();
        head.set(&(head.as_tensor() + 1.0).unwrap()).unwrap();
        let (c, _) = per.actor_sequence(&x, &h0, &masks, steps).unwrap();
        for (row, (rb, rc)) in rows(&b).iter().zip(&rows(&c)).enumerate() {
            let moved = rb.iter().zip(rc).any(|(u, v)| (u - v).abs() > 0.5);
            assert_eq!(moved, row % slots == 1, "row {row}");
        }
    }
}
