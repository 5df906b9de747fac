//! A trained policy deciding: the actor network alone, from each agent's relative observation
//! (the critic is a training device), with its recurrent state carried from step to step and
//! reset at each episode start.
//!
//! How the policy's distribution over the discrete (speed, turn) actions becomes the action
//! taken is an [`Acting`]:
//! - **sample** (the default), seeded, as in training. A policy over a handful of actions steers
//!   finely by mixing them: run d of docs/RESULTS.md held E/G 0.24 sampled and 1.36 greedy over
//!   the same 40 episodes, its greedy agents drifting apart on the one action each prefers;
//! - **greedy**, the most probable action (the MAPPO reference's evaluation);
//! - **dither**: the mix's mean command, Σₐ π(a)·(v, φ)ₐ, turned into actions by the error
//!   diffusion the classic baselines act through ([`crate::baselines::quantizer`]), so that over
//!   a few steps the actions average to what the policy asks for without the draws' noise.
//!
//! Each agent slot samples from its own generator, seeded by [`slot_seed`]: a vehicle deciding
//! alone (`relform drive`) then draws exactly what the same slot draws in an evaluation of the
//! whole team with the same seed.

use candle_core::Tensor;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use sim::{Controller, World};

use crate::baselines::quantizer::Quantizer;
use crate::policy::{ActorCritic, argmax, log_softmax, sample_actions, zero_state};

/// How a policy's action distribution becomes the action taken (module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Acting {
    /// Drawn from the distribution, each slot with its own generator of this seed.
    Sample(u64),
    /// The most probable action.
    Greedy,
    /// The distribution's mean command through error diffusion.
    Dither,
}

/// Where the action of each slot comes from, with the state that needs.
enum Choice {
    Sample(Vec<Pcg64Mcg>),
    Greedy,
    /// The action table's rows (fractions of the limits) and each slot's residue.
    Dither(Vec<[f32; 2]>, Quantizer),
}

/// The sampling seed of agent slot `slot` for a run seeded `seed` (an odd-constant offset per
/// slot, so the slots' streams differ).
pub fn slot_seed(seed: u64, slot: usize) -> u64 {
    seed.wrapping_add((slot as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// The actor network over the N_max slots of one world, step by step.
pub(crate) struct RecurrentPolicy {
    net: ActorCritic,
    slots: usize,
    state: Tensor,
    starts: bool,
    choice: Choice,
    actions: Vec<u32>,
    log_probs: Vec<f32>,
}

impl RecurrentPolicy {
    /// The policy of `net`, acting through the action table `action_rows` (the scenario's
    /// `vehicle.actions`, one row per output of the network).
    pub(crate) fn new(
        net: ActorCritic,
        acting: Acting,
        action_rows: &[[f32; 2]],
    ) -> candle_core::Result<Self> {
        let slots = net.shape.slots();
        if action_rows.len() != net.shape.actions {
            candle_core::bail!(
                "the policy chooses among {} actions, the scenario's action table (vehicle.actions) has {} rows",
                net.shape.actions,
                action_rows.len()
            );
        }
        let choice = match acting {
            Acting::Sample(seed) => Choice::Sample(
                (0..slots)
                    .map(|slot| Pcg64Mcg::seed_from_u64(slot_seed(seed, slot)))
                    .collect(),
            ),
            Acting::Greedy => Choice::Greedy,
            Acting::Dither => Choice::Dither(action_rows.to_vec(), Quantizer::default()),
        };
        Ok(RecurrentPolicy {
            state: zero_state(slots, &net.device)?,
            net,
            slots,
            starts: true,
            choice,
            actions: vec![0; slots],
            log_probs: vec![0.0; slots],
        })
    }

    /// The next decision starts an episode: the recurrent state is zero.
    pub(crate) fn begin_episode(&mut self) {
        self.starts = true;
    }

    /// One decision of every slot from `obs` (N_max rows of the observation width).
    pub(crate) fn decide(&mut self, obs: &[f32]) -> candle_core::Result<&[u32]> {
        let slots = self.slots;
        if self.starts {
            self.state = zero_state(slots, &self.net.device)?;
            if let Choice::Dither(_, quantizer) = &mut self.choice {
                quantizer.reset(slots);
            }
        }
        let mask = self.net.masks(&vec![self.starts; slots])?;
        let batch = self.net.batch(obs, slots)?;
        let (logits, h) = self.net.actor_sequence(&batch, &self.state, &mask, 1)?;
        self.state = h.detach();
        self.starts = false;
        let lp = log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?;
        let n = self.net.shape.actions;
        let rows = lp.chunks_exact(n).zip(&mut self.actions);
        match &mut self.choice {
            Choice::Sample(generators) => {
                for (slot, ((row, a), rng)) in rows.zip(generators).enumerate() {
                    let (a, lp) = (std::slice::from_mut(a), &mut self.log_probs[slot..=slot]);
                    sample_actions(row, n, rng, a, lp);
                }
            }
            Choice::Greedy => {
                for (row, a) in rows {
                    *a = argmax(row) as u32;
                }
            }
            Choice::Dither(action_rows, quantizer) => {
                dither_actions(&lp, action_rows, quantizer, &mut self.actions)
            }
        }
        Ok(&self.actions)
    }
}

/// One action per slot from the slots' log-probabilities (a row of `action_rows.len()` each):
/// the distribution's mean command Σₐ π(a)·rowₐ, through `quantizer`'s error diffusion.
fn dither_actions(
    log_probs: &[f32],
    action_rows: &[[f32; 2]],
    quantizer: &mut Quantizer,
    actions: &mut [u32],
) {
    for (slot, (row, a)) in log_probs
        .chunks_exact(action_rows.len())
        .zip(actions)
        .enumerate()
    {
        let mean =
            row.iter()
                .zip(action_rows)
                .fold([0.0f32; 2], |[v, steer], (&log_p, command)| {
                    let p = log_p.exp();
                    [v + p * command[0], steer + p * command[1]]
                });
        *a = quantizer.choose(action_rows, slot, mean);
    }
}

/// A policy stepping one world.
pub struct PolicyController {
    policy: RecurrentPolicy,
}

impl PolicyController {
    /// The policy of `net`, acting as `acting` says through `action_rows` (the scenario's
    /// `vehicle.actions`).
    pub fn new(
        net: ActorCritic,
        acting: Acting,
        action_rows: &[[f32; 2]],
    ) -> candle_core::Result<Self> {
        Ok(PolicyController {
            policy: RecurrentPolicy::new(net, acting, action_rows)?,
        })
    }
}

impl Controller for PolicyController {
    fn begin_episode(&mut self, _world: &World) {
        self.policy.begin_episode();
    }

    fn act(&mut self, world: &World, obs: &[f32], actions: &mut [u32]) -> sim::Result<()> {
        let decided = self
            .policy
            .decide(obs)
            .map_err(|e| sim::Error::Controller {
                controller: "policy".into(),
                message: e.to_string(),
            })?;
        actions.copy_from_slice(&decided[..world.agents()]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The MPE action table: stop, ahead, ahead turning either way, back, turning in place.
    fn rows() -> Vec<[f32; 2]> {
        sim::SimConfig::default().vehicle.actions
    }

    /// A slot certain of an action takes it every step; a slot mixing two actions takes them in
    /// the mix's proportions, so the actions average to the distribution's mean command.
    #[test]
    fn dithered_actions_average_to_the_mean_command() {
        let rows = rows();
        let n = rows.len();
        let certain = 2;
        let mix = [(1usize, 0.7f32), (3usize, 0.3f32)];
        let mut log_probs = vec![f32::NEG_INFINITY; 2 * n];
        log_probs[certain] = 0.0;
        for (a, p) in mix {
            log_probs[n + a] = p.ln();
        }
        let mut quantizer = Quantizer::default();
        quantizer.reset(2);
        let (steps, mut actions) = (1000, [0u32; 2]);
        let mut sum = [0.0f32; 2];
        for _ in 0..steps {
            dither_actions(&log_probs, &rows, &mut quantizer, &mut actions);
            assert_eq!(actions[0] as usize, certain);
            let row = rows[actions[1] as usize];
            sum = [sum[0] + row[0], sum[1] + row[1]];
        }
        let want = mix.iter().fold([0.0f32; 2], |[v, s], &(a, p)| {
            [v + p * rows[a][0], s + p * rows[a][1]]
        });
        let mean = [sum[0] / steps as f32, sum[1] / steps as f32];
        assert!(
            (mean[0] - want[0]).abs() < 0.01 && (mean[1] - want[1]).abs() < 0.01,
            "mean {mean:?}, the mix's {want:?}"
        );
    }
}
