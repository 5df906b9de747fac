//! Distillation (paper §III-B): one student policy for every team size, trained to act as the
//! teachers trained for n = 3, 4, 5 agents do, so that a team that loses agents reorganizes into
//! the formation of the survivors.
//!
//! The rollout chunks of one iteration carry, beside the observations and masks, the labelling
//! teacher's action probabilities (`teacher_probs`); the chunks of teacher k's actors (actor id
//! mod T = k) are its memory buffer. [`Distiller::update`] trains on one buffer after the other,
//! `epochs` passes each (the paper switches buffer every episode), in minibatches of about
//! `batch` agent samples, minimizing
//!
//!   L = Σ_active KL(p_teacher ‖ p_student) / #active,  KL(p ‖ q) = Σ_a p(a) (ln p(a) − ln q(a)),
//!
//! with p = softmax(logits_teacher / τ) computed by the actors. The student's GRU runs over
//! sequences of `data_chunk_length` steps from the state it had when collecting, masks resetting
//! it at episode starts, exactly as MAPPO's update ([`crate::algo::sequences`]). Adam and the
//! gradient clip are MAPPO's (the paper's). Only the actor is trained; the critic stays as it
//! was initialized.
//!
//! Distillation stops after `episodes` finished episodes (the paper: 5000) or when the KL has
//! [`converged`]: its mean over the last [`CONVERGENCE_WINDOW`] iterations fell by less than
//! `convergence_tolerance` (relative) from the mean over the window before.

use candle_core::{D, Tensor, Var};
use rand::seq::SliceRandom;
use rand_pcg::Pcg64Mcg;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

use actors::policy::{ActorCritic, HIDDEN, log_softmax};
use shm_schema::rollout_chunk::ChunkView;
use sim::Presence;

use crate::algo::error::ConfigError;
use crate::algo::mappo::{MappoConfig, UpdateError, validate_optimizer};
use crate::algo::optim::{Adam, AdamConfig, clip_factor, gradient_norm};
use crate::algo::sequences::{Network, SequenceLayout, episode_masks, start_states};

/// Iterations over which the KL's mean is compared with the window before (convergence).
pub const CONVERGENCE_WINDOW: usize = 20;

/// The hyperparameters of distillation. Defaults: the paper (§III-B) where it states a value;
/// the optimizer and the recurrent sequences are MAPPO's defaults ([`MappoConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// Teacher temperature τ: the labels are softmax(logits / τ). (default 1: the teachers'
    /// own distributions.)
    pub temperature: f32,
    /// Agent samples per minibatch. (default 1000: paper.)
    pub batch: usize,
    /// Passes over each teacher's buffer per iteration. (default 1.)
    pub epochs: usize,
    /// Distillation stops after this many finished episodes. (default 5000: paper.)
    pub episodes: u64,
    /// Distillation stops when the KL's mean over the last [`CONVERGENCE_WINDOW`] iterations
    /// fell by less than this fraction from the window before; 0 never stops early.
    /// (default 0.01.)
    pub convergence_tolerance: f64,
    /// The student drives the rollouts, agents disconnect at random inside episodes, and the
    /// teacher of the team size present labels every step; otherwise the teachers drive and no
    /// agent leaves (the paper). (default false: paper.)
    pub student_sampled: bool,
    /// With `student_sampled`: the probability per step that an agent disconnects, down to the
    /// smallest teacher's team size. (default 0.004: about two departures per 500-step
    /// episode of five agents.)
    pub disconnect_rate: f32,
    /// The student's Adam. (default: the MAPPO reference's, lr 7e-4, which every student in
    /// docs/RESULTS.md was distilled with; a `[distill.adam]` table's unnamed keys take
    /// [`AdamConfig`]'s defaults, lr 1e-3.)
    pub adam: AdamConfig,
    /// Global gradient-norm clip of the student. (default: MAPPO's, 10.)
    pub max_grad_norm: f64,
    /// Steps of a recurrent training sequence. (default: MAPPO's, 10.)
    pub data_chunk_length: usize,
}

impl Default for DistillConfig {
    fn default() -> Self {
        let mappo = MappoConfig::default();
        DistillConfig {
            temperature: 1.0,
            batch: 1000,
            epochs: 1,
            episodes: 5000,
            convergence_tolerance: 0.01,
            student_sampled: false,
            disconnect_rate: 0.004,
            adam: AdamConfig::reference(),
            max_grad_norm: mappo.max_grad_norm,
            data_chunk_length: mappo.data_chunk_length,
        }
    }
}

impl DistillConfig {
    /// Refuses values outside their domain, naming the field; `chunk_steps` is the rollout
    /// chunk's length, which the sequence length must divide.
    pub fn validate(&self, chunk_steps: usize) -> Result<(), ConfigError> {
        let bad = |field: &str, value: String, why: &str| {
            Err(ConfigError::out_of_range(
                format!("distill.{field}"),
                value,
                why,
            ))
        };
        if self.batch == 0 {
            return bad("batch", "0".into(), "must be ≥ 1");
        }
        if self.epochs == 0 {
            return bad("epochs", "0".into(), "must be ≥ 1");
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return bad(
                "temperature",
                self.temperature.to_string(),
                "must be a positive number",
            );
        }
        if !(0.0..1.0).contains(&self.disconnect_rate) {
            return bad(
                "disconnect_rate",
                self.disconnect_rate.to_string(),
                "must be in [0, 1)",
            );
        }
        if !(self.convergence_tolerance >= 0.0 && self.convergence_tolerance.is_finite()) {
            return bad(
                "convergence_tolerance",
                self.convergence_tolerance.to_string(),
                "must be ≥ 0",
            );
        }
        validate_optimizer(
            "distill",
            &self.adam,
            self.max_grad_norm,
            self.data_chunk_length,
            chunk_steps,
        )
    }
}

/// What one iteration's update reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DistillUpdate {
    /// Mean KL(p_teacher ‖ p_student) over the iteration's minibatches, every teacher's.
    pub kl: f64,
    /// The mean KL over the active samples each teacher labelled, keyed by its team size (a
    /// chunk holds the labels of every teacher whose team was present: agents disconnect when
    /// the student drives).
    pub kl_by_agents: BTreeMap<usize, f64>,
    /// Mean pre-clip gradient norm.
    pub grad_norm: f64,
    /// Active agent samples trained on.
    pub samples: usize,
}

/// The student and its optimizer.
pub struct Distiller {
    pub config: DistillConfig,
    pub net: ActorCritic,
    pub adam: Adam,
    actor_vars: Vec<Var>,
}

/// A teacher's memory buffer, time-major as MAPPO's batch ([`crate::algo::sequences`]).
struct Memory {
    /// N_max: the sequences of one environment's slots are consecutive.
    slots: usize,
    steps: usize,
    sequences: usize,
    obs: Tensor,
    teacher_probs: Tensor,
    masks: Tensor,
    active: Tensor,
    /// Per sample, time-major: the agents present in its environment at its step, which is
    /// the team size of the teacher that labelled it.
    teams: Vec<f32>,
    h0: Tensor,
}

/// One minibatch step's figures.
struct Pass {
    kl: f64,
    grad_norm: f64,
    samples: usize,
    /// (Σ KL, active samples) per labelling teacher's team size.
    kl_by_team: BTreeMap<usize, (f64, usize)>,
}

impl Distiller {
    /// A distiller training `net`'s actor.
    pub fn new(config: DistillConfig, net: ActorCritic) -> candle_core::Result<Self> {
        let actor_vars: Vec<Var> = net
            .params
            .names()
            .iter()
            .zip(net.params.vars())
            .filter(|(n, _)| n.starts_with("actor."))
            .map(|(_, v)| v.clone())
            .collect();
        Ok(Distiller {
            adam: Adam::new(actor_vars.clone(), config.adam)?,
            actor_vars,
            config,
            net,
        })
    }

    /// One iteration's training: every teacher's buffer in turn, `epochs` passes each.
    /// Teacher k of `teachers` has the chunks of the actors whose id mod `teachers` is k as its
    /// buffer.
    pub fn update(
        &mut self,
        views: &[ChunkView<'_>],
        teachers: usize,
        rng: &mut Pcg64Mcg,
        iteration: u64,
    ) -> Result<DistillUpdate, UpdateError> {
        let count = teachers;
        let mut figures = DistillUpdate::default();
        let (mut kl_sum, mut norm_sum, mut passes) = (0.0, 0.0, 0usize);
        let mut by_team: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
        // Rotate which teacher goes first, so no buffer is always the last word.
        for k in (0..count).map(|k| (k + iteration as usize) % count) {
            let own: Vec<&ChunkView<'_>> = views
                .iter()
                .filter(|v| v.header.actor_id as usize % count == k)
                .collect();
            if own.is_empty() {
                continue;
            }
            let memory = self.memory(&own)?;
            for _ in 0..self.config.epochs {
                for pass in self.epoch(&memory, rng, iteration)? {
                    kl_sum += pass.kl;
                    norm_sum += pass.grad_norm;
                    figures.samples += pass.samples;
                    passes += 1;
                    for (team, (sum, samples)) in pass.kl_by_team {
                        let entry = by_team.entry(team).or_default();
                        entry.0 += sum;
                        entry.1 += samples;
                    }
                }
            }
        }
        figures.kl_by_agents = by_team
            .into_iter()
            .map(|(team, (sum, samples))| (team, sum / samples.max(1) as f64))
            .collect();
        figures.kl = kl_sum / passes.max(1) as f64;
        figures.grad_norm = norm_sum / passes.max(1) as f64;
        Ok(figures)
    }

    /// A teacher's chunks as training sequences.
    fn memory(&self, chunks: &[&ChunkView<'_>]) -> Result<Memory, UpdateError> {
        let device = self.net.device.clone();
        let d = chunks[0].header.dims;
        let (steps, rows) = (d.steps as usize, (d.envs * d.slots) as usize);
        let (w, actions) = (d.obs_width as usize, d.actions as usize);
        let len = self.config.data_chunk_length;
        let per_chunk = steps / len;
        let sequences = chunks.len() * per_chunk * rows;
        let masks: Vec<Vec<f32>> = chunks.iter().map(|k| episode_masks(k)).collect();
        let h0 = start_states(
            &self.net,
            Network::Actor,
            chunks.iter().copied().zip(&masks),
            len,
            &device,
        )?;
        let layout = SequenceLayout {
            len,
            per_chunk,
            rows,
        };
        // The samples the student learns from: those whose agent acts.
        let active: Vec<Vec<f32>> = chunks
            .iter()
            .map(|k| {
                k.active[..steps * rows]
                    .iter()
                    .map(|&a| Presence::acts(a) as u8 as f32)
                    .collect()
            })
            .collect();
        let slots = d.slots as usize;
        // The team each sample's teacher was for: the agents present in its environment.
        let teams: Vec<Vec<f32>> = chunks
            .iter()
            .map(|k| {
                k.active[..steps * rows]
                    .chunks_exact(slots)
                    .flat_map(|env| {
                        let present = env.iter().filter(|&&a| Presence::is_present(a)).count();
                        std::iter::repeat_n(present as f32, slots)
                    })
                    .collect()
            })
            .collect();
        let n = len * sequences;
        Ok(Memory {
            slots: d.slots as usize,
            steps: len,
            sequences,
            obs: Tensor::from_vec(
                layout.time_major(&chunks.iter().map(|k| k.obs).collect::<Vec<_>>(), w),
                (n, w),
                &device,
            )?,
            teacher_probs: Tensor::from_vec(
                layout.time_major(
                    &chunks.iter().map(|k| k.teacher_probs).collect::<Vec<_>>(),
                    actions,
                ),
                (n, actions),
                &device,
            )?,
            masks: Tensor::from_vec(layout.time_major(&borrowed(&masks), 1), (n, 1), &device)?,
            active: Tensor::from_vec(layout.time_major(&borrowed(&active), 1), (n, 1), &device)?,
            teams: layout.time_major(&borrowed(&teams), 1),
            h0: Tensor::from_vec(h0, (sequences, HIDDEN), &device)?,
        })
    }

    /// One pass over a buffer in random minibatches of whole environments, each about
    /// `batch` agent samples; a KL step on each.
    fn epoch(
        &mut self,
        memory: &Memory,
        rng: &mut Pcg64Mcg,
        iteration: u64,
    ) -> Result<Vec<Pass>, UpdateError> {
        let per_env = memory.slots * memory.steps;
        let envs_per_minibatch = (self.config.batch / per_env).max(1);
        let mut order: Vec<usize> = (0..memory.sequences / memory.slots).collect();
        order.shuffle(rng);
        let mut passes = Vec::new();
        for envs in order.chunks(envs_per_minibatch) {
            let group: Vec<u32> = envs
                .iter()
                .flat_map(|&e| (e * memory.slots..(e + 1) * memory.slots).map(|s| s as u32))
                .collect();
            passes.push(self.step(memory, &group, iteration)?);
        }
        Ok(passes)
    }

    /// The KL step on the sequences `group` of `memory`.
    fn step(
        &mut self,
        memory: &Memory,
        group: &[u32],
        iteration: u64,
    ) -> Result<Pass, UpdateError> {
        let device = &self.net.device;
        let rows: Vec<u32> = (0..memory.steps as u32)
            .flat_map(|t| group.iter().map(move |&s| t * memory.sequences as u32 + s))
            .collect();
        let teams: Vec<usize> = rows
            .iter()
            .map(|&r| memory.teams[r as usize] as usize)
            .collect();
        let rows = Tensor::from_vec(rows, group.len() * memory.steps, device)?;
        let starts = Tensor::from_slice(group, group.len(), device)?;
        let pick = |t: &Tensor| t.index_select(&rows, 0);
        let active = pick(&memory.active)?;
        let count = active.sum_all()?.to_scalar::<f32>()?;
        let logits = self.net.actor_training(
            &pick(&memory.obs)?,
            &memory.h0.index_select(&starts, 0)?,
            &pick(&memory.masks)?,
            memory.steps,
        )?;
        let p = pick(&memory.teacher_probs)?;
        let kl = (kl_rows(&p, &log_softmax(&logits)?)? * &active)?;
        let mut kl_by_team: BTreeMap<usize, (f64, usize)> = BTreeMap::new();
        let per_sample = kl.flatten_all()?.to_vec1::<f32>()?;
        let present = active.flatten_all()?.to_vec1::<f32>()?;
        for ((&team, &value), &on) in teams.iter().zip(&per_sample).zip(&present) {
            if on > 0.0 {
                let entry = kl_by_team.entry(team).or_default();
                entry.0 += value as f64;
                entry.1 += 1;
            }
        }
        let loss = (kl.sum_all()? / count.max(1.0) as f64)?;
        let value = loss.to_scalar::<f32>()? as f64;
        if !value.is_finite() {
            return Err(UpdateError::NotFinite {
                iteration,
                tensor: "the distillation loss",
                detail: value.to_string(),
            });
        }
        let grads = loss.backward()?;
        let norm = gradient_norm(&grads, &self.actor_vars)?;
        if !norm.is_finite() {
            return Err(UpdateError::NotFinite {
                iteration,
                tensor: "the student's gradient norm",
                detail: norm.to_string(),
            });
        }
        self.adam
            .step(&grads, clip_factor(norm, self.config.max_grad_norm))?;
        Ok(Pass {
            kl: value,
            grad_norm: norm,
            samples: count as usize,
            kl_by_team,
        })
    }
}

/// KL(p ‖ q) per row, from probabilities p and log-probabilities ln q, (rows, actions) → (rows, 1).
fn kl_rows(p: &Tensor, log_q: &Tensor) -> candle_core::Result<Tensor> {
    // p ln p is 0 where p is: the clamp only keeps ln finite there.
    let log_p = p.clamp(1e-12f32, 1.0f32)?.log()?;
    (p * (log_p - log_q)?)?.sum_keepdim(D::Minus1)
}

/// Whether the KL's mean over the last window fell by less than `tolerance` (relative) from the
/// window before; never before two windows, and never with a tolerance of 0.
pub fn converged(history: &[f64], tolerance: f64) -> bool {
    let w = CONVERGENCE_WINDOW;
    if tolerance <= 0.0 || history.len() < 2 * w {
        return false;
    }
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let last = mean(&history[history.len() - w..]);
    let before = mean(&history[history.len() - 2 * w..history.len() - w]);
    before - last < tolerance * before
}

fn borrowed(v: &[Vec<f32>]) -> Vec<&[f32]> {
    v.iter().map(Vec::as_slice).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn kl_matches_the_formula_and_vanishes_for_equal_distributions() {
        let dev = Device::Cpu;
        let p = [0.7f32, 0.2, 0.1, 0.0];
        let q = [0.25f32, 0.25, 0.25, 0.25];
        let expected: f64 = p
            .iter()
            .zip(&q)
            .filter(|(p, _)| **p > 0.0)
            .map(|(&p, &q)| p as f64 * (p as f64 / q as f64).ln())
            .sum();
        let pt = Tensor::from_slice(&p, (1, 4), &dev).unwrap();
        let log_q = Tensor::from_slice(&q, (1, 4), &dev).unwrap().log().unwrap();
        let got = kl_rows(&pt, &log_q).unwrap().to_vec2::<f32>().unwrap()[0][0] as f64;
        assert!((got - expected).abs() < 1e-6, "{got} vs {expected}");
        let log_p = Tensor::from_slice(&[0.7f32, 0.2, 0.1], (1, 3), &dev)
            .unwrap()
            .log()
            .unwrap();
        let same = Tensor::from_slice(&[0.7f32, 0.2, 0.1], (1, 3), &dev).unwrap();
        let zero = kl_rows(&same, &log_p).unwrap().to_vec2::<f32>().unwrap()[0][0];
        assert!(zero.abs() < 1e-7, "{zero}");
    }

    #[test]
    fn convergence_compares_two_windows() {
        let w = CONVERGENCE_WINDOW;
        let falling: Vec<f64> = (0..2 * w).map(|i| 1.0 / (1.0 + i as f64)).collect();
        assert!(!converged(&falling, 0.02));
        let flat = vec![0.1; 2 * w];
        assert!(converged(&flat, 0.02));
        assert!(!converged(&flat, 0.0), "a tolerance of 0 never stops");
        assert!(
            !converged(&flat[..2 * w - 1], 0.02),
            "two windows are needed"
        );
    }

    #[test]
    fn the_defaults_are_valid_and_a_bad_value_is_named() {
        DistillConfig::default().validate(100).unwrap();
        let err = DistillConfig {
            temperature: 0.0,
            ..DistillConfig::default()
        }
        .validate(100)
        .unwrap_err();
        assert_eq!(
            err,
            ConfigError::out_of_range("distill.temperature", 0, "must be a positive number")
        );
    }
}
