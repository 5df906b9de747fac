//! Everything a training run is made of, resolved once and written to `RUN_DIR/config.toml`:
//! the scenario, MAPPO's hyperparameters, the rollout layout, the curriculum plan, the seed and
//! the budget. A resumed run reads it back from there.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::path::Path;

use actors::policy::HIDDEN;
use shm_schema::rollout_chunk::{ChunkDims, ChunkLayout, flags};
use sim::{ObsLayout, SimConfig};

use crate::algo::curriculum::CurriculumPlan;
use crate::algo::distill::DistillConfig;
use crate::algo::error::ConfigError;
use crate::algo::mappo::MappoConfig;

/// How actors and the learner take turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RolloutMode {
    /// Actors collect one iteration with policy v, then wait for v + 1 (on-policy PPO).
    Sync,
    /// Actors keep collecting with the newest policy while the learner trains (lag ≤ 1).
    Async,
}

/// Environments of one iteration by default, on any machine: the batch — and with it PopArt's
/// statistics, the curriculum's windows and every learning curve — must not change with the
/// number of cores. 32 is the layout every result in docs/RESULTS.md was trained with on 2
/// cores (2 actors × 16 environments).
pub const DEFAULT_ENVS: usize = 32;

/// The largest rollout chunk an actor may write, bytes: each actor's shared memory holds a few
/// of them (docs/TRANSPORT.md), so a chunk of gigabytes is a typo that would fill /dev/shm.
pub const MAX_CHUNK_BYTES: usize = 1 << 30;

/// The shape of one iteration's data. Read through [`RolloutTable`], so a file may name the
/// total `envs` (the default) or `envs_per_actor`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RolloutTable")]
pub struct RolloutConfig {
    /// Environments of one iteration, split evenly over the actors. (default 32,
    /// [`DEFAULT_ENVS`].)
    pub envs: usize,
    /// Actor processes. (default: the most that share `envs` evenly, at most one per core.)
    pub actors: usize,
    /// Further actor slots, held by actor hosts on other machines (`relform train --listen`,
    /// docs/DISTRIBUTED.md); `envs` is split over `actors + remote_actors`. (default 0.)
    #[serde(default, skip_serializing_if = "is_zero")]
    pub remote_actors: usize,
    /// Decision steps per rollout chunk. (default 100: GAE sees 100 steps before bootstrapping.)
    pub chunk_steps: usize,
    /// Chunks each actor contributes per iteration. (default 1.)
    pub chunks_per_actor: usize,
    pub mode: RolloutMode,
    /// Threads stepping one actor's environments. (default 1.)
    pub sim_threads: usize,
    /// Share of episodes an actor starts at a level below the curriculum's, uniformly among
    /// the lower ones, so that what was learned there is kept (`sim::World::set_rehearsal`).
    /// (default 0; the cars' training file: docs/experiments/cars.md.)
    #[serde(default, skip_serializing_if = "is_zero_share")]
    pub rehearsal: f32,
}

/// The `[rollout]` table as a file or the flags give it: every key optional. `envs` is the
/// iteration's total; `envs_per_actor` (instead of `envs`) fixes each actor's share, so that
/// the total is actors × envs_per_actor.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutTable {
    pub envs: Option<usize>,
    pub actors: Option<usize>,
    pub remote_actors: Option<usize>,
    pub envs_per_actor: Option<usize>,
    pub chunk_steps: Option<usize>,
    pub chunks_per_actor: Option<usize>,
    pub mode: Option<RolloutMode>,
    pub sim_threads: Option<usize>,
    pub rehearsal: Option<f32>,
}

impl RolloutTable {
    /// The rollout layout: the given keys, the defaults for the others.
    pub fn resolve(&self) -> Result<RolloutConfig, ConfigError> {
        let defaults = RolloutConfig::default();
        let remote_actors = self.remote_actors.unwrap_or(0);
        let (envs, actors) = match (self.envs, self.envs_per_actor) {
            (Some(envs), Some(per_actor)) => {
                return Err(ConfigError::out_of_range(
                    "rollout.envs_per_actor",
                    per_actor,
                    format!("give rollout.envs ({envs}) or rollout.envs_per_actor, not both"),
                ));
            }
            (None, Some(per_actor)) => {
                let actors = self.actors.unwrap_or(defaults.actors);
                ((actors + remote_actors).saturating_mul(per_actor), actors)
            }
            (envs, None) => {
                let envs = envs.unwrap_or(defaults.envs);
                (
                    envs,
                    self.actors
                        .unwrap_or_else(|| default_actors(envs, remote_actors)),
                )
            }
        };
        let config = RolloutConfig {
            envs,
            actors,
            remote_actors,
            chunk_steps: self.chunk_steps.unwrap_or(defaults.chunk_steps),
            chunks_per_actor: self.chunks_per_actor.unwrap_or(defaults.chunks_per_actor),
            mode: self.mode.unwrap_or(defaults.mode),
            sim_threads: self.sim_threads.unwrap_or(defaults.sim_threads),
            rehearsal: self.rehearsal.unwrap_or(defaults.rehearsal),
        };
        config.validate()?;
        Ok(config)
    }
}

impl TryFrom<RolloutTable> for RolloutConfig {
    type Error = ConfigError;

    fn try_from(table: RolloutTable) -> Result<Self, ConfigError> {
        table.resolve()
    }
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            envs: DEFAULT_ENVS,
            actors: default_actors(DEFAULT_ENVS, 0),
            remote_actors: 0,
            chunk_steps: 100,
            chunks_per_actor: 1,
            mode: RolloutMode::Sync,
            sim_threads: 1,
            rehearsal: 0.0,
        }
    }
}

/// The cores the machine offers: the bound on the default number of actors and on the
/// learner's default threads.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

/// The most local actors, at most one per core, that share `envs` environments evenly with
/// `remote` remote ones.
pub fn default_actors(envs: usize, remote: usize) -> usize {
    (1..=cores().min(envs))
        .rev()
        .find(|&actors| envs.is_multiple_of(actors + remote))
        .unwrap_or(1)
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn is_zero_share(share: &f32) -> bool {
    *share == 0.0
}

impl RolloutConfig {
    /// Each actor's environments, local or remote.
    pub fn envs_per_actor(&self) -> usize {
        self.envs / (self.actors + self.remote_actors).max(1)
    }

    /// Env steps of one chunk.
    pub fn env_steps_per_chunk(&self) -> u64 {
        (self.envs_per_actor() * self.chunk_steps) as u64
    }

    /// Env steps of one iteration (every slot's chunks).
    pub fn env_steps_per_iteration(&self) -> u64 {
        (self.chunks_per_actor * self.envs * self.chunk_steps) as u64
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, value) in [
            ("envs", self.envs),
            ("actors", self.actors),
            ("chunk_steps", self.chunk_steps),
            ("chunks_per_actor", self.chunks_per_actor),
            ("sim_threads", self.sim_threads),
        ] {
            if value == 0 {
                return Err(ConfigError::out_of_range(
                    format!("rollout.{field}"),
                    0,
                    "must be ≥ 1",
                ));
            }
        }
        if !(self.rehearsal.is_finite() && (0.0..1.0).contains(&self.rehearsal)) {
            return Err(ConfigError::out_of_range(
                "rollout.rehearsal",
                self.rehearsal,
                "a share of episodes in [0, 1)",
            ));
        }
        if !self.envs.is_multiple_of(self.actors + self.remote_actors) {
            return Err(ConfigError::out_of_range(
                "rollout.actors",
                self.actors,
                format!(
                    "with rollout.remote_actors = {}, must share rollout.envs = {} evenly (or set rollout.envs to a multiple of their sum)",
                    self.remote_actors, self.envs
                ),
            ));
        }
        Ok(())
    }
}

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Seed of the networks, the actors' environments and the learner's shuffling.
    pub seed: u64,
    /// Training stops after this many env steps.
    pub total_env_steps: u64,
    /// A checkpoint every this many iterations (and at the end).
    pub checkpoint_every: u64,
    pub rollout: RolloutConfig,
    pub curriculum: CurriculumPlan,
    pub mappo: MappoConfig,
    pub sim: SimConfig,
    /// The checkpoint the networks started from (`--init-from`), if not freshly initialized.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<String>,
    /// A distillation run's teachers (run directories or checkpoints, one per team size).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub teachers: Vec<String>,
    /// A distillation run's settings (`[distill]`); absent in a training run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distill: Option<DistillConfig>,
}

/// Why a run configuration is refused: a scenario value, or a learner setting, by name.
#[derive(Debug, thiserror::Error)]
pub enum RunConfigError {
    #[error(transparent)]
    Scenario(#[from] sim::Error),
    #[error(transparent)]
    Setting(#[from] ConfigError),
}

/// The training settings a `--train-config` file may give (every key optional).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainFile {
    pub rollout: RolloutTable,
    pub curriculum: Option<CurriculumPlan>,
    pub mappo: MappoConfig,
}

impl TrainFile {
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("{}", path.display()))
    }
}

impl RunConfig {
    /// Checks every part, naming the offending field.
    pub fn validate(&self) -> Result<(), RunConfigError> {
        self.sim.validate()?;
        self.rollout.validate()?;
        self.curriculum
            .validate(self.sim.curriculum.densities.len())?;
        self.mappo.validate(self.rollout.chunk_steps)?;
        if let Some(distill) = &self.distill {
            distill.validate(self.rollout.chunk_steps)?;
        }
        if self.checkpoint_every == 0 {
            return Err(ConfigError::out_of_range("checkpoint_every", 0, "must be ≥ 1").into());
        }
        if self.total_env_steps == 0 {
            return Err(ConfigError::out_of_range("total_env_steps", 0, "must be ≥ 1").into());
        }
        let bytes = ChunkLayout::of(&self.chunk_dims(flags::TEACHER_PROBS))
            .map(|layout| layout.bytes)
            .unwrap_or(usize::MAX);
        if bytes > MAX_CHUNK_BYTES {
            return Err(ConfigError::out_of_range(
                "rollout.envs",
                self.rollout.envs,
                format!(
                    "each actor's chunk ({} environments × {} steps × {} agent slots) would take {:.1} GB of shared memory; at most {} GiB",
                    self.rollout.envs_per_actor(),
                    self.rollout.chunk_steps,
                    self.sim.slots(),
                    bytes as f64 / 1e9,
                    MAX_CHUNK_BYTES >> 30
                ),
            )
            .into());
        }
        Ok(())
    }

    /// The dimensions of every rollout chunk of this run; `flags` as in
    /// `shm_schema::rollout_chunk::flags`.
    pub fn chunk_dims(&self, flags: u32) -> ChunkDims {
        let r = &self.rollout;
        let layout = ObsLayout::of(&self.sim);
        ChunkDims {
            steps: r.chunk_steps as u32,
            envs: r.envs_per_actor() as u32,
            slots: self.sim.slots() as u32,
            obs_width: layout.width() as u32,
            shared_width: layout.shared_width() as u32,
            actions: self.sim.vehicle.actions.len() as u32,
            hidden: HIDDEN as u32,
            max_episodes: Self::episodes_per_chunk(r.envs_per_actor(), r.chunk_steps) as u32,
            flags,
        }
    }

    /// Episode records a chunk of `steps` steps over `envs` environments holds: one per env and
    /// step, as many as can end in it, since an episode lasts at least a step. A record that
    /// does not fit waits in the actor for a later chunk (none is lost), so a smaller section
    /// lets episodes that end faster than it drains pile up, and the learner reads ever older
    /// ones: with two per env, cars arriving in ~19 steps left the metrics and the curriculum
    /// seeing episodes from a million env steps back, the level never rising past 1
    /// (docs/experiments/cars.md).
    pub fn episodes_per_chunk(envs: usize, steps: usize) -> usize {
        envs * steps
    }

    pub fn to_toml(&self) -> anyhow::Result<String> {
        toml::to_string(self).context("writing the run configuration as TOML")
    }

    pub fn from_toml(text: &str, origin: &str) -> anyhow::Result<Self> {
        let config: RunConfig = toml::from_str(text).with_context(|| origin.to_string())?;
        config.validate().with_context(|| origin.to_string())?;
        Ok(config)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::algo::optim::AdamConfig;

    #[test]
    fn every_shipped_training_file_is_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let file = TrainFile::from_file(&path).unwrap_or_else(|e| panic!("{e:#}"));
            let rollout = file.rollout.resolve().unwrap();
            file.mappo.validate(rollout.chunk_steps).unwrap();
            if let Some(plan) = &file.curriculum {
                plan.validate(SimConfig::default().curriculum.densities.len())
                    .unwrap();
            }
            seen += 1;
        }
        assert!(seen >= 1, "configs/train holds the training files");
    }

    #[test]
    fn the_paper_presets_spell_out_the_papers_reward_and_the_references_updates() {
        let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let sim = SimConfig::from_file(&configs.join("paper.toml")).unwrap();
        assert_eq!(sim.reward, sim::config::RewardConfig::paper());
        let file = TrainFile::from_file(&configs.join("train/paper.toml")).unwrap();
        assert_eq!(file.mappo, MappoConfig::reference());
    }

    fn rollout(toml_text: &str) -> Result<RolloutConfig, String> {
        toml::from_str::<RolloutConfig>(toml_text).map_err(|e| e.to_string())
    }

    #[test]
    fn the_iterations_environments_do_not_depend_on_the_actor_count() {
        for actors in [1, 2, 4, 8] {
            let r = rollout(&format!("actors = {actors}")).unwrap();
            assert_eq!(r.envs, DEFAULT_ENVS);
            assert_eq!(r.envs_per_actor() * actors, DEFAULT_ENVS);
        }
        assert_eq!(RolloutConfig::default().envs, DEFAULT_ENVS);
        let err = rollout("actors = 3").unwrap_err();
        assert!(
            err.contains("rollout.actors = 3") && err.contains("32"),
            "{err}"
        );
    }

    #[test]
    fn a_rehearsal_share_outside_zero_to_one_is_named_with_its_value() {
        assert_eq!(rollout("rehearsal = 0.2").unwrap().rehearsal, 0.2);
        assert_eq!(rollout("").unwrap().rehearsal, 0.0);
        for share in ["1.0", "-0.1", "nan"] {
            let err = rollout(&format!("rehearsal = {share}")).unwrap_err();
            assert!(
                err.contains("rollout.rehearsal") && err.contains("[0, 1)"),
                "{share}: {err}"
            );
        }
    }

    /// Episodes of one step each, the most a chunk can end: every one comes back in the chunk
    /// it ended in, none waits for a later one.
    #[test]
    fn a_chunk_carries_every_episode_that_ended_in_it() {
        use actors::rollout::{Collector, CollectorSettings};
        use shm_schema::rollout_chunk::carve;
        let mut sim = SimConfig::default();
        sim.scenario.episode_length = 1;
        sim.lidar.rays = 8;
        let (envs, steps) = (3, 10);
        let max_episodes = RunConfig::episodes_per_chunk(envs, steps);
        let settings = CollectorSettings {
            config: sim,
            envs,
            steps,
            max_episodes,
            seed: 1,
            first_env: 0,
            sim_threads: 1,
            rehearsal: 0.0,
            per_agent_policies: false,
            distill: None,
        };
        let mut collector = Collector::new(&settings, 2).unwrap();
        let dims = collector.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        for chunk in 0..3 {
            let mut view = carve(&mut all[skip..skip + bytes], &dims).unwrap();
            let ended = collector.fill(&mut view).unwrap();
            // The staggered first episodes are warm-ups, cut and not reported; after them every
            // step of every env ends one.
            if chunk > 0 {
                assert_eq!(ended, envs * steps, "chunk {chunk}");
            }
        }
    }

    #[test]
    fn an_adam_table_may_give_only_the_learning_rate() {
        let file: TrainFile = toml::from_str("[mappo.adam]\nlr = 5e-4\n").unwrap();
        assert_eq!(file.mappo.adam.lr, 5e-4);
        assert_eq!(file.mappo.adam.beta1, AdamConfig::default().beta1);
    }

    #[test]
    fn an_adam_table_without_the_learning_rate_keeps_the_defaults() {
        let file: TrainFile = toml::from_str("[mappo.adam]\nbeta1 = 0.8\n").unwrap();
        assert_eq!(file.mappo.adam.lr, MappoConfig::default().adam.lr);
        assert_eq!(file.mappo.adam.lr, 1e-3);
    }

    #[test]
    fn a_per_actor_count_and_a_recorded_layout_read_back() {
        // How every run directory and shipped model before `envs` recorded its layout.
        let legacy = rollout("actors = 2\nenvs_per_actor = 16\nchunk_steps = 100").unwrap();
        assert_eq!(
            (legacy.envs, legacy.actors, legacy.envs_per_actor()),
            (32, 2, 16)
        );
        let written = toml::to_string(&legacy).unwrap();
        assert_eq!(rollout(&written).unwrap(), legacy);
        let err = rollout("envs = 8\nenvs_per_actor = 4").unwrap_err();
        assert!(err.contains("not both"), "{err}");
    }
}
