//! Recurrent MAPPO (Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative
//! Multi-Agent Games"), as the paper trains its formation policies (§IV-A): one update, top to
//! bottom.
//!
//! 1. **Advantages** (`gae`): per agent row of every chunk, with the values the actors stored;
//!    a time-limit truncation bootstraps from the final observation's value, an arrival and an
//!    agent's departure end its return.
//! 2. **Value normalization** (`popart`): the batch's targets update (μ, σ); PopArt rescales the
//!    critic's head so its predictions are preserved.
//! 3. **Recurrent data chunks** (`sequences`): every rollout chunk of T steps is cut into T / L
//!    sequences of L = `data_chunk_length` steps, each starting from the GRU state the behaviour
//!    policy had there. Masks reset the state at episode starts.
//! 4. **Epochs**: `epochs` passes over the batch, in `minibatches` random groups of sequences,
//!    each minimizing
//!    L = −E[min(ρ Â, clip(ρ, 1 ± ε) Â)] − c_H E[H(π)] + c_V E[max(ℓ(G̃ − V), ℓ(G̃ − V_clip))],
//!    ρ = π(a|o) / π_old(a|o), Â advantages normalized over the acting samples, G̃ = (G − μ) / σ,
//!    V_clip = Ṽ_old + clip(V − Ṽ_old, ±ε), ℓ the Huber loss of width δ. The policy's and the
//!    entropy's expectations are means over the samples whose agent acts; the value loss's over
//!    those whose agent is present — acting, or a car frozen where it crashed, whose return goes
//!    on and whose values bootstrap it ([`sim::Presence`]) — and nothing else (death masks).
//! 5. **Gradients**: actor and critic each have their gradient clipped to a global L2 norm
//!    (PyTorch's `clip_grad_norm_`) and their own Adam, as in the reference. Their parameters
//!    are disjoint, so L splits into the actor's terms and the critic's, each backpropagated on
//!    its own — the same gradients as one backward pass of L — and with two learner threads the
//!    two halves run side by side.

use candle_core::{D, DType, Device, Tensor, Var};
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::time::Instant;

use actors::policy::{ActorCritic, log_softmax};
use shm_schema::rollout_chunk::ChunkView;
use sim::Presence;

use crate::algo::error::ConfigError;
use crate::algo::gae;
use crate::algo::optim::{Adam, AdamConfig, clip_factor, gradient_norm};
use crate::algo::popart::{ValueNormalization, ValueNormalizer};
use crate::algo::sequences::{Network, SequenceLayout, episode_masks, start_states};

/// The hyperparameters of MAPPO. Defaults: the paper (§IV-A) where it states a value, otherwise
/// the MAPPO reference implementation's (`on-policy`, `config.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappoConfig {
    /// Discount γ. (default 0.99: reference.)
    pub gamma: f32,
    /// GAE λ. (default 0.95: reference.)
    pub gae_lambda: f32,
    /// PPO ratio clip ε, also the value clip. (default 0.2: reference.)
    pub clip: f32,
    /// Huber width δ of the value loss. (default 10: reference.)
    pub huber_delta: f32,
    /// Entropy coefficient c_H. (default 0.01: reference.)
    pub entropy_coef: f32,
    /// Value-loss coefficient c_V. (default 1: reference.)
    pub value_loss_coef: f32,
    /// PPO epochs per batch. (default 10: reference's MPE setting.)
    pub epochs: usize,
    /// Minibatches per epoch. (default 4, ours: docs/experiments/pentagon.md; the reference's
    /// MPE setting: 1.)
    pub minibatches: usize,
    /// Global gradient-norm clip, per network. (default 10: reference.)
    pub max_grad_norm: f64,
    /// Steps of a recurrent training sequence L. (default 10: reference.)
    pub data_chunk_length: usize,
    /// Adam of both networks. (default lr 1e-3, ours; the reference's: 7e-4; β1 0.9, β2 0.98,
    /// ε 1e-3: paper.)
    pub adam: AdamConfig,
    /// Value normalization. (default PopArt: paper.)
    pub value_normalization: ValueNormalization,
    /// β of the normalizer's running statistics. (default 0.99999: reference.)
    pub normalizer_beta: f64,
    /// One actor and one critic per agent slot instead of one shared by all. (default false:
    /// parameter sharing, the reference's default; the paper separates them for asymmetric
    /// formations.)
    pub per_agent_policies: bool,
    /// The run's first this many iterations train only the critic; the actor stays as it
    /// started. For fine-tuning from a checkpoint whose critic is untrained (a distilled
    /// student's: `distill`): PPO's advantages from a random critic would first steer the
    /// policy by noise. (default 0: ours, training from scratch needs none.)
    pub critic_warmup_iterations: u64,
    /// Both learning rates fall linearly from `adam.lr` at the run's start to 0 at its
    /// `total_env_steps` (the reference's `use_linear_lr_decay`), set before each update from
    /// the env steps already trained. (default true, ours: the large steps early learn the
    /// task, the small steps late tighten the formation — docs/experiments/pentagon.md; the
    /// reference's: false.)
    pub linear_lr_decay: bool,
}

impl MappoConfig {
    /// The MAPPO reference's updates in the particle world (10 epochs of one minibatch at a
    /// constant learning rate), with the paper's Adam and PopArt: the setting the paper trained
    /// with. `configs/train/paper.toml` spells out where it differs from the default.
    pub fn reference() -> Self {
        MappoConfig {
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            huber_delta: 10.0,
            entropy_coef: 0.01,
            value_loss_coef: 1.0,
            epochs: 10,
            minibatches: 1,
            max_grad_norm: 10.0,
            data_chunk_length: 10,
            adam: AdamConfig::reference(),
            value_normalization: ValueNormalization::PopArt,
            normalizer_beta: 0.99999,
            per_agent_policies: false,
            critic_warmup_iterations: 0,
            linear_lr_decay: false,
        }
    }
}

/// relform's updates: the reference's, in four minibatches, with the learning rates starting at
/// 1e-3 and falling to 0 over the run.
impl Default for MappoConfig {
    fn default() -> Self {
        MappoConfig {
            minibatches: 4,
            adam: AdamConfig::default(),
            linear_lr_decay: true,
            ..MappoConfig::reference()
        }
    }
}

impl MappoConfig {
    /// Refuses values outside their domain, naming the field.
    pub fn validate(&self, chunk_steps: usize) -> Result<(), ConfigError> {
        let bad = |field: &str, value: String, why: &str| {
            Err(ConfigError::out_of_range(
                format!("mappo.{field}"),
                value,
                why,
            ))
        };
        let unit = |x: f32| (0.0..=1.0).contains(&x);
        if !unit(self.gamma) {
            return bad("gamma", self.gamma.to_string(), "must be in [0, 1]");
        }
        if !unit(self.gae_lambda) {
            return bad(
                "gae_lambda",
                self.gae_lambda.to_string(),
                "must be in [0, 1]",
            );
        }
        if !(self.clip > 0.0 && self.clip.is_finite()) {
            return bad("clip", self.clip.to_string(), "must be positive");
        }
        if !(self.huber_delta > 0.0 && self.huber_delta.is_finite()) {
            return bad(
                "huber_delta",
                self.huber_delta.to_string(),
                "must be positive",
            );
        }
        if !(self.entropy_coef >= 0.0 && self.entropy_coef.is_finite()) {
            return bad("entropy_coef", self.entropy_coef.to_string(), "must be ≥ 0");
        }
        if !(self.value_loss_coef >= 0.0 && self.value_loss_coef.is_finite()) {
            return bad(
                "value_loss_coef",
                self.value_loss_coef.to_string(),
                "must be ≥ 0",
            );
        }
        if self.epochs == 0 {
            return bad("epochs", "0".into(), "must be ≥ 1");
        }
        if self.minibatches == 0 {
            return bad("minibatches", "0".into(), "must be ≥ 1");
        }
        validate_optimizer(
            "mappo",
            &self.adam,
            self.max_grad_norm,
            self.data_chunk_length,
            chunk_steps,
        )?;
        if !(self.normalizer_beta > 0.0 && self.normalizer_beta < 1.0) {
            return bad(
                "normalizer_beta",
                self.normalizer_beta.to_string(),
                "must be in (0, 1)",
            );
        }
        Ok(())
    }
}

/// Checks the settings MAPPO and distillation share — Adam, the gradient clip and the recurrent
/// sequence length, which must divide the rollout chunk's `chunk_steps` — naming each as
/// `table.field`.
pub(crate) fn validate_optimizer(
    table: &str,
    adam: &AdamConfig,
    max_grad_norm: f64,
    data_chunk_length: usize,
    chunk_steps: usize,
) -> Result<(), ConfigError> {
    let bad = |field: &str, value: String, why: &str| {
        Err(ConfigError::out_of_range(
            format!("{table}.{field}"),
            value,
            why,
        ))
    };
    if !(max_grad_norm > 0.0 && max_grad_norm.is_finite()) {
        return bad(
            "max_grad_norm",
            max_grad_norm.to_string(),
            "must be positive",
        );
    }
    if data_chunk_length == 0 || !chunk_steps.is_multiple_of(data_chunk_length) {
        return bad(
            "data_chunk_length",
            data_chunk_length.to_string(),
            &format!("must divide the rollout chunk's {chunk_steps} steps"),
        );
    }
    if !(adam.lr > 0.0 && adam.lr.is_finite()) {
        return bad("adam.lr", adam.lr.to_string(), "must be positive");
    }
    if !((0.0..1.0).contains(&adam.beta1) && (0.0..1.0).contains(&adam.beta2)) {
        return bad(
            "adam.beta1/beta2",
            format!("{}/{}", adam.beta1, adam.beta2),
            "must be in [0, 1)",
        );
    }
    if !(adam.eps > 0.0 && adam.eps.is_finite()) {
        return bad("adam.eps", adam.eps.to_string(), "must be positive");
    }
    Ok(())
}

/// Why an update was refused.
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    #[error(
        "iteration {iteration}: {tensor} is not finite ({detail}); training stops without checkpointing this update"
    )]
    NotFinite {
        iteration: u64,
        tensor: &'static str,
        detail: String,
    },
    #[error("network: {0}")]
    Network(#[from] candle_core::Error),
}

/// What an update reports (means over its epochs and minibatches).
#[derive(Debug, Clone, Default, Serialize)]
pub struct UpdateStats {
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    /// 1 − Var(G − V_old) / Var(G) over present samples, before the update.
    pub explained_variance: f64,
    /// Pre-clip gradient norms.
    pub grad_norm_actor: f64,
    pub grad_norm_critic: f64,
    pub popart_mean: f64,
    pub popart_std: f64,
    /// Agent samples (active or not) in the batch.
    pub samples: usize,
    pub timing: UpdateTiming,
}

/// Where an update's time went, in seconds: the profile of `docs/BENCHMARKS.md`. candle runs
/// on the CPU synchronously, so a clock around each phase measures it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct UpdateTiming {
    /// GAE, the value normalizer's update and advantage normalization.
    pub gae_s: f64,
    /// Time-major sequence layouts and the recomputed GRU start states (a forward pass of both
    /// networks over the batch, without gradients).
    pub sequences_s: f64,
    /// Wall-clock seconds of all epochs' passes over the batch.
    pub passes_s: f64,
    /// Within the passes, summed over the two networks (which run side by side with two
    /// learner threads, so these can add up to more than `passes_s`): forward passes and
    /// losses, backpropagation, and gradient norms, clipping and Adam.
    pub forward_s: f64,
    pub backward_s: f64,
    pub optimizer_s: f64,
}

/// The learner's side of training: networks, optimizers, value normalizer.
pub struct Mappo {
    pub config: MappoConfig,
    pub net: ActorCritic,
    pub actor_adam: Adam,
    pub critic_adam: Adam,
    pub normalizer: ValueNormalizer,
    actor_vars: Vec<Var>,
    critic_vars: Vec<Var>,
}

/// Name prefixes of the two networks' parameters (`actors::policy`).
const ACTOR_PREFIX: &str = "actor.";
const CRITIC_PREFIX: &str = "critic.";
/// Name endings of a critic's last layer, which PopArt rescales.
const VALUE_HEAD: (&str, &str) = ("head.weight", "head.bias");

impl Mappo {
    pub fn new(config: MappoConfig, net: ActorCritic) -> candle_core::Result<Self> {
        let part = |prefix: &str| -> Vec<Var> {
            net.params
                .names()
                .iter()
                .zip(net.params.vars())
                .filter(|(n, _)| n.starts_with(prefix))
                .map(|(_, v)| v.clone())
                .collect()
        };
        let (actor_vars, critic_vars) = (part(ACTOR_PREFIX), part(CRITIC_PREFIX));
        Ok(Mappo {
            actor_adam: Adam::new(actor_vars.clone(), config.adam)?,
            critic_adam: Adam::new(critic_vars.clone(), config.adam)?,
            normalizer: ValueNormalizer::new(config.value_normalization, config.normalizer_beta),
            actor_vars,
            critic_vars,
            config,
            net,
        })
    }

    /// Sets both networks' learning rate for the next update, `trained` ∈ [0, 1) of the way
    /// through the run: `adam.lr`, or with `linear_lr_decay` `adam.lr · (1 − trained)`.
    /// Returns the rate.
    pub fn schedule_learning_rate(&mut self, trained: f64) -> f64 {
        let lr = if self.config.linear_lr_decay {
            self.config.adam.lr * (1.0 - trained)
        } else {
            self.config.adam.lr
        };
        self.actor_adam.set_learning_rate(lr);
        self.critic_adam.set_learning_rate(lr);
        lr
    }

    /// One MAPPO update on a batch of chunks; `iteration` (the run's, from 1) names it in errors
    /// and decides the critic's warm-up. The chunks are as `validate` admits them (every float
    /// finite, every index in range); a loss that turns non-finite refuses the update.
    pub fn update(
        &mut self,
        chunks: &[ChunkView<'_>],
        rng: &mut Pcg64Mcg,
        iteration: u64,
    ) -> Result<UpdateStats, UpdateError> {
        let mut timing = UpdateTiming::default();
        let batch = self.prepare(chunks, &mut timing)?;
        let c = self.config.clone();
        let mut stats = UpdateStats {
            explained_variance: batch.explained_variance,
            samples: batch.samples,
            ..UpdateStats::default()
        };
        let (mean, std) = self.normalizer.stats();
        stats.popart_mean = mean;
        stats.popart_std = std;
        let targets = self.normalizer.normalize(&batch.targets)?;
        let old_values = self.normalizer.normalize(&batch.old_values)?;

        // Minibatches are drawn in whole environments (the N_max sequences of one environment's
        // slots stay together), so separated policies find slot i at every N_max-th row.
        let slots = batch.slots;
        let mut order: Vec<usize> = (0..batch.sequences / slots).collect();
        let per_minibatch = order.len().div_ceil(c.minibatches);
        let mut passes = 0usize;
        let started = Instant::now();
        for _ in 0..c.epochs {
            if c.minibatches > 1 {
                order.shuffle(rng);
            }
            for envs in order.chunks(per_minibatch) {
                let group: Vec<usize> = envs
                    .iter()
                    .flat_map(|&e| e * slots..(e + 1) * slots)
                    .collect();
                let mb = batch.select(&group, &targets, &old_values)?;
                // Each half fills its own figures; the other's are zero.
                for pass in self.minibatch_step(&mb, iteration, &mut timing)? {
                    stats.policy_loss += pass.policy_loss;
                    stats.value_loss += pass.value_loss;
                    stats.entropy += pass.entropy;
                    stats.approx_kl += pass.approx_kl;
                    stats.clip_fraction += pass.clip_fraction;
                    stats.grad_norm_actor += pass.grad_norm_actor;
                    stats.grad_norm_critic += pass.grad_norm_critic;
                }
                passes += 1;
            }
        }
        timing.passes_s = started.elapsed().as_secs_f64();
        let n = passes as f64;
        stats.policy_loss /= n;
        stats.value_loss /= n;
        stats.entropy /= n;
        stats.approx_kl /= n;
        stats.clip_fraction /= n;
        stats.grad_norm_actor /= n;
        stats.grad_norm_critic /= n;
        stats.timing = timing;
        Ok(stats)
    }

    /// Steps 1–3: advantages, normalizer update, sequences with their start states.
    fn prepare(
        &mut self,
        chunks: &[ChunkView<'_>],
        timing: &mut UpdateTiming,
    ) -> Result<Batch, UpdateError> {
        let started = Instant::now();
        let c = &self.config;
        let device = self.net.device.clone();
        let d = chunks[0].header.dims;
        let (steps, rows) = (d.steps as usize, (d.envs * d.slots) as usize);
        let (w, sw, hidden) = (
            d.obs_width as usize,
            d.shared_width as usize,
            d.hidden as usize,
        );
        let len = c.data_chunk_length;
        let per_chunk = steps / len;
        let sequences = chunks.len() * per_chunk * rows;

        let mut advantages = Vec::with_capacity(chunks.len());
        let mut targets = Vec::with_capacity(chunks.len());
        for k in chunks {
            let (mut a, mut g) = (vec![0.0; steps * rows], vec![0.0; steps * rows]);
            let returns = gae::ChunkReturns {
                rewards: k.rewards,
                values: k.values,
                truncation_values: k.truncation_values,
                dones: k.dones,
                active: k.active,
                slots: d.slots as usize,
            };
            gae::advantages(&returns, c.gamma, c.gae_lambda, &mut a, &mut g);
            advantages.push(a);
            targets.push(g);
        }
        let masks: Vec<Vec<f32>> = chunks.iter().map(episode_masks).collect();
        let presence: Vec<&[u8]> = chunks.iter().map(|k| &k.active[..steps * rows]).collect();

        // Explained variance and the normalizer update, over present samples.
        let mut present_targets = Vec::new();
        let mut present_residuals = Vec::new();
        for (k, chunk) in chunks.iter().enumerate() {
            for i in 0..steps * rows {
                if Presence::is_present(presence[k][i]) {
                    present_targets.push(targets[k][i]);
                    present_residuals.push(targets[k][i] - chunk.values[i]);
                }
            }
        }
        // 0 when the targets do not vary (nothing to explain), so the metric stays a number.
        let target_variance = variance(&present_targets);
        let explained_variance = if target_variance > 0.0 {
            1.0 - variance(&present_residuals) / target_variance
        } else {
            0.0
        };
        let heads = Self::value_heads(&self.net.params);
        if heads.len() != self.net.critics() {
            return Err(candle_core::Error::Msg(format!(
                "found {} value heads for {} critics",
                heads.len(),
                self.net.critics()
            ))
            .into());
        }
        self.normalizer.update(&present_targets, &heads)?;

        // Advantages normalized over acting samples only.
        let acting_adv: Vec<f32> = advantages
            .iter()
            .zip(&presence)
            .flat_map(|(a, m)| {
                a.iter()
                    .zip(m.iter())
                    .filter(|(_, m)| Presence::acts(**m))
                    .map(|(a, _)| *a)
            })
            .collect();
        let (adv_mean, adv_std) = (mean(&acting_adv), variance(&acting_adv).sqrt());
        for a in advantages.iter_mut().flatten() {
            *a = ((*a as f64 - adv_mean) / (adv_std + 1e-5)) as f32;
        }

        timing.gae_s += started.elapsed().as_secs_f64();
        let started = Instant::now();

        // Start states of every sequence: the stored one at step 0, recomputed at kL.
        let actor_h0 = start_states(
            &self.net,
            Network::Actor,
            chunks.iter().zip(&masks),
            len,
            &device,
        )?;
        let critic_h0 = start_states(
            &self.net,
            Network::Critic,
            chunks.iter().zip(&masks),
            len,
            &device,
        )?;

        // Time-major (L, sequences) layouts, sequences ordered (k, chunk, row).
        let layout = SequenceLayout {
            len,
            per_chunk,
            rows,
        };
        let owned = |v: &[Vec<f32>]| -> Vec<f32> {
            layout.time_major(&v.iter().map(Vec::as_slice).collect::<Vec<_>>(), 1)
        };
        let n = len * sequences;
        let column = |v: Vec<f32>| Tensor::from_vec(v, (n, 1), &device);
        let obs = layout.time_major(&chunks.iter().map(|k| k.obs).collect::<Vec<_>>(), w);
        let shared =
            layout.time_major(&chunks.iter().map(|k| k.shared_obs).collect::<Vec<_>>(), sw);
        let actions: Vec<Vec<f32>> = chunks
            .iter()
            .map(|k| k.actions.iter().map(|&a| a as f32).collect())
            .collect();
        let mask = |keep: &dyn Fn(u8) -> bool| -> Vec<f32> {
            let per_chunk: Vec<Vec<f32>> = presence
                .iter()
                .map(|m| m.iter().map(|&p| keep(p) as u8 as f32).collect())
                .collect();
            owned(&per_chunk)
        };
        let batch = Batch {
            device: device.clone(),
            slots: d.slots as usize,
            steps: len,
            sequences,
            samples: n,
            explained_variance,
            obs: Tensor::from_vec(obs, (n, w), &device)?,
            shared_obs: Tensor::from_vec(shared, (n, sw), &device)?,
            actions: column(owned(&actions))?.to_dtype(DType::U32)?,
            old_log_probs: column(
                layout.time_major(&chunks.iter().map(|k| k.log_probs).collect::<Vec<_>>(), 1),
            )?,
            old_values: column(
                layout.time_major(&chunks.iter().map(|k| k.values).collect::<Vec<_>>(), 1),
            )?,
            targets: column(owned(&targets))?,
            advantages: column(owned(&advantages))?,
            masks: column(owned(&masks))?,
            acting: column(mask(&Presence::acts))?,
            present: column(mask(&Presence::is_present))?,
            actor_h0: Tensor::from_vec(actor_h0, (sequences, hidden), &device)?,
            critic_h0: Tensor::from_vec(critic_h0, (sequences, hidden), &device)?,
        };
        timing.sequences_s += started.elapsed().as_secs_f64();
        Ok(batch)
    }

    /// Steps 4–5 on one minibatch, in two halves: the actor's (policy loss and entropy) and the
    /// critic's (value loss). Their parameters are disjoint, so each half backpropagates its own
    /// loss and steps its own Adam — the gradients are those of the summed loss — and with two
    /// learner threads (rayon's pool) the halves run side by side.
    fn minibatch_step(
        &mut self,
        mb: &Minibatch,
        iteration: u64,
        timing: &mut UpdateTiming,
    ) -> Result<[Pass; 2], UpdateError> {
        let Mappo {
            config,
            net,
            actor_adam,
            critic_adam,
            actor_vars,
            critic_vars,
            ..
        } = self;
        let (config, net) = (&*config, &*net);
        let critic_only = iteration <= config.critic_warmup_iterations;
        let (actor, critic) = rayon::join(
            || {
                if critic_only {
                    Ok(Default::default())
                } else {
                    Half::Actor.step(config, net, actor_adam, actor_vars, mb, iteration)
                }
            },
            || Half::Critic.step(config, net, critic_adam, critic_vars, mb, iteration),
        );
        let halves = [actor?, critic?];
        for (_, half) in &halves {
            timing.forward_s += half.forward_s;
            timing.backward_s += half.backward_s;
            timing.optimizer_s += half.optimizer_s;
        }
        Ok(halves.map(|(pass, _)| pass))
    }

    /// Every critic's (head weight, head bias): one, or one per slot with separated policies.
    fn value_heads(p: &actors::policy::ParamSet) -> Vec<(&Var, &Var)> {
        let critic = |n: &&String| n.starts_with(CRITIC_PREFIX);
        let weights = p
            .names()
            .iter()
            .filter(critic)
            .filter(|n| n.ends_with(VALUE_HEAD.0));
        let biases = p
            .names()
            .iter()
            .filter(critic)
            .filter(|n| n.ends_with(VALUE_HEAD.1));
        weights
            .zip(biases)
            .filter_map(|(w, b)| Some((p.var(w)?, p.var(b)?)))
            .collect()
    }

    /// The weights message's normalizer section.
    pub fn normalizer_section(&self) -> [f32; actors::policy::ValueScale::FLOATS] {
        self.normalizer.scale().to_normalizer()
    }
}

/// Huber loss of width δ, elementwise: ½x² for |x| ≤ δ, δ(|x| − ½δ) beyond.
fn huber(x: &Tensor, delta: f64) -> candle_core::Result<Tensor> {
    let abs = x.abs()?;
    let inner = abs.clamp(0.0, delta)?;
    // ½ min(|x|, δ)² + δ (|x| − min(|x|, δ))
    (inner.sqr()? * 0.5)? + ((abs - &inner)? * delta)?
}

/// The whole batch, time-major.
struct Batch {
    device: Device,
    /// N_max: sequences of one environment's slots are consecutive.
    slots: usize,
    steps: usize,
    sequences: usize,
    samples: usize,
    explained_variance: f64,
    obs: Tensor,
    shared_obs: Tensor,
    actions: Tensor,
    old_log_probs: Tensor,
    /// Un-normalized, as the actors stored them.
    old_values: Tensor,
    /// Un-normalized value targets.
    targets: Tensor,
    advantages: Tensor,
    masks: Tensor,
    /// 1 where the sample's agent acts: what the policy's terms average over.
    acting: Tensor,
    /// 1 where the sample's agent is present (acting or frozen): what the value loss averages
    /// over.
    present: Tensor,
    actor_h0: Tensor,
    critic_h0: Tensor,
}

/// A group of sequences, with normalized targets and old values.
struct Minibatch {
    steps: usize,
    obs: Tensor,
    shared_obs: Tensor,
    actions: Tensor,
    old_log_probs: Tensor,
    old_values: Tensor,
    targets: Tensor,
    advantages: Tensor,
    masks: Tensor,
    acting: Tensor,
    present: Tensor,
    /// The samples each mask keeps (at least 1, so a mean over none is 0).
    acting_count: f64,
    present_count: f64,
    actor_h0: Tensor,
    critic_h0: Tensor,
}

impl Batch {
    /// The sequences `group` (all of them: no copy), with the normalized columns.
    fn select(
        &self,
        group: &[usize],
        targets: &Tensor,
        old_values: &Tensor,
    ) -> candle_core::Result<Minibatch> {
        // Row indices of the group's sequences, at every step and at the start; none when the
        // group is the whole batch, which is then shared, not copied.
        let (rows, starts) = if group.len() == self.sequences {
            (None, None)
        } else {
            let rows: Vec<u32> = (0..self.steps)
                .flat_map(|t| group.iter().map(move |&s| (t * self.sequences + s) as u32))
                .collect();
            let starts: Vec<u32> = group.iter().map(|&s| s as u32).collect();
            (
                Some(Tensor::from_vec(
                    rows,
                    group.len() * self.steps,
                    &self.device,
                )?),
                Some(Tensor::from_vec(starts, group.len(), &self.device)?),
            )
        };
        let pick = |t: &Tensor, by: &Option<Tensor>| match by {
            None => Ok(t.clone()),
            Some(index) => t.index_select(index, 0),
        };
        let (acting, present) = (pick(&self.acting, &rows)?, pick(&self.present, &rows)?);
        let count = |m: &Tensor| -> candle_core::Result<f64> {
            Ok(m.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)
        };
        Ok(Minibatch {
            steps: self.steps,
            obs: pick(&self.obs, &rows)?,
            shared_obs: pick(&self.shared_obs, &rows)?,
            actions: pick(&self.actions, &rows)?,
            old_log_probs: pick(&self.old_log_probs, &rows)?,
            old_values: pick(old_values, &rows)?,
            targets: pick(targets, &rows)?,
            advantages: pick(&self.advantages, &rows)?,
            masks: pick(&self.masks, &rows)?,
            acting_count: count(&acting)?,
            present_count: count(&present)?,
            acting,
            present,
            actor_h0: pick(&self.actor_h0, &starts)?,
            critic_h0: pick(&self.critic_h0, &starts)?,
        })
    }
}

/// One minibatch's figures.
#[derive(Default)]
struct Pass {
    policy_loss: f64,
    value_loss: f64,
    entropy: f64,
    approx_kl: f64,
    clip_fraction: f64,
    grad_norm_actor: f64,
    grad_norm_critic: f64,
}

/// One network's share of a minibatch step.
#[derive(Clone, Copy)]
enum Half {
    Actor,
    Critic,
}

impl Half {
    /// The half's figures (the other half's fields left at zero) and its time by phase.
    fn step(
        self,
        c: &MappoConfig,
        net: &ActorCritic,
        adam: &mut Adam,
        vars: &[Var],
        mb: &Minibatch,
        iteration: u64,
    ) -> Result<(Pass, UpdateTiming), UpdateError> {
        let mut timing = UpdateTiming::default();
        let mut pass = Pass::default();
        let started = Instant::now();
        let eps = c.clip as f64;
        // The mean of x over the samples a mask keeps.
        let masked_mean = |x: &Tensor, (mask, n): (&Tensor, f64)| -> candle_core::Result<Tensor> {
            (x * mask)?.sum_all()? / n
        };
        let (acting, present) = (
            (&mb.acting, mb.acting_count),
            (&mb.present, mb.present_count),
        );
        let scalar = |t: &Tensor| t.to_scalar::<f32>().map(|x| x as f64);
        let loss = match self {
            Half::Actor => {
                let logits = net.actor_training(&mb.obs, &mb.actor_h0, &mb.masks, mb.steps)?;
                let log_probs = log_softmax(&logits)?;
                let new_log_prob = log_probs.gather(&mb.actions, D::Minus1)?;
                let entropy = (log_probs.exp()? * &log_probs)?
                    .sum_keepdim(D::Minus1)?
                    .neg()?;
                let log_ratio = (&new_log_prob - &mb.old_log_probs)?;
                let ratio = log_ratio.exp()?;
                let surrogate = (&ratio * &mb.advantages)?;
                let clipped = (ratio.clamp(1.0 - eps, 1.0 + eps)? * &mb.advantages)?;
                let policy_loss = masked_mean(&surrogate.minimum(&clipped)?, acting)?.neg()?;
                let entropy_mean = masked_mean(&entropy, acting)?;
                let (pl, ent) = (scalar(&policy_loss)?, scalar(&entropy_mean)?);
                for (tensor, x) in [("policy loss", pl), ("entropy", ent)] {
                    if !x.is_finite() {
                        return Err(not_finite(iteration, tensor, &x.to_string()));
                    }
                }
                // Diagnostics: the k3 estimator of KL(π_old ‖ π) (Schulman 2020), the
                // clipped share.
                let approx_kl = scalar(&masked_mean(&((&ratio - 1.0)? - &log_ratio)?, acting)?)?;
                let outside = ((&ratio - 1.0)?.abs()?.gt(eps)?.to_dtype(DType::F32))?;
                let clip_fraction = scalar(&masked_mean(&outside, acting)?)?;
                pass.policy_loss = pl;
                pass.entropy = ent;
                pass.approx_kl = approx_kl;
                pass.clip_fraction = clip_fraction;
                (&policy_loss - (&entropy_mean * c.entropy_coef as f64)?)?
            }
            Half::Critic => {
                let values =
                    net.critic_training(&mb.shared_obs, &mb.critic_h0, &mb.masks, mb.steps)?;
                let values_clipped =
                    (&mb.old_values + (&values - &mb.old_values)?.clamp(-eps, eps)?)?;
                let delta = c.huber_delta as f64;
                let value_loss = masked_mean(
                    &huber(&(&mb.targets - &values)?, delta)?
                        .maximum(&huber(&(&mb.targets - &values_clipped)?, delta)?)?,
                    present,
                )?;
                let vl = scalar(&value_loss)?;
                if !vl.is_finite() {
                    return Err(not_finite(iteration, "value loss", &vl.to_string()));
                }
                pass.value_loss = vl;
                (&value_loss * c.value_loss_coef as f64)?
            }
        };
        timing.forward_s += started.elapsed().as_secs_f64();
        let started = Instant::now();
        let grads = loss.backward()?;
        timing.backward_s += started.elapsed().as_secs_f64();
        let started = Instant::now();
        let grad_norm = gradient_norm(&grads, vars)?;
        let tensor = match self {
            Half::Actor => {
                pass.grad_norm_actor = grad_norm;
                "actor gradient"
            }
            Half::Critic => {
                pass.grad_norm_critic = grad_norm;
                "critic gradient"
            }
        };
        if !grad_norm.is_finite() {
            return Err(not_finite(iteration, tensor, &format!("norm {grad_norm}")));
        }
        adam.step(&grads, clip_factor(grad_norm, c.max_grad_norm))?;
        timing.optimizer_s += started.elapsed().as_secs_f64();
        Ok((pass, timing))
    }
}

fn not_finite(iteration: u64, tensor: &'static str, detail: &str) -> UpdateError {
    UpdateError::NotFinite {
        iteration,
        tensor,
        detail: detail.to_string(),
    }
}

fn mean(xs: &[f32]) -> f64 {
    xs.iter().map(|&x| x as f64).sum::<f64>() / xs.len().max(1) as f64
}

/// Population variance.
fn variance(xs: &[f32]) -> f64 {
    let m = mean(xs);
    xs.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / xs.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use actors::rollout::{Collector, CollectorSettings};
    use rand::SeedableRng;
    use shm_schema::rollout_chunk::{ChunkHeader, ChunkLayout, carve, validate};
    use sim::SimConfig;

    /// Rollout chunks collected in-process into aligned buffers, as an actor would write them.
    struct Chunks {
        buffers: Vec<Vec<u64>>,
        headers: Vec<ChunkHeader>,
        bytes: usize,
    }

    impl Chunks {
        fn collect(collector: &mut Collector, count: usize) -> Self {
            let dims = collector.dims();
            let bytes = ChunkLayout::of(&dims).unwrap().bytes;
            let mut out = Chunks {
                buffers: Vec::new(),
                headers: Vec::new(),
                bytes,
            };
            for sequence in 0..count {
                let mut buffer = vec![0u64; bytes / 8 + 16];
                let skip = Self::skip(&buffer);
                let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
                let episodes = collector
                    .fill(&mut carve(&mut all[skip..skip + bytes], &dims).unwrap())
                    .unwrap();
                out.headers.push(ChunkHeader {
                    schema_version: shm_schema::SCHEMA_VERSION,
                    sequence: sequence as u64,
                    episodes: episodes as u32,
                    dims,
                    ..ChunkHeader::default()
                });
                out.buffers.push(buffer);
            }
            out
        }

        /// Every sample's presence set to `presence`, as if every agent were it throughout.
        fn set_presence(&mut self, presence: Presence) {
            for (buffer, header) in self.buffers.iter_mut().zip(&self.headers) {
                let skip = Self::skip(buffer);
                let active = ChunkLayout::of(&header.dims).unwrap().active;
                let all: &mut [u8] = bytemuck::cast_slice_mut(buffer);
                all[skip + active.offset..skip + active.offset + active.len].fill(presence as u8);
            }
        }

        fn skip(buffer: &[u64]) -> usize {
            let all: &[u8] = bytemuck::cast_slice(buffer);
            all.as_ptr().align_offset(shm_schema::ALIGNMENT)
        }

        fn views(&self) -> Vec<ChunkView<'_>> {
            self.buffers
                .iter()
                .zip(&self.headers)
                .map(|(b, h)| {
                    let skip = Self::skip(b);
                    let all: &[u8] = bytemuck::cast_slice(b);
                    validate(h, &all[skip..skip + self.bytes], &h.dims).unwrap()
                })
                .collect()
        }
    }

    fn setup(steps: usize, per_agent: bool) -> (Mappo, Collector) {
        let mut config = SimConfig {
            agents: 3,
            ..SimConfig::default()
        };
        config.lidar.rays = 8;
        config.scenario.episode_length = 15;
        let settings = CollectorSettings {
            config,
            envs: 3,
            steps,
            max_episodes: 6,
            seed: 4,
            first_env: 0,
            sim_threads: 1,
            rehearsal: 0.0,
            per_agent_policies: per_agent,
            distill: None,
        };
        let collector = Collector::new(&settings, 9).unwrap();
        let params = sim::WorldParams::new(settings.config.clone()).unwrap();
        let net = ActorCritic::for_scenario(&params, per_agent, 9).unwrap();
        let mappo = Mappo::new(
            MappoConfig {
                epochs: 2,
                per_agent_policies: per_agent,
                ..MappoConfig::reference()
            },
            net,
        )
        .unwrap();
        (mappo, collector)
    }

    fn flat(params: &actors::policy::ParamSet) -> Vec<f32> {
        let mut out = vec![0.0; params.len()];
        params.write_flat(&mut out).unwrap();
        out
    }

    /// The values of `vars`, flattened in order.
    fn flat_vars(vars: &[Var]) -> Vec<f32> {
        vars.iter()
            .flat_map(|v| v.flatten_all().unwrap().to_vec1::<f32>().unwrap())
            .collect()
    }

    #[test]
    fn recomputed_sequence_start_states_are_the_behaviour_policys() {
        // Chunk A's state after its last step is what chunk B stores as its start state: the
        // learner's recomputation over A (with A's masks) must arrive at it.
        let (mappo, mut collector) = setup(20, false);
        let chunks = Chunks::collect(&mut collector, 2);
        let views = chunks.views();
        let (a, b) = (&views[0], &views[1]);
        let d = a.header.dims;
        let (steps, rows) = (d.steps as usize, (d.envs * d.slots) as usize);
        let masks: Vec<f32> = (0..steps * rows)
            .map(|i| {
                let (t, env) = (i / rows, (i % rows) / d.slots as usize);
                if t > 0 && a.dones[(t - 1) * d.envs as usize + env] != 0 {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        let dev = &mappo.net.device;
        let x = Tensor::from_slice(
            &a.obs[..steps * rows * d.obs_width as usize],
            (steps * rows, d.obs_width as usize),
            dev,
        )
        .unwrap();
        let h0 = Tensor::from_slice(a.actor_hidden, (rows, 64), dev).unwrap();
        let m = Tensor::from_slice(&masks, (steps * rows, 1), dev).unwrap();
        let (_, states) = mappo.net.actor_sequence(&x, &h0, &m, steps).unwrap();
        let last = states
            .narrow(0, (steps - 1) * rows, rows)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        // B stores the state masked for episodes that start at its first step.
        for (row, (got, stored)) in last.chunks(64).zip(b.actor_hidden.chunks(64)).enumerate() {
            let env = row / d.slots as usize;
            let starts = a.dones[(steps - 1) * d.envs as usize + env] != 0;
            for (g, s) in got.iter().zip(stored) {
                let expected = if starts { 0.0 } else { *g };
                assert!((expected - s).abs() < 1e-5, "row {row}: {expected} vs {s}");
            }
        }
    }

    /// A car frozen where it crashed is present but does not act: the critic learns its values
    /// (its return runs on), the policy learns nothing from its no-op actions.
    #[test]
    fn frozen_samples_train_the_critic_and_not_the_actor() {
        let (mut mappo, mut collector) = setup(20, false);
        let mut chunks = Chunks::collect(&mut collector, 1);
        chunks.set_presence(Presence::Frozen);
        let (actor, critic) = (flat_vars(&mappo.actor_vars), flat_vars(&mappo.critic_vars));
        let stats = mappo
            .update(&chunks.views(), &mut Pcg64Mcg::seed_from_u64(1), 1)
            .unwrap();
        assert_eq!(flat_vars(&mappo.actor_vars), actor, "the actor moved");
        assert_ne!(
            flat_vars(&mappo.critic_vars),
            critic,
            "the critic did not move"
        );
        assert_eq!((stats.policy_loss, stats.entropy), (0.0, 0.0));
        assert!(stats.value_loss > 0.0);
    }

    #[test]
    fn an_update_trains_every_parameter() {
        for per_agent in [false, true] {
            every_parameter_trains(per_agent);
        }
    }

    /// PopArt rescales the heads `value_heads` names; were they not every critic's last layer,
    /// the un-normalized values would jump with the statistics.
    #[test]
    fn popart_keeps_every_critics_outputs_when_the_statistics_move() {
        for per_agent in [false, true] {
            let (mut mappo, _) = setup(20, per_agent);
            let net = &mappo.net;
            let rows = 2 * 3; // two environments of three slots
            let width = net.shape.shared_width;
            let shared: Vec<f32> = (0..rows * width)
                .map(|i| ((i % 17) as f32 - 8.0) / 8.0)
                .collect();
            let values = |mappo: &Mappo| -> Vec<f32> {
                let net = &mappo.net;
                let h0 = actors::policy::zero_state(rows, &net.device).unwrap();
                let masks = net.masks(&vec![false; rows]).unwrap();
                let (v, _) = net
                    .critic_sequence(&net.batch(&shared, rows).unwrap(), &h0, &masks, 1)
                    .unwrap();
                let (mean, std) = mappo.normalizer.stats();
                v.flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .map(|&x| x * std as f32 + mean as f32)
                    .collect()
            };
            let before = values(&mappo);
            let targets: Vec<f32> = (0..200).map(|i| 50.0 + (i % 10) as f32 * 20.0).collect();
            let heads = Mappo::value_heads(&mappo.net.params);
            assert_eq!(heads.len(), if per_agent { 3 } else { 1 });
            mappo.normalizer.update(&targets, &heads).unwrap();
            let (mean, std) = mappo.normalizer.stats();
            assert!(
                mean > 1.0 && std > 10.0,
                "the statistics moved: ({mean}, {std})"
            );
            for (b, a) in before.iter().zip(values(&mappo)) {
                assert!((b - a).abs() < 1e-3 * (1.0 + b.abs()), "{b} became {a}");
            }
        }
    }

    fn every_parameter_trains(per_agent: bool) {
        let (mut mappo, mut collector) = setup(20, per_agent);
        let chunks = Chunks::collect(&mut collector, 2);
        let before = flat(&mappo.net.params);
        let stats = mappo
            .update(&chunks.views(), &mut Pcg64Mcg::seed_from_u64(1), 1)
            .unwrap();
        let after = flat(&mappo.net.params);
        // Every tensor moved (a fused op without backward would leave its inputs' layers still).
        let mut at = 0;
        for (name, var) in mappo.net.params.names().iter().zip(mappo.net.params.vars()) {
            let n = var.elem_count();
            assert!(
                before[at..at + n] != after[at..at + n],
                "{name} did not change"
            );
            at += n;
        }
        assert!(stats.policy_loss.is_finite() && stats.value_loss.is_finite());
        assert!(
            stats.entropy > 1.0,
            "a fresh policy is near uniform: {}",
            stats.entropy
        );
        assert!(stats.popart_std > 0.0);
        assert_eq!(mappo.actor_adam.steps(), 2);
    }

    #[test]
    fn minibatches_and_one_batch_see_the_same_samples() {
        for per_agent in [false, true] {
            minibatches_match_one_batch(per_agent);
        }
    }

    fn minibatches_match_one_batch(per_agent: bool) {
        let (mut one, mut collector) = setup(20, per_agent);
        let chunks = Chunks::collect(&mut collector, 1);
        let (mut split, _) = setup(20, per_agent);
        split.config.minibatches = 3;
        let a = one
            .update(&chunks.views(), &mut Pcg64Mcg::seed_from_u64(1), 1)
            .unwrap();
        let b = split
            .update(&chunks.views(), &mut Pcg64Mcg::seed_from_u64(1), 1)
            .unwrap();
        assert_eq!(a.samples, b.samples);
        assert_eq!(split.actor_adam.steps(), 6);
        // Before any step the first minibatch's ratio is 1: no clipping, a tiny KL.
        assert!(a.approx_kl.abs() < 0.05 && b.approx_kl.abs() < 0.05);
    }

    #[test]
    fn the_warm_up_trains_the_critic_alone_then_both() {
        let (mut mappo, mut collector) = setup(20, false);
        mappo.config.critic_warmup_iterations = 1;
        let chunks = Chunks::collect(&mut collector, 1);
        let params = |m: &Mappo| (flat_vars(&m.actor_vars), flat_vars(&m.critic_vars));
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let (actor_0, critic_0) = params(&mappo);
        mappo.update(&chunks.views(), &mut rng, 1).unwrap();
        let (actor_1, critic_1) = params(&mappo);
        assert_eq!(
            actor_0, actor_1,
            "iteration 1 is the warm-up: the actor stays"
        );
        assert_ne!(critic_0, critic_1, "the critic trains during the warm-up");
        assert_eq!(mappo.actor_adam.steps(), 0);
        mappo.update(&chunks.views(), &mut rng, 2).unwrap();
        assert_ne!(
            actor_1,
            params(&mappo).0,
            "after the warm-up the actor trains"
        );
    }

    #[test]
    fn the_linear_decay_scales_both_learning_rates_by_what_is_left_of_the_run() {
        let (mut mappo, mut collector) = setup(10, false);
        let lr = mappo.config.adam.lr;
        assert_eq!(
            mappo.schedule_learning_rate(0.75),
            lr,
            "off in the reference's updates"
        );
        mappo.config.linear_lr_decay = true;
        assert_eq!(mappo.schedule_learning_rate(0.0), lr);
        assert_eq!(mappo.schedule_learning_rate(0.75), lr * 0.25);
        assert_eq!(mappo.actor_adam.learning_rate(), lr * 0.25);
        assert_eq!(mappo.critic_adam.learning_rate(), lr * 0.25);
        // At the run's end the rate is 0: the actor takes Adam steps but does not move. (The
        // critic's head would: PopArt rescales it with the statistics.)
        mappo.schedule_learning_rate(1.0);
        let chunks = Chunks::collect(&mut collector, 1);
        let before = flat_vars(&mappo.actor_vars);
        mappo
            .update(&chunks.views(), &mut Pcg64Mcg::seed_from_u64(1), 1)
            .unwrap();
        assert!(mappo.actor_adam.steps() > 0);
        assert_eq!(before, flat_vars(&mappo.actor_vars));
    }
}
