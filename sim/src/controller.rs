//! The contract between a world and whatever decides its agents' actions.
//!
//! A controller is given the world itself and the agents' observations: classic baselines may
//! use the world's global information (positions, obstacles), learned policies must use only
//! the observations (relative information, paper §II-B). It answers one action index per agent.
//! The implementations live in the `actors` crate; [`run_episode`] is the one loop that drives
//! any of them.

use crate::error::Result;
use crate::stats::EpisodeStats;
use crate::world::{StepOutcome, World};

/// Something that chooses actions.
pub trait Controller {
    /// Forgets the last episode (a recurrent state, a quantizer's residue); called by
    /// [`run_episode`] before the first action of each episode.
    fn begin_episode(&mut self, _world: &World) {}

    /// Writes one action per agent (`actions.len() == world.agents()`) given the world and the
    /// observations of its N_max slots (`obs`, rows of `ObsLayout::width()`). An error names
    /// the controller and what failed; the world has not moved.
    fn act(&mut self, world: &World, obs: &[f32], actions: &mut [u32]) -> Result<()>;
}

/// Buffers for one world's observations.
pub struct ObservationBuffers {
    pub obs: Vec<f32>,
    pub shared_obs: Vec<f32>,
    pub active: Vec<u8>,
}

impl ObservationBuffers {
    pub fn for_world(world: &World) -> Self {
        let layout = world.params().layout;
        ObservationBuffers {
            obs: vec![0.0; layout.slots() * layout.width()],
            shared_obs: vec![0.0; layout.slots() * layout.shared_width()],
            active: vec![0; layout.slots()],
        }
    }

    /// Refreshes the buffers from the world.
    pub fn observe(&mut self, world: &mut World) {
        world.observe(&mut self.obs, &mut self.shared_obs, &mut self.active);
    }
}

/// Runs one episode of `world` (reset by the caller) under `controller`, calling `after_step`
/// after the initial observation and after every step, and returns its statistics.
pub fn run_episode(
    world: &mut World,
    controller: &mut dyn Controller,
    mut after_step: impl FnMut(&World) -> Result<()>,
) -> Result<EpisodeStats> {
    let mut buffers = ObservationBuffers::for_world(world);
    let mut actions = vec![0u32; world.agents()];
    controller.begin_episode(world);
    buffers.observe(world);
    after_step(world)?;
    loop {
        controller.act(world, &buffers.obs, &mut actions)?;
        let outcome = world.step(&actions, 0)?;
        buffers.observe(world);
        after_step(world)?;
        if outcome != StepOutcome::Running {
            return Ok(world.episode_stats());
        }
    }
}
