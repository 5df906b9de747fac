//! The uniformly random controller: a baseline for traces and benchmarks.

use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use sim::{Controller, World};

/// Picks every agent's action uniformly from the action table.
pub struct RandomController {
    rng: Pcg64Mcg,
}

impl RandomController {
    pub fn new(seed: u64) -> Self {
        RandomController {
            rng: Pcg64Mcg::seed_from_u64(seed),
        }
    }
}

impl Controller for RandomController {
    fn act(&mut self, world: &World, _obs: &[f32], actions: &mut [u32]) -> sim::Result<()> {
        let n = world.params().actions.len() as u32;
        for a in actions {
            *a = self.rng.random_range(0..n);
        }
        Ok(())
    }
}
