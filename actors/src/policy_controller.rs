//! A trained policy deciding: the actor network alone, from each agent's relative observation
//! (the critic is a training device), with its recurrent state carried from step to step and
//! reset at each episode start.
//!
//! Actions are sampled from the policy, seeded, as in training; greedy takes the most probable
//! instead (the MAPPO reference's evaluation). Sampling is the default because a policy over a
//! handful of discrete (speed, turn) actions steers finely by mixing them: run d of
//! docs/RESULTS.md held E/G 0.24 sampled and 1.36 greedy over the same 40 episodes, its greedy
//! agents drifting apart on the one action each prefers.
//!
//! Each agent slot samples from its own generator, seeded by [`slot_seed`]: a vehicle deciding
//! alone (`relform drive`) then draws exactly what the same slot draws in an evaluation of the
//! whole team with the same seed.

use candle_core::Tensor;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use sim::{Controller, World};

use crate::policy::{ActorCritic, argmax, log_softmax, sample_actions, zero_state};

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
    /// One generator per slot when sampling; `None`: take the most probable.
    sampling: Option<Vec<Pcg64Mcg>>,
    actions: Vec<u32>,
    log_probs: Vec<f32>,
}

impl RecurrentPolicy {
    /// `sample_seed`: sample with the slots' generators of this seed; `None`: greedy.
    pub(crate) fn new(net: ActorCritic, sample_seed: Option<u64>) -> candle_core::Result<Self> {
        let slots = net.shape.slots();
        Ok(RecurrentPolicy {
            state: zero_state(slots, &net.device)?,
            net,
            slots,
            starts: true,
            sampling: sample_seed.map(|seed| {
                (0..slots)
                    .map(|slot| Pcg64Mcg::seed_from_u64(slot_seed(seed, slot)))
                    .collect()
            }),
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
        }
        let mask = self.net.masks(&vec![self.starts; slots])?;
        let batch = self.net.batch(obs, slots)?;
        let (logits, h) = self.net.actor_sequence(&batch, &self.state, &mask, 1)?;
        self.state = h.detach();
        self.starts = false;
        let lp = log_softmax(&logits)?.flatten_all()?.to_vec1::<f32>()?;
        let n = self.net.shape.actions;
        let rows = lp.chunks_exact(n).zip(&mut self.actions);
        match &mut self.sampling {
            Some(generators) => {
                for (slot, ((row, a), rng)) in rows.zip(generators).enumerate() {
                    let (a, lp) = (std::slice::from_mut(a), &mut self.log_probs[slot..=slot]);
                    sample_actions(row, n, rng, a, lp);
                }
            }
            None => {
                for (row, a) in rows {
                    *a = argmax(row) as u32;
                }
            }
        }
        Ok(&self.actions)
    }
}

/// A policy stepping one world.
pub struct PolicyController {
    policy: RecurrentPolicy,
}

impl PolicyController {
    /// `sample_seed`: sample with this seed; `None`: greedy.
    pub fn new(net: ActorCritic, sample_seed: Option<u64>) -> candle_core::Result<Self> {
        Ok(PolicyController {
            policy: RecurrentPolicy::new(net, sample_seed)?,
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
