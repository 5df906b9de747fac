//! Starting a run's actor processes and the receiving transport, for training and distillation
//! alike (docs/TRANSPORT.md: the learner's side of the wiring).
//!
//! An [`ActorLaunch`] is what every actor of a run shares; the learner hands it to each actor it
//! spawns as one JSON argument (`relform actor --launch JSON --actor-id k`), and the actor turns
//! it back into its [`ActorSettings`]. [`start_actors`] creates the run's services and spawns the
//! actors; [`publish_network`] sends a network's weights to them.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use std::ffi::OsString;
use std::path::PathBuf;
use std::time::Duration;

use actors::actor::ActorSettings;
use actors::policy::{ActorCritic, ValueScale};
use actors::rollout::{Behaviour, CollectorSettings, DistillSettings};
use shm_schema::rollout_chunk::ChunkDims;
use sim::SimConfig;

use crate::run::checkpoint::Checkpoint;
use crate::run::config::RolloutConfig;
use crate::run::remote::RemoteSettings;
use crate::run::transport::{ActorCommand, Transport, TransportSettings};

/// How long an iteration may wait for chunks without any arriving, and how long a blocked
/// actor's send may wait before it gives up.
pub const COLLECT_TIMEOUT: Duration = Duration::from_secs(300);
/// How long stopping actors get before they are killed.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// What every actor of a run shares.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActorLaunch {
    /// The run's id (scopes every shared-memory service).
    pub run_id: u64,
    /// The scenario as TOML text.
    pub config_toml: String,
    /// Environments per actor.
    pub envs: usize,
    /// Decision steps per chunk.
    pub steps: usize,
    /// Episode records per chunk.
    pub max_episodes: usize,
    /// The run's seed; each actor derives its own from it and its id.
    pub seed: u64,
    /// Threads stepping an actor's environments.
    pub sim_threads: usize,
    /// Share of episodes started below the curriculum's level (`rollout.rehearsal`).
    #[serde(default)]
    pub rehearsal: f32,
    /// Seed of the initial network.
    pub policy_seed: u64,
    /// Separated per-agent policies instead of one shared.
    pub per_agent_policies: bool,
    /// Sync mode: chunks per policy version before waiting for the next one.
    pub chunks_per_version: Option<u64>,
    /// Seconds a blocked send may wait before the actor gives up.
    pub backpressure_timeout_s: f64,
    /// Distillation: every teacher's checkpoint; actor k collects with the team size of
    /// teacher k mod T (`actors::rollout`).
    pub teacher: Vec<PathBuf>,
    /// Distillation: the student drives instead of the teacher.
    pub student_drives: bool,
    /// Distillation: teacher temperature τ.
    pub teacher_temperature: f32,
}

impl ActorLaunch {
    /// The command line (after the program name) of `relform actor`, without the actor id the
    /// transport appends.
    pub fn to_args(&self) -> anyhow::Result<Vec<OsString>> {
        let json = serde_json::to_string(self).context("writing the actor launch as JSON")?;
        Ok(vec!["actor".into(), "--launch".into(), json.into()])
    }

    /// The launch that [`ActorLaunch::to_args`] wrote.
    pub fn from_json(text: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(text)
    }

    /// The settings of actor `actor_id`.
    pub fn actor_settings(&self, actor_id: u32) -> anyhow::Result<ActorSettings> {
        Ok(ActorSettings {
            run_id: self.run_id,
            actor_id,
            collector: self.collector(actor_id)?,
            policy_seed: self.policy_seed,
            chunks_per_version: self.chunks_per_version,
            backpressure_timeout: Duration::from_secs_f64(self.backpressure_timeout_s),
        })
    }

    /// The collector of actor `actor_id`.
    pub fn collector(&self, actor_id: u32) -> anyhow::Result<CollectorSettings> {
        let mut config = SimConfig::from_toml_str(&self.config_toml, "--launch config_toml")?;
        let distill = if self.teacher.is_empty() {
            None
        } else {
            let teachers = self
                .teacher
                .iter()
                .map(|path| Checkpoint::load(path)?.teacher_policy())
                .collect::<anyhow::Result<Vec<_>>>()?;
            config.agents = teachers[actor_id as usize % teachers.len()].agents;
            Some(DistillSettings {
                teachers,
                behaviour: if self.student_drives {
                    Behaviour::Student
                } else {
                    Behaviour::Teacher
                },
                temperature: self.teacher_temperature,
            })
        };
        Ok(CollectorSettings {
            config,
            envs: self.envs,
            steps: self.steps,
            max_episodes: self.max_episodes,
            seed: self.seed,
            first_env: actor_id as usize * self.envs,
            sim_threads: self.sim_threads,
            rehearsal: self.rehearsal,
            per_agent_policies: self.per_agent_policies,
            distill,
        })
    }
}

/// Where a run's remote actor hosts connect (`relform train --listen`).
#[derive(Debug, Clone)]
pub struct Listen {
    /// The Zenoh endpoint, `tcp/ADDRESS:PORT`.
    pub endpoint: String,
    /// The run's credentials file.
    pub credentials: PathBuf,
}

/// Creates the run's services and spawns `rollout.actors` actors of `launch` (this program's
/// `relform actor`), which then wait for the first weights; chunks more than `max_policy_lag`
/// versions old are dropped (counted, logged). With `listen`, the `rollout.remote_actors`
/// further slots are held by actor hosts that connect there.
pub fn start_actors(
    launch: &ActorLaunch,
    rollout: &RolloutConfig,
    dims: ChunkDims,
    net: &ActorCritic,
    max_policy_lag: u64,
    listen: Option<&Listen>,
) -> anyhow::Result<Transport> {
    let remote = match (listen, rollout.remote_actors) {
        (None, 0) => None,
        (Some(listen), slots) if slots > 0 => Some(RemoteSettings {
            listen: listen.endpoint.clone(),
            credentials: listen.credentials.clone(),
            slots,
            launch_json: serde_json::to_string(launch)?,
            chunks_per_slot: rollout.chunks_per_actor,
        }),
        (Some(listen), _) => anyhow::bail!(
            "--listen {}: the run has no remote actor slots; give --remote-actors K",
            listen.endpoint
        ),
        (None, slots) => anyhow::bail!(
            "the run has rollout.remote_actors = {slots}: give --listen tcp/ADDRESS:PORT and --credentials FILE so their hosts can connect"
        ),
    };
    Ok(Transport::start(TransportSettings {
        run_id: launch.run_id,
        actors: rollout.actors,
        first_actor: 0,
        remote,
        dims,
        params: net.params.len(),
        normalizer: ValueScale::FLOATS,
        buffer_per_actor: rollout.chunks_per_actor + 1,
        max_policy_lag,
        actor_command: ActorCommand {
            program: std::env::current_exe()?,
            args: launch.to_args()?,
        },
    })?)
}

/// Sends `net`'s parameters as policy `version`, with the value normalizer's section and the
/// curriculum `level` the episodes started under it start at.
pub fn publish_network(
    transport: &mut Transport,
    version: u64,
    level: usize,
    net: &ActorCritic,
    normalizer: &[f32; ValueScale::FLOATS],
) -> anyhow::Result<()> {
    let mut params = vec![0.0; net.params.len()];
    net.params.write_flat(&mut params)?;
    transport.publish_weights(version, level as u32, &params, normalizer)?;
    Ok(())
}

/// A run id no other run on this machine is using (the transport refuses one in use).
pub fn run_id() -> u64 {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    sim::vec_env::episode_seed(nanos, std::process::id() as usize, 0)
}

/// The learner's threads: rayon's pool, in which the actor's and the critic's halves of each
/// minibatch step run side by side (`algo::mappo`). candle's own pools stay at one thread, so
/// the two halves do not oversubscribe the cores. Both pools read these at first use: set them
/// before.
pub fn set_network_threads(threads: usize) {
    // SAFETY: called before this process starts any thread (loading configurations and
    // checkpoints starts none).
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", threads.max(1).to_string());
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use actors::rollout::Collector;
    use shm_schema::rollout_chunk::{ChunkLayout, carve};

    fn launch(envs: usize) -> ActorLaunch {
        let mut config = SimConfig::default();
        config.scenario.level = 2;
        ActorLaunch {
            run_id: 1,
            config_toml: toml::to_string(&config).unwrap(),
            envs,
            steps: 5,
            max_episodes: 2 * envs,
            seed: 17,
            sim_threads: 1,
            rehearsal: 0.0,
            policy_seed: 3,
            per_agent_policies: false,
            chunks_per_version: None,
            backpressure_timeout_s: 1.0,
            teacher: Vec::new(),
            student_drives: false,
            teacher_temperature: 1.0,
        }
    }

    /// The first observation of every environment of actor `actor`'s first chunk.
    fn first_observations(launch: &ActorLaunch, actor: u32) -> Vec<f32> {
        let mut collector = Collector::new(&launch.collector(actor).unwrap(), 3).unwrap();
        let dims = collector.dims();
        let bytes = ChunkLayout::of(&dims).unwrap().bytes;
        let mut buffer = vec![0u64; bytes / 8 + 16];
        let all: &mut [u8] = bytemuck::cast_slice_mut(&mut buffer);
        let skip = all.as_ptr().align_offset(shm_schema::ALIGNMENT);
        let mut chunk = carve(&mut all[skip..skip + bytes], &dims).unwrap();
        collector.fill(&mut chunk).unwrap();
        let rows = (dims.envs * dims.slots * dims.obs_width) as usize;
        chunk.obs[..rows].to_vec()
    }

    #[test]
    fn a_runs_environments_are_the_same_with_one_actor_or_two() {
        let one = first_observations(&launch(4), 0);
        let two = [0, 1]
            .map(|actor| first_observations(&launch(2), actor))
            .concat();
        assert_eq!(one, two);
        assert_ne!(
            first_observations(&launch(2), 0),
            first_observations(&launch(2), 1),
            "the actors step different environments"
        );
    }
}
