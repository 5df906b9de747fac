//! A trained policy behind the controller contract: the actor network alone, from each agent's
//! relative observation (the critic is a training device), with its recurrent state carried from
//! step to step and reset at each episode start.
//!
//! Actions are sampled from the policy, seeded, as in training; greedy takes the most probable
//! instead (the MAPPO reference's evaluation). Sampling is the default because a policy over a
//! handful of discrete (speed, turn) actions steers finely by mixing them: run d of
//! docs/RESULTS.md held E/G 0.24 sampled and 1.36 greedy over the same 40 episodes, its greedy
//! agents drifting apart on the one action each prefers.

use candle_core::Tensor;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use sim::{Controller, World};

use crate::policy::{ActorCritic, log_softmax, sample_actions, zero_state};

/// A policy stepping one world.
pub struct PolicyController {
    net: ActorCritic,
    state: Tensor,
    starts: bool,
    /// `Some`: sample actions with this generator; `None`: take the most probable.
    sampling: Option<Pcg64Mcg>,
    actions: Vec<u32>,
    log_probs: Vec<f32>,
}

impl PolicyController {
    /// `sample_seed`: sample with this seed; `None`: greedy.
    pub fn new(net: ActorCritic, sample_seed: Option<u64>) -> candle_core::Result<Self> {
        Ok(PolicyController {
            state: zero_state(1, &net.device)?,
            net,
            starts: true,
            sampling: sample_seed.map(Pcg64Mcg::seed_from_u64),
            actions: Vec::new(),
            log_probs: Vec::new(),
        })
    }

    fn decide(&mut self, world: &World, obs: &[f32]) -> candle_core::Result<()> {
        let slots = world.params().layout.slots();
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
        self.actions.resize(slots, 0);
        self.log_probs.resize(slots, 0.0);
        match &mut self.sampling {
            Some(rng) => sample_actions(&lp, n, rng, &mut self.actions, &mut self.log_probs),
            None => {
                for (row, a) in lp.chunks_exact(n).zip(&mut self.actions) {
                    *a = argmax(row) as u32;
                }
            }
        }
        Ok(())
    }
}

impl Controller for PolicyController {
    fn begin_episode(&mut self, _world: &World) {
        self.starts = true;
    }

    fn act(&mut self, world: &World, obs: &[f32], actions: &mut [u32]) -> sim::Result<()> {
        self.decide(world, obs)
            .map_err(|e| sim::Error::Controller {
                controller: "policy".into(),
                message: e.to_string(),
            })?;
        actions.copy_from_slice(&self.actions[..actions.len()]);
        Ok(())
    }
}

fn argmax(xs: &[f32]) -> usize {
    xs.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (k, &x)| {
            if x > best.1 { (k, x) } else { best }
        })
        .0
}
