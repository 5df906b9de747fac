//! Everything a training run is made of, resolved once and written to `RUN_DIR/config.toml`:
//! the scenario, MAPPO's hyperparameters, the rollout layout, the curriculum plan, the seed and
//! the budget. A resumed run reads it back from there.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::path::Path;

use sim::SimConfig;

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

/// The shape of one iteration's data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RolloutConfig {
    /// Actor processes. (default: one per core.)
    pub actors: usize,
    /// Environments per actor. (default 16.)
    pub envs_per_actor: usize,
    /// Decision steps per rollout chunk. (default 100: GAE sees 100 steps before bootstrapping.)
    pub chunk_steps: usize,
    /// Chunks each actor contributes per iteration. (default 1.)
    pub chunks_per_actor: usize,
    pub mode: RolloutMode,
    /// Threads stepping one actor's environments. (default 1.)
    pub sim_threads: usize,
}

impl Default for RolloutConfig {
    fn default() -> Self {
        RolloutConfig {
            actors: cores(),
            envs_per_actor: 16,
            chunk_steps: 100,
            chunks_per_actor: 1,
            mode: RolloutMode::Sync,
            sim_threads: 1,
        }
    }
}

/// The cores the machine offers: the default number of actors (one per core) and the bound on
/// the learner's default threads.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get())
}

impl RolloutConfig {
    /// Env steps of one iteration.
    pub fn env_steps_per_iteration(&self) -> u64 {
        (self.actors * self.chunks_per_actor * self.envs_per_actor * self.chunk_steps) as u64
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, value) in [
            ("actors", self.actors),
            ("envs_per_actor", self.envs_per_actor),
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
    pub rollout: RolloutConfig,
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
        Ok(())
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

    #[test]
    fn every_shipped_training_file_is_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/train");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let file = TrainFile::from_file(&path).unwrap_or_else(|e| panic!("{e:#}"));
            file.rollout.validate().unwrap();
            file.mappo.validate(file.rollout.chunk_steps).unwrap();
            seen += 1;
        }
        assert!(seen >= 1, "configs/train holds the training files");
    }
}
