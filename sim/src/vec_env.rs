//! E environments stepped in parallel, writing into caller-provided buffers.
//!
//! The buffers' layout is fixed so that an actor can hand over the slices of a shared-memory
//! sample itself, with no copy (docs/ARCHITECTURE.md follows one chunk). Env e, slot i (row
//! e·N_max + i):
//!
//! | buffer        | element | per env                        | row                         |
//! |---------------|---------|--------------------------------|-----------------------------|
//! | `obs`         | f32     | N_max · width                  | `ObsLayout::width()` floats |
//! | `shared_obs`  | f32     | N_max · shared_width           | `ObsLayout::shared_width()` |
//! | `rewards`     | f32     | N_max                          | `World::learning_rewards`: r_i (default) or the team mean |
//! | `active`      | u8      | N_max                          | [`crate::Presence`] as u8   |
//! | `dones`       | u8      | 1                              | [`Done`] as u8              |
//!
//! Actions are one `u32` per env and slot (absent slots are ignored). An env whose episode ends
//! is reset at once with the next seed of its sequence: the step's rewards and done flag belong
//! to the finished episode, its observations to the new one. The observations of an ended
//! episode's final state stay readable until the next step ([`VecEnv::final_shared_obs`],
//! [`VecEnv::final_obs`]): where the time limit cut the episode, their value is what it would
//! still have earned. So do the step's rewards by component ([`VecEnv::reward_parts`]).
//! Statistics of finished episodes are collected by [`VecEnv::drain_finished`].
//!
//! Env e's k-th episode uses seed `episode_seed(seed, e, k)`, and each env owns its generator,
//! so results do not depend on the number of threads. A run's actors each step a slice of the
//! run's environments ([`VecEnv::part_of_run`]): there e is the env's index in the whole run, so
//! the run's episodes do not depend on how many actors share them either.
//!
//! **Staggered starts** ([`VecEnv::part_of_run`]): were every env to start at t = 0 with the
//! same time limit, a batch of fixed-length chunks would hold the same slice of every episode
//! (forming from the spawn, cruising, arriving) and a learner's statistics would see one phase
//! at a time. So env e's first episode is cut by truncation after u_e steps, u_e uniform in
//! 1..=L (the episode length) and drawn from `episode_seed(seed, e, STAGGER)`; later episodes run
//! their full length, so the envs stay spread over the episode. A cut first episode is a
//! warm-up: it is truncated (its last value bootstraps, as any truncation) and not reported
//! among the finished episodes.

use rayon::prelude::*;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::observation::ObsLayout;
use crate::reward::RewardParts;
use crate::stats::EpisodeStats;
use crate::world::{StepOutcome, World, WorldParams};

/// Fewest envs a pool thread steps as one task (splitting finer costs more than it balances).
const MIN_ENVS_PER_TASK: usize = 32;
/// The `episode` argument of [`episode_seed`] whose seed draws an env's staggered first cut.
const STAGGER: u64 = u64::MAX - 1;

/// The `dones` value of an env after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Done {
    Running = 0,
    /// The team arrived: no bootstrapping past this step.
    Terminated = 1,
    /// The episode hit its length limit: the value of its last state still counts.
    Truncated = 2,
}

/// The caller's buffers for one step (layout in the module docs).
pub struct StepBuffers<'a> {
    pub obs: &'a mut [f32],
    pub shared_obs: &'a mut [f32],
    pub rewards: &'a mut [f32],
    pub active: &'a mut [u8],
    pub dones: &'a mut [u8],
}

/// The vectorized environment.
pub struct VecEnv {
    params: Arc<WorldParams>,
    worlds: Vec<World>,
    /// Each env's index in the run (its episodes' seeds).
    run_index: Vec<usize>,
    episodes_started: Vec<u64>,
    /// Each env's staggered first-episode cut, while its first episode runs.
    first_cut: Vec<Option<u32>>,
    finished: Vec<Vec<EpisodeStats>>,
    /// The observations and shared observations of the last step's ended episodes' final
    /// states.
    final_obs: Vec<f32>,
    final_shared_obs: Vec<f32>,
    /// Every slot's reward of the last step, by component (default for absent slots).
    reward_parts: Vec<RewardParts>,
    seed: u64,
    pool: Option<rayon::ThreadPool>,
}

/// The seed of env `env`'s `episode`-th episode in a run seeded with `seed` (SplitMix64 mixing,
/// so neighbouring envs and episodes get unrelated streams).
pub fn episode_seed(seed: u64, env: usize, episode: u64) -> u64 {
    splitmix64(splitmix64(seed ^ splitmix64(env as u64)) ^ episode)
}

fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl VecEnv {
    /// `envs` worlds at curriculum `level`, stepped on a private pool of `threads` threads (1:
    /// on the caller's thread), kept apart from the global pool the network uses.
    pub fn new(
        params: Arc<WorldParams>,
        envs: usize,
        level: usize,
        seed: u64,
        threads: usize,
    ) -> Result<Self> {
        Self::build(params, 0..envs, level, seed, threads, false)
    }

    /// The envs `envs` (indices in the whole run) of a run seeded `seed`, with staggered first
    /// episodes (module docs): what one of a run's actors steps.
    pub fn part_of_run(
        params: Arc<WorldParams>,
        envs: std::ops::Range<usize>,
        level: usize,
        seed: u64,
        threads: usize,
    ) -> Result<Self> {
        Self::build(params, envs, level, seed, threads, true)
    }

    fn build(
        params: Arc<WorldParams>,
        envs: std::ops::Range<usize>,
        level: usize,
        seed: u64,
        threads: usize,
        staggered: bool,
    ) -> Result<Self> {
        if envs.is_empty() {
            return Err(Error::config(
                "envs",
                envs.len(),
                "a VecEnv needs at least one environment",
            ));
        }
        if threads == 0 {
            return Err(Error::config(
                "threads",
                threads,
                "at least one thread steps the environments",
            ));
        }
        let run_index: Vec<usize> = envs.collect();
        let worlds = run_index
            .iter()
            .map(|&e| World::new(Arc::clone(&params), level, episode_seed(seed, e, 0)))
            .collect::<Result<Vec<_>>>()?;
        let length = params.config().scenario.episode_length;
        let first_cut = run_index
            .iter()
            .map(|&e| {
                let cut = 1 + (episode_seed(seed, e, STAGGER) % u64::from(length)) as u32;
                (staggered && cut < length).then_some(cut)
            })
            .collect();
        let pool = if threads > 1 {
            Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .thread_name(|i| format!("relform-sim-{i}"))
                    .build()
                    .map_err(|e| Error::config("threads", threads, e.to_string()))?,
            )
        } else {
            None
        };
        let envs = run_index.len();
        let rows = envs * params.layout.slots();
        Ok(VecEnv {
            final_obs: vec![0.0; rows * params.layout.width()],
            final_shared_obs: vec![0.0; rows * params.layout.shared_width()],
            reward_parts: vec![RewardParts::default(); rows],
            params,
            worlds,
            run_index,
            episodes_started: vec![1; envs],
            first_cut,
            finished: vec![Vec::new(); envs],
            seed,
            pool,
        })
    }

    pub fn num_envs(&self) -> usize {
        self.worlds.len()
    }

    pub fn layout(&self) -> ObsLayout {
        self.params.layout
    }

    pub fn params(&self) -> &Arc<WorldParams> {
        &self.params
    }

    pub fn worlds(&self) -> &[World] {
        &self.worlds
    }

    /// Length every buffer of [`StepBuffers`] must have, and the actions: (obs, shared_obs,
    /// per-slot buffers, dones).
    pub fn buffer_lengths(&self) -> (usize, usize, usize, usize) {
        let l = self.layout();
        let rows = self.num_envs() * l.slots();
        (
            rows * l.width(),
            rows * l.shared_width(),
            rows,
            self.num_envs(),
        )
    }

    /// The curriculum level of episodes started from now on.
    pub fn set_level(&mut self, level: usize) -> Result<()> {
        self.worlds.iter_mut().try_for_each(|w| w.set_level(level))
    }

    /// Starts every env's first episode over at `level`, from the same seed and with the same
    /// staggered cut (drawn as any episode's start is, the rehearsal included): for envs told
    /// their level before their first step, as an actor is whose first weights name another
    /// level than the configuration it was built from (a resumed run, a respawned actor, a
    /// host that joins late). Envs that have stepped keep their episodes
    /// ([`VecEnv::set_level`]).
    pub fn restart_first_episodes_at(&mut self, level: usize) -> Result<()> {
        if self.worlds.iter().any(|w| w.t() > 0) || self.episodes_started.iter().any(|&n| n > 1) {
            return Err(Error::config(
                "level",
                level,
                "the envs have stepped: only a first episode not yet begun starts over",
            ));
        }
        for (world, &env) in self.worlds.iter_mut().zip(&self.run_index) {
            world.set_level(level)?;
            world.reset(episode_seed(self.seed, env, 0));
        }
        Ok(())
    }

    /// The share of episodes started at a lower level ([`crate::World::set_rehearsal`]).
    pub fn set_rehearsal(&mut self, share: f32) -> Result<()> {
        self.worlds
            .iter_mut()
            .try_for_each(|w| w.set_rehearsal(share))
    }

    /// Writes the current observations (after construction, or to re-read them); rewards and
    /// their components are zeroed and dones set to running.
    pub fn observe(&mut self, out: StepBuffers<'_>) -> Result<()> {
        self.check(None, &out)?;
        let l = self.layout();
        let (w, sw, slots) = (l.width(), l.shared_width(), l.slots());
        for (e, world) in self.worlds.iter_mut().enumerate() {
            let rows = e * slots..(e + 1) * slots;
            world.observe(
                &mut out.obs[rows.start * w..rows.end * w],
                &mut out.shared_obs[rows.start * sw..rows.end * sw],
                &mut out.active[rows.clone()],
            );
            out.rewards[rows].fill(0.0);
            out.dones[e] = Done::Running as u8;
        }
        self.reward_parts.fill(RewardParts::default());
        Ok(())
    }

    /// Steps every env with `actions` (one per env and slot) and writes the results into `out`.
    pub fn step(&mut self, actions: &[u32], out: StepBuffers<'_>) -> Result<()> {
        self.check(Some(actions), &out)?;
        let seed = self.seed;
        let mut steps = env_steps(
            self.params.layout,
            EnvState {
                worlds: &mut self.worlds,
                run_index: &self.run_index,
                episodes_started: &mut self.episodes_started,
                first_cut: &mut self.first_cut,
                finished: &mut self.finished,
                final_obs: &mut self.final_obs,
                final_shared_obs: &mut self.final_shared_obs,
                reward_parts: &mut self.reward_parts,
            },
            actions,
            out,
        );
        match &self.pool {
            // One thread: the caller's, as the envs come (a parallel iterator would run on
            // rayon's global pool, the one the network uses).
            None => steps.try_for_each(|env| env.step(seed)),
            // An env step is a microsecond: hand threads batches, not single envs.
            Some(pool) => {
                let steps: Vec<EnvStep<'_>> = steps.collect();
                pool.install(|| {
                    steps
                        .into_par_iter()
                        .with_min_len(MIN_ENVS_PER_TASK)
                        .try_for_each(|env| env.step(seed))
                })
            }
        }
    }

    /// The shared observations (`shared_obs`'s layout) of the final states of the episodes that
    /// the last step ended: valid in the rows of the envs whose done is not [`Done::Running`],
    /// stale elsewhere.
    pub fn final_shared_obs(&self) -> &[f32] {
        &self.final_shared_obs
    }

    /// The observations (`obs`'s layout) of the same final states.
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }

    /// Every slot's reward of the last step by component, one per row (`rewards`' layout): those
    /// of the finished episode in an env that was just reset; default for absent slots.
    pub fn reward_parts(&self) -> &[RewardParts] {
        &self.reward_parts
    }

    /// Statistics of the episodes that finished since the last call, in env order.
    pub fn drain_finished(&mut self) -> impl Iterator<Item = EpisodeStats> + '_ {
        self.drain_finished_by_env().map(|(_, stats)| stats)
    }

    /// The same, each with the index of its env in this `VecEnv`.
    pub fn drain_finished_by_env(&mut self) -> impl Iterator<Item = (usize, EpisodeStats)> + '_ {
        self.finished
            .iter_mut()
            .enumerate()
            .flat_map(|(e, f)| f.drain(..).map(move |stats| (e, stats)))
    }

    /// Abandons every env's episode (unreported) and starts its next one of the sequence; the
    /// new observations are read with [`VecEnv::observe`].
    pub fn restart(&mut self) {
        let envs = self.worlds.iter_mut().zip(&self.run_index);
        for ((world, &e), started) in envs.zip(&mut self.episodes_started) {
            world.reset(episode_seed(self.seed, e, *started));
            *started += 1;
        }
        self.first_cut.fill(None);
    }

    fn check(&self, actions: Option<&[u32]>, out: &StepBuffers<'_>) -> Result<()> {
        let (obs, shared, per_slot, dones) = self.buffer_lengths();
        let checks = [
            ("obs", obs, out.obs.len()),
            ("shared_obs", shared, out.shared_obs.len()),
            ("rewards", per_slot, out.rewards.len()),
            ("active", per_slot, out.active.len()),
            ("dones", dones, out.dones.len()),
            ("actions", per_slot, actions.map_or(per_slot, <[u32]>::len)),
        ];
        for (name, expected, got) in checks {
            if expected != got {
                return Err(Error::BufferLength {
                    name,
                    expected,
                    got,
                });
            }
        }
        // Reject a bad action before any env moves, so an error leaves every env untouched.
        let (slots, table) = (self.layout().slots(), &self.params.actions);
        for (row, &a) in actions.unwrap_or_default().iter().enumerate() {
            if a as usize >= table.len() && row % slots < self.params.config().agents {
                table.command(a, row / slots, row % slots)?;
            }
        }
        Ok(())
    }
}

/// Every env's state, for splitting into [`EnvStep`]s.
struct EnvState<'a> {
    worlds: &'a mut [World],
    run_index: &'a [usize],
    episodes_started: &'a mut [u64],
    first_cut: &'a mut [Option<u32>],
    finished: &'a mut [Vec<EpisodeStats>],
    final_obs: &'a mut [f32],
    final_shared_obs: &'a mut [f32],
    reward_parts: &'a mut [RewardParts],
}

/// One env's part of a step: its world and episode bookkeeping, its actions, and its rows of the
/// caller's buffers.
struct EnvStep<'a> {
    run_index: usize,
    world: &'a mut World,
    episodes_started: &'a mut u64,
    first_cut: &'a mut Option<u32>,
    finished: &'a mut Vec<EpisodeStats>,
    final_obs: &'a mut [f32],
    final_shared_obs: &'a mut [f32],
    reward_parts: &'a mut [RewardParts],
    actions: &'a [u32],
    obs: &'a mut [f32],
    shared_obs: &'a mut [f32],
    rewards: &'a mut [f32],
    active: &'a mut [u8],
    done: &'a mut u8,
}

impl EnvStep<'_> {
    /// Steps the env and writes its rows; an episode that ended is recorded (unless it was a
    /// staggered warm-up), its final observations kept, and the env's next episode of the run
    /// seeded `seed` begins.
    fn step(self, seed: u64) -> Result<()> {
        let world = self.world;
        let n = world.agents();
        let mut outcome = world.step(&self.actions[..n], self.run_index)?;
        let warm_up =
            outcome == StepOutcome::Running && self.first_cut.is_some_and(|cut| world.t() >= cut);
        if warm_up {
            outcome = StepOutcome::Truncated;
        }
        world.learning_rewards(self.rewards);
        for (i, parts) in self.reward_parts.iter_mut().enumerate() {
            *parts = if i < n {
                world.reward(i)
            } else {
                RewardParts::default()
            };
        }
        *self.done = match outcome {
            StepOutcome::Running => Done::Running,
            StepOutcome::Terminated => Done::Terminated,
            StepOutcome::Truncated => Done::Truncated,
        } as u8;
        if outcome != StepOutcome::Running {
            world.observe(self.final_obs, self.final_shared_obs, self.active);
            if !warm_up {
                self.finished.push(world.episode_stats());
            }
            *self.first_cut = None;
            world.reset(episode_seed(seed, self.run_index, *self.episodes_started));
            *self.episodes_started += 1;
        }
        world.observe(self.obs, self.shared_obs, self.active);
        Ok(())
    }
}

/// Splits the envs' state, `actions` and the buffers of `out` (of the lengths
/// [`VecEnv::buffer_lengths`] gives for `layout`) into one [`EnvStep`] per env, in env order.
fn env_steps<'a>(
    layout: ObsLayout,
    state: EnvState<'a>,
    actions: &'a [u32],
    out: StepBuffers<'a>,
) -> impl Iterator<Item = EnvStep<'a>> {
    let (w, sw, slots) = (layout.width(), layout.shared_width(), layout.slots());
    let mut worlds = state.worlds.iter_mut();
    let mut run_index = state.run_index.iter();
    let mut episodes_started = state.episodes_started.iter_mut();
    let mut first_cut = state.first_cut.iter_mut();
    let mut finished = state.finished.iter_mut();
    let mut final_obs = state.final_obs.chunks_mut(slots * w);
    let mut final_shared_obs = state.final_shared_obs.chunks_mut(slots * sw);
    let mut reward_parts = state.reward_parts.chunks_mut(slots);
    let mut actions = actions.chunks(slots);
    let mut obs = out.obs.chunks_mut(slots * w);
    let mut shared_obs = out.shared_obs.chunks_mut(slots * sw);
    let mut rewards = out.rewards.chunks_mut(slots);
    let mut active = out.active.chunks_mut(slots);
    let mut dones = out.dones.iter_mut();
    std::iter::from_fn(move || {
        Some(EnvStep {
            world: worlds.next()?,
            run_index: *run_index.next()?,
            episodes_started: episodes_started.next()?,
            first_cut: first_cut.next()?,
            finished: finished.next()?,
            final_obs: final_obs.next()?,
            final_shared_obs: final_shared_obs.next()?,
            reward_parts: reward_parts.next()?,
            actions: actions.next()?,
            obs: obs.next()?,
            shared_obs: shared_obs.next()?,
            rewards: rewards.next()?,
            active: active.next()?,
            done: dones.next()?,
        })
    })
}
